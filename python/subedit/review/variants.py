"""The material variants a review renders (docs/design.md section 4.8).

For each reviewed material of a stage:

* ``base``: its base textures, no op applied;
* one step per layer of the root layer stack that has an opinion on the material, weakest first:
  the material as composed with every stronger layer muted, its stack baked (what the shot looked
  like once that department's layer was added); the root layer's step is the final material;
* ``final``: the composed stack baked, as the renderer bakes it (:func:`subedit.edit.bake.evaluate_stack`);
* for every op of the stack, the final material with that op alone switched off.

Ops are evaluated once along the stack (each selection on the material as edited so far, as
:func:`~subedit.edit.bake.evaluate_stack` does); a toggle restarts from the material before the op,
so a stack of ``n`` ops costs ``O(n^2)`` op applications at most, and identical variants (a disabled
op's toggle, a layer that adds no op) are the same object or have the same :func:`material_digest`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd

from ..edit import bake, ops, stack
from ..model.material import SubEditMaterial
from ..usd import material_io
from ..usd.tokens import EDITS, ENABLED

DEFAULT_TIME = Usd.TimeCode.Default()

#: Op states, as ``subedit edits`` names them, plus ``removed`` (deleted from the stack by a list op).
STATES = ("applies", "disabled", "inactive", "missing", "removed")


@dataclass
class OpReview:
    """One op of a material's stack: where it comes from, its state and parameters, and what it does."""

    path: str
    type_name: str
    layer: str                     # identifier of the layer that defines the op prim
    state: str                     # one of STATES
    state_layer: str | None        # the layer whose opinion gives the state (None for ``applies``)
    parameters: dict
    without: SubEditMaterial | None = None  # the final material with this op switched off
    selection: np.ndarray | None = None    # (H, W), for an op that applies
    before: SubEditMaterial | None = None  # the material the op was applied to
    after: SubEditMaterial | None = None   # the material it produced


@dataclass
class LayerStep:
    """The material as composed up to one layer of the root layer stack (stronger layers muted)."""

    layer: str                 # identifier
    material: SubEditMaterial
    ops: list[str] = field(default_factory=list)  # the ops that apply at this step

    @property
    def name(self) -> str:
        """The department: the layer's file name without extension."""
        return layer_name(self.layer)


@dataclass
class MaterialReview:
    """Every variant of one material (module notes)."""

    prim: str
    base: SubEditMaterial
    final: SubEditMaterial
    ops: list[OpReview]
    layers: list[LayerStep]


def layer_name(identifier: str) -> str:
    """A layer's department name: its file name without extension."""
    return Path(identifier.split("?")[0]).stem or identifier


def material_digest(material: SubEditMaterial) -> str:
    """Content hash of what the renderer reads of a material: textures, scale and ior."""
    h = hashlib.sha256()
    for array in (material.albedo, material.range, material.shape):
        a = np.ascontiguousarray(array)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    h.update(repr((material.scale, material.ior)).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- parameters and states

def json_value(value):
    """A USD value as JSON: vectors and arrays as lists, asset paths as their authored path."""
    if isinstance(value, Sdf.AssetPath):
        return value.path
    if isinstance(value, Sdf.Path):
        return str(value)
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        if not np.isfinite(value):
            return repr(value)
        single = np.float32(value)  # a float attribute's value, shown by its shortest float32 form
        return float(np.format_float_positional(single, unique=True)) if float(single) == value else value
    try:
        return [json_value(v) for v in value]  # Gf vectors and matrices, Vt arrays
    except TypeError:
        return str(value)


def op_parameters(prim: Usd.Prim, time: Usd.TimeCode = DEFAULT_TIME) -> dict:
    """The op's authored attributes at ``time`` and relationship targets (the schema's fallbacks are not listed)."""
    out = {}
    if not prim:
        return out
    for attr in prim.GetAttributes():
        if attr.HasAuthoredValue():
            out[attr.GetName()] = json_value(attr.Get(time))
    for rel in prim.GetRelationships():
        if rel.HasAuthoredTargets():
            out[rel.GetName()] = [str(t) for t in rel.GetTargets()]
    return out


def _state(entry: stack.StackEntry, prim: Usd.Prim, time: Usd.TimeCode = DEFAULT_TIME) -> tuple[str, str | None]:
    """The op's state at ``time`` and the layer whose opinion sets it."""
    if entry.applies:
        return "applies", None
    if not entry.exists:
        return "missing", None
    if not entry.active:
        for spec in prim.GetPrimStack():
            if spec.HasInfo("active") and not spec.active:
                return "inactive", spec.layer.identifier
        return "inactive", None
    for spec in prim.GetAttribute(ENABLED).GetPropertyStack(time):
        if spec.HasDefaultValue() or spec.layer.GetNumTimeSamplesForPath(spec.path):
            return "disabled", spec.layer.identifier
    return "disabled", None


def removed_ops(material: Usd.Prim) -> list[tuple[str, str]]:
    """Ops deleted from the stack by a ``delete`` list op: (path, layer), strongest layer first."""
    rel = material.GetRelationship(EDITS)
    if not rel:
        return []
    composed = {str(t) for t in rel.GetTargets()}
    found: dict[str, str] = {}
    for spec in rel.GetPropertyStack(Usd.TimeCode.Default()):
        for path in spec.targetPathList.deletedItems:
            absolute = str(path.MakeAbsolutePath(rel.GetPrim().GetPath()))
            if absolute not in composed:
                found.setdefault(absolute, spec.layer.identifier)
    return list(found.items())


# --------------------------------------------------------------------------- evaluation

def _evaluate(chain: list[SubEditMaterial], op_prims: list[Usd.Prim], keep: tuple[bool, ...],
              time: Usd.TimeCode = DEFAULT_TIME) -> SubEditMaterial:
    """The stack with only the ops marked in ``keep``, restarting from the chain before the first one left out."""
    first = keep.index(False) if False in keep else len(keep)
    material = chain[first]
    for i in range(first, len(op_prims)):
        if keep[i]:
            material = bake.apply_op(op_prims[i], material, time)
    return ops.finish(material)


def _baked(prim: Usd.Prim, memo: dict[str, SubEditMaterial], time: Usd.TimeCode = DEFAULT_TIME
           ) -> tuple[SubEditMaterial, list[str]]:
    """The material of ``prim`` with its composed stack applied at ``time``, memoised by the bake cache key."""
    op_prims = stack.active_ops(prim, time)
    key = bake.cache_key(prim, op_prims, False, time)
    if key not in memo:
        base = material_io.read_material(prim, time=time)
        memo[key] = bake.evaluate_stack(base, op_prims, time=time) if op_prims else base
    return memo[key], [str(op.GetPath()) for op in op_prims]


def _stand_in(stage: Usd.Stage) -> Usd.Stage:
    """A stage over the root layer's sublayers without the root layer's own opinions, so that every
    layer of the stack, the root's strongest sublayer included, can be reviewed on its own."""
    root = stage.GetRootLayer()
    anon = Sdf.Layer.CreateAnonymous("review_root.usda")
    anon.subLayerPaths = [root.ComputeAbsolutePath(p) for p in root.subLayerPaths]
    for i, offset in enumerate(root.subLayerOffsets):
        anon.subLayerOffsets[i] = offset
    return Usd.Stage.Open(anon, Usd.Stage.LoadAll)


def layer_steps(stage: Usd.Stage, path: str, memo: dict[str, SubEditMaterial],
                time: Usd.TimeCode = DEFAULT_TIME) -> list[LayerStep]:
    """The material at ``path`` at ``time`` after each layer of the root layer stack that has an opinion on it."""
    layers = list(reversed(stage.GetLayerStack(includeSessionLayers=False)))  # weakest first
    root = stage.GetRootLayer()
    sdf_path = Sdf.Path(path)
    stand_in = None
    steps = []
    for i, layer in enumerate(layers):
        if layer.GetPrimAtPath(sdf_path) is None:
            continue
        if layer.identifier == root.identifier:
            material, applied = _baked(stage.GetPrimAtPath(path), memo, time)
        else:
            stand_in = stand_in or _stand_in(stage)
            stronger = [lay.identifier for lay in layers[i + 1:] if lay.identifier != root.identifier]
            muted = set(stand_in.GetMutedLayers())
            stand_in.MuteAndUnmuteLayers(sorted(set(stronger) - muted), sorted(muted - set(stronger)))
            prim = stand_in.GetPrimAtPath(path)
            if not prim or not material_io.has_material_api(prim):
                continue  # the material is not yet a SubEdit material at this layer
            material, applied = _baked(prim, memo, time)
        steps.append(LayerStep(layer.identifier, material, applied))
    return steps


def describe_ops(prim: Usd.Prim, time: Usd.TimeCode = DEFAULT_TIME) -> list[OpReview]:
    """Every op of the material's stack, and those deleted from it, with state and parameters at ``time``
    (no evaluation). The list and its order do not depend on ``time``; states and parameters may."""
    stage = prim.GetStage()
    out = []
    for entry in stack.composed_stack(prim, time):
        op = stage.GetPrimAtPath(entry.path)
        state, state_layer = _state(entry, op, time)
        out.append(OpReview(entry.path, entry.type_name, entry.layer, state, state_layer, op_parameters(op, time)))
    for path, layer in removed_ops(prim):
        op = stage.GetPrimAtPath(path)
        out.append(OpReview(path, op.GetTypeName() if op else "", stack.defining_layer(op) if op else "",
                            "removed", layer, op_parameters(op, time)))
    return out


def review_material(prim: Usd.Prim, memo: dict[str, SubEditMaterial] | None = None,
                    time: Usd.TimeCode = DEFAULT_TIME) -> MaterialReview:
    """Every variant of the SubEdit material ``prim`` at ``time`` (module notes): animated values
    (op parameters, strengths, ``enabled``, textures) are read at that time, as the renderer bakes them."""
    memo = {} if memo is None else memo
    stage = prim.GetStage()
    base = material_io.read_material(prim, time=time)
    reviews = describe_ops(prim, time)
    applying = [op for op in reviews if op.state == "applies"]
    op_prims = [stage.GetPrimAtPath(op.path) for op in applying]
    chain = [base]
    for op, op_prim in zip(applying, op_prims, strict=True):
        op.selection = bake.op_selection(op_prim, chain[-1], time)
        op.before = chain[-1]
        chain.append(bake.apply_op(op_prim, chain[-1], time, mask=op.selection))
        op.after = chain[-1]
    final = ops.finish(chain[-1])
    memo.setdefault(bake.cache_key(prim, op_prims, False, time), final)
    for op in reviews:
        # The applying ops but this one (an op that does not apply leaves them all): the same rule for every op.
        keep = tuple(other is not op for other in applying)
        op.without = _evaluate(chain, op_prims, keep, time)
    return MaterialReview(str(prim.GetPath()), base, final, reviews,
                          layer_steps(stage, str(prim.GetPath()), memo, time))
