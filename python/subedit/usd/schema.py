"""Registration of the codeless SubEdit USD schema (``schemas/subedit``).

USD reads schema plugins when its schema registry is first built, which happens when the
first stage is opened. Registering later leaves every SubEdit prim silently untyped, so
:func:`register` runs at ``import subedit`` and checks that the schema really is known.
"""

from __future__ import annotations

from pathlib import Path

from pxr import Plug, Tf, Usd

from ..errors import SchemaError
from .tokens import LIBRARY_NAME, MATERIAL_API, OP_BASE

__all__ = ["MATERIAL_API", "OP_BASE", "PLUGIN_NAME", "PLUGIN_DIRS", "is_registered", "plugin_dir", "register"]

#: The plugin's name in ``plugInfo.json``: usdGenSchema names it after the schema's libraryName.
PLUGIN_NAME = LIBRARY_NAME

_PACKAGE = Path(__file__).resolve().parent
#: Where the plugin files may be: installed inside the package (``subedit/usd/plugin``), or the
#: source checkout's ``schemas/subedit`` when the library runs straight from ``python/`` (PYTHONPATH).
PLUGIN_DIRS = (_PACKAGE / "plugin", _PACKAGE.parents[2] / "schemas" / "subedit")


def plugin_dir() -> Path:
    """The folder holding ``plugInfo.json`` and ``generatedSchema.usda``."""
    for folder in PLUGIN_DIRS:
        if (folder / "plugInfo.json").is_file() and (folder / "generatedSchema.usda").is_file():
            return folder
    raise SchemaError("SubEdit schema plugin not found (looked in: "
                      + ", ".join(str(p) for p in PLUGIN_DIRS) + ")")


def is_registered() -> bool:
    """Whether USD knows the SubEdit schema classes (the plugin was registered in time)."""
    registry = Usd.SchemaRegistry()
    return (registry.FindAppliedAPIPrimDefinition(MATERIAL_API) is not None
            and not Tf.Type.FindByName(OP_BASE).isUnknown)


def register() -> Path:
    """Register the SubEdit schema plugin with USD; raise :class:`SchemaError` if it is not usable."""
    folder = plugin_dir()
    if Plug.Registry().GetPluginWithName(PLUGIN_NAME) is None:
        Plug.Registry().RegisterPlugins(str(folder))
    if Plug.Registry().GetPluginWithName(PLUGIN_NAME) is None:
        raise SchemaError(f"{folder / 'plugInfo.json'}: USD did not accept the SubEdit schema plugin")
    if not is_registered():
        raise SchemaError(
            "SubEdit schema registered after USD built its schema registry: a USD stage was "
            "opened before 'import subedit'; import subedit before opening any stage")
    return folder
