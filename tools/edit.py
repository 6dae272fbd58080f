"""``subedit edit STAGE --layer LAYER --material PRIM OP ...``: add, disable or remove edit ops in a layer."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from .cli import EXIT_OK, print_json

NAME = "edit"
HELP = "add an edit op to a material's stack in a named layer (or disable / remove one)"
DESCRIPTION = """Author a non-destructive edit op under MATERIAL in LAYER (a sublayer of STAGE, never the
layer that defines the material), appended to the material's subedit:edits stack with a list op, so
other departments' layers keep their ops. The op is checked by applying it once to the material
before anything is written; on any error nothing is written. The op's selection is --mask, else the
--scribble points propagated by profile similarity, else the whole material."""

FLOATS = r"-?[0-9.eE+-]+"


def floats(count: int | None = None):
    """Parse ``a,b,c`` as floats (exactly ``count`` if given)."""
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
        if count is not None and len(values) not in (1, count):
            raise argparse.ArgumentTypeError(f"{text!r}: give 1 or {count} values")
        return values * count if count is not None and len(values) == 1 else values
    return parse


def ints(count: int):
    def parse(text: str) -> tuple[int, ...]:
        values = text.split(",")
        if len(values) != count or not all(re.fullmatch(r"-?\d+", v.strip()) for v in values):
            raise argparse.ArgumentTypeError(f"{text!r}: give {count} comma-separated integers")
        return tuple(int(v) for v in values)
    return parse


def scribble(text: str) -> tuple[float, float, float]:
    """``X,Y=V``: a scribbled texel and its selection value."""
    match = re.fullmatch(rf"({FLOATS}),({FLOATS})=({FLOATS})", text.strip())
    if not match:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y=VALUE (texel coordinates, value in [0, 1])")
    return float(match[1]), float(match[2]), float(match[3])


def tokens(choices: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        values = tuple(v.strip() for v in text.split(",") if v.strip())
        unknown = [v for v in values if v not in choices]
        if unknown or not values:
            raise argparse.ArgumentTypeError(f"{text!r}: expected a comma-separated subset of {', '.join(choices)}")
        return values
    return parse


def _common(sub: argparse.ArgumentParser) -> None:
    sub.add_argument("--strength", type=float, help="multiplier on the op's effect (default 1)")
    sub.add_argument("--mask", help="selection mask texture (single channel, the material's size)")
    sub.add_argument("--scribble", type=scribble, action="append", default=[], metavar="X,Y=V",
                     help="scribbled texel and selection value (repeatable)")
    sub.add_argument("--select-sigma", type=float, help="appearance scale of the soft selection")
    sub.add_argument("--spatial-sigma", type=float, help="spatial scale of the soft selection (texels^2)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # imported here, not at the top: importing subedit registers the schema plugin, which main() guards
    from subedit.usd.tokens import (
        ADJUST_OP,
        ALLOWED_TOKENS,
        CHANNELS,
        FALLBACKS,
        FILTER,
        FILTER_OP,
        PAINT_OP,
        SOURCE,
        TARGET,
        TARGETS,
    )

    parser.add_argument("stage", help="the stage (its root layer lists LAYER as a sublayer)")
    parser.add_argument("--layer", required=True, help="layer to author in")
    parser.add_argument("--material", required=True, help="material prim path, e.g. /Wax")
    parser.add_argument("--add-sublayer", action="store_true",
                        help="insert LAYER as the strongest sublayer of STAGE's root layer if it is not one")
    parser.add_argument("--name", help="op prim name (default: the op kind and a number)")
    parser.add_argument("--prepend", action="store_true", help="prepend to the stack instead of appending")
    parser.add_argument("--disable", metavar="OP_PRIM", help="switch an op off in LAYER (subedit:enabled = false)")
    parser.add_argument("--remove", metavar="OP_PRIM", help="delete an op from the stack in LAYER")
    parser.add_argument("--json", action="store_true", help="print what was authored as JSON")
    ops = parser.add_subparsers(dest="op", metavar="OP")
    adjust = ops.add_parser("adjust", help="scale/offset albedo, range or the shape's knots")
    adjust.add_argument("--target", choices=ALLOWED_TOKENS[ADJUST_OP][TARGET], required=True)
    adjust.add_argument("--scale", type=floats(3), help="R,G,B multiplier (or one value)")
    adjust.add_argument("--offset", type=floats(3), help="R,G,B offset (or one value)")
    adjust.add_argument("--knot-scale", type=floats(), help="per-knot multipliers of the shape")
    adjust.add_argument("--knot-offset", type=floats(), help="per-knot offsets of the shape")
    paint = ops.add_parser("paint", help="blend a source profile into the selection")
    paint.add_argument("--source", choices=ALLOWED_TOKENS[PAINT_OP][SOURCE], default=FALLBACKS[PAINT_OP][SOURCE])
    paint.add_argument("--albedo", type=floats(3))
    paint.add_argument("--range", type=floats(3), help="R,G,B range in mm")
    paint.add_argument("--shape", type=floats(), help="one value per shape knot (shared) or 3 per knot "
                       "(shapeSegments+1 knots, segments+1 where unset)")
    paint.add_argument("--source-point", type=ints(2), help="X,Y texel of the source profile")
    paint.add_argument("--source-material", help="prim path of the source material")
    paint.add_argument("--weight", type=float)
    paint.add_argument("--channels", type=tokens(ALLOWED_TOKENS[PAINT_OP][CHANNELS]))
    paste = ops.add_parser("paste", help="Poisson-paste a pattern's albedo and range gradients")
    paste.add_argument("--source-material", help="prim path of the source material")
    paste.add_argument("--source-image", help="RGB image whose gradients are pasted")
    paste.add_argument("--colorspace", metavar="NAME",
                       help="the source image's colour space in the OCIO config in use (default: the file's "
                       "metadata, else scene_linear); it is converted to scene_linear")
    paste.add_argument("--source-region", type=ints(4), required=True, help="X0,Y0,X1,Y1 (half-open)")
    paste.add_argument("--target-offset", type=ints(2), default=(0, 0), help="X,Y in the target")
    filt = ops.add_parser("filter", help="gaussian, bilateral or unsharp filter on albedo and range")
    filt.add_argument("--filter", choices=ALLOWED_TOKENS[FILTER_OP][FILTER], required=True)
    filt.add_argument("--radius", type=float)
    filt.add_argument("--amount", type=float)
    filt.add_argument("--range-sigma", type=float)
    filt.add_argument("--targets", type=tokens(ALLOWED_TOKENS[FILTER_OP][TARGETS]))
    for sub in (adjust, paint, paste, filt):
        _common(sub)


def flag_dest(prop: str) -> str:
    """The op flag's dest for a schema property: ``subedit:selectSigma`` -> ``select_sigma`` (``--select-sigma``)."""
    return re.sub(r"(?<=[a-z0-9])([A-Z])", r"_\1", prop.partition(":")[2]).lower()


def op_values(args: argparse.Namespace, schema_type: str) -> dict:
    """Schema property values from the parsed op flags (unset flags are not authored: the schema's fallback applies).

    Each op flag is named after the property it sets; the scribbles fill the two scribble properties.
    """
    from subedit.usd.tokens import PROPERTIES, SCRIBBLE_POINTS, SCRIBBLE_VALUES

    values = {prop: getattr(args, flag_dest(prop)) for prop in PROPERTIES[schema_type]
              if getattr(args, flag_dest(prop), None) is not None}
    if args.scribble:
        values[SCRIBBLE_POINTS] = [(x, y) for x, y, _ in args.scribble]
        values[SCRIBBLE_VALUES] = [v for _, _, v in args.scribble]
    return values


def _author_colorspace(stage, layer, path, args: argparse.Namespace) -> None:
    """``--colorspace``: the paste source image's colour space, as USD's ``colorSpace`` metadata on the asset."""
    from pxr import Usd
    from subedit.errors import InputError
    from subedit.usd import material_io
    from subedit.usd.tokens import SOURCE_IMAGE

    if not args.source_image:
        raise InputError("--colorspace names the colour space of --source-image; give one")
    config = material_io.stage_colour_config(stage)
    config.require(args.colorspace)  # any name the config knows, aliases included, authored as given
    with Usd.EditContext(stage, Usd.EditTarget(layer)):
        stage.GetPrimAtPath(path).GetAttribute(SOURCE_IMAGE).SetColorSpace(args.colorspace)


def run(args: argparse.Namespace) -> int:
    from subedit.edit import stack
    from subedit.errors import InputError
    from subedit.io import atomic
    from subedit.usd.stage_io import LAYER_SUFFIXES

    actions = sum(x is not None for x in (args.op, args.disable, args.remove))
    if actions != 1:
        raise InputError(f"give exactly one of: an OP ({', '.join(stack.OP_TYPES)}), --disable OP_PRIM, "
                         "--remove OP_PRIM")
    layer_file = Path(args.layer)
    if layer_file.suffix not in LAYER_SUFFIXES:
        raise InputError(f"{layer_file}: --layer must be a USD layer ({', '.join(LAYER_SUFFIXES)})")
    if layer_file.exists() and not layer_file.is_file():
        raise InputError(f"{layer_file}: --layer is not a file")
    # Concurrent edits of one layer take turns: each reads, authors and saves under the lock (and
    # the root layer's too when it gains a sublayer), so every run's op survives.
    shared = [layer_file] + ([Path(args.stage)] if args.add_sublayer else [])
    existed = layer_file.exists()
    with atomic.locked(shared, "layer"):
        try:
            record = _edit(args)
        except BaseException:
            if not existed:
                layer_file.unlink(missing_ok=True)  # a failed edit leaves no new empty layer behind
            raise
    if args.json:
        print_json(record)
    else:
        print(", ".join(f"{k} {v}" for k, v in record.items()))
    return EXIT_OK


def _edit(args: argparse.Namespace) -> dict:
    """Open the stage, author the op (or disable / remove one) and save: what ``run`` does under the lock."""
    from subedit.edit import bake, ops, stack
    from subedit.errors import InputError
    from subedit.usd import material_io, stage_io

    stage = stage_io.open_stage(args.stage)
    material = stack.material_prim(stage, args.material)
    root_before = stage.GetRootLayer().subLayerPaths[:]
    try:
        layer = stack.edit_layer(stage, args.layer, material, add_sublayer=args.add_sublayer)
    except stack.NotInLayerStackError as exc:
        raise InputError(f"{exc.layer}: not a sublayer of {exc.stage}; "
                         "pass --add-sublayer to insert it as the strongest sublayer") from exc
    if args.op:
        values = op_values(args, stack.OP_TYPES[args.op])
        path = stack.add_op(stage, layer, material, args.op, values, name=args.name, prepend=args.prepend)
        if getattr(args, "colorspace", None):
            _author_colorspace(stage, layer, path, args)
        with ops.recorded_limits() as notes:  # check before writing; limits are reported, never silent
            bake.apply_op(stage.GetPrimAtPath(path), material_io.read_material(material))
        record = {"authored": str(path), "type": stack.OP_TYPES[args.op]}
        for note in notes:
            print(f"subedit edit: warning: {note}", file=sys.stderr)
        if args.json:
            record["warnings"] = notes
    elif args.disable:
        stack.disable_op(stage, layer, args.disable)
        record = {"disabled": args.disable}
    else:
        stack.remove_op(stage, layer, material, args.remove)
        record = {"removed": args.remove}
    stage_io.save_layer(layer)
    if stage.GetRootLayer().subLayerPaths[:] != root_before:
        stage_io.save_layer(stage.GetRootLayer())
    record["layer"] = layer.realPath
    return record
