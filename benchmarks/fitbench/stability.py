"""Stability of the fit: error against log-normal noise and against missing pairs, with and without
the regulariser, on in-model captures; error maps of the known failure cases (blocking wall, jade)."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt
from subedit import capture, fit
from subedit.fit import solver
from subedit.model import stencil
from subedit.model.material import SubEditMaterial
from subedit.simulate import volumes

from .common import Context, FitRun, analytic_truth, average_error, fit_capture, generate, log, normal_system, simulate
from .report import error_map_figure, format_cell, print_table, pyplot, save_figure

NOISE_SIGMAS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2)
MISSING_FRACTIONS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9)
STABILITY_LAMBDAS = (0.01, 0.0, 0.1)
#: Variants of the missing-pairs sweep: (lambda, whether each point's pair with itself, r = 0, is spared).
MISSING_VARIANTS = ((0.01, False), (0.0, False), (0.01, True))
#: Log-normal noise of the capture the missing-pairs sweep thins out.
MISSING_SIGMA = 0.02


def finite_material(material: SubEditMaterial) -> bool:
    """Whether every texture of a material is finite."""
    return all(np.all(np.isfinite(a)) for a in (material.albedo, material.range, material.shape))


def truth_errors(result: fit.FitResult, exact_system: solver.NormalSystem, exact: stencil.StencilTensor
                 ) -> tuple[float, float]:
    """Average error of the fitted profiles and of the stored material against the noise-free, complete truth."""
    return (average_error(exact_system, result.phat, exact.valid),
            average_error(exact_system, result.material.log_profiles(result.material.segments), exact.valid))


def noisy_tensor(ctx: Context, truth: SubEditMaterial, sigma: float) -> stencil.StencilTensor:
    """The ingested in-model capture of ``truth`` with log-normal noise ``sigma`` (seeded by sigma)."""
    noise = capture.NoiseModel(lognormal_sigma=sigma) if sigma > 0 else None
    cap = generate(ctx, truth, f"noise-{sigma:g}", noise, ctx.seed + 100 + int(round(sigma * 1000)))
    tensor = capture.ingest(cap.folder)
    if not ctx.keep:
        shutil.rmtree(cap.folder)  # full-size in-model captures are hundreds of MB each
    return tensor


def noise_sweep(ctx: Context, truth: SubEditMaterial, exact_system, exact, sigmas: Sequence[float],
                lambdas: Sequence[float], segments: int) -> list[dict]:
    """Fit in-model captures with log-normal noise of each sigma and each lambda; also the noisy tensors' floors."""
    rows = []
    for sigma in sigmas:
        tensor = noisy_tensor(ctx, truth, sigma)
        floor = average_error(normal_system(tensor, segments, 0.01, ctx.device), truth.log_profiles(), tensor.valid)
        for lam in lambdas:
            log(f"noise sigma {sigma:g}, lambda {lam:g}")
            result = fit.fit_tensor(tensor, fit.FitOptions(segments=segments, lam=lam, device=ctx.device))
            model_truth, stored_truth = truth_errors(result, exact_system, exact)
            rows.append({"sigma": sigma, "lambda": lam, "floor": floor, "model_error": result.model_error[1],
                         "error": result.error[1], "model_to_truth": model_truth, "stored_to_truth": stored_truth,
                         "iterations": result.iterations, "converged": result.converged,
                         "finite": finite_material(result.material), "filled": result.filled})
    return rows


def drop_pairs(tensor: stencil.StencilTensor, fraction: float, seed: int, spare_self: bool = False
               ) -> stencil.StencilTensor:
    """A copy of ``tensor`` with a seeded random ``fraction`` of its (point, offset) pairs invalid in every channel.

    ``spare_self`` keeps every point's zero-offset pair (same random draws otherwise).
    """
    rng = np.random.default_rng([seed, int(round(fraction * 1000))])
    keep = rng.random(tensor.valid.shape[:2]) >= fraction
    if spare_self:
        keep[:, np.flatnonzero((tensor.offsets == 0).all(axis=1))] = True
    return replace(tensor, valid=tensor.valid & keep[..., None])


def variant_label(lam: float, spare_self: bool) -> str:
    """Legend text of a missing-pairs variant."""
    return f"lambda {lam:g}" + (", r = 0 pair kept" if spare_self else "")


def missing_sweep(ctx: Context, tensor: stencil.StencilTensor, exact_system, exact, fractions: Sequence[float],
                  variants: Sequence[tuple[float, bool]], segments: int) -> list[dict]:
    """Fit with a growing fraction of pairs invalidated, per variant (lambda, r = 0 pair spared or not)."""
    rows = []
    for fraction in fractions:
        for lam, spare_self in variants:
            cut = drop_pairs(tensor, fraction, ctx.seed, spare_self)
            label = variant_label(lam, spare_self)
            log(f"missing {fraction:g}, {label}")
            result = fit.fit_tensor(cut, fit.FitOptions(segments=segments, lam=lam, device=ctx.device))
            model_truth, stored_truth = truth_errors(result, exact_system, exact)
            rows.append({"missing": fraction, "variant": label, "lambda": lam, "valid_pairs": int(cut.valid.sum()),
                         "model_error": result.model_error[1], "error": result.error[1],
                         "model_to_truth": model_truth, "stored_to_truth": stored_truth,
                         "iterations": result.iterations, "converged": result.converged,
                         "finite": finite_material(result.material), "filled": result.filled})
    return rows


def stability_chart(path: Path, noise_rows: list[dict], missing_rows: list[dict], title: str) -> Path:
    """Two panels: error against noise sigma per lambda (floor line); error against missing pairs."""
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.8))
    for lam in sorted({r["lambda"] for r in noise_rows}, reverse=True):
        rows = [r for r in noise_rows if r["lambda"] == lam]
        line, = left.plot([r["sigma"] for r in rows], [r["model_error"] for r in rows], "o-",
                          label=f"lambda {lam:g}: vs measurement")
        left.plot([r["sigma"] for r in rows], [r["model_to_truth"] for r in rows], "x--", color=line.get_color(),
                  label=f"lambda {lam:g}: vs truth")
    floor = [r for r in noise_rows if r["lambda"] == noise_rows[0]["lambda"]]
    left.plot([r["sigma"] for r in floor], [r["floor"] for r in floor], "k-", lw=2, alpha=0.5,
              label="noise floor (truth vs measurement)")
    left.set_xlabel("log-normal noise sigma")
    left.set_ylabel("average relative error (fitted profiles)")
    left.set_yscale("symlog", linthresh=1e-3)
    left.set_title("(a) noise")
    left.legend(fontsize=7)
    for label in dict.fromkeys(r["variant"] for r in missing_rows):
        rows = [r for r in missing_rows if r["variant"] == label]
        line, = right.plot([r["missing"] for r in rows], [r["model_error"] for r in rows], "o-",
                           label=f"{label}: vs kept pairs")
        right.plot([r["missing"] for r in rows], [r["model_to_truth"] for r in rows], "x--",
                   color=line.get_color(), label=f"{label}: vs truth (all pairs)")
    right.set_xlabel("fraction of pairs missing")
    right.set_ylabel("average relative error (fitted profiles)")
    right.set_yscale("log")
    right.set_title("(b) missing pairs")
    right.legend(fontsize=7)
    fig.suptitle(title)
    return save_figure(fig, path)


def wall_figures(run: FitRun) -> dict:
    """Mean error near the blocking wall (|x - W/2| <= 1) and far from it (>= max(3, W/4) columns, off the edges)."""
    errors = run.result.error_map
    width = errors.shape[1]
    distance = np.abs(np.arange(width) - width // 2)
    near = distance <= 1
    far = (distance >= max(3, width // 4)) & (np.arange(width) >= 2) & (np.arange(width) < width - 2)
    measured = errors >= 0
    mean = lambda cols: float(errors[:, cols][measured[:, cols]].mean()) if cols.any() else None  # noqa: E731
    return {"near": mean(near), "far": mean(far), "near_columns": np.flatnonzero(near), "far_columns":
            np.flatnonzero(far)}


def vein_figures(run: FitRun) -> dict:
    """Mean error on texels over a vein at the surface and at least 3 pixels from any (jade)."""
    errors = run.result.error_map
    labels = run.capture.volume.labels
    vein = labels[0] > 0
    distance = distance_transform_edt(~vein)
    measured = errors >= 0
    mean = lambda mask: float(errors[mask & measured].mean()) if (mask & measured).any() else None  # noqa: E731
    return {"near": mean(vein), "far": mean(distance >= 3), "vein_fraction": float(vein.mean())}


def mark_wall(width: int) -> Callable:
    """Draws the blocking wall, half a texel wide in the left half of column W // 2 (image coordinates)."""
    return lambda ax: ax.axvline(width / 2 - 0.25, color="cyan", lw=0.8, ls="--")


def mark_veins(volume: volumes.Volume) -> Callable:
    """Outlines the veins at the sample's surface (labels of the top voxel layer)."""
    return lambda ax: ax.contour(volume.labels[0], levels=[0.5], colors="cyan", linewidths=0.4, alpha=0.6)


def failure_cases(ctx: Context, scale: float, photons: int, segments: int) -> dict:
    """Fit the blocking-wall and jade captures; save their error maps; near/far mean errors."""
    out = {}
    for name, figures, where in (("blocking-wall", wall_figures, "the wall"), ("jade", vein_figures, "a vein")):
        run = fit_capture(ctx, simulate(ctx, name, scale, photons), segments)
        stats = figures(run)
        floor = f", MC floor {run.noise_floor:.4f}" if run.noise_floor else ""
        print(f"  {name} {run.capture.width}x{run.capture.height}: error min/avg/max "
              f"{format_cell(run.result.error)}, model {format_cell(run.result.model_error)}{floor}; mean error "
              f"near {where} {format_cell(stats['near'])}, far from it {format_cell(stats['far'])}")
        png = ctx.out / f"error_{name.replace('-', '_')}.png"
        title = f"{name} {run.capture.width}x{run.capture.height}: relative error (avg {run.result.error[1]:.3f})"
        decorate = mark_wall(run.capture.width) if name == "blocking-wall" else mark_veins(run.capture.volume)
        error_map_figure(png, run.result.error_map, title, decorate)
        out[name] = {**stats, "error": run.result.error, "model_error": run.result.model_error,
                     "noise_floor": run.noise_floor, "png": png}
    return out


def run_stability(ctx: Context, material: str, scale: float, photons: int, segments: int,
                  sigmas: Sequence[float], fractions: Sequence[float], missing_sigma: float) -> dict:
    """Noise, missing pairs and the known failure cases; chart ``stability.png``."""
    truth = analytic_truth(material, scale, ctx.seed, segments)
    exact = capture.exact_stencil(truth)
    exact_system = normal_system(exact, segments, 0.01, ctx.device)
    noise_rows = noise_sweep(ctx, truth, exact_system, exact, sigmas, STABILITY_LAMBDAS, segments)
    cols = ("sigma", "lambda", "floor", "model_error", "error", "model_to_truth", "stored_to_truth", "iterations",
            "converged", "finite", "filled")
    print_table(f"(a) in-model ({material} geometry {truth.width}x{truth.height}, dipole wax marble) with "
                "log-normal noise: average errors", cols, [[r[c] for c in cols] for r in noise_rows],
                ["floor: the truth's own error against the noisy measurement; model_error / error: fitted profiles "
                 "/ stored material against the measurement;",
                 "*_to_truth: against the noise-free complete tensor of the truth."])
    missing_rows = missing_sweep(ctx, noisy_tensor(ctx, truth, missing_sigma), exact_system, exact, fractions,
                                 MISSING_VARIANTS, segments)
    cols = ("missing", "variant", "valid_pairs", "model_error", "error", "model_to_truth", "stored_to_truth",
            "iterations", "converged", "finite", "filled")
    print_table(f"(b) missing pairs (random (point, offset) pairs invalid in all channels; base noise sigma "
                f"{missing_sigma:g})", cols, [[r[c] for c in cols] for r in missing_rows],
                ["model_error / error: against the kept pairs; *_to_truth: against every pair of the noise-free "
                 "truth; finite: every stored texture finite; filled: points filled from neighbours."])
    stability_chart(ctx.out / "stability.png", noise_rows, missing_rows,
                    f"in-model {truth.width}x{truth.height}, n = {segments}, {ctx.device_name}")
    print("\n(c) the failure cases (Monte Carlo captures)")
    failures = failure_cases(ctx, scale, photons, segments)
    return {"material": material, "size": [truth.width, truth.height], "noise": noise_rows,
            "missing_base_sigma": missing_sigma, "missing": missing_rows, "failure_cases": failures}


# --------------------------------------------------------------------------- command line
