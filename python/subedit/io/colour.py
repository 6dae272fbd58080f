"""The colour configuration every SubEdit stage names: OCIO's built-in studio config."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import PyOpenColorIO as ocio

from . import atomic

#: The colour configuration of every stage: OCIO's built-in studio config, saved as a file beside
#: the layer (an ``ocio://`` URI is not a resolvable USD asset, so dependency checks would fail).
BUILTIN_COLOR_CONFIG = "studio-config-latest"
COLOR_CONFIG_FILE = "studio-config.ocio"


@functools.lru_cache(maxsize=1)
def builtin_config() -> ocio.Config:
    """OCIO's built-in studio config (the one every SubEdit stage names), created once."""
    return ocio.Config.CreateFromBuiltinConfig(BUILTIN_COLOR_CONFIG)


def write_color_config(folder: str | os.PathLike) -> Path:
    """Save OCIO's built-in studio config as ``studio-config.ocio`` in ``folder`` (atomic; kept if present)."""
    path = Path(folder) / COLOR_CONFIG_FILE
    if not path.is_file():
        with atomic.replace_file(path, "colour config") as tmp:
            builtin_config().serialize(str(tmp))
    return path
