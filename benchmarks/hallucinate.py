"""Hallucination benchmark, and the range-edit picture: what ``subedit hallucinate`` costs, and what a
range scaled past the fit's radius looks like.

``speed`` (default): a 512 x 512 crop of matplotlib's ``grace_hopper.jpg`` (sample data of a dev
dependency; nothing is committed) hallucinated with six assignments from a 32 x 32 two-media
source (dense wax-like dipole media, fitted radius 2.5 mm), timed by the stages the user waits
for: reading and converting the photo, CIE Lab, the propagation of the shares (affinity
columns, Nystrom factor, Woodbury solve), the blend and shape normalisation, and writing the
layer and its textures; then the whole command (``subedit hallucinate``, a fresh process,
imports included). Stages are timed in wall seconds and in CPU seconds of the process (all its
threads), which a shared machine's load does not inflate. Each stage is the best of
``--repeats`` runs, at Nystrom ranks ``--ranks`` (default 32, 64, 128); each rank's shares are
compared with rank ``--reference-rank`` (mean and max absolute difference), the accuracy the
rank buys. Goal: 512 x 512 with six assignments in at most 5 s on a 2-core CPU. The machine's
load average is printed with the figures.

``range-figure``: a plane of a fitted two-media material half in a card's shadow, rendered from
above before and after ``adjust --target range --scale 3`` (ranges well past maxRadius), side by
side in ``--out`` (default docs/images/range_edit.png): the light carried into the shadow
reaches three times as far. ``--device cuda`` renders on a GPU.

Usage: python benchmarks/hallucinate.py [speed] [--repeats 3] [--ranks 32,64,128] [--json OUT.json]
       python benchmarks/hallucinate.py range-figure [--device cpu|cuda] [--out docs/images/range_edit.png]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import exits  # one line and exit code 2 for bad input, as the tools
import numpy as np

REPO = Path(__file__).resolve().parents[1]
# Benchmark the working tree, not whatever copy of the package the virtualenv last installed.
sys.path.insert(0, str(REPO / "python"))

import subedit  # noqa: E402, F401  (registers the schema)
from subedit.edit import hallucinate, selection  # noqa: E402
from subedit.io import colour, images  # noqa: E402
from subedit.model import analytic  # noqa: E402
from subedit.simulate import volumes  # noqa: E402
from subedit.usd import material_io  # noqa: E402

SIDE = 512
#: Two dense wax-like media with ranges of 1-2 mm (as the tests' DENSE_A and DENSE_B).
MEDIA = (volumes.Medium(sigma_s=(3.0, 3.5, 4.0), sigma_a=(0.8, 1.2, 2.0)),
         volumes.Medium(sigma_s=(4.0, 3.0, 3.0), sigma_a=(2.0, 1.2, 0.8)))
#: Photo pixels (x, y) of the crop and the source texels they take: skin, shirt and flag from
#: medium A (x < 16), uniform, hat and sky from medium B.
ASSIGNMENTS = [((260, 260), (6, 16)), ((250, 470), (8, 8)), ((30, 400), (4, 24)),
               ((150, 500), (26, 16)), ((260, 80), (24, 8)), ((440, 100), (28, 24))]


def photograph() -> Path:
    """matplotlib's sample portrait (512 x 600 JPEG, tagged sRGB)."""
    import matplotlib

    path = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"
    if not path.is_file():
        sys.exit(f"benchmark: {path}: matplotlib's sample data is missing")
    return path


def source_material():
    """A 32 x 32 material of two dense media side by side (A left, B right), fitted radius 2.5 mm."""
    weight = np.zeros((32, 32))
    weight[:, 16:] = 1.0
    return analytic.blended_material(weight, *MEDIA, max_radius=2.5, pixel_pitch=0.2, segments=24)


def load_average() -> str:
    try:
        return " ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


class Clock:
    """Wall and CPU seconds (all threads of this process) of consecutive stages."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._last = (time.perf_counter(), time.process_time())

    def lap(self, name: str) -> None:
        now = (time.perf_counter(), time.process_time())
        self.wall[name] = now[0] - self._last[0]
        self.cpu[name] = now[1] - self._last[1]
        self._last = now


def timed(photo_path: Path, source, rank: int, out: Path) -> tuple[np.ndarray, Clock]:
    """One hallucination by the stages of ``subedit hallucinate``: read, Lab, shares, blend (the rest of
    :func:`hallucinate.hallucinate`), write; returns the shares and the clock."""
    config = colour.resolve_config()
    clock = Clock()
    photo = images.read_image_rgb(photo_path, config, untagged="sRGB - Texture")[:SIDE, :SIDE]
    clock.lap("read")
    lab, _ = hallucinate.lab(photo, config)
    features = lab.reshape(-1, 3)
    sigma_a, sigma_s = selection.default_select_sigma(features), selection.default_spatial_sigma(SIDE, SIDE)
    clock.lap("lab")
    checked = hallucinate.check_assignments(ASSIGNMENTS, (SIDE, SIDE), source)
    shares, _ = hallucinate.assignment_shares(features, SIDE, SIDE, checked, sigma_a, sigma_s, rank=rank)
    clock.lap("propagate")
    result = hallucinate.hallucinate(photo, source, checked, config=config, select_sigma=sigma_a,
                                     spatial_sigma=sigma_s, rank=rank)
    clock.lap("hallucinate")
    for laps in (clock.wall, clock.cpu):  # hallucinate() runs lab and propagate again, then the blend
        laps["blend"] = max(0.0, laps.pop("hallucinate") - laps["lab"] - laps["propagate"])
    material_io.write_material(result.material, out, "Hallucinated", config=config)
    clock.lap("write")
    return shares, clock


def speed(args: argparse.Namespace) -> dict:
    source = source_material()
    photo_path = photograph()
    ranks = [int(r) for r in args.ranks.split(",")]
    record = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "size": [SIDE, SIDE], "assignments": len(ASSIGNMENTS), "load_average_before": load_average(),
              "ranks": {}}
    with tempfile.TemporaryDirectory() as tmp:
        crop = Path(tmp) / "photo.png"  # the 512 x 512 crop, for the whole-command timing
        images.write_display_image(crop, images.read_image_rgb(photo_path, untagged="sRGB - Texture")[:SIDE, :SIDE])
        reference, _ = timed(photo_path, source, args.reference_rank, Path(tmp) / "ref" / "h.usda")
        for rank in ranks:
            best: dict[str, dict[str, float]] = {}
            for _ in range(args.repeats):
                shares, clock = timed(photo_path, source, rank, Path(tmp) / f"r{rank}" / "h.usda")
                for kind, laps in (("wall", clock.wall), ("cpu", clock.cpu)):
                    laps = {**laps, "total": sum(laps.values())}
                    best[kind] = {k: min(v, best.get(kind, {}).get(k, v)) for k, v in laps.items()}
            diff = np.abs(shares - reference)
            record["ranks"][rank] = {"seconds": best, "share_error_mean": float(diff.mean()),
                                     "share_error_max": float(diff.max())}
            for kind in ("wall", "cpu"):
                print(f"rank {rank:4d} {kind:4s}: " + ", ".join(f"{k} {v:.2f} s" for k, v in best[kind].items()))
            print(f"rank {rank:4d} shares vs rank {args.reference_rank}: mean {diff.mean():.1e}, max {diff.max():.1e}")
        material_io.write_material(source, Path(tmp) / "source.usda", "Source")
        command = [sys.executable, "-m", "subedit_tools.main", "hallucinate", str(crop), "-o",
                   str(Path(tmp) / "cli" / "h.usda"), "--source", str(Path(tmp) / "source.usda"), "--json"]
        command += [arg for (px, py), (sx, sy) in ASSIGNMENTS for arg in ("--assign", f"{px},{py}={sx},{sy}")]
        walls, cpus = [], []
        for _ in range(args.repeats):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            done = subprocess.run(command, capture_output=True, text=True,
                                  env={**os.environ, "PYTHONPATH": str(REPO / "python") + os.pathsep + str(REPO)})
            walls.append(time.perf_counter() - t)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
            if done.returncode != 0:
                raise exits.CommandFailed("subedit hallucinate", done.returncode, done.stderr)
        inner = json.loads(done.stdout)["seconds"]
        inner["start-up"] = walls[-1] - inner["total"]  # interpreter, imports, argument parsing (the last run's)
        record["command"] = {"wall_seconds": min(walls), "cpu_seconds": min(cpus), "stages_wall": inner}
        print(f"subedit hallucinate (512x512, 6 assignments, rank {hallucinate.DEFAULT_RANK}): {min(walls):.2f} s "
              f"wall, {min(cpus):.2f} s CPU (imports included); stages of the last run (wall) "
              + ", ".join(f"{k} {v:.2f} s" for k, v in inner.items()))
    record["load_average_after"] = load_average()
    print(f"load average before/after: {record['load_average_before']} / {record['load_average_after']} "
          f"on {record['cpus']} CPUs")
    return record


def range_figure(args: argparse.Namespace) -> None:
    """The before/after renders of a range scaled by 3 (module notes), side by side."""
    from pxr import Gf, Usd, UsdGeom, UsdLux, UsdShade
    from subedit.edit import stack
    from subedit.render import shot
    from subedit.testing import scenes
    from subedit.usd import stage_io

    weight = analytic.marble_pattern(48, 48, seed=5)
    material = analytic.blended_material(weight, *MEDIA, max_radius=2.5, pixel_pitch=0.2, segments=24)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        material_io.write_material(material, tmp / "marble.usda", "Marble")
        stage = Usd.Stage.CreateNew(str(tmp / "assembly.usda"))
        UsdGeom.SetStageMetersPerUnit(stage, 0.001)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        plane, count = 9.6, 65  # 0.15 mm edges: finer than half the smallest range (1 mm)
        scenes.define_grid_mesh(stage, "/Plane", plane, count)
        scenes.define_grid_mesh(stage, "/Card", 40.0, 2, z=50.0, x0=plane / 2 - 40.0, y0=-15.0)
        mat = UsdShade.Material.Define(stage, "/Looks/Mat")
        mat.GetPrim().GetReferences().AddReference("./marble.usda")
        for mesh in ("/Plane", "/Card"):
            UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(mesh)).Bind(mat)
        sun = UsdLux.DistantLight.Define(stage, "/Sun")  # illuminance 2 pi: a lit flat region shows 2 C
        sun.CreateIntensityAttr(float(2.0 * np.pi))
        sun.CreateNormalizeAttr(True)
        cam = UsdGeom.Camera.Define(stage, "/Cam")
        cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
        cam.AddTranslateOp().Set(Gf.Vec3d(plane / 2, plane / 2, 20.0))
        cam.CreateHorizontalApertureAttr(plane * 10.0)
        cam.CreateVerticalApertureAttr(plane * 10.0)
        cam.CreateClippingRangeAttr(Gf.Vec2f(1.0, 200.0))
        stage.Save()
        root = Usd.Stage.CreateNew(str(tmp / "shot.usda"))  # the shot, in mm like its assembly
        UsdGeom.SetStageMetersPerUnit(root, 0.001)
        UsdGeom.SetStageUpAxis(root, UsdGeom.Tokens.z)
        root.GetRootLayer().subLayerPaths.append("./assembly.usda")
        root.Save()
        options = shot.RenderOptions(resolution=(args.size, args.size), device=args.device)
        t = time.perf_counter()
        before = next(shot.render_frames(tmp / "shot.usda", [None], options=options))
        stage = Usd.Stage.Open(str(tmp / "shot.usda"))
        prim = stage.GetPrimAtPath("/Looks/Mat")
        layer = stack.edit_layer(stage, tmp / "look.usda", prim, add_sublayer=True)
        stack.add_op(stage, layer, prim, "adjust", {"subedit:target": "range", "subedit:scale": Gf.Vec3f(3, 3, 3)})
        stage_io.save_layer(layer)
        stage_io.save_layer(stage.GetRootLayer())
        after = next(shot.render_frames(tmp / "shot.usda", [None], options=options))
        print(f"rendered before ({before.pairs:,} pairs) and after ({after.pairs:,} pairs) in "
              f"{time.perf_counter() - t:.1f} s on {args.device}")
    gap = np.ones((args.size, max(2, args.size // 40), 3), np.float32)
    side_by_side = np.concatenate([before.image.rgb, gap, after.image.rgb], axis=1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    images.write_frame(args.out, side_by_side)
    print(f"wrote {args.out}: before | after (range x 3, up to {3 * material.range.max():.1f} mm; "
          f"maxRadius {material.max_radius} mm)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", nargs="?", default="speed", choices=("speed", "range-figure"))
    parser.add_argument("--repeats", type=int, default=3, help="runs per point; the fastest is reported")
    parser.add_argument("--ranks", default="32,64,128", help="Nystrom ranks k")
    parser.add_argument("--reference-rank", type=int, default=256, help="rank of the reference shares")
    parser.add_argument("--json", type=Path, help="write the speed figures as JSON here")
    parser.add_argument("--device", default="cpu", help="Warp device of the range figure's renders")
    parser.add_argument("--size", type=int, default=240, help="pixels per side of each render of the figure")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "images" / "range_edit.png")
    args = parser.parse_args(argv)
    if args.what == "range-figure":
        range_figure(args)
        return
    record = speed(args)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    sys.exit(exits.run(main))
