"""``subedit review``: the whole command's seconds, and seconds per review render against one
``subedit render`` frame (goal: at most 1.2 frames a render, after the first).

The shot is ``--shot`` (e.g. ``build/demo/shot.usda`` after ``make demo``: 3 ops in two
departments' layers, one disabled by the review layer), else the layered test shot of
:mod:`subedit.testing.shots` (the same structure: 3 ops, 2 departments, a review layer) on a plane
of ``--grid`` x ``--grid`` vertices. Both commands run as a user runs them, in fresh processes:

1. ``subedit render`` of the review's frame, twice (the first warms Warp's kernel cache); the
   second's in-process frame time (scene, materials, setup, passes) is "a frame";
2. ``subedit review`` of the shot: its wall time, and from its report every render's seconds
   (materials swapped into the frame's device scene, irradiance where the ``ior`` changed,
   scattering, camera), the frame set-up it did once, evaluation and writing.

Results: ``OUT/review_DEVICE.json`` and a chart ``OUT/review_DEVICE.png``.

    python benchmarks/review.py --device cpu
    python benchmarks/review.py --device cuda --grid 301 --resolution 1920x1080
    python benchmarks/review.py --shot build/demo/shot.usda --device cpu
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import exits  # one line and exit code 2 for bad input, as the tools

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "build" / "bench" / "review"


def run_verb(*args: str) -> tuple[dict, float]:
    """Run ``subedit ARGS --json`` in a fresh process: its JSON and wall seconds."""
    command = [sys.executable, "-m", "subedit_tools.main", *map(str, args), "--json"]
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if result.returncode != 0:
        raise exits.CommandFailed(f"subedit {args[0]}", result.returncode, result.stderr)
    return json.loads(result.stdout), wall


def chart(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    renders = record["review"]["render_seconds"]
    frame = record["frame_seconds"]
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax.bar(range(1, len(renders) + 1), renders, color="#bc3754", label="review render (materials swapped)")
    ax.axhline(frame, color="0.2", lw=1.2, label=f"one subedit render frame ({frame:.2f} s)")
    ax.axhline(1.2 * frame, color="0.5", lw=0.8, ls="--", label="goal: 1.2 frames")
    ax.set_xlabel("render of the review, in order")
    ax.set_ylabel("seconds")
    r = record["review"]
    ax.set_title(f"subedit review on {record['device']}: {r['renders']} renders ({r['rendered']} rendered, "
                 f"{r['reused']} reused), {r['wall_seconds']:.1f} s in all", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--shot", type=Path, help="the shot to review (default: the layered test shot)")
    parser.add_argument("--grid", type=int, default=121, help="vertices per side of the test shot's plane")
    parser.add_argument("--resolution", default="480x480", help="image size WxH")
    parser.add_argument("--out", type=Path, default=OUT, help="folder for the JSON and chart")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="review-bench-") as tmp:
        tmp = Path(tmp)
        if args.shot is None:
            import subedit  # noqa: F401  (registers the schema)
            from subedit.testing import shots

            shot = shots.build_shot(tmp / "shot", grid=args.grid)
            name = f"layered test shot, {args.grid}x{args.grid} vertices"
        else:
            shot, name = args.shot.resolve(), str(args.shot)
        common = ["--resolution", args.resolution, "--device", args.device]
        run_verb("render", shot, "-o", tmp / "warm.exr", *common)
        rendered, render_wall = run_verb("render", shot, "-o", tmp / "frame.exr", *common)
        frame = rendered["frames"][0]
        report, review_wall = run_verb("review", shot, "-o", tmp / "review", *common)
    seconds = report["seconds"]
    renders = seconds["renders"]
    after_first = renders[1:] if len(renders) > 1 else renders
    record = {
        "device": args.device, "shot": name, "resolution": args.resolution,
        "shading_points": report["shading_points"],
        "frame_seconds": frame["seconds"]["total"], "frame_passes": frame["seconds"],
        "render_wall_seconds": render_wall,
        "review": {"wall_seconds": review_wall, "in_process_seconds": seconds["total"],
                   "evaluate_seconds": seconds["evaluate"], "write_seconds": seconds["write"],
                   "frame_setup": seconds["frame_setup"], "renders": report["renders"]["count"],
                   "rendered": report["renders"]["rendered"], "reused": report["renders"]["reused"],
                   "render_seconds": renders, "first_render_seconds": seconds["first_render"],
                   "mean_render_after_first": sum(after_first) / len(after_first)},
    }
    record["renders_per_frame"] = record["review"]["mean_render_after_first"] / record["frame_seconds"]
    tag = args.device.replace(":", "")
    (args.out / f"review_{tag}.json").write_text(json.dumps(record, indent=2) + "\n")
    chart(record, args.out / f"review_{tag}.png")
    r = record["review"]
    print(f"shot: {name}; {record['shading_points']:,} shading points, {args.resolution}, {args.device}")
    print(f"subedit render, one frame: {record['frame_seconds']:.2f} s in process ({render_wall:.2f} s wall)")
    print(f"subedit review: {r['wall_seconds']:.2f} s wall ({r['in_process_seconds']:.2f} s in process: "
          f"evaluate {r['evaluate_seconds']:.2f} s, write {r['write_seconds']:.2f} s); {r['renders']} renders, "
          f"{r['rendered']} rendered, {r['reused']} reused (identical materials)")
    print(f"per render: first {r['first_render_seconds']:.3f} s, then {r['mean_render_after_first']:.3f} s on average "
          f"= {record['renders_per_frame']:.2f} frames (goal <= 1.2)")
    print(f"wrote {args.out / f'review_{tag}.json'} and {args.out / f'review_{tag}.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(exits.run(main))
