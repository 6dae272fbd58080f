"""``subedit mesh``: cleaning, isotropic remeshing, UV parameterisations and the written USD mesh.

Inputs are generated here: pymeshlab's icosphere (radius 10, 642 vertices, 1280 faces, mean edge
1.5 units) with injected defects, saved as OBJ, PLY or STL; plus pymeshlab's shipped bunny.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pymeshlab
import pytest
from pxr import Usd, UsdGeom
from subedit.errors import InputError
from subedit.mesh import prep
from subedit.mesh.uv import uv_signed_areas, voronoi_atlas
from subedit.model.material import EDGE_FRACTION
from subedit.usd import material_io, scene, stage_io
from subedit_tools.main import main

from .conftest import run_subedit

SPHERE_VERTICES, SPHERE_FACES = 642, 1280

# Bounds of achieved mean edge / target. prepare_mesh aims 3 % low and redoes a pass whose mean is
# above the target, so 1.0 is a hard bound. Below: the remesher collapses edges under 4/5 of its
# aim, and its mean lands at 0.92-1.03 of the aim; measured 0.95-0.99 of the target on these spheres
# (targets 0.5-3 mm), cubes and the bunny (6-30 mm). Two cases end lower and the tests avoid them:
# a target within the input's own band (1.4 on this 1.5 sphere: 0.79, after redo passes) and edges
# long against the curvature (the surface-distance check keeps them short: bunny at 60 mm, 0.77).
EDGE_LOW, EDGE_HIGH = 0.8, 1.0


def sphere(radius: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of pymeshlab's icosphere (subdivision 3)."""
    ms = pymeshlab.MeshSet()
    ms.create_sphere(radius=radius, subdiv=3)
    m = ms.current_mesh()
    return np.array(m.vertex_matrix()), np.array(m.face_matrix())


def with_defects(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inject 4 exact and 4 near duplicate vertices (a face re-pointed at each), a zero-area face on
    an edge midpoint, a duplicate face and an unreferenced vertex."""
    v, f, n = v.copy(), f.copy(), len(v)
    v = np.concatenate([v, v[:4], v[4:8] + 1e-5])  # 1e-5 is float32-distinct at radius 10 (STL)
    for k in range(8):
        row = np.nonzero((f == k).any(axis=1))[0][0]
        f[row] = np.where(f[row] == k, n + k, f[row])
    a, b = f[0, 0], f[0, 1]
    mid = len(v)
    v = np.concatenate([v, [(v[a] + v[b]) / 2, [100.0, 0.0, 0.0]]])
    f = np.concatenate([f, [[a, mid, b]], f[5:6]])
    return v, f


def save(path: Path, v: np.ndarray, f: np.ndarray) -> Path:
    """Write the arrays with pymeshlab's exporter (format from the extension)."""
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f))
    ms.save_current_mesh(str(path))
    return path


def read_layer(path: Path) -> tuple[Usd.Stage, UsdGeom.Mesh]:
    stage = stage_io.open_stage(path)
    return stage, UsdGeom.Mesh(stage.GetDefaultPrim())


def corner_st(mesh: UsdGeom.Mesh) -> np.ndarray:
    """``st`` per face corner ``(F, 3, 2)`` whatever its interpolation."""
    pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    values = np.array(pv.ComputeFlattened(), np.float64)
    if pv.GetInterpolation() == UsdGeom.Tokens.faceVarying:
        return values.reshape(-1, 3, 2)
    return values[np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)]


def coverage(st: np.ndarray, res: int = 256) -> np.ndarray:
    """How many triangles cover each pixel centre of a ``res x res`` raster of the unit square
    (strictly inside, so pixel centres on an edge shared by two triangles count once at most); a
    plain loop, independent of subedit.mesh.uv.uv_coverage."""
    count = np.zeros((res, res), np.int32)
    for t in st * res:
        lo = np.clip(np.floor(t.min(axis=0)).astype(int), 0, res - 1)
        hi = np.clip(np.ceil(t.max(axis=0)).astype(int), 0, res - 1)
        x, y = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        px, py = x.ravel() + 0.5, y.ravel() + 0.5
        (ax, ay), (bx, by), (cx, cy) = t
        d = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        w1 = ((px - ax) * (cy - ay) - (py - ay) * (cx - ax)) / d
        w2 = ((bx - ax) * (py - ay) - (by - ay) * (px - ax)) / d
        inside = (w1 > 1e-9) & (w2 > 1e-9) & (w1 + w2 < 1 - 1e-9)
        np.add.at(count, (y.ravel()[inside], x.ravel()[inside]), 1)
    return count


def assert_atlas(st: np.ndarray) -> None:
    """``st`` in [0, 1], no flipped triangle, no pixel covered twice, and the covered pixels about
    the triangles' total area (so the check saw the charts)."""
    assert st.min() >= 0.0 and st.max() <= 1.0
    areas = uv_signed_areas(st)
    assert np.all(areas > 0.0)
    count = coverage(st)
    assert count.max() == 1
    # Pixel-centre sampling misses up to about half a pixel along each chart's outline.
    assert count.sum() / count.size == pytest.approx(areas.sum(), rel=0.15)


@pytest.fixture(scope="module")
def sphere_obj(tmp_path_factory) -> Path:
    """The defective sphere as an OBJ file (mm)."""
    return save(tmp_path_factory.mktemp("sphere") / "sphere.obj", *with_defects(*sphere()))


@pytest.fixture(scope="module")
def box_sphere(sphere_obj) -> tuple[prep.MeshResult, Path]:
    """The sphere prepared at 2 mm with box UVs, and the layer."""
    out = sphere_obj.parent / "sphere_box.usda"
    return prep.prepare_mesh(sphere_obj, out, edge_length_mm=2.0, uv="box"), out


@pytest.mark.parametrize("ext", ["obj", "ply", "stl"])
def test_cleaning_removes_injected_defects(tmp_path, ext):
    path = save(tmp_path / f"defects.{ext}", *with_defects(*sphere()))
    ms = prep.load_mesh(path)
    counts = prep.clean(ms)
    assert (ms.current_mesh().vertex_number(), ms.current_mesh().face_number()) == (SPHERE_VERTICES, SPHERE_FACES)
    topology = ms.get_topological_measures()
    assert topology["is_mesh_two_manifold"] and topology["boundary_edges"] == 0
    assert counts["duplicate_faces"] == 1 and counts["null_faces"] == 1
    if ext != "stl":  # the STL importer already unifies identical vertices (STL has no shared vertices)
        assert counts["duplicate_vertices"] == 4 and counts["close_vertices"] == 4
        assert counts["unreferenced_vertices"] == 2  # the injected one and the zero-area face's midpoint


def test_non_manifold_edge_is_repaired(tmp_path):
    v, f = sphere()
    fin = np.concatenate([f, [[f[0, 0], f[0, 1], len(v)]]])  # a third face on an edge
    path = save(tmp_path / "fin.ply", np.concatenate([v, [[0.0, 0.0, 30.0]]]), fin)
    ms = prep.load_mesh(path)
    counts = prep.clean(ms)
    assert counts["non_manifold_edge_faces"] >= 1
    assert ms.get_topological_measures()["non_two_manifold_edges"] == 0


@pytest.mark.parametrize("target", [1.0, 3.0])  # finer and coarser than the input's 1.5
def test_remesh_reaches_target_from_either_side(tmp_path, sphere_obj, target):
    result = prep.prepare_mesh(sphere_obj, tmp_path / "s.usda", edge_length_mm=target)
    assert EDGE_LOW * target <= result.mean_edge_mm <= EDGE_HIGH * target
    _, mesh = read_layer(tmp_path / "s.usda")
    points = np.array(mesh.GetPointsAttr().Get())
    faces = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    assert prep.mean_edge_length(points, faces) == pytest.approx(result.mean_edge_mm, rel=1e-5)
    # Vertex count as the equilateral estimate predicts for the sphere's area.
    assert result.vertices_after == pytest.approx(prep.estimated_vertices(4 * np.pi * 100, target), rel=0.3)
    assert (result.vertices_before, result.faces_before) == (SPHERE_VERTICES + 10, SPHERE_FACES + 2)


def test_box_layer_contents(box_sphere):
    result, out = box_sphere
    stage, mesh = read_layer(out)
    assert stage.GetDefaultPrim().GetPath() == "/sphere" and result.prim == "/sphere"
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.001 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    points = np.array(mesh.GetPointsAttr().Get())
    assert np.array(mesh.GetExtentAttr().Get()) == pytest.approx(np.stack([points.min(0), points.max(0)]))
    assert set(mesh.GetFaceVertexCountsAttr().Get()) == {3}
    assert (len(points), len(mesh.GetFaceVertexCountsAttr().Get())) == (result.vertices_after, result.faces_after)
    normals = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("normals")
    assert normals.GetInterpolation() == UsdGeom.Tokens.vertex
    n = np.array(normals.Get())
    assert len(n) == len(points) and np.linalg.norm(n, axis=1) == pytest.approx(1.0, abs=1e-5)
    # Outward on the sphere, and the winding agrees (counter-clockwise seen from the normal side).
    assert np.all(np.sum(n * points, axis=1) > 0.9 * np.linalg.norm(points, axis=1))
    tri = points[np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)]
    assert np.all(np.sum(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri.mean(axis=1), axis=1) > 0)


@pytest.mark.parametrize("uv", ["box", "atlas"])
def test_charts_lie_in_the_unit_square_without_overlap(tmp_path, sphere_obj, box_sphere, uv):
    out = box_sphere[1] if uv == "box" else tmp_path / "atlas.usda"
    if uv == "atlas":
        result = prep.prepare_mesh(sphere_obj, out, edge_length_mm=2.0, uv="atlas")
        assert result.uv_detail.startswith("voronoi atlas")
    _, mesh = read_layer(out)
    assert UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").GetInterpolation() == UsdGeom.Tokens.faceVarying
    assert_atlas(corner_st(mesh))


def test_planar_st_is_an_unstretched_projection(tmp_path):
    v, f = sphere()
    v = v * [2.0, 1.0, 0.5]  # thinnest along z: projected onto x, y
    result = prep.prepare_mesh(save(tmp_path / "ellipsoid.ply", v, f), tmp_path / "e.usda", edge_length_mm=2.0,
                                   uv="planar")
    _, mesh = read_layer(tmp_path / "e.usda")
    pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert pv.GetInterpolation() == UsdGeom.Tokens.vertex
    st, points = np.array(pv.Get()), np.array(mesh.GetPointsAttr().Get())
    assert len(st) == result.vertices_after
    assert st.min(axis=0) == pytest.approx([0.0, 0.0], abs=1e-6) and st.max() == pytest.approx(1.0)
    scale = 1.0 / np.ptp(points[:, 0])
    assert st == pytest.approx((points[:, :2] - points[:, :2].min(axis=0)) * scale, abs=1e-5)


@pytest.mark.parametrize("units,radius", [("mm", 10.0), ("cm", 1.0), ("m", 0.01)])
def test_units_set_meters_per_unit_and_scale_the_target(tmp_path, units, radius):
    path = save(tmp_path / "s.obj", *sphere(radius))
    result = prep.prepare_mesh(path, tmp_path / "s.usda", edge_length_mm=2.0, units=units)
    stage, mesh = read_layer(tmp_path / "s.usda")
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(prep.UNITS[units])
    assert EDGE_LOW * 2.0 <= result.mean_edge_mm <= EDGE_HIGH * 2.0
    extent = np.array(mesh.GetExtentAttr().Get())
    assert extent[1] == pytest.approx([radius] * 3, rel=0.02)  # points kept in the input's units


def test_scale_resizes_the_input_before_remeshing(tmp_path):
    """--scale 0.25 on a sphere of radius 40: the layer holds a sphere of radius 10 remeshed to the
    asked edge, so the vertex count is that of the small sphere, not of the large one."""
    path = save(tmp_path / "big.obj", *sphere(40.0))
    small = prep.prepare_mesh(save(tmp_path / "small.obj", *sphere(10.0)), tmp_path / "a.usda", edge_length_mm=2.0)
    scaled = prep.prepare_mesh(path, tmp_path / "b.usda", edge_length_mm=2.0, scale=0.25)
    _, mesh = read_layer(tmp_path / "b.usda")
    assert np.array(mesh.GetExtentAttr().Get())[1] == pytest.approx([10.0] * 3, rel=0.02)
    assert scaled.vertices_after == pytest.approx(small.vertices_after, rel=0.1)
    with pytest.raises(InputError, match="scale must be a positive number"):
        prep.prepare_mesh(path, tmp_path / "c.usda", edge_length_mm=2.0, scale=0.0)


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_for_material_takes_edge_fraction_of_the_smallest_range(tmp_path, small_material, scale):
    material = dataclasses.replace(small_material, scale=scale)
    layer = material_io.write_material(material, tmp_path / "wax.usda", name="Wax")
    expected = EDGE_FRACTION * float(small_material.range.min()) * scale
    assert prep.material_edge_length(layer) == (pytest.approx(expected), "/Wax")
    path = save(tmp_path / "s.stl", *sphere(5.0 * expected))
    result = prep.prepare_mesh(path, tmp_path / "s.usda", material=layer)
    assert result.target_edge_mm == pytest.approx(expected) and result.target_from.endswith(":/Wax")
    assert EDGE_LOW * expected <= result.mean_edge_mm <= expected  # meets the renderer's rule


def test_written_mesh_reads_in_the_renderer(box_sphere):
    result, out = box_sphere
    stage = stage_io.open_stage(out)
    mesh = scene.read_mesh(stage.GetDefaultPrim())
    assert mesh.st is not None and len(mesh.st) == len(mesh.points) >= result.vertices_after
    assert len(mesh.triangles) == result.faces_after
    assert mesh.st.min() >= 0.0 and mesh.st.max() <= 1.0


def test_input_is_not_modified(sphere_obj, box_sphere):
    digest = hashlib.sha256(sphere_obj.read_bytes()).hexdigest()
    prep.prepare_mesh(sphere_obj, box_sphere[1].with_name("again.usda"), edge_length_mm=2.0)
    assert hashlib.sha256(sphere_obj.read_bytes()).hexdigest() == digest


@pytest.mark.parametrize("edge,words", [(1e-3, "vertices"), (1e3, "finer edge length")])
def test_absurd_targets_are_refused(tmp_path, sphere_obj, edge, words):
    with pytest.raises(InputError, match=words):
        prep.prepare_mesh(sphere_obj, tmp_path / "s.usda", edge_length_mm=edge)
    assert not (tmp_path / "s.usda").exists()


def bad_inputs(tmp: Path, good: Path) -> dict[str, tuple[list, str]]:
    """Name -> (arguments after ``mesh``, words the error must contain)."""
    (tmp / "empty.obj").write_text("")
    (tmp / "noise.ply").write_text("not a ply file\n")
    (tmp / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (tmp / "model.fbx").write_text("")
    plain = tmp / "plain.usda"
    plain.write_text("#usda 1.0\ndef Xform \"World\"\n{\n}\n")
    out = str(tmp / "out.usda")
    return {
        "missing": ([tmp / "missing.obj", "-o", out, "--edge-length", "1"], "not found"),
        "extension": ([tmp / "model.fbx", "-o", out, "--edge-length", "1"], "unsupported mesh format"),
        "empty": ([tmp / "empty.obj", "-o", out, "--edge-length", "1"], "cannot read mesh"),
        "noise": ([tmp / "noise.ply", "-o", out, "--edge-length", "1"], "cannot read mesh"),
        "no-faces": ([tmp / "points.obj", "-o", out, "--edge-length", "1"], "no faces"),
        "zero-edge": ([good, "-o", out, "--edge-length", "0"], "must be a positive number"),
        "negative-edge": ([good, "-o", out, "--edge-length", "-2"], "must be a positive number"),
        "no-material": ([good, "-o", out, "--for-material", plain], "no SubEdit material"),
        "missing-material": ([good, "-o", out, "--for-material", tmp / "nope.usda"], "not found"),
        "output-format": ([good, "-o", tmp / "out.obj", "--edge-length", "1"], "output must be a USD layer"),
    }


@pytest.mark.parametrize("case", ["missing", "extension", "empty", "noise", "no-faces", "zero-edge",
                                  "negative-edge", "no-material", "missing-material", "output-format"])
def test_bad_input_raises_input_error(tmp_path, sphere_obj, case):
    args, words = bad_inputs(tmp_path, sphere_obj)[case]
    source, _, output, option, value = args
    kwargs = {"edge_length_mm": float(value)} if option == "--edge-length" else {"material": value}
    cwd = os.getcwd()
    with pytest.raises(InputError, match=words) as info:
        prep.prepare_mesh(source, output, **kwargs)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "out.usda").exists()
    assert os.getcwd() == cwd  # MeshLab changes directory on a failed load; prepare_mesh changes it back


@pytest.mark.parametrize("case", ["missing", "negative-edge", "no-material"])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, sphere_obj, capfd, case):
    args, words = bad_inputs(tmp_path, sphere_obj)[case]
    assert main(["mesh", *map(str, args)]) == 2
    lines = capfd.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("subedit mesh: error:") and words in lines[0]
    named = {"missing": args[0], "negative-edge": "edge length -2 mm", "no-material": args[-1]}[case]
    assert str(named) in lines[0]


def test_cli_exit_code_in_a_fresh_process(tmp_path):
    result = run_subedit("mesh", tmp_path / "missing.ply", "-o", tmp_path / "out.usda", "--edge-length", "1")
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "mesh file not found" in result.stderr


def test_cli_json(tmp_path, sphere_obj, capfd):
    # A 10 cm sphere (edges 1.5 cm) at 2 cm edges, with atlas UVs (MeshLab prints there, at the C
    # level: capfd sees file descriptor 1, so the check covers what a pipeline would read).
    assert main(["mesh", str(sphere_obj), "-o", str(tmp_path / "s.usda"), "--edge-length", "20", "--uv", "atlas",
                 "--units", "cm", "--json"]) == 0
    summary = json.loads(capfd.readouterr().out)  # nothing but the JSON on stdout
    assert summary["meters_per_unit"] == 0.01 and summary["uv"] == "atlas" and summary["target_edge_mm"] == 20.0
    assert summary["vertices_before"] == SPHERE_VERTICES + 10 and summary["vertices_after"] < SPHERE_VERTICES
    assert EDGE_LOW * 20.0 <= summary["mean_edge_mm"] <= 20.0
    assert set(summary["seconds"]) == set(prep.STEPS)
    assert scene.read_mesh(stage_io.open_stage(tmp_path / "s.usda").GetDefaultPrim()).st is not None


def test_cli_prints_counts_before_and_after(tmp_path, sphere_obj, capfd):
    assert main(["mesh", str(sphere_obj), "-o", str(tmp_path / "s.usda"), "--edge-length", "3"]) == 0
    out = capfd.readouterr().out
    assert f"{SPHERE_VERTICES + 10} vertices, {SPHERE_FACES + 2:,} faces" in out
    assert ("cleaned: duplicate vertices 4, close vertices 4, duplicate faces 1, null faces 1, "
            "unreferenced vertices 2") in out
    assert "wrote " in out and "target 3 mm from edge-length" in out


def shipped_bunny() -> Path:
    return Path(pymeshlab.__file__).parent / "tests" / "sample_meshes" / "bunny.obj"


@pytest.mark.skipif(not shipped_bunny().is_file(), reason="pymeshlab ships no bunny.obj here")
def test_bunny_at_a_coarse_edge_length(tmp_path):
    # The shipped bunny is the Stanford bunny scaled by 4 (0.624 x 0.615 x 0.482 units, y up, mean
    # edge 0.0062): as metres, a 62 cm bunny. At 40 mm it keeps about 700 of its 28088 vertices.
    out = tmp_path / "bunny.usda"
    result = prep.prepare_mesh(shipped_bunny(), out, edge_length_mm=40.0, units="m", uv="box")
    assert (result.vertices_before, result.faces_before) == (28088, 56172)
    assert result.mean_edge_before_mm == pytest.approx(6.22, abs=0.01)
    assert EDGE_LOW * 40.0 <= result.mean_edge_mm <= 40.0 and 400 < result.vertices_after < 1200
    stage, mesh = read_layer(out)
    extent = np.array(mesh.GetExtentAttr().Get())
    assert extent[1] - extent[0] == pytest.approx([0.624, 0.615, 0.482], abs=0.01)
    assert_atlas(corner_st(mesh))  # concave: the six directions split into islands
    assert scene.read_mesh(stage.GetDefaultPrim()).st is not None
    points = np.array(mesh.GetPointsAttr().Get(), np.float64)
    faces = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    atlas, _, _ = voronoi_atlas(points, faces)
    assert atlas is not None, "no Voronoi atlas passed in any attempt"
    assert_atlas(np.array(atlas.current_mesh().wedge_tex_coord_matrix()).reshape(-1, 3, 2))
