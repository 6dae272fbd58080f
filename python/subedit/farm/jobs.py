"""Farm jobs on a Dask client (docs/design.md section 5.7): plan, submit, retry, report.

A job is a list of **work items** (a frame with its outputs, a capture to fit) split into chunks,
one Dask task per chunk with a stable, readable key (``render-shot.usda-101-104-<job>``). The
client follows the tasks as they complete:

* an item whose task reports an error (the render or fit raised) is submitted again, alone or
  with the chunk's other failed items, up to ``retries`` times, then reported with its last error;
* a task whose worker dies is rescheduled by Dask itself; if Dask gives up on it (``KilledWorker``
  after ``distributed.scheduler.allowed-failures`` deaths) its items count as failed once and are
  retried like any error;
* items that succeeded are never run again.

With ``resume`` an item whose outputs already carry the item's key is skipped
(:mod:`subedit.farm.keys`). Outputs are written by the workers (:mod:`subedit.farm.tasks`); the
client holds a lock on each output folder for the job (one job writes a folder at a time) and
removes the hidden temporaries a killed worker may have left beside its outputs.
"""

from __future__ import annotations

import fcntl
import math
import os
import re
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import InputError
from ..io import images
from ..render.shot import RenderOptions
from ..usd import material_io, scene
from . import keys
from .tasks import FrameResult, FrameWork, RenderJob, error_text, render_chunk

#: Name of the lock file a job holds in every folder it writes outputs to.
LOCK_NAME = ".subedit-farm.lock"


# ------------------------------------------------------------------------------- generic runner
@dataclass
class Outcome:
    """What a job's tasks came to: per item id the last result, which items failed for good, retries."""

    results: dict = field(default_factory=dict)
    failed: dict = field(default_factory=dict)
    retries: int = 0


def chunked(items: Sequence, size: int) -> list[list]:
    """Consecutive runs of ``size`` items (the last may be shorter)."""
    if size < 1:
        raise InputError(f"--chunk must be at least 1, not {size}")
    return [list(items[i:i + size]) for i in range(0, len(items), size)]


def job_token() -> str:
    """A short random token that keeps one job's task keys apart from another's on a shared scheduler."""
    return uuid.uuid4().hex[:8]


def run_tasks(client, function: Callable, job, chunks: list[tuple[str, list]], item_id: Callable,
              retries: int, resources: dict | None = None,
              progress: Callable[[int, int], None] | None = None) -> Outcome:
    """Run ``function(job, items)`` for each named chunk on ``client``; retry failed items (module notes).

    ``function`` returns one result per item, each with an ``error`` attribute (None on success);
    ``item_id`` maps an item or a result to the same id (a frame, a capture path).
    """
    from distributed import as_completed

    if retries < 0:
        raise InputError(f"--retries must be 0 or more, not {retries}")
    outcome = Outcome()
    total = sum(len(items) for _, items in chunks)
    pending: dict = {}

    def submit(name: str, items: list, attempt: int):
        future = client.submit(function, job, items, key=name, resources=resources, pure=False)
        pending[future.key] = (name, items, attempt)
        return future

    futures = as_completed([submit(name, items, 0) for name, items in chunks], loop=client.loop)
    done = 0
    if progress:
        progress(0, total)
    try:
        for future in futures:
            name, items, attempt = pending.pop(future.key)
            if future.status != "finished":  # the task itself failed (e.g. KilledWorker): each item failed once
                message = error_text(future.exception()) if future.status == "error" else \
                    f"the task was {future.status} by the scheduler"
                results = {item_id(item): message for item in items}
            else:
                results = {}
                for result in future.result():
                    outcome.results[item_id(result)] = result
                    if result.error is not None:
                        results[item_id(result)] = result.error
            future.release()
            again = [item for item in items if item_id(item) in results and attempt < retries]
            for item in items:
                key = item_id(item)
                if key in results and attempt >= retries:
                    outcome.failed[key] = results[key]
            if again:
                outcome.retries += len(again)
                futures.add(submit(f"{_base(name)}-retry{attempt + 1}", again, attempt + 1))
            done += len(items) - len(again)
            if progress:
                progress(done, total)
    except BaseException as exc:  # Ctrl-C or a lost scheduler: stop what is queued; finished outputs stay
        try:
            client.cancel(list(futures.futures))
        except Exception:  # the scheduler is gone: nothing is queued any more
            pass
        if isinstance(exc, OSError):  # distributed's CommClosedError is one
            raise InputError(f"lost the connection to the Dask scheduler ({error_text(exc)}); finished outputs "
                             "are kept for --resume") from exc
        raise
    return outcome


def _base(name: str) -> str:
    return re.sub(r"-retry\d+$", "", name)


# ----------------------------------------------------------------------------- output folders
@contextmanager
def locked_folders(paths: Iterable[str | os.PathLike]) -> Iterator[None]:
    """Hold an exclusive lock in each folder of ``paths`` for the block (created if needed), so two farm
    jobs never write the same folder at once; the temporaries of ``paths`` are removed on the way out."""
    paths = [Path(p) for p in paths]
    folders = sorted({p.parent.resolve() for p in paths})
    with ExitStack() as stack:
        for folder in folders:
            folder.mkdir(parents=True, exist_ok=True)
            lock = stack.enter_context(open(folder / LOCK_NAME, "a"))
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise InputError(f"{folder}: another farm job is writing to this folder") from None
        remove_temporaries(paths)  # left by an earlier job whose worker was killed mid-write
        try:
            yield
        finally:
            remove_temporaries(paths)


def remove_temporaries(paths: Iterable[Path]) -> list[Path]:
    """Delete the hidden temporaries that :func:`subedit.io.atomic.temporary_sibling` names for
    ``paths`` (what a worker killed mid-write leaves); returns those removed."""
    removed = []
    for path in paths:
        # temporary_sibling's form: .STEM.<12 hex>.tmpSUFFIX beside the target.
        form = re.compile(rf"\.{re.escape(path.stem)}\.[0-9a-f]{{12}}\.tmp{re.escape(path.suffix)}")
        for leftover in path.parent.glob(f".{glob_escape(path.stem)}.*.tmp{glob_escape(path.suffix)}"):
            if form.fullmatch(leftover.name):
                leftover.unlink(missing_ok=True)
                removed.append(leftover)
    return removed


def glob_escape(text: str) -> str:
    """``text`` with glob's special characters taken literally."""
    return re.sub(r"([*?\[])", r"[\1]", text)


# ---------------------------------------------------------------------------------- rendering
@dataclass
class RenderPlan:
    """A render job before it runs: every frame's work, those to render and those ``--resume`` skips."""

    job: RenderJob
    work: list[FrameWork]
    todo: list[FrameWork]
    skipped: list[FrameWork]


def plan_render(stage: str | os.PathLike, frames: list[float], outputs: list[list[str]],
                options: RenderOptions, prims: list[str] | None = None, camera: str | None = None,
                settings: str | None = None, display: str | None = None, view: str | None = None,
                half: bool = False, resume: bool = False, compression: str = images.RENDER_COMPRESSION) -> RenderPlan:
    """Key every frame (:mod:`subedit.farm.keys`) and, with ``resume``, skip those whose outputs all carry
    their key. ``outputs[i]`` are frame ``i``'s files; paths are made absolute for the workers."""
    stage_path = os.path.abspath(stage)
    opened, _ = scene.open_render_stage(stage_path, prims, camera, settings)  # what the workers compose
    config = material_io.stage_colour_config(opened)
    described = {**asdict(options), "prims": prims, "camera": camera, "settings": settings, "display": display,
                 "view": view, "half": half, "compression": compression, "color_config": config.describe()}
    stage_keys = keys.stage_keys(opened, described)
    work = [FrameWork(float(f), tuple(os.path.abspath(p) for p in files), stage_keys.frame(float(f)))
            for f, files in zip(frames, outputs, strict=True)]
    done = [resume and all(keys.output_key(p) == w.key for p in w.outputs) for w in work]
    skipped = [w for w, d in zip(work, done, strict=True) if d]
    todo = [w for w, d in zip(work, done, strict=True) if not d]
    job = RenderJob(stage=stage_path, options=options, stage_key=stage_keys.stage,
                    prims=tuple(prims) if prims else None, camera=camera, settings=settings, display=display,
                    view=view, half=half, compression=compression, sequence=len(todo) > 1)
    return RenderPlan(job, work, todo, skipped)


def frame_text(frame: float) -> str:
    """A frame as the user writes it, exactly: ``101``, ``101.25``; ``default`` for the default time code."""
    if math.isnan(frame):
        return "default"
    return f"{frame:.9f}".rstrip("0").rstrip(".")  # frames are rounded to 9 decimals (usd.frames)


def _frame_id(item) -> str:
    """A frame as a dictionary key: NaN (the default time code) is not equal to itself."""
    return repr(float(item.frame))


@dataclass
class RenderReport:
    """A finished render job: rendered, skipped and failed frames, per-frame results, workers used."""

    rendered: list[FrameResult]
    skipped: list[float]
    failed: list[tuple[float, str]]
    retries: int
    seconds: float

    def workers(self) -> dict[str, list[float]]:
        """Each worker's address and the frames it rendered."""
        out: dict[str, list[float]] = {}
        for r in self.rendered:
            out.setdefault(r.worker, []).append(r.frame)
        return out


def run_render(client, plan: RenderPlan, chunk: int = 1, retries: int = 2, gpu: bool = False,
               progress: Callable[[int, int], None] | None = None) -> RenderReport:
    """Render ``plan.todo`` on ``client``, ``chunk`` frames a task; GPU tasks ask for the resource ``GPU=1``.

    The caller holds :func:`locked_folders` of the outputs around the client's whole life, so that a
    local cluster's workers are gone before the temporaries they may have left are removed."""
    start = time.perf_counter()
    token = job_token()
    stem = Path(plan.job.stage).name
    chunks = [(f"render-{stem}-{frame_text(c[0].frame)}-{frame_text(c[-1].frame)}-{token}", c)
              for c in chunked(plan.todo, chunk)]
    outcome = run_tasks(client, render_chunk, plan.job, chunks, _frame_id, retries, {"GPU": 1} if gpu else None,
                        progress)
    order = {_frame_id(w): i for i, w in enumerate(plan.work)}
    frames = {_frame_id(w): w.frame for w in plan.work}
    rendered = sorted((r for f, r in outcome.results.items() if f not in outcome.failed),
                      key=lambda r: order[_frame_id(r)])
    failed = [(frames[f], error) for f, error in sorted(outcome.failed.items(), key=lambda item: order[item[0]])]
    return RenderReport(rendered, [w.frame for w in plan.skipped], failed, outcome.retries,
                        time.perf_counter() - start)
