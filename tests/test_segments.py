"""``subedit fit --segments auto``: the fewest segments whose average error is within the tolerance of n = 24."""

from __future__ import annotations

import dataclasses
import json

import pytest
from pxr import Usd
from subedit import capture, fit
from subedit.errors import OptionError
from subedit.fit import segments
from subedit.model import analytic
from subedit.simulate import volumes

from .conftest import run_subedit

DENSE_A = volumes.Medium(sigma_s=(3.0, 3.5, 4.0), sigma_a=(0.8, 1.2, 2.0))
DENSE_B = volumes.Medium(sigma_s=(4.0, 3.0, 3.0), sigma_a=(2.0, 1.2, 0.8))


@pytest.fixture(scope="module")
def truth():
    """A 12 x 10 two-medium material stored with 24 segments, at a 2 mm radius (exact in-model data)."""
    weight = analytic.marble_pattern(10, 12, seed=2)
    return analytic.blended_material(weight, DENSE_A, DENSE_B, max_radius=2.0, pixel_pitch=0.25, segments=24)


#: In-model data sample Rd at pixel centres: the paper's centre model and log least squares are its
#: exact forward model and objective (docs/design.md section 2.8), so n = 24 reproduces it.
IN_MODEL = fit.FitOptions(forward="centre", weights="uniform")


@pytest.fixture(scope="module")
def choice(truth):
    return segments.choose_segments(capture.exact_stencil(truth), IN_MODEL, tolerance=2.0, exhaustive=True)


def test_the_smallest_n_within_tolerance_is_kept(choice):
    """Every n is fitted (exhaustive); the kept one is within (1 + T) e_24 and every smaller one is not."""
    errors = {t.segments: t.error for t in choice.trials}
    assert sorted(errors) == [4, 6, 8, 12, 16, 24]
    assert errors[choice.segments] <= choice.limit
    assert all(errors[n] > choice.limit for n in errors if n < choice.segments)
    assert choice.segments < 24  # a tolerance of 200 % admits fewer segments on this smooth material
    assert choice.result.material.segments == choice.segments
    assert choice.trials[0].texture_bytes > choice.trials[1].texture_bytes


def test_stopping_early_makes_the_same_choice(truth, choice):
    quick = segments.choose_segments(capture.exact_stencil(truth), IN_MODEL, tolerance=2.0)
    assert quick.segments == choice.segments
    assert [t.segments for t in quick.trials] == [24] + [n for n in segments.CANDIDATES if n <= choice.segments]


def test_zero_tolerance_keeps_24_when_every_smaller_n_is_worse(truth):
    """Exact data from a 24-segment material: fewer segments resample it, so only 24 is within T = 0, with
    the shapes on the fit's own knots. (With the shape knots chosen too, docs/design.md section 2.8, this
    noise-free capture, whose fitted error at n = 24 is 3e-5, stores best at n = 12 on 48 shape segments:
    0.00121 against n = 24 on 96, 0.00131; both far below any capture's noise.)"""
    on_n = dataclasses.replace(IN_MODEL, shape_refinement=1)
    kept = segments.choose_segments(capture.exact_stencil(truth), on_n, tolerance=0.0)
    assert kept.segments == 24 and len(kept.trials) == 1 + len(segments.CANDIDATES)


def test_a_negative_tolerance_is_refused(truth):
    with pytest.raises(OptionError, match="tolerance"):
        segments.choose_segments(capture.exact_stencil(truth), fit.FitOptions(), tolerance=-0.1)


def test_cli_auto_reports_and_records_the_choice(tmp_path, truth, choice):
    capture.generate_capture(truth, tmp_path / "cap")
    result = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "m.usda", "--segments", "auto",
                         "--tolerance", "2", "--forward", "centre", "--weights", "uniform", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["segments"] == choice.segments and summary["tolerance"] == 2.0
    assert [t["segments"] for t in summary["segments_tried"]][0] == 24
    stage = Usd.Stage.Open(str(tmp_path / "m.usda"))
    prim = stage.GetDefaultPrim()
    assert prim.GetAttribute("subedit:segments").Get() == choice.segments
    record = prim.GetCustomDataByKey("subedit:segmentChoice")
    assert record["segments"] == choice.segments and "n24" in record["tried"]
    stray = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "x.usda", "--tolerance", "0.1")
    assert stray.returncode == 2 and "--tolerance" in stray.stderr and "auto" in stray.stderr
    bad = run_subedit("fit", tmp_path / "cap", "-o", tmp_path / "x.usda", "--segments", "many")
    assert bad.returncode == 2 and "auto" in bad.stderr
