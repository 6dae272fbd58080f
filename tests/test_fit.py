"""The fitter: in-model round trips, noise, the scipy reference, robustness, and the known failure case."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from subedit import capture, fit
from subedit.errors import OptionError
from subedit.fit import reference as reference
from subedit.fit import solver
from subedit.model import analytic, profile
from subedit.simulate import montecarlo, volumes
from subedit.usd import material_io, stage_io

from .conftest import run_subedit

# Dense wax-like media with ranges of 1-2 mm, so a 2.5 mm radius holds the whole profile and a
# few-mm sample is wider than two radii (every point sees its profile's tail in some direction).
DENSE_A = volumes.Medium(sigma_s=(3.0, 3.5, 4.0), sigma_a=(0.8, 1.2, 2.0))
DENSE_B = volumes.Medium(sigma_s=(4.0, 3.0, 3.0), sigma_a=(2.0, 1.2, 0.8))
RS, PITCH, SEGMENTS = 2.5, 0.2, 12   # 12.5 px radius: about one knot per pixel of radius
#: In-model captures sample Rd at pixel centres (capture.generate_capture), with multiplicative noise:
#: fit them with that model and the paper's log-domain least squares.
IN_MODEL = fit.FitOptions(segments=SEGMENTS, forward="centre", weights="uniform")


@pytest.fixture(scope="module")
def truth():
    """A 22 x 18 two-medium material (ground truth of the in-model tests)."""
    weight = analytic.marble_pattern(18, 22, seed=2)
    return analytic.blended_material(weight, DENSE_A, DENSE_B, max_radius=RS, pixel_pitch=PITCH, segments=SEGMENTS)


@pytest.fixture(scope="module")
def exact(truth):
    return capture.exact_stencil(truth)


@pytest.fixture(scope="module")
def model_truth(truth):
    """The truth in the fitter's own space: the generator's Rd comes from ``truth.log_profiles()``."""
    return fit.stored_material(truth.log_profiles(), RS, PITCH)


def test_in_model_round_trip_recovers_the_maps(tmp_path, truth, model_truth):
    capture.generate_capture(truth, tmp_path / "cap")
    result, _ = fit.fit_capture(tmp_path / "cap", IN_MODEL)
    assert result.converged and result.filled == 0
    assert np.all(model_truth.range < RS)  # the range is a real crossing, not the clamp
    assert np.abs(result.material.albedo / model_truth.albedo - 1).max() < 0.01
    assert np.abs(result.material.range / model_truth.range - 1).max() < 0.01
    assert result.model_error[1] < 0.005
    # The stored material adds only the re-parameterisation's own resampling (docs/design.md section 3).
    _, conversion = fit.fit_errors(solver_for(capture.exact_stencil(truth)), model_truth.log_profiles(),
                                   capture.exact_stencil(truth).valid)
    assert result.error[1] <= conversion[1] + 0.001


def solver_for(tensor) -> solver.NormalSystem:
    y = np.where(tensor.valid, 2 * np.log(np.where(tensor.valid, tensor.rd, 1)), 0).astype(np.float32)
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, RS, SEGMENTS)
    return solver.NormalSystem(y, tensor.valid.astype(np.float32), stencil, tensor.width, tensor.height, 0.01)


def test_lognormal_noise_reaches_the_noise_floor(truth, exact, tmp_path):
    """Multiplicative noise exp(sigma z), sigma = 5 %: the fit splits the noise with the truth.

    The floor per point is f_i = ||Rd_noisy - Rd_true|| / ||Rd_noisy||, about sigma by the noise
    model. The fit is (nearly) the least-squares projection of the noisy data onto the model,
    which contains the truth, so per point its residual e_i and its distance to the truth t_i
    satisfy e_i^2 + t_i^2 = f_i^2 (Pythagoras), up to the log-versus-linear domain and the
    regulariser; we allow 10 %. The residual cannot exceed the floor (the truth is a candidate).
    The metric is dominated by each point's brightest pairs near r = 0, where every point has
    its own unknowns, so the fit absorbs a good share of the noise there (e_i well below f_i).
    """
    sigma = 0.05
    capture.generate_capture(truth, tmp_path / "noisy", noise=capture.NoiseModel(lognormal_sigma=sigma), seed=4)
    noisy = capture.ingest(tmp_path / "noisy")
    floor_map, floor = fit.fit_errors(solver_for(noisy), truth.log_profiles(), noisy.valid)
    assert floor[1] == pytest.approx(sigma, rel=0.1)
    result = fit.fit_tensor(noisy, fit.FitOptions(segments=SEGMENTS, forward="centre", weights="uniform"))
    residual_map, residual = fit.fit_errors(solver_for(noisy), result.phat, noisy.valid)
    to_truth_map, _ = fit.fit_errors(solver_for(exact), result.phat, exact.valid)
    assert residual[1] <= floor[1] * 1.02
    pythagoras = np.sqrt(residual_map**2 + to_truth_map**2) / floor_map
    assert pythagoras.mean() == pytest.approx(1.0, abs=0.1)


def test_warp_solver_agrees_with_scipy_lsqr(exact):
    """Same normal equations; PCG stopped at relative residual 1e-6 in float32.

    float32 data and unknowns carry ~1e-7 relative rounding (the tail knots reach |ln P| ~ 100);
    the least constrained knots (at the largest radii) amplify it by their conditioning, about
    1e3-1e4 here, so the solutions agree to 1e-3 relative to |ln P|, and far better on average.
    """
    y = np.where(exact.valid, 2 * np.log(np.where(exact.valid, exact.rd, 1)), 0).astype(np.float32)
    omega = exact.valid.astype(np.float32)
    stencil = solver.build_stencil(exact.offsets, exact.radii_mm, RS, SEGMENTS)
    system = solver.NormalSystem(y, omega, stencil, exact.width, exact.height, lam=0.01)
    ours = solver.solve(system, x0=system.local_estimate(), tol=1e-6)
    theirs, _, _ = reference.solve_reference(y, omega, stencil, exact.width, exact.height, 0.01, system.ridge)
    assert ours.converged
    assert np.all(np.abs(ours.x - theirs) <= 1e-3 * (1 + np.abs(theirs)))
    assert np.abs(ours.x - theirs).mean() < 1e-4


def test_block_jacobi_cuts_iterations(exact):
    plain = fit.fit_tensor(exact, dataclasses.replace(IN_MODEL, precondition=False, tol=1e-5, max_iters=500))
    pcg = fit.fit_tensor(exact, dataclasses.replace(IN_MODEL, tol=1e-5))
    assert pcg.converged and plain.converged
    assert pcg.iterations * 2 <= plain.iterations


def test_fitted_material_is_consistent(exact):
    """Symmetric Rd by construction; stored shapes non-increasing and normalised."""
    material = fit.fit_tensor(exact, IN_MODEL).material
    shape = material.shape.astype(np.float64)
    assert np.all(np.diff(shape, axis=-1) <= 0)
    assert np.allclose(profile.shape_integral(shape), 1.0, rtol=1e-5)  # float32 storage
    phat = material.log_profiles()
    a, b = phat[3, 4], phat[10, 15]
    r = np.linspace(0, RS, 7)[:, None]
    assert np.array_equal(profile.bssrdf(a, b, r, RS), profile.bssrdf(b, a, r, RS))


def test_holes_zeros_and_negative_pixels_give_finite_output(truth, tmp_path):
    beams = capture.beam_pattern(truth.width, truth.height, "all")
    keep = ~((beams[:, 0] > 5) & (beams[:, 0] < 12) & (beams[:, 1] > 4) & (beams[:, 1] < 10))  # a hole
    capture.generate_capture(truth, tmp_path / "cap", beams=beams[keep],
                             noise=capture.NoiseModel(read_noise=0.002), seed=1)  # noise makes pixels <= 0
    tensor = capture.ingest(tmp_path / "cap")
    tensor.valid[:40] = False  # two rows that measured nothing at all, as entries
    tensor.valid[:, :, 1] &= tensor.rd[:, :, 1] > 0
    result = fit.fit_tensor(tensor, IN_MODEL)
    for name in ("albedo", "range", "shape"):
        assert np.all(np.isfinite(getattr(result.material, name))), name
    assert tensor.invalid_counts["non_positive"] > 0 and tensor.invalid_counts["not_captured"] > 0


def test_points_without_pairs_are_filled_from_neighbours(exact):
    tensor = fit.restrict_radius(exact, RS)
    cut = tensor.valid.copy()
    cut[0] = False  # the corner point as entry ...
    for k, (dx, dy) in enumerate(tensor.offsets):  # ... and as exit
        if dx <= 0 and dy <= 0:
            p = (-dy) * tensor.width + (-dx)
            if p < tensor.num_points:
                cut[p, k] = False
    tensor = dataclasses.replace(tensor, valid=cut)
    result = fit.fit_tensor(tensor, IN_MODEL)
    assert result.filled == 1
    assert np.array_equal(result.material.shape[0, 0], result.material.shape[0, 1]) or np.array_equal(
        result.material.shape[0, 0], result.material.shape[1, 0])


def test_blocking_wall_error_map_marks_the_wall(tmp_path):
    """Paper Figure 5b: a wall thinner than a texel blocks transport between neighbours of one
    material; the factored model cannot express that, so the error concentrates along the wall.

    4000 photons per beam put the Monte Carlo noise floor (about 5 % here, far from the wall)
    well below the wall's effect (about 20 % beside it); the assertion compares columns.
    """
    entry = volumes.library_entry("blocking-wall")
    width, height, pitch, rs = 20, 8, 0.3, 1.5
    volume = entry.volume(width, height, pitch)
    montecarlo.simulate_capture(volume, tmp_path / "wall", width, height, pitch, rs, photons=4000, seed=3)
    result, _ = fit.fit_capture(tmp_path / "wall", fit.FitOptions(segments=5))
    errors = result.error_map
    near = errors[:, width // 2 - 1:width // 2 + 1].mean()
    far = np.concatenate([errors[:, 2:5], errors[:, -5:-2]], axis=1).mean()
    assert near > 2.0 * far


def test_written_layer_holds_the_error_map(tmp_path, exact, truth):
    capture.generate_capture(truth, tmp_path / "cap", beams="all")
    result = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "fit.usda", "--segments", str(SEGMENTS),
                         "--material-name", "Wax", "--forward", "centre", "--weights", "uniform", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert {"error", "iterations", "residual", "seconds", "device", "points", "stencil"} <= set(summary)
    assert set(summary["error"]) == {"min", "avg", "max"} and summary["points"] == truth.width * truth.height
    stage = stage_io.open_stage(tmp_path / "fit.usda")
    prim = stage.GetPrimAtPath("/Wax")
    material = material_io.read_material(prim)
    assert material.fit_error == pytest.approx((summary["error"]["min"], summary["error"]["avg"],
                                                summary["error"]["max"]), rel=1e-6)
    error_map = material_io.read_error_map(prim)
    assert error_map.shape == (truth.height, truth.width) and np.all(error_map >= 0)
    assert run_subedit("check", tmp_path / "fit.usda").returncode == 0


@pytest.mark.parametrize("args,message", [
    (["--segments", "1"], "--segments 1"), (["--lambda", "-1"], "--lambda"), (["--max-radius", "99"], "exceeds"),
])
def test_cli_rejects_bad_options(tmp_path, truth, args, message):
    capture.generate_capture(truth, tmp_path / "cap", beams="stride:4")
    result = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "x.usda", *args)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "x.usda").exists()


@pytest.mark.parametrize("options,field", [
    ({"segments": 1}, "segments"), ({"lam": -1.0}, "lam"), ({"lam": float("inf")}, "lam"),
    ({"max_radius": 0.0}, "max_radius"),
    ({"weights": "bogus"}, "weights"), ({"forward": "bogus"}, "forward"),
    ({"ior": 0.5}, "ior"), ({"tol": 1.0}, "tol"), ({"max_iters": -1}, "max_iters"),
    ({"far_nodes": 17}, "far_nodes"), ({"far_nodes": 4, "forward": "centre"}, "far_nodes"),
])
def test_options_name_the_field_not_a_flag(options, field):
    with pytest.raises(OptionError) as info:
        fit.FitOptions(**options).check()
    assert info.value.option == field and str(info.value).startswith(f"{field} ") and "--" not in str(info.value)


def test_far_nodes_flag_reaches_the_fit(tmp_path, truth):
    """``--far-nodes 4`` fits what ``FitOptions(far_nodes=4)`` fits (bit for bit: the same code and data), which
    differs from the default's centre samples; with ``--forward centre`` it is refused (it would change nothing)."""
    capture.generate_capture(truth, tmp_path / "cap", beams="all", noise=None)
    result = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "far.usda", "--segments", str(SEGMENTS),
                         "--far-nodes", "4", "--material-name", "Wax")
    assert result.returncode == 0, result.stderr
    stage = stage_io.open_stage(tmp_path / "far.usda")
    written = material_io.read_material(stage.GetPrimAtPath("/Wax"))
    far, _ = fit.fit_capture(tmp_path / "cap", fit.FitOptions(segments=SEGMENTS, far_nodes=4))
    centre, _ = fit.fit_capture(tmp_path / "cap", fit.FitOptions(segments=SEGMENTS))
    np.testing.assert_array_equal(written.albedo, far.material.albedo)
    assert np.abs(far.material.albedo - centre.material.albedo).max() > 1e-4  # the far pixels' area reached the fit
    refused = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "x.usda", "--far-nodes", "4", "--forward", "centre")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "--far-nodes 4: applies only to the pixel forward model" in refused.stderr
    assert not (tmp_path / "x.usda").exists()


def test_a_radius_beyond_the_capture_names_the_option(exact):
    with pytest.raises(OptionError, match=r"max_radius 99.0: exceeds the capture's"):
        fit.restrict_radius(exact, 99.0)


def test_cli_missing_capture(tmp_path):
    result = run_subedit("fit", tmp_path / "nothing", "-o", tmp_path / "x.usda")
    assert result.returncode == 2 and "nothing" in result.stderr


def test_tails_beyond_the_measured_radius_decay(exact, model_truth):
    """Far pixels lost to noise (as in Monte Carlo captures) must not let tails rise and inflate the albedo.

    Pairs beyond 1.2 mm are dropped; the profile there is then unknown, and the extrapolation
    only has to decay: the albedo may miss the dropped tail's energy (a few percent here) but
    never gains, and the fitted profiles fall monotonically beyond the cut.
    """
    tensor = fit.restrict_radius(exact, RS)
    tensor = dataclasses.replace(tensor, valid=tensor.valid & (tensor.radii_mm <= 1.2)[None, :, None])
    result = fit.fit_tensor(tensor, fit.FitOptions(segments=SEGMENTS, forward="centre", weights="uniform"))
    cut = int(np.floor(1.2 / (RS / SEGMENTS))) + 1
    assert np.all(np.diff(result.phat[..., cut:], axis=-1) < 0)
    ratio = result.material.albedo / model_truth.albedo
    assert np.all(ratio < 1.01) and np.all(ratio > 0.9)
