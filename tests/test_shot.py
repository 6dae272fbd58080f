"""Rendering USD shots (subedit.render.shot): against a capture's measured transport, edit stacks, frames
and bad input, on ``cpu``."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, Vt
from subedit import capture, fit
from subedit.edit import stack
from subedit.errors import InputError
from subedit.model import analytic, stencil
from subedit.render import shot
from subedit.render.points import shading_points
from subedit.simulate import volumes
from subedit.testing import scenes
from subedit.usd import material_io, scene, stage_io

from .conftest import run_subedit, texture_file

# Two wax-like media with ranges of 1-2 mm on a 0.2 mm grid (as tests/test_fit.py).
DENSE_A = volumes.Medium(sigma_s=(3.0, 3.5, 4.0), sigma_a=(0.8, 1.2, 2.0))
DENSE_B = volumes.Medium(sigma_s=(4.0, 3.0, 3.0), sigma_a=(2.0, 1.2, 0.8))
RS, PITCH, SEGMENTS = 2.5, 0.2, 12
W, H = 30, 20
NOISE = 0.05


def texel_quad(stage: Usd.Stage, path: str, width: int, height: int, pitch: float) -> np.ndarray:
    """A flat mesh with one vertex per texel centre (texel (x, y) at (x p, (H - 1 - y) p, 0), its st at
    the texel centre), so shading point i is texel i = y W + x. Returns the points."""
    xs, ys = np.meshgrid(np.arange(width), np.arange(height))
    pts = np.stack([xs.ravel() * pitch, (height - 1 - ys.ravel()) * pitch, np.zeros(xs.size)], axis=1)
    st = np.stack([(xs.ravel() + 0.5) / width, 1 - (ys.ravel() + 0.5) / height], axis=1)
    ii, jj = np.meshgrid(np.arange(width - 1), np.arange(height - 1))
    v = (jj * width + ii).ravel()
    quads = np.stack([v, v + width, v + width + 1, v + 1], axis=1)  # counter-clockwise seen from +Z
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr([4] * len(quads))
    mesh.CreateFaceVertexIndicesAttr(quads.ravel().tolist())
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    pv.Set(Vt.Vec2fArray.FromNumpy(st.astype(np.float32)))
    return pts


def bind(stage: Usd.Stage, mesh: str, material_layer: str, path: str = "/Looks/Mat") -> UsdShade.Material:
    """Reference a material layer at ``path`` (once) and bind it to ``mesh``."""
    mat = UsdShade.Material(stage.GetPrimAtPath(path))
    if not mat:
        mat = UsdShade.Material.Define(stage, path)
        mat.GetPrim().GetReferences().AddReference(material_layer)
    UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(mesh)).Bind(mat)
    return mat


def top_camera(stage: Usd.Stage, centre: tuple[float, float], size: tuple[float, float], height: float = 20.0,
               path: str = "/Cam") -> UsdGeom.Camera:
    """An orthographic camera looking down -Z at ``centre`` covering ``size`` scene units."""
    cam = UsdGeom.Camera.Define(stage, path)
    cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
    cam.AddTranslateOp().Set(Gf.Vec3d(centre[0], centre[1], height))
    cam.CreateHorizontalApertureAttr(size[0] * 10.0)  # tenths of a scene unit
    cam.CreateVerticalApertureAttr(size[1] * 10.0)
    cam.CreateClippingRangeAttr(Gf.Vec2f(1.0, 10.0 * height))
    return cam


def new_stage(path) -> Usd.Stage:
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    return stage


def sun(stage: Usd.Stage, illuminance: float, path: str = "/Sun") -> UsdLux.DistantLight:
    light = UsdLux.DistantLight.Define(stage, path)
    light.CreateIntensityAttr(illuminance)
    light.CreateNormalizeAttr(True)
    return light


# ----------------------------------------------------------------------------- against a capture
def _direct_sum(tensor: stencil.StencilTensor, weight: np.ndarray, power: int = 1) -> np.ndarray:
    """sum_j (Rd_meas(j, o) w_j / pi)^power over the capture's stencil, at every exit pixel o (m, 3)."""
    xy = tensor.point_xy()
    out = np.zeros((tensor.num_points, 3))
    for k, (dx, dy) in enumerate(tensor.offsets):
        ex, ey = xy[:, 0] + dx, xy[:, 1] + dy
        inside = (ex >= 0) & (ex < tensor.width) & (ey >= 0) & (ey < tensor.height)
        term = (np.where(tensor.valid[:, k], tensor.rd[:, k], 0.0) * weight[:, None] / np.pi) ** power
        np.add.at(out, (ey * tensor.width + ex)[inside], term[inside])
    return out


def test_render_matches_the_captures_measured_transport(tmp_path):
    """A 30 x 20 texel quad carrying the material fitted from a noisy capture (5 % log-normal
    noise, every pixel a beam), half of it shadowed by a card high above (out of scattering
    range), seen from above with a pixel on every vertex: the image matches the direct sum
    B_o = 1/pi sum_j Rd_meas(j, o) E_j A_j of the capture itself.

    Compared where the light arrives only by scattering (the shadowed pixels, E_o = 0): there
    both are plain sums over lit neighbours. (A lit pixel's own term differs by design: the
    renderer integrates its profile over the vertex's area, the capture holds one value per
    pixel.) Tolerance per pixel: 3 sigma of the noise in the measured sum (its relative std is
    0.05 sqrt(sum t_j^2) / sum t_j, from the capture's own terms t_j) plus the fit's reported
    average stored-material error (the model's systematic part), where B is at least 1 % of its
    maximum (below that, B is the far tails the range cut-off drops, docs/design.md section 3). The
    energy carried into the shadow, the pattern's signature, is within the average error."""
    truth = analytic.blended_material(analytic.marble_pattern(H, W, seed=2), DENSE_A, DENSE_B, max_radius=RS,
                                      pixel_pitch=PITCH, segments=SEGMENTS)
    capture.generate_capture(truth, tmp_path / "cap", beams="all", noise=capture.NoiseModel(lognormal_sigma=NOISE),
                             seed=3)
    tensor = capture.ingest(tmp_path / "cap")
    # The in-model capture samples Rd at pixel centres with log-normal noise: the paper's centre model
    # and log least squares are its exact forward model and objective (docs/design.md section 2.8).
    result = fit.fit_tensor(tensor, fit.FitOptions(segments=SEGMENTS, forward="centre", weights="uniform"))
    material_io.write_material(result.material, tmp_path / "fitted.usda", "Fitted")

    stage = new_stage(tmp_path / "quad.usda")
    pts = texel_quad(stage, "/Quad", W, H, PITCH)
    bind(stage, "/Quad", "./fitted.usda")
    cut = 12.5 * PITCH
    scenes.define_grid_mesh(stage, "/Card", 20.0, 2, z=50.0, x0=cut - 20.0, y0=-5.0)  # shadows x < cut
    bind(stage, "/Card", "./fitted.usda")
    sun(stage, 2.0)
    nudge = 1e-4 * PITCH  # pixel centres just off the vertices, so every ray meets a triangle inside
    top_camera(stage, ((W - 1) / 2 * PITCH + nudge, (H - 1) / 2 * PITCH + nudge), (W * PITCH, H * PITCH))
    stage.Save()
    frame = next(shot.render_frames(tmp_path / "quad.usda", [None], options=shot.RenderOptions(resolution=(W, H))))
    img = frame.image.rgb

    area = shading_points(scene.load_scene(Usd.Stage.Open(str(tmp_path / "quad.usda")),
                                                  require_camera=False)).area[:W * H]
    weight = np.where(pts[:, 0] > cut, 2.0, 0.0) * area
    direct = _direct_sum(tensor, weight).reshape(H, W, 3)
    noise = NOISE * np.sqrt(_direct_sum(tensor, weight, 2)).reshape(H, W, 3) / np.maximum(direct, 1e-30)
    seen = frame.image.alpha[..., None] > 0  # the last row and column fall off the mesh by the nudge
    shadow = seen & (pts[:, 0] < cut).reshape(H, W, 1)
    use = shadow & (direct >= 0.01 * direct.max())
    assert use.sum() >= 2 * 3 * (H - 1)  # the band within reach of the shadow's edge, every row and channel
    tolerance = 3 * noise + result.error[1]
    assert np.all(np.abs(img / np.where(use, direct, 1) - 1)[use] <= tolerance[use])

    a = area.reshape(H, W, 1)
    carried = (img * a * shadow).sum(axis=(0, 1)) / (direct * a * shadow).sum(axis=(0, 1))
    assert np.all(carried > 0) and np.all(np.abs(carried - 1) <= result.error[1])


# ----------------------------------------------------------------------------- edit stacks
@pytest.fixture
def wax_shot(tmp_path, small_material):
    """A lit, framed plane carrying the small wax material (8 x 6 texels of 0.5 mm over 4 x 3 mm)."""
    material_io.write_material(small_material, tmp_path / "wax.usda", "Wax")
    stage = new_stage(tmp_path / "shot.usda")
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 17)
    bind(stage, "/Plane", "./wax.usda")
    sun(stage, 1.0)
    top_camera(stage, (2.0, 2.0), (4.0, 4.0))
    stage.Save()
    return tmp_path / "shot.usda"


def test_edit_stack_is_baked_for_the_render(wax_shot, small_material):
    """An albedo scale of 0.5 in an edit layer halves the rendered image (scattering is linear in
    the albedo); disabling it restores the original, and the cache notices both."""
    options = shot.RenderOptions(resolution=(16, 16))
    before = next(shot.render_frames(wax_shot, [None], options=options)).image.rgb
    layer_path = wax_shot.parent / "stack.usda"
    Sdf.Layer.CreateNew(str(layer_path)).Save()
    stage = Usd.Stage.Open(str(wax_shot))
    stage.GetRootLayer().subLayerPaths.insert(0, "./stack.usda")
    stage.GetRootLayer().Save()
    stage = Usd.Stage.Open(str(wax_shot))
    layer = stack.edit_layer(stage, layer_path, stage.GetPrimAtPath("/Looks/Mat"))
    op = stack.add_op(stage, layer, stage.GetPrimAtPath("/Looks/Mat"), "adjust",
                      {"subedit:target": "albedo", "subedit:scale": Gf.Vec3f(0.5, 0.5, 0.5)})
    stage_io.save_layer(layer)
    after = next(shot.render_frames(wax_shot, [None], options=options)).image.rgb
    lit = before > 1e-3 * before.max()
    np.testing.assert_allclose(after[lit], 0.5 * before[lit], rtol=1e-4)
    stack.disable_op(stage, layer, str(op))
    stage_io.save_layer(layer)
    again = next(shot.render_frames(wax_shot, [None], options=options)).image.rgb
    np.testing.assert_allclose(again, before, rtol=1e-5, atol=1e-7)


# ----------------------------------------------------------------------------- frames and settings
def test_frames_follow_time_samples_and_settings(wax_shot):
    """An animated light renders per frame; the settings' resolution and camera are used."""
    stage = Usd.Stage.Open(str(wax_shot))
    UsdLux.DistantLight(stage.GetPrimAtPath("/Sun")).GetIntensityAttr().Set(1.0, 101)
    UsdLux.DistantLight(stage.GetPrimAtPath("/Sun")).GetIntensityAttr().Set(3.0, 103)
    top_camera(stage, (2.0, 2.0), (2.0, 2.0), path="/CloseUp")
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(12, 8))
    settings.CreateCameraRel().SetTargets(["/CloseUp"])
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage.GetRootLayer().Save()
    frames = list(shot.render_frames(wax_shot, [101.0, 102.0, 103.0]))
    assert [f.time for f in frames] == [101.0, 102.0, 103.0]
    assert all(f.resolution == (12, 8) and f.image.rgb.shape == (8, 12, 3) for f in frames)
    assert all(f.camera.path == "/CloseUp" for f in frames)
    means = [float(f.image.rgb.mean()) for f in frames]
    np.testing.assert_allclose(means, [means[0], 2 * means[0], 3 * means[0]], rtol=1e-5)
    f = frames[0]
    assert f.shading_points == 17 * 17 and f.pairs > f.shading_points
    assert set(shot.PASSES) <= set(f.seconds) and f.seconds["total"] >= f.seconds["scatter"]
    meta = f.metadata(str(wax_shot))
    assert meta["subedit:camera"] == "/CloseUp" and meta["subedit:frame"] == 101.0
    view = np.array(stage.GetPrimAtPath("/CloseUp") and UsdGeom.Camera(stage.GetPrimAtPath("/CloseUp"))
                    .GetCamera(101).frustum.ComputeViewMatrix()).reshape(4, 4)
    np.testing.assert_allclose(meta["worldToCamera"], view)


# ----------------------------------------------------------------------------- bad input
def _variant(shot_path, out, edit) -> str:
    """Export ``shot_path`` with ``edit(stage)`` applied to ``out``, leaving the shot's layer as it was."""
    stage = Usd.Stage.Open(str(shot_path))
    edit(stage)
    stage.GetRootLayer().Export(str(out))
    stage.GetRootLayer().Reload()
    return out


def test_bad_shots_fail_with_one_clear_message(wax_shot, tmp_path):
    """No camera, a missing texture, a missing stage: each an InputError naming the prim or file.
    An unbound mesh and a material without the SubEdit schema render as ordinary surfaces, with a
    warning that names them and one that nothing scatters (docs/design.md section 5.6)."""
    options = shot.RenderOptions(resolution=(4, 4))

    def render(path):
        return next(shot.render_frames(path, [None], options=options))

    nocam = _variant(wax_shot, tmp_path / "nocam.usda", lambda s: s.GetPrimAtPath("/Cam").SetActive(False))
    with pytest.raises(InputError, match="nocam.usda: the stage has no camera"):
        render(nocam)

    def unbind(stage):
        UsdShade.MaterialBindingAPI(stage.GetPrimAtPath("/Plane")).UnbindAllBindings()

    warnings = render(_variant(wax_shot, tmp_path / "unbound.usda", unbind)).warnings
    assert any("without a material" in w and "/Plane" in w for w in warnings)
    assert any("nothing scatters" in w for w in warnings)

    def plain(stage):
        UsdShade.MaterialBindingAPI(stage.GetPrimAtPath("/Plane")).Bind(UsdShade.Material.Define(stage, "/Looks/Plain"))

    warnings = render(_variant(wax_shot, tmp_path / "plain.usda", plain)).warnings
    assert any(w.startswith("/Looks/Plain has no UsdPreviewSurface surface output") for w in warnings)

    texture_file(wax_shot.parent / "wax.usda", "range").unlink()
    with pytest.raises(InputError, match="Wax_range"):
        render(wax_shot)

    with pytest.raises(InputError, match="missing.usda: stage file not found"):
        render(tmp_path / "missing.usda")


# ----------------------------------------------------------------------------- subedit render
def test_render_command_frames_outputs_and_json(wax_shot, tmp_path):
    """Frame tokens (# and %04d) per frame, an EXR and a PNG from one render, the EXR header, and
    --json records; then the render settings' product names when -o is left out."""
    import json

    import OpenImageIO as oiio

    out = tmp_path / "out"
    result = run_subedit("render", wax_shot, "-o", out / "wax.####.exr", "-o", out / "wax.%04d.png",
                         "--frames", "101:103x2", "--resolution", "8x6", "--json")
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert [f["frame"] for f in record["frames"]] == [101.0, 103.0]
    assert record["exr"] == {"compression": "zip", "half": False}
    first = record["frames"][0]
    assert first["outputs"] == [str(out / "wax.0101.exr"), str(out / "wax.0101.png")]
    assert first["resolution"] == [8, 6] and first["shading_points"] == 17 * 17 and first["pairs"] > 0
    assert set(shot.PASSES) <= set(first["seconds"])
    for f in record["frames"]:  # the stages and the wait for a writer make up the frame; the write ran behind
        seconds = f["seconds"]
        assert seconds["total"] == pytest.approx(sum(v for k, v in seconds.items() if k != "total"), rel=1e-9)
        assert f["write_seconds"] > 0 and len(f["outputs"]) == 2
    assert sorted(p.name for p in out.iterdir()) == ["wax.0101.exr", "wax.0101.png", "wax.0103.exr", "wax.0103.png"]
    spec = oiio.ImageInput.open(str(out / "wax.0103.exr")).spec()
    assert (spec.width, spec.height) == (8, 6) and spec.getattribute("subedit:frame") == 103.0
    assert spec.getattribute("subedit:camera") == "/Cam" and spec.getattribute("oiio:ColorSpace") == "lin_rec709_scene"
    assert spec.getattribute("compression") == "zip"  # the default
    result = run_subedit("render", wax_shot, "-o", out / "piz.exr", "--resolution", "8x6", "--compression", "PIZ")
    assert result.returncode == 0, result.stderr
    piz = oiio.ImageInput.open(str(out / "piz.exr"))
    assert piz.spec().getattribute("compression") == "piz"
    np.testing.assert_array_equal(piz.read_image(oiio.FLOAT), oiio.ImageInput.open(str(out / "wax.0101.exr"))
                                  .read_image(oiio.FLOAT))  # lossless: the static shot, bit for bit

    def products(stage):
        settings = UsdRender.Settings.Define(stage, "/Render/Settings")
        product = UsdRender.Product.Define(stage, "/Render/Beauty")
        product.CreateProductNameAttr(str(tmp_path / "beauty.#.exr"))
        settings.CreateProductsRel().SetTargets([product.GetPath()])
        settings.CreateResolutionAttr(Gf.Vec2i(4, 4))
        stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")

    staged = _variant(wax_shot, wax_shot.parent / "products.usda", products)
    result = run_subedit("render", staged, "--frames", "7")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "beauty.7.exr").is_file() and "frame 7: " in result.stdout


def test_render_command_bad_input_exits_2_with_one_line(wax_shot, tmp_path):
    cases = [
        (["--frames", "1:3"], "has no frame token (# or %04d) but 3 frames were asked for"),
        (["--resolution", "12"], "resolution must be WxH"),
        (["--view", "Nope"], "Nope"),
        (["--camera", "/Nowhere"], "/Nowhere: camera not found on the stage"),
        (["--compression", "zip:12"], "--compression 'zip:12': a zip level is a whole number from 1 to 9"),
        (["--cutoff", "inf"], "--cutoff inf: must lie in (0, 1]"),  # once rendered with a gather grid of infinite cells
        (["--cutoff", "0"], "--cutoff 0: must lie in (0, 1]"),
    ]
    for extra, message in cases:
        result = run_subedit("render", wax_shot, "-o", tmp_path / "x.exr", *extra)
        assert result.returncode == 2 and message in result.stderr, (extra, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1 or "usage:" in result.stderr
    (tmp_path / "file").write_text("not a folder")
    result = run_subedit("render", wax_shot, "-o", tmp_path / "file" / "x.####.exr", "--frames", "1:3",
                         "--resolution", "4x4")  # the first frame's write fails: no frame after it is written
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "x.0001.exr: cannot write rendered frame" in result.stderr and "Traceback" not in result.stderr
    (tmp_path / "y.0002.exr").mkdir()  # frame 2 cannot replace a folder: frame 1 is written and listed
    result = run_subedit("render", wax_shot, "-o", tmp_path / "y.####.exr", "--frames", "1:3", "--resolution", "4x4")
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "y.0002.exr: cannot write rendered frame" in result.stderr and "Traceback" not in result.stderr
    assert (tmp_path / "y.0001.exr").is_file() and f"frame 1: {tmp_path / 'y.0001.exr'}" in result.stdout
    assert (tmp_path / "y.0002.exr").is_dir()
    nocam = _variant(wax_shot, tmp_path / "nocam.usda", lambda s: s.GetPrimAtPath("/Cam").SetActive(False))
    result = run_subedit("render", nocam, "-o", tmp_path / "x.exr")
    assert result.returncode == 2 and result.stderr.strip().endswith("nocam.usda: the stage has no camera")
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.exr").exists()


def test_camera_window_is_conformed_to_the_image(wax_shot):
    """The 4 x 4 mm plane fills the square camera exactly; a 2:1 image under expandAperture (the
    fallback) widens the window, so the plane covers the middle half of the columns and every
    row; cropAperture keeps the width and crops rows, so the plane fills the whole image."""
    def coverage(policy):
        def author(stage):
            settings = UsdRender.Settings.Define(stage, "/Render/Settings")
            settings.CreateResolutionAttr(Gf.Vec2i(32, 16))
            if policy:
                settings.CreateAspectRatioConformPolicyAttr(policy)
            stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")

        staged = _variant(wax_shot, wax_shot.parent / f"conform_{policy}.usda", author)
        alpha = next(shot.render_frames(staged, [None])).image.alpha
        return alpha.mean(axis=0), alpha.mean(axis=1)

    columns, rows = coverage(None)
    np.testing.assert_array_equal(columns, np.r_[np.zeros(8), np.ones(16), np.zeros(8)])
    assert np.all(rows == 0.5)
    columns, rows = coverage("cropAperture")
    assert np.all(columns == 1) and np.all(rows == 1)
