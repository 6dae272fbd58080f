"""The renderer's two passes (subedit.render): shading points, irradiance with visibility and
Fresnel, and the scattering sum, on the ``cpu`` device."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdShade
from subedit import analytic, profile, render, scene
from subedit.material import SubEditMaterial, texel_st

MPU = 0.01  # scene units are centimetres: exercises the scene-unit -> mm conversion


def _stage() -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, MPU)
    UsdGeom.SetStageUpAxis(stage, "Z")
    return stage


def _distant(stage, path, intensity: float, rotate_x: float = 0.0):
    light = UsdLux.DistantLight.Define(stage, path)
    light.CreateIntensityAttr(intensity)
    light.CreateNormalizeAttr(True)
    if rotate_x:
        light.AddRotateXOp().Set(rotate_x)
    return light


def _homogeneous(c: float, alpha: float, log_shape: np.ndarray, **kw) -> SubEditMaterial:
    s = profile.normalize_shape(np.exp(log_shape))
    n = len(s) - 1
    return SubEditMaterial(albedo=np.full((1, 1, 3), c), range=np.full((1, 1, 3), alpha),
                           shape=np.broadcast_to(s, (1, 1, 3, n + 1)), max_radius=max(alpha, 1.0),
                           pixel_pitch=1.0, **kw)


def _gaussian(c=0.8, alpha=2.0, n=32, **kw):
    u = profile.shape_knots(n)
    return _homogeneous(c, alpha, -((math.sqrt(-2 * math.log(profile.RANGE_EPS)) * u) ** 2) / 2, **kw)


def _dipole(**kw):
    c, alpha, s = profile.log_profile_to_params(analytic.dipole_log_profile(1.0, 0.1, 12.0, 48), 12.0)
    return SubEditMaterial(albedo=np.full((1, 1, 3), c), range=np.full((1, 1, 3), alpha),
                           shape=np.broadcast_to(s, (1, 1, 3, 49)), max_radius=12.0, pixel_pitch=1.0, **kw)


# --------------------------------------------------------------------------- shading points
def test_shading_points_areas_materials_and_mesh():
    stage = _stage()
    scene.define_grid_mesh(stage, "/A", 2.0, 5)
    scene.define_grid_mesh(stage, "/B", 1.0, 3, z=1.0)
    sc = scene.load_scene(stage, require_camera=False)
    pts = render.shading_points(sc)
    assert len(pts) == 25 + 9 and pts.triangles.shape == (2 * (16 + 4), 3)
    assert pts.material_paths == [None] and np.all(pts.material == 0)
    np.testing.assert_allclose(pts.area[:25].sum(), 4.0, rtol=1e-6)
    np.testing.assert_allclose(pts.area[25:].sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(pts.area[12], 0.25, rtol=1e-6)  # interior vertex: h^2
    np.testing.assert_allclose(pts.normal, np.tile([0, 0, 1], (34, 1)), atol=1e-6)
    assert pts.triangles.max() == 33 and pts.triangles[-1].min() >= 25
    assert pts.mesh("cpu") is pts.mesh("cpu")


# --------------------------------------------------------------------------- irradiance
def test_irradiance_distant_point_fresnel_and_visibility():
    stage = _stage()
    scene.define_grid_mesh(stage, "/Plane", 4.0, 9, x0=-2.0, y0=-2.0)
    scene.define_grid_mesh(stage, "/Blocker", 2.0, 2, z=1.0, x0=-2.5, y0=-2.5)  # covers x, y < -0.5
    _distant(stage, "/Sun", 3.0)
    sc = scene.load_scene(stage, require_camera=False)
    pts = render.shading_points(sc)
    plane = slice(0, 81)
    e = render.irradiance(pts, sc.lights, "cpu")[plane]
    p = pts.position[plane]
    shadow = (p[:, 0] < -0.5 - 1e-3) & (p[:, 1] < -0.5 - 1e-3)
    lit = (p[:, 0] > -0.5 + 1e-3) | (p[:, 1] > -0.5 + 1e-3)
    assert shadow.sum() == 9 and np.all(e[shadow] == 0.0)
    np.testing.assert_allclose(e[lit], 3.0, rtol=1e-6)

    # A point light and an oblique sun on an unblocked plane, against Light.irradiance_at, with Fresnel.
    stage = _stage()
    scene.define_grid_mesh(stage, "/Plane", 4.0, 9, x0=-2.0, y0=-2.0)
    _distant(stage, "/Sun", 2.0, rotate_x=50.0)
    sphere = UsdLux.SphereLight.Define(stage, "/Bulb")
    sphere.CreateRadiusAttr(0.0)
    sphere.CreateIntensityAttr(5.0)
    sphere.AddTranslateOp().Set(Gf.Vec3d(1.0, 0.5, 2.0))
    sc = scene.load_scene(stage, require_camera=False)
    pts = render.shading_points(sc)
    ref = sum(lt.irradiance_at(pts.position, pts.normal) for lt in sc.lights)
    np.testing.assert_allclose(render.irradiance(pts, sc.lights, "cpu"), ref, rtol=1e-5)
    eta = 1.5
    mat = _gaussian(ior=eta)
    e = render.irradiance(pts, sc.lights, "cpu", materials=[mat])

    def ft(cos):
        sin_t = np.sqrt(1 - cos**2) / eta
        cos_t = np.sqrt(1 - sin_t**2)
        rs = (cos - eta * cos_t) / (cos + eta * cos_t)
        rp = (eta * cos - cos_t) / (eta * cos + cos_t)
        return 1 - 0.5 * (rs**2 + rp**2)

    expected = np.zeros_like(ref)
    for lt in sc.lights:
        unocc = lt.irradiance_at(pts.position, pts.normal)
        if lt.kind == "distant":
            cos = np.full(len(pts), -lt.direction[2])
        else:
            d = lt.position - pts.position
            cos = d[:, 2] / np.linalg.norm(d, axis=1)
        expected += unocc * (ft(cos) / ft(1.0))[:, None]
    np.testing.assert_allclose(e, expected, rtol=1e-5)
    assert np.all(e < ref + 1e-7) and np.any(e < 0.99 * ref)


# --------------------------------------------------------------------------- profiles
def test_kernel_profile_matches_eval_params_profile(small_material):
    mat = small_material.with_arrays()
    mat.scale = 1.5
    rng = np.random.default_rng(4)
    x = rng.integers(0, mat.width, 12)
    y = rng.integers(0, mat.height, 12)
    st = texel_st(x, y, mat.width, mat.height).astype(np.float32)
    # Off-centre st inside the texel still picks it (nearest texel).
    st += (rng.random((12, 2)) - 0.5).astype(np.float32) * 0.9 / [mat.width, mat.height]
    pts = render.ShadingPoints(position=np.zeros((12, 3), np.float32), normal=np.zeros((12, 3), np.float32),
                               st=st, area=np.ones(12, np.float32), material=np.zeros(12, np.int32),
                               material_paths=["/M"], triangles=np.zeros((0, 3), np.int32), size=1.0,
                               mean_edge=1.0)
    alpha = mat.range[y, x].max(axis=1) * mat.scale
    r = rng.random(12) * alpha * 1.05  # some beyond the range
    r[0] = 0.0
    got = render.sample_profiles(pts, [mat], r, "cpu")
    ref = profile.eval_params_profile(mat.albedo[y, x], mat.range[y, x], mat.shape[y, x],
                                      (r / mat.scale)[:, None]) / mat.scale**2
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=1e-7 * ref.max())
    assert np.any(ref == 0.0) and np.any(ref > 0.0)


# --------------------------------------------------------------------------- scattering
@pytest.fixture(scope="module")
def plane():
    """A 4 x 4 cm (40 x 40 mm) plane at 0.5 mm spacing (81 x 81 = 6561 points), lit from straight above."""
    stage = _stage()
    scene.define_grid_mesh(stage, "/Plane", 4.0, 81)
    _distant(stage, "/Sun", 2.5)
    sc = scene.load_scene(stage, require_camera=False)
    pts = render.shading_points(sc)
    return sc, pts, render.irradiance(pts, sc.lights, "cpu")


@pytest.mark.parametrize("make", [_gaussian, lambda: _gaussian(scale=2.0), _dipole],
                         ids=["gaussian-2mm", "gaussian-2mm-scale2", "dipole-9mm"])
def test_flat_plane_radiance_is_albedo_times_irradiance_over_pi(plane, make):
    """B = C E / pi within 2 % away from the edges. On a regular grid the vertex areas are h^2
    and sum_j P(|x_j - x_o|) h^2 is a lattice quadrature of 2 pi int P(r) r dr = C; its error
    comes from the profile's curvature (and the log-linear knots' kinks) at the grid spacing
    h = 0.5 mm, a few 1e-3 at most for these profiles (numerically: gaussian 0.1 %, dipole
    0.14 %), plus float32 rounding of a few thousand terms."""
    sc, pts, e = plane
    mat = make()
    np.testing.assert_allclose(e, 2.5, rtol=1e-6)
    b = render.scatter(pts, e, [mat], "cpu", sc.meters_per_unit)
    reach = float(mat.range.max()) * mat.scale / (sc.meters_per_unit * 1000)
    p = pts.position
    inner = np.all((p[:, :2] > reach + 0.01) & (p[:, :2] < 4.0 - reach - 0.01), axis=1)
    assert inner.sum() > 100
    expected = mat.albedo[0, 0] * 2.5 / math.pi
    np.testing.assert_allclose(b[inner], np.broadcast_to(expected, b[inner].shape), rtol=0.02)
    edge = ~np.all((p[:, :2] > 0.01) & (p[:, :2] < 3.99), axis=1)
    assert np.all(b[edge] < 0.9 * expected)  # energy leaves past the border


def test_transport_is_symmetric(small_material):
    """Light a, observe b == light b, observe a, summed over a heterogeneous material:
    sum_{o in b} A_o B_o[E = 1_a] = 1/pi sum_{o in b, j in a} A_o A_j sqrt(P_j P_o)."""
    stage = _stage()
    scene.define_grid_mesh(stage, "/Plane", 1.2, 25)  # 12 mm, 0.5 mm spacing; the demo wax's ranges are several mm
    pts = render.shading_points(scene.load_scene(stage, require_camera=False))
    x = pts.position[:, 0]
    a = (x < 0.5).astype(np.float32)
    b = (x > 0.7).astype(np.float32)
    ones = np.ones((1, 3), np.float32)
    ba = render.scatter(pts, a[:, None] * ones, [small_material], "cpu", MPU)
    ab = render.scatter(pts, b[:, None] * ones, [small_material], "cpu", MPU)
    t_ab = (ba * (b * pts.area)[:, None]).sum(axis=0, dtype=np.float64)
    t_ba = (ab * (a * pts.area)[:, None]).sum(axis=0, dtype=np.float64)
    assert np.all(t_ab > 0)
    np.testing.assert_allclose(t_ab, t_ba, rtol=1e-5)


def test_tessellation_warning():
    stage = _stage()
    scene.define_grid_mesh(stage, "/Plane", 4.0, 21)  # 2 mm edges
    sc = scene.load_scene(stage, require_camera=False)
    pts = render.shading_points(sc)
    msgs = render.tessellation_warnings(pts, [_gaussian(alpha=2.0)], MPU)
    assert "too coarse" in msgs[0] and "0.1 scene units" in msgs[0] and "too peaked" in msgs[1]
    assert render.tessellation_warnings(pts, [_gaussian(alpha=5.0)], MPU) == []
    # Edges at a quarter of the range pass the edge rule, but an exponential profile (mean free
    # path alpha / 9.2) is far too peaked for them; a Gaussian of the same range is fine.
    pts = render.shading_points(scene.load_scene(_fine_stage(), require_camera=False))
    assert render.tessellation_warnings(pts, [_gaussian(alpha=2.0)], MPU) == []
    exp = _homogeneous(0.8, 2.0, math.log(profile.RANGE_EPS) * profile.shape_knots(32))
    (msg,) = render.tessellation_warnings(pts, [exp], MPU)
    assert "too peaked" in msg and render.lattice_error(exp, 0.5) > 0.3
    assert render.lattice_error(_gaussian(alpha=2.0), 0.5) < 0.002


def _fine_stage():
    stage = _stage()
    scene.define_grid_mesh(stage, "/Plane", 1.0, 21)  # 0.5 mm spacing
    return stage


def test_two_materials_render_as_each_alone(small_material):
    """Texture offsets of a second material: two separate planes with their own materials give
    what each gives alone."""
    stage = _stage()
    scene.define_grid_mesh(stage, "/A", 1.0, 21, x0=0.0)
    scene.define_grid_mesh(stage, "/B", 1.0, 21, x0=5.0)
    for path, mat in (("/A", "/Mat/Gauss"), ("/B", "/Mat/Wax")):
        UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(path)).Bind(UsdShade.Material.Define(stage, mat))
    sc = scene.load_scene(stage, require_camera=False)
    pts = render.shading_points(sc)
    assert pts.material_paths == ["/Mat/Gauss", "/Mat/Wax"]
    e = np.random.default_rng(1).random((len(pts), 3)).astype(np.float32)
    both = render.scatter(pts, e, [_gaussian(alpha=1.5), small_material], "cpu", MPU)
    alone = [render.scatter(pts, e, [m, m], "cpu", MPU) for m in (_gaussian(alpha=1.5), small_material)]
    np.testing.assert_allclose(both[:441], alone[0][:441], rtol=1e-6)
    np.testing.assert_allclose(both[441:], alone[1][441:], rtol=1e-6)
