"""Segments chosen by tolerance: the fewest profile segments that fit as well as the paper's 24
(docs/design.md section 2.9).

:func:`choose_segments` fits the tensor at the reference ``n = 24``, then at fewer segments in
increasing order, and keeps the smallest ``n`` whose average relative error (of the stored material,
section 2.7) is within ``tolerance`` of the reference's: ``e_n <= (1 + T) e_24``. Each fit goes
through the fit's public entry point, :func:`subedit.fit.fitting.fit_tensor`, with the caller's
options but ``segments``; textures shrink with ``n`` (the shape has ``3 (n + 1)`` channels).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

from .. import capture
from ..errors import OptionError
from ..model.stencil import StencilTensor
from .fitting import FitOptions, FitResult, fit_tensor

#: The paper's segment count: the reference every candidate is measured against.
REFERENCE_SEGMENTS = 24
#: Fewer segments tried, in increasing order (the first within tolerance is kept).
CANDIDATES = (4, 6, 8, 12, 16)
#: Default tolerance: 5 % relative to the reference's average error.
DEFAULT_TOLERANCE = 0.05


def texture_bytes(width: int, height: int, segments: int) -> int:
    """Bytes of a material's albedo, range and shape textures in float32: ``W H 3 (2 + m + 1) 4`` for a shape
    of ``m`` = ``segments`` segments (the fit's n or a multiple, docs/design.md section 2.8)."""
    return width * height * 3 * (2 + segments + 1) * 4


@dataclass(frozen=True)
class SegmentTrial:
    """One fit of the search: its segments, average errors, time and texture size."""

    segments: int
    error: float          # average relative error of the stored material (section 2.7)
    model_error: float    # of the fitted log profiles
    seconds: float        # the whole fit_tensor call
    texture_bytes: int
    shape_segments: int = 0  # of the stored shape (0: = segments)

    def as_dict(self) -> dict:
        """JSON-ready form."""
        return {"segments": self.segments, "error": self.error, "model_error": self.model_error,
                "seconds": self.seconds, "texture_bytes": self.texture_bytes,
                "shape_segments": self.shape_segments or self.segments}


@dataclass(frozen=True)
class SegmentChoice:
    """The kept fit and how it was chosen."""

    result: FitResult
    segments: int
    tolerance: float
    reference: SegmentTrial
    trials: list[SegmentTrial]   # every fit made, the reference first

    @property
    def limit(self) -> float:
        """The largest average error accepted: ``(1 + T) e_24``."""
        return (1.0 + self.tolerance) * self.reference.error

    def record(self) -> dict:
        """What the material layer records (its ``customData``: dictionaries of numbers, one per n tried)."""
        return {"segments": self.segments, "tolerance": self.tolerance,
                "referenceSegments": self.reference.segments, "errorLimit": self.limit,
                "tried": {f"n{t.segments}": {"error": t.error, "modelError": t.model_error, "seconds": t.seconds}
                          for t in self.trials}}

    def summary(self) -> dict:
        """The ``subedit fit --segments auto --json`` fields."""
        return {"segments": self.segments, "tolerance": self.tolerance, "reference_segments": self.reference.segments,
                "error_limit": self.limit, "segments_tried": [t.as_dict() for t in self.trials]}


def _trial(tensor: StencilTensor, options: FitOptions, segments: int,
           progress: Callable[[int, float], None] | None) -> tuple[FitResult, SegmentTrial]:
    start = time.perf_counter()
    result = fit_tensor(tensor, replace(options, segments=segments), progress)
    seconds = time.perf_counter() - start
    m = result.material.shape_segments
    return result, SegmentTrial(segments, result.error[1], result.model_error[1], seconds,
                                texture_bytes(tensor.width, tensor.height, m), m)


def choose_segments(tensor: StencilTensor, options: FitOptions | None = None,
                    tolerance: float = DEFAULT_TOLERANCE, candidates: Sequence[int] = CANDIDATES,
                    reference: int = REFERENCE_SEGMENTS, exhaustive: bool = False,
                    progress: Callable[[int, float], None] | None = None) -> SegmentChoice:
    """Fit at ``reference`` and at the ``candidates`` below it; keep the smallest within ``tolerance``.

    ``exhaustive`` fits every candidate (for benchmarks) instead of stopping at the first that passes;
    the choice is the same.
    """
    options = options or FitOptions()
    if not tolerance >= 0.0:
        raise OptionError("tolerance", tolerance, "must be >= 0")
    fewer = sorted({int(n) for n in candidates if 2 <= int(n) < reference})
    best, ref_trial = _trial(tensor, options, reference, progress)
    trials, chosen, segments = [ref_trial], best, reference
    limit = (1.0 + tolerance) * ref_trial.error
    for n in fewer:
        result, trial = _trial(tensor, options, n, progress)
        trials.append(trial)
        if trial.error <= limit and segments == reference:
            chosen, segments = result, n
            if not exhaustive:
                break
    return SegmentChoice(result=chosen, segments=segments, tolerance=tolerance, reference=ref_trial, trials=trials)


def fit_capture_auto(folder, options: FitOptions | None = None, tolerance: float = DEFAULT_TOLERANCE,
                     ingest_progress: Callable[[int, int], None] | None = None,
                     progress: Callable[[int, float], None] | None = None) -> tuple[SegmentChoice, float]:
    """Ingest a capture folder once and :func:`choose_segments`; returns the choice and the ingest time."""
    start = time.perf_counter()
    tensor = capture.ingest(folder, progress=ingest_progress)
    ingest_seconds = time.perf_counter() - start
    return choose_segments(tensor, options, tolerance, progress=progress), ingest_seconds
