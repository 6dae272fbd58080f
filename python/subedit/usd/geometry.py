"""Meshes of a composed stage as world-space triangle arrays for the renderer.

See :mod:`subedit.usd.scene` for the conventions (row-vector matrices, fan triangulation with
consistent winding, normals, ``st`` and split vertices).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Gf, Usd, UsdGeom, UsdShade

from ..errors import InputError

DEFAULT_TIME = Usd.TimeCode.Default()
_PER_VERTEX = (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying)


def matrix(m: Gf.Matrix4d) -> np.ndarray:
    return np.array(m, dtype=np.float64).reshape(4, 4)


def transform_points(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3] + m[3, :3]


def normalise(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


# --------------------------------------------------------------------------------------- meshes
@dataclass
class Mesh:
    """One triangulated mesh in world space.

    ``points`` (V, 3) float32, ``triangles`` (T, 3) int32 (counter-clockwise seen from the normal
    side), ``normals`` (V, 3) float32 unit vectors, ``st`` (V, 2) float32 or None, ``material``
    the bound material's prim path or None.
    """

    path: str
    points: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    st: np.ndarray | None = None
    material: str | None = None


def _primvar(prim: Usd.Prim, name: str) -> UsdGeom.Primvar | None:
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    return pv if pv and pv.HasValue() else None


def _fan(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangulation: face-vertex indices (into the face-vertex list) of each triangle, and
    the face of each triangle."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    face = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    s = starts[face]
    return np.stack([s, s + k + 1, s + k + 2], axis=1), face


def _vertex_normals(points: np.ndarray, tris: np.ndarray, face_of_tri: np.ndarray, counts: np.ndarray,
                    indices: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals: each face's area vector (the sum of its fan triangles'
    cross products, so independent of the triangulation) is added to each of its vertices."""
    p = points.astype(np.float64)
    tn = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])  # 2 x area x n
    fn = np.zeros((len(counts), 3))
    np.add.at(fn, face_of_tri, tn)
    acc = np.zeros_like(p)
    np.add.at(acc, indices, np.repeat(fn, counts, axis=0))
    return normalise(acc)


def read_mesh(prim: Usd.Prim, time=DEFAULT_TIME, xform_cache: UsdGeom.XformCache | None = None
              ) -> Mesh:
    """Triangulate one ``UsdGeom.Mesh`` into world space (see the module notes)."""
    path = str(prim.GetPath())
    mesh = UsdGeom.Mesh(prim)
    points = np.array(mesh.GetPointsAttr().Get(time) or [], dtype=np.float64).reshape(-1, 3)
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get(time) or [], dtype=np.int64)
    indices = np.array(mesh.GetFaceVertexIndicesAttr().Get(time) or [], dtype=np.int64)
    if len(points) == 0 or len(counts) == 0:
        raise InputError(f"{path}: mesh has no points or no faces")
    if np.any(counts < 3):
        raise InputError(f"{path}: faceVertexCounts holds a face of fewer than 3 vertices")
    if int(counts.sum()) != len(indices):
        raise InputError(f"{path}: faceVertexCounts sum to {int(counts.sum())} but there are "
                         f"{len(indices)} faceVertexIndices")
    if indices.min() < 0 or indices.max() >= len(points):
        raise InputError(f"{path}: faceVertexIndices out of range [0, {len(points)}) "
                         f"(min {indices.min()}, max {indices.max()})")

    cache = xform_cache or UsdGeom.XformCache(time)
    m = matrix(cache.GetLocalToWorldTransform(prim))
    world = transform_points(points, m)

    fv_tris, face_of_tri = _fan(counts)
    flip = (mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded) != (np.linalg.det(m[:3, :3]) < 0)
    if flip:
        fv_tris = fv_tris[:, [0, 2, 1]]
    tris = indices[fv_tris]  # point indices

    normals = None
    npv = _primvar(prim, "normals")
    if npv is not None and npv.GetInterpolation() in _PER_VERTEX:
        authored = np.array(npv.ComputeFlattened(time), dtype=np.float64).reshape(-1, 3)
    elif npv is None and mesh.GetNormalsAttr().HasValue() and mesh.GetNormalsInterpolation() in _PER_VERTEX:
        authored = np.array(mesh.GetNormalsAttr().Get(time), dtype=np.float64).reshape(-1, 3)
    else:
        authored = None
    if authored is not None:
        if len(authored) != len(points):
            raise InputError(f"{path}: {len(authored)} vertex normals for {len(points)} points")
        inv_t = np.linalg.inv(m[:3, :3]).T  # row vectors: n' = n @ (M^-1)^T
        normals = normalise(authored @ inv_t)
    else:
        normals = _vertex_normals(world, tris, face_of_tri, counts, indices)

    st = None
    spv = _primvar(prim, "st")
    if spv is not None:
        values = np.array(spv.ComputeFlattened(time), dtype=np.float64).reshape(-1, 2)
        interp = spv.GetInterpolation()
        if interp in _PER_VERTEX or interp == UsdGeom.Tokens.constant:
            if interp == UsdGeom.Tokens.constant:
                values = np.repeat(values[:1], len(points), axis=0)
            if len(values) != len(points):
                raise InputError(f"{path}: primvars:st has {len(values)} values for {len(points)} points")
            st = values
        else:
            if interp == UsdGeom.Tokens.uniform:
                if len(values) != len(counts):
                    raise InputError(f"{path}: uniform primvars:st has {len(values)} values for "
                                     f"{len(counts)} faces")
                values = np.repeat(values, counts, axis=0)
            if len(values) != len(indices):
                raise InputError(f"{path}: faceVarying primvars:st has {len(values)} values for "
                                 f"{len(indices)} face vertices")
            # One output vertex per distinct (point, st) corner.
            keys = np.concatenate([indices[:, None].astype(np.float64), values], axis=1)
            uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
            inverse = inverse.reshape(-1)
            src = uniq[:, 0].astype(np.int64)
            world, normals, st = world[src], normals[src], uniq[:, 1:]
            tris = inverse[fv_tris]

    binding = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
    material = str(binding.GetPath()) if binding else None
    return Mesh(path=path, points=world.astype(np.float32), triangles=tris.astype(np.int32),
                normals=normals.astype(np.float32),
                st=None if st is None else st.astype(np.float32), material=material)


# --------------------------------------------------------------------------------------- lights
