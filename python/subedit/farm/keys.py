"""Render keys: what a frame's outputs were rendered from, as one hash (docs/design.md section 5.7).

A frame's key hashes the toolkit's version, the render options, the frame, the contents of every
layer of the composed stage and of every file its asset-valued attributes name at that frame
(textures, masks, paste sources, light maps). Outputs carry it in their header
(:data:`KEY_ATTRIBUTE`); ``--resume`` renders a frame again exactly when its key changed.

The key has two parts so that a worker can keep a stage open across frames: the **stage key**
(version, options, layers, and the files of attributes that do not vary in time) is the same for
every frame of a job and names the worker's session; the **frame key** adds the frame and the
files that time-sampled asset attributes name at it (a light's texture per frame changes only
those frames' keys).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from pxr import Sdf, Usd

from .. import __version__
from ..io import atomic

#: Header attribute of a rendered output holding its render key (EXR attribute, PNG text chunk).
KEY_ATTRIBUTE = "subedit:renderKey"
_ASSET_TYPES = (Sdf.ValueTypeNames.Asset, Sdf.ValueTypeNames.AssetArray)


def file_digest(path: str | os.PathLike) -> str:
    """The content digest of a file (:func:`subedit.io.atomic.file_digest`: in chunks, regular files
    only); ``missing`` when absent and ``directory`` for a folder, so the key still says what changed."""
    path = Path(path)
    if path.is_dir():
        return "directory"
    if not path.exists():
        return "missing"
    return atomic.file_digest(path, "asset")


class DigestCache:
    """File digests, each computed once while the file's size and modification time stay the same."""

    def __init__(self) -> None:
        self._digests: dict[tuple[str, int, int], str] = {}

    def __call__(self, path: str) -> str:
        try:
            st = os.stat(path)
        except OSError:
            return "missing"
        key = (os.path.abspath(path), st.st_size, st.st_mtime_ns)
        if key not in self._digests:
            self._digests[key] = file_digest(path)
        return self._digests[key]


def _layer_digest(layer: Sdf.Layer, digest: DigestCache) -> str:
    if layer.anonymous or not layer.realPath:
        return hashlib.sha256(layer.ExportToString().encode()).hexdigest()
    return digest(layer.realPath)


def _resolved(value) -> list[str]:
    """The resolved paths of an ``Sdf.AssetPath`` or an array of them (empty ones dropped)."""
    items = [value] if isinstance(value, Sdf.AssetPath) else list(value or [])
    return [v.resolvedPath or v.path for v in items if v.resolvedPath or v.path]


@dataclass
class StageKeys:
    """Render keys of one stage: :attr:`stage` for the whole job, :meth:`frame` per frame."""

    stage: str
    animated: list[Usd.Attribute] = field(repr=False)
    digest: DigestCache = field(repr=False)

    def frame(self, frame: float) -> str:
        """The key of ``frame`` (NaN: the default time code)."""
        code = Usd.TimeCode.Default() if frame != frame else Usd.TimeCode(frame)
        h = hashlib.sha256(self.stage.encode())
        h.update(json.dumps(None if frame != frame else float(frame)).encode())
        for attr in self.animated:
            for path in _resolved(attr.Get(code)):
                h.update(f"{attr.GetPath()}={path}:{self.digest(path)}".encode())
        return h.hexdigest()


def stage_keys(stage: Usd.Stage, options: dict, digest: DigestCache | None = None) -> StageKeys:
    """The render keys of an opened ``stage`` rendered with ``options`` (a JSON-able dict).

    Every prim is visited, inactive and unloaded ones aside (they do not render), instance proxies
    included; for a large stage this is one traversal per job, not per frame.
    """
    digest = digest or DigestCache()
    h = hashlib.sha256(json.dumps({"version": __version__, "options": options}, sort_keys=True).encode())
    for layer in sorted(stage.GetUsedLayers(), key=lambda lyr: lyr.identifier):
        if layer == stage.GetSessionLayer() and layer.empty:
            continue
        h.update(f"layer {layer.identifier}:{_layer_digest(layer, digest)}".encode())
    animated = []
    for prim in stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        for attr in prim.GetAttributes():
            if attr.GetTypeName() not in _ASSET_TYPES:
                continue
            if attr.ValueMightBeTimeVarying():
                animated.append(attr)
                continue
            # One time sample (or none): the value at any time, which Get() at the default time is not.
            for path in _resolved(attr.Get(Usd.TimeCode.EarliestTime())):
                h.update(f"{attr.GetPath()}={path}:{digest(path)}".encode())
    return StageKeys(stage=h.hexdigest(), animated=animated, digest=digest)


def output_key(path: str | os.PathLike) -> str | None:
    """The render key in an output's header; None when the file is absent, unreadable or has none."""
    import OpenImageIO as oiio

    path = Path(path)
    if not path.is_file():
        return None
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        oiio.geterror()  # clear OIIO's error state: an unreadable output is simply rendered again
        return None
    try:
        value = inp.spec().getattribute(KEY_ATTRIBUTE)
    finally:
        inp.close()
    return value if isinstance(value, str) and value else None
