"""The library's layering: each subpackage imports only from its own layer or lower ones, and
``subedit.model`` imports with every heavy dependency blocked (docs/design.md section 8)."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

from .conftest import REPO

LIBRARY = REPO / "python" / "subedit"

#: Rank of each part of the library; a module may import parts of lower rank and its own part.
#: ``testing`` sits above everything and nothing imports it.
LAYERS = {
    "errors": 0,
    "model": 1, "cores": 1,
    "io": 2, "kernels": 2,
    "capture": 3, "usd": 3,
    "simulate": 4, "fit": 4, "edit": 4, "mesh": 4,
    "render": 5, "export": 5,
    "review": 6, "farm": 6,
    "testing": 7,
}
HEAVY = ("warp", "pxr", "OpenImageIO", "PyOpenColorIO", "pymeshlab", "MaterialX", "distributed", "openjd")
#: The heavy packages each part may import directly (numpy, scipy and the standard library are
#: open to all); anything else it reaches through a lower layer.
HEAVY_ALLOWED = {
    "errors": set(), "cores": set(), "model": set(), "capture": set(), "simulate": set(), "fit": set(),
    "io": {"OpenImageIO", "PyOpenColorIO"},
    "kernels": {"warp"},
    "usd": {"pxr"},
    "edit": {"pxr"},
    "mesh": {"pxr", "pymeshlab"},
    "render": {"pxr", "warp", "OpenImageIO"},
    "review": {"pxr", "OpenImageIO"},
    "export": {"pxr", "MaterialX"},
    "farm": {"pxr", "warp", "OpenImageIO", "distributed", "openjd"},
    "testing": set(HEAVY),
}


def _part(module: str) -> str:
    """``subedit.fit.solver`` -> ``fit``; the package's own ``__init__`` -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(path: Path, root: Path = LIBRARY) -> str:
    rel = path.relative_to(root.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: Path, root: Path = LIBRARY) -> list[tuple[int, str]]:
    """Every module a file imports (absolute dotted names, relative imports resolved), with line numbers."""
    module = _module_name(path, root)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            found.append((node.lineno, target))
            # ``from . import fit`` imports the subpackage ``fit``
            found += [(node.lineno, f"{target}.{alias.name}") for alias in node.names
                      if root.parent.joinpath(*target.split("."), alias.name).is_dir()]
    return found


def layer_violations(root: Path = LIBRARY) -> list[str]:
    """Imports that break the layering rule, as ``file:line: what``."""
    problems = []
    for path in sorted(root.rglob("*.py")):
        module = _module_name(path, root)
        own = _part(module)
        if own == "__init__":
            continue  # the package root registers the schema and exports the model's value type
        rank = LAYERS.get(own)
        if rank is None:
            problems.append(f"{path}: {module} is in no layer (add {own!r} to LAYERS)")
            continue
        for line, target in _imports(path, root):
            top = target.split(".")[0]
            if top == "subedit":
                other = _part(target)
                if other == "__init__" or other == own:
                    continue
                if other not in LAYERS or LAYERS[other] >= rank:
                    problems.append(f"{path}:{line}: {own} (layer {rank}) imports {target} "
                                    f"(layer {LAYERS.get(other, '?')})")
            elif top in HEAVY and top not in HEAVY_ALLOWED[own]:
                problems.append(f"{path}:{line}: {own} (layer {rank}) imports {top}")
    return problems


def test_every_module_imports_only_its_own_or_lower_layers():
    assert layer_violations() == []


def test_the_layering_check_catches_a_violation(tmp_path):
    """A model module importing USD, and an io module importing the renderer, are both reported."""
    fake = tmp_path / "subedit"
    (fake / "model").mkdir(parents=True)
    (fake / "io").mkdir()
    (fake / "model" / "bad.py").write_text("from pxr import Usd\nfrom . import profile\n")
    (fake / "io" / "bad.py").write_text("from ..render import shot\nfrom ..model import profile\n")
    problems = layer_violations(fake)
    assert len(problems) == 2
    assert any("model (layer 1) imports pxr" in p for p in problems)
    assert any("io (layer 2) imports subedit.render" in p for p in problems)


def test_the_library_never_imports_its_testing_helpers():
    users = [f"{path}:{line}" for path in LIBRARY.rglob("*.py") if _part(_module_name(path)) != "testing"
             for line, target in _imports(path) if target.startswith("subedit.testing")]
    assert users == []


BLOCKED = textwrap.dedent("""
    import importlib.abc, sys
    BLOCKED = {blocked!r}
    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"blocked: {{name}}")
            return None
    sys.meta_path.insert(0, Block())
    import pkgutil, subedit.model
    for info in pkgutil.iter_modules(subedit.model.__path__, "subedit.model."):
        importlib.import_module(info.name)
    from subedit.model import analytic
    material = analytic.demo_material(width=4, height=3, seed=1)
    print("model ok", material.width, sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED))
""")


def _run_blocked(blocked: tuple[str, ...], python_path: Path = REPO / "python") -> subprocess.CompletedProcess:
    code = BLOCKED.format(blocked=set(blocked))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={"PYTHONPATH": str(python_path), "PATH": "/usr/bin:/bin"})


def test_model_imports_with_the_heavy_packages_blocked():
    result = _run_blocked(HEAVY)
    assert result.returncode == 0, result.stderr
    assert "model ok 4 []" in result.stdout


def test_the_blocked_import_check_can_fail(tmp_path):
    """A copy of the library whose profile module imports Warp fails the same check."""
    shutil.copytree(LIBRARY, tmp_path / "subedit", ignore=shutil.ignore_patterns("__pycache__"))
    profile = tmp_path / "subedit" / "model" / "profile.py"
    profile.write_text(profile.read_text().replace("import numpy as np\n", "import numpy as np\nimport warp\n", 1))
    result = _run_blocked(HEAVY, tmp_path)
    assert result.returncode != 0 and "blocked: warp" in result.stderr
