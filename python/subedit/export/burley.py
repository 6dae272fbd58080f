"""Burley's normalised diffusion fitted to SubEdit profiles, and the shape loss (docs/design.md section 7.9).

Burley's profile (Christensen and Burley 2015) with albedo ``A`` and shape parameter ``s`` (1/mm),

    R(r) = A s (exp(-s r) + exp(-s r / 3)) / (8 pi r),      2 pi int_0^inf R(r) r dr = A,

holds the energy ``A g(s r)`` within radius ``r``, ``g(x) = 1 - exp(-x) / 4 - 3 exp(-x / 3) / 4``.
A texel's SubEdit profile ``P(r) = C / alpha^2 S(r / alpha)`` is compared with it at the
representation's own resolution: the annuli between consecutive shape knots ``r_k = k alpha / n``,
where the SubEdit profile is defined (between knots it is an interpolation). Both profiles'
energies in each annulus are exact: segment moments of the shape (docs/design.md section 2.2) and
differences of ``g``. With ``A = C`` (energy preserved) the weighted least squares

    F(s) = sum_k area_k (Pbar_k - Rbar_k)^2,     Pbar, Rbar the annulus averages,

weights every annulus by its area, as the fit weights every pair alike (section 2.4). Written in
``t = s alpha`` it depends on the shape alone, ``F ~ (C / alpha)^2 sum_k (e_k - b_k(t))^2 / (u_{k+1}^2 -
u_k^2)`` with ``e_k`` the shape's and ``b_k(t) = g(t u_{k+1}) - g(t u_k)`` Burley's annulus energies, so
one table of ``b`` over a grid of ``t`` serves every texel: the grid search is one matrix product,
refined by the parabola through the minimum's neighbours and a safeguarded Gauss-Newton step in ``ln t``.
This is the paper's profile distance (eq. 11, ``int |P_x - P_y|^2 r dr``) at the knots' resolution.

The **shape loss** of a texel is the relative L2 difference of the two profiles over the same annuli,
all channels together: ``sqrt(sum_c F_c(s_c)) / sqrt(sum_c sum_k area_k Pbar_k^2)``; 0 where the
texel's profile is Burley's, growing where its shape (two lobes, a flat core) is one Burley cannot take.
The area weighting makes the innermost annuli, where the energy is densest, count most.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # a source checkout on a kernels-only node (the loss benchmark): BLAS keeps its threads
    threadpool_limits = None

from .. import cores
from ..errors import InputError
from ..model import profile
from ..model.material import SubEditMaterial

#: The grid of ``t = s alpha`` searched before polishing: from a profile flatter than Burley's can
#: be (``t`` small: the energy spread evenly to alpha) to one with all its energy in the first
#: annulus (``t / n`` of several tens), log-spaced.
T_MIN = 0.05
T_MAX_PER_SEGMENT = 60.0
GRID_POINTS = 96

#: Gauss-Newton steps after the grid search and its parabola; each is bounded to one grid step in ``ln t``.
POLISH_STEPS = 1

#: Texel-channels processed at once, by one thread.
CHUNK = 8192
#: Rows of :func:`fit_shape_t` taken through the grid search, the polish and the residual together
#: (a ``(BLOCK, grid)`` float32 criterion is 1.5 MB; its ``(BLOCK, n + 1)`` temporaries 0.8 MB). On the
#: 2-core CPU, 260 x 260 x 3 rows: 1.4-1.6 CPU s at 4096, 1.9 at 8192, 2.2-2.5 at 1024, where the
#: matrix products are too small for OpenBLAS to run them efficiently.
BLOCK = 4096


def burley_energy(x: np.ndarray) -> np.ndarray:
    """``g(x) = 1 - exp(-x) / 4 - 3 exp(-x / 3) / 4``: the fraction of Burley's energy within ``r = x / s``."""
    e3 = np.exp(-np.asarray(x, dtype=np.float64) / 3.0)
    return 1.0 - 0.25 * (e3 * e3 * e3) - 0.75 * e3  # e3**3 would take numpy's slow pow()


def burley_profile(albedo: np.ndarray, s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``R(r) = A s (exp(-s r) + exp(-s r / 3)) / (8 pi r)`` in 1/mm^2 (infinite at ``r = 0``)."""
    albedo, s, r = (np.asarray(v, dtype=np.float64) for v in (albedo, s, r))
    with np.errstate(divide="ignore"):
        return albedo * s * (np.exp(-s * r) + np.exp(-s * r / 3.0)) / (8.0 * np.pi * r)


def shape_annulus_energy(shape: np.ndarray) -> np.ndarray:
    """Each annulus's share of a normalised shape's energy, ``(..., n)``: ``2 pi int S(u) u du`` between
    consecutive shape knots, exact for the log-linear interpolation (:func:`subedit.model.profile.segment_moments`).

    This, with the albedo and range textures, is all the export reads of a profile.
    """
    return 2.0 * np.pi * profile.shape_segment_moments(shape)


@dataclass(frozen=True)
class BurleyFit:
    """Burley parameters per texel and channel, and the shape loss per texel."""

    albedo: np.ndarray       # (H, W, 3) A, the material's albedo
    s: np.ndarray            # (H, W, 3) shape parameter in 1/mm, render scale applied
    t: np.ndarray            # (H, W, 3) s alpha (dimensionless; what the shape determines)
    shape_loss: np.ndarray   # (H, W) relative L2 difference of the profiles
    at_bound: int            # texel-channels whose best t lies at the end of the searched range

    @property
    def d(self) -> np.ndarray:
        """Burley's distance ``d = 1 / s`` in mm."""
        return 1.0 / self.s

    def loss_summary(self) -> dict[str, float]:
        """``{"min", "avg", "max"}`` of the shape loss over the texels."""
        loss = self.shape_loss
        return {"min": float(loss.min()), "avg": float(loss.mean()), "max": float(loss.max())}


def _grid(segments: int) -> np.ndarray:
    return np.geomspace(T_MIN, T_MAX_PER_SEGMENT * segments, GRID_POINTS)


def annulus_weights(segments: int) -> np.ndarray:
    """``1 / (u_{k+1}^2 - u_k^2)``: the weights that turn annulus energies into area-weighted averages."""
    return 1.0 / np.diff(profile.shape_knots(segments) ** 2)


def _burley_annuli(t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``b_k(t) = g(t u_{k+1}) - g(t u_k)`` for ``t`` ``(..., 1)`` and knots ``u`` ``(n + 1,)``."""
    return np.diff(burley_energy(t * u), axis=-1)


def fit_shape_t(energy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Burley ``t = s alpha`` that best matches each row of annulus energies ``(N, n)``, and the
    residual ``sum_k w_k (e_k - b_k(t))^2``.

    All rows are searched on one log grid of ``t`` (a matrix product with the table of ``b``), the
    minimum refined by the parabola through its grid neighbours, then by Gauss-Newton steps in
    ``ln t``, each bounded to a grid step; blocks of :data:`BLOCK` rows go through all of it at once,
    so their temporaries stay in the CPU's caches.
    """
    energy = np.asarray(energy, dtype=np.float64)
    rows, n = energy.shape
    tables = _GridTables(n)
    t, residual = np.empty(rows), np.empty(rows)
    for start in range(0, rows, BLOCK):
        block = slice(start, start + BLOCK)
        t[block], residual[block] = _fit_block(energy[block], tables)
    return t, residual


class _GridTables:
    """What every block of :func:`fit_shape_t` shares: knots, weights, the grid and Burley's annuli on it."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.w = annulus_weights(n)
        grid = _grid(n)
        self.x_grid = np.log(grid)
        self.step = self.x_grid[1] - self.x_grid[0]
        table = _burley_annuli(grid[:, None], profile.shape_knots(n))          # (G, n)
        # The criterion F(t_g) - sum w e^2 = [w e, 1] @ [-2 b(t_g); sum w b(t_g)^2] for the whole grid: one
        # matrix product. float32 is ample to locate the minimum on the grid (its neighbours differ by
        # ~step^2 of F's scale, far above float32's resolution); the polish and the residual run in float64.
        self.table = np.ascontiguousarray(
            np.vstack([-2.0 * table.T, (table**2 * self.w).sum(axis=1)]), dtype=np.float32)  # (n + 1, G)
        k = np.arange(n, dtype=np.float64)
        self.k = k
        self.sums = np.stack([np.ones(n), k], axis=1)                          # row sums of X, of k X
        self.weighted_sums = np.stack([self.w, self.w * k, self.w * k * k], axis=1)  # of w X, w k X, w k^2 X


def _powers(x: np.ndarray, g: _GridTables) -> tuple[np.ndarray, ...]:
    """Burley's annuli at ``t = exp(x)`` as ``b_k = alpha p^k + beta q^k`` (section 7.9).

    With ``q = exp(-t / (3 n))`` and ``p = q^3``, ``g(t u_k) = 1 - p^k / 4 - 3 q^k / 4`` on the knots
    ``u_k = k / n``, so ``b_k = g(t u_(k+1)) - g(t u_k) = (1 - p) / 4 p^k + 3 (1 - q) / 4 q^k``: one
    exponential per annulus and no difference of nearly equal energies. Returns ``lam = ln q``, ``q``,
    ``p``, ``alpha``, ``beta`` per row and the ``(B, n)`` powers ``Q = q^k``, ``P = p^k``.
    """
    lam = np.exp(x) * (-1.0 / (3 * g.n))
    powers_q = np.multiply.outer(lam, g.k)
    np.exp(powers_q, out=powers_q)
    powers_p = powers_q * powers_q
    powers_p *= powers_q
    q = np.exp(lam)
    p = q * q * q
    return lam, q, p, 0.25 * (1.0 - p), 0.75 * (1.0 - q), powers_q, powers_p


def _residuals(e: np.ndarray, alpha: np.ndarray, beta: np.ndarray, powers_q: np.ndarray, powers_p: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """``r = e - b`` ``(B, n)``, and a scratch array of its shape."""
    r = powers_p * alpha[:, None]
    np.subtract(e, r, out=r)
    scratch = powers_q * beta[:, None]
    r -= scratch
    return r, scratch


def _fit_block(e: np.ndarray, g: _GridTables) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fit_shape_t` of one block of rows ``(B, n)``."""
    rows, n = e.shape
    weighted = np.empty((rows, n + 1), np.float32)
    np.multiply(e, g.w, out=weighted[:, :n], casting="same_kind")
    weighted[:, n] = 1.0
    criterion = weighted @ g.table                                             # F(t_g) - sum w e^2
    best = np.clip(np.argmin(criterion, axis=1), 1, len(g.x_grid) - 2)
    f0, f1, f2 = (np.take_along_axis(criterion, (best + k)[:, None], axis=1)[:, 0].astype(np.float64)
                  for k in (-1, 0, 1))
    bend = f0 - 2.0 * f1 + f2
    offset = np.where(bend > 0, 0.5 * (f0 - f2) / np.where(bend > 0, bend, 1.0), 0.0)
    lo, hi = g.x_grid[0], g.x_grid[-1]
    x = np.clip(g.x_grid[best] + np.clip(offset, -1.0, 1.0) * g.step, lo, hi)
    for _ in range(POLISH_STEPS):
        x = np.clip(x + _gauss_newton_step(e, x, g), lo, hi)
    *_, alpha, beta, powers_q, powers_p = _powers(x, g)
    r, _ = _residuals(e, alpha, beta, powers_q, powers_p)
    r *= r
    return np.exp(x), r @ g.w


def _gauss_newton_step(e: np.ndarray, x: np.ndarray, g: _GridTables) -> np.ndarray:
    """The Gauss-Newton step in ``x = ln t`` for ``F = sum w r^2``, ``r = e - b(t)``, bounded to a grid step.

    ``db_k / dx = (a0 + a1 k) p^k + (c0 + c1 k) q^k`` (``dq / dx = lam q``, ``dp / dx = 3 lam p``), so the
    gradient ``sum w r db`` and the curvature ``sum w db^2`` are row sums of ``w r P``, ``w r Q`` and of
    ``w P P``, ``w P Q``, ``w Q Q``, each with weights ``1, k, k^2``: small matrix products.
    """
    lam, q, p, alpha, beta, powers_q, powers_p = _powers(x, g)
    r, scratch = _residuals(e, alpha, beta, powers_q, powers_p)
    r *= g.w
    a0, a1 = -0.75 * lam * p, 3.0 * lam * alpha
    c0, c1 = -0.75 * lam * q, lam * beta
    np.multiply(r, powers_p, out=scratch)
    rp = scratch @ g.sums
    np.multiply(r, powers_q, out=scratch)
    rq = scratch @ g.sums
    gradient = a0 * rp[:, 0] + a1 * rp[:, 1] + c0 * rq[:, 0] + c1 * rq[:, 1]
    np.multiply(powers_p, powers_p, out=scratch)
    pp = scratch @ g.weighted_sums
    np.multiply(powers_p, powers_q, out=scratch)
    pq = scratch @ g.weighted_sums
    np.multiply(powers_q, powers_q, out=r)
    qq = r @ g.weighted_sums
    curvature = (a0 * a0 * pp[:, 0] + 2.0 * a0 * a1 * pp[:, 1] + a1 * a1 * pp[:, 2]
                 + 2.0 * (a0 * c0 * pq[:, 0] + (a0 * c1 + a1 * c0) * pq[:, 1] + a1 * c1 * pq[:, 2])
                 + c0 * c0 * qq[:, 0] + 2.0 * c0 * c1 * qq[:, 1] + c1 * c1 * qq[:, 2])
    # F'(x) = -2 sum w r db, its Gauss-Newton curvature 2 sum w db^2: the step is their ratio.
    return np.clip(gradient / np.maximum(curvature, 1e-300), -g.step, g.step)


def fit_burley(material: SubEditMaterial) -> BurleyFit:
    """Fit Burley's normalised diffusion to every texel and channel of ``material`` (module docstring).

    ``A`` is the albedo texture (energy preserved); ``s = t / (alpha * scale)``, so the render-time
    ``subedit:scale`` is carried into the exported distances.
    """
    height, width = material.height, material.width
    n = material.shape_segments  # the annuli between the shape's own knots
    shapes = material.shape.reshape(-1, n + 1)
    t, residual, norm2 = (np.empty(len(shapes)) for _ in range(3))
    w = annulus_weights(n)

    def fit_rows(start: int) -> None:
        energy = shape_annulus_energy(shapes[start:start + CHUNK])
        if not np.all(np.isfinite(energy)):
            raise InputError("the material's shape texture has non-finite or negative values")
        t[start:start + CHUNK], residual[start:start + CHUNK] = fit_shape_t(energy)
        norm2[start:start + CHUNK] = (energy**2 * w).sum(axis=1)

    # numpy releases the GIL in its array loops, so the rows' chunks run in parallel threads; each
    # row's result depends on that row alone, so the threads change nothing but the time. BLAS runs
    # on one thread meanwhile: the chunks already fill the cores, and OpenBLAS's own threads, woken
    # for every block's matrix products and spinning between them, took as much CPU as the fit itself.
    one_blas_thread = threadpool_limits(limits=1, user_api="blas") if threadpool_limits else nullcontext()
    with one_blas_thread, ThreadPoolExecutor(max_workers=cores.threads()) as pool:
        list(pool.map(fit_rows, range(0, len(shapes), CHUNK)))
    grid = _grid(n)
    at_bound = int(np.count_nonzero((t <= grid[0] * (1 + 1e-9)) | (t >= grid[-1] * (1 - 1e-9))))
    t = t.reshape(height, width, 3)
    alpha = material.range.astype(np.float64)
    albedo = material.albedo.astype(np.float64)
    # Per channel, area-weighted squared profiles are (C / alpha)^2 / pi times the shape sums.
    scale2 = (albedo / alpha) ** 2
    num = (scale2 * residual.reshape(height, width, 3)).sum(axis=-1)
    den = (scale2 * norm2.reshape(height, width, 3)).sum(axis=-1)
    loss = np.sqrt(np.divide(num, den, out=np.zeros_like(num), where=den > 0))
    s = t / (alpha * float(material.scale))
    return BurleyFit(albedo=albedo, s=s, t=t, shape_loss=loss, at_bound=at_bound)


def burley_shape(t: np.ndarray, segments: int) -> np.ndarray:
    """A normalised SubEdit shape ``(..., n + 1)`` whose annulus energies are Burley's for ``t = s alpha``.

    The last knot is Burley's own value at ``u = 1``; then each knot inward is solved (bisection in
    ``ln S``) so that its segment holds Burley's share ``b_k(t) / g(t)`` of the energy within alpha.
    Solving inward is well conditioned: a segment's energy is dominated by its larger, inner end.
    Burley's profile as the representation resolves it, for tests and benchmarks.
    """
    t = np.asarray(t, dtype=np.float64)
    u = profile.shape_knots(segments)
    total = burley_energy(t)
    target = _burley_annuli(t[..., None], u) / total[..., None]
    log_s = np.zeros(t.shape + (segments + 1,))
    # Burley's S(u) = alpha^2 R(alpha u) / A at u = 1, renormalised to the energy kept within alpha.
    log_s[..., -1] = np.log(t * (np.exp(-t) + np.exp(-t / 3.0)) / (8.0 * np.pi) / total)
    for k in range(segments - 1, -1, -1):
        log_s[..., k] = _solve_inner_knot(log_s[..., k + 1], target[..., k], u[k], u[k + 1])
    shape = np.exp(log_s)
    return shape / profile.shape_integral(shape)[..., None]


def _solve_inner_knot(outer: np.ndarray, target: np.ndarray, u0: float, u1: float) -> np.ndarray:
    """The log value at ``u0`` giving segment ``[u0, u1]`` the energy ``target``, its log value at
    ``u1`` being ``outer`` (bisection; the energy grows with the inner value)."""
    lo, hi = outer - 1.0, outer + 80.0
    for _ in range(64):  # 81 / 2^64: far below float64 resolution of the knot
        mid = 0.5 * (lo + hi)
        pair = np.stack([mid, outer], axis=-1)
        e = 2.0 * np.pi * profile.segment_moments(pair, np.array([u0, u1]))[..., 0]
        low = e < target
        lo, hi = np.where(low, mid, lo), np.where(low, hi, mid)
    return 0.5 * (lo + hi)
