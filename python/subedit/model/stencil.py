"""The fit's fixed stencil and the measured tensor over it (docs/design.md section 6).

A pair of surface points ``(x_i, x_o)`` is measured when ``|x_o - x_i| <= rs``; on a pixel
lattice of pitch ``h`` those offsets ``d_k`` form one symmetric stencil, the same for every
point. :class:`StencilTensor` holds ``Rd`` over it, ``rd[i, k, c] = Rd(x_i, x_i + d_k)``, with a
validity mask; captures are ingested into it and the fit, the selection and the benchmarks read it.

Distances are compared with a relative tolerance of :data:`DISTANCE_RTOL`, so a lattice offset
lying exactly on the circle of radius ``rs`` (``4 x 0.5 mm = 2 mm``) counts as on it despite
floating-point rounding of ``h``; the stencil, the ``2 rs`` rule and the image planner all use
the same comparison, so windows of one image can never share a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .values import is_number

#: Relative tolerance of every "within distance" comparison (stencil radius, ``2 rs`` rule).
DISTANCE_RTOL = 1e-9
#: Why a tensor entry is invalid (the keys of :attr:`StencilTensor.invalid_counts`).
INVALID_REASONS = ("outside", "non_finite", "non_positive", "saturated", "not_captured")
#: Radial nodes per exit pixel of the pixel-area forward model (:func:`pixel_quadrature`).
PIXEL_NODES = 16
#: Sub-samples per pixel side from which :func:`pixel_quadrature` tabulates a pixel's radii.
PIXEL_SUBSAMPLES = 32


def check_scale(max_radius_mm: float, pixel_pitch_mm: float) -> None:
    """Both lengths must be positive and finite (argument errors, no file to name)."""
    for name, value in (("max_radius_mm", max_radius_mm), ("pixel_pitch_mm", pixel_pitch_mm)):
        if not (is_number(value) and value > 0):
            raise InputError(f"{name} must be a positive finite number of millimetres, not {value!r}")


def within_distance(squared_px: np.ndarray, limit_mm: float, pixel_pitch_mm: float) -> np.ndarray:
    """Whether pixel distances ``sqrt(squared_px) * h`` are at most ``limit_mm`` (up to :data:`DISTANCE_RTOL`)."""
    squared_mm = np.asarray(squared_px, dtype=np.float64) * (pixel_pitch_mm * pixel_pitch_mm)
    return squared_mm <= (limit_mm * (1.0 + DISTANCE_RTOL)) ** 2


def stencil_offsets(max_radius_mm: float, pixel_pitch_mm: float) -> np.ndarray:
    """Pixel offsets ``d = (dx, dy)`` with ``|d| h <= rs``, int32 ``(K, 2)``.

    Order: by ``dx^2 + dy^2`` (exact integers, so radius ties are exact), then by ``dy``, then
    by ``dx``; ``(0, 0)`` comes first. The set is symmetric (see :func:`mirror_index`).
    """
    check_scale(max_radius_mm, pixel_pitch_mm)
    reach = int(math.floor(max_radius_mm / pixel_pitch_mm * (1.0 + DISTANCE_RTOL)))
    dy, dx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    d = np.stack([dx.ravel(), dy.ravel()], axis=1)
    r2 = (d * d).sum(axis=1)
    keep = within_distance(r2, max_radius_mm, pixel_pitch_mm)
    d, r2 = d[keep], r2[keep]
    order = np.lexsort((d[:, 0], d[:, 1], r2))
    return np.ascontiguousarray(d[order], dtype=np.int32)


def stencil_radii(offsets: np.ndarray, max_radius_mm: float, pixel_pitch_mm: float) -> np.ndarray:
    """Radii ``|d_k| h`` in mm, float64; clamped to ``rs`` so boundary offsets sit exactly on it."""
    d = np.asarray(offsets, dtype=np.float64)
    return np.minimum(np.hypot(d[:, 0], d[:, 1]) * pixel_pitch_mm, max_radius_mm)


def pixel_quadrature(offsets: np.ndarray, pixel_pitch_mm: float, nodes: int = PIXEL_NODES,
                     subsamples: int = PIXEL_SUBSAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Radii ``(K, Q)`` in mm and weights ``(K, Q)`` (rows sum to 1) of the pixel-area average.

    A capture pixel records the mean of ``Rd`` over its area (docs/design.md section 2.8): for a
    radial ``f`` and the exit pixel of offset ``d_k`` (a square of side ``h`` centred ``|d_k| h`` from
    the beam), ``mean f(|x|) ~ sum_q w_kq f(rho_kq)``. The pixel's distance distribution is
    tabulated on ``subsamples^2`` midpoints, cut into ``nodes`` equal bins of radius, and each bin
    is represented by its mass (the weight) at its mean radius, so the rule is exact for ``f``
    linear within each bin; the beam's own pixel is one of the entries like any other.
    """
    d = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
    # A pixel's distances depend on |dx| and |dy| alone, in either order: the sub-sample grid is symmetric (in
    # binary exactly for the default 32; to rounding otherwise), so each class of the stencil's eightfold
    # symmetry is tabulated once, its bins' sums in another order (equal to float64 rounding).
    folded = np.sort(np.abs(d), axis=1)
    classes, inverse = np.unique(folded, axis=0, return_inverse=True)
    radii, weights = _pixel_bins(classes, pixel_pitch_mm, nodes, subsamples)
    inverse = inverse.reshape(-1)
    return radii[inverse], weights[inverse]


def _pixel_bins(d: np.ndarray, pixel_pitch_mm: float, nodes: int, subsamples: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pixel_quadrature` of the offsets ``d`` ``(K, 2)``, each tabulated on its own sub-samples."""
    t = (np.arange(subsamples) + 0.5) / subsamples - 0.5
    sx, sy = (a.ravel() for a in np.meshgrid(t, t))
    r = np.hypot(d[:, :1] + sx, d[:, 1:] + sy) * pixel_pitch_mm                      # (K, S^2)
    lo, hi = r.min(axis=1, keepdims=True), r.max(axis=1, keepdims=True)
    bins = np.minimum(((r - lo) / (hi - lo) * nodes).astype(np.int64), nodes - 1)    # hi > lo: a pixel has extent
    rows = np.repeat(np.arange(len(d)), r.shape[1])
    flat = rows * nodes + bins.ravel()
    mass = np.bincount(flat, minlength=len(d) * nodes).reshape(-1, nodes)
    total = np.bincount(flat, weights=r.ravel(), minlength=len(d) * nodes).reshape(-1, nodes)
    centres = lo + (np.arange(nodes) + 0.5) / nodes * (hi - lo)
    radii = np.where(mass > 0, total / np.maximum(mass, 1), centres)
    return radii, mass / r.shape[1]


def mirror_index(offsets: np.ndarray) -> np.ndarray:
    """For each stencil entry ``k`` the index of ``-d_k`` (int64 ``(K,)``); ``ValueError`` if not symmetric."""
    d = np.asarray(offsets, dtype=np.int64).reshape(-1, 2)
    if len(d) == 0:
        return np.zeros(0, dtype=np.int64)
    reach = int(np.abs(d).max())
    side = 2 * reach + 1
    key = (d[:, 1] + reach) * side + (d[:, 0] + reach)
    order = np.argsort(key)
    mirrored = (reach - d[:, 1]) * side + (reach - d[:, 0])
    pos = np.minimum(np.searchsorted(key[order], mirrored), len(d) - 1)
    index = order[pos]
    if not np.array_equal(key[index], mirrored):
        raise ValueError("stencil offsets are not symmetric: some -d is missing")
    return index


@dataclass(frozen=True, kw_only=True)
class StencilTensor:
    """Measured ``Rd`` over the stencil: ``rd[i, k, c] = Rd(x_i, x_i + d_k)`` for every pixel ``i = y W + x``.

    ``rd`` is float32 ``(m, K, 3)`` in 1/mm^2 (0 where invalid), ``valid`` the matching bool
    mask, ``captured`` ``(m,)`` whether pixel ``i`` was a beam at all; ``offsets`` ``(K, 2)``
    int32 and ``radii_mm`` ``(K,)`` are the stencil (:func:`stencil_offsets`), and
    ``invalid_counts`` says why the invalid entries are invalid (keys :data:`INVALID_REASONS`;
    they sum to the number of invalid entries). ``zero`` (optional, like ``valid``) marks the
    invalid entries that were measured as zero or below after dark subtraction: observations of no
    signal rather than missing data (``rd`` is 0 there), which the fit's noise-aware objective uses
    (docs/design.md section 2.8); None means no entry is known to be such.
    """

    width: int
    height: int
    pixel_pitch_mm: float
    max_radius_mm: float
    offsets: np.ndarray
    radii_mm: np.ndarray
    rd: np.ndarray
    valid: np.ndarray
    captured: np.ndarray
    invalid_counts: dict[str, int]
    zero: np.ndarray | None = None

    def observed(self) -> np.ndarray:
        """Entries that are measurements: valid, or measured as zero or below (:attr:`zero`)."""
        return self.valid if self.zero is None else self.valid | self.zero

    @property
    def num_points(self) -> int:
        """Points (pixels) ``m = W H``."""
        return self.width * self.height

    @property
    def num_offsets(self) -> int:
        """Stencil entries ``K``."""
        return len(self.offsets)

    def point_xy(self) -> np.ndarray:
        """Pixel ``(x, y)`` of every point, int32 ``(m, 2)``, in point order ``i = y W + x``."""
        i = np.arange(self.num_points, dtype=np.int64)
        return np.stack([i % self.width, i // self.width], axis=1).astype(np.int32)

    @property
    def nbytes(self) -> int:
        """Bytes held by the tensor's arrays."""
        arrays = (self.offsets, self.radii_mm, self.rd, self.valid, self.captured, self.zero)
        return sum(a.nbytes for a in arrays if a is not None)
