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

    ``albedo`` and ``range`` are ``(H, W, 3)``, ``shape`` is ``(H, W, 3, m + 1)`` on its own ``m + 1``
    knots ``k / m`` (:attr:`shape_segments`), all float32. ``max_radius`` and ``pixel_pitch`` are in mm;
    ``scale`` multiplies all scattering distances at render time; ``fit_error`` is (min, avg, max)
    relative error when fitted. ``segments`` is the fit's radial segments ``n`` (``subedit:segments``);
    ``m`` is a multiple of it (docs/design.md section 2.8, storage), and 0 means ``n = m``.
    """

    albedo: np.ndarray
    range: np.ndarray
    shape: np.ndarray
    max_radius: float
    pixel_pitch: float
    scale: float = 1.0
    ior: float = 1.0
    fit_error: tuple[float, float, float] | None = None
    segments: int = 0

    def __post_init__(self) -> None:
        self.albedo = np.ascontiguousarray(self.albedo, dtype=np.float32)
        self.range = np.ascontiguousarray(self.range, dtype=np.float32)
        self.shape = np.ascontiguousarray(self.shape, dtype=np.float32)
        h, w = self.albedo.shape[:2]
        if self.albedo.shape != (h, w, 3) or self.range.shape != (h, w, 3):
            raise InputError(f"albedo {self.albedo.shape} and range {self.range.shape} must both be (H, W, 3)")
        if self.shape.ndim != 4 or self.shape.shape[:3] != (h, w, 3) or self.shape.shape[3] < 2:
            raise InputError(f"shape {self.shape.shape} must be (H, W, 3, knots) with H, W = {h}, {w} and "
                             "at least 2 knots")
        if not (self.max_radius > 0 and self.pixel_pitch > 0):
            raise InputError(f"maxRadius ({self.max_radius}) and pixelPitch ({self.pixel_pitch}) must be positive")
        self.segments = int(self.segments) or self.shape_segments
        if self.segments < 1 or self.shape_segments % self.segments:
            raise InputError(f"the shape's {self.shape_segments} segments are not a multiple of the fit's "
                             f"{self.segments} (subedit:segments)")

    @property
    def shape_segments(self) -> int:
        """Number ``m`` of shape segments: the shape has ``m + 1`` knots ``k / m`` (``subedit:shapeSegments``)."""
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
    def from_log_profiles(cls, phat: np.ndarray, max_radius: float, pixel_pitch: float,
                          shape_segments: int | None = None, **kwargs) -> SubEditMaterial:
        """Re-parameterise per-texel log profiles ``(H, W, 3, n + 1)`` (e.g. a fit) into a material whose
        shape is sampled on ``shape_segments + 1`` knots (default ``n + 1``)."""
        c, alpha, s = profile.log_profile_to_params(phat, max_radius, shape_segments=shape_segments)
        return cls(albedo=c, range=alpha, shape=s, max_radius=max_radius, pixel_pitch=pixel_pitch,
                   segments=np.shape(phat)[-1] - 1, **kwargs)

    def log_profiles(self, segments: int | None = None) -> np.ndarray:
        """Per-texel log profiles ``(H, W, 3, k + 1)`` on the radial knots ``j maxRadius / k``, ``k`` =
        ``segments`` (default the shape's own ``m``, as fine as what is stored)."""
        phat = profile.params_to_log_profile(self.albedo, self.range, self.shape, self.max_radius)
        if segments is None or segments == self.shape_segments:
            return phat
        return profile.eval_log_profile(phat[..., None, :], profile.knots(self.max_radius, segments), self.max_radius)

    def with_arrays(self, **arrays: np.ndarray) -> SubEditMaterial:
        """A copy with some arrays replaced (edits return new materials; the base is never touched)."""
        return replace(self, **arrays)
