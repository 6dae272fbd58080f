"""Segments benchmark: error, fit time and texture size against the number of profile segments n,
for each library sample, and the n that ``subedit fit --segments auto`` keeps (docs/design.md section 2.9).

Each sample is simulated by Monte Carlo at ``--scale`` of its paper size with ``--photons`` per beam
(the fitting benchmark's helpers, ``benchmarks/fitbench``), ingested once, and fitted at every n of
``--candidates`` (24 and the auto search's candidates) by :func:`subedit.fit.segments.choose_segments`
with ``exhaustive=True``; the chart (``segments.png``) has three panels against n, one line per sample,
the kept n marked. Prints a table and writes ``segments.json``.

Examples::

    python benchmarks/segments.py --scale 0.15 --photons 300          # CPU, small samples
    python benchmarks/segments.py --device cuda                       # paper sizes on a GPU
"""

from __future__ import annotations

import argparse
import sys
import time

from fitbench.cli import add_common, int_list, name_list
from fitbench.common import Context, log, run_context, simulate, warm_up
from fitbench.report import print_table, pyplot, save_figure, save_json
from subedit import capture, fit
from subedit.fit import segments
from subedit.simulate import volumes

MATERIALS = tuple(name for name in volumes.LIBRARY if name != "homogeneous")


def run_segments(ctx: Context, materials: list[str], scale: float, photons: int, tolerance: float,
                 candidates: list[int]) -> dict:
    """Every sample at every n; the choice at ``tolerance``."""
    figures = {}
    for name in materials:
        cap = simulate(ctx, name, scale, photons)
        log(f"ingest {name}; fit at n = {segments.REFERENCE_SEGMENTS}, {', '.join(map(str, candidates))}")
        start = time.perf_counter()
        tensor = capture.ingest(cap.folder)
        ingest = time.perf_counter() - start
        choice = segments.choose_segments(tensor, fit.FitOptions(device=ctx.device), tolerance, candidates,
                                          exhaustive=True)
        figures[name] = {"size": [cap.width, cap.height], "ingest_seconds": ingest, **choice.summary()}
    rows = []
    for name, f in figures.items():
        for trial in sorted(f["segments_tried"], key=lambda t: t["segments"]):
            rows.append([name, trial["segments"], trial["error"], trial["model_error"], trial["seconds"],
                         trial["texture_bytes"] / 1e6, "kept" if trial["segments"] == f["segments"] else ""])
    print_table(f"error, fit time and texture size against segments (tolerance {tolerance:g})",
                ["sample", "n", "error avg", "model error avg", "fit s", "textures MB", ""], rows,
                notes=[f"Monte Carlo captures at scale {scale:g}, {photons} photons per beam and channel",
                       "kept: the smallest n whose average error is within the tolerance of n = 24's"])
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for name, f in figures.items():
        trials = sorted(f["segments_tried"], key=lambda t: t["segments"])
        n = [t["segments"] for t in trials]
        for ax, key, scale_by in zip(axes, ("error", "seconds", "texture_bytes"), (1, 1, 1e-6), strict=True):
            values = [t[key] * scale_by for t in trials]
            (line,) = ax.plot(n, values, marker="o", label=name)
            kept = n.index(f["segments"])
            ax.plot([n[kept]], [values[kept]], marker="*", markersize=14, color=line.get_color())
    for ax, label in zip(axes, ("average relative error (stored material)", "fit time (s)", "textures (MB, float32)"),
                         strict=True):
        ax.set_xlabel("segments n")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Segments against accuracy, speed and size ({ctx.device_name}; star: kept at tolerance "
                 f"{tolerance:g})")
    save_figure(fig, ctx.out / "segments.png")
    return {"scale": scale, "photons": photons, "tolerance": tolerance, "materials": figures}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common(parser)  # --device, --out, --seed, --scale, --photons, --segments (unused here), --work
    parser.add_argument("--tolerance", type=float, default=segments.DEFAULT_TOLERANCE,
                        help=f"the auto search's tolerance (default {segments.DEFAULT_TOLERANCE:g})")
    parser.add_argument("--candidates", type=int_list, default=list(segments.CANDIDATES),
                        help="candidates below 24 (default 4,6,8,12,16)")
    parser.add_argument("--materials", type=name_list, default=list(MATERIALS),
                        help="comma-separated library samples (default: all but homogeneous)")
    args = parser.parse_args(argv)
    with run_context(args, "subedit-segments-bench-") as ctx:
        ctx.device_name = warm_up(args.device)
        save_json(ctx, "segments", run_segments(ctx, args.materials, args.scale, args.photons, args.tolerance,
                                                args.candidates))
    return 0


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
