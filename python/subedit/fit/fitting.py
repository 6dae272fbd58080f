"""Fitting captures into SubEdit materials (docs/design.md sections 2-3, paper section 4.3).

:func:`fit_tensor` takes a stencil tensor (from :func:`subedit.capture.ingest`), sets up the
weighted regularised least squares of the log profiles, solves it with the Warp PCG solver
(:mod:`subedit.fit.solver`), then refines it against the pixel-area forward model and the
noise-aware objective (a few outer Fisher-scoring steps, docs/design.md section 2.8), makes
profile tails beyond the last measured radius decay, interpolates texels without a beam of
their own from the measured ones, fills points the data does not reach from their nearest
measured neighbour, re-parameterises to albedo, range and shape, and measures the relative
error of the fitted profiles and of what is stored, per point (the error map) and over the
measured points (min / avg / max).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.ndimage import distance_transform_edt

from .. import capture
from ..errors import InputError, OptionError
from ..kernels import tiling
from ..model import profile
from ..model.material import SubEditMaterial
from ..model.stencil import PIXEL_NODES, StencilTensor, pixel_quadrature, stencil_offsets, stencil_radii
from . import solver

#: Pair weighting schemes: ``poisson`` (the default) is the noise-aware objective of docs/design.md
#: section 2.8, in which zeros are observations; ``uniform`` is the paper's omega = 1 on ln Rd;
#: ``signal`` weights each pair by its measured Rd (normalised to mean 1). The last two are
#: log-domain least squares over the positive pairs only.
WEIGHTS = ("poisson", "uniform", "signal")
#: Forward models of a capture pixel: ``pixel`` the mean of Rd over the pixel's area (what a camera
#: pixel and the simulator's tally record), ``centre`` Rd at the pixel centre's radius (the paper's,
#: and what :func:`subedit.capture.generate_capture` writes).
FORWARD = ("pixel", "centre")
#: How the stored shape is taken from the fitted log profile (docs/design.md section 2.8,
#: :func:`stored_material`): ``projected`` (the default) the continuous least-squares fit on the shape
#: knots, ``sampled`` the profile sampled there (before issue 15), ``lattice`` the fit at the stencil's radii.
SHAPES = ("projected", "sampled", "lattice")
#: Shape segments per fit segment tried, in this order, when the fit chooses them (``FitOptions.shape_refinement
#: = 0``, docs/design.md section 2.8): the first whose stored error is within STORAGE_TOLERANCE of the fitted
#: profiles' is kept, so noisy captures store on the fit's own ``n + 1`` knots.
SHAPE_REFINEMENTS = (1, 2, 4)
#: The stored material's average error may exceed the fitted profiles' by this fraction (issue 15's 1.1x).
STORAGE_TOLERANCE = 0.1
#: Most shape segments per fit segment a fit accepts (``--shape-refinement``).
MAX_SHAPE_REFINEMENT = 8
#: The pixel-area model covers the pixels within this many pixels of the beam (its own and the eight
#: around it, where the profile curves fastest); farther ones are modelled at their centres.
NEAR_PIXELS = 1.5
#: The noise-aware objective's prior on the profiles' curvature (docs/design.md section 2.8): the standard
#: deviation of the second difference of ln P over one pixel pitch, i.e. of ``h^2 d^2 ln P / dr^2``. One is
#: the curvature of ln(1 / r) one pixel from the beam, the sharpest a diffusion profile has beyond its own
#: pixel; the data overrule it wherever they measure the curvature, and it ties the knots (a fraction of a
#: pixel apart at the default 24 segments) that the pixels cannot resolve.
CURVATURE_PRIOR = 1.0
#: Largest change of a log-profile knot in one outer step (a trust region for Fisher scoring, which from a
#: zero-blind start would overshoot where the tails are wrong; from the window start it rarely binds).
MAX_STEP = 1.0
#: The noise-aware steps start from each point's window means (:func:`window_start`); off, from the log-domain
#: least squares on the positive pairs, as before (the tests compare the two; docs/design.md section 2.8).
WINDOW_START = True
#: Counts (in units of the one-count level f) a knot's window must hold for its own mean to start the steps;
#: a knot with fewer pools its window with the knots around it, one more on each side at a time, until the
#: pooled windows hold them (:func:`window_start`). A mean of N counts has a relative Poisson noise of
#: 1 / sqrt(N): from 4 counts (50 %) the start lies within one trust-region step (a factor e, MAX_STEP) of
#: what its data say, where a lone zero among sparse counts started many factors of e too low and was then
#: walked up a factor e a step, the stored tail's running minimum with it (docs/design.md section 2.8).
WINDOW_COUNTS = 4.0
#: Outer iterations stop once no measured point's albedo changes by more than this (relative), or by more
#: than OUTER_NOISE times the relative Poisson noise of its window's energy, ``1 / sqrt(counts)``, where that
#: is larger (:func:`outer_tolerance`), but for at most a fraction OUTER_STRAGGLERS of the measured albedos,
#: which may change by up to OUTER_STRAGGLER_FACTOR times their tolerance (:func:`outer_converged`;
#: docs/design.md section 2.8).
OUTER_TOL = 1e-3
OUTER_NOISE = 0.1
OUTER_STRAGGLERS = 1e-3
OUTER_STRAGGLER_FACTOR = 4.0
#: Inexact outer steps (docs/design.md section 2.5): each outer step's PCG stops once its residual has
#: fallen by the forcing term eta, at most FORCING_MAX (the first step's), then
#: ``eta = FORCING_GAMMA (||r0_k|| / ||r0_k-1||)^2`` from the steps' starting residuals (the objective's
#: gradient; Eisenstat and Walker 1996, choice 2, with their safeguard), never below ``--tol``.
FORCING_MAX = 0.1
FORCING_GAMMA = 0.9
#: The first solve only starts the outer steps when they follow: solved to this (or ``--tol``, if looser).
START_TOL = 1e-2
#: A warning is given when more than this fraction of the observed pairs sits at the noise floor.
FLOOR_WARNING_FRACTION = 0.5
#: Most profile segments a fit accepts: each point solves 3 (n + 1) unknowns and its shape texture
#: stores as many channels; beyond this the fit runs for hours and the texture outgrows any GPU
#: (the paper uses n = 24; docs/design.md section 6.5, bounded work).
MAX_SEGMENTS = 128


@dataclass(frozen=True, kw_only=True)
class FitOptions:
    """Settings of a fit; the defaults are the paper's (n = 24, lambda = 0.01, omega = 1)."""

    segments: int = 24
    lam: float = 0.01
    curvature_prior: float | None = CURVATURE_PRIOR   # poisson: std of h^2 (ln P)'' (None: lambda alone)
    max_radius: float | None = None   # mm; default: the capture's
    weights: str = "poisson"
    tol: float = 1e-4
    max_iters: int = 200
    device: str = "cpu"
    precondition: bool = True
    min_pairs: int | None = None      # per point and channel; default: segments + 1
    forward: str = "pixel"
    outer_iters: int = 12             # Fisher-scoring / pixel-model steps after the first solve
    ior: float | None = None          # refractive index to store; default: the capture's, else 1
    shapes: str = "projected"         # how the stored shapes are taken from the fit (SHAPES)
    far_nodes: int | None = None      # pixel: area nodes beyond the near pixels (None: their centres)
    shape_refinement: int = 0         # shape segments per segment; 0: the fewest of SHAPE_REFINEMENTS within
                                      # STORAGE_TOLERANCE of the fitted error

    def check(self) -> None:
        """Reject settings that cannot work: :class:`OptionError` names the field and the problem."""
        if self.segments < 2:
            raise OptionError("segments", self.segments, "need at least 2")
        if self.segments > MAX_SEGMENTS:
            raise OptionError("segments", self.segments, f"at most {MAX_SEGMENTS}")
        if not 0 <= self.lam < float("inf"):  # NaN too; an infinite weight leaves no data term (NaN residuals)
            raise OptionError("lam", self.lam, "must be a finite number >= 0")
        if self.curvature_prior is not None and not 0 < self.curvature_prior < float("inf"):
            raise OptionError("curvature_prior", self.curvature_prior, "must be a positive number (or None)")
        if self.max_radius is not None and not 0 < self.max_radius < float("inf"):
            raise OptionError("max_radius", self.max_radius, "must be positive")
        if self.weights not in WEIGHTS:
            raise OptionError("weights", self.weights, f"expected one of {', '.join(WEIGHTS)}")
        if self.forward not in FORWARD:
            raise OptionError("forward", self.forward, f"expected one of {', '.join(FORWARD)}")
        if self.shapes not in SHAPES:
            raise OptionError("shapes", self.shapes, f"expected one of {', '.join(SHAPES)}")
        if self.far_nodes is not None and not 1 <= self.far_nodes <= PIXEL_NODES:
            raise OptionError("far_nodes", self.far_nodes, f"expected 1 to {PIXEL_NODES} (or unset: pixel centres)")
        if self.far_nodes is not None and self.forward != "pixel":
            raise OptionError("far_nodes", self.far_nodes, "applies only to the pixel forward model (forward = pixel)")
        if not (isinstance(self.shape_refinement, int) and 0 <= self.shape_refinement <= MAX_SHAPE_REFINEMENT):
            raise OptionError("shape_refinement", self.shape_refinement,
                              f"expected a whole number from 1 to {MAX_SHAPE_REFINEMENT}, or 0 (auto)")
        if self.outer_iters < 0:
            raise OptionError("outer_iters", self.outer_iters, "must be >= 0")
        if self.ior is not None and not (np.isfinite(self.ior) and self.ior >= 1.0):
            raise OptionError("ior", self.ior, "must be a finite number >= 1 (the sample sits in air)")
        if not 0 < self.tol < 1:
            raise OptionError("tol", self.tol, "must lie in (0, 1)")
        if self.max_iters < 0:
            raise OptionError("max_iters", self.max_iters, "must be >= 0")


@dataclass(frozen=True, kw_only=True)
class FitResult:
    """The fitted material, its error map, and how the fit went."""

    material: SubEditMaterial
    error_map: np.ndarray            # (H, W) relative error per entry point; -1 where unmeasured
    error: tuple[float, float, float]        # of the stored material (what renders), measured points only
    model_error: tuple[float, float, float]  # of the fitted log profiles (the paper's Table 1 metric), same points
    iterations: int
    residual: float
    converged: bool
    seconds: float                   # solve on the device: set-up (upload, factor, initial estimate) + PCG
    setup_seconds: float
    prep_seconds: float              # host: logs, weights, stencil tables (like ingest, not solve)
    filled: int                      # beam points without enough pairs, filled from neighbours
    points: int
    stencil: int
    device: str
    phat: np.ndarray | None = None   # (H, W, 3, n + 1) fitted log profiles, before re-parameterisation
    history: list[float] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    measured: int = 0                # beam points fitted from their own data (the errors' points)
    interpolated: int = 0            # points that were never a beam, interpolated from measured ones
    filled_error: tuple[float, float, float] | None = None  # of the stored material at filled points
    outer_iterations: int = 0        # pixel-model / noise-aware steps after the first solve
    noise_floor: tuple[float, float, float] | None = None   # per channel, 1/mm^2 (section 2.8)
    floor_fraction: float = 0.0      # observed pairs at or below the noise floor
    retarget_seconds: float = 0.0    # outer steps' forward model, targets, weights and factors (device)
    shape_errors: dict[int, float] = field(default_factory=dict)  # average stored error per shape segments tried
    outer_changes: list[float] = field(default_factory=list)  # each outer step's largest relative albedo change

    def summary(self) -> dict:
        """The ``subedit fit --json`` record."""
        lo, avg, hi = self.error
        m_lo, m_avg, m_hi = self.model_error
        return {"error": {"min": lo, "avg": avg, "max": hi},
                "model_error": {"min": m_lo, "avg": m_avg, "max": m_hi}, "iterations": self.iterations,
                "residual": self.residual, "converged": self.converged, "seconds": self.seconds,
                "setup_seconds": self.setup_seconds, "prep_seconds": self.prep_seconds, "device": self.device,
                "points": self.points, "stencil": self.stencil, "filled": self.filled, "measured": self.measured,
                "interpolated": self.interpolated, "outer_iterations": self.outer_iterations,
                "filled_error": None if self.filled_error is None else dict(zip(("min", "avg", "max"),
                                                                                self.filled_error, strict=True)),
                "noise_floor": None if self.noise_floor is None else list(self.noise_floor),
                "floor_fraction": self.floor_fraction, "retarget_seconds": self.retarget_seconds,
                "shape_segments": self.material.shape_segments,
                "shape_errors": {str(m): e for m, e in self.shape_errors.items()}}


def restrict_radius(tensor: StencilTensor, max_radius: float) -> StencilTensor:
    """The tensor with only the stencil entries within ``max_radius`` mm (a smaller fit radius)."""
    if max_radius > tensor.max_radius_mm * (1 + 1e-9):
        raise OptionError("max_radius", max_radius, f"exceeds the capture's {tensor.max_radius_mm} mm")
    keep = tensor.radii_mm <= max_radius * (1 + 1e-9)
    return replace(tensor, max_radius_mm=max_radius, offsets=tensor.offsets[keep], radii_mm=tensor.radii_mm[keep],
                   rd=tensor.rd[:, keep], valid=tensor.valid[:, keep],
                   zero=None if tensor.zero is None else tensor.zero[:, keep])


def pair_weights(tensor: StencilTensor, scheme: str) -> np.ndarray:
    """Weights ``omega`` ``(m, K, 3)``: 0 for invalid pairs, else per ``scheme`` (see :data:`WEIGHTS`)."""
    valid = tensor.valid
    if scheme == "uniform":
        return valid.astype(np.float32)
    weights = np.where(valid, tensor.rd, 0.0).astype(np.float32)
    for c in range(3):
        mean = weights[..., c][valid[..., c]].mean() if valid[..., c].any() else 1.0
        weights[..., c] /= mean
    return weights


def pair_support(tensor: StencilTensor, mask: np.ndarray | None = None) -> np.ndarray:
    """Valid pairs (or pairs of ``mask``) each point takes part in, as entry or as exit, per channel: ``(m, 3)``."""
    w, h = tensor.width, tensor.height
    valid = (tensor.valid if mask is None else mask).reshape(h, w, -1, 3)
    count = valid.sum(axis=2).astype(np.int64)
    for k, (dx, dy) in enumerate(tensor.offsets):
        # Pair (p, k) has exit p + d_k: shift the validity of entry rows by d_k.
        y0, y1, x0, x1 = max(0, -dy), min(h, h - dy), max(0, -dx), min(w, w - dx)
        if (dx == 0 and dy == 0) or y1 <= y0 or x1 <= x0:
            continue  # the self pair is already counted once as entry
        count[y0 + dy:y1 + dy, x0 + dx:x1 + dx] += valid[y0:y1, x0:x1, k]
    return count.reshape(-1, 3)


def knot_support(system: solver.NormalSystem, weights=None) -> np.ndarray:
    """Data weight on each knot ``(m, n + 1, 3)``: sum of interpolation coefficient times pair weight
    (``weights``, a device array over the pairs; default the system's own)."""
    support = system.zeros()
    system.gather(system.omega if weights is None else weights, support, 0.0, 0.0, support)
    return support.numpy()


def extrapolate_tails(x: np.ndarray, support: np.ndarray, min_support: float = 2.0) -> np.ndarray:
    """Replace knots beyond each profile's last supported knot by a decaying extrapolation.

    Far from the beam the measurement runs out (zero or negative pixels, the sample's edge) and
    only the regulariser shapes the profile there, extrapolating whatever slope the noisy last
    measurements had, rising tails included. Beyond the last knot ``q*`` with at least
    ``min_support`` pairs' weight, ``ln P`` continues with the steepest of: the last segment's
    slope, the profile's mean slope up to ``q*``, and the slope that loses another factor
    ``1 / RANGE_EPS`` by ``rs``; so tails always decay and cannot inflate the albedo. Each point's tails
    are its own, so the points run in blocks on all cores.
    """
    out = np.empty_like(x)

    def block(items: slice) -> None:
        out[items] = _extrapolated(x[items], support[items], min_support)

    tiling.map_blocks(block, len(x), _point_block())
    return out


def _extrapolated(x: np.ndarray, support: np.ndarray, min_support: float) -> np.ndarray:
    """:func:`extrapolate_tails` of a block of points."""
    n1 = x.shape[1]
    supported = support >= min_support
    # The last supported knot: interior gaps (e.g. a lost self pixel at r = 0) are left to the fit.
    last = np.where(supported.any(axis=1), n1 - 1 - np.argmax(supported[:, ::-1], axis=1), 1)  # (m, 3)
    last = np.clip(last, 1, n1 - 1)
    rows = np.arange(x.shape[0])[:, None]
    chans = np.arange(3)[None, :]
    x_last, x_prev, x_zero = x[rows, last, chans], x[rows, last - 1, chans], x[:, 0, :]
    floor_slope = -np.log(1.0 / profile.RANGE_EPS) / np.maximum(n1 - 1 - last, 1)
    slope = np.minimum.reduce([x_last - x_prev, (x_last - x_zero) / last, floor_slope])
    q = np.arange(n1)[None, :, None]
    tail = x_last[:, None, :] + slope[:, None, :] * (q - last[:, None, :])
    return np.where(q > last[:, None, :], tail, x).astype(x.dtype)


def fill_unsupported(x: np.ndarray, supported: np.ndarray, width: int, height: int) -> np.ndarray:
    """Copy each unsupported point's profiles from its nearest supported point (Euclidean, in pixels)."""
    mask = supported.reshape(height, width)
    if mask.all() or not mask.any():
        return x
    _, (iy, ix) = distance_transform_edt(~mask, return_indices=True)
    source = (iy * width + ix).reshape(-1)
    return x[source]


def interpolate_unmeasured(x: np.ndarray, measured: np.ndarray, targets: np.ndarray, width: int,
                           height: int) -> np.ndarray:
    """Log profiles of the ``targets`` points interpolated from the ``measured`` ones (docs/design.md section 2.8).

    Piecewise-linear interpolation over the Delaunay triangulation of the measured pixels, knot
    by knot and channel by channel (``scipy.interpolate.griddata``); points outside their convex
    hull take the nearest measured point's profiles. Interpolating non-increasing profiles with
    non-negative weights keeps them non-increasing, and a homogeneous sample stays homogeneous.
    """
    if not targets.any() or measured.sum() < 1:
        return x
    # Imported here, for the sparse captures that need it: scipy.interpolate is about a second of every
    # command's start otherwise.
    from scipy.interpolate import griddata
    from scipy.spatial import QhullError

    xy = np.stack([np.arange(width * height) % width, np.arange(width * height) // width], axis=1)
    out = np.array(x, copy=True)
    values = x[measured].reshape(int(measured.sum()), -1)
    if measured.sum() >= 3:
        try:
            out[targets] = griddata(xy[measured], values, xy[targets], method="linear").reshape(-1, *x.shape[1:])
        except QhullError:  # collinear measured points: nearest only
            out[targets] = np.nan
    else:
        out[targets] = np.nan
    missing = np.isnan(out).any(axis=(1, 2))
    if missing.any():
        out[missing] = fill_unsupported(x, measured, width, height)[missing]
    return out


def pixel_nodes(tensor: StencilTensor, forward: str, far_nodes: int | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature radii and weights ``(K, Q)`` of each stencil entry's pixel under ``forward`` (:data:`FORWARD`).

    ``pixel``: the pixel-area rule of :func:`subedit.model.stencil.pixel_quadrature` with
    :data:`~subedit.model.stencil.PIXEL_NODES` nodes for the entries within :data:`NEAR_PIXELS` pixels of
    the beam; beyond, the centre, or the same rule with ``far_nodes`` nodes (zero weights pad the rows;
    docs/design.md section 2.8).
    """
    centre_r, centre_w = tensor.radii_mm[:, None], np.ones((tensor.num_offsets, 1))
    if forward == "centre":
        return centre_r, centre_w
    near = (tensor.radii_mm <= NEAR_PIXELS * tensor.pixel_pitch_mm * (1 + 1e-9))[:, None]
    if far_nodes is None:
        far_r = np.broadcast_to(centre_r, (tensor.num_offsets, PIXEL_NODES))
        far_w = np.broadcast_to(np.eye(1, PIXEL_NODES), far_r.shape)
        # Only the near pixels take the area rule: tabulate theirs alone (9 of K = 1257 at rs = 20 pixels).
        node_r, node_w, rows = far_r.copy(), far_w.copy(), near[:, 0]
        node_r[rows], node_w[rows] = pixel_quadrature(tensor.offsets[rows], tensor.pixel_pitch_mm)
    else:
        node_r, node_w = pixel_quadrature(tensor.offsets, tensor.pixel_pitch_mm)
        pad = ((0, 0), (0, node_r.shape[1] - far_nodes))
        far_r, far_w = (np.pad(a, pad) for a in pixel_quadrature(tensor.offsets, tensor.pixel_pitch_mm, far_nodes))
        far_r = np.where(far_w > 0, np.minimum(far_r, tensor.max_radius_mm), centre_r)
    return np.where(near, np.minimum(node_r, tensor.max_radius_mm), far_r), np.where(near, node_w, far_w)


def noise_floor(tensor: StencilTensor) -> np.ndarray:
    """Each channel's noise floor ``f`` in 1/mm^2: the smallest positive measured value.

    For photon-counting data (the simulator, a counting sensor) it is the value of one count,
    ``1 / (N h^2)``; the noise-aware objective takes it as the one-count level of its shot-noise
    model (docs/design.md section 2.8). It is at least 1e-7 of the largest value (float32's
    resolution of the peak), so noise-free data do not give a floor of zero.
    """
    floors = np.ones(3)
    for c in range(3):
        values = tensor.rd[..., c][tensor.valid[..., c]]
        if values.size:
            floors[c] = max(float(values.min()), 1e-7 * float(values.max()))
    return floors


#: Points per block of the passes over the pair tensors (:func:`pair_noise`): a block of K = 1257 entries is
#: a quarter of a MB of float32, so its temporaries stay in cache.
PAIR_BLOCK = 16


@dataclass(frozen=True)
class PairNoise:
    """What the noise model takes from the measured pairs, in one pass over them (:func:`pair_noise`)."""

    observed: int          # observed (pair, channel) entries
    at_floor: int          # of which at or below the noise floor (per channel, +1e-6)
    shot_weight: float     # sum over the pairs of W = Rd^2 / (f (Rd + f)) (0 at zeros), float32 terms

    @property
    def floor_fraction(self) -> float:
        """Fraction of the observed pairs at the noise floor."""
        return float(self.at_floor / max(self.observed, 1))

    def curvature_weight(self, knots_per_pixel: float, prior: float | None) -> float:
        """:func:`curvature_weight` from these sums."""
        if prior is None or self.observed == 0:
            return 0.0
        mean = self.shot_weight / self.observed
        return 4.0 * knots_per_pixel**3 / (prior * prior * mean) if mean > 0 else 0.0


def pair_noise(rd: np.ndarray, observed: np.ndarray, floor: np.ndarray) -> PairNoise:
    """The observed pairs, those at the noise ``floor`` and the sum of their shot-noise weights, in one pass.

    ``rd`` float32 ``(m, K, 3)``, read only where ``observed`` (its mask) holds. Each block of
    :data:`PAIR_BLOCK` points is read once as rows of ``3 K`` entries against the per-channel constants
    repeated along the row (a ``(3,)`` constant broadcast over the channel axis would make every
    elementwise loop three long). The weights are the float32 terms ``v (v / (f (v + f)))`` of
    :func:`curvature_weight`, summed in float64; the floor count is :func:`at_floor_fraction`'s comparison.
    """
    m, k = rd.shape[0], rd.shape[1]
    values, mask = rd.reshape(m, 3 * k), observed.reshape(m, 3 * k)
    f = np.tile(np.asarray(floor, np.float32), k)
    limit = np.tile(_floor_limit(floor), k)
    count, at = 0, 0
    total = np.zeros(3 * k)
    for start in range(0, m, PAIR_BLOCK):
        v, o = values[start:start + PAIR_BLOCK], mask[start:start + PAIR_BLOCK]
        count += int(np.count_nonzero(o))
        at += int(np.count_nonzero(o & (v <= limit)))
        w = v + f
        w *= f
        np.divide(v, w, out=w)
        w *= v
        np.copyto(w, 0.0, where=~o)  # whatever rd holds outside the mask
        total += np.add.reduce(w, axis=0, dtype=np.float64)
    return PairNoise(observed=count, at_floor=at, shot_weight=float(total.reshape(k, 3).sum(axis=0).sum()))


def _floor_limit(floor: np.ndarray) -> np.ndarray:
    """The largest float32 not above ``floor (1 + 1e-6)``, per channel: for float32 ``rd``, ``rd <= exact`` in
    float64 holds exactly when ``rd <=`` it does, which compares in float32 without a float64 copy."""
    exact = np.asarray(floor, np.float64) * (1 + 1e-6)
    limit = exact.astype(np.float32)
    limit = np.where(limit.astype(np.float64) > exact, np.nextafter(limit, np.float32(-np.inf)), limit)
    return limit.astype(np.float32)


def at_floor_fraction(rd: np.ndarray, observed: np.ndarray, floor: np.ndarray) -> float:
    """Fraction of the ``observed`` pairs whose ``rd`` is at or below the noise ``floor`` (per channel, +1e-6)."""
    return pair_noise(rd, observed, floor).floor_fraction


def curvature_weight(rd: np.ndarray, observed: np.ndarray, floor: np.ndarray, knots_per_pixel: float,
                     prior: float | None) -> float:
    """The weight of the curvature prior on the normalised pairs' scale, added to ``lambda^2`` (section 2.8).

    Under the shot-noise model of the noise-aware objective, ``y = 2 ln Rd`` has variance ``4 / W`` with
    ``W = Rd^2 / (f (Rd + f))``, and the objective weights pairs by ``W`` over its mean. A Gaussian prior of
    standard deviation ``prior`` on ``h^2 (ln P)''``, integrated over r (so that it does not depend on how
    finely the knots cut a pixel: ``knots_per_pixel = h n / rs``), puts ``knots_per_pixel^3 / prior^2`` on
    each squared second difference; in the normalised weights that is ``4 knots_per_pixel^3 / (prior^2
    mean W)``, ``mean W`` over the ``observed`` pairs of the measured ``rd`` (0 at zeros) and channels. The
    more photons, the less it weighs: a noise-free capture (``f`` at float32's resolution of the peak) is
    left to ``lambda``. The sums are :func:`pair_noise`'s.
    """
    if prior is None:
        return 0.0
    return pair_noise(rd, observed, floor).curvature_weight(knots_per_pixel, prior)


def log_targets(tensor: StencilTensor) -> np.ndarray:
    """``y = 2 ln Rd`` over the valid pairs, 0 elsewhere, float32 ``(m, K, 3)`` (section 2.4), in two passes."""
    y = np.zeros(tensor.rd.shape, dtype=np.float32)
    np.log(tensor.rd, out=y, where=tensor.valid)
    y *= np.float32(2.0)
    return y


def outer_tolerance(energy: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Largest relative albedo change ``(p, 3)`` of an outer step at which the steps stop (:data:`OUTER_TOL`).

    ``energy`` is each point's sum of measured Rd over its window ``(p, 3)``, ``floor`` the one-count level
    ``f`` per channel: ``energy / f`` counts, whose relative Poisson noise ``1 / sqrt(counts)`` is how well
    the capture determines the albedo at all; a step that moves it by :data:`OUTER_NOISE` of that changes
    nothing the data can tell. Never below :data:`OUTER_TOL` (noise-free data, ``f = 0``).
    """
    counts = np.asarray(energy, np.float64) / np.maximum(np.asarray(floor, np.float64), 1e-300)
    noise = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(counts, 1e-300)), 0.0)
    return np.maximum(OUTER_TOL, OUTER_NOISE * noise)


def outer_converged(change: np.ndarray, tolerance: np.ndarray) -> bool:
    """Whether the outer steps stop: every relative albedo change ``(p, 3)`` within its ``tolerance``
    (:func:`outer_tolerance`) but for at most :data:`OUTER_STRAGGLERS` of them, themselves within
    :data:`OUTER_STRAGGLER_FACTOR` times it. A few texels converge slowly (about 0.9 a step) while the
    rest have long settled; at 110² ten of 36,300 held the steps from their eighth to past the sixteenth.
    Never later than the former rule (every change within ``OUTER_TOL``), since the tolerance is at least that.
    """
    over = change > tolerance
    allowed = int(OUTER_STRAGGLERS * change.size)
    return int(over.sum()) <= allowed and bool((change <= OUTER_STRAGGLER_FACTOR * tolerance).all())


def window_start(total: np.ndarray, count: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Knots ``(m, n + 1, 3)`` that start the noise-aware steps: ``ln`` of each point's mean Rd around each knot.

    ``total`` and ``count`` are the hat-weighted sums of the measured Rd (zeros included) and of the
    observations over a point's entry and exit pairs (:meth:`~subedit.fit.solver.ForwardModel.window_sums`):
    their ratio estimates ``P(r_q)`` of a locally homogeneous sample without bias, where a log-domain fit
    of the positive pairs flattens at the one-count level. Where a knot's window holds fewer than
    :data:`WINDOW_COUNTS` counts, the windows of ``q - h .. q + h`` are pooled for the smallest ``h`` whose
    pool holds them (:func:`pooled_windows`). A knot whose pairs are all zero and whose pool never holds
    them starts at half a count spread over its pairs (``0.5 f / max(count, 1)``); knots without
    observations copy the nearest knot inside that has some (outward first). docs/design.md section 2.8.
    Each point's knots come from its own sums only, so the points run in blocks on all cores.
    """
    total, count, floor = np.asarray(total), np.asarray(count), np.asarray(floor, np.float64)
    out = np.empty(total.shape, np.float32)

    def block(items: slice) -> None:
        out[items] = _window_start(np.asarray(total[items], np.float64), np.asarray(count[items], np.float64), floor)

    tiling.map_blocks(block, len(out), _point_block())
    return out


def _window_start(total: np.ndarray, count: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """:func:`window_start` of a block of points, from float64 sums."""
    total, count = pooled_windows(total, count, WINDOW_COUNTS * floor)
    seen = count > 0
    mean = np.where(total > 0, total / np.where(seen, count, 1.0), 0.5 * floor / np.maximum(count, 1.0))
    x = np.where(seen, np.log(np.maximum(mean, 1e-300)), 0.0)
    if seen.all():  # the usual case: no knot to copy from another
        return x
    n1 = x.shape[1]
    q = np.arange(n1)[None, :, None]
    inner = np.maximum.accumulate(np.where(seen, q, -1), axis=1)               # last seen knot at or inside q
    outer = np.minimum.accumulate(np.where(seen, q, n1)[:, ::-1], axis=1)[:, ::-1]  # first seen at or beyond q
    source = np.where(inner >= 0, inner, np.minimum(outer, n1 - 1))
    return np.take_along_axis(x, source, axis=1)


def pooled_windows(total: np.ndarray, count: np.ndarray, enough: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Window sums ``(m, n + 1, 3)`` where each knot whose ``total`` is below ``enough`` (per channel) takes the
    sums over knots ``q - h .. q + h`` (clipped to the profile) for the smallest ``h`` that reaches it; a knot
    that no ``h`` brings there keeps its own."""
    n1, channels = total.shape[1], total.shape[2]
    short = np.flatnonzero(total < enough)  # flat (point, knot, channel) indices
    if not len(short):
        return total, count
    zero = np.zeros_like(total[:, :1])
    cum_total = np.concatenate([zero, np.cumsum(total, axis=1)], axis=1).reshape(-1)
    cum_count = np.concatenate([zero, np.cumsum(count, axis=1)], axis=1).reshape(-1)
    total, count = total.copy(), count.copy()
    point, rest = np.divmod(short, n1 * channels)
    knot, channel = np.divmod(rest, channels)
    # Flat indices of one channel's running sums, (point, 0, channel) plus the knot times the channels:
    # 1-D gathers, several times faster than indexing the 3-D sums with three index arrays.
    base = point * ((n1 + 1) * channels) + channel
    enough = np.broadcast_to(np.asarray(enough, np.float64), (channels,))[channel]
    # Only the knots still short are carried from one h to the next (most settle at h = 1 or 2).
    for h in range(1, n1):
        lo, hi = np.maximum(knot - h, 0), np.minimum(knot + h + 1, n1)
        first, last = base + lo * channels, base + hi * channels
        pool = cum_total[last] - cum_total[first]
        take = pool >= enough
        at = short[take]
        total.reshape(-1)[at] = pool[take]
        count.reshape(-1)[at] = cum_count[last[take]] - cum_count[first[take]]
        left = ~take & ((lo > 0) | (hi < n1))  # a pool of the whole profile can grow no more
        short, knot, base, enough = short[left], knot[left], base[left], enough[left]
        if not len(short):
            break
    return total, count


def window_support(count: np.ndarray, self_observed: np.ndarray) -> np.ndarray:
    """Pairs each point takes part in (:meth:`~subedit.fit.solver.ForwardModel.point_support`) from the window
    counts ``(m, n + 1, 3)``: the hat coefficients of an entry sum to 1 over the knots, so a point's counts
    sum to its entry and exit pairs, with the self pair ``self_observed`` ``(m, 3)`` counted twice.

    Each knot's count is a float32 sum of at most two segments' entries (a few hundred ones), exact to
    well under half a pair, so the rounded total is the integer count.
    """
    total = np.asarray(count, np.float64).sum(axis=1) - np.asarray(self_observed, np.float64)
    return np.rint(total).astype(np.int64)


def fit_tensor(tensor: StencilTensor, options: FitOptions | None = None,
               progress: Callable[[int, float], None] | None = None) -> FitResult:
    """Fit the SubEdit representation to a stencil tensor; see the module docstring."""
    options = options or FitOptions()
    options.check()
    if options.max_radius is not None:
        tensor = restrict_radius(tensor, options.max_radius)
    rs, n = tensor.max_radius_mm, options.segments
    start = time.perf_counter()
    valid = tensor.valid
    # Zeros are measurements: the errors count them whatever the objective; only poisson fits them.
    measurements = tensor.observed()
    rd = np.ascontiguousarray(tensor.rd, np.float32)  # read only where measured: no copy with zeros elsewhere
    refine = (options.forward == "pixel" or options.weights == "poisson") and options.outer_iters > 0
    # A capture whose beams leave texels out (e.g. --beams stride:4) cannot split each pair's Rd
    # between a beam's profile and its beam-less neighbour's: every beam is fitted to its own window
    # as if its neighbours shared its profile, and the others are interpolated (section 2.8).
    local = not tensor.captured.all()
    # The noise-aware steps start from each point's window means, zeros included (section 2.8), instead of
    # the log-domain least squares on the positive pairs, whose targets and weights are then not needed.
    windowed = WINDOW_START and refine and options.weights == "poisson" and not local
    if windowed:
        y = omega = None  # set by the first retarget (the CPU's fused step needs neither)
    else:
        y = log_targets(tensor)
        # The first solve is the log-domain least squares on the positive pairs; poisson refines it.
        omega = pair_weights(tensor, "uniform" if options.weights == "poisson" else options.weights)
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, rs, n)
    node_r, node_w = pixel_nodes(tensor, options.forward, options.far_nodes)
    # Both weighting schemes have mean 1 over the valid pairs (see pair_weights). The regulariser and the
    # weights wait for the noise sums, taken on the device from the forward model's measurements.
    system = solver.NormalSystem(y, omega, stencil, tensor.width, tensor.height, options.lam, options.device,
                                 mean_weight=1.0, assemble=False)
    forward = solver.ForwardModel(system, rd, measurements, node_r, node_w)
    floor = forward.noise_floor()  # noise_floor(tensor)
    # One pass: the prior's mean weight and the floor fraction, over the pairs the objective fits (pair_noise(rd,
    # measurements if poisson else valid, floor): the valid ones are the positive measurements).
    noise = PairNoise(*forward.noise_sums(floor, _floor_limit(floor), zeros=options.weights == "poisson"))
    # The noise-aware objective adds its curvature prior to the paper's regulariser (both on L^T L).
    prior = 0.0
    if options.weights == "poisson":
        prior = noise.curvature_weight(tensor.pixel_pitch_mm * n / rs, options.curvature_prior)
    system.set_regulariser(float(np.sqrt(options.lam**2 + prior)))
    if not windowed:
        system.update_weights()
    prep = time.perf_counter() - start
    start = time.perf_counter()
    # The pairs the support counts (poisson: every measurement, else the valid ones), on the device once.
    observed_device = forward.observed if options.weights == "poisson" else forward.upload_mask(valid)
    window = forward.window_sums() if windowed else None
    x0 = window_start(*window, floor) if windowed else system.local_estimate()
    solver.wp.synchronize_device(system.device)
    setup = time.perf_counter() - start

    def solve_step(start_x, tol: float, **kwargs) -> tuple[np.ndarray, solver.SolveResult]:
        if local:
            begin = time.perf_counter()
            x_local = system.local_estimate().numpy()
            return x_local, solver.SolveResult(x=x_local, iterations=0, residual=0.0, history=[],
                                               seconds=time.perf_counter() - begin, converged=True)
        out = solver.solve(system, x0=start_x, tol=tol, max_iters=options.max_iters,
                           precondition=options.precondition, **kwargs)
        return out.x, out

    if windowed:
        x, iterations, history, seconds = x0, 0, [], setup
    else:
        x, result = solve_step(x0, max(options.tol, START_TOL) if refine else options.tol, progress=progress)
        iterations, history, seconds = result.iterations, list(result.history), setup + result.seconds

    min_pairs = options.min_pairs if options.min_pairs is not None else n + 1
    support_counts = window_support(window[1], measurements[:, stencil.zero]) if windowed else \
        forward.point_support(observed_device)
    supported = (support_counts >= min_pairs).all(axis=1)
    measured = supported & tensor.captured
    outer = 0
    unmeasured = ~tensor.captured
    # Each step's albedos are the next step's "before" (computed once), over the measured points only, from the
    # upload of the knots that the next step linearises at.
    x_device = _device(x, system) if refine else None
    before = _albedo(system, x_device, measured) if refine else None
    if refine:
        if windowed:
            energy = window[0].sum(axis=1)[measured] / 2.0
        else:
            energy = np.where(measurements[measured], rd[measured], 0.0).sum(axis=1, dtype=np.float64)
        tolerance = outer_tolerance(energy, floor if options.weights == "poisson" else np.zeros(3))
    retarget, changes = 0.0, []
    forcing, gradient = inexact_steps(options.tol)
    while refine and outer < options.outer_iters:
        begin = time.perf_counter()
        # x_device, one upload: the targets' linearisation point, the solve's start and the last albedo check's.
        # The CPU's one pass returns the right-hand side of the step from x_device instead.
        delta_rhs = forward.retarget(x_device, options.weights, floor, local=local)
        solver.wp.synchronize_device(system.device)
        retarget += time.perf_counter() - begin
        if delta_rhs is None:
            step, result = solve_step(x_device, forcing, relative_to_start=True)
        else:
            delta, result = solve_step(None, forcing, relative_to_start=True, rhs=delta_rhs)
            step = x + delta
        forcing = gradient(result)
        # A trust region: no knot moves by more than a factor e per step (the fixed point is unchanged).
        x, outer = x + np.clip(step - x, -MAX_STEP, MAX_STEP), outer + 1
        iterations, seconds = iterations + result.iterations, seconds + result.seconds
        history.extend(result.history)
        if progress:  # the window start has no first solve: the steps carry the progress
            progress(iterations, result.residual)
        x_device = _device(x, system)
        after = _albedo(system, x_device, measured)
        change = np.abs(after / np.maximum(before, 1e-30) - 1.0)
        before = after
        changes.append(float(np.nanmax(change)) if change.size else 0.0)
        if measured.any() and outer_converged(change, tolerance):
            break

    # The window start's observation counts are this support already (A^T O, the same sums in the same order).
    if windowed:
        support = window[1]
    else:
        support = knot_support(system, forward.observed_weights() if options.weights == "poisson" else None)
    x = extrapolate_tails(x, support)
    x = interpolate_unmeasured(x, measured, unmeasured, tensor.width, tensor.height)
    filled = tensor.captured & ~supported
    x = fill_unsupported(x, measured | unmeasured, tensor.width, tensor.height)
    phat = x.reshape(tensor.height, tensor.width, n + 1, 3).transpose(0, 1, 3, 2)
    _, model_error = _errors(forward.errors(_device(x, system)), measured)
    stored, error_map, shape_errors = store(phat, tensor, forward, measured, model_error[1], options)
    stored = replace(stored, ior=options.ior if options.ior is not None else 1.0)
    _, error = _errors(error_map, measured)
    filled_error = _errors(error_map, filled)[1] if (filled & (error_map >= 0)).any() else None
    notes = []
    span = 2 * rs / tensor.pixel_pitch_mm
    if min(tensor.width, tensor.height) < span:
        notes.append(f"the sample ({tensor.width}x{tensor.height} px) is narrower than 2 rs = {span:.0f} px: "
                     "profiles at the largest radii rest on few pairs; consider a smaller fit radius rs")
    floor_fraction = noise.floor_fraction
    if floor_fraction > FLOOR_WARNING_FRACTION:
        notes.append(f"{100 * floor_fraction:.0f} % of the measured pairs are at the capture's noise floor (zero or "
                     "one count): the profiles' tails rest on the noise model; more photons per beam or a smaller "
                     "--max-radius would measure them")
    # The error is measured on the stored material, so it joins that material as a new value.
    material = replace(stored, fit_error=error)
    return FitResult(material=material, error_map=error_map.reshape(tensor.height, tensor.width), error=error,
                     model_error=model_error, iterations=iterations, residual=result.residual,
                     converged=result.converged, seconds=seconds, setup_seconds=setup, prep_seconds=prep,
                     filled=int(filled.sum()), points=tensor.num_points, stencil=tensor.num_offsets,
                     device=str(system.device), phat=phat, history=history, warnings=notes,
                     measured=int(measured.sum()), interpolated=int(unmeasured.sum()), filled_error=filled_error,
                     outer_iterations=outer, noise_floor=tuple(float(f) for f in floor),
                     floor_fraction=floor_fraction, retarget_seconds=retarget, shape_errors=shape_errors,
                     outer_changes=changes)


def store(phat: np.ndarray, tensor: StencilTensor, forward: solver.ForwardModel, measured: np.ndarray,
          model_error: float, options: FitOptions) -> tuple[SubEditMaterial, np.ndarray, dict[int, float]]:
    """The stored material, its error map and the average stored error of each shape knot count tried.

    With ``options.shape_refinement`` the shape has that many segments per fit segment; otherwise
    ``m = n, 2n, 4n`` (:data:`SHAPE_REFINEMENTS`) are tried in turn and the first whose average error
    over the ``measured`` points is within :data:`STORAGE_TOLERANCE` of the fitted profiles'
    ``model_error`` is kept (docs/design.md section 2.8). When none is, the fewest whose excess over
    ``model_error`` is within the same tolerance of the smallest excess: more knots only where they buy
    the error back, nothing stored finer than the capture's own noise lets the fit resolve.
    """
    n = options.segments
    factors = (options.shape_refinement,) if options.shape_refinement else SHAPE_REFINEMENTS
    tried: dict[int, float] = {}
    kept = {}
    for factor in factors:
        m = factor * n
        stored = stored_material(phat, tensor.max_radius_mm, tensor.pixel_pitch_mm, radii=tensor.radii_mm,
                                 shapes=options.shapes, shape_segments=m, device=forward.device)
        error_map = stored_errors(forward, stored)
        tried[m], kept[m] = _errors(error_map, measured)[1][1], (stored, error_map)
        if tried[m] <= (1.0 + STORAGE_TOLERANCE) * model_error:
            return stored, error_map, tried
    least = min(e - model_error for e in tried.values())
    m = min(m for m, e in tried.items() if e - model_error <= (1.0 + STORAGE_TOLERANCE) * least)
    return (*kept[m], tried)


def inexact_steps(tol: float) -> tuple[float, Callable[[solver.SolveResult], float]]:
    """The first outer step's forcing term and the rule for the next ones (:data:`FORCING_MAX`).

    The rule takes the step just solved (its starting residual, per channel, is the gradient of the
    objective at the step's start) and returns the next step's tolerance relative to its start.
    """
    state = {"eta": FORCING_MAX, "norm": None}

    def next_forcing(result: solver.SolveResult) -> float:
        norm = result.start_residual
        if norm is None or state["norm"] is None:
            state["norm"] = norm
            return state["eta"]
        ratio = float(np.max(norm / np.maximum(state["norm"], 1e-300)))
        eta = FORCING_GAMMA * ratio**2
        guard = FORCING_GAMMA * state["eta"] ** 2
        if guard > 0.1:  # keep eta from falling faster than the outer steps converge
            eta = max(eta, guard)
        state["eta"], state["norm"] = float(np.clip(eta, tol, FORCING_MAX)), norm
        return state["eta"]

    return FORCING_MAX, next_forcing


def _albedo(system: solver.NormalSystem, x, points: np.ndarray) -> np.ndarray:
    """Albedos ``(p, 3)`` at the ``points`` mask of the uploaded knots ``x`` made monotone, as they would be
    stored (:meth:`solver.NormalSystem.albedos`): a rising knot in a tail that no data reaches moves no
    stored albedo. The outer steps' convergence check, once a step."""
    return system.albedos(x)[points]


def _device(x: np.ndarray, system: solver.NormalSystem):
    """Knots ``(m, n + 1, 3)`` as a device array of the system."""
    return solver.wp.array(np.ascontiguousarray(x, np.float32), dtype=solver.wp.vec3, device=system.device)


def _errors(error_map: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, tuple[float, float, float]]:
    """(min, avg, max) of per-point errors over ``points`` that have observations."""
    chosen = error_map[points & (error_map >= 0)]
    if chosen.size == 0:
        raise InputError("the capture has no valid measurements to fit")
    return error_map, (float(chosen.min()), float(chosen.mean()), float(chosen.max()))


def stored_errors(forward: solver.ForwardModel, material: SubEditMaterial) -> np.ndarray:
    """Per-point relative error of a stored material's pixels, evaluated from (C, alpha, S) as the renderer does."""
    m, n1 = material.width * material.height, material.shape_segments + 1
    dev = forward.device
    alpha = material.range.reshape(m, 3).astype(np.float64)
    log_shape = np.log(np.maximum(material.shape.astype(np.float64), 1e-30)).reshape(m, 3, n1).transpose(0, 2, 1)
    offset = np.log(np.maximum(material.albedo.reshape(m, 3).astype(np.float64), 1e-30)) - 2 * np.log(alpha)
    arr = lambda a: solver.wp.array(np.ascontiguousarray(a, np.float32), dtype=solver.wp.vec3, device=dev)  # noqa: E731
    return forward.errors(arr(log_shape), arr((n1 - 1) / alpha), arr(offset), cut=True).astype(np.float32)


def stored_material(phat: np.ndarray, max_radius: float, pixel_pitch: float, *,
                    radii: np.ndarray | None = None, shapes: str = "projected",
                    shape_segments: int | None = None, device=None) -> SubEditMaterial:
    """The material as stored: re-parameterised, with shapes made non-increasing and normalised.

    Albedo and range are the fitted profiles' own (sections 3.1-3.2). The shape on its knots
    ``k alpha / m`` (``m`` = ``shape_segments``, a multiple of the fit's ``n``, default ``n``;
    section 3.3, docs/design.md section 2.8) is, by ``shapes``: ``projected`` (the
    default) the continuous weighted least-squares fit of ``ln P`` over ``[0, alpha]``
    (:func:`project_shapes`); ``sampled`` the fitted profile sampled at the knots (before issue 15);
    ``lattice`` the fit over the stencil's distinct radii ``radii`` (mm; default the pixel lattice of
    ``pixel_pitch`` within ``max_radius``, :func:`project_shapes_on_radii`), which fits the error
    metric's radii best but bends between them and renders worse.

    With a ``device`` (the fit's), projected shapes are stored one thread a profile there
    (:func:`stored_rows_on_device`; the host's float64 steps, so the same float32 values to within
    one rounding); otherwise, and for the other ``shapes``, in numpy blocks on the host's threads.
    """
    if shapes not in SHAPES:
        raise OptionError("shapes", shapes, f"expected one of {', '.join(SHAPES)}")
    n = np.shape(phat)[-1] - 1
    m = n if shape_segments is None else int(shape_segments)
    if m < n or m % n:
        raise OptionError("shape_segments", m, f"must be a multiple of the fit's {n} segments")
    if shapes == "lattice" and radii is None:
        radii = stencil_radii(stencil_offsets(max_radius, pixel_pitch), max_radius, pixel_pitch)
    rows = np.asarray(phat, np.float64).reshape(-1, n + 1)
    if device is not None and shapes == "projected":
        albedo, alpha, shape = stored_rows_on_device(rows, max_radius, pixel_pitch, m, device)
    else:
        albedo, alpha = np.empty(len(rows), np.float32), np.empty(len(rows), np.float32)
        shape = np.empty((len(rows), m + 1), np.float32)

        def store_rows(items: slice) -> None:
            albedo[items], alpha[items], shape[items] = _stored_rows(rows[items], max_radius, pixel_pitch, m,
                                                                     shapes, radii)

        # Every profile is stored on its own, so blocks of them run on all cores (the same values on any number).
        tiling.map_blocks(store_rows, len(rows), STORE_BLOCK)
    lead = np.shape(phat)[:-1]
    return SubEditMaterial(albedo=albedo.reshape(lead), range=alpha.reshape(lead), shape=shape.reshape(lead + (m + 1,)),
                           max_radius=max_radius, pixel_pitch=pixel_pitch, segments=n)


def stored_rows_on_device(rows: np.ndarray, max_radius: float, pixel_pitch: float, m: int, device
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`stored_material`'s projected albedo, range and shape (float32) of log profiles ``(B, n + 1)``,
    one thread a profile on ``device`` (:func:`solver.stored_profiles`: :func:`_stored_rows`' steps in
    float64), in launches whose scratch stays within :data:`solver.STORED_SCRATCH_BYTES`."""
    wp = solver.wp
    dev = solver.resolve_device(device) if isinstance(device, str) else wp.get_device(device)
    count, n1 = rows.shape
    chunk = max(1, min(count, solver.STORED_SCRATCH_BYTES // (8 * (solver.STORED_SLOTS * (m + 1) + 2 * n1))))
    u = wp.array(profile.shape_knots(m), dtype=wp.float64, device=dev)
    mono = wp.empty((n1, chunk), dtype=wp.float64, device=dev)
    work = wp.empty((solver.STORED_SLOTS, m + 1, chunk), dtype=wp.float64, device=dev)
    albedo, alpha = np.empty(count, np.float32), np.empty(count, np.float32)
    shape = np.empty((count, m + 1), np.float32)
    constants = [wp.float64(max_radius), wp.float64(pixel_pitch), wp.float64(np.log(profile.RANGE_EPS)),
                 wp.vec2d(*_GAUSS_X), wp.vec2d(*_GAUSS_W)]
    for start in range(0, count, chunk):
        part = slice(start, min(start + chunk, count))
        size = part.stop - part.start
        out = [wp.empty(size, dtype=wp.float32, device=dev), wp.empty(size, dtype=wp.float32, device=dev),
               wp.empty((size, m + 1), dtype=wp.float32, device=dev)]
        knots = wp.array(np.ascontiguousarray(rows[part], np.float64), dtype=wp.float64, device=dev)
        tiling.launch(solver.stored_profiles, size, [knots, u, *constants, mono, work], out, device=dev,
                      min_items=solver.TILE_POINTS)
        albedo[part], alpha[part], shape[part] = (a.numpy() for a in out)
    return albedo, alpha, shape


def _stored_rows(rows: np.ndarray, max_radius: float, pixel_pitch: float, m: int, shapes: str,
                 radii: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`stored_material`'s albedo (float64), range (float32) and shape ``(B, m + 1)`` of log profiles
    ``(B, n + 1)``; the range and the sampled shape are rounded to float32 as stored before the projection."""
    mono = monotone_log_profiles(rows)
    # SubEditMaterial.from_log_profiles, keeping the float64 albedo for the projection's ln(C / alpha^2).
    albedo, alpha, sampled = profile.log_profile_to_params(mono, max_radius, shape_segments=m)
    alpha, sampled = alpha.astype(np.float32), sampled.astype(np.float32)
    if shapes == "projected":
        sampled = project_shapes(mono, alpha.astype(np.float64), max_radius, pixel_pitch, sampled, albedo=albedo)
    elif shapes == "lattice":
        sampled = project_shapes_on_radii(mono, alpha.astype(np.float64), max_radius, sampled, radii)
    return albedo, alpha, profile.consistent_shape(sampled)


#: Gauss-Legendre nodes and weights on [0, 1] for :func:`project_shapes`' intervals. On each interval
#: both log profiles are linear, so the squared residual times ``r`` is a cubic, which two nodes
#: integrate exactly; the weight ``P^2`` is the exponential of a line, which they integrate to about
#: 2e-4 c^4 where the line changes by ``c`` across the interval: approximate weights for steep
#: intervals (a first segment carrying the near-beam peak) move the least-squares weighting, not the
#: residual, and a profile the shape knots can carry is still reproduced exactly.
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(2)
_GAUSS_X, _GAUSS_W = (_GAUSS_X + 1.0) / 2.0, _GAUSS_W / 2.0  # from [-1, 1] to [0, 1]
#: Profiles (one channel's each) per block of :func:`stored_material`, run concurrently (:func:`tiling.map_blocks`).
STORE_BLOCK = 2048
#: Profiles per block of :func:`project_shapes`' assembly and solve (4 m nodes each: 0.8 MB a float64 array at m = 24).
PROJECT_BLOCK = 1024


def _point_block() -> int:
    """Points per block of the per-point host work (the window start, the tails):
    as many profiles as a block of :func:`stored_material`, three a point. Read at each call, so that a test
    setting :data:`STORE_BLOCK` sets both."""
    return max(1, STORE_BLOCK // 3)


def project_shapes(phat: np.ndarray, alpha: np.ndarray, max_radius: float, pixel_pitch: float,
                   sampled: np.ndarray, albedo: np.ndarray | None = None) -> np.ndarray:
    """Shapes ``(..., m + 1)`` whose log-linear interpolation on ``u_k = k / m`` best fits the log profiles
    ``(..., n + 1)``; ``m`` is the knot count of ``sampled`` (the shapes sampled there), a multiple of ``n``.

    Minimises ``int_0^alpha 2 pi r / h^2 P(r)^2 (ln P(r) - ln(C / alpha^2) - ln S(r / alpha))^2 dr``:
    to first order the squared Rd error of section 2.7 for a locally homogeneous sample, each
    lattice pixel standing for its area, and continuous in ``r``, so that the stored profile
    follows the fitted one between the lattice radii too, where the renderer's quadrature reads it
    (section 5.4). Since ``alpha / m <= rs / n``, a shape segment ``[q alpha / m, (q + 1) alpha / m]``
    holds at most one radial knot ``k rs / n`` inside; split there, both log profiles are linear
    on each part, which two Gauss-Legendre nodes integrate. The system, its pins and the kept
    albedo are :func:`_solve_shapes`'. ``albedo`` is the profiles' own (:func:`profile.albedo`), when
    the caller has it.
    """
    phat = np.asarray(phat, np.float64)
    n, m = phat.shape[-1] - 1, np.shape(sampled)[-1] - 1
    rows, alphas = phat.reshape(-1, n + 1), np.asarray(alpha, np.float64).reshape(-1)
    priors = np.asarray(sampled, np.float64).reshape(-1, m + 1)
    albedos = None if albedo is None else np.asarray(albedo, np.float64).reshape(-1)
    out = np.empty_like(priors)
    spacing = max_radius / n
    u = profile.shape_knots(m)
    # Assembled and solved in blocks of PROJECT_BLOCK profiles, node-major: each array is (node, profile,
    # segment), so a block's temporaries (4 m nodes per profile) and its systems stay within the caches.
    for start in range(0, len(rows), PROJECT_BLOCK):
        block = slice(start, start + PROJECT_BLOCK)
        size = len(priors[block])
        diag, rhs = np.zeros((size, m + 1)), np.zeros((size, m + 1))
        a = alphas[block, None]
        r0, r1 = a * u[:-1], a * u[1:]                                                  # (B, m) shape segments
        split = np.minimum((np.floor(r0 / spacing) + 1.0) * spacing, r1)               # the radial knot inside
        ends = ((r0, split - r0), (split, r1 - split))                                  # each part's start, length
        r = np.stack([lo + length * x for lo, length in ends for x in _GAUSS_X])        # (4, B, m): 2 parts x 2
        mass = np.stack([length * g for _, length in ends for g in _GAUSS_W])
        mass = 2.0 * np.pi * r * mass / pixel_pitch**2
        w = (r - r0) / (r1 - r0)                                                        # hat weight of knot q + 1
        x = rows[block]
        # ln P at the nodes (eq. 5): each part lies in one radial segment, the first's or the next, so its two
        # knots are read once for both of its nodes (profile.eval_log_profile would find them node by node).
        first = np.minimum(np.floor(r0 / spacing), n - 1).astype(np.intp)
        log_p, flat = np.empty_like(r), x.reshape(-1)
        for part, k in enumerate((first, np.minimum(first + 1, n - 1))):
            index = np.arange(0, x.size, n + 1)[:, None] + k
            lo_p, hi_p = np.take(flat, index), np.take(flat, index + 1)
            for node in (2 * part, 2 * part + 1):
                t = r[node] * (n / max_radius) - k
                log_p[node] = (1.0 - t) * lo_p + t * hi_p
        weight = mass * np.exp(2.0 * (log_p - x.max(axis=-1)[:, None]))
        c = profile.albedo(x, max_radius) if albedos is None else albedos[block]
        target = log_p - (np.log(c) - 2.0 * np.log(alphas[block]))[:, None]           # ln(C / alpha^2) apart
        upper_w = weight * w
        lower = weight * (1.0 - w)
        diag[:, :-1] += np.einsum("jbq,jbq->bq", lower, 1.0 - w)
        diag[:, 1:] += np.einsum("jbq,jbq->bq", upper_w, w)
        rhs[:, :-1] += np.einsum("jbq,jbq->bq", lower, target)
        rhs[:, 1:] += np.einsum("jbq,jbq->bq", upper_w, target)
        out[block] = _solve_shapes(priors[block], diag, np.einsum("jbq,jbq->bq", lower, w), rhs)
    return out.reshape(phat.shape[:-1] + (m + 1,))


def project_shapes_on_radii(phat: np.ndarray, alpha: np.ndarray, max_radius: float, sampled: np.ndarray,
                            radii: np.ndarray) -> np.ndarray:
    """As :func:`project_shapes`, over the distinct stencil radii ``rho <= alpha`` with their multiplicities.

    The error metric's own radii: the least stored error there, but the shape is free between
    them, and the kept albedo moves into the mid-range knots that few radii weigh, which renders
    farther from the capture's transport (docs/design.md section 2.8). The normal equations are
    assembled by ``bincount`` (each radius touches the two knots of its segment), in blocks of
    :data:`~subedit.model.profile.SHAPE_BLOCK` profiles.
    """
    phat = np.asarray(phat, np.float64)
    n, m = phat.shape[-1] - 1, np.shape(sampled)[-1] - 1
    rows, alphas = phat.reshape(-1, n + 1), np.asarray(alpha, np.float64).reshape(-1)
    priors = np.asarray(sampled, np.float64).reshape(-1, m + 1)
    rho, counts = np.unique(np.asarray(radii, np.float64), return_counts=True)
    out = np.empty_like(priors)
    for start in range(0, len(rows), profile.SHAPE_BLOCK):
        block = slice(start, start + profile.SHAPE_BLOCK)
        x, a = rows[block], alphas[block, None]
        log_p = profile.eval_log_profile(x[:, None, :], rho, max_radius)
        pos = rho / a * m
        k = np.clip(np.floor(pos), 0, m - 1).astype(np.int64)
        w = np.clip(pos - k, 0.0, 1.0)
        inside = pos <= m * (1 + 1e-9)
        log_p = np.where(inside, log_p, 0.0)
        weight = np.where(inside, counts * np.exp(2.0 * (log_p - x.max(axis=-1, keepdims=True))), 0.0)
        target = log_p - _log_offset(x, alphas[block], max_radius)[:, None]
        first = (np.arange(len(x))[:, None] * (m + 1) + k).ravel()

        def add(index: np.ndarray, values: np.ndarray, size: int = len(x) * (m + 1)) -> np.ndarray:
            return np.bincount(index, values.ravel(), minlength=size).reshape(-1, m + 1)

        diag = add(first, weight * (1.0 - w) ** 2) + add(first + 1, weight * w * w)
        rhs = add(first, weight * (1.0 - w) * target) + add(first + 1, weight * w * target)
        upper = add(first, weight * w * (1.0 - w))[:, :m]
        out[block] = _solve_shapes(priors[block], diag, upper, rhs)
    return out.reshape(phat.shape[:-1] + (m + 1,))


def _log_offset(phat: np.ndarray, alpha: np.ndarray, max_radius: float) -> np.ndarray:
    """``ln(C / alpha^2)`` of log profiles: what separates ``ln P(r)`` from ``ln S(r / alpha)``."""
    return np.log(profile.albedo(phat, max_radius)) - 2.0 * np.log(alpha)


def _solve_shapes(sampled: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Shapes from the tridiagonal normal equations of their log knots ``(..., n + 1)`` (``upper``: ``(..., n)``).

    Solved by the Thomas algorithm; the knot at ``u = 1`` keeps its sampled value (the range's
    threshold) and a ridge of 1e-6 of the system's scale pins knots no radius reaches to
    ``sampled``. The fit is constrained (to first order) to integrate to the fitted albedo, by a
    Lagrange multiplier, so the renormalisation of section 3.4 leaves it where it is.
    """
    prior = np.log(np.maximum(sampled, 1e-300))
    ridge = 1e-6 * diag.max(axis=-1, keepdims=True) + 1e-300
    diag = diag + ridge
    rhs = rhs + ridge * prior
    pin = 1e6 * diag.max(axis=-1)
    diag[..., -1] += pin
    rhs[..., -1] += pin * prior[..., -1]
    # Keep the energy: the linearised constraint g . (z - z0) = 1 - I(z0) on the shape integral I, by a
    # Lagrange multiplier (two tridiagonal solves), so the stored profile integrates to the fitted albedo.
    factor = _thomas_factor(upper, diag)
    z0 = _thomas_solve(factor, rhs)
    shape = np.exp(z0)
    base = profile.shape_integral(shape)
    grad = profile.shape_integral_gradient(shape)
    v = _thomas_solve(factor, grad)
    lam = (1.0 - base) / np.maximum((grad * v).sum(-1), 1e-300)
    return np.exp(z0 + lam[..., None] * v)


def _thomas_factor(upper: np.ndarray, diag: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Thomas algorithm's elimination of tridiagonal systems (last axis), for :func:`_thomas_solve`.

    Knot-major (``(n + 1, ...)`` copies), so that each step of the recurrences reads one contiguous row of
    all the systems; the same operations in the same order as along the last axis, where every read strides.
    """
    upper, diag = (np.ascontiguousarray(np.moveaxis(a, -1, 0)) for a in (upper, diag))
    n1 = len(diag)
    c, denom = np.zeros_like(diag), diag.copy()
    c[0] = upper[0] / diag[0] if n1 > 1 else 0.0
    for q in range(1, n1):
        denom[q] = diag[q] - upper[q - 1] * c[q - 1]
        if q < n1 - 1:
            c[q] = upper[q] / denom[q]
    return upper, c, denom


def _thomas_solve(factor: tuple[np.ndarray, np.ndarray, np.ndarray], rhs: np.ndarray) -> np.ndarray:
    """Solutions ``(..., n + 1)`` of the systems :func:`_thomas_factor` eliminated, for right-hand sides ``rhs``."""
    upper, c, denom = factor
    rhs = np.ascontiguousarray(np.moveaxis(rhs, -1, 0))
    n1 = len(denom)
    d = np.zeros_like(denom)
    d[0] = rhs[0] / denom[0]
    for q in range(1, n1):
        d[q] = (rhs[q] - upper[q - 1] * d[q - 1]) / denom[q]
    x = np.zeros_like(denom)
    x[-1] = d[-1]
    for q in range(n1 - 2, -1, -1):
        x[q] = d[q] - c[q] * x[q + 1]
    return np.ascontiguousarray(np.moveaxis(x, 0, -1))


def monotone_log_profiles(phat: np.ndarray) -> np.ndarray:
    """Fitted log profiles ``(..., n + 1)`` made non-increasing in r before re-parameterising.

    Noise can leave a spike or a dip along r; taking the albedo from the raw profile and then
    flattening only the shape would move the spike's energy into the core. A dip at r = 0 (a
    lost or saturated self pixel) is lifted to the next knot, then a running minimum runs outward,
    so albedo, range and shape all describe the same decaying profile. The result is a float64
    copy (the device's steps: :func:`solver.monotone_albedos`, :func:`solver.stored_profiles`).
    """
    mono = np.array(phat, dtype=np.float64, order="C")
    mono[..., 0] = np.maximum(mono[..., 0], mono[..., 1])
    return np.minimum.accumulate(mono, axis=-1)


def fit_errors(system: solver.NormalSystem, phat: np.ndarray, valid: np.ndarray
               ) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Relative Rd error per point of log profiles ``(H, W, 3, n + 1)``, and its (min, avg, max) over measured points.

    Applied to the fitted profiles it is the paper's metric; applied to the stored material's it
    adds the re-parameterisation's resampling between radial and shape knots (docs/design.md section 3).
    """
    phat = phat.transpose(0, 1, 3, 2).reshape(-1, phat.shape[-1], 3)
    errors = system.errors(solver.wp.array(np.ascontiguousarray(phat, np.float32), dtype=solver.wp.vec3,
                                           device=system.device), valid)
    measured = errors[errors >= 0]
    if measured.size == 0:
        raise InputError("the capture has no valid measurements to fit")
    return errors.astype(np.float32), (float(measured.min()), float(measured.mean()), float(measured.max()))


def fit_capture(folder, options: FitOptions | None = None,
                ingest_progress: Callable[[int, int], None] | None = None,
                progress: Callable[[int, float], None] | None = None) -> tuple[FitResult, float]:
    """Ingest a capture folder and fit it; returns the result and the ingest time in seconds.

    The material's ``ior`` is ``options.ior`` when given, else the manifest's ``ior``, else 1.
    """
    options = options or FitOptions()
    start = time.perf_counter()
    manifest = capture.read_manifest(folder)
    tensor = capture.ingest(manifest, progress=ingest_progress)
    ingest_seconds = time.perf_counter() - start
    if options.ior is None and manifest.ior is not None:
        options = replace(options, ior=manifest.ior)
    return fit_tensor(tensor, options, progress), ingest_seconds
