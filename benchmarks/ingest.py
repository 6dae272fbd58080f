"""Capture ingest benchmark: wall time and peak memory of subedit.capture.ingest on a jade-sized capture.

Builds a capture with the in-model generator (veined wax, every pixel a beam; the default
260 x 260 pixels at 0.25 mm with rs = 4.9 mm give a stencil of K = 1201 offsets, like the
paper's jade sample), or takes an existing one (``--capture``), then ingests it in a fresh child
process, so that the process's peak resident set (ru_maxrss) reflects ingest alone. Prints the
generation time, the time only to decode the images (one thread, and a pool of the machine's
cores: the floor of issue 16's goal, ingest at most 1.5 x that), ingest wall time, the process
CPU of a pooled read and of ingest (fairer than walls where other work shares the cores),
tracemalloc peak, ru_maxrss growth and their ratios to the tensor's bytes; ``--threads 1 2 4 ...``
adds the pooled read and ingest at each decoding thread count; ``--json`` writes them.

Usage: python benchmarks/ingest.py [--size N] [--keep DIR] [--photons P] [--capture DIR] [--threads N ...]
       [--json FILE]
"""

from __future__ import annotations

import argparse
import json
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

from fitbench.stages import read_only  # noqa: E402
from subedit import capture  # noqa: E402
from subedit.io import textures  # noqa: E402
from subedit.model import analytic  # noqa: E402

MIB = 1 << 20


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
    """Seconds to decode every image with a pool of ``threads`` (default the machine's cores), one thread an
    image, as ingest reads."""
    manifest = capture.read_manifest(folder)
    paths = [folder / image.file for image in manifest.images]
    start = time.perf_counter()
    with textures.one_thread_per_image(), ThreadPoolExecutor(threads or os.cpu_count() or 1) as pool:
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


def report(size: int, pitch: float, radius: float, built: dict, figures: dict) -> None:
    """Print the figures, one per line."""
    tensor = figures["tensor_bytes"]
    print(f"capture   {size} x {size} px, pitch {pitch} mm, rs {radius} mm: m = {figures['m']}, "
          f"K = {figures['K']}, {built['images']} images, {built['disk_bytes'] / MIB:.1f} MiB on disk, "
          f"generated in {built['generate_s']:.1f} s")
    print(f"tensor    {tensor / MIB:.1f} MiB (rd float32 + mask), {figures['valid_fraction']:.3f} of entries valid; "
          f"one image {figures['image_bytes'] / MIB:.2f} MiB")
    print(f"read      {figures['read_serial_s']:.2f} s in one thread, {figures['read_pool_s']:.2f} s with "
          f"{os.cpu_count()} threads (only decoding the images)")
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
    parser.add_argument("--measure", type=Path, default=None, help=argparse.SUPPRESS)  # the child's entry
    args = parser.parse_args()
    if args.measure is not None:
        print(json.dumps(measure(args.measure)))
        return 0
    with tempfile.TemporaryDirectory(prefix="subedit-ingest-") as tmp:
        if args.capture is not None:
            manifest = capture.read_manifest(args.capture)
            folder, built = args.capture, {"generate_s": 0.0, "images": len(manifest.images),
                                           "disk_bytes": sum(f.stat().st_size for f in args.capture.iterdir())}
            args.size, args.pitch, args.radius = manifest.width, manifest.pixel_pitch_mm, manifest.max_radius_mm
        else:
            folder = args.keep if args.keep is not None else Path(tmp) / "capture"
            built = build(folder, args.size, args.pitch, args.radius, args.photons)
        child = subprocess.run([sys.executable, __file__, "--measure", str(folder)],
                               capture_output=True, text=True, check=True)
        figures = json.loads(child.stdout.splitlines()[-1])
        report(args.size, args.pitch, args.radius, built, figures)
        if args.threads:
            figures["threads"] = thread_sweep(folder, args.threads)
        if args.json is not None:
            args.json.write_text(json.dumps({**built, **figures, "size": args.size}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
