"""The codeless schema: generated files up to date, registered at import, the public names intact."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap

import pytest
import subedit
from pxr import Plug, Sdf, Tf, Usd, UsdShade
from subedit.usd import schema, tokens

from .conftest import REPO

SCHEMA_DIR = REPO / "schemas" / "subedit"
TOKENS = REPO / "python" / "subedit" / "usd" / "tokens.py"

MATERIAL_PROPERTIES = {
    "subedit:albedo": ("asset", None, Sdf.VariabilityVarying),
    "subedit:range": ("asset", None, Sdf.VariabilityVarying),
    "subedit:shape": ("asset", None, Sdf.VariabilityVarying),
    "subedit:segments": ("int", 24, Sdf.VariabilityUniform),
    "subedit:shapeSegments": ("int", 0, Sdf.VariabilityUniform),
    "subedit:maxRadius": ("float", None, Sdf.VariabilityUniform),
    "subedit:pixelPitch": ("float", None, Sdf.VariabilityUniform),
    "subedit:scale": ("float", 1.0, Sdf.VariabilityVarying),
    "subedit:ior": ("float", 1.0, Sdf.VariabilityUniform),
    "subedit:fitError": ("float3", None, Sdf.VariabilityVarying),
    "subedit:fitErrorMap": ("asset", None, Sdf.VariabilityVarying),
}
OP_PROPERTIES = {
    "subedit:enabled": ("bool", True),
    "subedit:strength": ("float", 1.0),
    "subedit:mask": ("asset", None),
    "subedit:scribblePoints": ("float2[]", None),
    "subedit:scribbleValues": ("float[]", None),
}


def usd_gen_schema(folder, *flags) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pxr.Usd.usdGenSchema", *flags, "schema.usda", "."],
                          cwd=folder, capture_output=True, text=True)


def test_generated_schema_is_up_to_date(tmp_path):
    copy = shutil.copytree(SCHEMA_DIR, tmp_path / "subedit")
    result = usd_gen_schema(copy, "--validate")
    assert result.returncode == 0, result.stdout + result.stderr


def test_stale_generated_schema_fails_validation(tmp_path):
    """The check above can fail: a property added to schema.usda but not regenerated is caught."""
    copy = shutil.copytree(SCHEMA_DIR, tmp_path / "subedit")
    source = (copy / "schema.usda").read_text()
    new_property = '    float subedit:newProperty (\n        doc = "Not generated yet."\n    )\n'
    anchor = "    uniform float subedit:ior = 1 ("
    (copy / "schema.usda").write_text(source.replace(anchor, new_property + anchor))
    result = usd_gen_schema(copy, "--validate")
    assert result.returncode != 0
    assert "validation failed" in result.stdout + result.stderr


def gen_tokens(schema_usda, tokens_py, *flags) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "schemas" / "gen_tokens.py"), *flags, str(schema_usda),
                           str(tokens_py)], capture_output=True, text=True)


def test_tokens_module_is_up_to_date():
    result = gen_tokens(SCHEMA_DIR / "schema.usda", TOKENS, "--check")
    assert result.returncode == 0, result.stdout + result.stderr


def test_stale_tokens_module_fails_the_check(tmp_path):
    """The check above can fail: a property added to schema.usda but not regenerated into tokens.py is caught."""
    source = (SCHEMA_DIR / "schema.usda").read_text()
    anchor = "    float subedit:amount = 1 ("
    new_property = '    float subedit:newProperty = 2 (\n        doc = "Not generated yet."\n    )\n'
    (tmp_path / "schema.usda").write_text(source.replace(anchor, new_property + anchor))
    stale = gen_tokens(tmp_path / "schema.usda", TOKENS, "--check")
    assert stale.returncode == 1 and "make schema" in stale.stderr
    fresh = tmp_path / "tokens.py"
    assert gen_tokens(tmp_path / "schema.usda", fresh).returncode == 0
    assert 'NEW_PROPERTY = "subedit:newProperty"' in fresh.read_text() and "NEW_PROPERTY: 2.0" in fresh.read_text()


def test_tokens_module_imports_without_usd():
    """tokens.py is plain constants: it loads with pxr blocked and without the package (no stage, no plugin)."""
    result = run_python(f"""
        import importlib.util, sys
        sys.modules["pxr"] = None
        spec = importlib.util.spec_from_file_location("tokens", {str(TOKENS)!r})
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        print(module.MATERIAL_API, module.FALLBACKS[module.FILTER_OP][module.FILTER])
    """)
    assert result.stdout.split() == ["SubEditMaterialAPI", "gaussian"], result.stderr


def _definition(name: str) -> Usd.PrimDefinition:
    registry = Usd.SchemaRegistry()
    return registry.FindConcretePrimDefinition(name) or registry.FindAppliedAPIPrimDefinition(name)


def _plain(value):
    """A USD value as tokens.py writes it: tuples for vectors and arrays."""
    return value if isinstance(value, (bool, int, float, str)) else tuple(_plain(v) for v in value)


def test_tokens_classes_are_the_plugin_types():
    plugin_types = Plug.Registry().GetPluginWithName(schema.PLUGIN_NAME).metadata["Types"]
    assert set(tokens.PROPERTIES) == set(plugin_types)
    assert all(name.startswith(tokens.CLASS_PREFIX) for name in plugin_types)
    concrete = {name for name in plugin_types if Usd.SchemaRegistry().FindConcretePrimDefinition(name)}
    assert set(tokens.CONCRETE_TYPES) == concrete


@pytest.mark.parametrize("name", [n for n in tokens.PROPERTIES if n != tokens.OP_BASE])
def test_tokens_agree_with_the_registered_definitions(name):
    """Names, fallbacks and allowed tokens of tokens.py are what USD's registered prim definitions hold."""
    definition = _definition(name)
    assert definition is not None, name
    assert set(definition.GetPropertyNames()) == set(tokens.PROPERTIES[name])
    for prop in tokens.PROPERTIES[name]:
        spec = definition.GetSchemaAttributeSpec(prop)
        if spec is None:
            assert definition.GetSchemaRelationshipSpec(prop) is not None, prop
            continue
        fallback = definition.GetAttributeFallbackValue(prop)
        # exact: tokens.py holds the float32 fallbacks widened to Python floats, as USD returns them
        assert tokens.FALLBACKS.get(name, {}).get(prop) == (None if fallback is None else _plain(fallback)), prop
        allowed = tuple(spec.allowedTokens) or (_plain(fallback) if str(spec.typeName) == "token[]" else None)
        assert tokens.ALLOWED_TOKENS.get(name, {}).get(prop) == (allowed or None), prop


def test_op_base_tokens_are_inherited_by_every_op():
    base = Tf.Type.FindByName(tokens.OP_BASE)
    for name in tokens.CONCRETE_TYPES:
        assert Tf.Type.FindByName(name).IsA(base), name
        assert tokens.PROPERTIES[name][:len(tokens.PROPERTIES[tokens.OP_BASE])] == tokens.PROPERTIES[tokens.OP_BASE]
        assert tokens.FALLBACKS[tokens.OP_BASE].items() <= tokens.FALLBACKS[name].items()


def test_installed_plugin_matches_the_source():
    for name in ("plugInfo.json", "generatedSchema.usda"):
        assert (subedit.PLUGIN_PATH / name).read_bytes() == (SCHEMA_DIR / name).read_bytes()


def test_plug_info_placeholders_are_fixed():
    text = (SCHEMA_DIR / "plugInfo.json").read_text()
    assert "@PLUG_INFO" not in text and '"Type": "resource"' in text


def test_material_api_is_single_apply_on_materials_only():
    registry = Usd.SchemaRegistry()
    api = Tf.Type.FindByName(schema.MATERIAL_API)
    assert registry.GetSchemaKind(api) == Usd.SchemaKind.SingleApplyAPI
    stage = Usd.Stage.CreateInMemory()
    material = UsdShade.Material.Define(stage, "/M").GetPrim()
    xform = stage.DefinePrim("/X", "Xform")
    assert material.CanApplyAPI(schema.MATERIAL_API)
    assert not xform.CanApplyAPI(schema.MATERIAL_API)


def test_material_api_properties_and_fallbacks():
    definition = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(schema.MATERIAL_API)
    assert set(definition.GetPropertyNames()) == {*MATERIAL_PROPERTIES, "subedit:edits"}
    for name, (type_name, fallback, variability) in MATERIAL_PROPERTIES.items():
        spec = definition.GetSchemaAttributeSpec(name)
        assert str(spec.typeName) == type_name, name
        assert spec.variability == variability, name
        assert (spec.default if spec.HasDefaultValue() else None) == fallback, name
    assert definition.GetSchemaRelationshipSpec("subedit:edits") is not None


def test_op_base_is_abstract_typed_with_its_properties():
    registry = Usd.SchemaRegistry()
    op = Tf.Type.FindByName(schema.OP_BASE)
    assert registry.GetSchemaKind(op) == Usd.SchemaKind.AbstractTyped
    assert op.IsA(Tf.Type.FindByName("UsdTyped"))
    layer = Sdf.Layer.FindOrOpen(str(subedit.PLUGIN_PATH / "generatedSchema.usda"))
    spec = layer.GetPrimAtPath("/SubEditOp")
    for name, (type_name, fallback) in OP_PROPERTIES.items():
        attr = spec.properties[name]
        assert str(attr.typeName) == type_name, name
        assert (attr.default if attr.HasDefaultValue() else None) == fallback, name


def test_every_class_and_property_has_a_brief():
    layer = Sdf.Layer.FindOrOpen(str(subedit.PLUGIN_PATH / "generatedSchema.usda"))
    for prim in layer.rootPrims:
        assert prim.customData.get("userDocBrief"), prim.path
        for prop in prim.properties:
            brief = prop.customData.get("userDocBrief", "")
            assert brief.endswith("."), prop.path


def run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True)


def test_import_after_a_stage_was_opened_fails_clearly():
    result = run_python("""
        from pxr import Usd
        Usd.Stage.CreateInMemory().DefinePrim("/X", "Xform")
        try:
            import subedit
        except Exception as exc:
            print(type(exc).__name__, exc)
    """)
    assert "SchemaError" in result.stdout
    assert "import subedit before opening any stage" in result.stdout


def test_missing_plugin_fails_clearly(tmp_path):
    """A package copy without its plugin files: import raises, and the CLI says so in one line (exit 2)."""
    package = shutil.copytree(REPO / "python" / "subedit", tmp_path / "subedit",
                              ignore=shutil.ignore_patterns("schema", "__pycache__"))
    shutil.copytree(REPO / "tools", tmp_path / "subedit_tools", ignore=shutil.ignore_patterns("__pycache__"))
    assert not (package / "schema").exists()
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    result = subprocess.run([sys.executable, "-m", "subedit_tools.main", "check", "x.usda"], cwd=tmp_path,
                            capture_output=True, text=True, env=env)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "schema plugin not found" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("name", [schema.MATERIAL_API, schema.OP_BASE])
def test_schema_is_registered_at_import(name):
    assert schema.is_registered()
    assert not Tf.Type.FindByName(name).isUnknown
