"""EXR texture I/O through OpenImageIO: the albedo, range and shape textures of docs/design.md section 6.

Writes are atomic (a temporary file beside the target, renamed into place), and channels are
always looked up by name on read, since EXR stores them in its own order.
"""

from __future__ import annotations

import os
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from ..errors import InputError
from ..model.material import CHANNELS
from . import atomic, limits

#: EXR header attributes that repeat the material's scalars inside the shape texture: the fit's segments
#: ``n``, the shape's own segments ``m`` (written only where ``m != n``: the texture then holds ``m + 1``
#: knots; docs/design.md section 6.3) and ``rs``.
SEGMENTS_ATTR = "subedit:segments"
SHAPE_SEGMENTS_ATTR = "subedit:shapeSegments"
MAX_RADIUS_ATTR = "subedit:maxRadius"

#: EXR compression of the textures: zip (lossless) for the few-channel ones, where it is cheap.
COMPRESSION = "zip"
#: The shape texture's: none. Its ``3 (n + 1)`` float channels are mostly mantissa noise, which zip
#: shrinks by under a fifth at eight times the write time (docs/design.md section 6.3), and it is
#: the largest file every fit, bake, export and hallucination writes.
SHAPE_COMPRESSION = "none"

_SHAPE_CHANNEL = re.compile(r"^s(\d+)\.([RGB])$")


#: :func:`one_thread_per_image`'s state, under its lock: how many blocks hold it, and OpenImageIO's process-wide
#: thread attributes as they were before the first.
_DECODING_LOCK = threading.Lock()
_DECODING = {"depth": 0, "saved": None}


@contextmanager
def one_thread_per_image() -> Iterator[None]:
    """Decode each image on the thread that reads it, while the block runs (for readers with a pool of their own).

    OpenImageIO splits one EXR's decoding over its thread pool and OpenEXR's. For the small images of
    a capture (a 110x110 image is seven zip blocks) the hand-offs cost more than they save, and a pool
    of readers on top oversubscribes the cores: one thread per image, the pool giving the parallelism,
    decoded a capture 10-15 % faster on 2 cores (docs/benchmarks.md, "One thread per image, the noise
    passes on the device, no adjoints"). The attributes are process-wide, so they are restored when
    the last holder leaves.
    """
    with _DECODING_LOCK:
        if _DECODING["depth"] == 0:
            _DECODING["saved"] = (oiio.get_int_attribute("threads"), oiio.get_int_attribute("exr_threads"))
            oiio.attribute("threads", 1)        # 1: OpenImageIO's own work on the calling thread
            oiio.attribute("exr_threads", -1)   # -1: no OpenEXR worker threads
        _DECODING["depth"] += 1
    try:
        yield
    finally:
        with _DECODING_LOCK:
            _DECODING["depth"] -= 1
            if _DECODING["depth"] == 0:
                threads, exr_threads = _DECODING["saved"]
                oiio.attribute("threads", threads)
                oiio.attribute("exr_threads", exr_threads)


def shape_channel_names(segments: int) -> list[str]:
    """Channel names ``s00.R, s00.G, s00.B, s01.R, ...`` of a shape texture, knot index zero-padded."""
    width = max(2, len(str(segments)))
    return [f"s{k:0{width}d}.{c}" for k in range(segments + 1) for c in CHANNELS]


def write_exr(path: str | os.PathLike, pixels: np.ndarray, channel_names: list[str], half: bool = False,
              attributes: dict | None = None, compression: str = COMPRESSION) -> Path:
    """Write ``pixels`` ``(H, W, C)`` as an EXR (lossless ``compression``), atomically; return the path."""
    path = Path(path)
    pixels = np.ascontiguousarray(pixels, dtype=np.float32)
    if pixels.ndim != 3 or pixels.shape[2] != len(channel_names):
        raise ValueError(f"{path}: {pixels.shape} pixels for {len(channel_names)} channel names")
    height, width, nchannels = pixels.shape
    spec = oiio.ImageSpec(width, height, nchannels, oiio.HALF if half else oiio.FLOAT)
    spec.channelnames = tuple(channel_names)
    spec.attribute("compression", compression)
    # No DateTime header (OpenImageIO adds the time of writing otherwise): the same texels give the same
    # bytes, so a content-addressed texture keeps its name when a run is repeated (docs/design.md section 6.3).
    spec.attribute("DateTime", "")
    for key, value in (attributes or {}).items():
        spec.attribute(key, value)
    return write_image(path, spec, pixels, "EXR")


def write_image(path: str | os.PathLike, spec: oiio.ImageSpec, pixels: np.ndarray, what: str = "image") -> Path:
    """Write ``pixels`` with ``spec`` to a temporary sibling of ``path``, then rename it into place;
    failures raise :class:`InputError` naming ``path`` and leave nothing behind."""
    path = Path(path)
    with atomic.replace_file(path, what) as tmp:
        write_image_file(tmp, spec, pixels, what, shown=path)
    return path


def write_image_file(path: Path, spec: oiio.ImageSpec, pixels: np.ndarray, what: str = "image",
                     shown: Path | None = None) -> Path:
    """Write ``pixels`` with ``spec`` to ``path`` itself (a staged file), checking open, write and close.

    OpenImageIO reports a full disk only through ``close`` (or not at all), so the result of every
    step is checked, and the file is then read back as far as its header (a truncated file fails).
    Errors name ``shown`` (the published path) when given.
    """
    shown = shown or path
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise InputError(f"{shown}: cannot write {what} ({oiio.geterror()})")
    try:
        ok = out.open(str(path), spec) and out.write_image(pixels)
        error = out.geterror() or oiio.geterror()
    finally:
        closed = out.close()
    if not ok or not closed:
        error = error or out.geterror() or oiio.geterror() or "close failed: is the disk full?"
        raise InputError(f"{shown}: cannot write {what} ({error})")
    atomic.check_written(path, what, shown=shown)
    check = oiio.ImageInput.open(str(path))
    if check is None:
        raise InputError(f"{shown}: cannot write {what} (the written file does not read back: "
                         f"{oiio.geterror()}; is the disk full?)")
    check.close()
    return path


def read_exr(path: str | os.PathLike, max_texels: int | None = None) -> tuple[np.ndarray, list[str], oiio.ImageSpec]:
    """Read an image as float32 ``(H, W, C)`` with its channel names and spec; errors name the file.
    With ``max_texels``, a larger image is refused before anything is allocated."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: texture file not found")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: cannot read image ({oiio.geterror()})")
    try:
        spec = inp.spec()
        if max_texels is not None and spec.width * spec.height > max_texels:
            raise InputError(f"{path}: image of {spec.width}x{spec.height} is larger than the {max_texels} "
                             "texels read")
        limits.check_allocation(4.0 * spec.width * spec.height * spec.nchannels, f"{path}: reading the image")
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        if pixels is None:
            raise InputError(f"{path}: cannot read pixels ({inp.geterror()})")
    finally:
        inp.close()
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    return pixels, list(spec.channelnames), spec


def channel_indices(path: Path, names: list[str], wanted: list[str]) -> list[int]:
    """Where each of the ``wanted`` channel names is among ``names``; :class:`InputError` names those missing."""
    index = {name: i for i, name in enumerate(names)}
    missing = [name for name in wanted if name not in index]
    if missing:
        raise InputError(f"{path}: missing channel(s) {', '.join(missing[:6])}"
                         f"{' ...' if len(missing) > 6 else ''} (has {', '.join(names[:6])}"
                         f"{' ...' if len(names) > 6 else ''})")
    return [index[name] for name in wanted]


def _take_channels(pixels: np.ndarray, indices: list[int], copy: bool = True) -> np.ndarray:
    """``pixels[..., indices]``, a new array unless ``copy=False`` allows a view. Indices evenly spaced, as
    EXR's sorted channel order makes them (``B, G, R``; a shape's ``sNN.R`` every third channel), are a
    strided slice copied at memory speed, or with ``copy=False`` returned as that view; others a gather,
    several times slower on the last axis."""
    steps = set(np.diff(indices).tolist())
    if len(indices) > 1 and len(steps) == 1 and 0 not in steps:
        step = steps.pop()
        stop = indices[-1] + step
        view = pixels[..., indices[0]:stop if stop >= 0 else None:step]
        return view.copy() if copy else view
    return pixels[..., indices]


def select_channels(path: Path, pixels: np.ndarray, names: list[str], wanted: list[str]) -> np.ndarray:
    """Columns of ``pixels`` for the ``wanted`` channel names, in that order (a new array)."""
    return _take_channels(pixels, channel_indices(path, names, wanted))


def channel_view(path: Path, pixels: np.ndarray, names: list[str], wanted: list[str]) -> np.ndarray:
    """:func:`select_channels` without its copy where the channels are evenly spaced: a view of ``pixels``
    (all of it when they are ``wanted`` in the file's order), for a reader that copies them on anyway."""
    return _take_channels(pixels, channel_indices(path, names, wanted), copy=False)


def write_rgb(path: str | os.PathLike, rgb: np.ndarray, half: bool = False) -> Path:
    """Write an ``(H, W, 3)`` texture with channels R, G, B."""
    return write_exr(path, rgb, list(CHANNELS), half=half)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read the R, G, B channels of a texture as ``(H, W, 3)`` float32."""
    pixels, names, _ = read_exr(path)
    return select_channels(Path(path), pixels, names, list(CHANNELS))


def write_shape(path: str | os.PathLike, shape: np.ndarray, max_radius: float, half: bool = False,
                segments: int | None = None) -> Path:
    """Write an ``(H, W, 3, m + 1)`` shape texture as ``3 (m + 1)`` named channels, knot-major.

    ``segments`` is the fit's ``n`` (default ``m``); where it differs from ``m`` the header records both.
    """
    shape = np.asarray(shape, dtype=np.float32)
    h, w, _, knots = shape.shape
    segments = knots - 1 if segments is None else int(segments)
    pixels = shape.transpose(0, 1, 3, 2).reshape(h, w, 3 * knots)
    attributes = {SEGMENTS_ATTR: segments, MAX_RADIUS_ATTR: float(max_radius)}
    if segments != knots - 1:
        attributes[SHAPE_SEGMENTS_ATTR] = knots - 1
    return write_exr(path, pixels, shape_channel_names(knots - 1), half=half, attributes=attributes,
                     compression=SHAPE_COMPRESSION)


def shape_segments(names: list[str]) -> int | None:
    """Segments implied by a shape texture's channel names, or None if they are not ``sNN.C`` names."""
    knots = {int(m.group(1)) for m in map(_SHAPE_CHANNEL.match, names) if m}
    return max(knots) if knots else None


def header_shape_segments(spec: oiio.ImageSpec) -> int | None:
    """The shape segments ``m`` a shape texture's header records (``subedit:shapeSegments``, else
    ``subedit:segments``), or None."""
    for name in (SHAPE_SEGMENTS_ATTR, SEGMENTS_ATTR):
        value = spec.getattribute(name)
        if value is not None:
            return int(value)
    return None


def read_shape(path: str | os.PathLike, segments: int | None = None) -> np.ndarray:
    """Read a shape texture as ``(H, W, 3, m + 1)``; ``segments`` (the shape's ``m``) defaults to the file's
    header, else its channel names."""
    path = Path(path)
    pixels, names, spec = read_exr(path)
    if segments is None:
        segments = header_shape_segments(spec)
        segments = segments if segments is not None else shape_segments(names)
        if segments is None:
            raise InputError(f"{path}: not a shape texture (no sNN.R/G/B channels)")
    wanted = shape_channel_names(segments)
    if len(names) != len(wanted):
        raise InputError(f"{path}: {len(names)} channels, but a shape of {segments} segments needs {len(wanted)}")
    indices = channel_indices(path, names, wanted)
    # Straight into the (H, W, 3, m + 1) layout, a colour channel at a time: its knots are evenly
    # spaced among the file's channels, so each is one strided copy (two copies and a gather before).
    shape = np.empty((spec.height, spec.width, 3, segments + 1), np.float32)
    for c in range(3):
        shape[:, :, c] = _take_channels(pixels, indices[c::3])
    return shape
