"""``subedit export``: Burley fitted per texel, the OpenPBR / MaterialX and PxrSurface networks, the shape loss."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdShade
from subedit.edit import stack
from subedit.errors import InputError
from subedit.export import burley, materialx_doc, openpbr, pxrsurface
from subedit.io import heatmaps, textures
from subedit.model import profile
from subedit.model.material import SubEditMaterial
from subedit.testing import kills
from subedit.usd import material_io, stage_io, validation

from .conftest import run_subedit

SEGMENTS = 24
#: Per channel: Burley's t = s alpha, the range alpha (mm) and the albedo A of the exact-Burley material.
T_TRUE = np.array([22.0, 30.0, 45.0])
ALPHA = np.array([3.0, 2.2, 1.4])
ALBEDO = np.array([0.82, 0.55, 0.31])


def burley_material(width: int = 5, height: int = 4) -> SubEditMaterial:
    """A material whose every profile is Burley's as the representation resolves it (annulus energies on
    the shape knots; :func:`subedit.export.burley.burley_shape`), albedo and range varying over x."""
    ramp = np.linspace(0.8, 1.2, width)[None, :, None]
    albedo = np.broadcast_to(ALBEDO * np.sqrt(ramp) / np.sqrt(1.2), (height, width, 3))
    alpha = np.broadcast_to(ALPHA * ramp, (height, width, 3))
    shape = np.broadcast_to(burley.burley_shape(T_TRUE, SEGMENTS), (height, width, 3, SEGMENTS + 1))
    return SubEditMaterial(albedo=albedo, range=alpha, shape=shape, max_radius=4.0, pixel_pitch=0.25)


def two_lobe_material(width: int = 3, height: int = 2) -> SubEditMaterial:
    """Half the energy in a sharp lobe (t = 80), half in a broad one (t = 5): no single Burley fits."""
    sharp, broad = burley.burley_shape(np.array([80.0, 5.0]), SEGMENTS)
    shape = profile.normalize_shape(0.5 * (sharp + broad))
    return SubEditMaterial(albedo=np.full((height, width, 3), 0.6), range=np.full((height, width, 3), 3.0),
                           shape=np.broadcast_to(shape, (height, width, 3, SEGMENTS + 1)), max_radius=4.0,
                           pixel_pitch=0.25)


@pytest.fixture
def burley_layer(tmp_path):
    return material_io.write_material(burley_material(), tmp_path / "burley.usda", name="Wax")


def export(source, out, target, *extra):
    result = run_subedit("export", source, "-o", out, "--to", target, "--json", *extra)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


# --------------------------------------------------------------------------- the fit


def test_burley_energy_is_the_profile_integral():
    """g(s r) is 2 pi int_0^r R r dr of the profile (checked by quadrature, away from the 1/r core)."""
    s, r = 1.7, np.linspace(0.05, 6.0, 20001)
    ring = 2.0 * np.pi * burley.burley_profile(1.0, s, r) * r
    numeric = np.concatenate([[0.0], np.cumsum(0.5 * (ring[1:] + ring[:-1]) * np.diff(r))])
    exact = burley.burley_energy(s * r) - burley.burley_energy(s * r[0])
    assert np.allclose(numeric, exact, atol=1e-7)
    assert burley.burley_energy(60.0) == pytest.approx(1.0, abs=1e-8)


def test_an_exact_burley_material_gives_back_its_albedo_and_s():
    """A within 0.5 % and s within 1 % (the issue's bounds); what is left is the tail beyond alpha, which the
    SubEdit profile keeps inside (at most 0.75 exp(-t / 3) < 0.1 % of the energy for t >= 22), and the
    float32 rounding of the stored shape; the shape loss is as small."""
    material = burley_material()
    fit = burley.fit_burley(material)
    s_true = T_TRUE / material.range
    assert np.allclose(fit.albedo, material.albedo, rtol=5e-3)
    assert np.allclose(fit.s, s_true, rtol=1e-2)
    assert np.abs(fit.s / s_true - 1).max() < 3e-3  # in fact well inside
    assert fit.shape_loss.max() < 2e-3
    assert fit.at_bound == 0


def test_the_fit_gives_blas_its_threads_back():
    """BLAS runs on one thread during the fit only (design 7.9): a caller's setting is restored."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    before = [pool["num_threads"] for pool in threadpoolctl.threadpool_info()]
    burley.fit_burley(burley_material())
    assert [pool["num_threads"] for pool in threadpoolctl.threadpool_info()] == before


def test_render_scale_divides_s():
    material = burley_material()
    scaled = burley.fit_burley(material.with_arrays(scale=2.0))
    assert np.allclose(scaled.s, burley.fit_burley(material).s / 2.0, rtol=1e-12)


def test_a_two_lobe_profile_has_a_clear_shape_loss():
    fit = burley.fit_burley(two_lobe_material())
    assert fit.shape_loss.min() > 0.05
    assert np.ptp(fit.shape_loss) < 1e-6  # every texel is the same profile


def test_the_fit_is_the_least_squares_minimum():
    """No t on a fine grid around the fitted one has a smaller weighted residual (a dense brute-force check)."""
    shape = two_lobe_material().shape[0, 0, :1].astype(np.float64)
    energy = burley.shape_annulus_energy(shape)
    t, residual = burley.fit_shape_t(energy)
    u, w = profile.shape_knots(SEGMENTS), burley.annulus_weights(SEGMENTS)
    grid = t[0] * np.exp(np.linspace(-0.5, 0.5, 4001))
    brute = (w * (energy - np.diff(burley.burley_energy(grid[:, None] * u), axis=1)) ** 2).sum(axis=1)
    assert residual[0] <= brute.min() * (1 + 1e-9)
    assert abs(np.log(grid[np.argmin(brute)] / t[0])) < 2.5e-4  # the grid's spacing


def test_annulus_energies_hold_near_flat_segments():
    """The annulus energies against a long-double evaluation of the same closed form (its series near d = 0),
    for log steps d between knots of 1e-9 (the series), 1e-3 to 1e-2 (where E2's numerator cancels to d^2 / 2:
    formed as ratio d - (ratio - 1) it loses at most 2 eps / d, 4e-13 at d = 1e-3; the older ratio (d - 1) + 1
    lost 2 eps / d^2) and up to 0.5."""
    rng = np.random.default_rng(3)
    cancelling = rng.uniform(1e-3, 1e-2, (40, SEGMENTS)) * rng.choice([-1.0, 1.0], (40, SEGMENTS))
    steps = np.concatenate([np.full((40, SEGMENTS), 1e-9), cancelling, rng.uniform(-0.5, 0.5, (40, SEGMENTS))])
    shape = np.exp(np.concatenate([np.zeros((len(steps), 1)), np.cumsum(steps, axis=1)], axis=1))
    s = shape.astype(np.longdouble)
    d = np.log(s[:, 1:] / s[:, :-1])
    flat = np.abs(d) < 1e-2
    safe = np.where(flat, 1.0, d)
    e1 = np.where(flat, 1 + d / 2 + d**2 / 6 + d**3 / 24 + d**4 / 120 + d**5 / 720, np.expm1(safe) / safe)
    e2 = np.where(flat, 0.5 + d / 3 + d**2 / 8 + d**3 / 30 + d**4 / 144 + d**5 / 840,
                  (np.exp(safe) * (safe - 1) + 1) / safe**2)
    h = 1.0 / SEGMENTS
    exact = 2 * np.pi * s[:, :-1] * h * h * (np.arange(SEGMENTS) * e1 + e2)
    assert np.abs(burley.shape_annulus_energy(shape) / exact - 1).max() < 1e-12


def test_the_power_form_is_burleys_annuli():
    """The fit's b_k = (1 - p) / 4 p^k + 3 (1 - q) / 4 q^k is g(t u_k+1) - g(t u_k) (design 7.9), and its
    Gauss-Newton step is the one the finite-difference derivative of b gives."""
    tables = burley._GridTables(SEGMENTS)
    x = np.log(np.array([0.3, 4.0, 22.0, 300.0]))
    *_, alpha, beta, powers_q, powers_p = burley._powers(x, tables)
    direct = burley._burley_annuli(np.exp(x)[:, None], profile.shape_knots(SEGMENTS))
    assert np.allclose(alpha[:, None] * powers_p + beta[:, None] * powers_q, direct, rtol=1e-12, atol=1e-15)
    energy = burley.shape_annulus_energy(two_lobe_material().shape[0, 0].astype(np.float64))[:1].repeat(4, 0)
    step = burley._gauss_newton_step(energy, x, tables)
    eps = 1e-6
    slope = (burley._burley_annuli(np.exp(x + eps)[:, None], profile.shape_knots(SEGMENTS))
             - burley._burley_annuli(np.exp(x - eps)[:, None], profile.shape_knots(SEGMENTS))) / (2 * eps)
    residual = energy - direct
    expected = np.clip((tables.w * residual * slope).sum(1) / (tables.w * slope**2).sum(1), -tables.step, tables.step)
    assert np.allclose(step, expected, rtol=1e-6, atol=1e-12)


def test_mappings_follow_christensen_burley():
    """OpenPBR's mean free path uses the searchlight fit, PxrSurface's dmfp the dmfp fit (values at A = 0.8)."""
    assert openpbr.mfp_scale(0.8) == pytest.approx(1.05)
    assert pxrsurface.dmfp_scale(0.33) == pytest.approx(3.5)
    fit = burley.fit_burley(burley_material())
    params = openpbr.parameters(fit)
    mfp = params["subsurface_radius"][..., None] * params["subsurface_radius_scale"]
    assert np.allclose(mfp, openpbr.mfp_scale(fit.albedo) / fit.s)
    assert params["subsurface_radius_scale"].max() == pytest.approx(1.0)
    assert np.allclose(params["subsurface_color"], fit.albedo)
    # Behind a boundary of index 1.5 the albedo is divided by the transmittance 1 - 0.04.
    assert np.allclose(openpbr.parameters(fit, ior=1.5)["subsurface_color"], fit.albedo / 0.96)


# --------------------------------------------------------------------------- the command


def test_openpbr_export_writes_a_valid_network_and_the_fitted_textures(burley_layer, tmp_path):
    out = tmp_path / "out" / "wax_openpbr.usda"
    summary = export(burley_layer, out, "openpbr")
    material = summary["materials"][0]
    assert material["shape_loss"]["max"] < 2e-3 and summary["materialx"].endswith("wax_openpbr.mtlx")
    source = burley_material()
    color = textures.read_rgb(material["files"]["subsurface_color"])
    radius = textures.read_exr(material["files"]["subsurface_radius"])[0][..., 0]
    scale = textures.read_rgb(material["files"]["subsurface_radius_scale"])
    assert np.allclose(color, source.albedo, rtol=5e-3)
    expected = openpbr.mfp_scale(source.albedo) * source.range / T_TRUE
    assert np.allclose(radius[..., None] * scale, expected, rtol=1e-2)
    loss = textures.read_exr(material["files"]["shapeLoss"])[0]
    assert loss.shape == (4, 5, 1) and loss.max() < 2e-3
    png = textures.read_exr(material["files"]["shapeLossPreview"])[0]
    # The 5 x 4 map enlarged 16 times (the limit), with the legend beside it.
    assert png.shape[1:] == (5 * 16 + heatmaps.LEGEND_WIDTH, 3)

    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/Wax")
    assert material_io.has_material_api(prim)
    shade = UsdShade.Material(prim)
    surface = shade.ComputeSurfaceSource("mtlx")[0]
    assert surface.GetShaderId() == openpbr.SHADER_ID
    assert surface.GetInput("subsurface_weight").Get() == 1.0
    for name in ("subsurface_color", "subsurface_radius", "subsurface_radius_scale"):
        (source_info,), _ = surface.GetInput(name).GetConnectedSources()
        node = UsdShade.Shader(source_info.source.GetPrim())
        # content-addressed (docs/design.md section 6.5): the layer's stem, the material, the input, the digest
        file = node.GetInput("file").Get().path
        assert re.fullmatch(rf"\./textures/wax_openpbr_Wax_{name}\.[0-9a-f]{{12}}\.exr", file), file
    assert shade.ComputeSurfaceSource()[0].GetShaderId() == "UsdPreviewSurface"  # the fallback stays
    data = prim.GetCustomDataByKey("subedit:export")
    assert data["target"] == "openpbr" and data["shapeLoss"]["max"] == pytest.approx(material["shape_loss"]["max"])
    materialx_doc.validate_text((out.parent / "wax_openpbr.mtlx").read_text())
    assert run_subedit("check", out).returncode == 0


def test_pxrsurface_export_feeds_the_diffusion_inputs(burley_layer, tmp_path):
    out = tmp_path / "wax_pxr.usda"
    summary = export(burley_layer, out, "pxrsurface")
    files = summary["materials"][0]["files"]
    source = burley_material()
    dmfp = textures.read_exr(files["subsurfaceDmfp"])[0][..., 0, None] * textures.read_rgb(files["subsurfaceDmfpColor"])
    assert np.allclose(dmfp, pxrsurface.dmfp_scale(source.albedo) * source.range / T_TRUE, rtol=1e-2)
    assert np.allclose(textures.read_rgb(files["subsurfaceColor"]), source.albedo, rtol=5e-3)
    stage = Usd.Stage.Open(str(out))
    surface = UsdShade.Material(stage.GetPrimAtPath("/Wax")).ComputeSurfaceSource("ri")[0]
    assert surface.GetShaderId() == "PxrSurface"
    for name in ("subsurfaceColor", "subsurfaceDmfp", "subsurfaceDmfpColor"):
        assert surface.GetInput(name).HasConnectedSource()
    assert surface.GetInput("diffuseGain").Get() == 0.0 and surface.GetInput("subsurfaceGain").Get() == 1.0
    assert summary["materialx"] is None
    check = run_subedit("check", out)
    assert check.returncode == 0 and "not checked" in check.stdout


def test_export_evaluates_the_edit_stack(burley_layer, tmp_path):
    """An op doubling the range exports twice the mean free path; the shape, untouched, keeps its loss."""
    shot = tmp_path / "shot.usda"
    shot.write_text('#usda 1.0\n(\n    subLayers = [@./look.usda@, @./burley.usda@]\n)\n')
    Sdf.Layer.CreateNew(str(tmp_path / "look.usda")).Save()
    stage = Usd.Stage.Open(str(shot))
    layer = stack.edit_layer(stage, tmp_path / "look.usda", stage.GetPrimAtPath("/Wax"))
    stack.add_op(stage, layer, stage.GetPrimAtPath("/Wax"), "adjust",
                 {"subedit:target": "range", "subedit:scale": (2.0, 2.0, 2.0)}, name="wider")
    stage_io.save_layer(layer)
    plain = export(burley_layer, tmp_path / "plain.usda", "openpbr")["materials"][0]
    edited = export(shot, tmp_path / "edited.usda", "openpbr")["materials"][0]
    assert edited["ops"] == ["/Wax/wider"] and plain["ops"] == []

    def mfp(files):
        radius = textures.read_exr(files["subsurface_radius"])[0][..., :1]
        return radius * textures.read_rgb(files["subsurface_radius_scale"])

    # Edited ranges may exceed maxRadius (docs/design.md section 3.4): every range doubles; the shape is
    # untouched, so t is, and the mean free path follows the range exactly (to float32 rounding).
    assert np.allclose(mfp(edited["files"]) / mfp(plain["files"]), 2.0, rtol=1e-5)
    assert edited["shape_loss"]["max"] < 2e-3
    exported = Usd.Stage.Open(str(tmp_path / "edited.usda"))
    assert np.allclose(material_io.read_material(exported.GetPrimAtPath("/Wax")).range,
                       2.0 * burley_material().range)


def test_bad_input_is_one_line_and_exit_2(burley_layer, tmp_path):
    missing = run_subedit("export", burley_layer, "-o", tmp_path / "x.usda", "--to", "openpbr", "--material", "/Nope")
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1 and "/Nope" in missing.stderr
    onto = run_subedit("export", burley_layer, "-o", burley_layer, "--to", "openpbr")
    assert onto.returncode == 2 and "own layers" in onto.stderr
    assert not (tmp_path / "x.usda").exists()
    # A source material /Wax whose textures are called out_Wax_*: exporting it as out.usda would overwrite them.
    source = tmp_path / "src" / "in.usda"
    files = material_io.write_textures(burley_material(), source.parent / "textures", "out_Wax")
    stage = Usd.Stage.CreateNew(str(source))
    material_io.author_material(stage, "/Wax", burley_material(),
                                {key: material_io.relative_asset(f, source) for key, f in files.items()})
    stage.Save()
    before = files[material_io.ALBEDO].read_bytes()
    clash = run_subedit("export", source, "-o", source.parent / "out.usda", "--to", "openpbr")
    assert clash.returncode == 2 and "would overwrite this input" in clash.stderr
    assert files[material_io.ALBEDO].read_bytes() == before


def test_materialx_validation_can_fail():
    """A document whose shader input has the wrong type does not validate."""
    text = ('<?xml version="1.0"?><materialx version="1.39"><open_pbr_surface name="s" type="surfaceshader">'
            '<input name="subsurface_weight" type="color3" value="1, 1, 1" /></open_pbr_surface></materialx>')
    with pytest.raises(InputError, match="invalid MaterialX"):
        materialx_doc.validate_text(text)


def test_check_still_reports_unknown_universal_shaders(tmp_path, small_material):
    """Only shaders of other renderers' contexts are set aside: an unknown id on the universal surface
    stays a finding."""
    path = material_io.write_material(small_material, tmp_path / "wax.usda", name="Wax")
    stage = Usd.Stage.Open(str(path))
    UsdShade.Shader(stage.GetPrimAtPath("/Wax/PreviewSurface")).SetShaderId("NoSuchSurface")
    stage.GetRootLayer().Save()
    assert validation.unregistered_shaders(stage) == {}
    names = [f.name for f in validation.validate_stage(stage)]
    assert validation.MISSING_SHADER_ID in names


# --------------------------------------------------------------------------- publication


def exported_set(layer: Path) -> dict[str, bytes]:
    """Every file an export layer and its MaterialX document name, by asset path, with its bytes; a missing
    file fails (the set must be whole)."""
    stage = Usd.Stage.Open(str(layer))
    files = {}
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            value = attr.Get()
            if isinstance(value, Sdf.AssetPath) and value.path:
                assert value.resolvedPath, f"{attr.GetPath()}: @{value.path}@ is missing"
                files[value.path] = Path(value.resolvedPath).read_bytes()
        loss_map = prim.GetCustomDataByKey("subedit:export/shapeLossMap")
        if loss_map is not None:
            files[loss_map.path] = (layer.parent / loss_map.path).read_bytes()
    mtlx = layer.with_suffix(".mtlx")
    for name in re.findall(r'name="file" type="filename" value="([^"]+)"', mtlx.read_text()):
        assert (mtlx.parent / name).is_file(), f"{mtlx}: {name} is missing"
    files["layer"] = layer.read_bytes()
    return files


def test_a_killed_export_leaves_the_old_set_whole(tmp_path, burley_layer):
    """An export over an older one, killed at each of its publishing renames (textures, shape-loss map and
    preview, MaterialX document, layer): the layer still names the old files, all present and unchanged,
    the MaterialX document names files that exist, and the next export removes what the killed ones left."""
    other = material_io.write_material(burley_material().with_arrays(albedo=0.5 * burley_material().albedo),
                                       tmp_path / "other" / "burley.usda", name="Wax")
    out = tmp_path / "out" / "wax.usda"
    export(burley_layer, out, "openpbr")
    old = exported_set(out)
    files_before = sorted(p.name for p in (out.parent / "textures").iterdir())
    args = ["export", str(other), "-o", str(out), "--to", "openpbr"]
    for k in range(1, 40):
        code = kills.killed_at_rename(k, kills.SUBEDIT, *args)
        if code == 0:
            break  # fewer publishing renames than k: this run finished
        assert code == kills.KILLED
        assert exported_set(out) == old, f"killed at rename {k}"  # the layer is the last rename
    assert k == 1 + len(files_before) + 2  # every texture, the MaterialX document and the layer was a kill point
    assert exported_set(out) != old
    export(burley_layer, out, "openpbr")  # the same texels give the same bytes, so the same names
    assert exported_set(out) == old
    assert sorted(p.name for p in (out.parent / "textures").iterdir()) == files_before  # the others went
    assert not [p for p in out.parent.rglob(".*") if not p.name.endswith(".lock")]  # and the staging folders
