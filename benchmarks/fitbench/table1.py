"""Our Table 1: Monte Carlo captures of the library's procedural samples at the paper's sizes,
fitted, with times, sizes, errors and the Monte Carlo noise floor, next to the paper's figures."""

from __future__ import annotations

from collections.abc import Sequence

from .common import MB, PAPER_FIT, Context, FitRun, bandwidth, fit_capture, print_bandwidth, simulate
from .report import print_table

PAPER_MATERIALS = ("yellow-wax", "blue-wax", "artificial-stone", "chessboard", "jade")
SYNTHETIC_MATERIALS = ("two-material", "blocking-wall")

#: The paper's Table 1: resolution, (min, avg, max) relative error, fit time where it gives one.
PAPER_TABLE1 = {
    "yellow-wax": ("110x110", (0.004, 0.023, 0.075), "6 min"),
    "blue-wax": ("88x232", (0.004, 0.031, 0.095), "-"),
    "artificial-stone": ("108x108", (0.003, 0.029, 0.098), "-"),
    "chessboard": ("222x222", (0.009, 0.067, 0.169), "-"),
    "jade": ("260x260", (0.008, 0.062, 0.158), "34 min"),
}


def table1_row(run: FitRun) -> list:
    """One material's row of our Table 1."""
    r = run.result
    paper = PAPER_TABLE1.get(run.capture.name)
    return [run.capture.name, f"{run.capture.width}x{run.capture.height}", r.stencil, r.iterations,
            r.seconds, r.setup_seconds, run.ingest_seconds, r.prep_seconds, run.post_seconds, run.write_seconds,
            run.raw_bytes / MB, run.subedit_bytes / MB, r.error, r.model_error, run.noise_floor,
            paper[1] if paper else None, r.filled]


TABLE1_HEADERS = ("material", "size", "K", "iters", "solve s", "(setup s)", "ingest s", "prep s", "post s", "write s",
                  "raw MB", "SubEdit MB", "error min/avg/max", "model min/avg/max", "MC floor",
                  "paper min/avg/max", "filled")


def accuracy_row(before: FitRun, after: FitRun) -> list:
    """Issue 15's before/after: model vs stored error and albedo against the captured energy."""
    return [after.capture.name, before.result.model_error[1], before.result.error[1], before.albedo_ratio,
            after.result.model_error[1], after.result.error[1], after.albedo_ratio,
            after.result.error[1] / after.result.model_error[1], after.noise_floor]


ACCURACY_HEADERS = ("material", "before model avg", "before stored avg", "before albedo/energy", "after model avg",
                    "after stored avg", "after albedo/energy", "after stored/model", "MC floor")


def storage_row(sampled: FitRun, projected: FitRun) -> list:
    """Issue 15's storage before/after on one fit: the fitted profiles' error, then the stored material's
    with shapes sampled on the fit's n + 1 knots (before issue 15), projected onto them (before the shape
    knots were chosen: the default fit's first try, ``shape_errors[n]``) and the default (projected onto
    the m chosen), with their ratios to the model error."""
    r = projected.result
    model, n = r.model_error, r.material.segments
    on_n = r.shape_errors.get(n, float("nan"))
    return [projected.capture.name, model, sampled.result.error, on_n, r.error, r.material.shape_segments,
            sampled.result.error[1] / model[1], on_n / model[1], r.error[1] / model[1], projected.noise_floor]


STORAGE_HEADERS = ("material", "model min/avg/max", "stored sampled on n (before)", "projected on n avg",
                   "stored default (after)", "m chosen", "sampled/model", "projected on n/model", "after/model",
                   "MC floor")


def table1_record(run: FitRun) -> dict:
    """JSON record of one material."""
    r = run.result
    return {"albedo_over_energy": run.albedo_ratio,
            "material": run.capture.name, "width": run.capture.width, "height": run.capture.height,
            "photons": run.capture.photons, "simulate_seconds": run.capture.simulate_seconds,
            "ingest_seconds": run.ingest_seconds, "solve_seconds": r.seconds, "setup_seconds": r.setup_seconds,
            "post_seconds": run.post_seconds, "write_seconds": run.write_seconds, "raw_mb": run.raw_bytes / MB,
            "subedit_mb": run.subedit_bytes / MB, "noise_floor": run.noise_floor, **r.summary()}


def run_table1(ctx: Context, materials: Sequence[str], scale: float, photons: int, segments: int) -> dict:
    """Simulate and fit every material; print our Table 1 next to the paper's."""
    captures = [simulate(ctx, name, scale, photons) for name in materials]
    runs = [fit_capture(ctx, cap, segments) for cap in captures]
    paper_runs = [fit_capture(ctx, cap, segments, **PAPER_FIT) for cap in captures]
    sampled_runs = [fit_capture(ctx, cap, segments, shapes="sampled", shape_refinement=1) for cap in captures]
    groups = [("paper samples (procedural stand-ins)", [r for r in runs if r.capture.name not in SYNTHETIC_MATERIALS]),
              ("synthetic experiments (paper section 4.3, Figure 5)",
               [r for r in runs if r.capture.name in SYNTHETIC_MATERIALS])]
    notes = [f"Our captures are Monte Carlo simulations ({photons} photons per beam and channel) of procedural "
             "stand-ins for the paper's samples, not measurements;",
             "errors therefore include the MC noise floor of that photon count ('MC floor': e_i = "
             "sqrt(sum_p Rd_p / (N h^2)) / ||Rd||, averaged over points).",
             "error = FitResult.error (the stored, re-parameterised material); model = FitResult.model_error "
             "(fitted log profiles, before re-parameterisation).",
             f"solve = device set-up (upload, factor, initial estimate) + PCG on {ctx.device_name}; prep = host "
             "logs, weights and stencil tables;",
             "post = tails, filling, re-parameterisation and error evaluation; write = EXR textures + error map.",
             f"raw MB: the stencil tensor's rd array (float32 m K 3); SubEdit MB: W H 3 (2 + m + 1) 4 bytes "
             f"(m the stored shape's segments, n = {segments} or a multiple); MB = 1e6 bytes."]
    for title, members in groups:
        if members:
            print_table(f"Table 1 (ours), {title}, scale {scale:g}", TABLE1_HEADERS,
                        [table1_row(r) for r in members])
    for note in notes:
        print(f"  {note}")
    print_table(f"Fit accuracy (issue 15), {photons} photons per beam: before = centre samples and log least "
                f"squares (the paper's fit); after = the defaults", ACCURACY_HEADERS,
                [accuracy_row(b, a) for b, a in zip(paper_runs, runs, strict=True)])
    print_table(f"Storage (issue 15), {photons} photons per beam, the default fit: shapes sampled at the fit's "
                f"n + 1 knots (before), projected onto them, and projected onto the m + 1 chosen (m = n, 2n or "
                f"4n, the default; docs/design.md section 2.8)", STORAGE_HEADERS,
                [storage_row(s, p) for s, p in zip(sampled_runs, runs, strict=True)])
    paper_rows = [[name, size, err, t] for name, (size, err, t) in PAPER_TABLE1.items()]
    print_table("Table 1 of the paper (Song et al. 2009), for reference", ("material", "resolution",
                "error min/avg/max", "fit time"), paper_rows)
    largest = max(runs, key=lambda r: r.result.points * r.result.stencil)
    figures = bandwidth(largest.result, segments)
    print_bandwidth(f"{largest.capture.name} {largest.capture.width}x{largest.capture.height}", figures,
                    ctx.device_name)
    return {"scale": scale, "photons": photons, "segments": segments, "materials": [table1_record(r) for r in runs],
            "before": [table1_record(r) for r in paper_runs],
            "sampled_shapes": [table1_record(r) for r in sampled_runs],
            "paper": {k: {"resolution": v[0], "error": v[1], "fit_time": v[2]} for k, v in PAPER_TABLE1.items()},
            "bandwidth": {"material": largest.capture.name, **figures}}

