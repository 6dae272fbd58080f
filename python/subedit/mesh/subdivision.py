"""Subdivision surfaces refined for the renderer (docs/design.md section 5.6): Catmull-Clark,
Loop and bilinear refinement of a polygon cage, then every vertex moved to the limit surface.

A :class:`subedit.usd.geometry.Cage` is a polygon mesh as USD authors one (``faceVertexCounts``, ``faceVertexIndices``,
creases, corners, ``interpolateBoundary``) with per-face-vertex attributes (``st``, colours).
:func:`refine` applies ``levels`` steps of the scheme's rules and then projects the vertices
onto the limit surface, so a coarse cage renders as the smooth surface it stands for:

* **Catmull-Clark** (Catmull and Clark 1978; DeRose, Kass and Truong 1998 for creases): face
  points ``F`` the face's centroid; smooth edge points ``(a + b + F_1 + F_2) / 4``; smooth vertex
  points ``(Q + 2 R + (n - 3) v) / n`` (``Q`` the mean of the adjacent face points, ``R`` of the
  incident edges' midpoints, ``n`` the valence). Limit position of a smooth vertex of the final
  (all-quad) mesh ``(n^2 v + 4 sum e_i + sum d_i) / (n (n + 5))`` (Halstead, Kass and DeRose 1993;
  ``e_i`` edge neighbours, ``d_i`` diagonal ones).
* **Loop** (Loop 1987; triangles only): edge points ``3/8 (a + b) + 1/8 (c + d)``; vertex points
  ``(1 - n beta) v + beta sum v_i`` with ``beta = (5/8 - (3/8 + cos(2 pi / n) / 4)^2) / n``; limit
  ``(1 - n chi) v + chi sum v_i`` with ``chi = 1 / (n + 3 / (8 beta))``.
* **bilinear**: the Catmull-Clark topology with linear positions (no smoothing).
* **Sharp rules** (both smooth schemes), for boundary edges (``interpolateBoundary`` edgeOnly or
  edgeAndCorner), non-manifold edges and authored creases: sharp edge points are midpoints; a
  vertex on two sharp edges ``a, b`` moves to ``(a + 6 v + b) / 8`` and its limit is
  ``(a + 4 v + b) / 6`` (the cubic B-spline along the crease); on more than two, or a corner
  (``cornerIndices``, or under ``edgeAndCorner`` a boundary vertex of one face), it stays. A
  semi-sharp crease of sharpness ``s`` uses the sharp rules for ``floor(s)`` levels and blends
  sharp and smooth by the fraction left (the children of a crease edge get ``s - 1``), as
  Pixar's semi-sharp creases.

Face-vertex attributes are interpolated linearly within each face (USD's
``faceVaryingLinearInterpolation = all``): a coarse UV layout keeps its seams and islands
exactly. Every refined face records its cage face (``parent``), so per-face data (GeomSubset
membership, uniform primvars) follows it.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from ..errors import InputError
from ..usd.geometry import Cage, Refinement

SCHEMES = ("catmullClark", "loop", "bilinear")

#: Sharpness OpenSubdiv treats as infinite (never decays).
INFINITE_SHARPNESS = 10.0

#: Refinement levels never exceed this (each multiplies the face count by 4).
MAX_LEVELS = 7

#: A subdivision mesh without a SubEdit material is refined to edges of this fraction of its
#: bounding-box diagonal: a smooth outline (it is shaded per pixel, not at its vertices).
SURFACE_EDGE_FRACTION = 1.0 / 64.0

#: Faces a refined mesh may have: fewer levels are applied past it (and the caller warned).
MAX_FACES = 4_000_000


@dataclass(frozen=True)
class _Topology:
    """Corner and edge tables of a polygon mesh: corner ``c`` runs from ``indices[c]`` to
    ``indices[nxt[c]]`` along edge ``edge[c]``; ``ends`` (E, 2) the edges' vertices."""

    face: np.ndarray
    nxt: np.ndarray
    prv: np.ndarray
    edge: np.ndarray
    ends: np.ndarray
    nfaces: np.ndarray


def _topology(counts: np.ndarray, indices: np.ndarray) -> _Topology:
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    face = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(len(indices)) - starts[face]
    nxt = starts[face] + (local + 1) % counts[face]
    prv = starts[face] + (local - 1) % counts[face]
    a, b = indices, indices[nxt]
    lo, hi = np.minimum(a, b).astype(np.int64), np.maximum(a, b).astype(np.int64)
    # One integer per edge, ordered as its (lo, hi) rows are: a 1-d unique is many times faster than
    # np.unique(axis=0), which sorts rows as structured records (this ran every frame of a deforming mesh).
    nv = int(indices.max()) + 1 if len(indices) else 1
    codes, edge = np.unique(lo * nv + hi, return_inverse=True)
    ends = np.stack([codes // nv, codes % nv], axis=1).astype(indices.dtype)
    edge = edge.reshape(-1)
    return _Topology(face=face, nxt=nxt, prv=prv, edge=edge, ends=ends, nfaces=np.bincount(edge, minlength=len(ends)))


def _edge_sharpness(cage: Cage, top: _Topology) -> np.ndarray:
    """Per edge: authored crease sharpness; boundary (one face, unless ``boundary = none``) and
    non-manifold edges infinitely sharp."""
    sharp = np.zeros(len(top.ends))
    if len(cage.creases):
        keys = np.sort(cage.creases, axis=1)
        nv = len(cage.points)
        code = top.ends[:, 0] * nv + top.ends[:, 1]
        where = np.searchsorted(code, keys[:, 0] * nv + keys[:, 1])
        where = np.clip(where, 0, len(code) - 1)
        found = code[where] == keys[:, 0] * nv + keys[:, 1]
        np.maximum.at(sharp, where[found], cage.crease_sharpness[found])
    hard = (top.nfaces > 2) | ((top.nfaces == 1) & (cage.boundary != "none"))
    sharp[hard] = math.inf
    return sharp


def _vertex_rules(cage: Cage, top: _Topology, sharp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per vertex: the number of sharp incident edges, the sum of their other ends, and the vertex's
    sharpness (the mean of its sharp edges', or its corner's; infinite for a corner)."""
    nv = len(cage.points)
    is_sharp = sharp > 0
    count = np.zeros(nv, np.int64)
    others = np.zeros((nv, 3))
    total = np.zeros(nv)
    for a, b in ((0, 1), (1, 0)):
        va, vb = top.ends[is_sharp, a], top.ends[is_sharp, b]
        np.add.at(count, va, 1)
        np.add.at(others, va, cage.points[vb])
        np.add.at(total, va, np.minimum(sharp[is_sharp], INFINITE_SHARPNESS))
    vsharp = np.divide(total, count, out=np.zeros(nv), where=count > 0)
    vsharp[count > 2] = math.inf
    if len(cage.corners):
        vsharp[cage.corners] = np.maximum(vsharp[cage.corners], cage.corner_sharpness)
        count[cage.corners[cage.corner_sharpness > 0]] = np.maximum(count[cage.corners[cage.corner_sharpness > 0]], 3)
    if cage.boundary == "edgeAndCorner":
        faces_at = np.bincount(cage.indices, minlength=nv)
        corner = (faces_at == 1) & (count > 0)
        count[corner], vsharp[corner] = 3, math.inf
    vsharp[vsharp >= INFINITE_SHARPNESS] = math.inf
    return count, others, vsharp


def _blend(smooth: np.ndarray, sharp_pos: np.ndarray, s: np.ndarray) -> np.ndarray:
    w = np.clip(s, 0.0, 1.0)[:, None]
    return w * sharp_pos + (1 - w) * smooth


def _decay(s: np.ndarray) -> np.ndarray:
    return np.where(np.isinf(s), s, np.maximum(s - 1.0, 0.0))


def _quad_step(cage: Cage, smooth: bool) -> Cage:
    """One Catmull-Clark (``smooth``) or bilinear step: new points are [vertices, edges, faces]."""
    p, counts, idx = cage.points, cage.counts, cage.indices
    top = _topology(counts, idx)
    nv, ne, nf = len(p), len(top.ends), len(counts)
    face_pt = np.zeros((nf, 3))
    np.add.at(face_pt, top.face, p[idx])
    face_pt /= counts[:, None]
    mid = 0.5 * (p[top.ends[:, 0]] + p[top.ends[:, 1]])
    if smooth:
        sharp = _edge_sharpness(cage, top)
        adj = np.zeros((ne, 3))
        np.add.at(adj, top.edge, face_pt[top.face])
        edge_pt = _blend((2 * mid + adj) / (2 + top.nfaces)[:, None], mid, sharp)
        edge_pt[top.nfaces == 1] = mid[top.nfaces == 1]
        count, others, vsharp = _vertex_rules(cage, top, sharp)
        valence = np.bincount(top.ends.ravel(), minlength=nv).astype(np.float64)
        q = np.zeros((nv, 3))
        np.add.at(q, idx, face_pt[top.face])
        q /= np.maximum(np.bincount(idx, minlength=nv), 1)[:, None]
        r = np.zeros((nv, 3))
        for c in (0, 1):
            np.add.at(r, top.ends[:, c], mid)
        r /= np.maximum(valence, 1)[:, None]
        n = np.maximum(valence, 3)[:, None]
        vert_pt = (q + 2 * r + (n - 3) * p) / n
        crease = (others + 6 * p) / 8
        hard_pos = np.where((count == 2)[:, None], crease, p)
        vert_pt = np.where((count >= 2)[:, None], _blend(vert_pt, hard_pos, vsharp), vert_pt)
    else:
        edge_pt, vert_pt = mid, p.copy()
    points = np.concatenate([vert_pt, edge_pt, face_pt])
    # Corner c of face f gives the quad (v_c, e(c -> next), f, e(prev -> c)).
    quads = np.stack([idx, nv + top.edge, np.full(len(idx), nv + ne) + top.face, nv + top.edge[top.prv]], axis=1)
    attributes = {}
    for name, values in cage.attributes.items():
        centre = np.zeros((nf, values.shape[1]))
        np.add.at(centre, top.face, values)
        centre /= counts[:, None]
        attributes[name] = np.stack([values, 0.5 * (values + values[top.nxt]), centre[top.face],
                                     0.5 * (values + values[top.prv])], axis=1).reshape(-1, values.shape[1])
    creases, crease_s = _child_creases(cage, top, nv)
    return replace(cage, points=points, counts=np.full(len(idx), 4, np.int64), indices=quads.reshape(-1),
                   attributes=attributes, parent=cage.faces_parent()[top.face], creases=creases,
                   crease_sharpness=crease_s, corner_sharpness=_decay(cage.corner_sharpness))


def _child_creases(cage: Cage, top: _Topology, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """An authored crease edge (a, b) becomes (a, e) and (e, b), e its edge point, sharpness s - 1."""
    if not len(cage.creases):
        return cage.creases, cage.crease_sharpness
    sharp = np.zeros(len(top.ends))
    keys = np.sort(cage.creases, axis=1)
    code = top.ends[:, 0] * len(cage.points) + top.ends[:, 1]
    where = np.clip(np.searchsorted(code, keys[:, 0] * len(cage.points) + keys[:, 1]), 0, len(code) - 1)
    found = code[where] == keys[:, 0] * len(cage.points) + keys[:, 1]
    np.maximum.at(sharp, where[found], cage.crease_sharpness[found])
    child = _decay(sharp)
    keep = np.flatnonzero(child > 0)
    pairs = np.concatenate([np.stack([top.ends[keep, 0], nv + keep], 1), np.stack([nv + keep, top.ends[keep, 1]], 1)])
    return pairs.astype(np.int64), np.concatenate([child[keep], child[keep]])


def _loop_beta(n: np.ndarray) -> np.ndarray:
    n = np.maximum(n, 1).astype(np.float64)
    return (5.0 / 8.0 - (3.0 / 8.0 + np.cos(2 * np.pi / n) / 4.0) ** 2) / n


def _loop_step(cage: Cage) -> Cage:
    """One Loop step on a triangle mesh: new points are [vertices, edges]."""
    p, idx = cage.points, cage.indices
    top = _topology(cage.counts, idx)
    nv, ne = len(p), len(top.ends)
    sharp = _edge_sharpness(cage, top)
    mid = 0.5 * (p[top.ends[:, 0]] + p[top.ends[:, 1]])
    opposite = np.zeros((ne, 3))
    np.add.at(opposite, top.edge, p[idx[top.prv]])  # the vertex facing the edge in each triangle
    smooth_edge = 0.75 * mid + 0.125 * opposite
    edge_pt = np.where((top.nfaces == 2)[:, None], _blend(smooth_edge, mid, sharp), mid)
    count, others, vsharp = _vertex_rules(cage, top, sharp)
    ring = np.zeros((nv, 3))
    for a, b in ((0, 1), (1, 0)):
        np.add.at(ring, top.ends[:, a], p[top.ends[:, b]])
    valence = np.bincount(top.ends.ravel(), minlength=nv)
    beta = _loop_beta(valence)[:, None]
    vert_pt = (1 - valence[:, None] * beta) * p + beta * ring
    hard_pos = np.where((count == 2)[:, None], (others + 6 * p) / 8, p)
    vert_pt = np.where((count >= 2)[:, None], _blend(vert_pt, hard_pos, vsharp), vert_pt)
    tri = idx.reshape(-1, 3)
    e = top.edge.reshape(-1, 3) + nv  # e[:, k]: the edge from corner k to k + 1
    tris = np.concatenate([np.stack([tri[:, 0], e[:, 0], e[:, 2]], 1), np.stack([tri[:, 1], e[:, 1], e[:, 0]], 1),
                           np.stack([tri[:, 2], e[:, 2], e[:, 1]], 1), np.stack([e[:, 0], e[:, 1], e[:, 2]], 1)])
    attributes = {}
    for name, values in cage.attributes.items():
        v = values.reshape(-1, 3, values.shape[1])
        m01, m12, m20 = 0.5 * (v[:, 0] + v[:, 1]), 0.5 * (v[:, 1] + v[:, 2]), 0.5 * (v[:, 2] + v[:, 0])
        attributes[name] = np.concatenate([np.stack([v[:, 0], m01, m20], 1), np.stack([v[:, 1], m12, m01], 1),
                                           np.stack([v[:, 2], m20, m12], 1), np.stack([m01, m12, m20], 1)]
                                          ).reshape(-1, values.shape[1])
    creases, crease_s = _child_creases(cage, top, nv)
    parent = np.tile(cage.faces_parent(), 4)
    return replace(cage, points=np.concatenate([vert_pt, edge_pt]), counts=np.full(len(tris), 3, np.int64),
                   indices=tris.reshape(-1), attributes=attributes, parent=parent, creases=creases,
                   crease_sharpness=crease_s, corner_sharpness=_decay(cage.corner_sharpness))


def _limit(cage: Cage, scheme: str) -> np.ndarray:
    """The limit-surface positions of a refined mesh's vertices (module notes)."""
    p, idx = cage.points, cage.indices
    top = _topology(cage.counts, idx)
    nv = len(p)
    sharp = _edge_sharpness(cage, top)
    count, others, vsharp = _vertex_rules(cage, top, sharp)
    valence = np.bincount(top.ends.ravel(), minlength=nv).astype(np.float64)
    if scheme == "catmullClark":
        side = np.zeros((nv, 3))
        np.add.at(side, idx, p[idx[top.nxt]] + p[idx[top.prv]])  # 2 sum e_i over an interior vertex's quads
        diagonal = np.zeros((nv, 3))
        np.add.at(diagonal, idx, p[idx[top.nxt[top.nxt]]])
        n = np.maximum(valence, 3)[:, None]
        smooth = (n * n * p + 2 * side + diagonal) / (n * (n + 5))
    else:
        ring = np.zeros((nv, 3))
        for a, b in ((0, 1), (1, 0)):
            np.add.at(ring, top.ends[:, a], p[top.ends[:, b]])
        chi = 1.0 / (valence + 3.0 / (8.0 * _loop_beta(valence)))
        smooth = (1 - valence * chi)[:, None] * p + chi[:, None] * ring
    hard = np.where((count == 2)[:, None], (others + 4 * p) / 6, p)
    return np.where((count >= 2)[:, None] & (vsharp > 0)[:, None], hard, smooth)


def levels_for(edge: float, target: float) -> int:
    """Levels that bring a mean edge of ``edge`` to at most ``target`` (each level halves edges)."""
    if not target > 0 or not edge > target:
        return 0
    return min(MAX_LEVELS, int(math.ceil(math.log2(edge / target))))


def mean_edge(cage: Cage) -> float:
    """The mean length of the cage's edges."""
    top = _topology(cage.counts, cage.indices)
    return float(np.linalg.norm(cage.points[top.ends[:, 0]] - cage.points[top.ends[:, 1]], axis=1).mean())


def refine(cage: Cage, scheme: str, levels: int) -> Cage:
    """``levels`` steps of ``scheme`` (:data:`SCHEMES`), the vertices then moved to the limit
    surface (bilinear: the refined cage itself)."""
    if scheme not in SCHEMES:
        raise InputError(f"subdivision scheme {scheme!r} is not supported (use one of {', '.join(SCHEMES)})")
    if scheme == "loop" and np.any(cage.counts != 3):
        raise InputError("loop subdivision needs a triangle mesh (faces of 3 vertices)")
    out = cage
    for _ in range(levels):
        out = _loop_step(out) if scheme == "loop" else _quad_step(out, smooth=scheme == "catmullClark")
    if levels > 0 and scheme != "bilinear":
        out = replace(out, points=_limit(out, scheme))
    return out


def face_count(cage: Cage, scheme: str, levels: int) -> int:
    """Faces after ``levels`` steps: one quad per face-vertex, then 4 per face (Loop: 4 per face)."""
    if levels == 0:
        return len(cage.counts)
    first = len(cage.counts) * 4 if scheme == "loop" else len(cage.indices)
    return first * 4 ** (levels - 1)


def _digest(cage: Cage) -> str:
    """A digest of everything refinement reads from a cage."""
    h = hashlib.blake2b(digest_size=16)
    for a in (cage.points, cage.counts, cage.indices, cage.creases, cage.crease_sharpness, cage.corners,
              cage.corner_sharpness, *(cage.attributes[k] for k in sorted(cage.attributes))):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(cage.boundary.encode())
    return h.hexdigest()


def refine_hook(target_edge: Callable[[Refinement], float | None], notes: list[str] | None = None):
    """A :data:`subedit.usd.geometry.RefineHook` refining each subdivision mesh until its mean edge
    (world units) is at most ``target_edge(refinement)`` (None: :data:`SURFACE_EDGE_FRACTION` of its
    world size), within :data:`MAX_LEVELS` and :data:`MAX_FACES`; a mesh held back by them is noted
    in ``notes``."""

    done: dict = {}  # (path, scheme, levels, cage digest) -> refined cage: frames of a static mesh refine once

    def hook(cage: Cage, info: Refinement) -> tuple[Cage, int]:
        target = target_edge(info)
        if target is None:
            size = float(np.linalg.norm(cage.points.max(axis=0) - cage.points.min(axis=0))) * info.world_scale
            target = SURFACE_EDGE_FRACTION * size
        edge = mean_edge(cage) * info.world_scale
        levels = levels_for(edge, target)
        wanted = levels
        while levels > 0 and face_count(cage, info.scheme, levels) > MAX_FACES:
            levels -= 1
        if notes is not None and (levels < wanted or (wanted == MAX_LEVELS and edge / 2 ** wanted > target)):
            notes.append(f"{info.path}: subdivision held at {levels} levels (mean edge {edge / 2 ** levels:.3g} "
                         f"for a target of {target:.3g} scene units)")
        if info.scheme == "loop" and np.any(cage.counts != 3):
            raise InputError(f"{info.path}: loop subdivision needs a triangle mesh (faces of 3 vertices)")
        key = (info.path, info.scheme, levels, _digest(cage))
        if key not in done:
            done[key] = refine(cage, info.scheme, levels)
        return done[key], levels

    return hook
