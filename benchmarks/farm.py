"""The farm: throughput against workers, scheduling overhead, first-frame cost (``subedit farm render``).

Every figure is of the whole command a TD runs (``subedit farm render ... --json`` in a fresh process,
outputs written), split into what the user waits for:

* ``wall``: the command from start to exit (imports, cluster start, job, shutdown);
* ``job``: the job alone, first task submitted to last result (``seconds`` in the JSON);
* ``frame``: the mean of the workers' own per-frame ``total`` (stage open, passes, file writes);
* ``overhead``: per frame after each worker's first, the time between its frames that their own
  totals do not fill (Dask's scheduling, the client's round trips, idle waits), as a fraction of
  ``frame`` (a worker's first frame also waits for the worker process to import the toolkit);
* ``first``: each worker's first frame (stage open, materials baked, kernels loaded, device set-up),
  and ``fps after``: frames per second once every worker has rendered its first.

Modes:

``cpu`` (default): 16-frame shots (:func:`subedit.testing.scenes.animated_shot`, 6,400 shading
points, 64 x 64) with a local cluster of 1 and of 2 workers (``--workers``); goals: throughput ratio
>= 1.8, overhead <= 5 % of a frame. Two shots (``--shots``), because a worker's kept state decides
the ratio: ``static`` (a still plane under a turning key light: each worker's first frame sets up
its device scene and evaluates the profiles while it stores the pair table, and every later frame
sums the table, about 20x cheaper, so the first frame is a fixed cost that a second worker pays
again) and ``deforming`` (the plane ripples: every frame has its own device scene and evaluates
its profiles). A worker's CPU launches run on ``SUBEDIT_CPU_THREADS`` threads (``kernels.tiling``);
so that the ratio measures workers, not threads, every run gives each worker the same share,
``--threads`` (default: the cores over the largest worker count, one core each on this machine). A
row renders with one worker on every core, as a farm node would. The last rows are the ceiling: the
same frames as 1 and as N plain ``subedit render`` processes at once, each on a contiguous share of
the frames (:func:`independent`), which also keep their state and pay their first frames, but have no
scheduler, client or worker threads: their ratio is what this machine gives N processes, and the
farm's ratio over it is the farm's own efficiency.

``gpu``: one GPU worker started with Dask's CLI (``dask worker --resources GPU=1``, as on a farm)
rendering 48 frames of the demo shot at 1920 x 1080 to EXR (``--device cuda``); goal >= 20 frames/s
after the first. The shot is ``--shot`` (e.g. ``build/demo/shot.usda`` of ``make demo
DEVICE=cuda``) or is built: the demo wax (:func:`subedit.model.analytic.demo_material`) on
pymeshlab's bunny remeshed by ``subedit mesh --for-material`` and ``examples/shot.py``.

``gpus`` (issue 20): a scheduler and one worker per GPU of this host (``CUDA_VISIBLE_DEVICES``
per worker, ``--resources GPU=1``), for each count of ``--gpus`` (default 1 2 4 8, those the host
has), 240 frames of the demo shot at 1920 x 1080 to EXR; frames per second against workers, the
first-frame cost and the frame count per worker; with ``--kill`` one worker is killed (SIGKILL)
mid-job at every count and no frame may be lost.

    python benchmarks/farm.py cpu
    python benchmarks/farm.py cpu --shots deforming
    python benchmarks/farm.py gpu
    python benchmarks/farm.py gpus --gpus 1 2 4 8 --kill
    python benchmarks/farm.py gpu --frames 3 --resolution 64x36 --device cpu   # a quick check of the path
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import exits  # one line and exit code 2 for bad input, as the tools

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "docs" / "benchmarks"
#: Dask's CLI, run by this interpreter (its ``bin`` folder need not be on PATH, e.g. with ``pip --target``).
DASK = [sys.executable, "-m", "dask"]


def run_subedit(*args, capture: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "subedit_tools.main", *map(str, args)],
                          capture_output=capture, text=True, check=False)


def farm_render(shot: Path, out: Path, frames: str, resolution: str, device: str, where: list[str],
                extra: list[str] = ()) -> dict:
    """Run ``subedit farm render --json``; the record with ``wall`` added."""
    start = time.perf_counter()
    run = run_subedit("farm", "render", shot, "-o", out / "f.####.exr", "--frames", frames, "--resolution", resolution,
                  "--device", device, *where, *extra, "--json")
    wall = time.perf_counter() - start
    if run.returncode != 0:
        raise exits.CommandFailed("subedit farm render", run.returncode, run.stderr)
    record = json.loads(run.stdout)
    record["wall"] = wall
    return record


def independent(shot: Path, out: Path, frames: int, resolution: str, processes: int, threads: int) -> dict:
    """The same frames as ``processes`` plain ``subedit render --json`` runs at once, each on a contiguous
    share of the frames with ``threads`` CPU threads: what the machine itself gives to that many
    processes that keep their state, with no scheduler, client or worker threads. ``job_s`` is the
    longest run's own frames (stage open, passes, writes), as a farm job counts its workers' frames."""
    bounds = [round(k * frames / processes) for k in range(processes + 1)]
    env = {**os.environ, "SUBEDIT_CPU_THREADS": str(threads)}
    start = time.perf_counter()
    runs = [subprocess.Popen([sys.executable, "-m", "subedit_tools.main", "render", str(shot), "-o",
                              str(out / f"p{k}.####.exr"), "--frames", f"{bounds[k] + 1}:{bounds[k + 1]}",
                              "--resolution", resolution, "--device", "cpu", "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
            for k in range(processes)]
    results = [r.communicate() for r in runs]
    wall = time.perf_counter() - start
    busy, first = [], []
    for run, (stdout, stderr) in zip(runs, results, strict=True):
        if run.returncode != 0:
            raise exits.CommandFailed("subedit render", run.returncode, stderr)
        totals = [f["seconds"]["total"] for f in json.loads(stdout)["frames"]]
        busy.append(sum(totals))
        first.append(totals[0])
    return {"processes": processes, "threads_per_process": threads, "load_average": os.getloadavg()[0],
            "job_s": max(busy), "fps_job": frames / max(busy), "wall_s": wall, "busy_s": busy,
            "first_frame_s": first}


def figures(record: dict) -> dict:
    """The figures of the module notes from a ``--json`` record (frames' ``started``/``finished`` clocks)."""
    frames = record["frames"]
    by_worker: dict[str, list[dict]] = {}
    for f in sorted(frames, key=lambda f: f["started"]):
        by_worker.setdefault(f["worker"], []).append(f)
    workers = len(by_worker)
    mean = sum(f["seconds"]["total"] for f in frames) / len(frames)
    # Steady state: each worker from the end of its first frame to the end of its last; what its frames'
    # own totals do not fill is the scheduling overhead (Dask, the client, idle time).
    later = [fs[1:] for fs in by_worker.values()]
    count = sum(len(fs) for fs in later)
    span = sum(fs[-1]["finished"] - fs[0]["finished"] for fs in by_worker.values())
    busy = sum(f["seconds"]["total"] for fs in later for f in fs)
    overhead = (span - busy) / count if count else 0.0
    steady = max(f["finished"] for f in frames) - max(fs[0]["finished"] for fs in by_worker.values())
    return {"frames": len(frames), "workers": workers, "load_average": os.getloadavg()[0], "cores": os.cpu_count(),
            "wall_s": record["wall"], "job_s": record["seconds"],
            "fps_job": len(frames) / record["seconds"], "fps_wall": len(frames) / record["wall"],
            "frame_s": mean, "overhead_s": overhead, "overhead_fraction": overhead / mean,
            "first_frame_s": {w: fs[0]["seconds"]["total"] for w, fs in by_worker.items()},
            "fps_after_first": (len(frames) - workers) / steady if steady > 0 else None,
            "frames_per_worker": {w: len(fs) for w, fs in by_worker.items()},
            "passes_s": {k: sum(f["seconds"][k] for f in frames) / len(frames) for k in frames[-1]["seconds"]}}


@contextmanager
def dask_cluster(gpus: list[int | None], folder: Path):
    """A scheduler and one worker per entry of ``gpus`` started with Dask's CLI (None: a CPU worker; an
    integer: a GPU worker owning that card through ``CUDA_VISIBLE_DEVICES``, offering ``GPU=1``).
    Yields the scheduler's address and the workers' processes."""
    info = folder / "scheduler.json"
    info.unlink(missing_ok=True)
    quiet = {**os.environ, "DASK_DISTRIBUTED__LOGGING__DISTRIBUTED": "error"}
    procs = [subprocess.Popen([*DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(info)], env=quiet)]
    workers = []
    try:
        deadline = time.monotonic() + 60
        while not info.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        for gpu in gpus:
            args = [*DASK, "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                    "--no-dashboard", "--preload", "subedit.farm.preload"]
            env = dict(quiet)
            if gpu is not None:
                args += ["--resources", "GPU=1", "--name", f"gpu-{gpu}"]
                env["CUDA_VISIBLE_DEVICES"] = str(gpu)
            workers.append(subprocess.Popen(args, env=env))
        procs += workers
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(len(gpus), timeout=120)
        yield address, workers
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def cpu_shot(folder: Path, frames: int, deform: bool) -> Path:
    import subedit  # noqa: F401
    from subedit.testing import scenes

    return Path(scenes.animated_shot(folder, (1, frames), count=80, dome_switch=frames // 2, deform=deform))


#: The demo bunny's scale, in metres: pymeshlab's sample bunny at its real 15.6 cm.
DEMO_SCALE = 0.25


def demo_shot(folder: Path, frames: int, resolution: str, scale: float = DEMO_SCALE, mesh: str = "bunny.usda") -> Path:
    """The demo shot (module notes), built in ``folder``; ``scale``: the bunny's, into ``mesh``."""
    import pymeshlab
    import subedit  # noqa: F401
    from subedit.model import analytic
    from subedit.usd import material_io

    material = material_io.write_material(analytic.demo_material(64, 64), folder / "material" / "wax.usda",
                                          name="YellowWax")
    bunny = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes" / "bunny.obj"
    built = run_subedit("mesh", bunny, "-o", folder / mesh, "--units", "m", "--scale", f"{scale:g}",
                        "--for-material", material, "--uv", "planar")
    if built.returncode != 0:
        raise exits.CommandFailed("subedit mesh", built.returncode, built.stderr)
    shot = folder / "shot.usda"
    built = subprocess.run([sys.executable, str(REPO / "examples" / "shot.py"), str(shot), "--model",
                            str(folder / mesh), "--material", str(material), "--resolution", resolution,
                            "--frames", f"1:{frames}"], capture_output=True, text=True)
    if built.returncode != 0:
        raise exits.CommandFailed("examples/shot.py", built.returncode, built.stderr)
    return shot


def show(label: str, fig: dict) -> None:
    first = ", ".join(f"{v:.2f}" for v in fig["first_frame_s"].values())
    after = f"{fig['fps_after_first']:.2f}" if fig["fps_after_first"] else "-"
    print(f"{label}: {fig['frames']} frames on {fig['workers']} workers (load average {fig['load_average']:.1f} on "
          f"{fig['cores']} cores): job {fig['job_s']:.2f} s "
          f"({fig['fps_job']:.2f} frames/s), command {fig['wall_s']:.2f} s; frame {fig['frame_s']:.3f} s, "
          f"overhead {fig['overhead_s'] * 1e3:.1f} ms/frame ({100 * fig['overhead_fraction']:.1f} %); "
          f"first frame per worker {first} s; {after} frames/s after; per worker {fig['frames_per_worker']}")


def chart(series: dict[str, list[dict]], path: Path, title: str) -> None:
    """Frames per second against workers, one line per shot, each with its linear scaling."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.4))
    for label, rows in series.items():
        workers = [r["workers"] for r in rows]
        line, = ax.plot(workers, [r["fps_job"] for r in rows], "o-", label=f"{label} (job)")
        ax.plot(workers, [rows[0]["fps_job"] * w / workers[0] for w in workers], "--", color=line.get_color(),
                lw=0.8, label=f"{label}, linear")
    ax.set_xlabel("workers")
    ax.set_ylabel("frames per second")
    ax.set_xticks(workers)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", nargs="?", default="cpu", choices=("cpu", "gpu", "gpus"))
    parser.add_argument("--frames", type=int, help="frames (default: cpu 16, gpu 48, gpus 240)")
    parser.add_argument("--resolution", help="image size (default: cpu 64x64, gpu and gpus 1920x1080)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="cpu: worker counts (default 1 2)")
    parser.add_argument("--threads", type=int, help="cpu: CPU threads per worker (default: cores / largest count)")
    parser.add_argument("--shots", nargs="+", choices=("static", "deforming"), default=["static", "deforming"],
                        help="cpu: the shots (default both: a still plane under turning lights, a rippling one)")
    parser.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4, 8],
                        help="gpus: GPU worker counts, those above the host's GPUs dropped (default 1 2 4 8)")
    parser.add_argument("--kill", action="store_true", help="gpus: kill one worker mid-job at every count")
    parser.add_argument("--device", help="gpu and gpus: Warp device (default cuda; cpu checks the path)")
    parser.add_argument("--shot", type=Path, help="gpu and gpus: an existing shot instead of the built demo shot")
    parser.add_argument("--keep", type=Path, help="keep the shot and renders in this folder")
    parser.add_argument("--out", type=Path, default=OUT, help="folder for the JSON and chart")
    args = parser.parse_args()
    frames = args.frames or {"cpu": 16, "gpu": 48, "gpus": 240}[args.mode]
    resolution = args.resolution or ("64x64" if args.mode == "cpu" else "1920x1080")
    device = args.device or ("cpu" if args.mode == "cpu" else "cuda")
    work = args.keep or Path(tempfile.mkdtemp(prefix="subedit-farm-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        if args.mode == "cpu":
            cores = len(os.sched_getaffinity(0))
            threads = args.threads or max(1, cores // max(args.workers))
            series, report = {}, {}
            for kind in args.shots:
                shot = cpu_shot(work / kind, frames, deform=kind == "deforming")
                run_subedit("render", shot, "-o", work / "warm.exr", "--frames", "1", "--resolution", "8x8")  # kernels
                rows = []
                for n in args.workers:
                    os.environ["SUBEDIT_CPU_THREADS"] = str(threads)
                    record = farm_render(shot, work / f"{kind}{n}", f"1:{frames}", resolution, device,
                                         ["--workers", str(n)])
                    rows.append({**figures(record), "threads_per_worker": threads})
                    show(f"cpu, {kind} shot, {n} worker(s), {threads} thread(s) each", rows[-1])
                os.environ["SUBEDIT_CPU_THREADS"] = str(cores)
                node = {**figures(farm_render(shot, work / f"{kind}-node", f"1:{frames}", resolution, device,
                                              ["--workers", "1"])), "threads_per_worker": cores}
                show(f"cpu, {kind} shot, 1 worker, {cores} threads (every core)", node)
                os.environ.pop("SUBEDIT_CPU_THREADS")
                ratio = rows[-1]["fps_job"] / rows[0]["fps_job"] if len(rows) > 1 else None
                alone = [independent(shot, work / f"{kind}-alone{n}", frames, resolution, n, threads)
                         for n in (args.workers[0], args.workers[-1])] if ratio is not None else []
                if ratio is not None:
                    ceiling = alone[-1]["fps_job"] / alone[0]["fps_job"]
                    print(f"{kind} shot: throughput ratio {rows[-1]['workers']}:{rows[0]['workers']} workers: "
                          f"{ratio:.2f} (job), {rows[-1]['fps_wall'] / rows[0]['fps_wall']:.2f} (whole command); "
                          f"the same frames as {alone[-1]['processes']}:{alone[0]['processes']} independent "
                          f"render processes: {ceiling:.2f} ({alone[0]['fps_job']:.2f} and "
                          f"{alone[-1]['fps_job']:.2f} frames/s; first frames "
                          f"{', '.join(f'{t:.2f}' for t in alone[-1]['first_frame_s'])} s), so the farm gives "
                          f"{ratio / ceiling:.0%} of what the machine gives independent processes")
                series[kind] = rows
                report[kind] = {"workers": rows, "one_worker_every_core": node, "ratio_job": ratio,
                                "independent_processes": alone,
                                "ratio_independent": alone[-1]["fps_job"] / alone[0]["fps_job"] if alone else None}
            (args.out / "farm_cpu.json").write_text(json.dumps(report, indent=2))
            chart(series, args.out / "farm_cpu.png", f"farm, CPU workers, {frames} frames at {resolution}")
            return 0
        shot = args.shot or demo_shot(work / "demo", frames, resolution)
        if args.mode == "gpu":
            with dask_cluster([0 if device == "cuda" else None], work) as (address, _):
                record = farm_render(shot, work / "gpu", f"1:{frames}", resolution, device, ["--scheduler", address])
            fig = figures(record)
            show(f"{device}, one worker", fig)
            (args.out / f"farm_gpu_{device}.json").write_text(json.dumps(fig, indent=2))
            return 0
        have = _gpu_count() if device == "cuda" else max(args.gpus)
        rows = []
        for n in [g for g in args.gpus if g <= have]:
            out = work / f"gpus{n}"
            with dask_cluster(list(range(n)) if device == "cuda" else [None] * n, work) as (address, workers):
                killer = _kill_later(out, workers[-1], max(1, frames // 10)) if args.kill else None
                record = farm_render(shot, out, f"1:{frames}", resolution, device, ["--scheduler", address])
                if killer is not None:
                    killer.join()
            fig = figures(record)
            fig["killed_one"] = bool(args.kill)
            fig["lost_frames"] = frames - len(list(out.glob("f.*.exr")))
            rows.append(fig)
            show(f"{n} GPU worker(s)" + (" (one killed mid-job)" if args.kill else ""), fig)
            if fig["lost_frames"]:
                print(f"LOST {fig['lost_frames']} frames")
        (args.out / f"farm_gpus_{device}.json").write_text(json.dumps(rows, indent=2))
        chart({"demo shot": rows}, args.out / f"farm_gpus_{device}.png",
              f"farm, GPU workers, {frames} frames at {resolution}")
        for r in rows:
            print(f"  {r['workers']} workers: {r['fps_job']:.2f} frames/s "
                  f"({r['fps_job'] / (rows[0]['fps_job'] * r['workers'] / rows[0]['workers']):.0%} of linear)")
        return 0
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


def _gpu_count() -> int:
    run = subprocess.run(["nvidia-smi", "--list-gpus"], capture_output=True, text=True)
    return len(run.stdout.strip().splitlines()) if run.returncode == 0 else 0


def _kill_later(out: Path, worker: subprocess.Popen, after: int):
    """A thread that kills ``worker``, a ``dask worker`` process with its nanny's worker process (a node
    lost), once ``after`` frames are written."""
    import threading

    import psutil

    def kill() -> None:
        while worker.poll() is None and len(list(out.glob("f.*.exr"))) < after:
            time.sleep(0.05)
        if worker.poll() is None:
            for proc in [*psutil.Process(worker.pid).children(recursive=True), psutil.Process(worker.pid)]:
                proc.send_signal(signal.SIGKILL)

    thread = threading.Thread(target=kill, daemon=True)
    thread.start()
    return thread


if __name__ == "__main__":
    sys.exit(exits.run(main))
