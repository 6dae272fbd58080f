"""Scene extraction for the renderer (docs/design.md section 5): a composed USD stage at one time code
turned into plain numpy data (meshes, lights, a camera, render settings). No rendering here.

Conventions
-----------
* Matrices are USD's: 4 x 4, row vectors, ``p_world = [p, 1] @ M`` (``Gf.Matrix4d`` layout).
  Points, normals and directions are in world space, in scene units (``Scene.meters_per_unit``
  converts to metres).
* Meshes: ``UsdGeom.Mesh`` prims that are active, loaded, not invisible (``ComputeVisibility``)
  and of a computed purpose the render settings' ``includedPurposes`` name (default ``default``
  and ``render``: ``proxy`` and ``guide`` are skipped). Faces are
  fan-triangulated ``(v0, vk, vk+1)``; the winding is reversed for ``orientation = leftHanded``
  and again when the world transform mirrors (negative determinant), so every triangle is
  counter-clockwise seen from its normal side in world space, in a right-handed world.
* Materials: the binding of the first of the settings' ``materialBindingPurposes`` (default
  ``full``, then all-purpose) that has one (:func:`subedit.usd.geometry.bound_material`). Faces of
  a ``GeomSubset`` of family ``materialBind`` take the subset's binding (the mesh's when it has
  none) and come out as a mesh of their own, named by the subset's path; subsets must not overlap.
* Normals: ``primvars:normals`` (else ``normals``) of ``vertex``/``varying`` interpolation are
  transformed by the inverse transpose of the world matrix and renormalised; any other
  interpolation, or none authored, gives area-weighted vertex normals of the world triangles.
* ``st``: ``primvars:st`` of ``vertex``/``varying`` interpolation is per vertex; ``constant`` is
  broadcast; ``faceVarying`` (and ``uniform``) **split vertices**: each distinct pair (point,
  st value) of a face corner becomes one output vertex, so corners sharing a point and an st stay
  welded and a UV seam duplicates the point. Split vertices keep the normal of their point
  (computed on the welded mesh, so shading stays smooth across seams).
* ``displayColor``: any interpolation, per output vertex (split like ``st`` where faceVarying or
  uniform); ``color`` is None when not authored.
* Instance proxies are traversed (instanced meshes come out once per instance).
* ``UsdGeom.PointInstancer``: its prototypes' meshes are read once, in prototype space, and
  come out once per instance (``ComputeInstanceTransformsAtTime`` with the prototypes' own
  transforms, ``ComputeMaskAtTime`` for ``invisibleIds`` and inactive ids), named
  ``MESH[i]``; prims under an instancer are drawn only through it. Nested instancers are refused.
* Subdivision: meshes whose ``subdivisionScheme`` is not ``none`` are refined by the
  ``refine`` hook of :func:`load_scene` (the renderer passes :mod:`subedit.mesh.subdivision` at
  its shading-point spacing); without one they are used as their control cage.
* Not read: motion blur.
* Reuse across frames: with a :class:`MeshCache`, a mesh or instancer whose every attribute (its
  own, its GeomSubsets', its prototypes') has at most one value, and whose ancestors' transforms
  and visibility do not vary in time, is extracted once and the same :class:`Mesh` objects come
  back at every later time (docs/design.md section 5.8).
* Lights: see :class:`Light` for the units of ``emission`` per kind.
* Cameras: :class:`Camera` wraps ``Gf.Camera`` / ``Gf.Frustum``; the renderer's pixel rays run along
  ``Gf.Frustum.ComputePickRay``'s, from the eye (or the camera plane when orthographic).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade

from ..errors import InputError
from .geometry import (
    DEFAULT_BINDING_PURPOSES,
    Mesh,
    RefineHook,
    matrix,
    normalise,
    read_mesh,  # noqa: F401  (re-exported: one mesh, whole)
    read_meshes,
    transformed,
)
from .material_io import has_material_api
from .stage_io import open_stage

DEFAULT_TIME = Usd.TimeCode.Default()
LIGHT_KINDS = ("distant", "point", "sphere", "rect", "dome")
#: ``includedPurposes`` when the render settings author none (UsdRender's fallback).
DEFAULT_PURPOSES = (str(UsdGeom.Tokens.default_), str(UsdGeom.Tokens.render))


@dataclass
class Light:
    """One UsdLux light. ``emission`` (3,) is ``color * intensity * 2^exposure`` (times the
    blackbody colour when ``enableColorTemperature``), interpreted per kind:

    * ``distant``: the **illuminance** E delivered on a surface facing the light. With
      ``normalize`` on (or ``angle == 0``) ``E = intensity 2^exposure color``; with it off the
      intensity is the radiance L of the sun disc and ``E = L * Omega``, with
      ``Omega = 2 pi (1 - cos(angle / 2))`` the disc's solid angle (``angle`` is its full
      diameter in degrees). ``direction`` is the light's world -Z (the way the light travels).
    * ``point`` (a SphereLight of radius 0, or ``treatAsPoint``): the radiant **intensity** I per
      steradian, ``I = intensity 2^exposure color`` (``normalize`` ignored: no area);
      at distance d, ``E = I cos / d^2``.
    * ``sphere`` / ``rect``: the surface **radiance** L; with ``normalize`` the radiance is divided
      by the world-space emitting area (``4 pi r^2`` times the transform's area scale, or
      ``width x height`` of the transformed rectangle).
    * ``dome``: the radiance of the environment (multiplying ``texture`` when one is given).

    ``transform`` is the world matrix (USD row-vector layout); ``position`` its origin.
    """

    path: str
    kind: str
    transform: np.ndarray
    emission: np.ndarray
    intensity: float = 1.0
    exposure: float = 0.0
    color: tuple = (1.0, 1.0, 1.0)
    normalize: bool = False
    radius: float = 0.0
    width: float = 0.0
    height: float = 0.0
    angle: float = 0.0
    texture: str | None = None

    @property
    def position(self) -> np.ndarray:
        return self.transform[3, :3].copy()

    @property
    def direction(self) -> np.ndarray:
        """Unit world direction of the light's -Z axis (the way a distant light's photons travel)."""
        return normalise(-self.transform[2, :3])

    def irradiance_at(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Unoccluded irradiance (N, 3) at world ``points`` with unit ``normals`` (N, 3), for
        ``distant`` and ``point`` lights only: ``E = emission * max(0, n . l)``, times ``1 / d^2``
        for a point light (d in scene units, so E is per scene unit squared). ``l`` points from
        the surface towards the light."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        if self.kind == "distant":
            to_light = np.broadcast_to(-self.direction, points.shape)
            falloff = np.ones(len(points))
        elif self.kind == "point":
            d = self.position - points
            dist2 = np.einsum("ij,ij->i", d, d)
            to_light = normalise(d)
            falloff = np.divide(1.0, dist2, out=np.zeros_like(dist2), where=dist2 > 0)
        else:
            raise ValueError(f"{self.path}: irradiance_at is only defined for distant and point lights, "
                             f"not {self.kind}")
        cos = np.maximum(0.0, np.einsum("ij,ij->i", normals, to_light))
        return (cos * falloff)[:, None] * self.emission[None, :]


def _get(attr, time, default):
    if not attr:
        return default
    value = attr.Get(time)
    return default if value is None else value


def _asset_path(attr, time) -> str | None:
    value = _get(attr, time, None)
    if not value:
        return None
    path = value.resolvedPath or value.path
    return path or None


def read_light(prim: Usd.Prim, time=DEFAULT_TIME, xform_cache: UsdGeom.XformCache | None = None
               ) -> Light | None:
    """The light on ``prim`` (Distant, Sphere, Rect or Dome), or None for other prims and light
    types (Disk, Cylinder, Geometry, Portal lights are not supported)."""
    if prim.IsA(UsdLux.DistantLight):
        kind = "distant"
    elif prim.IsA(UsdLux.SphereLight):
        kind = "sphere"
    elif prim.IsA(UsdLux.RectLight):
        kind = "rect"
    elif prim.IsA(UsdLux.DomeLight):
        kind = "dome"
    else:
        return None
    api = UsdLux.LightAPI(prim)
    intensity = float(_get(api.GetIntensityAttr(), time, 1.0))
    exposure = float(_get(api.GetExposureAttr(), time, 0.0))
    color = tuple(float(c) for c in _get(api.GetColorAttr(), time, Gf.Vec3f(1.0)))
    normalize = bool(_get(api.GetNormalizeAttr(), time, False))
    emission = np.array(color, dtype=np.float64) * intensity * 2.0 ** exposure
    if _get(api.GetEnableColorTemperatureAttr(), time, False):
        temp = float(_get(api.GetColorTemperatureAttr(), time, 6500.0))
        emission = emission * np.array(UsdLux.BlackbodyTemperatureAsRgb(temp), dtype=np.float64)
    m = matrix((xform_cache or UsdGeom.XformCache(time)).GetLocalToWorldTransform(prim))
    light = Light(path=str(prim.GetPath()), kind=kind, transform=m, emission=emission,
                  intensity=intensity, exposure=exposure, color=color, normalize=normalize)
    if kind == "distant":
        light.angle = float(_get(UsdLux.DistantLight(prim).GetAngleAttr(), time, 0.53))
        if not normalize and light.angle > 0:
            light.emission = emission * 2 * math.pi * (1 - math.cos(math.radians(light.angle) / 2))
    elif kind == "sphere":
        sphere = UsdLux.SphereLight(prim)
        light.radius = float(_get(sphere.GetRadiusAttr(), time, 0.5))
        if light.radius == 0 or _get(sphere.GetTreatAsPointAttr(), time, False):
            light.kind = "point"
        elif normalize:
            area_scale = abs(np.linalg.det(m[:3, :3])) ** (2.0 / 3.0)
            light.emission = emission / (4 * math.pi * light.radius ** 2 * area_scale)
    elif kind == "rect":
        rect = UsdLux.RectLight(prim)
        light.width = float(_get(rect.GetWidthAttr(), time, 1.0))
        light.height = float(_get(rect.GetHeightAttr(), time, 1.0))
        light.texture = _asset_path(rect.GetTextureFileAttr(), time)
        if normalize:
            area = np.linalg.norm(np.cross(m[0, :3] * light.width, m[1, :3] * light.height))
            if area > 0:
                light.emission = emission / area
    else:
        dome = UsdLux.DomeLight(prim)
        light.texture = _asset_path(dome.GetTextureFileAttr(), time)
        layout = str(_get(dome.GetTextureFormatAttr(), time, UsdLux.Tokens.automatic))
        if light.texture and layout not in (UsdLux.Tokens.automatic, UsdLux.Tokens.latlong):
            raise InputError(f"{light.path}: dome texture format {layout!r} is not supported (use latlong)")
    return light


# --------------------------------------------------------------------------------------- camera
@dataclass
class Camera:
    """A ``UsdGeom.Camera`` at one time. ``focal_length`` and the apertures are in USD camera
    units (tenths of a scene unit, ``Gf.Camera.APERTURE_UNIT`` = ``FOCAL_LENGTH_UNIT`` = 0.1);
    ``clipping_range`` in scene units; ``transform`` the world matrix (row-vector layout);
    ``frustum`` the ``Gf.Frustum`` of ``Gf.Camera.frustum``."""

    path: str
    transform: np.ndarray
    projection: str
    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float
    clipping_range: tuple[float, float]
    frustum: Gf.Frustum = field(repr=False)

    def conformed(self, aspect: float, policy: str = "expandAperture") -> Camera:
        """This camera with its frustum window fitted to an image of ``aspect`` (width / height, times
        the pixel aspect ratio) by a ``UsdRender.Settings`` ``aspectRatioConformPolicy``:
        ``expandAperture`` grows the window in one direction, ``cropAperture`` shrinks it,
        ``adjustApertureWidth``/``adjustApertureHeight`` change that side only,
        ``adjustPixelAspectRatio`` keeps it (the image is then stretched)."""
        win = self.frustum.GetWindow()
        lo, hi = np.array(win.GetMin()), np.array(win.GetMax())
        centre, (w, h) = (lo + hi) / 2, hi - lo
        if policy == "expandAperture":
            w, h = (h * aspect, h) if w / h < aspect else (w, w / aspect)
        elif policy == "cropAperture":
            w, h = (h * aspect, h) if w / h > aspect else (w, w / aspect)
        elif policy == "adjustApertureWidth":
            w = h * aspect
        elif policy == "adjustApertureHeight":
            h = w / aspect
        elif policy != "adjustPixelAspectRatio":
            raise InputError(f"{self.path}: unknown aspectRatioConformPolicy {policy!r}")
        frustum = Gf.Frustum(self.frustum)
        half = np.array([w, h]) / 2
        frustum.SetWindow(Gf.Range2d(Gf.Vec2d(*(centre - half)), Gf.Vec2d(*(centre + half))))
        return replace(self, frustum=frustum)


def read_camera(prim: Usd.Prim, time=DEFAULT_TIME) -> Camera:
    path = str(prim.GetPath())
    if not prim.IsA(UsdGeom.Camera):
        raise InputError(f"{path}: not a Camera (type {prim.GetTypeName() or 'none'})")
    gf_cam = UsdGeom.Camera(prim).GetCamera(time)
    projection = "perspective" if gf_cam.projection == Gf.Camera.Perspective else "orthographic"
    clip = gf_cam.clippingRange
    return Camera(path=path, transform=matrix(gf_cam.transform), projection=projection,
                  focal_length=gf_cam.focalLength, horizontal_aperture=gf_cam.horizontalAperture,
                  vertical_aperture=gf_cam.verticalAperture,
                  clipping_range=(clip.GetMin(), clip.GetMax()), frustum=gf_cam.frustum)


# ------------------------------------------------------------------------------ render settings
@dataclass
class RenderSettings:
    """A ``UsdRender.Settings`` prim: ``resolution`` (w, h), ``camera`` path or None and
    ``products``: product prim path -> raw ``productName`` (frame tokens such as ``#`` kept)."""

    path: str
    resolution: tuple[int, int]
    camera: str | None
    products: dict[str, str]
    pixel_aspect_ratio: float = 1.0
    conform_policy: str = "expandAperture"
    included_purposes: tuple = DEFAULT_PURPOSES
    material_binding_purposes: tuple = DEFAULT_BINDING_PURPOSES


def read_render_settings(stage: Usd.Stage, path: str | None = None, time=DEFAULT_TIME
                         ) -> RenderSettings | None:
    """The render settings at ``path``, else the stage's ``renderSettingsPrimPath``; None when
    neither names one (an explicit ``path`` that is not a RenderSettings prim is an error)."""
    if path is not None:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsA(UsdRender.Settings):
            raise InputError(f"{path}: not a RenderSettings prim on the stage")
        settings = UsdRender.Settings(prim)
    else:
        settings = UsdRender.Settings.GetStageRenderSettings(stage)
        if not settings:
            return None
    res = _get(settings.GetResolutionAttr(), time, Gf.Vec2i(2048, 1080))
    cams = settings.GetCameraRel().GetForwardedTargets()
    products = {}
    for target in settings.GetProductsRel().GetForwardedTargets():
        product = UsdRender.Product(stage.GetPrimAtPath(target))
        if product:
            name = _get(product.GetProductNameAttr(), time, "")
            products[str(target)] = str(name)
    return RenderSettings(path=str(settings.GetPath()), resolution=(int(res[0]), int(res[1])),
                          camera=str(cams[0]) if cams else None, products=products,
                          pixel_aspect_ratio=float(_get(settings.GetPixelAspectRatioAttr(), time, 1.0)),
                          conform_policy=str(_get(settings.GetAspectRatioConformPolicyAttr(), time,
                                                  "expandAperture")),
                          included_purposes=_tokens(settings.GetIncludedPurposesAttr(), time, DEFAULT_PURPOSES),
                          material_binding_purposes=_tokens(settings.GetMaterialBindingPurposesAttr(), time,
                                                            DEFAULT_BINDING_PURPOSES))


def _tokens(attr, time, default: tuple) -> tuple:
    """A token-array attribute as a tuple of strings (``allPurpose`` as ""), else ``default``."""
    value = _get(attr, time, None) if attr and attr.HasAuthoredValue() else None
    if value is None:
        return default
    return tuple("" if str(v) == UsdShade.Tokens.allPurpose else str(v) for v in value)


# ---------------------------------------------------------------------------------------- scene
@dataclass
class Scene:
    meshes: list[Mesh]
    lights: list[Light]
    camera: Camera | None
    settings: RenderSettings | None
    meters_per_unit: float
    up_axis: str
    stage: Usd.Stage | None = field(default=None, repr=False)
    notes: list[str] = field(default_factory=list)


def _renderable(prim: Usd.Prim, time, purposes: tuple = DEFAULT_PURPOSES) -> bool:
    img = UsdGeom.Imageable(prim)
    return (img.ComputeVisibility(time) != UsdGeom.Tokens.invisible
            and img.ComputePurpose() in purposes)


def instance_meshes(prim: Usd.Prim, time, cache: UsdGeom.XformCache, purposes: tuple = DEFAULT_PURPOSES,
                    binding_purposes: tuple = DEFAULT_BINDING_PURPOSES, refine: RefineHook | None = None
                    ) -> list[Mesh]:
    """Every instance of a ``UsdGeom.PointInstancer``'s prototypes' meshes in world space (module
    notes): each prototype mesh read (and refined) once, then moved per instance."""
    path = str(prim.GetPath())
    inst = UsdGeom.PointInstancer(prim)
    protos = inst.GetPrototypesRel().GetForwardedTargets()
    proto_indices = np.array(inst.GetProtoIndicesAttr().Get(time) or [], dtype=np.int64)
    if len(proto_indices) and (proto_indices.min() < 0 or proto_indices.max() >= len(protos)):
        raise InputError(f"{path}: protoIndices out of range [0, {len(protos)})")
    xforms = inst.ComputeInstanceTransformsAtTime(time, time, UsdGeom.PointInstancer.IncludeProtoXform,
                                                  UsdGeom.PointInstancer.IgnoreMask)
    if len(proto_indices) and len(xforms) != len(proto_indices):
        raise InputError(f"{path}: positions, orientations, scales and protoIndices do not agree in length")
    mask = np.array(inst.ComputeMaskAtTime(time) or [True] * len(proto_indices), dtype=bool)
    world = matrix(cache.GetLocalToWorldTransform(prim))
    instance_world = [np.array(x, dtype=np.float64).reshape(4, 4) @ world for x in xforms]
    meshes = []
    for k, target in enumerate(protos):
        root = prim.GetStage().GetPrimAtPath(target)
        if not root:
            raise InputError(f"{path}: prototype {target} not found on the stage")
        chosen = np.flatnonzero((proto_indices == k) & mask)
        if not len(chosen):
            continue
        scale = max(abs(np.linalg.det(instance_world[i][:3, :3])) ** (1.0 / 3.0) for i in chosen)
        for sub in Usd.PrimRange(root, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
            if sub.IsA(UsdGeom.PointInstancer) and sub != prim:
                raise InputError(f"{sub.GetPath()}: a PointInstancer inside the prototypes of {path} "
                                 "(nested instancing) is not supported")
            if not sub.IsA(UsdGeom.Mesh) or not _renderable(sub, time, purposes):
                continue
            local = np.array(cache.ComputeRelativeTransform(sub, root)[0], dtype=np.float64).reshape(4, 4)
            if sub == root:
                local = np.eye(4)  # the prototype's own transform is in the instance's (IncludeProtoXform)
            pieces = read_meshes(sub, time, cache, binding_purposes, refine, world=local, world_scale=scale)
            for i in chosen:
                meshes += [transformed(piece, instance_world[i], f"{piece.path}[{i}]") for piece in pieces]
    return meshes


def _find_camera(stage: Usd.Stage, camera_path, settings: RenderSettings | None, required: bool
                 ) -> Usd.Prim | None:
    path = camera_path or (settings.camera if settings else None)
    if path is not None:
        prim = stage.GetPrimAtPath(path)
        if not prim:
            raise InputError(f"{path}: camera not found on the stage")
        if not prim.IsA(UsdGeom.Camera):
            raise InputError(f"{path}: not a Camera (type {prim.GetTypeName() or 'none'})")
        return prim
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Camera):
            return prim
    if required:
        raise InputError(f"{stage.GetRootLayer().identifier}: the stage has no camera")
    return None


def _attributes_static(prim: Usd.Prim) -> bool:
    """Whether no attribute of ``prim`` and its descendants (instance proxies included) has more than
    one value over time (``ValueMightBeTimeVarying``: a single time sample or a default counts as static)."""
    for sub in Usd.PrimRange(prim, Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)):
        if any(attr.ValueMightBeTimeVarying() for attr in sub.GetAttributes()):
            return False
    return True


def _placement_static(prim: Usd.Prim) -> bool:
    """Whether the world transform and the computed visibility of ``prim`` cannot change in time: no
    ancestor (nor the prim) has a time-varying transform or visibility."""
    p = prim
    while p and not p.IsPseudoRoot():
        xf = UsdGeom.Xformable(p)
        if xf and xf.TransformMightBeTimeVarying():
            return False
        img = UsdGeom.Imageable(p)
        if img and img.GetVisibilityAttr().ValueMightBeTimeVarying():
            return False
        p = p.GetParent()
    return True


class MeshCache:
    """Meshes of a stage's static prims kept across frames (module notes, "Reuse across frames"): a
    prim whose geometry, primvars, subsets, transforms and visibility cannot change in time is read
    (and refined) once; later frames get the same :class:`Mesh` objects, so the renderer can tell
    unchanged geometry by identity. ``hits`` and ``misses`` count prims reused and read."""

    def __init__(self) -> None:
        self._meshes: dict[tuple, list[Mesh]] = {}
        self._static: dict[str, bool] = {}
        self.hits = 0
        self.misses = 0

    def static(self, prim: Usd.Prim) -> bool:
        """Whether ``prim`` (a Mesh or PointInstancer) is the same at every time (checked once)."""
        path = str(prim.GetPath())
        if path not in self._static:
            protos = (UsdGeom.PointInstancer(prim).GetPrototypesRel().GetForwardedTargets()
                      if prim.IsA(UsdGeom.PointInstancer) else [])
            roots = [prim] + [prim.GetStage().GetPrimAtPath(t) for t in protos]
            self._static[path] = all(r and _attributes_static(r) for r in roots) and _placement_static(prim)
        return self._static[path]

    def meshes(self, prim: Usd.Prim, key: tuple, read) -> list[Mesh]:
        """``read()``'s meshes of ``prim``, kept under ``key`` (the purposes and refinement that shaped
        them) when the prim is static."""
        if not self.static(prim):
            self.misses += 1
            return read()
        full = (str(prim.GetPath()), *key)
        if full not in self._meshes:
            self.misses += 1
            self._meshes[full] = read()
        else:
            self.hits += 1
        return self._meshes[full]


def load_scene(stage: Usd.Stage, time=DEFAULT_TIME, camera_path: str | None = None,
               settings_path: str | None = None, require_materials: bool = False,
               require_camera: bool = True, refine: RefineHook | None = None,
               meshes_cache: MeshCache | None = None) -> Scene:
    """Extract meshes, lights, camera and render settings from a composed stage at ``time``.

    The camera is ``camera_path``, else the render settings' camera, else the first Camera in
    traversal order. The settings choose the purposes rendered and the binding purposes (module
    notes); ``refine`` refines subdivision surfaces. Raises InputError for a stage without a
    renderable mesh, a bad mesh, a mesh without a material when ``require_materials``, and a
    missing or wrong camera when ``require_camera``. With ``meshes_cache`` the meshes of static prims
    are read once for all times (:class:`MeshCache`; the same cache must be used with one stage and
    one ``refine``)."""
    time = Usd.TimeCode(time) if not isinstance(time, Usd.TimeCode) else time
    cache = UsdGeom.XformCache(time)
    settings = read_render_settings(stage, settings_path, time)
    purposes = settings.included_purposes if settings else DEFAULT_PURPOSES
    binding = settings.material_binding_purposes if settings else DEFAULT_BINDING_PURPOSES
    meshes, lights = [], []
    prims = iter(stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
    key = (purposes, binding)

    def read(prim: Usd.Prim, extract) -> list[Mesh]:
        if meshes_cache is None:
            return extract()
        return meshes_cache.meshes(prim, key, extract)

    for prim in prims:
        if prim.IsA(UsdGeom.PointInstancer):
            prims.PruneChildren()  # prototypes are drawn through the instancer only
            if _renderable(prim, time, purposes):
                meshes += read(prim, lambda p=prim: instance_meshes(p, time, cache, purposes, binding, refine))
        elif prim.IsA(UsdGeom.Mesh):
            if _renderable(prim, time, purposes):
                meshes += read(prim, lambda p=prim: read_meshes(p, time, cache, binding, refine))
        elif prim.HasAPI(UsdLux.LightAPI):
            if prim.IsA(UsdGeom.Imageable) and UsdGeom.Imageable(prim).ComputeVisibility(time) == \
                    UsdGeom.Tokens.invisible:
                continue
            light = read_light(prim, time, cache)
            if light is not None:
                lights.append(light)
    if require_materials:
        for mesh in meshes:
            if mesh.material is None:
                raise InputError(f"{mesh.path}: mesh has no bound material")
    if not meshes:
        raise InputError(f"{stage.GetRootLayer().identifier}: no renderable mesh on the stage")
    cam_prim = _find_camera(stage, camera_path, settings, require_camera)
    camera = read_camera(cam_prim, time) if cam_prim is not None else None
    return Scene(meshes=meshes, lights=lights, camera=camera, settings=settings,
                 meters_per_unit=UsdGeom.GetStageMetersPerUnit(stage),
                 up_axis=str(UsdGeom.GetStageUpAxis(stage)), stage=stage, notes=missing_uv_notes(stage, meshes))


def missing_uv_notes(stage: Usd.Stage, meshes: list[Mesh]) -> list[str]:
    """One line naming the meshes bound to a SubEdit material that have no ``primvars:st``: every
    shading point of such a mesh reads the texel at st (0, 0), the material's bottom-left corner, so
    the mesh renders as that one texel's uniform material."""
    missing = []
    for mesh in meshes:
        if mesh.st is None and mesh.material is not None and mesh.path not in missing:
            prim = stage.GetPrimAtPath(mesh.material)
            if prim and has_material_api(prim):
                missing.append(mesh.path)
    if not missing:
        return []
    names = ", ".join(missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
    return [f"{len(missing)} mesh(es) bound to a SubEdit material have no UVs (primvars:st): each renders "
            f"the material's texel at st (0, 0), its bottom-left corner, everywhere: {names}"]


def _binding_rel(rel: Usd.Relationship) -> bool:
    return rel.GetName().startswith("material:binding")


def open_render_stage(path: str | os.PathLike, prims: list[str] | None = None, camera_path: str | None = None,
                      settings_path: str | None = None) -> tuple[Usd.Stage, str | None]:
    """Open the stage at ``path`` for rendering, and the camera path to use (None: the default rule).

    With ``prims``, only what a render needs is composed: a first open with no payloads loaded
    (``Usd.Stage.LoadNone``) finds every light, the camera (``camera_path``, the settings'
    camera or the first one) and the render settings with their products; the stage is then
    opened with a ``Usd.StagePopulationMask`` of ``prims`` plus those, all payloads loaded, and
    the mask is expanded (``Usd.Stage.ExpandPopulationMask``) along ``material:binding*``
    relationships and PointInstancers' ``prototypes`` and, inside the bound materials, every relationship and attribute
    connection, so the materials and their shader networks (and SubEdit op prims, which the
    ``subedit:edits`` relationship of a material targets) are composed too. Lights inside
    unloaded payloads are not found by the first pass."""

    path = os.fspath(path)
    if prims is None:
        return open_stage(path), camera_path

    probe = open_stage(path, Usd.Stage.LoadNone)
    needed = set(prims)
    for prim in probe.Traverse():
        if prim.HasAPI(UsdLux.LightAPI):
            needed.add(str(prim.GetPath()))
    settings_prim = (probe.GetPrimAtPath(settings_path) if settings_path
                     else UsdRender.Settings.GetStageRenderSettings(probe).GetPrim())
    cam = camera_path
    if settings_prim and settings_prim.IsA(UsdRender.Settings):
        needed.add(str(settings_prim.GetPath()))
        rs = UsdRender.Settings(settings_prim)
        needed.update(str(t) for t in rs.GetProductsRel().GetForwardedTargets())
        targets = rs.GetCameraRel().GetForwardedTargets()
        cam = cam or (str(targets[0]) if targets else None)
    if cam is None:
        cam = next((str(p.GetPath()) for p in probe.Traverse() if p.IsA(UsdGeom.Camera)), None)
    if cam is not None:
        needed.add(cam)
    del probe

    mask = Usd.StagePopulationMask()
    for p in sorted(needed):
        mask.Add(Sdf.Path(p))
    stage = Usd.Stage.OpenMasked(path, mask)
    if not stage:
        raise InputError(f"{path}: cannot open the stage")

    def in_material(obj) -> bool:
        prim = obj.GetPrim()
        return prim.IsA(UsdShade.Shader) or prim.IsA(UsdShade.Material) or prim.IsA(UsdShade.NodeGraph)

    def rel_pred(rel: Usd.Relationship) -> bool:
        return (_binding_rel(rel) or in_material(rel) or rel.GetPrim().GetTypeName().startswith("SubEdit")
                or (rel.GetName() == UsdGeom.Tokens.prototypes and rel.GetPrim().IsA(UsdGeom.PointInstancer)))

    stage.ExpandPopulationMask(rel_pred, in_material)
    for p in prims:
        if not stage.GetPrimAtPath(p):
            raise InputError(f"{p}: prim not found in {path}")
    return stage, cam


def open_scene(path: str | os.PathLike, prims: list[str] | None = None, time=DEFAULT_TIME,
               camera_path: str | None = None, settings_path: str | None = None,
               require_materials: bool = False, require_camera: bool = True) -> Scene:
    """Open the stage at ``path`` (:func:`open_render_stage`) and :func:`load_scene` it."""
    stage, cam = open_render_stage(path, prims, camera_path, settings_path)
    return load_scene(stage, time, cam, settings_path, require_materials, require_camera)
