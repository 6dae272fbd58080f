"""The fitting benchmark's command line: sub-commands ``table1``, ``speed``, ``stability``, ``stages``,
``albedo``, ``storage`` and ``all`` (documented in ``benchmarks/fit.py``, which calls :func:`main`)."""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

from subedit.simulate import volumes

from .albedo import PHOTON_COUNTS, PITCHES, run_albedo
from .common import Context, warm_up
from .report import save_json
from .speed import ITERATION_CAPS, SEGMENT_SWEEP, run_speed, speed_capture
from .stability import MISSING_FRACTIONS, MISSING_SIGMA, NOISE_SIGMAS, run_stability
from .stages import given_capture, run_stages
from .storage import STORAGE_SIGMAS, run_storage
from .table1 import PAPER_MATERIALS, SYNTHETIC_MATERIALS, run_table1


def number_list(text: str) -> list[float]:
    """Comma-separated numbers."""
    return [float(v) for v in text.split(",") if v.strip()]


def int_list(text: str) -> list[int]:
    """Comma-separated integers."""
    return [int(v) for v in text.split(",") if v.strip()]


def name_list(text: str) -> list[str]:
    """Comma-separated library material names, checked."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    for name in names:
        volumes.library_entry(name)
    return names


def add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cpu", help="Warp device: cpu or cuda (default cpu)")
    parser.add_argument("--out", type=Path, default=Path("build/bench"), help="output folder (default build/bench)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--scale", type=float, default=1.0, help="sample size as a fraction of the default (1.0)")
    parser.add_argument("--photons", type=int, default=4000, help="Monte Carlo photons per beam and channel (4000)")
    parser.add_argument("--segments", type=int, default=24, help="profile segments n (default 24)")
    parser.add_argument("--work", type=Path, help="keep the captures and fitted textures in this folder "
                        "(default: a temporary folder, removed at exit)")


def add_table1(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--materials", type=name_list, default=list(PAPER_MATERIALS + SYNTHETIC_MATERIALS),
                        help="comma-separated library materials (default: the five paper samples, then "
                        "two-material and blocking-wall)")


def add_material(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--material", default="yellow-wax", type=lambda s: name_list(s)[0],
                        help="library material (default yellow-wax)")


def add_speed(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--in-model", action="store_true", help="generate the capture in-model from an analytic "
                        "material (shot noise of --photons; 0: noise-free) instead of simulating it")
    parser.add_argument("--lsqr-scale", type=float, default=0.5,
                        help="run the solver sweeps (CG, PCG, lsqr) on the centred crop of this fraction per axis "
                        "(default 0.5; 1: the whole capture)")
    parser.add_argument("--caps", type=int_list, default=list(ITERATION_CAPS), help="iteration caps (1,2,...,128)")
    parser.add_argument("--segment-list", type=int_list, default=list(SEGMENT_SWEEP),
                        help="segments of sweep (a) (4,8,12,16,24,32)")


def add_stages(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--in-model", action="store_true", help="generate the capture in-model from an analytic "
                        "material (shot noise of --photons) instead of simulating it")
    parser.add_argument("--capture", type=Path, help="time this existing capture folder instead")
    parser.add_argument("--repeats", type=int, default=2, help="staged runs; the fastest is reported (default 2)")
    parser.add_argument("--no-command", dest="run_command", action="store_false",
                        help="skip timing the `subedit fit` command in a child process")
    parser.add_argument("--goal", type=float, help="the goal in seconds, drawn on the chart")
    parser.add_argument("--kernels", action="store_true", help="also profile one fit by kernel: launches, the sum "
                        "of their walls, PCG iterations per solve")


def add_stability(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sigmas", type=number_list, default=list(NOISE_SIGMAS),
                        help="log-normal noise levels (0,0.01,0.02,0.05,0.1,0.2)")
    parser.add_argument("--fractions", type=number_list, default=list(MISSING_FRACTIONS),
                        help="fractions of missing pairs (0,0.1,0.3,0.5,0.7,0.9)")
    parser.add_argument("--missing-sigma", type=float, default=MISSING_SIGMA,
                        help=f"log-normal noise of the missing-pairs sweep's capture (default {MISSING_SIGMA:g})")


def add_albedo(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pitches", type=number_list, default=list(PITCHES), help="pitches of the sweep (mm)")
    parser.add_argument("--photon-counts", type=int_list, default=list(PHOTON_COUNTS),
                        help="photon counts of the second sweep")
    parser.add_argument("--pitch", type=float, default=0.25, help="pitch of the photon sweep (mm, default 0.25)")
    parser.add_argument("--max-radius", type=float, default=4.0, help="fit radius rs (mm, default 4)")
    parser.add_argument("--windows", type=int, default=4, help="whole beam windows per side (default 4)")


def add_storage(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sigmas", type=number_list, default=list(STORAGE_SIGMAS),
                        help="log-normal noise of the in-model captures (0.01,0.05)")


def parse_args(argv: Sequence[str] | None = None, description: str | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=description)
    sub = parser.add_subparsers(dest="command", required=True)
    commands = {"table1": (add_table1,), "speed": (add_material, add_speed), "stability": (add_material, add_stability),
                "stages": (add_material, add_stages),
                "albedo": (add_albedo,), "storage": (add_material, add_storage),
                "all": (add_table1, add_material, add_speed, add_stability)}
    for name, adders in commands.items():
        p = sub.add_parser(name, help=f"the {name} benchmark" if name != "all" else "every benchmark")
        add_common(p)
        for add in adders:
            add(p)
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None, description: str | None = None) -> int:
    args = parse_args(argv, description)
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.work or Path(tempfile.mkdtemp(prefix="subedit-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    ctx = Context(args.device, args.out, args.seed, work, keep=args.work is not None)
    try:
        ctx.device_name = warm_up(args.device)
        print(f"device: {args.device} ({ctx.device_name}), host {platform.node()}, seed {args.seed}, "
              f"scale {args.scale:g}")
        if args.command in ("table1", "all"):
            save_json(ctx, "table1", run_table1(ctx, args.materials, args.scale, args.photons, args.segments))
        if args.command in ("speed", "all"):
            save_json(ctx, "speed", run_speed(ctx, args.material, args.scale, args.photons, args.in_model,
                                              args.lsqr_scale, args.caps, args.segment_list))
        if args.command == "stages":
            cap = given_capture(args.capture) if args.capture else speed_capture(
                ctx, args.material, args.scale, args.photons, args.in_model)
            save_json(ctx, f"stages_{cap.name}_{cap.width}", run_stages(ctx, cap, args.segments, args.repeats,
                                                                         args.run_command, args.goal, args.kernels))
        if args.command == "albedo":
            save_json(ctx, "albedo", run_albedo(ctx, args.pitches, args.photon_counts, args.photons, args.pitch,
                                                args.max_radius, args.windows, args.segments))
        if args.command == "storage":
            save_json(ctx, "storage", run_storage(ctx, args.material, args.scale, args.sigmas, args.segments))
        if args.command in ("stability", "all"):
            save_json(ctx, "stability", run_stability(ctx, args.material, args.scale, args.photons, args.segments,
                                                      args.sigmas, args.fractions, args.missing_sigma))
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0

