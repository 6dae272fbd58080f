"""Scene extraction from USD (subedit.usd.scene): meshes, lights, cameras, render settings, masking."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, Vt
from subedit.errors import InputError
from subedit.testing import probes
from subedit.usd import scene

QUAD = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]


def _stage(meters_per_unit: float = 0.01, up: str = "Y") -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, up)
    return stage


def _mesh(stage, path, points=QUAD, counts=(4,), indices=(0, 1, 2, 3), material=None):
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in points]))
    mesh.CreateFaceVertexCountsAttr(list(counts))
    mesh.CreateFaceVertexIndicesAttr(list(indices))
    if material is not None:
        mat = UsdShade.Material.Define(stage, material)
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)
    return mesh


def _camera(stage, path="/Cam", translate=(0, 0, 0)):
    cam = UsdGeom.Camera.Define(stage, path)
    cam.AddTranslateOp().Set(Gf.Vec3d(*translate))
    return cam


def _load(stage, **kw):
    kw.setdefault("require_camera", False)
    return scene.load_scene(stage, **kw)


# ------------------------------------------------------------------------------------ meshes
def test_quad_triangles_normals_st_material_and_stage_metadata():
    stage = _stage()
    mesh = _mesh(stage, "/World/Quad", material="/Materials/Wax")
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                 UsdGeom.Tokens.vertex)
    st.Set([(0, 0), (1, 0), (1, 1), (0, 1)])
    sc = _load(stage)
    assert sc.meters_per_unit == 0.01 and sc.up_axis == "Y"
    (m,) = sc.meshes
    assert m.path == "/World/Quad" and m.material == "/Materials/Wax"
    assert m.points.dtype == np.float32 and m.triangles.dtype == np.int32
    np.testing.assert_array_equal(m.points, np.array(QUAD, np.float32))
    np.testing.assert_array_equal(m.triangles, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(m.normals, np.tile([0, 0, 1], (4, 1)), atol=1e-7)
    np.testing.assert_array_equal(m.st, [[0, 0], [1, 0], [1, 1], [0, 1]])
    assert sc.lights == [] and sc.camera is None and sc.settings is None


def _cube(stage, path):
    pts = [(x, y, z) for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)]  # index = x + 2y + 4z bits
    faces = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    return _mesh(stage, path, pts, [4] * 6, [i for f in faces for i in f]), np.array(pts, float)


def test_cube_transform_time_samples_and_outward_normals():
    stage = _stage()
    cube, pts = _cube(stage, "/World/Cube")
    cube.AddTranslateOp().Set(Gf.Vec3d(0, 0, 0), 1.0)
    cube.GetPrim().GetAttribute("xformOp:translate").Set(Gf.Vec3d(10, 0, 0), 2.0)
    cube.AddScaleOp().Set(Gf.Vec3f(2, 2, 2))
    for t, offset in ((1.0, 0.0), (1.5, 5.0), (2.0, 10.0)):
        (m,) = _load(stage, time=t).meshes
        np.testing.assert_allclose(m.points, pts * 2 + [offset, 0, 0], atol=1e-6)
        assert m.triangles.shape == (12, 3)
        # area-weighted normals of a cube corner point along the corner's diagonal, outwards
        np.testing.assert_allclose(m.normals, pts / math.sqrt(3), atol=1e-6)
    # every triangle is counter-clockwise seen from outside
    p = m.points.astype(float)
    t = m.triangles
    fn = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    centre = p[t].mean(axis=1) - [10, 0, 0]
    assert np.all(np.einsum("ij,ij->i", fn, centre) > 0)


def test_purpose_visibility_and_active_filtering():
    stage = _stage()
    _mesh(stage, "/World/Default")
    _mesh(stage, "/World/Render").CreatePurposeAttr(UsdGeom.Tokens.render)
    _mesh(stage, "/World/Proxy").CreatePurposeAttr(UsdGeom.Tokens.proxy)
    _mesh(stage, "/World/Guide").CreatePurposeAttr(UsdGeom.Tokens.guide)
    _mesh(stage, "/World/Hidden").CreateVisibilityAttr(UsdGeom.Tokens.invisible)
    _mesh(stage, "/World/Off").GetPrim().SetActive(False)
    group = UsdGeom.Xform.Define(stage, "/World/ProxyGroup")
    group.CreatePurposeAttr(UsdGeom.Tokens.proxy)
    _mesh(stage, "/World/ProxyGroup/Child")  # inherits proxy
    hidden = UsdGeom.Xform.Define(stage, "/World/HiddenGroup")
    hidden.CreateVisibilityAttr(UsdGeom.Tokens.invisible)
    _mesh(stage, "/World/HiddenGroup/Child")
    assert [m.path for m in _load(stage).meshes] == ["/World/Default", "/World/Render"]


def test_face_varying_st_splits_vertices_at_seams():
    # two quads sharing the edge 1-4; the right quad's st is shifted on the shared corner 4 only
    pts = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 1, 0), (1, 1, 0), (2, 1, 0)]
    stage = _stage()
    mesh = _mesh(stage, "/World/M", pts, [4, 4], [0, 1, 4, 3, 1, 2, 5, 4])
    fv_st = [(0, 0), (0.5, 0), (0.5, 1), (0, 1), (0.5, 0), (1, 0), (1, 1), (0.6, 1)]
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                 UsdGeom.Tokens.faceVarying)
    pv.Set(fv_st)
    (m,) = _load(stage).meshes
    assert m.points.shape == (7, 3) and m.st.shape == (7, 2) and m.normals.shape == (7, 3)
    assert m.triangles.shape == (4, 3)
    # each triangle corner keeps its authored (point, st)
    fan_fv = [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]
    fv_points = np.array([0, 1, 4, 3, 1, 2, 5, 4])
    np.testing.assert_array_equal(m.points[m.triangles], np.array(pts, np.float32)[fv_points[fan_fv]])
    np.testing.assert_allclose(m.st[m.triangles], np.array(fv_st, np.float32)[fan_fv], atol=0)
    np.testing.assert_allclose(m.normals, np.tile([0, 0, 1], (7, 1)), atol=1e-7)


def test_left_handed_and_mirrored_meshes_wind_towards_their_normal():
    stage = _stage()
    _mesh(stage, "/World/Left").CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    mirrored = _mesh(stage, "/World/Mirror")
    mirrored.AddScaleOp().Set(Gf.Vec3f(-1, 1, 1))
    left, mirror = _load(stage).meshes
    np.testing.assert_array_equal(left.triangles, [[0, 2, 1], [0, 3, 2]])
    np.testing.assert_allclose(left.normals, np.tile([0, 0, -1], (4, 1)), atol=1e-7)
    # a mirror keeps the surface's normal (+Z here, by the inverse transpose) and flips winding
    np.testing.assert_allclose(mirror.points[:, 0], [0, -1, -1, 0])
    np.testing.assert_array_equal(mirror.triangles, [[0, 2, 1], [0, 3, 2]])
    np.testing.assert_allclose(mirror.normals, np.tile([0, 0, 1], (4, 1)), atol=1e-7)


def test_authored_vertex_normals_use_the_inverse_transpose():
    stage = _stage()
    mesh = _mesh(stage, "/World/M")
    mesh.CreateNormalsAttr([Gf.Vec3f(1, 0, 1)] * 4)
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.AddScaleOp().Set(Gf.Vec3f(2, 1, 1))
    (m,) = _load(stage).meshes
    expected = np.array([0.5, 0, 1]) / math.hypot(0.5, 1)
    np.testing.assert_allclose(m.normals, np.tile(expected, (4, 1)), atol=1e-6)
    # faceVarying normals are ignored: computed ones instead
    mesh.CreateNormalsAttr([Gf.Vec3f(1, 0, 0)] * 4)
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    (m,) = _load(stage).meshes
    np.testing.assert_allclose(m.normals, np.tile([0, 0, 1], (4, 1)), atol=1e-7)


@pytest.mark.parametrize("counts, indices, words", [
    ((4,), (0, 1, 2, 7), "out of range"),
    ((4, 3), (0, 1, 2, 3), "sum to 7"),
    ((2,), (0, 1), "fewer than 3"),
])
def test_bad_topology_is_an_input_error_naming_the_prim(counts, indices, words):
    stage = _stage()
    _mesh(stage, "/World/Bad", counts=counts, indices=indices)
    with pytest.raises(InputError, match=rf"^/World/Bad: .*{words}"):
        _load(stage)


def test_no_mesh_and_missing_material_errors():
    stage = _stage()
    _mesh(stage, "/World/Proxy").CreatePurposeAttr(UsdGeom.Tokens.proxy)
    with pytest.raises(InputError, match="no renderable mesh"):
        _load(stage)
    _mesh(stage, "/World/Bare")
    assert _load(stage).meshes[0].material is None
    with pytest.raises(InputError, match="^/World/Bare: mesh has no bound material"):
        _load(stage, require_materials=True)


# ------------------------------------------------------------------------------------ lights
def _light_stage():
    stage = _stage()
    _mesh(stage, "/World/Quad")
    return stage


def test_distant_light_direction_and_illuminance():
    stage = _light_stage()
    sun = UsdLux.DistantLight.Define(stage, "/Lights/Sun")
    sun.CreateIntensityAttr(2.0)
    sun.CreateExposureAttr(1.0)
    sun.CreateColorAttr(Gf.Vec3f(1, 0.5, 0.25))
    sun.CreateNormalizeAttr(True)
    sun.CreateAngleAttr(5.0)
    sun.AddRotateXOp().Set(90.0)  # -Z turns to +Y
    soft = UsdLux.DistantLight.Define(stage, "/Lights/Soft")
    soft.CreateIntensityAttr(1000.0)
    soft.CreateAngleAttr(1.0)
    sun_l, soft_l = _load(stage).lights
    assert sun_l.kind == "distant" and sun_l.normalize
    np.testing.assert_allclose(sun_l.direction, [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(sun_l.emission, [4, 2, 1])  # E = intensity 2^exposure color
    n = np.array([[0, -1, 0], [0, -0.5, math.sqrt(0.75)], [0, 1, 0]])
    e = sun_l.irradiance_at(np.zeros((3, 3)), n)
    np.testing.assert_allclose(e, [[4, 2, 1], [2, 1, 0.5], [0, 0, 0]], atol=1e-12)
    # not normalized: radiance of a 1-degree disc times its solid angle
    omega = 2 * math.pi * (1 - math.cos(math.radians(0.5)))
    np.testing.assert_allclose(soft_l.emission, [1000 * omega] * 3, rtol=1e-12)
    np.testing.assert_allclose(soft_l.direction, [0, 0, -1])


def test_point_sphere_rect_and_dome_lights():
    stage = _light_stage()
    point = UsdLux.SphereLight.Define(stage, "/Lights/Point")
    point.CreateRadiusAttr(0.0)
    point.CreateIntensityAttr(8.0)
    point.AddTranslateOp().Set(Gf.Vec3d(0, 0, 2))
    sphere = UsdLux.SphereLight.Define(stage, "/Lights/Sphere")
    sphere.CreateRadiusAttr(0.5)
    sphere.CreateIntensityAttr(10.0)
    sphere.CreateExposureAttr(-1.0)
    sphere.CreateNormalizeAttr(True)
    sphere.AddScaleOp().Set(Gf.Vec3f(2, 2, 2))
    rect = UsdLux.RectLight.Define(stage, "/Lights/Rect")
    rect.CreateWidthAttr(2.0)
    rect.CreateHeightAttr(3.0)
    rect.CreateIntensityAttr(6.0)
    rect.CreateColorAttr(Gf.Vec3f(0.5, 1, 1))
    rect.CreateNormalizeAttr(True)
    rect.CreateTextureFileAttr(Sdf.AssetPath("panel.exr"))
    dome = UsdLux.DomeLight.Define(stage, "/Lights/Dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath("sky.hdr"))
    dome.CreateIntensityAttr(0.5)
    hidden = UsdLux.SphereLight.Define(stage, "/Lights/Hidden")
    hidden.CreateVisibilityAttr(UsdGeom.Tokens.invisible)
    lights = {lt.path: lt for lt in _load(stage).lights}
    assert set(lights) == {"/Lights/Point", "/Lights/Sphere", "/Lights/Rect", "/Lights/Dome"}

    p = lights["/Lights/Point"]
    assert p.kind == "point"
    np.testing.assert_allclose(p.position, [0, 0, 2])
    e = p.irradiance_at([[0, 0, 0], [2, 0, 0], [0, 0, 3]], [[0, 0, 1], [0, 0, 1], [0, 0, 1]])
    np.testing.assert_allclose(e[:, 0], [8 / 4, 8 / 8 * 2 / math.sqrt(8), 0], atol=1e-12)

    s = lights["/Lights/Sphere"]
    assert s.kind == "sphere" and s.radius == 0.5
    np.testing.assert_allclose(s.emission, [5 / (4 * math.pi * 0.25 * 4)] * 3, rtol=1e-12)
    with pytest.raises(ValueError):
        s.irradiance_at([[0, 0, 0]], [[0, 0, 1]])

    r = lights["/Lights/Rect"]
    assert r.kind == "rect" and (r.width, r.height) == (2.0, 3.0) and r.texture.endswith("panel.exr")
    np.testing.assert_allclose(r.emission, [0.5, 1, 1], rtol=1e-7)

    d = lights["/Lights/Dome"]
    assert d.kind == "dome" and d.texture.endswith("sky.hdr")
    np.testing.assert_allclose(d.emission, [0.5] * 3)


# ------------------------------------------------------------------------------------ cameras
def test_perspective_camera_rays_match_aperture_geometry_and_gf_frustum():
    stage = _light_stage()
    cam = _camera(stage, translate=(1, 2, 3))
    cam.AddRotateYOp().Set(90.0)
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(24.0)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 100))
    c = scene.load_scene(stage).camera
    assert c.path == "/Cam" and c.projection == "perspective"
    assert (c.focal_length, c.horizontal_aperture, c.vertical_aperture) == (50, 36, 24)
    np.testing.assert_allclose(c.clipping_range, (0.1, 100), rtol=1e-6)
    w, h = 5, 3
    org, dirs = probes.camera_rays(c, w, h)
    assert org.shape == (15, 3) and dirs.shape == (15, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1, atol=1e-12)
    rot = c.transform[:3, :3]
    minus_z = -rot[2] / np.linalg.norm(rot[2])
    np.testing.assert_allclose(minus_z, [-1, 0, 0], atol=1e-12)  # rotateY 90: -Z -> -X
    np.testing.assert_allclose(dirs[1 * w + 2], minus_z, atol=1e-12)  # centre pixel
    # top-left pixel: ndc (-0.8, 2/3), window half sizes aperture / 2 / focal length
    local = np.array([-0.8 * 18 / 50, 2 / 3 * 12 / 50, -1.0])
    local /= np.linalg.norm(local)
    np.testing.assert_allclose(dirs[0], local @ rot, atol=1e-6)
    for j in range(h):
        for i in range(w):
            ray = c.frustum.ComputePickRay(Gf.Vec2d(2 * (i + 0.5) / w - 1, 1 - 2 * (j + 0.5) / h))
            np.testing.assert_allclose(dirs[j * w + i], ray.direction.GetNormalized(), atol=1e-6)
            # same line as Gf's pick ray (which starts `near` along it)
            off = np.array(ray.startPoint) - org[j * w + i]
            np.testing.assert_allclose(np.cross(off, dirs[j * w + i]), 0, atol=1e-6)
    np.testing.assert_allclose(org, np.tile([1, 2, 3], (15, 1)), atol=1e-6)  # from the eye


def test_orthographic_camera_rays_are_parallel_on_the_aperture_window():
    stage = _light_stage()
    cam = _camera(stage, translate=(0, 0, 5))
    cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
    cam.CreateHorizontalApertureAttr(20.0)  # tenths of a scene unit: 2 units wide
    cam.CreateVerticalApertureAttr(10.0)
    cam.CreateClippingRangeAttr(Gf.Vec2f(1, 10))
    c = scene.load_scene(stage).camera
    assert c.projection == "orthographic"
    org, dirs = probes.camera_rays(c, 5, 3)
    np.testing.assert_allclose(dirs, np.tile([0, 0, -1], (15, 1)), atol=1e-12)
    # origins on the camera plane, window = aperture * 0.1 scene units
    np.testing.assert_allclose(org[0], [-0.8, 2 / 3 * 0.5, 5], atol=1e-6)
    np.testing.assert_allclose(org[14], [0.8, -2 / 3 * 0.5, 5], atol=1e-6)
    np.testing.assert_allclose(org[7], [0, 0, 5], atol=1e-6)
    ray = c.frustum.ComputePickRay(Gf.Vec2d(-0.8, 2 / 3))
    np.testing.assert_allclose(np.array(ray.startPoint)[:2], org[0, :2], atol=1e-6)
    np.testing.assert_allclose(ray.direction.GetNormalized(), [0, 0, -1], atol=1e-12)


def test_camera_errors_and_choice():
    stage = _light_stage()
    with pytest.raises(InputError, match="has no camera"):
        scene.load_scene(stage)
    UsdGeom.Xform.Define(stage, "/NotCam")
    with pytest.raises(InputError, match="^/NotCam: not a Camera"):
        scene.load_scene(stage, camera_path="/NotCam")
    with pytest.raises(InputError, match="^/Missing: camera not found"):
        scene.load_scene(stage, camera_path="/Missing")
    _camera(stage, "/CamA")
    _camera(stage, "/CamB")
    assert scene.load_scene(stage).camera.path == "/CamA"
    assert scene.load_scene(stage, camera_path="/CamB").camera.path == "/CamB"


# ---------------------------------------------------------------------------- render settings
def _settings(stage, camera="/CamB"):
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(640, 480))
    settings.CreateCameraRel().SetTargets([camera])
    product = UsdRender.Product.Define(stage, "/Render/Beauty")
    product.CreateProductNameAttr("beauty.####.exr")
    settings.CreateProductsRel().SetTargets([product.GetPath()])
    return settings


def test_render_settings_from_stage_metadata_or_explicit_path():
    stage = _light_stage()
    _camera(stage, "/CamA")
    _camera(stage, "/CamB")
    _settings(stage)
    assert scene.load_scene(stage).settings is None  # no metadata: not picked up
    explicit = scene.load_scene(stage, settings_path="/Render/Settings")
    assert explicit.settings.resolution == (640, 480) and explicit.camera.path == "/CamB"
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    sc = scene.load_scene(stage)
    assert sc.settings == scene.RenderSettings(path="/Render/Settings", resolution=(640, 480),
                                               camera="/CamB",
                                               products={"/Render/Beauty": "beauty.####.exr"})
    assert sc.camera.path == "/CamB"
    with pytest.raises(InputError, match="^/World/Quad: not a RenderSettings"):
        scene.load_scene(stage, settings_path="/World/Quad")


# ------------------------------------------------------------------------------------ masking
def test_open_scene_masks_to_the_prims_their_materials_lights_camera_and_settings(tmp_path):
    heavy = Usd.Stage.CreateNew(str(tmp_path / "heavy.usda"))
    _cube(heavy, "/Heavy")
    heavy.SetDefaultPrim(heavy.GetPrimAtPath("/Heavy"))
    heavy.Save()

    stage = Usd.Stage.CreateNew(str(tmp_path / "shot.usda"))
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    _mesh(stage, "/World/Obj", material="/Looks/Wax")
    shader = UsdShade.Shader.Define(stage, "/Looks/Wax/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    _mesh(stage, "/World/Other", material="/Looks/Other")
    stage.DefinePrim("/World/Heavy").GetPayloads().AddPayload(str(tmp_path / "heavy.usda"))
    UsdLux.DistantLight.Define(stage, "/Lights/Sun")
    _camera(stage, "/CamA")
    _camera(stage, "/CamB")
    _settings(stage)
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage.Save()
    del stage

    full = scene.open_scene(tmp_path / "shot.usda")
    assert [m.path for m in full.meshes] == ["/World/Obj", "/World/Other", "/World/Heavy"]

    sc = scene.open_scene(tmp_path / "shot.usda", prims=["/World/Obj"], require_materials=True)
    assert [m.path for m in sc.meshes] == ["/World/Obj"]
    assert sc.meshes[0].material == "/Looks/Wax"
    assert [lt.path for lt in sc.lights] == ["/Lights/Sun"]
    assert sc.camera.path == "/CamB" and sc.settings.products == {"/Render/Beauty": "beauty.####.exr"}
    assert sc.meters_per_unit == 0.001
    st = sc.stage
    assert st.GetPrimAtPath("/Looks/Wax/Surface")  # the material's network is composed
    for absent in ("/World/Heavy", "/World/Other", "/Looks/Other", "/CamA"):
        assert not st.GetPrimAtPath(absent)
    assert not any(layer.identifier.endswith("heavy.usda") for layer in st.GetUsedLayers())
    with pytest.raises(InputError, match="^/World/Nope: prim not found"):
        scene.open_scene(tmp_path / "shot.usda", prims=["/World/Nope"])


def test_instanced_meshes_and_indexed_normals_primvar():
    stage = _stage()
    proto = stage.DefinePrim("/Proto")
    mesh = _mesh(stage, "/Proto/Quad", material="/Looks/M")
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray,
                                                 UsdGeom.Tokens.vertex)
    pv.Set([Gf.Vec3f(0, 1, 0), Gf.Vec3f(0, 0, 1)])
    pv.SetIndices(Vt.IntArray([1, 1, 1, 0]))
    proto.SetSpecifier(Sdf.SpecifierClass)
    for k, x in enumerate((5.0, 7.0)):
        inst = UsdGeom.Xform.Define(stage, f"/World/I{k}")
        inst.AddTranslateOp().Set(Gf.Vec3d(x, 0, 0))
        inst.GetPrim().GetReferences().AddInternalReference("/Proto")
        inst.GetPrim().SetInstanceable(True)
    meshes = _load(stage).meshes
    assert [m.path for m in meshes] == ["/World/I0/Quad", "/World/I1/Quad"]
    np.testing.assert_allclose(meshes[1].points[:, 0], [7, 8, 8, 7])
    np.testing.assert_allclose(meshes[0].normals, [[0, 0, 1]] * 3 + [[0, 1, 0]], atol=1e-7)
    assert meshes[0].material == "/Looks/M"
