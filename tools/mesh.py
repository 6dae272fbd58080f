"""``subedit mesh IN -o OUT.usda``: clean, remesh and UV-map a mesh file into a USD mesh layer."""

from __future__ import annotations

import argparse
import sys

from .cli import EXIT_OK, add_option, native_stdout_to_stderr, print_json, progress_bar

NAME = "mesh"
HELP = "prepare an OBJ/PLY/STL mesh for rendering (clean, remesh, UVs) as a USD mesh layer"
DESCRIPTION = """Read IN (.obj, .ply or .stl), clean it (duplicate and close vertices, duplicate and
zero-area faces, unreferenced vertices, non-manifold edges and vertices), remesh it isotropically so
its mean edge is at most the target length and close to it (finer input is coarsened), give it
texture coordinates and vertex normals, and write it as the default prim (a UsdGeom.Mesh) of
OUT.usda, with metersPerUnit from --units and upAxis Y. The target is --edge-length in mm, or
--for-material: the renderer's tessellation rule, EDGE_FRACTION times the smallest scattering range
(range x scale) of the SubEdit materials in that layer. --uv: planar (projection along the
thinnest axis, per vertex), box (per-face projection along the normal's dominant axis, islands
packed without overlap) or atlas (pymeshlab's Voronoi atlas, non-overlapping charts). IN is only
read."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from subedit.mesh import prep, uv

    parser.add_argument("input", metavar="IN", help="mesh file (.obj, .ply, .stl)")
    parser.add_argument("-o", "--output", required=True, metavar="OUT.usda",
                        help="USD layer to write (.usda, .usdc, .usd)")
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--edge-length", type=float, metavar="MM", help="target mean edge length in mm")
    target.add_argument("--for-material", metavar="MATERIAL.usda",
                        help="take the target from this SubEdit material layer's smallest scattering range")
    add_option(parser, prep.prepare_mesh, "uv", "texture coordinates (default: {default})", choices=uv.UV_METHODS)
    add_option(parser, prep.prepare_mesh, "units", "units of the input's coordinates, kept in the output "
               "(default: {default})", choices=tuple(prep.UNITS))
    add_option(parser, prep.prepare_mesh, "scale", "multiply the input's coordinates first (e.g. 0.25: pymeshlab's "
               "sample bunny at its real 15.6 cm with --units m); the edge length applies to the scaled mesh")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def run(args: argparse.Namespace) -> int:
    from subedit.mesh import prep

    with progress_bar("mesh", "step", enabled=not args.json) as progress, native_stdout_to_stderr():
        result = prep.prepare_mesh(args.input, args.output, edge_length_mm=args.edge_length,
                                   material=args.for_material, uv=args.uv, units=args.units, progress=progress,
                                   scale=args.scale)
    for note in result.warnings:
        print(f"subedit mesh: warning: {note}", file=sys.stderr)
    if args.json:
        print_json(result.as_dict())
    else:
        print(f"{args.input}: {result.vertices_before:,} vertices, {result.faces_before:,} faces, "
              f"mean edge {result.mean_edge_before_mm:.4g} mm")
        removed = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in result.cleaning.items() if n)
        if removed:
            print(f"cleaned: {removed}")
        print(f"wrote {args.output}: {result.vertices_after:,} vertices, {result.faces_after:,} faces, "
              f"mean edge {result.mean_edge_mm:.4g} mm (target {result.target_edge_mm:.4g} mm from "
              f"{result.target_from}), st by {result.uv_detail}, {sum(result.seconds.values()):.2f} s")
    return EXIT_OK
