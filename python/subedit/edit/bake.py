"""Baking edit stacks: a material's composed ops applied in order to its base textures.

:func:`bake_material` is what the renderer and ``subedit bake`` call. Each op prim is turned into
its selection (mask texture, else scribbles propagated by :mod:`subedit.selection`, else
everything) and its parameters, then into one pure function of :mod:`subedit.ops`. Results are
cached by content: the key hashes the base textures, every applying op's type and authored
values, and the files and source materials they reference, so an unchanged material is read
back instead of recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd

from .. import __version__
from ..errors import InputError
from ..io import atomic, textures
from ..model.material import SubEditMaterial
from ..usd import material_io
from . import ops, selection, stack


@dataclass
class BakeResult:
    """A baked material and where its textures are."""

    prim: str
    material: SubEditMaterial
    files: dict[str, Path]
    cached: bool
    ops: list[str]


def _value(prim: Usd.Prim, name: str, default=None):
    attr = prim.GetAttribute(name)
    value = attr.Get() if attr else None
    return default if value is None else value


def _asset(prim: Usd.Prim, name: str) -> Path | None:
    value = _value(prim, name)
    if not value or not value.path:
        return None
    if not value.resolvedPath:
        raise InputError(f"{prim.GetPath()}: {name} @{value.path}@ does not resolve to a file")
    return Path(value.resolvedPath)


def _source_material(op: Usd.Prim) -> SubEditMaterial | None:
    rel = op.GetRelationship("subedit:sourceMaterial")
    targets = rel.GetTargets() if rel else []
    if not targets:
        return None
    source = op.GetStage().GetPrimAtPath(targets[0])
    if not source or not material_io.has_material_api(source):
        raise InputError(f"{op.GetPath()}: subedit:sourceMaterial <{targets[0]}> is not a SubEdit material")
    return material_io.read_material(source)  # its base textures: source stacks are not baked into others


def op_selection(op: Usd.Prim, material: SubEditMaterial) -> np.ndarray:
    """The op's selection ``(H, W)``: its mask texture, else its scribbles propagated, else everything."""
    mask_file = _asset(op, "subedit:mask")
    if mask_file is not None:
        pixels, names, _ = textures.read_exr(mask_file)
        if pixels.shape[:2] != (material.height, material.width):
            raise InputError(f"{op.GetPath()}: mask {mask_file.name} is {pixels.shape[1]}x{pixels.shape[0]}, "
                             f"the material {material.width}x{material.height}")
        channel = names.index("Y") if "Y" in names else 0
        return np.clip(pixels[..., channel], 0.0, 1.0)
    points = _value(op, "subedit:scribblePoints")
    if points is not None and len(points):
        values = _value(op, "subedit:scribbleValues", [])
        try:
            return selection.soft_selection(material, np.array(points, np.float64), np.array(values, np.float64),
                                            select_sigma=_value(op, "subedit:selectSigma"),
                                            spatial_sigma=_value(op, "subedit:spatialSigma"))
        except InputError as exc:
            raise InputError(f"{op.GetPath()}: {exc}") from exc
    return np.ones((material.height, material.width), np.float32)


def apply_op(op: Usd.Prim, material: SubEditMaterial) -> SubEditMaterial:
    """Apply one op prim to ``material`` (a new material; the input is untouched)."""
    mask = op_selection(op, material)
    strength = float(_value(op, "subedit:strength", 1.0))
    kind = op.GetTypeName()
    try:
        if kind == "SubEditAdjustOp":
            return ops.adjust(material, mask, str(_value(op, "subedit:target", "albedo")),
                              scale=tuple(_value(op, "subedit:scale", (1, 1, 1))),
                              offset=tuple(_value(op, "subedit:offset", (0, 0, 0))),
                              knot_scale=_array(_value(op, "subedit:knotScale")),
                              knot_offset=_array(_value(op, "subedit:knotOffset")), strength=strength)
        if kind == "SubEditPaintOp":
            return _paint(op, material, mask, strength)
        if kind == "SubEditPasteOp":
            return _paste(op, material, mask, strength)
        if kind == "SubEditFilterOp":
            return ops.filter_material(material, mask, str(_value(op, "subedit:filter", "gaussian")),
                                       radius=float(_value(op, "subedit:radius", 1.0)),
                                       amount=float(_value(op, "subedit:amount", 1.0)),
                                       range_sigma=float(_value(op, "subedit:rangeSigma", 0.1)),
                                       targets=tuple(_value(op, "subedit:targets", ("albedo", "range"))),
                                       strength=strength)
    except InputError as exc:
        if str(exc).startswith(str(op.GetPath())):
            raise
        raise InputError(f"{op.GetPath()}: {exc}") from exc
    raise InputError(f"{op.GetPath()}: unknown op type {kind or '(typeless)'}")


def _array(value) -> np.ndarray | None:
    return None if value is None or len(value) == 0 else np.array(value, np.float64)


def _paint(op: Usd.Prim, material: SubEditMaterial, mask: np.ndarray, strength: float) -> SubEditMaterial:
    source = str(_value(op, "subedit:source", "constant"))
    channels = tuple(_value(op, "subedit:channels", ("albedo", "range", "shape")))
    weight = float(_value(op, "subedit:weight", 1.0))
    if source == "point":
        point = _value(op, "subedit:sourcePoint")
        if point is None:
            raise InputError(f"{op.GetPath()}: source is point but subedit:sourcePoint is not set")
        src = ops.point_source(material, int(point[0]), int(point[1]))
    elif source == "material":
        other = _source_material(op)
        if other is None:
            raise InputError(f"{op.GetPath()}: source is material but subedit:sourceMaterial has no target")
        src = ops.material_source(other, material)
    elif source == "constant":
        shape = _array(_value(op, "subedit:shape"))
        n1 = material.segments + 1
        if shape is not None:
            if shape.size == n1:
                shape = np.broadcast_to(shape, (3, n1))
            elif shape.size == 3 * n1:
                shape = shape.reshape(3, n1)
            else:
                raise InputError(f"{op.GetPath()}: subedit:shape has {shape.size} values; "
                                 f"need {n1} or {3 * n1} (segments + 1 per channel)")
        src = {"source_albedo": _array(_value(op, "subedit:albedo")),
               "source_range": _array(_value(op, "subedit:range")), "source_shape": shape}
    else:
        raise InputError(f"{op.GetPath()}: unknown paint source {source!r}")
    return ops.paint(material, mask, **src, weight=weight, channels=channels, strength=strength)


def _paste(op: Usd.Prim, material: SubEditMaterial, mask: np.ndarray, strength: float) -> SubEditMaterial:
    region = _value(op, "subedit:sourceRegion")
    offset = _value(op, "subedit:targetOffset", (0, 0))
    if region is None:
        raise InputError(f"{op.GetPath()}: subedit:sourceRegion is not set")
    other = _source_material(op)
    if other is not None:
        albedo, rng = other.albedo, other.range
    else:
        image = _asset(op, "subedit:sourceImage")
        if image is None:
            raise InputError(f"{op.GetPath()}: needs subedit:sourceMaterial or subedit:sourceImage")
        albedo, rng = textures.read_rgb(image), None
    return ops.paste(material, mask, albedo, rng, tuple(int(v) for v in region), tuple(int(v) for v in offset),
                     strength=strength)


def evaluate_stack(material: SubEditMaterial, op_prims: list[Usd.Prim], conserve_energy: bool = False
                   ) -> SubEditMaterial:
    """Apply the ops in order, then the final consistency pass (and energy conservation if asked)."""
    for op in op_prims:
        material = apply_op(op, material)
    return ops.finish(material, conserve_energy=conserve_energy)


# --------------------------------------------------------------------------- cache


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _prim_description(prim: Usd.Prim) -> dict:
    """Type, authored attribute values and relationship targets of an op (what its result depends on)."""
    out: dict = {"type": prim.GetTypeName(), "path": str(prim.GetPath())}
    for attr in prim.GetAttributes():
        value = attr.Get()
        if value is None:
            continue
        if isinstance(value, Sdf.AssetPath):
            out[attr.GetName()] = _file_digest(Path(value.resolvedPath)) if value.resolvedPath else value.path
        else:
            out[attr.GetName()] = repr(value)
    for rel in prim.GetRelationships():
        out[rel.GetName()] = [_material_digest(prim.GetStage().GetPrimAtPath(t)) for t in rel.GetTargets()]
    return out


def _material_digest(prim: Usd.Prim) -> str:
    if not prim or not material_io.has_material_api(prim):
        return "missing"
    parts = [_file_digest(material_io.resolved_asset(prim, name)) for name in material_io.TEXTURES]
    scalars = [repr(prim.GetAttribute(n).Get()) for n in (material_io.SEGMENTS, material_io.MAX_RADIUS,
                                                          material_io.PIXEL_PITCH, material_io.SCALE, material_io.IOR)]
    return hashlib.sha256("|".join(parts + scalars).encode()).hexdigest()


def cache_key(material_prim: Usd.Prim, op_prims: list[Usd.Prim], conserve_energy: bool) -> str:
    """Content hash of everything a bake depends on."""
    record = {"version": __version__, "material": _material_digest(material_prim), "conserve": conserve_energy,
              "ops": [_prim_description(op) for op in op_prims]}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:32]


def bake_material(material_prim: Usd.Prim, out_dir: str | os.PathLike, conserve_energy: bool = False,
                  cache_dir: str | os.PathLike | None = None) -> BakeResult:
    """Bake one material's stack into ``out_dir`` (textures named after the prim), using the cache."""
    out_dir = Path(out_dir)
    cache_root = Path(cache_dir) if cache_dir else out_dir / ".subedit-cache"
    op_prims = stack.active_ops(material_prim)
    key = cache_key(material_prim, op_prims, conserve_energy)
    cached = cache_root / key
    name = material_prim.GetName()
    names = {material_io.ALBEDO: f"{name}_albedo.exr", material_io.RANGE: f"{name}_range.exr",
             material_io.SHAPE: f"{name}_shape.exr"}
    hit = all((cached / f).is_file() for f in names.values())
    if hit:
        material = material_io.read_material(material_prim).with_arrays(
            albedo=textures.read_rgb(cached / names[material_io.ALBEDO]),
            range=textures.read_rgb(cached / names[material_io.RANGE]),
            shape=textures.read_shape(cached / names[material_io.SHAPE]))
    else:
        material = evaluate_stack(material_io.read_material(material_prim), op_prims, conserve_energy)
        material_io.write_textures(material, cached, name)
    files = {}
    for key_name, file_name in names.items():
        files[key_name] = atomic.copy_file(cached / file_name, out_dir / file_name, "baked texture")
    return BakeResult(str(material_prim.GetPath()), material, files, hit, [str(op.GetPath()) for op in op_prims])


def bake_stage(stage: Usd.Stage, out_dir: str | os.PathLike, material_paths: list[str] | None = None,
               conserve_energy: bool = False) -> list[BakeResult]:
    """Bake the named materials (default: every SubEdit material of the stage)."""
    prims = ([stack.material_prim(stage, p) for p in material_paths] if material_paths
             else material_io.material_prims(stage))
    if not prims:
        raise InputError(f"{stage.GetRootLayer().identifier}: no SubEdit materials to bake")
    return [bake_material(prim, out_dir, conserve_energy) for prim in prims]
