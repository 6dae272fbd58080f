"""Small scenes for tests, benchmarks and quick looks (never imported by the library)."""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt


def define_grid_mesh(stage: Usd.Stage, path: str, size: float, count: int, z: float = 0.0, x0: float = 0.0,
                     y0: float = 0.0) -> np.ndarray:
    """Define a ``size x size`` square plane at height ``z`` from ``(x0, y0)`` with ``count x count`` vertices.

    Quads with vertex ``st`` over [0, 1], facing +Z; for tests, benchmarks and quick looks.
    Returns the points.
    """
    t = np.linspace(0.0, 1.0, count)
    xx, yy = np.meshgrid(t, t)
    pts = np.stack([x0 + xx.ravel() * size, y0 + yy.ravel() * size, np.full(xx.size, z)], axis=1)
    i = np.arange(count - 1)
    ii, jj = np.meshgrid(i, i)
    v = (jj * count + ii).ravel()
    quads = np.stack([v, v + 1, v + count + 1, v + count], axis=1)
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr([4] * len(quads))
    mesh.CreateFaceVertexIndicesAttr(quads.ravel().tolist())
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    st.Set(Vt.Vec2fArray.FromNumpy(np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float32)))
    return pts


def animated_shot(folder, frames: tuple[int, int] = (1, 4), count: int = 30, size_mm: float = 40.0,
                  dome_switch: int | None = None, material_size: int = 16, deform: bool = False) -> str:
    """Write a small animated shot in ``folder`` and return the path of its ``shot.usda``.

    A ``size_mm`` plane of ``count x count`` vertices carrying the demo wax
    (:func:`subedit.model.analytic.demo_material`, in ``wax.usda`` with its textures), a distant key
    light turning over ``frames`` (every frame differs), a perspective camera above, and a dome whose
    latlong texture is ``dome_a.exr`` and, from frame ``dome_switch`` on, ``dome_b.exr`` (a
    time-sampled asset: only those frames depend on that file). With ``deform`` the plane's points are
    time-sampled too, a travelling ripple of 2 % of ``size_mm``, so that every frame has geometry of
    its own (nothing of the device scene carries over). For the farm's tests and benchmarks.
    """
    from pathlib import Path

    from ..io import textures
    from ..model import analytic
    from ..usd import material_io

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    material_io.write_material(analytic.demo_material(material_size, material_size), folder / "wax.usda", name="Wax")
    for name, level in (("dome_a.exr", 0.05), ("dome_b.exr", 0.08)):
        sky = np.full((8, 16, 3), level, np.float32)
        sky[:4] *= np.array([0.6, 0.8, 1.4], np.float32)  # a bluer upper half: the dome is not uniform
        textures.write_rgb(folder / name, sky)
    path = folder / "shot.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    stage.SetStartTimeCode(frames[0])
    stage.SetEndTimeCode(frames[1])
    flat = define_grid_mesh(stage, "/Plane", size_mm, count, x0=-size_mm / 2, y0=-size_mm / 2)
    if deform:
        points = UsdGeom.Mesh(stage.GetPrimAtPath("/Plane")).GetPointsAttr()
        for f in range(frames[0], frames[1] + 1):
            ripple = flat.copy()
            ripple[:, 2] = 0.02 * size_mm * np.sin(2.0 * np.pi * (flat[:, 0] / size_mm + 0.1 * (f - frames[0])))
            points.Set(Vt.Vec3fArray.FromNumpy(ripple.astype(np.float32)), f)
    material = UsdShade.Material.Define(stage, "/Looks/Wax")
    material.GetPrim().GetReferences().AddReference("./wax.usda")
    UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/Plane")).Bind(material)
    key = UsdLux.DistantLight.Define(stage, "/Key")
    key.CreateIntensityAttr(3.0)
    key.CreateNormalizeAttr(True)
    turn = key.AddRotateXYZOp()
    for f in range(frames[0], frames[1] + 1):
        turn.Set(Gf.Vec3f(20.0 + 5.0 * (f - frames[0]), 10.0, 0.0), f)
    dome = UsdLux.DomeLight.Define(stage, "/Dome")
    texture = dome.CreateTextureFileAttr()
    texture.Set(Sdf.AssetPath("./dome_a.exr"), frames[0])
    if dome_switch is not None:
        texture.Set(Sdf.AssetPath("./dome_b.exr"), dome_switch)
    camera = UsdGeom.Camera.Define(stage, "/Camera")
    camera.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 1.6 * size_mm))
    camera.CreateFocalLengthAttr(35.0)
    camera.CreateHorizontalApertureAttr(36.0)
    camera.CreateVerticalApertureAttr(36.0)
    camera.CreateClippingRangeAttr(Gf.Vec2f(1.0, 10.0 * size_mm))
    stage.GetRootLayer().Save()
    return str(path)
