"""Scattering-profile math of the SubEdit representation (docs/design.md section 2 and 3).

Every function works on arrays of profiles whose last axis holds the ``n + 1`` knots of one
channel's profile, ``(..., n + 1)``; any leading axes (texels, channels) broadcast. Radii are
in millimetres, profiles in 1/mm^2.

Two forms of the same profile appear throughout:

* the **log profile** ``Phat`` on radial knots ``r_k = k rs / n``: ``ln P`` piecewise linear
  in ``r`` (paper eq. 5), the form the fitter solves for;
* the **appearance parameters** ``(C, alpha, S)`` of paper section 5.1:
  ``P(r) = C / alpha^2 S(r / alpha)`` with the albedo ``C = 2 pi int P(r) r dr``, the range
  ``alpha`` (largest ``r`` with ``P >= eps max P``) and the normalised, non-increasing shape
  ``S`` on knots ``u_k = k / n`` of ``[0, 1]``, interpolated in the log domain like ``Phat``
  and zero beyond ``u = 1``, so that ``2 pi int_0^1 S(u) u du = 1`` exactly.

Integrals of log-linear segments are evaluated in closed form, so albedo, normalisation and
profile distance carry no quadrature error; the only approximation in a round trip
``Phat -> (C, alpha, S) -> Phat`` is the resampling between the two knot grids.
"""

from __future__ import annotations

import math

import numpy as np

#: Relative threshold that defines the scattering range: ``P(alpha) = RANGE_EPS * max P``.
RANGE_EPS = 1e-4

#: Shapes are clamped to this fraction of their peak before taking logs, so that an edit
#: driving a knot to zero or below stays representable in the log domain.
SHAPE_FLOOR = 1e-12


def knots(max_radius: float, segments: int) -> np.ndarray:
    """Radial knot positions ``r_k = k rs / n`` in mm, ``k = 0..n``."""
    return np.linspace(0.0, max_radius, segments + 1)


def segment_weights(r: np.ndarray, max_radius: float, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Segment index ``k = floor(r n / rs)`` and weight ``w = r n / rs - k`` (docs/design.md section 2).

    ``k`` is clamped to ``n - 1`` so that ``r = rs`` falls on the last knot with ``w = 1``.
    """
    t = np.asarray(r, dtype=np.float64) * (segments / max_radius)
    k = np.clip(np.floor(t), 0, segments - 1).astype(np.int64)
    return k, t - k


def _interp_last_axis(values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values[..., :]`` at fractional knot positions ``t`` (broadcast)."""
    values = np.asarray(values, dtype=np.float64)
    n = values.shape[-1] - 1
    t = np.asarray(t, dtype=np.float64)
    k = np.clip(np.floor(t), 0, n - 1).astype(np.intp)
    w = t - k
    # Both ends by one flat take each (a row's offset plus its segment), not take_along_axis over the values
    # broadcast to every position: the same elements, read without an index array per axis.
    lead = values.shape[:-1]
    index = (np.arange(math.prod(lead), dtype=np.intp) * (n + 1)).reshape(lead) + k
    flat = np.ascontiguousarray(values).reshape(-1)
    lo, hi = np.take(flat, index), np.take(flat, index + 1)
    return (1.0 - w) * lo + w * hi


def eval_log_profile(phat: np.ndarray, r: np.ndarray, max_radius: float) -> np.ndarray:
    """``Phat(r)`` of paper eq. 5; ``r`` broadcasts against ``phat[..., 0]``; ``-inf`` beyond ``rs``."""
    n = np.shape(phat)[-1] - 1
    r = np.asarray(r, dtype=np.float64)
    out = _interp_last_axis(phat, r * (n / max_radius))
    return np.where((r >= 0.0) & (r <= max_radius), out, -np.inf)


def eval_profile(phat: np.ndarray, r: np.ndarray, max_radius: float) -> np.ndarray:
    """``P(r) = exp Phat(r)`` in 1/mm^2; zero beyond ``rs``."""
    return np.exp(eval_log_profile(phat, r, max_radius))


def bssrdf(phat_in: np.ndarray, phat_out: np.ndarray, r: np.ndarray, max_radius: float) -> np.ndarray:
    """``Rd(xi, xo) = sqrt(P_xi(r) P_xo(r))`` (paper eq. 3-4), symmetric by construction."""
    return np.exp(0.5 * (eval_log_profile(phat_in, r, max_radius) + eval_log_profile(phat_out, r, max_radius)))


def _expm1_over_x(x: np.ndarray) -> np.ndarray:
    """``(e^x - 1) / x``, stable at ``x -> 0``."""
    x = np.asarray(x, dtype=np.float64)
    small = np.abs(x) < 1e-4
    xs = np.where(small, 1.0, x)
    out = np.asarray(np.expm1(xs) / xs)
    if np.any(small):  # the series only where needed: evaluated everywhere it cost most of the time
        xs = x[small]
        out[small] = 1.0 + xs / 2.0 + xs * xs / 6.0
    return out


def _moment1_factor(x: np.ndarray) -> np.ndarray:
    """``int_0^1 e^(x t) t dt = (e^x (x - 1) + 1) / x^2``, stable at ``x -> 0``."""
    x = np.asarray(x, dtype=np.float64)
    small = np.abs(x) < 1e-3
    xs = np.where(small, 1.0, x)
    out = np.asarray((np.exp(xs) * (xs - 1.0) + 1.0) / (xs * xs))
    if np.any(small):  # the series only where needed (x**3 on every element was most of segment_moments)
        xs = x[small]
        out[small] = 0.5 + xs / 3.0 + xs * xs / 8.0 + xs**3 / 30.0
    return out


def segment_moments(log_values: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``int exp(f(x)) x dx`` over each segment of a log-linear ``f`` given on knots ``x``.

    ``log_values`` is ``(..., n + 1)``, ``x`` the ``n + 1`` knot positions (broadcast); the
    result has ``n`` entries on the last axis. Closed form: with ``f`` going from ``a`` to
    ``b`` over ``[x0, x0 + L]``, the integral is ``e^a L (x0 E1(b - a) + L E2(b - a))`` with
    ``E1(s) = (e^s - 1)/s`` and ``E2(s) = (e^s (s - 1) + 1)/s^2``.
    """
    f = np.asarray(log_values, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    a, b = f[..., :-1], f[..., 1:]
    x0, length = x[..., :-1], np.diff(x, axis=-1)
    s = b - a
    # A segment whose start is -inf (a zero profile) contributes nothing.
    s = np.where(np.isfinite(s), s, 0.0)
    return np.exp(a) * length * (x0 * _expm1_over_x(s) + length * _moment1_factor(s))


def albedo(phat: np.ndarray, max_radius: float, axis: int = -1) -> np.ndarray:
    """Albedo ``C = 2 pi int_0^rs P(r) r dr`` of log profiles (docs/design.md section 3, 2 pi convention).

    ``axis`` holds the ``n + 1`` knots (default the last). :func:`segment_moments` on the uniform radial
    knots, summed by :func:`_knot_moments` in blocks of :data:`SHAPE_BLOCK` profiles, knot-major: a
    profile set already knot-major (``axis=0``, contiguous) is read in place.
    """
    phat = np.moveaxis(np.asarray(phat, dtype=np.float64), axis, 0)
    n = phat.shape[0] - 1
    columns = phat.reshape(n + 1, -1)
    total = np.empty(columns.shape[1])
    for start in range(0, len(total), SHAPE_BLOCK):
        block = np.ascontiguousarray(columns[:, start:start + SHAPE_BLOCK])
        total[start:start + SHAPE_BLOCK] = _knot_moments(block, max_radius / n)
    return (2.0 * np.pi * total).reshape(phat.shape[1:])[()]


def _knot_moments(f: np.ndarray, h: float) -> np.ndarray:
    """``int_0^rs e^f(r) r dr`` of knot-major log profiles ``(n + 1, B)`` on the knots ``k h``: ``(B,)``.

    With ``x0 = k h`` and ``L = h`` a segment's moment (:func:`segment_moments`) is ``e^a h^2 (k E1(s) +
    E2(s))``, ``s = b - a``, ``E1 = (e^s - 1) / s`` and ``E2 = (e^s (s - 1) + 1) / s^2 = ((e^s - 1)(s - 1) + s)
    / s^2``: both from one ``expm1``, E2's numerator cancelling to ``O(eps / s)`` relative (``O(eps / s^2)``
    as ``e^s (s - 1) + 1``); their series where ``|s| < 1e-3``. A segment whose ``s`` is not finite (a zero
    profile's ``-inf`` knots) is taken as flat, as :func:`segment_moments` takes it.
    """
    a = f[:-1]
    with np.errstate(invalid="ignore", over="ignore"):
        s = f[1:] - a
        if not np.isfinite(s.sum()):  # rare: one sum tells, where a mask costs two passes
            s = np.where(np.isfinite(s), s, 0.0)
    small = np.abs(s) < 1e-3
    safe = np.where(small, 1.0, s)
    excess = np.expm1(safe)
    with np.errstate(over="ignore", invalid="ignore"):
        e1 = excess / safe
        e2 = excess * (safe - 1.0)
        e2 += safe
        e2 /= safe * safe
    index = np.flatnonzero(small)
    if len(index):
        x = np.take(s, index)
        np.put(e1, index, 1.0 + x / 2.0 + x * x / 6.0 + x**3 / 24.0)
        np.put(e2, index, 0.5 + x / 3.0 + x * x / 8.0 + x**3 / 30.0)
    e1 *= np.arange(len(a), dtype=np.float64)[:, None]
    e1 += e2
    e1 *= np.exp(a)
    return e1.sum(axis=0) * (h * h)


def scattering_range(phat: np.ndarray, max_radius: float, eps: float = RANGE_EPS) -> np.ndarray:
    """Range ``alpha``: the largest ``r <= rs`` with ``P(r) >= eps max P``, in mm.

    ``Phat`` is linear between knots, so ``alpha`` is found exactly: the last knot at or above
    the threshold, then the crossing on the segment after it.
    """
    phat = np.asarray(phat, dtype=np.float64)
    n = phat.shape[-1] - 1
    h = max_radius / n
    threshold = phat.max(axis=-1, keepdims=True) + np.log(eps)
    above = phat >= threshold
    last = n - np.argmax(above[..., ::-1], axis=-1)  # index of the last knot above threshold
    k = np.minimum(last, n - 1)[..., None]
    p0 = np.take_along_axis(phat, k, axis=-1)[..., 0]
    p1 = np.take_along_axis(phat, k + 1, axis=-1)[..., 0]
    t = threshold[..., 0]
    frac = np.where(p0 > p1, (p0 - t) / np.where(p0 > p1, p0 - p1, 1.0), 1.0)
    alpha = (k[..., 0] + np.clip(frac, 0.0, 1.0)) * h
    return np.where(last >= n, max_radius, alpha)


def shape_knots(segments: int) -> np.ndarray:
    """Shape knot positions ``u_k = k / n`` on ``[0, 1]``."""
    return np.linspace(0.0, 1.0, segments + 1)


def refine_shape(shape: np.ndarray, factor: int) -> np.ndarray:
    """The same shape ``(..., m + 1)`` on ``factor m + 1`` knots: the new knots are its log-linear
    interpolation, so the function (and its integral) is unchanged (docs/design.md section 3.3)."""
    shape = np.asarray(shape, dtype=np.float64)
    m = shape.shape[-1] - 1
    if factor == 1:
        return shape.copy()
    with np.errstate(divide="ignore"):
        log_s = _interp_last_axis(np.log(shape)[..., None, :], np.arange(factor * m + 1) / factor)
    return np.exp(log_s)


#: Shapes per block of :func:`shape_integral`: its dozen temporaries then stay within the CPU's
#: caches (4096 x 25 float64 is 0.8 MB each) instead of streaming through memory.
SHAPE_BLOCK = 4096


def shape_integral(shape: np.ndarray) -> np.ndarray:
    """``2 pi int_0^1 S(u) u du`` of shapes interpolated in the log domain (1 when normalised).

    :func:`segment_moments` with ``e^a = S_k`` and ``e^s = S_k+1 / S_k`` taken from the knots
    themselves: one logarithm per segment instead of a logarithm and three exponentials, in blocks
    of :data:`SHAPE_BLOCK` shapes, which is what makes normalising the shapes of a large material
    (a 512 x 512 hallucination) affordable. Shapes with a knot that is not positive and finite
    take :func:`segment_moments`' path.
    """
    s = np.asarray(shape, dtype=np.float64)
    rows = s.reshape(-1, s.shape[-1])
    total = np.empty(len(rows))
    for start in range(0, len(rows), SHAPE_BLOCK):
        total[start:start + SHAPE_BLOCK] = 2.0 * np.pi * _shape_moments_block(rows[start:start + SHAPE_BLOCK]).sum(-1)
    return total.reshape(s.shape[:-1])


def shape_segment_moments(shape: np.ndarray) -> np.ndarray:
    """``int S(u) u du`` over each segment ``[u_k, u_k+1]`` of shapes ``(..., n + 1)``: ``(..., n)``, computed
    as :func:`shape_integral` computes its sum (the annulus energies of ``subedit export``'s fit)."""
    s = np.asarray(shape, dtype=np.float64)
    rows = s.reshape(-1, s.shape[-1])
    out = np.empty((len(rows), s.shape[-1] - 1))
    for start in range(0, len(rows), SHAPE_BLOCK):
        out[start:start + SHAPE_BLOCK] = _shape_moments_block(rows[start:start + SHAPE_BLOCK])
    return out.reshape(s.shape[:-1] + out.shape[-1:])


def _shape_moments_block(s: np.ndarray) -> np.ndarray:
    """:func:`shape_segment_moments` of shapes ``(B, n + 1)``."""
    n = s.shape[-1] - 1
    h = 1.0 / n
    k = np.arange(n, dtype=np.float64)
    s0, s1 = s[:, :-1], s[:, 1:]
    # moment = s0 h (u0 E1(d) + h E2(d)) = s0 h^2 (k E1 + E2), u0 = k h, E1(d) = (e^d - 1) / d,
    # E2(d) = (e^d (d - 1) + 1) / d^2, e^d = S_k+1 / S_k. E2's numerator is formed as ratio d - (ratio - 1):
    # its cancellation costs O(eps / d), not the O(eps / d^2) of ratio (d - 1) + 1; in place, 15 passes.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ratio = s1 / s0
        d = np.log(ratio)
        excess = ratio - 1.0
        moments = excess / d                          # E1
        moments *= k
        second = np.multiply(ratio, d, out=ratio)
        second -= excess
        second /= d
        second /= d                                   # E2
        moments += second
        moments *= s0
        moments *= h * h
    small = np.abs(d) < 1e-3  # their series there, exact to ~1e-14 (nan d: an odd shape, redone below)
    if np.any(small):
        rows, cols = np.nonzero(small)
        x = d[rows, cols]
        e1 = 1.0 + x / 2.0 + x * x / 6.0 + x**3 / 24.0
        e2 = 0.5 + x / 3.0 + x * x / 8.0 + x**3 / 30.0
        moments[rows, cols] = s0[rows, cols] * (h * h) * (k[cols] * e1 + e2)
    odd = ~(np.all(s > 0.0, axis=-1) & np.all(np.isfinite(s), axis=-1))
    if np.any(odd):
        with np.errstate(divide="ignore", invalid="ignore"):
            moments[odd] = segment_moments(np.log(s[odd]), shape_knots(n))
    return moments


def shape_integral_gradient(shape: np.ndarray) -> np.ndarray:
    """``d/d ln S_q`` of :func:`shape_integral`, ``(..., n + 1)``: ``2 pi int phi_q(u) S(u) u du`` for the hat
    ``phi_q`` of knot ``q``, in closed form per segment (section 2.2's moments with one more power of t).

    Per segment ``[u0, u0 + h]`` with ``S`` from ``S_k`` by slope ``s``: ``int S u = S_k h (u0 E1 + h E2)``
    and its right hat's share ``S_k h (u0 E2 + h E3)``, ``Em(s) = int_0^1 e^(s t) t^(m-1) dt``, all three
    from one ``expm1`` (``(e^s - 1)(s^2 - 2s + 2) + s^2 - 2s = s^3 E3``, cancelling to ``O(eps / s^2)``
    relative) and their series where ``|s| < 1e-2``; in blocks of :data:`SHAPE_BLOCK` shapes.
    """
    shape = np.asarray(shape, dtype=np.float64)
    rows = shape.reshape(-1, shape.shape[-1])
    grad = np.empty(rows.shape)
    for start in range(0, len(rows), SHAPE_BLOCK):
        grad[start:start + SHAPE_BLOCK] = _gradient_block(rows[start:start + SHAPE_BLOCK])
    return grad.reshape(shape.shape)


def _gradient_block(s: np.ndarray) -> np.ndarray:
    """:func:`shape_integral_gradient` of shapes ``(B, n + 1)``."""
    n = s.shape[-1] - 1
    h = 1.0 / n
    with np.errstate(divide="ignore"):
        log_s = np.log(s)
    with np.errstate(invalid="ignore"):
        slope = np.diff(log_s, axis=-1)
    small = np.abs(slope) < 1e-2
    x = np.where(small, 1.0, slope)
    excess = np.expm1(x)
    with np.errstate(over="ignore", invalid="ignore"):
        e1 = excess / x
        x2 = x * x
        e2 = (excess * (x - 1.0) + x) / x2
        e3 = (excess * (x2 - 2.0 * x + 2.0) + x2 - 2.0 * x) / (x2 * x)
    if np.any(small):
        t = slope[small]
        e1[small] = 1.0 + t / 2.0 + t * t / 6.0 + t**3 / 24.0 + t**4 / 120.0
        e2[small] = 0.5 + t / 3.0 + t * t / 8.0 + t**3 / 30.0 + t**4 / 144.0
        e3[small] = 1.0 / 3.0 + t / 4.0 + t * t / 10.0 + t**3 / 36.0 + t**4 / 168.0
    u0 = np.arange(n) * h
    scale = np.exp(log_s[:, :-1]) * h          # S_k h (0 for a zero knot, as exp(-inf))
    whole = scale * (u0 * e1 + h * e2)        # int S u over the segment
    upper = scale * (u0 * e2 + h * e3)        # ... times t, the right hat
    grad = np.zeros(s.shape)
    grad[:, :-1] += whole - upper
    grad[:, 1:] += upper
    return 2.0 * np.pi * grad


def disc_energy(shape: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``G(u) = 2 pi int_0^u S(v) v dv``: the fraction of a normalised shape's energy within ``u``
    ranges of the entry point (``u`` clipped to [0, 1]): :func:`segment_moments` over the knots
    clipped to ``u``, so the segment holding ``u`` is cut there (``render.kernels.disc_energy``)."""
    shape = np.asarray(shape, dtype=np.float64)
    n = shape.shape[-1] - 1
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)[..., None]
    v = np.minimum(shape_knots(n), u)
    with np.errstate(divide="ignore"):
        log_s = _interp_last_axis(np.log(shape)[..., None, :], v * n)
    return 2.0 * np.pi * segment_moments(log_s, v).sum(axis=-1)


def normalize_shape(shape: np.ndarray) -> np.ndarray:
    """Scale shapes so that ``2 pi int_0^1 S(u) u du = 1``."""
    shape = np.asarray(shape, dtype=np.float64)
    return shape / shape_integral(shape)[..., None]


def monotonize_shape(shape: np.ndarray) -> np.ndarray:
    """Running minimum outward from ``u = 0``: the non-increasing shape closest from below."""
    return np.minimum.accumulate(np.asarray(shape, dtype=np.float64), axis=-1)


def consistent_shape(shape: np.ndarray) -> np.ndarray:
    """Make an edited shape valid again: positive, non-increasing, normalised (docs/design.md section 3).

    Knots are taken relative to the shape's peak and floored at :data:`SHAPE_FLOOR` of it; a
    shape edited to nothing (no positive, normal-range peak) carries no information and
    becomes flat, the uniform disc.
    """
    shape = np.asarray(shape, dtype=np.float64)
    peak = np.max(shape, axis=-1, keepdims=True)
    usable = peak >= np.finfo(np.float64).tiny
    relative = np.where(usable, shape / np.where(usable, peak, 1.0), 1.0)
    return normalize_shape(np.maximum(monotonize_shape(relative), SHAPE_FLOOR))


def log_profile_to_params(phat: np.ndarray, max_radius: float, eps: float = RANGE_EPS,
                          shape_segments: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-parameterise log profiles ``(..., n+1)`` as albedo ``C``, range ``alpha`` (mm) and shape ``S``.

    ``S_k = alpha^2 P(alpha u_k) / C`` sampled on the shape knots ``u_k = k / m`` (``m`` =
    ``shape_segments``, default ``n``), then renormalised under its own log-linear interpolation so
    that ``2 pi int S u du = 1`` holds exactly.
    """
    phat = np.asarray(phat, dtype=np.float64)
    n = phat.shape[-1] - 1
    c = albedo(phat, max_radius)
    alpha = scattering_range(phat, max_radius, eps)
    u = shape_knots(n if shape_segments is None else shape_segments)
    log_p = eval_log_profile(phat[..., None, :], alpha[..., None] * u, max_radius)
    log_s = log_p + 2.0 * np.log(alpha)[..., None] - np.log(c)[..., None]
    return c, alpha, normalize_shape(np.exp(log_s))


def eval_params_profile(c: np.ndarray, alpha: np.ndarray, shape: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``P(r) = C / alpha^2 S(r / alpha)`` (paper eq. 10), zero beyond ``alpha``; ``r`` broadcasts."""
    c, alpha = np.asarray(c, dtype=np.float64), np.asarray(alpha, dtype=np.float64)
    n = np.shape(shape)[-1] - 1
    u = np.asarray(r, dtype=np.float64) / alpha
    with np.errstate(divide="ignore"):
        log_s = _interp_last_axis(np.log(np.asarray(shape, dtype=np.float64)), u * n)
    p = c / alpha**2 * np.exp(log_s)
    return np.where((u >= 0.0) & (u <= 1.0), p, 0.0)


def params_to_log_profile(c: np.ndarray, alpha: np.ndarray, shape: np.ndarray, max_radius: float
                          ) -> np.ndarray:
    """Log profiles ``Phat`` on the radial knots from ``(C, alpha, S)``, the inverse of :func:`log_profile_to_params`.

    Inside ``alpha`` this is ``ln(C / alpha^2) + ln S(r / alpha)``. The parametric profile is zero
    beyond ``alpha``, but log knots must stay finite: the knot after ``alpha`` lies on the line
    from the last knot inside through ``P(alpha)`` (so the range reads back as ``alpha``), and later
    knots fall a further factor ``1 / RANGE_EPS`` per shape-knot spacing, so the tail adds no
    noticeable energy and the albedo reads back as ``C``.
    """
    c, alpha = np.asarray(c, dtype=np.float64), np.asarray(alpha, dtype=np.float64)
    log_s = np.log(np.maximum(np.asarray(shape, dtype=np.float64), np.finfo(np.float64).tiny))
    n = log_s.shape[-1] - 1
    r = knots(max_radius, n)
    h = max_radius / n
    a = alpha[..., None]
    u = r / a
    offset = (np.log(c) - 2.0 * np.log(alpha))[..., None]
    inside = offset + _interp_last_axis(log_s[..., None, :], np.minimum(u, 1.0) * n)
    last = np.clip(np.floor(a / h * (1 + 1e-12)), 0, n).astype(np.int64)  # last knot with r <= alpha
    r_last = last * h
    p_last = np.take_along_axis(inside, last, axis=-1)
    p_alpha = offset + log_s[..., -1:]
    steep = -np.log(1.0 / RANGE_EPS) * n / a
    gap = a - r_last
    cross = np.where(gap > 1e-12 * max_radius, (p_alpha - p_last) / np.where(gap > 0, gap, 1.0), steep)
    cross = np.minimum(cross, 0.0)
    first = p_last + cross * h
    beyond = np.where(r <= r_last + h * (1 + 1e-12), p_last + cross * (r - r_last), first + steep * (r - r_last - h))
    return np.where(r <= a * (1 + 1e-12), inside, beyond)


def profile_distance2(phat_x: np.ndarray, phat_y: np.ndarray, max_radius: float) -> np.ndarray:
    """Profile distance ``d^2(x, y) = int_0^rs ||P_x(r) - P_y(r)||^2 r dr`` (paper eq. 11).

    Inputs are ``(..., channels, n + 1)`` log profiles on the same knots; channels are summed.
    Expanding the square leaves three integrals of exponentials of log-linear functions,
    each exact per segment.
    """
    phat_x = np.asarray(phat_x, dtype=np.float64)
    phat_y = np.asarray(phat_y, dtype=np.float64)
    r = knots(max_radius, phat_x.shape[-1] - 1)
    xx = segment_moments(2.0 * phat_x, r).sum(axis=-1)
    yy = segment_moments(2.0 * phat_y, r).sum(axis=-1)
    xy = segment_moments(phat_x + phat_y, r).sum(axis=-1)
    return np.maximum(xx + yy - 2.0 * xy, 0.0).sum(axis=-1)


def conserve_energy(c: np.ndarray, limit: float = 1.0) -> np.ndarray:
    """Optional energy conservation: albedo clamped to ``C <= limit`` (paper section 4.2)."""
    return np.minimum(np.asarray(c, dtype=np.float64), limit)
