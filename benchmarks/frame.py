"""Per-frame cost of ``subedit render`` on the demo shot: every stage of every frame, and camera culling.

The shot is the demo's (``make demo``; built as :mod:`benchmarks.farm` builds it: the demo wax of
:func:`subedit.model.analytic.demo_material` on pymeshlab's bunny remeshed by ``subedit mesh
--for-material``, framed by ``examples/shot.py``) with an area light added: a layer over the shot
holds a ``RectLight`` beside the key (distant, sweeping) and fill (dome) lights, and a close-up
camera ``/Shot/CloseUp`` on the same axis with an 8 times longer lens (about a tenth of the bunny).

Figures:

* ``frames``: ``subedit render SHOT --frames 1:N --json`` run as a user runs it (a fresh process,
  EXR written per frame), after a warm-up run that fills Warp's kernel cache: per frame the seconds of
  every stage (``scene``, ``materials``, ``setup``, ``irradiance``, ``scatter``, ``camera``,
  ``readback``, the image's copy to the host, and ``write``, the wait for a writer thread, which add up
  to the frame's ``total``), ``written`` (the write itself, behind the next frame's render); the whole
  command's wall time.
* ``writers`` (``--writers 1 2 4``, ``--compressions zip zip:1 none``): the last frame's image written 12
  times through :class:`subedit.io.frame_writer.FrameWriter` with each count of writer threads and each
  EXR compression (``subedit render --compression``): seconds a frame (what the render loop waits for
  when the writes are the slower part), each write's own, and the file's size.
* ``culling`` (``--culling``): in one process, the renderer's session (:class:`RenderSession`, what
  ``subedit render`` runs) on the full view and the close-up, with culling on and off: the scatter
  pass's seconds (best of ``--repeat`` frames after the first), the points each pass computed, and the
  largest difference of the visible pixels between culled and unculled renders.

Writes ``docs/benchmarks/frame_DEVICE.json`` and ``frame_DEVICE.png`` (every stage, a bar per frame).

    python benchmarks/frame.py --device cpu --resolution 480x360 --frames 3 --culling
    python benchmarks/frame.py --device cuda --resolution 1920x1080 --frames 24 --culling
    python benchmarks/frame.py --build-only --keep build/frame-shot --resolution 1920x1080   # a shot to carry
    python benchmarks/frame.py --build-only --keep build/frame-large --model-scale 0.75       # 8.6x the points

``--model-scale 0.75`` builds the bunny three times larger, remeshed at the same edge (about 207,000
shading points instead of 23,894): on a GPU the demo bunny's scatter pass is a launch or two whatever it
gathers, so culling's effect on the pass is measured on the larger one.

The GPU machine has no pymeshlab: build the shot with ``--build-only --keep DIR`` here and pass
``--shot DIR/demo/shot.usda`` there. Where the toolkit is not installed it runs from this checkout.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import exits  # noqa: E402  (one line and exit code 2 for bad input, as the tools)
from farm import DEMO_SCALE, demo_shot, run_subedit  # noqa: E402  (the demo shot, built one way for every benchmark)

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "docs" / "benchmarks"
STAGES = ("scene", "materials", "setup", "irradiance", "scatter", "camera", "readback")
#: The close-up's lens, relative to the shot camera's: it sees about a tenth of the bunny's points (front and back).
CLOSE_UP_ZOOM = 8.0


def use_source_tree(work: Path) -> None:
    """Where the toolkit is not installed (the GPU machine), run it from this checkout: ``python/`` and
    a ``subedit_tools`` link to ``tools/`` on the path of this process and of the commands it runs."""
    import importlib.util

    if importlib.util.find_spec("subedit_tools") is not None:
        return
    link = work / "src" / "subedit_tools"
    link.parent.mkdir(parents=True, exist_ok=True)
    if not link.exists():
        link.symlink_to(REPO / "tools", target_is_directory=True)
    paths = [str(link.parent), str(REPO / "python")]
    sys.path[:0] = paths
    os.environ["PYTHONPATH"] = os.pathsep.join(paths + [p for p in [os.environ.get("PYTHONPATH")] if p])


def add_area_light_and_close_up(shot: Path) -> Path:
    """A layer ``bench.usda`` inserted at the top of the shot: a rect light above and left of the model,
    and the close-up camera (module notes)."""
    import subedit  # noqa: F401
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

    stage = Usd.Stage.Open(str(shot))
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/Shot/Camera"))
    gf = cam.GetCamera(Usd.TimeCode.Default())
    eye = gf.transform.ExtractTranslation()
    layer_path = shot.with_name("bench.usda")
    layer = Sdf.Layer.CreateNew(str(layer_path))
    stage.GetRootLayer().subLayerPaths.insert(0, layer_path.name)
    with Usd.EditContext(stage, layer):
        distance = float(eye[2])
        area = UsdLux.RectLight.Define(stage, "/Shot/Lights/Area")
        area.CreateWidthAttr(0.3 * distance)
        area.CreateHeightAttr(0.3 * distance)
        area.CreateIntensityAttr(4.0)
        area.CreateNormalizeAttr(True)
        xf = UsdGeom.Xformable(area)
        xf.AddTranslateOp().Set(Gf.Vec3d(eye[0] - 0.5 * distance, eye[1] + 0.5 * distance, 0.6 * distance))
        xf.AddRotateXYZOp().Set(Gf.Vec3f(-35.0, -35.0, 0.0))  # facing the model
        close = UsdGeom.Camera.Define(stage, "/Shot/CloseUp")
        close.AddTranslateOp().Set(eye)
        close.CreateFocalLengthAttr(gf.focalLength * CLOSE_UP_ZOOM)
        close.CreateHorizontalApertureAttr(gf.horizontalAperture)
        close.CreateVerticalApertureAttr(gf.verticalAperture)
        close.CreateClippingRangeAttr(Gf.Vec2f(gf.clippingRange.GetMin(), gf.clippingRange.GetMax()))
    if not layer.Save() or not stage.GetRootLayer().Save():
        sys.exit(f"frame benchmark: cannot save {layer_path} or {shot}")
    return shot


def build(folder: Path, frames: int, resolution: str, scale: float = DEMO_SCALE) -> Path:
    """The demo shot with the area light and close-up; a larger bunny's mesh is written as crate (a third the size)."""
    folder.mkdir(parents=True, exist_ok=True)
    mesh = "bunny.usda" if scale == DEMO_SCALE else "bunny.usdc"
    return add_area_light_and_close_up(demo_shot(folder, frames, resolution, scale, mesh))


def render_command(shot: Path, out: Path, frames: int, resolution: str, device: str) -> dict:
    """``subedit render --json`` over frames 1..N (EXR per frame); the record with ``wall`` added."""
    start = time.perf_counter()
    run = run_subedit("render", shot, "-o", out / "f.####.exr", "--frames", f"1:{frames}", "--resolution",
                      resolution, "--device", device, "--json")
    wall = time.perf_counter() - start
    if run.returncode != 0:
        raise exits.CommandFailed("subedit render", run.returncode, run.stderr)
    record = json.loads(run.stdout)
    record["wall"] = wall
    return record


def frame_rows(record: dict) -> list[dict]:
    rows = []
    for f in record["frames"]:
        s = f["seconds"]
        rows.append({"frame": f["frame"], **{k: s.get(k, 0.0) for k in STAGES}, "write": s.get("write", 0.0),
                     "total": s["total"], "written": f.get("write_seconds") or 0.0,
                     "shading_points": f["shading_points"], "pairs": f["pairs"], "culled": f.get("culled", {})})
    return rows


def show_frames(rows: list[dict]) -> None:
    """Per frame the stages, ``write`` (the wait for a writer, in ``total``) and ``written`` (the write
    itself, on its thread, behind the next frame's render)."""
    names = (*STAGES, "write", "total", "written")
    print("frame  " + "  ".join(f"{k:>10}" for k in names) + "   (ms)")
    for r in rows:
        print(f"{r['frame']:5g}  " + "  ".join(f"{1e3 * r[k]:10.1f}" for k in names))


def culling(shot: Path, resolution: tuple[int, int], device: str, repeat: int) -> dict:
    """Scatter seconds and visible-pixel differences, full view and close-up, culling on and off."""
    import numpy as np
    from subedit.render.shot import RenderOptions, RenderSession

    out, images = {}, {}
    for camera in ("/Shot/Camera", "/Shot/CloseUp"):
        for cull in (False, True):
            session = RenderSession(shot, camera_path=camera,
                                    options=RenderOptions(resolution=resolution, device=device, cull=cull))
            frames = [session.render(1.0) for _ in range(repeat + 1)]
            best = {k: min(f.seconds[k] for f in frames[1:]) for k in (*STAGES, "total")}
            name = f"{camera.rsplit('/', 1)[-1]}, cull {'on' if cull else 'off'}"
            out[name] = {"seconds": best, "culled": frames[-1].culled, "shading_points": frames[-1].shading_points}
            images[(camera, cull)] = frames[-1].image
        on, off = images[(camera, True)], images[(camera, False)]
        shown = off.alpha > 0
        scale = float(np.abs(off.rgb[shown]).max()) if shown.any() else 1.0
        out[f"{camera.rsplit('/', 1)[-1]}, max relative pixel difference"] = (
            float(np.abs(on.rgb - off.rgb)[shown].max() / scale) if shown.any() else 0.0)
    return out


def writers(image: Path, counts: list[int], frames: int, folder: Path, compressions: list[str]) -> dict:
    """Seconds per frame of ``frames`` writes of a rendered frame's image through ``FrameWriter`` with each
    count of writer threads and each EXR compression (what the render loop waits for when the writes are
    slower than its frames), the files' size, and one write alone."""
    import numpy as np
    from subedit.io import frame_writer, images, textures

    rgb = np.ascontiguousarray(textures.read_exr(image)[0][..., :3])
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    start = time.perf_counter()
    images.write_frames([folder / "alone.exr"], rgb, {})
    out["one write alone"] = time.perf_counter() - start
    for compression in compressions:
        for threads in counts:
            start = time.perf_counter()
            with frame_writer.FrameWriter(threads=threads, compression=compression) as writer:
                for k in range(frames):
                    writer.submit(k, [folder / f"w{threads}.{k:04d}.exr"], rgb, {})
                written = writer.close()
            name = f"{threads} writer(s)" if compression == images.RENDER_COMPRESSION else \
                f"{threads} writer(s), {compression}"
            out[name] = {"per_frame": (time.perf_counter() - start) / frames,
                         "write": sum(w.seconds for w in written) / frames,
                         "megabytes": written[-1].paths[0].stat().st_size / 1e6}
    return out


def chart(rows: list[dict], path: Path, title: str) -> None:
    """Seconds of every stage, one bar per frame (log scale: the stages span five decades)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = (*STAGES, "write")
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    width = 0.8 / len(rows)
    for i, r in enumerate(rows):
        ax.bar([k + (i - (len(rows) - 1) / 2) * width for k in range(len(names))],
               [max(1e3 * r[n], 1e-3) for n in names], width, label=f"frame {r['frame']:g}")
    ax.set_xticks(range(len(names)), names, fontsize=8)
    ax.set_ylabel("ms")
    ax.set_yscale("log")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    parser.add_argument("--resolution", default=None, help="image size (default: cpu 480x360, cuda 1920x1080)")
    parser.add_argument("--frames", type=int, default=3, help="frames 1..N (default 3)")
    parser.add_argument("--culling", action="store_true", help="also the culling figures (module notes)")
    parser.add_argument("--repeat", type=int, default=2, help="culling: frames after the first, best taken")
    parser.add_argument("--compressions", nargs="+", default=["zip"], metavar="NAME",
                        help="writers: these EXR compressions (subedit render --compression; default zip)")
    parser.add_argument("--writers", type=int, nargs="*", default=[],
                        help="also: per-frame seconds of 12 writes of the last frame through 1, 2, ... writer threads")
    parser.add_argument("--model-scale", type=float, default=DEMO_SCALE,
                        help=f"the bunny's scale (default {DEMO_SCALE:g}: 15.6 cm); 0.75: 8.6 times the shading points")
    parser.add_argument("--shot", type=Path, help="an existing benchmark shot (--build-only --keep DIR)")
    parser.add_argument("--keep", type=Path, help="keep the shot and renders in this folder")
    parser.add_argument("--build-only", action="store_true", help="build the shot (in --keep) and stop")
    parser.add_argument("--out", type=Path, default=OUT, help="folder for the JSON and chart")
    args = parser.parse_args()
    resolution = args.resolution or ("480x360" if args.device == "cpu" else "1920x1080")
    work = args.keep or Path(tempfile.mkdtemp(prefix="subedit-frame-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    use_source_tree(work)
    try:
        shot = args.shot or build(work / "demo", max(args.frames, 3), resolution, args.model_scale)
        if args.build_only:
            print(f"built {shot}")
            return 0
        run_subedit("render", shot, "-o", work / "warm.exr", "--frames", "1", "--resolution", "8x8",
                    "--device", args.device)  # Warp's kernel cache: the figures exclude compilation
        record = render_command(shot, work / "frames", args.frames, resolution, args.device)
        rows = frame_rows(record)
        load = os.getloadavg()[0]
        print(f"demo shot + area light, {resolution}, {args.device}, {rows[0]['shading_points']:,} shading points "
              f"(load average {load:.1f} on {os.cpu_count()} cores); command {record['wall']:.2f} s")
        show_frames(rows)
        later = rows[1:] or rows
        result = {"device": args.device, "resolution": resolution, "load_average": load, "cores": os.cpu_count(),
                  "command_s": record["wall"], "frames": rows, "first_frame_s": rows[0]["total"],
                  "mean_after_first_s": sum(r["total"] for r in later) / len(later)}
        print(f"first frame {rows[0]['total']:.3f} s, later frames {1e3 * result['mean_after_first_s']:.1f} ms mean")
        if args.culling:
            w, h = (int(v) for v in resolution.split("x"))
            result["culling"] = culling(shot, (w, h), args.device, args.repeat)
            for name, value in result["culling"].items():
                if isinstance(value, dict):
                    s = value["seconds"]
                    print(f"{name:>22}: scatter {1e3 * s['scatter']:.1f} ms, irradiance {1e3 * s['irradiance']:.1f} "
                          f"ms, frame {1e3 * s['total']:.1f} ms; points {value['culled']}")
                else:
                    print(f"{name}: {value:.2e}")
        if args.writers:
            last = sorted((work / "frames").glob("f.*.exr"))[-1]
            result["writers"] = writers(last, args.writers, 12, work / "writes", args.compressions)
            for name, value in result["writers"].items():
                shown = (f"{1e3 * value['per_frame']:.1f} ms a frame ({1e3 * value['write']:.1f} ms each write, "
                         f"{value['megabytes']:.1f} MB)" if isinstance(value, dict) else f"{1e3 * value:.1f} ms")
                print(f"{name}: {shown}")
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"frame_{args.device}.json").write_text(json.dumps(result, indent=2))
        chart(rows, args.out / f"frame_{args.device}.png", f"subedit render, demo shot, {resolution}, {args.device}")
        return 0
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(exits.run(main))
