"""BSSRDF hallucination (subedit.edit.hallucinate, ``subedit hallucinate``; docs/design.md section 4.7): a
rendered two-material slab as the photograph, against the materials it was rendered from; the
propagation's shares; the guide image; bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Usd
from subedit import capture, fit
from subedit.edit import hallucinate, selection
from subedit.errors import InputError
from subedit.io import colour, images
from subedit.model import analytic
from subedit.render import shot
from subedit.usd import material_io

from .conftest import run_subedit
from .test_shot import DENSE_A, DENSE_B, PITCH, RS, SEGMENTS, bind, new_stage, sun, texel_quad, top_camera

PHOTO_W, PHOTO_H, BOUNDARY = 64, 8, 32      # A for x < 32, B from 32: 6.4 mm each side, ranges 1-2 mm
SOURCE_W, SOURCE_H = 40, 12                 # the measured sample: A | B at x = 20
SOURCE_A, SOURCE_B = (3, 6), (36, 6)        # texels 17 px (3.4 mm > rs) from the source's boundary
PHOTO_A, PHOTO_B = (16, 4), (48, 4)


def two_materials(width: int, height: int, boundary: int):
    """Medium A left of column ``boundary``, B from it (docs: the paper's Figure 5 synthetic sample)."""
    weight = np.zeros((height, width))
    weight[:, boundary:] = 1.0
    return analytic.blended_material(weight, DENSE_A, DENSE_B, max_radius=RS, pixel_pitch=PITCH, segments=SEGMENTS)


@pytest.fixture(scope="module")
def slab(tmp_path_factory):
    """The photograph (a render of the A | B slab seen from above, a pixel per texel, EXR) and the
    source: the same two media measured side by side and fitted."""
    folder = tmp_path_factory.mktemp("hallucinate")
    material_io.write_material(two_materials(PHOTO_W, PHOTO_H, BOUNDARY), folder / "slab.usda", "Slab")
    stage = new_stage(folder / "photo_shot.usda")
    texel_quad(stage, "/Quad", PHOTO_W, PHOTO_H, PITCH)
    bind(stage, "/Quad", "./slab.usda")
    sun(stage, float(np.pi))  # E = pi: a uniformly lit homogeneous region shows B = C
    # A pixel centre on each vertex, nudged off the triangles' shared edges; the window is a hair
    # smaller than W x H texels so the outermost centres stay on the mesh (not the black background).
    nudge, shrink = 1e-4 * PITCH, 1.0 - 1e-3
    top_camera(stage, ((PHOTO_W - 1) / 2 * PITCH + nudge, (PHOTO_H - 1) / 2 * PITCH + nudge),
               (PHOTO_W * PITCH * shrink, PHOTO_H * PITCH * shrink))
    stage.Save()
    frame = next(shot.render_frames(folder / "photo_shot.usda", [None],
                                    options=shot.RenderOptions(resolution=(PHOTO_W, PHOTO_H))))
    images.write_frame(folder / "photo.exr", frame.image.rgb)
    measured = two_materials(SOURCE_W, SOURCE_H, SOURCE_W // 2)
    fitted = fit.fit_tensor(capture.exact_stencil(measured), fit.FitOptions(segments=SEGMENTS)).material
    material_io.write_material(fitted, folder / "source.usda", "Source")
    return folder, frame.image.rgb, fitted


def test_hallucinated_slab_recovers_both_materials_and_their_boundary(slab):
    """One assignment in each region of the rendered slab, from A's and B's fitted profiles: away from
    the boundary and the slab's ends (beyond rs of both, where the photo's colour is that of a
    region: light scattered in from the other material, or lost beyond the end, darkens it) the
    ranges are within 5 % of the assigned A's and B's, and the range changes where the photo's colour
    does: the steepest Lab change between columns and the midpoint of ln alpha lie within a pixel."""
    folder, photo, fitted = slab
    out = folder / "out" / "hallucinated.usda"
    result = run_subedit("hallucinate", folder / "photo.exr", "-o", out, "--source", folder / "source.usda",
                         "--assign", "{},{}={},{}".format(*PHOTO_A, *SOURCE_A),
                         "--assign", "{},{}={},{}".format(*PHOTO_B, *SOURCE_B), "--json")
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["size"] == [PHOTO_W, PHOTO_H] and record["source_prim"] == "/Source"
    assert record["max_radius"] == RS and record["pixel_pitch"] == pytest.approx(PITCH)

    made_stage = Usd.Stage.Open(str(out))
    made = material_io.read_material(made_stage.GetDefaultPrim())
    np.testing.assert_allclose(made.albedo, np.clip(photo, 0, 1), rtol=1e-6, atol=1e-7)  # EXR tagged linear
    margin = int(np.ceil(RS / PITCH))
    range_a, range_b = fitted.range[SOURCE_A[1], SOURCE_A[0]], fitted.range[SOURCE_B[1], SOURCE_B[0]]
    assert np.all(np.abs(range_a / range_b - 1)[[0, 2]] > 0.4)  # red and blue: clearly different translucencies
    inner = BOUNDARY - 2 * margin
    assert inner >= 4
    np.testing.assert_allclose(made.range[:, margin:BOUNDARY - margin], np.broadcast_to(range_a, (PHOTO_H, inner, 3)),
                               rtol=0.05)
    np.testing.assert_allclose(made.range[:, BOUNDARY + margin:PHOTO_W - margin],
                               np.broadcast_to(range_b, (PHOTO_H, inner, 3)), rtol=0.05)

    lab, _ = hallucinate.lab(photo, colour.resolve_config())
    step = np.linalg.norm(np.diff(lab, axis=1), axis=-1).mean(axis=0)  # (W - 1,): between columns x, x + 1
    photo_edge = int(np.argmax(step)) + 0.5
    t = np.log(made.range / range_a) / np.log(range_b / range_a)  # 0 on A, 1 on B
    profile_t = t[..., [0, 2]].mean(axis=(0, 2))  # green ranges of A and B differ by 7 % only
    crossing = int(np.argmax(profile_t >= 0.5))
    edge = crossing - 1 + (0.5 - profile_t[crossing - 1]) / (profile_t[crossing] - profile_t[crossing - 1]) + 0.5
    assert abs(photo_edge - BOUNDARY + 0.5) <= 1.0  # the photo's colour changes at the materials' boundary
    assert abs(edge - photo_edge) <= 1.0

    check = run_subedit("check", out, "--subedit-only")
    assert check.returncode == 0, check.stdout + check.stderr


def test_shares_sum_to_one_and_one_assignment_copies_its_profile(small_material):
    """Indicator columns propagated together sum to 1 at every pixel (the minimiser maps constants to
    constants), and with one assignment every pixel takes its range and shape exactly."""
    rng = np.random.default_rng(4)
    photo = rng.uniform(0.05, 0.9, (12, 16, 3))
    features = hallucinate.lab(photo)[0].reshape(-1, 3)
    assignments = [hallucinate.Assignment((1, 1), (0, 0)), hallucinate.Assignment((14, 10), (7, 5)),
                   hallucinate.Assignment((8, 2), (3, 3))]
    shares, unlike = hallucinate.assignment_shares(features, 16, 12, assignments,
                                                   selection.default_select_sigma(features), 64.0)
    assert unlike == 0 and shares.shape == (12 * 16, 3)
    np.testing.assert_allclose(shares.sum(axis=1), 1.0, rtol=1e-12)
    assert np.all(shares >= 0)
    one = hallucinate.hallucinate(photo, small_material, [((3, 4), (2, 1))], pixel_pitch=0.25)
    np.testing.assert_allclose(one.material.range, np.broadcast_to(small_material.range[1, 2], (12, 16, 3)),
                               rtol=1e-6)
    np.testing.assert_allclose(one.material.shape, np.broadcast_to(small_material.shape[1, 2], (12, 16, 3, 25)),
                               rtol=1e-5)
    assert one.material.pixel_pitch == 0.25 and one.material.max_radius == small_material.max_radius


def test_the_guide_image_decides_the_propagation(small_material):
    """A uniform photo gives the assignments nothing to tell apart but their distance; a guide split into
    two colours puts the change of profile where the guide's colour changes."""
    photo = np.full((6, 20, 3), 0.5)
    guide = np.full((6, 20, 3), 0.1)
    guide[:, 13:] = (0.8, 0.2, 0.1)
    pair = [((2, 2), (0, 0)), ((18, 2), (7, 5))]
    guided = hallucinate.hallucinate(photo, small_material, pair, guide=guide)
    left, right = small_material.range[0, 0], small_material.range[5, 7]
    np.testing.assert_allclose(guided.material.range[:, :12], np.broadcast_to(left, (6, 12, 3)), rtol=1e-3)
    np.testing.assert_allclose(guided.material.range[:, 14:], np.broadcast_to(right, (6, 6, 3)), rtol=1e-3)
    with pytest.raises(InputError, match="guide is 10x6, the photo 20x6"):
        hallucinate.hallucinate(photo, small_material, pair, guide=guide[:, :10])


def test_photo_values_outside_the_unit_interval_are_clamped_with_a_warning(small_material):
    photo = np.full((4, 4, 3), 0.5)
    photo[0, 0] = (1.5, -0.1, 0.5)
    result = hallucinate.hallucinate(photo, small_material, [((1, 1), (0, 0))])
    assert result.clamped == 2 and result.material.albedo.max() == 1.0 and result.material.albedo.min() == 0.0
    assert any("2 photo values outside [0, 1] were clamped" in w for w in result.warnings)


def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, material_stage, small_material):
    photo = tmp_path / "photo.png"
    images.write_display_image(photo, np.full((10, 12, 3), 0.3, np.float32))
    out = tmp_path / "out" / "h.usda"
    cases = [
        (photo, ["--assign", "12,3=1,1"], "assignment 12,3=1,1: photo pixel (12, 3) is outside the 12x10 photograph"),
        (photo, [], "give at least one --assign"),
        (tmp_path / "broken.jpg", ["--assign", "1,1=1,1"], "broken.jpg: cannot read image"),
        (photo, ["--assign", "1,1=1,1", "-o", material_stage, "--material-name", "Wax"],
         "is an input of this hallucination"),
    ]
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    for image, extra, message in cases:
        result = run_subedit("hallucinate", image, "-o", out, "--source", material_stage, *extra)
        assert result.returncode == 2 and message in result.stderr, (extra, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not out.parent.exists()
    # write_material deletes the older content-addressed versions of the textures it writes: an input that
    # looks like one of them is refused as well as one that is the layer itself
    victim = out.parent / "textures" / "h.usda.Hallucinated_albedo.0123456789ab.exr"
    with pytest.raises(InputError, match="is an input of this hallucination"):
        hallucinate.check_output(out, "Hallucinated", [photo, victim])
    assert hallucinate.check_output(out, "Other", [photo, victim])[0] == out
    photo_rgb = np.full((10, 12, 3), 0.3)
    with pytest.raises(InputError, match=r"assignment 2,3=8,1: source texel \(8, 1\) is outside the 8x6 source"):
        hallucinate.hallucinate(photo_rgb, small_material, [((2, 3), (8, 1))])
    with pytest.raises(InputError, match="at least one assignment"):
        hallucinate.hallucinate(photo_rgb, small_material, [])
    with pytest.raises(InputError, match="pixel pitch must be a positive number"):
        hallucinate.hallucinate(photo_rgb, small_material, [((2, 3), (1, 1))], pixel_pitch=0.0)
    with pytest.raises(InputError, match="photo has 1 non-finite values"):
        hallucinate.hallucinate(np.where(np.arange(3) == 0, np.nan, photo_rgb)[:1, :1], small_material,
                                [((0, 0), (1, 1))])
