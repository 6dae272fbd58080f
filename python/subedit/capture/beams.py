"""Beam layouts of a capture: named patterns, and images whose beams are more than ``2 rs`` apart.

Beams in one image must be farther apart than ``2 rs`` so that each beam's window of radius
``rs`` is that beam's slice of ``Rd`` alone (docs/design.md section 6); :func:`plan_images` groups any
set of beam pixels into as few such images as the lattice allows.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..model.stencil import check_scale, within_distance
from ..model.values import is_int

#: Beam pattern that :func:`~subedit.capture.synthesis.generate_capture` uses by default.
DEFAULT_BEAMS = "all"


def as_beams(beams: np.ndarray | Iterable, where: str = "beams") -> np.ndarray:
    """Beam pixels as int32 ``(N, 2)`` ``(x, y)``; anything else is an :class:`InputError` naming ``where``."""
    try:
        array = np.asarray(beams)
    except ValueError as exc:
        raise InputError(f"{where}: beams must be a list of [x, y] pixel pairs ({exc})") from exc
    if array.size == 0:
        return np.zeros((0, 2), dtype=np.int32)
    if array.ndim != 2 or array.shape[1] != 2 or array.dtype.kind not in "iu":
        raise InputError(f"{where}: beams must be [x, y] pairs of integer pixel coordinates "
                         f"(got shape {array.shape}, dtype {array.dtype})")
    return np.ascontiguousarray(array, dtype=np.int32)


def _centred_axis(size: int, stride: int) -> np.ndarray:
    """Every ``stride``-th pixel of an axis, offset so the pattern's span is centred on the axis."""
    count = (size - 1) // stride + 1
    start = ((size - 1) - stride * (count - 1)) // 2
    return start + stride * np.arange(count)


def beam_pattern(width: int, height: int, spec: str = DEFAULT_BEAMS) -> np.ndarray:
    """Beam pixels ``(N, 2)`` of a named pattern, row-major: ``all``, ``center`` or ``stride:S``.

    ``center`` is pixel ``(W // 2, H // 2)``; ``stride:S`` takes every S-th pixel in x and y,
    shifted so the pattern's span sits in the middle of the sample (margins differ by at most 1).
    """
    check_size(width, height)
    if spec == "all":
        xs, ys = np.arange(width), np.arange(height)
    elif spec == "center":
        xs, ys = np.array([width // 2]), np.array([height // 2])
    elif isinstance(spec, str) and spec.startswith("stride:") and spec[7:].isdigit() and int(spec[7:]) > 0:
        stride = int(spec[7:])
        xs, ys = _centred_axis(width, stride), _centred_axis(height, stride)
    else:
        raise InputError(f"beam pattern {spec!r}: expected 'all', 'center' or 'stride:S' with S a positive integer")
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.int32)


def check_size(width: int, height: int) -> None:
    """Width and height must be positive ints (argument error)."""
    for name, value in (("width", width), ("height", height)):
        if not is_int(value) or value <= 0:
            raise InputError(f"{name} must be a positive integer number of pixels, not {value!r}")


def image_spacing(max_radius_mm: float, pixel_pitch_mm: float) -> int:
    """The smallest integer pixel distance ``s`` with ``s h > 2 rs``: the lattice spacing of beams in one image."""
    check_scale(max_radius_mm, pixel_pitch_mm)
    s = max(1, int(math.floor(2.0 * max_radius_mm / pixel_pitch_mm)))
    while within_distance(s * s, 2.0 * max_radius_mm, pixel_pitch_mm):
        s += 1
    while s > 1 and not within_distance((s - 1) ** 2, 2.0 * max_radius_mm, pixel_pitch_mm):
        s -= 1
    return s


def conflicting_pairs(beams: np.ndarray, max_radius_mm: float, pixel_pitch_mm: float) -> np.ndarray:
    """Index pairs ``(P, 2)`` (sorted) of beams at most ``2 rs`` apart, which may not share an image."""
    beams = as_beams(beams)
    if len(beams) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    # The tree finds candidates with a slightly larger radius; the exact integer test decides.
    limit_px = 2.0 * max_radius_mm / pixel_pitch_mm * (1.0 + 1e-6)
    pairs = cKDTree(beams).query_pairs(limit_px, output_type="ndarray").astype(np.int64)
    delta = beams[pairs[:, 0]].astype(np.int64) - beams[pairs[:, 1]]
    pairs = pairs[within_distance((delta * delta).sum(axis=1), 2.0 * max_radius_mm, pixel_pitch_mm)]
    pairs.sort(axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def _repeat_rank(beams: np.ndarray) -> np.ndarray:
    """For each beam, how many earlier beams sit on the same pixel (0 for the first occurrence)."""
    _, inverse = np.unique(beams, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    sorted_group = inverse[order]
    starts = np.flatnonzero(np.r_[True, sorted_group[1:] != sorted_group[:-1]])
    group_start = np.repeat(starts, np.diff(np.r_[starts, len(beams)]))
    rank = np.empty(len(beams), dtype=np.int64)
    rank[order] = np.arange(len(beams)) - group_start
    return rank


def plan_images(beams: np.ndarray, max_radius_mm: float, pixel_pitch_mm: float) -> list[np.ndarray]:
    """Group beams ``(N, 2)`` into images whose beams are pairwise more than ``2 rs`` apart.

    Beams are taken on the coarsest lattice they lie on (step ``g`` per axis: the gcd of their
    offsets from the lowest beam), and share an image when their lattice coordinates agree
    modulo ``ceil(s / g)``, ``s`` the :func:`image_spacing`; for every pixel that is ``s * s``
    images. A pixel listed several times goes into as many different images (repeats).
    Images come in class order (repeat, then y class, then x class), beams row-major in each.
    """
    beams = as_beams(beams)
    if len(beams) == 0:
        return []
    s = image_spacing(max_radius_mm, pixel_pitch_mm)
    rel = beams.astype(np.int64) - beams.min(axis=0)
    step = np.maximum(np.gcd.reduce(rel, axis=0), 1)
    period = -(-s // step)  # lattice steps per image spacing, per axis
    cls = (rel // step) % period
    rank = _repeat_rank(beams)
    order = np.lexsort((beams[:, 0], beams[:, 1], cls[:, 0], cls[:, 1], rank))
    key = np.stack([rank, cls[:, 1], cls[:, 0]], axis=1)[order]
    cuts = np.flatnonzero(np.any(key[1:] != key[:-1], axis=1)) + 1
    images = [beams[idx] for idx in np.split(order, cuts)]
    for image in images:
        if len(conflicting_pairs(image, max_radius_mm, pixel_pitch_mm)):
            raise AssertionError("plan_images produced an image that breaks the 2 rs rule")
    return images


def first_failing_image(images: list[np.ndarray], width: int, height: int, max_radius_mm: float,
                        pixel_pitch_mm: float) -> int | None:
    """Index of the first image whose beams :func:`check_beams` refuses, or None: every image in one pass.

    The beams of all images go into one k-d tree, image ``j`` at height ``j g`` on a third axis with
    ``g`` beyond the search radius, so the tree pairs only beams of one image: the same candidate
    pairs and the same exact integer test as :func:`conflicting_pairs` image by image, instead of a
    tree per image (a dense capture lists thousands of images of a few beams each).
    """
    if not images:
        return None
    sizes = np.array([len(b) for b in images], dtype=np.int64)
    beams = np.concatenate(images).astype(np.int64)
    image = np.repeat(np.arange(len(images), dtype=np.int64), sizes)
    off = (beams[:, 0] < 0) | (beams[:, 0] >= width) | (beams[:, 1] < 0) | (beams[:, 1] >= height)
    failing = image[off]
    if len(beams) > len(images):  # some image has two beams or more
        limit_px = 2.0 * max_radius_mm / pixel_pitch_mm * (1.0 + 1e-6)
        points = np.column_stack([beams, image]).astype(np.float64)
        points[:, 2] *= math.floor(limit_px) + 2.0
        pairs = cKDTree(points).query_pairs(limit_px, output_type="ndarray").astype(np.int64)
        delta = beams[pairs[:, 0]] - beams[pairs[:, 1]]
        close = within_distance((delta * delta).sum(axis=1), 2.0 * max_radius_mm, pixel_pitch_mm)
        failing = np.concatenate([failing, image[pairs[close, 0]]])
    return int(failing.min()) if len(failing) else None


def check_beams(beams: np.ndarray, width: int, height: int, max_radius_mm: float, pixel_pitch_mm: float,
                where: str) -> None:
    """Beams must lie on the sample and be pairwise more than ``2 rs`` apart; errors start with ``where``."""
    off = (beams[:, 0] < 0) | (beams[:, 0] >= width) | (beams[:, 1] < 0) | (beams[:, 1] >= height)
    if off.any():
        x, y = beams[np.argmax(off)]
        raise InputError(f"{where}: beam ({x}, {y}) is off the {width} x {height} sample")
    pairs = conflicting_pairs(beams, max_radius_mm, pixel_pitch_mm)
    if len(pairs):
        a, b = beams[pairs[0, 0]], beams[pairs[0, 1]]
        dist = math.hypot(*(a.astype(float) - b)) * pixel_pitch_mm
        raise InputError(f"{where}: beams ({a[0]}, {a[1]}) and ({b[0]}, {b[1]}) are {dist:.4g} mm apart, "
                         f"not more than 2 max_radius_mm = {2 * max_radius_mm:.4g} mm")

