"""Per-frame work and camera culling (docs/design.md sections 5.8 and 5.9), on ``cpu`` at tiny sizes.

A render session must give every frame the image a fresh render of that frame gives (reuse is an
optimisation, never a change), its stages must add up to the frame, and culling must leave the
visible pixels as they are, shadows of culled geometry included.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdShade, Vt
from subedit.model import analytic
from subedit.render import passes, shot
from subedit.testing import scenes
from subedit.usd import material_io, scene

SIZE_MM = 40.0   # the plane
COUNT = 41       # vertices per side: 1 mm edges, a quarter of the wax's smallest range


@pytest.fixture(scope="module")
def wax():
    return analytic.demo_material(16, 16)


def close_up_stage(folder, wax, ior: float = 1.0, card: bool = False, animated_points: bool = False) -> str:
    """The plane with the wax under an oblique key light, a full-view camera ``/Cam`` and a close-up
    ``/CloseUp`` of its centre (7 x 7 mm); ``card``: a wax card 30 mm up whose shadow falls on half
    the close-up, far outside its view and scattering reach; ``animated_points``: the plane's points move
    between frames 1 and 3."""
    material_io.write_material(dataclasses.replace(wax, ior=ior), folder / "wax.usda", name="Wax")
    path = folder / "shot.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    points = scenes.define_grid_mesh(stage, "/Plane", SIZE_MM, COUNT, x0=-SIZE_MM / 2, y0=-SIZE_MM / 2)
    if animated_points:
        attr = UsdGeom.Mesh(stage.GetPrimAtPath("/Plane")).GetPointsAttr()
        for frame, lift in ((1, 0.0), (3, 2.0)):
            attr.Set(Vt.Vec3fArray.FromNumpy((points + [0.0, 0.0, lift]).astype(np.float32)), frame)
    material = UsdShade.Material.Define(stage, "/Looks/Wax")
    material.GetPrim().GetReferences().AddReference("./wax.usda")
    meshes = ["/Plane"]
    if card:  # the key travels towards +y and down at 40 degrees: the shadow of y0 lands at y0 + 30 tan 40
        scenes.define_grid_mesh(stage, "/Card", 8.0, 9, z=30.0, x0=0.0, y0=-30.0 * np.tan(np.radians(40)) - 4.0)
        meshes.append("/Card")
    for mesh in meshes:
        UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(mesh)).Bind(material)
    key = UsdLux.DistantLight.Define(stage, "/Key")
    key.CreateIntensityAttr(3.0)
    key.CreateNormalizeAttr(True)
    key.AddRotateXOp().Set(40.0)
    for name, aperture in (("/Cam", 36.0), ("/CloseUp", 4.0)):
        camera = UsdGeom.Camera.Define(stage, name)
        camera.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 64.0))
        camera.CreateFocalLengthAttr(35.0)
        camera.CreateHorizontalApertureAttr(aperture)
        camera.CreateVerticalApertureAttr(aperture)
        camera.CreateClippingRangeAttr(Gf.Vec2f(1.0, 400.0))
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(3)
    stage.GetRootLayer().Save()
    return str(path)


def render(path: str, camera: str, cull: bool, frame: float | None = None, size: int = 16) -> shot.Frame:
    session = shot.RenderSession(path, camera_path=camera,
                                 options=shot.RenderOptions(resolution=(size, size), cull=cull))
    return session.render(frame)


# ----------------------------------------------------------------------------- reuse across frames
def test_session_frames_equal_fresh_renders_and_reuse_static_work(tmp_path):
    """Frames of one session (static plane kept, key light turning, dome texture switching at frame 3)
    are bit for bit the frames that fresh sessions render; the static plane is read once and its
    shading points are the same object every frame."""
    path = scenes.animated_shot(tmp_path, (1, 3), count=12, dome_switch=3, material_size=8)
    options = shot.RenderOptions(resolution=(8, 8))
    session = shot.RenderSession(path, options=options)
    kept = []
    for f in (1.0, 2.0, 3.0):
        frame = session.render(f)
        kept.append(session.scenes._points)
        fresh = shot.RenderSession(path, options=options).render(f)
        np.testing.assert_array_equal(frame.image.rgb, fresh.image.rgb)
    assert session.meshes.misses == 1 and session.meshes.hits == 2
    assert kept[0] is kept[1] is kept[2]


def test_a_light_unchanged_since_the_last_frame_traces_no_ray(tmp_path, monkeypatch):
    """The irradiance of each light is kept while the light and the device scene are unchanged: frame 2
    traces the turning key's one emitter alone, frame 3 the dome too (its texture switched), and each
    frame is still a fresh render's (the test above)."""
    path = scenes.animated_shot(tmp_path, (1, 3), count=12, dome_switch=3, material_size=8)
    traced = []
    real = passes.DeviceScene._run_irradiance

    def spy(self, begin, end, chunks):
        traced[-1].append(end - begin)
        return real(self, begin, end, chunks)

    monkeypatch.setattr(passes.DeviceScene, "_run_irradiance", spy)
    session = shot.RenderSession(path, options=shot.RenderOptions(resolution=(8, 8), dome_samples=32))
    for f in (1.0, 2.0, 3.0):
        traced.append([])
        session.render(f)
    assert [sorted(t) for t in traced] == [[1, 32], [1], [1, 32]]


def test_a_camera_that_holds_still_traces_its_rays_once(tmp_path, wax, monkeypatch):
    """The camera and mirror rays' hits are kept while the camera holds still: frames 1 and 2 trace them
    once, frame 3 (the camera moved) again, and every frame is bit for bit a fresh render's. The hits
    hold every case the shading reads (rays missing the plane, mirror rays reaching the card above it
    or the sky). New materials with the same ``ior`` keep them; another ``ior`` traces them again."""
    path = close_up_stage(tmp_path, wax, ior=1.4, card=True)
    stage = Usd.Stage.Open(path)
    move = UsdGeom.Xformable(stage.GetPrimAtPath("/Cam")).GetOrderedXformOps()[0]
    for f, x in ((1, 0.0), (2, 0.0), (3, 3.0)):
        move.Set(Gf.Vec3d(x, 0.0, 64.0), f)
    stage.GetRootLayer().Save()
    traced = []
    launch = passes.tiling.launch

    def spy(kernel, *args, **kwargs):
        traced[-1] += kernel is passes.kernels.camera_trace_kernel
        return launch(kernel, *args, **kwargs)

    monkeypatch.setattr(passes.tiling, "launch", spy)
    session = shot.RenderSession(path, camera_path="/Cam", options=shot.RenderOptions(resolution=(16, 16)))
    for f in (1.0, 2.0, 3.0):
        traced.append(0)
        frame = session.render(f)
        np.testing.assert_array_equal(frame.image.rgb, render(path, "/Cam", True, f).image.rgb)
        np.testing.assert_array_equal(frame.image.alpha, render(path, "/Cam", True, f).image.alpha)
        traced[-1] -= 2  # the two fresh renders' own traces
    assert traced == [1, 0, 1]
    ds = session.scenes._scene
    hits = ds._hits[1]
    faces, mirrors = hits.face.numpy(), hits.mirror_face.numpy()
    assert (faces == passes.kernels.MISSED).any() and (faces >= 0).any()
    assert (mirrors == passes.kernels.MISSED).any() and (mirrors >= 0).any()
    kept = ds._hits
    ds.set_materials(list(ds._materials))
    assert ds._hits is kept
    ds.set_materials([dataclasses.replace(m, ior=1.3) for m in ds._materials])
    assert ds._hits is None


def test_animated_points_are_read_every_frame(tmp_path, wax):
    """A mesh with time-sampled points is extracted per frame: the session's frame 3 (the plane lifted)
    is a fresh render's, and differs from frame 1's."""
    path = close_up_stage(tmp_path, wax, animated_points=True)
    session = shot.RenderSession(path, camera_path="/Cam", options=shot.RenderOptions(resolution=(8, 8)))
    first, last = session.render(1.0), session.render(3.0)
    assert session.meshes.misses == 2 and session.meshes.hits == 0
    np.testing.assert_array_equal(last.image.rgb, render(path, "/Cam", True, 3.0, 8).image.rgb)
    assert not np.array_equal(first.image.rgb, last.image.rgb)


def test_frame_seconds_add_up_to_the_total(tmp_path):
    """``seconds`` holds every stage of the frame and ``total`` is their sum."""
    path = scenes.animated_shot(tmp_path, (1, 2), count=8, material_size=8)
    session = shot.RenderSession(path, options=shot.RenderOptions(resolution=(4, 4)))
    for f in (1.0, 2.0):
        seconds = session.render(f).seconds
        assert set(seconds) == {*shot.PASSES, "total"}
        assert seconds["total"] == pytest.approx(sum(seconds[k] for k in shot.PASSES), rel=1e-12)


# ----------------------------------------------------------------------------- camera culling
def test_close_up_culls_points_and_keeps_visible_pixels(tmp_path, wax):
    """The close-up scatters at a few percent of the points and gathers irradiance only near them; its
    pixels equal the unculled render's (float rounding: the sums may run in another order), and so
    do the shadows a culled card casts into it. The full view culls nothing."""
    path = close_up_stage(tmp_path, wax, card=True)
    on, off = render(path, "/CloseUp", True), render(path, "/CloseUp", False)
    total = on.culled["points"]
    assert total == COUNT * COUNT + 81
    assert on.culled["scatter"] < 0.1 * total and on.culled["scatter"] < on.culled["irradiance"] < 0.5 * total
    assert off.culled == {"points": total, "irradiance": total, "scatter": total}
    assert (off.image.alpha > 0).all()
    np.testing.assert_allclose(on.image.rgb, off.image.rgb, rtol=1e-5, atol=1e-6 * float(off.image.rgb.max()))
    (tmp_path / "bare").mkdir()
    lit = render(close_up_stage(tmp_path / "bare", wax), "/CloseUp", True)
    shadowed = on.image.rgb.mean(axis=2) < 0.5 * lit.image.rgb.mean(axis=2)
    assert 0.1 < shadowed.mean() < 0.9, "the card's shadow must fall on part of the close-up"
    full = render(path, "/Cam", True)  # the card is outside the full view too, but within scattering reach of it
    assert full.culled["scatter"] == COUNT * COUNT and full.culled["irradiance"] >= full.culled["scatter"]


def test_a_culled_scatter_sums_at_the_visible_points_alone(tmp_path, wax):
    """The culled pass computes B at the visible points alone, gathering from the needed ones: there
    its pair counts are the unculled pass's and B is within float rounding of it (the sums may run in
    another order), elsewhere both are zero. Its table has the visible points' rows and reads back
    the same bits."""
    path = close_up_stage(tmp_path, wax)
    session = shot.RenderSession(path, camera_path="/CloseUp", options=shot.RenderOptions(resolution=(16, 16)))
    frame = session.render(1.0)
    ds = session.scenes._scene
    reach = ds.cutoff * ds.max_range_mm / ds.mm_per_unit
    visible, needed = passes.camera_culling(ds.points, ds.scatters, passes._iors(ds.points, ds._materials),
                                            frame.camera, reach)
    assert 0 < len(visible) < len(needed) < 0.5 * len(ds.points)
    e = ds.irradiance(ds.emitters)  # E on the needed points
    runs = [[a.numpy() for a in ds.scatter(e)] for _ in range(3)]  # direct, storing the table, reading it
    culled = ds.culled
    assert culled.scatter_pass.table is not None and len(culled.scatter_pass.table[0]) == len(visible) + 1
    ds.culled = None
    b_off, pairs_off = (a.numpy() for a in ds.scatter(e))
    ds.culled = culled
    b_on, pairs_on = runs[0]
    shown = np.zeros(len(ds.points), bool)
    shown[visible] = True
    np.testing.assert_array_equal(pairs_on[shown], pairs_off[shown])
    assert not pairs_on[~shown].any() and not b_on[~shown].any()
    np.testing.assert_allclose(b_on[shown], b_off[shown], rtol=1e-5, atol=1e-7 * float(b_off.max()))
    for b, pairs in runs[1:]:
        np.testing.assert_array_equal(b, b_on)
        np.testing.assert_array_equal(pairs, pairs_on)


def test_review_renders_cull_per_material_set(tmp_path, wax):
    """A review renderer culls for each set of materials it renders: a wider-ranged override needs more
    points than the default, each render equals its unculled review render, and the default rendered
    again after the override reuses no irradiance computed for the other set of points."""
    from subedit.review.renders import ReviewRenderer

    path = close_up_stage(tmp_path, wax)
    stage = Usd.Stage.Open(path)
    wide = {"/Looks/Wax": dataclasses.replace(wax, range=wax.range * 2.0)}
    images, needed = {}, {}
    for cull in (True, False):
        renderer = ReviewRenderer(stage, None, "/CloseUp", shot.RenderOptions(resolution=(16, 16), cull=cull))
        for name, overrides in (("default", None), ("wide", wide), ("again", None)):
            renderer._images.clear()  # render every time, as distinct materials would
            images[cull, name] = renderer.render(overrides).image.rgb
            needed[cull, name] = renderer.device_scene.culled.needed if renderer.device_scene.culled else None
    total = COUNT * COUNT
    assert needed[True, "default"] == needed[True, "again"] < needed[True, "wide"] <= total
    assert needed[True, "default"] < 0.5 * total
    assert needed[False, "default"] is None
    for name in ("default", "wide", "again"):
        off = images[False, name]
        np.testing.assert_allclose(images[True, name], off, rtol=1e-5, atol=1e-6 * float(off.max()))
    assert not np.allclose(images[True, "wide"], images[True, "default"])


def test_mirror_rays_turn_culling_off(tmp_path, wax):
    """With ior > 1 a visible surface's mirror rays may read any surface's radiance: nothing is culled."""
    frame = render(close_up_stage(tmp_path, wax, ior=1.4), "/CloseUp", True)
    assert frame.culled["scatter"] == frame.culled["irradiance"] == frame.culled["points"]


def test_view_planes_hold_the_pixel_rays(tmp_path, wax):
    """Points along every corner pixel ray, inside the clipping range, are inside the six planes; points
    just past a side, or nearer than the near plane, are outside."""
    sc = scene.load_scene(Usd.Stage.Open(close_up_stage(tmp_path, wax)), camera_path="/CloseUp")
    normals, offsets = passes.view_planes(sc.camera)
    eye = np.array([0.0, 0.0, 64.0])
    half = 64.0 * 2.0 / 35.0  # the window's half-width on the plane
    corners = np.array([[sx * half, sy * half, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    for t in (0.1, 0.5, 1.0, 5.0):
        inside = (eye + t * (corners - eye)) * (1 - 1e-6) + 1e-6 * eye
        assert np.all(inside @ normals.T + offsets >= -1e-9)
    outside = corners * 1.01
    assert np.all(np.min(outside @ normals.T + offsets, axis=1) < 0)
    assert np.min((eye - [0.0, 0.0, 0.5]) @ normals.T + offsets) < 0  # nearer than the near plane


@pytest.mark.parametrize("columns", [3, 7])
def test_unique_rows_is_numpys_row_unique(columns):
    """The face-varying split's row uniquing (usd.geometry.unique_rows) returns what
    ``np.unique(axis=0)`` does: rows, first occurrences and inverse, ties and signed zeros included;
    seven random columns take its lexsort path (the per-column code would overflow)."""
    from subedit.usd.geometry import unique_rows

    rng = np.random.default_rng(3)
    keys = rng.integers(0, 5, (2000, columns)) * 0.25 if columns == 3 else rng.standard_normal((2000, columns))
    keys[::2] = keys[1::2]
    keys[::5, 1] = -0.0
    expected = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    rows, first, inverse = unique_rows(keys)
    np.testing.assert_array_equal(rows, expected[0])
    np.testing.assert_array_equal(first, expected[1])
    np.testing.assert_array_equal(inverse, expected[2].reshape(-1))
