"""The scatter pass (subedit.render.scatter; docs/design.md section 5.10) and tiled CPU launches
(subedit.kernels.tiling; section 5.11): the sum against an independent numpy quadrature, the pair
table against the direct sum, and tiled launches against one launch, on the ``cpu`` device."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdLux
from subedit.kernels import tiling
from subedit.model import profile
from subedit.model.material import SubEditMaterial
from subedit.render import lights, quadrature, scatter
from subedit.render.passes import DeviceScene
from subedit.render.points import shading_points
from subedit.testing import scenes
from subedit.usd import scene

MPU = 0.001  # millimetre scene units


def _plane(count: int, size: float, camera: bool = False) -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, MPU)
    UsdGeom.SetStageUpAxis(stage, "Z")
    scenes.define_grid_mesh(stage, "/Plane", size, count, x0=-size / 2, y0=-size / 2)
    key = UsdLux.DistantLight.Define(stage, "/Key")
    key.CreateIntensityAttr(2.0)
    key.AddRotateYOp().Set(30.0)
    UsdLux.DomeLight.Define(stage, "/Dome").CreateIntensityAttr(0.3)
    if camera:
        cam = UsdGeom.Camera.Define(stage, "/Cam")
        cam.AddTranslateOp().Set(Gf.Vec3d(0, 0, 1.5 * size))
        cam.CreateClippingRangeAttr(Gf.Vec2f(1.0, 10.0 * size))
    return stage


def _gaussian(c: float = 0.7, alpha: float = 2.1, n: int = 16) -> SubEditMaterial:
    u = profile.shape_knots(n)
    s = profile.normalize_shape(np.exp(-((math.sqrt(-2 * math.log(profile.RANGE_EPS)) * u) ** 2) / 2))
    return SubEditMaterial(albedo=np.full((1, 1, 3), c), range=np.full((1, 1, 3), alpha),
                           shape=np.broadcast_to(s, (1, 1, 3, n + 1)), max_radius=alpha, pixel_pitch=1.0)


def _reference(position: np.ndarray, area: np.ndarray, e: np.ndarray, mat: SubEditMaterial) -> np.ndarray:
    """B_o = sum_j W_oj E_j in float64 by docs/design.md section 5.4, written out independently of
    the kernels: the own disc exactly, the seven-point rule within NEAR_DISCS radii, centres beyond."""
    c, alpha, shape = float(mat.albedo[0, 0, 0]), float(mat.range[0, 0, 0]), mat.shape[0, 0, 0]

    def p(r):
        return profile.eval_params_profile(c, alpha, shape, r)

    pos = position.astype(np.float64) * MPU * 1000.0  # mm
    a = area.astype(np.float64) * (MPU * 1000.0) ** 2
    out = np.zeros((len(pos), 3))
    for o in range(len(pos)):
        r = np.linalg.norm(pos - pos[o], axis=1)
        j = np.flatnonzero((r <= alpha) & (np.arange(len(pos)) != o))
        rj = r[j]
        rho = np.sqrt((a[o] + a[j]) / (2 * math.pi))
        q = rho * quadrature.DISC_RULE_RADIUS
        disc = 0.25 * p(rj) + 0.125 * (p(rj + q) + p(np.abs(rj - q))) + 0.25 * (
            p(np.sqrt(rj * rj + q * q + rj * q)) + p(np.sqrt(rj * rj + q * q - rj * q)))
        rd = np.where(rj < quadrature.NEAR_DISCS * rho, disc, p(rj))
        own = c * float(profile.disc_energy(shape, min(math.sqrt(a[o] / math.pi) / alpha, 1.0)))
        out[o] = (own * e[o] + (rd * a[j]) @ e[j]) / math.pi
    return out


@pytest.fixture(scope="module")
def plane():
    """A 12 mm plane at 0.5 mm spacing (625 points) with its irradiance: edges, so areas and
    neighbour counts vary."""
    sc = scene.load_scene(_plane(25, 12.0, camera=True))
    pts = shading_points(sc)
    return sc, pts


def _irradiance(n: int) -> np.ndarray:
    return np.random.default_rng(7).uniform(0.2, 2.0, (n, 3)).astype(np.float32)


def test_sum_matches_an_independent_quadrature(plane):
    """The kernel's sum equals the float64 quadrature of section 5.4 within float32 rounding. Every
    term is positive, so the sum's relative error is bounded by its terms': a few 1e-7 for the pair
    terms (ln S interpolation and exp), up to ~1e-4 for the self term, whose closed form
    (e^s (s - 1) + 1) / s^2 loses digits to cancellation at the first segments' small log-slopes
    s ~ 0.03; the self term is at most half of B (at the corners), hence 5e-5 (1.4e-5 seen)."""
    sc, pts = plane
    mat = _gaussian()
    e = _irradiance(len(pts))
    ds = DeviceScene(pts, [mat], MPU, "cpu")
    b, pairs = (x.numpy() for x in ds.scatter(e))
    np.testing.assert_allclose(b, _reference(pts.position, pts.area, e, mat), rtol=5e-5)
    # Every point counts the points within its 2.1 mm range, itself included.
    r = np.linalg.norm(pts.position[:, None] - pts.position[None], axis=2)
    np.testing.assert_array_equal(pairs, (r <= 2.1).sum(axis=1))


def test_pair_table_gives_the_same_bits(plane, small_material):
    """The first call sums directly, the second also stores the table, the third sums the table:
    the same weights in the same order, so B and the pair counts are bitwise equal."""
    sc, pts = plane
    e = _irradiance(len(pts))
    ds = DeviceScene(pts, [small_material], MPU, "cpu")
    runs = [[x.numpy() for x in ds.scatter(e)] for _ in range(3)]
    sp = ds.scatter_pass
    assert sp.table is not None and sp.table_bytes == int(runs[0][1].sum()) * scatter.PAIR_BYTES
    for b, pairs in runs[1:]:
        np.testing.assert_array_equal(b, runs[0][0])
        np.testing.assert_array_equal(pairs, runs[0][1])
    # Another irradiance through the table is the direct sum of that irradiance (a fresh scene's first call).
    e2 = e[::-1].copy()
    ref = DeviceScene(pts, [small_material], MPU, "cpu").scatter(e2)[0].numpy()
    np.testing.assert_array_equal(ds.scatter(e2)[0].numpy(), ref)


def test_a_sequence_stores_the_table_in_its_first_call(plane, small_material):
    """``sequence``: the counting kernel sizes the table, the first call stores it while it sums, the
    second reads it, and both are the direct sum's bits, with the same pair counts."""
    sc, pts = plane
    e = _irradiance(len(pts))
    direct = [x.numpy() for x in DeviceScene(pts, [small_material], MPU, "cpu").scatter(e)]
    ds = DeviceScene(pts, [small_material], MPU, "cpu", sequence=True)
    first = [x.numpy() for x in ds.scatter(e)]
    sp = ds.scatter_pass
    assert sp.table is not None and sp.table_bytes == int(direct[1].sum()) * scatter.PAIR_BYTES
    second = [x.numpy() for x in ds.scatter(e)]
    for b, pairs in (first, second):
        np.testing.assert_array_equal(b, direct[0])
        np.testing.assert_array_equal(pairs, direct[1])


def test_scenes_that_change_every_frame_do_not_store_tables(plane, small_material):
    """A sequence's device-scene cache stores the table in a new scene's first frame only while scenes
    live longer than one frame: after a scene that served one frame (a deforming mesh), the next new
    scene sums directly in its first frame, still stores the table in its second (the pass's own rule)
    and reads it from the third, all the direct sum's bits."""
    from dataclasses import replace

    from subedit.render.shot import DeviceSceneCache, RenderOptions

    sc, pts = plane
    e = _irradiance(len(pts))
    options = RenderOptions(device="cpu")
    moved = [replace(pts, position=pts.position + np.float32(k * 0.01)) for k in range(3)]  # every frame new
    cache = DeviceSceneCache(sequence=True)
    stored = []
    for p in moved + [moved[-1]] * 2:
        ds = cache.get(p, [small_material], MPU, options)
        b = ds.scatter(e)[0].numpy()
        stored.append(ds.scatter_pass.table is not None)
        np.testing.assert_array_equal(b, DeviceScene(p, [small_material], MPU, "cpu").scatter(e)[0].numpy())
    # frame 1: a first scene stores; 2: its predecessor served one frame, so no table; 3: the same;
    # 4: the third scene again, whose second run stores; 5: reads it.
    assert stored == [True, False, False, True, True]


def test_pair_table_over_budget_is_not_built(plane, small_material, monkeypatch):
    """A table larger than its share of free memory is refused: every call then sums directly."""
    sc, pts = plane
    monkeypatch.setattr(scatter, "TABLE_SHARE", 0.0)
    e = _irradiance(len(pts))
    ds = DeviceScene(pts, [small_material], MPU, "cpu")
    runs = [ds.scatter(e)[0].numpy() for _ in range(3)]
    assert ds.scatter_pass.table is None and not ds.scatter_pass.cache
    np.testing.assert_array_equal(runs[2], runs[0])


@pytest.mark.parametrize("count,workers", [(10, 2), (4096, 2), (10_001, 3), (100_000, 16)])
def test_tiles_cover_the_launch_once(count, workers):
    """Tiles are contiguous, disjoint, cover 0..count, differ in size by at most one, and a launch
    below MIN_TILED is one tile."""
    parts = tiling.tiles(count, workers)
    firsts = [f for f, _ in parts]
    sizes = [s for _, s in parts]
    assert firsts[0] == 0 and sum(sizes) == count
    assert all(f + s == g for (f, s), g in zip(parts, firsts[1:], strict=False))
    assert max(sizes) - min(sizes) <= 1
    assert len(parts) == (1 if count < tiling.MIN_TILED else workers * tiling.TILES_PER_CORE)


@pytest.mark.parametrize("workers", [1, 3])
def test_map_blocks_covers_every_item_once_and_raises_a_blocks_error(workers):
    """map_blocks hands each item to exactly one call, in blocks of at most ``block``, on 1 or 3 threads, and
    a block's exception reaches the caller."""
    seen = np.zeros(1000, np.int64)

    def work(items: slice) -> None:
        assert items.stop - items.start <= 64
        seen[items] += 1

    tiling.map_blocks(work, len(seen), 64, workers=workers)
    assert (seen == 1).all()

    def failing(items: slice) -> None:
        if items.start == 128:
            raise ValueError("block 2")

    with pytest.raises(ValueError, match="block 2"):
        tiling.map_blocks(failing, 1000, 64, workers=workers)


def test_map_blocks_runs_at_most_host_threads_blocks_at_once(monkeypatch):
    """By default map_blocks keeps HOST_THREADS of the pool's threads busy, not all of them: its numpy calls
    take the GIL back between them, so more threads wait on each other (kernels.tiling notes)."""
    monkeypatch.setenv("SUBEDIT_CPU_THREADS", "8")
    monkeypatch.setattr(tiling, "HOST_THREADS", 2)
    assert tiling.host_workers() == 2
    lock, running, most = threading.Lock(), [0], [0]

    def work(items: slice) -> None:
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        time.sleep(0.01)  # long enough for every free thread to have taken a block
        with lock:
            running[0] -= 1

    tiling.map_blocks(work, 16, 1)
    assert most[0] == 2
    monkeypatch.setenv("SUBEDIT_CPU_THREADS", "1")
    assert tiling.host_workers() == 1


def test_tiled_passes_are_bitwise_one_launch(plane, small_material, monkeypatch):
    """Irradiance, scattering and camera rays with 1, 2 and 3 threads (tiles of uneven size): each
    item is computed by the same code from the same inputs, so the images are the same bits."""
    sc, pts = plane
    monkeypatch.setattr(tiling, "MIN_TILED", 16)  # tile even this small scene
    em = lights.emitters(sc.lights)
    env = lights.environment(sc.lights)
    results = []
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("SUBEDIT_CPU_THREADS", threads)
        assert tiling.cpu_workers() == int(threads)
        ds = DeviceScene(pts, [small_material], MPU, "cpu")
        e = ds.irradiance(em)
        b = [ds.scatter(e)[0] for _ in range(3)]  # direct, storing, table
        rgb, alpha = ds.camera(b[2], sc.camera, 48, 40, None, env)
        results.append([e.numpy(), *(x.numpy() for x in b), rgb.numpy(), alpha.numpy()])
    assert results[0][0].max() > 0 and results[0][4].max() > 0
    for other in results[1:]:
        for x, y in zip(results[0], other, strict=True):
            np.testing.assert_array_equal(x, y)


def test_a_thread_count_that_is_not_a_number_is_an_input_error(monkeypatch):
    from subedit.errors import InputError

    monkeypatch.setenv("SUBEDIT_CPU_THREADS", "abc")
    with pytest.raises(InputError, match="SUBEDIT_CPU_THREADS='abc'"):
        tiling.cpu_workers()
    monkeypatch.setenv("SUBEDIT_CPU_THREADS", "0")
    assert tiling.cpu_workers() == 1  # 0 or less: one thread, tiling off
