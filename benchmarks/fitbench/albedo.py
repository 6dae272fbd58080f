"""Albedo against the energy a capture holds (issue 15): Monte Carlo captures of the issue's homogeneous
slab over pixel pitches and photon counts, each fitted four ways: the paper's fit, the defaults without
the curvature prior (the defaults before it), the defaults, and the defaults with every pixel beyond the
first ring averaged over its area too (``far_nodes``); with the lattice's own term and the fits' CPU time."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from subedit import capture, fit
from subedit.model import profile, stencil
from subedit.simulate import montecarlo, volumes

from .common import PAPER_FIT, Context, albedo_against_energy, log
from .report import print_table, pyplot, save_figure

#: The issue's slab (1/mm, mm) and the sweeps' defaults.
SLAB = volumes.Settings(sigma_s=(2.0,) * 3, sigma_a=(0.02,) * 3, g=0.0, depth=10.0)
PITCHES = (0.1, 0.2, 0.3, 0.4, 0.5)
PHOTON_COUNTS = (1000, 4000, 20000, 200000)
#: The fits of every point: label, FitOptions fields.
FITS = (("paper", PAPER_FIT), ("no prior", {"curvature_prior": None}), ("defaults", {}),
        ("far nodes 4", {"far_nodes": 4}))


def whole_window_rows(tensor: stencil.StencilTensor) -> np.ndarray:
    """Beams whose window lies wholly inside the sample (those :func:`albedo_against_energy` averages)."""
    reach = int(np.floor(tensor.max_radius_mm / tensor.pixel_pitch_mm * (1 + 1e-9)))
    xy = tensor.point_xy()
    inside = (xy >= reach).all(axis=1) & (xy[:, 0] < tensor.width - reach) & (xy[:, 1] < tensor.height - reach)
    return np.flatnonzero(inside & tensor.captured)


def lattice_term(tensor: stencil.StencilTensor, phat: np.ndarray, subsamples: int = 32) -> float:
    """What a perfect fit would show: ``albedo / window energy - 1`` of one profile on the capture's lattice.

    The albedo integrates ``P`` over the disc ``r <= rs``; the capture's energy sums whole pixels whose
    centres lie within ``rs`` (the simulator's tally), a jagged region whose area and rim differ from the
    disc's. For the mean fitted log profile of the whole-window beams (``phat`` ``(H, W, 3, n + 1)``), the
    disc integral against the sum of its pixel means (``subsamples^2`` midpoints each, the last segment
    continued beyond ``rs``), averaged over channels.
    """
    rows = whole_window_rows(tensor)
    mean = phat.reshape(-1, 3, phat.shape[-1])[rows].mean(axis=0)          # (3, n + 1)
    rs, h = tensor.max_radius_mm, tensor.pixel_pitch_mm
    t = (np.arange(subsamples) + 0.5) / subsamples - 0.5
    sx, sy = (a.ravel() for a in np.meshgrid(t, t))
    d = tensor.offsets.astype(np.float64)
    r = np.hypot(d[:, :1] + sx, d[:, 1:] + sy).ravel() * h                 # (K S^2,)
    pixels = profile.eval_profile(mean[:, None, :], r[None, :], rs).sum(axis=1) * h * h / sx.size
    return float((profile.albedo(mean, rs) / pixels).mean() - 1.0)


def albedo_point(ctx: Context, pitch: float, photons: int, max_radius: float, windows: int, segments: int) -> dict:
    """Simulate the slab with ``windows`` x ``windows`` whole beam windows, fit it the :data:`FITS` ways."""
    reach = int(np.floor(max_radius / pitch * (1 + 1e-9)))
    size = 2 * reach + windows
    folder = ctx.folder(f"slab-{pitch:g}-{photons}.capture")
    volume = volumes.library_entry("homogeneous").volume(size, size, pitch, SLAB)
    log(f"simulate the slab {size}x{size} at {pitch:g} mm, {photons} photons per beam and channel")
    montecarlo.simulate_capture(volume, folder, size, size, pitch, max_radius, photons, seed=ctx.seed,
                                device=ctx.device)
    tensor = capture.ingest(folder)
    row = {"pitch": pitch, "photons": photons, "size": size, "seconds": {}, "model_error": {}}
    for label, options in FITS:
        start = time.process_time()
        result = fit.fit_tensor(tensor, fit.FitOptions(segments=segments, device=ctx.device, **options))
        row["seconds"][label] = time.process_time() - start
        row[label] = albedo_against_energy(tensor, result) - 1.0
        row["model_error"][label] = result.model_error[1]
        if label == "defaults":
            row["lattice"] = lattice_term(tensor, result.phat)
    return row


def run_albedo(ctx: Context, pitches: Sequence[float], photon_counts: Sequence[int], photons: int, pitch: float,
               max_radius: float, windows: int, segments: int) -> dict:
    """The two sweeps, printed and charted (albedo error against pitch and against photon count)."""
    by_pitch = [albedo_point(ctx, h, photons, max_radius, windows, segments) for h in pitches]
    by_photons = [albedo_point(ctx, pitch, n, max_radius, windows, segments) for n in photon_counts]
    labels = [label for label, _ in FITS]
    headers = ("pitch mm", "photons", "size", *(f"{label}: albedo/energy - 1" for label in labels), "lattice term",
               "process s defaults / far nodes")
    rows = [[r["pitch"], r["photons"], r["size"], *(r[label] for label in labels), r["lattice"],
             f"{r['seconds']['defaults']:.1f} / {r['seconds']['far nodes 4']:.1f}"] for r in by_pitch + by_photons]
    print_table(f"Albedo against the captured energy (slab sigma_s 2, sigma_a 0.02, rs {max_radius:g} mm), "
                f"on {ctx.device_name}", headers, rows,
                notes=["lattice term: albedo / energy - 1 of the mean fitted profile itself (disc against the "
                       "window's whole pixels), what a perfect fit shows", "process s: CPU time of the fit"])
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    styles = {"paper": "o:", "no prior": "v--", "defaults": "s-", "far nodes 4": "D-"}
    for ax, sweep, key, label in ((axes[0], by_pitch, "pitch", "pixel pitch (mm)"),
                                  (axes[1], by_photons, "photons", "photons per beam and channel")):
        if not sweep:
            continue
        xs = [r[key] for r in sweep]
        for which in labels:
            ax.plot(xs, [100 * r[which] for r in sweep], styles[which], label=which)
        ax.plot(xs, [100 * r["lattice"] for r in sweep], "k.", label="lattice term")
        ax.axhspan(-1.5, 1.5, color="0.9")
        ax.set_xlabel(label)
        ax.set_ylabel("albedo / energy - 1 (%)")
        ax.set_ylim(-15, 15)
        if key == "photons":
            ax.set_xscale("log")
        ax.legend(fontsize=7)
    axes[0].set_title(f"{photons} photons, rs {max_radius:g} mm")
    axes[1].set_title(f"pitch {pitch:g} mm, rs {max_radius:g} mm")
    png = save_figure(fig, ctx.out / "fit_albedo.png")
    return {"by_pitch": by_pitch, "by_photons": by_photons, "max_radius": max_radius, "png": str(png)}
