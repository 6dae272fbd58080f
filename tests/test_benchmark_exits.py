"""The benchmark scripts end as the tools do (benchmarks/exits.py): unusable input is one line on
stderr naming the file and exit code 2, not a traceback."""

from __future__ import annotations

import ast
import json
import subprocess
import sys

import pytest
from subedit.errors import InputError

from .conftest import REPO

BENCHMARKS = REPO / "benchmarks"


def _load_exits():
    """``benchmarks/exits.py`` as a module, with ``sys.path`` as it was (its script names shadow nothing)."""
    saved = list(sys.path)
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import exits
    finally:
        sys.path[:] = saved
    return exits


exits = _load_exits()


def _script(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCHMARKS / name), *args], capture_output=True, text=True,
                          timeout=300, cwd=REPO)


def _last_statement_calls_run(path) -> bool:
    """Whether the script's ``__main__`` block exits through ``exits.run``."""
    tree = ast.parse(path.read_text())
    guard = [node for node in tree.body if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)]
    return bool(guard) and "exits.run(main" in ast.unparse(guard[-1])


def test_every_benchmark_script_exits_through_run():
    scripts = [p for p in sorted(BENCHMARKS.glob("*.py")) if p.name != "exits.py"]
    assert scripts
    assert [p.name for p in scripts if not _last_statement_calls_run(p)] == []


@pytest.mark.parametrize("error, code", [(InputError("/x.usda: stage file not found"), 2),
                                         (FileNotFoundError(2, "No such file or directory", "/x.exr"), 2),
                                         (RuntimeError("a bug"), 3),
                                         (exits.CommandFailed("subedit render", 2, "warning\nsubedit render: error: "
                                                              "/x.usda: stage file not found\n"), 2),
                                         (exits.CommandFailed("subedit render", -9, ""), 1)])
def test_run_turns_each_exception_into_one_line_and_its_code(error, code, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["benchmarks/frame.py"])

    def main() -> int:
        raise error

    assert exits.run(main) == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("benchmarks/frame.py: error: ")
    assert ("/x" in err) == (code == 2)  # the file is named where the input was at fault


def test_run_passes_the_exit_code_through_and_debug_lets_the_traceback_through(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["benchmarks/frame.py", "--debug"])
    assert exits.run(lambda: 0) == 0 and sys.argv == ["benchmarks/frame.py"]  # its parser never sees --debug
    monkeypatch.setattr(sys, "argv", ["benchmarks/frame.py", "--debug"])
    with pytest.raises(RuntimeError):
        exits.run(lambda: (_ for _ in ()).throw(RuntimeError("a bug")))


def test_a_missing_capture_is_one_line_and_exit_code_2(tmp_path):
    run = _script("ingest.py", "--capture", str(tmp_path / "missing"))
    assert run.returncode == 2
    assert run.stderr.splitlines() == [f"benchmarks/ingest.py: error: {tmp_path / 'missing'}: capture folder not found"]


def test_a_failed_subedit_command_reports_its_own_line_and_code(tmp_path):
    run = _script("frame.py", "--device", "cpu", "--shot", str(tmp_path / "missing.usda"), "--frames", "1",
                  "--out", str(tmp_path / "out"))
    assert run.returncode == 2
    assert run.stderr.strip().splitlines() == [
        f"benchmarks/frame.py: error: subedit render failed (exit code 2): subedit render: error: "
        f"{tmp_path / 'missing.usda'}: stage file not found"]


@pytest.mark.skipif(sys.platform != "linux", reason="forked processes: Linux")
def test_ingest_reads_a_capture_in_forked_processes(tmp_path):
    """``ingest.py --processes``: every image read by the workers of each count (the script checks their tally)."""
    run = _script("ingest.py", "--size", "12", "--pitch", "0.5", "--radius", "1.5", "--processes", "1", "3",
                  "--json", str(tmp_path / "ingest.json"))
    assert run.returncode == 0, run.stderr
    assert [line.split()[:2] for line in run.stdout.splitlines() if line.startswith("processes")] == [
        ["processes", "1"], ["processes", "3"]]
    rows = json.loads((tmp_path / "ingest.json").read_text())["processes"]
    assert [row["processes"] for row in rows] == [1, 3] and all(row["read_s"] > 0 for row in rows)
