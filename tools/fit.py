"""``subedit fit CAPTURE -o OUT.usda``: fit a capture into a SubEdit material layer."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .cli import EXIT_OK, add_option, print_json, progress_bar, uses_warp

#: ``--segments auto``: choose the fewest segments within ``--tolerance`` (subedit.fit.segments).
AUTO = "auto"


def segments_value(text: str) -> int | str:
    """``--segments``: a whole number, or ``auto``."""
    if text == AUTO:
        return AUTO
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number or {AUTO!r}, got {text!r}") from None

def refinement_value(text: str) -> int:
    """``--shape-refinement``: a whole number, or ``auto`` (0, the fit chooses)."""
    return 0 if text == AUTO else segments_value(text)


NAME = "fit"
HELP = "fit a capture into a SubEdit material (USD layer plus EXR textures)"
DESCRIPTION = """Fit the SubEdit representation to CAPTURE (a capture folder, docs/capture-format.md): one
log-linear radial profile per pixel from the weighted, regularised least squares of paper section 4.3,
solved by block-Jacobi preconditioned conjugate gradients in Warp kernels, then re-parameterised as
albedo, range and shape. Writes OUT.usda with textures beside it (textures/OUT.usda.NAME_KIND.DIGEST.exr,
named by layer and content and published before the layer, so a reader sees the old fit or the new
one), including a per-texel relative-error map (subedit:fitErrorMap) showing where the model fails.
An existing OUT that is not a SubEdit material layer (a shot, a capture's manifest) is never
replaced without --force. --lambda weights the second difference of ln P along r against the pairs'
2 ln Rd residuals (paper default 0.01). --segments auto fits n = 24 and fewer segments and keeps
the smallest n whose average error is within --tolerance of n = 24's; --json and the material's
customData (subedit:segmentChoice) record the choice (docs/design.md section 2.9). The stored shape
has --shape-refinement times n segments (subedit:shapeSegments); auto, the default, keeps the fewest
of 1, 2 and 4 times n whose stored error is within 10 % of the fitted profiles' (docs/design.md
section 2.8), so noisy captures store on the fit's own n + 1 knots.

Colour: the textures are tagged with the colour-space names of the OpenColorIO config in use ($OCIO,
else OCIO's built-in studio config): albedo by the role scene_linear, range, shape and the error map
by the role data. The layer names OCIO as its colour management system but no config file unless
--embed-config copies the config in use beside it and names it as the layer's colorConfiguration."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", type=Path, help="capture folder (with manifest.json)")
    parser.add_argument("-o", "--output", type=Path, required=True,
                        help="material layer to write (.usda, .usdc or .usd)")
    parser.add_argument("--force", action="store_true",
                        help="replace OUTPUT even if it is not a SubEdit material layer this tool wrote")
    add_fit_options(parser)


def add_fit_options(parser: argparse.ArgumentParser, material_name_default: bool = True,
                    segments_auto: bool = True) -> None:
    """The fit and output options of ``subedit fit`` (shared with ``subedit farm fit``, where the
    material name defaults to each capture's folder name and ``--segments`` is a number)."""
    from subedit.fit import FORWARD, WEIGHTS, FitOptions, segments
    from subedit.usd import material_io

    if segments_auto:
        add_option(parser, FitOptions, "segments", "profile segments n (default {default}), or auto: the fewest of "
                   f"{', '.join(map(str, segments.CANDIDATES))} whose average error is within --tolerance of n = "
                   f"{segments.REFERENCE_SEGMENTS}'s", type=segments_value)
        parser.add_argument("--tolerance", type=float, default=None,
                            help="with --segments auto: the relative error allowed above the n = "
                            f"{segments.REFERENCE_SEGMENTS} fit (default {segments.DEFAULT_TOLERANCE:g})")
    else:
        add_option(parser, FitOptions, "segments", "profile segments n (default {default})")
    add_option(parser, FitOptions, "lam", "regularisation weight (default {default})", flag="--lambda")
    add_option(parser, FitOptions, "max_radius", "fit radius rs in mm (default: the capture's)", type=float)
    add_option(parser, FitOptions, "weights", "objective: poisson (default: noise-aware, zero pixels are "
               "observations), uniform (the paper's log least squares) or signal (log least squares weighted by Rd)",
               choices=WEIGHTS)
    add_option(parser, FitOptions, "device", "Warp device: cpu or cuda (default {default})")
    add_option(parser, FitOptions, "tol", "relative residual to stop at (default {default})")
    add_option(parser, FitOptions, "max_iters", "CG iteration cap (default {default})")
    add_option(parser, FitOptions, "forward", "model of a capture pixel: pixel (the mean of Rd over its area, as "
               "cameras and the simulator record) or centre (Rd at its centre, as the in-model generator writes)",
               choices=FORWARD)
    from subedit.fit import fitting

    add_option(parser, FitOptions, "shape_refinement", "stored shape segments per profile segment (the shape "
               f"texture holds refinement x n + 1 knots; at most {fitting.MAX_SHAPE_REFINEMENT}), or auto (the "
               f"default): the fewest of {', '.join(map(str, fitting.SHAPE_REFINEMENTS))} whose stored error is "
               f"at most {1 + fitting.STORAGE_TOLERANCE:g} times the fitted profiles'", type=refinement_value,
               metavar="{auto,N}")
    add_option(parser, FitOptions, "far_nodes", "with --forward pixel: radial nodes (1 to "
               f"{fitting.PIXEL_NODES}) that average each pixel beyond the first ring over its area, as the "
               f"{fitting.PIXEL_NODES} nodes of the near pixels do (default: its centre; with 4, the albedo's "
               "+0.5-0.7 %% at pitches of 0.4-0.5 mm becomes +0.4-0.5 %%, for 1.4-1.7 times the CPU time)",
               type=int, metavar="N")
    add_option(parser, FitOptions, "ior", "refractive index to store as subedit:ior (default: the capture "
               "manifest's ior, else 1)", type=float)
    if material_name_default:
        add_option(parser, material_io.write_material, "name", "material prim name (default {default})",
                   flag="--material-name", dest="material_name")
    else:
        parser.add_argument("--material-name", help="material prim name (default: the capture folder's name)")
    parser.add_argument("--half", action="store_true", help="write half-float textures")
    parser.add_argument("--embed-config", action="store_true",
                        help="copy the OCIO config in use beside the layer and name it as its colorConfiguration")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def fit_options(args: argparse.Namespace):
    """The checked :class:`subedit.fit.FitOptions` the flags ask for (``--segments auto``: the
    reference fit's n, the others are tried by :mod:`subedit.fit.segments`)."""
    from subedit import fit
    from subedit.fit import segments

    options = fit.FitOptions(segments=segments.REFERENCE_SEGMENTS if args.segments == AUTO else args.segments,
                             lam=args.lam, max_radius=args.max_radius, weights=args.weights, tol=args.tol,
                             max_iters=args.max_iters, device=args.device, forward=args.forward, ior=args.ior,
                             far_nodes=args.far_nodes, shape_refinement=args.shape_refinement)
    options.check()
    return options


@uses_warp
def run(args: argparse.Namespace) -> int:
    from subedit import fit
    from subedit.errors import OptionError
    from subedit.fit import segments
    from subedit.io import colour
    from subedit.usd import material_io

    config = colour.resolve_config()  # before the fit: an unusable $OCIO fails at once
    auto = args.segments == AUTO
    if args.tolerance is not None and not auto:
        raise OptionError("tolerance", args.tolerance, "applies only with --segments auto")
    tolerance = segments.DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance
    options = fit_options(args)
    material_io.replaceable_layer(args.output, args.material_name, args.force)  # before the fit, not after it
    choice = None
    with progress_bar("ingest", "image") as ingest_progress, progress_bar("fit", "it") as bar:
        def iteration(done: int, residual: float) -> None:
            bar(done, args.max_iters)
        if auto:
            choice, ingest_seconds = segments.fit_capture_auto(args.capture, options, tolerance, ingest_progress,
                                                               iteration)
            result = choice.result
        else:
            result, ingest_seconds = fit.fit_capture(args.capture, options, ingest_progress, iteration)
    start = time.perf_counter()
    material_io.write_material(result.material, args.output, name=args.material_name, half=args.half,
                               error_map=result.error_map, config=config, embed_config=args.embed_config,
                               force=args.force,
                               custom_data={"subedit:segmentChoice": choice.record()} if choice else None)
    output_seconds = time.perf_counter() - start
    for note in result.warnings:
        print(f"subedit fit: warning: {note}", file=sys.stderr)
    if choice is not None and not args.json:
        tried = ", ".join(f"n={t.segments} {t.error:.4f}" for t in choice.trials)
        print(f"segments: {choice.segments} (average error within {tolerance:g} of n={choice.reference.segments}'s; "
              f"tried {tried})")
    if result.filled:
        print(f"subedit fit: warning: {result.filled} points had fewer than {result.material.segments + 1} valid pairs "
              "and were filled from their nearest neighbour", file=sys.stderr)
    if result.interpolated and not args.json:
        print(f"subedit fit: {result.measured} texels measured, {result.interpolated} without a beam interpolated "
              f"from them, {result.filled} filled", file=sys.stderr)
    if not result.converged:
        print(f"subedit fit: warning: stopped at {result.iterations} iterations with relative residual "
              f"{result.residual:.2e} > --tol {args.tol:g}", file=sys.stderr)
    if args.json:
        print_json({**result.summary(), **(choice.summary() if choice else {}),
                    "ingest_seconds": ingest_seconds, "output_seconds": output_seconds,
                    "output": str(args.output),
                    "color_config": {**config.describe(), "color_spaces": material_io.color_spaces(config),
                                     "embedded": bool(args.embed_config)}})
    else:
        lo, avg, hi = result.error
        m, n = result.material.shape_segments, result.material.segments
        knots = f"; shapes on {m} segments ({m // n}n, subedit:shapeSegments)" if m != n else ""
        print(f"wrote {args.output}: {result.points} points, stencil {result.stencil}, "
              f"{result.iterations} iterations (residual {result.residual:.1e}) in {result.seconds:.2f} s on "
              f"{result.device}; relative error min {lo:.4f} avg {avg:.4f} max {hi:.4f}{knots}")
    return EXIT_OK
