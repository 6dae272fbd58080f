"""Review renders: one device scene per frame, re-rendered with different materials (docs/design.md section 4.8).

A :class:`ReviewRenderer` loads the shot at one frame, uploads its shading points, BVH and lights
once (:class:`subedit.render.passes.DeviceScene`) and then renders any set of materials for the
bound material paths: only the profiles, gather radii and hash grid are rebuilt
(:meth:`~subedit.render.passes.DeviceScene.set_materials`); the irradiance, which depends on the
materials only through their ``ior``, is computed once per set of ``ior``. A render is the
scatter and camera passes of :func:`subedit.render.shot.render_scene`, with the same camera
conform and emitters, so it equals ``subedit render`` of a stage whose materials bake to the same
textures.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass

import numpy as np
from pxr import Usd

from ..kernels.device import wp
from ..model.material import SubEditMaterial
from ..render import lights
from ..render.passes import DeviceScene, Image
from ..render.points import shading_points
from ..render.quadrature import tessellation_warnings
from ..render.shot import MaterialCache, RenderOptions, image_size, subdivision_hook
from ..usd import scene
from .variants import material_digest


@dataclass(frozen=True)
class Render:
    """One review render: the image, and what it cost (``setup`` for new materials, ``irradiance``,
    ``scatter`` and ``camera``; seconds)."""

    image: Image
    seconds: dict[str, float]
    reused: bool = False  # the same materials were rendered before: the image is that render's


class ReviewRenderer:
    """The shot at one frame, ready to render with any materials of its bound material paths (module notes).

    ``materials`` maps bound material paths to the materials a render uses when not told
    otherwise (the final ones); paths not in it are read and baked from the stage. ``loaded`` is
    the scene at ``frame`` when the caller has loaded it already.
    """

    def __init__(self, stage: Usd.Stage, frame: float | None, camera_path: str | None,
                 options: RenderOptions, materials: dict[str, SubEditMaterial] | None = None,
                 settings_path: str | None = None, loaded: scene.Scene | None = None):
        t0 = _time.perf_counter()
        code = Usd.TimeCode.Default() if frame is None else Usd.TimeCode(frame)
        self.scene = loaded or scene.load_scene(stage, code, camera_path, settings_path, require_camera=True,
                                                refine=subdivision_hook(stage, MaterialCache()))
        self.frame = frame
        self.options = options
        sc = self.scene
        t1 = _time.perf_counter()
        self.points = shading_points(sc, options.device)
        first_mesh = {}
        for m in sc.meshes:
            first_mesh.setdefault(m.material, m.path)
        cache = MaterialCache()
        given = materials or {}
        self.paths = list(self.points.material_paths)
        # Ordinary (non-SubEdit) surfaces are never overridden: only SubEdit materials have stacks.
        self.defaults = [given[p] if p in given else cache.look(stage, p, first_mesh[p], code) for p in self.paths]
        t2 = _time.perf_counter()
        self.device_scene = DeviceScene(self.points, self.defaults, sc.meters_per_unit, options.device, options.cutoff)
        self.emitters = lights.emitters(sc.lights, options.dome_samples, options.area_samples)
        self.targets = lights.specular_targets(sc.lights)
        self.environment = lights.environment(sc.lights)
        self.width, self.height = image_size(sc, options)
        settings = sc.settings
        self.camera = sc.camera.conformed(self.width / self.height * (settings.pixel_aspect_ratio if settings else 1.0),
                                          settings.conform_policy if settings else "expandAperture")
        self._loaded = self._digest(self.defaults)
        self._irradiance: dict[tuple, wp.array] = {}
        self._images: dict[str, Image] = {}
        wp.synchronize_device(self.device_scene.dev)
        self.seconds = {"scene": t1 - t0, "materials": t2 - t1, "setup": _time.perf_counter() - t2}
        self.warnings = tessellation_warnings(self.points, self.defaults, sc.meters_per_unit)

    @staticmethod
    def _digest(materials: list) -> str:
        return "|".join(material_digest(m) if isinstance(m, SubEditMaterial) else f"surface:{m.path}"
                        for m in materials)

    def materials_for(self, overrides: dict[str, SubEditMaterial]) -> list[SubEditMaterial]:
        """The material of every bound path: ``overrides`` where given, else the defaults."""
        return [overrides.get(p, d) for p, d in zip(self.paths, self.defaults, strict=True)]

    def render(self, overrides: dict[str, SubEditMaterial] | None = None) -> Render:
        """The frame with ``overrides`` (bound path: material) in place of the default materials."""
        materials = self.materials_for(overrides or {})
        key = self._digest(materials)
        if key in self._images:
            return Render(self._images[key], {}, reused=True)
        ds, dev = self.device_scene, self.device_scene.dev
        seconds = {}
        t = _time.perf_counter()

        def lap(name: str) -> None:
            nonlocal t
            wp.synchronize_device(dev)
            now = _time.perf_counter()
            seconds[name] = now - t
            t = now

        if key != self._loaded:
            ds.set_materials(materials)
            self._loaded = key
        # Culling depends on the materials' ranges and ior, so each material set is culled afresh
        # (render.passes.DeviceScene.cull), and irradiance is kept per ior and per set of needed points.
        ds.cull(self.camera if self.options.cull else None)
        lap("setup")
        iors = tuple(float(m.ior) if isinstance(m, SubEditMaterial) else 1.0 for m in materials)
        needs = (iors, ds.culled.digest if ds.culled else "")
        if needs not in self._irradiance:
            self._irradiance[needs] = ds.irradiance(self.emitters)
            lap("irradiance")
        b, _ = ds.scatter(self._irradiance[needs])
        lap("scatter")
        rgb, alpha = ds.camera(b, self.camera, self.width, self.height, self.targets, self.environment,
                               self.options.background)
        image = Image.from_device(rgb, alpha, self.width, self.height)
        lap("camera")
        self._images[key] = image
        return Render(image, seconds)


def bound(renderer: ReviewRenderer, path: str) -> bool:
    """Whether material ``path`` is bound to a rendered mesh."""
    return path in renderer.paths


def mean_seconds(renders: list[Render]) -> float:
    """Mean seconds of the renders that ran (reused ones cost nothing)."""
    ran = [sum(r.seconds.values()) for r in renders if not r.reused]
    return float(np.mean(ran)) if ran else 0.0
