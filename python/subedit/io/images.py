"""Rendered frames on disk: linear EXRs for compositing, display-referred PNG/JPEG previews.

A frame from ``subedit render`` is scene-referred linear, in the ``scene_linear`` of the OCIO
config in use (:func:`subedit.io.colour.resolve_config`: the stage's, ``$OCIO`` or the built-in
studio config, whose ``scene_linear`` is taken as ``lin_rec709_scene``), the colour space of the
albedo textures. EXRs keep it as it is, tagged with that colour space (and, for
``lin_rec709_scene``, the Rec.709 chromaticities), with the render's camera, frame and stage as
header attributes. PNG and JPEG previews go through the config's default display and view (or
the ones asked for) and are quantised to 8 bits.

With OCIO 2.6 the built-in ``studio-config-latest`` is ``studio-config-v5.0.0_aces-v2.1_ocio-v2.6``;
its default display is ``sRGB - Display`` and that display's default view is
``ACES 2.0 - SDR 100 nits (Rec.709)`` (the ACES 2 tone scale). ``Un-tone-mapped`` on the same display
is the plain sRGB encoding (linear 0.18 gives 0.4614) and ``Raw`` passes values through.

Every write goes to a temporary file beside the target and is renamed into place, so a reader
never sees a half-written frame and a failed write leaves no debris.
"""

from __future__ import annotations

import math
import numbers
import os
from fractions import Fraction
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from ..errors import InputError, OptionError
from . import atomic, colour, textures

#: Colour space of rendered pixels under the built-in config: linear Rec.709 primaries, D65,
#: scene-referred. Another config's renders are in its ``scene_linear`` (:func:`render_color_space`).
RENDER_COLOR_SPACE = colour.BUILTIN_ROLE_OVERRIDES[colour.SCENE_LINEAR]
#: EXR ``chromaticities`` of Rec.709 / sRGB: red, green, blue and white (D65) as CIE xy.
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)

#: Header attributes of a render EXR naming its colour space as the config names it, and the config.
COLOR_SPACE_ATTR = "ocio:colorSpace"
COLOR_CONFIG_ATTR = "ocio:config"

EXR_SUFFIXES = (".exr",)
DISPLAY_SUFFIXES = (".png", ".jpg", ".jpeg")

#: OpenEXR's compressions, by OpenImageIO's names. zip (zlib, 16 rows a block) and zips (one row) take a zlib
#: level 1-9 (``zip:1``: faster, a few percent larger; OpenEXR's default is 4), dwaa and dwab a quality
#: (``dwaa:45``, OpenEXR's default). The lossy ones: pxr24 (float32 kept to 24 bits), b44 and b44a (they
#: compress half channels only: with ``--half``), dwaa and dwab (DCT).
EXR_COMPRESSIONS = ("none", "rle", "zips", "zip", "piz", "pxr24", "b44", "b44a", "dwaa", "dwab")
#: A render's EXRs unless asked otherwise: lossless, and OpenEXR's most common choice for renders.
RENDER_COMPRESSION = "zip"

#: Metadata keys that are EXR standard attributes of type rational: a float passed for one is
#: written as a fraction under OIIO's name for it, so OpenEXR's typed accessors can read it.
_RATIONAL_ATTRIBUTES = {"framesPerSecond": "FramesPerSecond"}
_INT32 = (-(2**31), 2**31 - 1)


def exr_compression(text: str) -> str:
    """``text`` as the EXR compression OpenImageIO is to write (:data:`EXR_COMPRESSIONS`, ``zip:LEVEL``,
    ``dwaa:QUALITY``), normalised; :class:`OptionError` if it is none (OpenImageIO would write zip instead)."""
    name, sep, level = str(text).strip().lower().partition(":")
    if name not in EXR_COMPRESSIONS:
        raise OptionError("compression", text, f"not an EXR compression (one of {', '.join(EXR_COMPRESSIONS)})")
    if not sep:
        return name
    if name in ("zip", "zips"):
        if not (level.isdigit() and 1 <= int(level) <= 9):
            raise OptionError("compression", text, "a zip level is a whole number from 1 to 9")
        return f"{name}:{int(level)}"
    if name in ("dwaa", "dwab"):
        try:
            quality = float(level)
        except ValueError:
            quality = math.nan
        if not (math.isfinite(quality) and quality > 0):
            raise OptionError("compression", text, "a DWA quality is a positive number (OpenEXR's default: 45)")
        return f"{name}:{quality:g}"
    raise OptionError("compression", text, f"{name} takes no level")


# --- OCIO display transforms ---------------------------------------------------------------------

def _config(config: colour.ColourConfig | None) -> colour.ColourConfig:
    return config if config is not None else colour.resolve_config()


def render_color_space(config: colour.ColourConfig | None = None) -> str:
    """Colour space of rendered pixels in ``config`` (default: the one in use): its ``scene_linear``."""
    return _config(config).role(colour.SCENE_LINEAR)


def displays_and_views(config: colour.ColourConfig | None = None) -> dict[str, list[str]]:
    """The config's displays, each with its views, in the config's order (for ``--help`` text)."""
    return _config(config).displays_and_views()


def default_display_view(config: colour.ColourConfig | None = None) -> tuple[str, str]:
    """The config's default display and that display's default view."""
    return _config(config).default_display_view()


def resolve_display_view(display: str | None = None, view: str | None = None,
                         config: colour.ColourConfig | None = None) -> tuple[str, str]:
    """Fill in defaults and check names; an unknown display or view raises :class:`InputError`."""
    config = _config(config)
    choices = config.displays_and_views()
    if display is None:
        display = config.default_display_view()[0]
    if display not in choices:
        raise InputError(f"unknown display {display!r} (choose from: {', '.join(choices)}; "
                         f"OCIO config {config.name})")
    if view is None:
        view = config.config.getDefaultView(display)
    if view not in choices[display]:
        raise InputError(f"display {display!r} has no view {view!r} (choose from: {', '.join(choices[display])})")
    return display, view


def display_image(rgb: np.ndarray, display: str | None = None, view: str | None = None,
                  source: str | None = None, config: colour.ColourConfig | None = None) -> np.ndarray:
    """Apply the OCIO display/view transform to ``rgb`` ``(..., 3)`` in colour space ``source``
    (default: the config's ``scene_linear``); return a new float32 array."""
    config = _config(config)
    display, view = resolve_display_view(display, view, config)
    processor = config.display_processor(source or render_color_space(config), display, view)
    # applyRGB works in place on a packed buffer: take a contiguous float32 copy of the input.
    pixels = np.array(rgb, dtype=np.float32, order="C", copy=True)
    if pixels.ndim == 0 or pixels.shape[-1] != 3:
        raise ValueError(f"display_image needs (..., 3) RGB pixels, got shape {pixels.shape}")
    if pixels.size:  # OCIO rejects an empty image
        processor.applyRGB(pixels)
    return pixels


def _display_interop_id(display: str, view: str, config: colour.ColourConfig | None = None) -> str | None:
    """Colour Interop ID of the colour space a display/view produces, or None (e.g. ``Raw``)."""
    config = _config(config).config
    name = config.getDisplayViewColorSpaceName(display, view)
    if name == "<USE_DISPLAY_NAME>":  # OCIO's placeholder: the display colour space shares the display's name
        name = display
    space = config.getColorSpace(name)
    interop = space.getInteropID() if space is not None else ""
    return interop if interop and interop != "data" else None


def quantize8(pixels: np.ndarray) -> np.ndarray:
    """Display values to uint8: NaN to 0, clamped to [0, 1], rounded to the nearest code value."""
    pixels = np.nan_to_num(np.asarray(pixels, dtype=np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    return np.rint(np.clip(pixels, 0.0, 1.0) * 255.0).astype(np.uint8)


# --- writing -------------------------------------------------------------------------------------

def _check_rgb(path: Path, rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError(f"{path}: need (H, W, 3) RGB pixels, got shape {rgb.shape}")
    return rgb


def _set_attribute(spec: oiio.ImageSpec, key: str, value, text_only: bool = False) -> None:
    """One metadata entry as a typed header attribute (str, int, float or a 4 x 4 matrix)."""
    if isinstance(value, str):
        spec.attribute(key, value)
    elif isinstance(value, numbers.Integral):  # bool included: EXR has no boolean attribute
        if not _INT32[0] <= int(value) <= _INT32[1]:
            raise ValueError(f"metadata {key!r}: integer {value} does not fit a 32-bit attribute")
        spec.attribute(key, str(int(value)) if text_only else int(value))
    elif isinstance(value, numbers.Real):
        if text_only:
            spec.attribute(key, repr(float(value)))
        elif key in _RATIONAL_ATTRIBUTES:
            # 24000/1001 and 23.976 both come back as themselves at a denominator of at most 1001.
            rational = Fraction(float(value)).limit_denominator(1001)
            spec.attribute(_RATIONAL_ATTRIBUTES[key], oiio.TypeRational, (rational.numerator, rational.denominator))
        else:
            # EXR attributes are 32-bit floats (OIIO drops double attributes from EXR headers).
            spec.attribute(key, float(value))
    else:
        try:
            matrix = np.asarray(value, dtype=np.float64)  # numpy arrays, nested lists, Gf.Matrix4d
        except (TypeError, ValueError):
            matrix = None
        if matrix is None or matrix.shape != (4, 4):
            raise TypeError(f"metadata {key!r}: unsupported value {type(value).__name__} "
                            "(use str, int, float or a 4x4 matrix)")
        if not text_only:
            # Row-major as given: Imath (EXR) and Gf (USD) share the row-vector convention p' = p M.
            spec.attribute(key, oiio.TypeMatrix44, tuple(float(x) for x in matrix.ravel()))


def write_render_exr(path: str | os.PathLike, rgb: np.ndarray, metadata: dict | None = None,
                     half: bool = False, config: colour.ColourConfig | None = None, staged: Path | None = None,
                     compression: str = RENDER_COMPRESSION) -> Path:
    """Write linear ``rgb`` ``(H, W, 3)`` as an R, G, B EXR tagged with the config's ``scene_linear``, atomically.

    ``compression``: one :func:`exr_compression` accepts.

    The Rec.709 chromaticities are written only for ``lin_rec709_scene`` (another config's linear
    space may have other primaries; its name is the tag).
    ``metadata`` maps attribute names to str, int, float or 4 x 4 matrix values (``worldToCamera``
    and ``worldToNDC`` are EXR's standard camera attributes; a float ``framesPerSecond`` is
    written as EXR's standard rational). Entries override the defaults set here.
    """
    path = Path(path)
    rgb = _check_rgb(path, rgb)
    pixels = np.ascontiguousarray(rgb, dtype=np.float32)
    height, width, _ = pixels.shape
    spec = oiio.ImageSpec(width, height, 3, oiio.HALF if half else oiio.FLOAT)
    spec.channelnames = ("R", "G", "B")
    spec.attribute("compression", exr_compression(compression))
    # OIIO also writes this as the EXR ``colorInteropID`` attribute; chromaticities serve readers
    # that predate colour interop IDs.
    config = _config(config)
    space = render_color_space(config)
    # OIIO keeps oiio:ColorSpace only for Colour Interop IDs (as EXR's colorInteropID), so the
    # config's own name, and the config, go in ocio:colorSpace and ocio:config as well.
    interop = config.config.getColorSpace(space).getInteropID() or space
    spec.attribute("oiio:ColorSpace", interop)
    spec.attribute(COLOR_SPACE_ATTR, space)
    spec.attribute(COLOR_CONFIG_ATTR, config.name)
    if config.same_space(space, RENDER_COLOR_SPACE):
        spec.attribute("chromaticities", oiio.TypeDesc("float[8]"), REC709_CHROMATICITIES)
    for key, value in (metadata or {}).items():
        _set_attribute(spec, key, value)
    return _write(path, spec, pixels, "EXR", staged)


def _write(path: Path, spec: oiio.ImageSpec, pixels: np.ndarray, what: str, staged: Path | None) -> Path:
    """Write atomically at ``path``, or into ``staged`` (a file of an output set that publishes it)."""
    if staged is None:
        return textures.write_image(path, spec, pixels, what)
    textures.write_image_file(staged, spec, pixels, what, shown=path)
    return path


def write_display_image(path: str | os.PathLike, rgb: np.ndarray, display: str | None = None,
                        view: str | None = None, metadata: dict | None = None,
                        config: colour.ColourConfig | None = None, shown: np.ndarray | None = None,
                        staged: Path | None = None) -> Path:
    """Write ``rgb`` through the display/view transform as an 8-bit PNG or JPEG, atomically.

    The file is tagged with the display colour space (OIIO writes PNG's sRGB/gAMA/cICP chunks
    from it). Scalar ``metadata`` goes in as text where the format keeps it (PNG); matrices are
    left to the EXR. ``shown``: ``rgb`` already through this display and view (:func:`display_image`),
    for a caller that needs the display image too and so transforms it once.
    """
    path = Path(path)
    rgb = _check_rgb(path, rgb)
    config = _config(config)
    display, view = resolve_display_view(display, view, config)
    pixels = quantize8(display_image(rgb, display, view, config=config) if shown is None else shown)
    height, width, _ = pixels.shape
    spec = oiio.ImageSpec(width, height, 3, oiio.UINT8)
    interop = _display_interop_id(display, view, config)
    if interop is not None:
        spec.attribute("oiio:ColorSpace", interop)
    if path.suffix.lower() in (".jpg", ".jpeg"):
        spec.attribute("Compression", "jpeg:95")
        spec.attribute("jpeg:subsampling", "4:4:4")  # full-resolution chroma: renders have sharp colour edges
    for key, value in (metadata or {}).items():
        _set_attribute(spec, key, value, text_only=True)
    return _write(path, spec, pixels, path.suffix.lstrip(".").upper() or "image", staged)


def write_frame(path: str | os.PathLike, rgb: np.ndarray, metadata: dict | None = None,
                display: str | None = None, view: str | None = None, half: bool = False,
                config: colour.ColourConfig | None = None, staged: Path | None = None,
                compression: str = RENDER_COMPRESSION) -> Path:
    """Write a rendered frame by extension: ``.exr`` linear (``half``, ``compression``), ``.png``/``.jpg``/``.jpeg``
    for display (atomically, or into ``staged`` for a caller that publishes it)."""
    path = Path(path)
    suffix = path.suffix.lower()
    config = _config(config)
    if suffix in EXR_SUFFIXES:
        if display is not None or view is not None:
            resolve_display_view(display, view, config)  # an EXR is not display-referred, but a typo is still an error
        return write_render_exr(path, rgb, metadata, half=half, config=config, staged=staged,
                                compression=compression)
    if suffix in DISPLAY_SUFFIXES:
        return write_display_image(path, rgb, display, view, metadata=metadata, config=config, staged=staged)
    found = f"'{path.suffix}'" if path.suffix else "(no extension)"
    raise InputError(f"{path}: unsupported image format {found} (use .exr, .png or .jpg)")


def write_frames(paths: list[str | os.PathLike], rgb: np.ndarray, metadata: dict | None = None,
                 display: str | None = None, view: str | None = None, half: bool = False,
                 config: colour.ColourConfig | None = None, compression: str = RENDER_COMPRESSION) -> list[Path]:
    """Write one frame's outputs (``-o a.exr -o b.png``) as one set (:func:`subedit.io.atomic.replace_files`):
    every file written and checked before the first is renamed into place, so a failure publishes none."""
    with atomic.replace_files(paths, "rendered frame", sync=False) as staged:  # each writer syncs its file
        return [write_frame(path, rgb, metadata, display, view, half, config, staged=tmp, compression=compression)
                for path, tmp in zip(paths, staged, strict=True)]


# --- images read in ------------------------------------------------------------------------------

def file_color_space(spec) -> str | None:
    """The colour space an image file's header names: ``ocio:colorSpace`` (a config's own name,
    as renders write it), else OIIO's ``oiio:ColorSpace`` (e.g. a PNG's sRGB chunk, an EXR's
    ``colorInteropID``); None when the file says nothing."""
    for key in (COLOR_SPACE_ATTR, "oiio:ColorSpace"):
        value = spec.getattribute(key)
        if isinstance(value, str) and value:
            return value
    return None


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """Width and height of an image file from its header (nothing else is read); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image file not found")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: cannot read image ({' '.join(oiio.geterror().split())})")
    try:
        spec = inp.spec()
        return spec.width, spec.height
    finally:
        inp.close()


def read_image_rgb(path: str | os.PathLike, config: colour.ColourConfig | None = None,
                   color_space: str | None = None, untagged: str | None = None) -> np.ndarray:
    """An RGB image (paste sources, photos) as ``(H, W, 3)`` float32 in the config's ``scene_linear``.

    Its colour space is ``color_space`` when given (``--colorspace``), else the file's metadata
    (:func:`file_color_space`), else ``untagged`` (e.g. sRGB for a photograph), else the config's
    ``scene_linear`` (an EXR without a tag). Names are looked up in the config (aliases accepted);
    an unknown one raises :class:`InputError` naming the file.
    """
    path = Path(path)
    config = _config(config)
    pixels, names, spec = textures.read_exr(path)
    rgb = textures.select_channels(path, pixels, names, ["R", "G", "B"])
    tagged = file_color_space(spec)
    source = color_space or tagged or untagged or render_color_space(config)
    known = config.color_space(source)
    if known is None:
        how = "given" if color_space else "in the file's metadata" if tagged else "the default for untagged images"
        raise InputError(f"{path}: colour space {source!r} ({how}) is not in OCIO config {config.name}"
                         f"{'' if color_space else '; name one with --colorspace'}")
    return config.convert(rgb, known, render_color_space(config))
