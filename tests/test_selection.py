"""Soft selection (AppProp with the profile distance): feature embeddings against the closed-form
distance, selections on two-medium materials, the Nystrom solver against a dense solve, input
errors, and the paper's Figure 7 comparison with the raw-BSSRDF distance on a Monte Carlo stone."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from subedit import capture, fit
from subedit.edit import selection
from subedit.errors import InputError
from subedit.model import analytic, profile
from subedit.simulate import montecarlo, volumes

# --------------------------------------------------------------------------- helpers


def two_wax(width: int = 24, height: int = 20, seed: int = 4):
    """A material of pure yellow wax (weight 0) and pure blue wax (weight 1) in a sharp marble pattern."""
    labels = analytic.marble_pattern(height, width, seed=seed) > 0.5
    material = analytic.blended_material(labels.astype(float), volumes.YELLOW_WAX, volumes.BLUE_WAX,
                                         max_radius=6.0, pixel_pitch=0.3, segments=12)
    return material, labels


def texel_points(flat_index: np.ndarray, width: int) -> np.ndarray:
    """Texel-centre coordinates ``(S, 2)`` (x, y) of flat point indices ``y W + x``."""
    return np.stack([flat_index % width, flat_index // width], axis=1) + 0.5


def dense_propagate(features, xy, index, values, select_sigma, spatial_sigma, lam=None) -> np.ndarray:
    """Reference: the full ``(m, m)`` affinity and a direct solve of ``(D_w + 2 lam (D_z - Z)) e = Z W g``."""
    d2 = ((features[:, None] - features[None]) ** 2).sum(axis=-1)
    s2 = ((xy[:, None] - xy[None]) ** 2).sum(axis=-1)
    z = np.exp(-d2 / select_sigma - s2 / spatial_sigma)
    w = np.bincount(index, minlength=len(features)).astype(float)
    g = np.bincount(index, weights=values, minlength=len(features)) / np.maximum(w, 1)
    lam = w.sum() / len(features) if lam is None else lam
    system = np.diag(z @ w + 2 * lam * z.sum(axis=1)) - 2 * lam * z
    return np.clip(np.linalg.solve(system, z @ (w * g)), 0.0, 1.0)


@pytest.fixture(scope="module")
def wax_material():
    """The default :func:`two_wax`: 24 x 20 texels, 44 % blue."""
    return two_wax()


# --------------------------------------------------------------------------- features


def test_profile_features_match_profile_distance2():
    """Quadrature distances equal the closed form to 1e-6 of the pair's energy ``|P_x|^2 + |P_y|^2``.

    The docstring's bound is ``2 c (2 delta)^8`` with ``c = 5.6e-10`` at order 4, ``delta`` the log
    drop per segment; inside its range the demo material drops by at most 1.6 per segment (bound
    ~1e-5; the steep tails beyond the range hold no energy), and measures 8e-8. Pairs of clearly different
    profiles (``d^2`` above 10 % of the energy) are also within 1e-5 relative of ``d^2`` itself.
    """
    material = analytic.demo_material(12, 10, seed=2)
    phat = material.log_profiles().reshape(-1, 3, material.segments + 1)
    features = selection.profile_features(material)
    assert features.shape == (120, 3 * material.segments * selection.DEFAULT_ORDER)
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, 120, 60), rng.integers(0, 120, 60)
    exact = profile.profile_distance2(phat[i], phat[j], material.max_radius)
    quad = ((features[i] - features[j]) ** 2).sum(axis=1)
    energy = profile.profile_distance2(phat, np.full_like(phat, -800.0), material.max_radius)  # |P|^2: vs P = 0
    scale = energy[i] + energy[j]
    assert np.all(np.abs(quad - exact) <= 1e-6 * scale)
    distinct = exact > 0.1 * scale
    assert distinct.sum() >= 5
    assert np.all(np.abs(quad[distinct] / exact[distinct] - 1) < 1e-5)
    # The two pure waxes: far apart, and their distance carries the same small error.
    both = analytic.dipole_log_profile(np.array([volumes.YELLOW_WAX.sigma_s, volumes.BLUE_WAX.sigma_s]),
                                       np.array([volumes.YELLOW_WAX.sigma_a, volumes.BLUE_WAX.sigma_a]), 6.0, 12)
    f = selection.log_profile_features(both, 6.0)
    assert ((f[0] - f[1]) ** 2).sum() == pytest.approx(profile.profile_distance2(both[0], both[1], 6.0), rel=1e-5)


def test_profile_features_sample_eval_profile():
    """The matmul interpolation is ``eval_profile`` at the quadrature nodes, times ``sqrt(w r)``."""
    material = analytic.demo_material(5, 4, seed=1, segments=10)
    phat = material.log_profiles().reshape(-1, 3, 11)
    r, w = selection.quadrature(material.max_radius, 10)
    expected = profile.eval_profile(phat[..., None, :], r, material.max_radius) * np.sqrt(w * r)
    np.testing.assert_allclose(selection.profile_features(material).reshape(20, 3, -1), expected, rtol=1e-12)
    assert w.sum() == pytest.approx(material.max_radius) and np.all(r > 0)


def test_bssrdf_features_are_the_slices_with_invalid_entries_zero():
    material = analytic.demo_material(6, 5, seed=1, segments=8)
    tensor = capture.exact_stencil(material)
    tensor.valid[3, 2, 1] = False  # e.g. a saturated sample
    features = selection.bssrdf_features(tensor)
    assert features.shape == (30, 3 * tensor.num_offsets)
    slices = np.where(tensor.valid, tensor.rd, 0.0).astype(np.float64)
    a, b = 3, 17
    expected = sum(((slices[a, k] - slices[b, k]) ** 2).sum() for k in range(tensor.num_offsets))
    assert ((features[a] - features[b]) ** 2).sum() == pytest.approx(expected, rel=1e-12)
    assert features[3].reshape(-1, 3)[2, 1] == 0.0
    assert np.all(features.reshape(30, -1, 3)[~tensor.valid] == 0)  # outside the sample


# --------------------------------------------------------------------------- selections


def test_scribbles_on_one_medium_select_it(wax_material):
    """1 on three yellow texels, 0 on three blue ones: mask > 0.9 on all yellow, < 0.1 on all blue.

    Texels of one medium have identical profiles (``d^2 = 0``), so within a medium only the weak
    spatial term varies; the two waxes are ``d^2 = 2.0x`` the mean pair distance apart (about
    ``1 / (2 p (1 - p))`` for area fractions ``p, 1 - p``), so at the default ``sigma_a`` (0.1 of
    the mean) their affinity is ``~e^-20`` and nothing leaks across. Measured: 1.0 and 8e-9; the
    thresholds leave room for the Nystrom error (mean 5e-4 at the default rank on the demo
    material) and for other scales (at sigma_a = the mean itself this test measured 0.69 / 0.34).
    """
    material, blue = wax_material
    flat = blue.ravel()
    rng = np.random.default_rng(3)
    yellow_idx, blue_idx = rng.choice(np.flatnonzero(~flat), 3, False), rng.choice(np.flatnonzero(flat), 3, False)
    points = texel_points(np.r_[yellow_idx, blue_idx], material.width)
    mask = selection.soft_selection(material, points, [1, 1, 1, 0, 0, 0])
    assert mask.shape == (material.height, material.width) and mask.dtype == np.float32
    assert mask[~blue].min() > 0.9 and mask[blue].max() < 0.1
    # Swapping the values swaps the selection.
    swapped = selection.soft_selection(material, points, [0, 0, 0, 1, 1, 1])
    assert swapped[blue].min() > 0.9 and swapped[~blue].max() < 0.1


def test_constant_scribbles_give_a_constant_mask(wax_material):
    """All scribbles 0.6: ``e = 0.6`` solves the system exactly for any rank, since ``(D_z - Z~) 1 = 0``.

    With scribbles on both media the solve is well conditioned and exact to rounding (measured
    <= 2e-14). With scribbles on one medium only, the other's value hangs on cross affinities of
    ``~e^-20``: the system is ill-conditioned and the mask comes out within 2e-7.
    """
    material, blue = wax_material
    flat = blue.ravel()
    features = selection.profile_features(material)
    xy = selection.point_coordinates(material.width, material.height)
    sigma_a = selection.default_select_sigma(features)
    both = np.r_[np.flatnonzero(flat)[[0, 7]], np.flatnonzero(~flat)[[0, 9]]]
    one = np.flatnonzero(flat)[[0, 40, 80, 120]]
    for rank in (8, 128):
        e = selection.propagate(features, xy, both, np.full(4, 0.6), sigma_a, 50.0, rank=rank)
        np.testing.assert_allclose(e, 0.6, atol=1e-12)
        e = selection.propagate(features, xy, one, np.full(4, 0.6), sigma_a, 50.0, rank=rank)
        np.testing.assert_allclose(e, 0.6, atol=1e-6)
    mask = selection.soft_selection(material, texel_points(both, material.width), np.full(4, 0.25))
    np.testing.assert_allclose(mask, 0.25, atol=1e-7)  # float32 output: 0.25 is exact, rounding is 1.5e-8


def test_selection_is_deterministic_for_a_seed(wax_material):
    material, _ = wax_material
    points, values = [[1.5, 2.5], [20.5, 15.5], [9.0, 9.0]], [1.0, 0.0, 0.5]
    a = selection.soft_selection(material, points, values, rank=16, seed=7)
    b = selection.soft_selection(material, points, values, rank=16, seed=7)
    assert np.array_equal(a, b)
    m = material.width * material.height
    assert not np.array_equal(selection.choose_landmarks(m, np.array([3]), 16, 7),
                              selection.choose_landmarks(m, np.array([3]), 16, 8))


def test_landmarks_include_every_scribbled_point():
    landmarks = selection.choose_landmarks(100, np.array([4, 9, 50]), 10, seed=0)
    assert len(landmarks) == 10 and len(np.unique(landmarks)) == 10
    assert list(landmarks[:3]) == [4, 9, 50]
    assert len(selection.choose_landmarks(100, np.arange(20), 10, seed=0)) == 20  # more scribbles than rank
    assert np.array_equal(np.sort(selection.choose_landmarks(30, np.array([2]), 500, seed=0)), np.arange(30))


def test_repeated_scribbles_count_as_weights():
    points, w, g = selection.aggregate_scribbles(np.array([4, 2, 4, 4]), np.array([1.0, 0.5, 0.0, 0.5]))
    assert list(points) == [2, 4] and list(w) == [1, 3] and np.allclose(g, [0.5, 0.5])


def test_nystrom_approaches_the_dense_solve():
    """On m = 210 points, the max error to the dense solve falls with the rank; at rank m it vanishes.

    Errors are averaged over 4 landmark seeds (a single random draw need not improve strictly).
    Measured: 0.32, 0.10, 5e-4 at ranks 12, 48, 192, and 4e-15 at rank m. At rank m only the
    pseudo-inverse's truncation (eigenvalues below 1e-8 of the largest, ``||dZ|| <~ 4e-7`` here)
    separates the two, which moves ``e`` by at most ``~2 lam ||dZ|| / min K ~ 3e-8``: tolerance 1e-7.
    """
    material = analytic.demo_material(15, 14, seed=3)
    features = selection.profile_features(material)
    xy = selection.point_coordinates(15, 14)
    weight = analytic.marble_pattern(14, 15, seed=3).ravel()
    index = np.r_[np.argsort(weight)[-3:], np.argsort(weight)[:3]]
    values = np.array([1, 1, 1, 0, 0, 0.0])
    sigma_a, sigma_s = selection.default_select_sigma(features), selection.default_spatial_sigma(15, 14)
    reference = dense_propagate(features, xy, index, values, sigma_a, sigma_s)
    assert reference.max() > 0.9 and reference.min() < 0.1  # a real selection, not a flat field
    errors = [np.mean([np.abs(selection.propagate(features, xy, index, values, sigma_a, sigma_s, rank=k, seed=s)
                              - reference).max() for s in range(4)]) for k in (12, 48, 192)]
    assert errors[0] > errors[1] > errors[2] and errors[2] < 0.01
    exact = selection.propagate(features, xy, index, values, sigma_a, sigma_s, rank=210)
    np.testing.assert_allclose(exact, reference, atol=1e-7)
    # Without the smoothness term each point is the affinity-weighted mean of the scribbles.
    no_smoothing = selection.propagate(features, xy, index, values, sigma_a, sigma_s, rank=8, lam=0.0)
    np.testing.assert_allclose(no_smoothing, dense_propagate(features, xy, index, values, sigma_a, sigma_s, 0.0),
                               atol=1e-12)


# --------------------------------------------------------------------------- input errors


@pytest.mark.parametrize("points,values,message", [
    ([[24.0, 3.0]], [1.0], r"\(24, 3\) is outside the 24 x 20 material"),
    ([[-0.1, 3.0]], [1.0], "outside the 24 x 20 material"),
    ([[3.0, 3.0]], [1.5], r"value 1.5 is outside \[0, 1\]"),
    ([[3.0, 3.0], [4.0, 4.0]], [1.0], "lengths differ"),
    (np.zeros((0, 2)), [], "no scribble points"),
    ([3.0, 3.0], [1.0], r"must be \(S, 2\)"),
])
def test_soft_selection_rejects_bad_scribbles(wax_material, points, values, message):
    with pytest.raises(InputError, match=message):
        selection.soft_selection(wax_material[0], points, values)


def test_propagate_rejects_bad_arguments():
    features, xy = np.zeros((10, 3)), selection.point_coordinates(5, 2)
    with pytest.raises(InputError, match="select_sigma"):
        selection.propagate(features, xy, np.array([1]), np.array([1.0]), 0.0, 1.0)
    with pytest.raises(InputError, match="outside 0..9"):
        selection.propagate(features, xy, np.array([10]), np.array([1.0]), 1.0, 1.0)
    with pytest.raises(InputError, match="xy"):
        selection.propagate(features, xy[:5], np.array([1]), np.array([1.0]), 1.0, 1.0)


# --------------------------------------------------------------------------- paper Figure 7

SIZE, PITCH, RS, SEGMENTS = 40, 0.3, 2.0, 8
#: Per beam and channel. At 300-500 photons the profile metric's accuracy swings between 0.64 and
#: 0.83 with the simulation seed (the comparison would measure noise); 1000 gives 0.89-0.91 for
#: three seeds and costs ~5 s on two CPU cores.
PHOTONS = 1000


def stone_scribbles(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What a user would mark: the centres of the four largest blue particles (1), four base texels
    at least 3 texels from any particle (0, seeded); texel-centre coordinates and values."""
    components, count = ndimage.label(labels == 2)
    sizes = ndimage.sum(np.ones_like(labels), components, index=np.arange(1, count + 1))
    inside = ndimage.distance_transform_edt(labels == 2)
    centres = ndimage.maximum_position(inside, components, index=np.arange(1, count + 1))
    blue = [(centres[c][1], centres[c][0]) for c in np.argsort(-sizes)[:4]]
    ys, xs = np.nonzero(ndimage.distance_transform_edt(labels == 0) >= 3)
    pick = np.random.default_rng(0).choice(len(xs), 4, replace=False)
    points = np.array(blue + [(xs[i], ys[i]) for i in pick], dtype=float) + 0.5
    return points, np.r_[np.ones(4), np.zeros(4)]


def balanced_accuracy(mask: np.ndarray, labels: np.ndarray) -> float:
    """Mean of the recalls of "blue particle" (mask > 0.5 on label 2) and "base" (mask <= 0.5 on label 0)."""
    selected = mask > 0.5
    return 0.5 * (selected[labels == 2].mean() + (~selected[labels == 0]).mean())


@pytest.fixture(scope="module")
def figure7(tmp_path_factory):
    """Balanced accuracies (profile, raw BSSRDF) of one scribble set on a simulated, fitted stone.

    Ground truth is the surface layer of the volume's labels (base 0, white 1, blue 2); white
    texels are neither scribbled nor scored. Both metrics use the same solver, scales and rules
    (defaults relative to each metric's own data), so only the distance differs.
    """
    volume = volumes.library_entry("artificial-stone").volume(SIZE, SIZE, PITCH)
    labels = volume.labels[0]
    folder = tmp_path_factory.mktemp("stone") / "capture"
    montecarlo.simulate_capture(volume, folder, SIZE, SIZE, PITCH, RS, photons=PHOTONS, seed=0)
    tensor = capture.ingest(folder)
    material = fit.fit_tensor(tensor, fit.FitOptions(segments=SEGMENTS)).material
    points, values = stone_scribbles(labels)
    by_profile = selection.soft_selection(material, points, values)
    index, values = selection.scribble_texels(points, values, SIZE, SIZE)
    features = selection.bssrdf_features(tensor)
    by_bssrdf = selection.propagate(features, selection.point_coordinates(SIZE, SIZE), index, values,
                                    selection.default_select_sigma(features),
                                    selection.default_spatial_sigma(SIZE, SIZE)).reshape(SIZE, SIZE)
    accuracies = balanced_accuracy(by_profile, labels), balanced_accuracy(by_bssrdf, labels)
    print(f"\nFigure 7 balanced accuracy, blue vs base: profile {accuracies[0]:.3f}, raw BSSRDF {accuracies[1]:.3f}")
    return accuracies


def test_figure7_both_metrics_select_the_blue_particles(figure7):
    """Both selections are far above chance (0.5): measured 0.91 (profile) and 1.00 (BSSRDF)."""
    by_profile, by_bssrdf = figure7
    assert by_profile > 0.85 and by_bssrdf > 0.85


@pytest.mark.xfail(strict=True, reason=(
    "paper Figure 7 does not reproduce here: the raw-BSSRDF distance separates blue particles from "
    "the base better (1.00 vs 0.91 at n = 8; 1.00 vs 0.99 at n = 4). d_b^2 gives the purely local "
    "self pixel Rd(x, x) a whole pixel's weight, where r dr gives P(0) almost none, and knots finer "
    "than the pitch (n = 8: 0.25 mm < 0.3 mm) leave the fitted near field noisy. strict: an XPASS "
    "means the claim now holds and this marker should go."))
def test_figure7_profile_distance_beats_raw_bssrdf(figure7):
    """The paper's claim as a number: the profile distance classifies better, by a real margin."""
    by_profile, by_bssrdf = figure7
    assert by_profile > by_bssrdf + 0.02
