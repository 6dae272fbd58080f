"""Materials through EXR and USD: bit-exact round trips, conventions, atomic writes, clear errors."""

from __future__ import annotations

import re

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdShade
from subedit import SubEditMaterial
from subedit.errors import InputError
from subedit.io import textures
from subedit.usd import material_io, stage_io

from .conftest import texture_file


def test_float_round_trip_is_bit_exact(material_stage, small_material):
    stage = stage_io.open_stage(material_stage)
    back = material_io.read_material(stage.GetPrimAtPath("/Wax"))
    for name in ("albedo", "range", "shape"):
        assert getattr(back, name).dtype == np.float32
        assert np.array_equal(getattr(back, name), getattr(small_material, name)), name
    assert (back.max_radius, back.pixel_pitch, back.scale, back.ior, back.segments) == (
        small_material.max_radius, small_material.pixel_pitch, 1.0, 1.0, 24)
    assert back.fit_error is None


def test_half_textures_hold_the_float16_values(tmp_path, small_material):
    layer = material_io.write_material(small_material, tmp_path / "half.usda", name="Wax", half=True)
    stage = stage_io.open_stage(layer)
    back = material_io.read_material(stage.GetPrimAtPath("/Wax"))
    assert np.array_equal(back.shape, small_material.shape.astype(np.float16).astype(np.float32))
    assert np.array_equal(back.albedo, small_material.albedo.astype(np.float16).astype(np.float32))


def test_scalars_and_fit_error_round_trip(tmp_path, small_material):
    material = small_material.with_arrays(scale=2.5, ior=1.4, fit_error=(0.004, 0.023, 0.075))
    layer = material_io.write_material(material, tmp_path / "m.usda", name="Wax")
    stage = stage_io.open_stage(layer)
    back = material_io.read_material(stage.GetPrimAtPath("/Wax"))
    assert back.scale == 2.5 and back.ior == pytest.approx(1.4, rel=1e-7)
    assert back.fit_error == pytest.approx((0.004, 0.023, 0.075), rel=1e-7)  # float3 is single precision


def test_shape_exr_has_named_zero_padded_channels_and_header(material_stage):
    pixels, names, spec = textures.read_exr(texture_file(material_stage, "shape"))
    assert names[:4] == ["s00.R", "s00.G", "s00.B", "s01.R"] and names[-1] == "s24.B" and len(names) == 75
    assert spec.getattribute(textures.SEGMENTS_ATTR) == 24
    assert spec.getattribute(textures.MAX_RADIUS_ATTR) == pytest.approx(12.0)
    assert spec.getattribute("compression") == textures.SHAPE_COMPRESSION  # docs/design.md section 6.3
    assert spec.format == "float"


def test_channels_are_looked_up_by_name(tmp_path, small_material):
    """A shape file whose channels are stored in another order reads back the same."""
    shape = small_material.shape
    h, w, _, k = shape.shape
    names = textures.shape_channel_names(k - 1)
    planes = shape.transpose(0, 1, 3, 2).reshape(h, w, 3 * k)
    order = np.random.default_rng(1).permutation(len(names))
    textures.write_exr(tmp_path / "shuffled.exr", planes[..., order], [names[i] for i in order])
    assert np.array_equal(textures.read_shape(tmp_path / "shuffled.exr"), shape)
    rgb = small_material.albedo
    textures.write_exr(tmp_path / "bgr.exr", rgb[..., ::-1], ["B", "G", "R"])
    assert np.array_equal(textures.read_rgb(tmp_path / "bgr.exr"), rgb)


def test_embed_config_writes_a_copy_named_by_the_layer(small_material, tmp_path):
    layer = material_io.write_material(small_material, tmp_path / "m.usda", name="Wax", embed_config=True)
    stage = stage_io.open_stage(layer)
    assert stage.GetColorConfiguration().path == "./studio-config.ocio"
    assert material_io.resolved_color_configuration(stage) == str(tmp_path / "studio-config.ocio")
    config = material_io.stage_colour_config(stage)
    assert config.source == "stage" and config.is_builtin  # a copy of the built-in keeps its names
    assert stage.GetPrimAtPath("/Wax").GetAttribute("subedit:albedo").GetColorSpace() == "lin_rec709_scene"


def test_layer_conventions(material_stage):
    stage = stage_io.open_stage(material_stage)
    prim = stage.GetPrimAtPath("/Wax")
    assert stage.GetDefaultPrim() == prim and prim.IsA(UsdShade.Material)
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.001)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetColorManagementSystem() == "OCIO"
    assert not stage.HasAuthoredMetadata("colorConfiguration")  # no config copy unless asked
    assert not (material_stage.parent / "studio-config.ocio").exists()
    layer = stage.GetRootLayer()
    spec = layer.GetAttributeAtPath("/Wax.subedit:albedo")
    assert spec.default.path == f"./textures/{texture_file(material_stage, 'albedo').name}"  # relative to the layer
    assert re.fullmatch(r"wax\.usda\.Wax_albedo\.[0-9a-f]{12}\.exr", texture_file(material_stage, "albedo").name)
    assert prim.GetAttribute("subedit:albedo").GetColorSpace() == "lin_rec709_scene"
    assert prim.GetAttribute("subedit:range").GetColorSpace() == "data"
    assert prim.GetAttribute("subedit:shape").GetColorSpace() == "data"


def test_preview_surface_shows_the_albedo(material_stage):
    stage = stage_io.open_stage(material_stage)
    material = UsdShade.Material(stage.GetPrimAtPath("/Wax"))
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetShaderId() == "UsdPreviewSurface"
    texture = surface.GetInput("diffuseColor").GetConnectedSources()[0][0].source
    texture = UsdShade.Shader(texture.GetPrim())
    assert texture.GetShaderId() == "UsdUVTexture"
    assert texture.GetInput("file").Get().path == f"./textures/{texture_file(material_stage, 'albedo').name}"
    reader = UsdShade.Shader(texture.GetInput("st").GetConnectedSources()[0][0].source.GetPrim())
    assert reader.GetShaderId() == "UsdPrimvarReader_float2" and reader.GetInput("varname").Get() == "st"


def test_writes_are_atomic_and_leave_no_temporaries(tmp_path, small_material):
    layer = material_io.write_material(small_material, tmp_path / "m.usda", name="Wax")
    before = layer.read_bytes()
    with pytest.raises(InputError):
        material_io.write_material(small_material, tmp_path / "m.usda", name="not a name")
    assert layer.read_bytes() == before
    material_io.write_material(small_material, tmp_path / "m.usda", name="Wax")
    leftovers = [p.name for p in tmp_path.rglob("*") if ".tmp" in p.name]
    assert leftovers == []


def test_failed_texture_write_keeps_the_old_file(tmp_path, small_material, monkeypatch):
    path = textures.write_rgb(tmp_path / "a.exr", small_material.albedo)
    before = path.read_bytes()

    def broken_write(self, *args):
        raise RuntimeError("disk full")

    import OpenImageIO as oiio
    monkeypatch.setattr(oiio.ImageOutput, "write_image", broken_write)
    with pytest.raises(RuntimeError):
        textures.write_rgb(path, small_material.albedo * 2)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr"]


def test_texel_st_convention():
    """Texel (x, y), y down, sits at st = ((x + 0.5) / W, 1 - (y + 0.5) / H)."""
    from subedit.model.material import texel_st
    st = texel_st(np.array([0, 3]), np.array([0, 1]), width=4, height=2)
    assert np.allclose(st, [[0.125, 0.75], [0.875, 0.25]])


def test_read_errors_name_the_prim_or_file(tmp_path, material_stage):
    stage = stage_io.open_stage(material_stage)
    prim = stage.GetPrimAtPath("/Wax")
    prim.GetAttribute("subedit:range").Set(Sdf.AssetPath("./textures/missing.exr"))
    with pytest.raises(InputError, match="/Wax: subedit:range @./textures/missing.exr@ does not resolve"):
        material_io.read_material(prim)
    texture_file(material_stage, "albedo").write_bytes(b"not an exr")
    prim.GetAttribute("subedit:range").Set(Sdf.AssetPath(f"./textures/{texture_file(material_stage, 'range').name}"))
    with pytest.raises(InputError, match=r"Wax_albedo\.[0-9a-f]{12}\.exr: cannot read image"):
        material_io.read_material(prim)
    with pytest.raises(InputError, match="no SubEditMaterialAPI"):
        material_io.read_material(stage.GetPrimAtPath("/Wax/PreviewSurface"))


def test_open_stage_errors(tmp_path):
    with pytest.raises(InputError, match="missing.usda: stage file not found"):
        stage_io.open_stage(tmp_path / "missing.usda")
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\ndef Xform \"A\" {\n  float x = \n}\n")
    with pytest.raises(InputError, match=r"bad.usda: cannot open stage \(.*bad.usda:3:\d+: ") as info:
        stage_io.open_stage(bad)  # USD's first error, the parse error with its line, named
    assert "Error in" not in str(info.value) and "Failed to open layer" not in str(info.value)
    text = tmp_path / "notes.txt"
    text.write_text("not a stage\n")
    with pytest.raises(InputError, match=r"notes.txt: cannot open stage \(Cannot determine file format for @.*@\)$"):
        stage_io.open_stage(text)


def test_material_rejects_inconsistent_arrays(small_material):
    with pytest.raises(InputError, match="shape"):
        SubEditMaterial(small_material.albedo, small_material.range, small_material.shape[:2],
                        max_radius=12.0, pixel_pitch=0.5)
    with pytest.raises(InputError, match="must be positive"):
        SubEditMaterial(small_material.albedo, small_material.range, small_material.shape,
                        max_radius=0.0, pixel_pitch=0.5)


def test_material_prims_finds_api_prims(material_stage):
    stage = stage_io.open_stage(material_stage)
    assert [p.GetPath() for p in material_io.material_prims(stage)] == [Sdf.Path("/Wax")]
    assert isinstance(stage, Usd.Stage)
