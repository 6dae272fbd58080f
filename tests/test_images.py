"""Rendered-frame output: linear EXRs with metadata, OCIO display transforms, 8-bit previews."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import PyOpenColorIO as ocio
import pytest
from subedit.errors import InputError
from subedit.io import colour, images


def _ramp(height: int = 5, width: int = 7) -> np.ndarray:
    """Distinct values per pixel and channel, including zero, sub-unit and HDR values."""
    values = np.linspace(0.0, 4.0, height * width * 3, dtype=np.float32)
    return values.reshape(height, width, 3)


def _read(path):
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    pixels = inp.read_image(0, 0, 0, spec.nchannels, spec.format)  # native type: exactness is the point
    inp.close()
    return np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels), spec


def _by_name(pixels: np.ndarray, spec: oiio.ImageSpec, names=("R", "G", "B")) -> np.ndarray:
    index = {name: i for i, name in enumerate(spec.channelnames)}
    return pixels[..., [index[name] for name in names]]


def _srgb_oetf(x: float) -> float:
    """IEC 61966-2-1 sRGB encoding of a linear value in [0, 1]."""
    return 12.92 * x if x <= 0.0031308 else 1.055 * x ** (1 / 2.4) - 0.055


def _no_temporaries(folder) -> list[str]:
    return [p.name for p in folder.iterdir() if ".tmp" in p.name]


# --- EXR -----------------------------------------------------------------------------------------

def test_render_exr_round_trip(tmp_path):
    rgb = _ramp()
    world_to_camera = np.arange(16, dtype=np.float64).reshape(4, 4) / 7.0
    world_to_ndc = np.eye(4) * 2.0
    metadata = {"subedit:camera": "/World/Cam", "subedit:frame": 101.5, "subedit:stage": "/path/shot.usda",
                "subedit:samples": 64, "worldToCamera": world_to_camera, "worldToNDC": world_to_ndc,
                "framesPerSecond": 24.0}
    path = images.write_render_exr(tmp_path / "beauty.exr", rgb, metadata)
    assert path == tmp_path / "beauty.exr"
    assert _no_temporaries(tmp_path) == []

    pixels, spec = _read(path)
    assert spec.format == oiio.FLOAT
    assert sorted(spec.channelnames) == ["B", "G", "R"]
    np.testing.assert_array_equal(_by_name(pixels, spec), rgb)
    assert spec.getattribute("oiio:ColorSpace") == "lin_rec709_scene"
    assert spec.getattribute("colorInteropID") == "lin_rec709_scene"
    np.testing.assert_allclose(spec.getattribute("chromaticities"), images.REC709_CHROMATICITIES, atol=1e-7)
    assert spec.getattribute("subedit:camera") == "/World/Cam"
    assert spec.getattribute("subedit:stage") == "/path/shot.usda"
    assert spec.getattribute("subedit:frame") == 101.5
    assert spec.getattribute("subedit:samples") == 64
    # EXR's standard rational attribute, which OIIO calls FramesPerSecond.
    assert tuple(spec.getattribute("FramesPerSecond")) == (24, 1)
    for name, matrix in (("worldToCamera", world_to_camera), ("worldToNDC", world_to_ndc)):
        attr = spec.getattribute(name)
        assert attr is not None, name
        np.testing.assert_allclose(np.reshape(attr, (4, 4)), matrix, rtol=1e-6)
    types = {attr.name: attr.type for attr in spec.extra_attribs}
    assert types["worldToCamera"] == oiio.TypeMatrix44 and types["worldToNDC"] == oiio.TypeMatrix44


def test_render_exr_half_and_ntsc_rate(tmp_path):
    rgb = _ramp()
    path = images.write_render_exr(tmp_path / "half.exr", rgb, {"framesPerSecond": 24000 / 1001}, half=True)
    pixels, spec = _read(path)
    assert spec.format == oiio.HALF
    np.testing.assert_array_equal(_by_name(pixels.astype(np.float32), spec), rgb.astype(np.float16))
    assert tuple(spec.getattribute("FramesPerSecond")) == (24000, 1001)


def _smooth(height: int = 96, width: int = 128) -> np.ndarray:
    """A smooth HDR image whose float32 mantissas repeat across rows: zlib levels give different sizes on it."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    return np.stack([np.sin(x / 9.0) ** 2 * 4.0, y / height, np.full_like(x, 0.18)], axis=-1).astype(np.float32)


@pytest.mark.parametrize("compression", ["none", "rle", "zips", "zip", "piz", "zip:1", "zips:9", "ZIP:4"])
def test_render_exr_lossless_compressions_keep_every_bit(tmp_path, compression):
    rgb = _smooth()
    path = images.write_render_exr(tmp_path / "c.exr", rgb, compression=compression)
    pixels, spec = _read(path)
    assert spec.getattribute("compression") == compression.lower().partition(":")[0]
    np.testing.assert_array_equal(_by_name(pixels, spec), rgb)


def test_render_exr_compression_levels_and_lossy_quality_reach_the_file(tmp_path):
    """zip's zlib level changes the file (1 against 9), and a DWA quality is written with the file."""
    rgb = _smooth()
    sizes = {level: images.write_render_exr(tmp_path / f"{level}.exr", rgb, compression=f"zip:{level}").stat().st_size
             for level in (1, 9)}
    assert sizes[1] > sizes[9]  # were the level dropped, both would be OpenEXR's default level's size
    path = images.write_render_exr(tmp_path / "dwaa.exr", rgb, compression="dwaa:90")
    _, spec = _read(path)
    assert spec.getattribute("compression") == "dwaa" and spec.getattribute("openexr:dwaCompressionLevel") == 90.0


@pytest.mark.parametrize("text, expected", [("zip", "zip"), (" PIZ ", "piz"), ("zip:01", "zip:1"),
                                            ("dwab:45.0", "dwab:45"), ("dwaa:2.5", "dwaa:2.5")])
def test_exr_compression_names_are_normalised(text, expected):
    assert images.exr_compression(text) == expected


@pytest.mark.parametrize("text, problem", [("bogus", "not an EXR compression"), ("htj2k", "not an EXR compression"),
                                           ("zip:0", "1 to 9"), ("zip:10", "1 to 9"), ("zips:x", "1 to 9"),
                                           ("piz:3", "piz takes no level"), ("dwaa:-1", "positive"),
                                           ("dwaa:nan", "positive"), ("", "not an EXR compression")])
def test_exr_compression_refuses_what_openimageio_would_replace_with_zip(tmp_path, text, problem):
    from subedit.errors import OptionError

    with pytest.raises(OptionError, match=problem) as caught:
        images.exr_compression(text)
    assert caught.value.option == "compression"
    with pytest.raises(OptionError):
        images.write_render_exr(tmp_path / "x.exr", _ramp(), compression=text)
    assert list(tmp_path.iterdir()) == []


def test_render_exr_accepts_gf_matrix(tmp_path):
    from pxr import Gf

    matrix = Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(1.0, 2.0, 3.0))
    path = images.write_render_exr(tmp_path / "gf.exr", _ramp(), {"worldToCamera": matrix})
    _, spec = _read(path)
    # Row-vector convention kept: the translation is the last row in both Gf and Imath.
    np.testing.assert_allclose(np.reshape(spec.getattribute("worldToCamera"), (4, 4))[3], [1, 2, 3, 1])


@pytest.mark.parametrize("value", [object(), np.zeros(3), [1.0, 2.0]])
def test_render_exr_rejects_unsupported_metadata(tmp_path, value):
    with pytest.raises(TypeError, match="metadata 'bad'"):
        images.write_render_exr(tmp_path / "x.exr", _ramp(), {"bad": value})
    assert list(tmp_path.iterdir()) == []


def test_render_exr_rejects_bad_shape(tmp_path):
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        images.write_render_exr(tmp_path / "x.exr", np.zeros((4, 4, 4), np.float32))


# --- display transforms --------------------------------------------------------------------------

def test_default_display_and_view_are_documented():
    display, view = images.default_display_view()
    config = ocio.Config.CreateFromBuiltinConfig(colour.BUILTIN_COLOR_CONFIG)
    assert (display, view) == (config.getDefaultDisplay(), config.getDefaultView(config.getDefaultDisplay()))
    # The module docstring names these; a newer studio config should update it.
    assert display == "sRGB - Display"
    assert "SDR" in view and "Rec.709" in view
    assert images.resolve_display_view() == (display, view)


def test_displays_and_views_lists_config():
    choices = images.displays_and_views()
    display, view = images.default_display_view()
    assert list(choices)[0] == display
    assert view in choices[display]
    assert "Un-tone-mapped" in choices[display] and "Raw" in choices[display]


def test_display_default_matches_ocio_processor():
    rgb = np.array([[[0.0, 0.0, 0.0], [0.18, 0.18, 0.18], [1.0, 0.5, 0.25]]], np.float32)
    before = rgb.copy()
    out = images.display_image(rgb)
    assert out.dtype == np.float32 and out.shape == rgb.shape
    np.testing.assert_array_equal(rgb, before)  # the transform works on a copy

    # The same transform built independently from the config.
    config = ocio.Config.CreateFromBuiltinConfig(colour.BUILTIN_COLOR_CONFIG)
    display = config.getDefaultDisplay()
    transform = ocio.DisplayViewTransform(src="lin_rec709_scene", display=display,
                                          view=config.getDefaultView(display))
    expected = np.array(rgb, copy=True)
    config.getProcessor(transform).getDefaultCPUProcessor().applyRGB(expected)
    np.testing.assert_allclose(out, expected, atol=1e-6)
    np.testing.assert_allclose(out[0, 0], 0.0, atol=1e-4)
    assert 0.0 < out[0, 1, 0] < 1.0


@pytest.mark.parametrize("view", [None, "Un-tone-mapped", "Video (colorimetric)"])
def test_display_monotone_in_intensity(view):
    levels = np.geomspace(1e-4, 64.0, 200).astype(np.float32)
    out = images.display_image(np.repeat(levels[:, None], 3, axis=1), view=view)
    assert np.all(np.diff(out[:, 1]) > 0), "display transform must increase with intensity"
    np.testing.assert_allclose(out[:, 0], out[:, 1], atol=1e-4)  # neutral stays neutral


def test_untonemapped_srgb_is_srgb_encoding():
    values = [0.0, 0.001, 0.18, 0.5, 1.0]
    out = images.display_image(np.array([[v] * 3 for v in values], np.float32),
                               display="sRGB - Display", view="Un-tone-mapped")
    np.testing.assert_allclose(out[:, 1], [_srgb_oetf(v) for v in values], atol=1e-3)
    assert abs(out[2, 1] - 0.4614) < 1e-3


def test_raw_view_passes_values_through():
    rgb = _ramp()
    np.testing.assert_allclose(images.display_image(rgb, view="Raw"), rgb, atol=1e-6)


def test_unknown_display_and_view_raise_input_error():
    with pytest.raises(InputError, match=r"unknown display 'Nope' \(choose from: sRGB - Display, ") as exc:
        images.display_image(np.zeros((1, 1, 3)), display="Nope")
    assert "\n" not in str(exc.value)
    with pytest.raises(InputError, match=r"display 'sRGB - Display' has no view 'Filmic'.*Un-tone-mapped") as exc:
        images.display_image(np.zeros((1, 1, 3)), view="Filmic")
    assert "\n" not in str(exc.value)
    with pytest.raises(InputError, match="unknown colour space 'nope'"):
        images.display_image(np.zeros((1, 1, 3)), source="nope")


def test_quantize8_clamps_and_rounds():
    values = np.array([-1.0, 0.0, 0.5 / 255, 1.49 / 255, 0.5, 1.0, 7.0, np.nan, np.inf], np.float32)
    assert images.quantize8(values).tolist() == [0, 0, 0, 1, 128, 255, 255, 0, 255]


# --- PNG / JPEG ----------------------------------------------------------------------------------

def test_png_is_8bit_display_image(tmp_path):
    rgb = _ramp(6, 9)
    path = images.write_display_image(tmp_path / "preview.png", rgb, view="Un-tone-mapped",
                                      metadata={"subedit:camera": "/World/Cam", "worldToCamera": np.eye(4)})
    pixels, spec = _read(path)
    assert (spec.width, spec.height, spec.nchannels) == (9, 6, 3)
    assert spec.format == oiio.UINT8
    expected = images.quantize8(images.display_image(rgb, view="Un-tone-mapped"))
    np.testing.assert_array_equal(_by_name(pixels, spec), expected)
    assert spec.getattribute("subedit:camera") == "/World/Cam"
    assert spec.getattribute("oiio:ColorSpace") in ("srgb_rec709_display", "srgb_rec709_scene")
    assert _no_temporaries(tmp_path) == []


def test_jpeg_written(tmp_path):
    path = images.write_frame(tmp_path / "deep" / "er" / "preview.jpg", _ramp(8, 8) / 4.0)
    pixels, spec = _read(path)
    assert (spec.width, spec.height, spec.nchannels, spec.format) == (8, 8, 3, oiio.UINT8)
    expected = images.quantize8(images.display_image(_ramp(8, 8) / 4.0)).astype(int)
    assert np.abs(_by_name(pixels, spec).astype(int) - expected).max() <= 8  # lossy, but close


# --- write_frame dispatch and atomicity ----------------------------------------------------------

def test_write_frame_dispatches_on_extension(tmp_path):
    rgb = _ramp()
    exr = images.write_frame(tmp_path / "out" / "f.0101.EXR", rgb, {"subedit:frame": 101.0})
    png = images.write_frame(tmp_path / "out" / "f.0101.png", rgb)
    exr_pixels, exr_spec = _read(exr)
    np.testing.assert_array_equal(_by_name(exr_pixels, exr_spec), rgb)
    assert exr_spec.getattribute("subedit:frame") == 101.0
    assert _read(png)[1].format == oiio.UINT8


@pytest.mark.parametrize("name, found", [("f.tif", "'.tif'"), ("frame", "(no extension)")])
def test_write_frame_rejects_other_formats(tmp_path, name, found):
    path = tmp_path / name
    with pytest.raises(InputError) as exc:
        images.write_frame(path, _ramp())
    assert str(exc.value) == f"{path}: unsupported image format {found} (use .exr, .png or .jpg)"
    assert list(tmp_path.iterdir()) == []


def test_write_frame_checks_view_even_for_exr(tmp_path):
    with pytest.raises(InputError, match="no view 'Filmic'"):
        images.write_frame(tmp_path / "f.exr", _ramp(), view="Filmic")


@pytest.mark.parametrize("name", ["blocked.exr", "blocked.png"])
def test_failed_write_leaves_no_temporary(tmp_path, name):
    # The target is a directory, so renaming the finished temporary file onto it fails.
    (tmp_path / name).mkdir()
    with pytest.raises(InputError, match=f"{name}: cannot write"):
        images.write_frame(tmp_path / name, _ramp())
    assert _no_temporaries(tmp_path) == []
    assert (tmp_path / name).is_dir()


def test_failed_write_keeps_previous_file(tmp_path, monkeypatch):
    path = images.write_render_exr(tmp_path / "keep.exr", _ramp())
    before = path.read_bytes()

    class FailingOutput:
        def __init__(self, real):
            self.real = real

        def open(self, *args):
            return self.real.open(*args)

        def write_image(self, pixels):
            return False

        def geterror(self):
            return "disk full"

        def close(self):
            return self.real.close()

    real_create = oiio.ImageOutput.create
    monkeypatch.setattr(images.oiio.ImageOutput, "create", lambda name: FailingOutput(real_create(name)))
    with pytest.raises(InputError, match=r"keep.exr: cannot write EXR \(disk full\)"):
        images.write_render_exr(path, _ramp() * 2.0)
    assert path.read_bytes() == before
    assert _no_temporaries(tmp_path) == []
