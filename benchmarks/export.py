"""Export benchmark: how long ``subedit export`` takes, and how much of each library sample a
homogeneous-shape production model (Burley's normalised diffusion) cannot show.

Sub-commands (each prints a table, writes ``export_NAME.json`` and a chart into ``--out``):

* ``time``: the whole ``subedit export`` command (as the user waits for it: start-up, reading,
  fitting, textures, layer) on an analytic ``--size`` x ``--size`` material (default 260, the
  jade sample's size), for both targets, ``--repeats`` times; the command's own per-stage seconds
  from ``--json``; the machine's load average, since a shared CPU slows every figure; and, for the
  start-up every verb shares, ``subedit --help`` and ``subedit check`` of the source material.
* ``loss``: each library sample simulated by Monte Carlo at ``--scale`` of its paper size with
  ``--photons`` per beam, fitted (``--segments``, default 24), and Burley fitted to every texel: the distribution of
  the shape loss per sample (``export_shape_loss.png``, box plots with the 5th-95th percentiles).
* ``all``: both.

Examples::

    python benchmarks/export.py time                       # CPU, 260 x 260
    python benchmarks/export.py time --baseline /tmp/before  # and an older tree's command, by turns
    python benchmarks/export.py loss --device cuda          # full-size samples on a GPU
    python benchmarks/export.py loss --scale 0.15 --photons 300 --materials yellow-wax,jade

The simulation and fit reuse the fitting benchmark's helpers (``benchmarks/fitbench``). ``loss``
imports neither usd-core nor MaterialX, so it runs on a GPU node that has only the kernels' packages.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from fitbench.cli import add_common, name_list
from fitbench.common import Context, fit_capture, log, run_context, simulate, warm_up
from fitbench.report import print_table, pyplot, save_figure, save_json
from subedit.export import fit_burley
from subedit.simulate import volumes

LOSS_MATERIALS = tuple(volumes.LIBRARY)


def baseline_path(tree: Path, work: Path) -> str:
    """``PYTHONPATH`` that runs the ``subedit`` of the source tree ``tree`` (a ``git worktree`` of an older
    commit) with this environment's packages: its ``python/``, and its ``tools/`` as ``subedit_tools``."""
    tools = work / "baseline-tools"
    tools.mkdir(parents=True, exist_ok=True)
    link = tools / "subedit_tools"
    if not link.exists():
        link.symlink_to(tree.resolve() / "tools", target_is_directory=True)
    return os.pathsep.join([str(tree.resolve() / "python"), str(tools)])


def timed(args: list[str], env: dict | None = None) -> tuple[subprocess.CompletedProcess, float, float]:
    """Run ``subedit ARGS`` in a new interpreter: the result, its wall and its CPU seconds (user + system)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "subedit_tools.main", *args], capture_output=True, text=True,
                          check=True, env=env)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return done, wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def run_time(ctx: Context, size: int, repeats: int, baseline: Path | None = None) -> dict:
    """Time the ``subedit export`` command on a ``size`` x ``size`` analytic material, each target; with
    ``baseline`` (a source tree), that tree's command too, run by turns with this one."""
    from subedit.export.layer import TARGETS  # usd-core and MaterialX: only this sub-command needs them
    from subedit.model import analytic
    from subedit.usd import material_io

    log(f"analytic material {size}x{size}")
    material = analytic.demo_material(width=size, height=size, seed=7)
    source = material_io.write_material(material, ctx.work / "source" / "material.usda", name="Material")
    versions = {"this": None}
    if baseline is not None:
        versions["baseline"] = {**os.environ, "PYTHONPATH": baseline_path(baseline, ctx.work)}
    rows, records = [], []
    for target in sorted(TARGETS):
        for repeat in range(repeats):
            for version, env in versions.items():
                out = ctx.work / f"{version}-{target}-{repeat}" / "exported.usda"
                done, wall, cpu = timed(["export", str(source), "-o", str(out), "--to", target, "--json"], env)
                summary = json.loads(done.stdout)
                stages = summary["materials"][0]["seconds"]
                record = {"version": version, "target": target, "repeat": repeat, "wall_seconds": wall,
                          "cpu_seconds": cpu, "in_command_seconds": summary["seconds"], "stages": stages,
                          "load_average": os.getloadavg()[0]}
                records.append(record)
                record["start_up_seconds"] = wall - summary["seconds"]
                rows.append([version, target, repeat, wall, cpu, record["start_up_seconds"], summary["seconds"],
                             stages["bake"], stages["fit"], stages["textures"], stages["layer"],
                             record["load_average"]])
    print_table(f"subedit export of a {size}x{size} material (goal: <= 2 s on the CPU)",
                ["version", "target", "run", "command s", "CPU s", "start-up s", "in-command s", "read s", "fit s",
                 "textures s", "layer s", "load avg"], rows,
                notes=["command: the whole process as the user waits, interpreter start and imports included",
                       "start-up: the command less its own timed part (interpreter, imports, argument parsing)",
                       "layer: the MaterialX document, the layer and publishing the output set (renames, fsyncs)",
                       "CPU: user + system seconds of the process (all its threads)",
                       f"machine: {os.cpu_count()} cores; a load average above that means shared cores"])
    best = {f"{v}/{t}": min(r["wall_seconds"] for r in records if r["target"] == t and r["version"] == v)
            for v in versions for t in TARGETS}
    others = time_other_commands(source, repeats, versions)
    return {"size": size, "repeats": repeats, "runs": records, "best_wall_seconds": best, "other_commands": others,
            "baseline": str(baseline) if baseline else None, "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine()}


def time_other_commands(source: Path, repeats: int, versions: dict) -> list[dict]:
    """Wall and CPU seconds of ``subedit --help`` and ``subedit check SOURCE``: the start-up every verb pays."""
    records, rows = [], []
    for name, args in (("--help", ["--help"]), ("check", ["check", str(source)])):
        for repeat in range(repeats):
            for version, env in versions.items():
                _, wall, cpu = timed(args, env)
                records.append({"version": version, "command": name, "repeat": repeat, "wall_seconds": wall,
                                "cpu_seconds": cpu, "load_average": os.getloadavg()[0]})
                rows.append([version, f"subedit {name}", repeat, wall, cpu, records[-1]["load_average"]])
    print_table("start-up of other verbs", ["version", "command", "run", "command s", "CPU s", "load avg"], rows)
    return records


def run_loss(ctx: Context, materials: list[str], scale: float, photons: int, segments: int = 24) -> dict:
    """Shape loss of each library sample: simulate, fit, then Burley per texel."""
    figures, losses = {}, {}
    for name in materials:
        cap = simulate(ctx, name, scale, photons)
        run = fit_capture(ctx, cap, segments)
        start = time.perf_counter()
        burley = fit_burley(run.result.material)
        seconds = time.perf_counter() - start
        loss = burley.shape_loss.ravel()
        losses[name] = loss
        figures[name] = {"size": [cap.width, cap.height], "fit_error_avg": run.result.error[1],
                         "burley_seconds": seconds, "t_at_bound": burley.at_bound,
                         **{f"p{q}": float(np.percentile(loss, q)) for q in (5, 25, 50, 75, 95)},
                         "min": float(loss.min()), "avg": float(loss.mean()), "max": float(loss.max())}
    rows = [[n, f"{f['size'][0]}x{f['size'][1]}", f["fit_error_avg"], f["min"], f["p5"], f["p50"], f["avg"],
             f["p95"], f["max"]] for n, f in figures.items()]
    print_table("shape loss per library sample (relative L2, SubEdit profile against Burley's)",
                ["sample", "size", "fit error avg", "min", "p5", "median", "avg", "p95", "max"], rows,
                notes=[f"Monte Carlo captures at scale {scale:g}, {photons} photons per beam and channel, fitted "
                       "with n = 24; the fit's own error is beside the loss for scale"])
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.boxplot([losses[n] for n in figures], whis=(5, 95), showfliers=False)
    ax.set_xticks(range(1, len(figures) + 1), list(figures), rotation=30, ha="right")
    ax.set_ylabel("shape loss (relative L2)")
    ax.set_title(f"Burley's diffusion against SubEdit profiles ({ctx.device_name}, scale {scale:g})")
    ax.grid(axis="y", alpha=0.3)
    save_figure(fig, ctx.out / "export_shape_loss.png")
    return {"scale": scale, "photons": photons, "segments": segments, "materials": figures}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=("time", "loss", "all"))
    add_common(parser)  # --device, --out, --seed, --scale, --photons, --segments (of the loss fits), --work
    parser.add_argument("--size", type=int, default=260, help="time: material size in texels (default 260)")
    parser.add_argument("--repeats", type=int, default=3, help="time: runs per target (default 3)")
    parser.add_argument("--baseline", type=Path, help="time: also time the subedit of this source tree (e.g. "
                        "`git worktree add /tmp/before main`), by turns with this one, in this environment")
    parser.add_argument("--materials", type=name_list, default=list(LOSS_MATERIALS),
                        help="loss: comma-separated library samples (default: all)")
    args = parser.parse_args(argv)
    with run_context(args, "subedit-export-bench-") as ctx:
        if args.command in ("time", "all"):
            ctx.device_name = "cpu"
            save_json(ctx, "export_time", run_time(ctx, args.size, args.repeats, args.baseline))
        if args.command in ("loss", "all"):
            ctx.device_name = warm_up(args.device)
            save_json(ctx, "export_shape_loss", run_loss(ctx, args.materials, args.scale, args.photons,
                                                         args.segments))
    return 0


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
