"""The renderer: shading points and frames per second, and image error against cost.

Speed (always): a flat plane of N shading points (a square grid) carrying the demo wax (ranges
3.5-7 mm), tessellated as ``subedit mesh`` would (edges of ``material.EDGE_FRACTION`` times the
smallest range), under a distant key light (and, second row, the key plus a 128-sample dome),
seen by a perspective camera that the plane fills at the given resolution. Geometry and
materials are uploaded once (``setup``: BVH, hash grid, profile constants); a frame is the three
passes on resident data: irradiance, scattering, camera rays (no file output), best of several
runs after two warm-up frames (kernel compilation excluded; the second stores the scatter pass's
pair table, docs/design.md section 5.10, and is reported as ``table_frame``).

``--compare`` also times, on the same scene and irradiance, the scatter pass without the table
(``direct``: what every frame of an animated scene pays) and the kernel before issue 16
(``legacy``: one thread per point reading every field from its own array, scene order), and
reports the largest difference of their ``B`` from the table's. ``--threads 1 0`` repeats the CPU
figures with tiling off (1 thread) and on (0: every core; docs/design.md section 5.11).

Accuracy (``--accuracy``): a 48 mm plane of the same wax under an oblique key light, half of it
shadowed by a card, 640 x 480 pixels. The reference is the finest tessellation (a twelfth of the
smallest range) with the whole profile gathered; the chart plots the relative RMS image error
over the plane's pixels against the frame time, for coarser tessellations (whole profile) and for
gather radii cut below the range (fine tessellation).

    python benchmarks/render.py --device cpu --points 1e5
    python benchmarks/render.py --device cuda --points 1e5 1e6
    python benchmarks/render.py --device cuda --points 1e6 --compare
    python benchmarks/render.py --device cpu --points 2e4 --compare --threads 1 0
    ncu --kernel-name regex:"scatter_kernel|scatter_cached|legacy_scatter" --launch-count 10 --set full \
        -o scatter python benchmarks/render.py --device cuda --points 1e6 --lights dome --repeats 1 --compare
    python benchmarks/render.py --device cpu --accuracy --points   # chart only
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from pxr import Gf, Usd, UsdGeom, UsdLux  # noqa: E402
from subedit.kernels.device import resolve_device, wp  # noqa: E402
from subedit.model import analytic  # noqa: E402
from subedit.model.material import EDGE_FRACTION  # noqa: E402
from subedit.render import kernels, lights  # noqa: E402
from subedit.render.passes import DeviceScene  # noqa: E402
from subedit.render.points import shading_points  # noqa: E402
from subedit.render.scatter import ScatterPass  # noqa: E402
from subedit.testing import scenes  # noqa: E402
from subedit.usd import scene  # noqa: E402

# The legacy kernel below is never differentiated either (docs/design.md section 8).
wp.set_module_options({"enable_backward": False})

MPU = 0.001  # millimetre scene units
OUT = Path(__file__).resolve().parents[1] / "docs" / "benchmarks"


def wax():
    return analytic.demo_material(64, 64)


def plane_stage(size_mm: float, count: int, aspect: float, dome: bool = False, card: bool = False,
                key_angle: float = 0.0) -> Usd.Stage:
    """A ``size_mm`` square plane of ``count x count`` vertices at z = 0, a key light, optionally a
    dome and a shadowing card, and a perspective camera 1.2 sizes above that the plane fills."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, MPU)
    UsdGeom.SetStageUpAxis(stage, "Z")
    scenes.define_grid_mesh(stage, "/Plane", size_mm, count, x0=-size_mm / 2, y0=-size_mm / 2)
    key = UsdLux.DistantLight.Define(stage, "/Key")
    key.CreateIntensityAttr(3.0)
    key.CreateNormalizeAttr(True)
    if key_angle:
        key.AddRotateYOp().Set(key_angle)
    if dome:
        UsdLux.DomeLight.Define(stage, "/Dome").CreateIntensityAttr(0.3)
    if card:  # far above the plane (out of scattering range): a straight shadow edge across the middle
        scenes.define_grid_mesh(stage, "/Card", size_mm, 2, z=size_mm, x0=-1.5 * size_mm, y0=-size_mm)
    cam = UsdGeom.Camera.Define(stage, "/Cam")
    height = 1.2 * size_mm
    cam.AddTranslateOp().Set(Gf.Vec3d(0, 0, height))
    cam.CreateFocalLengthAttr(35.0)
    aperture = 35.0 * size_mm / height  # the plane's width fills the frame
    cam.CreateHorizontalApertureAttr(aperture * 0.95)
    cam.CreateVerticalApertureAttr(aperture * 0.95 / aspect)
    cam.CreateClippingRangeAttr(Gf.Vec2f(1.0, 10.0 * height))
    return stage


def frame_passes(ds: DeviceScene, em, sc, width: int, height: int, env):
    """One frame on resident data, timed per pass (device synchronised): the timings, the pair
    counts and the image (device arrays)."""
    out = {}
    t = time.perf_counter()
    e = ds.irradiance(em)
    wp.synchronize_device(ds.dev)
    out["irradiance"] = time.perf_counter() - t
    t = time.perf_counter()
    b, pairs = ds.scatter(e)
    wp.synchronize_device(ds.dev)
    out["scatter"] = time.perf_counter() - t
    t = time.perf_counter()
    rgb, alpha = ds.camera(b, sc.camera, width, height, None, env)
    wp.synchronize_device(ds.dev)
    out["camera"] = time.perf_counter() - t
    out["frame"] = sum(out.values())
    return out, pairs, rgb, alpha


# The scatter kernel before issue 16 (commit 33b2faa), kept to measure the new pass against
# (--compare): one thread per point in the grid's order, every field read from its own array at
# the point's scene index, each point queried with its own radius.
@wp.kernel
def legacy_scatter_kernel(grid: wp.uint64, surface: kernels.Surface, prof: kernels.Profiles,
                          radius: wp.array(dtype=float), self_energy: wp.array(dtype=wp.vec3), mm_per_unit: float,
                          e: wp.array(dtype=wp.vec3), subset: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3)):
    tid = wp.tid()
    o = subset[wp.hash_grid_point_id(grid, tid)]
    position = surface.position
    area = surface.area
    log_shape = prof.log_shape
    p = position[o]
    area_o = area[o]
    po = kernels.point_profile(prof, o)
    query_r = radius[o]
    area_scale = mm_per_unit * mm_per_unit
    acc = wp.vec3(0.0)
    query = wp.hash_grid_query(grid, p, query_r)
    g = int(0)
    while wp.hash_grid_query_next(query, g):
        j = subset[g]
        if j == o:
            acc = acc + wp.cw_mul(self_energy[o], e[o])
            continue
        d = wp.length(position[j] - p)
        if d <= query_r:
            r_mm = d * mm_per_unit
            rho = wp.sqrt((area_o + area[j]) / (2.0 * wp.pi)) * mm_per_unit
            pj = kernels.point_profile(prof, j)
            rd = kernels.pair_rd(po, pj, log_shape, r_mm)
            if r_mm < kernels.NEAR_DISCS * rho:
                rd = kernels.disc_rule_rd(po, pj, log_shape, r_mm, rho, rd)
            acc = acc + wp.cw_mul(rd, e[j]) * (area[j] * area_scale)
    out[o] = acc / wp.pi


class LegacyScatter:
    """The pre-issue-16 pass on a DeviceScene's data: scene-order arrays, its own hash grid."""

    def __init__(self, ds: DeviceScene, cutoff: float = 1.0):
        self.ds = ds
        n = len(ds.points)
        with wp.ScopedDevice(ds.dev):
            self.radius = wp.zeros(n, dtype=wp.float32)
            wp.launch(kernels.point_radius, dim=n, inputs=[ds.profiles, cutoff, ds.mm_per_unit], outputs=[self.radius])
            self.self_energy = wp.zeros(n, dtype=wp.vec3)
            wp.launch(kernels.self_energy_kernel, dim=n, inputs=[ds.surface, ds.profiles, ds.mm_per_unit],
                      outputs=[self.self_energy])
            self.subset = wp.array(ds.subedit_points, dtype=wp.int32)
            self.grid_points = wp.array(ds.points.position[ds.subedit_points], dtype=wp.vec3)
            self.grid = wp.HashGrid(128, 128, 128)
            self.grid.build(self.grid_points, cutoff * ds.max_range_mm / ds.mm_per_unit)

    def run(self, e: wp.array) -> wp.array:
        out = wp.zeros(len(self.ds.points), dtype=wp.vec3, device=self.ds.dev)
        wp.launch(legacy_scatter_kernel, dim=len(self.ds.subedit_points),
                  inputs=[self.grid.id, self.ds.surface, self.ds.profiles, self.radius, self.self_energy,
                          self.ds.mm_per_unit, e, self.subset], outputs=[out], device=self.ds.dev)
        return out


def best_time(fn, dev, repeats: int):
    """The fastest of ``repeats`` synchronised runs of ``fn`` (after one warm-up), the least process
    CPU time of them (every thread's: on a shared CPU it measures the work, not the share of the
    cores the run got), and the last result."""
    result = fn()
    wp.synchronize_device(dev)
    best = cpu = math.inf
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        result = fn()
        wp.synchronize_device(dev)
        best, cpu = min(best, time.perf_counter() - t), min(cpu, time.process_time() - c)
    return best, cpu, result


def difference(b: np.ndarray, ref: np.ndarray) -> float:
    """Largest |b - ref| relative to ref's largest value (all channels)."""
    return float(np.abs(b - ref).max() / max(float(np.abs(ref).max()), 1e-30))


def setup(stage: Usd.Stage, device: str, cutoff: float = 1.0):
    sc = scene.load_scene(stage)
    t = time.perf_counter()
    pts = shading_points(sc, device)
    materials = [wax()] * len(pts.material_paths)
    ds = DeviceScene(pts, materials, MPU, device, cutoff)
    wp.synchronize_device(ds.dev)
    return sc, pts, ds, time.perf_counter() - t


def speed(points: int, device: str, width: int, height: int, repeats: int, compare: bool = False,
          rows_of: str = "both") -> list[dict]:
    material = wax()
    spacing = EDGE_FRACTION * float(material.range.min())
    count = int(round(math.sqrt(points)))
    rows = []
    for dome in {"key": (False,), "dome": (True,), "both": (False, True)}[rows_of]:
        stage = plane_stage((count - 1) * spacing, count, width / height, dome=dome)
        sc, pts, ds, t_setup = setup(stage, device)
        em = lights.emitters(sc.lights)
        env = lights.environment(sc.lights)
        frame_passes(ds, em, sc, width, height, env)  # warm-up: compilation, allocations
        table_frame = frame_passes(ds, em, sc, width, height, env)[0]  # stores the pair table
        runs = [frame_passes(ds, em, sc, width, height, env) for _ in range(repeats)]
        best = {k: min(r[0][k] for r in runs) for k in runs[0][0]}
        pairs = runs[-1][1]
        n = len(pts)
        row = {"device": str(ds.dev), "gpu": wp.get_device(ds.dev).name if ds.dev.is_cuda else "cpu",
               "threads": os.environ.get("SUBEDIT_CPU_THREADS", "all") if not ds.dev.is_cuda else None,
               "load": os.getloadavg()[0],
               "shading_points": n, "spacing_mm": spacing, "lights": "key + dome 128" if dome else "key",
               "emitters": len(em), "resolution": [width, height], "setup_s": t_setup,
               "table_frame_s": table_frame["frame"], "table_mb": ds.scatter_pass.table_bytes / 2**20,
               "pairs_per_point": float(pairs.numpy().mean()), **{f"{k}_s": v for k, v in best.items()},
               "scatter_points_per_s": n / best["scatter"], "fps": 1.0 / best["frame"]}
        print(f"{n:>9,d} points {row['lights']:>15s}  setup {t_setup:7.3f} s"
              f"  irradiance {best['irradiance'] * 1e3:8.2f} ms"
              f"  scatter {best['scatter'] * 1e3:8.2f} ms ({row['scatter_points_per_s']:,.0f} points/s,"
              f" {row['pairs_per_point']:.0f} pairs/point)  camera {best['camera'] * 1e3:7.2f} ms"
              f"  frame {best['frame'] * 1e3:8.2f} ms = {row['fps']:.1f} fps  on {row['gpu']}"
              f"  [table frame {table_frame['frame'] * 1e3:.2f} ms, table {row['table_mb']:.0f} MiB"
              f"{', threads ' + row['threads'] if row['threads'] else ''}, load {row['load']:.2f}]", flush=True)
        if compare:
            row.update(compare_scatter(ds, em, best, repeats))
        rows.append(row)
    return rows


def compare_scatter(ds: DeviceScene, em, best: dict, repeats: int) -> dict:
    """The scatter pass without its table and the legacy kernel on the same irradiance: times, frame
    rates (same irradiance and camera times) and differences of B from the table's."""
    with wp.ScopedDevice(ds.dev):
        e = ds.irradiance(em)
        b_table = ds.scatter(e)[0].numpy()
        direct = ScatterPass(ds.surface, ds.profiles, ds.subedit_points, ds.points.position, ds.cutoff,
                             ds.max_range_mm, ds.mm_per_unit, ds.dev, cache=False)
        n = len(ds.points)

        def run_direct():
            out, pairs = wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.int32)
            direct.run(e, out, pairs)
            return out

        legacy = LegacyScatter(ds, ds.cutoff)
        t_table, c_table, _ = best_time(lambda: ds.scatter(e)[0], ds.dev, repeats)
        t_direct, c_direct, b_direct = best_time(run_direct, ds.dev, repeats)
        t_legacy, c_legacy, b_legacy = best_time(lambda: legacy.run(e), ds.dev, repeats)
    rest = best["irradiance"] + best["camera"]
    out = {"scatter_direct_s": t_direct, "scatter_legacy_s": t_legacy,
           "scatter_cpu_s": {"table": c_table, "direct": c_direct, "legacy": c_legacy},
           "fps_direct": 1.0 / (rest + t_direct), "fps_legacy": 1.0 / (rest + t_legacy),
           "table_vs_direct": difference(b_table, b_direct.numpy()),
           "table_vs_legacy": difference(b_table, b_legacy.numpy())}
    print(f"{'':>9s}   scatter: table {best['scatter'] * 1e3:8.2f} ms  direct {t_direct * 1e3:8.2f} ms"
          f"  legacy {t_legacy * 1e3:8.2f} ms  (legacy / table {t_legacy / best['scatter']:.1f}x,"
          f" legacy / direct {t_legacy / t_direct:.2f}x)  frames/s: table {1 / best['frame']:.1f}"
          f"  direct {out['fps_direct']:.1f}  legacy {out['fps_legacy']:.1f}"
          f"  max |dB| / max B: table-direct {out['table_vs_direct']:.2g}, table-legacy"
          f" {out['table_vs_legacy']:.2g}", flush=True)
    if not ds.dev.is_cuda:
        print(f"{'':>9s}   scatter process CPU time: table {c_table * 1e3:.2f} ms  direct {c_direct * 1e3:.1f} ms"
              f"  legacy {c_legacy * 1e3:.1f} ms  (legacy / direct {c_legacy / c_direct:.2f}x)", flush=True)
    return out


def render_image(stage: Usd.Stage, device: str, cutoff: float, width: int, height: int):
    sc, pts, ds, _ = setup(stage, device, cutoff)
    em = lights.emitters(sc.lights)
    frame_passes(ds, em, sc, width, height, None)  # warm-up
    timing, _, rgb, alpha = min((frame_passes(ds, em, sc, width, height, None) for _ in range(2)),
                                key=lambda r: r[0]["frame"])
    return rgb.numpy().reshape(height, width, 3), alpha.numpy().reshape(height, width), timing["frame"], len(pts)


def accuracy(device: str) -> dict:
    material = wax()
    smallest = float(material.range.min())
    size, width, height = 48.0, 640, 480

    def stage_at(spacing: float) -> Usd.Stage:
        return plane_stage(size, int(round(size / spacing)) + 1, width / height, card=True, key_angle=30.0)

    ref_spacing = smallest / 12
    ref, alpha, ref_time, ref_points = render_image(stage_at(ref_spacing), device, 1.0, width, height)
    on = alpha > 0
    scale = float(ref[on].mean())

    def error(img: np.ndarray) -> float:
        return float(np.sqrt(np.mean((img[on] - ref[on]) ** 2)) / scale)

    record = {"device": device, "reference": {"spacing_mm": ref_spacing, "points": ref_points, "frame_s": ref_time},
              "density": [], "cutoff": []}
    for fraction in (1.5, 1.0, 0.75, EDGE_FRACTION, 0.35, 0.25, 0.15):
        img, _, t, n = render_image(stage_at(fraction * smallest), device, 1.0, width, height)
        record["density"].append({"edge_over_range": fraction, "points": n, "frame_s": t, "error": error(img)})
        print(f"density: edge {fraction:5.2f} x smallest range  {n:>7,d} points  frame {t * 1e3:8.1f} ms  "
              f"error {error(img):.4f}", flush=True)
    fine = stage_at(0.25 * smallest)
    for cutoff in (0.15, 0.25, 0.35, 0.5, 0.7, 1.0):
        img, _, t, n = render_image(fine, device, cutoff, width, height)
        record["cutoff"].append({"cutoff": cutoff, "points": n, "frame_s": t, "error": error(img)})
        print(f"cutoff: {cutoff:4.2f} x range  {n:>7,d} points  frame {t * 1e3:8.1f} ms  error {error(img):.4f}",
              flush=True)
    return record


def chart(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    d = record["density"]
    ax.loglog([r["frame_s"] for r in d], [r["error"] for r in d], "o-", label="tessellation (edge / smallest range)")
    for r in d:
        ax.annotate(f"{r['edge_over_range']:g}", (r["frame_s"], r["error"]), textcoords="offset points",
                    xytext=(4, 4), fontsize=8)
    c = record["cutoff"]
    ax.loglog([r["frame_s"] for r in c], [r["error"] for r in c], "s--", label="gather radius (x range), edge 0.25")
    for r in c:
        ax.annotate(f"{r['cutoff']:g}", (r["frame_s"], r["error"]), textcoords="offset points", xytext=(4, -10),
                    fontsize=8)
    ax.axvline(record["reference"]["frame_s"], color="0.6", lw=0.8, ls=":")
    ax.set_xlabel(f"frame time (s, {record['device']}: irradiance + scatter + 640x480 camera)")
    ax.set_ylabel("relative RMS image error")
    ax.set_title("Renderer: speed against accuracy (demo wax, ranges 3.5-7 mm)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--points", type=float, nargs="*", default=[1e5])
    parser.add_argument("--resolution", default="1920x1080")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--accuracy", action="store_true", help="also chart image error against frame time")
    parser.add_argument("--compare", action="store_true",
                        help="also time the scatter pass without its table and the pre-issue-16 kernel")
    parser.add_argument("--lights", choices=["key", "dome", "both"], default="both",
                        help="the speed rows: the key light, key + dome, or both")
    parser.add_argument("--threads", type=int, nargs="*", default=[],
                        help="CPU threads for tiled launches, one run each (0: every core; default every core)")
    parser.add_argument("--out", type=Path, default=OUT, help="folder for the JSON and chart")
    args = parser.parse_args()
    width, height = (int(v) for v in args.resolution.split("x"))
    dev = resolve_device(args.device)
    tag = "cpu" if not dev.is_cuda else wp.get_device(dev).name.replace(" ", "_").lower()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for threads in args.threads or [None]:
        if threads is not None:
            os.environ["SUBEDIT_CPU_THREADS"] = str(threads or os.cpu_count())
        rows += [row for n in args.points for row in speed(int(n), args.device, width, height, args.repeats,
                                                          args.compare, args.lights)]
    if rows:
        (args.out / f"render_speed_{tag}.json").write_text(json.dumps(rows, indent=2))
    if args.accuracy:
        record = accuracy(args.device)
        (args.out / f"render_accuracy_{tag}.json").write_text(json.dumps(record, indent=2))
        chart(record, args.out / f"render_speed_accuracy_{tag}.png")
    return 0


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
