"""Storage (issue 15): how much of the fit the stored material keeps. In-model captures of the veined wax
with log-normal noise, fitted with their exact forward model (centre samples, log least squares), stored
with each way of taking the shapes (``fit.fitting.SHAPES``): the fitted profiles' error, each stored
material's, their ratio, and what the re-parameterisation costs on the host."""

from __future__ import annotations

import time
from collections.abc import Sequence

from subedit import capture, fit

from .common import PAPER_FIT, Context, analytic_truth, fit_capture, generate
from .report import print_table

#: Noise levels of the in-model captures: the issue's 1 % and the 5 % of tests/test_shot.py.
STORAGE_SIGMAS = (0.01, 0.05)


def storage_point(ctx: Context, material: str, scale: float, sigma: float, segments: int) -> dict:
    """One noisy in-model capture fitted once per shape mode; errors and the host time of the storage."""
    truth = analytic_truth(material, scale, ctx.seed, segments)
    cap = generate(ctx, truth, f"storage-{material}-{sigma:g}", capture.NoiseModel(lognormal_sigma=sigma), ctx.seed)
    row = {"material": material, "width": cap.width, "height": cap.height, "sigma": sigma, "modes": {}}
    for shapes in fit.fitting.SHAPES:
        run = fit_capture(ctx, cap, segments, shapes=shapes, **PAPER_FIT)
        r = run.result
        start = time.perf_counter()
        fit.stored_material(r.phat, cap.max_radius, cap.pixel_pitch, shapes=shapes)
        row["model_error"] = r.model_error
        row["modes"][shapes] = {"error": r.error, "ratio": r.error[1] / r.model_error[1],
                                "store_seconds": time.perf_counter() - start}
    return row


def run_storage(ctx: Context, material: str, scale: float, sigmas: Sequence[float], segments: int) -> dict:
    """Every noise level: print model vs stored error (avg) and the storage time per shape mode."""
    rows = [storage_point(ctx, material, scale, s, segments) for s in sigmas]
    headers = ("capture", "sigma", "model avg", *(f"{m} avg (x model)" for m in fit.fitting.SHAPES),
               *(f"{m} s" for m in fit.fitting.SHAPES))
    table = [[f"{r['material']} {r['width']}x{r['height']}", r["sigma"], r["model_error"][1],
              *(f"{r['modes'][m]['error'][1]:.4g} ({r['modes'][m]['ratio']:.2f}x)" for m in fit.fitting.SHAPES),
              *(r["modes"][m]["store_seconds"] for m in fit.fitting.SHAPES)] for r in rows]
    print_table(f"Storage (issue 15): in-model captures, n = {segments}, on {ctx.device_name}; the goal is "
                f"stored <= 1.1x model; 's' = host time of fit.stored_material", headers, table)
    return {"material": material, "scale": scale, "segments": segments, "rows": rows}
