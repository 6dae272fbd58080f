"""Lights as emitters (subedit.render.lights) through the irradiance kernel, against closed forms."""

from __future__ import annotations

import math
import os

import numpy as np
import OpenImageIO as oiio
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux
from subedit.errors import InputError
from subedit.render import lights, passes
from subedit.render.points import ShadingPoints, shading_points
from subedit.testing import scenes
from subedit.usd import scene


def _stage() -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, "Z")
    return stage


def _points(stage: Usd.Stage) -> tuple[scene.Scene, ShadingPoints]:
    sc = scene.load_scene(stage, require_camera=False)
    return sc, shading_points(sc)


def _write_texture(path, pixels: np.ndarray) -> str:
    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(w, h, c, oiio.FLOAT))
    out.write_image(np.ascontiguousarray(pixels, np.float32))
    out.close()
    return str(path)


def _rect_corner_irradiance(a: float, b: float, c: float) -> float:
    """E / L under one corner of an a x b rectangle parallel to the receiver at height c (the
    classical form factor of a parallel rectangle, times pi)."""
    ra, rb = math.hypot(a, c), math.hypot(b, c)
    return 0.5 * (a / ra * math.atan(b / ra) + b / rb * math.atan(a / rb))


def test_rect_light_matches_the_parallel_rectangle_closed_form():
    """A 2 x 1 rect light 1.5 above a small plane, facing down, unnormalised (L = intensity):
    E at the centre = 4 L corner(1, 0.5, 1.5). The emitters are a midpoint rule over the
    rectangle; its error falls as the cell size squared, (cell / height)^2 / 12 ~ 1e-3 at
    16 x 16 cells here (measured 0.07 %), so 0.5 % is a safe bound."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 0.2, 3, x0=-0.1, y0=-0.1)
    rect = UsdLux.RectLight.Define(stage, "/Rect")
    rect.CreateWidthAttr(2.0)
    rect.CreateHeightAttr(1.0)
    rect.CreateIntensityAttr(4.0)
    rect.AddTranslateOp().Set(Gf.Vec3d(0, 0, 1.5))  # faces -Z (down) by default
    sc, pts = _points(stage)
    e = passes.irradiance(pts, lights.emitters(sc.lights, area_samples=256), "cpu")
    expected = 4.0 * 4.0 * _rect_corner_irradiance(1.0, 0.5, 1.5)
    np.testing.assert_allclose(e[4], expected, rtol=5e-3)
    # Seen from behind (the light flipped to face up) it gives nothing.
    rect.AddRotateXOp().Set(180.0)
    sc, pts = _points(stage)
    assert np.all(passes.irradiance(pts, sc.lights, "cpu") == 0.0)


def test_rect_light_texture_lights_its_half(tmp_path):
    """A texture white on its left half (s < 0.5, the light's -X) and black on the right: a plane
    under the left half is brighter than one under the right half, and the total emission is
    half the untextured one."""
    tex = np.zeros((4, 8, 3), np.float32)
    tex[:, :4] = 1.0
    path = _write_texture(tmp_path / "half.exr", tex)
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 0.2, 2, x0=-1.1, y0=-0.1)
    scenes.define_grid_mesh(stage, "/Plane2", 0.2, 2, x0=0.9, y0=-0.1)
    rect = UsdLux.RectLight.Define(stage, "/Rect")
    rect.CreateWidthAttr(4.0)
    rect.CreateHeightAttr(2.0)
    rect.CreateTextureFileAttr(Sdf.AssetPath(path))
    rect.AddTranslateOp().Set(Gf.Vec3d(0, 0, 0.5))
    sc, pts = _points(stage)
    em = lights.emitters(sc.lights, area_samples=64)
    plain = lights.emitters([lights_without_texture(sc.lights[0])], area_samples=64)
    np.testing.assert_allclose(em.emission.sum(axis=0), 0.5 * plain.emission.sum(axis=0), rtol=1e-6)
    e = passes.irradiance(pts, em, "cpu")[:, 0]
    assert e[:4].min() > 5 * e[4:].max()


def lights_without_texture(light: scene.Light) -> scene.Light:
    from dataclasses import replace

    return replace(light, texture=None)


def test_sphere_light_irradiance_is_pi_l_sin2():
    """A sphere of radius R at distance D straight above: E = pi L (R / D)^2 exactly (the sphere's
    solid-angle cosine integral). The Fibonacci emitters are a quadrature of the visible cap
    whose error falls about as 1/count (measured 0.5 %, 0.13 %, 0.02 % at 64, 256, 1024), so
    1 % holds at 256."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 0.02, 2, x0=-0.01, y0=-0.01)
    sphere = UsdLux.SphereLight.Define(stage, "/Ball")
    sphere.CreateRadiusAttr(0.5)
    sphere.CreateIntensityAttr(3.0)
    sphere.AddTranslateOp().Set(Gf.Vec3d(0, 0, 2.0))
    sc, pts = _points(stage)
    errors = []
    for count in (64, 256, 1024):
        e = passes.irradiance(pts, lights.emitters(sc.lights, area_samples=count), "cpu")
        errors.append(abs(float(e[0, 0]) / (math.pi * 3.0 * 0.25**2) - 1.0))
    assert errors[1] < 0.01 and errors[2] < errors[0]


def test_latlong_convention():
    """OpenEXR latlong (UsdLux DomeLight): the top row is +Y, the centre column +Z, a quarter in +X."""
    np.testing.assert_allclose(lights.latlong_direction(0.5, 0.0), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(lights.latlong_direction(0.5, 0.5), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(lights.latlong_direction(0.25, 0.5), [1, 0, 0], atol=1e-12)
    d = lights.fibonacci_sphere(50)
    x, y = lights.latlong_coordinates(d)
    np.testing.assert_allclose(lights.latlong_direction(x, y), d, atol=1e-12)


@pytest.mark.parametrize("count", [128, 512])
def test_constant_dome_gives_pi_l(count):
    """An upward plane under a uniform dome of radiance L receives E = pi L. Fibonacci samples
    of the kinked integrand max(0, n . w) carry an error of order 1/count from the samples
    straddling the horizon (under 0.8 % at 128; measured 0.03 % and 0.005 %), bounded by 1 %."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 0.2, 2)
    UsdLux.DomeLight.Define(stage, "/Dome").CreateIntensityAttr(0.5)
    sc, pts = _points(stage)
    e = passes.irradiance(pts, lights.emitters(sc.lights, dome_samples=count), "cpu")
    np.testing.assert_allclose(e, math.pi * 0.5, rtol=0.01)


def test_dome_texture_orientation_and_rotation(tmp_path):
    """A latlong lit only near longitude pi/2 (+X in the dome frame): a card facing +X is lit, one
    facing -X is dark; rotating the dome 180 degrees about Y swaps them."""
    tex = np.zeros((16, 32, 3), np.float32)
    tex[4:12, 6:10] = 10.0  # x/W in [0.19, 0.31]: longitude around +pi/2
    path = _write_texture(tmp_path / "sky.exr", tex)

    def facing(stage, path_, sign):
        scenes.define_grid_mesh(stage, path_, 0.1, 2)
        xf = UsdGeom.Xformable(stage.GetPrimAtPath(path_))
        xf.AddTranslateOp().Set(Gf.Vec3d(3 * sign, 0, 0))
        xf.AddRotateYOp().Set(90.0 * sign)  # the grid's +Z normal turned to sign * X

    for angle, bright in ((0.0, 0), (180.0, 1)):
        stage = _stage()
        facing(stage, "/PlusX", 1)
        facing(stage, "/MinusX", -1)
        dome = UsdLux.DomeLight.Define(stage, "/Dome")
        dome.CreateTextureFileAttr(Sdf.AssetPath(path))
        if angle:
            dome.AddRotateYOp().Set(angle)
        sc, pts = _points(stage)
        np.testing.assert_allclose(pts.normal[0], [1, 0, 0], atol=1e-6)
        e = passes.irradiance(pts, lights.emitters(sc.lights, dome_samples=512), "cpu")[:, 0]
        plus, minus = e[:4].mean(), e[4:].mean()
        lit, dark = (plus, minus) if bright == 0 else (minus, plus)
        assert lit > 0 and dark < 1e-3 * lit


def test_a_light_texture_is_read_once_while_its_file_is_unchanged(tmp_path, monkeypatch):
    """A turning dome derives its emitters every frame from one read of its texture; rewriting the
    file reads it again; a texture beyond the memory bound, or not a regular file, is refused before
    it is decoded."""
    path = _write_texture(tmp_path / "sky.exr", np.ones((8, 16, 3), np.float32))
    reads = []
    real = lights._read_texture
    monkeypatch.setattr(lights, "_read_texture", lambda *a: reads.append(a) or real(*a))
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 1.0, 2)
    dome = UsdLux.DomeLight.Define(stage, "/Dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(path))
    turn = dome.AddRotateYOp()
    for frame in (1, 2, 3):
        turn.Set(30.0 * frame, frame)
    for frame in (1, 2, 3):
        sc = scene.load_scene(stage, Usd.TimeCode(frame), require_camera=False)
        lights.emitters(sc.lights, dome_samples=64)
    assert len(reads) == 1
    image = lights.read_texture(path, *reads[0][1:])
    assert not image.flags.writeable
    before = os.stat(path).st_mtime_ns
    _write_texture(tmp_path / "sky.exr", np.full((8, 16, 3), 2.0, np.float32))
    os.utime(path, ns=(before + 10**9, before + 10**9))  # a later write, whatever the clock's tick
    assert lights.read_texture(path, *reads[0][1:])[0, 0, 0] == pytest.approx(2.0, rel=1e-6)  # float32 filter
    assert len(reads) == 2
    monkeypatch.setattr(lights.limits, "available_memory", lambda: 1024)
    with pytest.raises(InputError, match="sky.exr: light texture: a 16x8 image needs"):
        lights.read_texture(path, 4, 2)
    os.mkfifo(tmp_path / "pipe.exr")  # would block a reader: refused before it is opened
    with pytest.raises(InputError, match="pipe.exr: cannot read light texture \\(not a regular file\\)"):
        lights.read_texture(str(tmp_path / "pipe.exr"))


def test_dome_texture_formats_other_than_latlong_are_refused(tmp_path):
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 1.0, 2)
    dome = UsdLux.DomeLight.Define(stage, "/Dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(_write_texture(tmp_path / "sky.exr", np.ones((2, 4, 3)))))
    dome.CreateTextureFormatAttr(UsdLux.Tokens.mirroredBall)
    with pytest.raises(InputError, match="/Dome: dome texture format 'mirroredBall' is not supported"):
        scene.load_scene(stage, require_camera=False)


def test_emitters_are_deterministic_and_sized():
    stage = _stage()
    UsdLux.DomeLight.Define(stage, "/Dome")
    UsdLux.RectLight.Define(stage, "/Rect")
    UsdLux.SphereLight.Define(stage, "/Ball")
    UsdLux.DistantLight.Define(stage, "/Sun")
    scenes.define_grid_mesh(stage, "/Plane", 1.0, 2)
    sc = scene.load_scene(stage, require_camera=False)
    a = lights.emitters(sc.lights, dome_samples=32, area_samples=9)
    b = lights.emitters(sc.lights, dome_samples=32, area_samples=9)
    assert len(a) == 32 + 9 + 9 + 1
    for name in ("kind", "where", "normal", "emission"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert lights.environment(sc.lights).image.shape == (1, 2, 3)
    targets = lights.specular_targets(sc.lights)
    assert sorted(targets.kind.tolist()) == [lights.DISC, lights.SPHERE, lights.RECT]
