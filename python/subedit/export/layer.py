"""Exporting SubEdit materials to a production material layer (docs/design.md section 7.9).

For each material: its edit stack is evaluated in memory (:func:`subedit.edit.bake.evaluate_stack`),
Burley's profile is fitted per texel and channel (:mod:`~subedit.export.burley`), the target's
parameters become textures, and one layer holds a ``UsdShade.Material`` per exported material with
the SubEdit API on the baked textures, the ``UsdPreviewSurface`` fallback and the target's network
(``outputs:mtlx:surface`` or ``outputs:ri:surface``). The shape-loss map (EXR, and a PNG with a legend)
and its statistics go beside it, the statistics also into the material's ``customData``; an OpenPBR
export also writes the MaterialX document ``OUT.mtlx``. All of it is one output set
(:class:`subedit.io.atomic.OutputSet`, docs/design.md section 6.5): built in a staging folder, every
file checked, then published with content-addressed texture names (``OUT_NAME_KIND.DIGEST.exr``), the
MaterialX document and the layer last, so a failed or killed export leaves the old layer and every file
it names whole.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd

from .. import cores
from ..errors import InputError
from ..io import atomic, colour, heatmaps, textures
from ..model.material import SubEditMaterial
from ..usd import material_io
from ..usd.stage_io import save_stage, set_stage_metadata
from . import networks, openpbr, pxrsurface
from .burley import BurleyFit, fit_burley

#: Export targets by ``--to`` name.
TARGETS = {openpbr.NAME: openpbr, pxrsurface.NAME: pxrsurface}

#: customData key (a dictionary) on each exported material.
CUSTOM_DATA_KEY = "subedit:export"

#: OCIO names of the toolkit's linear Rec.709 as MaterialX calls it (its ``colorspace`` vocabulary).
MATERIALX_SPACES = {"lin_rec709_scene": "lin_rec709", "Linear Rec.709 (sRGB)": "lin_rec709"}

#: Texture channels of the target parameters: RGB maps, or one channel for a scalar map.
SCALAR_CHANNELS = ["Y"]

#: The exported textures' folder, beside the layer (as for a fitted material, docs/design.md section 6.3).
TEXTURE_DIR = "textures"


@dataclass
class ExportResult:
    """One exported material: where it came from, what was fitted, the files written, the times."""

    source: str                        # the source prim's path
    name: str                          # the exported prim's name
    target: str
    material: SubEditMaterial          # after its edit stack
    fit: BurleyFit
    parameters: dict[str, np.ndarray]
    files: dict[str, Path]
    ops: list[str]
    seconds: dict[str, float] = field(default_factory=dict)
    staged_names: list[str] = field(default_factory=list)  # the files' names before their digests

    def summary(self) -> dict:
        """The ``subedit export --json`` record of this material."""
        return {"source": self.source, "prim": f"/{self.name}", "target": self.target, "ops": self.ops,
                "shape_loss": self.fit.loss_summary(), "t_at_bound": self.fit.at_bound,
                "files": {key: str(path) for key, path in self.files.items()}, "seconds": self.seconds}


def _edit_stack():
    """:mod:`subedit.edit.stack` and :mod:`~subedit.edit.bake`, imported when a material has ops: they
    register every op and bring in scipy.ndimage, seconds of start-up an unedited export need not pay."""
    from ..edit import bake, stack

    return stack, bake


def has_edits(prim: Usd.Prim) -> bool:
    """Whether the material's composed ``subedit:edits`` names any op."""
    rel = prim.GetRelationship(material_io.EDITS)
    return bool(rel and rel.GetTargets())


def export_prims(stage: Usd.Stage, material_paths: list[str] | None = None) -> list[Usd.Prim]:
    """The SubEdit materials to export: those named, else all of the stage's; names must be unique."""
    if material_paths:
        stack, _ = _edit_stack()
        prims = [stack.material_prim(stage, p) for p in material_paths]
    else:
        prims = material_io.material_prims(stage)
    if not prims:
        raise InputError(f"{stage.GetRootLayer().identifier}: no SubEdit materials to export")
    seen: dict[str, str] = {}
    for prim in prims:
        name = prim.GetName()
        if name in seen:
            raise InputError(f"{prim.GetPath()}: same name as {seen[name]}; export them one at a time with --material")
        seen[name] = str(prim.GetPath())
    return prims


def _materialx_space(name: str) -> str:
    return MATERIALX_SPACES.get(name, name)


def _parameter_writers(params: dict[str, np.ndarray], folder: Path, name: str
                       ) -> dict[str, tuple[Path, Callable[[], Path]]]:
    """Each target parameter's texture (an RGB map, or one channel for a scalar map): its path and its writer."""
    def writer(path: Path, values: np.ndarray) -> Callable[[], Path]:
        if values.ndim == 2:
            return lambda: textures.write_exr(path, values[..., None], SCALAR_CHANNELS)
        return lambda: textures.write_rgb(path, values)

    paths = {key: folder / f"{name}_{key}.exr" for key in params}
    return {key: (paths[key], writer(paths[key], values)) for key, values in params.items()}


def texture_stem(out_path: Path, name: str) -> str:
    """File names of an export's textures start with the layer's stem and the material's name
    (``textures/wax_openpbr_Wax_albedo.exr``), so exports beside each other, or beside their source
    material, never share a file."""
    return f"{out_path.stem}_{name}"


def input_files(stage: Usd.Stage) -> set[Path]:
    """Every file the stage's layers and SubEdit materials use (an export must write none of them)."""
    files = {Path(layer.realPath).resolve() for layer in stage.GetUsedLayers() if layer.realPath}
    for prim in material_io.material_prims(stage):
        for name in (*material_io.TEXTURES, material_io.FIT_ERROR_MAP):
            value = prim.GetAttribute(name).Get()
            if value is not None and value.resolvedPath:
                files.add(Path(value.resolvedPath).resolve())
    return files


def export_material(prim: Usd.Prim, target: str, out_path: Path, out: atomic.OutputSet,
                    config: colour.ColourConfig | None = None) -> ExportResult:
    """Evaluate ``prim``'s stack, fit Burley and write its textures and shape-loss map into the output set
    ``out`` (rooted at the layer's folder; not the layer itself)."""
    if target not in TARGETS:
        raise InputError(f"unknown export target {target!r} (known: {', '.join(TARGETS)})")
    module = TARGETS[target]
    config = config if config is not None else material_io.stage_colour_config(prim.GetStage())
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    material = material_io.read_material(prim, config)
    ops = []
    if has_edits(prim):  # a stored material is consistent already (subedit check says so); an edited one is made so
        stack, bake = _edit_stack()
        ops = stack.active_ops(prim)
        if ops:
            material = bake.evaluate_stack(material, ops).with_arrays(fit_error=None)
    seconds["bake"] = time.perf_counter() - start
    start = time.perf_counter()
    fit = fit_burley(material)
    params = module.parameters(fit, material.ior)
    seconds["fit"] = time.perf_counter() - start
    start = time.perf_counter()
    name = prim.GetName()
    folder = out.staging  # written under their published names, then added to the set
    stem = texture_stem(out_path, name)
    loss_exr, loss_png = folder / f"{stem}_shapeLoss.exr", folder / f"{stem}_shapeLoss.png"
    writers = {
        **material_io.texture_writers(material, folder, stem),
        **_parameter_writers(params, folder, stem),
        "shapeLoss": (loss_exr, lambda: textures.write_exr(loss_exr, fit.shape_loss.astype(np.float32)[..., None],
                                                           SCALAR_CHANNELS)),
        "shapeLossPreview": (loss_png, lambda: heatmaps.write_heatmap_png(loss_png, fit.shape_loss,
                                                                          f"{name}: shape loss")),
    }
    # Added to the set in this order before any is written; then each file is written and hashed (for its
    # content-addressed name) by one job, the jobs side by side: OpenImageIO encodes and compresses outside
    # the GIL, hashlib hashes outside it, and the shape texture, the largest, is hashed while the rest are
    # still being written.
    entries = {key: out.add(path, Path(TEXTURE_DIR) / path.name, content_addressed=True, what=f"{key} texture")
               for key, (path, _) in writers.items()}

    def write(key: str) -> Path:
        if Path(writers[key][1]()) != entries[key].staged:
            raise RuntimeError(f"{key} texture written elsewhere than staged")
        return out.published_path(entries[key])

    first = sorted(writers, key=lambda key: key != material_io.SHAPE)  # the longest job starts first
    with ThreadPoolExecutor(max_workers=cores.threads()) as pool:
        published = dict(zip(first, pool.map(write, first), strict=True))
    files = {key: published[key] for key in writers}
    staged = {key: entry.staged for key, entry in entries.items()}
    seconds["textures"] = time.perf_counter() - start
    return ExportResult(source=str(prim.GetPath()), name=name, target=target, material=material, fit=fit,
                        parameters=params, files=files, ops=[str(op.GetPath()) for op in ops], seconds=seconds,
                        staged_names=[path.name for path in staged.values()])


def _network(result: ExportResult, assets: dict[str, str], space: str, for_materialx: bool = False
             ) -> networks.Network:
    ior = result.material.ior
    if result.target == openpbr.NAME:
        return openpbr.network(assets, _materialx_space(space) if for_materialx else space, ior)
    return pxrsurface.network(assets, space, ior)


def _custom_data(result: ExportResult, out_path: Path, mtlx: Path | None) -> dict:
    data = {"target": result.target, "profile": "Burley normalized diffusion",
            "mapping": ("Christensen-Burley 2015 searchlight mean free path" if result.target == openpbr.NAME
                        else "Christensen-Burley 2015 diffuse mean free path"),
            "source": result.source, "ops": len(result.ops),
            "shapeLoss": result.fit.loss_summary(),
            "shapeLossMap": Sdf.AssetPath(material_io.relative_asset(result.files["shapeLoss"], out_path))}
    if mtlx is not None:
        data["materialx"] = Sdf.AssetPath(material_io.relative_asset(mtlx, out_path))
    return data


def write_layer(results: list[ExportResult], out_path: Path, config: colour.ColourConfig, out: atomic.OutputSet
                ) -> tuple[Path, Path | None]:
    """Stage the MaterialX document (OpenPBR) and then the layer holding every exported material in ``out``
    (published in that order, after the textures); return where they will be published."""
    stage = Usd.Stage.CreateInMemory(out_path.name)
    space = config.role(colour.SCENE_LINEAR)
    mtlx_path = None
    if results[0].target == openpbr.NAME:
        from . import materialx_doc  # MaterialX: only an OpenPBR export loads it

        mtlx_path = out_path.with_suffix(".mtlx")
        doc = materialx_doc.document({
            r.name: _network(r, {k: material_io.relative_asset(r.files[k], mtlx_path) for k in r.parameters},
                             space, for_materialx=True) for r in results})
        materialx_doc.write_document(doc, out.stage(mtlx_path.name, what="MaterialX document").staged)
    for result in results:
        assets = {key: material_io.relative_asset(path, out_path) for key, path in result.files.items()}
        shade = material_io.author_material(stage, f"/{result.name}", result.material, assets, config)
        networks.author_network(shade, _network(result, assets, space))
        shade.GetPrim().SetCustomDataByKey(CUSTOM_DATA_KEY, _custom_data(result, out_path, mtlx_path))
    set_stage_metadata(stage, results[0].name, material_io.MATERIAL_METERS_PER_UNIT)
    save_stage(stage, out.stage(out_path.name, what="layer").staged)
    return out_path, mtlx_path


def export_stage(stage: Usd.Stage, out_path: str | os.PathLike, target: str,
                 material_paths: list[str] | None = None, progress: Callable[[int, int], None] | None = None
                 ) -> tuple[list[ExportResult], Path, Path | None]:
    """Export the stage's SubEdit materials (or those named) to ``target`` in a new layer at ``out_path``.

    Returns the per-material results, the layer's path and the MaterialX document's (OpenPBR only);
    ``progress(done, total)`` is called as materials are done.
    """
    out_path = Path(out_path)
    if target not in TARGETS:
        raise InputError(f"unknown export target {target!r} (known: {', '.join(TARGETS)})")
    if out_path.suffix not in (".usda", ".usd", ".usdc"):
        raise InputError(f"{out_path}: the output must be a USD layer (.usda, .usdc or .usd)")
    inputs = input_files(stage)
    if out_path.resolve() in inputs:
        raise InputError(f"{out_path}: is one of the stage's own layers; export to a new file")
    config = material_io.stage_colour_config(stage)
    prims = export_prims(stage, material_paths)
    for prim in prims:
        stem = texture_stem(out_path, prim.GetName())
        clash = sorted(p for p in inputs if p.parent == (out_path.parent / TEXTURE_DIR).resolve()
                       and p.name.startswith(f"{stem}_"))
        if clash:
            raise InputError(f"{clash[0]}: the export would overwrite this input; choose another output name")
    results = []
    with atomic.OutputSet(out_path.parent, "export") as out:
        for done, prim in enumerate(prims):
            if progress:
                progress(done, len(prims))
            results.append(export_material(prim, target, out_path, out, config=config))
        start = time.perf_counter()
        layer, mtlx = write_layer(results, out_path, config, out)
    layer_seconds = (time.perf_counter() - start) / len(results)  # the documents and publishing the set
    for result in results:
        result.seconds["layer"] = layer_seconds
        texture_dir = out_path.parent / TEXTURE_DIR  # this layer's older exports (and killed runs') go
        for name in result.staged_names:
            atomic.remove_unreferenced(texture_dir, atomic.content_glob(name), set(result.files.values()))
    if progress:
        progress(len(prims), len(prims))
    return results, layer, mtlx
