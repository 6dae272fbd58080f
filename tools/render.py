"""``subedit render STAGE -o OUT``: render a composed stage's SubEdit materials with the Warp renderer."""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import ExitStack

from .cli import EXIT_OK, add_option, print_json, progress_bar, uses_warp

NAME = "render"
HELP = "render a stage with its SubEdit materials (EXR, PNG or JPEG per frame)"
DESCRIPTION = """Render the stage's meshes with their bound SubEdit materials (edit stacks baked in memory)
under its UsdLux lights, through its camera, with the two-pass subsurface renderer (docs/design.md
section 5), on the CPU or a CUDA GPU. Other materials render as ordinary surfaces through their
UsdPreviewSurface, meshes without one in their displayColor or mid grey; GeomSubset bindings,
point instancers, subdivision surfaces and the settings' includedPurposes and
materialBindingPurposes are honoured (section 5.6).

Outputs: OUT may be given several times (e.g. an EXR and a PNG of the same render). .exr files are
linear, scene-referred, in the scene_linear colour space of the OpenColorIO config in use, with
the camera, frame and stage in the header; .png and .jpg files are display images through the
config's default display and view, or --display and --view. The config in use is the stage's
colorConfiguration when it resolves, else $OCIO, else OCIO's built-in studio config (where
scene_linear is lin_rec709_scene). Without -o the render settings' products' productName are used.
A frame's outputs are one set: all are written and checked before the first is renamed into place,
so a failure (a full disk) publishes none of them. Frames are written on background threads while
the next one renders; after a failed write no further frame is started (one already being
written finishes), the frames written are listed, and the command exits 2.
--json's seconds.write is what a frame waited for a writer (the last frame: for every write),
write_seconds the write itself.

Frames: --frames takes usdrecord's specs, comma-separated: 101, 101:110, 101:110x2, 1:2x0.25.
OUT then needs one frame token: a run of # (####: zero-padded to 4; ####.##: two decimals) or
%04d. Without --frames the stage's start time code is rendered when it has a time range, else
its default time. Each frame is evaluated at its own time code: geometry, lights and camera, and
the SubEdit materials with their edit stacks (an animated subedit:scale, an op's strength or
subedit:enabled); a stack nothing animates is baked once for all frames. Values an op had to
limit are reported as warnings.

Camera and image size: --camera, else the render settings' camera, else the first camera;
--resolution, else the settings' resolution, else 960 wide at the camera's aspect; the camera's
window is fitted to it by the settings' aspectRatioConformPolicy (expandAperture without
settings). The settings are --settings or the stage's renderSettingsPrimPath."""


def resolution(text: str) -> tuple[int, int]:
    """``WxH`` as two positive integers."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be WxH, e.g. 1920x1080, not {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"resolution must be positive, not {text!r}")
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_render_options(parser)


def add_render_options(parser: argparse.ArgumentParser, outputs: bool = True) -> list[argparse.Action]:
    """The options of ``subedit render`` (shared with ``subedit farm render`` and ``openjd``, whose ``-o``
    is the job template: ``outputs`` False leaves ``-o OUT`` out); returns their actions, so a job
    template can write them back as ``subedit render`` flags."""
    from subedit.errors import InputError
    from subedit.io import colour, images
    from subedit.render.shot import RenderOptions

    try:
        config = colour.resolve_config()  # the stage's own config, if it names one, is known only at run time
    except InputError:
        config = None  # an unusable $OCIO fails the run with its one-line error, not the help text
    if config is not None:
        display, view = config.default_display_view()
        choices = config.displays_and_views()
        views = f"{display}'s views: {', '.join(choices[display])}; other displays: " + \
            (", ".join(d for d in choices if d != display) or "none") + f"; from {config.name}"
    else:
        display = view = "the config's default"
        views = "$OCIO is not a usable config"
    first = len(parser._actions)  # argparse keeps its actions in order; those added below are the render options
    parser.add_argument("stage", help="the stage to render")
    if outputs:
        parser.add_argument("-o", "--output", action="append", metavar="OUT",
                            help="image to write (.exr, .png, .jpg), with a frame token for several frames; "
                            "repeatable")
    parser.add_argument("--frames", metavar="SPEC", help="usdrecord frame spec(s), e.g. 101:110x2 or 1,5,9")
    parser.add_argument("--prims", nargs="+", metavar="PATH",
                        help="render only these prims (with the lights, camera and settings they need)")
    parser.add_argument("--camera", metavar="PRIM", help="camera prim (default: the settings' camera or the first)")
    parser.add_argument("--settings", metavar="PRIM", help="RenderSettings prim (default: renderSettingsPrimPath)")
    add_option(parser, RenderOptions, "resolution", "image size in pixels", type=resolution, metavar="WxH")
    add_option(parser, RenderOptions, "device", "Warp device: cpu or cuda (default {default})")
    parser.add_argument("--display", help=f"OCIO display for PNG/JPEG (default {display!r}, unless the stage's "
                        "colorConfiguration says otherwise)")
    parser.add_argument("--view", help=f"OCIO view for PNG/JPEG (default {view!r}; {views})")
    add_option(parser, RenderOptions, "cutoff",
               "gather radius in scattering ranges, in (0, 1] (default {default}: the whole profile; less is faster)")
    add_option(parser, RenderOptions, "dome_samples", "directions per dome light (default {default})")
    add_option(parser, RenderOptions, "area_samples", "points per sphere or rect light (default {default})")
    parser.add_argument("--no-background", action="store_true", help="black where rays miss (not the dome)")
    parser.add_argument("--half", action="store_true", help="write EXRs as half floats")
    parser.add_argument("--compression", default=images.RENDER_COMPRESSION, metavar="NAME",
                        help=f"EXR compression (default {images.RENDER_COMPRESSION}): lossless none, rle, zips, zip, "
                        "piz; lossy pxr24, b44, b44a (half only), dwaa, dwab; zip:1-9 and zips:1-9 set the zlib "
                        "level (1: fastest; zip alone is 4), dwaa:Q and dwab:Q the quality (45)")
    parser.add_argument("--json", action="store_true",
                        help="print per-frame seconds, shading points (per material kind) and pairs")
    return parser._actions[first:]


class FrameBars:
    """A progress bar per frame, fed by the library's ``progress(frame, done, total)``."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.frame: object = object()
        self.stack: ExitStack | None = None
        self.update = None

    def __call__(self, frame: float | None, done: int, total: int) -> None:
        if frame != self.frame:
            self.close()
            self.frame, self.stack = frame, ExitStack()
            label = "default time" if frame is None else f"frame {frame:g}"
            self.update = self.stack.enter_context(progress_bar(f"render {label}", "pass", self.enabled))
        self.update(done, total)

    def close(self) -> None:
        if self.stack is not None:
            self.stack.close()
            self.stack = None


def frame_outputs(args: argparse.Namespace, stage_path: str, frames: list[float]) -> list[list[str]]:
    """Per frame, the files to write."""
    from subedit.usd import frames as frame_specs

    per_pattern = [frame_specs.check_output_pattern(p, frames) for p in output_patterns(args.output, stage_path,
                                                                                         args.settings)]
    return [list(files) for files in zip(*per_pattern, strict=True)]


def output_patterns(patterns: list[str] | None, stage_path: str, settings_path: str | None) -> list[str]:
    """The output patterns: those given, else the render settings' products' ``productName``."""
    from pxr import Usd
    from subedit.errors import InputError
    from subedit.usd import scene, stage_io

    if patterns:
        return patterns
    stage = stage_io.open_stage(stage_path, Usd.Stage.LoadNone)  # settings and products only
    settings = scene.read_render_settings(stage, settings_path)
    patterns = [name for name in (settings.products.values() if settings else []) if name]
    if not patterns:
        raise InputError(f"{stage_path}: no output: give -o OUT or author a RenderProduct productName")
    return patterns


def check_options(args: argparse.Namespace):
    """Check the flags; return the colour config in use for the stage."""
    from pxr import Usd
    from subedit.errors import InputError
    from subedit.io import images
    from subedit.render import shot
    from subedit.usd import material_io, stage_io

    if not 0 < args.cutoff <= 1:  # NaN too; beyond 1 the profile is zero, so a larger gather only costs time
        raise InputError(f"--cutoff {args.cutoff:g}: must lie in (0, 1] (1 gathers the whole profile, which is "
                         "zero beyond its range)")
    if args.dome_samples < 1 or args.area_samples < 1:
        raise InputError("--dome-samples and --area-samples must be at least 1")
    if args.resolution is not None:  # before the scene is set up, not after its passes
        from subedit.io import limits
        limits.check_image_size(*args.resolution, shot.BYTES_PER_PIXEL, "--resolution")
    args.compression = images.exr_compression(args.compression)
    config = material_io.stage_colour_config(stage_io.open_stage(args.stage, Usd.Stage.LoadNone))
    images.resolve_display_view(args.display, args.view, config)
    return config


def stage_frames(args: argparse.Namespace) -> list[float]:
    """The frames ``--frames`` asks for, else the stage's start time code, else the default time."""
    from subedit.render import shot
    from subedit.usd import frames as frame_specs

    span = shot.stage_frame_range(args.stage) if args.frames is None else None
    return frame_specs.parse_frames(args.frames, span[0] if span else None)


def render_options(args: argparse.Namespace):
    """The :class:`subedit.render.shot.RenderOptions` the flags ask for."""
    from subedit.render import shot

    return shot.RenderOptions(resolution=args.resolution, device=args.device, dome_samples=args.dome_samples,
                              area_samples=args.area_samples, cutoff=args.cutoff, background=not args.no_background)


def frame_record(frame, seconds: dict) -> dict:
    """The --json record of a rendered frame (its outputs, and the write's own seconds, added once written)."""
    return {"frame": frame.time, "outputs": [], "camera": frame.camera.path, "resolution": list(frame.resolution),
            "shading_points": frame.shading_points, "pairs": frame.pairs, "points_by_kind": frame.points_by_kind,
            "seconds": seconds, "write_seconds": None, "culled": frame.culled, "warnings": frame.warnings}


@uses_warp
def run(args: argparse.Namespace) -> int:
    from subedit.io import frame_writer, images
    from subedit.render import shot
    from subedit.usd import frames as frame_specs

    config = check_options(args)
    frames = stage_frames(args)
    outputs = frame_outputs(args, args.stage, frames)
    options = render_options(args)
    times = [None if frame_specs.is_default_time(f) else f for f in frames]
    records, warned = [], set()
    bars = FrameBars(enabled=not args.json)

    def report(written: list, stopping: bool = False) -> None:
        for w in written:
            if w.error is not None:
                if stopping:
                    continue  # the command already stops with an error
                raise w.error  # the first failed set: the writer takes no further frame
            record = records[w.key]
            record["outputs"], record["write_seconds"] = [str(p) for p in w.paths], w.seconds
            if not args.json:
                label = "default time" if record["frame"] is None else f"frame {record['frame']:g}"
                width, height = record["resolution"]
                print(f"{label}: {', '.join(record['outputs'])} ({width}x{height}, "
                      f"{record['shading_points']:,} shading points, {record['pairs']:,} pairs, "
                      f"{record['seconds']['total']:.2f} s on {args.device})")

    def render_all(writer: frame_writer.FrameWriter) -> None:
        for frame, files in zip(shot.render_frames(args.stage, times, args.prims, args.camera, args.settings,
                                                   options, bars), outputs, strict=True):
            for w in frame.warnings:
                if w not in warned:
                    warned.add(w)
                    print(f"subedit render: warning: {w}", file=sys.stderr)
            # One set per frame, written while the next renders: "write" is what this frame waited for a
            # writer (the last, for every write to finish), so the stages still add up to the loop's time.
            wait = writer.submit(len(records), files, frame.image.rgb, frame.metadata(args.stage))
            records.append(frame_record(frame, {**frame.seconds, "write": wait,
                                                "total": frame.seconds["total"] + wait}))
            report(writer.done())
        start = time.perf_counter()
        last = writer.close()
        if records:
            drained = time.perf_counter() - start
            records[-1]["seconds"]["write"] += drained
            records[-1]["seconds"]["total"] += drained
        report(last)

    try:
        with frame_writer.FrameWriter(display=args.display, view=args.view, half=args.half, config=config,
                                      compression=args.compression) as writer:
            try:
                render_all(writer)
            except BaseException:
                report(writer.close(), stopping=True)  # the frames written before the error are still listed
                raise
    finally:
        bars.close()
    if args.json:
        display, view = images.resolve_display_view(args.display, args.view, config)
        print_json({"stage": args.stage, "device": args.device,
                    "exr": {"compression": args.compression, "half": args.half},
                    "color_config": {**config.describe(), "scene_linear": images.render_color_space(config),
                                     "display": display, "view": view},
                    "frames": records})
    return EXIT_OK
