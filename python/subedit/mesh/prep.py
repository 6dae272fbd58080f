"""Mesh preparation for the renderer (DESIGN.md sections 5 and 8): an OBJ, PLY or STL file made
into a clean, isotropically tessellated ``UsdGeom.Mesh`` layer with texture coordinates.

:func:`prepare_mesh` runs five steps, all geometry work in pymeshlab filters:

1. **load** the file (pymeshlab triangulates polygons on import);
2. **clean**: remove duplicate vertices, merge vertices closer than
   :data:`CLOSE_VERTEX_FRACTION` of the bounding-box diagonal, remove duplicate faces, null
   (zero-area) faces and unreferenced vertices, repair non-manifold edges (removing faces) and
   non-manifold vertices (splitting them);
3. **remesh** with ``meshing_isotropic_explicit_remeshing`` to an absolute target edge length
   (in the mesh's units). The target is an upper bound on the mean edge length, the renderer's
   rule (:data:`subedit.model.material.EDGE_FRACTION`): the remesher lands within a few per cent either
   side of its aim, so it aims 3 % low and, when the mean still comes out above the target, redoes
   the pass from the cleaned mesh aiming lower by the measured ratio. Finer input is coarsened:
   the scene needs this density, no more;
4. **uv**: ``planar`` (per vertex: projection along the axis of the smallest bounding-box extent,
   the other two axes scaled together into [0, 1]), ``box`` (per face corner: each face projected
   along the dominant axis of its normal; the faces of each of the six directions are split into
   edge-connected islands, since one direction's faces overlap on concave meshes, and the islands
   are shelf-packed into the unit square with a gutter, all at one texel density) or ``atlas``
   (per face corner: pymeshlab's ``generate_voronoi_atlas_parametrization``, chosen over the
   trivial per-triangle atlas because its charts keep neighbouring points neighbours in the
   texture and split few vertices: a Voronoi partition into disk-like regions, each flattened and
   packed by MeshLab. It is randomised, and on coarse meshes a chart can fold or overlap itself
   (a few per cent of its texels, seen on the bunny at 40 mm edges), so each result is checked -
   no flipped triangle, no texel centre of a :data:`OVERLAP_TEXELS` grid covered twice - and redone
   with other region counts, falling back to ``box`` islands if none passes);
5. **write** the mesh (points, faces, ``primvars:normals`` per vertex, angle-weighted,
   ``primvars:st`` per vertex or indexed faceVarying, extent, ``subdivisionScheme = none``) as the
   default prim of a new layer with ``metersPerUnit`` of the input's units and ``upAxis = Y``,
   written atomically. The input file is only read.

The target comes from an edge length in mm or from a SubEdit material:
``EDGE_FRACTION * min(range * scale)`` over its materials, the coarsest length the rule allows.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pymeshlab
from pxr import Sdf, Tf, Usd, UsdGeom, Vt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import InputError
from ..model.material import EDGE_FRACTION
from ..usd import material_io, stage_io

#: Input formats read (pymeshlab's importers).
EXTENSIONS = (".obj", ".ply", ".stl")
#: Output layer formats (``Sdf.Layer.Export`` picks the format from the extension).
OUTPUT_EXTENSIONS = (".usda", ".usdc", ".usd")
#: ``--units``: metres per unit of the input's coordinates (and of the output stage).
UNITS = {"mm": 0.001, "cm": 0.01, "m": 1.0}
UV_METHODS = ("planar", "box", "atlas")
STEPS = ("load", "clean", "remesh", "uv", "write")

#: Refuse targets that would need more vertices than this (a typo in the units or the edge length).
MAX_VERTICES = 5_000_000
#: Refuse targets so coarse that fewer vertices than an icosahedron's would remain.
MIN_VERTICES = 12
#: Vertices closer than this fraction of the bounding-box diagonal are merged (export round-off).
CLOSE_VERTEX_FRACTION = 1.0e-6
#: Remeshing iterations per pass (pymeshlab's default; the mean edge settles within ~10).
REMESH_ITERATIONS = 10
#: The first pass aims this far below the target: its mean edge lands within 0.92-1.03 of its aim
#: (measured on spheres, cubes and the bunny), so most meshes need one pass.
REMESH_FIRST_AIM = 0.97
#: A pass whose mean edge exceeds the target is redone aiming lower by the measured ratio and then
#: by these margins in turn (growing, since a mesh whose edges all lie within 4/5..4/3 of the aim
#: is left as it is and only a clearly lower aim changes it).
REMESH_MARGINS = (0.01, 0.05, 0.10)
#: Voronoi region counts tried in turn for ``atlas`` (the filter is randomised, so repeats help). On
#: the bunny at 40 mm edges (1548 faces) 200 and 100 regions pass 3 and 2 times in 4 (50 and 800
#: never, 400 one in 3); from 20 mm on, both pass nearly always.
ATLAS_REGIONS = (200, 100, 200, 100, 200, 100)
#: Texels per side of the grid on which charts are checked for overlap: an overlap that no centre
#: of it sees is smaller than a texel of any SubEdit texture here (the largest are 260 texels).
OVERLAP_TEXELS = 1024
#: Gutter around each packed ``box`` island, as a fraction of the square root of the islands' area.
BOX_GUTTER = 0.01


@dataclass
class MeshResult:
    """What :func:`prepare_mesh` did: sizes before and after, the target and what was achieved.

    Lengths ending in ``_mm`` are millimetres; ``cleaning`` counts what each cleaning filter
    removed or split; ``uv_detail`` says which parameterisation was used; ``seconds`` is per step;
    ``warnings`` are for the user (a fallback taken, overlapping box islands).
    """

    input: str
    output: str
    prim: str
    units: str
    meters_per_unit: float
    target_edge_mm: float
    target_from: str
    vertices_before: int
    faces_before: int
    mean_edge_before_mm: float
    vertices_after: int
    faces_after: int
    mean_edge_mm: float
    remesh_passes: int
    uv: str
    uv_detail: str
    cleaning: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        """JSON-ready summary (``subedit mesh --json``)."""
        return asdict(self)


# --------------------------------------------------------------------------- pymeshlab helpers
def _absolute(value: float):
    """An absolute (not bounding-box percentage) length parameter: ``PureValue`` since pymeshlab
    2022.2, ``AbsoluteValue`` before."""
    cls = getattr(pymeshlab, "PureValue", None) or pymeshlab.AbsoluteValue
    return cls(float(value))


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def load_mesh(path: str | os.PathLike) -> pymeshlab.MeshSet:
    """Read an OBJ, PLY or STL file into a new MeshSet; :class:`InputError` names the file and problem."""
    path = Path(path)
    if path.suffix.lower() not in EXTENSIONS:
        raise InputError(f"{path}: unsupported mesh format {path.suffix or '(none)'!r} "
                         f"(expected one of {', '.join(EXTENSIONS)})")
    if not path.is_file():
        raise InputError(f"{path}: mesh file not found")
    ms = pymeshlab.MeshSet()
    cwd = os.getcwd()
    try:
        ms.load_new_mesh(str(path))
    except pymeshlab.PyMeshLabException as exc:
        raise InputError(f"{path}: cannot read mesh ({_one_line(exc)[:300]})") from exc
    finally:
        # A failed load leaves the process in the file's folder (MeshLab changes directory to load),
        # which would move every relative path after it, the output's included.
        os.chdir(cwd)
    mesh = ms.current_mesh()
    if mesh.vertex_number() == 0 or mesh.face_number() == 0:
        raise InputError(f"{path}: mesh has no faces ({mesh.vertex_number()} vertices, {mesh.face_number()} faces)")
    return ms


def _arrays(mesh: pymeshlab.Mesh) -> tuple[np.ndarray, np.ndarray]:
    # Copies: pymeshlab's matrices view memory that dies with their MeshSet.
    return np.array(mesh.vertex_matrix(), np.float64), np.array(mesh.face_matrix(), np.int64)


def mean_edge_length(points: np.ndarray, faces: np.ndarray) -> float:
    """Mean length of the triangles' edges, each triangle counting its three (as the renderer measures)."""
    p = np.asarray(points, np.float64)
    f = np.asarray(faces)
    return float(np.mean([np.linalg.norm(p[f[:, a]] - p[f[:, b]], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))]))


def surface_area(points: np.ndarray, faces: np.ndarray) -> float:
    """Total triangle area."""
    p = np.asarray(points, np.float64)
    return float(0.5 * np.linalg.norm(np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]]),
                                      axis=1).sum())


def estimated_vertices(area: float, edge: float) -> float:
    """Vertices of a closed mesh of equilateral triangles of side ``edge`` covering ``area``
    (``F = 2 V``, each face ``sqrt(3) / 4 edge^2``)."""
    return 2.0 * area / (math.sqrt(3.0) * edge * edge)


def clean(ms: pymeshlab.MeshSet) -> dict[str, int]:
    """Run the cleaning filters on the current mesh; returns how many vertices or faces each changed."""
    diag = ms.current_mesh().bounding_box().diagonal()
    steps: list[tuple[str, str, Callable[[], object]]] = [
        ("duplicate_vertices", "v", ms.meshing_remove_duplicate_vertices),
        ("close_vertices", "v", lambda: ms.meshing_merge_close_vertices(
            threshold=_absolute(CLOSE_VERTEX_FRACTION * diag))),
        ("duplicate_faces", "f", ms.meshing_remove_duplicate_faces),
        ("null_faces", "f", ms.meshing_remove_null_faces),
        ("unreferenced_vertices", "v", ms.meshing_remove_unreferenced_vertices),
        ("non_manifold_edge_faces", "f", lambda: ms.meshing_repair_non_manifold_edges(method="Remove Faces")),
        ("non_manifold_vertices", "v", ms.meshing_repair_non_manifold_vertices),
        # Faces removed at non-manifold edges can leave vertices behind.
        ("unreferenced_vertices_after_repair", "v", ms.meshing_remove_unreferenced_vertices),
    ]
    counts = {}
    for name, what, run in steps:
        mesh = ms.current_mesh()
        before = mesh.vertex_number() if what == "v" else mesh.face_number()
        run()
        mesh = ms.current_mesh()
        after = mesh.vertex_number() if what == "v" else mesh.face_number()
        counts[name] = abs(before - after)  # splitting non-manifold vertices adds vertices
    return counts


def _remesh_pass(points: np.ndarray, faces: np.ndarray, target: float) -> pymeshlab.MeshSet:
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points, face_matrix=faces))
    ms.meshing_isotropic_explicit_remeshing(targetlen=_absolute(target), iterations=REMESH_ITERATIONS)
    return ms


def remesh(points: np.ndarray, faces: np.ndarray, target: float) -> tuple[pymeshlab.MeshSet, float, int]:
    """Isotropic remeshing so the mean edge is at most ``target`` (mesh units) and close to it;
    returns the set holding the result, its mean edge and the number of passes run."""
    aim = REMESH_FIRST_AIM * target
    margins = iter(REMESH_MARGINS)
    passes = 0
    while True:
        ms = _remesh_pass(points, faces, aim)
        passes += 1
        mean = mean_edge_length(*_arrays(ms.current_mesh()))
        margin = next(margins, None)
        if mean <= target or margin is None:
            break
        # The remesher splits edges above 4/3 of its aim and collapses those below 4/5, so the mean
        # ends a few per cent off the aim by a ratio steady for a given surface: aim lower by that
        # ratio, from the cleaned mesh again (the result is already inside the band of a nearby aim).
        aim *= (target / mean) * (1.0 - margin)
    return ms, mean, passes


# --------------------------------------------------------------------------------------- UVs
def planar_st(points: np.ndarray) -> np.ndarray:
    """Per-vertex ``st``: projection along the axis of least bounding-box extent, both remaining
    axes scaled by one factor (no stretch) so the longer spans [0, 1]."""
    p = np.asarray(points, np.float64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    drop = int(np.argmin(hi - lo))
    u, v = (drop + 1) % 3, (drop + 2) % 3  # cyclic, so (u, v, drop) is right-handed: seen from +drop
    uv = (p[:, [u, v]] - lo[[u, v]]) / max(float((hi - lo)[[u, v]].max()), 1e-30)
    return np.clip(uv, 0.0, 1.0)


def _face_islands(faces: np.ndarray, label: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of faces sharing an edge and a label."""
    f = np.asarray(faces, np.int64)
    nf = len(f)
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    face = np.repeat(np.arange(nf), 3)
    keys = np.stack([np.minimum(a, b), np.maximum(a, b), label[face]], axis=1)
    order = np.lexsort(keys.T[::-1])
    k, fo = keys[order], face[order]
    same = np.all(k[1:] == k[:-1], axis=1)
    graph = coo_matrix((np.ones(int(same.sum())), (fo[:-1][same], fo[1:][same])), shape=(nf, nf))
    return connected_components(graph, directed=False)


def _shelf_pack(w: np.ndarray, h: np.ndarray, width: float) -> tuple[np.ndarray, float, float]:
    """Lower-left corners of rectangles put in rows (tallest first) of at most ``width``; and the
    layout's width and height."""
    pos = np.zeros((len(w), 2))
    x = y = row = used = 0.0
    for i in np.argsort(-h, kind="stable"):
        if x > 0.0 and x + w[i] > width:
            x, y, row = 0.0, y + row, 0.0
        pos[i] = (x, y)
        x += w[i]
        row = max(row, h[i])
        used = max(used, x)
    return pos, used, y + row


def _pack_islands(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, float]:
    """Offsets moving each island's box ``[lo, hi]`` to its packed place, and the scale into [0, 1]."""
    size = hi - lo
    gutter = BOX_GUTTER * math.sqrt(max(float((size[:, 0] * size[:, 1]).sum()), 1e-30))
    w, h = size[:, 0] + gutter, size[:, 1] + gutter
    side = math.sqrt(float((w * h).sum()))
    best = None
    # A few row widths around the square's side; keep the most square layout (least wasted texture).
    for width in sorted({max(float(w.max()), side * f) for f in (1.0, 1.1, 1.25, 1.4, 1.6)}):
        pos, lw, lh = _shelf_pack(w, h, width)
        if best is None or max(lw, lh) < best[1]:
            best = (pos, max(lw, lh))
    pos, extent = best
    return pos + 0.5 * gutter - lo, 1.0 / extent


def box_st(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Per-corner ``st`` ``(F, 3, 2)`` of the ``box`` projection and the number of islands packed."""
    p = np.asarray(points, np.float64)[np.asarray(faces)]  # (F, 3 corners, 3 coords)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    axis = np.argmax(np.abs(n), axis=1)
    positive = n[np.arange(len(n)), axis] >= 0.0
    count, island = _face_islands(faces, 2 * axis + (~positive))
    # Project along the axis onto the next two (cyclic) axes; negate u on the negative side so every
    # triangle keeps its counter-clockwise winding in st.
    u = np.take_along_axis(p, ((axis + 1) % 3)[:, None, None].repeat(3, axis=1), axis=2)[..., 0]
    v = np.take_along_axis(p, ((axis + 2) % 3)[:, None, None].repeat(3, axis=1), axis=2)[..., 0]
    uv = np.stack([np.where(positive[:, None], u, -u), v], axis=-1)
    lo = np.full((count, 2), np.inf)
    hi = np.full((count, 2), -np.inf)
    np.minimum.at(lo, island, uv.min(axis=1))
    np.maximum.at(hi, island, uv.max(axis=1))
    offset, scale = _pack_islands(lo, hi)
    return np.clip((uv + offset[island][:, None, :]) * scale, 0.0, 1.0), int(count)


def uv_signed_areas(st: np.ndarray) -> np.ndarray:
    """Signed area of each ``st`` triangle ``(F, 3, 2)``; positive when counter-clockwise."""
    e1, e2 = st[:, 1] - st[:, 0], st[:, 2] - st[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def uv_coverage(st: np.ndarray, texels: int = OVERLAP_TEXELS, budget: int = 1 << 22) -> np.ndarray:
    """How many ``st`` triangles ``(F, 3, 2)`` cover each texel centre of a ``texels`` square grid
    over [0, 1]^2, ``(texels, texels)`` (strictly inside, so an edge two triangles share counts once)."""
    t = np.asarray(st, np.float64) * texels
    first = np.clip(np.ceil(t.min(axis=1) - 0.5), 0, texels).astype(np.int64)
    last = np.clip(np.floor(t.max(axis=1) - 0.5), -1, texels - 1).astype(np.int64)
    span = np.maximum(last - first + 1, 0)
    cells = span[:, 0] * span[:, 1]
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    det = np.where(det == 0.0, np.inf, det)  # degenerate triangles cover nothing
    ends = np.cumsum(cells)
    count = np.zeros(texels * texels, np.int64)
    start = 0
    while start < len(t):  # triangles in chunks of about `budget` candidate texels
        stop = max(int(np.searchsorted(ends, ends[start] - cells[start] + budget, side="right")), start + 1)
        tri = np.repeat(np.arange(start, stop), cells[start:stop])
        local = np.arange(len(tri)) - np.repeat(ends[start:stop] - cells[start:stop], cells[start:stop])
        px = first[tri, 0] + local % np.maximum(span[tri, 0], 1)
        py = first[tri, 1] + local // np.maximum(span[tri, 0], 1)
        x, y = px + 0.5 - a[tri, 0], py + 0.5 - a[tri, 1]
        w1 = (x * (c[tri, 1] - a[tri, 1]) - y * (c[tri, 0] - a[tri, 0])) / det[tri]
        w2 = ((b[tri, 0] - a[tri, 0]) * y - (b[tri, 1] - a[tri, 1]) * x) / det[tri]
        inside = (w1 > 1e-9) & (w2 > 1e-9) & (w1 + w2 < 1.0 - 1e-9)
        count += np.bincount((py * texels + px)[inside], minlength=texels * texels)
        start = stop
    return count.reshape(texels, texels)


def overlapping_texels(st: np.ndarray) -> int:
    """Texels of the :data:`OVERLAP_TEXELS` grid covered by more than one ``st`` triangle."""
    return int((uv_coverage(st) > 1).sum())


def _valid_atlas(st: np.ndarray, faces: int) -> bool:
    # Flipped triangles are where a chart folds; a chart can also overlap itself without any flip
    # (its boundary wrapping round, e.g. at the bunny's ears), which only the coverage shows.
    return (len(st) == faces and bool(np.all(np.isfinite(st))) and st.min() >= 0.0 and st.max() <= 1.0
            and bool(np.all(uv_signed_areas(st) > 0.0)) and overlapping_texels(st) == 0)


def voronoi_atlas(points: np.ndarray, faces: np.ndarray) -> tuple[pymeshlab.MeshSet | None, int, int]:
    """A MeshSet whose current mesh is the Voronoi-atlas parameterisation of the triangle mesh, the
    region count that passed and the attempts made; ``None`` when no attempt passed the check."""
    for attempt, regions in enumerate(ATLAS_REGIONS, start=1):
        # A fresh set per attempt: the filter adds the atlas as a new mesh, here always id 1.
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points, face_matrix=faces))
        ms.generate_voronoi_atlas_parametrization(regionnum=regions, overlapflag=False)
        ms.set_current_mesh(ms.mesh_number() - 1)
        mesh = ms.current_mesh()
        if mesh.has_wedge_tex_coord() and _valid_atlas(
                np.array(mesh.wedge_tex_coord_matrix(), np.float64).reshape(-1, 3, 2), len(faces)):
            return ms, regions, attempt
    return None, 0, len(ATLAS_REGIONS)


# ---------------------------------------------------------------------------- target length
def material_edge_length(path: str | os.PathLike) -> tuple[float, str]:
    """``EDGE_FRACTION`` times the smallest scattering range (``range * scale``, mm) over the SubEdit
    materials of the layer at ``path``, and the prim that has it."""
    stage = stage_io.open_stage(path)
    prims = material_io.material_prims(stage)
    if not prims:
        raise InputError(f"{path}: no SubEdit material (no prim with SubEditMaterialAPI)")
    ranges = []
    for prim in prims:
        material = material_io.read_material(prim)
        ranges.append((float(material.range.min()) * material.scale, str(prim.GetPath())))
    smallest, prim = min(ranges)
    if not (math.isfinite(smallest) and smallest > 0.0):
        raise InputError(f"{path}: {prim} has a smallest scattering range of {smallest:g} mm (must be positive)")
    return EDGE_FRACTION * smallest, prim


def _check_target(source: Path, target_mm: float, target: float, area: float, units: str) -> None:
    estimate = estimated_vertices(area, target)
    if estimate > MAX_VERTICES:
        raise InputError(f"{source}: an edge length of {target_mm:.4g} mm needs about {estimate:.3g} vertices on this "
                         f"mesh (limit {MAX_VERTICES:.0e}); use a coarser edge length or check the units ({units})")
    if estimate < MIN_VERTICES:
        raise InputError(f"{source}: an edge length of {target_mm:.4g} mm leaves about {estimate:.2g} vertices on "
                         f"this mesh (its area is {area:.4g} {units}^2); use a finer edge length or check the units")


# --------------------------------------------------------------------------------------- USD
def _vertex_normals(ms: pymeshlab.MeshSet) -> np.ndarray:
    # Angle weighting gives the same normal however the fan around a vertex is split.
    ms.compute_normal_per_vertex(weightmode="By Angle")
    n = np.array(ms.current_mesh().vertex_normal_matrix(), np.float64)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def write_mesh_layer(path: str | os.PathLike, name: str, points: np.ndarray, faces: np.ndarray,
                     normals: np.ndarray, st: np.ndarray, meters_per_unit: float, doc: str = "") -> Path:
    """Write a layer whose default prim ``/name`` is the triangle mesh; ``st`` is per vertex ``(V, 2)``
    or per face corner ``(F, 3, 2)`` (then indexed faceVarying). Atomic."""
    path = Path(path)
    stage = Usd.Stage.CreateInMemory(path.name)
    mesh = UsdGeom.Mesh.Define(stage, Sdf.Path.absoluteRootPath.AppendChild(name))
    pts = np.ascontiguousarray(points, np.float32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, np.int32).ravel()))
    mesh.CreateExtentAttr(UsdGeom.Mesh.ComputeExtent(Vt.Vec3fArray.FromNumpy(pts)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    primvars = UsdGeom.PrimvarsAPI(mesh)
    nrm = primvars.CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, UsdGeom.Tokens.vertex)
    nrm.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals, np.float32)))
    st = np.asarray(st, np.float32)
    if st.ndim == 2:
        spv = primvars.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
        spv.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(st)))
    else:
        # Corners of a chart share their st value: store each value once, indexed.
        values, index = np.unique(st.reshape(-1, 2), axis=0, return_inverse=True)
        spv = primvars.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
        spv.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(values)))
        spv.SetIndices(Vt.IntArray.FromNumpy(index.reshape(-1).astype(np.int32)))
    stage.SetDefaultPrim(mesh.GetPrim())
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    if doc:
        stage.GetRootLayer().documentation = doc
    return stage_io.save_stage(stage, path)


# ------------------------------------------------------------------------------- the pipeline
def _prim_name(source: Path, name: str | None) -> str:
    if name is not None:
        if not Sdf.Path.IsValidIdentifier(name):
            raise InputError(f"mesh name {name!r} is not a valid USD prim name")
        return name
    return Tf.MakeValidIdentifier(source.stem) or "Mesh"


def _resolve_target(edge_length_mm: float | None, material: str | os.PathLike | None) -> tuple[float, str]:
    if (edge_length_mm is None) == (material is None):
        raise InputError("give exactly one of an edge length (mm) or a SubEdit material layer")
    if material is not None:
        target, prim = material_edge_length(material)
        return target, f"{material}:{prim}"
    if not (math.isfinite(edge_length_mm) and edge_length_mm > 0.0):
        raise InputError(f"edge length {edge_length_mm:g} mm must be a positive number")
    return float(edge_length_mm), "edge-length"


def _check_paths(source: Path, output: Path, uv: str, units: str) -> None:
    if uv not in UV_METHODS:
        raise InputError(f"uv method {uv!r} is not one of {', '.join(UV_METHODS)}")
    if units not in UNITS:
        raise InputError(f"units {units!r} are not one of {', '.join(UNITS)}")
    if output.suffix.lower() not in OUTPUT_EXTENSIONS:
        raise InputError(f"{output}: output must be a USD layer ({', '.join(OUTPUT_EXTENSIONS)})")
    if output.resolve() == source.resolve():
        raise InputError(f"{output}: output would overwrite the input")


def _box(points: np.ndarray, faces: np.ndarray, detail: str) -> tuple[np.ndarray, str, list[str]]:
    st, islands = box_st(points, faces)
    overlap = overlapping_texels(st)
    # An island of one direction's faces overlaps itself only where the surface winds round (a
    # helix-like fold); rare enough to report rather than split further.
    warnings = [f"box islands overlap in {overlap} of {OVERLAP_TEXELS}x{OVERLAP_TEXELS} texels"] if overlap else []
    return st, detail.format(islands=islands), warnings


def _parameterise(ms: pymeshlab.MeshSet, uv: str) -> tuple[pymeshlab.MeshSet, np.ndarray, str, list[str]]:
    """Texture coordinates of the current mesh, a description, warnings, and the set holding the
    mesh they belong to (an atlas is a new mesh)."""
    points, faces = _arrays(ms.current_mesh())
    if uv == "planar":
        return ms, planar_st(points), "planar projection along the thinnest bounding-box axis", []
    if uv == "atlas":
        atlas, regions, attempts = voronoi_atlas(points, faces)
        if atlas is not None:
            st = np.array(atlas.current_mesh().wedge_tex_coord_matrix(), np.float64).reshape(-1, 3, 2)
            return atlas, st, f"voronoi atlas ({regions} regions, attempt {attempts})", []
        st, detail, warnings = _box(points, faces, "box projection ({islands} islands)")
        return ms, st, detail, [f"no voronoi atlas without overlap in {attempts} attempts: used the box "
                                "projection instead", *warnings]
    return (ms, *_box(points, faces, "box projection ({islands} islands)"))


def prepare_mesh(source: str | os.PathLike, output: str | os.PathLike, edge_length_mm: float | None = None,
                 material: str | os.PathLike | None = None, uv: str = "box", units: str = "mm",
                 name: str | None = None, progress: Callable[[int, int], None] | None = None,
                 scale: float = 1.0) -> MeshResult:
    """Load, clean, remesh, parameterise and write ``source`` as the USD mesh layer ``output``.

    Exactly one of ``edge_length_mm`` (the target, mm) and ``material`` (a SubEdit material layer
    whose smallest range sets it) is given; ``units`` are the input's (and the output's) units.
    ``scale`` multiplies the input's coordinates first (pymeshlab's uniform scaling filter), for
    inputs not modelled at real size; the edge length applies to the scaled mesh.
    ``progress(done, total)`` is called after each of the :data:`STEPS`.
    """
    source, output = Path(source), Path(output)
    _check_paths(source, output, uv, units)
    prim = _prim_name(source, name)
    target_mm, target_from = _resolve_target(edge_length_mm, material)
    mpu = UNITS[units]
    mm_per_unit = mpu * 1000.0
    target = target_mm / mm_per_unit
    seconds: dict[str, float] = {}
    step = iter(range(1, len(STEPS) + 1))

    def done(name: str, start: float) -> None:
        seconds[name] = time.perf_counter() - start
        if progress is not None:
            progress(next(step), len(STEPS))

    if not (math.isfinite(scale) and scale > 0):
        raise InputError(f"scale must be a positive number, not {scale}")
    start = time.perf_counter()
    ms = load_mesh(source)
    if scale != 1.0:
        ms.compute_matrix_from_scaling_or_normalization(axisx=scale, uniformflag=True)
    points, faces = _arrays(ms.current_mesh())
    before = (len(points), len(faces), mean_edge_length(points, faces) * mm_per_unit)
    done("load", start)

    start = time.perf_counter()
    cleaning = clean(ms)
    points, faces = _arrays(ms.current_mesh())
    if len(faces) == 0:
        raise InputError(f"{source}: no faces left after cleaning (all degenerate or duplicate)")
    _check_target(source, target_mm, target, surface_area(points, faces), units)
    done("clean", start)

    start = time.perf_counter()
    ms, _, passes = remesh(points, faces, target)
    done("remesh", start)

    start = time.perf_counter()
    ms, st, detail, warnings = _parameterise(ms, uv)
    done("uv", start)

    start = time.perf_counter()
    normals = _vertex_normals(ms)
    points, faces = _arrays(ms.current_mesh())
    mean_mm = mean_edge_length(points, faces) * mm_per_unit
    write_mesh_layer(output, prim, points, faces, normals, st, mpu,
                     doc=f"subedit mesh: {source.name} cleaned and remeshed to a mean edge <= {target_mm:.4g} mm "
                         f"({target_from}), st by {detail}")
    done("write", start)
    return MeshResult(input=str(source), output=str(output), prim=f"/{prim}", units=units, meters_per_unit=mpu,
                      target_edge_mm=target_mm, target_from=target_from, vertices_before=before[0],
                      faces_before=before[1], mean_edge_before_mm=before[2], vertices_after=len(points),
                      faces_after=len(faces), mean_edge_mm=mean_mm, remesh_passes=passes, uv=uv, uv_detail=detail,
                      cleaning=cleaning, seconds=seconds, warnings=warnings)
