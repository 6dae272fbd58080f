"""A review of a shot's edit stacks, written as a folder: renders, difference maps, texture maps,
a contact sheet, ``report.json`` and ``index.html`` (docs/design.md section 4.8).

:func:`review_stage` evaluates every variant of the reviewed materials (:mod:`.variants`), renders
them per frame through one device scene (:mod:`.renders`), compares each step with the one before
and each op's toggle with the final render (:mod:`.difference`), maps each op's selection and its
change to albedo and range in texture space (:mod:`.maps`), optionally compares with another
version of the shot (:mod:`.semantic`), and writes the folder aside, publishing it whole
(:func:`subedit.io.atomic.publish_folder`): a reader sees the previous review or the new one.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Usd

from ..edit import bake, stack
from ..errors import InputError
from ..io import atomic, colour, images
from ..model.material import SubEditMaterial
from ..render.passes import Image
from ..render.shot import MaterialCache, RenderOptions, subdivision_hook
from ..usd import material_io, scene
from . import maps, page, semantic, variants
from .difference import JND, Difference, DisplayLab, difference
from .renders import Render, ReviewRenderer

REPORT_FILE = "report.json"
INDEX_FILE = "index.html"
CONTACT_SHEET = "contact_sheet.png"


@dataclass
class ReviewOptions:
    """What to review: ``materials`` (prim paths; default every SubEdit material with ops), ``frames``
    (None: the default time), ``camera`` (default: the settings' camera or the first), the renders'
    options, ``against`` (another version of the shot) and the display and view of the PNGs and of
    the Delta E (default: the config's)."""

    materials: list[str] | None = None
    frames: list[float | None] = field(default_factory=lambda: [None])
    camera: str | None = None
    render: RenderOptions = field(default_factory=RenderOptions)
    against: str | None = None
    display: str | None = None
    view: str | None = None


def _time_code(frame: float | None) -> Usd.TimeCode:
    return Usd.TimeCode.Default() if frame is None else Usd.TimeCode(frame)


def frame_label(frame: float | None) -> str:
    """A frame as file names show it: ``0001``, ``0001.500``, or ``default``."""
    if frame is None:
        return "default"
    return f"{int(frame):04d}" if float(frame).is_integer() else f"{frame:08.3f}"


def slug(text: str) -> str:
    """A file-name-safe form of a prim path or name (``/Shot/Looks/Wax`` -> ``Shot_Looks_Wax``)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "root"


def reviewed_prims(stage: Usd.Stage, paths: list[str] | None) -> list[Usd.Prim]:
    """The materials to review: those named (each must have edit ops), else every SubEdit material
    whose stack has at least one op; :class:`InputError` when there are none."""
    name = stage.GetRootLayer().identifier
    if paths:
        prims = [stack.material_prim(stage, p) for p in paths]
        for prim in prims:
            if not variants.describe_ops(prim):
                raise InputError(f"{prim.GetPath()}: the material has no edit ops to review")
        return prims
    every = material_io.material_prims(stage)
    if not every:
        raise InputError(f"{name}: no SubEdit material on the stage")
    prims = [prim for prim in every if variants.describe_ops(prim)]
    if not prims:
        raise InputError(f"{name}: no SubEdit material has edit ops to review")
    return prims


class _Writer:
    """Writes the review's images into the folder being built, and keeps their display images for
    the contact sheet."""

    def __init__(self, root: Path, config: colour.ColourConfig, lab: DisplayLab, meta: dict):
        self.root, self.config, self.lab, self.meta = root, config, lab, meta
        self.tiles: list[tuple[str, np.ndarray]] = []

    def render(self, rel: str, image: Image, label: str, frame: float | None) -> dict:
        """``rel.exr`` (linear) and ``rel.png`` (the display view); the tile goes on the contact sheet."""
        meta = {**self.meta, "subedit:review": label}
        if frame is not None:
            meta["subedit:frame"] = float(frame)
        images.write_render_exr(self.root / f"{rel}.exr", image.rgb, meta, config=self.config)
        shown = self.lab.display_rgb(image.rgb)
        images.write_display_image(self.root / f"{rel}.png", image.rgb, self.lab.display, self.lab.view,
                                   config=self.config, shown=shown)
        self.tiles.append((label, maps.thumbnail(shown)))
        return {"render": f"{rel}.png", "exr": f"{rel}.exr"}

    def difference(self, rel: str, reference: Image, other: Image) -> dict:
        """Delta E and relative-luminance maps of ``other`` against ``reference``, with their figures."""
        d: Difference = difference(reference.rgb, other.rgb, self.lab)
        caption = f"{100 * d.changed_fraction:.1f}% > {JND:g}"
        maps.write_map(self.root / f"{rel}.delta_e.png", d.delta_e, maps.Scale(0.0, 10.0, "CIE dE 2000"), caption)
        limit = maps.nice_limit(100 * d.max_relative_luminance)
        maps.write_map(self.root / f"{rel}.luminance.png", 100 * d.relative_luminance,
                       maps.Scale(-limit, limit, "luminance change", "%", diverging=True))
        return {"difference": f"{rel}.delta_e.png", "difference_luminance": f"{rel}.luminance.png", **d.summary()}


def _texture_maps(writer: _Writer, rel: str, op: variants.OpReview) -> dict:
    """The op's selection and its change to albedo and range, in texture space (PNGs with legends)."""
    root = writer.root
    out = {"selection": f"{rel}/selection.png"}
    sel = op.selection
    maps.write_map(root / out["selection"], sel, maps.Scale(0.0, 1.0, "selection"),
                   f"{100 * float(np.mean(sel > 0)):.0f}% of texels > 0")
    before, after = op.before, op.after
    for name, kind in (("before", before), ("after", after)):
        out[f"albedo_{name}"] = f"{rel}/albedo_{name}.png"
        maps.write_swatch(root / out[f"albedo_{name}"], writer.lab.display_rgb(kind.albedo), f"albedo {name}")
    d_albedo = (after.albedo - before.albedo).mean(axis=-1)
    limit = maps.nice_limit(float(np.abs(d_albedo).max()))
    out["albedo_difference"] = f"{rel}/albedo_difference.png"
    maps.write_map(root / out["albedo_difference"], d_albedo,
                   maps.Scale(-limit, limit, "albedo change (mean of R, G, B)", diverging=True))
    r_before, r_after = before.range.mean(axis=-1), after.range.mean(axis=-1)
    top = maps.nice_limit(float(max(r_before.max(), r_after.max())))
    for name, values in (("before", r_before), ("after", r_after)):
        out[f"range_{name}"] = f"{rel}/range_{name}.png"
        maps.write_map(root / out[f"range_{name}"], values, maps.Scale(0.0, top, f"range {name}", " mm"))
    d_range = r_after - r_before
    limit = maps.nice_limit(float(np.abs(d_range).max()))
    out["range_difference"] = f"{rel}/range_difference.png"
    maps.write_map(root / out["range_difference"], d_range,
                   maps.Scale(-limit, limit, "range change (mean of R, G, B)", " mm", diverging=True))
    out["albedo_max_change"] = float(np.abs(after.albedo - before.albedo).max())
    out["range_max_change_mm"] = float(np.abs(after.range - before.range).max())
    return out


def _per_frame(entries: list[dict]) -> dict:
    """An entry's figures: the first frame's at the top level, every frame's under ``frames``."""
    return {**entries[0], "frames": entries} if entries else {"frames": []}


def _check_output(out_dir: Path, stage_path: Path, against: str | None) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / REPORT_FILE).is_file():
        raise InputError(f"{out_dir}: exists and is not a review (no {REPORT_FILE}); choose another -o")
    inputs = [stage_path] + ([Path(against)] if against else [])
    for path in inputs:
        if out_dir.resolve() in path.resolve().parents or out_dir.resolve() == path.resolve():
            raise InputError(f"{out_dir}: holds the input {path}; the review folder is replaced whole")


def review_stage(stage_path: str | os.PathLike, out_dir: str | os.PathLike, options: ReviewOptions | None = None,
                 progress: Callable[[int, int], None] | None = None) -> dict:
    """Review the stage's edit stacks into ``out_dir`` (module notes); return the report (``report.json``)."""
    options = options or ReviewOptions()
    t_start = _time.perf_counter()
    stage_path, out_dir = Path(stage_path), Path(out_dir)
    _check_output(out_dir, stage_path, options.against)
    stage, cam = scene.open_render_stage(stage_path, None, options.camera)
    first = options.frames[0]
    # The first frame's scene now, so a shot without camera or meshes fails before any evaluation.
    loaded = scene.load_scene(stage, _time_code(first), cam,
                              require_camera=True, refine=subdivision_hook(stage, MaterialCache()))
    config = material_io.stage_colour_config(stage)
    lab = DisplayLab(config, options.display, options.view)
    prims = reviewed_prims(stage, options.materials)
    memo: dict[str, SubEditMaterial] = {}
    reviews = [variants.review_material(prim, memo, _time_code(first)) for prim in prims]
    animated = [bake.is_animated(prim) for prim in prims]

    def reviews_at(frame: float | None) -> list[variants.MaterialReview]:
        """The reviews at ``frame``: animated materials evaluated again at its time, the others shared."""
        if frame == first:
            return reviews
        return [variants.review_material(prim, memo, _time_code(frame)) if moving else review
                for prim, moving, review in zip(prims, animated, reviews, strict=True)]
    against = None
    if options.against:
        other_stage, other_cam = scene.open_render_stage(options.against, None, options.camera)
        against = (other_stage, other_cam, {str(p.GetPath()): variants.describe_ops(p)
                                            for p in material_io.material_prims(other_stage)})
    t_evaluated = _time.perf_counter()
    total = len(options.frames) * (2 + sum(1 + len(r.layers) + len(r.ops) for r in reviews)) + (1 if against else 0)
    done = [0]

    def step(render: Render) -> Render:
        done[0] += 1
        if progress:
            progress(done[0], total)
        return render

    built = atomic.temporary_folder(out_dir)
    try:
        report = _build(built, stage_path, stage, cam, loaded, config, lab, reviews, reviews_at, options,
                        against, step)
        report["seconds"]["evaluate"] = t_evaluated - t_start
        t_write = _time.perf_counter()
        page.write_index(built / INDEX_FILE, report)
        report["seconds"]["total"] = _time.perf_counter() - t_start
        report["seconds"]["write"] += _time.perf_counter() - t_write
        with atomic.replace_file(built / REPORT_FILE, "review report") as tmp:
            tmp.write_text(json.dumps(report, indent=2) + "\n")
        atomic.publish_folder(built, out_dir)
    except BaseException:
        shutil.rmtree(built, ignore_errors=True)
        raise
    return report


def _build(root: Path, stage_path: Path, stage: Usd.Stage, cam: str | None, loaded: scene.Scene,
           config: colour.ColourConfig,
           lab: DisplayLab, reviews: list[variants.MaterialReview],
           reviews_at: Callable[[float | None], list[variants.MaterialReview]], options: ReviewOptions, against,
           step: Callable[[Render], Render]) -> dict:
    """Render and write every variant at every frame; ``reviews`` (the first frame's) give the report's
    structure, ``reviews_at(frame)`` the materials rendered at that frame."""
    writer = _Writer(root, config, lab, {"subedit:stage": os.fspath(stage_path)})
    frames = options.frames
    several = len(frames) > 1
    base_frames, final_frames = [], []
    layer_frames = {r.prim: [[] for _ in r.layers] for r in reviews}
    op_frames = {r.prim: [[] for _ in r.ops] for r in reviews}
    renders: list[Render] = []
    warnings: list[str] = []
    seconds = {"setup": [], "renders": [], "write": 0.0, "evaluate_frames": 0.0}
    first_scene = None
    final_image = None

    def shoot(renderer: ReviewRenderer, overrides: dict) -> Image:
        render = step(renderer.render(overrides))
        renders.append(render)
        if not render.reused:
            seconds["renders"].append(sum(render.seconds.values()))
        return render.image

    def timed_write(fn, *args):
        t = _time.perf_counter()
        result = fn(*args)
        seconds["write"] += _time.perf_counter() - t
        return result

    for frame in frames:
        label = frame_label(frame)
        tag = f" @{label}" if several else ""
        t_eval = _time.perf_counter()
        current = reviews_at(frame)
        seconds["evaluate_frames"] += _time.perf_counter() - t_eval
        finals = {r.prim: r.final for r in current}
        renderer = ReviewRenderer(stage, frame, cam, options.render, finals,
                                  loaded=loaded if first_scene is None else None)
        seconds["setup"].append(renderer.seconds)
        if first_scene is None:
            first_scene = renderer
            warnings += renderer.warnings
            warnings += [f"{r.prim}: not bound to a rendered mesh; its renders do not change" for r in reviews
                         if r.prim not in renderer.paths]
        base = shoot(renderer, {r.prim: r.base for r in current})
        final = shoot(renderer, {})
        final_image = final_image if final_image is not None else final
        base_frames.append({"frame": frame, **timed_write(writer.render, f"renders/base.{label}", base, "base" + tag,
                                                           frame)})
        final_frames.append({"frame": frame, **timed_write(writer.render, f"renders/final.{label}", final,
                                                            "final" + tag, frame)})
        for review, now in zip(reviews, current, strict=True):
            folder = f"materials/{slug(review.prim)}"
            previous = shoot(renderer, {review.prim: now.base})
            for i, layer_step in enumerate(now.layers):
                image = shoot(renderer, {review.prim: layer_step.material})
                rel = f"{folder}/layers/{i + 1:02d}_{slug(layer_step.name)}.{label}"
                entry = {"frame": frame, **timed_write(writer.render, rel, image, f"{layer_step.name}{tag}", frame),
                         **timed_write(writer.difference, rel, previous, image)}
                layer_frames[review.prim][i].append(entry)
                previous = image
            for k, op in enumerate(now.ops):
                image = shoot(renderer, {review.prim: op.without})
                rel = f"{folder}/ops/{k + 1:02d}_{slug(Path(op.path).name)}/without.{label}"
                written = timed_write(writer.render, rel, image, f"without {Path(op.path).name}{tag}", frame)
                entry = {"frame": frame, "state": op.state, "parameters": op.parameters,
                         "render_without": written["render"], "render_without_exr": written["exr"],
                         **timed_write(writer.difference, rel, image, final)}
                op_frames[review.prim][k].append(entry)
    materials = []
    for review in reviews:
        folder = f"materials/{slug(review.prim)}"
        ops_out = []
        for k, op in enumerate(review.ops):
            maps_out = (timed_write(_texture_maps, writer, f"{folder}/ops/{k + 1:02d}_{slug(Path(op.path).name)}", op)
                        if op.selection is not None else None)
            ops_out.append({"prim": op.path, "type": op.type_name, "layer": op.layer,
                            "layer_file": Path(op.layer).name if op.layer else "",
                            "department": variants.layer_name(op.layer) if op.layer else "",
                            "state": op.state, "state_layer": op.state_layer, "parameters": op.parameters,
                            "selection": maps_out["selection"] if maps_out else None, "texture_maps": maps_out,
                            **_per_frame(op_frames[review.prim][k])})
        layers_out = [{"layer": s.layer, "layer_file": Path(s.layer).name, "department": s.name, "ops": s.ops,
                       **_per_frame(layer_frames[review.prim][i])} for i, s in enumerate(review.layers)]
        materials.append({"prim": review.prim, "bound": review.prim in first_scene.paths,
                          "ops": ops_out, "layers": layers_out})
    against_out = None
    if against is not None:
        against_out = _against(writer, stage, against, reviews, options, final_image, step, renders, seconds)
    contact = maps.contact_sheet(writer.tiles)
    timed_write(maps.write_png, root / CONTACT_SHEET, contact, "contact sheet")
    ran = list(seconds["renders"])
    return {
        "stage": os.fspath(stage_path),
        "frames": frames,
        "camera": first_scene.camera.path,
        "resolution": [first_scene.width, first_scene.height],
        "device": options.render.device,
        "color": {**config.describe(), "display": lab.display, "view": lab.view,
                  "scene_linear": images.render_color_space(config)},
        "jnd_delta_e": JND,
        "shading_points": len(first_scene.points),
        "base": _per_frame(base_frames),
        "final": _per_frame(final_frames),
        "materials": materials,
        "against": against_out,
        "contact_sheet": CONTACT_SHEET,
        "renders": {"count": len(renders), "rendered": len(ran), "reused": len(renders) - len(ran)},
        "warnings": warnings,
        "seconds": {"frame_setup": seconds["setup"], "renders": ran,
                    "first_render": ran[0] if ran else 0.0,
                    "mean_render_after_first": float(np.mean(ran[1:])) if len(ran) > 1 else 0.0,
                    "write": seconds["write"], "evaluate_frames": seconds["evaluate_frames"]},
    }


def _against(writer: _Writer, stage: Usd.Stage, against, reviews, options: ReviewOptions, final_image: Image,
             step, renders: list[Render], seconds: dict) -> dict:
    """The semantic diff against another version, and the two final renders with their difference."""
    other_stage, other_cam, other_ops = against
    frame = options.frames[0]
    renderer = ReviewRenderer(other_stage, frame, other_cam, options.render)
    render = step(renderer.render({}))
    renders.append(render)
    seconds["renders"].append(sum(render.seconds.values()))
    t = _time.perf_counter()
    label = frame_label(frame)
    written = writer.render(f"against/final.{label}", render.image, "against final", frame)
    diff = writer.difference(f"against/final.{label}", render.image, final_image)
    seconds["write"] += _time.perf_counter() - t
    return {"stage": options.against,
            "layers": semantic.compare_layers(other_stage, stage),
            "materials": semantic.compare_materials(other_ops, {r.prim: r.ops for r in reviews}),
            "render": written["render"], "exr": written["exr"],
            "final": f"renders/final.{label}.png", **diff}
