"""The layered edit stack: composition by USD list-op rules, authoring in named layers, baking, bad input."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from pxr import Sdf, Tf, Usd
from subedit.edit import bake, ops, params, registry, stack
from subedit.errors import InputError, SchemaError
from subedit.io import textures
from subedit.model import analytic, profile
from subedit.usd import material_io, stage_io, tokens
from subedit_tools import edit as edit_tool

from .conftest import run_subedit

SHOT = """#usda 1.0
(
    defaultPrim = "Wax"
    metersPerUnit = 0.001
    upAxis = "Y"
    subLayers = [@./review.usda@, @./lookdev_b.usda@, @./lookdev_a.usda@, @./wax.usda@]
)
"""


@pytest.fixture
def shot(tmp_path, small_material):
    """A material layer and a shot whose root sublayers two departments' layers and a review layer."""
    material_io.write_material(small_material, tmp_path / "wax.usda", name="Wax")
    for name in ("review", "lookdev_b", "lookdev_a"):
        Sdf.Layer.CreateNew(str(tmp_path / f"{name}.usda")).Save()
    (tmp_path / "shot.usda").write_text(SHOT)
    return tmp_path


def author(stage, layer_name, kind, values, name):
    layer = stack.edit_layer(stage, stage.GetRootLayer().realPath.replace("shot.usda", f"{layer_name}.usda"),
                             stage.GetPrimAtPath("/Wax"))
    path = stack.add_op(stage, layer, stage.GetPrimAtPath("/Wax"), kind, values, name=name)
    stage_io.save_layer(layer)
    return path


def build_look(shot):
    """Department A: a range reduction and an albedo tint; B: a paint; review: A's first op off;
    a variant set `look` with a `soft` look adding a blur (and a `plain` one adding nothing)."""
    stage = Usd.Stage.Open(str(shot / "shot.usda"))
    author(stage, "lookdev_a", "adjust", {"subedit:target": "range", "subedit:scale": (0.5, 0.5, 0.5)}, "thinner")
    author(stage, "lookdev_a", "adjust", {"subedit:target": "albedo", "subedit:scale": (1.1, 1.0, 0.9)}, "tint")
    author(stage, "lookdev_b", "paint", {"subedit:albedo": (0.2, 0.3, 0.7), "subedit:range": (2.0, 2.0, 2.0),
                                         "subedit:channels": ["albedo", "range"], "subedit:weight": 0.5}, "blue")
    review = Sdf.Layer.FindOrOpen(str(shot / "review.usda"))
    Sdf.CreatePrimInLayer(review, "/Wax/thinner").active = False
    review.Save()
    b = Sdf.Layer.FindOrOpen(str(shot / "lookdev_b.usda"))
    stage = Usd.Stage.Open(str(shot / "shot.usda"))
    with Usd.EditContext(stage, Usd.EditTarget(b)):
        vset = stage.GetPrimAtPath("/Wax").GetVariantSets().AddVariantSet("look")
        for look in ("plain", "soft"):
            vset.AddVariant(look)
        vset.SetVariantSelection("soft")
        with vset.GetVariantEditContext():
            prim = stage.DefinePrim("/Wax/blur", "SubEditFilterOp")
            prim.GetAttribute("subedit:filter").Set("gaussian")
            prim.GetAttribute("subedit:radius").Set(1.5)
            stage.GetPrimAtPath("/Wax").GetRelationship("subedit:edits").AddTarget(
                "/Wax/blur", Usd.ListPositionBackOfAppendList)
    b.Save()
    return Usd.Stage.Open(str(shot / "shot.usda"))


def test_stack_composes_by_list_op_rules(shot):
    """Local layers are stronger than variants (LIVRPS), and list ops apply weakest first: the variant's
    append comes first, then A's two appends, then B's; review's `active = false` keeps the target."""
    stage = build_look(shot)
    entries = stack.composed_stack(stage.GetPrimAtPath("/Wax"))
    assert [e.path for e in entries] == ["/Wax/blur", "/Wax/thinner", "/Wax/tint", "/Wax/blue"]
    assert [e.applies for e in entries] == [True, False, True, True]
    assert entries[1].layer.endswith("lookdev_a.usda") and entries[3].layer.endswith("lookdev_b.usda")
    layers = [Sdf.Layer.FindOrOpen(str(shot / f"{n}.usda")) for n in ("lookdev_a", "lookdev_b")]
    for layer in layers:  # only list ops were authored, never an explicit list
        for spec_path in ("/Wax.subedit:edits",):
            spec = layer.GetRelationshipAtPath(spec_path)
            if spec:
                assert not spec.targetPathList.isExplicit
    stage.GetPrimAtPath("/Wax").GetVariantSet("look").SetVariantSelection("plain")
    assert [e.path for e in stack.composed_stack(stage.GetPrimAtPath("/Wax"))] == [
        "/Wax/thinner", "/Wax/tint", "/Wax/blue"]


def test_bake_equals_applying_the_ops_by_hand(shot, small_material):
    stage = build_look(shot)
    result = bake.bake_material(stage.GetPrimAtPath("/Wax"), shot / "baked")
    ones = np.ones((small_material.height, small_material.width), np.float32)
    f32 = lambda *v: tuple(float(x) for x in np.float32(v))  # noqa: E731  (USD stores these as float)
    by_hand = ops.filter_material(small_material, ones, "gaussian", radius=1.5, amount=1.0, range_sigma=0.1,
                                  targets=("albedo", "range"))
    by_hand = ops.adjust(by_hand, ones, "albedo", scale=f32(1.1, 1.0, 0.9))
    by_hand = ops.paint(by_hand, ones, source_albedo=np.array(f32(0.2, 0.3, 0.7)),
                        source_range=np.array(f32(2.0, 2.0, 2.0)), weight=0.5, channels=("albedo", "range"))
    by_hand = ops.finish(by_hand)
    for name in ("albedo", "range", "shape"):
        assert np.array_equal(getattr(result.material, name), getattr(by_hand, name)), name
    assert np.array_equal(textures.read_rgb(result.files[material_io.ALBEDO]), by_hand.albedo)
    assert result.ops == ["/Wax/blur", "/Wax/tint", "/Wax/blue"] and not result.cached


def test_bake_cache_reuses_unchanged_materials(shot):
    stage = build_look(shot)
    first = bake.bake_material(stage.GetPrimAtPath("/Wax"), shot / "baked")
    again = bake.bake_material(stage.GetPrimAtPath("/Wax"), shot / "baked")
    assert again.cached and np.array_equal(again.material.albedo, first.material.albedo)
    stage.GetPrimAtPath("/Wax/tint").GetAttribute("subedit:scale").Set((2.0, 1.0, 1.0))
    changed = bake.bake_material(stage.GetPrimAtPath("/Wax"), shot / "baked")
    assert not changed.cached and not np.array_equal(changed.material.albedo, first.material.albedo)


def test_baked_profiles_stay_symmetric_and_decaying(shot):
    stage = build_look(shot)
    material = bake.bake_material(stage.GetPrimAtPath("/Wax"), shot / "baked").material
    phat = material.log_profiles()
    r = np.linspace(0, material.max_radius, 50)
    p = profile.eval_profile(phat[2, 3][:, None, :], r[None, :], material.max_radius)
    assert np.all(np.diff(p, axis=-1) <= 1e-12 * p[..., :1])
    a, b = phat[1, 1], phat[4, 6]
    assert np.array_equal(profile.bssrdf(a, b, r[:, None], 12.0), profile.bssrdf(b, a, r[:, None], 12.0))


def test_cli_edit_edits_bake(shot):
    base = (shot / "wax.usda").read_bytes()
    added = run_subedit("edit", shot / "shot.usda", "--layer", shot / "lookdev_a.usda", "--material", "/Wax",
                        "--json", "adjust", "--target", "range", "--scale", "0.7", "--scribble", "1,1=1",
                        "--scribble", "6,4=0")
    assert added.returncode == 0, added.stderr
    assert json.loads(added.stdout)["authored"] == "/Wax/adjust1"
    added = run_subedit("edit", shot / "shot.usda", "--layer", shot / "lookdev_b.usda", "--material", "/Wax",
                        "filter", "--filter", "unsharp", "--radius", "1", "--amount", "0.5")
    assert added.returncode == 0, added.stderr
    off = run_subedit("edit", shot / "shot.usda", "--layer", shot / "review.usda", "--material", "/Wax",
                      "--disable", "/Wax/adjust1")
    assert off.returncode == 0, off.stderr
    listing = json.loads(run_subedit("edits", shot / "shot.usda", "--json").stdout)["/Wax"]
    assert [(e["path"], e["applies"]) for e in listing] == [("/Wax/adjust1", False), ("/Wax/filter1", True)]
    assert listing[0]["layer"].endswith("lookdev_a.usda")
    baked = run_subedit("bake", shot / "shot.usda", "-o", shot / "out", "--json")
    assert baked.returncode == 0, baked.stderr
    files = json.loads(baked.stdout)["/Wax"]
    assert all((shot / "out").joinpath(p).exists() for p in (files["albedo"], files["range"], files["shape"]))
    assert (shot / "wax.usda").read_bytes() == base  # the base layer is never touched
    checked = run_subedit("check", shot / "shot.usda")
    assert checked.returncode == 0, checked.stdout


def _layer_bytes(shot):
    return {p.name: p.read_bytes() for p in shot.glob("*.usda")}


@pytest.mark.parametrize("op_args,message", [
    (["adjust", "--target", "range", "--scribble", "50,2=1"], "/Wax/adjust1"),
    (["paint", "--source", "material", "--source-material", "/Nope"], "/Wax/paint1"),
    (["adjust", "--target", "shape", "--knot-scale", "1,2,3"], "/Wax/adjust1"),
    (["adjust", "--target", "nonsense"], "invalid choice"),
])
def test_cli_bad_ops_write_nothing(shot, op_args, message):
    before = _layer_bytes(shot)
    result = run_subedit("edit", shot / "shot.usda", "--layer", shot / "lookdev_a.usda", "--material", "/Wax",
                         *op_args)
    assert result.returncode == 2 and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
    assert _layer_bytes(shot) == before


def test_cli_mask_of_the_wrong_size(shot, small_material):
    textures.write_exr(shot / "mask.exr", np.ones((3, 3, 1), np.float32), ["Y"])
    before = _layer_bytes(shot)
    result = run_subedit("edit", shot / "shot.usda", "--layer", shot / "lookdev_a.usda", "--material", "/Wax",
                         "adjust", "--target", "albedo", "--mask", "./mask.exr")
    assert result.returncode == 2 and "/Wax/adjust1" in result.stderr and "mask" in result.stderr
    assert _layer_bytes(shot) == before


def test_cli_refuses_the_base_layer_and_foreign_layers(shot):
    base = run_subedit("edit", shot / "shot.usda", "--layer", shot / "wax.usda", "--material", "/Wax",
                       "adjust", "--target", "albedo")
    assert base.returncode == 2 and "never the base" in base.stderr
    foreign = run_subedit("edit", shot / "shot.usda", "--layer", shot / "other.usda", "--material", "/Wax",
                          "adjust", "--target", "albedo")
    assert foreign.returncode == 2 and "--add-sublayer" in foreign.stderr
    assert not (shot / "other.usda").exists()


def test_bake_reports_a_bad_op_by_prim(shot):
    layer = Sdf.Layer.FindOrOpen(str(shot / "lookdev_a.usda"))
    stage = Usd.Stage.Open(str(shot / "shot.usda"))
    with Usd.EditContext(stage, Usd.EditTarget(layer)):
        op = stage.DefinePrim("/Wax/odd", "SubEditFilterOp")
        op.GetAttribute("subedit:filter").Set("median")  # not an allowed token
        stage.GetPrimAtPath("/Wax").GetRelationship("subedit:edits").AddTarget("/Wax/odd")
    layer.Save()
    result = run_subedit("bake", shot / "shot.usda", "-o", shot / "out")
    assert result.returncode == 2 and "/Wax/odd" in result.stderr
    assert not (shot / "out" / "Wax_albedo.exr").exists()


def test_op_schemas_are_registered():
    registry = Usd.SchemaRegistry()
    for name in stack.OP_TYPES.values():
        definition = registry.FindConcretePrimDefinition(name)
        assert definition is not None, name
        assert "subedit:strength" in definition.GetPropertyNames()
        assert "subedit:selectSigma" in definition.GetPropertyNames()
    assert analytic is not None


def test_add_sublayer_inserts_into_the_shot_but_never_the_base(shot, tmp_path):
    added = run_subedit("edit", shot / "shot.usda", "--layer", shot / "fx.usda", "--material", "/Wax",
                        "--add-sublayer", "adjust", "--target", "albedo", "--scale", "0.9")
    assert added.returncode == 0, added.stderr
    shot_layer = Sdf.Layer.FindOrOpen(str(shot / "shot.usda"))
    assert shot_layer.subLayerPaths[0] == "fx.usda"
    base = (shot / "wax.usda").read_bytes()
    refused = run_subedit("edit", shot / "wax.usda", "--layer", shot / "fx2.usda", "--material", "/Wax",
                          "--add-sublayer", "adjust", "--target", "albedo")
    assert refused.returncode == 2 and "not rewritten" in refused.stderr
    assert (shot / "wax.usda").read_bytes() == base and not (shot / "fx2.usda").exists()


def test_library_names_no_flag_when_the_layer_is_not_a_sublayer(shot):
    """The library says what is wrong with the layer; the CLI adds its flag (test_cli_refuses_... above)."""
    stage = Usd.Stage.Open(str(shot / "shot.usda"))
    with pytest.raises(stack.NotInLayerStackError, match="not a sublayer of .*shot.usda; add it to the stage's") as err:
        stack.edit_layer(stage, shot / "other.usda", stage.GetPrimAtPath("/Wax"))
    assert "--" not in str(err.value) and err.value.layer == str(shot / "other.usda")


def test_every_op_type_of_the_schema_is_registered():
    """Each concrete SubEditOp type of the schema has an apply function, and OP_TYPES lists exactly those."""
    base = Tf.Type.FindByName(tokens.OP_BASE)
    op_types = {name for name in tokens.CONCRETE_TYPES if Tf.Type.FindByName(name).IsA(base)}
    assert {kind.schema_type for kind in registry.registered()} == op_types == set(stack.OP_TYPES.values())
    assert stack.OP_TYPES == {"adjust": tokens.ADJUST_OP, "paint": tokens.PAINT_OP, "paste": tokens.PASTE_OP,
                              "filter": tokens.FILTER_OP}


def test_ops_are_looked_up_by_schema_type():
    stage = Usd.Stage.CreateInMemory()
    for name, schema_type in stack.OP_TYPES.items():
        kind = registry.lookup(stage.DefinePrim(f"/{name}", schema_type))
        assert kind is not None and (kind.name, kind.schema_type) == (name, schema_type)
    assert registry.lookup(stage.DefinePrim("/Thing", "Xform")) is None
    assert registry.lookup(stage.DefinePrim("/Future", "SubEditFutureOp")) is None  # unknown to USD: no Tf type


def test_an_unregistered_op_type_is_reported_by_prim(small_material):
    stage = Usd.Stage.CreateInMemory()
    with pytest.raises(InputError, match="^/Future: unknown op type SubEditFutureOp$"):
        bake.apply_op(stage.DefinePrim("/Future", "SubEditFutureOp"), small_material)


def test_only_op_schema_types_register():
    with pytest.raises(SchemaError, match="not a registered SubEditOp"):
        registry.register_op("api", tokens.MATERIAL_API, lambda *args: None)
    with pytest.raises(SchemaError, match="'adjust' is taken by SubEditAdjustOp"):
        registry.register_op("adjust", tokens.FILTER_OP, lambda *args: None)
    assert stack.OP_TYPES == {kind.name: kind.schema_type for kind in registry.registered()}  # nothing changed


def _plain(value):
    return value if isinstance(value, (bool, int, float, str)) else tuple(value)


def test_unauthored_parameters_read_the_schema_fallbacks():
    """OpParams falls back to tokens.FALLBACKS, which is what USD itself returns for an unauthored attribute."""
    stage = Usd.Stage.CreateInMemory()
    typed = params.OpParams(stage.DefinePrim("/Blur", tokens.FILTER_OP), tokens.FILTER_OP)
    bare = params.OpParams(stage.DefinePrim("/Bare"), tokens.FILTER_OP)  # a typeless prim: no attributes at all
    for name, fallback in tokens.FALLBACKS[tokens.FILTER_OP].items():
        assert _plain(typed.value(name)) == fallback == bare.value(name), name
    assert typed.value(tokens.MASK) is None and bare.array(tokens.SCRIBBLE_VALUES) is None


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_op_flags_are_named_after_their_schema_properties():
    """Each op flag (but --scribble) authors the property it is named after, and no other option shares one's name."""
    parser = argparse.ArgumentParser()
    edit_tool.add_arguments(parser)
    verbs = _subparsers(parser)
    assert set(verbs) == set(stack.OP_TYPES)
    every = {edit_tool.flag_dest(p) for t in stack.OP_TYPES.values() for p in tokens.PROPERTIES[t]}
    assert not {a.dest for a in parser._actions} & every
    for name, sub in verbs.items():
        # --colorspace authors USD colorSpace metadata on subedit:sourceImage, not a property (tests/test_colour.py).
        dests = {a.dest for a in sub._actions} - {"help", "scribble"} - ({"colorspace"} if name == "paste" else set())
        assert dests <= {edit_tool.flag_dest(p) for p in tokens.PROPERTIES[stack.OP_TYPES[name]]}, name
