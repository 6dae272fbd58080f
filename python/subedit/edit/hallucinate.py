"""BSSRDF hallucination (paper section 7.1, Figures 1(d) and 12; docs/design.md section 4.7).

A plausible heterogeneous SubEdit material from one photograph of a translucent sample and the
profiles of a measured material. The photograph's linear colour per pixel becomes the albedo;
the user assigns the scattering profile (range and shape) of a source texel to a few photo
pixels, and those are propagated to every other pixel by the soft selection's AppProp solver
(:func:`subedit.edit.selection.propagate_values`), the pixel affinity being

    z_ij = exp(-|Lab_i - Lab_j|^2 / sigma_a) exp(-|x_i - x_j|^2 / sigma_s),

the L2 distance of the photo's (or a guide image's) colours in CIE Lab, as the paper's AppWand
propagation uses. Each assignment ``j`` propagates an indicator (1 on its pixel, 0 on the
others'); the solutions ``e_j`` are the assignments' shares of every pixel and sum to 1 (the
minimiser is linear in the scribbled values and maps constants to constants). With the shares
(clipped at 0, renormalised),

    ln alpha(x) = sum_j e_j(x) ln alpha_j,     S(x) = sum_j e_j(x) S_j   (then renormalised),

per channel: ranges blend geometrically, as the filter and paste ops treat them (relative
changes of translucency), shapes linearly, as the paint op blends them.

Colour: the photo arrives in the OCIO config's ``scene_linear``. CIE Lab needs XYZ: the config's
``aces_interchange`` role (ACES2065-1, whose AP0 primaries have a published XYZ matrix, SMPTE ST
2065-1) gives it for any config that has the role (OCIO v2 configs do); without it the
``scene_linear`` values are taken as linear Rec.709, with a warning. The white of Lab is the
XYZ of ``scene_linear`` (1, 1, 1), an albedo of one.
"""

from __future__ import annotations

import fnmatch
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import cores
from ..errors import InputError
from ..io import atomic, colour
from ..model import profile
from ..model.material import SubEditMaterial
from ..usd import material_io, stage_io
from . import bake, ops, selection, stack

#: ACES2065-1 (AP0) to CIE XYZ (SMPTE ST 2065-1), applied to column vectors.
AP0_TO_XYZ = np.array([[0.9525523959, 0.0, 0.0000936786],
                       [0.3439664498, 0.7281660966, -0.0721325464],
                       [0.0, 0.0, 1.0088251844]])

#: Linear Rec.709 / sRGB primaries (D65) to CIE XYZ (IEC 61966-2-1), the fallback without ``aces_interchange``.
REC709_TO_XYZ = np.array([[0.4124564, 0.3575761, 0.1804375],
                          [0.2126729, 0.7151522, 0.0721750],
                          [0.0193339, 0.1191920, 0.9503041]])

#: OCIO role of the scene-referred interchange space (ACES2065-1) used to reach XYZ.
ACES_INTERCHANGE = "aces_interchange"

#: Photographs larger than this are refused before they are read: the propagation holds about
#: 2 KB per pixel at the default rank (a few ``(m, 64)`` float64 factors), 8 GB at this size.
MAX_PIXELS = 2048 * 2048

#: Nystrom rank of the propagation. The affinity lives in 5 dimensions (Lab and the pixel position),
#: not in the soft selection's hundreds of profile features, so fewer landmarks suffice: on a
#: 64 x 64 photo of four noisy colours with six assignments the shares are within 6e-5 (mean) and
#: 2e-3 (max) of the dense solve at rank 64 (8e-6 and 9e-4 at 128, 2e-4 and 1e-2 at 32), at a
#: quarter of rank 128's ``O(m k^2)`` cost.
DEFAULT_RANK = 64

#: Photo values within this of [0, 1] are rounding of the colour conversion, clamped silently.
CLAMP_TOLERANCE = 1e-5

#: A pixel whose shares sum to less than this is unlike every assignment (all its affinities
#: underflowed); it takes the profile of the assignment nearest in the affinity's metric.
MIN_SHARE = 1e-6


@dataclass(frozen=True)
class Assignment:
    """Photo pixel ``photo = (px, py)`` takes the range and shape of source texel ``source = (sx, sy)``
    (``x`` right, ``y`` down, as texels everywhere)."""

    photo: tuple[int, int]
    source: tuple[int, int]

    def __str__(self) -> str:
        return f"{self.photo[0]},{self.photo[1]}={self.source[0]},{self.source[1]}"


@dataclass
class Hallucination:
    """A hallucinated material and how it came about: ``shares`` ``(H, W, k)`` each assignment's share
    of every pixel; ``clamped`` albedo values the photo had outside [0, 1]; ``unlike`` pixels
    unlike every assignment (:data:`MIN_SHARE`); the affinity scales used; notes for the user."""

    material: SubEditMaterial
    shares: np.ndarray
    clamped: int
    unlike: int
    select_sigma: float
    spatial_sigma: float
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        """JSON-ready form (``subedit hallucinate --json``)."""
        return {"size": [self.material.width, self.material.height], "assignments": int(self.shares.shape[-1]),
                "clamped_albedo_values": self.clamped, "unlike_pixels": self.unlike,
                "select_sigma": self.select_sigma, "spatial_sigma": self.spatial_sigma,
                "range_mm": {"min": float(self.material.range.min()), "max": float(self.material.range.max())},
                "warnings": list(self.warnings)}


def _lab_from_xyz(xyz: np.ndarray, white: np.ndarray) -> np.ndarray:
    """CIE 1976 L*a*b* of XYZ ``(..., 3)`` relative to ``white`` (CIE 15: the cube root, linear near 0)."""
    delta = 6.0 / 29.0
    t = xyz / white
    f = np.where(t > delta**3, np.cbrt(np.maximum(t, delta**3)), t / (3.0 * delta**2) + 4.0 / 29.0)
    return np.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]), 200.0 * (f[..., 1] - f[..., 2])],
                    axis=-1)


def lab(rgb: np.ndarray, config: colour.ColourConfig | None = None) -> tuple[np.ndarray, list[str]]:
    """CIE Lab ``(..., 3)`` of linear ``scene_linear`` colours (module notes) and any warnings."""
    config = config if config is not None else colour.resolve_config()
    rgb = np.asarray(rgb, dtype=np.float64)
    notes = []
    if config.config.hasRole(ACES_INTERCHANGE):
        linear = config.role(colour.SCENE_LINEAR)
        aces = config.convert(np.concatenate([rgb.reshape(-1, 3), np.ones((1, 3))]), linear,
                              config.role(ACES_INTERCHANGE)).astype(np.float64)
        xyz = aces @ AP0_TO_XYZ.T
    else:
        notes.append(f"OCIO config {config.name} has no {ACES_INTERCHANGE} role: scene_linear taken as linear "
                     "Rec.709 for CIE Lab")
        xyz = np.concatenate([rgb.reshape(-1, 3), np.ones((1, 3))]) @ REC709_TO_XYZ.T
    return _lab_from_xyz(xyz[:-1], xyz[-1]).reshape(rgb.shape), notes


def _check_image(name: str, image: np.ndarray) -> np.ndarray:
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
        raise InputError(f"{name} must be an (H, W, 3) RGB image, not shape {image.shape}")
    if image.shape[0] * image.shape[1] > MAX_PIXELS:
        raise InputError(f"{name} is {image.shape[1]}x{image.shape[0]}: more than {MAX_PIXELS:,} pixels")
    if not np.all(np.isfinite(image)):
        raise InputError(f"{name} has {int(np.count_nonzero(~np.isfinite(image)))} non-finite values")
    return image


def check_assignments(assignments, photo_size: tuple[int, int], source: SubEditMaterial) -> list[Assignment]:
    """The assignments as :class:`Assignment`, each inside the photo (``(W, H)``) and the source; else InputError."""
    checked = []
    for a in assignments:
        a = a if isinstance(a, Assignment) else Assignment(tuple(a[0]), tuple(a[1]))
        (px, py), (sx, sy) = a.photo, a.source
        if not (0 <= px < photo_size[0] and 0 <= py < photo_size[1]):
            raise InputError(f"assignment {a}: photo pixel ({px}, {py}) is outside the {photo_size[0]}x"
                             f"{photo_size[1]} photograph")
        if not (0 <= sx < source.width and 0 <= sy < source.height):
            raise InputError(f"assignment {a}: source texel ({sx}, {sy}) is outside the {source.width}x"
                             f"{source.height} source material")
        checked.append(a)
    if not checked:
        raise InputError("hallucination needs at least one assignment of a source texel to a photo pixel")
    return checked


def assignment_shares(features: np.ndarray, width: int, height: int, assignments: list[Assignment],
                      select_sigma: float, spatial_sigma: float, rank: int = DEFAULT_RANK,
                      seed: int = 0) -> tuple[np.ndarray, int]:
    """Each assignment's share ``(m, k)`` of every pixel (module notes), and the count of pixels unlike all.

    ``features`` ``(m, F)`` embed the affinity's appearance distance, in point order ``i = y W + x``.
    """
    xy = selection.point_coordinates(width, height)
    index = np.array([a.photo[1] * width + a.photo[0] for a in assignments], np.int64)
    e = selection.propagate_values(features, xy, index, np.eye(len(assignments)), select_sigma, spatial_sigma,
                                   rank=rank, seed=seed)
    e = np.maximum(e, 0.0)
    total = e.sum(axis=1)
    unlike = total < MIN_SHARE
    if unlike.any():
        # nearest assignment in the affinity's own metric: the largest exponent of z_ij
        d2 = ((features[unlike, None, :] - features[None, index, :]) ** 2).sum(-1) / select_sigma
        d2 += ((xy[unlike, None, :] - xy[None, index, :]) ** 2).sum(-1) / spatial_sigma
        e[unlike] = np.eye(len(assignments))[np.argmin(d2, axis=1)]
        total[unlike] = 1.0
    return e / total[:, None], int(np.count_nonzero(unlike))


def hallucinate(photo: np.ndarray, source: SubEditMaterial, assignments, guide: np.ndarray | None = None,
                pixel_pitch: float | None = None, config: colour.ColourConfig | None = None,
                select_sigma: float | None = None, spatial_sigma: float | None = None,
                rank: int = DEFAULT_RANK, seed: int = 0) -> Hallucination:
    """A SubEdit material from ``photo`` ``(H, W, 3)`` (linear ``scene_linear``) and ``source``'s profiles.

    ``assignments`` are :class:`Assignment` (or ``((px, py), (sx, sy))`` pairs); ``guide`` an
    ``(H, W, 3)`` linear image whose Lab distances replace the photo's in the affinity;
    ``pixel_pitch`` the photo's mm per pixel (default: the source's). ``select_sigma`` (Lab units
    squared) defaults to :func:`subedit.edit.selection.default_select_sigma` of the Lab features,
    ``spatial_sigma`` (pixels^2) to :func:`subedit.edit.selection.default_spatial_sigma`. The result
    has the source's ``maxRadius``, ``segments``, shape knots, ``scale`` and ``ior``.
    """
    photo = _check_image("photo", photo)
    height, width = photo.shape[:2]
    if guide is not None:
        guide = _check_image("guide", guide)
        if guide.shape != photo.shape:
            raise InputError(f"guide is {guide.shape[1]}x{guide.shape[0]}, the photo {width}x{height}: "
                             "they must be the same size")
    pitch = float(source.pixel_pitch if pixel_pitch is None else pixel_pitch)
    if not (np.isfinite(pitch) and pitch > 0):
        raise InputError(f"pixel pitch must be a positive number of mm, got {pitch:g}")
    assignments = check_assignments(assignments, (width, height), source)

    features, notes = lab(photo if guide is None else guide, config)
    features = features.reshape(-1, 3)
    select_sigma = selection.default_select_sigma(features) if select_sigma is None else float(select_sigma)
    spatial_sigma = (selection.default_spatial_sigma(width, height) if spatial_sigma is None
                     else float(spatial_sigma))
    shares, unlike = assignment_shares(features, width, height, assignments, select_sigma, spatial_sigma,
                                       rank, seed)
    if unlike:
        notes.append(f"{unlike} pixels are unlike every assignment's colour; they took the nearest assignment's "
                     "profile (assign a pixel of their colour to control them)")

    sx = np.array([a.source[0] for a in assignments])
    sy = np.array([a.source[1] for a in assignments])
    log_range = np.log(source.range[sy, sx].astype(np.float64))            # (k, 3)
    shapes = source.shape[sy, sx].astype(np.float64).reshape(len(assignments), -1)  # (k, 3 (m + 1))
    rng = np.exp(shares @ log_range).reshape(height, width, 3)
    floor = ops.MIN_RANGE_PITCH_FRACTION * pitch
    if np.any(rng < floor):
        notes.append(f"{int(np.count_nonzero(rng < floor))} range values below {floor:.3g} mm (1/100 of a photo "
                     "pixel) were raised to it")
        rng = np.maximum(rng, floor)
    # A convex combination of positive, non-increasing shapes is one too: only the normalisation
    # under log-linear interpolation has to be redone (docs/design.md section 3.3), not ops.finish.
    shape = (shares @ shapes).reshape(height, width, 3, source.shape_segments + 1)
    shape /= normalisers(shape)[..., None]

    # Values off [0, 1] by colour conversion rounding alone (an 8-bit white is 1 +- a few ulps
    # after OCIO) are clamped without a word; farther ones are reported.
    outside = (photo < -CLAMP_TOLERANCE) | (photo > 1.0 + CLAMP_TOLERANCE)
    clamped = int(np.count_nonzero(outside))
    if clamped:
        notes.append(f"{clamped} photo values outside [0, 1] were clamped to be an albedo "
                     f"(the photo spans {photo.min():.4g} .. {photo.max():.4g})")
    material = SubEditMaterial(albedo=np.clip(photo, 0.0, 1.0), range=rng, shape=shape,
                               max_radius=source.max_radius, pixel_pitch=pitch, scale=source.scale, ior=source.ior,
                               segments=source.segments)
    return Hallucination(material, shares.reshape(height, width, -1), clamped, unlike, select_sigma, spatial_sigma,
                         notes)


def normalisers(shape: np.ndarray) -> np.ndarray:
    """:func:`subedit.model.profile.shape_integral` of ``(H, W, 3, n + 1)`` shapes, by row bands on threads
    (numpy releases the GIL in its loops; each shape's integral depends on that shape alone)."""
    bands = np.array_split(np.arange(shape.shape[0]), cores.threads())
    with ThreadPoolExecutor(max_workers=len(bands)) as pool:
        parts = pool.map(lambda rows: profile.shape_integral(shape[rows[0]:rows[-1] + 1]), [b for b in bands if len(b)])
        return np.concatenate(list(parts))


# --------------------------------------------------------------------------- files


def read_source(path: str | os.PathLike) -> tuple[str, SubEditMaterial, list[Path]]:
    """The source material of a layer: its default prim, else its only SubEdit material, with its edit
    stack applied (the profiles as it renders). Returns the prim path, the material and its texture files."""
    stage = stage_io.open_stage(path)
    prim = stage.GetDefaultPrim()
    if not (prim and material_io.has_material_api(prim)):
        found = material_io.material_prims(stage)
        if len(found) != 1:
            raise InputError(f"{path}: {'no' if not found else len(found)} SubEdit materials and no SubEdit "
                             "default prim: the source must name one")
        prim = found[0]
    material = material_io.read_material(prim)
    op_prims = stack.active_ops(prim)
    if op_prims:
        material = bake.evaluate_stack(material, op_prims)
    files = [material_io.resolved_asset(prim, name) for name in material_io.TEXTURES]
    return str(prim.GetPath()), material, files


def check_output(layer: str | os.PathLike, name: str, inputs: list) -> list[Path]:
    """The files writing material ``name`` at ``layer`` creates or may replace
    (:func:`subedit.usd.material_io.write_material`: the layer, and its content-addressed textures, whose
    older versions it deletes), after checking that none of them is one of ``inputs`` (never overwrite
    or delete an input). Returns the layer and the textures' globs."""
    layer = Path(layer)
    textures = [layer.parent / "textures" / atomic.content_glob(f"{layer.name}.{name}_{kind}.exr")
                for kind in ("albedo", "range", "shape")]
    taken = {Path(p).resolve() for p in inputs if p is not None}
    for out in taken:
        if out == layer.resolve() or any(out.parent == t.parent.resolve() and fnmatch.fnmatchcase(out.name, t.name)
                                         for t in textures):
            raise InputError(f"{out}: is an input of this hallucination; write the result elsewhere or under "
                             "another --material-name")
    return [layer, *textures]
