"""``subedit bake STAGE -o DIR``: evaluate each material's edit stack into baked textures."""

from __future__ import annotations

import argparse
import math
import sys

from .cli import EXIT_OK, print_json

NAME = "bake"
HELP = "bake SubEdit edit stacks into albedo/range/shape textures"
DESCRIPTION = """Apply each material's composed edit stack (in order, active and enabled ops only) to its
base textures and write NAME_albedo.exr, NAME_range.exr and NAME_shape.exr into DIR, NAME the
material's prim path with '.' between names (/Wax: Wax, /A/Wax: A.Wax). These names are symbolic
links into DIR/.subedit-bake/current, a version of every material baked into DIR that one rename
switches: a reader sees the whole old bake or the whole new one, even after a kill, and bakes into
one DIR take turns. Results are cached by
content under DIR/.subedit-cache (base textures, op parameters and referenced files), so an
unchanged material is not recomputed; an entry that does not read back is rebuilt. A DIR that
holds the stage's own input textures is refused.

Time: every attribute (the material's, which ops are enabled, their strength and parameters) is read
at --time T, a USD time code, else at the default time. The cache key hashes the values read then,
so an unanimated stack is one cache entry whatever the time. Values an op had to limit (a range
below a hundredth of a texel, a negative albedo, a shape made non-increasing) are reported on
stderr and in --json, also for a cached bake."""


def time_code(text: str) -> float:
    """A finite USD time code, e.g. ``101`` or ``12.5``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--time must be a number (a time code), not {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"--time must be finite, not {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("stage", help="the stage")
    parser.add_argument("-o", "--output", required=True, help="folder for the baked textures")
    parser.add_argument("--material", action="append", help="only this material prim (repeatable)")
    parser.add_argument("--conserve-energy", action="store_true", help="clamp baked albedo to <= 1")
    parser.add_argument("--time", type=time_code, metavar="T",
                        help="time code to evaluate materials and ops at (default: the default time)")
    parser.add_argument("--json", action="store_true", help="print the baked texture paths per material")


def run(args: argparse.Namespace) -> int:
    from pxr import Usd
    from subedit.edit import bake
    from subedit.usd import material_io, stage_io

    stage = stage_io.open_stage(args.stage)
    time = Usd.TimeCode.Default() if args.time is None else Usd.TimeCode(args.time)
    results = bake.bake_stage(stage, args.output, args.material, conserve_energy=args.conserve_energy, time=time)
    for r in results:
        for note in r.warnings:
            print(f"subedit bake: warning: {note}", file=sys.stderr)
    if args.json:
        print_json({r.prim: {"albedo": str(r.files[material_io.ALBEDO]), "range": str(r.files[material_io.RANGE]),
                             "shape": str(r.files[material_io.SHAPE]), "cached": r.cached, "ops": r.ops,
                             "time": args.time, "warnings": r.warnings}
                    for r in results})
    else:
        for r in results:
            cached = " (cached)" if r.cached else ""
            print(f"{r.prim}: {len(r.ops)} ops{cached} -> {r.files[material_io.ALBEDO].parent}")
    return EXIT_OK
