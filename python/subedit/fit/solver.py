"""Matrix-free block-Jacobi preconditioned conjugate gradients for the SubEdit fit, in Warp kernels.

The unknowns are the log-profile knots ``x_i[q] = Phat_i^q`` of every point ``i`` and knot
``q = 0..n``, for the three colour channels at once (``wp.vec3`` lanes, three independent
systems). For stencil entry ``k`` (offset ``d_k``, radius ``r_k``, segment ``s_k``, weight ``w_k``)
the pair ``(i, j = i + d_k)`` models ``2 ln Rd(i, j)`` as (docs/design.md section 2, paper eq. 8)

    (A x)_ik = (1 - w_k) x_i[s_k] + w_k x_i[s_k + 1] + (1 - w_k) x_j[s_k] + w_k x_j[s_k + 1],

and the fit solves the normal equations of the weighted, regularised least squares (eqs. 7, 9)

    (A^T W A + lambda^2 L^T L + mu I) x = A^T W y,

with ``W`` the pair weights (0 for invalid pairs), ``L`` the second difference along ``r`` per
point, and a tiny ridge ``mu`` that only pins directions no data reaches. Products with ``A`` are
a per-pair kernel; products with ``A^T`` are a per-knot *gather* (a point collects from the pairs
where it is the entry, ``(i, k)``, and where it is the exit, ``(i - d_k, k)``), so no atomics are
needed and results are deterministic. The preconditioner is the exact pentadiagonal diagonal
block of every point (its data part is tridiagonal, ``L^T L`` pentadiagonal), factored by a banded
Cholesky per point. Dot products accumulate in float64 in fixed chunks, so CPU and CUDA sums
differ only by float32 rounding of the vectors themselves.

The module also holds the fit's other kernels, so that they compile as one module: the pixel-area
forward model (the noise-aware steps' targets, the errors), the outer steps' albedo check
(:func:`monotone_albedos`) and the stored material's projected shapes (:func:`stored_profiles`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..kernels import tiling
from ..kernels.device import resolve_device, wp
from ..model import profile

# Nothing differentiates the fit: no adjoint kernels, which would double what LLVM (CPU) and NVRTC (CUDA) compile
# (docs/design.md section 8).
wp.set_module_options({"enable_backward": False})

#: Elements each thread of a dot-product reduction sums, sequentially, in float64.
REDUCE_CHUNK = 256
#: Smallest launches split into tiles on the CPU (kernels.tiling): items that run a point's whole
#: stencil pay for a tile from a few dozen; items of a few operations (the PCG's vector updates) only
#: from many thousands, where a tile's ~30 us launch is small against its work.
TILE_POINTS = 64
#: Whether a CPU system uses the one-pass per-point product (NormalSystem.one_pass); off, it runs the
#: per-pair product and per-knot gather that CUDA runs (the tests fit both ways on the CPU).
CPU_ONE_PASS = True
#: Whether a one-pass CPU system assembles each noise-aware outer step in one pass over the pairs (kernel
#: poisson_step, from mirrored copies of the measurements made once per fit); off, the targets, blocks and
#: right-hand side are three passes (poisson_targets, point_blocks, point_gather), as CUDA runs them.
CPU_FUSED_STEP = True
TILE_KNOTS = 1024   # a knot's list of stencil entries, a reduction's chunk, a point's banded solve
TILE_ITEMS = 65536


@dataclass
class Stencil:
    """Stencil entries on the knot grid: offsets, each entry's coefficients on the knots, and per-knot lists.

    ``segment`` and ``weight`` are the pixel centre's interpolation (eq. 5); ``coef`` holds the same
    as each entry's coefficients on the knots, non-zero on ``first .. first + count - 1``: the
    operator's kernels take any such row (the preconditioner keeps its pentadiagonal part).
    """

    offsets: np.ndarray      # (K, 2) int32 (dx, dy)
    segment: np.ndarray      # (K,) int32 s_k
    weight: np.ndarray       # (K,) float32 w_k
    zero: int                # index of the zero offset (the pair of a point with itself)
    knot_start: np.ndarray   # (n + 2,) int32: entries touching knot q are knot_entry[knot_start[q]:...]
    knot_entry: np.ndarray   # (nnz,) int32 stencil index
    knot_coef: np.ndarray    # (nnz,) float32 interpolation coefficient of that entry on knot q
    segments: int
    max_radius: float = 0.0  # rs, mm (the knots are k rs / n)
    coef: np.ndarray | None = None    # (K, n + 1) float32 coefficients of each entry on the knots
    first: np.ndarray | None = None   # (K,) int32 first knot with a non-zero coefficient
    count: np.ndarray | None = None   # (K,) int32 how many knots from there
    mirror: np.ndarray | None = None  # (K,) int32 the entry of offset -d_k (-1 where the stencil lacks it)
    radii: np.ndarray | None = None   # (K,) float64 r_k, mm
    seg_order: np.ndarray | None = None  # (K,) int32 the entries by segment (stable: stencil order within one)
    seg_start: np.ndarray | None = None  # (n + 2,) int32 segment q's entries are seg_order[seg_start[q]:...]
    ring: np.ndarray | None = None       # (K,) int32 entry k's ring: its index among the distinct radii
    ring_radii: np.ndarray | None = None  # (D,) float32 the distinct radii, mm
    # The per-point kernels' tables in segment order (entry e = seg_order[e]): each read once and in order.
    seg_offsets: np.ndarray | None = None  # (K, 2) int32 offsets[seg_order]
    seg_coef: np.ndarray | None = None     # (K, 2) float32 the entry's coefficients on its segment's two knots
    seg_zero: int = -1                     # e of the zero offset


def hat_coefficients(radii_mm: np.ndarray, max_radius: float, segments: int) -> np.ndarray:
    """Coefficients ``(..., n + 1)`` of ``Phat(r)`` on the knots for radii ``r`` (eq. 5: ``1 - w``, ``w``)."""
    seg, w = profile.segment_weights(radii_mm, max_radius, segments)
    out = np.zeros(np.shape(radii_mm) + (segments + 1,))
    np.put_along_axis(out, seg[..., None], (1.0 - w)[..., None], axis=-1)
    hi = np.take_along_axis(out, seg[..., None] + 1, axis=-1) + w[..., None]
    np.put_along_axis(out, seg[..., None] + 1, hi, axis=-1)
    return out


def build_stencil(offsets: np.ndarray, radii_mm: np.ndarray, max_radius: float, segments: int) -> Stencil:
    """Segments ``s_k = floor(r_k n / rs)`` (clamped to ``n - 1``), weights ``w_k``, coefficients and knot lists."""
    seg, w = profile.segment_weights(radii_mm, max_radius, segments)  # the same rule as Phat(r)
    seg, w = seg.astype(np.int32), w.astype(np.float32)
    zero = np.flatnonzero((offsets[:, 0] == 0) & (offsets[:, 1] == 0))
    if len(zero) != 1:
        raise ValueError("the stencil must contain the zero offset exactly once")
    coef = hat_coefficients(np.asarray(radii_mm, np.float64), max_radius, segments)
    coef = np.where(coef > 1e-7, coef, 0.0).astype(np.float32)
    nonzero = coef > 0
    first = np.argmax(nonzero, axis=1).astype(np.int32)
    count = (coef.shape[1] - np.argmax(nonzero[:, ::-1], axis=1) - first).astype(np.int32)
    entries: list[list[tuple[int, float]]] = [[] for _ in range(segments + 1)]
    for k in range(len(coef)):
        for q in range(first[k], first[k] + count[k]):
            if coef[k, q] > 0.0:
                entries[q].append((k, float(coef[k, q])))
    start = np.cumsum([0] + [len(e) for e in entries]).astype(np.int32)
    flat = [pair for e in entries for pair in e]
    index = {(int(dx), int(dy)): k for k, (dx, dy) in enumerate(offsets)}
    mirror = np.array([index.get((-int(dx), -int(dy)), -1) for dx, dy in offsets], np.int32)
    # The per-point kernels visit a point's entries segment by segment, so each knot's sums stay in
    # registers (docs/design.md section 2.5); the last segment list, of knot n, is empty.
    seg_order = np.argsort(seg, kind="stable").astype(np.int32)
    seg_start = np.searchsorted(seg[seg_order], np.arange(segments + 2)).astype(np.int32)
    # Entries of one radius share their profiles' values: the rings the profile tables are taken on.
    ring_radii, ring = np.unique(np.asarray(radii_mm, np.float64), return_inverse=True)
    seg_coef = np.stack([coef[seg_order, seg[seg_order]], coef[seg_order, seg[seg_order] + 1]], axis=1)
    return Stencil(offsets=np.ascontiguousarray(offsets, np.int32), segment=seg, weight=w, zero=int(zero[0]),
                   knot_start=start, knot_entry=np.array([k for k, _ in flat], np.int32),
                   knot_coef=np.array([c for _, c in flat], np.float32), segments=segments,
                   max_radius=float(max_radius), coef=coef, first=first, count=count, mirror=mirror,
                   radii=np.asarray(radii_mm, np.float64), seg_order=seg_order, seg_start=seg_start,
                   ring=ring.astype(np.int32), ring_radii=ring_radii.astype(np.float32),
                   seg_offsets=np.ascontiguousarray(offsets[seg_order], np.int32),
                   seg_coef=np.ascontiguousarray(seg_coef, np.float32),
                   seg_zero=int(np.flatnonzero(seg_order == zero[0])[0]))


# --------------------------------------------------------------------------- kernels


@wp.func
def neighbour(px: int, py: int, dx: int, dy: int, width: int, height: int) -> int:
    """Point index of pixel ``(px + dx, py + dy)``, or -1 outside the sample."""
    x = px + dx
    y = py + dy
    if x < 0 or x >= width or y < 0 or y >= height:
        return -1
    return y * width + x


@wp.func
def pair_exit(i: int, px: int, py: int, dx: int, dy: int, width: int, height: int, local: int) -> int:
    """The exit point whose profile pair (i, d) uses: pixel ``(px + dx, py + dy)`` (-1 outside the sample),
    or the entry ``i`` itself where ``local`` (the local-homogeneous model of sparse captures, section 2.8)."""
    j = neighbour(px, py, dx, dy, width, height)
    if j >= 0 and local != 0:
        return i
    return j


@wp.func
def seen(observed: wp.vec3ub) -> wp.vec3:
    """1 in each channel of an ``observed`` mask entry that is a measurement, else 0."""
    return wp.vec3(float(observed[0]), float(observed[1]), float(observed[2]))


@wp.func
def observed_value(rd: wp.vec3, observed: wp.vec3ub) -> wp.vec3:
    """The measured Rd of a pair in each channel it is observed in, 0 in the others (a select: rd may be NaN)."""
    out = wp.vec3(0.0)
    for c in range(3):
        if observed[c] != wp.uint8(0):
            out[c] = rd[c]
    return out


@wp.func
def measured(rd: wp.vec3, observed: wp.vec3ub) -> wp.vec3:
    """The measured Rd of a pair in each channel it is observed in, -1 in the others (whatever ``rd`` holds there)."""
    out = wp.vec3(-1.0)
    for c in range(3):
        if observed[c] != wp.uint8(0):
            out[c] = rd[c]
    return out


@wp.func
def pair_value(x: wp.array2d(dtype=wp.vec3), coef: wp.array2d(dtype=float), first: wp.array(dtype=wp.int32),
               count: wp.array(dtype=wp.int32), i: int, j: int, k: int) -> wp.vec3:
    """(A x)_ik = sum_q a_kq (x_i[q] + x_j[q]): eq. 8 with the entry's coefficients (section 2.8)."""
    v = wp.vec3(0.0)
    for q in range(first[k], first[k] + count[k]):
        v = v + coef[k, q] * (x[i, q] + x[j, q])
    return v


@wp.kernel
def apply_pairs(x: wp.array2d(dtype=wp.vec3), omega: wp.array2d(dtype=wp.vec3),
                offsets: wp.array2d(dtype=wp.int32), coef: wp.array2d(dtype=float), first: wp.array(dtype=wp.int32),
                count: wp.array(dtype=wp.int32), width: int, height: int, first_item: int,
                z: wp.array2d(dtype=wp.vec3)):
    """z_ik = w_ik (A x)_ik: the modelled 2 ln Rd of every pair, weighted (paper eq. 8). Pair e = tid + first_item."""
    e = wp.tid() + first_item
    i = e // z.shape[1]
    k = e - i * z.shape[1]
    j = neighbour(i % width, i // width, offsets[k, 0], offsets[k, 1], width, height)
    om = omega[i, k]
    if j < 0 or (om[0] == 0.0 and om[1] == 0.0 and om[2] == 0.0):
        z[i, k] = wp.vec3(0.0)
        return
    z[i, k] = wp.cw_mul(om, pair_value(x, coef, first, count, i, j, k))


@wp.func
def second_difference(x: wp.array2d(dtype=wp.vec3), i: int, t: int) -> wp.vec3:
    """(L x_i)_t = x_i[t] - 2 x_i[t + 1] + x_i[t + 2] (paper eq. 9)."""
    return x[i, t] - 2.0 * x[i, t + 1] + x[i, t + 2]


@wp.kernel
def gather_normal(z: wp.array2d(dtype=wp.vec3), x: wp.array2d(dtype=wp.vec3),
                  offsets: wp.array2d(dtype=wp.int32), knot_start: wp.array(dtype=wp.int32),
                  knot_entry: wp.array(dtype=wp.int32), knot_coef: wp.array(dtype=float),
                  width: int, height: int, reg: float, ridge: float, first_item: int, out: wp.array2d(dtype=wp.vec3)):
    """out_iq = (A^T z)_iq + lambda^2 (L^T L x_i)_q + mu x_iq, gathering entry and exit pairs of point i."""
    e0 = wp.tid() + first_item
    i = e0 // out.shape[1]
    q = e0 - i * out.shape[1]
    n = x.shape[1] - 1
    px = i % width
    py = i // width
    acc = wp.vec3(0.0)
    for e in range(knot_start[q], knot_start[q + 1]):
        k = knot_entry[e]
        total = z[i, k]  # i as the entry of pair (i, k)
        p = neighbour(px, py, -offsets[k, 0], -offsets[k, 1], width, height)
        if p >= 0:
            total = total + z[p, k]  # i as the exit of pair (p, k), p = i - d_k
        acc = acc + knot_coef[e] * total
    # L^T L x: knot q appears in second differences t = q - 2 (coef 1), q - 1 (-2), q (1).
    if reg > 0.0:
        if q >= 2:
            acc = acc + reg * second_difference(x, i, q - 2)
        if q >= 1 and q - 1 <= n - 2:
            acc = acc - 2.0 * reg * second_difference(x, i, q - 1)
        if q <= n - 2:
            acc = acc + reg * second_difference(x, i, q)
    out[i, q] = acc + ridge * x[i, q]


@wp.kernel
def point_gather(z: wp.array2d(dtype=wp.vec3), offsets: wp.array2d(dtype=wp.int32),
                 seg_order: wp.array(dtype=wp.int32), seg_start: wp.array(dtype=wp.int32),
                 coef: wp.array2d(dtype=float), width: int, height: int, first_item: int,
                 out: wp.array2d(dtype=wp.vec3)):
    """out_i = (A^T z)_i: point i gathers its entry pairs (i, k) and exit pairs (i - d_k, k) in one pass
    over its stencil, segment by segment (gather_normal without the regulariser, one thread per point:
    the CPU's; normal_product)."""
    i = wp.tid() + first_item
    px = i % width
    py = i // width
    carry = wp.vec3(0.0)
    for q in range(out.shape[1]):
        low = carry
        high = wp.vec3(0.0)
        for e in range(seg_start[q], seg_start[q + 1]):
            k = seg_order[e]
            t = z[i, k]
            p = neighbour(px, py, -offsets[k, 0], -offsets[k, 1], width, height)
            if p >= 0:
                t = t + z[p, k]
            low = low + coef[k, q] * t
            high = high + coef[k, q + 1] * t
        out[i, q] = low
        carry = high


@wp.kernel
def window_sums(rd: wp.array2d(dtype=wp.vec3), observed: wp.array2d(dtype=wp.vec3ub),
                offsets: wp.array2d(dtype=wp.int32), seg_order: wp.array(dtype=wp.int32),
                seg_start: wp.array(dtype=wp.int32), coef: wp.array2d(dtype=float), width: int, height: int,
                first_item: int, total: wp.array2d(dtype=wp.vec3), count: wp.array2d(dtype=wp.vec3)):
    """total_iq = (A^T Rd)_iq and count_iq = (A^T O)_iq over point i's entry and exit pairs in one pass (Rd of the
    observed pairs O only, whatever ``rd`` holds at the others): their ratio is the hat-weighted mean of the
    measured Rd, zeros included, around radius r_q of point i (the window start of the outer steps,
    docs/design.md section 2.8). Segment by segment, as normal_product. The CPU's fused steps take the same
    sums from their records instead (record_window_sums), where the exit pairs are read in order."""
    i = wp.tid() + first_item
    px = i % width
    py = i // width
    total_carry = wp.vec3(0.0)
    count_carry = wp.vec3(0.0)
    for q in range(total.shape[1]):
        total_low = total_carry
        count_low = count_carry
        total_high = wp.vec3(0.0)
        count_high = wp.vec3(0.0)
        for e in range(seg_start[q], seg_start[q + 1]):
            k = seg_order[e]
            o = seen(observed[i, k])
            t = observed_value(rd[i, k], observed[i, k])
            p = neighbour(px, py, -offsets[k, 0], -offsets[k, 1], width, height)
            if p >= 0:
                o_exit = seen(observed[p, k])
                t = t + observed_value(rd[p, k], observed[p, k])
                o = o + o_exit
            a0 = coef[k, q]
            a1 = coef[k, q + 1]
            total_low = total_low + a0 * t
            total_high = total_high + a1 * t
            count_low = count_low + a0 * o
            count_high = count_high + a1 * o
        total[i, q] = total_low
        count[i, q] = count_low
        total_carry = total_high
        count_carry = count_high


@wp.func
def smoothness_counts(q: int, n: int) -> wp.vec2:
    """Row q of L^T L on its diagonal and first off-diagonal (docs/design.md section 2.4; rows t of L are
    (1, -2, 1) at t, t + 1, t + 2, for t = 0..n - 2): the counts lambda^2 multiplies."""
    count0 = float(0)
    if q >= 2:
        count0 += 1.0
    if q >= 1 and q - 1 <= n - 2:
        count0 += 4.0
    if q <= n - 2:
        count0 += 1.0
    count1 = float(0)
    if q <= n - 2:
        count1 -= 2.0
    if q >= 1 and q <= n - 1:
        count1 -= 2.0
    return wp.vec2(count0, count1)


@wp.kernel
def point_blocks(omega: wp.array2d(dtype=wp.vec3), offsets: wp.array2d(dtype=wp.int32),
                 mirror: wp.array(dtype=wp.int32), seg_order: wp.array(dtype=wp.int32),
                 seg_start: wp.array(dtype=wp.int32), coef: wp.array2d(dtype=float),
                 zero: int, self_factor: float, width: int, height: int, reg: float, ridge: float, first_item: int,
                 coupling: wp.array2d(dtype=wp.vec3), band0: wp.array2d(dtype=wp.vec3),
                 band1: wp.array2d(dtype=wp.vec3), band2: wp.array2d(dtype=wp.vec3)):
    """Point i's coupling weights and diagonal block in one pass over its stencil (the CPU's assemble_bands).

    c_ik = w_ik + w_jk' (j = i + d_k, d_k' = -d_k; 0 for the self pair): pair (i, k) and pair (j, k')
    join the same two points with the same coefficients a_k (equal radii), so the normal matrix's
    block (i, j) is c_ik a_k a_k^T and the data part of block (i, i) is sum_k c_ik a_k a_k^T plus the
    self pair's ``self_factor`` w_i0 (section 2.5); then lambda^2 L^T L and the ridge. Segment by
    segment, as normal_product, which reads the couplings in that order (``coupling[i, e]``).
    """
    i = wp.tid() + first_item
    n1 = band0.shape[1]
    n = n1 - 1
    px = i % width
    py = i // width
    carry = wp.vec3(0.0)  # segment q - 1's part of knot q's diagonal
    for q in range(n1):
        diag = carry
        high = wp.vec3(0.0)
        off = wp.vec3(0.0)
        for e in range(seg_start[q], seg_start[q + 1]):
            k = seg_order[e]
            c = wp.vec3(0.0)
            a0 = coef[k, q]
            a1 = coef[k, q + 1]
            if k == zero:
                diag = diag + (self_factor * a0 * a0) * omega[i, k]
            else:
                j = neighbour(px, py, offsets[k, 0], offsets[k, 1], width, height)
                if j >= 0:
                    c = omega[i, k] + omega[j, mirror[k]]
                    diag = diag + (a0 * a0) * c
                    high = high + (a1 * a1) * c
                    off = off + (a0 * a1) * c
            coupling[i, e] = c
        # lambda^2 L^T L and the ridge, as in assemble_bands.
        counts = smoothness_counts(q, n)
        band0[i, q] = diag + wp.vec3(reg * counts[0] + ridge)
        band1[i, q] = off + wp.vec3(reg * counts[1])
        band2[i, q] = wp.vec3(wp.where(q <= n - 2, reg, 0.0))
        carry = high


@wp.func
def block_row(band0: wp.array2d(dtype=wp.vec3), band1: wp.array2d(dtype=wp.vec3),
              band2: wp.array2d(dtype=wp.vec3), x: wp.array2d(dtype=wp.vec3), i: int, q: int, n1: int):
    """Row q of point i's pentadiagonal block times x_i: (B_i x_i)_q from its three stored bands."""
    v = wp.cw_mul(band0[i, q], x[i, q])
    if q + 1 < n1:
        v = v + wp.cw_mul(band1[i, q], x[i, q + 1])
    if q >= 1:
        v = v + wp.cw_mul(band1[i, q - 1], x[i, q - 1])
    if q + 2 < n1:
        v = v + wp.cw_mul(band2[i, q], x[i, q + 2])
    if q >= 2:
        v = v + wp.cw_mul(band2[i, q - 2], x[i, q - 2])
    return v


@wp.kernel
def normal_product(x: wp.array2d(dtype=wp.vec3), coupling: wp.array2d(dtype=wp.vec3),
                   band0: wp.array2d(dtype=wp.vec3), band1: wp.array2d(dtype=wp.vec3),
                   band2: wp.array2d(dtype=wp.vec3), seg_offsets: wp.array(dtype=wp.vec2i),
                   seg_coef: wp.array(dtype=wp.vec2), seg_start: wp.array(dtype=wp.int32), width: int, height: int,
                   scale: wp.vec3, first_item: int, out: wp.array2d(dtype=wp.vec3)):
    """out_i = B_i x_i + scale sum_k c_ik a_k (a_k . x_{i + d_k}): the normal product of point i in one pass.

    B_i is point i's pentadiagonal diagonal block (data, lambda^2 L^T L and ridge) and c the coupling
    weights, times ``scale`` (1, or the weights' normalisation when poisson_step left them unscaled), both
    from point_blocks or poisson_step. One thread per point visits its stencil segment by segment: an entry
    of segment q touches knots q and q + 1, so both sums stay in registers and knot q is written once
    (section 2.5). The couplings and the entries' tables are in that order (``Stencil.seg_order``), so
    every read but x_j's is sequential. The order is fixed, so the result does not depend on how the
    points are split into tiles (sections 2.5, 5.11).
    """
    i = wp.tid() + first_item
    n1 = x.shape[1]
    px = i % width
    py = i // width
    carry = wp.vec3(0.0)  # segment q - 1's part of knot q
    for q in range(n1):
        low = carry
        high = wp.vec3(0.0)
        for e in range(seg_start[q], seg_start[q + 1]):
            c = coupling[i, e]
            if c[0] != 0.0 or c[1] != 0.0 or c[2] != 0.0:  # 0: the self pair (in B_i), outside, or no data
                d = seg_offsets[e]
                j = neighbour(px, py, d[0], d[1], width, height)
                a = seg_coef[e]
                v = wp.cw_mul(c, a[0] * x[j, q] + a[1] * x[j, q + 1])
                low = low + a[0] * v
                high = high + a[1] * v
        out[i, q] = block_row(band0, band1, band2, x, i, q, n1) + wp.cw_mul(scale, low)
        carry = high


@wp.kernel
def assemble_bands(omega: wp.array2d(dtype=wp.vec3), offsets: wp.array2d(dtype=wp.int32),
                   coef: wp.array2d(dtype=float), first: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                   knot_start: wp.array(dtype=wp.int32), knot_entry: wp.array(dtype=wp.int32),
                   knot_coef: wp.array(dtype=float), zero: int, self_factor: float, width: int, height: int,
                   reg: float, ridge: float, first_item: int, band0: wp.array2d(dtype=wp.vec3),
                   band1: wp.array2d(dtype=wp.vec3), band2: wp.array2d(dtype=wp.vec3)):
    """Point i's diagonal block of the normal matrix as bands B[q, q], B[q, q+1], B[q, q+2].

    Data: sum over entry and exit pairs of w a_k a_k^T (a_k has 1 - w_k, w_k on s_k, s_k + 1);
    the pair of a point with itself has coefficient 2 on x_i[0], hence ``self_factor`` = 4 (1 + 1 from
    the generic sum plus 2 for the cross term); the local-homogeneous estimate uses 2. A pixel-area
    entry touches more than two knots: its couplings beyond the second band are moved onto the
    diagonal as absolute values, which keeps the pentadiagonal block positive definite and above
    the exact one.
    """
    e0 = wp.tid() + first_item
    i = e0 // band0.shape[1]
    q = e0 - i * band0.shape[1]
    n = band0.shape[1] - 1
    px = i % width
    py = i // width
    d0 = wp.vec3(0.0)
    d1 = wp.vec3(0.0)
    d2 = wp.vec3(0.0)
    for e in range(knot_start[q], knot_start[q + 1]):
        k = knot_entry[e]
        om = omega[i, k]
        p = neighbour(px, py, -offsets[k, 0], -offsets[k, 1], width, height)
        if k == zero:
            om = self_factor * om
        elif p >= 0:
            om = om + omega[p, k]
        c = knot_coef[e]
        for t in range(first[k], first[k] + count[k]):
            cc = c * coef[k, t]
            if t == q:
                d0 = d0 + cc * om
            elif t == q + 1:
                d1 = d1 + cc * om
            elif t == q + 2:
                d2 = d2 + cc * om
            elif t > q + 2 or t < q - 2:
                d0 = d0 + cc * om
    counts = smoothness_counts(q, n)  # lambda^2 L^T L
    band0[i, q] = d0 + wp.vec3(reg * counts[0] + ridge)
    band1[i, q] = d1 + wp.vec3(reg * counts[1])
    band2[i, q] = d2 + wp.vec3(wp.where(q <= n - 2, reg, 0.0))


@wp.func
def cw_sqrt(v: wp.vec3) -> wp.vec3:
    return wp.vec3(wp.sqrt(v[0]), wp.sqrt(v[1]), wp.sqrt(v[2]))


@wp.kernel
def factor_bands(band0: wp.array2d(dtype=wp.vec3), band1: wp.array2d(dtype=wp.vec3),
                 band2: wp.array2d(dtype=wp.vec3), first_item: int, l0: wp.array2d(dtype=wp.vec3),
                 l1: wp.array2d(dtype=wp.vec3), l2: wp.array2d(dtype=wp.vec3)):
    """Banded Cholesky B = L L^T of every point's pentadiagonal block (l1, l2: first and second sub-diagonals)."""
    i = wp.tid() + first_item
    n1 = band0.shape[1]
    for q in range(n1):
        a2 = wp.vec3(0.0)
        a1 = wp.vec3(0.0)
        if q >= 2:
            a2 = wp.cw_div(band2[i, q - 2], l0[i, q - 2])
        if q >= 1:
            a1 = band1[i, q - 1]
            if q >= 2:
                a1 = a1 - wp.cw_mul(a2, l1[i, q - 1])
            a1 = wp.cw_div(a1, l0[i, q - 1])
        l2[i, q] = a2
        l1[i, q] = a1
        l0[i, q] = cw_sqrt(band0[i, q] - wp.cw_mul(a1, a1) - wp.cw_mul(a2, a2))


@wp.kernel
def solve_bands(l0: wp.array2d(dtype=wp.vec3), l1: wp.array2d(dtype=wp.vec3), l2: wp.array2d(dtype=wp.vec3),
                rhs: wp.array2d(dtype=wp.vec3), first_item: int, out: wp.array2d(dtype=wp.vec3)):
    """out_i = B_i^-1 rhs_i by forward and back substitution with the banded factor."""
    i = wp.tid() + first_item
    n1 = l0.shape[1]
    for q in range(n1):
        v = rhs[i, q]
        if q >= 1:
            v = v - wp.cw_mul(l1[i, q], out[i, q - 1])
        if q >= 2:
            v = v - wp.cw_mul(l2[i, q], out[i, q - 2])
        out[i, q] = wp.cw_div(v, l0[i, q])
    for step in range(n1):
        q = n1 - 1 - step
        v = out[i, q]
        if q + 1 < n1:
            v = v - wp.cw_mul(l1[i, q + 1], out[i, q + 1])
        if q + 2 < n1:
            v = v - wp.cw_mul(l2[i, q + 2], out[i, q + 2])
        out[i, q] = wp.cw_div(v, l0[i, q])


@wp.kernel
def dot_partials(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), chunk: int, first_item: int,
                 partial: wp.array(dtype=wp.vec3d)):
    """Per-channel sums of a * b over fixed chunks, in float64 (deterministic, no atomics)."""
    t = wp.tid() + first_item
    acc = wp.vec3d(0.0)
    end = wp.min((t + 1) * chunk, a.shape[0])
    for e in range(t * chunk, end):
        acc = acc + wp.vec3d(wp.cw_mul(a[e], b[e]))
    partial[t] = acc


@wp.kernel
def dot_total(partial: wp.array(dtype=wp.vec3d), out: wp.array(dtype=wp.vec3d), slot: int):
    """Sum the partials in order into ``out[slot]`` (one thread)."""
    acc = wp.vec3d(0.0)
    for t in range(partial.shape[0]):
        acc = acc + partial[t]
    out[slot] = acc


@wp.func
def channel_ratio(num: wp.vec3d, den: wp.vec3d) -> wp.vec3:
    """num / den per channel, 0 where den <= 0 (a converged or empty channel stays put)."""
    out = wp.vec3(0.0)
    for c in range(3):
        if den[c] > 0.0:
            out[c] = float(num[c] / den[c])
    return out


@wp.kernel
def cg_step(x: wp.array(dtype=wp.vec3), r: wp.array(dtype=wp.vec3), p: wp.array(dtype=wp.vec3),
            q: wp.array(dtype=wp.vec3), dots: wp.array(dtype=wp.vec3d), first_item: int):
    """x += alpha p, r -= alpha q with alpha = <r, z> / <p, q> per channel (dots[0], dots[1])."""
    e = wp.tid() + first_item
    alpha = channel_ratio(dots[0], dots[1])
    x[e] = x[e] + wp.cw_mul(alpha, p[e])
    r[e] = r[e] - wp.cw_mul(alpha, q[e])


@wp.kernel
def cg_direction(p: wp.array(dtype=wp.vec3), z: wp.array(dtype=wp.vec3), dots: wp.array(dtype=wp.vec3d),
                 first_item: int):
    """p = z + beta p with beta = <r, z>_new / <r, z>_old per channel (dots[2], dots[0])."""
    e = wp.tid() + first_item
    p[e] = z[e] + wp.cw_mul(channel_ratio(dots[2], dots[0]), p[e])


@wp.kernel
def copy_dot(dots: wp.array(dtype=wp.vec3d), src: int, dst: int):
    dots[dst] = dots[src]


@wp.kernel
def relative_error(y: wp.array2d(dtype=wp.vec3), valid: wp.array2d(dtype=wp.vec3), x: wp.array2d(dtype=wp.vec3),
                   offsets: wp.array2d(dtype=wp.int32), segment: wp.array(dtype=wp.int32),
                   weight: wp.array(dtype=float), width: int, height: int, err: wp.array(dtype=float)):
    """e_i = ||Rd_meas(i, .) - Rd_fit(i, .)|| / ||Rd_meas(i, .)|| over i's valid stencil, channels summed.

    ``y`` holds 2 ln Rd_meas; the fit is Rd = exp((A x) / 2) (docs/design.md section 2, error metric).
    """
    i = wp.tid()
    px = i % width
    py = i // width
    num = float(0.0)
    den = float(0.0)
    for k in range(offsets.shape[0]):
        j = neighbour(px, py, offsets[k, 0], offsets[k, 1], width, height)
        if j < 0:
            continue
        s = segment[k]
        w = weight[k]
        v = (1.0 - w) * (x[i, s] + x[j, s]) + w * (x[i, s + 1] + x[j, s + 1])
        for c in range(3):
            if valid[i, k][c] > 0.0:
                meas = wp.exp(0.5 * y[i, k][c])
                diff = meas - wp.exp(0.5 * v[c])
                num += diff * diff
                den += meas * meas
    err[i] = wp.where(den > 0.0, wp.sqrt(num / wp.max(den, 1.0e-30)), -1.0)


#: 2 pi to float64 precision (``wp.pi`` is a float32 constant in a kernel).
TWO_PI = wp.constant(2.0 * np.pi)


@wp.func
def radial_moment(a: wp.float64, s: wp.float64, k: wp.float64) -> wp.float64:
    """``e^a (k E1(s) + E2(s))``, ``E1 = (e^s - 1) / s``, ``E2 = (e^s (s - 1) + 1) / s^2``: a radial segment's
    ``int e^f r dr`` over ``h^2``, ``f`` rising by ``s`` from ``a`` at ``r = k h`` (profile._knot_moments).

    Their series where ``|s| < 1e-3`` (exact to ~1e-14); elsewhere ``e^s - 1`` without an ``expm1``, whose
    cancellation in E2's numerator leaves at most ``eps / s^2`` ~ 2e-10 relative: far below the outer
    steps' tolerance of 1e-3 (:meth:`NormalSystem.albedos`) and the float32 rounding of a stored shape's
    normalisation (:func:`stored_profiles`)."""
    e1 = wp.float64(0.0)
    e2 = wp.float64(0.0)
    if wp.abs(s) < wp.float64(1.0e-3):
        e1 = wp.float64(1.0) + s / wp.float64(2.0) + s * s / wp.float64(6.0) + s * s * s / wp.float64(24.0)
        e2 = wp.float64(0.5) + s / wp.float64(3.0) + s * s / wp.float64(8.0) + s * s * s / wp.float64(30.0)
    else:
        excess = wp.exp(s) - wp.float64(1.0)
        e1 = excess / s
        e2 = (excess * (s - wp.float64(1.0)) + s) / (s * s)
    return wp.exp(a) * (k * e1 + e2)


@wp.kernel
def monotone_albedos(x: wp.array2d(dtype=wp.vec3), h: wp.float64, first_item: int, out: wp.array(dtype=wp.vec3d)):
    """``C = 2 pi h^2 sum_k e^(a_k) (k E1(s_k) + E2(s_k))`` of point i's knots made non-increasing: the albedo
    the fit would store (fitting.monotone_log_profiles, then profile.albedo; docs/design.md section 3).

    Knot 0 is lifted to knot 1, then a running minimum runs outward; a segment whose rise is not finite
    (a ``-inf`` knot) is taken as flat, as profile.albedo takes it."""
    i = wp.tid() + first_item
    n = x.shape[1] - 1
    total = wp.vec3d()
    for c in range(3):
        a = wp.float64(wp.max(x[i, 0][c], x[i, 1][c]))
        sum_c = wp.float64(0.0)
        for k in range(n):
            b = wp.min(wp.float64(x[i, k + 1][c]), a)
            s = b - a
            if not wp.isfinite(s):
                s = wp.float64(0.0)
            sum_c += radial_moment(a, s, wp.float64(k))
            a = b
        total[c] = wp.float64(TWO_PI) * h * h * sum_c
    out[i] = total


# --------------------------------------------------------------------------- driver


@dataclass
class SolveResult:
    """Solution ``x`` (m, n + 1, 3) and how the solve went."""

    x: np.ndarray
    iterations: int
    residual: float          # final max over channels of ||r|| / ||b||
    history: list[float]
    seconds: float
    converged: bool
    start_residual: np.ndarray | None = None  # ||b - N x0|| per channel (the outer steps' forcing, section 2.5)


class NormalSystem:
    """The fit's normal equations on one Warp device: operator, preconditioner, right-hand side."""

    def __init__(self, y: np.ndarray | None, omega: np.ndarray | None, stencil: Stencil, width: int, height: int,
                 lam: float, device: str = "cpu", ridge_scale: float = 1e-6, mean_weight: float | None = None,
                 assemble: bool = True):
        self.device = resolve_device(device)
        dev = self.device
        m, k = width * height, len(stencil.offsets)
        self.shape = (m, stencil.segments + 1)
        self.pair_shape = (m, k)
        self.width, self.height, self.stencil = width, height, stencil
        self.max_radius = float(stencil.max_radius)
        self.reg = float(lam) ** 2
        arr = lambda a, dtype: wp.array(np.ascontiguousarray(a), dtype=dtype, device=dev)  # noqa: E731
        # Targets and weights (copies: the system rewrites them): None leaves them to the first
        # ForwardModel.retarget, which on the CPU's fused step never needs them (allocated when first used).
        self._y = None if y is None else arr(np.asarray(y, dtype=np.float32), wp.vec3)
        self._omega = None if omega is None else arr(np.asarray(omega, dtype=np.float32), wp.vec3)
        self._pairs = None  # the per-pair product's scratch (the CUDA path's, and the log-domain targets')
        self.offsets = arr(stencil.offsets, wp.int32)
        self.segment = arr(stencil.segment, wp.int32)
        self.weight = arr(stencil.weight, float)
        self.coef = wp.array(np.ascontiguousarray(stencil.coef, np.float32), dtype=float, device=dev)
        self.first = arr(stencil.first, wp.int32)
        self.count = arr(stencil.count, wp.int32)
        self.knot_start = arr(stencil.knot_start, wp.int32)
        self.knot_entry = arr(stencil.knot_entry, wp.int32)
        self.knot_coef = arr(stencil.knot_coef, float)
        self.seg_order, self.seg_start = arr(stencil.seg_order, wp.int32), arr(stencil.seg_start, wp.int32)
        self.seg_offsets, self.seg_coef = arr(stencil.seg_offsets, wp.vec2i), arr(stencil.seg_coef, wp.vec2)
        # The ridge is relative to the data's typical diagonal, so it only pins unreached directions.
        if mean_weight is None:
            if omega is None:
                raise ValueError("a system without weights needs its mean_weight")
            count = np.count_nonzero(omega)
            mean_weight = float(omega.sum(dtype=np.float64) / count) if count else 1.0
        self.ridge = ridge_scale * mean_weight * 2.0 * k / (stencil.segments + 1)
        # The one-pass product (normal_product) pays on the CPU, where a launch is a loop on one core
        # and a thread per point reads its stencil's weights once; on CUDA the per-pair product and the
        # per-knot gather keep every lane busy (section 2.5). Both need a symmetric stencil.
        mirror = stencil.mirror
        self.one_pass = (CPU_ONE_PASS and not self.device.is_cuda and mirror is not None and bool((mirror >= 0).all())
                         and bool((stencil.count <= 2).all()))
        if self.one_pass:
            self.mirror = arr(mirror, wp.int32)
            self.coupling = wp.empty((m, k), dtype=wp.vec3, device=dev)  # point_blocks or poisson_step writes all
            self.coupling_scale = wp.vec3(1.0)
        # assemble=False: the caller sets the weights before the first solve (ForwardModel.retarget).
        if assemble:
            self.update_weights()
        self._valid, self._valid_source = None, None  # the validity mask, uploaded once by errors()

    def zeros(self) -> wp.array:
        return wp.zeros(self.shape, dtype=wp.vec3, device=self.device)

    def set_regulariser(self, lam: float) -> None:
        """Set ``lambda`` of ``lambda^2 L^T L`` (a system made with ``assemble=False``, before its weights are set:
        the fit's regulariser waits for the noise sums taken on the device, :meth:`ForwardModel.noise_sums`)."""
        self.reg = float(lam) ** 2

    @property
    def y(self) -> wp.array:
        """The targets ``2 ln Rd`` (or working responses) of every pair, ``(m, K)``."""
        if self._y is None:
            self._y = wp.zeros(self.pair_shape, dtype=wp.vec3, device=self.device)
        return self._y

    @property
    def omega(self) -> wp.array:
        """The pair weights ``W``, ``(m, K)``."""
        if self._omega is None:
            self._omega = wp.zeros(self.pair_shape, dtype=wp.vec3, device=self.device)
        return self._omega

    @property
    def pairs(self) -> wp.array:
        """Scratch of one value per pair, ``(m, K)``."""
        if self._pairs is None:
            self._pairs = wp.zeros(self.pair_shape, dtype=wp.vec3, device=self.device)
        return self._pairs

    def launch(self, kernel, dim: int, inputs: list, outputs: list = (), min_items: int = TILE_ITEMS) -> None:
        """A 1-D launch of ``kernel`` (its ``first_item`` after ``inputs``), split into tiles on every CPU core
        from ``min_items`` items."""
        tiling.launch(kernel, dim, list(inputs), list(outputs), device=self.device, min_items=min_items)

    def _bands(self, self_factor: float) -> list[wp.array]:
        bands = [self.zeros() for _ in range(3)]
        s = self.stencil
        if self.one_pass:  # the coupling weights come with them
            self.launch(point_blocks, self.shape[0], [
                self.omega, self.offsets, self.mirror, self.seg_order, self.seg_start, self.coef, s.zero, self_factor,
                self.width, self.height, self.reg, self.ridge], [self.coupling, *bands], min_items=TILE_POINTS)
            return bands
        self.launch(assemble_bands, self.shape[0] * self.shape[1], [
            self.omega, self.offsets, self.coef, self.first, self.count, self.knot_start, self.knot_entry,
            self.knot_coef, s.zero, self_factor, self.width, self.height, self.reg, self.ridge], bands,
            min_items=TILE_KNOTS)
        return bands

    def _factor(self, self_factor: float, bands: list[wp.array] | None = None) -> tuple[wp.array, wp.array, wp.array]:
        bands = bands or self._bands(self_factor)
        factor = [self.zeros() for _ in range(3)]
        self.launch(factor_bands, self.shape[0], bands, factor, min_items=TILE_KNOTS)
        return tuple(factor)

    def update_weights(self) -> None:
        """Refresh what depends on the pair weights :attr:`omega`: the preconditioner and the coupling weights."""
        bands = self._bands(self_factor=4.0)
        self.factor = self._factor(4.0, bands)
        if self.one_pass:
            self.bands, self.coupling_scale = bands, wp.vec3(1.0)

    def forward(self, x: wp.array, out: wp.array) -> None:
        """``out = W A x`` over all pairs."""
        self.launch(apply_pairs, self.pairs.size, [
            x, self.omega, self.offsets, self.coef, self.first, self.count, self.width, self.height], [out])

    def gather(self, z: wp.array, x: wp.array, reg: float, ridge: float, out: wp.array) -> None:
        """``out = A^T z + reg L^T L x + ridge x``."""
        if self.one_pass and reg == 0.0 and ridge == 0.0:
            self.launch(point_gather, self.shape[0], [z, self.offsets, self.seg_order, self.seg_start, self.coef,
                                                      self.width, self.height], [out], min_items=TILE_POINTS)
            return
        self.launch(gather_normal, self.shape[0] * self.shape[1], [
            z, x, self.offsets, self.knot_start, self.knot_entry, self.knot_coef, self.width, self.height,
            reg, ridge], [out], min_items=TILE_KNOTS)

    def apply(self, x: wp.array, out: wp.array) -> None:
        """``out = (A^T W A + lambda^2 L^T L + mu I) x``."""
        if self.one_pass:
            self.launch(normal_product, self.shape[0], [
                x, self.coupling, *self.bands, self.seg_offsets, self.seg_coef, self.seg_start, self.width,
                self.height, self.coupling_scale], [out], min_items=TILE_POINTS)
            return
        self.forward(x, self.pairs)
        self.gather(self.pairs, x, self.reg, self.ridge, out)

    def rhs(self, out: wp.array) -> None:
        """``out = A^T W y``."""
        self.launch(scale_pairs, self.pairs.size, [self.y.flatten(), self.omega.flatten(), 1.0],
                    [self.pairs.flatten()])
        self.gather(self.pairs, out, 0.0, 0.0, out)

    def precondition(self, r: wp.array, out: wp.array, factor=None) -> None:
        """``out = M^-1 r`` with the per-point diagonal blocks."""
        self.launch(solve_bands, self.shape[0], [*(factor or self.factor), r], [out], min_items=TILE_KNOTS)

    def local_estimate(self) -> wp.array:
        """Local-homogeneous start: each point's profile fitted as if its neighbours shared it.

        With ``x_j = x_i`` every pair gives ``ln Rd = a_k . x_i``; the least-squares solution is the
        block system assembled like the preconditioner but without the self-pair's cross term.
        """
        rhs, x = self.zeros(), self.zeros()
        self.launch(scale_pairs, self.pairs.size, [self.y.flatten(), self.omega.flatten(), 0.5],
                    [self.pairs.flatten()])
        self.gather(self.pairs, rhs, 0.0, 0.0, rhs)
        self.precondition(rhs, x, factor=self._factor(self_factor=2.0))
        return x

    def albedos(self, x: wp.array) -> np.ndarray:
        """Albedos ``(m, 3)`` (float64) of the knots ``x`` made monotone, as they would be stored (the outer
        steps' convergence check): one pass on the system's device (:func:`monotone_albedos`)."""
        out = wp.empty(self.shape[0], dtype=wp.vec3d, device=self.device)
        self.launch(monotone_albedos, self.shape[0], [x, wp.float64(self.stencil.max_radius / self.stencil.segments)],
                    [out], min_items=TILE_POINTS)
        return out.numpy()

    def errors(self, x: wp.array, valid: np.ndarray) -> np.ndarray:
        """Per-point relative error of the fitted Rd (-1 where a point has no valid pair)."""
        if self._valid_source is not valid:
            self._valid = wp.array(valid.astype(np.float32), dtype=wp.vec3, device=self.device)
            self._valid_source = valid
        err = wp.zeros(self.shape[0], dtype=float, device=self.device)
        wp.launch(relative_error, dim=self.shape[0], device=self.device, inputs=[
            self.y, self._valid, x, self.offsets, self.segment, self.weight, self.width, self.height, err])
        return err.numpy()


@wp.kernel
def scale_pairs(y: wp.array(dtype=wp.vec3), omega: wp.array(dtype=wp.vec3), factor: float, first_item: int,
                out: wp.array(dtype=wp.vec3)):
    """out = factor * W y, over the flattened pairs."""
    e = wp.tid() + first_item
    out[e] = factor * wp.cw_mul(omega[e], y[e])


class _Dots:
    """Deterministic per-channel dot products into a small device array of slots."""

    def __init__(self, size: int, device):
        self.device = device
        self.parts = wp.zeros((size + REDUCE_CHUNK - 1) // REDUCE_CHUNK, dtype=wp.vec3d, device=device)
        self.slots = wp.zeros(4, dtype=wp.vec3d, device=device)

    def __call__(self, a: wp.array, b: wp.array, slot: int) -> None:
        tiling.launch(dot_partials, self.parts.shape[0], [a.flatten(), b.flatten(), REDUCE_CHUNK], [self.parts],
                      device=self.device, min_items=TILE_KNOTS)
        wp.launch(dot_total, dim=1, device=self.device, inputs=[self.parts, self.slots, slot])


def solve(system: NormalSystem, x0: wp.array | None = None, tol: float = 1e-4, max_iters: int = 200,
          precondition: bool = True, progress: Callable[[int, float], None] | None = None,
          relative_to_start: bool = False, rhs: wp.array | None = None) -> SolveResult:
    """Preconditioned CG on the normal equations, three channels at once.

    Stops when ``||r|| / ||b|| <= tol`` in every channel or after ``max_iters`` iterations; with
    ``relative_to_start`` the test is against the starting residual instead (a warm-started step
    of an outer iteration, whose change is small against ``b``). ``precondition=False`` runs plain
    CG (for comparison). ``rhs``: the right-hand side when the caller has it (ForwardModel.retarget's one
    pass), else ``A^T W y``. Without ``x0`` the start is 0, whose residual is ``b`` itself.
    """
    dev = system.device
    start = time.perf_counter()
    x = system.zeros()
    if rhs is None:
        b = system.zeros()
        system.rhs(b)
    else:
        b = rhs
    r, z, p, q = system.zeros(), system.zeros(), system.zeros(), system.zeros()
    if x0 is not None:  # else x0 = 0 and N x0 = 0, as q already is
        wp.copy(x, x0)
        system.apply(x, q)
    system.launch(subtract, b.size, [b.flatten(), q.flatten()], [r.flatten()])
    dots = _Dots(b.size, dev)
    dots(b, b, 3)
    b_norm = np.sqrt(np.maximum(dots.slots.numpy()[3], 1e-300))

    def apply_m(src, dst):
        if precondition:
            system.precondition(src, dst)
        else:
            wp.copy(dst, src)

    apply_m(r, z)
    wp.copy(p, z)
    dots(r, z, 0)
    history, iterations, converged = [], 0, False
    start_norm = np.sqrt(np.abs(_dot_host(r, r, dots)))
    if relative_to_start:
        b_norm = np.maximum(start_norm, 1e-150)
    rel = float(np.max(start_norm / b_norm))
    history.append(rel)
    while iterations < max_iters and rel > tol:
        system.apply(p, q)
        dots(p, q, 1)
        system.launch(cg_step, x.size, [x.flatten(), r.flatten(), p.flatten(), q.flatten(), dots.slots])
        apply_m(r, z)
        dots(r, z, 2)
        system.launch(cg_direction, x.size, [p.flatten(), z.flatten(), dots.slots])
        wp.launch(copy_dot, dim=1, device=dev, inputs=[dots.slots, 2, 0])
        iterations += 1
        rel = float(np.max(np.sqrt(np.abs(_dot_host(r, r, dots))) / b_norm))
        history.append(rel)
        if progress:
            progress(iterations, rel)
    converged = rel <= tol
    result = x.numpy()
    return SolveResult(x=result, iterations=iterations, residual=rel, history=history,
                       seconds=time.perf_counter() - start, converged=converged, start_residual=start_norm)


def _dot_host(a: wp.array, b: wp.array, dots: _Dots) -> np.ndarray:
    """<a, b> per channel, read back to the host (the convergence test)."""
    dots(a, b, 3)
    return dots.slots.numpy()[3]


@wp.kernel
def subtract(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), first_item: int, out: wp.array(dtype=wp.vec3)):
    e = wp.tid() + first_item
    out[e] = a[e] - b[e]


# --------------------------------------------------------------------------- the pixel-area forward model

#: ``ln P`` standing for ``P = 0`` (beyond a stored range, or outside the sample) in the forward model.
LOG_ZERO = -1.0e30
#: The working residual of the noise-aware objective, ``2 (Rd - mu) / mu``, is capped here; it binds only
#: where ``mu`` is so small against the measurement that the pair's weight ``~ mu^2`` makes it negligible.
MAX_WORKING_RESIDUAL = 1.0e6
#: Below this predicted Rd (1/mm^2) a pair carries no weight in the noise-aware objective (float32 range).
MIN_PREDICTED = 1.0e-30


@wp.func
def node_log_profile(table: wp.array2d(dtype=wp.vec3), scale: wp.array(dtype=wp.vec3),
                     offset: wp.array(dtype=wp.vec3), cut: int, i: int, c: int, rho: float) -> float:
    """ln P_i(rho) of channel c from knots ``table[i]`` at ``rho * scale[i][c]`` knot positions, plus ``offset``.

    Fitted log profiles: ``scale = n / rs``, ``offset = 0``, and the last segment continues beyond
    ``rs`` (eq. 5). Stored materials: ``table = ln S``, ``scale = n / alpha``, ``offset = ln(C / alpha^2)``
    and ``cut = 1``: P = 0 beyond alpha (paper eq. 10; profile.eval_params_profile).
    """
    n = table.shape[1] - 1
    pos = rho * scale[i][c]
    if cut != 0 and pos > float(n) * 1.000001:
        return LOG_ZERO
    s = wp.clamp(int(wp.floor(pos)), 0, n - 1)
    w = pos - float(s)
    return offset[i][c] + (1.0 - w) * table[i, s][c] + w * table[i, s + 1][c]


@wp.kernel
def pixel_pairs(table: wp.array2d(dtype=wp.vec3), scale: wp.array(dtype=wp.vec3), offset: wp.array(dtype=wp.vec3),
                cut: int, offsets: wp.array2d(dtype=wp.int32), node_r: wp.array2d(dtype=float),
                node_w: wp.array2d(dtype=float), nodes: wp.array(dtype=wp.int32), entries: wp.array(dtype=wp.int32),
                local: int, width: int, height: int, first_item: int, out: wp.array2d(dtype=wp.vec3)):
    """out_ik = 2 ln mean_pixel Rd = 2 ln sum_q w_kq exp((ln P_i(rho_kq) + ln P_j(rho_kq)) / 2), j = i + d_k.

    The pixel-area model of docs/design.md section 2.8, by a running log-sum-exp (no overflow);
    LOG_ZERO where j leaves the sample or the model is 0 there. ``local``: the exit's profile is
    taken to be the entry's (the local-homogeneous model of sparse captures). ``nodes[k]``: entry k's
    nodes are its first ones (one, the centre, beyond the near pixels). Item e is point e // E and
    stencil entry ``entries[e % E]`` (the E pixel-area entries), written to slot e % E of ``out`` (m, E).
    """
    e = wp.tid() + first_item
    i = e // entries.shape[0]
    slot = e - i * entries.shape[0]
    k = entries[slot]
    j = pair_exit(i, i % width, i // width, offsets[k, 0], offsets[k, 1], width, height, local)
    res = wp.vec3(LOG_ZERO)
    if j >= 0:
        for c in range(3):
            top = float(LOG_ZERO)
            acc = float(0.0)
            for q in range(nodes[k]):
                wq = node_w[k, q]
                if wq > 0.0:
                    rho = node_r[k, q]
                    f = 0.5 * (node_log_profile(table, scale, offset, cut, i, c, rho)
                               + node_log_profile(table, scale, offset, cut, j, c, rho))
                    if f > top:
                        acc = acc * wp.exp(top - f) + wq
                        top = f
                    else:
                        acc = acc + wq * wp.exp(f - top)
            if top > 0.25 * LOG_ZERO:
                res[c] = 2.0 * top
                if acc != 1.0:  # a pixel of many nodes (one node of weight 1 beyond the near pixels: ln 1 = 0)
                    res[c] = 2.0 * (top + wp.log(acc))
    out[i, slot] = res


@wp.func
def pair_model(model: wp.array2d(dtype=wp.vec3), pixel: wp.array(dtype=wp.int32), centre: wp.vec3, i: int,
               k: int) -> wp.vec3:
    """2 ln mu_ik: the pixel-area model where entry k has one (pixel_pairs, in slot ``pixel[k] - 1``), else
    the centre sample (A x)_ik.

    An entry modelled at its pixel's centre has one node of weight 1 at its own radius, where
    ln P_i + ln P_j is the centre operator's row (section 2.8), so only the near pixels are evaluated.
    """
    if pixel[k] != 0:
        return model[i, pixel[k] - 1]
    return centre


@wp.kernel
def log_targets(model: wp.array2d(dtype=wp.vec3), pixel: wp.array(dtype=wp.int32), x: wp.array2d(dtype=wp.vec3),
                y_meas: wp.array2d(dtype=wp.vec3), offsets: wp.array2d(dtype=wp.int32), coef: wp.array2d(dtype=float),
                first: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), local: int, width: int,
                height: int, first_item: int, y: wp.array2d(dtype=wp.vec3)):
    """y_ik = 2 ln Rd_meas - g_ik with the pixel gain g = 2 ln mu_ik - (A x)_ik (deferred correction, section 2.8).

    One thread per point i, over its stencil.
    """
    i = wp.tid() + first_item
    px = i % width
    py = i // width
    for k in range(y.shape[1]):
        j = pair_exit(i, px, py, offsets[k, 0], offsets[k, 1], width, height, local)
        out = wp.vec3(0.0)
        if j >= 0:
            centre = pair_value(x, coef, first, count, i, j, k)
            m = pair_model(model, pixel, centre, i, k)
            for c in range(3):
                if m[c] > 0.25 * LOG_ZERO:
                    out[c] = y_meas[i, k][c] - (m[c] - centre[c])
                else:
                    out[c] = y_meas[i, k][c]
        y[i, k] = out


@wp.kernel
def poisson_targets(model: wp.array2d(dtype=wp.vec3), pixel: wp.array(dtype=wp.int32), x: wp.array2d(dtype=wp.vec3),
                    rd: wp.array2d(dtype=wp.vec3), observed: wp.array2d(dtype=wp.vec3ub),
                    offsets: wp.array2d(dtype=wp.int32),
                    coef: wp.array2d(dtype=float), first: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                    floor: wp.vec3, local: int, width: int, height: int, first_item: int,
                    y: wp.array2d(dtype=wp.vec3), omega: wp.array2d(dtype=wp.vec3),
                    weight_sum: wp.array(dtype=wp.vec3)):
    """One Fisher-scoring step of the noise-aware objective (docs/design.md section 2.8), per pair and channel:

    y = (A x) + 2 (Rd - mu) / mu (the working response, zeros included), omega = mu^2 / (f (mu + f)),
    the inverse variance of 2 ln Rd under shot noise of one-count level f plus a floor f^2. One
    thread per point i, over its stencil; ``weight_sum``: sum_k omega_ik, for the weights' normalisation.
    """
    i = wp.tid() + first_item
    px = i % width
    py = i // width
    total = wp.vec3(0.0)
    for k in range(y.shape[1]):
        j = pair_exit(i, px, py, offsets[k, 0], offsets[k, 1], width, height, local)
        yv = wp.vec3(0.0)
        om = wp.vec3(0.0)
        meas = measured(rd[i, k], observed[i, k])
        if j >= 0 and wp.max(meas) >= 0.0:
            centre = pair_value(x, coef, first, count, i, j, k)
            m = pair_model(model, pixel, centre, i, k)
            for c in range(3):
                if meas[c] >= 0.0 and m[c] > 0.25 * LOG_ZERO:
                    mu = wp.exp(0.5 * m[c])
                    if mu > MIN_PREDICTED:
                        yv[c] = centre[c] + wp.min(2.0 * (meas[c] - mu) / mu, MAX_WORKING_RESIDUAL)
                        om[c] = mu * mu / (floor[c] * (mu + floor[c]))
        y[i, k] = yv
        omega[i, k] = om
        total = total + om
    weight_sum[i] = total


#: The blocks mirror_records copies: this many consecutive points times this many consecutive entries, so the
#: rows it reads (the mirrored pairs') and writes stay in cache from one entry to the next (a few hundred KB).
MIRROR_POINTS = 64
MIRROR_ENTRIES = 32


@wp.kernel
def mirror_records(rd: wp.array2d(dtype=wp.vec3), observed: wp.array2d(dtype=wp.vec3ub),
                   seg_order: wp.array(dtype=wp.int32), seg_offsets: wp.array(dtype=wp.vec2i),
                   mirror: wp.array(dtype=wp.int32), width: int, height: int, first_item: int,
                   mirrored: wp.array2d(dtype=wp.vec3)):
    """mirrored_ie = the measured Rd of the mirrored pair (j, k'), k = seg_order[e], j = i + d_k, d_k' = -d_k,
    where observed, else -1 (-1 where j leaves the sample): each pair's mirror in point i's row, in segment
    order, made once per fit so that poisson_step reads it sequentially.

    A transpose: pair (j, k') lies in another point's row for every entry, so one item copies a block of
    MIRROR_POINTS points by MIRROR_ENTRIES entries, entry by entry, and the rows it touches are still in
    cache for the next entry (whose mirror is the neighbouring column of nearly the same rows).
    """
    t = wp.tid() + first_item
    m = rd.shape[0]
    blocks = (m + MIRROR_POINTS - 1) // MIRROR_POINTS
    e0 = (t // blocks) * MIRROR_ENTRIES
    i0 = (t % blocks) * MIRROR_POINTS
    for e in range(e0, wp.min(e0 + MIRROR_ENTRIES, rd.shape[1])):
        k = seg_order[e]
        d = seg_offsets[e]
        mk = mirror[k]
        for i in range(i0, wp.min(i0 + MIRROR_POINTS, m)):
            b = wp.vec3(-1.0)
            j = neighbour(i % width, i // width, d[0], d[1], width, height)
            if j >= 0:
                b = measured(rd[j, mk], observed[j, mk])
            mirrored[i, e] = b


@wp.kernel
def record_window_sums(rd: wp.array2d(dtype=wp.vec3), observed: wp.array2d(dtype=wp.vec3ub),
                       mirrored: wp.array2d(dtype=wp.vec3), seg_order: wp.array(dtype=wp.int32),
                       seg_coef: wp.array(dtype=wp.vec2), seg_start: wp.array(dtype=wp.int32), first_item: int,
                       total: wp.array2d(dtype=wp.vec3), count: wp.array2d(dtype=wp.vec3)):
    """window_sums from point i's own row: total_iq = (A^T Rd)_iq and count_iq = (A^T O)_iq over its entry
    pairs (i, k) and its exit pairs, which are the mirrored pairs of its row (mirror_records; measured Rd is
    never negative, so -1 marks the unobserved), segment by segment, as normal_product."""
    i = wp.tid() + first_item
    total_carry = wp.vec3(0.0)
    count_carry = wp.vec3(0.0)
    for q in range(total.shape[1]):
        total_low = total_carry
        count_low = count_carry
        total_high = wp.vec3(0.0)
        count_high = wp.vec3(0.0)
        for e in range(seg_start[q], seg_start[q + 1]):
            k = seg_order[e]
            o = seen(observed[i, k])
            t = observed_value(rd[i, k], observed[i, k])
            b = mirrored[i, e]
            for c in range(3):
                if b[c] >= 0.0:
                    o[c] = o[c] + 1.0
                    t[c] = t[c] + b[c]
            h = seg_coef[e]
            total_low = total_low + h[0] * t
            total_high = total_high + h[1] * t
            count_low = count_low + h[0] * o
            count_high = count_high + h[1] * o
        total[i, q] = total_low
        count[i, q] = count_low
        total_carry = total_high
        count_carry = count_high


@wp.kernel
def ring_profiles(table: wp.array2d(dtype=wp.vec3), scale: wp.array(dtype=wp.vec3), offset: wp.array(dtype=wp.vec3),
                  cut: int, ring_radii: wp.array(dtype=float), first_item: int, halves: wp.array2d(dtype=wp.vec3)):
    """halves[d, i] = sqrt(P_i(r_d)) = exp(ln P_i(r_d) / 2) at every ring radius r_d (node_log_profile's P).

    A pair (i, j) of radius r_d models mu = sqrt(P_i(r_d) P_j(r_d)) = halves[d, i] halves[d, j] at its pixel
    centre (eq. 8): one exponential per point and ring instead of one per pair (section 2.8). Ring-major,
    so a point's pairs of one ring read neighbouring entries. The half-log is capped at 88 (exp stays
    finite in float32; a profile that large is no measurement), and 0 stands for P = 0.
    """
    i = wp.tid() + first_item
    for d in range(ring_radii.shape[0]):
        h = wp.vec3(0.0)
        for c in range(3):
            v = node_log_profile(table, scale, offset, cut, i, c, ring_radii[d])
            if v > 0.25 * LOG_ZERO:
                h[c] = wp.exp(wp.min(0.5 * v, 88.0))
        halves[d, i] = h


@wp.func
def pair_mean(model: wp.array2d(dtype=wp.vec3), halves: wp.array2d(dtype=wp.vec3),
              near_ring: wp.array2d(dtype=wp.int32), near_weight: wp.array2d(dtype=float), d: int, slot: int, i: int,
              j: int) -> wp.vec3:
    """mu_ik, the pair's modelled Rd, for an entry k of ring ``d`` and ``slot = pixel[k]``.

    slot 0: the centre sample halves[d, i] halves[d, j] (ring_profiles). Else the pixel-area mean over the
    entry's quadrature nodes (section 2.8): sum_q w_q halves[r_q, i] halves[r_q, j] where the nodes are rings
    of their own (``near_ring``/``near_weight``, row ``slot - 1``), or pixel_pairs' ``2 ln mu`` in
    ``model[i, slot - 1]`` where they are not (``near_ring`` empty).
    """
    if slot == 0:
        return wp.cw_mul(halves[d, i], halves[d, j])
    mu = wp.vec3(0.0)
    if near_ring.shape[0] > 0:
        for q in range(near_ring.shape[1]):
            w = near_weight[slot - 1, q]
            if w > 0.0:
                r = near_ring[slot - 1, q]
                mu = mu + w * wp.cw_mul(halves[r, i], halves[r, j])
        return mu
    m = model[i, slot - 1]
    for c in range(3):
        if m[c] > 0.25 * LOG_ZERO:
            mu[c] = wp.exp(0.5 * m[c])
    return mu


@wp.func
def scoring_terms(a: float, b: float, mu: float, f: float) -> wp.vec3:
    """(w_a, w_b, w_a r_a + w_b r_b) of one channel of a pair and its mirror: the Fisher weight
    w = mu^2 / (f (mu + f)) and working residual r = min(2 (Rd - mu) / mu, MAX) of each measurement Rd >= 0
    (a or b; -1: none), with one division: w r = min(2 (Rd - mu) g, MAX w), g = mu / (f (mu + f)); all 0
    where mu <= MIN_PREDICTED. Selects, not branches: whether a pair is measured follows no pattern the
    CPU could predict."""
    g = mu / (f * (mu + f))
    w = mu * g
    cap = MAX_WORKING_RESIDUAL * w
    live = mu > MIN_PREDICTED
    has_a = live and a >= 0.0
    has_b = live and b >= 0.0
    t = wp.where(has_a, wp.min(2.0 * (a - mu) * g, cap), 0.0) + wp.where(has_b, wp.min(2.0 * (b - mu) * g, cap), 0.0)
    return wp.vec3(wp.where(has_a, w, 0.0), wp.where(has_b, w, 0.0), t)


@wp.kernel
def poisson_step(model: wp.array2d(dtype=wp.vec3), halves: wp.array2d(dtype=wp.vec3),
                 near_ring: wp.array2d(dtype=wp.int32), near_weight: wp.array2d(dtype=float),
                 entry: wp.array(dtype=wp.vec2i), rd: wp.array2d(dtype=wp.vec3),
                 observed: wp.array2d(dtype=wp.vec3ub), mirrored: wp.array2d(dtype=wp.vec3),
                 seg_order: wp.array(dtype=wp.int32), seg_offsets: wp.array(dtype=wp.vec2i),
                 seg_coef: wp.array(dtype=wp.vec2), seg_start: wp.array(dtype=wp.int32), zero: int, floor: wp.vec3,
                 width: int, height: int, first_item: int, coupling: wp.array2d(dtype=wp.vec3),
                 band0: wp.array2d(dtype=wp.vec3), band1: wp.array2d(dtype=wp.vec3),
                 gradient: wp.array2d(dtype=wp.vec3), weight_sum: wp.array(dtype=wp.vec3)):
    """One Fisher-scoring step's system for point i in one sequential pass over its row (the CPU's).

    Pair (i, k) and its mirror (j, k') share the model mu (equal radii, the same two profiles; pair_mean),
    so each entry k gives both weights w = mu^2 / (f (mu + f)) and working residuals r = 2 (Rd - mu) / mu
    (poisson_targets) from the pair's measurement and its mirror's (``mirrored``, mirror_records): the coupling
    c_ik = w_ik + w_jk', the data part of point i's block and its data gradient
    sum_k a_k (w_ik r_ik + w_jk' r_jk') = (A^T W r)_i, all before the weights' normalisation, which
    ``scale_blocks`` applies. The step from x solves N dx = A^T W r - (lambda^2 L^T L + mu I) x, the
    Gauss-Newton system N x' = A^T W (A x + r) less N x (docs/design.md sections 2.5, 2.8, 2.10), so no
    product with x is needed here. ``weight_sum``: sum_k w_ik, for the normalisation. The entries are
    visited segment by segment (normal_product), so each knot's sums stay in registers, and the mirrored
    records, the couplings and the tables (``entry``: each entry's ring and pixel slot) are in that order.
    """
    i = wp.tid() + first_item
    n1 = band0.shape[1]
    px = i % width
    py = i // width
    total = wp.vec3(0.0)
    grad_carry = wp.vec3(0.0)  # segment q - 1's parts of knot q
    diag_carry = wp.vec3(0.0)
    for q in range(n1):
        grad_low = grad_carry
        diag_low = diag_carry
        grad_high = wp.vec3(0.0)
        diag_high = wp.vec3(0.0)
        off = wp.vec3(0.0)
        for e in range(seg_start[q], seg_start[q + 1]):
            c = wp.vec3(0.0)
            d = seg_offsets[e]
            j = neighbour(px, py, d[0], d[1], width, height)
            k = seg_order[e]
            a = measured(rd[i, k], observed[i, k])
            b = mirrored[i, e]
            if j >= 0 and wp.max(wp.max(a), wp.max(b)) >= 0.0:
                ring_slot = entry[e]
                mu = pair_mean(model, halves, near_ring, near_weight, ring_slot[0], ring_slot[1], i, j)
                wa = wp.vec3(0.0)
                wb = wp.vec3(0.0)
                t = wp.vec3(0.0)
                for ch in range(3):
                    terms = scoring_terms(a[ch], b[ch], mu[ch], floor[ch])
                    wa[ch] = terms[0]
                    wb[ch] = terms[1]
                    t[ch] = terms[2]
                total = total + wa
                h = seg_coef[e]
                grad_low = grad_low + h[0] * t
                grad_high = grad_high + h[1] * t
                if e == zero:
                    diag_low = diag_low + (4.0 * h[0] * h[0]) * wa  # the self pair's factor 4 (assemble_bands)
                else:
                    c = wa + wb
                    diag_low = diag_low + (h[0] * h[0]) * c
                    diag_high = diag_high + (h[1] * h[1]) * c
                    off = off + (h[0] * h[1]) * c
            coupling[i, e] = c
        band0[i, q] = diag_low
        band1[i, q] = off
        gradient[i, q] = grad_low
        grad_carry = grad_high
        diag_carry = diag_high
    weight_sum[i] = total


@wp.func
def regulariser_row(reg: float, ridge: float, x: wp.array2d(dtype=wp.vec3), i: int, q: int, n1: int) -> wp.vec3:
    """Row q of (lambda^2 L^T L + mu I) x_i (the non-data part of B_i; smoothness_counts' bands)."""
    n = n1 - 1
    counts = smoothness_counts(q, n)
    v = (reg * counts[0] + ridge) * x[i, q]
    if q + 1 < n1:
        v = v + (reg * counts[1]) * x[i, q + 1]
    if q >= 1:
        v = v + (reg * smoothness_counts(q - 1, n)[1]) * x[i, q - 1]
    if q <= n - 2:
        v = v + reg * x[i, q + 2]
    if q >= 2:
        v = v + reg * x[i, q - 2]
    return v


@wp.kernel
def scale_blocks(scale: wp.vec3, reg: float, ridge: float, x: wp.array2d(dtype=wp.vec3), first_item: int,
                 band0: wp.array2d(dtype=wp.vec3), band1: wp.array2d(dtype=wp.vec3), band2: wp.array2d(dtype=wp.vec3),
                 rhs: wp.array2d(dtype=wp.vec3)):
    """Point i's block and the step's right-hand side from poisson_step's: data parts times the weights'
    normalisation, then lambda^2 L^T L and the ridge (as point_blocks adds them); rhs (the data gradient on
    entry) becomes scale (A^T W r)_i - (lambda^2 L^T L + mu I) x_i, the right-hand side of the step dx."""
    i = wp.tid() + first_item
    n1 = band0.shape[1]
    n = n1 - 1
    for q in range(n1):
        counts = smoothness_counts(q, n)
        band0[i, q] = wp.cw_mul(band0[i, q], scale) + wp.vec3(reg * counts[0] + ridge)
        band1[i, q] = wp.cw_mul(band1[i, q], scale) + wp.vec3(reg * counts[1])
        band2[i, q] = wp.vec3(wp.where(q <= n - 2, reg, 0.0))
        rhs[i, q] = wp.cw_mul(scale, rhs[i, q]) - regulariser_row(reg, ridge, x, i, q, n1)


@wp.kernel
def scale_channels(a: wp.array(dtype=wp.vec3), factor: wp.vec3, first_item: int):
    e = wp.tid() + first_item
    a[e] = wp.cw_mul(a[e], factor)


@wp.kernel
def model_error(model: wp.array2d(dtype=wp.vec3), pixel: wp.array(dtype=wp.int32), halves: wp.array2d(dtype=wp.vec3),
                near_ring: wp.array2d(dtype=wp.int32), near_weight: wp.array2d(dtype=float),
                ring: wp.array(dtype=wp.int32), rd: wp.array2d(dtype=wp.vec3), observed: wp.array2d(dtype=wp.vec3ub),
                offsets: wp.array2d(dtype=wp.int32), width: int, height: int, first_item: int,
                err: wp.array(dtype=float)):
    """e_i = ||Rd_meas(i, .) - mu(i, .)|| / ||Rd_meas(i, .)|| over i's observed pairs, channels summed (section 2.7);
    mu is pair_mean's, 0 where the exit leaves the sample."""
    i = wp.tid() + first_item
    px = i % width
    py = i // width
    num = float(0.0)
    den = float(0.0)
    for k in range(offsets.shape[0]):
        meas = measured(rd[i, k], observed[i, k])
        if wp.max(meas) >= 0.0:
            j = neighbour(px, py, offsets[k, 0], offsets[k, 1], width, height)
            mu = wp.vec3(0.0)
            if j >= 0:
                mu = pair_mean(model, halves, near_ring, near_weight, ring[k], pixel[k], i, j)
            for c in range(3):
                if meas[c] >= 0.0:
                    num += (meas[c] - mu[c]) * (meas[c] - mu[c])
                    den += meas[c] * meas[c]
    err[i] = wp.where(den > 0.0, wp.sqrt(num / wp.max(den, 1.0e-30)), -1.0)


@wp.kernel
def point_support(observed: wp.array2d(dtype=wp.vec3ub), offsets: wp.array2d(dtype=wp.int32), zero: int, width: int,
                  height: int, first_item: int, out: wp.array(dtype=wp.vec3)):
    """Pairs each point takes part in, as entry (i, k) or as exit (i - d_k, k), per channel; the self pair once."""
    i = wp.tid() + first_item
    px = i % width
    py = i // width
    acc = wp.vec3(0.0)
    for k in range(offsets.shape[0]):
        acc = acc + seen(observed[i, k])
        if k != zero:
            p = neighbour(px, py, -offsets[k, 0], -offsets[k, 1], width, height)
            if p >= 0:
                acc = acc + seen(observed[p, k])
    out[i] = acc


@wp.kernel
def mask_weights(observed: wp.array2d(dtype=wp.vec3ub), first_item: int, out: wp.array2d(dtype=wp.vec3)):
    """out_ik = 1 in each channel where pair (i, k) is observed, else 0."""
    i = wp.tid() + first_item
    for k in range(observed.shape[1]):
        out[i, k] = seen(observed[i, k])


#: No measured value yet (measured_range's low before the first): float32's largest finite value.
NO_VALUE = 3.4028234e38


@wp.kernel
def measured_range(rd: wp.array2d(dtype=wp.vec3), observed: wp.array2d(dtype=wp.vec3ub), first_item: int,
                   low: wp.array(dtype=wp.vec3), high: wp.array(dtype=wp.vec3)):
    """low_i, high_i: the smallest and largest positive measured Rd among point i's pairs, per channel
    (:func:`subedit.fit.fitting.noise_floor`'s, reduced over the points on the host); NO_VALUE and 0 where none."""
    i = wp.tid() + first_item
    lo = wp.vec3(NO_VALUE)
    hi = wp.vec3(0.0)
    for k in range(rd.shape[1]):
        v = measured(rd[i, k], observed[i, k])  # -1 where not observed
        for c in range(3):
            if v[c] > 0.0:
                lo[c] = wp.min(lo[c], v[c])
                hi[c] = wp.max(hi[c], v[c])
    low[i] = lo
    high[i] = hi


@wp.kernel
def noise_sums(rd: wp.array2d(dtype=wp.vec3), observed: wp.array2d(dtype=wp.vec3ub), floor: wp.vec3, limit: wp.vec3,
               zeros: int, first_item: int, count: wp.array(dtype=wp.vec3), at_floor: wp.array(dtype=wp.vec3),
               weight: wp.array(dtype=wp.vec3d)):
    """Per point and channel, over its measured pairs (``zeros`` 0: the positive ones only): their count, those
    at or below ``limit`` (the floor's, :func:`subedit.fit.fitting.pair_noise`) and the sum of the shot-noise
    weights W = v (v / ((v + f) f)) (section 2.8), float32 terms summed in float64. Counts are exact in float32
    (a point has K < 2^24 pairs)."""
    i = wp.tid() + first_item
    n = wp.vec3(0.0)
    at = wp.vec3(0.0)
    total = wp.vec3d(0.0)
    for k in range(rd.shape[1]):
        v = measured(rd[i, k], observed[i, k])  # -1 where not observed
        for c in range(3):
            if v[c] > 0.0 or (zeros != 0 and v[c] == 0.0):
                n[c] = n[c] + 1.0
                if v[c] <= limit[c]:
                    at[c] = at[c] + 1.0
                total[c] = total[c] + wp.float64(v[c] * (v[c] / ((v[c] + floor[c]) * floor[c])))
    count[i] = n
    at_floor[i] = at
    weight[i] = total


class ForwardModel:
    """What a capture pixel measures, on the system's device: the pixel-area mean of ``Rd`` (section 2.8).

    ``nodes`` are the radii and weights of :func:`subedit.model.stencil.pixel_quadrature` (or one
    node at the pixel centre, weight 1, for the centre-sample model); ``rd`` float32 ``(m, K, 3)`` the measured
    values (0 at zeros; what it holds at the other entries is never read) and ``observed`` the boolean mask of
    the pairs that are measurements.
    """

    def __init__(self, system: NormalSystem, rd: np.ndarray, observed: np.ndarray, node_r: np.ndarray,
                 node_w: np.ndarray):
        dev = self.device = system.device
        self.system = system
        self.node_r = wp.array(np.ascontiguousarray(node_r, np.float32), dtype=float, device=dev)
        self.node_w = wp.array(np.ascontiguousarray(node_w, np.float32), dtype=float, device=dev)
        # Each entry's nodes up to its last positive weight: one (the centre) beyond the near pixels.
        positive = np.asarray(node_w) > 0
        count = np.where(positive.any(axis=1), positive.shape[1] - np.argmax(positive[:, ::-1], axis=1), 0)
        self.nodes = wp.array(count.astype(np.int32), dtype=wp.int32, device=dev)
        # The entries whose pixel is not one node of weight 1 at the entry's own radius (the near pixels of
        # the pixel-area model); the others' model is the centre operator's row, (A x)_ik.
        node_r, node_w = np.asarray(node_r), np.asarray(node_w)
        radii = system.stencil.radii
        centred = (count == 1) & (node_w[:, 0] == 1.0) & (radii is not None)
        if radii is not None:
            centred &= np.isclose(node_r[:, 0], radii, rtol=1e-6, atol=1e-9)
        entries = np.flatnonzero(~centred)
        # pixel[k]: 1 + entry k's slot in :attr:`model` (m, E), which holds only the E pixel-area entries; 0: centred.
        slot = np.zeros(len(count), np.int32)
        slot[entries] = np.arange(1, len(entries) + 1, dtype=np.int32)
        self.pixel = wp.array(slot, dtype=wp.int32, device=dev)
        order = system.stencil.seg_order
        # Each entry's (ring, pixel slot) in segment order, for poisson_step.
        self.entry = wp.array(np.stack([system.stencil.ring[order], slot[order]], axis=1).astype(np.int32),
                              dtype=wp.vec2i, device=dev)
        self._pixel_entries = wp.array(entries.astype(np.int32), dtype=wp.int32, device=dev)
        # The measurements: the CPU reads the caller's float32 values and boolean mask in place (each copy would
        # write a pair-sized array and fault in fresh pages); CUDA uploads them.
        self.rd = _pair_array(rd, dev)
        self.observed = self.upload_mask(observed)
        self._y_meas = None  # the measured targets, kept before the first log-domain retarget
        self._mirrored = None  # mirror_records' mirrored measurements, made at the first one-pass poisson step
        m, n1 = system.shape
        self.model = wp.zeros((m, max(len(entries), 1)), dtype=wp.vec3, device=dev)
        stencil = system.stencil
        self.ring = wp.array(stencil.ring, dtype=wp.int32, device=dev)
        # Where the steps are fused, the pixel-area entries' quadrature nodes become rings of their own after the
        # stencil's, so one table serves every pair (pair_mean) and pixel_pairs runs only for the other paths'
        # log-domain model: fewer exponentials (a node radius is shared by up to 8 entries, and by both points),
        # unless they outnumber the stencil's entries (far_nodes of many nodes), when the table would outgrow
        # one pair-sized array.
        ring_radii, near_ring, near_weight = stencil.ring_radii, np.zeros((0, 1), np.int32), np.zeros((0, 1))
        if self.fused and len(entries):
            node_r, node_w = node_r[entries].astype(np.float32), node_w[entries]
            live = node_w > 0
            radii = np.unique(node_r[live])
            if len(radii) <= len(stencil.offsets):
                index = np.where(live, np.searchsorted(radii, node_r).clip(0, len(radii) - 1), 0)
                ring_radii = np.concatenate([stencil.ring_radii, radii]).astype(np.float32)
                near_ring = (len(stencil.ring_radii) + index).astype(np.int32)
                near_weight = np.where(live, node_w, 0.0)
        self.near_ring = wp.array(near_ring, dtype=wp.int32, device=dev)
        self.near_weight = wp.array(near_weight.astype(np.float32), dtype=float, device=dev)
        self.ring_radii = wp.array(ring_radii, dtype=float, device=dev)
        self.halves = wp.empty((len(ring_radii), m), dtype=wp.vec3, device=dev)  # ring_profiles' table
        self._radial = (wp.array(np.full((m, 3), (n1 - 1) / system.max_radius, np.float32), dtype=wp.vec3,
                                 device=dev), wp.zeros(m, dtype=wp.vec3, device=dev))
        self._count = None  # the observed pairs per channel (observed_counts), from noise_sums where it ran

    def noise_floor(self) -> np.ndarray:
        """:func:`subedit.fit.fitting.noise_floor` of the measurements, one pass on the device (kernel
        ``measured_range``): each channel's smallest positive value, at least 1e-7 of its largest; 1 where none."""
        s = self.system
        m = s.shape[0]
        low, high = wp.empty(m, dtype=wp.vec3, device=self.device), wp.empty(m, dtype=wp.vec3, device=self.device)
        s.launch(measured_range, m, [self.rd, self.observed], [low, high], min_items=TILE_POINTS)
        low, high = low.numpy().min(axis=0).astype(np.float64), high.numpy().max(axis=0).astype(np.float64)
        return np.where(low < NO_VALUE, np.maximum(low, 1e-7 * high), 1.0)

    def noise_sums(self, floor: np.ndarray, limit: np.ndarray, zeros: bool = True) -> tuple[int, int, float]:
        """The measured pairs' count, those at or below ``limit`` and their shot-noise weights' sum at ``floor``,
        over every channel (:class:`subedit.fit.fitting.PairNoise`; kernel ``noise_sums``), one pass on the
        device. ``zeros``: the measured zeros count (the noise-aware objective's pairs); else the positive only."""
        s = self.system
        m = s.shape[0]
        count, at = wp.empty(m, dtype=wp.vec3, device=self.device), wp.empty(m, dtype=wp.vec3, device=self.device)
        weight = wp.empty(m, dtype=wp.vec3d, device=self.device)
        f, lim = (wp.vec3(*np.asarray(a, np.float32)) for a in (floor, limit))
        s.launch(noise_sums, m, [self.rd, self.observed, f, lim, int(zeros)], [count, at, weight],
                 min_items=TILE_POINTS)
        per_channel = count.numpy().sum(axis=0, dtype=np.float64)  # float32 counts: exact, and so are the sums
        if zeros:  # every observed pair (rd >= 0 where observed): the weights' normalisation needs no count of its own
            self._count = np.maximum(per_channel, 1.0)
        total = lambda a: a.numpy().sum(dtype=np.float64)  # noqa: E731
        return int(per_channel.sum()), int(total(at)), float(total(weight))

    @property
    def observed_counts(self) -> np.ndarray:
        """The observed pairs per channel, at least 1 each (the Fisher weights' mean is taken over them): from
        :meth:`noise_sums` with ``zeros``, else counted once from :attr:`observed`."""
        if self._count is None:
            mask = self.observed.numpy().reshape(-1, 3)
            self._count = np.maximum(np.array([np.count_nonzero(mask[:, c]) for c in range(3)], np.float64), 1.0)
        return self._count

    def upload_mask(self, mask: np.ndarray) -> wp.array:
        """A boolean ``(m, K, 3)`` mask as a ``vec3ub`` device array over the pairs (on the CPU, the same memory)."""
        host = np.ascontiguousarray(mask, np.bool_).view(np.uint8)
        return wp.array(host, dtype=wp.vec3ub, device=self.device, copy=self.device.is_cuda)

    def observed_weights(self) -> wp.array:
        """:attr:`observed` as 0/1 pair weights ``(m, K)`` of ``vec3`` (a new pair-sized array, for the gathers)."""
        out = wp.empty(self.system.pair_shape, dtype=wp.vec3, device=self.device)
        self.system.launch(mask_weights, out.shape[0], [self.observed], [out], min_items=TILE_POINTS)
        return out

    def point_support(self, mask: wp.array | None = None) -> np.ndarray:
        """Pairs of ``mask`` (default :attr:`observed`) each point takes part in, as entry or exit: ``(m, 3)`` int64.

        Counts are sums of 0/1 in float32, exact below 2^24 (a point has at most 2 K pairs).
        """
        s = self.system
        out = wp.zeros(s.shape[0], dtype=wp.vec3, device=self.device)
        s.launch(point_support, s.shape[0], [
            self.observed if mask is None else mask, s.offsets, s.stencil.zero, s.width, s.height], [out],
            min_items=TILE_POINTS)
        return np.rint(out.numpy()).astype(np.int64)

    @property
    def mirrored(self) -> wp.array | None:
        """The mirrored records ``(m, K)`` the fused steps read (kernel ``mirror_records``; None until made)."""
        return self._mirrored

    @property
    def fused(self) -> bool:
        """Whether a ``poisson`` step is the CPU's one pass (kernel ``poisson_step``, :data:`CPU_FUSED_STEP`)."""
        return self.system.one_pass and CPU_FUSED_STEP

    def window_sums(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A^T Rd, A^T O)`` per knot ``(m, n + 1, 3)`` each: every point's measured Rd (zeros included) and
        observation count around each knot, from its entry and exit pairs (kernel ``window_sums``; where the
        steps are :attr:`fused`, from the records they read, ``record_window_sums``)."""
        if self.fused:
            return self._make_records()
        s = self.system
        total, count = s.zeros(), s.zeros()
        s.launch(window_sums, s.shape[0], [self.rd, self.observed, s.offsets, s.seg_order, s.seg_start, s.coef,
                                           s.width, s.height], [total, count], min_items=TILE_POINTS)
        return total.numpy(), count.numpy()

    def predict(self, table: wp.array, scale: wp.array | None = None, offset: wp.array | None = None,
                cut: bool = False, local: bool = False, model: bool = True) -> wp.array:
        """Every point's ``sqrt P`` at the rings into :attr:`halves`, which give the pairs' ``mu`` (kernel
        ``ring_profiles``), and ``2 ln mu`` of the pairs modelled over their pixel's area into :attr:`model`
        (slot ``pixel[k] - 1``; kernel ``pixel_pairs``) where ``model`` asks for it or their nodes are no
        rings, from fitted knots (default) or stored parameters."""
        s = self.system
        scale, offset = (scale, offset) if scale is not None else self._radial
        entries = self._pixel_entries
        if entries.shape[0] and (model or self.near_ring.shape[0] == 0):
            s.launch(pixel_pairs, s.shape[0] * entries.shape[0], [
                table, scale, offset, int(cut), s.offsets, self.node_r, self.node_w, self.nodes, entries, int(local),
                s.width, s.height], [self.model])
        s.launch(ring_profiles, s.shape[0], [table, scale, offset, int(cut), self.ring_radii], [self.halves],
                 min_items=TILE_POINTS)
        return self.model

    def retarget(self, x: wp.array, scheme: str, floor: np.ndarray, local: bool = False) -> wp.array | None:
        """Set the system's targets (for ``poisson`` also its weights and preconditioner) for a solve from ``x``.

        ``local``: for :meth:`NormalSystem.local_estimate`, every exit sharing its entry's profile. Where the
        steps are :attr:`fused` (the CPU's), a ``poisson`` step assembles the blocks, couplings and
        right-hand side in one pass (kernel ``poisson_step``) and returns the right-hand side of the step
        ``dx`` from ``x``, to solve from 0 (the system's ``y`` and ``omega`` are then not set); otherwise None
        and the solve is for the new ``x`` itself.
        """
        s = self.system
        fused = scheme == "poisson" and self.fused and not local
        self.predict(x, local=local, model=not fused)
        if fused:
            return self._poisson_step(x, floor)
        if scheme == "poisson":
            weight_sum = wp.zeros(s.shape[0], dtype=wp.vec3, device=self.device)
            s.launch(poisson_targets, s.shape[0], [
                self.model, self.pixel, x, self.rd, self.observed, s.offsets, s.coef, s.first, s.count,
                wp.vec3(*np.asarray(floor, np.float32)), int(local), s.width, s.height], [s.y, s.omega, weight_sum],
                min_items=TILE_POINTS)
            mean = weight_sum.numpy().sum(axis=0, dtype=np.float64) / self.observed_counts
            factor = np.where(mean > 0, 1.0 / np.maximum(mean, 1e-300), 1.0).astype(np.float32)
            s.launch(scale_channels, s.omega.size, [s.omega.flatten(), wp.vec3(*factor)])
            s.update_weights()
        else:
            if self._y_meas is None:  # the system's targets are still the measured 2 ln Rd
                self._y_meas = wp.clone(s.y)
            s.launch(log_targets, s.shape[0], [
                self.model, self.pixel, x, self._y_meas, s.offsets, s.coef, s.first, s.count, int(local), s.width,
                s.height], [s.y], min_items=TILE_POINTS)

    def _make_records(self) -> tuple[np.ndarray, np.ndarray]:
        """Make the mirrored records :meth:`_poisson_step` reads (kernel ``mirror_records``, once per fit) and return
        the window sums they give (:meth:`window_sums`; kernel ``record_window_sums``)."""
        s = self.system
        m, k = s.pair_shape
        self._mirrored = wp.empty(s.pair_shape, dtype=wp.vec3, device=self.device)  # every entry written
        blocks = (-(-m // MIRROR_POINTS)) * (-(-k // MIRROR_ENTRIES))
        s.launch(mirror_records, blocks, [self.rd, self.observed, s.seg_order, s.seg_offsets, s.mirror, s.width,
                                          s.height], [self._mirrored], min_items=8)
        total, count = s.zeros(), s.zeros()
        s.launch(record_window_sums, m, [self.rd, self.observed, self._mirrored, s.seg_order, s.seg_coef,
                                         s.seg_start], [total, count], min_items=TILE_POINTS)
        return total.numpy(), count.numpy()

    def _poisson_step(self, x: wp.array, floor: np.ndarray) -> wp.array:
        """The one-pass Fisher-scoring system (kernels ``mirror_records`` once, ``poisson_step``, ``scale_blocks``):
        sets the system's blocks and couplings and returns the right-hand side of the step ``dx`` from ``x``."""
        s = self.system
        m = s.shape[0]
        if self._mirrored is None:
            self._make_records()
        bands = [s.zeros() for _ in range(3)]
        rhs, weight_sum = s.zeros(), wp.zeros(m, dtype=wp.vec3, device=self.device)
        s.launch(poisson_step, m, [
            self.model, self.halves, self.near_ring, self.near_weight, self.entry, self.rd, self.observed,
            self._mirrored, s.seg_order, s.seg_offsets, s.seg_coef, s.seg_start, s.stencil.seg_zero,
            wp.vec3(*np.asarray(floor, np.float32)), s.width, s.height],
            [s.coupling, bands[0], bands[1], rhs, weight_sum], min_items=TILE_POINTS)
        # Weights normalised to mean 1 over the observed pairs, as in retarget's other path.
        mean = weight_sum.numpy().sum(axis=0, dtype=np.float64) / self.observed_counts
        factor = wp.vec3(*np.where(mean > 0, 1.0 / np.maximum(mean, 1e-300), 1.0).astype(np.float32))
        s.launch(scale_blocks, m, [factor, s.reg, s.ridge, x], [*bands, rhs], min_items=TILE_KNOTS)
        s.bands, s.coupling_scale = bands, factor
        s.factor = s._factor(4.0, bands)
        return rhs

    def errors(self, table: wp.array, scale: wp.array | None = None, offset: wp.array | None = None,
               cut: bool = False) -> np.ndarray:
        """Per-point relative error of the predicted pixels against the observed ones (-1 where none)."""
        self.predict(table, scale, offset, cut, model=False)
        s = self.system
        err = wp.zeros(s.shape[0], dtype=float, device=self.device)
        s.launch(model_error, s.shape[0], [self.model, self.pixel, self.halves, self.near_ring, self.near_weight,
                                           self.ring, self.rd, self.observed,
                                           s.offsets, s.width, s.height], [err], min_items=TILE_POINTS)
        return err.numpy()


def _pair_array(values: np.ndarray, device) -> wp.array:
    """An ``(m, K, 3)`` array of float32 as a ``vec3`` device array: the same memory on the CPU, a copy on CUDA."""
    host = np.ascontiguousarray(values, np.float32)
    return wp.array(host, dtype=wp.vec3, device=device, copy=device.is_cuda)


# --------------------------------------------------------------------------- the stored material
# fitting.stored_material's projected shapes, one thread a profile (docs/design.md section 2.8): the same
# steps as its host path (fitting._stored_rows), in float64, each profile from its own knots only. Scratch
# rows are knot-major, (knot, profile), so that a GPU's threads read consecutive addresses.

#: Scratch arrays of ``m + 1`` knots per profile: the prior (sampled shape), the tridiagonal system, the
#: Thomas factors and the two solves' vectors.
_PRIOR, _DIAG, _UPPER, _RHS, _FACTOR, _DENOM, _GRAD = (wp.constant(slot) for slot in range(7))
STORED_SLOTS = 7
#: Bytes of scratch one launch of :func:`stored_profiles` may hold; more profiles go in several launches.
STORED_SCRATCH_BYTES = 256 << 20


@wp.func
def knot_value(x: wp.array2d(dtype=wp.float64), b: int, t: wp.float64, n: int) -> wp.float64:
    """Eq. 5 at knot coordinate ``t = r n / rs`` of knot-major log profile ``b``, the segment clamped to
    ``[0, n - 1]`` (profile._interp_last_axis)."""
    k = wp.clamp(int(wp.floor(t)), 0, n - 1)
    w = t - wp.float64(k)
    return (wp.float64(1.0) - w) * x[k, b] + w * x[k + 1, b]


@wp.func
def log_shape_integral(z: wp.array3d(dtype=wp.float64), slot: int, b: int, m: int) -> wp.float64:
    """``2 pi int_0^1 S(u) u du`` of the log shape ``z[slot, :, b]`` on ``m + 1`` knots (profile.shape_integral)."""
    total = wp.float64(0.0)
    for q in range(m):
        s = z[slot, q + 1, b] - z[slot, q, b]
        if not wp.isfinite(s):
            s = wp.float64(0.0)
        total += radial_moment(z[slot, q, b], s, wp.float64(q))
    return wp.float64(TWO_PI) * total / wp.float64(m * m)


@wp.func
def thomas_solve(work: wp.array3d(dtype=wp.float64), slot: int, b: int, m: int):
    """Solve the factored tridiagonal system for the right-hand side in ``work[slot, :, b]``, in place
    (fitting._thomas_solve): forward elimination, then back substitution."""
    work[slot, 0, b] = work[slot, 0, b] / work[_DENOM, 0, b]
    for q in range(1, m + 1):
        work[slot, q, b] = (work[slot, q, b] - work[_UPPER, q - 1, b] * work[slot, q - 1, b]) / work[_DENOM, q, b]
    for j in range(m):
        q = m - 1 - j
        work[slot, q, b] = work[slot, q, b] - work[_FACTOR, q, b] * work[slot, q + 1, b]


@wp.func
def hat_moments(s: wp.float64) -> wp.vec3d:
    """``Em(s) = int_0^1 e^(s t) t^(m-1) dt`` for m = 1, 2, 3 (profile._gradient_block), their series where
    ``|s| < 1e-2``; elsewhere from ``e^s - 1`` (E3's numerator cancels to ``eps / s^3``, 2e-10 at the switch)."""
    if wp.abs(s) < wp.float64(1.0e-2):
        s2 = s * s
        return wp.vec3d(wp.float64(1.0) + s / wp.float64(2.0) + s2 / wp.float64(6.0) + s2 * s / wp.float64(24.0)
                        + s2 * s2 / wp.float64(120.0),
                        wp.float64(0.5) + s / wp.float64(3.0) + s2 / wp.float64(8.0) + s2 * s / wp.float64(30.0)
                        + s2 * s2 / wp.float64(144.0),
                        wp.float64(1.0 / 3.0) + s / wp.float64(4.0) + s2 / wp.float64(10.0) + s2 * s / wp.float64(36.0)
                        + s2 * s2 / wp.float64(168.0))
    excess = wp.exp(s) - wp.float64(1.0)
    s2 = s * s
    return wp.vec3d(excess / s, (excess * (s - wp.float64(1.0)) + s) / s2,
                    (excess * (s2 - wp.float64(2.0) * s + wp.float64(2.0)) + s2 - wp.float64(2.0) * s) / (s2 * s))


@wp.kernel
def stored_profiles(rows: wp.array2d(dtype=wp.float64), u: wp.array(dtype=wp.float64), max_radius: wp.float64,
                    pixel_pitch: wp.float64, log_eps: wp.float64, gauss_x: wp.vec2d, gauss_w: wp.vec2d,
                    mono: wp.array2d(dtype=wp.float64), work: wp.array3d(dtype=wp.float64), first_item: int,
                    albedo: wp.array(dtype=wp.float32), alpha_out: wp.array(dtype=wp.float32),
                    shape: wp.array2d(dtype=wp.float32)):
    """Profile ``b``'s stored albedo, range and shape (fitting.stored_material, ``shapes="projected"``):

    1. the log profile made non-increasing (fitting.monotone_log_profiles);
    2. ``C = 2 pi int P r dr`` (section 3.1) and ``alpha``, where ``P`` falls to RANGE_EPS of its peak (3.2);
    3. the shape sampled at ``alpha u_q`` and normalised (profile.log_profile_to_params), rounded with
       ``alpha`` to float32 as stored;
    4. its least-squares projection over ``[0, alpha]`` (fitting.project_shapes: two Gauss nodes on each
       part of a shape segment split at the radial knot inside), the tridiagonal normal equations solved
       with the energy kept by a Lagrange step (fitting._solve_shapes);
    5. made consistent: relative to its peak, non-increasing, floored at SHAPE_FLOOR, normalised
       (profile.consistent_shape).
    """
    b = wp.tid() + first_item
    n = rows.shape[1] - 1
    m = u.shape[0] - 1
    h = max_radius / wp.float64(n)
    # 1. monotone
    mono[0, b] = wp.max(rows[b, 0], rows[b, 1])
    for k in range(1, n + 1):
        mono[k, b] = wp.min(rows[b, k], mono[k - 1, b])
    peak = mono[0, b]
    # 2. albedo and range
    total = wp.float64(0.0)
    last = int(0)
    for k in range(n):
        s = mono[k + 1, b] - mono[k, b]
        if not wp.isfinite(s):
            s = wp.float64(0.0)
        total += radial_moment(mono[k, b], s, wp.float64(k))
    c = wp.float64(TWO_PI) * h * h * total
    threshold = peak + log_eps
    for k in range(n + 1):
        if mono[k, b] >= threshold:
            last = k
    alpha = max_radius
    if last < n:
        p0 = mono[last, b]
        p1 = mono[last + 1, b]
        frac = wp.float64(1.0)
        if p0 > p1:
            frac = wp.clamp((p0 - threshold) / (p0 - p1), wp.float64(0.0), wp.float64(1.0))
        alpha = (wp.float64(last) + frac) * h
    # 3. the sampled shape, normalised, as float32 (the projection's prior and pinned last knot)
    log_offset = wp.float64(2.0) * wp.log(alpha) - wp.log(c)
    for q in range(m + 1):
        work[_PRIOR, q, b] = knot_value(mono, b, alpha * u[q] * (wp.float64(n) / max_radius), n) + log_offset
    norm = wp.log(log_shape_integral(work, _PRIOR, b, m))
    alpha32 = wp.float32(alpha)
    a = wp.float64(alpha32)
    for q in range(m + 1):
        sampled = wp.float64(wp.float32(wp.exp(work[_PRIOR, q, b] - norm)))
        work[_PRIOR, q, b] = wp.log(wp.max(sampled, wp.float64(1.0e-300)))
        work[_DIAG, q, b] = wp.float64(0.0)
        work[_UPPER, q, b] = wp.float64(0.0)
        work[_RHS, q, b] = wp.float64(0.0)
    # 4. the projection's normal equations, segment by segment
    offset = wp.log(c) - wp.float64(2.0) * wp.log(a)
    area = wp.float64(TWO_PI) / (pixel_pitch * pixel_pitch)
    for q in range(m):
        r0 = a * u[q]
        r1 = a * u[q + 1]
        split = wp.min((wp.floor(r0 / h) + wp.float64(1.0)) * h, r1)
        first = wp.min(int(wp.floor(r0 / h)), n - 1)
        for part in range(2):
            lo = r0
            length = split - r0
            k = first
            if part == 1:
                lo = split
                length = r1 - split
                k = wp.min(first + 1, n - 1)
            for g in range(2):
                r = lo + length * gauss_x[g]
                weight = area * r * length * gauss_w[g]
                w = (r - r0) / (r1 - r0)
                t = r * (wp.float64(n) / max_radius) - wp.float64(k)
                log_p = (wp.float64(1.0) - t) * mono[k, b] + t * mono[k + 1, b]
                weight = weight * wp.exp(wp.float64(2.0) * (log_p - peak))
                target = log_p - offset
                lower = weight * (wp.float64(1.0) - w)
                work[_DIAG, q, b] += lower * (wp.float64(1.0) - w)
                work[_DIAG, q + 1, b] += weight * w * w
                work[_RHS, q, b] += lower * target
                work[_RHS, q + 1, b] += weight * w * target
                work[_UPPER, q, b] += lower * w
    # ... solved: a ridge toward the prior, the last knot pinned to it, then Thomas's elimination
    largest = wp.float64(0.0)
    for q in range(m + 1):
        largest = wp.max(largest, work[_DIAG, q, b])
    ridge = wp.float64(1.0e-6) * largest + wp.float64(1.0e-300)
    largest = wp.float64(0.0)
    for q in range(m + 1):
        work[_DIAG, q, b] += ridge
        work[_RHS, q, b] += ridge * work[_PRIOR, q, b]
        largest = wp.max(largest, work[_DIAG, q, b])
    pin = wp.float64(1.0e6) * largest
    work[_DIAG, m, b] += pin
    work[_RHS, m, b] += pin * work[_PRIOR, m, b]
    work[_DENOM, 0, b] = work[_DIAG, 0, b]
    work[_FACTOR, 0, b] = work[_UPPER, 0, b] / work[_DIAG, 0, b]
    for q in range(1, m + 1):
        work[_DENOM, q, b] = work[_DIAG, q, b] - work[_UPPER, q - 1, b] * work[_FACTOR, q - 1, b]
        work[_FACTOR, q, b] = wp.float64(0.0)
        if q < m:
            work[_FACTOR, q, b] = work[_UPPER, q, b] / work[_DENOM, q, b]
    thomas_solve(work, _RHS, b, m)  # z0, the log shape before the energy's constraint
    base = log_shape_integral(work, _RHS, b, m)
    # the integral's gradient in each log knot (profile.shape_integral_gradient), then v = H^-1 grad
    hs = wp.float64(1.0) / wp.float64(m)
    for q in range(m + 1):
        work[_GRAD, q, b] = wp.float64(0.0)
    for q in range(m):
        e = hat_moments(work[_RHS, q + 1, b] - work[_RHS, q, b])
        scale = wp.exp(work[_RHS, q, b]) * hs
        u0 = wp.float64(q) * hs
        whole = scale * (u0 * e[0] + hs * e[1])
        upper = scale * (u0 * e[1] + hs * e[2])
        work[_GRAD, q, b] += wp.float64(TWO_PI) * (whole - upper)
        work[_GRAD, q + 1, b] += wp.float64(TWO_PI) * upper
    dot = wp.float64(0.0)
    for q in range(m + 1):
        work[_DIAG, q, b] = work[_GRAD, q, b]  # the gradient kept for the dot product
    thomas_solve(work, _GRAD, b, m)
    for q in range(m + 1):
        dot += work[_DIAG, q, b] * work[_GRAD, q, b]
    lam = (wp.float64(1.0) - base) / wp.max(dot, wp.float64(1.0e-300))
    # 5. consistent: relative to the peak, non-increasing, floored, normalised (logs in _PRIOR)
    top = wp.float64(0.0)
    for q in range(m + 1):
        work[_PRIOR, q, b] = wp.exp(work[_RHS, q, b] + lam * work[_GRAD, q, b])
        top = wp.max(top, work[_PRIOR, q, b])
    usable = top >= wp.float64(2.2250738585072014e-308)
    running = wp.float64(1.0)
    for q in range(m + 1):
        relative = wp.float64(1.0)
        if usable:
            relative = work[_PRIOR, q, b] / top
        if q == 0:
            running = relative
        running = wp.min(running, relative)
        work[_PRIOR, q, b] = wp.log(wp.max(running, wp.float64(1.0e-12)))
    norm = wp.log(log_shape_integral(work, _PRIOR, b, m))
    for q in range(m + 1):
        shape[b, q] = wp.float32(wp.exp(work[_PRIOR, q, b] - norm))
    albedo[b] = wp.float32(c)
    alpha_out[b] = alpha32
