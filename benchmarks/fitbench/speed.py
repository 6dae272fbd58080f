"""Speed against accuracy: fit time and error against segments; error and residual against
iterations and time for plain CG, block-Jacobi PCG and the scipy lsqr baseline; PCG's speed-up at
equal error; the effective memory bandwidth of a PCG iteration."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from subedit import capture, fit
from subedit.fit import reference, solver
from subedit.model import stencil

from .common import (
    TINY_TOL,
    Capture,
    Context,
    analytic_truth,
    as_phat,
    average_error,
    bandwidth,
    bandwidth_figures,
    crop,
    fit_tensor_timed,
    generate,
    log,
    normal_residual,
    normal_system,
    print_bandwidth,
    simulate,
)
from .report import print_table, pyplot, save_figure

ITERATION_CAPS = (1, 2, 4, 8, 16, 32, 64, 128)
SEGMENT_SWEEP = (4, 8, 12, 16, 24, 32)


@dataclass
class SweepPoint:
    """One solver stopped at one iteration cap."""

    solver: str
    cap: int
    iterations: int
    seconds: float
    error: float
    residual: float


def timed_system(tensor: stencil.StencilTensor, segments: int, lam: float, device: str
                 ) -> tuple[solver.NormalSystem, float]:
    """:func:`normal_system` and the seconds it took to build (uploads and the preconditioner's factors)."""
    start = time.perf_counter()
    system = normal_system(tensor, segments, lam, device)
    system.factor[0].numpy()  # wait for the device
    return system, time.perf_counter() - start


def sweep_warp(system: solver.NormalSystem, build_seconds: float, tensor: stencil.StencilTensor,
               caps: Sequence[int], precondition: bool) -> list[SweepPoint]:
    """CG (plain or block-Jacobi) from the local estimate, stopped at each cap.

    The system is built once; its set-up (``build_seconds`` plus the local-homogeneous estimate)
    is added to each solve's time, so each point is the time to solution from the tensor.
    """
    name = "PCG (block-Jacobi)" if precondition else "CG"
    start = time.perf_counter()
    x0 = system.local_estimate()
    x0.numpy()  # wait for the device
    setup = build_seconds + time.perf_counter() - start
    points = []
    for cap in caps:
        out = solver.solve(system, x0=x0, tol=TINY_TOL, max_iters=cap, precondition=precondition)
        phat = as_phat(out.x, tensor.width, tensor.height)
        points.append(SweepPoint(name, cap, out.iterations, setup + out.seconds,
                                 average_error(system, phat, tensor.valid), out.residual))
    return points


def sweep_lsqr(system: solver.NormalSystem, tensor: stencil.StencilTensor, caps: Sequence[int],
               lam: float) -> list[SweepPoint]:
    """scipy lsqr (:func:`subedit.fit.reference.solve_reference`) from zero, stopped at each cap per channel.

    Its time includes assembling the sparse matrix and the normal-equation set-up of the y arrays.
    """
    y = system.y.numpy()
    omega = system.omega.numpy()
    points = []
    for cap in caps:
        x, seconds, iterations = reference.solve_reference(y, omega, system.stencil, tensor.width, tensor.height,
                                                           lam, system.ridge, tol=TINY_TOL, iter_lim=cap)
        phat = as_phat(x, tensor.width, tensor.height)
        points.append(SweepPoint("scipy lsqr", cap, iterations, seconds, average_error(system, phat, tensor.valid),
                                 normal_residual(system, x.astype(np.float32))))
    return points


def time_to_reach(points: Sequence[SweepPoint], target: float, metric: str = "error") -> float | None:
    """Seconds of the first cap whose ``metric`` reaches ``target``, interpolated log-log from the cap before."""
    previous = None
    for p in points:
        value = getattr(p, metric)
        if value <= target:
            before = None if previous is None else getattr(previous, metric)
            if before is None or before <= value:
                return p.seconds
            t = np.log(before / target) / np.log(before / value)
            return float(np.exp(np.log(previous.seconds) + t * np.log(p.seconds / previous.seconds)))
        previous = p
    return None


def speedups(times: dict[str, float | None]) -> dict:
    """PCG's speed-up over lsqr and over plain CG from the times each needs."""
    pcg = times["PCG (block-Jacobi)"]
    ratio = lambda other: other / pcg if pcg and other else None  # noqa: E731
    return {"seconds": times, "speedup_pcg_over_lsqr": ratio(times["scipy lsqr"]),
            "speedup_pcg_over_cg": ratio(times["CG"])}


def equal_error_speedup(sweeps: dict[str, list[SweepPoint]]) -> dict:
    """Time each solver needs to reach the error lsqr reaches at its largest cap (or within 1 % of converged).

    Also at equal residual: the normal-equation residual lsqr reaches at its largest cap.
    """
    converged = min(p.error for points in sweeps.values() for p in points)
    lsqr_final = sweeps["scipy lsqr"][-1]
    target = max(lsqr_final.error, 1.01 * converged)
    error = speedups({name: time_to_reach(points, target) for name, points in sweeps.items()})
    residual = speedups({name: time_to_reach(points, lsqr_final.residual, "residual")
                         for name, points in sweeps.items()})
    return {"target_error": target, "lsqr_error_at_largest_cap": lsqr_final.error, "converged_error": converged,
            **error, "target_residual": lsqr_final.residual, "equal_residual": residual}


def print_speedup(label: str, target: float, figures: dict) -> None:
    """One line of times to a target and PCG's speed-ups."""
    times = ", ".join(f"{k} {'not reached' if v is None else f'{v:.3f} s'}" for k, v in figures["seconds"].items())
    over = [f"{figures[key]:.2f}x vs {name}" for key, name in (("speedup_pcg_over_lsqr", "scipy lsqr"),
                                                               ("speedup_pcg_over_cg", "plain CG")) if figures[key]]
    print(f"    {label} {target:.5g}: {times}" + (f"; PCG speed-up {', '.join(over)}" if over else ""))


def segment_sweep(tensor: stencil.StencilTensor, segments: Sequence[int], device: str) -> list[dict]:
    """Fit time and error for each number of segments."""
    rows = []
    for n in segments:
        log(f"fit with n = {n}")
        result, post = fit_tensor_timed(tensor, fit.FitOptions(segments=n, device=device))
        rows.append({"segments": n, "iterations": result.iterations, "solve_seconds": result.seconds,
                     "setup_seconds": result.setup_seconds, "prep_seconds": result.prep_seconds,
                     "post_seconds": post, "converged": result.converged, "error": result.error,
                     "model_error": result.model_error, "result": result})
    return rows


def speed_chart(path: Path, segment_rows: list[dict], sweeps: dict[str, list[SweepPoint]], target: float,
                title: str) -> Path:
    """Two panels: solve time against segments (error on a twin axis); error against time per solver (log-log)."""
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.8))
    n = [r["segments"] for r in segment_rows]
    left.plot(n, [r["solve_seconds"] for r in segment_rows], "o-", color="tab:blue", label="solve (set-up + PCG)")
    left.plot(n, [r["solve_seconds"] - r["setup_seconds"] for r in segment_rows], "o:", color="tab:cyan",
              label="PCG iterations only")
    left.set_xlabel("segments n")
    left.set_ylabel("solve time (s)", color="tab:blue")
    twin = left.twinx()
    twin.plot(n, [r["error"][1] for r in segment_rows], "s--", color="tab:red", label="stored material")
    twin.plot(n, [r["model_error"][1] for r in segment_rows], "^:", color="tab:orange", label="fitted profiles")
    twin.set_ylabel("average relative error", color="tab:red")
    handles = left.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    twin.legend(handles, [h.get_label() for h in handles], loc="upper center")
    left.set_title("fit time and error against segments")
    solver_curves(right, sweeps, "error")
    right.axhline(target, color="grey", lw=0.8, ls="--", label="equal-error target")
    right.set_ylabel("average relative error (fitted profiles)")
    right.set_title("error against time (labels: iteration cap)")
    right.legend()
    fig.suptitle(title)
    return save_figure(fig, path)


def solver_curves(ax, sweeps: dict[str, list[SweepPoint]], metric: str) -> None:
    """``metric`` against time to solution for each solver, log-log, PCG's and lsqr's points labelled by cap."""
    for (name, points), style in zip(sweeps.items(), ("o-", "s-", "^-"), strict=True):
        ax.plot([p.seconds for p in points], [getattr(p, metric) for p in points], style, label=name)
        if name != "CG":
            for p in points[::2]:
                ax.annotate(str(p.cap), (p.seconds, getattr(p, metric)), fontsize=7, textcoords="offset points",
                            xytext=(3, 3 if name == "scipy lsqr" else -9))
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import NullFormatter

    ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels of a short log axis overlap
    ax.set_xlabel("time to solution (s)")


def residual_chart(path: Path, sweeps: dict[str, list[SweepPoint]], title: str) -> Path:
    """Normal-equation residual against time for each solver (log-log)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    solver_curves(ax, sweeps, "residual")
    ax.set_ylabel("relative residual ||b - N x|| / ||b||")
    ax.set_title("residual against time (labels: iteration cap)")
    ax.legend()
    fig.suptitle(title)
    return save_figure(fig, path)


def speed_capture(ctx: Context, material: str, scale: float, photons: int, in_model: bool) -> Capture:
    """The speed benchmark's capture: Monte Carlo, or in-model from the analytic truth with shot noise."""
    if not in_model:
        return simulate(ctx, material, scale, photons)
    noise = capture.NoiseModel(photons=photons) if photons else None
    return generate(ctx, analytic_truth(material, scale, ctx.seed), f"{material}-in-model", noise, ctx.seed)


def print_segment_table(cap: Capture, photons: int, rows: list[dict], device_name: str) -> None:
    """Table (a): fit time and error against segments."""
    print_table(f"(a) fit time and error against segments: {cap.name} {cap.width}x{cap.height} ({cap.source}, "
                f"{photons} photons), {device_name}",
                ("n", "iters", "solve s", "(setup s)", "prep s", "post s", "converged", "error min/avg/max",
                 "model min/avg/max"),
                [[r["segments"], r["iterations"], r["solve_seconds"], r["setup_seconds"], r["prep_seconds"],
                  r["post_seconds"], r["converged"], r["error"], r["model_error"]] for r in rows])


def solver_sweeps(tensor: stencil.StencilTensor, caps: Sequence[int], lam: float, device: str
                  ) -> dict[str, list[SweepPoint]]:
    """Plain CG, block-Jacobi PCG and scipy lsqr on one tensor (n = 24), stopped at each iteration cap."""
    system, build_seconds = timed_system(tensor, 24, lam, device)
    sweeps = {"CG": sweep_warp(system, build_seconds, tensor, caps, precondition=False),
              "PCG (block-Jacobi)": sweep_warp(system, build_seconds, tensor, caps, precondition=True)}
    log("scipy lsqr sweep")
    sweeps["scipy lsqr"] = sweep_lsqr(system, tensor, caps, lam)
    return sweeps


def print_sweep_table(sweeps: dict[str, list[SweepPoint]], lam: float, size: str, cropped: str) -> None:
    """Table (b): error and residual against the iteration cap for each solver."""
    print_table(f"(b) error against iteration cap (n = 24, lambda = {lam:g}, tol {TINY_TOL:g} so the cap binds) on "
                f"{size}{cropped}",
                ("solver", "cap", "iterations", "time s", "avg error", "rel. residual"),
                [[p.solver, p.cap, p.iterations, p.seconds, p.error, p.residual]
                 for points in sweeps.values() for p in points],
                ["time = time to solution from the tensor: set-up (CG/PCG: upload, preconditioner, local "
                 "estimate; lsqr: sparse assembly) + iterations.",
                 "CG and PCG start at the local-homogeneous estimate, lsqr at zero (its API has no start); "
                 "lsqr's iterations are summed over the 3 channels.",
                 "avg error: model error of the raw solution (no tail extrapolation or filling); rel. residual: "
                 "max_c ||b - N x|| / ||b|| of the normal equations."])


def marginal_bandwidth(points: Sequence[SweepPoint], tensor: stencil.StencilTensor) -> dict | None:
    """Bandwidth from the time between PCG's two largest caps (no solve start-up in it), or None."""
    if len(points) < 2 or points[-1].iterations <= points[-2].iterations:
        return None
    extra = points[-1].iterations - points[-2].iterations
    return bandwidth_figures(tensor.num_points, tensor.num_offsets, 24, extra,
                             (points[-1].seconds - points[-2].seconds) / extra)


def run_speed(ctx: Context, material: str, scale: float, photons: int, in_model: bool, lsqr_scale: float,
              caps: Sequence[int], segments: Sequence[int], lam: float = 0.01) -> dict:
    """Speed against accuracy on one capture; charts ``speed_accuracy.png`` and ``speed_residual.png``."""
    cap = speed_capture(ctx, material, scale, photons, in_model)
    tensor = capture.ingest(cap.folder)
    segment_rows = segment_sweep(tensor, segments, ctx.device)
    print_segment_table(cap, photons, segment_rows, ctx.device_name)
    full = next((r["result"] for r in segment_rows if r["segments"] == 24), segment_rows[-1]["result"])
    bw = bandwidth(full, full.phat.shape[-1] - 1)
    print_bandwidth(f"{cap.name} {cap.width}x{cap.height}", bw, ctx.device_name)

    small = crop(ctx, cap, lsqr_scale)
    small_tensor = tensor if small is cap else capture.ingest(small.folder)
    del tensor
    size = f"{small.width}x{small.height}"
    log(f"solver sweeps on {small.name} {size}, caps {list(caps)}")
    sweeps = solver_sweeps(small_tensor, caps, lam, ctx.device)
    cropped = "" if small is cap else f" -- cropped to {size} by --lsqr-scale {lsqr_scale:g} to keep lsqr feasible"
    print_sweep_table(sweeps, lam, size, cropped)
    bw["marginal"] = marginal_bandwidth(sweeps["PCG (block-Jacobi)"], small_tensor)
    if bw["marginal"]:
        print_bandwidth(f"marginal, between the two largest PCG caps on {size}", bw["marginal"], ctx.device_name)
    speedup = equal_error_speedup(sweeps)
    print(f"\n(c) time to equal accuracy (lsqr at cap {caps[-1]}: error {speedup['lsqr_error_at_largest_cap']:.5f}; "
          f"best of all solvers {speedup['converged_error']:.5f}, target = the larger of lsqr's and best + 1 %)")
    print_speedup("equal error", speedup["target_error"], speedup)
    print_speedup("equal normal-equation residual", speedup["target_residual"], speedup["equal_residual"])
    title = f"{cap.name} {cap.width}x{cap.height} ({cap.source}), solvers on {size}, {ctx.device_name}"
    speed_chart(ctx.out / "speed_accuracy.png", segment_rows, sweeps, speedup["target_error"], title)
    residual_chart(ctx.out / "speed_residual.png", sweeps, title)
    return {"material": material, "capture": {"source": cap.source, "width": cap.width, "height": cap.height,
                                              "photons": photons},
            "segments": [{k: v for k, v in r.items() if k != "result"} for r in segment_rows],
            "bandwidth": bw, "sweep_size": [small.width, small.height], "lsqr_scale": lsqr_scale,
            "sweeps": {name: [vars(p) for p in points] for name, points in sweeps.items()},
            "equal_error": speedup}


# --------------------------------------------------------------------------- stability
