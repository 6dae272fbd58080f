"""The codeless schema: generated files up to date, registered at import, the public names intact."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap

import pytest
import subedit
from pxr import Sdf, Tf, Usd, UsdShade
from subedit.usd import schema

from .conftest import REPO

SCHEMA_DIR = REPO / "schemas" / "subedit"

MATERIAL_PROPERTIES = {
    "subedit:albedo": ("asset", None, Sdf.VariabilityVarying),
    "subedit:range": ("asset", None, Sdf.VariabilityVarying),
    "subedit:shape": ("asset", None, Sdf.VariabilityVarying),
    "subedit:segments": ("int", 24, Sdf.VariabilityUniform),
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
