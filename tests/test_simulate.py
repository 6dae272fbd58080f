"""The material library and `subedit simulate`: every sample simulates at a small size and ingests."""

from __future__ import annotations

import json

import numpy as np
import pytest
from subedit import capture
from subedit.errors import InputError, OptionError
from subedit.simulate import montecarlo, volumes
from subedit_tools.simulate import parse_settings

from .conftest import run_subedit


@pytest.mark.parametrize("name", sorted(volumes.LIBRARY))
def test_every_library_material_simulates_and_ingests(tmp_path, name):
    entry = volumes.library_entry(name)
    volume = entry.volume(12, 10, pitch=0.5)
    assert volume.depth == pytest.approx(entry.depth)
    stats = montecarlo.simulate_capture(volume, tmp_path / "cap", 12, 10, pixel_pitch=0.5, max_radius=1.5,
                                        photons=40, beams="stride:3", seed=2, provenance={"material": name})
    assert stats.photons == stats.beams * 3 * 40 == sum(stats.outcomes.values())
    tensor = capture.ingest(tmp_path / "cap")
    assert tensor.rd.shape[0] == 120 and tensor.captured.sum() == stats.beams
    assert np.all(np.isfinite(tensor.rd[tensor.valid]))
    manifest = json.loads((tmp_path / "cap" / "manifest.json").read_text())
    assert manifest["simulator"]["material"] == name and manifest["simulator"]["outcomes"] == stats.outcomes


def test_library_defaults_follow_the_paper():
    sizes = {name: entry.size for name, entry in volumes.LIBRARY.items()}
    assert sizes["yellow-wax"] == (110, 110) and sizes["jade"] == (260, 260) and sizes["chessboard"] == (222, 222)
    assert sizes["blue-wax"] == (88, 232) and sizes["artificial-stone"] == (108, 108)
    assert volumes.library_entry("two-material").volume().shape == (32, 64, 64)


def test_library_volumes_hold_their_constituents():
    stone = volumes.library_entry("artificial-stone").volume(40, 40)
    assert set(np.unique(stone.labels)) == {0, 1, 2}
    wall = volumes.library_entry("blocking-wall").volume(16, 8)
    assert wall.voxel_size[0] == pytest.approx(wall.voxel_size[1] / 2)  # the wall is half a texel thick
    assert wall.sigma_a.max() == pytest.approx(volumes.WALL.sigma_a[0])


def test_settings_override_coefficients():
    settings = parse_settings(["sigma_s=1,2,3", "sigma_a=0.1", "g=0.5", "ior=1.3", "depth=4"])
    volume = volumes.library_entry("homogeneous").volume(4, 4, settings=settings)
    assert np.allclose(volume.sigma_s[0, 0, 0], [1, 2, 3]) and np.allclose(volume.sigma_a[0, 0, 0], 0.1)
    assert (volume.g, volume.ior, volume.depth) == (0.5, 1.3, pytest.approx(4.0))


@pytest.mark.parametrize("pairs,message", [
    (["colour=1"], "KEY one of"), (["sigma_s=a"], "not a number"), (["sigma_a=1,2"], "one or three"),
    (["g=0.1,0.2"], "one value"), (["depth=0"], "'depth=0': must be positive"), (["ior"], "KEY=VALUE"),
    (["sigma_a=-1"], "'sigma_a=-1': needs three finite non-negative"),
])
def test_bad_settings_are_rejected(pairs, message):
    with pytest.raises(InputError, match=message):
        parse_settings(pairs)


@pytest.mark.parametrize("values,field", [({"depth": 0.0}, "depth"), ({"sigma_s": (1.0, -1.0, 1.0)}, "sigma_s"),
                                          ({"sigma_a": (1.0, 2.0)}, "sigma_a")])
def test_settings_name_the_bad_setting(values, field):
    with pytest.raises(OptionError) as info:
        volumes.Settings(**values)
    assert info.value.option == field and "--" not in str(info.value)


def test_unknown_material_lists_the_library():
    with pytest.raises(InputError, match="known: yellow-wax"):
        volumes.library_entry("marble")


def test_simulated_capture_is_deterministic(tmp_path):
    volume = volumes.library_entry("two-material").volume(8, 8, pitch=0.5)
    for name in ("a", "b"):
        montecarlo.simulate_capture(volume, tmp_path / name, 8, 8, 0.5, 1.0, photons=30, seed=9)
    a, b = capture.ingest(tmp_path / "a"), capture.ingest(tmp_path / "b")
    assert np.array_equal(a.rd, b.rd) and np.array_equal(a.valid, b.valid)


def test_cli_list_and_json_summary(tmp_path):
    listing = run_subedit("simulate", "--list")
    assert listing.returncode == 0
    assert all(name in listing.stdout for name in volumes.LIBRARY)
    result = run_subedit("simulate", "chessboard", "-o", tmp_path / "cap", "--size", "9x7", "--pitch", "0.5",
                         "--max-radius", "1", "--photons", "20", "--beams", "stride:2", "--seed", "3", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert {"images", "beams", "photons", "seconds", "photons_per_second", "device"} <= set(summary)
    assert summary["device"] == "cpu" and summary["photons"] == summary["beams"] * 60
    assert capture.read_manifest(tmp_path / "cap").width == 9


@pytest.mark.parametrize("args,message", [
    (["nosuch", "-o", "x"], "unknown material"),
    (["homogeneous", "-o", "x", "--set", "g=2"], "g = 2.0 must lie in"),
    (["homogeneous", "-o", "x", "--device", "cuda"], "not available"),
    (["homogeneous"], "needs MATERIAL and -o"),
    (["homogeneous", "-o", "x", "--photons", "-5"], "--photons -5: must be at least 1"),
    (["homogeneous", "-o", "x", "--pitch", "-0.2"], "--pitch -0.2: must be positive"),
    (["homogeneous", "-o", "x", "--pitch", "0"], "--pitch 0: must be positive"),
    (["homogeneous", "-o", "x", "--max-radius", "nan"], "--max-radius nan: must be positive"),
])
def test_cli_bad_input_exits_2(tmp_path, args, message):
    result = run_subedit("simulate", *args)
    assert result.returncode == 2 and message in result.stderr
    assert "Traceback" not in result.stderr
