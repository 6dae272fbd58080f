"""Storage (issue 15): how much of the fit the stored material keeps. In-model captures of the veined wax
with log-normal noise, fitted with their exact forward model (centre samples, log least squares), stored
with each way of taking the shapes (``fit.fitting.SHAPES``) on the fit's own n + 1 knots, and projected
onto m = 2n and 4n and onto the m the fit chooses (the default, ``FitOptions.shape_refinement = 0``): the
fitted profiles' error, each stored material's, their ratio, and what the re-parameterisation costs on
the host."""

from __future__ import annotations

import time
from collections.abc import Sequence

from subedit import capture, fit

from .common import PAPER_FIT, Context, analytic_truth, fit_capture, generate
from .report import print_table

#: Noise levels of the in-model captures: the issue's 1 % and the 5 % of tests/test_shot.py.
STORAGE_SIGMAS = (0.01, 0.05)


#: Shape segments per fit segment of the refinement columns (1 is every mode's own column).
REFINEMENTS = (2, 4)


def _stored(run, cap, shapes: str) -> dict:
    """A fit's stored error, its ratio to the model error and the host time to store it again at its m."""
    r = run.result
    start = time.perf_counter()
    fit.stored_material(r.phat, cap.max_radius, cap.pixel_pitch, shapes=shapes,
                        shape_segments=r.material.shape_segments)
    return {"error": r.error, "ratio": r.error[1] / r.model_error[1], "shape_segments": r.material.shape_segments,
            "store_seconds": time.perf_counter() - start}


def storage_point(ctx: Context, material: str, scale: float, sigma: float, segments: int) -> dict:
    """One noisy in-model capture fitted once per shape mode and refinement; errors and the storage's host time."""
    truth = analytic_truth(material, scale, ctx.seed, segments)
    cap = generate(ctx, truth, f"storage-{material}-{sigma:g}", capture.NoiseModel(lognormal_sigma=sigma), ctx.seed)
    row = {"material": material, "width": cap.width, "height": cap.height, "sigma": sigma, "modes": {},
           "refinements": {}}
    for shapes in fit.fitting.SHAPES:
        run = fit_capture(ctx, cap, segments, shapes=shapes, shape_refinement=1, **PAPER_FIT)
        row["model_error"] = run.result.model_error
        row["modes"][shapes] = _stored(run, cap, shapes)
    for factor in REFINEMENTS:
        row["refinements"][factor] = _stored(fit_capture(ctx, cap, segments, shape_refinement=factor, **PAPER_FIT),
                                             cap, "projected")
    row["chosen"] = _stored(fit_capture(ctx, cap, segments, **PAPER_FIT), cap, "projected")
    return row


def run_storage(ctx: Context, material: str, scale: float, sigmas: Sequence[float], segments: int) -> dict:
    """Every noise level: print model vs stored error (avg) and the storage time per shape mode."""
    rows = [storage_point(ctx, material, scale, s, segments) for s in sigmas]

    def cell(stored: dict) -> str:
        return f"{stored['error'][1]:.4g} ({stored['ratio']:.2f}x)"

    headers = ("capture", "sigma", "model avg", *(f"{m} on n avg (x model)" for m in fit.fitting.SHAPES),
               *(f"projected on {f}n" for f in REFINEMENTS), "default (m chosen)",
               *(f"{m} s" for m in fit.fitting.SHAPES), *(f"{f}n s" for f in REFINEMENTS))
    table = [[f"{r['material']} {r['width']}x{r['height']}", r["sigma"], r["model_error"][1],
              *(cell(r["modes"][m]) for m in fit.fitting.SHAPES), *(cell(r["refinements"][f]) for f in REFINEMENTS),
              f"{cell(r['chosen'])}, m = {r['chosen']['shape_segments']}",
              *(r["modes"][m]["store_seconds"] for m in fit.fitting.SHAPES),
              *(r["refinements"][f]["store_seconds"] for f in REFINEMENTS)] for r in rows]
    print_table(f"Storage (issue 15): in-model captures, n = {segments}, on {ctx.device_name}; the goal is "
                f"stored <= 1.1x model; 's' = host time of fit.stored_material at that m", headers, table)
    return {"material": material, "scale": scale, "segments": segments, "rows": rows}
