"""Small scenes for tests, benchmarks and quick looks (never imported by the library)."""

from __future__ import annotations

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt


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
