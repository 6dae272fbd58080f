"""The paint op (``SubEditPaintOp``): a source profile blended into the selection (docs/design.md section 4)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from pxr import Usd

from ...errors import InputError
from ...model import profile
from ...model.material import SubEditMaterial
from ...usd.stage_io import DEFAULT_TIME
from ...usd.tokens import (
    ALBEDO,
    ALLOWED_TOKENS,
    CHANNELS,
    PAINT_OP,
    RANGE,
    SHAPE,
    SOURCE,
    SOURCE_MATERIAL,
    SOURCE_POINT,
    WEIGHT,
)
from ..params import OpParams
from ..registry import register_op
from ._common import checked_names, finish, finite_number, integers, lerp, selection_weight

PAINT_CHANNELS = ALLOWED_TOKENS[PAINT_OP][CHANNELS]


def _nearest_indices(size: int, source_size: int) -> np.ndarray:
    """Source index of each target texel when ``source_size`` texels stretch over ``size`` (nearest centre)."""
    return np.minimum(((np.arange(size) + 0.5) * (source_size / size)).astype(np.int64), source_size - 1)


def conform_material(other: SubEditMaterial, like: SubEditMaterial) -> SubEditMaterial:
    """``other`` on ``like``'s texel grid, for use as a per-texel source.

    A source shape on fewer knots is refined onto ``like``'s when its knots are among theirs
    (:func:`~subedit.model.profile.refine_shape`: the same function on more knots); any other knot
    count is refused (resampling would change the profile and its consistency). A different size is
    resampled by the nearest texel in texture space (``st`` to ``st``: the pattern stretches to cover,
    the pixel pitch is not considered), so every texel gets one of ``other``'s profiles unmixed.
    ``(C, alpha, S)`` do not depend on either material's ``maxRadius`` (the radius each was fitted
    to), so they are kept as they are, ranges beyond the target's ``maxRadius`` included. The result
    carries ``like``'s scalars (radius, pitch, scale, ior, segments).
    """
    if not isinstance(other, SubEditMaterial):
        raise InputError(f"a material source must be a SubEditMaterial, got {type(other).__name__}")
    if like.shape_segments % other.shape_segments:
        raise InputError(f"source material's shape has {other.shape_segments + 1} knots, the edited material's "
                         f"{like.shape_segments + 1}: the source's knots must be a subset of the edited material's")
    c, alpha, s = other.albedo, other.range, other.shape
    if other.shape_segments != like.shape_segments:
        s = profile.refine_shape(s, like.shape_segments // other.shape_segments)
    if (other.height, other.width) != (like.height, like.width):
        ys = _nearest_indices(like.height, other.height)[:, None]
        xs = _nearest_indices(like.width, other.width)[None, :]
        c, alpha, s = c[ys, xs], alpha[ys, xs], s[ys, xs]
    return SubEditMaterial(albedo=np.array(c), range=np.array(alpha), shape=np.array(s),
                           max_radius=float(like.max_radius), pixel_pitch=like.pixel_pitch, scale=like.scale,
                           ior=like.ior, segments=like.segments)


def point_source(material: SubEditMaterial, x: int, y: int) -> dict[str, np.ndarray]:
    """The profile of texel ``(x, y)`` (the paper's picked point) as :func:`paint` source arguments."""
    x, y = integers((x, y), 2, "point source (x, y)")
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
    h, w, n1 = material.height, material.width, material.shape_segments + 1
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

    A source is a constant profile (albedo and range ``(3,)`` or one number, shape ``(3, m + 1)``, the shape's knots),
    per-texel arrays of this material's size, or a material (:func:`material_source`), conformed
    to this one. Only the channels in ``channels`` are painted; other sources are ignored (so
    ``**material_source(other)`` with ``channels=("range", "shape")`` keeps the albedo). Shapes
    blend linearly in ``S`` and are then made consistent.
    """
    m = selection_weight(material, mask, strength)
    channels = checked_names(channels, PAINT_CHANNELS, "paint channel")
    weight = finite_number(weight, "weight")
    if not 0.0 <= weight <= 1.0:
        raise InputError(f"paint weight must lie in [0, 1], got {weight}")
    w = weight * m
    sources = {"albedo": source_albedo, "range": source_range, "shape": source_shape}
    edited = {}
    for channel in channels:
        src = _paint_source(material, channel, sources[channel])
        dst = getattr(material, channel).astype(np.float64)
        wb = w[..., None, None] if channel == "shape" else w[..., None]
        edited[channel] = lerp(dst, src, wb)
    return finish(material.with_arrays(**edited), conserve_energy)


def _constant_source(params: OpParams, material: SubEditMaterial) -> dict:
    """The op's own albedo, range and shape (``m + 1`` shape knots shared by the channels, or ``3 (m + 1)``)."""
    shape = params.array(SHAPE)
    n1 = material.shape_segments + 1
    if shape is not None:
        if shape.size == n1:
            shape = np.broadcast_to(shape, (3, n1))
        elif shape.size == 3 * n1:
            shape = shape.reshape(3, n1)
        else:
            raise InputError(f"{params.prim.GetPath()}: {SHAPE} has {shape.size} values; "
                             f"need {n1} or {3 * n1} (one per shape knot and channel)")
    return {"source_albedo": params.array(ALBEDO), "source_range": params.array(RANGE), "source_shape": shape}


def _point_source(params: OpParams, material: SubEditMaterial) -> dict:
    """The profile of the op's ``subedit:sourcePoint`` texel."""
    point = params.required(SOURCE_POINT, "source is point")
    return point_source(material, int(point[0]), int(point[1]))


def _material_source(params: OpParams, material: SubEditMaterial) -> dict:
    """The base material the op's ``subedit:sourceMaterial`` targets, conformed to ``material``."""
    other = params.source_material()
    if other is None:
        raise InputError(f"{params.prim.GetPath()}: source is material but {SOURCE_MATERIAL} has no target")
    return material_source(other, material)


#: How an op prim gives each source the schema allows: ``(params, material) -> paint's source arguments``.
SOURCES = {"constant": _constant_source, "point": _point_source, "material": _material_source}


def apply(op: Usd.Prim, material: SubEditMaterial, mask: np.ndarray, strength: float,
          time: Usd.TimeCode = DEFAULT_TIME) -> SubEditMaterial:
    """A paint op prim applied to ``material``."""
    params = OpParams(op, PAINT_OP, time)
    source = str(params.value(SOURCE))
    if source not in SOURCES:
        raise InputError(f"{op.GetPath()}: unknown paint source {source!r}")
    return paint(material, mask, **SOURCES[source](params, material), weight=float(params.value(WEIGHT)),
                 channels=tuple(params.value(CHANNELS)), strength=strength)


register_op("paint", PAINT_OP, apply)
