"""Rendering a USD shot: per frame, the scene at that time, its SubEdit materials with their edit
stacks baked, the lights' emitters and the renderer's passes (:mod:`subedit.render`).

A frame is rendered as docs/design.md section 5 describes: shading points at the mesh vertices,
irradiance, the scattering sum, then camera rays. Materials are read from the composed stage at
the frame's time code (``subedit:scale``, textures, which ops are enabled and their parameters may
be animated); a material with an edit stack is baked in memory
(:func:`subedit.edit.bake.evaluate_stack`) and kept for later frames, once per render when nothing
it reads is animated (:func:`subedit.edit.bake.is_animated`), else once per frame.
Nothing is written here but the images the caller asks for.

Across frames (docs/design.md section 5.8) a :class:`RenderSession` pays only for what changed at a
frame's time: static prims are extracted once (:class:`subedit.usd.scene.MeshCache`), their shading
points and device scene (BVH, hash grid, profiles, textures) are kept while the meshes are the same,
each light's emitters are kept while the light is unchanged, and shading points no pixel can read
are culled per camera (:meth:`DeviceScene.cull`, section 5.9). ``Frame.seconds`` splits the whole
frame into contiguous stages, so they add up to ``total``.

Materials other than SubEdit's render as ordinary surfaces (:mod:`subedit.usd.preview`; meshes
without one in their ``displayColor`` or mid grey), and subdivision surfaces are refined to the
shading-point spacing (:func:`subdivision_hook`): docs/design.md section 5.6.

Image size: ``RenderOptions.resolution``, else the render settings' resolution, else
:data:`DEFAULT_WIDTH` wide at the camera's aperture aspect (as usdrecord). The camera's window
is conformed to the image by the settings' ``aspectRatioConformPolicy`` (``expandAperture``, the
schema's fallback, without settings) and ``pixelAspectRatio``.
"""

from __future__ import annotations

import os
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from pxr import Usd, UsdGeom

from ..edit import bake, ops, stack
from ..errors import InputError
from ..io import limits
from ..kernels.device import resolve_device, wp
from ..mesh import subdivision
from ..model.material import EDGE_FRACTION, SubEditMaterial
from ..usd import material_io, preview, scene
from ..usd.stage_io import DEFAULT_TIME, open_stage
from . import lights
from .passes import DeviceScene, Image
from .points import ShadingPoints, shading_points
from .quadrature import tessellation_warnings
from .readback import HostImages

#: Memory one image pixel costs through the camera pass and the write: RGB and alpha float32 on the
#: device, their host copy, and the file's float (or display) conversion: 4 x 16 bytes; and the
#: pixel's kept camera and mirror hits on the device (kernels.CameraHits): 2 x (4 + 12 + 12) bytes.
BYTES_PER_PIXEL = 64 + 56
#: Image width when neither the options nor the render settings give a resolution (usdrecord's default).
DEFAULT_WIDTH = 960

#: Passes of a frame, in order, as reported to the progress callback and timed in ``Frame.seconds``:
#: the scene at the frame's time, the shading points and materials (edit stacks baked), the device
#: set-up (BVH, hash grid, profile constants, emitters, camera culling, tessellation checks), then
#: the three kernels' passes, and the image's copy to the host (``readback``). Contiguous: their
#: sum is the frame (``total``).
PASSES = ("scene", "materials", "setup", "irradiance", "scatter", "camera", "readback")

#: Kinds of shading points counted in ``Frame.points_by_kind``: SubEdit materials, UsdPreviewSurface
#: surfaces, meshes without a material shown in their ``displayColor``, and mid grey (no colour, or
#: a material the preview cannot show).
POINT_KINDS = ("subedit", "preview", "displayColor", "grey")


@dataclass
class RenderOptions:
    """How to render: ``resolution`` (w, h) overrides the settings; ``device`` a Warp device;
    ``dome_samples``/``area_samples`` the emitters per dome and per sphere or rect light
    (:mod:`subedit.render.lights`); ``cutoff`` the gather radius in ranges (:class:`passes.DeviceScene`);
    ``background`` whether rays that miss show the dome; ``cull`` whether shading points no pixel can
    read are left out of the irradiance and scattering passes (docs/design.md section 5.9; the image
    is the same within float rounding)."""

    resolution: tuple[int, int] | None = None
    device: str = "cpu"
    dome_samples: int = 128
    area_samples: int = 16
    cutoff: float = 1.0
    background: bool = True
    cull: bool = True


@dataclass(frozen=True)
class Frame:
    """One rendered frame: the image, what it was rendered from, and what it cost (``seconds`` per
    pass of :data:`PASSES`; :func:`render_frames` adds ``scene`` and ``total``)."""

    time: float | None
    image: Image
    camera: scene.Camera
    resolution: tuple[int, int]
    shading_points: int
    pairs: int
    seconds: dict[str, float]
    warnings: list[str] = field(default_factory=list)
    points_by_kind: dict[str, int] = field(default_factory=dict)
    #: Shading points of the scattering passes after camera culling (``irradiance``: those that
    #: scatter into visible ones; ``scatter``: those whose radiance a pixel can read).
    culled: dict[str, int] = field(default_factory=dict)

    def metadata(self, stage_path: str | None = None) -> dict:
        """Header attributes for the image file: camera, frame, stage and the camera matrices."""
        fr = self.camera.frustum
        view = np.array(fr.ComputeViewMatrix(), dtype=np.float64).reshape(4, 4)
        proj = np.array(fr.ComputeProjectionMatrix(), dtype=np.float64).reshape(4, 4)
        meta = {"subedit:camera": self.camera.path, "worldToCamera": view, "worldToNDC": view @ proj}
        if self.time is not None:
            meta["subedit:frame"] = float(self.time)
        if stage_path:
            meta["subedit:stage"] = os.fspath(stage_path)
        return meta


class MaterialCache:
    """SubEdit materials of a stage at a frame's time, baked when they have an edit stack: read once
    per render when nothing they read is animated, else once per frame (the latest frame kept).
    ``warnings`` maps each material to the limits its ops applied (:class:`subedit.edit.ops.EditLimitWarning`)."""

    def __init__(self) -> None:
        self._materials: dict[str, tuple[Usd.TimeCode | None, SubEditMaterial]] = {}
        self.warnings: dict[str, list[str]] = {}
        self._surfaces: dict[str | None, preview.PreviewSurface] = {}
        self.notes: list[str] = []  # what the preview cannot show of other materials, once each

    def get(self, stage: Usd.Stage, path: str | None, mesh: str, time: Usd.TimeCode = DEFAULT_TIME
            ) -> SubEditMaterial:
        """The material at ``path`` (bound to ``mesh``) at ``time``, its composed edit stack applied."""
        if path is None:
            raise InputError(f"{mesh}: mesh has no bound material")
        held = self._materials.get(path)
        if held is None or (held[0] is not None and held[0] != time):
            prim = stage.GetPrimAtPath(path)
            if not prim or not material_io.has_material_api(prim):
                raise InputError(f"{path}: the material bound to {mesh} is not a SubEdit material "
                                 "(it lacks SubEditMaterialAPI)")
            material = material_io.read_material(prim, time=time)
            op_prims = stack.active_ops(prim, time)
            with ops.recorded_limits() as notes:
                material = bake.evaluate_stack(material, op_prims, time=time) if op_prims else material
            self.warnings[path] = notes
            held = (time if bake.is_animated(prim) else None, material)
            self._materials[path] = held
        return held[1]

    def look(self, stage: Usd.Stage, path: str | None, mesh: str, time: Usd.TimeCode = DEFAULT_TIME
             ) -> SubEditMaterial | preview.PreviewSurface:
        """The SubEdit material at ``path`` at ``time`` (:meth:`get`), or the ordinary surface any other
        material (or none) renders as, its textures loaded (docs/design.md section 5.6). Ordinary
        surfaces are read once (the same object every frame, so device scenes are reused)."""
        if path is None:
            return self._surfaces.setdefault(None, preview.unbound_surface())
        if path in self._materials:
            return self.get(stage, path, mesh, time)
        if path not in self._surfaces:
            prim = stage.GetPrimAtPath(path)
            if prim and material_io.has_material_api(prim):
                return self.get(stage, path, mesh, time)
            if not prim:
                raise InputError(f"{path}: the material bound to {mesh} is not on the stage")
            surface = preview.read_surface(prim, self.notes)
            self._surfaces[path] = preview.load_textures(surface, material_io.stage_colour_config(stage))
        return self._surfaces[path]


def image_size(sc: scene.Scene, options: RenderOptions) -> tuple[int, int]:
    """Width and height of the image (module notes)."""
    if options.resolution is not None:
        w, h = options.resolution
    elif sc.settings is not None:
        w, h = sc.settings.resolution
    else:
        w = DEFAULT_WIDTH
        h = max(1, round(DEFAULT_WIDTH * sc.camera.vertical_aperture / sc.camera.horizontal_aperture))
    if w < 1 or h < 1:
        raise InputError(f"image size {w}x{h} must be positive")
    limits.check_image_size(int(w), int(h), BYTES_PER_PIXEL, "render")
    return int(w), int(h)


def _materials(sc: scene.Scene, points: ShadingPoints, cache: MaterialCache, time: Usd.TimeCode) -> list:
    first_mesh = {}
    for m in sc.meshes:
        first_mesh.setdefault(m.material, m.path)
    return [cache.look(sc.stage, path, first_mesh[path], time) for path in points.material_paths]


def subdivision_hook(stage: Usd.Stage, cache: MaterialCache, notes: list[str] | None = None):
    """The refinement :func:`subedit.usd.scene.load_scene` applies to subdivision surfaces: to a mean
    edge of ``EDGE_FRACTION`` times the smallest scattering range of the SubEdit materials on the
    mesh (the shading-point spacing, docs/design.md section 5.1), or for a mesh carrying none to
    :data:`subedit.mesh.subdivision.SURFACE_EDGE_FRACTION` of its size (a smooth outline)."""
    mm_per_unit = UsdGeom.GetStageMetersPerUnit(stage) * 1000.0

    def target(info) -> float | None:
        ranges = [float(m.range.min()) * m.scale for m in (cache.look(stage, p, info.path) for p in info.materials)
                  if isinstance(m, SubEditMaterial)]
        return EDGE_FRACTION * min(ranges) / mm_per_unit if ranges else None

    return subdivision.refine_hook(target, notes)


def _kinds(sc: scene.Scene, points: ShadingPoints, materials: list) -> dict[str, int]:
    """Shading points per :data:`POINT_KINDS`."""
    counts = dict.fromkeys(POINT_KINDS, 0)
    for mesh, n in zip(sc.meshes, points.mesh_points, strict=True):
        look = materials[points.material_paths.index(mesh.material)]
        if isinstance(look, SubEditMaterial):
            kind = "subedit"
        elif mesh.material is None:
            kind = "displayColor" if mesh.color is not None else "grey"
        else:
            kind = look.kind
        counts[kind] += n
    return counts


def _stage_warnings(sc: scene.Scene, counts: dict[str, int], cache: MaterialCache) -> list[str]:
    """One line per thing the preview shows differently from a full renderer."""
    out = list(sc.notes) + list(cache.notes)
    unbound = [m.path for m in sc.meshes if m.material is None]
    if unbound:
        names = ", ".join(unbound[:3]) + (f" and {len(unbound) - 3} more" if len(unbound) > 3 else "")
        out.append(f"{len(unbound)} mesh(es) without a material rendered in their displayColor or mid grey: {names}")
    if not counts["subedit"]:
        out.append("no SubEdit material on the stage: nothing scatters (every surface is an ordinary one)")
    return out


class LightCache:
    """Each light's emitters and specular target, kept while the light is unchanged: a static dome's
    texture is read once per render, an animated key light recomputed each frame; and a key per light
    that stays the same while it is, under which the device scene keeps its irradiance."""

    def __init__(self) -> None:
        self._held: dict[str, tuple] = {}

    @staticmethod
    def _key(light: scene.Light, options: RenderOptions) -> tuple:
        return (light.kind, light.transform.tobytes(), np.asarray(light.emission, np.float64).tobytes(),
                light.radius, light.width, light.height, light.angle, light.texture, light.normalize,
                options.dome_samples, options.area_samples)

    def get(self, sc_lights: list, options: RenderOptions):
        """``(emitters, specular targets, environment, runs)`` of ``sc_lights`` (:mod:`subedit.render.lights`);
        ``runs`` are each light's ``(key, emitter count)`` in the emitters' order, the key the same while
        the light is unchanged (:meth:`DeviceScene.irradiance` keeps its irradiance under it)."""
        parts, runs = [], []
        for lt in sc_lights:
            key = self._key(lt, options)
            held = self._held.get(lt.path)
            if held is None or held[0] != key:
                held = (key, lights.emitters([lt], options.dome_samples, options.area_samples),
                        lights.specular_targets([lt]),
                        lights.environment([lt]) if lt.kind == "dome" else None)
                self._held[lt.path] = held
            parts.append(held[1:])
            if len(held[1].kind):
                runs.append(((lt.path, key), len(held[1].kind)))
        emitters = _concatenate([p[0] for p in parts], lights.emitters([]))
        targets = _concatenate([p[1] for p in parts], lights.specular_targets([]))
        env = next((p[2] for p in parts if p[2] is not None), None)  # the first dome's, as lights.environment
        return emitters, targets, env, runs


def _concatenate(items: list, empty):
    """Emitters or specular targets of several lights as one record (their arrays concatenated in order)."""
    items = [x for x in items if len(x.kind)]
    if len(items) == 1:
        return items[0]
    if not items:
        return empty
    return type(empty)(**{name: np.ascontiguousarray(np.concatenate([getattr(x, name) for x in items]))
                          for name in empty.__dataclass_fields__})


class DeviceSceneCache:
    """The last frame's shading points and :class:`DeviceScene`, used again while the next frame has
    the same meshes, materials and options: static geometry uploads its BVH, hash grid, profiles and
    textures once per shot, and only the lights and the camera change from frame to frame
    (docs/design.md section 5.8). Also keeps each light's emitters (:class:`LightCache`) and the host arrays
    a GPU's images are copied into (:class:`~subedit.render.readback.HostImages`). ``sequence``:
    more frames follow (a multi-frame render, a farm job), so a new scene stores its pair table in its
    first frame (render.scatter) — unless the scene before it served a single frame: geometry that
    changes every frame (a deforming mesh) would never read its table, and a scene that turns out to
    be reused still stores it in its second frame."""

    def __init__(self, sequence: bool = False) -> None:
        self.sequence = sequence
        self._key: tuple | None = None
        self._scene: DeviceScene | None = None
        self._uses = 0  # frames the current scene has served
        self._warnings: list[str] | None = None
        self._meshes: list | None = None  # held, so their ids stay theirs while compared
        self._points: ShadingPoints | None = None
        self.lights = LightCache()
        self.host_images = HostImages()

    def points(self, sc: scene.Scene) -> ShadingPoints:
        """The shading points of ``sc``: the last frame's when its meshes are the same objects (static
        prims of a :class:`subedit.usd.scene.MeshCache`)."""
        last = self._meshes
        if last is None or len(last) != len(sc.meshes) or any(a is not b for a, b in zip(last, sc.meshes, strict=True)):
            self._points = shading_points(sc, build_mesh=False)
            self._meshes = list(sc.meshes)
        return self._points

    def get(self, points: ShadingPoints, materials: list, meters_per_unit: float,
            options: RenderOptions) -> DeviceScene:
        """A device scene of ``points`` and ``materials``: the last one when nothing it holds changed."""
        # Materials come from one MaterialCache, so the same material is the same object every frame.
        key = (options.device, options.cutoff, float(meters_per_unit), tuple(id(m) for m in materials),
               tuple(points.material_paths))
        last = self._scene
        if last is None or key != self._key or (last.points is not points and not _same_geometry(last.points, points)):
            store = self.sequence and (last is None or self._uses > 1)
            self._scene = None  # release the old device arrays before allocating the new ones
            self._scene = DeviceScene(points, materials, meters_per_unit, options.device, options.cutoff,
                                      sequence=store)
            self._key, self._warnings, self._uses = key, None, 0
        self._uses += 1
        return self._scene

    def tessellation_warnings(self, points: ShadingPoints, materials: list,
                              meters_per_unit: float) -> list[str]:
        """:func:`tessellation_warnings` of the scene :meth:`get` returned last, computed once for it
        (the lattice check costs more than a frame's passes on a GPU)."""
        if self._warnings is None:
            self._warnings = tessellation_warnings(points, materials, meters_per_unit)
        return list(self._warnings)


def _same_geometry(a: ShadingPoints, b: ShadingPoints) -> bool:
    """Whether two frames' shading points are identical (exact: a frame reuses uploads only unchanged)."""
    return all(np.array_equal(getattr(a, name), getattr(b, name))
               for name in ("position", "normal", "st", "area", "material", "triangles", "color"))


def render_scene(sc: scene.Scene, options: RenderOptions | None = None, cache: MaterialCache | None = None,
                 progress: Callable[[int, int], None] | None = None, frame_time: float | None = None,
                 scenes: DeviceSceneCache | None = None) -> Frame:
    """Render a loaded scene (its camera must be set) into a :class:`Frame`; materials and their edit
    stacks are evaluated at ``frame_time`` (None: the default time code). With ``scenes``, the shading
    points, device scene and emitters of earlier frames are reused where unchanged (module notes)."""
    options = options or RenderOptions()
    cache = cache or MaterialCache()
    if sc.camera is None:
        raise InputError(f"{sc.stage.GetRootLayer().identifier if sc.stage else 'scene'}: no camera to render")
    dev = resolve_device(options.device)
    scenes = scenes or DeviceSceneCache()  # one frame: the same code path, nothing kept
    seconds: dict[str, float] = {}
    step = [1]

    def lap(name: str, start: float) -> float:
        wp.synchronize_device(dev)
        now = _time.perf_counter()
        seconds[name] = now - start
        step[0] += 1
        if progress:
            progress(step[0], len(PASSES))
        return now

    t = _time.perf_counter()
    if progress:
        progress(1, len(PASSES))  # the scene is loaded by the caller
    points = scenes.points(sc)
    time = DEFAULT_TIME if frame_time is None else Usd.TimeCode(frame_time)
    materials = _materials(sc, points, cache, time)
    kinds = _kinds(sc, points, materials)
    warnings = [note for path in points.material_paths for note in cache.warnings.get(path, [])]
    warnings += _stage_warnings(sc, kinds, cache)
    t = lap("materials", t)
    ds = scenes.get(points, materials, sc.meters_per_unit, options)
    emitters, targets, env, runs = scenes.lights.get(sc.lights, options)
    width, height = image_size(sc, options)
    settings = sc.settings
    camera = sc.camera.conformed(width / height * (settings.pixel_aspect_ratio if settings else 1.0),
                                 settings.conform_policy if settings else "expandAperture")
    culled = ds.cull(camera if options.cull else None)
    warnings += scenes.tessellation_warnings(points, materials, sc.meters_per_unit)
    t = lap("setup", t)
    e = ds.irradiance(emitters, runs=runs)  # a light unchanged since the last frame traces no ray
    t = lap("irradiance", t)
    b, pairs = ds.scatter(e)
    t = lap("scatter", t)
    rgb, alpha = ds.camera(b, camera, width, height, targets, env, options.background)
    t = lap("camera", t)
    # The image and the pair counts on the host: a copy from a GPU into kept arrays, views of the arrays on the CPU.
    image = scenes.host_images.image(rgb, alpha, width, height)
    pair_count = int(pairs.numpy().astype(np.int64).sum())
    lap("readback", t)
    if sum(1 for lt in sc.lights if lt.kind == "dome") > 1:
        warnings.append("more than one dome light: all light the scene, only the first is seen in the background "
                        "and in reflections")
    if not sc.lights:
        warnings.append("the stage has no lights: the image is black")
    return Frame(time=frame_time, image=image, camera=camera, resolution=(width, height),
                 shading_points=len(points), pairs=pair_count, seconds=seconds,
                 warnings=warnings, points_by_kind=kinds, culled=culled)


def render_frames(path: str | os.PathLike, frames: list[float | None], prims: list[str] | None = None,
                  camera_path: str | None = None, settings_path: str | None = None,
                  options: RenderOptions | None = None,
                  progress: Callable[[float | None, int, int], None] | None = None):
    """Render the stage at ``path`` at each of ``frames`` (None: the default time code), yielding
    a :class:`Frame` per frame as it completes. ``progress(frame, done, total)`` reports passes."""
    session = RenderSession(path, prims, camera_path, settings_path, options, sequence=len(frames) > 1)
    for f in frames:
        yield session.render(f, progress)


class RenderSession:
    """A stage opened once to render many of its frames, in order or not (a farm worker keeps one):
    the composed stage, its materials with their edit stacks baked, and the device scene while the
    geometry does not change. The stage's files are read when the session opens. ``sequence``: the
    session will render more than one frame (:class:`DeviceSceneCache`)."""

    def __init__(self, path: str | os.PathLike, prims: list[str] | None = None, camera_path: str | None = None,
                 settings_path: str | None = None, options: RenderOptions | None = None, sequence: bool = False):
        self.stage, self.camera_path = scene.open_render_stage(path, prims, camera_path, settings_path)
        self.settings_path = settings_path
        self.options = options or RenderOptions()
        self.materials = MaterialCache()
        self.scenes = DeviceSceneCache(sequence)
        self.meshes = scene.MeshCache()
        self.notes: list[str] = []
        self.refine = subdivision_hook(self.stage, self.materials, self.notes)  # static cages refined once

    def render(self, frame: float | None, progress: Callable[[float | None, int, int], None] | None = None) -> Frame:
        """The :class:`Frame` at time ``frame`` (None: the default time code), ``seconds`` with
        ``scene`` and ``total`` (the sum of the stages: the whole frame)."""
        t0 = _time.perf_counter()
        code = DEFAULT_TIME if frame is None else Usd.TimeCode(frame)
        sc = scene.load_scene(self.stage, code, self.camera_path, self.settings_path, require_camera=True,
                              refine=self.refine, meshes_cache=self.meshes)
        sc.notes.extend(self.notes)
        load = _time.perf_counter() - t0
        report = (lambda done, total: progress(frame, done, total)) if progress else None
        result = render_scene(sc, self.options, self.materials, report, frame, self.scenes)
        seconds = {"scene": load, **result.seconds}
        return replace(result, seconds={**seconds, "total": sum(seconds.values())})


def stage_frame_range(path: str | os.PathLike) -> tuple[float, float] | None:
    """The stage's authored ``startTimeCode``/``endTimeCode``, if any."""
    stage = open_stage(path, Usd.Stage.LoadNone)
    if stage is None or not stage.HasAuthoredTimeCodeRange():
        return None
    return stage.GetStartTimeCode(), stage.GetEndTimeCode()

