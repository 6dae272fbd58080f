"""What a farm worker runs (docs/design.md section 5.7): a chunk of frames of a stage, or one fit.

A task is a plain function of picklable values, so any Dask worker that can import ``subedit``
runs it. A worker process keeps the :class:`~subedit.render.shot.RenderSession` of the last stage
it rendered (the opened stage, its baked materials and the device scene), keyed by the job's
stage key (:mod:`subedit.farm.keys`): the next chunk of the same job pays only per-frame work, and
a changed stage or texture opens a new session. Warp's kernel cache on disk makes later worker
processes start warm.

A frame that raises is reported in the task's result with its error, and the chunk's other frames
still render; the client retries it (:mod:`subedit.farm.jobs`). A frame's outputs are written as
one set (:func:`subedit.io.images.write_frames`): each to a temporary file beside its target, all
checked before any is renamed into place, so a worker killed mid-write leaves at most hidden
temporaries, which the client removes. The sets are written on writer threads while the next frame
renders (:mod:`subedit.io.frame_writer`); a frame's result comes once its files are published.
"""

from __future__ import annotations

import math
import os
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field

from ..errors import SubEditError
from ..io import images
from ..render.shot import RenderOptions, RenderSession
from .keys import KEY_ATTRIBUTE


@dataclass(frozen=True)
class RenderJob:
    """What every task of a render job shares: the stage (an absolute path all workers can read),
    what to compose and how to render and write it, the job's stage key, and whether the job has
    more than one frame (``sequence``: a worker's scenes then store their pair tables at once)."""

    stage: str
    options: RenderOptions
    stage_key: str
    prims: tuple[str, ...] | None = None
    camera: str | None = None
    settings: str | None = None
    display: str | None = None
    view: str | None = None
    half: bool = False
    compression: str = images.RENDER_COMPRESSION
    sequence: bool = False


@dataclass(frozen=True)
class FrameWork:
    """One frame of a task: its time (NaN: the default time code), its outputs and its render key."""

    frame: float
    outputs: tuple[str, ...]
    key: str


@dataclass
class FrameResult:
    """A frame as a worker reports it: written outputs and pass timings, or the error it raised."""

    frame: float
    worker: str
    outputs: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    shading_points: int = 0
    pairs: int = 0
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    started: float = 0.0   # wall clock (time.time) on the worker: a job's timeline, for benchmarks
    finished: float = 0.0


class _Worker:
    """The per-process state of a worker: one render session at a time."""

    lock = threading.Lock()  # a worker with several threads renders one chunk at a time: one device scene
    session_key: tuple | None = None
    session: RenderSession | None = None
    config = None
    warp_ready = False


def _quiet_warp(device: str) -> None:
    """Warp initialised without its banner and module-load lines on the worker's stdout (a local
    cluster's workers share the client's, where ``--json`` goes) and, on ``cpu``, without the
    native "no CUDA driver" notice of GPU-less nodes (a ``cuda`` job keeps it: it says why)."""
    import warp as wp

    if _Worker.warp_ready:
        return
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    if device == "cpu":
        saved = os.dup(2)
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 2)
                wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
    else:
        wp.init()
    _Worker.warp_ready = True


def warm_worker(device: str) -> None:
    """Warp initialised for ``device`` tasks before the first arrives (:mod:`subedit.farm.preload`)."""
    _quiet_warp(device)


def worker_address() -> str:
    """The Dask worker running the current task (``local`` outside Dask)."""
    try:
        from distributed import get_worker

        return get_worker().address
    except ValueError:  # not inside a Dask task
        return "local"


def _session(job: RenderJob) -> RenderSession:
    from ..usd import material_io

    key = (job.stage, job.stage_key, job.prims, job.camera, job.settings, job.options)
    if _Worker.session_key != key:
        _Worker.session = _Worker.session_key = None  # release the last stage and device arrays first
        session = RenderSession(job.stage, list(job.prims) if job.prims else None, job.camera, job.settings,
                                job.options, sequence=job.sequence)
        _Worker.config = material_io.stage_colour_config(session.stage)
        _Worker.session, _Worker.session_key = session, key
    return _Worker.session


def error_text(exc: BaseException) -> str:
    """An exception as one line for a report: the library's own message, else its type and message."""
    text = str(exc) if isinstance(exc, SubEditError) else f"{type(exc).__name__}: {exc}"
    return " ".join(text.split()) or type(exc).__name__


def render_chunk(job: RenderJob, frames: list[FrameWork]) -> list[FrameResult]:
    """Render ``frames`` of ``job`` in order and write their outputs, each frame's files on a writer
    thread while the next renders (:class:`subedit.io.frame_writer.FrameWriter`, going on after a
    failed write: each frame reports its own outcome); one result per frame, in order."""
    from ..io import frame_writer

    _quiet_warp(job.options.device)
    address = worker_address()
    results: list[FrameResult | None] = [None] * len(frames)
    begun: dict[int, tuple] = {}  # frame index -> started, seconds, (shading points, pairs, warnings)

    def finish(written: list) -> None:
        for w in written:
            started, seconds, counts = begun.pop(w.key)
            if w.error is not None:
                results[w.key] = FrameResult(frames[w.key].frame, address, error=error_text(w.error),
                                             started=started, finished=time.time())
                continue
            results[w.key] = FrameResult(frames[w.key].frame, address, [os.fspath(p) for p in w.paths],
                                         {**seconds, "written": w.seconds}, *counts, started=started,
                                         finished=time.time())

    writer = None
    with _Worker.lock, ExitStack() as stack:
        for index, work in enumerate(frames):
            start, started = time.perf_counter(), time.time()
            try:
                session = _session(job)
                opened = time.perf_counter() - start
                frame = session.render(None if math.isnan(work.frame) else work.frame)
                if writer is None:  # the stage's colour config is known once its session is open
                    writer = stack.enter_context(frame_writer.FrameWriter(
                        display=job.display, view=job.view, half=job.half, config=_Worker.config, keep_going=True,
                        compression=job.compression))
                meta = {**frame.metadata(job.stage), KEY_ATTRIBUTE: work.key}
                passes = {k: v for k, v in frame.seconds.items() if k != "total"}
                wait = writer.submit(index, list(work.outputs), frame.image.rgb, meta)
                # "write": the wait for a writer thread, so the stages add up to the frame's time on the
                # worker; "written": the write itself, behind the next frame.
                seconds = {"open": opened, **passes, "write": wait, "total": time.perf_counter() - start}
                begun[index] = (started, seconds, (frame.shading_points, frame.pairs, frame.warnings))
            except Exception as exc:  # reported per frame; the chunk's other frames still render
                results[index] = FrameResult(work.frame, address, error=error_text(exc), started=started,
                                             finished=time.time())
            if writer is not None:
                finish(writer.done())
        if writer is not None:
            drain = time.perf_counter()
            rest = writer.close()
            if begun:  # the chunk's last frame waits for every write, as subedit render's does
                seconds, waited = begun[max(begun)][1], time.perf_counter() - drain
                seconds["write"] += waited
                seconds["total"] += waited
            finish(rest)
    return results
