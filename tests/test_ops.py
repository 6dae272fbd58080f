"""The edit ops' math (docs/design.md section 4): adjust, paint, paste, filter and the finishing pass.

Tolerances. Materials store float32, so a value computed in float64 and stored is off by half
an ulp, 6e-8 relative; comparisons of stored results with float64 expectations use rtol 1e-6
(a few ulps plus one or two float64 operations), and exact equality where the op's formula is
exact at the endpoint (mask 0 or 1, weight 1). A profile evaluated at a stretched radius also
feels the range's rounding through the shape's log slope (ln(S0 / Sn) ~ ln 1e4 ~ 9 over
u in [0, 1]): 9 x 6e-8 ~ 6e-7, so rtol 2e-6 there. The Poisson solve is a direct (LU) solve in
float64, exact to ~1e-12; its stored results are checked to float32 rounding of values ~1
(2e-6 absolute for sums of four neighbours).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage
from subedit.edit import ops
from subedit.edit.ops import _filter, _paint
from subedit.errors import InputError
from subedit.model import analytic, profile
from subedit.model.material import SubEditMaterial
from subedit.usd import tokens

F32 = 1e-6  # float32 storage, see the module docstring

MATERIAL = analytic.demo_material(width=10, height=8, seed=1)
H, W, N = MATERIAL.height, MATERIAL.width, MATERIAL.segments
ONES = np.ones((H, W))
ZEROS = np.zeros((H, W))


def arrays_of(material: SubEditMaterial) -> dict[str, np.ndarray]:
    """Copies of the three textures, to compare before and after."""
    return {name: getattr(material, name).copy() for name in ("albedo", "range", "shape")}


def assert_same(a: SubEditMaterial, b: SubEditMaterial | dict, names=("albedo", "range", "shape")) -> None:
    """Bit-identical textures."""
    for name in names:
        other = b[name] if isinstance(b, dict) else getattr(b, name)
        assert np.array_equal(getattr(a, name), other), name


def constant_material(albedo=(0.5, 0.4, 0.3), rng=(2.0, 3.0, 4.0), width=9, height=7) -> SubEditMaterial:
    """A homogeneous material: every texel the same exponential-shaped profile."""
    shape = profile.normalize_shape(np.exp(-6.0 * profile.shape_knots(N)))
    return SubEditMaterial(albedo=np.broadcast_to(albedo, (height, width, 3)),
                           range=np.broadcast_to(rng, (height, width, 3)),
                           shape=np.broadcast_to(shape, (height, width, 3, N + 1)), max_radius=12.0, pixel_pitch=0.5)


def box_mask(x0=3, y0=2, x1=8, y1=6) -> np.ndarray:
    """A binary mask selecting a rectangle (half-open texels)."""
    mask = np.zeros((H, W))
    mask[y0:y1, x0:x1] = 1.0
    return mask


def smooth_pattern(height: int, width: int, seed: int, lo: float, hi: float) -> np.ndarray:
    """A smooth positive (h, w, 3) pattern, a stand-in for an image or another material's texture."""
    return lo + (hi - lo) * np.stack([analytic.smooth_noise(height, width, 1.5, seed + c) for c in range(3)], -1)


def every_op(material: SubEditMaterial, mask: np.ndarray) -> dict[str, SubEditMaterial]:
    """One of each op (and each filter kind) with the given mask."""
    n1 = material.segments + 1
    knot_scale = np.linspace(1.5, 0.5, n1)
    src = smooth_pattern(6, 7, 5, 0.2, 0.8)
    return {
        "adjust albedo": ops.adjust(material, mask, "albedo", scale=(1.2, 0.9, 1.0), offset=0.02),
        "adjust range": ops.adjust(material, mask, "range", scale=1.3),
        "adjust shape": ops.adjust(material, mask, "shape", knot_scale=knot_scale, knot_offset=np.full(n1, 0.01)),
        "paint": ops.paint(material, mask, **ops.point_source(material, 1, 1), weight=0.7),
        "paste": ops.paste(material, mask, src, 4.0 * src, (0, 0, 7, 6), (2, 1)),
        "gaussian": ops.filter_material(material, mask, "gaussian", 1.5),
        "bilateral": ops.filter_material(material, mask, "bilateral", 1.0, range_sigma=0.2),
        "unsharp": ops.filter_material(material, mask, "unsharp", 1.5, amount=0.8),
    }


# --------------------------------------------------------------------------- common to all ops


def test_mask_zero_leaves_the_material_unchanged():
    for name, result in every_op(MATERIAL, ZEROS).items():
        assert_same(result, MATERIAL), name


def test_ops_never_touch_their_input_and_share_no_memory():
    before = arrays_of(MATERIAL)
    for name, result in every_op(MATERIAL, ONES).items():
        assert result is not MATERIAL
        for array in ("albedo", "range", "shape"):
            assert not np.shares_memory(getattr(result, array), getattr(MATERIAL, array)), (name, array)
    assert_same(MATERIAL, before)


def test_profiles_still_decay_after_every_op():
    """Monotone input profiles stay non-increasing in r (to float64 rounding of the evaluation)."""
    r = np.linspace(0.0, MATERIAL.max_radius, 301)
    for name, result in every_op(MATERIAL, box_mask() * 0.8).items():
        p = profile.eval_profile(result.log_profiles()[..., None, :], r, result.max_radius)
        assert np.all(np.diff(p, axis=-1) <= 1e-12 * p.max(axis=-1, keepdims=True)), name


def test_strength_scales_the_mask():
    half = 0.5 * ONES
    by_mask = ops.adjust(MATERIAL, half, "albedo", offset=0.1)
    by_strength = ops.adjust(MATERIAL, ONES, "albedo", offset=0.1, strength=0.5)
    full = ops.adjust(MATERIAL, ONES, "albedo", offset=0.1)
    assert_same(by_mask, by_strength)
    np.testing.assert_allclose(by_strength.albedo - MATERIAL.albedo, 0.05, atol=F32)
    np.testing.assert_allclose(full.albedo - MATERIAL.albedo, 0.1, atol=F32)
    assert_same(ops.adjust(MATERIAL, half, "albedo", offset=0.1, strength=2.0), full)  # clipped to 1
    assert_same(ops.adjust(MATERIAL, ONES, "albedo", offset=0.1, strength=0.0), MATERIAL)


def test_finish_limits_range_and_albedo_only_where_needed_and_says_so():
    """The range keeps a floor of a hundredth of a texel but no ceiling (maxRadius is the fit's radius,
    not a limit); each limit that changes a value is an EditLimitWarning naming how many values."""
    with pytest.warns(ops.EditLimitWarning, match=r"240 range values below 0.005 mm"):
        low = ops.adjust(MATERIAL, ONES, "range", offset=-100.0)
    assert np.all(low.range == np.float32(ops.min_range(MATERIAL)))
    assert ops.min_range(MATERIAL) == pytest.approx(ops.MIN_RANGE_PITCH_FRACTION * MATERIAL.pixel_pitch)
    with ops.recorded_limits() as notes:
        high = ops.adjust(MATERIAL, ONES, "range", scale=10.0)
    assert notes == []  # nothing limited
    np.testing.assert_allclose(high.range, 10.0 * MATERIAL.range.astype(np.float64), rtol=F32)
    assert high.range.max() > 3 * MATERIAL.max_radius
    with pytest.warns(ops.EditLimitWarning, match=r"240 negative albedo values were raised to 0"):
        assert np.all(ops.adjust(MATERIAL, ONES, "albedo", offset=-1.0).albedo == 0.0)
    bright = ops.adjust(MATERIAL, ONES, "albedo", scale=3.0)
    assert bright.albedo.max() > 1.0
    with pytest.warns(ops.EditLimitWarning, match=r"albedo values above 1 were lowered to 1"):
        conserved = ops.adjust(MATERIAL, ONES, "albedo", scale=3.0, conserve_energy=True)
    assert conserved.albedo.max() == 1.0
    np.testing.assert_array_equal(conserved.albedo, np.minimum(bright.albedo, 1.0))
    with ops.recorded_limits():
        assert_same(ops.finish(bright, conserve_energy=True), conserved)


def test_a_rising_shape_edit_is_reported():
    rising = np.ones(N + 1)
    rising[N // 2] = 3.0
    with ops.recorded_limits() as notes:
        ops.adjust(MATERIAL, box_mask(), "shape", knot_scale=rising)
    assert len(notes) == 1 and "shapes rose with distance and were made non-increasing" in notes[0]
    with ops.recorded_limits() as notes:  # a decreasing knot scale keeps shapes decreasing: renormalised only
        ops.adjust(MATERIAL, ONES, "shape", knot_scale=np.linspace(1.0, 0.5, N + 1))
    assert notes == []


def test_finish_keeps_consistent_shapes_bit_for_bit_and_repairs_others():
    assert_same(ops.finish(MATERIAL), MATERIAL)
    bad = MATERIAL.shape.astype(np.float64) * 3.0  # off by a factor: not normalised
    bad[0, 0, 0, 5] = 50.0  # a rising knot
    fixed = ops.finish(MATERIAL.with_arrays(shape=bad))
    np.testing.assert_allclose(fixed.shape, profile.consistent_shape(bad.astype(np.float32)), rtol=F32)
    np.testing.assert_allclose(profile.shape_integral(fixed.shape), 1.0, rtol=F32)


# --------------------------------------------------------------------------- adjust


def test_albedo_scale_changes_albedo_only():
    scale, offset = np.array([1.5, 0.8, 1.0]), np.array([0.01, 0.0, -0.02])
    result = ops.adjust(MATERIAL, ONES, "albedo", scale=scale, offset=offset)
    # at m = 1 the blend is exactly scale * C + offset (in float64), then stored
    expected = scale * MATERIAL.albedo.astype(np.float64) + offset
    np.testing.assert_array_equal(result.albedo, expected.astype(np.float32))
    assert_same(result, MATERIAL, names=("range", "shape"))


def test_range_scale_stretches_the_profile_and_keeps_albedo():
    k = 3.0  # demo ranges reach ~7 mm: 3 x goes well past rs = 12 mm, which is no limit
    result = ops.adjust(MATERIAL, ONES, "range", scale=k)
    np.testing.assert_allclose(result.range, k * MATERIAL.range.astype(np.float64), rtol=F32)
    assert_same(result, MATERIAL, names=("albedo", "shape"))
    alpha = MATERIAL.range.astype(np.float64)[..., None]
    r = alpha * np.linspace(0.0, 0.999, 50)  # inside the range (the profile ends at alpha)
    before = profile.eval_params_profile(MATERIAL.albedo[..., None], alpha, MATERIAL.shape[..., None, :], r)
    after = profile.eval_params_profile(result.albedo[..., None], result.range[..., None],
                                        result.shape[..., None, :], k * r)
    # P'(k r) = C / (k alpha)^2 S(r / alpha): the same shape stretched, same energy
    np.testing.assert_allclose(k * k * after, before, rtol=2e-6)


def test_soft_mask_interpolates_the_edit():
    mask = np.linspace(0.0, 1.0, H * W).reshape(H, W)
    result = ops.adjust(MATERIAL, mask, "range", scale=2.0, offset=0.5)
    old = MATERIAL.range.astype(np.float64)
    expected = old + mask[..., None] * (2.0 * old + 0.5 - old)
    np.testing.assert_allclose(result.range, expected, rtol=F32)


def test_identity_shape_edit_keeps_the_shape():
    result = ops.adjust(MATERIAL, ONES, "shape", knot_scale=np.ones(N + 1), knot_offset=np.zeros(N + 1))
    assert_same(result, MATERIAL)


def test_per_channel_knot_arrays():
    knot_scale = np.ones((3, N + 1))
    knot_scale[2] = np.linspace(1.0, 3.0, N + 1)  # flatten the blue shape only
    result = ops.adjust(MATERIAL, ONES, "shape", knot_scale=knot_scale)
    assert_same(result, MATERIAL, names=("albedo", "range"))
    np.testing.assert_array_equal(result.shape[..., :2, :], MATERIAL.shape[..., :2, :])
    assert not np.allclose(result.shape[..., 2, :], MATERIAL.shape[..., 2, :])


@given(arrays(np.float64, N + 1, elements=st.floats(-1.0, 3.0)),
       arrays(np.float64, N + 1, elements=st.floats(-2.0, 2.0)),
       st.integers(0, 2**32 - 1))
def test_shape_edits_give_monotone_normalised_shapes(knot_scale, knot_offset, seed):
    mask = np.random.default_rng(seed).uniform(0.0, 1.0, (H, W))
    result = ops.adjust(MATERIAL, mask, "shape", knot_scale=knot_scale, knot_offset=knot_offset)
    s = result.shape
    assert np.all(s > 0.0)
    assert np.all(np.diff(s, axis=-1) <= 0.0)
    np.testing.assert_allclose(profile.shape_integral(s), 1.0, rtol=F32)
    assert_same(result, MATERIAL, names=("albedo", "range"))


# --------------------------------------------------------------------------- paint


def test_paint_with_full_weight_reproduces_a_constant_source():
    albedo, rng = np.array([0.2, 0.3, 0.7]), np.array([2.0, 2.5, 3.0])
    u = profile.shape_knots(N)
    shape = np.stack([np.exp(-4.0 * u), np.exp(-7.0 * u), 1.0 - 0.9 * u])  # not normalised
    result = ops.paint(MATERIAL, ONES, source_albedo=albedo, source_range=rng, source_shape=shape)
    np.testing.assert_array_equal(result.albedo, np.broadcast_to(albedo.astype(np.float32), (H, W, 3)))
    np.testing.assert_array_equal(result.range, np.broadcast_to(rng.astype(np.float32), (H, W, 3)))
    np.testing.assert_allclose(result.shape, np.broadcast_to(profile.consistent_shape(shape), (H, W, 3, N + 1)),
                               rtol=F32)


def test_paint_blends_linearly_and_only_the_chosen_channels():
    albedo, rng = np.array([0.2, 0.3, 0.7]), 3.0
    result = ops.paint(MATERIAL, ONES, source_albedo=albedo, source_range=rng, weight=0.25, channels=("albedo",))
    np.testing.assert_allclose(result.albedo, 0.25 * albedo + 0.75 * MATERIAL.albedo, rtol=F32)
    assert_same(result, MATERIAL, names=("range", "shape"))
    with_range = ops.paint(MATERIAL, ONES, source_range=rng, weight=0.5, channels="range")
    np.testing.assert_allclose(with_range.range, 0.5 * rng + 0.5 * MATERIAL.range, rtol=F32)


def test_paint_from_a_picked_point():
    src = ops.point_source(MATERIAL, 4, 6)
    result = ops.paint(MATERIAL, box_mask(), **src)
    inside = box_mask() > 0
    for name in ("albedo", "range", "shape"):
        values = getattr(result, name)
        assert np.all(values[inside] == getattr(MATERIAL, name)[6, 4]), name
        np.testing.assert_array_equal(values[~inside], getattr(MATERIAL, name)[~inside])


def test_paint_from_a_material_of_the_same_size_is_exact():
    other = analytic.demo_material(width=W, height=H, seed=9)
    result = ops.paint(MATERIAL, ONES, **ops.material_source(other))
    assert_same(result, other)
    # Figure 10(c): keep the albedo, take range and shape from the other material
    mixed = ops.paint(MATERIAL, ONES, **ops.material_source(other), channels=("range", "shape"))
    assert_same(mixed, MATERIAL, names=("albedo",))
    assert_same(mixed, other, names=("range", "shape"))
    # resolved now against the edited material, or later by paint: the same
    assert_same(ops.paint(MATERIAL, ONES, **ops.material_source(other, MATERIAL)), result)


def test_paint_from_a_material_of_another_size_takes_the_nearest_texel():
    other = analytic.demo_material(width=5, height=3, seed=9)
    result = ops.paint(MATERIAL, ONES, **ops.material_source(other))
    ys = np.minimum(((np.arange(H) + 0.5) * 3 / H).astype(int), 2)
    xs = np.minimum(((np.arange(W) + 0.5) * 5 / W).astype(int), 4)
    for name in ("albedo", "range", "shape"):
        np.testing.assert_array_equal(getattr(result, name), getattr(other, name)[ys[:, None], xs[None, :]])


def test_material_source_with_a_smaller_max_radius_keeps_its_profiles():
    """(C, alpha, S) do not depend on maxRadius: a source with ranges beyond the target's radius is
    painted as it is, not truncated (docs/design.md section 4.3)."""
    target = constant_material(width=W, height=H)
    target = SubEditMaterial(target.albedo, target.range, target.shape, max_radius=5.0, pixel_pitch=0.5)
    conformed = ops.conform_material(MATERIAL, target)
    assert conformed.max_radius == 5.0 and conformed.range.max() > 5.0
    assert_same(conformed, MATERIAL)
    painted = ops.paint(target, ONES, **ops.material_source(MATERIAL))
    assert_same(painted, MATERIAL)
    assert painted.max_radius == 5.0


def test_material_source_needs_the_same_segments():
    """A source's shape knots must be among the edited material's: one on 12 segments joins a 24-segment
    material refined (the same profiles on more knots, docs/design.md section 3.3); one on 16 is refused."""
    other = analytic.demo_material(width=W, height=H, seed=9, segments=16)
    with pytest.raises(InputError, match="knots"):
        ops.paint(MATERIAL, ONES, **ops.material_source(other))
    with pytest.raises(InputError, match="knots"):
        ops.material_source(other, MATERIAL)
    coarse = analytic.demo_material(width=W, height=H, seed=9, segments=12)
    painted = ops.paint(MATERIAL, ONES, **ops.material_source(coarse, MATERIAL))
    assert painted.shape_segments == MATERIAL.shape_segments == 24
    np.testing.assert_allclose(painted.shape, profile.refine_shape(coarse.shape, 2), rtol=1e-5)


# --------------------------------------------------------------------------- paste


def laplacian(f: np.ndarray) -> np.ndarray:
    """Five-point Laplacian of (h, w, c) at interior texels ((h - 2, w - 2, c))."""
    return f[:-2, 1:-1] + f[2:, 1:-1] + f[1:-1, :-2] + f[1:-1, 2:] - 4.0 * f[1:-1, 1:-1]


def test_paste_with_a_compatible_boundary_reproduces_the_source_pattern():
    """Target = source + c (albedo) and source x k (range) on the boundary: the solution is exactly that."""
    src_albedo = smooth_pattern(6, 7, 3, 0.2, 0.6)
    src_range = smooth_pattern(6, 7, 7, 1.0, 4.0)
    target = constant_material(width=W, height=H)
    albedo, rng = target.albedo.astype(np.float64), target.range.astype(np.float64)
    albedo[1:7, 2:9] = src_albedo + 0.1
    rng[1:7, 2:9] = src_range * 1.5
    target = target.with_arrays(albedo=albedo, range=rng)
    result = ops.paste(target, ONES, src_albedo, src_range, (0, 0, 7, 6), (2, 1))
    np.testing.assert_allclose(result.albedo[1:7, 2:9], src_albedo + 0.1, rtol=F32)
    np.testing.assert_allclose(result.range[1:7, 2:9], src_range * 1.5, rtol=F32)
    assert_same(result, target, names=("shape",))


def test_paste_matches_the_source_laplacian_inside_and_keeps_the_boundary():
    src_albedo = smooth_pattern(12, 12, 11, 0.1, 0.9)
    src_range = smooth_pattern(12, 12, 13, 1.0, 5.0)
    region, offset = (3, 2, 10, 9), (1, 1)  # a 7 x 7 patch of the source placed at (1, 1)
    mask = np.ones((H, W))
    mask[4, 4] = 0.0  # a hole: one more Dirichlet texel inside the domain
    result = ops.paste(MATERIAL, mask, src_albedo, src_range, region, offset)
    domain = np.zeros((H, W), bool)
    domain[2:7, 2:7] = True
    domain[4, 4] = False
    for name, to_work in (("albedo", lambda a: a), ("range", np.log)):
        f = to_work(getattr(result, name).astype(np.float64))
        g = np.zeros_like(f)
        g[1:8, 1:8] = to_work((src_albedo if name == "albedo" else src_range)[2:9, 3:10])
        np.testing.assert_allclose(laplacian(f)[domain[1:-1, 1:-1]], laplacian(g)[domain[1:-1, 1:-1]], atol=2e-6)
        np.testing.assert_array_equal(getattr(result, name)[~domain], getattr(MATERIAL, name)[~domain])
    assert_same(result, MATERIAL, names=("shape",))


def test_paste_from_an_image_keeps_the_range_and_fades_with_strength():
    image = smooth_pattern(8, 8, 17, 0.3, 0.5)  # low contrast: no texel is clamped at albedo 0
    full = ops.paste(MATERIAL, ONES, image, None, (0, 0, 8, 8), (1, 0))
    assert_same(full, MATERIAL, names=("range", "shape"))
    assert not np.array_equal(full.albedo, MATERIAL.albedo)
    half = ops.paste(MATERIAL, ONES, image, None, (0, 0, 8, 8), (1, 0), strength=0.5)
    np.testing.assert_allclose(half.albedo, 0.5 * (full.albedo.astype(np.float64) + MATERIAL.albedo), atol=F32)


# --------------------------------------------------------------------------- filter


@pytest.mark.parametrize("kind", ops.FILTER_KINDS)
def test_filters_keep_a_constant_material_constant(kind):
    material = constant_material()
    result = ops.filter_material(material, np.ones((7, 9)), kind, 1.5)
    np.testing.assert_allclose(result.albedo, material.albedo, rtol=F32)
    np.testing.assert_allclose(result.range, material.range, rtol=F32)
    assert_same(result, material, names=("shape",))


@pytest.mark.parametrize("kind", ops.FILTER_KINDS)
def test_filters_change_only_the_selection(kind):
    mask = box_mask()
    result = ops.filter_material(MATERIAL, mask, kind, 1.0, range_sigma=0.5)
    outside = mask == 0
    for name in ("albedo", "range"):
        np.testing.assert_array_equal(getattr(result, name)[outside], getattr(MATERIAL, name)[outside])
        assert not np.allclose(getattr(result, name)[~outside], getattr(MATERIAL, name)[~outside], rtol=1e-4)
    assert_same(result, MATERIAL, names=("shape",))


def test_the_ops_cover_the_schema_tokens():
    """Every token the schema allows has its code, and the ops accept exactly the schema's tokens."""
    allowed = tokens.ALLOWED_TOKENS
    assert set(_filter.FILTERS) == set(ops.FILTER_KINDS) == set(allowed[tokens.FILTER_OP][tokens.FILTER])
    assert set(_paint.SOURCES) == set(allowed[tokens.PAINT_OP][tokens.SOURCE])
    assert ops.FILTER_TARGETS == allowed[tokens.FILTER_OP][tokens.TARGETS]
    assert ops.PAINT_CHANNELS == allowed[tokens.PAINT_OP][tokens.CHANNELS]
    assert ops.ADJUST_TARGETS == allowed[tokens.ADJUST_OP][tokens.TARGET]
    material_arrays = {"albedo", "range", "shape"}  # what the ops can edit, by SubEditMaterial attribute
    assert set(ops.ADJUST_TARGETS) | set(ops.PAINT_CHANNELS) | set(ops.FILTER_TARGETS) <= material_arrays


def test_filter_targets_are_independent():
    result = ops.filter_material(MATERIAL, ONES, "gaussian", 1.0, targets=("range",))
    assert_same(result, MATERIAL, names=("albedo", "shape"))


def test_gaussian_is_scipys_on_albedo_and_log_range():
    result = ops.filter_material(MATERIAL, ONES, "gaussian", 1.5)
    blur = lambda a: ndimage.gaussian_filter(a, sigma=(1.5, 1.5, 0.0), mode="nearest")  # noqa: E731
    np.testing.assert_allclose(result.albedo, blur(MATERIAL.albedo.astype(np.float64)), rtol=F32)
    np.testing.assert_allclose(result.range, np.exp(blur(np.log(MATERIAL.range.astype(np.float64)))), rtol=F32)


def test_unsharp_with_amount_zero_is_the_identity():
    assert_same(ops.filter_material(MATERIAL, ONES, "unsharp", 2.0, amount=0.0), MATERIAL)


def test_bilateral_keeps_edges_that_gaussian_blurs():
    albedo = np.full((7, 9, 3), 0.2)
    albedo[:, 5:] = 0.6  # a step of ln 3 ~ 1.1 >> range_sigma 0.1: weight exp(-60) across it
    material = constant_material().with_arrays(albedo=albedo)
    bilateral = ops.filter_material(material, np.ones((7, 9)), "bilateral", 2.0, range_sigma=0.1)
    gaussian = ops.filter_material(material, np.ones((7, 9)), "gaussian", 2.0)
    np.testing.assert_allclose(bilateral.albedo, material.albedo, rtol=F32)
    assert np.abs(gaussian.albedo - material.albedo).max() > 0.05


# --------------------------------------------------------------------------- bad input


SRC = smooth_pattern(6, 7, 5, 0.2, 0.8)


@pytest.mark.parametrize("call, message", [
    (lambda: ops.adjust(MATERIAL, ONES, "colour"), "adjust target 'colour'"),
    (lambda: ops.adjust(MATERIAL, ONES[:, :-1], "albedo", scale=2.0), "mask"),
    (lambda: ops.paint(MATERIAL, np.ones((W, H)), source_albedo=0.5, channels="albedo"), "mask"),
    (lambda: ops.filter_material(MATERIAL, ONES[None], "gaussian", 1.0), "mask"),
    (lambda: ops.paste(MATERIAL, ONES.ravel(), SRC, None, (0, 0, 7, 6), (0, 0)), "mask"),
    (lambda: ops.adjust(MATERIAL, 2.0 * ONES, "albedo"), "mask values"),
    (lambda: ops.adjust(MATERIAL, ONES * np.nan, "albedo"), "mask"),
    (lambda: ops.adjust(MATERIAL, ONES, "albedo", strength=-1.0), "strength"),
    (lambda: ops.adjust(MATERIAL, ONES, "albedo", scale=(1.0, 2.0)), "scale"),
    (lambda: ops.adjust(MATERIAL, ONES, "shape", knot_scale=np.ones(N)), "knot_scale"),
    (lambda: ops.adjust(MATERIAL, ONES, "shape", knot_offset=np.ones((2, N + 1))), "knot_offset"),
    (lambda: ops.adjust(MATERIAL, ONES, "albedo", knot_scale=np.ones(N + 1)), "knot_scale"),
    (lambda: ops.adjust(MATERIAL, ONES, "shape", scale=2.0), "knot_scale"),
    (lambda: ops.paint(MATERIAL, ONES, source_albedo=0.5, channels=("albedo", "gloss")), "channel 'gloss'"),
    (lambda: ops.paint(MATERIAL, ONES, source_albedo=0.5, channels=("range",)), "source_range"),
    (lambda: ops.paint(MATERIAL, ONES, source_albedo=np.ones((H, W, 2)), channels="albedo"), "source_albedo"),
    (lambda: ops.paint(MATERIAL, ONES, source_shape=np.ones((3, N)), channels="shape"), "source_shape"),
    (lambda: ops.paint(MATERIAL, ONES, source_albedo=0.5, weight=1.5, channels="albedo"), "weight"),
    (lambda: ops.point_source(MATERIAL, W, 0), "outside"),
    (lambda: ops.material_source(MATERIAL.albedo), "SubEditMaterial"),
    (lambda: ops.filter_material(MATERIAL, ONES, "median", 1.0), "filter kind 'median'"),
    (lambda: ops.filter_material(MATERIAL, ONES, "gaussian", 1.0, targets=("shape",)), "filter target 'shape'"),
    (lambda: ops.filter_material(MATERIAL, ONES, "gaussian", 0.0), "radius"),
    (lambda: ops.filter_material(MATERIAL, ONES, "bilateral", 1.0, range_sigma=0.0), "range_sigma"),
    (lambda: ops.paste(MATERIAL, ONES, SRC, None, (0, 0, 7, 6), (4, 0)), "outside the material"),
    (lambda: ops.paste(MATERIAL, ONES, SRC, None, (0, 0, 7, 6), (-1, 0)), "outside the material"),
    (lambda: ops.paste(MATERIAL, ONES, SRC, None, (0, 0, 8, 6), (0, 0)), "outside the source"),
    (lambda: ops.paste(MATERIAL, ONES, SRC, None, (3, 0, 3, 6), (0, 0)), "empty"),
    (lambda: ops.paste(MATERIAL, ONES, SRC, None, (0, 0, 2, 6), (0, 0)), "3 x 3"),
    (lambda: ops.paste(MATERIAL, ONES, SRC, None, (0, 0, 7), (0, 0)), "source_region"),
    (lambda: ops.paste(MATERIAL, ONES, None, None, (0, 0, 7, 6), (0, 0)), "source_albedo or source_range"),
    (lambda: ops.paste(MATERIAL, ONES, SRC, -SRC, (0, 0, 7, 6), (0, 0)), "positive"),
    (lambda: ops.paste(MATERIAL, ONES, SRC, SRC[:5], (0, 0, 7, 5), (0, 0)), "source_range"),
])
def test_bad_input_raises_input_error(call, message):
    with pytest.raises(InputError, match=message):
        call()
