"""Captures: the documented format read from hand-written files, validation errors, the writer's
atomicity, image planning, streaming ingest, and the in-model generator's round trip and noise."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import threading
import tracemalloc
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from subedit import capture
from subedit.capture.ingest import map_images
from subedit.errors import InputError
from subedit.io import textures
from subedit.model import analytic, profile, stencil

# --------------------------------------------------------------------------- helpers


def wax(width: int, height: int, max_radius: float = 2.0, pixel_pitch: float = 0.5, seed: int = 1):
    """A veined-wax material from dipole profiles at a small size."""
    weight = analytic.marble_pattern(height, width, seed=seed)
    return analytic.blended_material(weight, analytic.YELLOW_WAX, analytic.BLUE_WAX,
                                     max_radius=max_radius, pixel_pitch=pixel_pitch, segments=8)


@pytest.fixture(scope="module")
def small_wax():
    """9 x 7 texels at 0.5 mm, rs = 2 mm: K = 49 offsets, beams 9 pixels apart."""
    return wax(9, 7)


@pytest.fixture(scope="module")
def generated(tmp_path_factory, small_wax):
    """The noise-free capture of ``small_wax`` with every pixel a beam, and its ingest."""
    folder = tmp_path_factory.mktemp("generated") / "cap"
    manifest = capture.generate_capture(small_wax, folder)
    return folder, manifest, capture.ingest(folder)


def write_oiio(path: Path, pixels: np.ndarray, names: list[str]) -> None:
    """Write an EXR with OpenImageIO directly (not the library's writer), channels as named."""
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], oiio.FLOAT)
    spec.channelnames = tuple(names)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(np.ascontiguousarray(pixels, dtype=np.float32))
    out.close()


def offset_index(offsets: np.ndarray, d: tuple[int, int]) -> int:
    return int(np.flatnonzero((offsets == d).all(axis=1))[0])


# --------------------------------------------------------------------------- a capture written by hand

# A 6 x 5 sample at 1 mm with rs = 1 mm: the stencil is the centre and its 4 neighbours, and
# beams of one image must be more than 2 pixels apart.
W, H = 6, 5
HAND_IMAGES = [[[1, 1], [4, 1]], [[1, 1], [4, 3]], [[0, 4]]]
SATURATION = 50.0
BGR = ["B", "G", "R"]


def hand_value(j: int, x: int, y: int, c: int) -> float:
    """Distinct values per image, pixel and channel (c = 0, 1, 2 for R, G, B)."""
    return 10.0 + j + 0.1 * x + 0.01 * y + 2.0 * c


def hand_dark() -> np.ndarray:
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([0.5 + 0.01 * x, 0.6 + 0.01 * y, 0.7 + 0.0 * x], axis=-1)


def hand_images() -> list[np.ndarray]:
    """RGB images with special values planted at exit pixels (x, y, channel)."""
    images = []
    for j in range(len(HAND_IMAGES)):
        y, x = np.mgrid[0:H, 0:W]
        images.append(np.stack([hand_value(j, x, y, c) for c in range(3)], axis=-1))
    dark = hand_dark()
    images[1][0, 1, 1] = np.nan            # (1, 0) G of beam (1, 1): rescued by image 0
    images[1][1, 2, 0] = 60.0              # (2, 1) R of beam (1, 1): saturated, rescued by image 0
    images[0][1, 0, 2] = dark[1, 0, 2]     # (0, 1) B of beam (1, 1): 0 after dark, rescued by image 1
    images[0][2, 1, 0] = np.inf            # (1, 2) R of beam (1, 1): non-finite here ...
    images[1][2, 1, 0] = 0.1               # ... and below the dark frame there: non_finite wins
    images[0][1, 5, 1] = 55.0              # (5, 1) G of beam (4, 1): saturated, no repeat
    images[0][0, 4, 0] = -3.0              # (4, 0) R of beam (4, 1): negative, no repeat
    images[1][4, 4, 2] = np.nan            # (4, 4) B of beam (4, 3): non-finite, no repeat
    return images


def write_hand_capture(folder: Path, **overrides) -> Path:
    """A capture following only docs/capture-format.md: json.dump plus OpenImageIO, channels stored B, G, R."""
    folder.mkdir(parents=True)
    rgb = hand_images()
    for j, pixels in enumerate(rgb):
        write_oiio(folder / f"img{j}.exr", pixels[..., ::-1], BGR)
    dark = hand_dark()
    write_oiio(folder / "dark.exr", dark[..., [1, 0, 2]], ["G", "R", "B"])
    manifest = {"format": "subedit-capture", "version": 1, "width": W, "height": H,
                "pixel_pitch_mm": 1.0, "max_radius_mm": 1.0, "channels": ["R", "G", "B"],
                "dark_frame": "dark.exr", "saturation": SATURATION, "notes": {"rig": "hand"},
                "images": [{"file": f"img{j}.exr", "beams": beams} for j, beams in enumerate(HAND_IMAGES)]}
    manifest.update(overrides)
    with open(folder / "manifest.json", "w") as f:
        json.dump(manifest, f)
    return folder


def reference_ingest(images: list[np.ndarray], dark: np.ndarray, offsets: np.ndarray):
    """Straight loops over the documented semantics, to compare the vectorised ingest against."""
    return reference_ingest_images(images, HAND_IMAGES, dark, offsets, SATURATION, W, H)


def reference_ingest_images(images: list[np.ndarray], beam_lists, dark: np.ndarray, offsets: np.ndarray,
                            saturation: float, width: int, height: int):
    """:func:`reference_ingest` for any images, beams (one list per image), saturation and size."""
    k_count = len(offsets)
    sums = np.zeros((width * height, k_count, 3))
    counts = np.zeros((width * height, k_count, 3), dtype=int)
    reasons = {}
    for j, beams in enumerate(beam_lists):
        for bx, by in beams:
            for k, (dx, dy) in enumerate(offsets):
                px, py = bx + dx, by + dy
                if not (0 <= px < width and 0 <= py < height):
                    continue
                for c in range(3):
                    raw = images[j][py, px, c]
                    value = raw - dark[py, px, c]
                    code = 3 if not np.isfinite(value) else 2 if raw >= saturation else 1 if value <= 0 else 0
                    if code == 0:
                        sums[by * width + bx, k, c] += value
                        counts[by * width + bx, k, c] += 1
                    else:
                        key = (by * width + bx, k, c)
                        reasons[key] = max(reasons.get(key, 0), code)
    return sums, counts, reasons


def test_hand_written_capture_ingests_to_the_documented_values(tmp_path):
    folder = write_hand_capture(tmp_path / "hand")
    tensor = capture.ingest(folder)
    offsets = tensor.offsets
    assert len(offsets) == 5 and tensor.rd.shape == (W * H, 5, 3) and tensor.rd.dtype == np.float32
    images, dark = hand_images(), hand_dark()
    sums, counts, _ = reference_ingest(images, dark, offsets)
    valid = counts > 0
    assert np.array_equal(tensor.valid, valid)
    # float32 storage of values near 10: a few ulp (1e-6) after dark subtraction and averaging.
    expected = np.where(valid, sums / np.maximum(counts, 1), 0.0)
    np.testing.assert_allclose(tensor.rd, expected, rtol=0, atol=4e-6)

    # Literal spot checks, independent of the reference loop.
    row = 1 * W + 1
    centre = offset_index(offsets, (0, 0))
    mean_centre_g = ((hand_value(0, 1, 1, 1) - dark[1, 1, 1]) + (hand_value(1, 1, 1, 1) - dark[1, 1, 1])) / 2
    assert tensor.rd[row, centre, 1] == pytest.approx(mean_centre_g, abs=2e-6)         # repeats averaged
    up = offset_index(offsets, (0, -1))
    assert tensor.rd[row, up, 1] == pytest.approx(hand_value(0, 1, 0, 1) - dark[0, 1, 1], abs=2e-6)  # NaN skipped
    left = offset_index(offsets, (-1, 0))
    assert tensor.rd[row, left, 2] == pytest.approx(hand_value(1, 0, 1, 2) - dark[1, 0, 2], abs=2e-6)
    assert not tensor.valid[row, offset_index(offsets, (0, 1)), 0]

    assert tensor.captured.sum() == 4 and tensor.captured[[7, 10, 22, 24]].all()
    assert tensor.invalid_counts == {"outside": 6, "non_finite": 2, "non_positive": 1, "saturated": 1,
                                     "not_captured": 26 * 5 * 3}
    assert sum(tensor.invalid_counts.values()) == (~tensor.valid).sum()
    assert not tensor.rd[~tensor.valid].any()


def test_hand_written_manifest_keeps_unknown_keys_and_accepts_the_manifest_path(tmp_path):
    folder = write_hand_capture(tmp_path / "hand")
    manifest = capture.read_manifest(folder / "manifest.json")
    assert manifest.folder == folder and manifest.extra == {"notes": {"rig": "hand"}}
    assert manifest.saturation == SATURATION and manifest.dark_frame == "dark.exr"
    assert [im.beams.tolist() for im in manifest.images] == HAND_IMAGES


def test_optional_keys_default_to_null(tmp_path):
    folder = write_hand_capture(tmp_path / "hand")
    data = json.loads((folder / "manifest.json").read_text())
    del data["dark_frame"], data["saturation"]
    (folder / "manifest.json").write_text(json.dumps(data))
    tensor = capture.ingest(folder)
    raw = hand_images()[0]
    assert tensor.rd[1 * W + 4, offset_index(tensor.offsets, (1, 0)), 1] == np.float32(raw[1, 5, 1])  # 55 kept
    assert tensor.invalid_counts["saturated"] == 0


# --------------------------------------------------------------------------- validation errors


def edit_manifest(folder: Path, change) -> Path:
    path = folder / "manifest.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    return path


def setter(key, value):
    def change(data):
        data[key] = value
    return change


def deleter(key):
    def change(data):
        del data[key]
    return change


def beams_of_first(beams):
    def change(data):
        data["images"][0]["beams"] = beams
    return change


MANIFEST_ERRORS = [
    (setter("format", "other-capture"), "not a capture manifest"),
    (setter("version", 2), "unknown capture version 2"),
    (setter("version", "1"), "unknown capture version"),
    (deleter("width"), "missing key.*width"),
    (deleter("images"), "missing key.*images"),
    (setter("pixel_pitch_mm", 0), "pixel_pitch_mm must be a positive"),
    (setter("max_radius_mm", -1.0), "max_radius_mm must be a positive"),
    (setter("width", 0), "width must be a positive integer"),
    (setter("height", 4.5), "height must be a positive integer"),
    (setter("width", "6"), "width must be a positive integer"),
    (setter("channels", ["B", "G", "R"]), "channels must be"),
    (setter("channels", ["R", "G"]), "channels must be"),
    (setter("saturation", "high"), "saturation must be"),
    (setter("max_radius_mm", 10 ** 400), "max_radius_mm must be a positive"),
    (setter("images", []), "images must be a non-empty list"),
    (beams_of_first([[6, 0]]), r"beam \(6, 0\) is off the 6 x 5 sample"),
    (beams_of_first([[1, -1]]), r"beam \(1, -1\) is off"),
    (beams_of_first([[1.5, 1]]), "integer pixel coordinates"),
    (beams_of_first([[1, 1], [2, 2]]), r"images\[0\].*1.414 mm apart, not more than 2 max_radius_mm = 2 mm"),
    (beams_of_first([[1, 1], [3, 1]]), "2 mm apart, not more than"),  # exactly 2 rs is too close
    (beams_of_first([]), "no beams"),
    (setter("dark_frame", "../dark.exr"), "relative path inside"),
]


@pytest.mark.parametrize("change, message", MANIFEST_ERRORS)
def test_manifest_errors_name_the_manifest(tmp_path, change, message):
    folder = write_hand_capture(tmp_path / "hand")
    path = edit_manifest(folder, change)
    with pytest.raises(InputError, match=message) as info:
        capture.read_manifest(folder)
    assert str(info.value).startswith(f"{path}: ")


def test_missing_folder_and_manifest_and_bad_json(tmp_path):
    with pytest.raises(InputError, match="capture folder not found") as info:
        capture.ingest(tmp_path / "nowhere")
    assert str(info.value).startswith(str(tmp_path / "nowhere"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="capture manifest not found") as info:
        capture.read_manifest(tmp_path / "empty")
    assert str(info.value).startswith(str(tmp_path / "empty" / "manifest.json"))
    folder = write_hand_capture(tmp_path / "hand")
    (folder / "manifest.json").write_text('{"format": "subedit-capture", ')
    with pytest.raises(InputError, match="not valid JSON") as info:
        capture.read_manifest(folder)
    assert str(info.value).startswith(str(folder / "manifest.json"))
    (folder / "manifest.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="top level is a JSON list"):
        capture.read_manifest(folder)


def test_missing_image_and_dark_frame_name_the_file(tmp_path):
    folder = write_hand_capture(tmp_path / "a")
    (folder / "img1.exr").unlink()
    with pytest.raises(InputError, match="capture image not found") as info:
        capture.read_manifest(folder)
    assert str(info.value).startswith(str(folder / "img1.exr"))
    folder = write_hand_capture(tmp_path / "b")
    (folder / "dark.exr").unlink()
    with pytest.raises(InputError, match="dark frame not found") as info:
        capture.ingest(folder)
    assert str(info.value).startswith(str(folder / "dark.exr"))


def corrupt(path: Path) -> None:
    path.write_bytes(b"v/1\x01 this is not an EXR at all" * 10)


def wrong_size(path: Path) -> None:
    write_oiio(path, np.ones((H, W + 1, 3)), ["R", "G", "B"])


def missing_blue(path: Path) -> None:
    write_oiio(path, np.ones((H, W, 3)), ["R", "G", "A"])


@pytest.mark.parametrize("name", ["img1.exr", "dark.exr"])
@pytest.mark.parametrize("damage, message", [(corrupt, "cannot read image"),
                                             (wrong_size, "image is 7 x 5 pixels, the manifest says 6 x 5"),
                                             (missing_blue, r"missing channel\(s\) B")])
def test_ingest_errors_name_the_image(tmp_path, name, damage, message):
    folder = write_hand_capture(tmp_path / "hand")
    damage(folder / name)
    calls = []
    with pytest.raises(InputError, match=message) as info:
        capture.ingest(folder, progress=lambda done, total: calls.append(done))
    assert str(info.value).startswith(str(folder / name))
    # The dark frame is checked before any image is read; image 1 fails after image 0.
    assert calls == ([] if name == "dark.exr" else [1])


# --------------------------------------------------------------------------- stencil and planning


def test_stencil_offsets_order_symmetry_and_mirror():
    offsets = stencil.stencil_offsets(2.0, 0.5)
    assert offsets.dtype == np.int32 and len(offsets) == 49    # Gauss circle count N(4) = 49
    assert offsets[0].tolist() == [0, 0]
    r2 = (offsets.astype(int) ** 2).sum(axis=1)
    assert np.all(np.diff(r2) >= 0) and r2.max() == 16        # sorted by radius, (4, 0) is on the circle
    ties = np.lexsort((offsets[:, 0], offsets[:, 1], r2))
    assert np.array_equal(ties, np.arange(len(offsets)))       # then by dy, then dx
    mirror = stencil.mirror_index(offsets)
    assert np.array_equal(offsets[mirror], -offsets) and np.array_equal(mirror[mirror], np.arange(49))
    radii = stencil.stencil_radii(offsets, 2.0, 0.5)
    assert radii.max() == 2.0 and np.allclose(radii, np.sqrt(r2) * 0.5)
    assert len(stencil.stencil_offsets(4.9, 0.25)) == 1201     # the jade-sized benchmark stencil
    with pytest.raises(ValueError, match="not symmetric"):
        stencil.mirror_index(offsets[1:-1:2])


def test_distances_on_the_circle_survive_rounding():
    # 3 x 0.1 mm is 0.30000000000000004 in floating point, but the offset lies on the circle.
    assert [3, 0] in stencil.stencil_offsets(0.3, 0.1).tolist()
    assert capture.image_spacing(0.3, 0.1) == 7                 # 6 x 0.1 mm = 2 rs exactly: too close
    assert capture.image_spacing(2.0, 0.5) == 9 and capture.image_spacing(4.9, 0.25) == 40


def assert_partition(images, beams, rs, h):
    together = np.concatenate(images)
    assert sorted(map(tuple, together.tolist())) == sorted(map(tuple, np.asarray(beams).tolist()))
    for image in images:
        d2 = ((image[:, None, :].astype(float) - image[None, :, :]) ** 2).sum(-1)
        np.fill_diagonal(d2, np.inf)
        assert np.sqrt(d2.min()) * h > 2 * rs                    # strictly more than 2 rs apart


def test_plan_images_all_uses_s_squared_images_and_respects_the_rule():
    beams = capture.beam_pattern(20, 20, "all")
    images = capture.plan_images(beams, 2.0, 0.5)
    assert len(images) == 9 * 9
    assert_partition(images, beams, 2.0, 0.5)
    assert images[0].tolist() == [[0, 0], [9, 0], [18, 0], [0, 9], [9, 9], [18, 9], [0, 18], [9, 18], [18, 18]]
    assert [im.tolist() for im in capture.plan_images(beams[::-1], 2.0, 0.5)] == [im.tolist() for im in images]


@pytest.mark.parametrize("spec, count", [("stride:3", 9), ("stride:9", 1), ("stride:5", 4), ("center", 1)])
def test_plan_images_follows_the_beam_lattice(spec, count):
    beams = capture.beam_pattern(31, 23, spec)
    images = capture.plan_images(beams, 2.0, 0.5)
    assert len(images) == count
    assert_partition(images, beams, 2.0, 0.5)


def test_plan_images_puts_repeats_and_scattered_beams_in_separate_images():
    rng = np.random.default_rng(4)
    beams = np.concatenate([rng.integers(0, 30, size=(60, 2)), [[5, 5], [5, 5], [5, 5]]])
    images = capture.plan_images(beams, 1.5, 0.5)
    assert_partition(images, beams, 1.5, 0.5)
    assert sum(([5, 5] in im.tolist()) for im in images) == 3 + int((beams[:60] == [5, 5]).all(1).sum())


def test_beam_patterns():
    assert capture.beam_pattern(3, 2, "all").tolist() == [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1]]
    assert capture.beam_pattern(9, 7, "center").tolist() == [[4, 3]]
    assert capture.beam_pattern(10, 8, "center").tolist() == [[5, 4]]
    stride = capture.beam_pattern(11, 10, "stride:4")
    assert sorted(set(stride[:, 0].tolist())) == [1, 5, 9]       # margins 1 and 1
    assert sorted(set(stride[:, 1].tolist())) == [0, 4, 8]       # margins 0 and 1
    for bad in ("every", "stride:0", "stride:-2", "stride:x"):
        with pytest.raises(InputError, match="beam pattern"):
            capture.beam_pattern(5, 5, bad)


# --------------------------------------------------------------------------- writer


def test_writer_round_trips_manifest_and_extra_keys(tmp_path):
    rng = np.random.default_rng(0)
    dark = rng.random((H, W, 3))
    images = [(np.array(b), rng.random((H, W, 3)) + 1.0) for b in HAND_IMAGES]
    manifest = capture.write_capture(tmp_path / "cap", {"width": W, "height": H, "pixel_pitch_mm": 1.0,
                                                        "max_radius_mm": 1.0, "dark_frame": dark, "saturation": 9.0,
                                                        "extra": {"simulator": {"seed": 3}}}, images)
    back = capture.read_manifest(tmp_path / "cap")
    assert back.to_json() == manifest.to_json()
    assert back.extra == {"simulator": {"seed": 3}} and back.dark_frame == "dark.exr"
    assert [im.file for im in back.images] == ["beams_0000.exr", "beams_0001.exr", "beams_0002.exr"]
    pixels, names, spec = textures.read_exr(tmp_path / "cap" / "beams_0001.exr")
    assert names == ["R", "G", "B"] and spec.format == "float" and spec.getattribute("compression") == "zip"
    assert np.array_equal(pixels, images[1][1].astype(np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap"]
    assert manifest.folder == back.folder == tmp_path / "cap"
    with pytest.raises(dataclasses.FrozenInstanceError):
        back.folder = None  # manifests and tensors are values: a changed one is a dataclasses.replace copy
    with pytest.raises(dataclasses.FrozenInstanceError):
        capture.ingest(back).valid = None


def test_writer_rejects_bad_beams_and_images(tmp_path):
    with capture.CaptureWriter(tmp_path / "cap", W, H, 1.0, 1.0) as writer:
        with pytest.raises(InputError, match=r"beams_0000.exr: beams \(1, 1\) and \(3, 1\) are 2 mm apart"):
            writer.add_image([[1, 1], [3, 1]], np.ones((H, W, 3)))
        with pytest.raises(InputError, match="off the 6 x 5 sample"):
            writer.add_image([[6, 1]], np.ones((H, W, 3)))
        with pytest.raises(InputError, match=r"shape \(5, 6\)"):
            writer.add_image([[1, 1]], np.ones((H, W)))
        writer.add_image([[1, 1]], np.ones((H, W, 3)))
    assert len(capture.read_manifest(tmp_path / "cap").images) == 1
    with pytest.raises(RuntimeError, match="already committed"):
        writer.add_image([[2, 2]], np.ones((H, W, 3)))
    with pytest.raises(InputError, match="format's own"):
        capture.CaptureWriter(tmp_path / "x", W, H, 1.0, 1.0, extra={"width": 3})
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("years of work")
    with pytest.raises(InputError, match="is not a capture"):
        capture.CaptureWriter(tmp_path / "precious", W, H, 1.0, 1.0)
    with pytest.raises(InputError, match="no images"):
        with capture.CaptureWriter(tmp_path / "empty", W, H, 1.0, 1.0):
            pass
    assert not (tmp_path / "empty").exists()


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_writer_exception_leaves_previous_capture_intact(tmp_path):
    target = tmp_path / "cap"
    capture.write_capture(target, {"width": W, "height": H, "pixel_pitch_mm": 1.0, "max_radius_mm": 1.0},
                          [([[1, 1]], np.full((H, W, 3), 2.0))])
    before = folder_bytes(target)
    with pytest.raises(RuntimeError, match="rig crashed"):
        with capture.CaptureWriter(target, W, H, 1.0, 1.0) as writer:
            writer.add_image([[2, 2]], np.full((H, W, 3), 5.0))
            writer.add_image([[3, 3]], np.full((H, W, 3), 5.0))
            raise RuntimeError("rig crashed")
    assert folder_bytes(target) == before
    assert [p.name for p in tmp_path.iterdir()] == ["cap"]       # no temporary or set-aside folder
    # A clean exit replaces it, and the old one is gone.
    with capture.CaptureWriter(target, W, H, 1.0, 1.0) as writer:
        writer.add_image([[2, 2]], np.full((H, W, 3), 5.0))
    assert capture.read_manifest(target).images[0].beams.tolist() == [[2, 2]]
    assert [p.name for p in tmp_path.iterdir()] == ["cap"]


# --------------------------------------------------------------------------- generator


def test_generated_capture_ingests_to_the_exact_stencil(generated, small_wax):
    folder, manifest, tensor = generated
    exact = capture.exact_stencil(small_wax)
    assert len(manifest.images) == 63                            # 9 x 7 pixels, s = 9: one beam an image
    # Both round the same float64 Rd once to float32, and windows of one image never overlap,
    # so the file holds exactly that float32: equality, not just closeness.
    assert np.array_equal(tensor.rd, exact.rd) and np.array_equal(tensor.valid, exact.valid)
    assert tensor.invalid_counts == exact.invalid_counts
    assert tensor.invalid_counts["outside"] == (~tensor.valid).sum() and tensor.captured.all()
    assert manifest.extra["simulator"]["generator"] == "subedit.capture.generate_capture"
    assert capture.read_manifest(folder).extra == manifest.extra


def test_exact_stencil_is_symmetric(small_wax):
    tensor = capture.exact_stencil(small_wax)
    xy = tensor.point_xy()
    mirror = stencil.mirror_index(tensor.offsets)
    exit_xy = xy[:, None, :] + tensor.offsets[None, :, :]
    inside = ((exit_xy >= 0) & (exit_xy < [tensor.width, tensor.height])).all(-1)
    i, k = np.nonzero(inside)
    j = exit_xy[i, k, 1] * tensor.width + exit_xy[i, k, 0]
    assert np.array_equal(tensor.rd[i, k], tensor.rd[j, mirror[k]])   # exact: the log sum commutes
    assert np.array_equal(tensor.valid, np.broadcast_to(inside[..., None], tensor.valid.shape))


def test_material_window_matches_the_profile_formula(small_wax):
    beams = np.array([[4, 3], [0, 0]])
    window = capture.material_bssrdf_window(small_wax, beams)
    offsets = stencil.stencil_offsets(2.0, 0.5)
    phat = small_wax.log_profiles()
    k = offset_index(offsets, (1, 2))
    r = math.hypot(1, 2) * 0.5
    expected = profile.bssrdf(phat[3, 4], phat[5, 5], r, 2.0)   # beam (4, 3), exit (5, 5)
    np.testing.assert_allclose(window[0, k], expected, rtol=1e-12)
    assert not window[1, offset_index(offsets, (-1, 0))].any()   # exit (-1, 0) is off the sample


def test_image_energy_is_the_sum_of_its_windows(generated):
    folder, manifest, tensor = generated
    h2 = tensor.pixel_pitch_mm ** 2
    for image in manifest.images[::7]:
        pixels = capture.read_capture_image(folder / image.file, tensor.width, tensor.height)
        rows = image.beams[:, 1] * tensor.width + image.beams[:, 0]
        # The same float32 numbers summed in another order: float64 sums agree to 1e-12.
        np.testing.assert_allclose(pixels.sum(axis=(0, 1), dtype=np.float64) * h2,
                                   tensor.rd[rows].sum(axis=(0, 1), dtype=np.float64) * h2, rtol=1e-12)


def test_window_energy_is_the_albedo_for_a_homogeneous_material():
    # 41 x 41 texels at 0.1 mm, rs = 2 mm: one beam in the middle, its whole window on the sample.
    material = analytic.blended_material(np.zeros((41, 41)), analytic.YELLOW_WAX, analytic.BLUE_WAX,
                                         max_radius=2.0, pixel_pitch=0.1, segments=8)
    window = capture.material_bssrdf_window(material, [[20, 20]])
    # sum Rd h^2 over the lattice disc is a 2D midpoint rule for C = 2 pi int_0^rs P r dr: its
    # error, measured at 0.4 % for h = 0.2 mm and 4e-5 for h = 0.1 mm, is bounded here by 1e-3.
    np.testing.assert_allclose(window.sum(axis=1)[0] * 0.01, material.albedo[20, 20], rtol=1e-3)


def test_shot_noise_has_poisson_statistics():
    h, photons = 0.5, 400.0
    scale = photons * h * h
    clean = np.full((50, 50, 3), 0.8)                            # lambda = 80 photons a pixel
    noise = capture.NoiseModel(photons=photons)
    samples = np.concatenate([noise.apply(clean, h, np.random.default_rng(seed)).ravel() for seed in range(10)])
    n, lam = len(samples), 0.8 * scale
    var = 0.8 / scale                                             # Var(count) / scale^2 = lambda / scale^2
    assert abs(samples.mean() - 0.8) < 4 * math.sqrt(var / n)
    var_se = math.sqrt((lam + 2 * lam * lam) / n) / scale ** 2   # (mu4 - sigma^4) / n for Poisson counts
    assert abs(samples.var(ddof=1) - var) < 4 * var_se
    assert np.allclose(samples * scale, np.round(samples * scale))  # whole photon counts
    # A dim pixel (lambda = 0.5) is Poisson, not Gaussian: P(0 photons) = e^-0.5.
    dim = noise.apply(np.full((100, 100, 3), 0.5 / scale), h, np.random.default_rng(99))
    p0 = math.exp(-0.5)
    assert abs((dim == 0).mean() - p0) < 4 * math.sqrt(p0 * (1 - p0) / dim.size)


def test_read_and_lognormal_noise_statistics():
    clean = np.full((100, 100, 3), 2.0)
    rng = np.random.default_rng(5)
    read = capture.NoiseModel(read_noise=0.05).apply(clean, 0.5, rng) - clean
    n = read.size
    assert abs(read.mean()) < 4 * 0.05 / math.sqrt(n) and abs(read.std() / 0.05 - 1) < 4 / math.sqrt(2 * n)
    logs = np.log(capture.NoiseModel(lognormal_sigma=0.1).apply(clean, 0.5, rng) / clean)
    assert abs(logs.mean()) < 4 * 0.1 / math.sqrt(n) and abs(logs.std() / 0.1 - 1) < 4 / math.sqrt(2 * n)
    with pytest.raises(InputError, match="photons"):
        capture.NoiseModel(photons=0)


def image_pixels(folder: Path) -> dict[str, bytes]:
    """Pixel bytes of every image (EXR headers carry a write time, so files differ by their stamp)."""
    return {p.name: textures.read_exr(p)[0].tobytes() for p in sorted(folder.glob("*.exr"))}


def test_generator_is_deterministic_and_noise_is_flagged(tmp_path, small_wax):
    noise = capture.NoiseModel(photons=2000.0, read_noise=0.002, lognormal_sigma=0.05)
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        capture.generate_capture(small_wax, tmp_path / name, beams="stride:2", noise=noise, seed=seed)
    a, b, c = (image_pixels(tmp_path / n) for n in "abc")
    assert a == b and (tmp_path / "a/manifest.json").read_bytes() == (tmp_path / "b/manifest.json").read_bytes()
    assert a.keys() == c.keys() and all(a[k] != c[k] for k in a)
    tensor = capture.ingest(tmp_path / "a")
    # Read noise drives the dimmest rim samples to <= 0; ingest flags rather than logs them.
    assert tensor.invalid_counts["non_positive"] > 0 and (tensor.rd[tensor.valid] > 0).all()
    assert tensor.captured.sum() == 5 * 4
    # The beams' own pixels (d = 0) are noisy but the same signal: within 5 sigma of the model,
    # sigma^2 = Rd / (photons h^2) + (sigma_ln Rd)^2 + read^2 summed in quadrature.
    rows = tensor.captured
    measured, truth = tensor.rd[rows, 0], capture.exact_stencil(small_wax).rd[rows, 0].astype(np.float64)
    sigma = np.sqrt(truth / (2000.0 * 0.25) + (0.05 * truth) ** 2 + 0.002 ** 2)
    assert np.all(np.abs(measured - truth) < 5 * sigma) and not np.array_equal(measured, truth)


def test_generator_accepts_an_explicit_beam_list(tmp_path, small_wax):
    manifest = capture.generate_capture(small_wax, tmp_path / "cap", beams=np.array([[1, 1], [7, 5], [1, 1]]))
    tensor = capture.ingest(tmp_path / "cap")
    assert len(manifest.images) == 3 and tensor.captured.sum() == 2   # 3.6 mm apart: too close to share
    exact = capture.exact_stencil(small_wax)
    for i in (1 * 9 + 1, 5 * 9 + 7):
        assert np.array_equal(tensor.rd[i], exact.rd[i])         # a repeat of equal values averages to itself


# --------------------------------------------------------------------------- export


def test_crop_keeps_the_inner_windows(tmp_path, generated):
    folder, _, tensor = generated
    crop = capture.crop_capture(folder, tmp_path / "crop", 2, 1, 8, 6)
    assert (crop.width, crop.height) == (6, 5) and crop.extra["exports"] == [{"op": "crop", "box": [2, 1, 8, 6]}]
    cropped = capture.ingest(tmp_path / "crop")
    assert cropped.captured.all()
    for i, (x, y) in enumerate(cropped.point_xy()):
        source_row = (y + 1) * tensor.width + (x + 2)
        inside = cropped.valid[i]
        assert np.array_equal(cropped.rd[i][inside], tensor.rd[source_row][inside])
    exits = cropped.point_xy()[:, None, :] + cropped.offsets
    outside = ~((exits >= 0) & (exits < [6, 5])).all(-1)
    assert cropped.invalid_counts["outside"] == outside.sum() * 3
    with pytest.raises(InputError, match="crop box"):
        capture.crop_capture(folder, tmp_path / "bad", 0, 0, 10, 3)


def test_downsample_keeps_units_and_the_2rs_rule(tmp_path):
    material = wax(20, 14, max_radius=1.0, pixel_pitch=0.25)
    source = capture.generate_capture(material, tmp_path / "fine", beams="stride:3")
    coarse = capture.downsample_capture(tmp_path / "fine", tmp_path / "coarse", 2)
    assert (coarse.width, coarse.height, coarse.pixel_pitch_mm) == (10, 7, 0.5)
    assert coarse.max_radius_mm == 1.0 and coarse.extra["simulator"] == source.extra["simulator"]
    kept = 0
    for image in coarse.images:
        assert not len(capture.conflicting_pairs(image.beams, 1.0, 0.5))
        kept += len(image.beams)
    assert 0 < kept < len(source.all_beams())                    # some beams collide once coarse
    # Each coarse image is the box filter of the next source image with surviving beams.
    expected = []
    for image in source.images:
        beams = image.beams // 2
        beams = beams[capture.isolated_beams(beams, 1.0, 0.5)]
        if len(beams):
            expected.append((beams, image.file))
    assert [im.beams.tolist() for im in coarse.images] == [b.tolist() for b, _ in expected]
    for image, (_, name) in zip(coarse.images, expected, strict=True):
        fine = capture.read_capture_image(tmp_path / "fine" / name, 20, 14)
        small = capture.read_capture_image(tmp_path / "coarse" / image.file, 10, 7)
        assert np.array_equal(small, capture.box_filter(fine, 2))
        # The average keeps 1/mm^2, so the energy sum(image) h^2 is unchanged (float32 sums: 1e-6).
        assert small.sum(dtype=np.float64) * 0.25 == pytest.approx(fine.sum(dtype=np.float64) * 0.0625, rel=1e-6)
    blocks = capture.box_filter(np.array([[[1.0], [3.0]], [[5.0], [99.0]]]), 2, saturation=90.0)
    assert blocks.tolist() == [[[90.0]]]                         # a clipped block stays clipped


# --------------------------------------------------------------------------- streaming


def test_ingest_streams_with_progress_and_bounded_memory(tmp_path):
    material = wax(40, 40, max_radius=2.5, pixel_pitch=0.5)     # K = 81, 121 images
    manifest = capture.generate_capture(material, tmp_path / "cap")
    calls = []
    tracemalloc.start()
    try:
        tensor = capture.ingest(tmp_path / "cap", progress=lambda done, total: calls.append((done, total)))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    total = len(manifest.images)
    assert total == 121 and calls == [(j + 1, total) for j in range(total)]
    assert tensor.num_offsets == 81 and tensor.nbytes >= tensor.rd.nbytes + tensor.valid.nbytes
    image_bytes = 40 * 40 * 3 * 4
    # The float32 sums and one byte of count per entry are the tensor; the count becomes the mask
    # in place. Everything else is per image (its pixels, reason codes and a (beams, K, 3) gather).
    assert peak <= 1.5 * tensor.nbytes + 4 * image_bytes, (peak, tensor.nbytes)
    assert tensor.valid.base is not None                         # a view of the counts, not a copy


def serial_ingest(folder, monkeypatch) -> stencil.StencilTensor:
    """Ingest reading and adding one image at a time in this thread (batches of one image)."""
    ingest_module = sys.modules["subedit.capture.ingest"]  # the package's name ``ingest`` is the function
    with monkeypatch.context() as patch:
        patch.setattr(ingest_module, "MIN_CHUNK_ENTRIES", 1)
        patch.setattr(ingest_module, "MAX_CHUNK_ENTRIES", 1)
        return capture.ingest(folder, threads=1)


def test_parallel_batched_ingest_equals_serial_reading(tmp_path, monkeypatch):
    # Shot noise (zeros), a dark frame, a saturation level and pixels that are beams in several
    # images: every path of the accumulation (fresh rows, repeats, reasons) is taken.
    material = wax(24, 20, max_radius=2.0, pixel_pitch=0.5)
    dense = capture.beam_pattern(24, 20, "stride:2")
    beams = np.concatenate([dense, dense[::3]])
    capture.generate_capture(material, tmp_path / "cap", beams=beams, noise=capture.NoiseModel(photons=40), seed=3)
    manifest_path = tmp_path / "cap" / capture.MANIFEST_FILE
    data = json.loads(manifest_path.read_text())
    first = capture.read_capture_image(tmp_path / "cap" / data["images"][0]["file"], 24, 20)
    dark = np.full((20, 24, 3), 0.002, np.float32)
    textures.write_rgb(tmp_path / "cap" / "dark.exr", dark)
    data["dark_frame"], data["saturation"] = "dark.exr", float(np.quantile(first[first > 0], 0.99))
    manifest_path.write_text(json.dumps(data))

    reference = serial_ingest(tmp_path / "cap", monkeypatch)
    assert reference.invalid_counts["saturated"] > 0 and reference.invalid_counts["non_positive"] > 0
    repeats = np.bincount(capture.read_manifest(tmp_path / "cap").all_beams() @ [1, 24], minlength=480)
    assert repeats.max() == 2 and (repeats == 1).any()
    for threads in (1, 3):
        tensor = capture.ingest(tmp_path / "cap", threads=threads)
        # The same additions in the same order per entry: equal bit for bit, not just within rounding.
        assert np.array_equal(tensor.rd, reference.rd) and np.array_equal(tensor.valid, reference.valid)
        assert np.array_equal(tensor.zero, reference.zero) and tensor.invalid_counts == reference.invalid_counts
    # ... and equal to the documented per-sample loop (float32 averaging: a few ulp).
    images = [capture.read_capture_image(tmp_path / "cap" / im["file"], 24, 20) for im in data["images"]]
    sums, counts, _ = reference_ingest_images(images, [np.array(im["beams"]) for im in data["images"]], dark,
                                              reference.offsets, data["saturation"], 24, 20)
    np.testing.assert_allclose(reference.rd, np.where(counts > 0, sums / np.maximum(counts, 1), 0.0), rtol=2e-6,
                               atol=1e-9)
    assert np.array_equal(reference.valid, counts > 0)


# --------------------------------------------------------------------------- the direct store (no repeats)


def accumulated_ingest(folder: Path) -> stencil.StencilTensor:
    """The capture through the accumulating path that repeated beams take (``_ingest_repeats``), one thread.

    Its entries are the encoded samples' (``encode_samples``), added into zeroed sums and finished
    in a final pass: the reference the direct store must equal bit for bit.
    """
    ingest_module = sys.modules["subedit.capture.ingest"]  # the package's name ``ingest`` is the function
    manifest = capture.read_manifest(folder)
    offsets = stencil.stencil_offsets(manifest.max_radius_mm, manifest.pixel_pitch_mm)
    rd = np.zeros((manifest.num_points, len(offsets), 3), np.float32)
    counts, zero = np.zeros(rd.shape, np.uint8), np.zeros(rd.shape, bool)
    tallies = ingest_module._ingest_repeats(manifest, offsets, (rd, counts, zero), 1, None,
                                            capture.read_dark_frame(manifest))
    captured = np.bincount(manifest.all_beams() @ [1, manifest.width], minlength=manifest.num_points) > 0
    return stencil.StencilTensor(width=manifest.width, height=manifest.height, pixel_pitch_mm=manifest.pixel_pitch_mm,
                                 max_radius_mm=manifest.max_radius_mm, offsets=offsets,
                                 radii_mm=stencil.stencil_radii(offsets, manifest.max_radius_mm,
                                                                manifest.pixel_pitch_mm),
                                 rd=rd, valid=ingest_module._counts_to_mask(counts), captured=captured,
                                 invalid_counts=ingest_module.tally_invalid(tallies, captured, len(offsets)),
                                 zero=zero)


def planted_capture(folder: Path, dark: bool, saturation: bool) -> tuple[list[np.ndarray], np.ndarray, dict]:
    """A 24 x 20 capture, every second pixel a beam once (the rest not captured), shot noise (zeros), planted
    values (NaN, inf, -0, a value equal to the dark frame, a negative one) and an optional dark frame and
    saturation level; its images, dark frame and manifest."""
    capture.generate_capture(wax(24, 20), folder, beams=capture.beam_pattern(24, 20, "stride:2"),
                             noise=capture.NoiseModel(photons=40), seed=5)
    data = json.loads((folder / capture.MANIFEST_FILE).read_text())
    images = [capture.read_capture_image(folder / im["file"], 24, 20) for im in data["images"]]
    dark_pixels = np.full((20, 24, 3), 0.002 if dark else 0.0, np.float32)

    def near(j: int, dx: int, dy: int) -> tuple[int, int]:
        """Pixel (row, column) at offset (dx, dy) of image j's middle beam: inside that beam's window."""
        bx, by = data["images"][j]["beams"][len(data["images"][j]["beams"]) // 2]
        return by + dy, bx + dx
    images[0][near(0, 1, 0) + (1,)], images[0][near(0, 0, -2) + (2,)] = np.nan, np.inf  # encoded instead
    images[1][near(1, 0, 1) + (0,)], images[1][near(1, -1, -1) + (2,)] = -0.0, -1.0  # -0 (stored as +0), negative
    images[2][near(2, 2, 0) + (1,)] = dark_pixels[near(2, 2, 0) + (1,)]  # 0 after the dark frame
    if saturation:
        data["saturation"] = float(np.quantile(images[3][images[3] > 0], 0.95))
        if dark:  # saturated and below the dark frame: saturation wins over <= 0
            images[3][near(3, 1, 1) + (0,)] = dark_pixels[near(3, 1, 1) + (0,)] = 2 * data["saturation"]
            images[3][near(3, 1, 1) + (1,)], dark_pixels[near(3, 1, 1) + (1,)] = 2 * data["saturation"], 1e3
    for im, pixels in zip(data["images"], images, strict=True):
        textures.write_rgb(folder / im["file"], pixels)
    if dark:
        textures.write_rgb(folder / "dark.exr", dark_pixels)
        data["dark_frame"] = "dark.exr"
    assert np.signbit(capture.read_capture_image(folder / data["images"][1]["file"], 24, 20)[near(1, 0, 1) + (0,)])
    (folder / capture.MANIFEST_FILE).write_text(json.dumps(data))
    return images, dark_pixels, data


@pytest.mark.parametrize("dark, saturation", [(False, False), (True, False), (False, True), (True, True)])
def test_direct_store_equals_the_accumulating_path_and_the_per_sample_loop(tmp_path, dark, saturation):
    images, dark_pixels, data = planted_capture(tmp_path / "cap", dark, saturation)
    reference = accumulated_ingest(tmp_path / "cap")
    counted = reference.invalid_counts
    assert counted["non_finite"] == 2 and counted["non_positive"] > 0 and counted["not_captured"] > 0
    assert (counted["saturated"] > 0) == saturation
    for threads in (1, 3):
        tensor = capture.ingest(tmp_path / "cap", threads=threads)
        # Bit for bit (uint32 views: +0 and -0 differ), masks and tallies alike.
        assert np.array_equal(tensor.rd.view(np.uint32), reference.rd.view(np.uint32))
        assert np.array_equal(tensor.valid, reference.valid) and np.array_equal(tensor.zero, reference.zero)
        assert tensor.invalid_counts == counted and np.array_equal(tensor.captured, reference.captured)
    assert not np.signbit(tensor.rd).any()
    # ... and the documented per-sample loop: one sample per entry, so its float32 value exactly.
    sums, counts, reasons = reference_ingest_images(images, [np.array(im["beams"]) for im in data["images"]],
                                                    dark_pixels, tensor.offsets, data["saturation"] or np.inf,
                                                    24, 20)
    assert counts.max() == 1 and np.array_equal(tensor.valid, counts > 0)
    assert np.array_equal(tensor.rd, sums.astype(np.float32))
    no_signal = np.zeros(tensor.rd.shape, bool)
    for key, code in reasons.items():
        no_signal[key] = code == 1
    assert np.array_equal(tensor.zero, no_signal)


def test_one_tree_beam_check_finds_the_image_the_per_image_check_refuses():
    # 40 x 40 pixels at 0.5 mm, rs = 1.5 mm: beams must be more than 6 px apart; the lattice is 7 px.
    rng = np.random.default_rng(4)
    lattice = capture.beam_pattern(40, 40, "stride:7")
    found = []
    for _ in range(60):
        images = [lattice[rng.permutation(len(lattice))[:rng.integers(1, 6)]] for _ in range(30)]
        for j in rng.choice(30, size=rng.integers(0, 3), replace=False):
            beams = images[j].copy()
            beams[rng.integers(len(beams))] += rng.integers(-7, 8, 2).astype(np.int32)  # off, too close, or fine
            images[j] = beams
        expected = None
        for j, beams in enumerate(images):
            try:
                capture.check_beams(beams, 40, 40, 1.5, 0.5, f"images[{j}]")
            except InputError:
                expected = j
                break
        assert capture.beams.first_failing_image(images, 40, 40, 1.5, 0.5) == expected
        found.append(expected)
    assert None in found and len({j for j in found if j is not None}) > 5


def test_manifest_files_in_subfolders_and_links(tmp_path):
    folder = write_hand_capture(tmp_path / "hand")
    (folder / "sub").mkdir()
    (folder / "img0.exr").rename(folder / "sub" / "img0.exr")
    (folder / "img2.exr").rename(folder / "real2.exr")
    (folder / "img2.exr").symlink_to("real2.exr")                 # a link inside the folder is fine
    edit_manifest(folder, lambda data: data["images"][0].update(file="./sub//img0.exr"))
    manifest = capture.read_manifest(folder)
    assert manifest.images[0].file == "sub/img0.exr"
    assert np.array_equal(capture.ingest(folder).rd, capture.ingest(write_hand_capture(tmp_path / "plain")).rd)
    (tmp_path / "elsewhere.exr").write_bytes((folder / "img1.exr").read_bytes())
    (folder / "img1.exr").unlink()
    (folder / "img1.exr").symlink_to(tmp_path / "elsewhere.exr")
    with pytest.raises(InputError, match="is a link to a file outside the capture folder") as info:
        capture.read_manifest(folder)
    assert str(info.value).startswith(str(folder / "img1.exr"))


@pytest.mark.parametrize("threads, runs", [(1, 8), (3, 8), (3, 1)])
@pytest.mark.parametrize("damage, message", [(corrupt, "cannot read image"), (Path.unlink, "not found")])
def test_direct_store_names_a_damaged_or_missing_image_in_order(tmp_path, monkeypatch, threads, runs, damage,
                                                                message):
    # Every pixel a beam once (the decoding threads store the rows); image 5 fails after the
    # manifest was read, so the error comes from the decoding thread, for that image, in order: also
    # when it lies inside a run of images one task decodes (one run a thread: images 0-6 the first).
    ingest_module = sys.modules["subedit.capture.ingest"]
    monkeypatch.setattr(ingest_module, "TASKS_PER_THREAD", runs)
    capture.generate_capture(wax(12, 10), tmp_path / "cap")
    manifest = capture.read_manifest(tmp_path / "cap")
    assert len(manifest.images) > 6 and len(manifest.all_beams()) == 12 * 10
    assert runs == 8 or ingest_module.run_length(len(manifest.images), threads) > 6
    bad = tmp_path / "cap" / manifest.images[5].file
    damage(bad)
    calls = []
    with pytest.raises(InputError, match=message) as info:
        capture.ingest(manifest, progress=lambda done, total: calls.append(done), threads=threads)
    assert str(info.value).startswith(str(bad)) and calls == [1, 2, 3, 4, 5]


def test_the_decoding_pool_reads_each_image_on_one_thread_and_restores_openimageio(tmp_path):
    # A pool of readers decodes each image on its own thread (OpenImageIO's and OpenEXR's threads off while
    # it runs); the process-wide attributes come back afterwards: after a full pass, a failure, a reader
    # left half-way, and nested holders (the last to leave restores). One reader (threads=1) keeps them.
    capture.generate_capture(wax(12, 10), tmp_path / "cap")
    manifest = capture.read_manifest(tmp_path / "cap")
    attributes = lambda: (oiio.get_int_attribute("threads"), oiio.get_int_attribute("exr_threads"))  # noqa: E731
    saved = attributes()
    try:
        oiio.attribute("threads", 5)
        oiio.attribute("exr_threads", 3)
        seen = list(map_images(manifest, lambda j, image: attributes(), threads=3))
        assert seen == [(1, -1)] * len(manifest.images) and attributes() == (5, 3)
        assert set(map_images(manifest, lambda j, image: attributes(), threads=1)) == {(5, 3)}
        reader = map_images(manifest, lambda j, image: attributes(), threads=2)
        assert next(reader) == (1, -1) and attributes() == (1, -1)
        with textures.one_thread_per_image():
            reader.close()  # leaves first: the attributes stay with the other holder
            assert attributes() == (1, -1)
        assert attributes() == (5, 3)
        (tmp_path / "cap" / manifest.images[3].file).unlink()
        with pytest.raises(InputError, match="not found"):
            capture.ingest(manifest, threads=3)
        assert attributes() == (5, 3)
    finally:
        oiio.attribute("threads", saved[0])
        oiio.attribute("exr_threads", saved[1])


def test_the_decoding_pool_uses_a_few_threads_by_default_and_any_count_asked_for(tmp_path, monkeypatch):
    # Past a few threads the readers queue for the GIL (ingest_module.DECODING_THREADS): by default the pool
    # takes the cores this process may run on, at most that many; an explicit count is kept as asked.
    capture.generate_capture(wax(12, 10), tmp_path / "cap")
    manifest = capture.read_manifest(tmp_path / "cap")
    ingest_module = sys.modules["subedit.capture.ingest"]  # the package's name ``ingest`` is the function
    assert len(manifest.images) > 6
    for cores, asked, used in ((16, None, ingest_module.DECODING_THREADS), (2, None, 2), (1, None, 1), (16, 6, 6)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, cores=cores: set(range(cores)), raising=False)
        assert ingest_module.decoding_threads(asked) == used
        # The first images of the first `used` runs wait until `used` threads hold one each (FIFO: each blocked
        # thread holds one), so a smaller pool times out; the names show no more threads than that ran.
        start = threading.Barrier(used)
        firsts = set(range(0, len(manifest.images), ingest_module.run_length(len(manifest.images), used))[:used])

        def thread_name(j: int, image, start=start, firsts=firsts) -> str:
            if j in firsts:
                start.wait(timeout=30)
            return threading.current_thread().name

        names = set(map_images(manifest, thread_name, threads=asked, ahead=None))
        assert len(names) == used, (cores, asked, names)


def test_ingest_reads_views_of_the_decoded_pixels_bit_for_bit(tmp_path):
    # The direct store gets each image as a view of its decoded pixels (read_capture_channels): R, G, B
    # as decoded, and with an alpha channel a strided view. Both ingest exactly as the RGB copies do.
    capture.generate_capture(wax(12, 10), tmp_path / "rgb", noise=capture.NoiseModel(photons=40), seed=2)
    manifest = capture.read_manifest(tmp_path / "rgb")
    (tmp_path / "rgba").mkdir()
    (tmp_path / "rgba" / capture.MANIFEST_FILE).write_bytes((tmp_path / "rgb" / capture.MANIFEST_FILE).read_bytes())
    rng = np.random.default_rng(0)
    for image in manifest.images:
        rgb = capture.read_capture_image(tmp_path / "rgb" / image.file, 12, 10)
        view = capture.format.read_capture_channels(tmp_path / "rgb" / image.file, 12, 10)
        assert np.array_equal(view.view(np.uint32), rgb.view(np.uint32)) and view.flags.c_contiguous
        alpha = rng.uniform(-1.0, 1.0, (10, 12, 1))
        write_oiio(tmp_path / "rgba" / image.file, np.concatenate([rgb, alpha], axis=2), ["R", "G", "B", "A"])
    strided = capture.format.read_capture_channels(tmp_path / "rgba" / manifest.images[0].file, 12, 10)
    assert not strided.flags.c_contiguous and strided.shape == (10, 12, 3)
    reference = capture.ingest(tmp_path / "rgb", threads=1)
    assert reference.invalid_counts["non_positive"] > 0
    for threads in (1, 3):
        tensor = capture.ingest(tmp_path / "rgba", threads=threads)
        assert np.array_equal(tensor.rd.view(np.uint32), reference.rd.view(np.uint32))
        assert np.array_equal(tensor.valid, reference.valid) and np.array_equal(tensor.zero, reference.zero)
        assert tensor.invalid_counts == reference.invalid_counts


def test_the_direct_store_in_runs_of_images_equals_one_thread_bit_for_bit(tmp_path, monkeypatch):
    # Every image queued at once goes in runs of consecutive images, one task a run (map_images(ahead=None)):
    # the tensor and tallies are one thread's whatever the runs' length, and the progress comes in order.
    ingest_module = sys.modules["subedit.capture.ingest"]
    capture.generate_capture(wax(12, 10), tmp_path / "cap", noise=capture.NoiseModel(photons=40), seed=4)
    total = len(capture.read_manifest(tmp_path / "cap").images)
    reference = capture.ingest(tmp_path / "cap", threads=1)
    for runs in (1, 2, 8):
        monkeypatch.setattr(ingest_module, "TASKS_PER_THREAD", runs)
        calls = []
        tensor = capture.ingest(tmp_path / "cap", threads=3,
                                progress=lambda done, total, calls=calls: calls.append(done))
        assert ingest_module.run_length(total, 3) == -(-total // (3 * runs))
        assert np.array_equal(tensor.rd.view(np.uint32), reference.rd.view(np.uint32))
        assert np.array_equal(tensor.valid, reference.valid) and np.array_equal(tensor.zero, reference.zero)
        assert tensor.invalid_counts == reference.invalid_counts and calls == list(range(1, total + 1))
