"""Shading points (docs/design.md section 5 step 1): every mesh vertex of a scene, with its area.

Every vertex is a shading point with its world position, normal, ``st``, area ``A_j`` (one third
of the adjacent triangles' areas, so the areas sum to the surface area) and material index; all
triangles go into one ``wp.Mesh`` for ray casts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..kernels.device import resolve_device, wp
from ..usd.preview import MID_GREY


@dataclass(frozen=True)
class ShadingPoints:
    """Shading points of all meshes, concatenated (numpy, float32 unless noted).

    ``position``/``normal`` (N, 3) world space, scene units; ``st`` (N, 2) (zeros where a mesh
    has none); ``area`` (N,) scene units^2; ``material`` (N,) int32 index into
    ``material_paths`` (the bound material prim paths, ``None`` for unbound meshes);
    ``triangles`` (T, 3) int32 into the points; ``size`` the bounding-box diagonal;
    ``mean_edge`` the mean triangle edge length (scene units), ``material_edge`` (M,) the same per
    material; ``color`` (N, 3) each point's ``displayColor`` (mid grey where a mesh has none);
    ``mesh_points`` how many points each mesh of the scene gave, in order.
    """

    position: np.ndarray
    normal: np.ndarray
    st: np.ndarray
    area: np.ndarray
    material: np.ndarray
    material_paths: list
    triangles: np.ndarray
    size: float
    mean_edge: float
    color: np.ndarray | None = None
    material_edge: np.ndarray | None = None
    mesh_points: tuple = ()
    _meshes: dict = field(default_factory=dict, repr=False, compare=False)  # wp.Mesh per device, built on demand

    def __len__(self) -> int:
        return len(self.position)

    def mesh(self, device: str = "cpu") -> wp.Mesh:
        """The ``wp.Mesh`` of all triangles on ``device`` (built once per device)."""
        dev = resolve_device(device)
        key = str(dev)
        if key not in self._meshes:
            pts = wp.array(self.position, dtype=wp.vec3, device=dev)
            idx = wp.array(self.triangles.reshape(-1), dtype=wp.int32, device=dev)
            self._meshes[key] = wp.Mesh(points=pts, indices=idx)
        return self._meshes[key]


def vertex_areas(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Per vertex, a third of the areas of the triangles around it (float64; they sum to the surface's area)."""
    p = points.astype(np.float64)
    a = 0.5 * np.linalg.norm(np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]]), axis=1)
    # bincount rather than np.add.at: the same sums (float64, to rounding), many times faster.
    return np.bincount(tris.reshape(-1), weights=np.repeat(a / 3.0, 3), minlength=len(p))


def _edge_lengths(points: np.ndarray, tris: np.ndarray) -> list[np.ndarray]:
    """The lengths of every triangle's three edges (shared edges counted once per triangle)."""
    p = points.astype(np.float64)
    return [np.linalg.norm(p[tris[:, a]] - p[tris[:, b]], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))]


def shading_points(scene, device: str = "cpu", build_mesh: bool = True) -> ShadingPoints:
    """Per-vertex shading points of ``scene.meshes`` (see :class:`ShadingPoints`), with the
    ``wp.Mesh`` for visibility built on ``device`` (``build_mesh`` False: when first asked for,
    so a caller that reuses an earlier frame's device scene never builds it)."""
    paths: list = []
    pos, nrm, st, area, mat, tris, edges, colors = [], [], [], [], [], [], [], []
    edge_sum: dict = {}
    offset = 0
    for m in scene.meshes:
        if m.material not in paths:
            paths.append(m.material)
        v = len(m.points)
        pos.append(m.points)
        nrm.append(m.normals)
        st.append(m.st if m.st is not None else np.zeros((v, 2), np.float32))
        color = getattr(m, "color", None)
        colors.append(color if color is not None else np.broadcast_to(np.asarray(MID_GREY, np.float32), (v, 3)))
        area.append(vertex_areas(m.points, m.triangles))
        mat.append(np.full(v, paths.index(m.material), np.int32))
        tris.append(m.triangles + offset)
        lengths = _edge_lengths(m.points, m.triangles)
        edges += lengths
        total, n = edge_sum.get(m.material, (0.0, 0))
        edge_sum[m.material] = (total + sum(float(e.sum()) for e in lengths), n + sum(len(e) for e in lengths))
        offset += v
    position = np.ascontiguousarray(np.concatenate(pos), np.float32)
    size = float(np.linalg.norm(position.max(axis=0) - position.min(axis=0)))
    points = ShadingPoints(
        position=position, normal=np.ascontiguousarray(np.concatenate(nrm), np.float32),
        st=np.ascontiguousarray(np.concatenate(st), np.float32),
        area=np.concatenate(area).astype(np.float32), material=np.concatenate(mat),
        material_paths=paths, triangles=np.ascontiguousarray(np.concatenate(tris), np.int32),
        size=size, mean_edge=float(np.concatenate(edges).mean()),
        color=np.ascontiguousarray(np.concatenate(colors), np.float32),
        material_edge=np.array([edge_sum[p][0] / max(edge_sum[p][1], 1) for p in paths]),
        mesh_points=tuple(len(m.points) for m in scene.meshes))
    if build_mesh:
        points.mesh(device)
    return points
