"""Throughput of the Monte Carlo slab simulator: photons and photon steps per second.

Traces every beam of a library material (default yellow-wax at its paper size, 110 x 110) with
N photons per beam and colour channel, on the Warp device given, and prints the figures (and
writes them as JSON with --out). Kernel compilation is excluded: a warm-up launch runs first.
Without --write the images stay in memory (EXR writing is I/O, not simulation).

    python benchmarks/simulate.py --device cpu --size 32x32 --photons 2000
    python benchmarks/simulate.py --device cuda --photons 10000
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from subedit import capture  # noqa: E402
from subedit.simulate import montecarlo, volumes  # noqa: E402

#: iadpython 0.5.3: total reflectance of a semi-infinite slab, albedo 0.990099, g = 0, index-matched.
ADDING_DOUBLING_R = 0.7537473


def validate(device: str, photons: int = 200000) -> None:
    """Thick-slab reflectance on ``device``; prints the deviation in standard errors."""
    albedo = 0.990099
    volume = volumes.Volume(sigma_s=np.full((1, 1, 1, 3), albedo, np.float32),
                            sigma_a=np.full((1, 1, 1, 3), 1 - albedo, np.float32), voxel_size=(1.0, 1.0, 1e4))
    sim = montecarlo.SlabSimulator(volume, 1.0, 1, 1, 1.0, device=device, lateral_limit=1e9)
    outcomes = sim.trace(np.array([[0, 0]]), np.zeros(1, np.int32), 1, photons, seed=11).outcomes.sum(axis=(0, 1))
    n = outcomes.sum()
    r = outcomes[montecarlo.REFLECTED] / n
    sigma = np.sqrt(r * (1 - r) / n)
    print(f"validate on {device}: R = {r:.5f} vs adding-doubling {ADDING_DOUBLING_R:.5f} "
          f"({(r - ADDING_DOUBLING_R) / sigma:+.2f} standard errors, {n} photons)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--material", default="yellow-wax")
    parser.add_argument("--size", default=None, help="WxH (default: the material's)")
    parser.add_argument("--photons", type=int, default=10000, help="photons per beam and channel")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", type=Path, help="also write the capture to this folder")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    parser.add_argument("--validate", action="store_true",
                        help="first check a thick slab's reflectance on the device against adding-doubling")
    args = parser.parse_args()
    if args.validate:
        validate(args.device)

    entry = volumes.library_entry(args.material)
    width, height = map(int, args.size.lower().split("x")) if args.size else entry.size
    volume = entry.volume(width, height)
    beams = capture.beam_pattern(width, height, "all")
    groups = capture.plan_images(beams, entry.max_radius, entry.pitch)
    sim = montecarlo.SlabSimulator(volume, entry.pitch, width, height, entry.max_radius, device=args.device)
    sim.trace(beams[:1], np.zeros(1, np.int32), 1, 64, seed=1)  # compile and warm up

    start = time.perf_counter()
    kernel_seconds, steps, photons = 0.0, 0, 0
    if args.write:
        stats = montecarlo.simulate_capture(volume, args.write, width, height, entry.pitch, entry.max_radius,
                                            args.photons, seed=args.seed, device=args.device)
        kernel_seconds, steps, photons = stats.seconds, stats.steps, stats.photons
    else:
        for images, tallies in montecarlo.simulate_images(sim, groups, args.photons, args.seed):
            kernel_seconds += tallies.seconds
            steps += tallies.steps
            photons += sum(int(im.outcomes.sum()) for im in images)
    wall = time.perf_counter() - start
    figures = {
        "material": entry.name, "size": [width, height], "beams": len(beams), "images": len(groups),
        "photons_per_beam_and_channel": args.photons, "photons": photons, "steps": steps,
        "device": str(sim.device), "device_name": getattr(sim.device, "name", ""), "host": platform.node(),
        "kernel_seconds": kernel_seconds, "wall_seconds": wall,
        "photons_per_second": photons / kernel_seconds, "steps_per_second": steps / kernel_seconds,
        "steps_per_photon": steps / photons, "wrote": str(args.write) if args.write else None,
    }
    for key, value in figures.items():
        print(f"{key:28s} {value:,.4g}" if isinstance(value, float) else f"{key:28s} {value}")
    if args.out:
        args.out.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
