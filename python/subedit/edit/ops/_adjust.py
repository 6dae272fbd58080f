"""The adjust op (``SubEditAdjustOp``): scale/offset of albedo or range, or per-knot scale/offset of the shape."""

from __future__ import annotations

import numpy as np
from pxr import Usd

from ...errors import InputError
from ...model.material import SubEditMaterial
from ...usd.stage_io import DEFAULT_TIME
from ...usd.tokens import ADJUST_OP, ALLOWED_TOKENS, KNOT_OFFSET, KNOT_SCALE, OFFSET, SCALE, TARGET
from ..params import OpParams
from ..registry import register_op
from ._common import channel_vector, finish, lerp, selection_weight

ADJUST_TARGETS = ALLOWED_TOKENS[ADJUST_OP][TARGET]


def _knot_array(value, name: str, segments: int) -> np.ndarray:
    """A per-knot parameter: ``n + 1`` values, or ``(3, n + 1)`` per channel, as float64."""
    array = np.asarray(value, dtype=np.float64)
    n1 = segments + 1
    if array.shape not in ((n1,), (3, n1)):
        raise InputError(f"{name} has shape {array.shape}; expected ({n1},) or (3, {n1}): "
                         f"one value per shape knot ({n1})")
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
    scale = channel_vector(scale, "scale")
    offset = channel_vector(offset, "offset")
    if target == "shape":
        if np.any(scale != 1.0) or np.any(offset != 0.0):
            raise InputError("adjust: scale and offset apply to albedo and range; "
                             "give knot_scale and knot_offset for the shape")
        n = material.shape_segments  # one value per knot of the shape itself
        ks = np.ones(n + 1) if knot_scale is None else _knot_array(knot_scale, "knot_scale", n)
        ko = np.zeros(n + 1) if knot_offset is None else _knot_array(knot_offset, "knot_offset", n)
        s = material.shape.astype(np.float64)
        edited = lerp(s, ks * s + ko, m[..., None, None])
        return finish(material.with_arrays(shape=edited), conserve_energy)
    if knot_scale is not None or knot_offset is not None:
        raise InputError(f"adjust: knot_scale and knot_offset apply to the shape, not {target}")
    values = getattr(material, target).astype(np.float64)
    edited = lerp(values, scale * values + offset, m[..., None])
    return finish(material.with_arrays(**{target: edited}), conserve_energy)


def apply(op: Usd.Prim, material: SubEditMaterial, mask: np.ndarray, strength: float,
          time: Usd.TimeCode = DEFAULT_TIME) -> SubEditMaterial:
    """An adjust op prim applied to ``material``."""
    params = OpParams(op, ADJUST_OP, time)
    return adjust(material, mask, str(params.value(TARGET)), scale=tuple(params.value(SCALE)),
                  offset=tuple(params.value(OFFSET)), knot_scale=params.array(KNOT_SCALE),
                  knot_offset=params.array(KNOT_OFFSET), strength=strength)


register_op("adjust", ADJUST_OP, apply)
