"""Baking edit stacks: a material's composed ops applied in order to its base textures.

:func:`bake_material` is what the renderer and ``subedit bake`` call. Each op prim is turned into
its selection (mask texture, else scribbles propagated by :mod:`subedit.edit.selection`, else
everything), then handed to the op registered for its schema type (:mod:`subedit.edit.registry`),
which reads its parameters and applies one pure function of :mod:`subedit.edit.ops`. Results are
cached by content: the key hashes the base textures, every applying op's type and authored
values, and the files and source materials they reference, so an unchanged material is read
back instead of recomputed.

Time: everything (the material's attributes, which ops are enabled, each op's parameters and
strength) is read at one ``Usd.TimeCode``, the default time unless given. The cache key hashes the
values read at that time, so it differs between two times only where something animated
changes; an unanimated stack is one cache entry for every frame. Limits an op had to apply
(:class:`subedit.edit.ops.EditLimitWarning`) are kept with the cache entry, so a cached bake
reports them too.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd

from .. import __version__
from ..errors import InputError
from ..io import atomic, textures
from ..model.material import SubEditMaterial
from ..usd import material_io
from ..usd.stage_io import DEFAULT_TIME
from ..usd.tokens import MASK, OP_BASE, SCRIBBLE_POINTS, SCRIBBLE_VALUES, SELECT_SIGMA, SPATIAL_SIGMA, STRENGTH
from . import ops, registry, selection, stack
from .params import OpParams

#: Folder of a bake's published versions, inside the output folder (docs/design.md section 6.5).
VERSIONS_DIR = ".subedit-bake"
#: The link in :data:`VERSIONS_DIR` to the version readers see; each output name links through it.
CURRENT = "current"
#: The cache entry's record of the limits its ops applied (JSON list of messages), written after the textures.
NOTES_FILE = "notes.json"


@dataclass
class BakeResult:
    """A baked material and where its textures are."""

    prim: str
    material: SubEditMaterial
    files: dict[str, Path]
    cached: bool
    ops: list[str]
    warnings: list[str] = field(default_factory=list)


def op_selection(op: Usd.Prim, material: SubEditMaterial, time: Usd.TimeCode = DEFAULT_TIME
                 ) -> np.ndarray:
    """The op's selection ``(H, W)`` at ``time``: its mask texture, else its scribbles propagated, else everything."""
    params = OpParams(op, OP_BASE, time)
    mask_file = params.asset(MASK)
    if mask_file is not None:
        pixels, names, _ = textures.read_exr(mask_file)
        if pixels.shape[:2] != (material.height, material.width):
            raise InputError(f"{op.GetPath()}: mask {mask_file.name} is {pixels.shape[1]}x{pixels.shape[0]}, "
                             f"the material {material.width}x{material.height}")
        channel = names.index("Y") if "Y" in names else 0
        return np.clip(pixels[..., channel], 0.0, 1.0)
    points = params.value(SCRIBBLE_POINTS)
    if points is not None and len(points):
        values = params.value(SCRIBBLE_VALUES)
        try:
            return selection.soft_selection(material, np.array(points, np.float64),
                                            np.array(values if values is not None else [], np.float64),
                                            select_sigma=params.value(SELECT_SIGMA),
                                            spatial_sigma=params.value(SPATIAL_SIGMA))
        except InputError as exc:
            raise InputError(f"{op.GetPath()}: {exc}") from exc
    return np.ones((material.height, material.width), np.float32)


def apply_op(op: Usd.Prim, material: SubEditMaterial, time: Usd.TimeCode = DEFAULT_TIME,
             mask: np.ndarray | None = None) -> SubEditMaterial:
    """Apply one op prim to ``material`` at ``time`` (a new material; the input is untouched) by its
    registered op, inside ``mask`` when given (its :func:`op_selection` on ``material``, computed by
    the caller), else inside its selection. Its limits (:class:`~subedit.edit.ops.EditLimitWarning`)
    are re-issued naming the op."""
    mask = op_selection(op, material, time) if mask is None else mask
    strength = float(OpParams(op, OP_BASE, time).value(STRENGTH))
    kind = registry.lookup(op)
    if kind is None:
        raise InputError(f"{op.GetPath()}: unknown op type {op.GetTypeName() or '(typeless)'}")
    try:
        with ops.recorded_limits() as notes:
            result = kind.apply(op, material, mask, strength, time)
    except InputError as exc:
        if str(exc).startswith(str(op.GetPath())):
            raise
        raise InputError(f"{op.GetPath()}: {exc}") from exc
    for note in notes:
        warnings.warn(f"{op.GetPath()}: {note}", ops.EditLimitWarning, stacklevel=2)
    return result


def evaluate_stack(material: SubEditMaterial, op_prims: list[Usd.Prim], conserve_energy: bool = False,
                   time: Usd.TimeCode = DEFAULT_TIME) -> SubEditMaterial:
    """Apply the ops in order at ``time``, then the final consistency pass (and energy conservation if asked)."""
    for op in op_prims:
        material = apply_op(op, material, time)
    return ops.finish(material, conserve_energy=conserve_energy)


def is_animated(material_prim: Usd.Prim) -> bool:
    """Whether anything a bake of ``material_prim`` reads may change with time: an attribute with time
    samples on the material, on any op of its stack (enabled or not) or on a material they target."""
    stage = material_prim.GetStage()
    prims = [material_prim] + [stage.GetPrimAtPath(e.path) for e in stack.composed_stack(material_prim)
                               if e.exists]
    for op in prims[1:]:
        for rel in op.GetRelationships():
            prims += [stage.GetPrimAtPath(t) for t in rel.GetTargets()]
    return any(attr.ValueMightBeTimeVarying() for prim in prims if prim for attr in prim.GetAttributes())


# --------------------------------------------------------------------------- cache


def _file_digest(path: Path) -> str:
    return atomic.file_digest(path, "asset")  # in chunks, regular files only (never /dev/zero or a FIFO)


def _prim_description(prim: Usd.Prim, time: Usd.TimeCode) -> dict:
    """Type, attribute values at ``time`` and relationship targets of an op (what its result depends on)."""
    out: dict = {"type": prim.GetTypeName(), "path": str(prim.GetPath())}
    for attr in prim.GetAttributes():
        value = attr.Get(time)
        if value is None:
            continue
        if isinstance(value, Sdf.AssetPath):
            out[attr.GetName()] = _file_digest(Path(value.resolvedPath)) if value.resolvedPath else value.path
        else:
            out[attr.GetName()] = repr(value)
    for rel in prim.GetRelationships():
        out[rel.GetName()] = [_material_digest(prim.GetStage().GetPrimAtPath(t), time) for t in rel.GetTargets()]
    return out


def _material_digest(prim: Usd.Prim, time: Usd.TimeCode) -> str:
    if not prim or not material_io.has_material_api(prim):
        return "missing"
    parts = [_file_digest(material_io.resolved_asset(prim, name, time)) for name in material_io.TEXTURES]
    scalars = [repr(prim.GetAttribute(n).Get(time)) for n in (material_io.SEGMENTS, material_io.SHAPE_SEGMENTS,
                                                              material_io.MAX_RADIUS, material_io.PIXEL_PITCH,
                                                              material_io.SCALE, material_io.IOR)]
    return hashlib.sha256("|".join(parts + scalars).encode()).hexdigest()


def cache_key(material_prim: Usd.Prim, op_prims: list[Usd.Prim], conserve_energy: bool,
              time: Usd.TimeCode = DEFAULT_TIME) -> str:
    """Content hash of everything a bake at ``time`` depends on (values read at that time)."""
    record = {"version": __version__, "material": _material_digest(material_prim, time), "conserve": conserve_energy,
              "ops": [_prim_description(op, time) for op in op_prims]}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:32]


def output_stem(material_prim: Usd.Prim) -> str:
    """Baked texture names' stem: the prim path with ``.`` between names (``/A/Wax`` -> ``A.Wax``),
    unique per prim since ``.`` is not allowed in a prim name."""
    return ".".join(str(material_prim.GetPath()).strip("/").split("/"))


def _read_cached(material_prim: Usd.Prim, cached: Path, names: dict[str, str], time: Usd.TimeCode
                 ) -> tuple[SubEditMaterial, list[str]] | None:
    """The material and limit notes of a cache entry, or None if it is missing or unreadable (then
    it is rebuilt)."""
    if not all((cached / f).is_file() for f in (*names.values(), NOTES_FILE)):
        return None
    try:
        material = material_io.read_material(material_prim, time=time).with_arrays(
            albedo=textures.read_rgb(cached / names[material_io.ALBEDO]),
            range=textures.read_rgb(cached / names[material_io.RANGE]),
            shape=textures.read_shape(cached / names[material_io.SHAPE]))
        notes = _read_notes(cached / NOTES_FILE)
    except InputError as exc:
        if not str(exc).startswith(str(cached)):
            raise  # the material's own textures, not the cache entry
        return None
    return material, notes


def _write_cached(material: SubEditMaterial, notes: list[str], cached: Path, name: str) -> None:
    """Write a cache entry (textures and limit notes) as one folder, built aside and renamed into
    place (a corrupt one is replaced)."""
    atomic.remove_stale_staging(cached.parent, ".*.tmp")  # what bakes killed while writing other entries left
    built = atomic.temporary_folder(cached)
    try:
        material_io.write_textures(material, built, name)
        (built / NOTES_FILE).write_text(json.dumps(notes), encoding="utf-8")
        atomic.publish_folder(built, cached)
    except OSError as exc:
        raise InputError(f"{cached}: cannot write bake cache entry ({exc.strerror or exc})") from exc
    finally:
        atomic.discard_folder(built)


def check_output_folder(stage: Usd.Stage, out_dir: Path) -> None:
    """Refuse an output folder that holds the stage's own input textures (a bake there would replace
    them, and the next bake would apply the edits again)."""
    out, versions = out_dir.resolve(), (out_dir / VERSIONS_DIR).resolve()
    inputs = []
    for prim in material_io.material_prims(stage):
        for name in material_io.TEXTURES:
            attr = prim.GetAttribute(name)
            value = attr.Get() if attr else None
            if value is not None and value.resolvedPath:
                inputs.append(Path(value.resolvedPath))
    for file in inputs:  # a baked texture is a link into the versions: compare the names, then the files
        if Path(os.path.abspath(file)).parent == Path(os.path.abspath(out_dir)) or \
                file.resolve().parent == out or versions in file.resolve().parents:
            raise InputError(f"{out_dir}: holds the stage's input texture {file.name}; bake into another "
                             "folder (baked textures never replace a stage's own files)")


def bake_material(material_prim: Usd.Prim, out_dir: str | os.PathLike, conserve_energy: bool = False,
                  cache_dir: str | os.PathLike | None = None, time: Usd.TimeCode = DEFAULT_TIME
                  ) -> BakeResult:
    """Bake one material's stack at ``time`` into ``out_dir`` (textures named by its prim path), using the cache.

    The three textures are published as one version of the folder (:func:`publish_bake`); a cache
    entry that does not read back is rebuilt. The limits the ops applied are in
    :attr:`BakeResult.warnings` (also for a cached result).
    """
    result, sources = _evaluate(material_prim, Path(out_dir), conserve_energy, cache_dir, time)
    publish_bake(out_dir, sources)
    return result


def _evaluate(material_prim: Usd.Prim, out_dir: Path, conserve_energy: bool, cache_dir: str | os.PathLike | None,
              time: Usd.TimeCode) -> tuple[BakeResult, dict[str, Path]]:
    """A material's bake (from its cache entry, computed and cached if needed) and its files to publish
    (output name -> the cache entry's file)."""
    cache_root = Path(cache_dir) if cache_dir else out_dir / ".subedit-cache"
    op_prims = stack.active_ops(material_prim, time)
    key = cache_key(material_prim, op_prims, conserve_energy, time)
    cached = cache_root / key
    name = output_stem(material_prim)
    names = {material_io.ALBEDO: f"{name}_albedo.exr", material_io.RANGE: f"{name}_range.exr",
             material_io.SHAPE: f"{name}_shape.exr"}
    cached_entry = _read_cached(material_prim, cached, names, time)
    hit = cached_entry is not None
    if hit:
        material, notes = cached_entry
    else:
        with ops.recorded_limits() as notes:
            material = evaluate_stack(material_io.read_material(material_prim, time=time), op_prims,
                                      conserve_energy, time)
        _write_cached(material, notes, cached, name)
    result = BakeResult(str(material_prim.GetPath()), material,
                        {kind: out_dir / file_name for kind, file_name in names.items()}, hit,
                        [str(op.GetPath()) for op in op_prims], notes)
    return result, {file_name: cached / file_name for file_name in names.values()}


# --------------------------------------------------------------------------- publication


def _link_or_copy(src: Path, dst: Path) -> None:
    """``dst`` as a hard link of ``src`` (the same file system, no copy), else a checked copy."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)
        atomic.check_written(dst, "baked texture", src.stat().st_size)


def _symlink(target: str, link: Path) -> None:
    """Make ``link`` a symbolic link to ``target`` in one step (a new link renamed over the old name)."""
    tmp = atomic.temporary_sibling(link)
    try:
        os.symlink(target, tmp)
        atomic.rename(tmp, link)
    finally:
        if tmp.is_symlink():
            tmp.unlink()


def _version(versions: Path) -> Path | None:
    """The published version folder (what ``current`` points at), or None before the first bake."""
    current = versions / CURRENT
    return versions / os.readlink(current) if current.is_symlink() else None


def publish_bake(out_dir: str | os.PathLike, sources: dict[str, Path]) -> dict[str, Path]:
    """Publish baked files (output name -> file to copy) in ``out_dir`` as one version; return the paths.

    Each output name is a symbolic link ``DIR/NAME -> .subedit-bake/current/NAME`` and ``current``
    a link to a version folder holding every material baked into ``DIR``: the new files, hard links
    of the other materials' files of the version before, so one ``rename(2)`` of ``current``
    switches every file of the bake at once (docs/design.md section 6.5). A reader, or a run killed
    anywhere, sees the old bake or the new one, never a mix. Bakes into one folder take turns
    (a lock), so concurrent bakes of different materials both survive.
    """
    out_dir = Path(out_dir)
    versions = out_dir / VERSIONS_DIR
    try:
        versions.mkdir(parents=True, exist_ok=True)
        with atomic.locked([versions / "publish"], "bake folder"):
            return _publish_bake(out_dir, versions, sources)
    except OSError as exc:
        raise InputError(f"{exc.filename or out_dir}: cannot write baked textures ({exc.strerror or exc})"
                         ) from exc


def _publish_bake(out_dir: Path, versions: Path, sources: dict[str, Path]) -> dict[str, Path]:
    built = atomic.temporary_folder(versions / "next")  # also removes what a killed bake left
    # New links a killed bake made but did not rename (only a bake, holding the lock, makes them).
    for link in [*versions.glob(f".{CURRENT}.*.tmp"), *out_dir.glob(".*.tmp.exr")]:
        if link.is_symlink():
            link.unlink()
    try:
        old = _version(versions)
        if old is None or any(not (out_dir / name).is_symlink() and (out_dir / name).exists() for name in sources):
            old = _adopt(out_dir, versions, list(sources), old)
        for name, src in sources.items():
            shutil.copyfile(src, built / name)
            atomic.check_written(built / name, "baked texture", src.stat().st_size, shown=out_dir / name)
        for kept in old.iterdir():  # the other materials of the bake before: carried over unchanged
            if kept.name not in sources and not kept.name.startswith("."):
                _link_or_copy(kept, built / kept.name)
        atomic._fsync(built)
        version = versions / f"v.{uuid.uuid4().hex[:12]}"
        atomic.rename(built, version)
        (version / atomic._OWNER_LOCK).unlink()  # only now: a folder killed before the rename is stale at once
        for name in sources:  # links of new names dangle until the switch: they appear with it
            _output_link(out_dir, name)
        _symlink(version.name, versions / CURRENT)  # the switch
        atomic._fsync(versions)
        atomic._fsync(out_dir)
    finally:
        atomic.discard_folder(built)
    for stale in versions.glob("v.*"):
        if stale != version:
            shutil.rmtree(stale, ignore_errors=True)
    return {name: out_dir / name for name in sources}


def _adopt(out_dir: Path, versions: Path, names: list[str], old: Path | None) -> Path:
    """The current version, made to hold the plain files an earlier toolkit's bake left at ``names``
    (or created empty): each file is linked into it and replaced by its symbolic link, whose content
    is the same, so a reader sees no change."""
    if old is None:
        old = versions / f"v.{uuid.uuid4().hex[:12]}"
        old.mkdir()
        _symlink(old.name, versions / CURRENT)
    for name in names:
        plain = out_dir / name
        if plain.is_file() and not plain.is_symlink():
            (old / name).unlink(missing_ok=True)
            _link_or_copy(plain, old / name)
            _output_link(out_dir, name)
    return old


def _output_link(out_dir: Path, name: str) -> None:
    """``DIR/NAME``, the name users see, as the link through ``current`` (made once, then left alone)."""
    target = f"{VERSIONS_DIR}/{CURRENT}/{name}"
    link = out_dir / name
    if not (link.is_symlink() and os.readlink(link) == target):
        _symlink(target, link)


def _read_notes(path: Path) -> list[str]:
    """The limit notes stored with a cache entry (a JSON list of strings)."""
    try:
        notes = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable bake notes ({exc})") from exc
    if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
        raise InputError(f"{path}: bake notes are not a list of strings")
    return notes


def bake_stage(stage: Usd.Stage, out_dir: str | os.PathLike, material_paths: list[str] | None = None,
               conserve_energy: bool = False, time: Usd.TimeCode = DEFAULT_TIME) -> list[BakeResult]:
    """Bake the named materials (default: every SubEdit material of the stage) at ``time``, published
    together: a reader of ``out_dir`` sees every material of the old bake or every one of the new."""
    prims = ([stack.material_prim(stage, p) for p in material_paths] if material_paths
             else material_io.material_prims(stage))
    if not prims:
        raise InputError(f"{stage.GetRootLayer().identifier}: no SubEdit materials to bake")
    check_output_folder(stage, Path(out_dir))
    baked = [_evaluate(prim, Path(out_dir), conserve_energy, None, time) for prim in prims]
    publish_bake(out_dir, {name: src for _, sources in baked for name, src in sources.items()})  # one version
    return [result for result, _ in baked]
