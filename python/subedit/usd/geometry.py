"""Meshes of a composed stage as world-space triangle arrays for the renderer.

See :mod:`subedit.usd.scene` for the conventions (row-vector matrices, fan triangulation with
consistent winding, normals, ``st``, ``displayColor`` and split vertices, GeomSubset bindings,
binding purposes, subdivision). A mesh is read in two steps: its authored polygons as a
:class:`Cage` (what a subdivision scheme refines, :mod:`subedit.mesh.subdivision`), then the
cage triangulated in world space into one :class:`Mesh` per material assignment.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from pxr import Gf, Usd, UsdGeom, UsdShade

from ..errors import InputError

DEFAULT_TIME = Usd.TimeCode.Default()
_PER_VERTEX = (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying)

#: ``materialBindingPurposes`` when the render settings author none: a ``full`` binding wins,
#: else the all-purpose one ("" is ``UsdShade.Tokens.allPurpose``).
DEFAULT_BINDING_PURPOSES = ("full", "")

#: GeomSubset family whose subsets carry material bindings.
MATERIAL_BIND = "materialBind"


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
    the bound material's prim path or None, ``color`` (V, 3) float32 the ``displayColor`` or None
    when not authored. ``path`` is the mesh prim's, a GeomSubset's for the faces of a
    ``materialBind`` subset, and ``PATH[i]`` for instance ``i`` of a PointInstancer prototype.
    ``subdivision`` is the authored scheme and ``levels`` the refinement applied (0: the cage).
    """

    path: str
    points: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    st: np.ndarray | None = None
    material: str | None = None
    color: np.ndarray | None = None
    subdivision: str = "none"
    levels: int = 0


@dataclass(frozen=True)
class Cage:
    """A mesh's authored polygons in its own space, as a subdivision scheme refines them:
    ``points`` (V, 3) float64, ``counts`` (F,), ``indices`` (FV,) int64, ``attributes`` name ->
    (FV, k) per face-vertex values (``st``, ``displayColor``), ``parent`` (F,) the authored face of
    each face (None: themselves), ``creases`` (K, 2) vertex pairs with ``crease_sharpness`` (K,),
    ``corners`` (C,) with ``corner_sharpness`` (C,), ``boundary`` the ``interpolateBoundary``."""

    points: np.ndarray
    counts: np.ndarray
    indices: np.ndarray
    attributes: dict = field(default_factory=dict)
    parent: np.ndarray | None = None
    creases: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    crease_sharpness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    corners: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    corner_sharpness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    boundary: str = "edgeAndCorner"

    def faces_parent(self) -> np.ndarray:
        """The authored face of every face."""
        return self.parent if self.parent is not None else np.arange(len(self.counts))


@dataclass(frozen=True)
class Refinement:
    """What a refinement hook is told about a subdivision mesh: its ``path``, ``scheme``, the
    ``materials`` bound to its faces and ``world_scale``, the largest factor its world transforms
    (every instance's, for a prototype) scale lengths by."""

    path: str
    scheme: str
    materials: tuple
    world_scale: float


#: ``refine(cage, refinement) -> (cage, levels)``: subdivides a cage (the render layer passes
#: :func:`subedit.mesh.subdivision` at the shading-point spacing); None uses cages as authored.
RefineHook = Callable[[Cage, Refinement], tuple[Cage, int]]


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
    acc = np.zeros((len(p), 3))
    np.add.at(acc, indices, np.repeat(fn, counts, axis=0))
    return normalise(acc)


def _face_varying(path: str, name: str, pv: UsdGeom.Primvar, time, counts: np.ndarray, indices: np.ndarray,
                  npoints: int, width: int) -> np.ndarray:
    """A primvar of any interpolation as per-face-vertex values (FV, width)."""
    values = np.array(pv.ComputeFlattened(time), dtype=np.float64).reshape(-1, width)
    interp = pv.GetInterpolation()
    if interp == UsdGeom.Tokens.constant:
        if len(values) < 1:
            raise InputError(f"{path}: constant primvars:{name} has no value")
        return np.repeat(values[:1], len(indices), axis=0)
    if interp in _PER_VERTEX:
        if len(values) != npoints:
            raise InputError(f"{path}: primvars:{name} has {len(values)} values for {npoints} points")
        return values[indices]
    if interp == UsdGeom.Tokens.uniform:
        if len(values) != len(counts):
            raise InputError(f"{path}: uniform primvars:{name} has {len(values)} values for {len(counts)} faces")
        return np.repeat(values, counts, axis=0)
    if len(values) != len(indices):
        raise InputError(f"{path}: faceVarying primvars:{name} has {len(values)} values for "
                         f"{len(indices)} face vertices")
    return values


def read_cage(prim: Usd.Prim, time=DEFAULT_TIME) -> Cage:
    """A ``UsdGeom.Mesh``'s authored polygons, creases, corners and ``st``/``displayColor``
    (as per-face-vertex values), checked."""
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
    attributes = {}
    for name, width in (("st", 2), ("displayColor", 3)):
        pv = _primvar(prim, name)
        if pv is not None:
            attributes[name] = _face_varying(path, name, pv, time, counts, indices, len(points), width)

    def ints(attr) -> np.ndarray:
        return np.array(attr.Get(time) or [], dtype=np.int64)

    def floats(attr) -> np.ndarray:
        return np.array(attr.Get(time) or [], dtype=np.float64)

    crease_idx, lengths, sharp = ints(mesh.GetCreaseIndicesAttr()), ints(mesh.GetCreaseLengthsAttr()), \
        floats(mesh.GetCreaseSharpnessesAttr())
    creases, crease_s = np.zeros((0, 2), np.int64), np.zeros(0)
    if len(crease_idx):
        if lengths.sum() != len(crease_idx) or np.any(lengths < 2) or len(sharp) not in (len(lengths),
                                                                                          int((lengths - 1).sum())):
            raise InputError(f"{path}: creaseIndices, creaseLengths and creaseSharpnesses do not agree")
        if crease_idx.min() < 0 or crease_idx.max() >= len(points):
            raise InputError(f"{path}: creaseIndices out of range [0, {len(points)})")
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        pairs, per_edge = [], []
        for c, (s, n) in enumerate(zip(starts, lengths, strict=True)):
            run = crease_idx[s:s + n]
            pairs.append(np.stack([run[:-1], run[1:]], axis=1))
            # One sharpness per crease, or one per crease edge.
            per_edge.append(np.full(n - 1, sharp[c]) if len(sharp) == len(lengths)
                            else sharp[int((lengths[:c] - 1).sum()):int((lengths[:c + 1] - 1).sum())])
        creases, crease_s = np.concatenate(pairs), np.concatenate(per_edge)
    corners, corner_s = ints(mesh.GetCornerIndicesAttr()), floats(mesh.GetCornerSharpnessesAttr())
    if len(corners) != len(corner_s) or (len(corners) and (corners.min() < 0 or corners.max() >= len(points))):
        raise InputError(f"{path}: cornerIndices and cornerSharpnesses do not agree")
    boundary = str(mesh.GetInterpolateBoundaryAttr().Get(time) or UsdGeom.Tokens.edgeAndCorner)
    return Cage(points=points, counts=counts, indices=indices, attributes=attributes, creases=creases,
                crease_sharpness=crease_s, corners=corners, corner_sharpness=corner_s, boundary=boundary)


# ------------------------------------------------------------------------------------- bindings
def _binding_purpose(rel: Usd.Relationship) -> str:
    """The material purpose of a binding relationship ("" for all-purpose), from its name:
    ``material:binding[:PURPOSE]`` or ``material:binding:collection[:PURPOSE]:NAME``."""
    parts = rel.GetName().split(":")[2:]
    if parts[:1] == ["collection"]:
        parts = parts[1:-1]
    return parts[0] if parts and parts[0] in (UsdShade.Tokens.full, UsdShade.Tokens.preview) else ""


def bound_material(prim: Usd.Prim, purposes: tuple = DEFAULT_BINDING_PURPOSES) -> str | None:
    """The material bound to ``prim`` for the first of ``purposes`` that has a binding (as a
    render delegate resolves ``materialBindingPurposes``; "" the all-purpose binding), with
    ``UsdShade.MaterialBindingAPI.ComputeBoundMaterial``'s inheritance and strength rules."""
    api = UsdShade.MaterialBindingAPI(prim)
    for purpose in purposes:
        material, rel = api.ComputeBoundMaterial(purpose or UsdShade.Tokens.allPurpose)
        if material and (not purpose or _binding_purpose(rel) == purpose):
            return str(material.GetPath())
    return None


def face_materials(prim: Usd.Prim, nfaces: int, time=DEFAULT_TIME, purposes: tuple = DEFAULT_BINDING_PURPOSES
                   ) -> tuple[np.ndarray, list[tuple[str, str | None]]]:
    """Per authored face, which assignment it belongs to (an index into the returned list of
    ``(path, material)``): 0 the mesh's own binding, then one per GeomSubset of the
    ``materialBind`` family. Overlapping subsets, indices out of range and subsets of other
    element types are errors."""
    path = str(prim.GetPath())
    groups = [(path, bound_material(prim, purposes))]
    owner = np.zeros(nfaces, np.int64)
    subsets = UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets()
    for subset in subsets:
        sub_path = str(subset.GetPath())
        if subset.GetElementTypeAttr().Get() != UsdGeom.Tokens.face:
            raise InputError(f"{sub_path}: a materialBind GeomSubset must have elementType face")
        faces = np.array(subset.GetIndicesAttr().Get(time) or [], dtype=np.int64)
        if len(faces) and (faces.min() < 0 or faces.max() >= nfaces):
            raise InputError(f"{sub_path}: subset indices out of range [0, {nfaces})")
        taken = faces[owner[faces] != 0]
        if len(taken):
            other = groups[owner[taken[0]]][0]
            raise InputError(f"{sub_path}: face {taken[0]} is also in {other} (materialBind subsets must not "
                             "overlap)")
        groups.append((sub_path, bound_material(subset.GetPrim(), purposes)))
        owner[faces] = len(groups) - 1
    return owner, groups


# --------------------------------------------------------------------------------- triangulation
def unique_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(keys, axis=0, return_index=True, return_inverse=True)`` for a 2-d float array: the
    same rows in the same (lexicographic) order, first occurrences and inverse. Each column is ranked
    on its own and the ranks combined into one integer per row, whose 1-d sort is many times faster
    than sorting rows as structured records (a stable ``np.lexsort`` where the code would overflow)."""
    code = np.zeros(len(keys), np.int64)
    span = 1
    for column in keys.T:
        values, rank = np.unique(column, return_inverse=True)
        span *= max(len(values), 1)
        if span >= 2 ** 62:
            break
        code = code * len(values) + rank.reshape(-1)
    else:
        _, first, inverse = np.unique(code, return_index=True, return_inverse=True)
        return keys[first], first, inverse.reshape(-1)
    order = np.lexsort(keys.T[::-1])  # the first column most significant, ties in input order (stable)
    ranked = keys[order]
    new = np.ones(len(keys), bool)
    new[1:] = np.any(ranked[1:] != ranked[:-1], axis=1)
    inverse = np.empty(len(keys), np.int64)
    inverse[order] = np.cumsum(new) - 1
    return ranked[new], order[new], inverse


def _triangulate(path: str, prim: Usd.Prim, cage: Cage, m: np.ndarray, time, refined: bool) -> dict:
    """The cage in world space as welded triangles: points, triangles, normals, st, color and the
    authored face of each triangle."""
    mesh = UsdGeom.Mesh(prim)
    counts, indices = cage.counts, cage.indices
    world = transform_points(cage.points, m)
    fv_tris, face_of_tri = _fan(counts)
    flip = (mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded) != (np.linalg.det(m[:3, :3]) < 0)
    if flip:
        fv_tris = fv_tris[:, [0, 2, 1]]
    tris = indices[fv_tris]  # point indices

    npv = _primvar(prim, "normals")
    authored = None
    if not refined:  # a refined surface's normals are its own, not the cage's
        if npv is not None and npv.GetInterpolation() in _PER_VERTEX:
            authored = np.array(npv.ComputeFlattened(time), dtype=np.float64).reshape(-1, 3)
        elif npv is None and mesh.GetNormalsAttr().HasValue() and mesh.GetNormalsInterpolation() in _PER_VERTEX:
            authored = np.array(mesh.GetNormalsAttr().Get(time), dtype=np.float64).reshape(-1, 3)
    if authored is not None:
        if len(authored) != len(cage.points):
            raise InputError(f"{path}: {len(authored)} vertex normals for {len(cage.points)} points")
        inv_t = np.linalg.inv(m[:3, :3]).T  # row vectors: n' = n @ (M^-1)^T
        normals = normalise(authored @ inv_t)
    else:
        normals = _vertex_normals(world, tris, face_of_tri, counts, indices)

    st = color = None
    if cage.attributes:
        # One output vertex per distinct (point, st, color) corner: corners sharing a point and its
        # values stay welded, a UV seam or a colour border duplicates the point.
        names = [n for n in ("st", "displayColor") if n in cage.attributes]
        keys = np.concatenate([indices[:, None].astype(np.float64)] + [cage.attributes[n] for n in names], axis=1)
        uniq, first, inverse = unique_rows(keys)
        src = indices[first]
        world, normals = world[src], normals[src]
        tris = inverse[fv_tris]
        column = 1
        for n in names:
            width = cage.attributes[n].shape[1]
            values = uniq[:, column:column + width]
            column += width
            st, color = (values, color) if n == "st" else (st, values)
    return {"points": world, "triangles": tris, "normals": normals, "st": st, "color": color,
            "face": cage.faces_parent()[face_of_tri]}


def _piece(path: str, tri: dict, keep: np.ndarray, material: str | None, scheme: str, levels: int) -> Mesh:
    """The triangles ``keep`` of a triangulation as one Mesh, with only the vertices they use."""
    tris = tri["triangles"][keep]
    used, local = np.unique(tris.reshape(-1), return_inverse=True)

    def take(a):
        return None if a is None else a[used].astype(np.float32)

    return Mesh(path=path, points=tri["points"][used].astype(np.float32),
                triangles=local.reshape(-1, 3).astype(np.int32), normals=tri["normals"][used].astype(np.float32),
                st=take(tri["st"]), material=material, color=take(tri["color"]), subdivision=scheme, levels=levels)


def read_meshes(prim: Usd.Prim, time=DEFAULT_TIME, xform_cache: UsdGeom.XformCache | None = None,
                purposes: tuple = DEFAULT_BINDING_PURPOSES, refine: RefineHook | None = None,
                world: np.ndarray | None = None, world_scale: float | None = None) -> list[Mesh]:
    """One ``UsdGeom.Mesh`` as world-space triangle meshes, one per material assignment: the
    mesh's binding for faces outside ``materialBind`` subsets, each subset's for its faces
    (binding ``purposes`` in order). A subdivision surface is refined by ``refine`` first.
    ``world`` replaces the prim's local-to-world matrix (a prototype's, for instancing) and
    ``world_scale`` the length scale told to ``refine``."""
    path = str(prim.GetPath())
    cage = read_cage(prim, time)
    owner, groups = face_materials(prim, len(cage.counts), time, purposes)
    m = world if world is not None else matrix((xform_cache or UsdGeom.XformCache(time)).GetLocalToWorldTransform(prim))
    scheme = str(UsdGeom.Mesh(prim).GetSubdivisionSchemeAttr().Get(time) or UsdGeom.Tokens.catmullClark)
    levels = 0
    if scheme != UsdGeom.Tokens.none and refine is not None:
        scale = world_scale if world_scale is not None else abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0)
        info = Refinement(path=path, scheme=scheme, materials=tuple(g[1] for g in groups), world_scale=scale)
        cage, levels = refine(cage, info)
    tri = _triangulate(path, prim, cage, m, time, levels > 0)
    group_of_tri = owner[tri["face"]]
    meshes = []
    for k, (piece_path, material) in enumerate(groups):
        keep = np.flatnonzero(group_of_tri == k)
        if len(keep) or (k == 0 and len(groups) == 1):
            meshes.append(_piece(piece_path, tri, keep, material, scheme, levels))
    return meshes


def read_mesh(prim: Usd.Prim, time=DEFAULT_TIME, xform_cache: UsdGeom.XformCache | None = None) -> Mesh:
    """Triangulate one ``UsdGeom.Mesh`` into world space, whole, with the mesh's own binding (its
    authored cage: no subdivision; :func:`read_meshes` splits it by GeomSubset and refines it)."""
    cage = read_cage(prim, time)
    m = matrix((xform_cache or UsdGeom.XformCache(time)).GetLocalToWorldTransform(prim))
    tri = _triangulate(str(prim.GetPath()), prim, cage, m, time, False)
    scheme = str(UsdGeom.Mesh(prim).GetSubdivisionSchemeAttr().Get(time) or UsdGeom.Tokens.catmullClark)
    return _piece(str(prim.GetPath()), tri, np.arange(len(tri["triangles"])), bound_material(prim), scheme, 0)


def transformed(mesh: Mesh, m: np.ndarray, path: str) -> Mesh:
    """``mesh`` moved by the row-vector matrix ``m`` (normals by its inverse transpose; the winding
    reversed when ``m`` mirrors), renamed ``path``: one instance of a prototype."""
    tris = mesh.triangles if np.linalg.det(m[:3, :3]) >= 0 else mesh.triangles[:, [0, 2, 1]]
    normals = normalise(mesh.normals.astype(np.float64) @ np.linalg.inv(m[:3, :3]).T)
    return replace(mesh, path=path, points=transform_points(mesh.points.astype(np.float64), m).astype(np.float32),
                   triangles=np.ascontiguousarray(tris), normals=normals.astype(np.float32))
