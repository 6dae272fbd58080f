"""Fit accuracy (issue 15): the albedo against the capture's own energy, zeros as data, sparse beams,
the capture's ior, stored versus fitted error, and errors over measured points only."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from subedit import capture, fit
from subedit.errors import OptionError
from subedit.model import analytic, profile, stencil
from subedit.simulate import montecarlo, volumes
from subedit.usd import material_io, stage_io

from .conftest import run_subedit

# The slab: sigma_s = 2, sigma_a = 0.02 /mm, g = 0, 10 mm deep; a 2 mm radius keeps it small.
SLAB = volumes.Settings(sigma_s=(2.0,) * 3, sigma_a=(0.02,) * 3, g=0.0, depth=10.0)
PITCH, RS = 0.5, 2.0


def slab_capture(folder, size, photons, beams="all", ior=None, seed=1):
    entry = volumes.library_entry("homogeneous")
    settings = SLAB if ior is None else dataclasses.replace(SLAB, ior=ior)
    volume = entry.volume(size, size, PITCH, settings)
    montecarlo.simulate_capture(volume, folder, size, size, PITCH, RS, photons=photons, beams=beams, seed=seed)
    return capture.ingest(folder)


def window_energy(tensor) -> float:
    """Mean energy the capture holds within rs of the beams whose window lies wholly inside: sum Rd h^2."""
    reach = int(RS / PITCH)
    xy = tensor.point_xy()
    inside = ((xy >= reach) & (xy < np.array([tensor.width, tensor.height]) - reach)).all(axis=1) & tensor.captured
    return float((tensor.rd[inside].sum(axis=1) * PITCH**2).mean())


@pytest.fixture(scope="module")
def dense(tmp_path_factory):
    return slab_capture(tmp_path_factory.mktemp("dense") / "cap", 12, 4000)


def test_pixel_quadrature_matches_fine_quadrature():
    """The 16-node rule of a pixel's radii against a 256^2 midpoint rule, for a steep profile
    (e^-6 per mm, the slab's core). Each node stands for a bin of width D (a sixteenth of the pixel's
    radial extent, up to 0.045 mm here) at its mean radius: error about (6 D)^2 / 24 < 0.3 %."""
    offsets = np.array([[0, 0], [1, 0], [1, 1], [3, 2]])
    radii, weights = stencil.pixel_quadrature(offsets, PITCH)
    assert np.allclose(weights.sum(axis=1), 1.0)
    t = (np.arange(256) + 0.5) / 256 - 0.5
    sx, sy = np.meshgrid(t, t)
    for k, (dx, dy) in enumerate(offsets):
        r = np.hypot(dx + sx, dy + sy) * PITCH
        fine = np.exp(-6.0 * r).mean()
        assert (weights[k] * np.exp(-6.0 * radii[k])).sum() == pytest.approx(fine, rel=5e-3)


def lattice_term(tensor, phat: np.ndarray, subsamples: int = 32) -> float:
    """``albedo / window energy - 1`` of a perfect fit: the albedo integrates the mean fitted profile over
    the disc ``r <= rs``, the window sums whole pixels (their means, ``subsamples^2`` midpoints each) whose
    centres lie within ``rs``. At ``rs`` = 4 pixels the pixels cover 49 h^2 of the disc's 50.3 h^2: +1.5 %
    (benchmarks/fitbench/albedo.py reports the same term)."""
    mean = phat.reshape(-1, 3, phat.shape[-1]).mean(axis=0)
    t = (np.arange(subsamples) + 0.5) / subsamples - 0.5
    sx, sy = (a.ravel() for a in np.meshgrid(t, t))
    d = tensor.offsets.astype(np.float64)
    r = np.hypot(d[:, :1] + sx, d[:, 1:] + sy).ravel() * PITCH
    pixels = profile.eval_profile(mean[:, None, :], r[None, :], RS).sum(axis=1) * PITCH**2 / sx.size
    return float((profile.albedo(mean, RS) / pixels).mean() - 1.0)


def test_albedo_equals_the_captured_energy(dense):
    """The pixel-area model keeps the beam pixel's peak: albedo within 1.5 % of the energy in the
    capture (4000 photons: the energy's own noise is ~0.3 %), once the window's own lattice term is
    taken out (what a perfect fit shows: +1.5 % here, rs being 4 pixels); the centre-sample fit loses
    5-10 %."""
    energy = window_energy(dense)
    new = fit.fit_tensor(dense, fit.FitOptions(segments=12))
    old = fit.fit_tensor(dense, fit.FitOptions(segments=12, forward="centre", weights="uniform"))
    lattice = lattice_term(dense, new.phat)
    assert 0.01 < lattice < 0.02
    assert new.material.albedo.mean() == pytest.approx(energy * (1 + lattice), rel=0.015)
    assert old.material.albedo.mean() < 0.95 * energy


def test_low_photon_albedo_equals_the_captured_energy(tmp_path):
    """The issue's case: a 32 x 32 slab at pitch 0.4 mm, rs 5.6 mm, 1,000 photons per beam (most of the
    stencil at zero or one count): the interior albedo within 3 % of the energy the capture holds (the
    goal; that energy's own noise over the 16 whole-window beams is about 0.6 %, and at rs = 14 pixels
    the window's lattice term is below 0.2 %). Without the curvature prior it is about 9 % low."""
    pitch, rs, size = 0.4, 5.6, 32
    volume = volumes.library_entry("homogeneous").volume(size, size, pitch, SLAB)
    montecarlo.simulate_capture(volume, tmp_path / "cap", size, size, pitch, rs, photons=1000, seed=0)
    tensor = capture.ingest(tmp_path / "cap")
    reach = int(rs / pitch + 1e-9)
    xy = tensor.point_xy()
    inside = ((xy >= reach) & (xy < size - reach)).all(axis=1)
    energy = float((tensor.rd[inside].sum(axis=1) * pitch**2).mean())
    albedo = fit.fit_tensor(tensor).material.albedo.reshape(-1, 3)[inside].mean()
    assert albedo == pytest.approx(energy, rel=0.03)


def test_zeros_are_observations_and_the_floor_is_reported(tmp_path):
    tensor = slab_capture(tmp_path / "low", 12, 100)
    assert tensor.zero is not None and tensor.zero.sum() == tensor.invalid_counts["non_positive"]
    result = fit.fit_tensor(tensor, fit.FitOptions(segments=12))
    assert result.floor_fraction > 0.5 and any("noise floor" in w for w in result.warnings)
    assert result.noise_floor[0] == pytest.approx(1.0 / (100 * PITCH**2), rel=1e-6)  # one photon


def test_sparse_beams_fit_a_homogeneous_material(tmp_path):
    tensor = slab_capture(tmp_path / "sparse", 16, 4000, beams="stride:4")
    result = fit.fit_tensor(tensor, fit.FitOptions(segments=12))
    albedo = result.material.albedo.mean(axis=2)
    assert albedo.std() <= 0.02 * albedo.mean()
    assert result.measured == 16 and result.interpolated == 16 * 16 - 16 and result.filled == 0


def test_the_capture_ior_reaches_the_layer(tmp_path):
    slab_capture(tmp_path / "cap", 8, 200, ior=1.4)
    assert capture.read_manifest(tmp_path / "cap").ior == pytest.approx(1.4)
    for extra, expected in (([], 1.4), (["--ior", "1.3"], 1.3)):
        out = tmp_path / f"fit{len(extra)}.usda"
        result = run_subedit("fit", tmp_path / "cap", "-o", out, "--segments", "6", "--json", *extra)
        assert result.returncode == 0, result.stderr
        summary = json.loads(result.stdout)
        assert {"measured", "interpolated", "filled", "filled_error", "floor_fraction"} <= set(summary)
        stage = stage_io.open_stage(out)
        assert material_io.read_material(stage.GetDefaultPrim()).ior == pytest.approx(expected)


def test_a_bad_manifest_ior_is_refused(tmp_path):
    slab_capture(tmp_path / "cap", 8, 50)
    path = tmp_path / "cap" / "manifest.json"
    path.write_text(path.read_text().replace('"ior": 1.0', '"ior": 0.5'))
    with pytest.raises(Exception, match="ior must be a number >= 1"):
        capture.read_manifest(tmp_path / "cap")


def in_model_capture(folder, sigma=0.01):
    """An in-model capture (centre samples of a marble of two wax-like media) with 1 % log-normal noise."""
    medium_a = volumes.Medium(sigma_s=(3.0, 3.5, 4.0), sigma_a=(0.8, 1.2, 2.0))
    medium_b = volumes.Medium(sigma_s=(4.0, 3.0, 3.0), sigma_a=(2.0, 1.2, 0.8))
    truth = analytic.blended_material(analytic.marble_pattern(18, 22, seed=2), medium_a, medium_b,
                                      max_radius=2.5, pixel_pitch=0.2, segments=12)
    capture.generate_capture(truth, folder, noise=capture.NoiseModel(lognormal_sigma=sigma), seed=4)
    return capture.ingest(folder)


IN_MODEL_FIT = fit.FitOptions(segments=12, forward="centre", weights="uniform")


@pytest.fixture(scope="module")
def in_model(tmp_path_factory):
    return in_model_capture(tmp_path_factory.mktemp("in_model") / "cap")


def test_stored_material_is_as_accurate_as_the_fit(in_model):
    """In-model capture with 1 % log-normal noise: the stored material's error within 10 % of the fitted
    profiles' (the issue's goal). On the fit's own n + 1 shape knots the fit's kinks at k rs / n fall
    between the knots k alpha / n (2.40x); the fit tries m = n, 2n, 4n and keeps the first within 1.1x
    (measured 2.40x, 1.26x, 1.01x: m = 4n; deterministic, the margins far beyond float32 rounding)."""
    result = fit.fit_tensor(in_model, IN_MODEL_FIT)
    assert result.error[1] <= 1.1 * result.model_error[1]
    assert result.material.shape_segments == 48 and result.material.segments == 12
    assert list(result.shape_errors) == [12, 24, 48]
    assert result.shape_errors[12] > 2.0 * result.model_error[1]  # the storage on n + 1 knots is what fails
    assert result.summary()["shape_segments"] == 48
    fixed = fit.fit_tensor(in_model, dataclasses.replace(IN_MODEL_FIT, shape_refinement=4))
    assert fixed.error == result.error and list(fixed.shape_errors) == [48]
    with pytest.raises(OptionError, match="shape_refinement"):
        fit.fit_tensor(in_model, dataclasses.replace(IN_MODEL_FIT, shape_refinement=-1))


def test_noisy_capture_keeps_the_fits_knots(tmp_path):
    """At 5 % noise the fit's own kinks are below the noise: m = n stores within 1.1x (measured 1.09x) and
    is kept, so noisy captures write the files they wrote before (no subedit:shapeSegments)."""
    result = fit.fit_tensor(in_model_capture(tmp_path / "cap", sigma=0.05), IN_MODEL_FIT)
    assert result.material.shape_segments == result.material.segments == 12
    assert list(result.shape_errors) == [12]
    assert result.error[1] <= 1.1 * result.model_error[1]
    layer = material_io.write_material(result.material, tmp_path / "m.usda", "M")
    stage = stage_io.open_stage(layer)
    assert not stage.GetPrimAtPath("/M").GetAttribute("subedit:shapeSegments").HasAuthoredValue()


def test_finer_shapes_are_kept_only_where_they_buy_the_error_back(dense):
    """The Monte Carlo slab fitted by log least squares stores at 1.11x on n = 12 knots, but its profiles
    keep above 1e-4 of their peak out to rs (alpha = rs): the shape knots k alpha / m then hold the
    radial knots, the fitted profile is stored exactly on any m, and 2n and 4n store the same error. No
    m passes 1.1x; the fewest whose excess is within 10 % of the least is kept: m = n."""
    result = fit.fit_tensor(dense, fit.FitOptions(segments=12, weights="uniform"))
    assert np.all(result.material.range == RS)
    assert list(result.shape_errors) == [12, 24, 48]
    assert min(result.shape_errors.values()) > 1.1 * result.model_error[1]
    assert result.shape_errors[48] == pytest.approx(result.shape_errors[12], rel=1e-4)
    assert result.material.shape_segments == 12


def test_projected_shapes_store_the_fit_better_than_sampled_ones(in_model):
    """The continuous projection is the least-squares optimum of the stored Rd error of a locally
    homogeneous sample (section 2.8), so it cannot lose to sampling in that norm; at the lattice it
    stores this capture at 2.40x the fitted error against 3.03x on the fit's own knots (m = n): asserted
    below 0.9x sampled's. The fitted profiles are the same (the shapes are taken after the fit), and the
    albedo is kept."""
    on_n = dataclasses.replace(IN_MODEL_FIT, shape_refinement=1)
    projected = fit.fit_tensor(in_model, on_n)
    sampled = fit.fit_tensor(in_model, dataclasses.replace(on_n, shapes="sampled"))
    assert projected.model_error == sampled.model_error
    assert projected.error[1] <= 0.9 * sampled.error[1]
    assert np.array_equal(projected.material.albedo, sampled.material.albedo)
    assert np.array_equal(projected.material.range, sampled.material.range)
    with pytest.raises(OptionError, match="shapes"):
        fit.fit_tensor(in_model, dataclasses.replace(IN_MODEL_FIT, shapes="nearest"))


def test_projection_keeps_a_profile_whose_knots_coincide():
    """When alpha = rs the shape knots are the radial knots: the fitted profile is representable
    exactly, and the projection (Gauss-Legendre over the merged intervals, the ridge and the kept
    albedo) must return the sampled shape to rounding; elsewhere it keeps the albedo (shape integral 1)
    to first order."""
    rng = np.random.default_rng(3)
    n, rs = 8, 2.0
    slopes = -rng.uniform(0.2, 1.0, size=(5, 3, n))  # total fall <= 8 < ln(1 / eps): alpha = rs
    phat = np.concatenate([np.zeros((5, 3, 1)), np.cumsum(slopes * rs / n, axis=-1)], axis=-1)
    c, alpha, sampled = profile.log_profile_to_params(phat, rs)
    assert np.all(alpha == rs)
    projected = fit.fitting.project_shapes(phat, alpha, rs, 0.25, sampled)
    assert np.allclose(projected, sampled, rtol=1e-8)
    # On 2n or 4n shape knots (every radial knot among them) the profile is representable too.
    for factor in (2, 4):
        _, _, finer = profile.log_profile_to_params(phat, rs, shape_segments=factor * n)
        assert np.allclose(finer, profile.refine_shape(sampled, factor), rtol=1e-8)
        assert np.allclose(fit.fitting.project_shapes(phat, alpha, rs, 0.25, finer), finer, rtol=1e-8)
    steep = phat * 25.0  # a fall beyond ln(1 / eps): alpha < rs, the projection differs but integrates to one
    c, alpha, sampled = profile.log_profile_to_params(steep, rs)
    assert np.all(alpha < rs)
    projected = fit.fitting.project_shapes(steep, alpha, rs, 0.25, sampled)
    assert not np.allclose(projected, sampled, rtol=1e-3)
    # The albedo is kept by a linearised constraint: its residual is second order in the shapes' change.
    assert np.allclose(profile.shape_integral(projected), 1.0, atol=1e-3)


def test_filled_points_stay_out_of_the_error(dense):
    cut = dense.valid.copy()
    cut[0, 1:] = False  # the corner keeps only its self pair as entry ...
    for k, (dx, dy) in enumerate(dense.offsets):  # ... and none as exit: filled, with an error of its own
        if dx <= 0 and dy <= 0 and k != 0:
            cut[(-dy) * dense.width + (-dx), k] = False
    tensor = dataclasses.replace(dense, valid=cut, zero=None)
    result = fit.fit_tensor(tensor, fit.FitOptions(segments=12, weights="uniform"))
    assert result.filled >= 1 and result.filled_error is not None
    measured = result.error_map.reshape(-1)[np.arange(tensor.num_points) != 0]
    assert result.error[2] <= measured[measured >= 0].max() + 1e-6
