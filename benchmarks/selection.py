"""Soft-selection benchmark: wall time and memory of subedit.edit.selection.soft_selection by size and rank.

On the embedded demo material (veined wax, ``subedit.model.analytic.demo_material``) of N x N texels,
N in ``--sizes`` (default 64, 128, 192, 256), and Nystrom ranks in ``--ranks`` (default 16, 32,
64, 128), it times one :func:`soft_selection` from eight scribbles (four on the veins, four on
the wax), split into its stages: profile features (``log_profiles`` plus the quadrature
embedding), the default sigmas, and the propagation (affinity columns, Nystrom factor, Woodbury
solve). Memory is the tracemalloc peak of the selection (numpy allocations are traced), against
the feature matrix's bytes. Each point is the best of ``--repeats`` runs. It also prints how far
each rank's mask is from a mask at ``--reference-rank`` (default 512; mean and max absolute
difference), the accuracy the rank buys.

The goal (README/brief): a 256 x 256 material selects in under 2 s at ``DEFAULT_RANK`` on a
2-core CPU. Timings use ``time.perf_counter``; numpy's BLAS threads are left at their default.

Usage: python benchmarks/selection.py [--sizes 64,128,256] [--ranks 16,32,64,128] [--repeats 3]
                                     [--reference-rank 512]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

# Benchmark the working tree, not whatever copy of the package the virtualenv last installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from subedit.edit import selection  # noqa: E402
from subedit.model import analytic  # noqa: E402

MB = 1e6


def scribbles(material_weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eight texel coordinates (S, 2): four where the vein weight is highest (value 1), four lowest (0)."""
    order = np.argsort(material_weight.ravel(), kind="stable")
    width = material_weight.shape[1]
    # Spread the picks over the ranking so they are not four neighbours of one texel.
    high = order[::-1][: len(order) // 10][:: max(1, len(order) // 40)][:4]
    low = order[: len(order) // 10][:: max(1, len(order) // 40)][:4]
    idx = np.r_[high, low]
    points = np.stack([idx % width, idx // width], axis=1).astype(np.float64) + 0.5
    return points, np.r_[np.ones(4), np.zeros(4)]


def timed_selection(material, points, values, rank: int) -> tuple[np.ndarray, dict[str, float]]:
    """One soft selection by stages, as soft_selection does it; returns the mask and stage seconds."""
    t0 = time.perf_counter()
    index, vals = selection.scribble_texels(points, values, material.width, material.height)
    features = selection.profile_features(material)
    t1 = time.perf_counter()
    sigma_a = selection.default_select_sigma(features)
    sigma_s = selection.default_spatial_sigma(material.width, material.height)
    xy = selection.point_coordinates(material.width, material.height)
    t2 = time.perf_counter()
    mask = selection.propagate(features, xy, index, vals, sigma_a, sigma_s, rank=rank)
    t3 = time.perf_counter()
    return mask, {"features": t1 - t0, "sigmas": t2 - t1, "propagate": t3 - t2, "total": t3 - t0,
                  "feature_mb": features.nbytes / MB}


def best_of(material, points, values, rank: int, repeats: int) -> tuple[np.ndarray, dict[str, float]]:
    """The fastest of ``repeats`` runs (stage times of that run), plus the tracemalloc peak of one."""
    runs = [timed_selection(material, points, values, rank) for _ in range(repeats)]
    mask, best = min(runs, key=lambda run: run[1]["total"])
    tracemalloc.start()
    timed_selection(material, points, values, rank)
    best["peak_mb"] = tracemalloc.get_traced_memory()[1] / MB
    tracemalloc.stop()
    # The public entry point must agree with the staged copy above.
    np.testing.assert_allclose(selection.soft_selection(material, points, values, rank=rank).ravel(), mask, atol=1e-6)
    return mask, best


def main(argv: list[str] | None = None) -> None:
    """Run the sweep and print one table row per (size, rank)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="64,128,192,256", help="material sides N (N x N texels)")
    parser.add_argument("--ranks", default="16,32,64,128", help="Nystrom ranks k")
    parser.add_argument("--repeats", type=int, default=3, help="runs per point; the fastest is reported")
    parser.add_argument("--reference-rank", type=int, default=512, help="rank of the reference mask")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    ranks = sorted(int(k) for k in args.ranks.split(","))
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, numpy {np.__version__}; "
          f"DEFAULT_RANK = {selection.DEFAULT_RANK}")
    print(f"{'size':>7} {'m':>6} {'rank':>4} {'features s':>10} {'propagate s':>11} {'total s':>8} "
          f"{'peak MB':>8} {'F MB':>6} {'mean |dmask|':>12} {'max |dmask|':>11}")
    for n in sizes:
        weight = analytic.marble_pattern(n, n, seed=7)
        material = analytic.demo_material(n, n)
        points, values = scribbles(weight)
        reference = selection.soft_selection(material, points, values, rank=args.reference_rank).ravel()
        for rank in ranks:
            mask, t = best_of(material, points, values, rank, args.repeats)
            diff = np.abs(mask - reference)
            flag = "  <- goal 2 s" if (n == 256 and rank == selection.DEFAULT_RANK) else ""
            print(f"{n:>3}x{n:<3} {n * n:>6} {rank:>4} {t['features']:>10.3f} {t['propagate']:>11.3f} "
                  f"{t['total']:>8.3f} {t['peak_mb']:>8.1f} {t['feature_mb']:>6.1f} "
                  f"{diff.mean():>12.5f} {diff.max():>11.4f}{flag}", flush=True)


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
