"""Hostile and careless use of every verb (issue 17): one line on stderr and exit 2 for bad input and
environment, exit 3 for internal errors, never a traceback; concurrent edits all survive; the
package installs into any environment and its schema is visible to USD processes that never
import subedit (docs/design.md sections 6.5 and 7.8)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import subedit
from pxr import Sdf, Tf, Usd
from subedit.io import textures
from subedit.usd import material_io
from subedit_tools import main as subedit_main

from .conftest import REPO, run_subedit

SHOT = """#usda 1.0
(
    subLayers = [@./edit.usda@, @./wax.usda@]
)
"""


@pytest.fixture
def scene(tmp_path, small_material) -> Path:
    """A material layer, an empty edit layer and a shot that sublayers both."""
    material_io.write_material(small_material, tmp_path / "wax.usda", name="Wax")
    Sdf.Layer.CreateNew(str(tmp_path / "edit.usda")).Save()
    (tmp_path / "shot.usda").write_text(SHOT)
    return tmp_path


def manifest(folder: Path, text: str | None = None, **fields) -> Path:
    """A capture folder whose manifest is ``text``, or a valid one-image manifest with ``fields`` changed."""
    folder.mkdir(parents=True, exist_ok=True)
    if text is None:
        data = {"format": "subedit-capture", "version": 1, "width": 4, "height": 4, "pixel_pitch_mm": 1.0,
                "max_radius_mm": 1.0, "channels": ["R", "G", "B"],
                "images": [{"file": "img0.exr", "beams": [[1, 1]]}], **fields}
        textures.write_rgb(folder / "img0.exr", np.ones((4, 4, 3), np.float32))
        text = json.dumps(data)
    (folder / "manifest.json").write_text(text)
    return folder


def _edit(s: Path, *rest: str) -> list:
    return ["edit", s / "shot.usda", "--layer", s / "edit.usda", "--material", "/Wax", *rest]


def _broken_sublayer(s: Path) -> list:
    (s / "broken.usda").write_text('#usda 1.0\n(\n    subLayers = [@./wax.usda@]\n)\ndef "X" { int a = "text" }\n')
    (s / "top.usda").write_text("#usda 1.0\n(\n    subLayers = [@./broken.usda@]\n)\n")
    return ["check", s / "top.usda"]


def _not_usd(s: Path) -> list:
    (s / "junk.usda").write_bytes(b"\x00\xffnot a layer at all")
    return ["edit", s / "shot.usda", "--layer", s / "junk.usda", "--material", "/Wax", "--add-sublayer",
            "adjust", "--target", "albedo", "--scale", "0.5"]


def _dev_zero_mask(s: Path) -> list:
    layer = Sdf.Layer.FindOrOpen(str(s / "edit.usda"))
    stage = Usd.Stage.Open(str(s / "shot.usda"))
    with Usd.EditContext(stage, Usd.EditTarget(layer)):
        op = stage.DefinePrim("/Wax/Masked", "SubEditAdjustOp")
        op.GetAttribute("subedit:target").Set("albedo")
        op.GetAttribute("subedit:mask").Set(Sdf.AssetPath("/dev/zero"))
        stage.GetPrimAtPath("/Wax").GetRelationship("subedit:edits").AddTarget(op.GetPath())
    layer.Save()
    return ["bake", s / "shot.usda", "-o", s / "out"]


#: (case, argv from the scene folder, exit code, what the one line must say). Every family of the issue:
#: overwrites, unbounded sizes, non-regular assets, USD errors, deep nesting, layer paths, NaN options.
CASES = [
    ("fit over a capture's manifest", lambda s: ["fit", manifest(s / "cap"), "-o", s / "cap" / "manifest.json"],
     2, "manifest.json: a material layer must be"),
    ("fit over a shot layer", lambda s: ["fit", manifest(s / "cap"), "-o", s / "shot.usda"],
     2, "shot.usda: exists and is not a SubEdit material layer"),
    ("fit --segments 100000", lambda s: ["fit", manifest(s / "cap"), "-o", s / "m.usda", "--segments", "100000"],
     2, "--segments 100000: at most 128"),
    ("fit --max-radius nan", lambda s: ["fit", manifest(s / "cap"), "-o", s / "m.usda", "--max-radius", "nan"],
     2, "--max-radius nan: must be positive"),
    ("fit --lambda nan", lambda s: ["fit", manifest(s / "cap"), "-o", s / "m.usda", "--lambda", "nan"],
     2, "--lambda nan"),
    ("manifest nested 200000 deep", lambda s: ["fit", manifest(s / "deep", "[" * 200_000 + "]" * 200_000),
                                              "-o", s / "m.usda"], 2, "nested too deeply"),
    ("manifest width 1e9", lambda s: ["fit", manifest(s / "wide", width=1_000_000_000), "-o", s / "m.usda"],
     2, "manifest.json"),
    ("manifest ./x and x", lambda s: ["fit", manifest(s / "dup", images=[{"file": "img0.exr", "beams": [[1, 1]]},
                                                                       {"file": "./img0.exr", "beams": [[2, 2]]}]),
                                      "-o", s / "m.usda"], 2, "listed twice"),
    ("render --resolution 40000x40000", lambda s: ["render", s / "shot.usda", "-o", s / "r.exr",
                                                   "--resolution", "40000x40000"], 2, "40000x40000"),
    ("edit filter --radius 1e9", lambda s: _edit(s, "filter", "--filter", "gaussian", "--radius", "1e9"),
     2, "larger than the 8x6 texture"),
    ("--layer is a folder", lambda s: ["edit", s / "shot.usda", "--layer", s, "--material", "/Wax",
                                       "adjust", "--target", "albedo"], 2, "must be a USD layer"),
    ("--layer is a .txt", lambda s: ["edit", s / "shot.usda", "--layer", s / "notes.txt", "--material", "/Wax",
                                     "adjust", "--target", "albedo"], 2, "notes.txt: --layer must be a USD layer"),
    ("--layer is not USD", _not_usd, 2, "junk.usda"),
    ("check with a broken sublayer", _broken_sublayer, 2, ""),
    ("bake hashes /dev/zero", _dev_zero_mask, 2, "/dev/zero: asset is not a regular file"),
    ("missing stage", lambda s: ["check", s / "nope.usda"], 2, "nope.usda: stage file not found"),
]


@pytest.mark.parametrize("case,argv,code,message", CASES, ids=[c[0] for c in CASES])
def test_hostile_input_is_one_line(scene, capfd, case, argv, code, message):
    """Each case in-process through main(): its exit code, one line naming the problem, no traceback."""
    args = [str(a) for a in argv(scene)]
    returned = subedit_main.main(args)
    out, err = capfd.readouterr()
    lines = [line for line in err.splitlines() if line.startswith("subedit ")]
    assert returned == code, err
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err


def test_failed_edit_leaves_no_new_layer(scene):
    new = scene / "new_edit.usda"
    result = run_subedit("edit", scene / "shot.usda", "--layer", new, "--material", "/Wax", "--add-sublayer",
                         "filter", "--filter", "gaussian", "--radius", "1e9")
    assert result.returncode == 2 and not new.exists() and "Traceback" not in result.stderr
    assert (scene / "shot.usda").read_text() == SHOT


def test_internal_errors_are_exit_3_and_environment_errors_exit_2(monkeypatch, capfd, scene):
    from subedit_tools import check

    (scene / "notes.txt").write_text("not a layer\n")
    with pytest.raises(Tf.ErrorException) as usd_error:  # USD's own error, escaping a tool: its first message
        Usd.Stage.Open(str(scene / "notes.txt"))
    for exc, code, said in [(ZeroDivisionError("bug"), 3, "internal error ZeroDivisionError: bug (rerun with --debug"),
                            (MemoryError(), 2, "not enough memory"),
                            (PermissionError(13, "Permission denied", "/x/y.usda"), 2, "/x/y.usda: Permission denied"),
                            (RecursionError(), 2, "nested too deeply"),
                            (usd_error.value, 2, "USD: Cannot determine file format for @")]:
        def boom(args, exc=exc):
            raise exc
        monkeypatch.setattr(check, "run", boom)
        assert subedit_main.main(["check", str(scene / "shot.usda")]) == code
        err = capfd.readouterr().err
        assert err.count("\n") == 1 and said in err and "Traceback" not in err and "Error in" not in err
    with pytest.raises(ZeroDivisionError):  # --debug lets it through, with its traceback
        monkeypatch.setattr(check, "run", lambda args: 1 / 0)
        subedit_main.main(["check", str(scene / "shot.usda"), "--debug"])
    assert "internal error (a bug)" in subedit_main.build_parser([]).format_help()


@pytest.fixture
def read_only(tmp_path, small_material):
    """A scene on a read-only file system (a tmpfs remounted read-only as root, else a chmod 555 folder)."""
    folder = tmp_path / "ro"
    folder.mkdir()
    mounted = os.geteuid() == 0 and subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", folder],
                                                   capture_output=True).returncode == 0
    if os.geteuid() == 0 and not mounted:
        pytest.skip("root without mount: permissions would not stop writes")
    material_io.write_material(small_material, folder / "wax.usda", name="Wax")
    Sdf.Layer.CreateNew(str(folder / "edit.usda")).Save()
    (folder / "shot.usda").write_text(SHOT)
    if mounted:
        subprocess.run(["mount", "-o", "remount,ro", folder], check=True)
    else:
        folder.chmod(0o555)
    yield folder
    if mounted:
        subprocess.run(["umount", "-l", folder], check=False)
    else:
        folder.chmod(0o755)


def test_read_only_folders_are_one_line(read_only, capfd):
    for argv, said in [(_edit(read_only, "adjust", "--target", "albedo", "--scale", "0.5"), "cannot lock layer"),
                       (["bake", read_only / "shot.usda", "-o", read_only / "out"], "out")]:
        assert subedit_main.main([str(a) for a in argv]) == 2
        err = capfd.readouterr().err
        assert err.count("\n") == 1 and said in err and "Traceback" not in err


def test_concurrent_edits_all_survive(scene):
    """Four edits of one layer at once: each holds the layer's lock while it reads, authors and saves."""
    count = 4
    procs = [subprocess.Popen([sys.executable, "-m", "subedit_tools.main", *map(str, _edit(
        scene, "--name", f"op{i}", "adjust", "--target", "albedo", "--scale", "0.9"))],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(count)]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    stage = Usd.Stage.Open(str(scene / "shot.usda"))
    targets = stage.GetPrimAtPath("/Wax").GetRelationship("subedit:edits").GetTargets()
    assert sorted(str(t) for t in targets) == [f"/Wax/op{i}" for i in range(count)]


def test_version():
    result = run_subedit("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"subedit {subedit.__version__}"


# --------------------------------------------------------------------------- the schema outside subedit

PROBE = textwrap.dedent("""
    import json, sys
    from pxr import Tf, Usd
    stage = Usd.Stage.Open(sys.argv[1])
    material, op = stage.GetPrimAtPath("/Wax"), stage.GetPrimAtPath("/Wax/Darker")
    registry = Usd.SchemaRegistry()
    print(json.dumps({
        "api": registry.FindAppliedAPIPrimDefinition("SubEditMaterialAPI") is not None,
        "applied": material.HasAPI("SubEditMaterialAPI"),
        "op_type": not Tf.Type.FindByName("SubEditOp").isUnknown,
        "op_is_a": op.IsA(Tf.Type.FindByName("SubEditOp")),
        "ops": sorted(n for n in ("SubEditAdjustOp", "SubEditPaintOp", "SubEditPasteOp", "SubEditFilterOp")
                      if registry.FindConcretePrimDefinition(n) is not None),
        "imported_subedit": "subedit" in sys.modules}))
""")


def test_schema_is_known_to_a_python_that_never_imports_subedit(scene):
    """`subedit env` gives the PXR_PLUGINPATH_NAME that registers the schema in any USD process."""
    stage = Usd.Stage.Open(str(scene / "shot.usda"))
    stage.SetEditTarget(Usd.EditTarget(Sdf.Layer.FindOrOpen(str(scene / "edit.usda"))))
    stage.DefinePrim("/Wax/Darker", "SubEditAdjustOp")
    stage.GetEditTarget().GetLayer().Save()
    env = json.loads(run_subedit("env", "--json", check=True).stdout)
    assert Path(env["plugin_dir"], "plugInfo.json").is_file()
    clean = {k: v for k, v in os.environ.items() if k not in ("PXR_PLUGINPATH_NAME", "PYTHONPATH")}
    probe = [sys.executable, "-I", "-c", PROBE, str(scene / "shot.usda")]
    seen = json.loads(subprocess.run(probe, capture_output=True, text=True, check=True,
                                     env={**clean, "PXR_PLUGINPATH_NAME": env["PXR_PLUGINPATH_NAME"]}).stdout)
    assert seen == {"api": True, "applied": True, "op_type": True, "op_is_a": True, "imported_subedit": False,
                    "ops": ["SubEditAdjustOp", "SubEditFilterOp", "SubEditPaintOp", "SubEditPasteOp"]}
    unseen = json.loads(subprocess.run(probe, capture_output=True, text=True, check=True, env=clean).stdout)
    assert unseen["api"] is False and unseen["ops"] == []  # what a user gets without it
    shell = run_subedit("env", check=True, env={"PXR_PLUGINPATH_NAME": "/studio/plugins"}).stdout
    assert shell.strip() == f"export PXR_PLUGINPATH_NAME={env['plugin_dir']}:/studio/plugins"


def _fresh_checkout(tmp_path: Path) -> Path:
    """The repository's tracked files (with this checkout's changes), as a fresh clone has them: no .venv."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True,
                           text=True, check=True).stdout.split()
    clone = tmp_path / "clone"
    for name in files:
        if (REPO / name).is_file():
            (clone / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, clone / name)
    return clone


def _venv_with_dependencies(path: Path) -> Path:
    """A new virtual environment (no pip: this one's drives it) that sees this environment's
    dependencies but not its subedit, as a user's own environment would have them."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", path], check=True, capture_output=True)
    python = path / "bin" / "python"
    site = Path(subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    deps = path / "deps"
    deps.mkdir()
    ours = Path(subedit.__file__).resolve().parents[1]
    for entry in ours.iterdir():
        if not entry.name.startswith(("subedit", "_distutils", "distutils-", "pip", "setuptools", "__")):
            (deps / entry.name).symlink_to(entry)
    (site / "deps.pth").write_text(f"{deps}\n")
    return python


@pytest.mark.skipif(shutil.which("git") is None or not (REPO / ".git").exists(), reason="needs the git checkout")
def test_pip_install_and_editable_install_from_a_fresh_clone_into_any_venv(tmp_path):
    """`pip install .` then `pip install -e .` from a fresh clone (no .venv, no build folders made by
    make) into another environment: the command runs and finds its schema plugin each time."""
    clone = _fresh_checkout(tmp_path)
    python = _venv_with_dependencies(tmp_path / "env")
    for editable in (False, True):
        result = subprocess.run([sys.executable, "-m", "pip", "--python", python, "install", "--quiet", "--no-deps",
                                 *(["-e"] if editable else []), str(clone)], capture_output=True, text=True)
        assert result.returncode == 0, result.stderr[-3000:]
        assert not (clone / ".venv").exists()
        version = subprocess.run([tmp_path / "env" / "bin" / "subedit", "--version"], capture_output=True,
                                 text=True)
        assert version.returncode == 0 and version.stdout.strip() == f"subedit {subedit.__version__}", version.stderr
        where = subprocess.run([python, "-c", "import subedit; from subedit.usd import schema; "
                                "print(subedit.__file__, schema.plugin_dir())"], capture_output=True, text=True,
                               cwd=tmp_path)
        module, plugin = where.stdout.split()
        assert Path(module).is_relative_to(clone if editable else tmp_path / "env"), (editable, where.stdout)
        assert Path(plugin, "generatedSchema.usda").is_file()


def test_meshes_without_uvs_are_named_in_a_warning(tmp_path, capfd):
    """A mesh bound to a SubEdit material without primvars:st: one warning line naming it (stderr and
    --json), and the image is what the warning says, the material's texel at st (0, 0) everywhere
    (bit for bit the render of the mesh with every st authored (0, 0))."""
    from pxr import UsdGeom, Vt
    from subedit.testing import scenes

    shot = Path(scenes.animated_shot(tmp_path / "shot", (1, 1), count=6))
    stage = Usd.Stage.Open(str(shot))
    st = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Plane")).GetPrimvar("st")
    st.Set(Vt.Vec2fArray.FromNumpy(np.zeros((36, 2), np.float32)))
    stage.GetRootLayer().Export(str(shot.with_name("zero_st.usda")))
    UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Plane")).RemovePrimvar("st")
    stage.GetRootLayer().Save()
    images = {}
    for name in ("shot", "zero_st"):
        code = subedit_main.main(["render", str(shot.with_name(f"{name}.usda")), "-o", str(tmp_path / f"{name}.exr"),
                                  "--resolution", "12x12", "--json"])
        out, err = capfd.readouterr()
        assert code == 0, err
        warned = [line for line in err.splitlines() if "no UVs" in line]
        record = json.loads(out)["frames"][0]["warnings"]
        if name == "shot":
            assert len(warned) == 1 and "subedit render: warning: 1 mesh(es) bound to a SubEdit material have no " \
                "UVs (primvars:st)" in warned[0] and warned[0].endswith(": /Plane") and "st (0, 0)" in warned[0]
            assert [w for w in record if "no UVs" in w] == [warned[0].removeprefix("subedit render: warning: ")]
        else:
            assert warned == [] and not any("no UVs" in w for w in record)
        images[name] = textures.read_exr(tmp_path / f"{name}.exr")[0]
    assert np.array_equal(images["shot"], images["zero_st"])
