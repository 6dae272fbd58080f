"""Bounds on memory: sizes checked before anything is allocated (docs/design.md section 6.5).

A size read from a file or a flag (a manifest's width, ``--resolution``) is turned into the bytes
it will cost and compared with the memory the machine has free, so a hostile or mistyped value is
one clear error instead of a MemoryError, an out-of-memory kill or a swap storm minutes later.
"""

from __future__ import annotations

import math
import os
import time

from ..errors import InputError

#: Share of the available memory one allocation may take (the rest: the interpreter, USD, Warp, the OS).
MEMORY_FRACTION = 0.8
#: Largest image side anywhere (EXR and OpenImageIO handle more, but no capture or render needs it).
MAX_IMAGE_SIDE = 32768


#: Seconds a reading of the available memory serves: a capture's ingest checks each of its thousands
#: of images, and reading /proc/meminfo was a tenth of decoding one.
MEMORY_READING_AGE = 1.0
_reading: list = [-math.inf, 0]  # (monotonic time, bytes) of the last reading


def available_memory() -> int:
    """Bytes of memory the system can give without swapping (``MemAvailable``, read at most once per
    :data:`MEMORY_READING_AGE`), else free pages."""
    now = time.monotonic()
    if now - _reading[0] < MEMORY_READING_AGE:
        return _reading[1]
    _reading[:] = [now, _read_available()]
    return _reading[1]


def _read_available() -> int:
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 1 << 62  # unknown: no bound but the explicit ones


def gib(nbytes: float) -> str:
    """Bytes as GiB for messages: ``19.1 GiB``."""
    return f"{nbytes / (1 << 30):.1f} GiB"


def check_allocation(nbytes: float, what: str) -> None:
    """Refuse to allocate ``nbytes`` for ``what`` (a phrase naming the file or flag) beyond the memory available."""
    free = available_memory()
    if nbytes > MEMORY_FRACTION * free:
        raise InputError(f"{what} needs {gib(nbytes)} of memory, more than the {gib(MEMORY_FRACTION * free)} "
                         "available")


def check_image_size(width: int, height: int, bytes_per_pixel: float, what: str) -> None:
    """An image of ``width`` x ``height`` costing ``bytes_per_pixel``: positive, sides bounded, memory available."""
    if width < 1 or height < 1:
        raise InputError(f"{what}: image size {width}x{height} must be positive")
    if max(width, height) > MAX_IMAGE_SIDE:
        raise InputError(f"{what}: image size {width}x{height} exceeds {MAX_IMAGE_SIDE} pixels a side")
    check_allocation(float(width) * height * bytes_per_pixel, f"{what}: a {width}x{height} image")
