"""Soft selection by scribbles: AppProp edit propagation (An and Pellacini 2008) with the SubEdit profile distance.

docs/design.md section 4, paper section 5.2. A user marks a few texels with values in [0, 1] (1:
"select this", 0: "not this"); every texel gets a soft mask value by minimising AppProp's energy

    E(e) = sum_i sum_j w_j z_ij (e_i - g_j)^2  +  lam sum_i sum_j z_ij (e_i - e_j)^2,
    z_ij = exp(-d^2(i, j) / sigma_a) exp(-|x_i - x_j|^2 / sigma_s),

with ``w_j`` the number of scribbles on texel ``j`` (0 for most texels), ``g_j`` their mean
value, ``d^2`` an appearance distance and ``x`` texel positions. Both sigmas are variance-like
scales: each divides a *squared* distance directly (``sigma_a`` in the units of ``d^2``,
``sigma_s`` in texels^2), exactly as docs/design.md section 4.1 writes the affinity.

Appearance enters only through a feature embedding whose squared Euclidean distances are the
appearance distance, so one solver serves both metrics the paper compares in Figure 7:

* :func:`profile_features`: the SubEdit profile distance ``d^2(x, y) = int ||P_x(r) - P_y(r)||^2
  r dr`` (channels summed; :func:`subedit.model.profile.profile_distance2` is its exact closed form),
  by Gauss-Legendre quadrature on each radial segment;
* :func:`bssrdf_features`: the raw-BSSRDF distance ``d_b^2(x, y) = sum_d ||Rd(x, x + d) -
  Rd(y, y + d)||^2`` over the capture stencil, the measured slice of each point.

:func:`propagate` solves the energy with a Nystrom approximation of ``Z`` and the Woodbury
identity in ``O(m k^2)`` (equations in its docstring); :func:`soft_selection` is the
material-level entry point.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..model import profile
from ..model.material import SubEditMaterial
from ..model.stencil import StencilTensor

#: Landmark points of the Nystrom approximation (the rank ``k`` of ``Z ~ U A^+ U^T``). At 128 a
#: 256 x 256 selection takes about 1.2 s on two cores (benchmarks/selection.py, goal 2 s); on a
#: 64 x 64 demo material its mask is within 5e-4 (mean) and 0.03 (max) of the dense solve, where
#: rank 64 is within 4e-3 and 0.2.
DEFAULT_RANK = 128

#: Gauss-Legendre nodes per radial segment of the profile features (see :func:`quadrature`).
DEFAULT_ORDER = 4

#: Default ``sigma_a`` = this times the mean of ``d^2`` over all pairs of points (see
#: :func:`default_select_sigma`).
SELECT_SIGMA_SCALE = 0.1

#: Default ``sigma_s`` = (this times the material's larger side, in texels)^2 (see
#: :func:`default_spatial_sigma`).
SPATIAL_FRACTION = 0.5

#: Eigenvalues of the landmark block ``A`` below this fraction of the largest are dropped from
#: its pseudo-inverse. Gaussian affinity matrices are numerically rank-deficient; ``sqrt(eps)``
#: balances the truncation error (``~ rcond ||A||``) against the rounding error that small
#: kept eigenvalues amplify in ``U A^+ U^T`` (``~ eps / rcond``).
PINV_RCOND = 1e-8

#: Points per chunk when building affinity columns (bounds the ``(chunk, k)`` temporaries).
CHUNK_POINTS = 1 << 14

#: Exponents below this become exact zeros (profile features and affinities): ``e^-340 ~ 1e-148``
#: is far below anything a distance or a mask resolves, and numpy's ``exp`` takes a slow path
#: about 4x slower for arguments that underflow (measured: 4e6 values at -720 take 0.11 s, at
#: -inf 0.03 s), which far-apart pairs at the default ``sigma_a`` often are.
UNDERFLOW_EXPONENT = -340.0


# --------------------------------------------------------------------------- features


def quadrature(max_radius: float, segments: int, order: int = DEFAULT_ORDER) -> tuple[np.ndarray, np.ndarray]:
    """Nodes ``r_g`` (mm) and weights of ``order``-point Gauss-Legendre on each radial segment, ``(n order,)`` each.

    ``ln P`` is linear on each segment ``[r_k, r_k+1]``, so the integrand ``(P_x - P_y)^2 r`` is
    smooth there (kinks only at knots) and per-segment Gauss is the natural rule; no node sits on
    ``r = 0``, so every weight ``w_g r_g`` is positive.
    """
    if order < 1:
        raise InputError(f"quadrature order {order} must be at least 1")
    t, w = np.polynomial.legendre.leggauss(order)
    h = max_radius / segments
    nodes = (np.arange(segments)[:, None] + 0.5 * (t[None, :] + 1.0)) * h
    return nodes.ravel(), np.tile(0.5 * h * w, segments)


def log_profile_features(phat: np.ndarray, max_radius: float, order: int = DEFAULT_ORDER) -> np.ndarray:
    """Embedding ``(..., 3 n order)`` of log profiles ``(..., 3, n + 1)``: ``P_c(r_g) sqrt(w_g r_g)`` per channel.

    Squared Euclidean distances between embeddings are the Gauss-Legendre estimate of
    ``int_0^rs ||P_x - P_y||^2 r dr``, i.e. of :func:`subedit.model.profile.profile_distance2`. The
    rule is exact for polynomials of degree ``2 order - 1``. Expanding the square, each segment
    integrates ``P_x^2 r``, ``P_x P_y r`` and ``P_y^2 r``; where ``ln P`` drops by ``delta`` over the
    segment, each carries a relative error of about ``c (2 delta)^(2 order)``, ``c = (order!)^4 /
    ((2 order + 1) ((2 order)!)^3)`` (``5.6e-10`` at order 4): below ``1e-6`` for ``delta < 1.3``,
    ``1e-3`` at ``delta = 3``. So the error in ``d^2`` is at most about ``2 c (2 delta)^(2 order)
    (|P_x|^2 + |P_y|^2)`` with ``|P|^2 = int P^2 r dr``, ``delta`` taken where the energy is (steep
    tails beyond the range hold none): 1e-7 of that scale on the demo material (tests).
    """
    phat = np.asarray(phat, dtype=np.float64)
    n = phat.shape[-1] - 1
    r, w = quadrature(max_radius, n, order)
    # ln P is linear in the knot values, so its interpolation at fixed radii is one matrix; build
    # it by interpolating the unit vectors with profile.eval_log_profile (the rule
    # profile_distance2 integrates exactly), then one matmul replaces a per-texel gather.
    basis = profile.eval_log_profile(np.eye(n + 1)[:, None, :], r, max_radius)  # (n + 1, G)
    # The floor keeps -inf knots from making 0 * inf = nan in the matmul.
    log_p = np.maximum(phat, UNDERFLOW_EXPONENT) @ basis
    log_p[log_p <= UNDERFLOW_EXPONENT] = -np.inf
    features = np.exp(log_p, out=log_p)
    features *= np.sqrt(w * r)
    return features.reshape(*phat.shape[:-2], -1)


def profile_features(material: SubEditMaterial, order: int = DEFAULT_ORDER) -> np.ndarray:
    """Profile-distance embedding ``(m, 3 n order)`` of a material's texels in point order ``i = y W + x``.

    Uses ``material.log_profiles()`` on the radial knots rather than ``(C, alpha, S)`` through
    :func:`subedit.model.profile.eval_params_profile`: the log profiles are what
    :func:`subedit.model.profile.profile_distance2` integrates, they are log-linear on a grid shared by
    all texels (so per-segment quadrature is accurate, see :func:`log_profile_features`), while the
    parametric form has kinks on each texel's own grid ``k alpha / n`` and a jump to 0 at ``alpha``.
    The radial knots run to ``maxRadius`` or, where an edit made ranges longer, to the longest range,
    so the distance sees every profile whole.
    """
    radius = max(material.max_radius, float(material.range.max()))
    phat = profile.params_to_log_profile(material.albedo, material.range, material.shape, radius)
    return log_profile_features(phat.reshape(-1, *phat.shape[2:]), radius, order)


def bssrdf_features(tensor: StencilTensor) -> np.ndarray:
    """Raw-BSSRDF embedding ``(m, 3 K)``: each point's measured slice ``Rd(x, x + d_k)``, invalid entries 0.

    Squared distances are ``d_b^2(x, y) = sum_k ||Rd(x, x + d_k) - Rd(y, y + d_k)||^2`` (channels
    summed), the paper's integral over offsets up to the constant area element ``h^2``, which the
    data-relative default ``sigma_a`` absorbs. Invalid entries (outside the sample, not captured,
    non-positive, saturated) count as ``Rd = 0`` rather than being masked: a Euclidean embedding
    needs one fixed vector per point, and under shot noise a non-positive sample means no photon
    arrived, whose best estimate is about 0. Points within ``rs`` of the sample's edge lose part of
    their slice this way; compare metrics away from the edge.
    """
    rd = np.where(tensor.valid, tensor.rd, 0.0).astype(np.float64)
    return rd.reshape(tensor.num_points, -1)


def point_coordinates(width: int, height: int) -> np.ndarray:
    """Texel positions ``(m, 2)`` ``(x, y)`` in texels, in point order ``i = y W + x``."""
    i = np.arange(width * height)
    return np.stack([i % width, i // width], axis=1).astype(np.float64)


# --------------------------------------------------------------------------- scales


def default_select_sigma(features: np.ndarray) -> float:
    """``sigma_a`` = :data:`SELECT_SIGMA_SCALE` times the mean of ``d^2`` over all ordered pairs of points.

    The mean has the closed form ``2 sum_f Var(F_f)`` (the features' total variance, twice), so it
    costs ``O(m F)``, needs no sampling and is deterministic. Unlike the median it does not
    collapse to the noise level when one appearance covers most of the surface (the median pair
    is then a same-appearance pair). A pair at the mean distance, typically two different
    appearances, keeps ``e^-10 ~ 5e-5`` of its affinity and pairs within 10 % of it in ``d^2``
    keep ``>= e^-1``. With the mean itself (scale 1) different appearances keep ``~e^-2`` each,
    and summed over many points that leaks: on a two-wax material the mask fell to 0.69 on the
    scribbled wax and rose to 0.34 on the other (0.99999 and 5e-9 at 0.1); on the Figure 7 stone
    test both metrics classified best at scales 0.03-0.1. Returns 1 for constant features.
    """
    f = np.asarray(features, dtype=np.float64)
    mean_d2 = 2.0 * float(f.var(axis=0).sum())
    return SELECT_SIGMA_SCALE * mean_d2 if mean_d2 > 0 else 1.0


def default_spatial_sigma(width: int, height: int) -> float:
    """``sigma_s`` = ``(SPATIAL_FRACTION max(W, H))^2`` texels^2: half the larger side is one "length".

    Selections are appearance-driven (the paper's Figure 7 picks every blue particle, not the
    ones near the scribble), so the spatial term is weak: texels half the sample apart keep
    ``e^-1`` of their appearance affinity, opposite sides of a square ``e^-4``, and it only breaks
    ties between far-apart regions of equal appearance.
    """
    return float((SPATIAL_FRACTION * max(width, height)) ** 2)


# --------------------------------------------------------------------------- solver


def affinity(features: np.ndarray, xy: np.ndarray, columns: np.ndarray, select_sigma: float,
             spatial_sigma: float) -> np.ndarray:
    """Columns ``Z[:, columns]`` ``(m, k)`` of the affinity ``exp(-d^2 / sigma_a) exp(-|x_i - x_j|^2 / sigma_s)``.

    Both squared distances are expanded as ``|a|^2 + |b|^2 - 2 a . b`` (one matmul per chunk;
    float64 so that small distances between similar points survive the cancellation) and
    clamped at 0 before the exponential.
    """
    out = np.empty((len(features), len(columns)), dtype=np.float64)
    f_cols, xy_cols = features[columns], xy[columns]
    f_norms = np.einsum("mf,mf->m", features, features)
    xy_norms = np.einsum("mf,mf->m", xy, xy)
    for start in range(0, len(features), CHUNK_POINTS):
        stop = min(start + CHUNK_POINTS, len(features))
        d2 = features[start:stop] @ f_cols.T
        d2 *= -2.0
        d2 += f_norms[start:stop, None]
        d2 += f_norms[columns][None, :]
        np.maximum(d2, 0.0, out=d2)
        s2 = xy[start:stop] @ xy_cols.T
        s2 *= -2.0
        s2 += xy_norms[start:stop, None]
        s2 += xy_norms[columns][None, :]
        np.maximum(s2, 0.0, out=s2)
        d2 *= -1.0 / select_sigma
        s2 *= -1.0 / spatial_sigma
        d2 += s2
        d2[d2 < UNDERFLOW_EXPONENT] = -np.inf
        np.exp(d2, out=out[start:stop])
    return out


def choose_landmarks(m: int, scribbled: np.ndarray, rank: int, seed: int) -> np.ndarray:
    """Landmark points ``(k,)``: every scribbled point first, then seeded random others up to ``rank``.

    Scribbled points are always landmarks because Nystrom reproduces the landmark rows and
    columns of ``Z`` exactly: the data term (``Z W g`` and ``diag(Z w)``), which carries what the
    user asked for, then has no approximation error, and a small scribbled region cannot be
    missed by the random sample. With more scribbled texels than ``rank``, all of them are used
    (``k > rank``).
    """
    rng = np.random.default_rng(seed)
    free = np.ones(m, bool)  # the texels not scribbled, in order: setdiff1d's result without its sort
    free[scribbled] = False
    others = np.flatnonzero(free)
    extra = rng.choice(others, size=min(max(rank - len(scribbled), 0), len(others)), replace=False)
    return np.concatenate([scribbled, np.sort(extra)]).astype(np.int64)


def aggregate_scribbles(index: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distinct scribbled points, their weights ``w`` (scribble count) and mean values ``g``.

    ``c`` scribbles with values ``g_t`` on one point contribute ``sum_t (e - g_t)^2 = c (e -
    mean g)^2 + const`` to the energy, so count and mean say everything the energy needs.
    ``values`` is ``(S,)`` or ``(S, C)`` (several quantities propagated at once); ``g`` matches.
    """
    points, inverse, counts = np.unique(index, return_inverse=True, return_counts=True)
    values = np.asarray(values, dtype=np.float64)
    sums = np.zeros((len(points), *values.shape[1:]))
    np.add.at(sums, inverse.ravel(), values)
    return points, counts.astype(np.float64), sums / counts.reshape(-1, *([1] * (values.ndim - 1)))


def _check_propagate_inputs(features, xy, index, values, select_sigma, spatial_sigma, rank, lam, unit=True):
    """Validate :func:`propagate`'s arguments, naming the one at fault; return them as arrays."""
    features = np.asarray(features, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    if features.ndim != 2 or len(features) == 0:
        raise InputError(f"features must be (m, F) with m >= 1, not {features.shape}")
    if xy.shape != (len(features), 2):
        raise InputError(f"xy {xy.shape} must be (m, 2) with m = {len(features)} like the features")
    index = np.asarray(index)
    values = np.asarray(values, dtype=np.float64)
    if index.ndim != 1 or index.size == 0 or index.dtype.kind not in "iu":
        raise InputError(f"scribble_index must be a non-empty 1-D integer array, not {index.dtype} {index.shape}")
    if values.shape[:1] != index.shape or values.ndim > 2:
        raise InputError(f"{len(values)} scribble values for {len(index)} scribbled points: lengths differ")
    if index.min() < 0 or index.max() >= len(features):
        raise InputError(f"scribble_index holds points outside 0..{len(features) - 1}")
    if unit and not np.all((values >= 0.0) & (values <= 1.0)):
        raise InputError("scribble values must lie in [0, 1]")
    if not np.all(np.isfinite(values)):
        raise InputError("scribble values must be finite")
    for name, value in (("select_sigma", select_sigma), ("spatial_sigma", spatial_sigma)):
        if not (np.isfinite(value) and value > 0):
            raise InputError(f"{name} must be a positive finite number, not {value!r}")
    if not (isinstance(rank, (int, np.integer)) and rank >= 1):
        raise InputError(f"rank must be a positive integer, not {rank!r}")
    if lam is not None and not (np.isfinite(lam) and lam >= 0):
        raise InputError(f"lam must be a non-negative finite number or None, not {lam!r}")
    return features, xy, index.astype(np.int64), values


def nystrom_factor(u: np.ndarray, landmark_block: np.ndarray) -> np.ndarray:
    """``V`` ``(m, k')`` with ``V V^T = U A^+ U^T``: ``V = U Phi Lambda^(-1/2)``.

    ``A = Phi Lambda Phi^T``; eigenvalues at or below :data:`PINV_RCOND` of the largest are dropped.
    """
    a = 0.5 * (landmark_block + landmark_block.T)  # exactly symmetric for eigh
    eigenvalues, phi = np.linalg.eigh(a)
    keep = eigenvalues > PINV_RCOND * eigenvalues[-1]
    return u @ (phi[:, keep] / np.sqrt(eigenvalues[keep]))


def propagate(features: np.ndarray, xy: np.ndarray, scribble_index: np.ndarray, scribble_values: np.ndarray,
              select_sigma: float, spatial_sigma: float, rank: int = DEFAULT_RANK, lam: float | None = None,
              seed: int = 0) -> np.ndarray:
    """Soft mask ``(m,)`` in [0, 1] minimising AppProp's energy (module docstring) by Nystrom + Woodbury.

    ``features`` ``(m, F)`` embed the appearance distance (``d^2 = |f_i - f_j|^2``), ``xy`` ``(m, 2)``
    are positions in texels, ``scribble_index`` the scribbled points (repeats allowed, see
    :func:`aggregate_scribbles`) with ``scribble_values`` in [0, 1]. ``lam`` defaults to An and
    Pellacini's ``sum_j w_j / m``, which balances the data and smoothness terms. Deterministic
    for a ``seed`` (which only picks the random landmarks).

    Setting half the gradient of ``E`` to zero (the double sum counts each pair twice, hence 2 lam):

        sum_j w_j z_ij (e_i - g_j) + 2 lam sum_j z_ij (e_i - e_j) = 0
        =>  (D_w + 2 lam (D_z - Z)) e = Z W g,   D_w = diag(Z w), D_z = diag(Z 1), W = diag(w).

    Nystrom, with landmarks ``L`` (:func:`choose_landmarks`, scribbled points included):
    ``U = Z[:, L]`` ``(m, k)``, ``A = Z[L, L]``, ``Z ~ U A^+ U^T = V V^T`` (:func:`nystrom_factor`).
    The data term is exact (``Z W g`` and ``Z w`` use only scribbled columns, which are columns of
    ``U``); ``D_z = diag(V (V^T 1))``. With the diagonal ``K = D_w + 2 lam D_z`` the system is
    ``(K - 2 lam V V^T) e = b``, ``b = Z W g``; scaling by ``K^(1/2)`` on both sides,

        Q = sqrt(2 lam) K^(-1/2) V,   c = K^(-1/2) b,
        e = K^(-1/2) (I - Q Q^T)^(-1) c = K^(-1/2) (c + Q (I_k - Q^T Q)^(-1) Q^T c)   (Woodbury),

    ``O(m k^2)`` for ``Q^T Q`` plus ``O(m k F)`` for ``U``, then ``e`` is clipped to [0, 1].
    """
    features, xy, index, values = _check_propagate_inputs(features, xy, scribble_index, scribble_values,
                                                          select_sigma, spatial_sigma, rank, lam)
    if values.ndim != 1:
        raise InputError(f"scribble values must be one per scribble, not shape {values.shape}")
    e = propagate_values(features, xy, index, values[:, None], select_sigma, spatial_sigma, rank, lam, seed)
    return np.clip(e[:, 0], 0.0, 1.0)


def propagate_values(features: np.ndarray, xy: np.ndarray, scribble_index: np.ndarray,
                     scribble_values: np.ndarray, select_sigma: float, spatial_sigma: float,
                     rank: int = DEFAULT_RANK, lam: float | None = None, seed: int = 0) -> np.ndarray:
    """AppProp's minimiser ``(m, C)`` for ``C`` quantities at once, unclipped: :func:`propagate`'s solve
    with ``scribble_values`` ``(S, C)`` of any finite values (e.g. one indicator column per
    hallucination assignment, :mod:`subedit.edit.hallucinate`).

    The energy is separable in the columns and its minimiser linear in ``g``, so the columns share
    the affinities, the Nystrom factor and the Woodbury inverse; and since ``g = 1`` gives ``e = 1``
    exactly (``(D_w + 2 lam (D_z - Z)) 1 = D_w 1 = Z W 1``, in the approximation too), indicator
    columns sum to 1 at every point.
    """
    features, xy, index, values = _check_propagate_inputs(features, xy, scribble_index, scribble_values,
                                                          select_sigma, spatial_sigma, rank, lam, unit=False)
    if values.ndim != 2:
        raise InputError(f"scribble values must be (S, C), not shape {values.shape}")
    m = len(features)
    points, w, g = aggregate_scribbles(index, values)
    lam = float(w.sum() / m) if lam is None else float(lam)
    landmarks = choose_landmarks(m, points, rank, seed)
    u = affinity(features, xy, landmarks, select_sigma, spatial_sigma)
    u_scribbled = u[:, :len(points)]  # the exact columns Z[:, points] (scribbled points come first)
    b = u_scribbled @ (w[:, None] * g)
    d_w = u_scribbled @ w
    if lam == 0.0:
        # No smoothness term: each point is the affinity-weighted mean of the scribble values.
        return b / np.maximum(d_w, np.finfo(np.float64).tiny)[:, None]
    v = nystrom_factor(u, u[landmarks])
    d_z = v @ v.sum(axis=0)
    # Row sums of V V^T are positive in practice; the floor only guards a pathological
    # approximation (negative row sums) from making K^(-1/2) undefined.
    k_diag = d_w + 2.0 * lam * d_z
    k_diag = np.maximum(k_diag, 1e-12 * k_diag.max())
    scale = 1.0 / np.sqrt(k_diag)
    q = v * (np.sqrt(2.0 * lam) * scale)[:, None]
    c = scale[:, None] * b
    inner = np.eye(q.shape[1]) - q.T @ q
    return scale[:, None] * (c + q @ np.linalg.solve(inner, q.T @ c))


# --------------------------------------------------------------------------- material level


def scribble_texels(points: np.ndarray, values: np.ndarray, width: int, height: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Point indices ``y W + x`` of texel coordinates ``(S, 2)`` and their values, validated.

    Coordinates are continuous texel coordinates, ``x`` right and ``y`` down: texel ``(x, y)``
    covers ``[x, x + 1) x [y, y + 1)`` (its centre at ``x + 0.5``, as in ``texel_st``), so integer
    coordinates name texels directly and the material spans ``[0, W) x [0, H)``.
    """
    points = np.asarray(points, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if points.size == 0:
        raise InputError("no scribble points: give at least one (x, y) texel coordinate")
    if points.ndim != 2 or points.shape[1] != 2:
        raise InputError(f"scribble points must be (S, 2) texel coordinates (x, y), not shape {points.shape}")
    if values.ndim != 1 or len(values) != len(points):
        raise InputError(f"{values.size} scribble values for {len(points)} scribble points: lengths differ")
    if not np.all(np.isfinite(points)):
        raise InputError("scribble points must be finite texel coordinates")
    outside = (points[:, 0] < 0) | (points[:, 0] >= width) | (points[:, 1] < 0) | (points[:, 1] >= height)
    if outside.any():
        x, y = points[np.argmax(outside)]
        raise InputError(f"scribble point ({x:g}, {y:g}) is outside the {width} x {height} material "
                         f"(texel coordinates span [0, {width}) x [0, {height}))")
    if not np.all((values >= 0.0) & (values <= 1.0)):
        bad = values[~((values >= 0.0) & (values <= 1.0))][0]
        raise InputError(f"scribble value {bad:g} is outside [0, 1]")
    texel = np.floor(points).astype(np.int64)
    return texel[:, 1] * width + texel[:, 0], values


def soft_selection(material: SubEditMaterial, points: np.ndarray, values: np.ndarray,
                   select_sigma: float | None = None, spatial_sigma: float | None = None,
                   rank: int = DEFAULT_RANK, seed: int = 0) -> np.ndarray:
    """Soft selection mask ``(H, W)`` float32 in [0, 1] from scribbles on a material, by profile distance.

    ``points`` ``(S, 2)`` are texel coordinates (see :func:`scribble_texels`), ``values`` ``(S,)``
    in [0, 1]. ``select_sigma`` (units of ``d^2``: ``P^2 r dr`` is 1/mm^2) defaults to
    :func:`default_select_sigma` of the material's profile features, ``spatial_sigma`` (texels^2)
    to :func:`default_spatial_sigma`; both divide squared distances directly.
    """
    index, values = scribble_texels(points, values, material.width, material.height)
    features = profile_features(material)
    select_sigma = default_select_sigma(features) if select_sigma is None else select_sigma
    spatial_sigma = default_spatial_sigma(material.width, material.height) if spatial_sigma is None \
        else spatial_sigma
    xy = point_coordinates(material.width, material.height)
    mask = propagate(features, xy, index, values, select_sigma, spatial_sigma, rank=rank, seed=seed)
    return mask.reshape(material.height, material.width).astype(np.float32)
