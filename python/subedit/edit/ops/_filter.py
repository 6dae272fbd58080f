"""The filter op (``SubEditFilterOp``): gaussian, bilateral or unsharp filtering of albedo and range."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from pxr import Usd

from ...errors import InputError
from ...model.material import SubEditMaterial
from ...usd.stage_io import DEFAULT_TIME
from ...usd.tokens import ALLOWED_TOKENS, AMOUNT, FILTER, FILTER_OP, RADIUS, RANGE_SIGMA, TARGETS
from ..params import OpParams
from ..registry import register_op
from ._common import checked_names, finish, finite_number, lerp, selection_weight

#: Albedo floor before logs (the bilateral filter's range weights compare log albedo).
ALBEDO_LOG_FLOOR = 1e-6
FILTER_KINDS = ALLOWED_TOKENS[FILTER_OP][FILTER]
FILTER_TARGETS = ALLOWED_TOKENS[FILTER_OP][TARGETS]


def _gaussian(values: np.ndarray, radius: float) -> np.ndarray:
    """Gaussian blur of ``(H, W, 3)`` over the texels (sigma ``radius``), edges extended."""
    from scipy import ndimage  # here, not at import: every render imports the ops, few run this one (0.7 s)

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


def _unsharp(values: np.ndarray, radius: float, amount: float) -> np.ndarray:
    """Unsharp mask ``kappa + amount (kappa - gaussian(kappa))``."""
    return values + amount * (values - _gaussian(values, radius))


#: The filter of each kind the schema allows: ``(values, guide, radius, amount, range_sigma) -> filtered``.
FILTERS = {
    "gaussian": lambda values, guide, radius, amount, range_sigma: _gaussian(values, radius),
    "bilateral": lambda values, guide, radius, amount, range_sigma: _bilateral(values, guide, radius, range_sigma),
    "unsharp": lambda values, guide, radius, amount, range_sigma: _unsharp(values, radius, amount),
}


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
    targets = checked_names(targets, FILTER_TARGETS, "filter target")
    radius = finite_number(radius, "radius")
    if radius <= 0.0:
        raise InputError(f"filter radius must be > 0 texels, got {radius}")
    # A wider blur is the mean anyway, and the bilateral's (4 radius + 1)^2 window shifts would never end.
    if radius > max(material.width, material.height):
        raise InputError(f"filter radius {radius:g} texels is larger than the "
                         f"{material.width}x{material.height} texture")
    amount = finite_number(amount, "amount")
    range_sigma = finite_number(range_sigma, "range_sigma")
    if kind == "bilateral" and range_sigma <= 0.0:
        raise InputError(f"range_sigma must be > 0, got {range_sigma}")
    edited = {}
    for name in targets:
        values = getattr(material, name).astype(np.float64)
        if name == "range":
            work = guide = np.log(values)
        else:
            work, guide = values, np.log(np.maximum(values, ALBEDO_LOG_FLOOR))
        filtered = FILTERS[kind](work, guide, radius, amount, range_sigma)
        blended = lerp(work, filtered, m[..., None])
        if name == "range":
            blended = np.exp(blended)
        edited[name] = np.where(m[..., None] > 0.0, blended, values)  # exact outside the selection
    return finish(material.with_arrays(**edited), conserve_energy)


def apply(op: Usd.Prim, material: SubEditMaterial, mask: np.ndarray, strength: float,
          time: Usd.TimeCode = DEFAULT_TIME) -> SubEditMaterial:
    """A filter op prim applied to ``material``."""
    params = OpParams(op, FILTER_OP, time)
    return filter_material(material, mask, str(params.value(FILTER)), radius=float(params.value(RADIUS)),
                           amount=float(params.value(AMOUNT)), range_sigma=float(params.value(RANGE_SIGMA)),
                           targets=tuple(params.value(TARGETS)), strength=strength)


register_op("filter", FILTER_OP, apply)
