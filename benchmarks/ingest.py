"""Capture ingest benchmark: wall time and peak memory of subedit.capture.ingest on a jade-sized capture.

Builds a capture with the in-model generator (veined wax, every pixel a beam; the default
260 x 260 pixels at 0.25 mm with rs = 4.9 mm give a stencil of K = 1201 offsets, like the
paper's jade sample), or takes an existing one (``--capture``), then ingests it in a fresh child
process, so that the process's peak resident set (ru_maxrss) reflects ingest alone. Prints the
generation time, the time only to decode the images (one thread, and a pool of ingest's
decoding threads: the floor of issue 16's goal, ingest at most 1.5 x that), ingest wall time, the process
CPU of a pooled read and of ingest (fairer than walls where other work shares the cores),
tracemalloc peak, ru_maxrss growth and their ratios to the tensor's bytes; ``--threads 1 2 4 ...``
adds the pooled read and ingest at each decoding thread count; ``--processes 4 8 ...`` the read alone
in that many forked processes (Linux), each decoding a contiguous share of the images: opening an image
holds the GIL, so threads stop gaining after a few and processes show what the read could be without it
(docs/benchmarks.md, "Host work on a few threads, and where ingest stands on 16 cores"). They fork from
a child process that has started no thread of its own (forking a process whose pools are running is not
safe). ``--breakdown`` times what ingest does beyond reading, each part alone: first touching a fresh
tensor's memory, and the direct store over the images held in memory, on one thread and on ingest's
decoding threads; ``--json`` writes them.

Usage: python benchmarks/ingest.py [--size N] [--keep DIR] [--photons P] [--capture DIR] [--threads N ...]
       [--processes N ...] [--breakdown] [--json FILE]
"""

from __future__ import annotations

import argparse
import importlib
import json
import multiprocessing
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# Benchmark the working tree, not whatever copy of the package the virtualenv last installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

import exits  # noqa: E402  (one line and exit code 2 for bad input, as the tools)
import numpy as np  # noqa: E402
from fitbench.stages import read_only  # noqa: E402
from subedit import capture  # noqa: E402
from subedit.io import limits, textures  # noqa: E402
from subedit.model import analytic  # noqa: E402
from subedit.model.stencil import stencil_offsets  # noqa: E402

MIB = 1 << 20
PAGE = 4096  # bytes: touching one of them per page faults every page in
# The module, not the function that subedit.capture exports under the same name.
ingest_module = importlib.import_module("subedit.capture.ingest")


def current_rss() -> int:
    """Resident set size now, in bytes (Linux /proc; elsewhere the peak so far, a lower bound on growth)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return peak_rss()


def peak_rss() -> int:
    """Peak resident set size of this process so far, in bytes (ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def build(folder: Path, size: int, pitch: float, radius: float, photons: float | None) -> dict:
    """Generate the capture; return its figures."""
    start = time.perf_counter()
    weight = analytic.marble_pattern(size, size, seed=7)
    material = analytic.blended_material(weight, analytic.YELLOW_WAX, analytic.BLUE_WAX,
                                         max_radius=radius, pixel_pitch=pitch, segments=24)
    noise = capture.NoiseModel(photons=photons) if photons else None
    manifest = capture.generate_capture(material, folder, beams="all", noise=noise, seed=1)
    files = sum(f.stat().st_size for f in folder.iterdir())
    return {"generate_s": time.perf_counter() - start, "images": len(manifest.images), "disk_bytes": files}


def pooled_read(folder: Path, threads: int | None = None) -> float:
    """Seconds to decode every image with a pool of ``threads`` (default ingest's, ``decoding_threads``), one
    thread an image, as ingest reads."""
    manifest = capture.read_manifest(folder)
    paths = [folder / image.file for image in manifest.images]
    start = time.perf_counter()
    with textures.one_thread_per_image(), ThreadPoolExecutor(ingest_module.decoding_threads(threads)) as pool:
        for _ in pool.map(lambda path: capture.read_capture_image(path, manifest.width, manifest.height), paths):
            pass
    return time.perf_counter() - start


def measure(folder: Path) -> dict:
    """Ingest twice in this process: once plain (wall time, ru_maxrss growth), once under tracemalloc."""
    capture.read_manifest(folder)  # warm imports and the file cache for both runs alike
    reads = {key.replace("seconds", "s"): value for key, value in read_only(folder).items()}
    # The process CPU of the pooled read (a second one) and of ingest: fairer than walls on a shared machine.
    cpu = time.process_time()
    reads["read_pool_again_s"] = pooled_read(folder)
    reads["read_pool_cpu_s"] = time.process_time() - cpu
    rss_before = current_rss()
    start, cpu = time.perf_counter(), time.process_time()
    tensor = capture.ingest(folder)
    wall = time.perf_counter() - start
    reads["ingest_cpu_s"] = time.process_time() - cpu
    rss_growth = peak_rss() - rss_before
    figures = {"ingest_s": wall, "rss_growth_bytes": rss_growth, "tensor_bytes": tensor.nbytes,
               "m": tensor.num_points, "K": tensor.num_offsets, "valid_fraction": float(tensor.valid.mean()),
               "image_bytes": tensor.num_points * 3 * 4, **reads, "load_average": os.getloadavg()}
    del tensor
    tracemalloc.start()
    start = time.perf_counter()
    capture.ingest(folder)
    figures["ingest_traced_s"] = time.perf_counter() - start
    figures["traced_peak_bytes"] = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return figures


def thread_sweep(folder: Path, counts: list[int], repeats: int = 2) -> list[dict]:
    """Best-of-``repeats`` seconds of the pooled read (one thread an image) and of ingest with each thread count."""
    manifest = capture.read_manifest(folder)
    capture.ingest(manifest)  # warm imports and the file cache
    rows = []
    for threads in counts:
        best = {"threads": threads, "read_s": float("inf"), "ingest_s": float("inf")}
        for _ in range(repeats):
            best["read_s"] = min(best["read_s"], pooled_read(folder, threads))
            start = time.perf_counter()
            capture.ingest(manifest, threads=threads)
            best["ingest_s"] = min(best["ingest_s"], time.perf_counter() - start)
        print(f"threads {threads:3d}   read {best['read_s']:.3f} s   ingest {best['ingest_s']:.3f} s", flush=True)
        rows.append(best)
    return rows


def _read_share(share: tuple[list[str], int, int]) -> int:
    """Decode one worker process's images; their count (the pixels stay in the worker)."""
    paths, width, height = share
    with textures.one_thread_per_image():
        for path in paths:
            capture.read_capture_image(Path(path), width, height)
    return len(paths)


def process_read(folder: Path, counts: list[int], repeats: int = 2) -> list[dict]:
    """Best-of-``repeats`` seconds to decode every image in each count of forked processes (module notes)."""
    manifest = capture.read_manifest(folder)
    paths = [str(folder / image.file) for image in manifest.images]
    rows = []
    for workers in counts:
        size = -(-len(paths) // workers)
        shares = [(paths[i:i + size], manifest.width, manifest.height) for i in range(0, len(paths), size)]
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            with multiprocessing.get_context("fork").Pool(workers) as pool:
                if sum(pool.map(_read_share, shares)) != len(paths):
                    raise RuntimeError("a worker process did not read its share")
            best = min(best, time.perf_counter() - start)
        rows.append({"processes": workers, "read_s": best})
    return rows


def breakdown(folder: Path) -> dict:
    """Seconds of ingest's work beyond reading, each part alone: first touching a fresh tensor (its float32 Rd,
    uint8 counts and bool zeros, one byte a page), and the direct store (``_ImageStore``, every pixel a beam once)
    into that tensor, now touched, of the images decoded beforehand and held in memory, on one thread and on a
    pool of ingest's decoding threads, in ingest's runs of images. Their sum beside the pooled read shows what
    ingest's overlap and contention cost."""
    manifest = capture.read_manifest(folder)
    offsets = stencil_offsets(manifest.max_radius_mm, manifest.pixel_pitch_mm)
    shape = (manifest.num_points, len(offsets), 3)
    image_bytes = manifest.width * manifest.height * 3 * 4
    limits.check_allocation(len(manifest.images) * image_bytes + 6 * np.prod(shape, dtype=np.float64),
                            f"{folder}: the breakdown's decoded images and tensor")
    start = time.perf_counter()
    tensor = (np.zeros(shape, np.float32), np.zeros(shape, np.uint8), np.zeros(shape, bool))
    for array in tensor:
        array.reshape(-1).view(np.uint8)[::PAGE] = 0
    figures = {"touch_s": time.perf_counter() - start}
    if ingest_module._coverage(manifest).max(initial=0) > 1:  # repeats: accumulated by batches, not stored directly
        print(f"parts     first touch of a fresh tensor {figures['touch_s']:.2f} s; some pixel is a beam in several "
              "images, so ingest accumulates batches instead of the direct store timed here", flush=True)
        return figures
    paths = [folder / image.file for image in manifest.images]
    images = [capture.read_capture_image(path, manifest.width, manifest.height) for path in paths]
    store = ingest_module._ImageStore(tensor, manifest, offsets, capture.read_dark_frame(manifest))
    for j, image in enumerate(images):  # warm: the store's buffers, and the tensor's pages written once
        store(j, image)
    start = time.perf_counter()
    for j, image in enumerate(images):
        store(j, image)
    figures["store_one_thread_s"] = time.perf_counter() - start
    workers = ingest_module.decoding_threads()
    start = time.perf_counter()
    with ThreadPoolExecutor(workers) as pool:  # in runs of images, as ingest queues them (one task a run)
        for _ in ingest_module._map_runs(pool, lambda j: store(j, images[j]), len(images), workers):
            pass
    figures["store_pool_s"], figures["store_pool_threads"] = time.perf_counter() - start, workers
    print(f"parts     first touch of a fresh tensor {figures['touch_s']:.2f} s; the store alone (images in memory) "
          f"{figures['store_one_thread_s']:.2f} s on one thread, {figures['store_pool_s']:.2f} s on {workers}",
          flush=True)
    return figures


def report(size: int, pitch: float, radius: float, built: dict, figures: dict) -> None:
    """Print the figures, one per line."""
    tensor = figures["tensor_bytes"]
    print(f"capture   {size} x {size} px, pitch {pitch} mm, rs {radius} mm: m = {figures['m']}, "
          f"K = {figures['K']}, {built['images']} images, {built['disk_bytes'] / MIB:.1f} MiB on disk, "
          f"generated in {built['generate_s']:.1f} s")
    print(f"tensor    {tensor / MIB:.1f} MiB (rd float32 + mask), {figures['valid_fraction']:.3f} of entries valid; "
          f"one image {figures['image_bytes'] / MIB:.2f} MiB")
    print(f"read      {figures['read_serial_s']:.2f} s in one thread, {figures['read_pool_s']:.2f} s with "
          f"{ingest_module.decoding_threads()} threads (only decoding the images)")
    print(f"ingest    {figures['ingest_s']:.2f} s wall ({figures['ingest_traced_s']:.2f} s under tracemalloc) = "
          f"{figures['ingest_s'] / figures['read_pool_s']:.2f} x the pooled read; "
          f"load average {figures['load_average']}")
    print(f"cpu       pooled read {figures['read_pool_cpu_s']:.2f} s of CPU ({figures['read_pool_again_s']:.2f} s "
          f"wall), ingest {figures['ingest_cpu_s']:.2f} s of CPU = "
          f"{figures['ingest_cpu_s'] / figures['read_pool_cpu_s']:.2f} x")
    print(f"memory    tracemalloc peak {figures['traced_peak_bytes'] / MIB:.1f} MiB "
          f"= {figures['traced_peak_bytes'] / tensor:.3f} x tensor; "
          f"ru_maxrss - RSS before {figures['rss_growth_bytes'] / MIB:.1f} MiB "
          f"= {figures['rss_growth_bytes'] / tensor:.3f} x tensor")


def _child(*args: str):
    """Run this script in a fresh process with hidden ``args``; its last line of output, read as JSON."""
    child = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if child.returncode != 0:
        raise exits.CommandFailed(f"benchmarks/ingest.py {args[0]}", child.returncode, child.stderr)
    return json.loads(child.stdout.splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=260, help="pixels per side of the sample (default 260)")
    parser.add_argument("--pitch", type=float, default=0.25, help="pixel pitch in mm (default 0.25)")
    parser.add_argument("--radius", type=float, default=4.9, help="maximum radius rs in mm (default 4.9)")
    parser.add_argument("--photons", type=float, default=None, help="add shot noise with this many photons a beam")
    parser.add_argument("--keep", type=Path, default=None, help="write the capture here and keep it")
    parser.add_argument("--capture", type=Path, default=None, help="ingest this existing capture instead")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    parser.add_argument("--threads", type=int, nargs="+", default=None,
                        help="also time the read and ingest with each of these decoding thread counts")
    parser.add_argument("--processes", type=int, nargs="+", default=None,
                        help="also time only reading the images in each of these counts of forked processes (Linux)")
    parser.add_argument("--breakdown", action="store_true",
                        help="also time ingest's parts beyond reading alone: a fresh tensor's first touch, the store")
    parser.add_argument("--measure", type=Path, default=None, help=argparse.SUPPRESS)  # the child's entry
    parser.add_argument("--process-read", type=Path, default=None, help=argparse.SUPPRESS)  # the same
    args = parser.parse_args()
    if args.measure is not None:
        print(json.dumps(measure(args.measure)))
        return 0
    if args.process_read is not None:
        print(json.dumps(process_read(args.process_read, args.processes or [1])))
        return 0
    if args.processes and "fork" not in multiprocessing.get_all_start_methods():
        parser.error("--processes needs the fork start method (Linux)")
    if any(n < 1 for n in args.processes or []):
        parser.error(f"--processes {' '.join(map(str, args.processes))}: every count must be at least 1")
    with tempfile.TemporaryDirectory(prefix="subedit-ingest-") as tmp:
        if args.capture is not None:
            manifest = capture.read_manifest(args.capture)
            folder, built = args.capture, {"generate_s": 0.0, "images": len(manifest.images),
                                           "disk_bytes": sum(f.stat().st_size for f in args.capture.iterdir())}
            args.size, args.pitch, args.radius = manifest.width, manifest.pixel_pitch_mm, manifest.max_radius_mm
        else:
            folder = args.keep if args.keep is not None else Path(tmp) / "capture"
            built = build(folder, args.size, args.pitch, args.radius, args.photons)
        figures = _child("--measure", str(folder))
        report(args.size, args.pitch, args.radius, built, figures)
        if args.threads:
            figures["threads"] = thread_sweep(folder, args.threads)
        if args.processes:
            figures["processes"] = _child("--process-read", str(folder), "--processes", *map(str, args.processes))
            for row in figures["processes"]:
                print(f"processes {row['processes']:3d}   read {row['read_s']:.3f} s", flush=True)
        if args.breakdown:
            figures["breakdown"] = breakdown(folder)
        if args.json is not None:
            args.json.write_text(json.dumps({**built, **figures, "size": args.size}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(exits.run(main))
