"""Output-set benchmark: what publishing a material layer as one checked output set costs.

Times ``material_io.write_material`` (staging, checked writes, header read-back, fsyncs,
content hashing, ordered renames; docs/design.md section 6.5) against writing the same textures
and layer straight into a folder (``write_textures`` and ``save_stage``, no set), on one
material of the given size. Prints the median of several runs of each and the overhead.

Usage: python benchmarks/publish.py [--size N] [--segments N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

# Benchmark the working tree, not whatever copy of the package the virtualenv last installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from pxr import Usd  # noqa: E402
from subedit.model import analytic  # noqa: E402
from subedit.usd import material_io, stage_io  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=256, help="material width and height in texels")
    parser.add_argument("--segments", type=int, default=24)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    material = analytic.demo_material(width=args.size, height=args.size, seed=1, segments=args.segments)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)

        def plain() -> None:
            files = material_io.write_textures(material, folder / "plain" / "textures", "Wax")
            stage = Usd.Stage.CreateInMemory("plain.usda")
            material_io.author_material(stage, "/Wax", material,
                                        {k: material_io.relative_asset(f, folder / "plain" / "p.usda")
                                         for k, f in files.items()})
            stage_io.save_stage(stage, folder / "plain" / "p.usda")

        def published() -> None:
            material_io.write_material(material, folder / "set" / "wax.usda", name="Wax")

        times = {}
        for name, run in (("plain", plain), ("output set", published)):
            samples = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                run()
                samples.append(time.perf_counter() - start)
            times[name] = statistics.median(samples)
        size = sum(p.stat().st_size for p in (folder / "set" / "textures").iterdir())
    print(f"material {args.size}x{args.size}, {args.segments} segments, {size / 2**20:.1f} MiB of textures")
    for name, seconds in times.items():
        print(f"  {name:>10}: {seconds * 1e3:8.1f} ms (median of {args.repeats})")
    print(f"  overhead  : {(times['output set'] / times['plain'] - 1) * 100:+.0f} %")


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
