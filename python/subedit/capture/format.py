"""The capture format, version 1 (``docs/capture-format.md``): manifest parsing and image reading.

A capture is a folder with ``manifest.json`` and linear float EXR images; each image holds the
exitant flux density (1/mm^2 per unit incident power) of a few beams that sit on pixel centres
more than ``2 rs`` apart, so the window of radius ``rs`` around each beam is that beam's slice of
``Rd``. ``docs/capture-format.md`` is the format's contract; this module is its reference reader.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath

import numpy as np

from ..errors import InputError
from ..io import textures
from ..model.material import CHANNELS
from ..model.values import is_int, is_number
from .beams import as_beams, check_beams, first_failing_image

#: The ``format`` value of every capture manifest, and the one version this module reads and writes.
FORMAT = "subedit-capture"
VERSION = 1
MANIFEST_FILE = "manifest.json"
#: File names the writer gives the images (``beams_0000.exr``, ...) and the dark frame.
IMAGE_FILE = "beams_{index:04d}.exr"
DARK_FILE = "dark.exr"

#: Keys every version 1 manifest has; ``dark_frame``, ``saturation`` and ``ior`` may be omitted (null).
REQUIRED_KEYS = ("format", "version", "width", "height", "pixel_pitch_mm", "max_radius_mm", "channels", "images")
OPTIONAL_KEYS = ("dark_frame", "saturation", "ior")
MANIFEST_KEYS = REQUIRED_KEYS + OPTIONAL_KEYS


@dataclass
class CaptureImage:
    """One image of a capture: its file (relative to the capture folder) and its beams ``(N, 2)`` int32."""

    file: str
    beams: np.ndarray

    def __post_init__(self) -> None:
        self.beams = as_beams(self.beams, self.file)


@dataclass(frozen=True, kw_only=True)
class CaptureManifest:
    """The contents of ``manifest.json``; ``extra`` holds unknown keys, ``folder`` where it lives (not stored)."""

    width: int
    height: int
    pixel_pitch_mm: float
    max_radius_mm: float
    images: list[CaptureImage]
    dark_frame: str | None = None
    saturation: float | None = None
    ior: float | None = None          # the sample's refractive index; None: not recorded
    extra: dict = field(default_factory=dict)
    folder: Path | None = None

    @property
    def num_points(self) -> int:
        """Pixels of the sample, ``m = W H``."""
        return self.width * self.height

    def all_beams(self) -> np.ndarray:
        """Beams of all images, concatenated in image order, ``(N, 2)`` int32."""
        return np.concatenate([im.beams for im in self.images] or [np.zeros((0, 2), np.int32)])

    def to_json(self) -> dict:
        """The manifest as a JSON-ready dict: the format's keys, then ``extra``, then the images."""
        fields = {"format": FORMAT, "version": VERSION, "width": int(self.width), "height": int(self.height),
                  "pixel_pitch_mm": float(self.pixel_pitch_mm), "max_radius_mm": float(self.max_radius_mm),
                  "channels": list(CHANNELS), "dark_frame": self.dark_frame,
                  "saturation": None if self.saturation is None else float(self.saturation)}
        if self.ior is not None:
            fields["ior"] = float(self.ior)
        images = [{"file": im.file, "beams": im.beams.tolist()} for im in self.images]
        return {**fields, **self.extra, "images": images}


def manifest_text(data: dict) -> str:
    """``manifest.json`` text: one key a line, one image a line (a dense capture lists 10^5 beams)."""
    lines = [f"  {json.dumps(key)}: {json.dumps(value, allow_nan=False)}" for key, value in data.items()
             if key != "images"]
    images = ",\n".join(f"    {json.dumps(image, allow_nan=False)}" for image in data["images"])
    lines.append(f'  "images": [\n{images}\n  ]')
    return "{\n" + ",\n".join(lines) + "\n}\n"


#: Largest manifest read (beam lists of a 4096 x 4096 capture fit many times over).
MAX_MANIFEST_BYTES = 256 << 20


def _load_json(path: Path) -> dict:
    """Parse ``path`` as a JSON object."""
    try:
        size = path.stat().st_size
        if size > MAX_MANIFEST_BYTES:
            raise InputError(f"{path}: manifest is {size} bytes, more than the {MAX_MANIFEST_BYTES} accepted")
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from exc
    except RecursionError as exc:
        raise InputError(f"{path}: not a capture manifest (JSON nested too deeply)") from exc
    except OSError as exc:
        raise InputError(f"{path}: cannot read manifest ({exc.strerror})") from exc
    if not isinstance(data, dict):
        raise InputError(f"{path}: not a capture manifest (top level is a JSON {type(data).__name__}, not an object)")
    return data


def _check_header(data: dict, path: Path) -> None:
    """Format, version and the required keys."""
    if data.get("format") != FORMAT:
        raise InputError(f"{path}: not a capture manifest (format is {data.get('format')!r}, expected {FORMAT!r})")
    version = data.get("version")
    if not is_int(version) or version != VERSION:
        raise InputError(f"{path}: unknown capture version {version!r} (this reader knows version {VERSION})")
    missing = [key for key in REQUIRED_KEYS if key not in data]
    if missing:
        raise InputError(f"{path}: missing key(s) {', '.join(missing)}")


def _positive_int(data: dict, key: str, path: Path) -> int:
    """``data[key]`` as a positive int."""
    value = data[key]
    if not is_int(value) or value <= 0:
        raise InputError(f"{path}: {key} must be a positive integer, not {value!r}")
    return int(value)


def _positive_number(data: dict, key: str, path: Path) -> float:
    """``data[key]`` as a positive finite float."""
    value = data[key]
    if not is_number(value) or value <= 0:
        raise InputError(f"{path}: {key} must be a positive number of millimetres, not {value!r}")
    return float(value)


def _relative_file(value, key: str, path: Path) -> str:
    """A file name inside the capture folder: a non-empty relative POSIX path without ``..``."""
    if not isinstance(value, str) or not value:
        raise InputError(f"{path}: {key} must be a file name, not {value!r}")
    if "/" not in value and "\\" not in value and value not in (".", ".."):
        return value  # a plain name, already normal (the usual case: thousands of images)
    pure = PurePosixPath(value)
    if pure.is_absolute() or ".." in pure.parts or "\\" in value:
        raise InputError(f"{path}: {key} {value!r} must be a relative path inside the capture folder")
    if not pure.parts:
        raise InputError(f"{path}: {key} {value!r} must name a file")
    return str(pure)  # normalised: ./x.exr and x.exr are one file


def _optional_fields(data: dict, path: Path) -> tuple[str | None, float | None, float | None]:
    """``dark_frame`` (file name or null), ``saturation`` (finite number or null), ``ior`` (number >= 1 or null)."""
    dark = data.get("dark_frame")
    if dark is not None:
        dark = _relative_file(dark, "dark_frame", path)
    saturation = data.get("saturation")
    if saturation is not None and not is_number(saturation):
        raise InputError(f"{path}: saturation must be a finite number or null, not {saturation!r}")
    ior = data.get("ior")
    if ior is not None and not (is_number(ior) and ior >= 1.0):
        raise InputError(f"{path}: ior must be a number >= 1 (the sample's refractive index) or null, not {ior!r}")
    return dark, None if saturation is None else float(saturation), None if ior is None else float(ior)


def _parse_images(data: dict, path: Path) -> list[CaptureImage]:
    """The ``images`` list: objects with a file name and a non-empty beam list; files listed once."""
    entries = data["images"]
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{path}: images must be a non-empty list")
    images, seen = [], set()
    for j, entry in enumerate(entries):
        where = f"{path}: images[{j}]"
        if not isinstance(entry, dict) or "file" not in entry or "beams" not in entry:
            raise InputError(f"{where} must be an object with keys file and beams")
        name = _relative_file(entry["file"], f"images[{j}].file", path)
        if name in seen:
            raise InputError(f"{where}: file {name!r} is listed twice")
        seen.add(name)
        beams = as_beams(entry["beams"], f"{where} ({name})")
        if len(beams) == 0:
            raise InputError(f"{where} ({name}): no beams")
        images.append(CaptureImage(name, beams))
    return images


def manifest_from_json(data: dict, path: Path) -> CaptureManifest:
    """Validate a parsed manifest (errors start with ``path``) and build the :class:`CaptureManifest`."""
    _check_header(data, path)
    width, height = _positive_int(data, "width", path), _positive_int(data, "height", path)
    pitch = _positive_number(data, "pixel_pitch_mm", path)
    radius = _positive_number(data, "max_radius_mm", path)
    if data["channels"] != list(CHANNELS):
        raise InputError(f"{path}: channels must be {list(CHANNELS)}, not {data['channels']!r}")
    dark, saturation, ior = _optional_fields(data, path)
    images = _parse_images(data, path)
    j = first_failing_image([image.beams for image in images], width, height, radius, pitch)
    if j is not None:  # the first image that breaks a rule, with check_beams's message
        check_beams(images[j].beams, width, height, radius, pitch, f"{path}: images[{j}] ({images[j].file})")
        raise AssertionError(f"{path}: images[{j}] was found failing but check_beams accepts it")
    extra = {key: value for key, value in data.items() if key not in MANIFEST_KEYS}
    return CaptureManifest(width=width, height=height, pixel_pitch_mm=pitch, max_radius_mm=radius, images=images,
                           dark_frame=dark, saturation=saturation, ior=ior, extra=extra)


def read_manifest(folder: str | os.PathLike) -> CaptureManifest:
    """Read and validate a capture's manifest (``folder`` or its ``manifest.json``); check its files exist."""
    folder = Path(folder)
    if folder.name == MANIFEST_FILE and folder.is_file():
        folder = folder.parent
    if not folder.is_dir():
        raise InputError(f"{folder}: capture folder not found")
    path = folder / MANIFEST_FILE
    if not path.is_file():
        raise InputError(f"{path}: capture manifest not found")
    manifest = replace(manifest_from_json(_load_json(path), path), folder=folder)
    files = [("dark frame", manifest.dark_frame)] if manifest.dark_frame else []
    inside = folder.resolve()
    plain = _plain_files(folder)
    for kind, name in files + [("capture image", im.file) for im in manifest.images]:
        if name in plain:  # a regular file in the folder itself, not a link: exists and is inside
            continue
        if not (folder / name).is_file():
            raise InputError(f"{folder / name}: {kind} not found (listed in {path})")
        if not (folder / name).resolve().is_relative_to(inside):
            raise InputError(f"{folder / name}: {kind} is a link to a file outside the capture folder")
    return manifest


def _plain_files(folder: Path) -> set[str]:
    """Names of the regular files (not links) directly in ``folder``, from one directory listing."""
    try:
        with os.scandir(folder) as entries:
            return {entry.name for entry in entries if not entry.is_symlink() and entry.is_file()}
    except OSError:
        return set()  # every file is then checked one by one, with that check's message


def read_capture_image(path: Path, width: int, height: int) -> np.ndarray:
    """An image's R, G, B channels as float32 ``(H, W, 3)``; wrong size, channels or bytes name the file."""
    pixels, names = _decoded(path, width, height)
    return textures.select_channels(path, pixels, names, list(CHANNELS))


def read_capture_channels(path: Path, width: int, height: int) -> np.ndarray:
    """:func:`read_capture_image` as a view of the decoded pixels where their channels allow (no copy).

    For a reader that copies the samples on at once (ingest copies each image into a padded one):
    an image whose channels are R, G, B in that order is returned as decoded, not copied again.
    """
    pixels, names = _decoded(path, width, height)
    return textures.channel_view(path, pixels, names, list(CHANNELS))


def _decoded(path: Path, width: int, height: int) -> tuple[np.ndarray, list[str]]:
    """An image's pixels ``(H, W, C)`` and channel names; a size other than the manifest's names the file."""
    pixels, names, spec = textures.read_exr(path)
    if (spec.width, spec.height) != (width, height):
        raise InputError(f"{path}: image is {spec.width} x {spec.height} pixels, the manifest says {width} x {height}")
    return pixels, names


def read_dark_frame(manifest: CaptureManifest) -> np.ndarray | None:
    """The manifest's dark frame ``(H, W, 3)`` float32, or None."""
    if manifest.dark_frame is None:
        return None
    return read_capture_image(capture_folder(manifest) / manifest.dark_frame, manifest.width, manifest.height)


def capture_folder(manifest: CaptureManifest) -> Path:
    """Where the manifest's files are; a manifest built in memory has none."""
    if manifest.folder is None:
        raise InputError("capture manifest has no folder (read it with read_manifest)")
    return Path(manifest.folder)

