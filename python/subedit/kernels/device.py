"""Warp device selection shared by every kernel module.

Kernels run unchanged on ``cpu`` (one thread per Warp CPU launch; farm nodes, CI) and ``cuda``.
Warp's logging and what its native code prints are left as the process set them: quieting them
for ``--json`` output is the command-line tools' business (``subedit_tools.cli.quiet_warp``).
"""

from __future__ import annotations

import warp as wp

from ..errors import OptionError


def resolve_device(name: str = "cpu") -> wp.context.Device:
    """The Warp device called ``name`` (``cpu``, ``cuda`` or ``cuda:N``); :class:`OptionError` if absent."""
    wp.init()  # once per process; later calls return at once
    if name.startswith("cuda") and not wp.is_cuda_available():
        raise OptionError("device", name, "Warp device not available here (no CUDA driver or GPU: use 'cpu')")
    try:
        return wp.get_device(name)
    except (RuntimeError, ValueError) as exc:
        known = ", ".join(d.alias for d in wp.get_devices())
        raise OptionError("device", name, f"Warp device not available here (available: {known})") from exc
