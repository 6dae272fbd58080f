"""``subedit edits STAGE``: list the composed edit stack of each SubEdit material."""

from __future__ import annotations

import argparse

from .cli import EXIT_OK, print_json

NAME = "edits"
HELP = "list the composed edit stack of the stage's SubEdit materials"
DESCRIPTION = """List each material's composed subedit:edits stack in order: every op with its type, the
layer that defines it, and whether it applies (the prim exists, is active and subedit:enabled)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("stage", help="the stage")
    parser.add_argument("--material", help="only this material prim")
    parser.add_argument("--json", action="store_true", help="print the stacks as JSON")


def run(args: argparse.Namespace) -> int:
    from subedit.edit import stack
    from subedit.usd import material_io, stage_io

    stage = stage_io.open_stage(args.stage)
    prims = [stack.material_prim(stage, args.material)] if args.material else material_io.material_prims(stage)
    stacks = {str(p.GetPath()): [e.as_dict() for e in stack.composed_stack(p)] for p in prims}
    if args.json:
        print_json(stacks)
        return EXIT_OK
    for material, entries in stacks.items():
        print(f"{material}: {len(entries)} op{'s' if len(entries) != 1 else ''}")
        for i, e in enumerate(entries, 1):
            state = "applies" if e["applies"] else ("disabled" if e["exists"] and e["active"] else
                                                    "inactive" if e["exists"] else "missing")
            print(f"  {i:2d}. {e['path']:40s} {e['type']:16s} {state:9s} {e['layer']}")
    return EXIT_OK
