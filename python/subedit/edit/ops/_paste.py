"""The paste op (``SubEditPasteOp``): a pattern's albedo and range gradients pasted by the Poisson equation."""

from __future__ import annotations

import numpy as np
from pxr import Usd

from ...errors import InputError
from ...io import images
from ...model.material import SubEditMaterial
from ...usd import material_io
from ...usd.stage_io import DEFAULT_TIME
from ...usd.tokens import PASTE_OP, SOURCE_IMAGE, SOURCE_MATERIAL, SOURCE_REGION, TARGET_OFFSET
from ..params import OpParams
from ..registry import register_op
from ._common import finish, integers, lerp, selection_weight

#: Where an unauthored ``subedit:targetOffset`` places the region: the schema gives it no fallback.
DEFAULT_TARGET_OFFSET = (0, 0)

# The 4-neighbourhood of the discrete Poisson equation, as (dy, dx).
_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _paste_source(array, name: str, expected: tuple[int, int] | None) -> np.ndarray | None:
    """A paste source ``(h, w, 3)`` as float64 (``None`` passes through)."""
    if array is None:
        return None
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 3 or array.shape[2] != 3:
        raise InputError(f"{name} has shape {array.shape}; expected (h, w, 3)")
    if expected is not None and array.shape[:2] != expected:
        raise InputError(f"{name} is {array.shape[:2]}, the other source {expected}: they must be one pattern")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} has non-finite values")
    return array


def poisson_solve(domain: np.ndarray, boundary: np.ndarray, guidance: np.ndarray) -> np.ndarray:
    """Discrete Poisson equation with Dirichlet values (Perez et al. 2003, eq. 7), per channel.

    For each texel ``p`` of ``domain`` (``(H, W)`` bool, none on the image border):
    ``4 f_p - sum_{q in domain} f_q = sum_{q not in domain} boundary_q + sum_q (g_p - g_q)``
    over its four neighbours ``q``, ``g`` the ``guidance`` values ``(H, W, C)`` (``v_pq = g_p - g_q``).
    Returns ``boundary`` with the domain's texels replaced by the solution. The matrix is
    symmetric positive definite; it is factorised once (SuperLU) for all channels.
    """
    from scipy import sparse  # here, not at import: every render imports the ops (0.2 s)
    from scipy.sparse import linalg as sparse_linalg

    height, width = domain.shape
    ys, xs = np.nonzero(domain)
    count = ys.size
    result = boundary.copy()
    if count == 0:
        return result
    if ys.min() == 0 or xs.min() == 0 or ys.max() == height - 1 or xs.max() == width - 1:
        raise InputError("Poisson domain touches the image border: every texel needs four neighbours")
    index = np.full(domain.shape, -1, dtype=np.int64)
    index[ys, xs] = np.arange(count)
    rows, cols = [np.arange(count)], [np.arange(count)]
    vals = [np.full(count, 4.0)]
    rhs = np.zeros((count, guidance.shape[-1]))
    for dy, dx in _NEIGHBOURS:
        qy, qx = ys + dy, xs + dx
        q = index[qy, qx]
        inside = q >= 0
        rows.append(np.nonzero(inside)[0])
        cols.append(q[inside])
        vals.append(np.full(int(inside.sum()), -1.0))
        rhs[~inside] += boundary[qy[~inside], qx[~inside]]
        rhs += guidance[ys, xs] - guidance[qy, qx]
    matrix = sparse.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                               shape=(count, count))
    result[ys, xs] = sparse_linalg.splu(matrix).solve(rhs)
    return result


def paste(material: SubEditMaterial, mask: np.ndarray | None, source_albedo: np.ndarray | None,
          source_range: np.ndarray | None, source_region, target_offset, strength: float = 1.0,
          *, conserve_energy: bool = False) -> SubEditMaterial:
    """Pattern copy-paste: the source's albedo and range gradients pasted by the Poisson equation.

    ``source_region = (x0, y0, x1, y1)`` (half-open texels) of the sources ``(h, w, 3)`` (another
    material's arrays or an image; either may be ``None`` to paste only the other) is placed with
    its corner at ``target_offset = (x, y)``. The placed rectangle's outer ring, and its texels
    where ``mask <= 0.5``, keep the material's values and are the Dirichlet boundary; the rest
    (the domain) is solved from ``Laplace f = div v``, ``v`` the source's gradient, so every
    guidance difference lies within ``source_region``. Albedo is solved linearly (the paper's
    gradient of C; an image's black texels give bounded gradients), range as ``ln alpha`` (it
    stays positive and the pattern transfers as relative translucency). The solution is then
    blended with the original by ``m = clip(strength mask, 0, 1)`` over the domain, so soft mask
    values above 0.5 and strength fade the paste. Shape is unchanged.
    """
    m = selection_weight(material, mask, strength)
    selected = np.ones(m.shape, bool) if mask is None else np.asarray(mask, dtype=np.float64) > 0.5
    albedo_src = _paste_source(source_albedo, "source_albedo", None)
    range_src = _paste_source(source_range, "source_range", None if albedo_src is None else albedo_src.shape[:2])
    if albedo_src is None and range_src is None:
        raise InputError("paste needs source_albedo or source_range (or both)")
    src_h, src_w = (albedo_src if albedo_src is not None else range_src).shape[:2]
    x0, y0, x1, y1 = integers(source_region, 4, "source_region (x0, y0, x1, y1)")
    tx, ty = integers(target_offset, 2, "target_offset (x, y)")
    if x1 <= x0 or y1 <= y0:
        raise InputError(f"source_region {(x0, y0, x1, y1)} is empty (needs x0 < x1 and y0 < y1)")
    if x0 < 0 or y0 < 0 or x1 > src_w or y1 > src_h:
        raise InputError(f"source_region {(x0, y0, x1, y1)} lies outside the source ({src_w} x {src_h} texels)")
    rw, rh = x1 - x0, y1 - y0
    if rw < 3 or rh < 3:
        raise InputError(f"source_region {(x0, y0, x1, y1)} is {rw} x {rh} texels; it needs at least 3 x 3 "
                         "(its outer ring is the boundary)")
    if tx < 0 or ty < 0 or tx + rw > material.width or ty + rh > material.height:
        raise InputError(f"target_offset {(tx, ty)} places the {rw} x {rh} region outside the material "
                         f"({material.width} x {material.height} texels)")
    if range_src is not None and np.any(range_src[y0:y1, x0:x1] <= 0.0):
        raise InputError("source_range must be positive inside source_region")

    domain = np.zeros(m.shape, bool)
    domain[ty + 1:ty + rh - 1, tx + 1:tx + rw - 1] = True
    domain &= selected
    blend = np.where(domain, m, 0.0)[..., None]
    edited = {}
    for name, src, to_work, from_work in (("albedo", albedo_src, lambda a: a, lambda a: a),
                                          ("range", range_src, np.log, np.exp)):
        if src is None:
            continue
        original = to_work(getattr(material, name).astype(np.float64))
        guidance = np.zeros(original.shape)
        guidance[ty:ty + rh, tx:tx + rw] = to_work(src[y0:y1, x0:x1])
        solved = poisson_solve(domain, original, guidance)
        values = getattr(material, name).astype(np.float64)
        edited[name] = np.where(blend > 0.0, from_work(lerp(original, solved, blend)), values)
    return finish(material.with_arrays(**edited), conserve_energy)


def apply(op: Usd.Prim, material: SubEditMaterial, mask: np.ndarray, strength: float,
          time: Usd.TimeCode = DEFAULT_TIME) -> SubEditMaterial:
    """A paste op prim applied to ``material``: the source material's albedo and range, else the image's RGB
    in the config's ``scene_linear`` (converted from ``subedit:sourceImage``'s ``colorSpace`` or the file's)."""
    params = OpParams(op, PASTE_OP, time)
    region = params.required(SOURCE_REGION)
    offset = params.value(TARGET_OFFSET)
    offset = DEFAULT_TARGET_OFFSET if offset is None else offset
    other = params.source_material()
    if other is not None:
        albedo, rng = other.albedo, other.range
    else:
        image = params.asset(SOURCE_IMAGE)
        if image is None:
            raise InputError(f"{op.GetPath()}: needs {SOURCE_MATERIAL} or {SOURCE_IMAGE}")
        # Converted by the config in use from the attribute's colorSpace (--colorspace), else the file's own tag.
        space = op.GetAttribute(SOURCE_IMAGE).GetColorSpace() or None
        albedo, rng = images.read_image_rgb(image, material_io.stage_colour_config(op.GetStage()), space), None
    return paste(material, mask, albedo, rng, tuple(int(v) for v in region), tuple(int(v) for v in offset),
                 strength=strength)


register_op("paste", PASTE_OP, apply)
