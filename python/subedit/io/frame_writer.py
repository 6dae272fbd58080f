"""Frames' output sets written on background threads while the next frame renders (docs/design.md
section 5.8).

A 1920x1080 float EXR takes tens of milliseconds to compress and write even on a 16-core host,
longer than a GPU takes to render the frame. :class:`FrameWriter` hands each frame's set of files
(:func:`subedit.io.images.write_frames`: every file written, closed and checked before the first is
renamed into place) to one of a few threads and returns, so the caller renders the next frame
meanwhile; OpenImageIO releases the GIL while it compresses and writes.

What a reader sees is what :func:`~subedit.io.images.write_frames` gives: each frame's files
appear as one set, whole, or not at all. :meth:`FrameWriter.done` and :meth:`FrameWriter.close`
report finished writes in the order the frames were handed over, a failed one (a full disk) with
its exception and nothing published. Once a write has failed no further frame is handed to a
writer (``subedit render`` stops with the error; later frames already being written, with several
writers, each finish and publish their set or nothing), unless the writer keeps going (a farm chunk,
which reports each frame's outcome).
Each frame in flight holds its image and the writer's converted copy, so :meth:`FrameWriter.submit`
bounds the frames in flight by the memory available as well as by the threads.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Hashable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import colour, images, limits

#: Writer threads: frames whose files are being written while the next one renders. OpenEXR
#: compresses each file on its own pool of threads too; more writers keep a frame's serial parts (the
#: open, the header, the checks and renames) from holding up the ones after it. Seconds a frame of
#: twelve writes of the demo frame through 1, 2 and 4 writers: 30.9, 21.4 and 18.4 ms at 1920x1080 on
#: an H200's 16-core host; 15.3-15.6, 12.1-13.3 and 10.5 ms at 480x360 on a 2-core CPU, where 1920x1080
#: gave 137, 124 and 119 ms (docs/benchmarks.md, "Seventh round: the image read back
#: into kept arrays").
WRITE_THREADS = 4

#: Host memory one frame in flight costs per pixel: its RGB float32 image and the writer's
#: converted copy (OpenImageIO's, or the display image), 2 x 12 bytes.
BYTES_PER_PIXEL_IN_FLIGHT = 24


@dataclass(frozen=True)
class Written:
    """One frame's files: the caller's ``key`` for the frame, the paths written, the seconds the write
    took on its thread, and the exception that stopped it (``paths`` then empty: nothing published)."""

    key: Hashable
    paths: list[Path]
    seconds: float
    error: BaseException | None = None


class FrameWriter:
    """Writes frames' output sets on ``threads`` background threads (module notes); ``display``,
    ``view``, ``half``, ``config`` and ``compression`` are those of :func:`subedit.io.images.write_frames`;
    ``keep_going``: frames are still taken after one failed (a farm chunk's), else none are. Use it
    as a context manager: leaving the block by an exception waits for the writes running."""

    def __init__(self, threads: int = WRITE_THREADS, display: str | None = None, view: str | None = None,
                 half: bool = False, config: colour.ColourConfig | None = None, keep_going: bool = False,
                 compression: str = images.RENDER_COMPRESSION) -> None:
        self.threads = max(1, int(threads))
        self.keep_going = keep_going
        self._options = {"display": display, "view": view, "half": half, "config": config,
                         "compression": images.exr_compression(compression)}
        self._pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="subedit-write")
        self._pending: deque[tuple[Hashable, Future]] = deque()
        self._in_flight: int | None = None  # set by the first frame's size (submit)

    def __enter__(self) -> FrameWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            for _, future in self._pending:
                future.cancel()  # not yet started: never written
        self._pool.shutdown(wait=True)  # a running write publishes its whole set, or nothing
        return False

    def _write(self, paths: list, rgb: np.ndarray, metadata: dict | None) -> tuple[list[Path], float]:
        start = time.perf_counter()
        written = images.write_frames(paths, rgb, metadata, **self._options)
        return written, time.perf_counter() - start

    def _frames_in_flight(self, rgb: np.ndarray) -> int:
        """At most ``threads``, and as many as the memory available holds (at least one: the render's own
        size check has allowed that)."""
        per_frame = rgb.shape[0] * rgb.shape[1] * BYTES_PER_PIXEL_IN_FLIGHT
        room = int(limits.MEMORY_FRACTION * limits.available_memory() // max(per_frame, 1))
        return max(1, min(self.threads, room))

    def submit(self, key: Hashable, paths: list[str | os.PathLike], rgb: np.ndarray,
               metadata: dict | None = None) -> float:
        """Hand one frame's files to a writer thread (``rgb`` is the writer's from now on: not to be
        changed); return the seconds spent waiting for a free one. Unless ``keep_going``, a write that
        has failed is raised here instead, and this frame is not written."""
        start = time.perf_counter()
        if self._in_flight is None:
            self._in_flight = self._frames_in_flight(rgb)
        while True:
            running = [f for _, f in self._pending if not f.done()]  # finished ones hold paths, not images
            if len(running) < self._in_flight:
                break
            wait(running, return_when=FIRST_COMPLETED)
        if not self.keep_going:
            failed = next((f.exception() for _, f in self._pending if f.done() and f.exception()), None)
            if failed is not None:
                raise failed  # no frame is handed over once one has failed
        self._pending.append((key, self._pool.submit(self._write, list(paths), rgb, metadata)))
        return time.perf_counter() - start

    def done(self) -> list[Written]:
        """The writes finished since the last call, in the order the frames were handed over (any after
        the first still running wait for a later call)."""
        out = []
        while self._pending and self._pending[0][1].done():
            key, future = self._pending.popleft()
            error = future.exception()
            paths, seconds = ([], 0.0) if error is not None else future.result()
            out.append(Written(key, paths, seconds, error))
        return out

    def close(self) -> list[Written]:
        """Wait for every write handed over; the rest of them, in order."""
        out = []
        while self._pending:
            wait([self._pending[0][1]])
            out += self.done()
        self._pool.shutdown(wait=True)
        return out
