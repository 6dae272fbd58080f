"""Texture coordinates for prepared meshes (:func:`subedit.mesh.prep.prepare_mesh`'s ``uv`` step).

Three methods (:data:`UV_METHODS`):

* ``planar`` (per vertex): projection along the axis of the smallest bounding-box extent, the
  other two axes scaled together into [0, 1];
* ``box`` (per face corner): each face projected along the dominant axis of its normal; the faces
  of each of the six directions are split into edge-connected islands, since one direction's
  faces overlap on concave meshes, and the islands are shelf-packed into the unit square with a
  gutter, all at one texel density;
* ``atlas`` (per face corner): pymeshlab's ``generate_voronoi_atlas_parametrization``, chosen over
  the trivial per-triangle atlas because its charts keep neighbouring points neighbours in the
  texture and split few vertices: a Voronoi partition into disk-like regions, each flattened and
  packed by MeshLab. It is randomised, and on coarse meshes a chart can fold or overlap itself (a
  few per cent of its texels, seen on the bunny at 40 mm edges), so each result is checked - no
  flipped triangle, no texel centre of a :data:`OVERLAP_TEXELS` grid covered twice - and redone
  with other region counts, falling back to ``box`` islands if none passes.
"""

from __future__ import annotations

import math

import numpy as np
import pymeshlab
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

#: The ``uv`` methods of :func:`parameterise`.
UV_METHODS = ("planar", "box", "atlas")
#: Voronoi region counts tried in turn for ``atlas`` (the filter is randomised, so repeats help). On
#: the bunny at 40 mm edges (1548 faces) 200 and 100 regions pass 3 and 2 times in 4 (50 and 800
#: never, 400 one in 3); from 20 mm on, both pass nearly always.
ATLAS_REGIONS = (200, 100, 200, 100, 200, 100)
#: Texels per side of the grid on which charts are checked for overlap: an overlap that no centre
#: of it sees is smaller than a texel of any SubEdit texture here (the largest are 260 texels).
OVERLAP_TEXELS = 1024
#: Gutter around each packed ``box`` island, as a fraction of the square root of the islands' area.
BOX_GUTTER = 0.01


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


def _box(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, str, list[str]]:
    st, islands = box_st(points, faces)
    overlap = overlapping_texels(st)
    # An island of one direction's faces overlaps itself only where the surface winds round (a
    # helix-like fold); rare enough to report rather than split further.
    warnings = [f"box islands overlap in {overlap} of {OVERLAP_TEXELS}x{OVERLAP_TEXELS} texels"] if overlap else []
    return st, f"box projection ({islands} islands)", warnings


def parameterise(points: np.ndarray, faces: np.ndarray, method: str
                 ) -> tuple[pymeshlab.MeshSet | None, np.ndarray, str, list[str]]:
    """Texture coordinates of the triangle mesh by ``method`` (one of :data:`UV_METHODS`).

    Returns the MeshSet whose current mesh they belong to when that is a new one (an atlas splits
    vertices), else None; the ``st`` values, per vertex ``(V, 2)`` or per face corner ``(F, 3, 2)``;
    a description; and warnings for the user (a fallback taken, overlapping islands).
    """
    if method == "planar":
        return None, planar_st(points), "planar projection along the thinnest bounding-box axis", []
    if method == "atlas":
        atlas, regions, attempts = voronoi_atlas(points, faces)
        if atlas is not None:
            st = np.array(atlas.current_mesh().wedge_tex_coord_matrix(), np.float64).reshape(-1, 3, 2)
            return atlas, st, f"voronoi atlas ({regions} regions, attempt {attempts})", []
        st, detail, warnings = _box(points, faces)
        return None, st, detail, [f"no voronoi atlas without overlap in {attempts} attempts: used the box "
                                  "projection instead", *warnings]
    return (None, *_box(points, faces))
