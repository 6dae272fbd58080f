"""Opening and saving stages and layers, and the stage metadata every SubEdit layer carries.

Needs only usd-core (no image libraries), so scene extraction can run where OpenImageIO is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

from pxr import Sdf, Tf, Usd, UsdGeom

from ..errors import InputError
from ..io import atomic

#: The default time code, the default of every ``time`` argument of the library (a value: safe to share).
DEFAULT_TIME = Usd.TimeCode.Default()
#: File extensions of a USD layer that the tools write (the three USD file formats).
LAYER_SUFFIXES = (".usd", ".usda", ".usdc")


def usd_reason(exc: Tf.ErrorException, limit: int = 300) -> str:
    """The first message of a USD error, without its "Error in ... at line ... in file ..." preamble.

    USD raises one exception for a chain of errors, the cause first ("Cannot determine file format",
    a parse error with its line) and then what failed because of it ("Failed to open layer").
    """
    messages = [" ".join(str(getattr(error, "commentary", "")).split()) for error in exc.args]
    messages = [m for m in messages if m] or [" ".join(str(exc).split())]
    return messages[0][:limit]


def open_stage(path: str | os.PathLike, load: Usd.Stage.InitialLoadSet = Usd.Stage.LoadAll) -> Usd.Stage:
    """Open a stage; a missing or unreadable file raises :class:`InputError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: stage file not found")
    try:
        stage = Usd.Stage.Open(str(path), load)
    except Tf.ErrorException as exc:
        raise InputError(f"{path}: cannot open stage ({usd_reason(exc)})") from exc
    if stage is None:
        raise InputError(f"{path}: cannot open stage")
    return stage


def save_stage(stage: Usd.Stage, path: str | os.PathLike) -> Path:
    """Write the stage's root layer to ``path`` atomically (temporary file, then rename)."""
    return save_layer(stage.GetRootLayer(), path)


def save_layer(layer: Sdf.Layer, path: str | os.PathLike | None = None) -> Path:
    """Write ``layer`` to ``path`` (default: its own file) atomically (temporary file, then rename)."""
    path = Path(path if path is not None else layer.realPath)
    with atomic.replace_file(path, "layer") as tmp:
        try:
            exported = layer.Export(str(tmp))
        except Tf.ErrorException as exc:  # e.g. a full disk: USD raises rather than returning False
            raise InputError(f"{path}: cannot write layer ({usd_reason(exc, 200)})") from exc
        if not exported:
            raise InputError(f"{path}: cannot write layer")
    return path


def set_stage_metadata(stage: Usd.Stage, default_prim: str, meters_per_unit: float,
                       color_config: str | None = None, up_axis: str = UsdGeom.Tokens.y) -> None:
    """Author ``defaultPrim``, ``metersPerUnit``, ``upAxis`` and the OCIO colour configuration asset."""
    stage.SetDefaultPrim(stage.GetPrimAtPath(Sdf.Path.absoluteRootPath.AppendChild(default_prim)))
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, up_axis)
    if color_config is not None:
        stage.SetColorConfiguration(Sdf.AssetPath(color_config))
    stage.SetColorManagementSystem("OCIO")
