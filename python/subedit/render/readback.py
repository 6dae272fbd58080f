"""The camera pass's image on the host: page-locked arrays kept for a shot's frames (docs/design.md section 5.8).

A GPU's image reaches the host by a copy. Into a fresh host array, as ``wp.array.numpy()`` makes
one, the copy waits for the new pages and goes through the driver's staging buffer: 17-26 ms for a
1920x1080 frame's colour and alpha on an H200's host, more than the frame's passes together. Into a
kept page-locked (pinned) array the same copy takes 0.6-0.7 ms (docs/benchmarks.md, "Seventh round:
the image read back into kept arrays").

:class:`HostImages` keeps such arrays and lends one to each frame. A frame's image is a numpy view
whose base is the loan (:class:`_Loan`); every view made of it, by the caller, the frame writer or
numpy, holds the loan in its chain of bases, so the array goes back to the pool only once the last
view is gone (the frame written and dropped). A frame still held, written or not, is never
overwritten: a caller that keeps every frame makes the pool allocate one array a frame, as a fresh
host array would. At most :data:`KEEP` returned arrays of each shape wait for the next frame; the
others are freed.

On the CPU the pass's arrays are host memory already: the image is a view of them, no copy.
"""

from __future__ import annotations

import threading
import weakref

import numpy as np

from ..io import frame_writer, limits
from ..kernels.device import wp
from .passes import Image

#: Returned arrays of one shape kept for later frames: as many as frames are in flight (the one
#: rendering, the one its caller still holds, and one per writer thread).
KEEP = frame_writer.WRITE_THREADS + 2


class _Loan:
    """One frame's use of a kept array: exposes its memory to numpy, and is the base of every view of it."""

    __slots__ = ("__array_interface__", "__weakref__", "array")


def _host_array(like: wp.array) -> wp.array:
    """A host array shaped as ``like``: page-locked for a GPU's array, pageable where the driver refuses to lock
    more memory (a container's limit), which still keeps the allocation out of later frames."""
    if like.device.is_cuda:
        try:
            return wp.empty(like.shape, dtype=like.dtype, device="cpu", pinned=True)
        except RuntimeError:  # Warp's allocation failure: fall back, the copy is then a few ms slower
            pass
    return wp.empty(like.shape, dtype=like.dtype, device="cpu", pinned=False)


class HostImages:
    """Kept page-locked host arrays for the camera pass's images (module notes); one per render session."""

    def __init__(self, keep: int = KEEP) -> None:
        self.keep = max(0, int(keep))
        self._free: dict[tuple, list[wp.array]] = {}
        self._lock = threading.Lock()
        self.allocated = 0  # arrays allocated, for tests and benchmarks

    def image(self, rgb: wp.array, alpha: wp.array, width: int, height: int) -> Image:
        """The image of the camera pass's row-major arrays (:meth:`~subedit.render.passes.DeviceScene.camera`) on
        the host: copied into kept arrays from a GPU, views of the arrays themselves on the CPU."""
        if not rgb.device.is_cuda:
            return Image.from_device(rgb, alpha, width, height)
        host_rgb, host_alpha = self.lend(rgb), self.lend(alpha)
        # Page-locked destinations: both copies are queued on the device's stream, then waited for once.
        wp.copy(host_rgb[0], rgb)
        wp.copy(host_alpha[0], alpha)
        wp.synchronize_stream(wp.get_stream(rgb.device))
        return Image(rgb=host_rgb[1].reshape(height, width, 3), alpha=host_alpha[1].reshape(height, width))

    def lend(self, like: wp.array) -> tuple[wp.array, np.ndarray]:
        """A kept host array shaped as ``like`` (page-locked for a GPU's array), and a numpy view of it; the array
        comes back to the pool when the view and every view made of it are gone."""
        key = (like.shape, like.dtype)
        with self._lock:
            free = self._free.get(key)
            array = free.pop() if free else None
        if array is None:
            limits.check_allocation(like.capacity, f"the {like.shape[0]:,} pixels' image on the host")
            array = _host_array(like)
            with self._lock:
                self.allocated += 1
        loan = _Loan()
        loan.array = array
        loan.__array_interface__ = dict(array.numpy().__array_interface__)
        view = np.asarray(loan)
        # Called when the loan is collected, in whichever thread drops the last view (a writer's).
        weakref.finalize(loan, self._give_back, key, array).atexit = False
        return array, view

    def _give_back(self, key: tuple, array: wp.array) -> None:
        """Keep a returned array for a later frame, unless :attr:`keep` of its shape are waiting already."""
        with self._lock:
            free = self._free.setdefault(key, [])
            if len(free) < self.keep:
                free.append(array)

    def waiting(self) -> int:
        """Returned arrays kept for later frames."""
        with self._lock:
            return sum(len(free) for free in self._free.values())
