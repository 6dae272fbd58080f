"""The edit ops' math (DESIGN.md section 4, paper sections 5.2 and 7.1).

Every op is a pure function ``op(material, mask, ...) -> SubEditMaterial``: it reads the
material's arrays, never writes them, and returns a new material whose arrays share no memory
with the input. The selection ``mask`` is ``(H, W)`` in ``[0, 1]`` (1 = fully selected; ``None``
selects everything, as an op without mask or scribbles does); the op's ``strength`` scales it,
and the effective weight is ``m = clip(strength * mask, 0, 1)``. Where ``m = 0`` a texel keeps
its values bit for bit.

Every result passes through :func:`finish`, which restores the representation's invariants
(DESIGN.md section 3): shapes positive, non-increasing and normalised; range in
``[MIN_RANGE_PITCH_FRACTION * pixelPitch, maxRadius]``; albedo ``>= 0`` (and ``<= 1`` on request).

Domains, and why:

* albedo is edited linearly (scale/offset, painting, filtering, the Poisson paste), as in the
  paper: it is a reflectance, images of it add and blend linearly, and zero is a valid value;
* range is linear in :func:`adjust` and :func:`paint` (the paper's scale/offset and blend), but
  filtered and Poisson-pasted as ``ln alpha``, so the result stays positive and the pattern
  transfers as relative changes in translucency;
* shapes are blended linearly in ``S`` and then made consistent (running minimum, renormalised).

Symmetry of ``Rd`` needs no care here: ops edit per-point profiles, and ``Rd`` is built from two
of them symmetrically (:func:`subedit.profile.bssrdf`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import linalg as sparse_linalg

from ..errors import InputError
from ..model import profile
from ..model.material import SubEditMaterial

#: Smallest range an edit may leave, as a fraction of the pixel pitch. Scattering within a
#: hundredth of a texel is indistinguishable from none at the sample's resolution (all the
#: energy lands in the texel itself), and the floor keeps ``C / alpha^2`` finite in float32.
MIN_RANGE_PITCH_FRACTION = 0.01

#: A stored shape whose ``2 pi int S u du`` is within this of 1 counts as normalised and is kept
#: bit for bit: four float32 ulps at 1, more than the rounding of storing a normalised float64
#: shape (each knot off by at most half an ulp, so the integral by about as much).
SHAPE_NORM_TOL = 4.0 * float(np.finfo(np.float32).eps)

#: Albedo floor before logs (the bilateral filter's range weights compare log albedo).
ALBEDO_LOG_FLOOR = 1e-6

ADJUST_TARGETS = ("albedo", "range", "shape")
PAINT_CHANNELS = ("albedo", "range", "shape")
FILTER_KINDS = ("gaussian", "bilateral", "unsharp")
FILTER_TARGETS = ("albedo", "range")

# The 4-neighbourhood of the discrete Poisson equation, as (dy, dx).
_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


# --------------------------------------------------------------------------- shared pieces


def selection_weight(material: SubEditMaterial, mask: np.ndarray | None, strength: float = 1.0) -> np.ndarray:
    """The effective weight ``m = clip(strength * mask, 0, 1)``, ``(H, W)`` float64; validates both."""
    strength = _finite_number(strength, "strength")
    if strength < 0.0:
        raise InputError(f"strength must be >= 0, got {strength}")
    expected = (material.height, material.width)
    if mask is None:
        mask = np.ones(expected)
    mask = np.asarray(mask, dtype=np.float64)
    if mask.shape != expected:
        raise InputError(f"mask has shape {mask.shape}; expected (H, W) = {expected}, the material's size")
    if not np.all(np.isfinite(mask)):
        raise InputError("mask has non-finite values")
    if mask.size and (mask.min() < 0.0 or mask.max() > 1.0):
        raise InputError(f"mask values must lie in [0, 1]; found {mask.min():g} .. {mask.max():g}")
    return np.clip(strength * mask, 0.0, 1.0)


def _finite_number(value, name: str) -> float:
    """``value`` as a finite float, else an InputError naming ``name``."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise InputError(f"{name} must be finite, got {number}")
    return number


def _lerp(old: np.ndarray, new: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``(1 - m) old + m new``: the mask blend, exact at both ends (``old`` at 0, ``new`` at 1)."""
    return np.where(m > 0.0, (1.0 - m) * old + m * new, old)


def _names(names: str | Iterable[str], allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    """Validated, de-duplicated names from ``allowed`` (a single string counts as one name)."""
    names = (names,) if isinstance(names, str) else tuple(names)
    if not names:
        raise InputError(f"no {what} given (expected some of {', '.join(allowed)})")
    for name in names:
        if name not in allowed:
            raise InputError(f"unknown {what} {name!r} (expected one of {', '.join(allowed)})")
    return tuple(dict.fromkeys(names))


def _channel_vector(value, name: str) -> np.ndarray:
    """A per-channel parameter: a number or 3 values, as ``(3,)`` float64."""
    array = np.asarray(value, dtype=np.float64)
    if array.shape not in ((), (3,)):
        raise InputError(f"{name} must be one number or 3 (R, G, B), got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} has non-finite values")
    return np.broadcast_to(array, (3,))


def _shape_is_consistent(shape: np.ndarray) -> np.ndarray:
    """Per texel and channel: already positive, non-increasing, floored and normalised (to float32)."""
    s = np.asarray(shape, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok = (np.all(np.isfinite(s), axis=-1) & np.all(s > 0.0, axis=-1)
              & np.all(np.diff(s, axis=-1) <= 0.0, axis=-1)
              # consistent_shape floors knots at SHAPE_FLOOR of the peak; allow its float32 rounding
              & (s[..., -1] >= profile.SHAPE_FLOOR * s[..., 0] * (1.0 - 1e-6)))
    integral = profile.shape_integral(np.where(ok[..., None], s, 1.0))
    return ok & (np.abs(integral - 1.0) <= SHAPE_NORM_TOL)


def min_range(material: SubEditMaterial) -> float:
    """The smallest range (mm) :func:`finish` leaves: ``MIN_RANGE_PITCH_FRACTION`` of a texel."""
    return min(MIN_RANGE_PITCH_FRACTION * material.pixel_pitch, material.max_radius)


def finish(material: SubEditMaterial, conserve_energy: bool = False) -> SubEditMaterial:
    """Restore the representation's invariants after an edit (DESIGN.md section 3).

    Shapes are made consistent by :func:`subedit.profile.consistent_shape` (positive, running
    minimum outward, renormalised); a shape that already is consistent to float32 storage
    precision is kept bit for bit, so ops that do not touch ``S`` never perturb it and a stack
    of ops does not re-round it at every step. Range is clamped to ``[min_range, maxRadius]``
    (profiles are only defined up to ``rs``), albedo to ``>= 0`` and, with ``conserve_energy``,
    to ``<= 1`` (:func:`subedit.profile.conserve_energy`).
    """
    shape = material.shape
    shape = np.where(_shape_is_consistent(shape)[..., None], shape,
                     profile.consistent_shape(shape).astype(np.float32))
    rng = np.clip(material.range, min_range(material), material.max_radius)
    albedo = np.maximum(material.albedo, 0.0)
    if conserve_energy:
        albedo = profile.conserve_energy(albedo)
    for name, values in (("albedo", albedo), ("range", rng), ("shape", shape)):
        if not np.all(np.isfinite(values)):
            bad = int(np.count_nonzero(~np.isfinite(values)))
            raise InputError(f"the edit left {bad} non-finite {name} values (is the input material finite?)")
    return material.with_arrays(albedo=np.array(albedo, dtype=np.float32), range=np.array(rng, dtype=np.float32),
                                shape=np.array(shape, dtype=np.float32))


# --------------------------------------------------------------------------- adjust


def _knot_array(value, name: str, segments: int) -> np.ndarray:
    """A per-knot parameter: ``n + 1`` values, or ``(3, n + 1)`` per channel, as float64."""
    array = np.asarray(value, dtype=np.float64)
    n1 = segments + 1
    if array.shape not in ((n1,), (3, n1)):
        raise InputError(f"{name} has shape {array.shape}; expected ({n1},) or (3, {n1}): "
                         f"one value per knot (segments + 1 = {n1})")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} has non-finite values")
    return array


def adjust(material: SubEditMaterial, mask: np.ndarray | None, target: str,
           scale=(1.0, 1.0, 1.0), offset=(0.0, 0.0, 0.0),
           knot_scale: np.ndarray | None = None, knot_offset: np.ndarray | None = None,
           strength: float = 1.0, *, conserve_energy: bool = False) -> SubEditMaterial:
    """Edit interpolation: scale/offset of albedo or range, or per-knot scale/offset of the shape.

    ``kappa' = kappa + m ((scale kappa + offset) - kappa)`` per channel for ``target`` albedo or
    range (offset in albedo units or mm); for ``shape``,
    ``S' = S + m ((knot_scale S + knot_offset) - S)`` per knot (offsets in units of the
    normalised ``S``; each array ``(n + 1,)`` or ``(3, n + 1)``), then monotonised and renormalised.
    """
    m = selection_weight(material, mask, strength)
    if not isinstance(target, str) or target not in ADJUST_TARGETS:
        raise InputError(f"unknown adjust target {target!r} (expected one of {', '.join(ADJUST_TARGETS)})")
    scale = _channel_vector(scale, "scale")
    offset = _channel_vector(offset, "offset")
    if target == "shape":
        if np.any(scale != 1.0) or np.any(offset != 0.0):
            raise InputError("adjust: scale and offset apply to albedo and range; "
                             "give knot_scale and knot_offset for the shape")
        n = material.segments
        ks = np.ones(n + 1) if knot_scale is None else _knot_array(knot_scale, "knot_scale", n)
        ko = np.zeros(n + 1) if knot_offset is None else _knot_array(knot_offset, "knot_offset", n)
        s = material.shape.astype(np.float64)
        edited = _lerp(s, ks * s + ko, m[..., None, None])
        return finish(material.with_arrays(shape=edited), conserve_energy)
    if knot_scale is not None or knot_offset is not None:
        raise InputError(f"adjust: knot_scale and knot_offset apply to the shape, not {target}")
    values = getattr(material, target).astype(np.float64)
    edited = _lerp(values, scale * values + offset, m[..., None])
    return finish(material.with_arrays(**{target: edited}), conserve_energy)


# --------------------------------------------------------------------------- paint


def _nearest_indices(size: int, source_size: int) -> np.ndarray:
    """Source index of each target texel when ``source_size`` texels stretch over ``size`` (nearest centre)."""
    return np.minimum(((np.arange(size) + 0.5) * (source_size / size)).astype(np.int64), source_size - 1)


def conform_material(other: SubEditMaterial, like: SubEditMaterial) -> SubEditMaterial:
    """``other`` on ``like``'s texel grid and maximum radius, for use as a per-texel source.

    The segments must match (a shape is sampled on ``n + 1`` knots; resampling it would change
    its consistency). A different size is resampled by the nearest texel in texture space
    (``st`` to ``st``: the pattern stretches to cover, the pixel pitch is not considered), so every
    texel gets one of ``other``'s profiles unmixed. Parameters are independent of ``rs`` except
    ``alpha <= rs``: with a larger target ``rs`` they are kept as they are; with a smaller one
    the profiles whose range exceeds it are truncated there (:func:`_truncate`: range ``rs``,
    shape and albedo of the part inside; the energy beyond is lost, as it must be).
    The result carries ``like``'s scalars (pitch, scale, ior).
    """
    if not isinstance(other, SubEditMaterial):
        raise InputError(f"a material source must be a SubEditMaterial, got {type(other).__name__}")
    if other.segments != like.segments:
        raise InputError(f"source material has {other.segments} segments, the edited material {like.segments}")
    c = other.albedo.astype(np.float64)
    alpha = other.range.astype(np.float64)
    s = other.shape.astype(np.float64)
    if (other.height, other.width) != (like.height, like.width):
        ys = _nearest_indices(like.height, other.height)[:, None]
        xs = _nearest_indices(like.width, other.width)[None, :]
        c, alpha, s = c[ys, xs], alpha[ys, xs], s[ys, xs]
    rs_new = float(like.max_radius)
    over = alpha > rs_new
    if np.any(over):
        c[over], s[over] = _truncate(c[over], alpha[over], s[over], rs_new)
        alpha[over] = rs_new
    return SubEditMaterial(albedo=c, range=alpha, shape=s, max_radius=rs_new, pixel_pitch=like.pixel_pitch,
                           scale=like.scale, ior=like.ior)


def _truncate(c: np.ndarray, alpha: np.ndarray, shape: np.ndarray, radius: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Albedo and shape of ``P = C / alpha^2 S(r / alpha)`` cut at ``radius < alpha`` (its new range).

    With ``t = radius / alpha`` the new shape is ``S(t u)`` renormalised and the albedo
    ``C t^2 2 pi int_0^1 S(t u) u du`` (the energy inside ``radius``). This resamples the shape
    once, log-linearly as it is stored; going through the radial log profile would resample twice.
    """
    t = radius / alpha
    u = profile.shape_knots(shape.shape[-1] - 1)
    cut = profile.eval_params_profile(1.0, 1.0, shape[..., None, :], t[..., None] * u)  # S(t u): C = alpha = 1
    integral = profile.shape_integral(cut)
    return c * t * t * integral, cut / integral[..., None]


def point_source(material: SubEditMaterial, x: int, y: int) -> dict[str, np.ndarray]:
    """The profile of texel ``(x, y)`` (the paper's picked point) as :func:`paint` source arguments."""
    x, y = _integers((x, y), 2, "point source (x, y)")
    if not (0 <= x < material.width and 0 <= y < material.height):
        raise InputError(f"point source ({x}, {y}) lies outside the material ({material.width} x "
                         f"{material.height} texels)")
    return {"source_albedo": material.albedo[y, x].astype(np.float64),
            "source_range": material.range[y, x].astype(np.float64),
            "source_shape": material.shape[y, x].astype(np.float64)}


def material_source(other: SubEditMaterial, like: SubEditMaterial | None = None) -> dict:
    """Another material as :func:`paint` source arguments (``paint(m, mask, **material_source(other))``).

    With ``like`` the material is conformed to it now (:func:`conform_material`) and the
    arguments are per-texel arrays; without, they are ``other`` itself, which :func:`paint`
    conforms to the material it edits.
    """
    if not isinstance(other, SubEditMaterial):
        raise InputError(f"a material source must be a SubEditMaterial, got {type(other).__name__}")
    if like is not None:
        other = conform_material(other, like)
        return {"source_albedo": other.albedo.astype(np.float64), "source_range": other.range.astype(np.float64),
                "source_shape": other.shape.astype(np.float64)}
    return {"source_albedo": other, "source_range": other, "source_shape": other}


def _paint_source(material: SubEditMaterial, channel: str, value) -> np.ndarray:
    """One channel's source as an array broadcastable to the material's: constant or per texel."""
    if value is None:
        raise InputError(f"paint channel {channel!r} needs source_{channel}")
    if isinstance(value, SubEditMaterial):
        return getattr(conform_material(value, material), channel).astype(np.float64)
    array = np.asarray(value, dtype=np.float64)
    h, w, n1 = material.height, material.width, material.segments + 1
    allowed = {"albedo": ((), (3,), (h, w, 3)), "range": ((), (3,), (h, w, 3)),
               "shape": ((3, n1), (h, w, 3, n1))}[channel]
    if array.shape not in allowed:
        raise InputError(f"source_{channel} has shape {array.shape}; expected one of "
                         f"{', '.join(str(a) for a in allowed)} (constant or per texel of this material)")
    if not np.all(np.isfinite(array)):
        raise InputError(f"source_{channel} has non-finite values")
    if channel == "shape":
        # blend between two valid shapes: a hand-given curve is made consistent first
        return profile.consistent_shape(array)
    return array


def paint(material: SubEditMaterial, mask: np.ndarray | None, source_albedo=None, source_range=None,
          source_shape=None, weight: float = 1.0, channels: str | Iterable[str] = PAINT_CHANNELS,
          strength: float = 1.0, *, conserve_energy: bool = False) -> SubEditMaterial:
    """Material painting: ``kappa' = w kappa_src + (1 - w) kappa_dst``, ``w = weight m``, per channel.

    A source is a constant profile (albedo and range ``(3,)`` or one number, shape ``(3, n + 1)``),
    per-texel arrays of this material's size, or a material (:func:`material_source`), conformed
    to this one. Only the channels in ``channels`` are painted; other sources are ignored (so
    ``**material_source(other)`` with ``channels=("range", "shape")`` keeps the albedo). Shapes
    blend linearly in ``S`` and are then made consistent.
    """
    m = selection_weight(material, mask, strength)
    channels = _names(channels, PAINT_CHANNELS, "paint channel")
    weight = _finite_number(weight, "weight")
    if not 0.0 <= weight <= 1.0:
        raise InputError(f"paint weight must lie in [0, 1], got {weight}")
    w = weight * m
    sources = {"albedo": source_albedo, "range": source_range, "shape": source_shape}
    edited = {}
    for channel in channels:
        src = _paint_source(material, channel, sources[channel])
        dst = getattr(material, channel).astype(np.float64)
        wb = w[..., None, None] if channel == "shape" else w[..., None]
        edited[channel] = _lerp(dst, src, wb)
    return finish(material.with_arrays(**edited), conserve_energy)


# --------------------------------------------------------------------------- paste


def _integers(value, count: int, name: str) -> tuple[int, ...]:
    """``count`` integers (integral numbers) from ``value``, else an InputError naming ``name``."""
    try:
        items = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be {count} integers, got {value!r}") from None
    if len(items) != count or not all(v.is_integer() for v in items):
        raise InputError(f"{name} must be {count} integers, got {value!r}")
    return tuple(int(v) for v in items)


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
    x0, y0, x1, y1 = _integers(source_region, 4, "source_region (x0, y0, x1, y1)")
    tx, ty = _integers(target_offset, 2, "target_offset (x, y)")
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
        edited[name] = np.where(blend > 0.0, from_work(_lerp(original, solved, blend)), values)
    return finish(material.with_arrays(**edited), conserve_energy)


# --------------------------------------------------------------------------- filter


def _gaussian(values: np.ndarray, radius: float) -> np.ndarray:
    """Gaussian blur of ``(H, W, 3)`` over the texels (sigma ``radius``), edges extended."""
    return ndimage.gaussian_filter(values, sigma=(radius, radius, 0.0), mode="nearest")


def bilateral_window(radius: float) -> int:
    """Half-width of the bilateral window: ``ceil(2 radius)``, so it spans +-2 spatial sigmas."""
    return max(1, math.ceil(2.0 * radius))


def _bilateral(values: np.ndarray, guide: np.ndarray, radius: float, range_sigma: float) -> np.ndarray:
    """Bilateral filter of ``(H, W, 3)`` per channel, range weights from ``guide`` (log values).

    Weight of neighbour ``q`` for texel ``p``: ``exp(-|q - p|^2 / (2 radius^2))
    exp(-(guide_q - guide_p)^2 / (2 range_sigma^2))`` over a ``(2R + 1)^2`` window,
    ``R = bilateral_window(radius)``, edges extended; one array shift per window offset.
    """
    half = bilateral_window(radius)
    height, width = values.shape[:2]
    pad = ((half, half), (half, half), (0, 0))
    padded_values, padded_guide = np.pad(values, pad, mode="edge"), np.pad(guide, pad, mode="edge")
    total = np.zeros_like(values)
    norm = np.zeros_like(values)
    for dy in range(-half, half + 1):
        for dx in range(-half, half + 1):
            window = (slice(half + dy, half + dy + height), slice(half + dx, half + dx + width))
            diff = padded_guide[window] - guide
            weight = np.exp(-(dx * dx + dy * dy) / (2.0 * radius**2) - diff * diff / (2.0 * range_sigma**2))
            total += weight * padded_values[window]
            norm += weight
    return total / norm  # the centre's weight is 1, so norm >= 1


def filter_material(material: SubEditMaterial, mask: np.ndarray | None, kind: str, radius: float,
                    amount: float = 1.0, range_sigma: float = 0.1,
                    targets: str | Iterable[str] = FILTER_TARGETS, strength: float = 1.0,
                    *, conserve_energy: bool = False) -> SubEditMaterial:
    """Material filtering of albedo and/or range inside the selection: gaussian, bilateral or unsharp.

    ``radius`` is the Gaussian sigma in texels (also the bilateral's spatial sigma); unsharp is
    ``kappa + amount (kappa - gaussian(kappa))``; the bilateral's ``range_sigma`` is relative:
    range weights compare log values (``0.1`` ~ 10 % differences). Albedo is filtered linearly,
    range as ``ln alpha`` so it stays positive. The result is blended by the selection,
    ``kappa' = kappa + m (filtered - kappa)`` (in the same domain), filtered over the whole
    material so the selection's neighbours feed its texels.
    """
    m = selection_weight(material, mask, strength)
    if not isinstance(kind, str) or kind not in FILTER_KINDS:
        raise InputError(f"unknown filter kind {kind!r} (expected one of {', '.join(FILTER_KINDS)})")
    targets = _names(targets, FILTER_TARGETS, "filter target")
    radius = _finite_number(radius, "radius")
    if radius <= 0.0:
        raise InputError(f"filter radius must be > 0 texels, got {radius}")
    amount = _finite_number(amount, "amount")
    range_sigma = _finite_number(range_sigma, "range_sigma")
    if kind == "bilateral" and range_sigma <= 0.0:
        raise InputError(f"range_sigma must be > 0, got {range_sigma}")
    edited = {}
    for name in targets:
        values = getattr(material, name).astype(np.float64)
        if name == "range":
            work = guide = np.log(values)
        else:
            work, guide = values, np.log(np.maximum(values, ALBEDO_LOG_FLOOR))
        if kind == "gaussian":
            filtered = _gaussian(work, radius)
        elif kind == "unsharp":
            filtered = work + amount * (work - _gaussian(work, radius))
        else:
            filtered = _bilateral(work, guide, radius, range_sigma)
        blended = _lerp(work, filtered, m[..., None])
        if name == "range":
            blended = np.exp(blended)
        edited[name] = np.where(m[..., None] > 0.0, blended, values)  # exact outside the selection
    return finish(material.with_arrays(**edited), conserve_energy)
