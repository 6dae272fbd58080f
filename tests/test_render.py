"""The renderer's two passes (subedit.render): shading points, irradiance with visibility and
Fresnel, and the scattering sum, on the ``cpu`` device."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdShade
from subedit.model import analytic, profile
from subedit.model.material import SubEditMaterial, texel_st
from subedit.render import lights, passes, quadrature
from subedit.render.points import ShadingPoints, shading_points
from subedit.testing import probes, scenes
from subedit.usd import scene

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
    scenes.define_grid_mesh(stage, "/A", 2.0, 5)
    scenes.define_grid_mesh(stage, "/B", 1.0, 3, z=1.0)
    sc = scene.load_scene(stage, require_camera=False)
    pts = shading_points(sc)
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
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 9, x0=-2.0, y0=-2.0)
    scenes.define_grid_mesh(stage, "/Blocker", 2.0, 2, z=1.0, x0=-2.5, y0=-2.5)  # covers x, y < -0.5
    _distant(stage, "/Sun", 3.0)
    sc = scene.load_scene(stage, require_camera=False)
    pts = shading_points(sc)
    plane = slice(0, 81)
    e = passes.irradiance(pts, sc.lights, "cpu")[plane]
    p = pts.position[plane]
    shadow = (p[:, 0] < -0.5 - 1e-3) & (p[:, 1] < -0.5 - 1e-3)
    lit = (p[:, 0] > -0.5 + 1e-3) | (p[:, 1] > -0.5 + 1e-3)
    assert shadow.sum() == 9 and np.all(e[shadow] == 0.0)
    np.testing.assert_allclose(e[lit], 3.0, rtol=1e-6)

    # A point light and an oblique sun on an unblocked plane, against Light.irradiance_at, with Fresnel.
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 9, x0=-2.0, y0=-2.0)
    _distant(stage, "/Sun", 2.0, rotate_x=50.0)
    sphere = UsdLux.SphereLight.Define(stage, "/Bulb")
    sphere.CreateRadiusAttr(0.0)
    sphere.CreateIntensityAttr(5.0)
    sphere.AddTranslateOp().Set(Gf.Vec3d(1.0, 0.5, 2.0))
    sc = scene.load_scene(stage, require_camera=False)
    pts = shading_points(sc)
    ref = sum(lt.irradiance_at(pts.position, pts.normal) for lt in sc.lights)
    np.testing.assert_allclose(passes.irradiance(pts, sc.lights, "cpu"), ref, rtol=1e-5)
    eta = 1.5
    mat = _gaussian(ior=eta)
    e = passes.irradiance(pts, sc.lights, "cpu", materials=[mat])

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


def test_irradiance_in_chunks_and_by_light_sums_every_emitter_in_a_fixed_order():
    """CUDA splits the emitters into chunks summed in order (passes.irradiance_chunks), and a render sums
    them light by light, keeping each light's irradiance while it is unchanged; the same kernels on the
    CPU: every split gives the one-chunk sum within float32 reordering, each bitwise alike."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 9, x0=-2.0, y0=-2.0)
    scenes.define_grid_mesh(stage, "/Blocker", 2.0, 2, z=1.0, x0=-2.5, y0=-2.5)  # shadows a corner
    _distant(stage, "/Sun", 3.0, rotate_x=20.0)
    UsdLux.DomeLight.Define(stage, "/Dome").CreateIntensityAttr(0.5)
    rect = UsdLux.RectLight.Define(stage, "/Rect")
    rect.CreateIntensityAttr(2.0)
    rect.AddTranslateOp().Set(Gf.Vec3d(1.0, 0.0, 3.0))
    sc = scene.load_scene(stage, require_camera=False)
    pts = shading_points(sc)
    em = lights.emitters(sc.lights, dome_samples=24, area_samples=9)
    assert len(em.kind) == 34
    ds = passes.DeviceScene(pts, None, MPU, "cpu", profiles=False)
    one = ds.irradiance(em, chunks=1).numpy()
    assert np.all(one[:81].max(axis=1) > 0)  # every plane point lit by something
    for chunks in (2, 3, 7, 34, 100):  # 7: a short last chunk; 100: more chunks than emitters
        e = ds.irradiance(em, chunks=chunks).numpy()
        # A sum of 34 positive float32 terms in another order: within 34 ulp of the largest.
        np.testing.assert_allclose(e, one, rtol=34 * np.finfo(np.float32).eps, atol=0)
        np.testing.assert_array_equal(ds.irradiance(em, chunks=chunks).numpy(), e)
    # Light by light (the runs of LightCache): each light's irradiance kept under its key, added in order.
    runs = [("sun", 1), ("dome", 24), ("rect", 9)]
    by_light = ds.irradiance(em, runs=runs).numpy()
    np.testing.assert_allclose(by_light, one, rtol=34 * np.finfo(np.float32).eps, atol=0)
    brighter = replace(em, emission=2 * em.emission)
    np.testing.assert_array_equal(ds.irradiance(brighter, runs=runs).numpy(), by_light)  # kept: nothing traced
    renamed = [(f"{key} 2", n) for key, n in runs]
    # Doubling every emission doubles each term and each sum exactly in float32: traced again, bit for bit.
    np.testing.assert_array_equal(ds.irradiance(brighter, runs=renamed).numpy(), 2 * by_light)
    fresh = passes.DeviceScene(pts, None, MPU, "cpu", profiles=False)
    np.testing.assert_array_equal(fresh.irradiance(em, runs=runs).numpy(), by_light)  # as if kept or not
    assert passes.chunk_size(34, 7) == (5, 7) and passes.chunk_size(34, 100) == (1, 34)
    assert passes.chunk_size(145, 18) == (9, 17)  # rounding the size up would leave the 18th empty
    assert passes.irradiance_chunks(len(pts), len(em.kind), "cpu") == 1


# --------------------------------------------------------------------------- profiles
def test_kernel_profile_matches_eval_params_profile(small_material):
    mat = replace(small_material, scale=1.5)
    rng = np.random.default_rng(4)
    x = rng.integers(0, mat.width, 12)
    y = rng.integers(0, mat.height, 12)
    st = texel_st(x, y, mat.width, mat.height).astype(np.float32)
    # Off-centre st inside the texel still picks it (nearest texel).
    st += (rng.random((12, 2)) - 0.5).astype(np.float32) * 0.9 / [mat.width, mat.height]
    pts = ShadingPoints(position=np.zeros((12, 3), np.float32), normal=np.zeros((12, 3), np.float32),
                               st=st, area=np.ones(12, np.float32), material=np.zeros(12, np.int32),
                               material_paths=["/M"], triangles=np.zeros((0, 3), np.int32), size=1.0,
                               mean_edge=1.0)
    alpha = mat.range[y, x].max(axis=1) * mat.scale
    r = rng.random(12) * alpha * 1.05  # some beyond the range
    r[0] = 0.0
    got = probes.sample_profiles(pts, [mat], r, "cpu")
    ref = profile.eval_params_profile(mat.albedo[y, x], mat.range[y, x], mat.shape[y, x],
                                      (r / mat.scale)[:, None]) / mat.scale**2
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=1e-7 * ref.max())
    assert np.any(ref == 0.0) and np.any(ref > 0.0)


# --------------------------------------------------------------------------- scattering
@pytest.fixture(scope="module")
def plane():
    """A 4 x 4 cm (40 x 40 mm) plane at 0.5 mm spacing (81 x 81 = 6561 points), lit from straight above."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 81)
    _distant(stage, "/Sun", 2.5)
    sc = scene.load_scene(stage, require_camera=False)
    pts = shading_points(sc)
    return sc, pts, passes.irradiance(pts, sc.lights, "cpu")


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
    b = passes.scatter(pts, e, [mat], "cpu", sc.meters_per_unit)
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
    scenes.define_grid_mesh(stage, "/Plane", 1.2, 25)  # 12 mm, 0.5 mm spacing; the demo wax's ranges are several mm
    pts = shading_points(scene.load_scene(stage, require_camera=False))
    x = pts.position[:, 0]
    a = (x < 0.5).astype(np.float32)
    b = (x > 0.7).astype(np.float32)
    ones = np.ones((1, 3), np.float32)
    ba = passes.scatter(pts, a[:, None] * ones, [small_material], "cpu", MPU)
    ab = passes.scatter(pts, b[:, None] * ones, [small_material], "cpu", MPU)
    t_ab = (ba * (b * pts.area)[:, None]).sum(axis=0, dtype=np.float64)
    t_ba = (ab * (a * pts.area)[:, None]).sum(axis=0, dtype=np.float64)
    assert np.all(t_ab > 0)
    np.testing.assert_allclose(t_ab, t_ba, rtol=1e-5)


def test_tessellation_warning():
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 21)  # 2 mm edges
    sc = scene.load_scene(stage, require_camera=False)
    pts = shading_points(sc)
    msgs = quadrature.tessellation_warnings(pts, [_gaussian(alpha=2.0)], MPU)
    assert "too coarse" in msgs[0] and "0.1 scene units" in msgs[0] and "off by up to 5.1 %" in msgs[1]
    assert quadrature.tessellation_warnings(pts, [_gaussian(alpha=5.0)], MPU) == []
    # Edges at a quarter of the range: an exponential profile (mean free path alpha / 9.2), whose
    # energy sits mostly within the point's own disc, is integrated as well as a Gaussian.
    pts = shading_points(scene.load_scene(_fine_stage(), require_camera=False))
    exp = _homogeneous(0.8, 2.0, math.log(profile.RANGE_EPS) * profile.shape_knots(32))
    for mat in (_gaussian(alpha=2.0), exp):
        assert quadrature.tessellation_warnings(pts, [mat], MPU) == []
        assert quadrature.lattice_error(mat, 0.5) < 0.02


def test_quadrature_converges_on_peaked_profiles():
    """The scatter kernel's quadrature on a flat, uniformly lit plane (B = C E / pi), for the
    exponential profile whose vertex-sampled sum is 3.5x too large at half-range spacing: the
    kernel agrees with lattice_error's host evaluation of the same rule (to float32 and the
    plane's finite size, 0.5 %), and the error falls with the spacing."""
    exp = _homogeneous(0.8, 2.0, math.log(profile.RANGE_EPS) * profile.shape_knots(32))
    errors = []
    for count in (21, 41):  # 1 mm and 0.5 mm spacing over a 20 mm plane
        stage = _stage()
        scenes.define_grid_mesh(stage, "/Plane", 2.0, count)
        pts = shading_points(scene.load_scene(stage, require_camera=False))
        b = passes.scatter(pts, np.ones((len(pts), 3)), [exp], "cpu", MPU)
        centre = np.argmin(np.linalg.norm(pts.position[:, :2] - 1.0, axis=1))
        err = float(b[centre, 0] * math.pi / 0.8 - 1.0)
        spacing = 20.0 / (count - 1)
        assert abs(abs(err) - quadrature.lattice_error(exp, spacing, texels=1)) < 0.005
        errors.append(abs(err))
    assert errors[1] < errors[0] < 0.05


def _fine_stage():
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 1.0, 21)  # 0.5 mm spacing
    return stage


def test_two_materials_render_as_each_alone(small_material):
    """Texture offsets of a second material: two separate planes with their own materials give
    what each gives alone."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/A", 1.0, 21, x0=0.0)
    scenes.define_grid_mesh(stage, "/B", 1.0, 21, x0=5.0)
    for path, mat in (("/A", "/Mat/Gauss"), ("/B", "/Mat/Wax")):
        UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(path)).Bind(UsdShade.Material.Define(stage, mat))
    sc = scene.load_scene(stage, require_camera=False)
    pts = shading_points(sc)
    assert pts.material_paths == ["/Mat/Gauss", "/Mat/Wax"]
    e = np.random.default_rng(1).random((len(pts), 3)).astype(np.float32)
    both = passes.scatter(pts, e, [_gaussian(alpha=1.5), small_material], "cpu", MPU)
    alone = [passes.scatter(pts, e, [m, m], "cpu", MPU) for m in (_gaussian(alpha=1.5), small_material)]
    np.testing.assert_allclose(both[:441], alone[0][:441], rtol=1e-6)
    np.testing.assert_allclose(both[441:], alone[1][441:], rtol=1e-6)


# --------------------------------------------------------------------------- camera pass
def _camera(stage, path, eye, rotate_x=0.0, ortho=False, clip=(0.1, 1000.0), aperture=20.0):
    """A camera at ``eye`` turned about X; apertures ``aperture`` x 3/4 of it (tenths of a unit)."""
    if stage.GetPrimAtPath(path):
        stage.RemovePrim(path)
    cam = UsdGeom.Camera.Define(stage, path)
    cam.AddTranslateOp().Set(Gf.Vec3d(*eye))
    if rotate_x:
        cam.AddRotateXOp().Set(rotate_x)
    cam.CreateFocalLengthAttr(35.0)
    cam.CreateHorizontalApertureAttr(aperture)
    cam.CreateVerticalApertureAttr(0.75 * aperture)
    cam.CreateClippingRangeAttr(Gf.Vec2f(*clip))
    if ortho:
        cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
    return cam


def _plane_hits(camera: scene.Camera, w: int, h: int, lo: float, hi: float):
    """Where probes.camera_rays meet the plane z = 0 and whether inside [lo, hi]^2 (the reference)."""
    org, d = probes.camera_rays(camera, w, h)
    t = -org[:, 2] / d[:, 2]
    p = org + t[:, None] * d
    inside = (t > 0) & np.all((p[:, :2] > lo) & (p[:, :2] < hi), axis=1)
    return p, inside


@pytest.mark.parametrize("ortho", [False, True], ids=["perspective", "orthographic"])
def test_camera_rays_and_interpolation(ortho):
    """The kernel's pixel rays are probes.camera_rays (hit mask of a tilted view onto a plane,
    pixels off the plane's border by float32 rounding excepted), and B is interpolated
    linearly: with B = x + 2 y on the vertices, an index-matched surface shows x + 2 y of the
    hit point (exact for a linear function on planar triangles, float32 rounding aside)."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 9, x0=-2.0, y0=-2.0)
    _camera(stage, "/Cam", (0.0, -6.0, 6.0), rotate_x=45.0, ortho=ortho, aperture=60.0 if ortho else 20.0)
    sc = scene.load_scene(stage)
    pts = shading_points(sc)
    b = np.repeat((pts.position[:, 0] + 2 * pts.position[:, 1])[:, None], 3, axis=1)
    w, h = 64, 48
    img = passes.camera_pass(pts, b, sc.camera, w, h)
    p, inside = _plane_hits(sc.camera, w, h, -2.0, 2.0)
    hit = img.alpha.reshape(-1) > 0
    near_border = np.any(np.abs(np.abs(p[:, :2]) - 2.0) < 1e-4, axis=1)
    assert np.array_equal(hit[~near_border], inside[~near_border]) and 0.2 < hit.mean() < 0.9
    expected = p[:, 0] + 2 * p[:, 1]
    got = img.rgb.reshape(-1, 3)
    np.testing.assert_allclose(got[hit], np.repeat(expected[hit][:, None], 3, axis=1), atol=2e-5)
    assert np.all(got[~hit] == 0.0)


def test_camera_clipping_range():
    """Geometry outside [near, far] along the view axis is not seen; inside it is."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 3, x0=-2.0, y0=-2.0)
    for clip, seen in (((1.0, 4.0), False), ((6.0, 9.0), False), ((4.0, 6.0), True)):
        _camera(stage, "/Cam", (0.0, 0.0, 5.0), clip=clip)
        sc = scene.load_scene(stage)
        img = passes.camera_pass(shading_points(sc), np.ones((9, 3)), sc.camera, 8, 8)
        assert bool(img.alpha.any()) is seen


def _fresnel(cos: np.ndarray, eta: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance from air into index eta (an independent numpy form)."""
    sin_t = np.sqrt(1 - cos**2) / eta
    cos_t = np.sqrt(1 - sin_t**2)
    rs = (cos - eta * cos_t) / (cos + eta * cos_t)
    rp = (eta * cos - cos_t) / (eta * cos + cos_t)
    return 0.5 * (rs**2 + rp**2)


def test_camera_fresnel_and_mirror_reflection_of_the_dome():
    """ior 1.5, B = 1 everywhere, a uniform dome of radiance L, an orthographic camera at 60
    degrees from the normal: pixel = Ft(60) / Ft(0) + Fr(60) L; with ior 1 the pixel is B; rays
    that miss see the dome (background) or black (background off)."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 40.0, 3, x0=-20.0, y0=-20.0)
    UsdLux.DomeLight.Define(stage, "/Dome").CreateIntensityAttr(0.75)
    _camera(stage, "/Cam", (0.0, -5.0 * math.sqrt(3), 5.0), rotate_x=60.0, ortho=True)
    sc = scene.load_scene(stage)
    pts = shading_points(sc)
    env = lights.environment(sc.lights)
    ones = np.ones((len(pts), 3))
    eta = 1.5
    img = passes.camera_pass(pts, ones, sc.camera, 8, 8, [_gaussian(ior=eta)], lights.specular_targets(sc.lights), env)
    cos = np.array(0.5)
    fr, f0 = _fresnel(cos, eta), _fresnel(np.array(1.0), eta)
    np.testing.assert_allclose(img.rgb, (1 - fr) / (1 - f0) + fr * 0.75, rtol=1e-5)
    img = passes.camera_pass(pts, ones, sc.camera, 8, 8, [_gaussian()], None, env)
    np.testing.assert_allclose(img.rgb, 1.0, rtol=1e-6)
    _camera(stage, "/Cam", (0.0, 0.0, 5.0), rotate_x=-90.0)  # looking along the horizon, away from the plane
    sc = scene.load_scene(stage)
    img = passes.camera_pass(pts, ones, sc.camera, 8, 8, None, None, env)
    assert np.all(img.alpha == 0) and np.allclose(img.rgb, 0.75, rtol=1e-6)
    img = passes.camera_pass(pts, ones, sc.camera, 8, 8, None, None, env, background=False)
    assert np.all(img.rgb == 0)


def test_mirror_reflection_sees_sun_disc_and_blocker():
    """An orthographic camera 45 degrees from the normal of a mirror-like plane (ior 1.5, B = 0)
    and a sun of angle 10 degrees in the mirror direction: the reflection is Fr(45) E / Omega;
    a card out of the camera's view but across the reflected rays of the far left quarter
    (x < 0, y > 0.5 on the plane) removes it there."""
    stage = _stage()
    scenes.define_grid_mesh(stage, "/Plane", 4.0, 5, x0=-2.0, y0=-2.0)
    sun = _distant(stage, "/Sun", 2.0, rotate_x=-45.0)
    sun.CreateAngleAttr(10.0)
    _camera(stage, "/Cam", (0.0, -5.0, 5.0), rotate_x=45.0, ortho=True)
    w, h = 16, 16
    eta = 1.5
    omega = 2 * math.pi * (1 - math.cos(math.radians(5.0)))
    expected = _fresnel(np.array(math.cos(math.radians(45.0))), eta) * 2.0 / omega
    for blocked in (False, True):
        if blocked:
            scenes.define_grid_mesh(stage, "/Card", 3.0, 2, z=1.0, x0=-3.0, y0=1.5)
        sc = scene.load_scene(stage)
        pts = shading_points(sc)
        img = passes.camera_pass(pts, np.zeros((len(pts), 3)), sc.camera, w, h, [_gaussian(ior=eta)],
                                 lights.specular_targets(sc.lights))
        assert np.all(img.alpha == 1)
        p, _ = _plane_hits(sc.camera, w, h, -2.0, 2.0)
        shade = (p[:, 0] < 0) & (p[:, 1] > 0.5)
        rgb = img.rgb.reshape(-1, 3)
        if blocked:
            assert 0 < shade.sum() < len(shade) and np.all(rgb[shade] == 0)
            np.testing.assert_allclose(rgb[~shade], expected, rtol=1e-4)
        else:
            np.testing.assert_allclose(rgb, expected, rtol=1e-4)
