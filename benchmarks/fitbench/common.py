"""What every part of the fitting benchmark shares: the run context, captures, timed fits and
solver-level helpers (the normal system, errors, residuals, the memory traffic of a PCG iteration)."""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from subedit import capture, fit
from subedit.fit import solver
from subedit.io import textures
from subedit.model import analytic, stencil
from subedit.model.material import SubEditMaterial
from subedit.simulate import montecarlo, volumes

MB = 1e6
#: H100 SXM HBM3 peak memory bandwidth, bytes/s (the GPU the full-size runs are meant for).
H100_PEAK_BANDWIDTH = 3.35e12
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
    albedo_ratio: float | None = None    # fitted albedo / captured energy, beams with whole windows


def albedo_against_energy(tensor: stencil.StencilTensor, result: fit.FitResult) -> float | None:
    """Mean over beams whose window lies inside the sample of (albedo / energy the capture holds within rs).

    The energy of beam ``i`` is ``sum_k Rd(i, i + d_k) h^2`` over its window, the albedo the fitted
    material's at that texel, averaged over channels; None when no window lies wholly inside.
    """
    reach = int(np.floor(tensor.max_radius_mm / tensor.pixel_pitch_mm * (1 + 1e-9)))
    xy = tensor.point_xy()
    inside = (xy >= reach).all(axis=1) & (xy[:, 0] < tensor.width - reach) & (xy[:, 1] < tensor.height - reach)
    rows = np.flatnonzero(inside & tensor.captured)
    if rows.size == 0:
        return None
    energy = np.where(tensor.valid[rows], tensor.rd[rows], 0.0).sum(axis=1) * tensor.pixel_pitch_mm ** 2
    albedo = result.material.albedo.reshape(-1, 3)[rows]
    return float((albedo / np.maximum(energy, 1e-30)).mean())


@contextmanager
def run_context(args, prefix: str) -> Iterator[Context]:
    """The :class:`Context` of a run from its parsed ``add_common`` arguments: ``--out`` created, the
    scratch folder ``--work`` (kept) or a temporary one (removed at the end)."""
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.work or Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    try:
        yield Context(args.device, args.out, args.seed, work, keep=args.work is not None)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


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

    Like :func:`subedit.model.analytic.demo_material`, but at the material's (scaled) size, pitch and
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
    """Albedo, range and shape textures in float32: ``W H 3 (2 + m + 1) 4`` bytes (``m`` the shape's segments)."""
    return width * height * 3 * (2 + segments + 1) * 4


def write_material(material: SubEditMaterial, error_map: np.ndarray, folder: Path) -> float:
    """Write the material's EXR textures and error map (as ``subedit fit`` does, without USD); seconds."""
    start = time.perf_counter()
    textures.write_rgb(folder / "albedo.exr", material.albedo)
    textures.write_rgb(folder / "range.exr", material.range)
    textures.write_shape(folder / "shape.exr", material.shape, material.max_radius, segments=material.segments)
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


#: The fit as it was before issue 15 (the paper's): Rd at pixel centres, log least squares over positive pairs.
PAPER_FIT = {"forward": "centre", "weights": "uniform"}


def fit_capture(ctx: Context, cap: Capture, segments: int = 24, lam: float = 0.01, **options) -> FitRun:
    """Ingest and fit ``cap`` on the context's device, write the textures; time each step (cached).

    ``options`` are further :class:`subedit.fit.FitOptions` fields (e.g. :data:`PAPER_FIT`).
    """
    key = (str(cap.folder), segments, lam, tuple(sorted(options.items())))
    if key in ctx.fits:
        return ctx.fits[key]
    log(f"ingest and fit {cap.name} {cap.width}x{cap.height} (n = {segments}, lambda = {lam:g}, "
        f"{options or 'defaults'})")
    start = time.perf_counter()
    tensor = capture.ingest(cap.folder)
    ingest_seconds = time.perf_counter() - start
    result, post = fit_tensor_timed(tensor, fit.FitOptions(segments=segments, lam=lam, device=ctx.device, **options))
    written = write_material(result.material, result.error_map, ctx.folder(f"{cap.folder.stem}-n{segments}.fit"))
    floor = noise_floor(tensor, cap.photons) if cap.photons else None
    run = FitRun(cap, result, ingest_seconds, post, written, int(tensor.rd.nbytes),
                 subedit_bytes(cap.width, cap.height, result.material.shape_segments), floor,
                 albedo_against_energy(tensor, result))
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


