"""CPU against CUDA: the same fit on both Warp devices, and how far the results differ.

Fits an in-model capture (exact SubEdit Rd of a dipole material, so the solution is known) on
``cpu`` and on ``cuda`` and prints the largest differences of the fitted log profiles and of
the per-point errors. Kernels are the same code; differences come from float32 arithmetic
order inside each thread (fused multiply-adds, math library) and are bounded by the solver's
tolerance times the conditioning of the least constrained knots.

    python benchmarks/devices.py --size 48
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from subedit import capture, fit  # noqa: E402
from subedit.model import analytic  # noqa: E402
from subedit.simulate import volumes  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=48)
    parser.add_argument("--tol", type=float, default=1e-6)
    args = parser.parse_args()
    dense_a = volumes.Medium(sigma_s=(3.0, 3.5, 4.0), sigma_a=(0.8, 1.2, 2.0))
    dense_b = volumes.Medium(sigma_s=(4.0, 3.0, 3.0), sigma_a=(2.0, 1.2, 0.8))
    truth = analytic.blended_material(analytic.marble_pattern(args.size, args.size, seed=2), dense_a, dense_b,
                                      max_radius=2.5, pixel_pitch=0.2, segments=12)
    tensor = capture.exact_stencil(truth)
    results = {dev: fit.fit_tensor(tensor, fit.FitOptions(segments=12, tol=args.tol, device=dev))
               for dev in ("cpu", "cuda")}
    cpu, gpu = results["cpu"], results["cuda"]
    dx = np.abs(cpu.phat - gpu.phat)
    print(f"size {args.size}x{args.size}, K {tensor.num_offsets}, tol {args.tol:g}")
    for name, r in results.items():
        print(f"{name:5s} iterations {r.iterations:3d}  residual {r.residual:.2e}  "
              f"model error avg {r.model_error[1]:.3e}  solve {r.seconds:.3f} s ({r.device})")
    print(f"max |phat_cpu - phat_cuda| = {dx.max():.3e} (relative to 1 + |phat|: "
          f"{(dx / (1 + np.abs(cpu.phat))).max():.3e}); mean {dx.mean():.3e}")
    print(f"max |error map difference| = {np.abs(cpu.error_map - gpu.error_map).max():.3e}")
    return 0


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
