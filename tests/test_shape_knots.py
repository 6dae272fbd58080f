"""Shapes stored on more knots than the fit's segments (issue 15, accurate storage; docs/design.md 2.8, 6.3,
7.2, 7.6): ``subedit:shapeSegments`` m = 2n through write and read, render, edits, export and validation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom
from subedit import capture
from subedit.edit import hallucinate, ops, selection
from subedit.errors import InputError
from subedit.export import burley, layer
from subedit.io import textures
from subedit.model import analytic, profile
from subedit.model.material import SubEditMaterial, texel_st
from subedit.render import passes
from subedit.render.points import ShadingPoints, shading_points
from subedit.testing import probes, scenes
from subedit.usd import material_io, scene, stage_io, validation

from .conftest import run_subedit, texture_file

MPU = 0.01


def refined(material: SubEditMaterial, factor: int = 2) -> SubEditMaterial:
    """The same profiles with each shape on ``factor`` times as many segments (m = factor n): the new
    knots are the log-linear interpolation, so P(r) is the same function."""
    return material.with_arrays(shape=profile.refine_shape(material.shape, factor))


@pytest.fixture
def fine(small_material) -> SubEditMaterial:
    """The 8 x 6 demo wax (n = 24) stored on m = 48 shape segments."""
    material = refined(small_material)
    assert (material.segments, material.shape_segments) == (24, 48)
    return material


@pytest.fixture
def fine_layer(tmp_path, fine):
    return material_io.write_material(fine, tmp_path / "fine.usda", name="Wax")


def test_refined_shapes_are_the_same_profiles(small_material, fine):
    """refine_shape keeps the function: P(r) at arbitrary radii and the shape integral agree to float
    rounding, and the original knots are every second one."""
    r = np.linspace(0.0, 1.1, 57)[:, None, None, None] * small_material.range[None]
    coarse = profile.eval_params_profile(small_material.albedo, small_material.range, small_material.shape, r)
    finer = profile.eval_params_profile(fine.albedo, fine.range, fine.shape, r)
    np.testing.assert_allclose(finer, coarse, rtol=1e-5, atol=1e-9 * coarse.max())
    np.testing.assert_allclose(profile.shape_integral(fine.shape), 1.0, atol=1e-5)
    np.testing.assert_array_equal(fine.shape[..., ::2], small_material.shape)
    with pytest.raises(InputError, match="not a multiple"):
        SubEditMaterial(albedo=fine.albedo, range=fine.range, shape=fine.shape[..., :-2], max_radius=fine.max_radius,
                        pixel_pitch=fine.pixel_pitch, segments=24)


def test_round_trip_through_the_layer(tmp_path, small_material, fine, fine_layer):
    """m != n authors subedit:shapeSegments and the shape header; m = n writes neither (the files as before)."""
    stage = stage_io.open_stage(fine_layer)
    prim = stage.GetPrimAtPath("/Wax")
    assert prim.GetAttribute("subedit:segments").Get() == 24
    assert prim.GetAttribute("subedit:shapeSegments").Get() == 48
    back = material_io.read_material(prim)
    assert (back.segments, back.shape_segments) == (24, 48)
    np.testing.assert_array_equal(back.shape, fine.shape)
    _, names, spec = textures.read_exr(texture_file(fine_layer, "shape"))
    assert len(names) == 3 * 49
    assert spec.getattribute(textures.SHAPE_SEGMENTS_ATTR) == 48 and spec.getattribute(textures.SEGMENTS_ATTR) == 24
    np.testing.assert_array_equal(textures.read_shape(texture_file(fine_layer, "shape")), fine.shape)

    plain = material_io.write_material(small_material, tmp_path / "plain.usda", name="Wax")
    stage = stage_io.open_stage(plain)
    prim = stage.GetPrimAtPath("/Wax")
    assert not prim.GetAttribute("subedit:shapeSegments").HasAuthoredValue()
    assert prim.GetAttribute("subedit:shapeSegments").Get() == 0  # the fallback: m = segments
    _, _, spec = textures.read_exr(texture_file(plain, "shape"))
    assert spec.getattribute(textures.SHAPE_SEGMENTS_ATTR) is None
    assert material_io.read_material(prim).shape_segments == 24


def test_render_matches_the_same_profiles_on_the_fits_knots(small_material, fine):
    """The renderer reads each shape on its own knots: the kernel's P(r) is eval_params_profile's, and a
    scatter over a 12 mm plane (0.5 mm spacing) gives what the m = n material gives. The two describe one
    function, and the quadrature (section 5.4) evaluates P at the same radii and the self term by the disc
    energy, exact per segment on either grid: they differ by float32 rounding of ln S and of the sums
    (a few 1e-6), asserted within 1e-4."""
    rng = np.random.default_rng(4)
    x, y = rng.integers(0, fine.width, 12), rng.integers(0, fine.height, 12)
    st = texel_st(x, y, fine.width, fine.height).astype(np.float32)
    pts = ShadingPoints(position=np.zeros((12, 3), np.float32), normal=np.zeros((12, 3), np.float32), st=st,
                        area=np.ones(12, np.float32), material=np.zeros(12, np.int32), material_paths=["/M"],
                        triangles=np.zeros((0, 3), np.int32), size=1.0, mean_edge=1.0)
    r = rng.random(12) * fine.range[y, x].max(axis=1) * 1.05
    got = probes.sample_profiles(pts, [fine], r, "cpu")
    ref = profile.eval_params_profile(fine.albedo[y, x], fine.range[y, x], fine.shape[y, x], r[:, None])
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=1e-7 * ref.max())

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, MPU)
    scenes.define_grid_mesh(stage, "/Plane", 1.2, 25)
    plane = shading_points(scene.load_scene(stage, require_camera=False))
    light = (plane.position[:, 0] < 0.5).astype(np.float32)[:, None] * np.ones((1, 3), np.float32)
    coarse = passes.scatter(plane, light, [small_material], "cpu", MPU)
    finer = passes.scatter(plane, light, [fine], "cpu", MPU)
    assert coarse.max() > 0
    np.testing.assert_allclose(finer, coarse, rtol=1e-4, atol=1e-6 * coarse.max())


def test_edits_take_the_shapes_own_knots(small_material, fine):
    """Per-knot adjust values and constant paint shapes have m + 1 entries; a paint source on n + 1 knots is
    refined onto m + 1 (the same profiles), one on other knots refused; filter, paste, selection features
    and hallucination keep m and the fit's n."""
    mask = np.zeros((fine.height, fine.width))
    mask[:, :4] = 1.0
    scaled = ops.adjust(fine, mask, "shape", knot_scale=np.linspace(1.0, 0.5, 49))
    assert (scaled.segments, scaled.shape_segments) == (24, 48)
    with pytest.raises(InputError, match="one value per shape knot"):
        ops.adjust(fine, mask, "shape", knot_scale=np.ones(25))
    constant = ops.paint(fine, mask, source_shape=np.broadcast_to(fine.shape[0, 0, 0], (3, 49)), channels="shape")
    np.testing.assert_allclose(constant.shape[0, 1], np.broadcast_to(fine.shape[0, 0, 0], (3, 49)), rtol=1e-5)

    from_coarse = ops.paint(fine, None, **ops.material_source(small_material, fine))
    np.testing.assert_allclose(from_coarse.shape, fine.shape, rtol=1e-5)
    assert from_coarse.segments == 24
    with pytest.raises(InputError, match="49 knots"):
        ops.paint(small_material, None, **ops.material_source(fine, small_material))

    for edited in (ops.filter_material(fine, None, "gaussian", 1.0),
                   ops.paste(fine, mask, fine.albedo, None, (0, 0, 3, 3), (5, 3))):
        assert (edited.segments, edited.shape_segments) == (24, 48)
    assert selection.profile_features(fine).shape == (fine.width * fine.height, 3 * 48 * selection.DEFAULT_ORDER)
    photo = np.full((6, 8, 3), 0.5, np.float32)
    photo[:, 4:] = 0.2
    made = hallucinate.hallucinate(photo, fine, [((1, 1), (0, 0)), ((6, 4), (7, 5))])
    assert (made.material.segments, made.material.shape_segments) == (24, 48)


def test_export_reads_the_shapes_own_annuli(tmp_path):
    """Burley's shape exactly on m = 48 annuli of a material fitted at n = 24 exports back its s (as on n
    knots, tests/test_export.py: within 1 %), and the export layer's SubEdit material keeps m."""
    t_true, alpha = np.array([22.0, 30.0, 45.0]), np.array([3.0, 2.2, 1.4])
    shape = np.broadcast_to(burley.burley_shape(t_true, 48), (4, 5, 3, 49))
    material = SubEditMaterial(albedo=np.full((4, 5, 3), 0.6), range=np.broadcast_to(alpha, (4, 5, 3)), shape=shape,
                               max_radius=4.0, pixel_pitch=0.25, segments=24)
    fit = burley.fit_burley(material)
    np.testing.assert_allclose(fit.s, np.broadcast_to(t_true / alpha, fit.s.shape), rtol=1e-2)
    source = material_io.write_material(material, tmp_path / "burley.usda", name="Wax")
    _, out, _ = layer.export_stage(stage_io.open_stage(source), tmp_path / "out" / "wax_pbr.usda", "openpbr")
    exported = stage_io.open_stage(out)
    back = material_io.read_material(exported.GetPrimAtPath("/Wax"))
    assert (back.segments, back.shape_segments) == (24, 48)


def test_validation_accepts_m_and_rejects_an_inconsistent_knot_count(fine_layer):
    """A consistent m = 2n material is clean; a shapeSegments that is not a multiple of segments, or that
    the texture's channels do not hold, is one finding and one line of `subedit check`."""
    assert validation.validate_stage(stage_io.open_stage(fine_layer)) == []

    def author(value):
        sdf = Sdf.Layer.FindOrOpen(str(fine_layer))
        sdf.GetAttributeAtPath("/Wax.subedit:shapeSegments").default = value
        sdf.Save()

    author(72)
    found = [f for f in validation.validate_stage(stage_io.open_stage(fine_layer)) if f.severity == "error"]
    assert [f.name for f in found] == ["ShapeChannelMismatch"]
    assert "147 channels" in found[0].message and "subedit:shapeSegments = 72 needs 219" in found[0].message
    author(30)
    found = [f for f in validation.validate_stage(stage_io.open_stage(fine_layer)) if f.severity == "error"]
    assert [f.name for f in found] == ["ShapeSegmentsMismatch"]
    result = run_subedit("check", fine_layer)
    assert result.returncode != 0
    lines = [line for line in result.stdout.splitlines() if "shapeSegments = 30 is not a multiple" in line]
    assert len(lines) == 1 and "subedit:segments = 24" in lines[0]
    stage = stage_io.open_stage(fine_layer)
    with pytest.raises(InputError, match="147 channels, but a shape of 30 segments needs 93"):
        material_io.read_material(stage.GetPrimAtPath("/Wax"))


def test_fit_command_records_the_shape_segments(tmp_path):
    """`subedit fit --shape-refinement 2` stores m = 2n (JSON, layer, shape header) and the layer checks clean;
    an out-of-range refinement is one line and exit 2."""
    truth = analytic.demo_material(width=10, height=8, seed=5, segments=6)
    capture.generate_capture(truth, tmp_path / "cap", noise=capture.NoiseModel(lognormal_sigma=0.01), seed=1)
    out = tmp_path / "fit.usda"
    result = run_subedit("fit", tmp_path / "cap", "-o", out, "--segments", "6", "--forward", "centre",
                         "--weights", "uniform", "--shape-refinement", "2", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["shape_segments"] == 12 and list(summary["shape_errors"]) == ["12"]
    stage = stage_io.open_stage(out)
    prim = stage.GetPrimAtPath(stage.GetDefaultPrim().GetPath())
    assert (prim.GetAttribute("subedit:segments").Get(), prim.GetAttribute("subedit:shapeSegments").Get()) == (6, 12)
    assert run_subedit("check", out).returncode == 0
    text = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "text.usda", "--segments", "6", "--forward",
                       "centre", "--weights", "uniform", "--shape-refinement", "4")
    assert text.returncode == 0 and "shapes on 24 segments (4n, subedit:shapeSegments)" in text.stdout
    bad = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "bad.usda", "--shape-refinement", "9")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "--shape-refinement" in bad.stderr
