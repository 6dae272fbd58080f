"""The whole fit, stage by stage (issue 16): from the capture folder to the written layer, and the
``subedit fit`` command's own wall time, on one capture.

Stages, as the issue names them: ``read`` (only decoding the capture's images, serially and with a
pool of threads: the floor ingest is measured against), ``ingest``, ``prep`` (preparation of the
targets and weights), ``solve`` (device set-up and PCG, every outer step), ``retarget`` (the outer
steps' forward model, targets and factors on the device; inside ``post`` for the code before
issue 16, which does not time it), ``post`` (the rest of :func:`subedit.fit.fit_tensor`: tails,
filling, re-parameterisation, both error evaluations, the outer steps' host work), ``write`` (the
USD layer and its EXR textures, as ``subedit fit`` writes them) and ``total`` (folder to layer, in
this process, kernels compiled). The command is run as a child process (``python -m
subedit_tools.main fit ... --json``) and its wall time reported with and without the interpreter's
start (the wall time of ``subedit fit --help``).

Only library calls that existed before issue 16 are used, so the same script measures the code
before the change (``SUBEDIT_BENCH_PYTHON=OLD/python``; the child command uses the same library).
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from subedit import capture, fit

from .common import Capture, Context, fit_tensor_timed, log
from .report import print_table, pyplot, save_figure

STAGES = ("ingest", "prep", "solve", "retarget", "post", "write")
REPO = Path(__file__).resolve().parents[2]


def decoding_threads() -> int:
    """Ingest's decoding threads by default (an older library's, for a before column: the machine's cores)."""
    module = importlib.import_module("subedit.capture.ingest")
    return module.decoding_threads() if hasattr(module, "decoding_threads") else os.cpu_count() or 1


def read_only(folder: Path) -> dict:
    """Seconds to decode every image of the capture: in this thread, and with a pool of ingest's decoding threads.

    The pool runs twice: as ingest reads (one decoding thread per image, ``textures.one_thread_per_image``)
    and with OpenImageIO's own threads splitting each image too; ``read_pool_seconds``, the ratio's
    denominator, is the faster, so ingest is held to the fastest plain read.
    """
    from subedit.io import textures

    manifest = capture.read_manifest(folder)
    paths = [folder / image.file for image in manifest.images]
    read = lambda path: capture.read_capture_image(path, manifest.width, manifest.height)  # noqa: E731
    start = time.perf_counter()
    for path in paths:
        read(path)
    serial = time.perf_counter() - start
    pools = {}
    for name, decoding in (("one_thread", textures.one_thread_per_image), ("shared", contextlib.nullcontext)):
        start = time.perf_counter()
        with decoding(), ThreadPoolExecutor(decoding_threads()) as pool:
            for _ in pool.map(read, paths):
                pass
        pools[name] = time.perf_counter() - start
    return {"images": len(paths), "read_serial_seconds": serial, "read_pool_seconds": min(pools.values()),
            "read_pool_one_thread_seconds": pools["one_thread"], "read_pool_shared_seconds": pools["shared"]}


def staged_fit(folder: Path, layer: Path, device: str, segments: int) -> dict:
    """Ingest, fit and write ``folder`` as ``subedit fit`` does, timing each stage."""
    from subedit.io import colour
    from subedit.usd import material_io

    config = colour.resolve_config()
    begin, cpu = time.perf_counter(), time.process_time()
    manifest = capture.read_manifest(folder)
    tensor = capture.ingest(manifest)
    ingest = time.perf_counter() - begin
    options = fit.FitOptions(segments=segments, device=device, ior=manifest.ior)
    result, post = fit_tensor_timed(tensor, options)
    del tensor
    start = time.perf_counter()
    layer.parent.mkdir(parents=True, exist_ok=True)
    material_io.write_material(result.material, layer, error_map=result.error_map, config=config, force=True)
    write = time.perf_counter() - start
    # post: what fit_tensor spends outside prep and the solves; the outer steps' retargeting (device
    # kernels, FitResult.retarget_seconds where the library reports it) is shown apart from it.
    retarget = getattr(result, "retarget_seconds", 0.0)
    return {"ingest": ingest, "prep": result.prep_seconds, "solve": result.seconds, "retarget": retarget,
            "post": post - retarget, "write": write,
            "total": time.perf_counter() - begin, "cpu": time.process_time() - cpu, "iterations": result.iterations,
            "outer_iterations": result.outer_iterations, "error": result.error, "model_error": result.model_error}


def tools_path() -> list[str]:
    """``PYTHONPATH`` of a child running ``subedit fit``: the library measured here, then ``subedit_tools``
    (the installed one, else this checkout's ``tools/`` under that name)."""
    from . import LIBRARY

    paths = [LIBRARY, *(p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)]
    try:
        import subedit_tools  # noqa: F401
        return paths
    except ImportError:
        link = Path(tempfile.mkdtemp(prefix="subedit-tools-")) / "subedit_tools"
        link.symlink_to(REPO / "tools", target_is_directory=True)
        return [*paths, str(link.parent)]


def command_wall(folder: Path, layer: Path, device: str, segments: int) -> dict:
    """Wall time of the ``subedit fit`` command in a child process, its ``--json`` figures, and the start alone."""
    layer.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(tools_path())}
    base = [sys.executable, "-m", "subedit_tools.main", "fit"]
    start = time.perf_counter()
    subprocess.run([*base, "--help"], env=env, check=True, capture_output=True)
    startup = time.perf_counter() - start
    start = time.perf_counter()
    done = subprocess.run([*base, str(folder), "-o", str(layer), "--device", device, "--segments", str(segments),
                           "--force", "--json"], env=env, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - start
    figures = json.loads(done.stdout[done.stdout.index("{"):])
    return {"command_seconds": wall, "startup_seconds": startup, "command_less_startup_seconds": wall - startup,
            "command_ingest_seconds": figures.get("ingest_seconds"), "command_solve_seconds": figures.get("seconds"),
            "command_prep_seconds": figures.get("prep_seconds"), "command_write_seconds": figures.get("output_seconds")}


def stages_chart(path: Path, rows: list[dict], title: str) -> Path:
    """One horizontal bar per capture, split into the stages, with the command's wall time beside it."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(10, 1.6 + 0.9 * len(rows)))
    labels = [r["label"] for r in rows]
    left = np.zeros(len(rows))
    colours = ("tab:blue", "tab:orange", "tab:red", "tab:pink", "tab:purple", "tab:green")
    for stage, colour in zip(STAGES, colours, strict=True):
        widths = np.array([r[stage] for r in rows])
        ax.barh(labels, widths, left=left, color=colour, label=stage)
        left += widths
    for j, r in enumerate(rows):
        if r.get("command_seconds") is not None:
            ax.plot([r["command_less_startup_seconds"]], [j], "k|", markersize=22,
                    label="subedit fit (less start-up)" if j == 0 else None)
        if r.get("goal_seconds"):
            ax.plot([r["goal_seconds"]], [j], "rv", label="goal" if j == 0 else None)
    ax.set_xlabel("seconds (folder to written layer)")
    ax.set_title(title)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return save_figure(fig, path)


def profiled_fit(folder: Path, device: str, segments: int) -> dict:
    """One fit of ``folder`` with every Warp launch timed: per kernel, its launches and the sum of their
    walls (tiles run on all cores at once, so the sums exceed the wall), and the PCG iterations of the
    first solve and of each outer step (docs/design.md sections 2.5, 2.10)."""
    from subedit.fit import solver

    tensor = capture.ingest(capture.read_manifest(folder))
    kernels: dict[str, list] = {}
    steps: list[int] = []
    launch, solve = solver.wp.launch, solver.solve

    def timed_launch(kernel, *args, **kwargs):
        start = time.perf_counter()
        launch(kernel, *args, **kwargs)
        entry = kernels.setdefault(kernel.key, [0, 0.0])
        entry[0] += 1
        entry[1] += time.perf_counter() - start

    def counted_solve(*args, **kwargs):
        out = solve(*args, **kwargs)
        steps.append(out.iterations)
        return out

    solver.wp.launch, solver.solve = timed_launch, counted_solve
    try:
        begin, cpu = time.perf_counter(), time.process_time()
        result = fit.fit_tensor(tensor, fit.FitOptions(segments=segments, device=device))
        wall, cpu = time.perf_counter() - begin, time.process_time() - cpu
    finally:
        solver.wp.launch, solver.solve = launch, solve
    ranked = sorted(kernels.items(), key=lambda kv: -kv[1][1])
    return {"wall": wall, "cpu": cpu, "iterations_per_solve": steps, "outer_iterations": result.outer_iterations,
            "kernels": {name: {"launches": n, "launch_seconds": t} for name, (n, t) in ranked}}


def run_stages(ctx: Context, cap: Capture, segments: int, repeats: int, command: bool,
               goal: float | None = None, kernels: bool = False) -> dict:
    """Time the stages ``repeats`` times (the fastest total is kept) and the command once; print and chart."""
    log(f"stages of the fit of {cap.name} {cap.width}x{cap.height} on {ctx.device_name}")
    reads = read_only(cap.folder)
    runs = []
    for j in range(max(1, repeats)):
        runs.append(staged_fit(cap.folder, ctx.folder(f"stages-{j}.fit") / "material.usda", ctx.device, segments))
    best = min(runs, key=lambda r: r["total"])
    row = {"label": f"{cap.name} {cap.width}x{cap.height}", **best, **reads,
           "ingest_over_read_pool": best["ingest"] / max(reads["read_pool_seconds"], 1e-9), "goal_seconds": goal,
           "runs": runs, "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None}
    if command:
        row.update(command_wall(cap.folder, ctx.folder("stages-command.fit") / "material.usda", ctx.device,
                                segments))
    print_table(f"the fit, stage by stage: {row['label']} (n = {segments}), {ctx.device_name}, best of {len(runs)}",
                ("read 1 s", "read pool s", *(f"{s} s" for s in STAGES), "total s", "cpu s", "ingest/read",
                 "command s", "less start s", "outer", "iters"),
                [[reads["read_serial_seconds"], reads["read_pool_seconds"], *(best[s] for s in STAGES), best["total"],
                  best.get("cpu"), row["ingest_over_read_pool"], row.get("command_seconds"),
                  row.get("command_less_startup_seconds"), best["outer_iterations"], best["iterations"]]],
                ["total: capture folder to written layer in this process, kernels compiled (the issue's goal); "
                 "cpu: this process's CPU time over the same span (all its threads; on a shared machine the "
                 "fairer figure); "
                 "command: `subedit fit --json` in a child process; less start: minus `subedit fit --help`'s wall "
                 "(interpreter start and imports).",
                 f"load average (1, 5, 15 min): {row['load_average']}"])
    if kernels:
        row["profile"] = prof = profiled_fit(cap.folder, ctx.device, segments)
        print_table(f"the fit's kernels: {row['label']}, {ctx.device_name} (wall {prof['wall']:.2f} s, CPU "
                    f"{prof['cpu']:.2f} s; PCG iterations per solve {prof['iterations_per_solve']})",
                    ("kernel", "launches", "sum of launch walls s"),
                    [[name, k["launches"], k["launch_seconds"]] for name, k in prof["kernels"].items()],
                    ["tiles of one launch run on all cores at once, so the sums can exceed the wall"])
    chart = stages_chart(ctx.out / f"stages_{cap.name}_{cap.width}.png", [row], "fit stages")
    return {**row, "chart": chart, "segments": segments}


def given_capture(folder: Path) -> Capture:
    """A :class:`Capture` record of an existing capture folder (``--capture``)."""
    manifest = capture.read_manifest(folder)
    return Capture(folder.name.removesuffix(".capture"), folder, manifest.width, manifest.height,
                   manifest.pixel_pitch_mm, manifest.max_radius_mm, None, source="given")
