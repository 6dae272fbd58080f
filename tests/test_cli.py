"""The `subedit` command: verbs, help, version, and the demo job end to end at a tiny size."""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle
import subprocess
import sys

import pytest
from subedit.errors import InputError, OptionError, SubEditError
from subedit_tools import cli

from .conftest import REPO, run_subedit


def test_help_lists_verbs_and_exit_codes():
    result = run_subedit("--help")
    assert result.returncode == 0
    assert "check" in result.stdout and "exit codes:" in result.stdout
    verb = run_subedit("check", "--help")
    assert verb.returncode == 0 and "--json" in verb.stdout


def test_version():
    result = run_subedit("--version")
    assert result.returncode == 0 and result.stdout.startswith("subedit ")


def test_unknown_verb_is_a_usage_error():
    result = run_subedit("frobnicate")
    assert result.returncode == 2 and "invalid choice" in result.stderr


def test_demo_chain_runs_end_to_end_at_a_tiny_size(tmp_path):
    """examples/demo.py --tiny: simulate, fit, mesh, shot, edits, review, bake, render and check, as
    `make demo` runs them; the outputs exist, the shot checks clean, and each edit changed the image
    (after differs from before, the review's disabled op brings part of it back)."""
    import numpy as np
    import OpenImageIO as oiio

    out = tmp_path / "demo"
    result = subprocess.run([sys.executable, str(REPO / "examples" / "demo.py"), str(out), "--tiny"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "fit error" in result.stdout and "Timings:" in result.stdout
    for name in ("shot.usda", "shot_assembly.usda", "lookdev_a.usda", "lookdev_b.usda", "review.usda",
                 "material/yellow_wax.usda", "bunny.usda", "renders/review.0003.exr", "renders/review.0002.png",
                 "review/index.html", "review/report.json"):
        assert (out / name).is_file(), name
    assert run_subedit("check", out / "shot.usda").returncode == 0

    def pixels(name):
        return oiio.ImageBuf(str(out / "renders" / name)).get_pixels(oiio.FLOAT)

    before, after, review = pixels("before.exr"), pixels("after.exr"), pixels("review.0001.exr")
    assert before.shape == (48, 64, 3) and before.max() > 0
    assert np.abs(after - before).max() > 0.01 * before.max()
    assert 0 < np.abs(review - before).sum() < np.abs(after - before).sum()


def test_input_errors_are_value_errors():
    """Callers that catch ValueError for bad arguments catch the library's InputError too."""
    with pytest.raises(ValueError, match="bad value"):
        raise InputError("bad value")
    assert issubclass(InputError, SubEditError)


def test_option_errors_are_named_by_their_flag():
    """The library names an option by its field; the tool names it by the flag whose dest it is."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--lambda", dest="lam", type=float)
    parser.add_argument("--max-radius", type=float)
    flags = cli.option_flags(parser)
    assert flags == {"help": "--help", "lam": "--lambda", "max_radius": "--max-radius"}
    error = OptionError("lam", -1.0, "must be >= 0")
    assert str(error) == "lam -1.0: must be >= 0"
    assert cli.error_message(error, flags) == "--lambda -1.0: must be >= 0"
    assert cli.error_message(OptionError("tol", 2.0, "must lie in (0, 1)"), flags) == "tol 2.0: must lie in (0, 1)"
    assert cli.error_message(InputError("x.usda: not found"), flags) == "x.usda: not found"
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.option, copy.value, copy.problem, str(copy)) == ("lam", -1.0, "must be >= 0", str(error))


def test_the_library_leaves_process_wide_settings_alone():
    """Importing the Warp and pymeshlab users changes neither Warp's log level nor file descriptors."""
    code = ("import os, warp as wp; level = wp.config.log_level; fds = (os.fstat(1), os.fstat(2)); "
            "import subedit.kernels.device, subedit.mesh.prep, subedit.fit, subedit.simulate.montecarlo; "
            "print(wp.config.log_level == level, (os.fstat(1), os.fstat(2)) == fds)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.split() == ["True", "True"]


def test_native_stdout_goes_to_stderr_for_the_block(capfd):
    print("before", flush=False)  # buffered: must come out before the switch, on stdout
    with cli.native_stdout_to_stderr():
        os.write(1, b"native\n")
    os.write(1, b"after\n")
    out, err = capfd.readouterr()
    assert (out, err) == ("before\nafter\n", "native\n")


def test_quiet_warp_sets_and_restores_the_log_level():
    import warp as wp

    level = wp.config.log_level
    with cli.quiet_warp("cpu"):
        assert wp.config.log_level == wp.LOG_WARNING
    assert wp.config.log_level == level


@pytest.mark.parametrize("value,text", [(24, "24"), (0.01, "0.01"), (1e-4, "1e-4"), (1.0, "1"), (10_000, "10000"),
                                        (0.25, "0.25"), (2.5e-7, "2.5e-7"), ("cpu", "cpu"), (None, "None")])
def test_defaults_are_shown_as_written(value, text):
    assert cli.shown(value) == text


def _parsed(*argv: str) -> dict:
    from subedit_tools.main import build_parser

    return vars(build_parser({argv[0]}).parse_args(argv))


def test_flag_defaults_come_from_the_library():
    """Every default a verb's flags take is the one its options dataclass or library function writes."""
    from subedit.fit import FitOptions
    from subedit.mesh import prep
    from subedit.render.shot import RenderOptions
    from subedit.simulate import montecarlo

    fit_args = _parsed("fit", "cap", "-o", "x.usda")
    assert {k: fit_args[k] for k in ("segments", "lam", "max_radius", "weights", "tol", "max_iters", "device",
                                 "forward", "ior", "shape_refinement", "far_nodes")} == \
        {k: v for k, v in dataclasses.asdict(FitOptions()).items() if k in fit_args}
    render_args = _parsed("render", "shot.usda")
    assert {k: v for k, v in dataclasses.asdict(RenderOptions()).items() if k in render_args} == \
        {k: render_args[k] for k in ("resolution", "device", "dome_samples", "area_samples", "cutoff")}
    mesh_args = _parsed("mesh", "in.obj", "-o", "out.usda", "--edge-length", "1")
    simulate_args = _parsed("simulate", "jade", "-o", "cap")
    for args, function, names in ((mesh_args, prep.prepare_mesh, ("uv", "units", "scale")),
                                  (simulate_args, montecarlo.simulate_capture, ("photons", "beams", "seed", "device"))):
        assert {k: args[k] for k in names} == {k: v for k, v in cli.option_defaults(function).items() if k in names}


def test_add_option_names_the_flag_after_the_field():
    @dataclasses.dataclass
    class Options:
        max_steps: int = 7
        ratio: float = 1e-3

    parser = argparse.ArgumentParser()
    cli.add_option(parser, Options, "max_steps", "steps (default {default})")
    cli.add_option(parser, Options, "ratio", "ratio (default {default})", flag="--r")
    assert vars(parser.parse_args([])) == {"max_steps": 7, "ratio": 1e-3}
    assert parser.parse_args(["--max-steps", "3", "--r", "0.5"]).max_steps == 3
    assert "steps (default 7)" in parser.format_help() and "ratio (default 1e-3)" in parser.format_help()
