"""Colour management follows the studio: ``$OCIO``, the stage's ``colorConfiguration``, roles (issue #21).

A small custom OCIO config written by the test (renamed spaces, an alias, other roles, a display
whose default view is a plain 1/2.2 power) is set through ``$OCIO`` and used end to end: fit tags
the textures with its names, render writes the EXR in its ``scene_linear`` and the PNG through its
default view, and check reports it.
"""

from __future__ import annotations

import json

import numpy as np
import OpenImageIO as oiio
import PyOpenColorIO as ocio
import pytest
from pxr import Usd
from subedit import capture
from subedit.errors import InputError
from subedit.io import colour, images
from subedit.testing import scenes
from subedit.usd import material_io, stage_io

from .conftest import run_subedit
from .test_shot import bind, new_stage, sun, top_camera

GAMMA = 2.2


def studio_config() -> ocio.Config:
    """A minimal studio config: ``studio_linear`` (alias ``lin_studio``) is scene_linear, ``raw_data``
    is data, and display ``Studio Monitor``'s first (default) view ``Studio Gamma`` encodes x^(1/2.2)."""
    config = ocio.Config()
    config.setName("test-studio")
    config.setMajorVersion(2)
    config.setMinorVersion(1)  # 2.2 and later ask for interchange roles this test has no use for
    linear = ocio.ColorSpace(name="studio_linear", family="scene", encoding="scene-linear")
    linear.addAlias("lin_studio")
    config.addColorSpace(linear)
    config.addColorSpace(ocio.ColorSpace(name="raw_data", isData=True, encoding="data"))
    display = ocio.ColorSpace(name="studio_gamma22", family="display")
    display.setTransform(ocio.ExponentTransform(value=[GAMMA, GAMMA, GAMMA, 1.0], direction=ocio.TRANSFORM_DIR_INVERSE),
                         ocio.COLORSPACE_DIR_FROM_REFERENCE)
    config.addColorSpace(display)
    config.setRole("scene_linear", "studio_linear")
    config.setRole("data", "raw_data")
    config.setRole("default", "studio_linear")
    config.addDisplayView("Studio Monitor", "Studio Gamma", "studio_gamma22")
    config.addDisplayView("Studio Monitor", "Raw", "raw_data")
    config.addDisplayView("Other Monitor", "Raw", "raw_data")
    return config


@pytest.fixture
def studio_ocio(tmp_path_factory) -> str:
    """The studio config serialised to a file: what ``$OCIO`` names."""
    path = tmp_path_factory.mktemp("ocio") / "studio.ocio"
    studio_config().serialize(str(path))
    return str(path)


@pytest.fixture
def studio_env(studio_ocio, monkeypatch) -> dict:
    monkeypatch.setenv("OCIO", studio_ocio)
    return {"OCIO": studio_ocio}


def _read(path):
    buf = oiio.ImageBuf(str(path))
    return buf.get_pixels(oiio.FLOAT), buf.spec()


def _shot(tmp_path, material_layer: str) -> str:
    """A lit plane bound to the material layer, seen from above (as tests/test_shot.py)."""
    stage = new_stage(tmp_path / "shot.usda")
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 17)
    bind(stage, "/Plane", material_layer)
    sun(stage, 1.0)
    top_camera(stage, (2.0, 2.0), (4.0, 4.0))
    stage.Save()
    return str(tmp_path / "shot.usda")


# --- which config ----------------------------------------------------------------------------------

def test_resolution_order(studio_ocio, monkeypatch, tmp_path):
    config = colour.resolve_config()
    assert (config.source, config.name) == ("builtin", "ocio://studio-config-latest")
    assert config.role("scene_linear") == "lin_rec709_scene" and config.role("data") == "data"
    monkeypatch.setenv("OCIO", studio_ocio)
    config = colour.resolve_config()
    assert (config.source, config.name, config.config.getName()) == ("$OCIO", studio_ocio, "test-studio")
    assert config.role("scene_linear") == "studio_linear" and config.role("data") == "raw_data"
    assert config.color_space("lin_studio") == "studio_linear"  # aliases are accepted
    assert config.color_space("lin_rec709_scene") is None
    assert config.default_display_view() == ("Studio Monitor", "Studio Gamma")
    other = tmp_path / "stage.ocio"
    studio_config().serialize(str(other))
    assert colour.resolve_config(other).source == "stage"  # the stage's wins over $OCIO


def test_processors_are_cached_per_config(studio_env):
    config = colour.resolve_config()
    assert colour.resolve_config().config is config.config  # parsed once while the file is unchanged
    first = config.display_processor("studio_linear", "Studio Monitor", "Studio Gamma")
    assert config.display_processor("studio_linear", "Studio Monitor", "Studio Gamma") is first


def test_bad_ocio_is_one_line_naming_it(tmp_path, monkeypatch, material_stage):
    bad = tmp_path / "broken.ocio"
    bad.write_text("ocio_profile_version: 2\nroles: [\n")
    monkeypatch.setenv("OCIO", str(bad))
    with pytest.raises(InputError, match=r"^\$OCIO: .*broken\.ocio: not a usable OpenColorIO config"):
        colour.resolve_config()
    for verb in (("check", material_stage), ("render", material_stage, "-o", tmp_path / "x.png")):
        result = run_subedit(*verb, env={"OCIO": str(bad)})
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "broken.ocio" in lines[0] and "$OCIO" in lines[0]
    missing = run_subedit("check", material_stage, env={"OCIO": str(tmp_path / "nope.ocio")})
    assert missing.returncode == 2 and "nope.ocio: OpenColorIO config not found" in missing.stderr


# --- roles on textures -------------------------------------------------------------------------------

def test_textures_are_tagged_by_role_and_read_by_any_name(studio_env, small_material, tmp_path):
    layer = material_io.write_material(small_material, tmp_path / "m.usda", name="Wax",
                                       error_map=np.zeros(small_material.albedo.shape[:2]))
    stage = stage_io.open_stage(layer)
    prim = stage.GetPrimAtPath("/Wax")
    spaces = {name: prim.GetAttribute(name).GetColorSpace() for name in material_io.TEXTURE_ROLES}
    assert spaces == {"subedit:albedo": "studio_linear", "subedit:range": "raw_data",
                      "subedit:shape": "raw_data", "subedit:fitErrorMap": "raw_data"}
    assert not stage.HasAuthoredMetadata("colorConfiguration") and not (tmp_path / "studio-config.ocio").exists()
    prim.GetAttribute("subedit:albedo").SetColorSpace("lin_studio")  # the alias reads as the same space
    np.testing.assert_array_equal(material_io.read_material(prim).albedo, small_material.albedo.astype(np.float32))
    prim.GetAttribute("subedit:albedo").SetColorSpace("lin_rec709_scene")
    with pytest.raises(InputError, match="'lin_rec709_scene' is not in OCIO config"):
        material_io.read_material(prim)


def test_albedo_in_another_space_is_converted(small_material, tmp_path):
    """Under the built-in config an albedo tagged ACEScg is converted to lin_rec709_scene by OCIO."""
    layer = material_io.write_material(small_material, tmp_path / "m.usda", name="Wax")
    stage = stage_io.open_stage(layer)
    prim = stage.GetPrimAtPath("/Wax")
    prim.GetAttribute("subedit:albedo").SetColorSpace("ACEScg")
    config = colour.builtin_config()
    expected = np.array(small_material.albedo, np.float32)
    config.getProcessor("ACEScg", "lin_rec709_scene").getDefaultCPUProcessor().applyRGB(expected)
    np.testing.assert_allclose(material_io.read_material(prim).albedo, expected, rtol=1e-6, atol=1e-7)


# --- end to end through $OCIO ----------------------------------------------------------------------------

def test_studio_config_end_to_end(studio_env, small_material, tmp_path):
    """fit writes the config's names, render writes EXR in its scene_linear and PNG through its
    default view (equal to OCIO applied to the EXR's pixels, and to x^(1/2.2), within 8-bit
    quantisation), check reports the config in text and JSON."""
    capture.generate_capture(small_material, tmp_path / "cap", beams="all")
    fitted = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "wax.usda", "--segments",
                         str(small_material.segments), "--material-name", "Wax", "--json", env=studio_env)
    assert fitted.returncode == 0, fitted.stderr
    summary = json.loads(fitted.stdout)["color_config"]
    assert summary["source"] == "$OCIO" and summary["name"] == studio_env["OCIO"] and not summary["embedded"]
    assert summary["color_spaces"]["subedit:albedo"] == "studio_linear"
    assert not (tmp_path / "studio-config.ocio").exists() and not (tmp_path / "studio.ocio").exists()
    fitted_stage = Usd.Stage.Open(str(tmp_path / "wax.usda"))
    prim = fitted_stage.GetPrimAtPath("/Wax")
    assert prim.GetAttribute("subedit:albedo").GetColorSpace() == "studio_linear"
    assert prim.GetAttribute("subedit:range").GetColorSpace() == "raw_data"
    assert prim.GetAttribute("subedit:shape").GetColorSpace() == "raw_data"
    assert prim.GetAttribute("subedit:fitErrorMap").GetColorSpace() == "raw_data"
    assert prim.GetPrimAtPath("AlbedoTexture").GetAttribute("inputs:file").GetColorSpace() == "studio_linear"

    shot = _shot(tmp_path, "./wax.usda")
    rendered = run_subedit("render", shot, "-o", tmp_path / "f.exr", "-o", tmp_path / "f.png",
                           "--resolution", "16x16", "--json", env=studio_env)
    assert rendered.returncode == 0, rendered.stderr
    record = json.loads(rendered.stdout)["color_config"]
    assert record["source"] == "$OCIO" and record["scene_linear"] == "studio_linear"
    assert (record["display"], record["view"]) == ("Studio Monitor", "Studio Gamma")
    linear, spec = _read(tmp_path / "f.exr")
    assert spec.getattribute("ocio:colorSpace") == "studio_linear" and linear.max() > 0
    assert spec.getattribute("ocio:config") == studio_env["OCIO"]
    assert spec.getattribute("chromaticities") is None  # not Rec.709: the name is the tag
    png, png_spec = _read(tmp_path / "f.png")
    expected = np.ascontiguousarray(linear, np.float32).copy()
    ocio.Config.CreateFromFile(studio_env["OCIO"]).getProcessor(
        ocio.DisplayViewTransform(src="studio_linear", display="Studio Monitor", view="Studio Gamma")
    ).getDefaultCPUProcessor().applyRGB(expected)
    # png is code / 255: the nearest code is within half a step, plus float rounding.
    assert np.abs(png - np.clip(expected, 0, 1)).max() <= 0.5 / 255 + 1e-6
    closed_form = np.clip(linear, 0, 1) ** (1 / GAMMA)  # OCIO's power is approximate to ~1e-5
    assert np.abs(png - closed_form).max() <= 0.5 / 255 + 1e-4

    raw = run_subedit("render", shot, "-o", tmp_path / "raw.png", "--resolution", "16x16", "--view", "Raw",
                      env=studio_env)
    assert raw.returncode == 0, raw.stderr
    assert np.abs(_read(tmp_path / "raw.png")[0] - np.clip(linear, 0, 1)).max() <= 0.5 / 255 + 1e-6
    wrong = run_subedit("render", shot, "-o", tmp_path / "x.png", "--view", "ACES 2.0 - SDR 100 nits (Rec.709)",
                        env=studio_env)
    assert wrong.returncode == 2 and "has no view" in wrong.stderr
    helped = run_subedit("render", "--help", env=studio_env)
    assert "Studio Monitor" in helped.stdout and "Other Monitor" in helped.stdout

    checked = run_subedit("check", shot, "--subedit-only", env=studio_env)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert f"colour config {studio_env['OCIO']} ($OCIO)" in checked.stdout
    report = json.loads(run_subedit("check", shot, "--subedit-only", "--json", env=studio_env).stdout)
    assert report["color_config"] == {"source": "$OCIO", "name": studio_env["OCIO"], "config_name": "test-studio"}
    assert report["findings"] == []
    # The same layer under the built-in config: its names are unknown there, and check says so.
    builtin = json.loads(run_subedit("check", shot, "--subedit-only", "--json", env={"OCIO": ""}).stdout)
    assert builtin["color_config"]["source"] == "builtin"
    assert {f["name"] for f in builtin["findings"]} == {"UnknownColorSpace"}


def test_embed_config_copies_the_config_in_use(studio_env, small_material, tmp_path):
    layer = material_io.write_material(small_material, tmp_path / "m.usda", name="Wax", embed_config=True)
    stage = stage_io.open_stage(layer)
    assert stage.GetColorConfiguration().path == "./studio.ocio" and (tmp_path / "studio.ocio").is_file()
    config = material_io.stage_colour_config(stage)
    assert config.source == "stage" and config.config.getName() == "test-studio"


# --- the stage's colorConfiguration ------------------------------------------------------------------

def test_stage_color_configuration_wins_and_is_checked(studio_ocio, small_material, tmp_path):
    """A stage naming the studio config uses it without $OCIO; a missing or unparsable one is flagged."""
    folder = tmp_path / "look"
    folder.mkdir()
    material_io.write_material(small_material, folder / "wax.usda", name="Wax",
                               config=colour.resolve_config(studio_ocio))
    shot = _shot(folder, "./wax.usda")
    stage = Usd.Stage.Open(shot)
    stage.SetColorConfiguration("../ocio/" + "studio.ocio")  # relative to the layer
    (tmp_path / "ocio").mkdir()
    studio_config().serialize(str(tmp_path / "ocio" / "studio.ocio"))
    stage.Save()
    checked = run_subedit("check", shot, "--subedit-only", "--json")
    assert checked.returncode == 0, checked.stdout
    report = json.loads(checked.stdout)
    assert report["color_config"]["source"] == "stage"
    assert report["color_config"]["name"] == str(tmp_path / "ocio" / "studio.ocio")
    rendered = run_subedit("render", shot, "-o", tmp_path / "f.exr", "--resolution", "8x8")
    assert rendered.returncode == 0, rendered.stderr
    assert _read(tmp_path / "f.exr")[1].getattribute("ocio:colorSpace") == "studio_linear"

    stage.SetColorConfiguration("./missing.ocio")
    stage.Save()
    missing = run_subedit("check", shot, "--subedit-only", "--json")
    assert missing.returncode == 1
    found = json.loads(missing.stdout)["findings"]
    assert any(f["name"] == "ColorConfigurationNotFound" and "missing.ocio" in f["message"] for f in found)
    human = run_subedit("check", shot, "--subedit-only")
    assert "ColorConfigurationNotFound" in human.stdout and "(OCIO's built-in config)" in human.stdout

    (folder / "garbage.ocio").write_text("this is not: [ an ocio config\n")
    stage.SetColorConfiguration("./garbage.ocio")
    stage.Save()
    unreadable = json.loads(run_subedit("check", shot, "--subedit-only", "--json").stdout)["findings"]
    assert any(f["name"] == "ColorConfigurationUnreadable" and "garbage.ocio" in f["message"] for f in unreadable)
    failed = run_subedit("render", shot, "-o", tmp_path / "g.exr")
    assert failed.returncode == 2 and "garbage.ocio" in failed.stderr


# --- without $OCIO: today's behaviour ----------------------------------------------------------------

def test_builtin_render_is_unchanged_and_writes_no_config(small_material, tmp_path):
    material_io.write_material(small_material, tmp_path / "wax.usda", name="Wax")
    shot = _shot(tmp_path, "./wax.usda")
    rendered = run_subedit("render", shot, "-o", tmp_path / "f.exr", "-o", tmp_path / "f.png",
                           "--resolution", "16x16", "--json")
    assert rendered.returncode == 0, rendered.stderr
    record = json.loads(rendered.stdout)["color_config"]
    assert (record["source"], record["name"]) == ("builtin", "ocio://studio-config-latest")
    assert (record["display"], record["view"]) == ("sRGB - Display", "ACES 2.0 - SDR 100 nits (Rec.709)")
    linear, spec = _read(tmp_path / "f.exr")
    assert spec.getattribute("oiio:ColorSpace") == "lin_rec709_scene"
    assert spec.getattribute("ocio:colorSpace") == "lin_rec709_scene"
    assert spec.getattribute("ocio:config") == "ocio://studio-config-latest"
    assert tuple(spec.getattribute("chromaticities")) == pytest.approx(images.REC709_CHROMATICITIES)
    png = _read(tmp_path / "f.png")[0]
    processor = colour.builtin_config().getProcessor(ocio.DisplayViewTransform(
        src="lin_rec709_scene", display="sRGB - Display", view="ACES 2.0 - SDR 100 nits (Rec.709)"))
    expected = np.ascontiguousarray(linear, np.float32).copy()
    processor.getDefaultCPUProcessor().applyRGB(expected)
    assert np.abs(png - np.clip(expected, 0, 1)).max() <= 0.5 / 255 + 1e-6
    assert not list(tmp_path.glob("*.ocio"))
    checked = run_subedit("check", shot, "--subedit-only")
    assert "ocio://studio-config-latest (OCIO's built-in config)" in checked.stdout


# --- images read in (paste sources) ------------------------------------------------------------------

def _png(path, codes: np.ndarray) -> None:
    spec = oiio.ImageSpec(codes.shape[1], codes.shape[0], 3, oiio.UINT8)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(codes)
    out.close()


def test_images_read_in_are_converted_from_their_tag_or_colorspace(tmp_path, studio_ocio):
    codes = np.arange(6 * 8 * 3, dtype=np.uint8).reshape(6, 8, 3) * 3
    _png(tmp_path / "src.png", codes)
    builtin = colour.resolve_config()
    expected = (codes / 255.0).astype(np.float32)  # OIIO tags an 8-bit PNG srgb_rec709_scene
    builtin.config.getProcessor("srgb_rec709_scene", "lin_rec709_scene").getDefaultCPUProcessor().applyRGB(expected)
    np.testing.assert_allclose(images.read_image_rgb(tmp_path / "src.png", builtin), expected, atol=1e-6)
    as_linear = images.read_image_rgb(tmp_path / "src.png", builtin, "lin_rec709_scene")
    np.testing.assert_allclose(as_linear, codes / 255.0, atol=1e-6)  # --colorspace overrides the file
    studio = colour.resolve_config(studio_ocio)
    with pytest.raises(InputError, match=r"src\.png: colour space 'srgb_rec709_scene' \(in the file's metadata\) "
                       r"is not in OCIO config .*--colorspace"):
        images.read_image_rgb(tmp_path / "src.png", studio)
    np.testing.assert_allclose(images.read_image_rgb(tmp_path / "src.png", studio, "lin_studio"), codes / 255.0,
                               atol=1e-6)


def test_paste_source_image_colorspace_is_authored_and_applied(tmp_path, small_material):
    from subedit.edit import bake
    from subedit.edit.ops import paste

    material_io.write_material(small_material, tmp_path / "wax.usda", name="Wax")
    (tmp_path / "shot.usda").write_text('#usda 1.0\n(\n    defaultPrim = "Wax"\n    subLayers = [@./wax.usda@]\n)\n')
    codes = (np.random.default_rng(1).random((6, 8, 3)) * 255).astype(np.uint8)
    _png(tmp_path / "src.png", codes)
    result = run_subedit("edit", tmp_path / "shot.usda", "--layer", tmp_path / "look.usda", "--add-sublayer",
                         "--material", "/Wax", "--name", "Paste", "paste", "--source-image", "./src.png",
                         "--colorspace", "lin_rec709_scene", "--source-region", "0,0,4,4", "--target-offset", "2,1")
    assert result.returncode == 0, result.stderr
    stage = Usd.Stage.Open(str(tmp_path / "shot.usda"))
    op = stage.GetPrimAtPath("/Wax/Paste")
    assert op.GetAttribute("subedit:sourceImage").GetColorSpace() == "lin_rec709_scene"
    material = material_io.read_material(stage.GetPrimAtPath("/Wax"))
    expected = paste(material, None, codes / 255.0, None, (0, 0, 4, 4), (2, 1))
    np.testing.assert_allclose(bake.apply_op(op, material).albedo, expected.albedo, rtol=1e-5, atol=1e-6)
    bad = run_subedit("edit", tmp_path / "shot.usda", "--layer", tmp_path / "look.usda", "--material", "/Wax",
                      "paste", "--source-image", "./src.png", "--colorspace", "nope", "--source-region", "0,0,4,4")
    assert bad.returncode == 2 and "unknown colour space 'nope'" in bad.stderr
