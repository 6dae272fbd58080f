"""``subedit review`` (subedit.review): the report's ops, layers and states, toggle and layer renders
against the renderer, difference maps confined to selections, ``--against``, bad input, and the
page in a real headless browser; on ``cpu`` at 48 x 48 pixels."""

from __future__ import annotations

import html
import json
import math
import os
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd
from subedit.errors import InputError
from subedit.io import colour, textures
from subedit.render import shot as render_shot
from subedit.review import difference, maps, report, variants
from subedit.testing import browser, shots
from subedit.usd import scene

from .conftest import REPO, run_subedit

OPTIONS = render_shot.RenderOptions(resolution=(shots.PIXELS, shots.PIXELS))
FRAMES = [1.0, 3.0]


@pytest.fixture(scope="module")
def reviewed(tmp_path_factory):
    """The review shot reviewed at frames 1 and 3: (shot, review folder, report)."""
    folder = tmp_path_factory.mktemp("review")
    shot = shots.build_shot(folder / "shot")
    out = folder / "review"
    result = report.review_stage(shot, out, report.ReviewOptions(frames=FRAMES, render=OPTIONS))
    return shot, out, result


def _exr(path: Path) -> np.ndarray:
    pixels, names, _ = textures.read_exr(path)
    return textures.select_channels(path, pixels, names, ["R", "G", "B"])


def _ops(result: dict) -> dict[str, dict]:
    return {Path(op["prim"]).name: op for op in result["materials"][0]["ops"]}


# ----------------------------------------------------------------------------- the report


def test_report_lists_every_op_with_its_layer_and_state(reviewed):
    shot, out, result = reviewed
    assert json.loads((out / "report.json").read_text()) == json.loads(json.dumps(result))
    ops = _ops(result)
    assert list(ops) == ["Warm", "Thin", "Blue"]
    assert [(o["type"], o["department"], o["state"]) for o in ops.values()] == [
        ("SubEditAdjustOp", "lookdev_a", "applies"), ("SubEditAdjustOp", "lookdev_a", "disabled"),
        ("SubEditPaintOp", "lookdev_b", "applies")]
    assert Path(ops["Thin"]["state_layer"]).name == "review.usda"
    assert ops["Warm"]["state_layer"] is None
    assert ops["Warm"]["parameters"]["subedit:scale"] == pytest.approx([1.0, 0.6, 0.3])
    assert ops["Warm"]["parameters"]["subedit:target"] == "albedo"
    layers = result["materials"][0]["layers"]
    assert [(lay["department"], [Path(p).name for p in lay["ops"]]) for lay in layers] == [
        ("assembly", []), ("lookdev_a", ["Warm", "Thin"]), ("lookdev_b", ["Warm", "Thin", "Blue"]),
        ("review", ["Warm", "Blue"])]
    # Every image the report names exists in the folder, and every path is relative to it.
    named = [v for v in _walk(result) if isinstance(v, str) and v.endswith((".png", ".exr"))]
    assert named and all(not os.path.isabs(p) and (out / p).is_file() for p in named)
    assert (out / "contact_sheet.png").is_file()
    assert result["frames"] == FRAMES and len(result["final"]["frames"]) == 2


def _walk(value):
    """Every leaf of the report but the ops' parameters (an op's mask is an input, not a review image)."""
    if isinstance(value, dict):
        for k, v in value.items():
            if k != "parameters":
                yield from _walk(v)
    elif isinstance(value, list):
        for v in value:
            yield from _walk(v)
    else:
        yield value


def test_the_disabled_ops_toggle_is_the_final_render(reviewed):
    _, out, result = reviewed
    thin = _ops(result)["Thin"]
    for entry, final in zip(thin["frames"], result["final"]["frames"], strict=True):
        assert entry["changed_fraction"] == 0.0 and entry["max_delta_e"] == 0.0
        np.testing.assert_array_equal(_exr(out / entry["render_without_exr"]), _exr(out / final["exr"]))
    assert thin["texture_maps"] is None


def _pixel_mm() -> tuple[np.ndarray, np.ndarray]:
    """Centres of the pixels on the plane (mm): the camera looks down on the whole plane."""
    centres = (np.arange(shots.PIXELS) + 0.5) * shots.PLANE_MM / shots.PIXELS
    x, y = np.meshgrid(centres, shots.PLANE_MM - centres)
    return x, y


def _distance_to_block(block: tuple[slice, slice]) -> np.ndarray:
    """Distance (mm) of each pixel centre from the plane region of a texel block."""
    texel = shots.PLANE_MM / shots.TEXELS
    rows, cols = block
    x0, x1 = cols.start * texel, cols.stop * texel
    y0, y1 = shots.PLANE_MM - rows.stop * texel, shots.PLANE_MM - rows.start * texel
    x, y = _pixel_mm()
    dx = np.maximum(0.0, np.maximum(x0 - x, x - x1))
    dy = np.maximum(0.0, np.maximum(y0 - y, y - y1))
    return np.hypot(dx, dy)


@pytest.mark.parametrize("name, block", [("Warm", shots.WARM_BLOCK), ("Blue", shots.BLUE_BLOCK)])
def test_an_ops_difference_is_confined_to_its_selection(reviewed, name, block):
    """Its pixels change (Delta E > JND over the selected block) and nothing changes farther from the
    block than the largest scattering range plus one mesh diagonal (the camera interpolates the
    vertices' radiance over a triangle; vertices are 1 mm apart)."""
    _, out, result = reviewed
    op = _ops(result)[name]
    assert op["changed_fraction"] > 0 and op["max_delta_e"] > difference.JND
    lab = difference.DisplayLab(colour.builtin())
    final = _exr(out / result["final"]["frames"][0]["exr"])
    without = _exr(out / op["render_without_exr"])
    d = difference.difference(without, final, lab)
    assert d.changed_fraction == pytest.approx(op["changed_fraction"])
    distance = _distance_to_block(block)
    # Both renders come from the same kernels on the same points; pixels nothing reaches are equal to
    # float32 rounding, far below 0.01 Delta E.
    reach = 7.05 + math.sqrt(2.0)  # the wax's largest range (mm) plus a mesh diagonal
    assert d.delta_e[distance > reach].max(initial=0.0) < 0.01
    # Most of the block changes visibly (the paint leaves texels already near its colour, a blue vein, alone).
    assert np.mean(d.delta_e[distance == 0] > difference.JND) > 0.5
    # The selection map shows the op's mask: the top colour of the legend on the block, the bottom one off it.
    png = textures.read_exr(out / op["selection"])[0][..., :3]
    factor = -(-maps.MIN_WIDTH // shots.TEXELS)  # texels are enlarged by a whole factor to the legend's width
    centres = png[factor // 2:shots.TEXELS * factor:factor, factor // 2:shots.TEXELS * factor:factor]
    inside = np.zeros((shots.TEXELS, shots.TEXELS), bool)
    inside[block] = True
    for where, colour_ in ((inside, maps.SEQUENTIAL[-1]), (~inside, maps.SEQUENTIAL[0])):
        np.testing.assert_allclose(centres[where], np.broadcast_to(colour_, centres[where].shape), atol=1 / 255)


def test_layer_renders_equal_the_stage_rendered_with_stronger_layers_muted(reviewed):
    shot, out, result = reviewed
    layers = result["materials"][0]["layers"]
    stage = Usd.Stage.Open(str(shot))
    stack_layers = [lay.identifier for lay in reversed(stage.GetLayerStack(includeSessionLayers=False))]
    for i, entry in enumerate(layers[:-1]):
        stronger = [ident for ident in stack_layers[stack_layers.index(entry["layer"]) + 1:]
                    if ident != stage.GetRootLayer().identifier]
        stage.MuteAndUnmuteLayers(stronger, [ident for ident in stage.GetMutedLayers() if ident not in stronger])
        frame = render_shot.render_scene(scene.load_scene(stage, Usd.TimeCode(1.0), require_materials=True),
                                         OPTIONS)
        review = _exr(out / entry["frames"][0]["exr"])
        np.testing.assert_allclose(review, frame.image.rgb, rtol=1e-6, atol=1e-7 * frame.image.rgb.max(),
                                   err_msg=f"layer step {i + 1} ({entry['department']})")
    np.testing.assert_array_equal(_exr(out / layers[-1]["frames"][0]["exr"]),
                                  _exr(out / result["final"]["frames"][0]["exr"]))


def test_frames_follow_the_animated_light(reviewed):
    _, out, result = reviewed
    first, last = (_exr(out / f["exr"]) for f in result["final"]["frames"])
    assert not np.allclose(first, last)  # the sun tilts by 50 degrees: the plane darkens
    assert float(last.mean()) < float(first.mean())


def test_an_animated_strength_is_reviewed_at_each_frames_time(tmp_path):
    """An op whose strength goes 0 -> 1 over frames 1-3: at frame 1 it does nothing, so its toggle is
    the final render and the final render is the base one (bit for bit: a strength of 0 blends
    exactly), while at frame 3 it darkens the final render; each frame's entry records the strength."""
    shot = shots.build_assembly(tmp_path / "shot")
    shots.add_layer(shot, "lookdev")
    shots.author(shot, "lookdev", [("Dim", "adjust", {"subedit:target": "albedo",
                                                      "subedit:scale": Gf.Vec3f(0.5, 0.5, 0.5)})])
    layer = Sdf.Layer.FindOrOpen(str(shot.with_name("lookdev.usda")))
    stage = Usd.Stage.Open(str(shot))
    with Usd.EditContext(stage, Usd.EditTarget(layer)):
        strength = stage.GetPrimAtPath(f"{shots.MATERIAL}/Dim").GetAttribute("subedit:strength")
        strength.Set(0.0, 1.0)
        strength.Set(1.0, 3.0)
    layer.Save()
    out = tmp_path / "review"
    result = report.review_stage(shot, out, report.ReviewOptions(frames=FRAMES, render=OPTIONS))
    (op,) = _ops(result).values()
    assert [f["parameters"]["subedit:strength"] for f in op["frames"]] == [0.0, 1.0]
    base = [_exr(out / f["exr"]) for f in result["base"]["frames"]]
    final = [_exr(out / f["exr"]) for f in result["final"]["frames"]]
    without = [_exr(out / f["render_without_exr"]) for f in op["frames"]]
    np.testing.assert_array_equal(final[0], base[0])
    np.testing.assert_array_equal(without[0], final[0])
    np.testing.assert_array_equal(without[1], base[1])  # the op alone switched off: the base material
    lit = base[1][..., :3] > 1e-3
    # Albedo x 0.5 everywhere: the final render is darker wherever light scatters (about half).
    ratio = final[1][..., :3][lit] / base[1][..., :3][lit]
    assert 0.3 < float(np.median(ratio)) < 0.7


def test_states_name_the_layer_that_set_them(tmp_path):
    """Inactive (``active = false``), removed (a delete list op) and missing (a target with no prim) ops
    are listed with the layer whose opinion gives their state; no evaluation or render is needed."""
    shot = shots.build_shot(tmp_path / "shot")
    notes = shots.add_layer(shot, "notes")
    stage = Usd.Stage.Open(str(shot))
    material = stage.GetPrimAtPath(shots.MATERIAL)
    with Usd.EditContext(stage, Usd.EditTarget(Sdf.Layer.FindOrOpen(notes.identifier))):
        stage.GetPrimAtPath(f"{shots.MATERIAL}/Warm").SetActive(False)
        material.GetRelationship("subedit:edits").RemoveTarget(Sdf.Path(f"{shots.MATERIAL}/Blue"))
        material.GetRelationship("subedit:edits").AddTarget(Sdf.Path(f"{shots.MATERIAL}/Gone"))
    ops = {Path(op.path).name: op for op in variants.describe_ops(material)}
    assert {name: op.state for name, op in ops.items()} == {
        "Warm": "inactive", "Thin": "disabled", "Gone": "missing", "Blue": "removed"}
    assert {name: Path(op.state_layer).name if op.state_layer else None for name, op in ops.items()} == {
        "Warm": "notes.usda", "Thin": "review.usda", "Gone": None, "Blue": "notes.usda"}
    assert Path(ops["Blue"].layer).name == "lookdev_b.usda" and ops["Blue"].type_name == "SubEditPaintOp"


# ----------------------------------------------------------------------------- --against


def test_against_reports_the_changed_parameter_and_the_added_op(reviewed, tmp_path):
    shot, _, _ = reviewed
    newer = shots.copy_shot(shot, tmp_path / "v2")
    layer = Sdf.Layer.FindOrOpen(str(newer.with_name("lookdev_a.usda")))
    layer.GetAttributeAtPath(f"{shots.MATERIAL}/Warm.subedit:scale").default = Gf.Vec3f(1.0, 0.8, 0.3)
    layer.Save()
    shots.author(newer, "lookdev_b", [("Soften", "filter", {"subedit:filter": "gaussian", "subedit:radius": 1.0})])
    result = run_subedit("review", newer, "-o", tmp_path / "out", "--against", shot, "--resolution", "48x48",
                         "--json")
    assert result.returncode == 0, result.stderr
    against = json.loads(result.stdout)["against"]
    assert against["layers"] == {"added": [], "removed": []}
    ops = against["materials"][0]["ops"]
    assert [o["prim"] for o in ops["added"]] == [f"{shots.MATERIAL}/Soften"] and ops["removed"] == []
    assert len(ops["changed"]) == 1 and set(ops["changed"][0]) == {"prim", "parameters"}
    change = ops["changed"][0]
    assert change["prim"] == f"{shots.MATERIAL}/Warm" and list(change["parameters"]) == ["subedit:scale"]
    assert change["parameters"]["subedit:scale"] == [pytest.approx([1.0, 0.6, 0.3]), pytest.approx([1.0, 0.8, 0.3])]
    assert against["changed_fraction"] > 0
    assert (tmp_path / "out" / against["render"]).is_file() and (tmp_path / "out" / against["difference"]).is_file()


# ----------------------------------------------------------------------------- bad input


def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path):
    plain = shots.build_assembly(tmp_path / "plain")  # a SubEdit material without ops
    out = tmp_path / "out"
    result = run_subedit("review", plain, "-o", out, "--resolution", "48x48")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"subedit review: error: {plain}: no SubEdit material has edit ops to review"]
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["plain"]
    with pytest.raises(InputError, match="/Shot/Camera: not a SubEdit material"):
        report.review_stage(plain, out, report.ReviewOptions(materials=["/Shot/Camera"]))
    with pytest.raises(InputError, match="/Shot/Looks/Wax: the material has no edit ops"):
        report.review_stage(plain, out, report.ReviewOptions(materials=[shots.MATERIAL]))
    stage = Usd.Stage.Open(str(plain))
    stage.GetPrimAtPath("/Shot/Camera").SetActive(False)
    stage.GetRootLayer().Export(str(tmp_path / "plain" / "nocam.usda"))
    with pytest.raises(InputError, match="the stage has no camera"):
        report.review_stage(tmp_path / "plain" / "nocam.usda", out)
    with pytest.raises(InputError, match="/Shot/Nowhere: camera not found"):
        report.review_stage(plain, out, report.ReviewOptions(camera="/Shot/Nowhere"))
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    with pytest.raises(InputError, match="notes: exists and is not a review"):
        report.review_stage(plain, tmp_path / "notes")
    assert not out.exists() and (tmp_path / "notes" / "todo.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes", "plain"]


# ----------------------------------------------------------------------------- the colour science


def test_delta_e_2000_matches_sharmas_test_data():
    """Pairs 1, 7, 13, 17, 25 and 33 of Sharma, Wu and Dalal (2005), Table 1 (4 decimals published)."""
    pairs = [((50.0, 2.6772, -79.7751), (50.0, 0.0, -82.7485), 2.0425),
             ((50.0, 0.0, 0.0), (50.0, -1.0, 2.0), 2.3669),
             ((50.0, 2.49, -0.001), (50.0, -2.49, 0.0009), 7.1792),
             ((50.0, 2.5, 0.0), (73.0, 25.0, -18.0), 27.1492),
             ((60.2574, -34.0099, 36.2677), (60.4626, -34.1751, 39.4387), 1.2644),
             ((2.0776, 0.0795, -1.135), (0.9033, -0.0636, -0.5514), 0.9082)]
    lab1, lab2, expected = (np.array([p[k] for p in pairs]) for k in range(3))
    np.testing.assert_allclose(difference.delta_e_2000(lab1, lab2), expected, atol=5e-5)
    np.testing.assert_allclose(difference.delta_e_2000(lab2, lab1), expected, atol=5e-5)  # symmetric
    assert difference.delta_e_2000(lab1, lab1).max() == 0.0


def test_display_lab_of_white_and_grey():
    """Through the built-in config's un-tone-mapped sRGB view, display white is L* 100 and neutral."""
    lab = difference.DisplayLab(colour.builtin(), "sRGB - Display", "Un-tone-mapped")
    white, grey = lab.lab(np.array([[[1.0, 1.0, 1.0], [0.18, 0.18, 0.18]]], np.float32))[0]
    np.testing.assert_allclose(white, [100.0, 0.0, 0.0], atol=0.05)
    # Linear 0.18 encodes to 0.4614 on the sRGB curve, i.e. back to Y = 0.18: L* = 49.5.
    np.testing.assert_allclose(grey, [49.50, 0.0, 0.0], atol=0.05)


def test_legend_scales():
    assert [maps.nice_limit(v) for v in (0.37, 3.1, 11.0, 0.0)] == [0.5, 5.0, 20.0, 1.0]
    scale = maps.Scale(-1.0, 1.0, "x", diverging=True)
    np.testing.assert_allclose(maps.colourise(np.array([-5.0, 0.0, 5.0]), scale),
                               maps.DIVERGING[[0, 5, 10]])


# ----------------------------------------------------------------------------- the page in a browser

#: The harness loads the report in a frame and writes what it finds into its own DOM, which
#: ``--dump-dom`` prints once the page (frame and images included) has loaded.
HARNESS = """<!DOCTYPE html><html><body><pre id="result">pending</pre>
<iframe id="report" src="REPORT" width="1200" height="900"></iframe>
<script>
const errors = [];
window.addEventListener("error", e => errors.push(String(e.message || e)));
document.getElementById("report").addEventListener("load", () => {
  try {
    const doc = document.getElementById("report").contentDocument;
    const images = Array.from(doc.images).map(img => ({src: img.getAttribute("src"), complete: img.complete,
                                                        width: img.naturalWidth}));
    const ops = Array.from(doc.querySelectorAll(".op-prim")).map(e => e.textContent);
    document.getElementById("result").textContent = JSON.stringify({title: doc.title, images, ops, errors});
  } catch (e) {
    document.getElementById("result").textContent = JSON.stringify({failure: String(e)});
  }
});
</script></body></html>"""


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links, self.images = [], []

    def handle_starttag(self, tag, attrs):
        self.links += [value for key, value in attrs if key in ("src", "href")]
        self.images += [value for key, value in attrs if tag == "img" and key == "src"]


def _in_browser(index: Path, harness: Path) -> tuple[dict, list[str]]:
    """What the harness found in ``index`` (title, images, ops, errors), and the console lines Chromium logged."""
    harness.write_text(HARNESS.replace("REPORT", index.as_uri()))
    # The harness reads the report's frame (file access across files); console messages go to stderr.
    dom = browser.dump_dom(harness, ["--allow-file-access-from-files", "--enable-logging=stderr", "--v=0"])
    assert dom.returncode == 0, dom.stderr[-2000:]
    start = dom.stdout.index('<pre id="result">') + len('<pre id="result">')
    found = json.loads(html.unescape(dom.stdout[start:dom.stdout.index("</pre>", start)]))
    return found, [line for line in dom.stderr.splitlines() if ":CONSOLE" in line]


@pytest.mark.skipif(browser.chromium() is None, reason="Chromium is not installed (/usr/bin/chromium): `make test` "
                    "installs Debian's package when run as root; otherwise `apt-get install chromium`")
def test_report_page_in_headless_chromium(reviewed, tmp_path):
    """index.html loads without errors, every image loads, the page lists every op; a screenshot is kept
    in build/test-output/review_page.png. A copy with one image missing is caught by the same check."""
    shot, out, result = reviewed
    page = (out / "index.html").read_text()
    links = _Links()
    links.feed(page)
    assert links.links and all("://" not in link and not link.startswith("/") for link in links.links)
    assert all((out / link).is_file() for link in links.links)
    found, console = _in_browser(out / "index.html", tmp_path / "harness.html")
    assert "failure" not in found and found["errors"] == [] and console == []
    assert found["title"] == "Review of shot.usda"
    assert [img["src"] for img in found["images"]] == links.images and len(links.images) > 20
    broken = [img["src"] for img in found["images"] if not (img["complete"] and img["width"] > 0)]
    assert broken == []
    assert found["ops"] == [op["prim"] for op in result["materials"][0]["ops"]]

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / links.images[0]).unlink()
    found, _ = _in_browser(copy / "index.html", tmp_path / "harness_copy.html")
    assert [img["src"] for img in found["images"] if not img["width"] > 0] == [links.images[0]]

    screenshot = REPO / "build" / "test-output" / "review_page.png"
    shot_run = browser.screenshot(out / "index.html", screenshot, 1200, 2400)
    assert shot_run.returncode == 0 and screenshot.stat().st_size > 10_000, shot_run.stderr[-2000:]
