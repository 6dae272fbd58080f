"""Mesh preparation for the renderer (docs/design.md sections 5 and 8): an OBJ, PLY or STL file made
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
4. **uv**: ``planar``, ``box`` or ``atlas`` texture coordinates (:mod:`subedit.mesh.uv`);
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

from ..errors import InputError
from ..model.material import EDGE_FRACTION
from ..usd import material_io, stage_io
from .uv import UV_METHODS, parameterise

#: Input formats read (pymeshlab's importers).
EXTENSIONS = (".obj", ".ply", ".stl")
#: Output layer formats (``Sdf.Layer.Export`` picks the format from the extension).
OUTPUT_EXTENSIONS = (".usda", ".usdc", ".usd")
#: Metres per unit of each length unit the input's coordinates may be in (kept in the output stage).
UNITS = {"mm": 0.001, "cm": 0.01, "m": 1.0}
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
    atlas, st, detail, warnings = parameterise(*_arrays(ms.current_mesh()), uv)
    ms = atlas or ms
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
