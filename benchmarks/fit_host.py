"""The fit's host work alone (issue 16, item 1): preparation, the outer steps' albedo check and the
post-processing of :func:`subedit.fit.fit_tensor`, each timed as the fit calls it, on one capture.

The solver's kernels are left out (``benchmarks/fit.py stages`` times the whole fit): what is timed is
the numpy work the fit does on the host, so a change to it can be judged on a machine whose cores
are shared, where the kernels' walls swing with the load. Stages (best of ``--repeats``):

* ``prep``: the measurement mask and zeroed ``rd``, the pixel-area table, the noise floor, the
  curvature prior's shot-noise weight and the fraction of pairs at the floor (the last a pass of its
  own at the end of the fit before issue 16, counted here); where the library takes the floor and
  the noise sums on the fit's device (``ForwardModel.noise_floor``), also making the system and the
  forward model they run on, as ``fit_tensor`` does;
* ``start``: the window start's knots from window sums (``fitting.window_start``);
* ``outer``: the albedo check of ``--steps`` outer steps (``fitting._albedo`` over every point; where the
  library runs it on the fit's device, ``NormalSystem.albedos``, with the knots' upload that the fit makes
  each step anyway);
* ``post``: the tails (``extrapolate_tails``) and the stored material (``stored_material``: the
  re-parameterisation and the projected shapes, on ``n + 1`` knots).

The log profiles are the capture's window start (the fit's own first knots, from the window sums on
the CPU). ``SUBEDIT_BENCH_PYTHON=OLD/python`` runs the same script on an older library (the before
column); only calls that existed before issue 16 are used. Prints a table, writes ``fit_host.json``
and a bar chart ``fit_host.png`` into ``--out``::

    python benchmarks/fit_host.py --capture build/work110/yellow-wax-in-model.capture --out build/bench
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

LIBRARY = os.environ.get("SUBEDIT_BENCH_PYTHON") or str(Path(__file__).resolve().parents[1] / "python")
sys.path.insert(0, LIBRARY)

import numpy as np  # noqa: E402
from subedit import capture  # noqa: E402
from subedit.fit import fitting, solver  # noqa: E402

STAGES = ("prep", "start", "outer", "post")


def best_of(repeats: int, fn, *args):
    """The fastest of ``repeats`` calls, in seconds, and the last call's result."""
    seconds, out = float("inf"), None
    for _ in range(repeats):
        begin = time.perf_counter()
        out = fn(*args)
        seconds = min(seconds, time.perf_counter() - begin)
    return seconds, out


def host_stages(folder: Path, segments: int, steps: int, repeats: int) -> dict:
    """Seconds of each host stage of the fit of ``folder`` (see the module docstring)."""
    tensor = capture.ingest(capture.read_manifest(folder))
    rs, pitch = tensor.max_radius_mm, tensor.pixel_pitch_mm
    fast = hasattr(fitting, "pair_noise")  # the one-pass noise sums (issue 16)
    on_device = hasattr(solver.ForwardModel, "noise_floor")  # the noise passes on the fit's device (issue 16)
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, rs, segments)

    def prep():
        measurements = tensor.observed()
        rd = np.where(measurements, tensor.rd, np.float32(0.0)).astype(np.float32, copy=False)
        node_r, node_w = fitting.pixel_nodes(tensor, "pixel")
        if on_device:  # as fit_tensor now prepares: the system and forward model first, then the two passes
            system = solver.NormalSystem(None, None, stencil, tensor.width, tensor.height, 0.01, "cpu",
                                         mean_weight=1.0, assemble=False)
            forward = solver.ForwardModel(system, rd, measurements, node_r, node_w)
            floor = forward.noise_floor()
            noise = fitting.PairNoise(*forward.noise_sums(floor, fitting._floor_limit(floor)))
            noise.curvature_weight(pitch * segments / rs, fitting.CURVATURE_PRIOR)
            return rd, measurements, floor, noise.floor_fraction
        floor = fitting.noise_floor(tensor)
        if fast:
            noise = fitting.pair_noise(rd, measurements, floor)
            noise.curvature_weight(pitch * segments / rs, fitting.CURVATURE_PRIOR)
            return rd, measurements, floor, noise.floor_fraction
        fitting.curvature_weight(rd, measurements, floor, pitch * segments / rs, fitting.CURVATURE_PRIOR)
        return rd, measurements, floor, fitting.at_floor_fraction(rd, measurements, floor)

    prep_s, (rd, measurements, floor, _) = best_of(repeats, prep)
    node_r, node_w = fitting.pixel_nodes(tensor, "pixel")
    empty = np.zeros(tensor.rd.shape, np.float32)
    system = solver.NormalSystem(empty, empty, stencil, tensor.width, tensor.height, 0.01, "cpu",
                                 mean_weight=1.0, assemble=False)
    window = solver.ForwardModel(system, rd, measurements, node_r, node_w).window_sums()
    start_s, x = best_of(repeats, fitting.window_start, *window, floor)
    points = np.ones(tensor.num_points, bool)
    if hasattr(solver.NormalSystem, "albedos"):  # on the fit's device, from each step's upload of the knots
        outer_s, _ = best_of(repeats, lambda: [fitting._albedo(system, fitting._device(x, system), points)
                                               for _ in range(steps)])
    else:
        outer_s, _ = best_of(repeats, lambda: [fitting._albedo(x, points, rs) for _ in range(steps)])

    def post():
        tails = fitting.extrapolate_tails(x, window[1])
        phat = tails.reshape(tensor.height, tensor.width, segments + 1, 3).transpose(0, 1, 3, 2)
        return fitting.stored_material(phat, rs, pitch, radii=tensor.radii_mm)

    post_s, _ = best_of(repeats, post)
    return {"capture": str(folder), "points": tensor.num_points, "stencil": tensor.num_offsets,
            "segments": segments, "outer_steps": steps, "library": LIBRARY, "prep": prep_s, "start": start_s,
            "outer": outer_s, "post": post_s, "total": prep_s + start_s + outer_s + post_s,
            "load": list(os.getloadavg())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capture", type=Path, required=True, help="capture folder (manifest and images)")
    parser.add_argument("--segments", type=int, default=24, help="profile segments n (default 24)")
    parser.add_argument("--steps", type=int, default=9, help="outer steps' albedo checks (default 9)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each stage; the fastest counts")
    parser.add_argument("--out", type=Path, default=Path("build/bench"), help="output folder (build/bench)")
    args = parser.parse_args()
    result = host_stages(args.capture, args.segments, args.steps, args.repeats)
    print(f"host work of the fit of {args.capture.name}: {result['points']} points, K = {result['stencil']}, "
          f"library {LIBRARY}")
    print("  ".join(f"{name} {result[name]:.3f} s" for name in (*STAGES, "total")))
    print("load average (1, 5, 15 min):", tuple(round(v, 2) for v in result["load"]))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fit_host.json").write_text(json.dumps(result, indent=2) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    fig, ax = pyplot.subplots(figsize=(5, 3))
    ax.bar(STAGES, [result[name] for name in STAGES])
    ax.set_ylabel(f"seconds (best of {args.repeats})")
    ax.set_title(f"fit host work, {result['points']} points (load {result['load'][0]:.1f})")
    fig.tight_layout()
    fig.savefig(args.out / "fit_host.png", dpi=100)
    print("wrote", args.out / "fit_host.json", "and fit_host.png")
    return 0


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
