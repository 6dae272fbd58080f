"""The SubEdit material value: appearance-parameter textures plus the sample's scalars.

Texel conventions (docs/design.md, notation; README): arrays are indexed ``[y, x]`` with ``x`` right and
``y`` down, as in the EXR files; texel ``(x, y)`` sits at ``st = ((x + 0.5) / W, 1 - (y + 0.5) / H)``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..errors import InputError
from . import profile

CHANNELS = ("R", "G", "B")

#: Tessellation rule of the renderer and ``subedit mesh``: mean edge length at most this fraction
#: of the smallest scattering range (the renderer's quadrature is accurate to a few per cent there).
EDGE_FRACTION = 0.5


def texel_st(x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
    """Texture coordinates ``(..., 2)`` of texel centres ``(x, y)``: ``((x + 0.5) / W, 1 - (y + 0.5) / H)``."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    return np.stack([(x + 0.5) / width, 1.0 - (y + 0.5) / height], axis=-1)


@dataclass
class SubEditMaterial:
    """Per-texel albedo ``C``, range ``alpha`` (mm) and shape ``S`` of a SubEdit material.

    ``albedo`` and ``range`` are ``(H, W, 3)``, ``shape`` is ``(H, W, 3, segments + 1)``, all
    float32. ``max_radius`` and ``pixel_pitch`` are in mm; ``scale`` multiplies all scattering
    distances at render time; ``fit_error`` is (min, avg, max) relative error when fitted.
    """

    albedo: np.ndarray
    range: np.ndarray
    shape: np.ndarray
    max_radius: float
    pixel_pitch: float
    scale: float = 1.0
    ior: float = 1.0
    fit_error: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        self.albedo = np.ascontiguousarray(self.albedo, dtype=np.float32)
        self.range = np.ascontiguousarray(self.range, dtype=np.float32)
        self.shape = np.ascontiguousarray(self.shape, dtype=np.float32)
        h, w = self.albedo.shape[:2]
        if self.albedo.shape != (h, w, 3) or self.range.shape != (h, w, 3):
            raise InputError(f"albedo {self.albedo.shape} and range {self.range.shape} must both be (H, W, 3)")
        if self.shape.ndim != 4 or self.shape.shape[:3] != (h, w, 3) or self.shape.shape[3] < 2:
            raise InputError(f"shape {self.shape.shape} must be (H, W, 3, segments + 1) with H, W = {h}, {w}")
        if not (self.max_radius > 0 and self.pixel_pitch > 0):
            raise InputError(f"maxRadius ({self.max_radius}) and pixelPitch ({self.pixel_pitch}) must be positive")

    @property
    def segments(self) -> int:
        """Number ``n`` of profile segments (the shape has ``n + 1`` knots)."""
        return self.shape.shape[-1] - 1

    @property
    def width(self) -> int:
        """Texels along x."""
        return self.albedo.shape[1]

    @property
    def height(self) -> int:
        """Texels along y."""
        return self.albedo.shape[0]

    @classmethod
    def from_log_profiles(cls, phat: np.ndarray, max_radius: float, pixel_pitch: float, **kwargs
                          ) -> SubEditMaterial:
        """Re-parameterise per-texel log profiles ``(H, W, 3, n + 1)`` (e.g. a fit) into a material."""
        c, alpha, s = profile.log_profile_to_params(phat, max_radius)
        return cls(albedo=c, range=alpha, shape=s, max_radius=max_radius, pixel_pitch=pixel_pitch, **kwargs)

    def log_profiles(self) -> np.ndarray:
        """Per-texel log profiles ``(H, W, 3, n + 1)`` on the radial knots ``k maxRadius / n``."""
        return profile.params_to_log_profile(self.albedo, self.range, self.shape, self.max_radius)

    def with_arrays(self, **arrays: np.ndarray) -> SubEditMaterial:
        """A copy with some arrays replaced (edits return new materials; the base is never touched)."""
        return replace(self, **arrays)
