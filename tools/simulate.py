"""``subedit simulate MATERIAL -o DIR``: Monte Carlo capture of a procedural sample from the library."""

from __future__ import annotations

import argparse
import dataclasses
import re
from typing import TYPE_CHECKING

from .cli import EXIT_OK, add_option, print_json, progress_bar, uses_warp

if TYPE_CHECKING:
    from subedit.simulate.volumes import Settings

NAME = "simulate"
HELP = "simulate a capture of a library material with the Monte Carlo slab simulator"
DESCRIPTION = """Trace pencil beams into a procedural heterogeneous slab (delta tracking, Henyey-Greenstein
phase, Fresnel top face, black backing) and write the exits as a capture folder (manifest.json plus
one EXR per image; beams multiplexed into as few images as the 2 rs rule allows). PHOTONS are traced
per beam and colour channel. --list shows the library with default sizes. --set overrides
coefficients in mm^-1: sigma_s, sigma_a (one value or R,G,B; for heterogeneous samples the base
medium's), g, ior, depth (mm)."""


def size(text: str) -> tuple[int, int]:
    """``WxH`` as two positive ints."""
    match = re.fullmatch(r"(\d+)[xX](\d+)", text)
    if not match or min(int(match[1]), int(match[2])) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not WxH (e.g. 64x48)")
    return int(match[1]), int(match[2])


def beams_spec(text: str) -> str:
    if text in ("all", "center") or re.fullmatch(r"stride:[1-9]\d*", text):
        return text
    raise argparse.ArgumentTypeError(f"{text!r}: expected all, center or stride:S")


#: ``--set`` keys that take one value or three (R,G,B); the other settings take one.
COEFFICIENTS = ("sigma_s", "sigma_a")


def _setting(pair: str, keys: tuple[str, ...]) -> tuple[str, float | tuple[float, ...]]:
    """One ``KEY=VALUE`` of ``--set``: the key and its number, or three for a coefficient."""
    from subedit.errors import InputError

    key, sep, text = pair.partition("=")
    key = key.strip()
    if not sep or key not in keys:
        raise InputError(f"--set {pair!r}: expected KEY=VALUE with KEY one of {', '.join(keys)}")
    try:
        numbers = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--set {pair!r}: {text!r} is not a number") from None
    if key in COEFFICIENTS:
        if len(numbers) not in (1, 3):
            raise InputError(f"--set {pair!r}: give one or three non-negative values (1/mm)")
        return key, numbers * 3 if len(numbers) == 1 else numbers
    if len(numbers) != 1:
        raise InputError(f"--set {pair!r}: give one value")
    return key, numbers[0]


def parse_settings(pairs: list[str]) -> Settings:
    """The :class:`~subedit.simulate.volumes.Settings` of ``--set KEY=VALUE`` arguments (a later key wins)."""
    from subedit.errors import InputError, OptionError
    from subedit.simulate import volumes

    keys = tuple(f.name for f in dataclasses.fields(volumes.Settings))
    values, given = {}, {}
    for pair in pairs:
        key, value = _setting(pair, keys)
        values[key], given[key] = value, pair
    try:
        return volumes.Settings(**values)
    except OptionError as exc:  # the library names the setting; name the argument that gave it
        raise InputError(f"--set {given[exc.option]!r}: {exc.problem}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from subedit.simulate.montecarlo import simulate_capture

    parser.add_argument("material", nargs="?", help="library material (see --list)")
    parser.add_argument("-o", "--output", help="capture folder to write (replaced atomically if it exists)")
    parser.add_argument("--size", type=size, help="sample size in pixels, WxH (default: the material's)")
    parser.add_argument("--pitch", type=float, help="pixel pitch in mm (default: the material's)")
    parser.add_argument("--max-radius", type=float, help="maximum scattering radius rs in mm (default: the material's)")
    add_option(parser, simulate_capture, "photons", "photons per beam and channel (default {default})")
    add_option(parser, simulate_capture, "beams", "all, center or stride:S (default {default})", type=beams_spec)
    add_option(parser, simulate_capture, "seed", "random seed (default {default})")
    add_option(parser, simulate_capture, "device", "Warp device: cpu or cuda (default {default})")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a coefficient: sigma_s, sigma_a, g, ior, depth")
    parser.add_argument("--list", action="store_true", help="list the material library and exit")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


@uses_warp
def run(args: argparse.Namespace) -> int:
    from subedit.errors import InputError
    from subedit.simulate import montecarlo, volumes

    if args.list:
        return list_library(args.json)
    if not args.material or not args.output:
        raise InputError("simulate needs MATERIAL and -o DIR (or --list)")
    entry = volumes.library_entry(args.material)
    width, height = args.size or entry.size
    pitch = entry.pitch if args.pitch is None else args.pitch  # not `or`: --pitch 0 is refused, not ignored
    max_radius = entry.max_radius if args.max_radius is None else args.max_radius
    for flag, value, ok in (("--pitch", pitch, pitch > 0), ("--max-radius", max_radius, max_radius > 0),
                            ("--photons", args.photons, args.photons >= 1)):
        if not ok:  # NaN fails its comparison too
            raise InputError(f"{flag} {value:g}: must be {'at least 1' if flag == '--photons' else 'positive'}")
    settings = parse_settings(args.set)
    volume = entry.volume(width, height, pitch, settings)
    provenance = {"material": entry.name, "settings": {k: v for k, v in vars(settings).items() if v is not None}}
    with progress_bar(f"simulate {entry.name}", "image") as progress:
        stats = montecarlo.simulate_capture(volume, args.output, width, height, pitch, max_radius, args.photons,
                                            beams=args.beams, seed=args.seed, device=args.device,
                                            provenance=provenance, progress=progress)
    if args.json:
        print_json({"output": str(args.output), "material": entry.name, **stats.as_dict()})
    else:
        print(f"wrote {args.output}: {stats.images} images, {stats.beams} beams, {stats.photons:,} photons "
              f"in {stats.seconds:.2f} s on {stats.device} ({stats.photons_per_second:,.0f} photons/s, "
              f"{stats.steps_per_second:,.0f} steps/s)")
    return EXIT_OK


def list_library(as_json: bool) -> int:
    from subedit.simulate import volumes

    rows = [{"name": e.name, "size": list(e.size), "pitch_mm": e.pitch, "max_radius_mm": e.max_radius,
             "depth_mm": e.depth, "summary": e.summary} for e in volumes.LIBRARY.values()]
    if as_json:
        print_json(rows)
    else:
        for r in rows:
            print(f"{r['name']:17s} {r['size'][0]:>3d}x{r['size'][1]:<3d} pitch {r['pitch_mm']} mm, "
                  f"rs {r['max_radius_mm']} mm, depth {r['depth_mm']} mm  {r['summary']}")
    return EXIT_OK
