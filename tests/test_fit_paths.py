"""Fit performance (issue 16, docs/design.md section 2.10): the fast preparation and post-processing
give what the straightforward formulas they replace give, and the whole fit the same material."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from subedit import capture, fit
from subedit.fit import fitting, solver
from subedit.model import analytic, profile, stencil


@pytest.fixture(scope="module")
def tensor(tmp_path_factory):
    """A 14 x 12 veined wax at 0.25 mm, rs = 1 mm (K = 49), with shot noise: zeros, floors and repeats."""
    weight = analytic.marble_pattern(12, 14, seed=2)
    material = analytic.blended_material(weight, analytic.YELLOW_WAX, analytic.BLUE_WAX, max_radius=1.0,
                                         pixel_pitch=0.25, segments=8)
    folder = tmp_path_factory.mktemp("paths") / "cap"
    capture.generate_capture(material, folder, noise=capture.NoiseModel(photons=200), seed=4)
    return capture.ingest(folder)


# The formulas the fast paths replaced, kept here as the reference.

def reference_targets(tensor) -> np.ndarray:
    valid = tensor.valid
    return np.where(valid, 2.0 * np.log(np.where(valid, tensor.rd, 1.0)), 0.0).astype(np.float32)


def reference_floor_fraction(rd, observed, floor) -> float:
    return float((observed & (rd <= floor * (1 + 1e-6))).sum() / max(observed.sum(), 1))


# The host work around the solver (issue 16, item 1; docs/design.md section 2.10): the blocked and
# tabulated paths against the formulas they replaced.

def reference_pair_noise(rd, observed, floor) -> fitting.PairNoise:
    """The per-channel loops of curvature_weight and the float64 comparison of the floor fraction."""
    total = 0.0
    for c in range(3):
        f, v = np.float32(floor[c]), rd[..., c]
        total += float(np.sum(v * (v / (f * (v + f))), dtype=np.float64))
    at = int((observed & (rd <= floor * (1 + 1e-6))).sum())
    return fitting.PairNoise(observed=int(observed.sum()), at_floor=at, shot_weight=total)


def reference_noise_sums(tensor):
    """ForwardModel.noise_sums by reference_pair_noise on the host, over the tensor's measurements."""
    def noise_sums(self, floor, limit, zeros=True):
        mask = tensor.observed() if zeros else tensor.valid
        noise = reference_pair_noise(np.where(mask, tensor.rd, np.float32(0.0)), mask, floor)
        return noise.observed, noise.at_floor, noise.shot_weight
    return noise_sums


def reference_albedo(system, x, points) -> np.ndarray:
    """The outer steps' albedo check by the general segment_moments formula on the host, profile by profile's
    last axis, from the same uploaded (float32) knots."""
    max_radius = system.stencil.max_radius
    mono = np.array(x.numpy()[points].transpose(0, 2, 1), dtype=np.float64)
    mono[..., 0] = np.maximum(mono[..., 0], mono[..., 1])
    mono = np.minimum.accumulate(mono, axis=-1)
    with np.errstate(invalid="ignore"):  # -inf - -inf in a zero tail, taken as flat
        moments = profile.segment_moments(mono, profile.knots(max_radius, mono.shape[-1] - 1))
    return 2.0 * np.pi * moments.sum(-1)


def reference_pixel_quadrature(offsets, pixel_pitch, nodes=stencil.PIXEL_NODES) -> tuple[np.ndarray, np.ndarray]:
    """Every pixel tabulated on its own sub-samples, without the symmetry classes."""
    return stencil._pixel_bins(np.asarray(offsets, np.float64).reshape(-1, 2), pixel_pitch, nodes,
                               stencil.PIXEL_SUBSAMPLES)


def test_preparation_equals_the_reference_formulas(tensor):
    assert tensor.zero.any() and tensor.valid.any()
    np.testing.assert_array_equal(fitting.log_targets(tensor), reference_targets(tensor))       # same float32 ops
    observed = tensor.observed()
    floor = fitting.noise_floor(tensor)
    # The float32 comparison against the rounded-down limit counts exactly the float64 one's pairs,
    # including a value placed exactly on the limit and one just above it.
    rd = np.where(observed, tensor.rd, np.float32(0.0))
    limit = floor * (1 + 1e-6)
    rd[0, 0] = np.float32(limit)
    rd[0, 1] = np.nextafter(np.float32(limit), np.float32(np.inf))
    assert fitting.at_floor_fraction(rd, observed, floor) == reference_floor_fraction(rd, observed, floor)
    assert 0 < fitting.at_floor_fraction(rd, observed, floor) < 1


def test_device_support_counts_equal_the_host_loop(tensor):
    options = fit.FitOptions(segments=8)
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, tensor.max_radius_mm, options.segments)
    y = fitting.log_targets(tensor)
    system = solver.NormalSystem(y, fitting.pair_weights(tensor, "uniform"), stencil, tensor.width, tensor.height,
                                 options.lam, "cpu", mean_weight=1.0)
    node_r, node_w = fitting.pixel_nodes(tensor, "pixel")
    observed = tensor.observed()
    forward = solver.ForwardModel(system, tensor.rd, observed, node_r, node_w)
    np.testing.assert_array_equal(forward.point_support(), fitting.pair_support(tensor, observed))
    np.testing.assert_array_equal(forward.point_support(forward.upload_mask(tensor.valid)),
                                  fitting.pair_support(tensor))


def test_the_fast_fit_gives_the_reference_material(tensor, monkeypatch):
    """The whole fit, with every replaced helper swapped back for its reference formula, stores the same
    material: the same float32 operations in the same order, so equal to float32 rounding (in practice
    bit for bit; 1e-6 relative allows a reordered sum). The albedo check's and the pixel table's inputs
    differ by float64 rounding (1e-9 relative at most; the device's albedos 2e-10, see
    test_device_albedos_equal_the_segment_moments), far below any stopping tolerance."""
    options = fit.FitOptions(segments=8, outer_iters=3)
    fast = fit.fit_tensor(tensor, options)
    with monkeypatch.context() as patch:
        patch.setattr(fitting, "log_targets", reference_targets)
        patch.setattr(solver.ForwardModel, "noise_floor", lambda self: fitting.noise_floor(tensor))
        patch.setattr(solver.ForwardModel, "noise_sums", reference_noise_sums(tensor))
        patch.setattr(fitting, "_albedo", reference_albedo)
        patch.setattr(fitting, "pixel_quadrature", reference_pixel_quadrature)
        patch.setattr(solver.ForwardModel, "point_support",
                      lambda self, mask=None: fitting.pair_support(tensor, tensor.observed()))
        slow = fit.fit_tensor(tensor, options)
    assert fast.outer_iterations == slow.outer_iterations and fast.iterations == slow.iterations
    for name in ("albedo", "range", "shape"):
        np.testing.assert_allclose(getattr(fast.material, name), getattr(slow.material, name), rtol=1e-6, atol=0)
    np.testing.assert_allclose(fast.error_map, slow.error_map, rtol=1e-6, atol=1e-9)
    assert fast.floor_fraction == slow.floor_fraction and fast.filled == slow.filled
    np.testing.assert_allclose(fast.outer_changes, slow.outer_changes, rtol=1e-6)
    assert fast.noise_floor == slow.noise_floor


def _system(tensor, segments=8):
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, tensor.max_radius_mm, segments)
    weights = fitting.pair_weights(tensor, "signal")  # uneven weights: the coupling must pair the right ones
    return solver.NormalSystem(fitting.log_targets(tensor), weights, stencil, tensor.width, tensor.height, 0.01,
                               "cpu", mean_weight=1.0)


def test_one_pass_product_equals_pairs_and_gather(tensor):
    """The CPU's per-point product (coupling weights and diagonal blocks, docs/design.md section 2.5) is the
    per-pair product followed by the per-knot gather, to float32 rounding of reordered sums (1e-5 of the
    largest entry: the stencil's 49 terms of similar size)."""
    system = _system(tensor)
    assert system.one_pass
    rng = np.random.default_rng(3)
    x = solver.wp.array(rng.normal(size=(*system.shape, 3)).astype(np.float32), dtype=solver.wp.vec3, device="cpu")
    one, two = system.zeros(), system.zeros()
    system.apply(x, one)
    system.forward(x, system.pairs)
    system.launch(solver.gather_normal, system.shape[0] * system.shape[1], [
        system.pairs, x, system.offsets, system.knot_start, system.knot_entry, system.knot_coef, system.width,
        system.height, system.reg, system.ridge], [two])
    a, b = one.numpy(), two.numpy()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * np.abs(b).max())
    # The blocks the product uses are the preconditioner's, as the generic per-knot assembly gives them.
    generic = [system.zeros() for _ in range(3)]
    s = system.stencil
    system.launch(solver.assemble_bands, system.shape[0] * system.shape[1], [
        system.omega, system.offsets, system.coef, system.first, system.count, system.knot_start, system.knot_entry,
        system.knot_coef, s.zero, 4.0, system.width, system.height, system.reg, system.ridge], generic)
    for mine, theirs in zip(system.bands, generic, strict=True):
        np.testing.assert_allclose(mine.numpy(), theirs.numpy(), rtol=1e-5, atol=1e-6)


def test_fit_is_independent_of_the_thread_count(tensor, monkeypatch):
    """Every fit kernel is split into tiles on the CPU (kernels.tiling); each item writes only its own
    outputs in a fixed order, so 1, 2 and 3 threads give the same material bit for bit."""
    from subedit.kernels import tiling

    monkeypatch.setattr(tiling, "MIN_TILED", 8)
    for name in ("TILE_POINTS", "TILE_KNOTS", "TILE_ITEMS"):
        monkeypatch.setattr(solver, name, 8)  # tile even this small capture
    monkeypatch.setattr(fitting, "STORE_BLOCK", 48)  # and store it (and check its albedos) in many blocks
    options = fit.FitOptions(segments=8, outer_iters=3)
    results = []
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("SUBEDIT_CPU_THREADS", threads)
        results.append(fit.fit_tensor(tensor, options))
    for other in results[1:]:
        assert other.iterations == results[0].iterations
        for name in ("albedo", "range", "shape"):
            np.testing.assert_array_equal(getattr(other.material, name), getattr(results[0].material, name))
        np.testing.assert_array_equal(other.error_map, results[0].error_map)


@pytest.mark.parametrize("shapes", fitting.SHAPES)
def test_the_stored_material_is_the_same_in_blocks_on_any_number_of_threads(monkeypatch, shapes):
    """stored_material stores blocks of profiles concurrently (kernels.tiling.map_blocks): every profile's
    albedo, range and shape are its own, so blocks of 7 on 1 and 3 threads give the whole array's bits."""
    rng = np.random.default_rng(3)
    n, rs = 6, 2.0
    r = np.linspace(0.0, rs, n + 1)
    phat = np.log(0.4) - r / rng.uniform(0.2, 0.8, (5, 9, 3, 1)) + 0.05 * rng.standard_normal((5, 9, 3, n + 1))
    monkeypatch.setattr(fitting, "STORE_BLOCK", phat.size)  # one block, on the caller's thread
    whole = fitting.stored_material(phat, rs, 0.25, shapes=shapes, shape_segments=2 * n)
    monkeypatch.setattr(fitting, "STORE_BLOCK", 7)  # 20 blocks
    for threads in ("1", "3"):
        monkeypatch.setenv("SUBEDIT_CPU_THREADS", threads)
        blocked = fitting.stored_material(phat, rs, 0.25, shapes=shapes, shape_segments=2 * n)
        for name in ("albedo", "range", "shape"):
            np.testing.assert_array_equal(getattr(blocked, name), getattr(whole, name))


def test_device_albedos_equal_the_segment_moments(tensor, monkeypatch):
    """The outer steps' albedo check on the fit's device (solver.monotone_albedos) is the host's general
    segment_moments formula on the same knots made monotone. The kernel forms e^s - 1 without an expm1: E2's
    numerator cancels to eps / s^2 relative at the series' edge |s| = 1e-3, about 2e-10, hence rtol 1e-9.
    Tiled on 1 and 3 CPU threads it gives the same bits (each point its own). The knots cover both
    branches, flat (series) and steep segments, a rising tail and a dip at r = 0 that monotone lifts, and
    a -inf tail (a zero profile's), which adds nothing."""
    system = _system(tensor)
    m, n1 = system.shape
    rng = np.random.default_rng(11)
    r = np.linspace(0.0, 1.0, n1)
    knots = np.log(0.5) - r[None, :, None] / rng.uniform(0.05, 0.6, (m, 1, 3))
    knots += 0.05 * rng.standard_normal(knots.shape)
    knots[0] = -1.0                            # flat: every segment by the series
    knots[1, -3:] += 2.0                       # a rising tail, cut by the running minimum
    knots[2, 0] = knots[2, 1] - 3.0            # a dip at r = 0, lifted to knot 1
    knots[3, 5:] = -np.inf                     # a zero tail
    x = solver.wp.array(knots.astype(np.float32), dtype=solver.wp.vec3, device="cpu")
    points = np.ones(m, bool)
    got = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("SUBEDIT_CPU_THREADS", threads)
        got[threads] = fitting._albedo(system, x, points)
    np.testing.assert_array_equal(got["1"], got["3"])
    np.testing.assert_allclose(got["1"], reference_albedo(system, x, points), rtol=1e-9, atol=0)
    assert np.all(np.isfinite(got["1"])) and np.all(got["1"] > 0)


def test_inexact_outer_steps(tensor, monkeypatch):
    """The forcing terms (docs/design.md section 2.5) start at FORCING_MAX and follow the slowest channel's
    squared ratio of starting residuals within [tol, FORCING_MAX]; the inexact outer steps need far fewer
    PCG iterations than exact ones (how far the material moves is measured on benchmark captures,
    docs/benchmarks.md; tests/test_fit_accuracy.py holds it to the truth)."""
    first, rule = fitting.inexact_steps(1e-4)
    assert first == fitting.FORCING_MAX
    step = lambda norm: solver.SolveResult(x=None, iterations=1, residual=0.0, history=[], seconds=0.0,  # noqa: E731
                                           converged=True, start_residual=np.array(norm))
    assert rule(step([1.0, 1.0, 1.0])) == fitting.FORCING_MAX            # the first step sets the scale
    assert rule(step([0.01, 0.1, 0.001])) == pytest.approx(0.9 * 0.1**2)  # the slowest channel decides
    assert rule(step([1e-9, 1e-9, 1e-9])) == 1e-4                        # never below tol
    # Without the curvature prior (section 2.8), which conditions the steps so well that exact ones need few.
    options = fit.FitOptions(segments=8, outer_iters=4, curvature_prior=None)
    inexact = fit.fit_tensor(tensor, options)
    monkeypatch.setattr(fitting, "FORCING_MAX", options.tol)
    monkeypatch.setattr(fitting, "START_TOL", options.tol)
    exact = fit.fit_tensor(tensor, options)
    assert inexact.outer_iterations == exact.outer_iterations == 4
    assert 4 * inexact.iterations < exact.iterations


def test_cuda_kernels_fit_the_same_material_on_the_cpu(tensor, monkeypatch):
    """The per-pair product and per-knot gather that CUDA runs (solver.CPU_ONE_PASS off) fit the material the
    CPU's one-pass kernels fit: the same sums in another order, so equal to float32 rounding carried
    through the outer steps (1e-3 relative)."""
    options = fit.FitOptions(segments=8, outer_iters=3)
    one_pass = fit.fit_tensor(tensor, options)
    monkeypatch.setattr(solver, "CPU_ONE_PASS", False)
    pairs = fit.fit_tensor(tensor, options)
    assert pairs.outer_iterations == one_pass.outer_iterations
    for name in ("albedo", "range"):
        np.testing.assert_allclose(getattr(pairs.material, name), getattr(one_pass.material, name), rtol=1e-3)
    np.testing.assert_allclose(pairs.error, one_pass.error, rtol=1e-3)


def test_noise_sums_equal_the_reference_formulas(tensor):
    """One blocked pass gives the counts exactly and the shot-noise weight sum to float64 rounding of
    the same float32 terms summed in another order (at most n eps relative for n positive terms)."""
    observed = tensor.observed()
    rd = np.where(observed, tensor.rd, np.float32(0.0))
    floor = fitting.noise_floor(tensor)
    fast, slow = fitting.pair_noise(rd, observed, floor), reference_pair_noise(rd, observed, floor)
    assert (fast.observed, fast.at_floor) == (slow.observed, slow.at_floor) and 0 < fast.at_floor < fast.observed
    assert fast.shot_weight == pytest.approx(slow.shot_weight, rel=rd.size * np.finfo(np.float64).eps)
    assert fitting.curvature_weight(rd, observed, floor, 0.5, 1.0) == pytest.approx(
        slow.curvature_weight(0.5, 1.0), rel=rd.size * np.finfo(np.float64).eps)
    assert fitting.at_floor_fraction(rd, observed, floor) == slow.floor_fraction
    assert fitting.curvature_weight(rd, observed, floor, 0.5, None) == 0.0


def test_device_noise_passes_equal_the_host_ones(tensor):
    """The fit's floor and noise sums, taken on the device from the forward model's measurements (kernels
    measured_range, noise_sums), equal the host's noise_floor and pair_noise: the floor exactly (a min and a
    max), the counts exactly, the weight sum to float64 rounding of the same float32 terms in another order.
    Only the measured entries are read (NaN elsewhere changes nothing), and a channel with no measurement
    has the host's floor of 1."""
    observed, valid = tensor.observed(), tensor.valid
    rd = np.where(observed, tensor.rd, np.float32(np.nan))
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, tensor.max_radius_mm, 8)
    system = solver.NormalSystem(None, None, stencil, tensor.width, tensor.height, 0.01, "cpu", mean_weight=1.0,
                                 assemble=False)
    forward = solver.ForwardModel(system, rd, observed, *fitting.pixel_nodes(tensor, "pixel"))
    floor = forward.noise_floor()
    np.testing.assert_array_equal(floor, fitting.noise_floor(tensor))
    clean = np.where(observed, tensor.rd, np.float32(0.0))
    for zeros, mask in ((True, observed), (False, valid)):
        count, at, weight = forward.noise_sums(floor, fitting._floor_limit(floor), zeros=zeros)
        host = fitting.pair_noise(clean, mask, floor)
        assert (count, at) == (host.observed, host.at_floor) and 0 < at < count
        assert weight == pytest.approx(host.shot_weight, rel=clean.size * np.finfo(np.float64).eps)
    # The counts the weights' normalisation divides by: those of the sums with zeros (every observed pair),
    # else counted from the mask; a channel with none counts 1.
    per_channel = np.count_nonzero(observed.reshape(-1, 3), axis=0)
    forward.noise_sums(floor, fitting._floor_limit(floor), zeros=False)
    np.testing.assert_array_equal(forward.observed_counts, per_channel)
    blind = observed.copy()
    blind[..., 2] = False
    unseen = dataclasses.replace(tensor, valid=valid & blind, zero=tensor.zero & blind)
    blind_forward = solver.ForwardModel(system, rd, blind, *fitting.pixel_nodes(tensor, "pixel"))
    np.testing.assert_array_equal(blind_forward.noise_floor(), fitting.noise_floor(unseen))
    assert fitting.noise_floor(unseen)[2] == 1.0
    np.testing.assert_array_equal(blind_forward.observed_counts, [*per_channel[:2], 1])
    fresh = solver.ForwardModel(system, rd, observed, *fitting.pixel_nodes(tensor, "pixel"))
    np.testing.assert_array_equal(fresh.observed_counts, per_channel)


def test_pixel_quadrature_by_symmetry_equals_each_pixels_own():
    """Tabulated once per class of the stencil's eightfold symmetry, every pixel's rule is the one its own
    sub-samples give: the same masses, radii to float64 rounding of reordered bin sums (<= 1024 terms);
    the pixel-area nodes of the near pixels alone equal the full table's."""
    offsets = stencil.stencil_offsets(2.0, 0.3)
    for nodes, subsamples in ((16, 32), (4, 7)):
        radii, weights = stencil.pixel_quadrature(offsets, 0.3, nodes, subsamples)
        own_r, own_w = stencil._pixel_bins(offsets.astype(np.float64), 0.3, nodes, subsamples)  # one by one
        np.testing.assert_array_equal(weights, own_w)
        np.testing.assert_allclose(radii, own_r, rtol=1e-13, atol=0)
    tensor = stencil.StencilTensor(width=1, height=1, pixel_pitch_mm=0.3, max_radius_mm=2.0, offsets=offsets,
                                   radii_mm=stencil.stencil_radii(offsets, 2.0, 0.3),
                                   rd=np.zeros((1, len(offsets), 3), np.float32),
                                   valid=np.zeros((1, len(offsets), 3), bool), captured=np.ones(1, bool),
                                   invalid_counts={})
    node_r, node_w = fitting.pixel_nodes(tensor, "pixel")
    full_r, full_w = stencil.pixel_quadrature(offsets, 0.3)
    near = tensor.radii_mm <= fitting.NEAR_PIXELS * 0.3 * (1 + 1e-9)
    np.testing.assert_array_equal(node_r[near], np.minimum(full_r[near], 2.0))
    np.testing.assert_array_equal(node_w[near], full_w[near])
    np.testing.assert_array_equal(node_r[~near], np.repeat(tensor.radii_mm[~near, None], stencil.PIXEL_NODES, 1))
    np.testing.assert_array_equal(node_w[~near], np.eye(1, stencil.PIXEL_NODES).repeat((~near).sum(), 0))


def test_tridiagonal_solves_equal_a_dense_solve():
    """The knot-major Thomas elimination, shared by two right-hand sides, solves each diagonally dominant
    system as a dense solve does (condition number below 3: 1e-13 relative)."""
    rng = np.random.default_rng(7)
    upper = rng.uniform(-1.0, 1.0, size=(5, 11))
    diag = 2.5 + rng.uniform(0.0, 1.0, size=(5, 12))
    factor = fitting._thomas_factor(upper, diag)
    for rhs in (rng.normal(size=(5, 12)), rng.normal(size=(5, 12))):
        x = fitting._thomas_solve(factor, rhs)
        for i in range(5):
            dense = np.diag(diag[i]) + np.diag(upper[i], 1) + np.diag(upper[i], -1)
            np.testing.assert_allclose(x[i], np.linalg.solve(dense, rhs[i]), rtol=1e-13, atol=1e-13)


def test_window_start_without_gaps_is_the_log_mean(monkeypatch):
    """Where every knot has observations the start is ln(total / count) per knot, as the gap-filling path gives
    (each knot's own window: no pooling, tests/test_fit_outer.py)."""
    monkeypatch.setattr(fitting, "WINDOW_COUNTS", 0.0)
    rng = np.random.default_rng(3)
    count = rng.integers(1, 9, size=(4, 6, 3)).astype(np.float32)
    total = (rng.uniform(0.0, 2.0, size=count.shape) * (rng.uniform(size=count.shape) > 0.2)).astype(np.float32)
    floor = np.array([0.1, 0.2, 0.3])
    x = fitting.window_start(total, count, floor)
    mean = np.where(total > 0, total.astype(np.float64) / count, 0.5 * floor / count)
    np.testing.assert_array_equal(x, np.log(mean).astype(np.float32))
    gap = count.copy()
    gap[0, 2] = 0.0
    np.testing.assert_array_equal(fitting.window_start(total, gap, floor)[1:], x[1:])


@pytest.mark.parametrize("factor", [1, 2])
def test_stored_profiles_on_the_device_equal_the_host_steps(monkeypatch, factor):
    """solver.stored_profiles runs fitting._stored_rows' steps (monotone, re-parameterised, projected,
    consistent) one thread a profile in float64. The float64 paths agree to ~1e-15 but order some sums
    and the normalisation differently, so the float32 values stored agree to one rounding (rtol 2^-23),
    over noisy, steep and shallow profiles, a flat one (alpha = rs), a rising tail and a dip at r = 0.
    In launches of 7 profiles (a small scratch bound) tiled on 3 threads they are one launch's bits."""
    rng = np.random.default_rng(5)
    n, rs, pitch = 8, 2.0, 0.25
    r = np.linspace(0.0, rs, n + 1)
    rows = np.log(0.4) - r / rng.uniform(0.05, 1.5, (60, 1)) + 0.05 * rng.standard_normal((60, n + 1))
    rows[0] = -1.0                   # flat: the range is rs, the projection's systems all of one slope
    rows[1, -3:] += 2.0              # a rising tail, cut by the running minimum
    rows[2, 0] = rows[2, 1] - 3.0    # a dip at r = 0, lifted to knot 1
    m = factor * n
    host = fitting._stored_rows(rows, rs, pitch, m, "projected", None)
    device = fitting.stored_rows_on_device(rows, rs, pitch, m, "cpu")
    for name, h, d in zip(("albedo", "range", "shape"), host, device, strict=True):
        assert d.dtype == np.float32, name
        np.testing.assert_allclose(d, h.astype(np.float32), rtol=2.0**-23, atol=0, err_msg=name)
    assert device[1][0] == rs
    monkeypatch.setattr(solver, "STORED_SCRATCH_BYTES", 7 * 8 * (solver.STORED_SLOTS * (m + 1) + 2 * (n + 1)))
    monkeypatch.setenv("SUBEDIT_CPU_THREADS", "3")
    for d, again in zip(device, fitting.stored_rows_on_device(rows, rs, pitch, m, "cpu"), strict=True):
        np.testing.assert_array_equal(again, d)
    whole = fitting.stored_material(rows.reshape(4, 5, 3, n + 1), rs, pitch, shape_segments=m, device="cpu")
    np.testing.assert_array_equal(whole.shape.reshape(60, m + 1), device[2])
