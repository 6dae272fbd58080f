"""Warp set-up shared by every kernel module: quiet logging and device selection.

Kernels run unchanged on ``cpu`` (one thread per Warp CPU launch; farm nodes, CI) and ``cuda``.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager

import warp as wp

from ..errors import OptionError

# Warp's init banner and module-load lines go to stdout, which --json output owns.
wp.config.log_level = wp.LOG_WARNING
_initialized = False


@contextmanager
def _native_stderr_silenced():
    """Discard what native code writes to fd 2 (Warp's "no CUDA driver" notice on CPU-only nodes)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def resolve_device(name: str = "cpu") -> wp.context.Device:
    """The Warp device called ``name`` (``cpu``, ``cuda`` or ``cuda:N``); :class:`OptionError` if absent."""
    global _initialized
    if not _initialized:
        if name == "cpu":
            with _native_stderr_silenced():
                wp.init()
        else:
            wp.init()
        _initialized = True
    if name.startswith("cuda") and not wp.is_cuda_available():
        raise OptionError("device", name, "Warp device not available here (no CUDA driver or GPU: use 'cpu')")
    try:
        return wp.get_device(name)
    except (RuntimeError, ValueError) as exc:
        known = ", ".join(d.alias for d in wp.get_devices())
        raise OptionError("device", name, f"Warp device not available here (available: {known})") from exc
