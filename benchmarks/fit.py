"""Fitting benchmark: our Table 1, speed against accuracy, and where the method fails.

Sub-commands (each prints tables, writes ``NAME.json`` and charts into ``--out``, default
``build/bench``):

* ``table1``: Monte Carlo captures of the library's procedural samples at the paper's Table 1
  sizes (times ``--scale``), fitted: solve, ingest, post-processing and write times, raw and
  SubEdit sizes, relative errors of the stored material and of the fitted profiles, and the
  Monte Carlo noise floor of the photon count; the paper's own figures alongside.
* ``speed``: on one capture, fit time and error against segments; error against iterations and
  time for plain CG, block-Jacobi PCG and the scipy lsqr baseline; PCG's speed-up at equal error
  (chart ``speed_accuracy.png``); the effective memory bandwidth of one PCG iteration.
* ``stability``: error against log-normal noise and against missing pairs, with and without the
  regulariser, on in-model captures; error maps of the blocking-wall and jade samples
  (``stability.png``, ``error_blocking_wall.png``, ``error_jade.png``).
* ``all``: everything at the given scale.

Examples (the defaults, scale 1.0 and 4000 photons, are sized for a GPU)::

    python benchmarks/fit.py table1 --materials yellow-wax,two-material --scale 0.25 --photons 500
    python benchmarks/fit.py speed --scale 0.3
    python benchmarks/fit.py all --device cuda

Timings use ``time.perf_counter``; Warp kernels are compiled and loaded by a tiny warm-up fit
and simulation before anything is timed. Nothing here imports USD (GPU nodes have no usd-core);
matplotlib is imported only when a chart is drawn, with the Agg backend.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

# Benchmark the working tree, not whatever copy of the package the virtualenv last installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from scipy.ndimage import distance_transform_edt  # noqa: E402
from subedit import capture, fit  # noqa: E402
from subedit.fit import reference as reference  # noqa: E402
from subedit.fit import solver  # noqa: E402
from subedit.io import textures  # noqa: E402
from subedit.model import (
    analytic,  # noqa: E402
    stencil,
)
from subedit.model.material import SubEditMaterial  # noqa: E402
from subedit.simulate import montecarlo, volumes  # noqa: E402

MB = 1e6
#: H100 SXM HBM3 peak memory bandwidth, bytes/s (the GPU the full-size runs are meant for).
H100_PEAK_BANDWIDTH = 3.35e12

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

ITERATION_CAPS = (1, 2, 4, 8, 16, 32, 64, 128)
SEGMENT_SWEEP = (4, 8, 12, 16, 24, 32)
NOISE_SIGMAS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2)
MISSING_FRACTIONS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9)
STABILITY_LAMBDAS = (0.01, 0.0, 0.1)
#: Variants of the missing-pairs sweep: (lambda, whether each point's pair with itself, r = 0, is spared).
MISSING_VARIANTS = ((0.01, False), (0.0, False), (0.01, True))
#: Log-normal noise of the capture the missing-pairs sweep thins out.
MISSING_SIGMA = 0.02
#: Tolerance small enough that an iteration cap, not convergence, stops the solvers.
TINY_TOL = 1e-12


# --------------------------------------------------------------------------- run context


@dataclass
class Context:
    """What every sub-command shares: device, output folder, seed, scratch folder and caches."""

    device: str
    out: Path
    seed: int
    work: Path
    keep: bool = False                             # keep scratch captures (--work given)
    device_name: str = ""
    captures: dict = field(default_factory=dict)   # (material, w, h, photons, seed) -> Capture
    fits: dict = field(default_factory=dict)       # (capture folder, segments, lam) -> FitRun

    def folder(self, name: str) -> Path:
        """A fresh scratch path ``name`` under the work folder."""
        path = self.work / name
        if path.exists():
            shutil.rmtree(path)
        return path


@dataclass
class Capture:
    """A capture folder on disk and how it was made."""

    name: str
    folder: Path
    width: int
    height: int
    pixel_pitch: float
    max_radius: float
    photons: int | None          # per beam and channel (Monte Carlo or shot noise); None: noise-free
    simulate_seconds: float = 0.0
    volume: volumes.Volume | None = None
    source: str = "montecarlo"


@dataclass
class FitRun:
    """A capture ingested and fitted, with the benchmark's timings and figures."""

    capture: Capture
    result: fit.FitResult
    ingest_seconds: float
    post_seconds: float          # tails, filling, re-parameterisation and error evaluation
    write_seconds: float         # the three EXR textures and the error map
    raw_bytes: int
    subedit_bytes: int
    noise_floor: float | None


def log(message: str) -> None:
    """A progress line (stdout, flushed, so long GPU runs show where they are)."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def scaled_size(entry: volumes.LibraryEntry, scale: float) -> tuple[int, int]:
    """The library entry's default (paper) size times ``scale``, at least 4 x 4 pixels."""
    return tuple(max(4, int(round(s * scale))) for s in entry.size)


def warn_if_small(name: str, width: int, height: int, pitch: float, max_radius: float) -> None:
    """Say so when a sample is narrower than ``2 rs``: its far knots then rest on a few pairs each."""
    if min(width, height) * pitch < 2 * max_radius:
        log(f"note: {name} {width}x{height} is {min(width, height) * pitch:.1f} mm across, less than 2 rs = "
            f"{2 * max_radius:g} mm; its profiles' far knots rest on few pairs, so errors are not representative "
            "of the full-size sample")


def warm_up(device: str) -> str:
    """Compile and load every Warp kernel the benchmark times with a tiny fit and simulation; the device's name."""
    dev = solver.resolve_device(device)
    tiny = analytic.blended_material(np.zeros((6, 6)), analytic.YELLOW_WAX, analytic.BLUE_WAX,
                                     max_radius=1.0, pixel_pitch=0.25, segments=4)
    fit.fit_tensor(capture.exact_stencil(tiny), fit.FitOptions(segments=4, device=device))
    fit.fit_tensor(capture.exact_stencil(tiny), fit.FitOptions(segments=4, device=device, precondition=False))
    volume = volumes.library_entry("homogeneous").volume(2, 2)
    montecarlo.SlabSimulator(volume, 0.3, 2, 2, 1.0, device=device).trace(
        np.zeros((1, 2), np.int32), np.zeros(1, np.int32), 1, 16, seed=1)
    return getattr(dev, "name", str(dev))


# --------------------------------------------------------------------------- captures and fits


def simulate(ctx: Context, name: str, scale: float, photons: int) -> Capture:
    """Monte Carlo capture of library material ``name`` at its default size times ``scale`` (cached)."""
    entry = volumes.library_entry(name)
    width, height = scaled_size(entry, scale)
    key = (name, width, height, photons, ctx.seed)
    if key not in ctx.captures:
        folder = ctx.folder(f"{name}-{width}x{height}-{photons}.capture")
        volume = entry.volume(width, height)
        log(f"simulate {name} {width}x{height}, {photons} photons per beam and channel")
        warn_if_small(name, width, height, entry.pitch, entry.max_radius)
        stats = montecarlo.simulate_capture(volume, folder, width, height, entry.pitch, entry.max_radius, photons,
                                            seed=ctx.seed, device=ctx.device, provenance={"material": name})
        ctx.captures[key] = Capture(name, folder, width, height, entry.pitch, entry.max_radius, photons,
                                    stats.seconds, volume)
    return ctx.captures[key]


def analytic_truth(name: str, scale: float, seed: int, segments: int = 24) -> SubEditMaterial:
    """In-model ground truth at library material ``name``'s geometry: dipole yellow wax with blue-wax veins.

    Like :func:`subedit.analytic.demo_material`, but at the material's (scaled) size, pitch and
    maximum radius, so in-model and Monte Carlo runs share the stencil.
    """
    entry = volumes.library_entry(name)
    width, height = scaled_size(entry, scale)
    weight = analytic.marble_pattern(height, width, seed=seed)
    warn_if_small(f"in-model {name}", width, height, entry.pitch, entry.max_radius)
    return analytic.blended_material(weight, analytic.YELLOW_WAX, analytic.BLUE_WAX, max_radius=entry.max_radius,
                                     pixel_pitch=entry.pitch, segments=segments)


def generate(ctx: Context, truth: SubEditMaterial, label: str, noise: capture.NoiseModel | None,
             seed: int) -> Capture:
    """In-model capture of ``truth`` (:func:`subedit.capture.generate_capture`) with an optional noise model."""
    folder = ctx.folder(f"{label}.capture")
    start = time.perf_counter()
    capture.generate_capture(truth, folder, noise=noise, seed=seed)
    photons = None if noise is None or noise.photons is None else int(noise.photons)
    return Capture(label, folder, truth.width, truth.height, truth.pixel_pitch, truth.max_radius, photons,
                   time.perf_counter() - start, source="in-model")


def crop(ctx: Context, source: Capture, fraction: float) -> Capture:
    """The centred ``fraction`` (per axis) of a capture, by :func:`subedit.capture.crop_capture`."""
    if fraction >= 1.0:
        return source
    w, h = (max(4, int(round(s * fraction))) for s in (source.width, source.height))
    x0, y0 = (source.width - w) // 2, (source.height - h) // 2
    folder = ctx.folder(f"{source.folder.stem}-crop{w}x{h}.capture")
    capture.crop_capture(source.folder, folder, x0, y0, x0 + w, y0 + h)
    return Capture(f"{source.name} (crop {w}x{h})", folder, w, h, source.pixel_pitch, source.max_radius,
                   source.photons, source=source.source)


def subedit_bytes(width: int, height: int, segments: int) -> int:
    """Albedo, range and shape textures in float32: ``W H 3 (2 + n + 1) 4`` bytes."""
    return width * height * 3 * (2 + segments + 1) * 4


def write_material(material: SubEditMaterial, error_map: np.ndarray, folder: Path) -> float:
    """Write the material's EXR textures and error map (as ``subedit fit`` does, without USD); seconds."""
    start = time.perf_counter()
    textures.write_rgb(folder / "albedo.exr", material.albedo)
    textures.write_rgb(folder / "range.exr", material.range)
    textures.write_shape(folder / "shape.exr", material.shape, material.max_radius)
    textures.write_exr(folder / "fitError.exr", error_map[..., None], ["Y"])
    return time.perf_counter() - start


def noise_floor(tensor: stencil.StencilTensor, photons: int, chunk: int = 1024) -> float:
    """Average over points of the analog Monte Carlo noise floor of the error metric.

    A pixel counting ``Rd h^2 N`` photons has variance ``Rd / (N h^2)``, so the expected error of
    a perfect fit at entry point ``i`` is ``e_i = sqrt(sum_p Rd_p / (N h^2)) / ||Rd||`` over its valid
    pairs and channels (the measured ``Rd`` stands in for the true one).
    """
    h2 = tensor.pixel_pitch_mm ** 2
    floors = []
    for start in range(0, tensor.num_points, chunk):
        rd = np.where(tensor.valid[start:start + chunk], tensor.rd[start:start + chunk], 0.0).astype(np.float64)
        total, power = rd.sum(axis=(1, 2)), (rd * rd).sum(axis=(1, 2))
        ok = power > 0
        floors.append(np.sqrt(total[ok] / (photons * h2)) / np.sqrt(power[ok]))
    return float(np.concatenate(floors).mean())


def fit_tensor_timed(tensor: stencil.StencilTensor, options: fit.FitOptions) -> tuple[fit.FitResult, float]:
    """:func:`subedit.fit.fit_tensor` and the seconds it spent after the solve (post-processing).

    ``fit_tensor`` times its host preparation (``prep_seconds``) and the solve (``seconds``: device
    set-up plus PCG); the rest of its wall time is tails, filling, re-parameterisation and errors.
    """
    start = time.perf_counter()
    result = fit.fit_tensor(tensor, options)
    return result, time.perf_counter() - start - result.prep_seconds - result.seconds


def fit_capture(ctx: Context, cap: Capture, segments: int = 24, lam: float = 0.01) -> FitRun:
    """Ingest and fit ``cap`` on the context's device, write the textures; time each step (cached)."""
    key = (str(cap.folder), segments, lam)
    if key in ctx.fits:
        return ctx.fits[key]
    log(f"ingest and fit {cap.name} {cap.width}x{cap.height} (n = {segments}, lambda = {lam:g})")
    start = time.perf_counter()
    tensor = capture.ingest(cap.folder)
    ingest_seconds = time.perf_counter() - start
    result, post = fit_tensor_timed(tensor, fit.FitOptions(segments=segments, lam=lam, device=ctx.device))
    written = write_material(result.material, result.error_map, ctx.folder(f"{cap.folder.stem}-n{segments}.fit"))
    floor = noise_floor(tensor, cap.photons) if cap.photons else None
    run = FitRun(cap, result, ingest_seconds, post, written, int(tensor.rd.nbytes),
                 subedit_bytes(cap.width, cap.height, segments), floor)
    ctx.fits[key] = run
    return run


# --------------------------------------------------------------------------- solver-level helpers


def normal_system(tensor: stencil.StencilTensor, segments: int = 24, lam: float = 0.01,
                  device: str = "cpu") -> solver.NormalSystem:
    """The fit's normal equations for ``tensor`` with uniform weights, set up as :func:`subedit.fit.fit_tensor` does."""
    valid = tensor.valid
    y = np.where(valid, 2.0 * np.log(np.where(valid, tensor.rd, 1.0)), 0.0).astype(np.float32)
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, tensor.max_radius_mm, segments)
    return solver.NormalSystem(y, fit.pair_weights(tensor, "uniform"), stencil, tensor.width, tensor.height, lam,
                               device)


def as_phat(x: np.ndarray, width: int, height: int) -> np.ndarray:
    """Solver unknowns ``(m, n + 1, 3)`` as log profiles ``(H, W, 3, n + 1)``."""
    return np.asarray(x, np.float32).reshape(height, width, x.shape[1], 3).transpose(0, 1, 3, 2)


def average_error(system: solver.NormalSystem, phat: np.ndarray, valid: np.ndarray) -> float:
    """Average relative Rd error (the Table 1 metric) of log profiles against ``system``'s measurements."""
    return fit.fit_errors(system, phat, valid)[1][1]


def normal_residual(system: solver.NormalSystem, x: np.ndarray) -> float:
    """``max_c ||b - N x|| / ||b||`` of the normal equations, the quantity CG's tolerance tests."""
    dev = system.device
    xa = solver.wp.array(np.ascontiguousarray(x, np.float32), dtype=solver.wp.vec3, device=dev)
    b, ax = system.zeros(), system.zeros()
    system.rhs(b)
    system.apply(xa, ax)
    b_host = b.numpy().astype(np.float64)
    r = b_host - ax.numpy()
    return float(np.max(np.linalg.norm(r.reshape(-1, 3), axis=0) / np.linalg.norm(b_host.reshape(-1, 3), axis=0)))


def iteration_bytes(points: int, stencil: int, segments: int) -> int:
    """Estimated bytes one PCG iteration moves to and from memory (each array counted once per kernel).

    With ``P = m K 12`` (a vec3 float32 array over the pairs) and ``X = m (n + 1) 12`` (one over the
    unknowns):

    * forward ``apply_pairs``: reads omega (P) and gathers x (X, cache-resident), writes pairs (P);
    * ``gather_normal``: reads the pairs twice, as entry and as exit (2 P), reads x for the
      regulariser (X) and writes the product (X);
    * block-Jacobi ``solve_bands``: reads the three factor bands (3 X) and r (X), writes z and
      reads it back in the back substitution (2 X);
    * three dot products (p.q, r.z, r.r for the convergence test): 6 X;
    * ``cg_step`` reads x, r, p, q and writes x, r (6 X); ``cg_direction`` reads p, z, writes p (3 X).

    Total ``4 P + 25 X`` (index arrays of size K and the float64 partial sums are negligible).
    """
    pairs, unknowns = points * stencil * 12, points * (segments + 1) * 12
    return 4 * pairs + 25 * unknowns


def bandwidth(result: fit.FitResult, segments: int) -> dict:
    """Effective memory bandwidth of one PCG iteration of a fit: estimated bytes / seconds per iteration.

    Seconds per iteration are the PCG time (``seconds - setup_seconds``) over the iterations, so
    they also carry the solve's start (right-hand side, first residual: about two iterations' traffic)
    and each iteration's host read of the residual; the bandwidth is a lower bound.
    """
    per_iteration = (result.seconds - result.setup_seconds) / max(result.iterations, 1)
    return bandwidth_figures(result.points, result.stencil, segments, result.iterations, per_iteration)


def bandwidth_figures(points: int, stencil: int, segments: int, iterations: int, per_iteration: float) -> dict:
    """Bytes per iteration (:func:`iteration_bytes`), seconds per iteration and their ratio."""
    moved = iteration_bytes(points, stencil, segments)
    return {"points": points, "stencil": stencil, "iterations": iterations, "seconds_per_iteration": per_iteration,
            "bytes_per_iteration": moved,
            "bandwidth_bytes_per_second": moved / per_iteration if per_iteration > 0 else float("nan"),
            "h100_peak_bytes_per_second": H100_PEAK_BANDWIDTH}


def print_bandwidth(label: str, figures: dict, device_name: str) -> None:
    """One paragraph on the effective bandwidth of a PCG iteration."""
    bw = figures["bandwidth_bytes_per_second"]
    print(f"\nPCG memory traffic ({label}: m = {figures['points']}, K = {figures['stencil']}): "
          f"~{figures['bytes_per_iteration'] / 1e9:.3f} GB per iteration (estimate 4 mK 12 + 25 m (n+1) 12 bytes), "
          f"{figures['seconds_per_iteration'] * 1e3:.2f} ms per iteration on {device_name} -> "
          f"{bw / 1e9:.2f} GB/s effective ({100 * bw / H100_PEAK_BANDWIDTH:.2f} % of the H100's ~3.35 TB/s peak)")


# --------------------------------------------------------------------------- output


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence], notes: Sequence[str] = ()) -> None:
    """A plain fixed-width table with a title and optional notes below."""
    cells = [[str(h) for h in headers]] + [[format_cell(v) for v in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    line = "  ".join("-" * w for w in widths)
    print(f"\n{title}")
    for j, row in enumerate(cells):
        aligned = (c.rjust(w) if j and i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True)))
        print("  ".join(aligned))
        if j == 0:
            print(line)
    for note in notes:
        print(f"  {note}")


def format_cell(value) -> str:
    """Cells: floats to 4 significant digits, triples as a/b/c, None as '-'."""
    if value is None:
        return "-"
    if isinstance(value, (float, np.floating)):
        return f"{value:.4g}"
    if isinstance(value, tuple):
        return "/".join(f"{v:.3f}" for v in value)
    return str(value)


def to_json(value):
    """JSON-ready copies of numpy scalars, arrays, tuples and paths."""
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def save_json(ctx: Context, name: str, figures: dict) -> Path:
    """Write ``figures`` with the machine's description to ``OUT/name.json``."""
    path = ctx.out / f"{name}.json"
    record = {"benchmark": name, "device": ctx.device, "device_name": ctx.device_name, "host": platform.node(),
              "python": platform.python_version(), "seed": ctx.seed, **figures}
    path.write_text(json.dumps(to_json(record), indent=2))
    print(f"\nwrote {path}")
    return path


def pyplot():
    """matplotlib's pyplot on the Agg backend, imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> Path:
    """Save and close a figure; print where it went."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    pyplot().close(fig)
    print(f"wrote {path}")
    return path


def error_map_figure(path: Path, error_map: np.ndarray, title: str,
                     decorate: Callable | None = None) -> Path:
    """An error map as an image with a colour bar (unmeasured points, -1, left blank)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 5))
    shown = np.ma.masked_less(error_map, 0.0)
    image = ax.imshow(shown, cmap="magma", interpolation="nearest")
    fig.colorbar(image, ax=ax, label="relative error e_i")
    ax.set_title(title)
    ax.set_xlabel("x (pixels)")
    ax.set_ylabel("y (pixels)")
    if decorate:
        decorate(ax)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- table1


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


def table1_record(run: FitRun) -> dict:
    """JSON record of one material."""
    r = run.result
    return {"material": run.capture.name, "width": run.capture.width, "height": run.capture.height,
            "photons": run.capture.photons, "simulate_seconds": run.capture.simulate_seconds,
            "ingest_seconds": run.ingest_seconds, "solve_seconds": r.seconds, "setup_seconds": r.setup_seconds,
            "post_seconds": run.post_seconds, "write_seconds": run.write_seconds, "raw_mb": run.raw_bytes / MB,
            "subedit_mb": run.subedit_bytes / MB, "noise_floor": run.noise_floor, **r.summary()}


def run_table1(ctx: Context, materials: Sequence[str], scale: float, photons: int, segments: int) -> dict:
    """Simulate and fit every material; print our Table 1 next to the paper's."""
    runs = [fit_capture(ctx, simulate(ctx, name, scale, photons), segments) for name in materials]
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
             f"raw MB: the stencil tensor's rd array (float32 m K 3); SubEdit MB: W H 3 (2 + n + 1) 4 bytes "
             f"(n = {segments}); MB = 1e6 bytes."]
    for title, members in groups:
        if members:
            print_table(f"Table 1 (ours), {title}, scale {scale:g}", TABLE1_HEADERS,
                        [table1_row(r) for r in members])
    for note in notes:
        print(f"  {note}")
    paper_rows = [[name, size, err, t] for name, (size, err, t) in PAPER_TABLE1.items()]
    print_table("Table 1 of the paper (Song et al. 2009), for reference", ("material", "resolution",
                "error min/avg/max", "fit time"), paper_rows)
    largest = max(runs, key=lambda r: r.result.points * r.result.stencil)
    figures = bandwidth(largest.result, segments)
    print_bandwidth(f"{largest.capture.name} {largest.capture.width}x{largest.capture.height}", figures,
                    ctx.device_name)
    return {"scale": scale, "photons": photons, "segments": segments, "materials": [table1_record(r) for r in runs],
            "paper": {k: {"resolution": v[0], "error": v[1], "fit_time": v[2]} for k, v in PAPER_TABLE1.items()},
            "bandwidth": {"material": largest.capture.name, **figures}}


# --------------------------------------------------------------------------- speed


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
    """scipy lsqr (:func:`subedit.solver_reference.solve_reference`) from zero, stopped at each cap per channel.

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


def finite_material(material: SubEditMaterial) -> bool:
    """Whether every texture of a material is finite."""
    return all(np.all(np.isfinite(a)) for a in (material.albedo, material.range, material.shape))


def truth_errors(result: fit.FitResult, exact_system: solver.NormalSystem, exact: stencil.StencilTensor
                 ) -> tuple[float, float]:
    """Average error of the fitted profiles and of the stored material against the noise-free, complete truth."""
    return (average_error(exact_system, result.phat, exact.valid),
            average_error(exact_system, result.material.log_profiles(), exact.valid))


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


def number_list(text: str) -> list[float]:
    """Comma-separated numbers."""
    return [float(v) for v in text.split(",") if v.strip()]


def int_list(text: str) -> list[int]:
    """Comma-separated integers."""
    return [int(v) for v in text.split(",") if v.strip()]


def name_list(text: str) -> list[str]:
    """Comma-separated library material names, checked."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    for name in names:
        volumes.library_entry(name)
    return names


def add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cpu", help="Warp device: cpu or cuda (default cpu)")
    parser.add_argument("--out", type=Path, default=Path("build/bench"), help="output folder (default build/bench)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--scale", type=float, default=1.0, help="sample size as a fraction of the default (1.0)")
    parser.add_argument("--photons", type=int, default=4000, help="Monte Carlo photons per beam and channel (4000)")
    parser.add_argument("--segments", type=int, default=24, help="profile segments n (default 24)")
    parser.add_argument("--work", type=Path, help="keep the captures and fitted textures in this folder "
                        "(default: a temporary folder, removed at exit)")


def add_table1(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--materials", type=name_list, default=list(PAPER_MATERIALS + SYNTHETIC_MATERIALS),
                        help="comma-separated library materials (default: the five paper samples, then "
                        "two-material and blocking-wall)")


def add_material(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--material", default="yellow-wax", type=lambda s: name_list(s)[0],
                        help="library material (default yellow-wax)")


def add_speed(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--in-model", action="store_true", help="generate the capture in-model from an analytic "
                        "material (shot noise of --photons; 0: noise-free) instead of simulating it")
    parser.add_argument("--lsqr-scale", type=float, default=0.5,
                        help="run the solver sweeps (CG, PCG, lsqr) on the centred crop of this fraction per axis "
                        "(default 0.5; 1: the whole capture)")
    parser.add_argument("--caps", type=int_list, default=list(ITERATION_CAPS), help="iteration caps (1,2,...,128)")
    parser.add_argument("--segment-list", type=int_list, default=list(SEGMENT_SWEEP),
                        help="segments of sweep (a) (4,8,12,16,24,32)")


def add_stability(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sigmas", type=number_list, default=list(NOISE_SIGMAS),
                        help="log-normal noise levels (0,0.01,0.02,0.05,0.1,0.2)")
    parser.add_argument("--fractions", type=number_list, default=list(MISSING_FRACTIONS),
                        help="fractions of missing pairs (0,0.1,0.3,0.5,0.7,0.9)")
    parser.add_argument("--missing-sigma", type=float, default=MISSING_SIGMA,
                        help=f"log-normal noise of the missing-pairs sweep's capture (default {MISSING_SIGMA:g})")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    commands = {"table1": (add_table1,), "speed": (add_material, add_speed), "stability": (add_material, add_stability),
                "all": (add_table1, add_material, add_speed, add_stability)}
    for name, adders in commands.items():
        p = sub.add_parser(name, help=f"the {name} benchmark" if name != "all" else "every benchmark")
        add_common(p)
        for add in adders:
            add(p)
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.work or Path(tempfile.mkdtemp(prefix="subedit-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    ctx = Context(args.device, args.out, args.seed, work, keep=args.work is not None)
    try:
        ctx.device_name = warm_up(args.device)
        print(f"device: {args.device} ({ctx.device_name}), host {platform.node()}, seed {args.seed}, "
              f"scale {args.scale:g}")
        if args.command in ("table1", "all"):
            save_json(ctx, "table1", run_table1(ctx, args.materials, args.scale, args.photons, args.segments))
        if args.command in ("speed", "all"):
            save_json(ctx, "speed", run_speed(ctx, args.material, args.scale, args.photons, args.in_model,
                                              args.lsqr_scale, args.caps, args.segment_list))
        if args.command in ("stability", "all"):
            save_json(ctx, "stability", run_stability(ctx, args.material, args.scale, args.photons, args.segments,
                                                      args.sigmas, args.fractions, args.missing_sigma))
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
