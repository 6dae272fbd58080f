"""Heterogeneous slabs for the Monte Carlo simulator, and the library of procedural samples.

A :class:`Volume` is a voxel grid of scattering and absorption coefficients per RGB channel
(1/mm) over a slab of finite depth: ``x`` right and ``y`` down across the sample's surface,
matching its pixels, and ``z`` into the material from the top face at ``z = 0``. Beyond the grid
laterally the edge voxels extend, so a small grid stands for a wide slab.

The library holds stand-ins for the paper's measured samples at their Table 1 resolutions and
its two synthetic experiments (section 4.3, Figure 5). Coefficients are in mm^-1 and chosen so
that profiles fall to 1e-4 of their peak within a few millimetres, like wax and stone. They are
*reduced* coefficients with ``g = 0`` by default (the similarity relation ``sigma_s' = sigma_s
(1 - g)``), which keeps random walks short without changing diffuse transport; pass
``g`` and ``sigma_s`` together to simulate the anisotropic equivalent.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.ndimage import gaussian_filter

from ..errors import InputError, OptionError
from ..model.media import (  # noqa: F401  (the library's media, re-exported)
    BLUE_WAX,
    GREEN_MARBLE,
    HOMOGENEOUS,
    JADE,
    JADE_VEIN,
    RGB,
    STONE_BASE,
    STONE_BLUE,
    STONE_WHITE,
    WALL,
    WHITE_MARBLE,
    YELLOW_WAX,
    Medium,
)


@dataclass
class Volume:
    """Voxel grid ``(nz, ny, nx, 3)`` of ``sigma_s`` and ``sigma_a`` (1/mm) with voxel size ``(dx, dy, dz)`` mm."""

    sigma_s: np.ndarray
    sigma_a: np.ndarray
    voxel_size: tuple[float, float, float]
    g: float = 0.0
    ior: float = 1.0
    labels: np.ndarray | None = None
    label_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.sigma_s = np.ascontiguousarray(self.sigma_s, dtype=np.float32)
        self.sigma_a = np.ascontiguousarray(self.sigma_a, dtype=np.float32)
        if self.sigma_s.ndim != 4 or self.sigma_s.shape[3] != 3 or self.sigma_s.shape != self.sigma_a.shape:
            raise InputError(f"volume: sigma_s {self.sigma_s.shape} and sigma_a {self.sigma_a.shape} "
                             "must both be (nz, ny, nx, 3)")
        if np.any(self.sigma_s < 0) or np.any(self.sigma_a < 0) or not np.all(np.isfinite(self.sigma_s + self.sigma_a)):
            raise InputError("volume: coefficients must be finite and non-negative")
        if not np.all((self.sigma_s + self.sigma_a).max(axis=(0, 1, 2)) > 0):
            raise InputError("volume: every channel needs some extinction")
        if not -1.0 < self.g < 1.0:
            raise InputError(f"volume: g = {self.g} must lie in (-1, 1)")
        if not self.ior >= 1.0:
            raise InputError(f"volume: ior = {self.ior} must be >= 1 (the slab sits in air)")
        if min(self.voxel_size) <= 0:
            raise InputError(f"volume: voxel size {self.voxel_size} must be positive")

    @property
    def depth(self) -> float:
        """Slab thickness in mm."""
        return self.sigma_s.shape[0] * self.voxel_size[2]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid size ``(nz, ny, nx)``."""
        return self.sigma_s.shape[:3]


@dataclass(frozen=True)
class Settings:
    """Overrides of a library sample: the base medium's coefficients (1/mm, R, G, B), g, ior, depth (mm).

    Values that cannot describe a slab raise :class:`OptionError` naming the setting; ``g`` and
    ``ior`` are checked where the :class:`Volume` is built.
    """

    sigma_s: RGB | None = None
    sigma_a: RGB | None = None
    g: float | None = None
    ior: float | None = None
    depth: float | None = None

    def __post_init__(self) -> None:
        for name in ("sigma_s", "sigma_a"):
            value = getattr(self, name)
            if value is not None and (len(value) != 3 or not all(math.isfinite(v) and v >= 0 for v in value)):
                raise OptionError(name, value, "needs three finite non-negative values (R, G, B; 1/mm)")
        if self.depth is not None and not self.depth > 0:
            raise OptionError("depth", self.depth, "must be positive (mm)")

    def base(self, medium: Medium) -> Medium:
        """``medium`` with the overridden coefficients."""
        return Medium(sigma_s=self.sigma_s or medium.sigma_s, sigma_a=self.sigma_a or medium.sigma_a)


def _fill(mask: np.ndarray, media: list[Medium]) -> tuple[np.ndarray, np.ndarray]:
    """Coefficient grids from an integer label grid ``(nz, ny, nx)`` indexing ``media``."""
    s = np.array([m.sigma_s for m in media], dtype=np.float32)
    a = np.array([m.sigma_a for m in media], dtype=np.float32)
    return s[mask], a[mask]


def _noise(shape: tuple[int, ...], feature: float, seed: int) -> np.ndarray:
    """Seeded smooth noise in [0, 1] with features of ``feature`` voxels."""
    field_ = gaussian_filter(np.random.default_rng(seed).standard_normal(shape), sigma=feature, mode="wrap")
    return (field_ - field_.min()) / max(float(np.ptp(field_)), 1e-12)


def _layers(depth: float, pitch: float, max_layers: int = 48) -> int:
    """Depth layers for volumes that vary with depth: about one per pitch, capped."""
    return int(np.clip(round(depth / pitch), 4, max_layers))


def _volume(s, a, pitch, depth, settings: Settings, g: float = 0.0, labels=None, names=()) -> Volume:
    nz = s.shape[0]
    return Volume(sigma_s=s, sigma_a=a, voxel_size=(pitch, pitch, depth / nz),
                  g=settings.g if settings.g is not None else g,
                  ior=settings.ior if settings.ior is not None else 1.0, labels=labels, label_names=names)


def homogeneous(width: int, height: int, pitch: float, depth: float, settings: Settings) -> Volume:
    """One medium everywhere (every coefficient settable)."""
    m = settings.base(HOMOGENEOUS)
    s, a = _fill(np.zeros((1, 1, 1), dtype=np.int64), [m])
    return _volume(s, a, pitch, depth, settings)


def _smooth_wax(width, height, pitch, depth, settings, medium: Medium, seed: int) -> Volume:
    """A wax with smooth +-15% variations of its coefficients across the surface."""
    m = settings.base(medium)
    scatter = 1.0 + 0.3 * (_noise((height, width), max(width, height) / 8, seed) - 0.5)
    absorb = 1.0 + 0.3 * (_noise((height, width), max(width, height) / 6, seed + 1) - 0.5)
    s = (scatter[None, :, :, None] * np.array(m.sigma_s, dtype=np.float32))
    a = (absorb[None, :, :, None] * np.array(m.sigma_a, dtype=np.float32))
    return _volume(s, a, pitch, depth, settings)


def yellow_wax(width, height, pitch, depth, settings):
    """Yellow wax with smooth variations (paper Table 1: 110 x 110)."""
    return _smooth_wax(width, height, pitch, depth, settings, YELLOW_WAX, seed=11)


def blue_wax(width, height, pitch, depth, settings):
    """Blue wax with smooth variations (paper Table 1: 88 x 232)."""
    return _smooth_wax(width, height, pitch, depth, settings, BLUE_WAX, seed=12)


def chessboard(width, height, pitch, depth, settings):
    """Two translucent marbles in a 6 x 6 checker through the whole depth (paper Table 1: 222 x 222)."""
    y, x = np.mgrid[0:height, 0:width]
    squares = ((x * 6 // width) + (y * 6 // height)) % 2
    s, a = _fill(squares[None], [settings.base(WHITE_MARBLE), GREEN_MARBLE])
    return _volume(s, a, pitch, depth, settings, labels=squares[None].astype(np.uint8),
                   names=("white-marble", "green-marble"))


def artificial_stone(width, height, pitch, depth, settings, seed: int = 5):
    """A grey base with white and blue spherical particles near the surface (paper Table 1: 108 x 108)."""
    nz = _layers(depth, pitch)
    dz = depth / nz
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid((np.arange(nz) + 0.5) * dz, (np.arange(height) + 0.5) * pitch,
                          (np.arange(width) + 0.5) * pitch, indexing="ij")
    labels = np.zeros((nz, height, width), dtype=np.uint8)
    area = width * height * pitch**2
    count = max(2, int(area / 12.0))  # about one particle per 12 mm^2 of surface
    for i in range(count):
        radius = rng.uniform(0.6, 1.4)
        cx, cy = rng.uniform(0, width * pitch), rng.uniform(0, height * pitch)
        cz = rng.uniform(0.2, 1.2) * radius
        inside = (x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2 <= radius**2
        labels[inside] = 1 + i % 2
    s, a = _fill(labels, [settings.base(STONE_BASE), STONE_WHITE, STONE_BLUE])
    return _volume(s, a, pitch, depth, settings, labels=labels, names=("base", "white", "blue"))


def jade(width, height, pitch, depth, settings, seed: int = 9):
    """Green jade with thin oblique dark veins through the depth: the anisotropic case (Table 1: 260 x 260)."""
    nz = _layers(depth, pitch)
    z, y, x = np.meshgrid((np.arange(nz) + 0.5) / nz * depth, np.arange(height) * pitch,
                          np.arange(width) * pitch, indexing="ij")
    turbulence = _noise((height, width), max(width, height) / 10, seed)[None]
    # Sheets tilted 40 degrees into the slab, so light crossing them is blocked on one side only.
    phase = 2 * np.pi * ((x * 0.8 + y * 0.6 + z * 0.84) / 9.0 + 0.6 * turbulence)
    veins = (np.abs(np.sin(phase)) < 0.12).astype(np.uint8)
    s, a = _fill(veins, [settings.base(JADE), JADE_VEIN])
    return _volume(s, a, pitch, depth, settings, labels=veins, names=("jade", "vein"))


def two_material(width, height, pitch, depth, settings):
    """Paper Figure 5a: two materials, varying along x only (64 x 64 x 32 voxels)."""
    labels = np.broadcast_to((np.arange(width) >= width // 2).astype(np.int64), (32, height, width))
    s, a = _fill(labels, [settings.base(YELLOW_WAX), BLUE_WAX])
    return _volume(s, a, pitch, depth, settings, labels=labels.astype(np.uint8), names=("yellow", "blue"))


def blocking_wall(width, height, pitch, depth, settings):
    """Paper Figure 5b: a homogeneous slab cut by a thin light-blocking wall at x = W/2, the known failure case.

    The wall is half a texel thick (voxels of half the pitch across x), thinner than the sampling.
    """
    nx = 2 * width
    labels = np.zeros((1, height, nx), dtype=np.int64)
    labels[..., nx // 2] = 1
    s, a = _fill(labels, [settings.base(HOMOGENEOUS), WALL])
    vol = _volume(s, a, pitch, depth, settings, labels=labels.astype(np.uint8), names=("slab", "wall"))
    return replace(vol, voxel_size=(pitch / 2, pitch, depth))


@dataclass(frozen=True)
class LibraryEntry:
    """A named procedural sample with its default size, pitch, radius and depth."""

    name: str
    build: Callable[..., Volume]
    size: tuple[int, int]
    pitch: float = 0.3
    max_radius: float = 6.0
    depth: float = 10.0
    summary: str = field(default="")

    def volume(self, width: int | None = None, height: int | None = None, pitch: float | None = None,
               settings: Settings | None = None) -> Volume:
        """Build the volume, at the default size and pitch unless given."""
        settings = settings or Settings()
        w, h = width or self.size[0], height or self.size[1]
        if w < 1 or h < 1:
            raise InputError(f"{self.name}: size {w}x{h} must be positive")
        return self.build(w, h, pitch or self.pitch, settings.depth or self.depth, settings)


def _entry(name, build, size, **kw) -> LibraryEntry:
    return LibraryEntry(name=name, build=build, size=size, summary=build.__doc__.splitlines()[0], **kw)


LIBRARY: dict[str, LibraryEntry] = {e.name: e for e in (
    _entry("yellow-wax", yellow_wax, (110, 110)),
    _entry("blue-wax", blue_wax, (88, 232)),
    _entry("chessboard", chessboard, (222, 222)),
    _entry("artificial-stone", artificial_stone, (108, 108)),
    _entry("jade", jade, (260, 260)),
    _entry("two-material", two_material, (64, 64)),
    _entry("blocking-wall", blocking_wall, (64, 64)),
    _entry("homogeneous", homogeneous, (32, 32)),
)}


def library_entry(name: str) -> LibraryEntry:
    """The library entry called ``name``; :class:`InputError` lists the names if unknown."""
    try:
        return LIBRARY[name]
    except KeyError:
        raise InputError(f"unknown material {name!r} (known: {', '.join(LIBRARY)})") from None
