"""SubEdit materials in USD: authoring and reading ``SubEditMaterialAPI`` Material prims (docs/design.md section 7).

A material layer holds one ``UsdShade.Material`` (the default prim) with the API applied, its
three textures referenced by paths relative to the layer, and a ``UsdPreviewSurface`` fallback
showing the albedo in any USD viewer. Layers and textures are written to temporary files and
renamed into place, textures first, so a layer never points at a half-written texture.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pxr import Ar, Sdf, Tf, Usd, UsdShade

from ..errors import InputError
from ..io import atomic, colour, textures
from ..model.material import SubEditMaterial
from .stage_io import DEFAULT_TIME, LAYER_SUFFIXES, save_stage, set_stage_metadata
from .tokens import (  # SubEditMaterialAPI's property names; other modules import them from here
    ALBEDO,
    EDITS,  # noqa: F401  (re-exported: the edit stack's relationship)
    FIT_ERROR,
    FIT_ERROR_MAP,
    IOR,
    MATERIAL_API,
    MAX_RADIUS,
    PIXEL_PITCH,
    RANGE,
    SCALE,
    SEGMENTS,
    SHAPE,
    SHAPE_SEGMENTS,
)

TEXTURES = (ALBEDO, RANGE, SHAPE)

#: OCIO roles of the textures: each is written as the name the config in use gives the role.
TEXTURE_ROLES = {ALBEDO: colour.SCENE_LINEAR, RANGE: colour.DATA, SHAPE: colour.DATA, FIT_ERROR_MAP: colour.DATA}
#: The textures' colour spaces under the built-in studio config (Color Interop Forum names).
COLOR_SPACES = {name: colour.BUILTIN_ROLE_OVERRIDES[role] for name, role in TEXTURE_ROLES.items()}

#: Material layers are authored in millimetres, the unit of every SubEdit distance.
MATERIAL_METERS_PER_UNIT = 0.001


def color_spaces(config: colour.ColourConfig | None = None) -> dict[str, str]:
    """Each texture attribute's colour-space name in ``config`` (default: the one in use), by role."""
    config = config if config is not None else colour.resolve_config()
    return {name: config.role(role) for name, role in TEXTURE_ROLES.items()}


# --- the stage's colour configuration ------------------------------------------------------------

def authored_color_configuration(stage: Usd.Stage) -> str | None:
    """The root layer's authored ``colorConfiguration`` asset path, or None."""
    if not stage.HasAuthoredMetadata("colorConfiguration"):
        return None
    value = stage.GetColorConfiguration()
    return value.path or None


def resolved_color_configuration(stage: Usd.Stage) -> str | None:
    """The stage's authored ``colorConfiguration`` resolved with the stage's resolver, relative to its
    root layer (an ``ocio://`` URI is passed as it is), or None when unauthored or not resolving."""
    authored = authored_color_configuration(stage)
    if authored is None:
        return None
    if authored.startswith("ocio://"):
        return authored
    layer = stage.GetRootLayer()
    with Ar.ResolverContextBinder(stage.GetPathResolverContext()):
        resolved = Ar.GetResolver().Resolve(Sdf.ComputeAssetPathRelativeToLayer(layer, authored))
    return str(resolved) or None


def stage_colour_config(stage: Usd.Stage) -> colour.ColourConfig:
    """The config in use for ``stage``: its ``colorConfiguration`` when it resolves, else ``$OCIO``,
    else the built-in studio config. A resolving config that does not parse raises :class:`InputError`."""
    return colour.resolve_config(resolved_color_configuration(stage))


def _preview_surface(material: UsdShade.Material, albedo_asset: str, ior: float, albedo_space: str) -> None:
    """A UsdPreviewSurface network showing the albedo texture, for viewers without SubEdit."""
    stage, root = material.GetPrim().GetStage(), material.GetPath()
    reader = UsdShade.Shader.Define(stage, root.AppendChild("stReader"))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    st = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)

    texture = UsdShade.Shader.Define(stage, root.AppendChild("AlbedoTexture"))
    texture.CreateIdAttr("UsdUVTexture")
    file_input = texture.CreateInput("file", Sdf.ValueTypeNames.Asset)
    file_input.Set(Sdf.AssetPath(albedo_asset))
    file_input.GetAttr().SetColorSpace(albedo_space)
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st)
    rgb = texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)

    surface = UsdShade.Shader.Define(stage, root.AppendChild("PreviewSurface"))
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    surface.CreateInput("ior", Sdf.ValueTypeNames.Float).Set(float(ior))
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")


def author_material(stage: Usd.Stage, path: str | Sdf.Path, material: SubEditMaterial,
                    assets: dict[str, str], config: colour.ColourConfig | None = None) -> UsdShade.Material:
    """Define a Material at ``path`` carrying ``material``'s scalars and the texture ``assets``.

    ``assets`` maps :data:`ALBEDO`, :data:`RANGE` and :data:`SHAPE` (and optionally
    :data:`FIT_ERROR_MAP`) to asset paths as they should be authored (relative to the layer
    that will hold them). Each texture's ``colorSpace`` is ``config``'s name for its role
    (:data:`TEXTURE_ROLES`; default config: the one in use).
    """
    spaces = color_spaces(config)
    shade = UsdShade.Material.Define(stage, Sdf.Path(str(path)))
    prim = shade.GetPrim()
    prim.ApplyAPI(MATERIAL_API)
    for name in (*TEXTURES, FIT_ERROR_MAP):
        if name in assets:
            attr = prim.GetAttribute(name)
            attr.Set(Sdf.AssetPath(assets[name]))
            attr.SetColorSpace(spaces[name])
    prim.GetAttribute(SEGMENTS).Set(material.segments)
    if material.shape_segments != material.segments:  # the fallback 0 reads as segments: layers stay as before
        prim.GetAttribute(SHAPE_SEGMENTS).Set(material.shape_segments)
    prim.GetAttribute(MAX_RADIUS).Set(float(material.max_radius))
    prim.GetAttribute(PIXEL_PITCH).Set(float(material.pixel_pitch))
    prim.GetAttribute(SCALE).Set(float(material.scale))
    prim.GetAttribute(IOR).Set(float(material.ior))
    if material.fit_error is not None:
        prim.GetAttribute(FIT_ERROR).Set(tuple(float(e) for e in material.fit_error))
    _preview_surface(shade, assets[ALBEDO], material.ior, spaces[ALBEDO])
    return shade


def write_textures(material: SubEditMaterial, folder: str | os.PathLike, name: str, half: bool = False,
                   error_map: np.ndarray | None = None) -> dict[str, Path]:
    """Write ``NAME_albedo.exr``, ``NAME_range.exr``, ``NAME_shape.exr`` (and ``NAME_fitError.exr``) into ``folder``."""
    return {key: write() for key, (_, write) in texture_writers(material, folder, name, half, error_map).items()}


def texture_writers(material: SubEditMaterial, folder: str | os.PathLike, name: str, half: bool = False,
                    error_map: np.ndarray | None = None) -> dict[str, tuple[Path, Callable[[], Path]]]:
    """What :func:`write_textures` writes, one texture at a time: its path and a call that writes it, for a
    caller that writes them side by side (OpenImageIO encodes outside the GIL)."""
    folder = Path(folder)
    paths = {key: folder / f"{name}_{kind}.exr" for key, kind in
             ((ALBEDO, "albedo"), (RANGE, "range"), (SHAPE, "shape"), (FIT_ERROR_MAP, "fitError"))}
    writers = {
        ALBEDO: lambda: textures.write_rgb(paths[ALBEDO], material.albedo, half=half),
        RANGE: lambda: textures.write_rgb(paths[RANGE], material.range, half=half),
        SHAPE: lambda: textures.write_shape(paths[SHAPE], material.shape, material.max_radius, half=half,
                                            segments=material.segments),
    }
    if error_map is not None:
        writers[FIT_ERROR_MAP] = lambda: textures.write_exr(paths[FIT_ERROR_MAP],
                                                            np.asarray(error_map, np.float32)[..., None], ["Y"])
    return {key: (paths[key], write) for key, write in writers.items()}


def relative_asset(target: Path, layer_path: Path) -> str:
    """Asset path of ``target`` relative to the folder of the layer at ``layer_path`` (``./...``)."""
    rel = os.path.relpath(Path(target).resolve(), Path(layer_path).resolve().parent)
    rel = Path(rel).as_posix()
    return rel if rel.startswith("../") else "./" + rel


def write_material(material: SubEditMaterial, path: str | os.PathLike, name: str = "SubEditMaterial",
                   texture_dir: str = "textures", half: bool = False, error_map: np.ndarray | None = None,
                   config: colour.ColourConfig | None = None, embed_config: bool = False,
                   force: bool = False, custom_data: dict | None = None) -> Path:
    """Write ``material`` as a new material layer at ``path`` with textures in ``texture_dir`` beside it.

    ``error_map`` ``(H, W)``, when given, is written as the ``subedit:fitErrorMap`` texture. The
    textures are tagged with ``config``'s names (default: the config in use). The layer names OCIO
    as its colour management system; only with ``embed_config`` is a copy of the config written
    beside it and named by its ``colorConfiguration`` (otherwise the reader's ``$OCIO`` applies).

    The layer and its textures are one output set (docs/design.md section 6.5): textures are named
    ``LAYER.NAME_KIND.DIGEST.exr`` (``LAYER`` the layer's file name: unique per layer, by content)
    and published before the layer that points at them, so a reader sees the old set or the new
    one. An existing file at ``path`` is replaced only if it is a layer this function wrote (it has
    the SubEdit material ``name``), or with ``force``; the old versions of this layer's textures
    are deleted once the new layer is in place.
    ``custom_data`` entries (key paths such as ``subedit:segmentChoice``) go into the material's ``customData``.
    """
    config = config if config is not None else colour.resolve_config()
    path = Path(path)
    if not Sdf.Path.IsValidIdentifier(name):
        raise InputError(f"material name {name!r} is not a valid USD prim name")
    replaceable_layer(path, name, force)
    with atomic.OutputSet(path.parent, "material layer") as out:
        staged = write_textures(material, out.staging, name, half=half, error_map=error_map)
        files = {key: out.published_path(out.add(f, Path(texture_dir) / f"{path.name}.{f.name}",
                                                 content_addressed=True, what=f"{key} texture"))
                 for key, f in staged.items()}
        stage = Usd.Stage.CreateInMemory(path.name)
        shade = author_material(stage, f"/{name}", material,
                                {key: relative_asset(f, path) for key, f in files.items()}, config)
        for key, value in (custom_data or {}).items():
            shade.GetPrim().SetCustomDataByKey(key, value)
        embedded = None
        if embed_config:
            staged_config = colour.write_color_config(out.staging, config)
            target = path.parent / staged_config.name
            if config.source != "builtin" and target.resolve() == Path(config.name).resolve():
                staged_config.unlink()  # the config in use already lives there: never rewrite an input
            else:
                out.add(staged_config, staged_config.name, what="colour config")
            embedded = relative_asset(target, path)
        set_stage_metadata(stage, name, MATERIAL_METERS_PER_UNIT, color_config=embedded)
        save_stage(stage, out.stage(path.name, what="material layer").staged)
    for f in staged.values():  # older versions of this layer's textures, and those of killed runs
        atomic.remove_unreferenced(path.parent / texture_dir, atomic.content_glob(f"{path.name}.{f.name}"),
                                   set(files.values()))
    return path


def replaceable_layer(path: Path, name: str, force: bool = False) -> None:
    """Refuse to replace ``path`` unless it is absent or a material layer with ``/name`` (or ``force``)."""
    if path.suffix not in LAYER_SUFFIXES:
        raise InputError(f"{path}: a material layer must be a {', '.join(LAYER_SUFFIXES)} file")
    if not path.exists() and not path.is_symlink():
        return
    if not path.is_file():
        raise InputError(f"{path}: exists and is not a file; not replacing it with a material layer")
    if force:
        return
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(atomic.regular_file(path, "layer")))
    except Tf.ErrorException:
        layer = None
    spec = layer.GetPrimAtPath(f"/{name}") if layer is not None else None
    schemas = spec.GetInfo("apiSchemas").GetAddedOrExplicitItems() if spec and spec.HasInfo("apiSchemas") else ()
    if MATERIAL_API not in schemas:
        raise InputError(f"{path}: exists and is not a SubEdit material layer with /{name}; not replacing it "
                         "(pass --force to replace it)")


def has_material_api(prim: Usd.Prim) -> bool:
    """Whether ``prim`` has SubEditMaterialAPI applied (composed ``apiSchemas``)."""
    return MATERIAL_API in prim.GetAppliedSchemas()


def material_prims(stage: Usd.Stage) -> list[Usd.Prim]:
    """All prims of the stage that carry SubEditMaterialAPI."""
    return [prim for prim in stage.Traverse() if has_material_api(prim)]


def resolved_asset(prim: Usd.Prim, name: str, time: Usd.TimeCode = DEFAULT_TIME) -> Path:
    """The resolved file of an asset attribute at ``time``; :class:`InputError` names the prim if it does not
    resolve."""
    attr = prim.GetAttribute(name)
    value = attr.Get(time) if attr else None
    if not value or not value.path:
        raise InputError(f"{prim.GetPath()}: {name} is not authored")
    if not value.resolvedPath:
        raise InputError(f"{prim.GetPath()}: {name} @{value.path}@ does not resolve to a file")
    return Path(value.resolvedPath)


def _scalar(prim: Usd.Prim, name: str, time: Usd.TimeCode = DEFAULT_TIME):
    value = prim.GetAttribute(name).Get(time)
    if value is None:
        raise InputError(f"{prim.GetPath()}: {name} has no value")
    return value


def shape_segments(prim: Usd.Prim, time: Usd.TimeCode = DEFAULT_TIME) -> tuple[int, int]:
    """The fit's segments ``n`` and the shape texture's ``m`` (``subedit:shapeSegments``, its fallback 0
    meaning ``n``) of a material prim, as authored (not checked)."""
    n = int(_scalar(prim, SEGMENTS, time))
    value = prim.GetAttribute(SHAPE_SEGMENTS).Get(time)
    return n, int(value) if value else n


def texture_color_space(prim: Usd.Prim, name: str, config: colour.ColourConfig) -> str:
    """The config's name for the colour space authored on texture attribute ``name`` (aliases and
    roles accepted), or the name of its role when none is authored; :class:`InputError` if unknown."""
    authored = prim.GetAttribute(name).GetColorSpace()
    if not authored:
        return config.role(TEXTURE_ROLES[name])
    found = config.color_space(authored)
    if found is None:
        raise InputError(f"{prim.GetPath()}.{name}: colour space {authored!r} is not in OCIO config {config.name}")
    return found


def read_material(prim: Usd.Prim, config: colour.ColourConfig | None = None,
                  time: Usd.TimeCode = DEFAULT_TIME) -> SubEditMaterial:
    """Read the SubEdit material of a prim at ``time`` (textures through OpenImageIO); errors name the prim or file.

    Every attribute is read at ``time`` (the default time code by default), so an animated
    ``subedit:scale`` or a time-sampled texture asset gives each frame its own value.

    An albedo authored in another colour space than ``config``'s ``scene_linear`` (default config:
    the stage's, see :func:`stage_colour_config`) is converted to it by OCIO.
    """
    if not has_material_api(prim):
        raise InputError(f"{prim.GetPath()}: no {MATERIAL_API} applied")
    config = config if config is not None else stage_colour_config(prim.GetStage())
    spaces = {key: texture_color_space(prim, key, config) for key in (ALBEDO, RANGE, SHAPE)}
    segments, knots = shape_segments(prim, time)
    albedo = textures.read_rgb(resolved_asset(prim, ALBEDO, time))
    linear = config.role(colour.SCENE_LINEAR)
    if not config.same_space(spaces[ALBEDO], linear):
        albedo = config.convert(albedo, spaces[ALBEDO], linear)
    rng = textures.read_rgb(resolved_asset(prim, RANGE, time))
    shape = textures.read_shape(resolved_asset(prim, SHAPE, time), knots)
    if not albedo.shape == rng.shape == shape.shape[:3]:
        raise InputError(f"{prim.GetPath()}: texture sizes disagree (albedo {albedo.shape[1]}x{albedo.shape[0]}, "
                         f"range {rng.shape[1]}x{rng.shape[0]}, shape {shape.shape[1]}x{shape.shape[0]})")
    fit = prim.GetAttribute(FIT_ERROR).Get(time)
    try:
        return SubEditMaterial(
            albedo=albedo, range=rng, shape=shape,
            max_radius=float(_scalar(prim, MAX_RADIUS, time)), pixel_pitch=float(_scalar(prim, PIXEL_PITCH, time)),
            scale=float(_scalar(prim, SCALE, time)), ior=float(_scalar(prim, IOR, time)),
            fit_error=tuple(float(e) for e in fit) if fit is not None else None, segments=segments)
    except InputError as exc:
        if str(exc).startswith(str(prim.GetPath())):
            raise
        raise InputError(f"{prim.GetPath()}: {exc}") from exc


def read_error_map(prim: Usd.Prim) -> np.ndarray | None:
    """The ``subedit:fitErrorMap`` texture ``(H, W)`` of a fitted material, or None if not authored."""
    attr = prim.GetAttribute(FIT_ERROR_MAP)
    value = attr.Get() if attr else None
    if not value or not value.path:
        return None
    pixels, names, _ = textures.read_exr(resolved_asset(prim, FIT_ERROR_MAP))
    return textures.select_channels(resolved_asset(prim, FIT_ERROR_MAP), pixels, names, ["Y"])[..., 0]
