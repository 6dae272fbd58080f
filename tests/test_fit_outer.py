"""The fit's outer steps (issue 16 item 1, issue 15 low photon counts; docs/design.md sections 2.5, 2.8, 2.10):
the window start and the noise-relative stopping rule reach the fixed point of many steps in fewer steps, and
the CPU's one-pass Fisher-scoring step assembles the system the three passes assemble."""

from __future__ import annotations

import numpy as np
import pytest
from subedit import capture, fit
from subedit.fit import fitting, solver
from subedit.model import analytic


@pytest.fixture(scope="module")
def tensor(tmp_path_factory):
    """A 20 x 20 veined wax at 0.2 mm, rs = 1.6 mm (K = 197), 4000 photons: shot noise, zeros in the tails."""
    weight = analytic.marble_pattern(20, 20, seed=5)
    material = analytic.blended_material(weight, analytic.YELLOW_WAX, analytic.BLUE_WAX, max_radius=1.6,
                                         pixel_pitch=0.2, segments=8)
    folder = tmp_path_factory.mktemp("outer") / "cap"
    capture.generate_capture(material, folder, noise=capture.NoiseModel(photons=4000), seed=7)
    return capture.ingest(folder)


def counts_noise(tensor) -> np.ndarray:
    """Each point's relative Poisson noise of its window's energy, 1 / sqrt(counts), per channel (H, W, 3)."""
    rd = np.where(tensor.observed(), tensor.rd, 0.0).sum(axis=1, dtype=np.float64)
    sigma = 1.0 / np.sqrt(np.maximum(rd / fitting.noise_floor(tensor), 1.0))
    return sigma.reshape(tensor.height, tensor.width, 3)


def fixed_steps(tensor, steps: int, window: bool) -> fit.FitResult:
    """A fit of exactly ``steps`` outer steps (no stopping rule) from the window start or the former one."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(fitting, "WINDOW_START", window)
        patch.setattr(fitting, "OUTER_NOISE", 0.0)
        patch.setattr(fitting, "OUTER_TOL", 0.0)
        return fit.fit_tensor(tensor, fit.FitOptions(segments=8, outer_iters=steps))


def test_fewer_steps_reach_the_fixed_point_of_many(tensor, monkeypatch):
    """Many steps from either start end at the same material (the objective of section 2.8 is unchanged); the
    default fit (window start, noise-relative rule) stops after fewer steps than the former start and rule,
    within the same tolerance of that material, and stores it with the former's error (within 1 %).

    Tolerance: 40 steps leave each albedo moving by well under 1e-3 a step (linear convergence), against the
    albedos' own Poisson noise sigma of 1-4 % (1 / sqrt(counts) of each window); the rule stops once no albedo
    moves by 0.1 sigma, so with a measured ratio of at most 0.7 a step what is left is 0.1 x 0.7 / 0.3 ~ 0.25
    sigma at most: within 0.25 sigma the data cannot tell the materials apart.
    """
    window, former = fixed_steps(tensor, 40, True), fixed_steps(tensor, 40, False)
    sigma = counts_noise(tensor)
    measured = (window.error_map >= 0)[..., None] & np.ones(3, bool)
    apart = np.abs(window.material.albedo / former.material.albedo - 1.0)
    assert (apart[measured] <= 0.25 * sigma[measured]).all(), float((apart / sigma)[measured].max())
    fast = fit.fit_tensor(tensor, fit.FitOptions(segments=8))
    moved = np.abs(fast.material.albedo / window.material.albedo - 1.0)
    assert (moved[measured] <= 0.25 * sigma[measured]).all(), float((moved / sigma)[measured].max())
    monkeypatch.setattr(fitting, "WINDOW_START", False)
    monkeypatch.setattr(fitting, "OUTER_NOISE", 0.0)
    before = fit.fit_tensor(tensor, fit.FitOptions(segments=8))
    assert fast.outer_iterations < before.outer_iterations, (fast.outer_changes, before.outer_changes)
    assert len(fast.outer_changes) == fast.outer_iterations
    assert fast.error[1] <= 1.01 * before.error[1] and fast.model_error[1] <= 1.01 * before.model_error[1]


def test_window_start_means_and_gaps(monkeypatch):
    """ln of the hat-weighted window mean; a knot of zeros at half a count over its pairs; unseen knots copied
    (each knot's own window: no pooling)."""
    monkeypatch.setattr(fitting, "WINDOW_COUNTS", 0.0)
    total = np.array([[[4.0], [1.0], [0.0], [0.0], [0.0]]])
    count = np.array([[[2.0], [4.0], [8.0], [0.5], [0.0]]])
    floor = np.array([0.1])
    x = fitting.window_start(total, count, floor)[0, :, 0]
    np.testing.assert_allclose(x, np.log([2.0, 0.25, 0.05 / 8.0, 0.05, 0.05]), rtol=1e-6)
    first_unseen = fitting.window_start(np.array([[[0.0], [3.0]]]), np.array([[[0.0], [1.0]]]), floor)[0, :, 0]
    np.testing.assert_allclose(first_unseen, np.log([3.0, 3.0]), rtol=1e-6)


def test_window_start_pools_sparse_windows():
    """A knot whose window holds fewer than WINDOW_COUNTS counts takes the mean of the smallest symmetric pool of
    knots that holds them (clipped at the profile's ends); with no such pool it keeps its own window."""
    assert fitting.WINDOW_COUNTS == 4.0
    floor = np.array([0.1])  # four counts: a pooled total of 0.4
    total = np.array([[[4.0], [1.0], [0.0], [0.2], [0.0], [0.0]]])
    count = np.array([[[2.0], [4.0], [8.0], [8.0], [8.0], [0.5]]])
    x = fitting.window_start(total, count, floor)[0, :, 0]
    wide = 1.2 / 28.5  # knots 1-5: the first pool of four counts for knots 3 (h = 2), 4 (h = 3) and 5 (h = 4)
    np.testing.assert_allclose(x, np.log([2.0, 0.25, 1.2 / 20.0, wide, wide, wide]), rtol=1e-6)
    sparse = fitting.window_start(np.array([[[0.1], [0.0], [0.0]]]), np.array([[[1.0], [2.0], [3.0]]]), floor)
    np.testing.assert_allclose(sparse[0, :, 0], np.log([0.1, 0.05 / 2.0, 0.05 / 3.0]), rtol=1e-6)


def test_window_start_and_tails_are_the_same_in_blocks_on_any_number_of_threads(monkeypatch):
    """window_start and extrapolate_tails run blocks of points concurrently (kernels.tiling.map_blocks): each
    point's pools, copied knots and tails are its own, so blocks of 2 points on 1 and 3 threads give one whole
    block's bits, with sparse, zero and unseen knots in every block."""
    rng = np.random.default_rng(5)
    count = (rng.integers(0, 6, size=(23, 9, 3)) * (rng.uniform(size=(23, 9, 3)) > 0.25)).astype(np.float32)
    total = (rng.uniform(0.0, 0.3, size=count.shape) * (rng.uniform(size=count.shape) > 0.3) * (count > 0))
    floor = np.array([0.05, 0.1, 0.2])
    assert 0 < np.count_nonzero(total < fitting.WINDOW_COUNTS * floor) < total.size
    assert (count == 0).any() and ((total == 0) & (count > 0)).any()
    monkeypatch.setattr(fitting, "STORE_BLOCK", 3 * len(count))  # one block, on the caller's thread
    whole = fitting.window_start(total.astype(np.float32), count, floor)
    tails = fitting.extrapolate_tails(whole, count)
    assert (tails != whole).any()  # some tails beyond the last supported knot
    monkeypatch.setattr(fitting, "STORE_BLOCK", 6)  # blocks of 2 points
    for threads in ("1", "3"):
        monkeypatch.setenv("SUBEDIT_CPU_THREADS", threads)
        np.testing.assert_array_equal(fitting.window_start(total.astype(np.float32), count, floor), whole)
        np.testing.assert_array_equal(fitting.extrapolate_tails(whole, count), tails)


def test_outer_tolerance_is_never_below_outer_tol():
    tol = fitting.outer_tolerance(np.array([[1e6, 100.0, 0.0]]), np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(tol, [[fitting.OUTER_TOL, fitting.OUTER_NOISE * 0.1, fitting.OUTER_TOL]])


def _forward(tensor, segments=8):
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, tensor.max_radius_mm, segments)
    zeros = np.zeros(tensor.rd.shape, np.float32)
    system = solver.NormalSystem(zeros, zeros, stencil, tensor.width, tensor.height, 0.01, "cpu", mean_weight=1.0,
                                 assemble=False)
    node_r, node_w = fitting.pixel_nodes(tensor, "pixel")
    observed = tensor.observed()
    rd = np.where(observed, tensor.rd, np.float32(0.0)).astype(np.float32)
    return system, solver.ForwardModel(system, rd, observed, node_r, node_w)


def test_one_pass_step_equals_the_three_passes(tensor, monkeypatch):
    """poisson_step (one pass over each point's row, from the mirrored measurements) assembles the blocks, the
    couplings and the right-hand side of the step from x that poisson_targets, point_blocks and point_gather
    assemble (their A^T W y less the normal product at x): the same terms summed in another order, so equal to
    float32 rounding (2e-5 of the largest entry: sums of up to 2 K = 98 terms at float32's 6e-8, and one
    normalisation; for the step's right-hand side, of the two terms the three passes subtract)."""
    system, forward = _forward(tensor)
    assert system.one_pass
    floor = fitting.noise_floor(tensor)
    x = solver.wp.array(fitting.window_start(*forward.window_sums(), floor), dtype=solver.wp.vec3, device="cpu")
    delta_rhs = forward.retarget(x, "poisson", floor)
    one = {f"band{b}": system.bands[b].numpy() for b in range(3)}
    one.update(coupling=system.coupling.numpy() * np.asarray(system.coupling_scale), step=delta_rhs.numpy(),
               factor=system.factor[0].numpy())
    monkeypatch.setattr(solver, "CPU_FUSED_STEP", False)
    assert forward.retarget(x, "poisson", floor) is None
    b, nx = system.zeros(), system.zeros()
    system.rhs(b)
    system.apply(x, nx)
    three = {f"band{b}": system.bands[b].numpy() for b in range(3)}
    three.update(coupling=system.coupling.numpy(), step=b.numpy() - nx.numpy(), factor=system.factor[0].numpy())
    scale = {"step": np.abs(b.numpy()).max() + np.abs(nx.numpy()).max()}
    for name, value in three.items():
        atol = 2e-5 * scale.get(name, np.abs(value).max())
        np.testing.assert_allclose(one[name], value, rtol=0, atol=atol, err_msg=name)


def test_one_pass_step_fits_the_same_material(tensor, monkeypatch):
    """The whole fit with the one-pass step and with the three passes: the same material to float32 rounding
    carried through the steps (1e-4 relative), in the same number of steps and iterations."""
    options = fit.FitOptions(segments=8)
    one = fit.fit_tensor(tensor, options)
    monkeypatch.setattr(solver, "CPU_FUSED_STEP", False)
    three = fit.fit_tensor(tensor, options)
    assert one.outer_iterations == three.outer_iterations and one.iterations == three.iterations
    for name in ("albedo", "range", "shape"):
        np.testing.assert_allclose(getattr(one.material, name), getattr(three.material, name), rtol=1e-4)
    np.testing.assert_allclose(one.error, three.error, rtol=1e-4)


def reference_log_profile(table: np.ndarray, scale: np.ndarray, offset: np.ndarray, rho: np.ndarray,
                          cut: bool) -> np.ndarray:
    """ln P_i(rho) ``(m, R, 3)`` of knots ``table`` ``(m, n + 1, 3)`` at radii ``rho`` ``(R,)``, as node_log_profile
    interpolates them (float64; -inf beyond the last knot where ``cut``)."""
    n = table.shape[1] - 1
    pos = rho[None, :, None] * scale[:, None, :]
    seg = np.clip(np.floor(pos).astype(int), 0, n - 1)
    w = pos - seg
    lo = np.take_along_axis(table, seg, axis=1)
    hi = np.take_along_axis(table, seg + 1, axis=1)
    value = offset[:, None, :] + (1.0 - w) * lo + w * hi
    return np.where(cut & (pos > n * 1.000001), -np.inf, value)


def reference_errors(tensor, table, scale, offset, cut) -> np.ndarray:
    """Per-point relative error of the pixel-area model over every observed pair, from its definition:
    mu_ik = sum_q w_kq sqrt(P_i(rho_kq) P_j(rho_kq)) (docs/design.md section 2.8), 0 where j leaves the sample."""
    node_r, node_w = fitting.pixel_nodes(tensor, "pixel")
    m, k = tensor.num_points, tensor.num_offsets
    log_p = reference_log_profile(table, scale, offset, node_r.ravel(), cut).reshape(m, k, -1, 3)
    px, py = np.arange(m) % tensor.width, np.arange(m) // tensor.width
    qx, qy = px[:, None] + tensor.offsets[None, :, 0], py[:, None] + tensor.offsets[None, :, 1]
    inside = (qx >= 0) & (qx < tensor.width) & (qy >= 0) & (qy < tensor.height)
    j = np.where(inside, qy * tensor.width + qx, 0)
    exit_log = log_p[j, np.arange(k)[None, :]]  # (m, K, Q, 3): P_j at entry k's nodes
    mu = (node_w[None, :, :, None] * np.exp(0.5 * (log_p + exit_log))).sum(axis=2)
    mu = np.where(inside[..., None], mu, 0.0)
    seen = tensor.observed()
    rd = np.where(seen, tensor.rd, 0.0).astype(np.float64)
    num = np.where(seen, (rd - mu) ** 2, 0.0).sum(axis=(1, 2))
    den = np.where(seen, rd**2, 0.0).sum(axis=(1, 2))
    return np.where(den > 0, np.sqrt(num / np.maximum(den, 1e-30)), -1.0)


@pytest.mark.parametrize("fused", [True, False], ids=["node-rings", "pixel-model"])
def test_ring_tables_and_errors_equal_their_definitions(tensor, fused, monkeypatch):
    """The ring tables hold sqrt P_i at the stencil's distinct radii (and, where the steps are fused, at the near
    pixels' quadrature nodes), and the error evaluation from them (node sums from the rings, or pixel_pairs'
    log-domain model) is the pixel-area model's error pair by pair, for fitted knots and for a stored material
    (cut beyond its range): float32 tables and sums against float64, so 1e-5 relative (the error sums about
    2 K = 394 terms per point at float32's 6e-8)."""
    monkeypatch.setattr(solver, "CPU_FUSED_STEP", fused)
    system, forward = _forward(tensor)
    assert forward.fused == fused and (forward.near_ring.shape[0] > 0) == fused
    stencil = system.stencil
    np.testing.assert_array_equal(stencil.ring_radii[stencil.ring], stencil.radii.astype(np.float32))
    assert len(stencil.ring_radii) == len(np.unique(stencil.radii)) < len(stencil.radii)
    floor = fitting.noise_floor(tensor)
    x = fitting.window_start(*forward.window_sums(), floor)
    table = solver.wp.array(x, dtype=solver.wp.vec3, device="cpu")
    scale = np.full((tensor.num_points, 3), stencil.segments / system.max_radius)
    forward.predict(table)
    radii = forward.ring_radii.numpy()
    np.testing.assert_array_equal(radii[:len(stencil.ring_radii)], stencil.ring_radii)
    want = np.exp(0.5 * reference_log_profile(x.astype(np.float64), scale, np.zeros_like(scale),
                                              radii.astype(np.float64), cut=False))
    np.testing.assert_allclose(forward.halves.numpy(), want.transpose(1, 0, 2), rtol=1e-5)
    np.testing.assert_allclose(forward.errors(table), reference_errors(tensor, x, scale, np.zeros_like(scale), False),
                               rtol=1e-5)
    # A stored material: ln S on its own knots, scale m / alpha, offset ln(C / alpha^2), P = 0 beyond alpha.
    phat = x.reshape(tensor.height, tensor.width, stencil.segments + 1, 3).transpose(0, 1, 3, 2)
    stored = fitting.stored_material(phat, tensor.max_radius_mm, tensor.pixel_pitch_mm)
    stored = stored.with_arrays(range=(0.7 * stored.range).astype(stored.range.dtype))  # pairs beyond the range
    alpha = stored.range.reshape(-1, 3).astype(np.float64)
    log_shape = np.log(np.maximum(stored.shape.astype(np.float64), 1e-30)).reshape(-1, 3, stored.shape_segments + 1)
    log_shape = log_shape.transpose(0, 2, 1)
    offset = np.log(stored.albedo.reshape(-1, 3).astype(np.float64)) - 2 * np.log(alpha)
    scale = stored.shape_segments / alpha
    np.testing.assert_allclose(fitting.stored_errors(forward, stored),
                               reference_errors(tensor, log_shape, scale, offset, True),
                               rtol=1e-5, atol=1e-7)


def test_records_and_window_sums_equal_their_definitions(tensor, monkeypatch):
    """The fused steps' mirrored records (a blocked transpose) hold each pair's mirror, Rd of (i + d_k, -d_k) where
    observed and -1 elsewhere, in segment order; the window sums they give equal the per-pair kernel's to float32
    rounding of the same terms summed in another order (1e-5 of the largest: about 2 K = 394 terms at float32's
    6e-8), and the counts still give each point's support exactly (window_support rounds)."""
    system, forward = _forward(tensor)
    assert forward.fused
    total, count = forward.window_sums()
    stencil, observed = system.stencil, tensor.observed()
    order = stencil.seg_order
    i = np.arange(tensor.num_points)[:, None]
    px, py = i % tensor.width + stencil.offsets[order, 0], i // tensor.width + stencil.offsets[order, 1]
    inside = (px >= 0) & (px < tensor.width) & (py >= 0) & (py < tensor.height)
    j, k_mirror = np.where(inside, py * tensor.width + px, 0), stencil.mirror[order][None, :]
    want = np.where(inside[..., None] & observed[j, k_mirror], tensor.rd[j, k_mirror], -1.0)
    np.testing.assert_array_equal(forward.mirrored.numpy(), want)
    monkeypatch.setattr(solver, "CPU_FUSED_STEP", False)
    total_pairs, count_pairs = forward.window_sums()
    for mine, theirs in ((total, total_pairs), (count, count_pairs)):
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-5 * np.abs(theirs).max())
    zero = observed[:, stencil.zero]
    np.testing.assert_array_equal(fitting.window_support(count, zero), fitting.window_support(count_pairs, zero))


def test_measurements_are_read_only_where_observed(tensor):
    """ForwardModel reads the tensor's rd in place and only where its mask says it is a measurement: NaN in every
    other entry changes neither the window sums, nor a fused step's system, nor the error evaluation, nor the
    noise sums (bit for bit)."""
    observed = tensor.observed()
    assert not observed.all()
    poisoned = np.where(observed, tensor.rd, np.float32(np.nan)).astype(np.float32)
    results = []
    clean_rd = np.where(observed, tensor.rd, np.float32(0.0)).astype(np.float32)
    for rd in (clean_rd, poisoned):
        system, forward = _forward(tensor)
        forward = solver.ForwardModel(system, rd, observed, *fitting.pixel_nodes(tensor, "pixel"))
        assert forward.rd.ptr == rd.ctypes.data and forward.observed.ptr == observed.ctypes.data  # in place
        floor = fitting.noise_floor(tensor)
        window = forward.window_sums()
        x = solver.wp.array(fitting.window_start(*window, floor), dtype=solver.wp.vec3, device="cpu")
        step = forward.retarget(x, "poisson", floor)
        results.append([*window, step.numpy(), system.coupling.numpy(), system.bands[0].numpy(), forward.errors(x)])
    for clean, dirty in zip(*results, strict=True):
        np.testing.assert_array_equal(clean, dirty)
    floor = fitting.noise_floor(tensor)  # and the host's noise sums (fitting.pair_noise) read the same entries
    assert fitting.pair_noise(poisoned, observed, floor) == fitting.pair_noise(clean_rd, observed, floor)


def test_window_counts_give_the_point_support(tensor):
    """The window start's counts sum to each point's pairs (fitting.window_support), exactly the support kernel's."""
    system, forward = _forward(tensor)
    _, count = forward.window_sums()
    observed = tensor.observed()
    np.testing.assert_array_equal(fitting.window_support(count, observed[:, system.stencil.zero]),
                                  forward.point_support())
