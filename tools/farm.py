"""``subedit farm render|openjd|fit``: batch rendering and fitting on Dask distributed, and OpenJD export."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from . import fit as fit_tool
from . import render as render_tool
from .cli import EXIT_FAILED, EXIT_OK, option_flags, print_json, progress_bar, quiet_warp

NAME = "farm"
HELP = "render frames or fit captures on a Dask cluster; export Open Job Description templates"
DESCRIPTION = """Batch work on Dask distributed (docs/design.md section 5.7).

  render  render a stage's frames, one task per --chunk frames, on a local cluster (--workers N, default
          one per core; with --device cuda one worker per GPU) or on a scheduler started with Dask's CLI
          (--scheduler tcp://HOST:8786: `dask scheduler` on one machine, `dask worker tcp://HOST:8786
          --nthreads 1` on each node, and `--resources GPU=1` with CUDA_VISIBLE_DEVICES per GPU worker).
          Takes every option of `subedit render`. Workers write the outputs (a shared file system on a
          real farm), each with a render key in its header: a hash of the stage's layers and the files
          they reference, the frame, the options and the toolkit's version. --resume skips frames whose
          outputs carry their key. A frame that fails is retried --retries times, then reported; a
          worker that dies loses no frame (Dask reschedules its task). Exit 1 names failed frames.
  openjd  write an Open Job Description job template (jobtemplate-2023-09) whose tasks run `subedit
          render` for one frame or one --chunk of frames, for farms without Dask (AWS Deadline Cloud).
  fit     fit many captures into OUT/NAME.usda, one task each, with the same resume and failure rules."""

#: Flags of ``subedit render`` a job template's tasks do not pass on: the stage, outputs and frames
#: are the template's parameters, and a task's log is not JSON.
_TEMPLATE_OWN = {"stage", "output", "frames", "json"}


def _debug(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--debug", action="store_true", help="show the full traceback on errors")


def _cluster_options(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="Dask scheduler to submit to, e.g. tcp://farm:8786 (default: a local cluster)")
    where.add_argument("--workers", type=int, metavar="N",
                       help="worker processes of the local cluster (default: one per core; cuda: one per GPU)")
    parser.add_argument("--retries", type=int, default=2, metavar="R",
                        help="times a failed task is tried again before it is reported (default 2)")
    parser.add_argument("--resume", action="store_true", help="skip work whose outputs carry a matching key")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="farm_verb", metavar="SUBVERB", required=True)
    fmt = argparse.RawDescriptionHelpFormatter

    render = verbs.add_parser("render", help="render frames of a stage on a Dask cluster", formatter_class=fmt,
                              description=render_tool.DESCRIPTION)
    render_tool.add_render_options(render)
    _cluster_options(render)
    render.add_argument("--chunk", type=int, default=1, metavar="K", help="consecutive frames per task (default 1)")
    _debug(render)
    render.set_defaults(flags=option_flags(render))

    openjd = verbs.add_parser("openjd", help="write an Open Job Description job template of a render",
                              formatter_class=fmt)
    actions = render_tool.add_render_options(openjd, outputs=False)
    openjd.add_argument("-o", "--output", type=Path, required=True, metavar="JOB",
                        help="job template to write (.yaml, .yml or .json)")
    openjd.add_argument("--render-output", action="append", metavar="OUT",
                        help="image each task writes, with a frame token (default: the render settings' products); "
                        "repeatable")
    openjd.add_argument("--chunk", type=int, default=1, metavar="K", help="consecutive frames per task (default 1)")
    openjd.add_argument("--name", help="the job's name (default: subedit render STAGE)")
    openjd.add_argument("--command", default="subedit",
                        help="the subedit command on the workers (default subedit, found on PATH)")
    _debug(openjd)
    openjd.set_defaults(flags=option_flags(openjd),
                        template_flags=[a for a in actions if a.dest not in _TEMPLATE_OWN])

    fit = verbs.add_parser("fit", help="fit many captures on a Dask cluster", formatter_class=fmt)
    fit.add_argument("captures", nargs="+", type=Path, metavar="CAPTURE", help="capture folders")
    fit.add_argument("-o", "--output", type=Path, required=True, metavar="DIR",
                     help="folder of the material layers (NAME.usda) and their textures")
    fit_tool.add_fit_options(fit, material_name_default=False, segments_auto=False)
    _cluster_options(fit)
    _debug(fit)
    fit.set_defaults(flags=option_flags(fit))


def run(args: argparse.Namespace) -> int:
    return {"render": _render, "openjd": _openjd, "fit": _fit}[args.farm_verb](args)


def _check_device(device: str) -> bool:
    """Whether the job runs on GPUs: farm workers each own one device, so only ``cpu`` or ``cuda``."""
    from subedit.errors import OptionError

    if device not in ("cpu", "cuda"):
        raise OptionError("device", device, "farm workers each own one device: use cpu or cuda")
    return device == "cuda"


def _local_workers(args: argparse.Namespace, gpu: bool) -> int | None:
    """``--workers``, or for a local GPU cluster one worker per GPU of this machine (Warp counts them)."""
    if args.workers is not None or args.scheduler is not None or not gpu:
        return args.workers
    import warp as wp

    with quiet_warp("cuda"):
        return max(1, wp.get_cuda_device_count())


def _check_job(args: argparse.Namespace) -> None:
    """The job's own numbers, before a cluster is started for it."""
    from subedit.errors import InputError

    if getattr(args, "chunk", 1) < 1:
        raise InputError(f"--chunk must be at least 1, not {args.chunk}")
    if args.retries < 0:
        raise InputError(f"--retries must be 0 or more, not {args.retries}")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1, not {args.workers}")


def _frame(frame: float) -> float | None:
    return None if math.isnan(frame) else frame


def _label(frame: float) -> str:
    return "default time" if math.isnan(frame) else f"frame {frame:g}"


def _render(args: argparse.Namespace) -> int:
    from subedit.farm import cluster, jobs

    gpu = _check_device(args.device)
    _check_job(args)
    render_tool.check_options(args)
    frames = render_tool.stage_frames(args)
    outputs = render_tool.frame_outputs(args, args.stage, frames)
    plan = jobs.plan_render(args.stage, frames, outputs, render_tool.render_options(args), args.prims, args.camera,
                            args.settings, args.display, args.view, args.half, args.resume, args.compression)
    report = jobs.RenderReport([], [w.frame for w in plan.skipped], [], 0, 0.0)
    with jobs.locked_folders([p for w in plan.work for p in w.outputs]):
        if plan.todo:
            with cluster.connect(args.scheduler, _local_workers(args, gpu), gpu) as client, \
                    progress_bar("farm render", "frame", not args.json) as bar:
                report = jobs.run_render(client, plan, args.chunk, args.retries, gpu, bar)
    warned = set()
    for result in report.rendered:
        for w in result.warnings:
            if w not in warned:
                warned.add(w)
                print(f"subedit farm render: warning: {w}", file=sys.stderr)
    for frame, error in report.failed:
        print(f"subedit farm render: {_label(frame)} failed: {error}", file=sys.stderr)
    if args.json:
        print_json({"stage": args.stage, "device": args.device,
                    "rendered": [_frame(r.frame) for r in report.rendered],
                    "skipped": [_frame(f) for f in report.skipped],
                    "failed": [{"frame": _frame(f), "error": e} for f, e in report.failed],
                    "retries": report.retries,
                    "workers": {w: [_frame(f) for f in frames] for w, frames in report.workers().items()},
                    "seconds": report.seconds,
                    "frames": [{"frame": _frame(r.frame), "outputs": r.outputs, "worker": r.worker,
                                "shading_points": r.shading_points, "pairs": r.pairs, "seconds": r.seconds,
                                "started": r.started, "finished": r.finished, "warnings": r.warnings}
                               for r in report.rendered]})
    else:
        print(f"{len(report.rendered)} frames rendered, {len(report.skipped)} skipped, {len(report.failed)} failed "
              f"({report.retries} retries) on {len(report.workers())} workers in {report.seconds:.1f} s")
        if report.failed:
            print("failed: " + ", ".join(_label(f) for f, _ in report.failed))
    return EXIT_FAILED if report.failed else EXIT_OK


def _template_args(args: argparse.Namespace) -> list[str]:
    """The ``subedit render`` flags of the options given that differ from their defaults."""
    out: list[str] = []
    for action in args.template_flags:
        value = getattr(args, action.dest)
        if value == action.default:
            continue
        flag = max(action.option_strings, key=len)
        if action.nargs == 0:  # store_true
            out.append(flag)
        elif isinstance(value, list):
            out += [flag, *map(str, value)]
        elif action.dest == "resolution":
            out += [flag, f"{value[0]}x{value[1]}"]
        else:
            out += [flag, str(value)]
    return out


def _openjd(args: argparse.Namespace) -> int:
    from subedit.farm import openjd
    from subedit.usd import frames as frame_specs

    render_tool.check_options(args)
    frames = render_tool.stage_frames(args)
    patterns = render_tool.output_patterns(args.render_output, args.stage, args.settings)
    for pattern in patterns:
        frame_specs.check_output_pattern(pattern, frames)  # a bad token fails here, not on the farm
    template = openjd.job_template(args.stage, frames, args.output.parent, patterns, args.chunk, _template_args(args),
                                   args.name, args.command)
    path = openjd.write_template(template, args.output)
    required = openjd.required_parameters(template)
    task = template["steps"][0]["parameterSpace"]["taskParameterDefinitions"][0]
    tasks = len(task["range"]) if isinstance(task["range"], list) else len(frames)
    if args.json:
        print_json({"template": str(path), "frames": len(frames), "tasks": tasks, "task_parameter": task["name"],
                    "specification": openjd.SPECIFICATION, "required_parameters": required})
    else:
        print(f"wrote {path}: {len(frames)} frames in {tasks} tasks ({openjd.SPECIFICATION}, task parameter "
              f"{task['name']})")
        if required:
            print(f"outside the template's folder, so a submission must give them: {', '.join(required)} "
                  "(e.g. openjd run JOB -p NAME=VALUE; the template's descriptions name this job's values)")
    return EXIT_OK


def _fit(args: argparse.Namespace) -> int:
    from subedit.farm import cluster, fitting, jobs

    gpu = _check_device(args.device)
    _check_job(args)
    job = fitting.FitJob(fit_tool.fit_options(args), args.material_name, args.half, args.embed_config)
    plan = fitting.plan_fit(args.captures, args.output, job, args.resume)
    report = fitting.FitReport([], [w.capture for w in plan.skipped], [], 0, 0.0)
    with jobs.locked_folders([Path(w.output) for w in plan.work]):
        if plan.todo:
            with cluster.connect(args.scheduler, _local_workers(args, gpu), gpu) as client, \
                    progress_bar("farm fit", "capture", not args.json) as bar:
                report = fitting.run_fit(client, plan, args.retries, gpu, bar)
    for result in report.fitted:
        for w in result.warnings:
            print(f"subedit farm fit: warning: {result.capture}: {w}", file=sys.stderr)
    for capture, error in report.failed:
        print(f"subedit farm fit: {capture} failed: {error}", file=sys.stderr)
    if args.json:
        print_json({"fitted": [r.capture for r in report.fitted], "skipped": report.skipped,
                    "failed": [{"capture": c, "error": e} for c, e in report.failed], "retries": report.retries,
                    "seconds": report.seconds,
                    "captures": [{"capture": r.capture, "output": r.output, "worker": r.worker, "seconds": r.seconds,
                                  **r.summary} for r in report.fitted]})
    else:
        print(f"{len(report.fitted)} captures fitted, {len(report.skipped)} skipped, {len(report.failed)} failed "
              f"({report.retries} retries) in {report.seconds:.1f} s")
    return EXIT_FAILED if report.failed else EXIT_OK
