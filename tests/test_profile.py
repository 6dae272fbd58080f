"""Property tests of the profile math (docs/design.md sections 2-3).

Tolerances: closed-form integrals agree with adaptive quadrature to its own accuracy (1e-9
relative); identities that hold exactly in real arithmetic are held to float64 rounding
(1e-12 relative, a few hundred ulps after exp/log); the only approximation, resampling a
log profile between the radial knots (spacing h = rs/n) and the shape knots (spacing
h' = alpha/n <= h), is bounded from the profile itself: linear interpolation across one kink
of slope jump D2/h over a segment of length h' errs by at most |D2| h'/(4h) <= |D2|/4, where
D2 is the second difference of the log knots, and the renormalisation of S adds at most as
much again.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.integrate import quad
from subedit.model import analytic, profile

FLOAT_TOL = 1e-12


@st.composite
def log_profiles(draw, min_segments: int = 2, max_segments: int = 32):
    """A log profile on n+1 knots with arbitrary (also rising) segments, and its rs in mm."""
    n = draw(st.integers(min_segments, max_segments))
    rs = draw(st.floats(0.5, 50.0))
    start = draw(st.floats(-8.0, 6.0))
    steps = draw(arrays(np.float64, n, elements=st.floats(-4.0, 0.5)))
    return start + np.concatenate([[0.0], np.cumsum(steps)]), rs


def resampling_bound(phat: np.ndarray) -> float:
    """Largest log error of one knot-grid resampling: max |second difference| / 4."""
    return float(np.abs(np.diff(phat, 2)).max(initial=0.0)) / 4.0


def tail_log_factor(phat: np.ndarray, rs: float) -> float:
    """``-ln(1 - tau)``, tau the fraction of the albedo beyond alpha.

    ``C`` is the whole profile's albedo (its colour under uniform light) while ``S`` lives on
    ``[0, alpha]``, so ``C / alpha^2 S`` carries the tail's energy inside the range: the
    round trip raises the profile there by exactly this factor (at most ~1e-3 in log, since
    the tail lies below 1e-4 of the peak).
    """
    c, alpha = float(profile.albedo(phat, rs)), float(profile.scattering_range(phat, rs))
    edges = np.append(profile.knots(rs, len(phat) - 1)[profile.knots(rs, len(phat) - 1) < alpha], alpha)
    inside = 2.0 * np.pi * quad_segments(lambda x: float(profile.eval_profile(phat, x, rs)) * x, edges)
    return -np.log(inside / c)


def quad_segments(fn, edges) -> float:
    """Adaptive quadrature segment by segment (the integrand has kinks at the knots)."""
    pairs = zip(edges[:-1], edges[1:], strict=True)
    return sum(quad(fn, a, b, epsabs=0.0, epsrel=1e-11, limit=200)[0] for a, b in pairs)


@given(log_profiles())
def test_albedo_matches_quadrature(sample):
    phat, rs = sample
    r = profile.knots(rs, len(phat) - 1)
    expected = 2.0 * np.pi * quad_segments(lambda x: float(profile.eval_profile(phat, x, rs)) * x, r)
    assert profile.albedo(phat, rs) == pytest.approx(expected, rel=1e-9)


@given(log_profiles())
def test_range_is_the_last_crossing_of_the_threshold(sample):
    phat, rs = sample
    alpha = float(profile.scattering_range(phat, rs))
    threshold = phat.max() + np.log(profile.RANGE_EPS)
    assert 0.0 < alpha <= rs
    if alpha < rs:
        beyond = np.linspace(alpha, rs, 101)[1:]
        assert np.all(profile.eval_log_profile(phat, beyond, rs) < threshold + FLOAT_TOL * (1 + abs(threshold)))
        at_alpha = float(profile.eval_log_profile(phat, alpha, rs))
        assert at_alpha == pytest.approx(threshold, abs=1e-9 * (1 + abs(threshold)))
    else:
        assert phat[-1] >= threshold


@given(log_profiles())
def test_shape_is_normalised(sample):
    phat, rs = sample
    _, _, shape = profile.log_profile_to_params(phat, rs)
    assert float(profile.shape_integral(shape)) == pytest.approx(1.0, rel=FLOAT_TOL)


@given(log_profiles())
def test_round_trip_profile_params_profile(sample):
    """P -> (C, alpha, S) -> P = C / alpha^2 S(r / alpha) inside the range, within the resampling bound."""
    phat, rs = sample
    c, alpha, shape = profile.log_profile_to_params(phat, rs)
    r = np.linspace(0.0, float(alpha), 257)
    back = np.log(profile.eval_params_profile(c, alpha, shape, r))
    err = np.abs(back - profile.eval_log_profile(phat, r, rs)).max()
    assert err <= 2.0 * resampling_bound(phat) + tail_log_factor(phat, rs) + 1e-9


@given(log_profiles())
def test_round_trip_on_the_radial_knots(sample):
    """P -> (C, alpha, S) -> Phat at the knots inside the range, within the resampling bound."""
    phat, rs = sample
    params = profile.log_profile_to_params(phat, rs)
    back = profile.params_to_log_profile(*params, rs)
    inside = profile.knots(rs, len(phat) - 1) <= params[1]
    assert np.abs(back - phat)[inside].max() <= 2.0 * resampling_bound(phat) + tail_log_factor(phat, rs) + 1e-9


@given(st.integers(2, 40), st.floats(0.5, 40.0), st.floats(-5.0, 3.0), st.floats(0.05, 20.0))
def test_round_trip_is_exact_for_exponential_profiles(n, rs, log_peak, decay_length):
    """With no kinks (P = A exp(-r / l)) resampling is exact: only the tail's energy moves inside."""
    r = profile.knots(rs, n)
    phat = log_peak - r / decay_length
    c, alpha, shape = profile.log_profile_to_params(phat, rs)
    back = profile.params_to_log_profile(c, alpha, shape, rs)
    inside = r <= alpha
    offset = tail_log_factor(phat, rs)
    assert np.abs(back - phat - offset)[inside].max() <= 1e-9 * (1 + np.abs(phat).max())


@given(log_profiles())
def test_params_to_log_profile_inverts_evaluation(sample):
    """Knots inside alpha reproduce C/alpha^2 S(r/alpha); knots beyond never exceed P(alpha)."""
    phat, rs = sample
    c, alpha, shape = profile.log_profile_to_params(phat, rs)
    back = profile.params_to_log_profile(c, alpha, shape, rs)
    r = profile.knots(rs, len(phat) - 1)
    inside = r <= alpha
    direct = np.log(profile.eval_params_profile(c, alpha, shape, r[inside]))
    assert np.allclose(back[inside], direct, rtol=0, atol=1e-9 * (1 + np.abs(direct).max()))
    edge = np.log(c / alpha**2 * shape[-1])
    assert np.all(back[~inside] <= edge + 1e-9 * (1 + abs(edge)))


@given(log_profiles(), log_profiles(), st.floats(0.0, 1.0))
def test_bssrdf_is_symmetric(a, b, t):
    phat_a, rs = a
    phat_b = np.resize(b[0], phat_a.shape)
    r = t * rs
    assert profile.bssrdf(phat_a, phat_b, r, rs) == profile.bssrdf(phat_b, phat_a, r, rs)
    assert profile.bssrdf(phat_a, phat_a, r, rs) == pytest.approx(profile.eval_profile(phat_a, r, rs), rel=FLOAT_TOL)


@given(log_profiles(min_segments=3), st.data())
def test_edited_shapes_are_monotone_and_normalised(sample, data):
    """Arbitrary per-knot scales and offsets (negative ones too) come back valid."""
    phat, rs = sample
    _, _, shape = profile.log_profile_to_params(phat, rs)
    n1 = shape.shape[-1]
    scale = data.draw(arrays(np.float64, n1, elements=st.floats(0.0, 10.0)))
    offset = data.draw(arrays(np.float64, n1, elements=st.floats(-1.0, 1.0)))
    edited = profile.consistent_shape(shape * scale + offset * shape.max())
    assert np.all(np.diff(edited) <= 0.0)
    assert np.all(edited > 0.0)
    assert float(profile.shape_integral(edited)) == pytest.approx(1.0, rel=FLOAT_TOL)


@given(log_profiles(), st.floats(0.1, 10.0))
def test_scaling_alpha_scales_the_profile_in_r_and_keeps_albedo(sample, s):
    """P' = C / (s alpha)^2 S(r / (s alpha)) = P(r / s) / s^2, and its albedo is still C."""
    phat, rs = sample
    c, alpha, shape = profile.log_profile_to_params(phat, rs)
    r = np.linspace(0.0, float(alpha), 101)
    scaled = profile.eval_params_profile(c, s * alpha, shape, s * r)
    assert np.allclose(scaled * s**2, profile.eval_params_profile(c, alpha, shape, r), rtol=1e-12, atol=0)
    edges = np.linspace(0.0, float(s * alpha), len(phat))
    energy = 2 * np.pi * quad_segments(lambda x: float(profile.eval_params_profile(c, s * alpha, shape, x)) * x, edges)
    assert energy == pytest.approx(float(c), rel=1e-9)


@given(log_profiles(), log_profiles(), log_profiles())
def test_profile_distance_is_a_metric_and_matches_quadrature(a, b, z):
    phat_a, rs = a
    phat_b, phat_z = np.resize(b[0], phat_a.shape), np.resize(z[0], phat_a.shape)
    d2 = lambda x, y: float(profile.profile_distance2(x[None], y[None], rs))  # noqa: E731
    assert d2(phat_a, phat_a) == 0.0
    assert d2(phat_a, phat_b) == d2(phat_b, phat_a)
    # d^2 = int Px^2 + int Py^2 - 2 int Px Py cancels: its rounding floor is ~ n eps times the
    # energies, so d itself is only known to sqrt(n eps E) absolutely.
    energy = sum(d2(p, 0 * p - 60.0) for p in (phat_a, phat_b, phat_z))
    floor = np.sqrt(64 * len(phat_a) * np.finfo(float).eps * energy)
    assert np.sqrt(d2(phat_a, phat_z)) <= np.sqrt(d2(phat_a, phat_b)) + np.sqrt(d2(phat_b, phat_z)) + floor
    r = profile.knots(rs, len(phat_a) - 1)
    diff2 = lambda x: (float(profile.eval_profile(phat_a, x, rs)) - float(profile.eval_profile(phat_b, x, rs))) ** 2 * x  # noqa: E731
    scale = quad_segments(lambda x: float(profile.eval_profile(phat_a, x, rs)) ** 2 * x, r) + quad_segments(
        lambda x: float(profile.eval_profile(phat_b, x, rs)) ** 2 * x, r)
    # Absolute tolerance relative to the energies, since d^2 is a difference of them.
    assert d2(phat_a, phat_b) == pytest.approx(quad_segments(diff2, r), rel=1e-7, abs=1e-10 * scale)


def test_distance_sums_channels():
    rs, n = 10.0, 8
    base = -profile.knots(rs, n)[None].repeat(3, 0)
    other = base.copy()
    other[1] += 0.3
    per_channel = profile.profile_distance2(base[1:2], other[1:2], rs)
    assert profile.profile_distance2(base, other, rs) == pytest.approx(float(per_channel), rel=FLOAT_TOL)


def test_energy_conservation_clamps_albedo_only_above_one():
    c = np.array([0.2, 0.99, 1.0, 1.7])
    assert np.array_equal(profile.conserve_energy(c), [0.2, 0.99, 1.0, 1.0])


def test_profiles_broadcast_over_texels_and_channels():
    rng = np.random.default_rng(0)
    phat = -np.cumsum(rng.uniform(0.1, 1.0, size=(4, 5, 3, 13)), axis=-1)
    c, alpha, shape = profile.log_profile_to_params(phat, 6.0)
    assert c.shape == alpha.shape == (4, 5, 3) and shape.shape == (4, 5, 3, 13)
    one = profile.log_profile_to_params(phat[2, 3, 1], 6.0)
    assert np.allclose(c[2, 3, 1], one[0], rtol=FLOAT_TOL) and np.allclose(shape[2, 3, 1], one[2], rtol=FLOAT_TOL)


def test_dipole_albedo_matches_its_closed_form():
    """2 pi int Rd r dr of the sampled dipole converges to Jensen et al.'s total diffuse reflectance.

    Log-linear interpolation of a smooth profile errs by O(h^2): halving h quarters the error,
    so the Richardson extrapolation (4 A(h/2) - A(h)) / 3 cancels it to O(h^4). Over 40 mm the
    tail beyond the radius is below exp(-sigma_tr 40) ~ 1e-9 of the albedo. At n = 1600 the
    raw error is ~1e-4 relative; the extrapolation must bring it two orders lower.
    """
    s, a = np.array(analytic.YELLOW_WAX.sigma_s), np.array(analytic.YELLOW_WAX.sigma_a)
    exact = analytic.dipole_total_reflectance(s, a)
    coarse, fine = (profile.albedo(analytic.dipole_log_profile(s, a, 40.0, n), 40.0) for n in (800, 1600))
    assert np.allclose((exact - coarse) / (exact - fine), 4.0, rtol=0.02)
    assert np.allclose((4.0 * fine - coarse) / 3.0, exact, rtol=1e-6)


def test_demo_material_ranges_fit_inside_max_radius():
    material = analytic.demo_material(width=16, height=16)
    assert np.all(material.range < material.max_radius)
    assert np.all((material.albedo > 0.05) & (material.albedo < 1.0))


def test_disc_energy_is_the_shapes_cumulative_energy():
    """G(1) = 1 for a normalised shape, G(0) = 0, and G(u) matches a fine trapezoid quadrature of
    2 pi S(v) v on [0, u] (log-linear S; 2e5 intervals: error far below 1e-8)."""
    n = 16
    shape = profile.normalize_shape(np.exp(-6.0 * profile.shape_knots(n) ** 0.7))
    assert profile.disc_energy(shape, 1.0) == pytest.approx(1.0, abs=1e-12)
    assert profile.disc_energy(shape, 0.0) == 0.0
    for u in (0.01, 0.13, 0.5, 0.97):
        v = np.linspace(0.0, u, 200_001)
        ref = 2 * np.pi * np.trapezoid(np.exp(np.interp(v, profile.shape_knots(n), np.log(shape))) * v, v)
        assert profile.disc_energy(shape, u) == pytest.approx(ref, rel=1e-8)


def test_shape_integral_gradient_matches_central_differences():
    """The closed-form d I / d ln S_q (the stored shapes' kept albedo, docs/design.md section 2.8)
    against central differences of step 1e-6: their error is ~1e-12 (step^2 and rounding), the
    slopes span the series' switch at |s| = 1e-2 and a flat segment."""
    rng = np.random.default_rng(5)
    log_s = np.cumsum(-rng.uniform(0.0, 3.0, size=(6, 9)), axis=-1)
    log_s[0] = 0.0
    log_s[1, 3] = log_s[1, 2] - 5e-3
    gradient = profile.shape_integral_gradient(np.exp(log_s))
    eye = 1e-6 * np.eye(9)
    integral = lambda z: profile.shape_integral(np.exp(z))  # noqa: E731
    central = np.stack([(integral(log_s + eye[q]) - integral(log_s - eye[q])) / 2e-6 for q in range(9)], axis=-1)
    assert np.allclose(gradient, central, rtol=1e-6, atol=1e-9)


def test_albedo_blocks_equal_the_segment_moments_formula():
    """albedo's blocked path (one expm1 per segment, docs/design.md section 2.10) against the general
    segment_moments sum, over slopes on both sides of the series' switch at |s| = 1e-3, flat segments and a
    zero profile's -inf tail: within 1e-9 relative, the bound of the general formula's own cancellation
    (``e^s (s - 1) + 1`` loses eps / s^2 = 2e-10 at s = 1e-3). A knot-major array (axis 0) gives the same."""
    rng = np.random.default_rng(11)
    steps = rng.choice([0.0, 1e-7, -5e-4, 9e-4, -1.1e-3, -0.3, 0.4, -3.0], size=(3000, 24))
    phat = np.concatenate([np.zeros((3000, 1)), np.cumsum(steps, axis=-1)], axis=-1) + rng.uniform(-5, 2, (3000, 1))
    phat[0, 10:] = -np.inf
    phat[1] = -np.inf
    with np.errstate(invalid="ignore"):  # -inf - -inf in the general formula's slopes
        expected = 2.0 * np.pi * profile.segment_moments(phat, profile.knots(4.0, 24)).sum(-1)
    got = profile.albedo(phat, 4.0)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=0)
    assert got[1] == 0.0 and np.isfinite(got).all()
    np.testing.assert_array_equal(profile.albedo(np.ascontiguousarray(phat.T), 4.0, axis=0), got)
    assert isinstance(profile.albedo(phat[5], 4.0), np.floating)


def test_interpolation_takes_the_knots_take_along_axis_takes():
    """The flat takes of _interp_last_axis read the very elements a take_along_axis over the broadcast values
    reads (bit for bit), for leading axes that broadcast either way."""
    rng = np.random.default_rng(12)
    values = rng.normal(size=(4, 1, 3, 1, 9))
    t = rng.uniform(-1.0, 9.5, size=(1, 5, 3, 7))
    shape = np.broadcast_shapes(values.shape[:-1], t.shape)
    k = np.clip(np.floor(t), 0, 7).astype(np.int64)
    v = np.broadcast_to(values, shape + (9,))
    lo = np.take_along_axis(v, np.broadcast_to(k, shape)[..., None], axis=-1)[..., 0]
    hi = np.take_along_axis(v, np.broadcast_to(k + 1, shape)[..., None], axis=-1)[..., 0]
    expected = (1.0 - (t - k)) * lo + (t - k) * hi
    np.testing.assert_array_equal(profile._interp_last_axis(values, t), expected)


def test_shape_integral_gradient_matches_quadrature():
    """The gradient's closed forms from one expm1 against adaptive quadrature of the hat times S u (1e-13
    relative) on slopes around the series' switch at |s| = 1e-2, where ``s^3 E3`` cancels most (6 eps / s^2
    = 1.3e-11): within 1e-10 relative."""
    n = 6
    log_s = np.array([0.0, -1e-2, -2.05e-2, -3.0e-2, -0.5, -0.5 - 2e-6, -2.5])
    shape = np.exp(log_s)
    gradient = profile.shape_integral_gradient(shape)

    def hat_moment(q: int, a: float, b: float) -> float:
        integrand = lambda u: max(0.0, 1.0 - abs(u * n - q)) * float(np.exp(np.interp(u, profile.shape_knots(n),  # noqa: E731
                                                                                             log_s))) * u
        return quad(integrand, a, b, epsabs=0.0, epsrel=1e-13)[0]

    for q in range(n + 1):
        parts = [(a, b) for a, b in (((q - 1) / n, q / n), (q / n, (q + 1) / n)) if 0 <= a and b <= 1]
        assert gradient[q] == pytest.approx(2.0 * np.pi * sum(hat_moment(q, a, b) for a, b in parts), rel=1e-10)
