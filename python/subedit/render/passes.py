"""The renderer's passes (docs/design.md section 5; Jensen and Buhler 2002) on a device-resident scene.

A :class:`DeviceScene` uploads the shading points (:mod:`subedit.render.points`), their materials'
profiles and the acceleration structures once; its passes launch the kernels of
:mod:`subedit.render.kernels`:

2. :meth:`DeviceScene.irradiance`: ``E_j`` from every light's emitters
   (:mod:`subedit.render.lights`: directional ``E = emission max(0, n . l)``, point
   ``E = I max(0, n . l) / d^2``, area ``dE = L dA max(0, n . l) max(0, n_l . -l) / d^2``), each zero
   when a shadow ray from ``x_j + eps n_j`` towards it hits the mesh, times the Fresnel
   transmittance into the material normalised at normal incidence, ``Ft(theta_i) / Ft(0)`` with
   ``Ft = 1 - Fr`` (unpolarised Fresnel reflectance from air into ``ior``; 1 when ``ior = 1``).
   On CUDA a thread sums one chunk of the emitters for one point and the chunks are added in order
   (:func:`irradiance_chunks`; docs/design.md section 5.2); given the lights' runs of emitters, each
   light's irradiance is kept while it is unchanged (section 5.8).
3. :meth:`DeviceScene.scatter`: the exitant radiance

       B(x_o) = 1/pi sum_j Rd(x_j, x_o) E_j A_j,   Rd(x_j, x_o) = sqrt(P_j(r) P_o(r))   (paper eq. 3-4)

   over the neighbours ``j`` within range (a ``wp.HashGrid``), the point itself included, by the
   quadrature of :mod:`subedit.render.quadrature`. ``P(r) = C / alpha^2 S(r / alpha)`` (paper eq.
   10), ``S`` interpolated in the log domain between its ``n + 1`` knots and zero beyond ``alpha``,
   exactly as :func:`subedit.model.profile.eval_params_profile`. Each point's ``(C, alpha, S)`` is
   the **nearest texel** of its material at its ``st`` (texel ``(x, y)`` covers
   ``[x / W, (x + 1) / W) x (1 - (y + 1) / H, 1 - y / H]``, ``st`` clamped to the texture, no
   wrap, no filtering). Distances: ``r_mm = r_scene * meters_per_unit * 1000`` real
   millimetres; a material's ``scale`` multiplies its scattering distances, so its profile at
   real distance ``r_mm`` is ``P(r_mm / scale) / scale^2`` (albedo kept). Areas are converted to
   mm^2 the same way, so ``Rd A`` is dimensionless and ``B`` has the units of ``E`` per sr.
   The outgoing Fresnel factor is normalised the same way as the incoming one and is 1 for a
   view along the normal: the camera pass multiplies ``B`` by ``Ft(theta_o) / Ft(0)``.
4. :meth:`DeviceScene.camera`: one ray per pixel centre (the camera's frustum, clipped to its
   clipping range) against the ``wp.Mesh``; at a hit, ``B`` interpolated with the hit's
   barycentrics and the pixel is ``Ft(theta_o) / Ft(0) B + Fr(theta_o) L(reflected ray)``
   (``theta_o`` against the interpolated normal; ``Fr = 0`` when ``ior = 1``), where the mirror ray
   sees the dome, sun discs, spheres and rectangles (:class:`subedit.render.lights.SpecularTargets`)
   unless the mesh blocks it. Pixels without a hit show the dome (or black).

Ordinary surfaces (materials other than SubEdit's, and meshes without one:
:class:`subedit.usd.preview.PreviewSurface`) take no part in steps 2 and 3 (their ``E`` and ``B``
stay zero; the hash grid holds the SubEdit points alone) and are shaded where a camera or mirror
ray hits them, with their own shadow rays towards the same emitters (docs/design.md section 5.6).

Camera culling (docs/design.md section 5.9): :meth:`DeviceScene.cull` keeps, for one camera, the
SubEdit points a pixel can read (vertices of triangles in the camera's view volume, :func:`view_planes`)
and the points that scatter into them (within the largest gather radius); the irradiance pass then
skips the others and the scattering pass gathers over a hash grid of those alone, so the visible
points' sums are unchanged. Culled points stay in the BVH: they still cast shadows.

:func:`irradiance`, :func:`scatter` and :func:`camera_pass` run one pass on host arrays. The same
kernels run on ``cpu`` and ``cuda``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Hashable
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..kernels import tiling
from ..kernels.device import resolve_device, wp
from ..model.material import SubEditMaterial
from ..usd.preview import MID_GREY, PreviewSurface
from . import kernels
from .lights import Emitters, Environment, SpecularTargets, emitters, specular_targets
from .points import ShadingPoints
from .scatter import ScatterPass

#: Shadow-ray origin offset along the normal, relative to the scene's bounding-box diagonal.
SHADOW_EPS = 1.0e-4

#: The material kind a culled point takes in the irradiance pass's copy of the looks: neither
#: ``kernels.SUBEDIT`` (so its irradiance is skipped) nor ``kernels.ORDINARY`` (so it is never a
#: cut-out: shadow rays stop at it as at any SubEdit surface).
CULLED = 2

#: Threads per multiprocessor the irradiance pass aims for on CUDA (:func:`irradiance_chunks`): the
#: resident threads of one, so that a launch is about one full wave.
IRRADIANCE_THREADS_PER_SM = 2048
#: Fewest emitters in one chunk of the irradiance pass on CUDA: a thread's own cost (its point's
#: position, normal and material) is paid once per chunk, so a chunk traces at least these many rays.
MIN_CHUNK_EMITTERS = 8

#: Slack of the view-volume tests, relative to the scene's diagonal (float rounding of the planes).
CULL_EPS = 1.0e-5


@dataclass(frozen=True)
class Image:
    """A rendered image: ``rgb`` (H, W, 3) linear radiance and ``alpha`` (H, W), 1 where a ray hit the mesh."""

    rgb: np.ndarray
    alpha: np.ndarray

    @classmethod
    def from_device(cls, rgb: wp.array, alpha: wp.array, width: int, height: int) -> Image:
        """The image of the camera pass's row-major device arrays (:meth:`DeviceScene.camera`)."""
        return cls(rgb=rgb.numpy().reshape(height, width, 3), alpha=alpha.numpy().reshape(height, width))


def _iors(points: ShadingPoints, materials: list | None) -> np.ndarray:
    """Each SubEdit material's ``ior`` (index-matched, 1, for ordinary surfaces and for every bound
    path without materials)."""
    if not materials:
        return np.ones(max(1, len(points.material_paths)), np.float32)
    return np.array([m.ior if isinstance(m, SubEditMaterial) else 1.0 for m in materials], np.float32)


def is_subedit(material) -> bool:
    """Whether a DeviceScene material entry scatters (a SubEdit material, or None: no profiles)."""
    return material is None or isinstance(material, SubEditMaterial)


def _looks(points: ShadingPoints, materials: list | None, colors: np.ndarray | None) -> kernels.Looks:
    """The ordinary surfaces' record (kernels.Looks): per material its UsdPreviewSurface parameters,
    every texture in one RGBA pool, and per point st and colour."""
    count = max(1, len(points.material_paths))
    entries = list(materials) if materials else [None] * count
    surfaces = [m if isinstance(m, PreviewSurface) else None for m in entries]
    images, tex_of = [], {}

    def texture(tex) -> tuple[int, int]:
        if tex is None:
            return -1, -1
        if tex.pixels is None:
            raise InputError(f"{tex.file}: texture not loaded (usd.preview.load_textures)")
        key = id(tex)
        if key not in tex_of:
            tex_of[key] = len(images)
            images.append(tex)
        return tex_of[key], tex.channel

    rows = []
    for s in surfaces:
        if s is None:
            rows.append((kernels.SUBEDIT, (0.0,) * 3, -1, -1, 0, 1.0, -1, 0, 0.0, (0.0,) * 3, (0.0,) * 3, 0.0, 0.5))
            continue
        dt, dc = texture(s.diffuse_texture)
        ot, oc = texture(s.opacity_texture)
        rows.append((kernels.ORDINARY, s.diffuse, dt, dc, int(s.display_color), s.opacity, ot, max(oc, 0),
                     s.cutout, s.emissive, s.f0, s.metallic, s.roughness))
    cols = list(zip(*rows, strict=True))
    out = kernels.Looks()
    out.kind, out.diffuse_tex, out.diffuse_channel, out.use_color = (_ints(cols[k]) for k in (0, 2, 3, 4))
    out.opacity_tex, out.opacity_channel = _ints(cols[6]), _ints(cols[7])
    out.diffuse, out.emissive, out.f0 = _vec3(cols[1]), _vec3(cols[9]), _vec3(cols[10])
    out.opacity, out.cutout, out.metallic, out.roughness = (wp.array(np.asarray(cols[k], np.float32), dtype=wp.float32)
                                                            for k in (5, 8, 11, 12))
    pool = [t.pixels.reshape(-1, 4) for t in images] or [np.zeros((1, 4), np.float32)]
    sizes = [(t.pixels.shape[1], t.pixels.shape[0], 4 * t.wrap[0] + t.wrap[1]) for t in images] or [(1, 1, 0)]
    out.tex_offset = _ints(np.concatenate([[0], np.cumsum([len(p) for p in pool])[:-1]]))
    out.tex_width, out.tex_height, out.tex_wrap = (_ints([z[k] for z in sizes]) for k in range(3))
    out.texels = wp.array(np.ascontiguousarray(np.concatenate(pool), np.float32), dtype=wp.vec4)
    out.st = wp.array(points.st, dtype=wp.vec2)
    grey = np.broadcast_to(np.asarray(MID_GREY, np.float32), (len(points), 3))
    out.color = _vec3(colors if colors is not None else grey)
    out.cutouts = int(any(s is not None and (s.opacity_texture is not None or s.opacity < s.cutout) for s in surfaces))
    return out


def _vec3(x) -> wp.array:
    """Rows of three floats as a ``wp.vec3`` array on the current device."""
    return wp.array(np.asarray(x, np.float32).reshape(-1, 3), dtype=wp.vec3)


def _ints(x) -> wp.array:
    """An int32 array on the current device."""
    return wp.array(np.asarray(x, np.int32), dtype=wp.int32)


def _emitter_arrays(em: Emitters) -> kernels.EmitterArrays:
    out = kernels.EmitterArrays()
    out.kind = _ints(em.kind)
    out.where, out.normal, out.emission = _vec3(em.where), _vec3(em.normal), _vec3(em.emission)
    return out


def _target_arrays(targets: SpecularTargets) -> kernels.TargetArrays:
    out = kernels.TargetArrays()
    out.kind = _ints(targets.kind)
    out.centre, out.u, out.v = _vec3(targets.centre), _vec3(targets.u), _vec3(targets.v)
    out.param = wp.array(targets.param, dtype=wp.float32)
    out.radiance = _vec3(targets.radiance)
    return out


def _dome_map(env: Environment | None, background: bool) -> kernels.DomeMap:
    """The dome for the camera kernel; a black 1 x 1 image (never read: ``present`` 0) without one."""
    out = kernels.DomeMap()
    image = env.image if env is not None else np.zeros((1, 1, 3), np.float32)
    rotation = env.world_to_dome.T if env is not None else np.eye(3)  # column-vector form of the row-vector matrix
    out.image = wp.array(np.ascontiguousarray(image, np.float32), dtype=wp.vec3)
    out.world_to_dome = wp.mat33(*np.asarray(rotation, np.float32).ravel())
    out.present = int(env is not None)
    out.background = int(background)
    return out


def _camera_view(camera, width: int, height: int) -> kernels.CameraView:
    """The pixel rays of ``camera`` (a :class:`subedit.usd.scene.Camera`) from its ``Gf.Frustum``."""
    fr = camera.frustum
    win = fr.GetWindow()
    view_inv = np.array(fr.ComputeViewInverse(), dtype=np.float64).reshape(4, 4)
    right, up, back, eye = (wp.vec3(*view_inv[k, :3].astype(np.float32)) for k in range(4))
    near, far = camera.clipping_range
    out = kernels.CameraView()
    out.eye, out.right, out.up, out.back = eye, right, up, back
    out.lo, out.hi = wp.vec2(*win.GetMin()), wp.vec2(*win.GetMax())
    out.orthographic = int(fr.GetProjectionType() != fr.Perspective)
    out.width, out.height = int(width), int(height)
    out.near, out.far = float(near), float(far)
    return out


def view_planes(camera) -> tuple[np.ndarray, np.ndarray]:
    """The camera's view volume as six half-spaces ``p . normal + offset >= 0`` (unit normals (6, 3),
    offsets (6,), world space): the four sides through the window's edges (as the camera pass's pixel
    rays, :func:`_camera_view`) and the clipping range in view depth."""
    fr = camera.frustum
    win = fr.GetWindow()
    (lo_x, lo_y), (hi_x, hi_y) = win.GetMin(), win.GetMax()
    view_inv = np.array(fr.ComputeViewInverse(), dtype=np.float64).reshape(4, 4)
    basis, eye = view_inv[:3, :3], view_inv[3, :3]  # rows: right, up, back (the camera's own scale kept)
    dual = np.linalg.inv(basis)  # columns: p - eye = a right + b up + c back  =>  (a, b, c) = (p - eye) @ dual
    a, b, c = dual[:, 0], dual[:, 1], dual[:, 2]
    forward = -basis[2] / np.linalg.norm(basis[2])
    near, far = camera.clipping_range
    if fr.GetProjectionType() == fr.Perspective:  # a / -c in [lo_x, hi_x], b / -c in [lo_y, hi_y]
        sides = [(a + lo_x * c, 0.0), (-a - hi_x * c, 0.0), (b + lo_y * c, 0.0), (-b - hi_y * c, 0.0)]
    else:  # a in [lo_x, hi_x], b in [lo_y, hi_y]
        sides = [(a, -lo_x), (-a, hi_x), (b, -lo_y), (-b, hi_y)]
    rows = [(n / np.linalg.norm(n), k / np.linalg.norm(n)) for n, k in sides] + [(forward, -near), (-forward, far)]
    normals = np.array([n for n, _ in rows])
    offsets = np.array([k for _, k in rows]) - normals @ eye  # planes through the eye, moved to world origin
    return normals, offsets


def camera_culling(points: ShadingPoints, scatters: np.ndarray, iors: np.ndarray, camera, reach: float
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """The SubEdit points ``camera`` can see and those that scatter into them (docs/design.md section
    5.9): ``(visible, needed)`` point indices, or None when nothing can be culled.

    Visible: every vertex of a SubEdit triangle not wholly outside one side of the view volume
    (:func:`view_planes`; conservative, occlusion ignored). Needed: every SubEdit point inside the
    view volume grown by ``reach`` (the largest gather radius, scene units) plus the longest edge of
    a visible triangle, which holds every point within ``reach`` of a visible one. A visible surface
    with ``ior > 1`` sends mirror rays that can see any surface's radiance: then nothing is culled."""
    normals, offsets = view_planes(camera)
    dist = points.position.astype(np.float64) @ normals.T + offsets  # (N, 6) signed distances
    eps = CULL_EPS * max(points.size, 1e-12)
    tris = points.triangles
    material = points.material[tris[:, 0]]
    tris = tris[scatters[material]]
    material = material[scatters[material]]
    inside = np.ones(len(tris), bool)
    for k in range(len(offsets)):
        inside &= ~np.all(dist[tris, k] < -eps, axis=1)
    shown = tris[inside]
    if len(shown) and np.any(iors[material[inside]] > 1.0):
        return None
    visible = np.unique(shown.reshape(-1)).astype(np.int32)
    if len(shown):
        p = points.position[shown].astype(np.float64)
        edge = max(float(np.linalg.norm(p[:, a] - p[:, b], axis=1).max()) for a, b in ((0, 1), (1, 2), (2, 0)))
    else:
        edge = 0.0
    subedit = scatters[points.material]
    needed = np.flatnonzero(subedit & np.all(dist >= -(reach + edge + eps), axis=1)).astype(np.int32)
    if len(needed) == int(subedit.sum()):
        return None
    return visible, needed


@dataclass
class _Culled:
    """One camera's culling on the device: the camera's key, the point counts, the irradiance pass's
    surface and looks (culled points of kind :data:`CULLED`), the scatter pass: B at the visible points,
    gathered from the needed ones."""

    key: tuple
    visible: int
    needed: int
    digest: str = ""  # of the needed points' indices: irradiance computed for one set serves only that set
    surface: kernels.Surface | None = None
    looks: kernels.Looks | None = None
    scatter_pass: ScatterPass | None = None  # over the needed points


def _camera_key(camera) -> tuple:
    """What culling depends on: the view matrix, window, projection and clipping range."""
    fr = camera.frustum
    win = fr.GetWindow()
    view = np.array(fr.ComputeViewInverse(), dtype=np.float64).tobytes()
    return (view, tuple(win.GetMin()), tuple(win.GetMax()), str(fr.GetProjectionType()),
            tuple(camera.clipping_range))


def _copy_struct(record, cls):
    """A new ``cls`` record holding the same fields as ``record`` (device arrays shared)."""
    out = cls()
    for name in cls.vars:
        setattr(out, name, getattr(record, name))
    return out


class DeviceScene:
    """Shading points, their materials' profiles and the acceleration structures, resident on one
    device, so a frame's passes launch kernels without host round trips (an interactive preview
    re-runs them for every light, camera or edit change on unchanged geometry).

    ``materials[k]`` is the material of ``points.material_paths[k]``: a :class:`SubEditMaterial`,
    or a :class:`~subedit.usd.preview.PreviewSurface` (textures loaded) for an ordinary surface
    (``materials`` None: all index-matched SubEdit, no profiles). With ``profiles`` off only the
    materials' ``ior`` is uploaded, for the irradiance and camera passes alone. ``cutoff`` scales
    every point's gather radius (1 gathers the whole profile, which is zero beyond its range).
    ``points.color`` (when set) is the points' ``displayColor``, else mid grey. ``sequence`` says that
    more frames will scatter on this scene: its first scatter stores the pair table (render.scatter).
    """

    def __init__(self, points: ShadingPoints, materials: list | None, meters_per_unit: float,
                 device: str = "cpu", cutoff: float = 1.0, profiles: bool = True, sequence: bool = False):
        self.points = points
        self.sequence = sequence  # more frames follow: scatter passes store their pair table at once
        self.dev = resolve_device(device)
        self.mm_per_unit = float(meters_per_unit) * 1000.0
        self.mesh = points.mesh(device)
        self.scatter_pass: ScatterPass | None = None
        self.cutoff = float(cutoff)
        self.emitters: Emitters | None = None  # the last irradiance pass's: ordinary surfaces are lit by them
        self.culled: _Culled | None = None  # the camera culling in force (cull)
        self._materials = materials
        self._dome: tuple | None = None  # the last camera pass's environment and its device record
        self._runs: dict = {}  # each light's irradiance, by its key (irradiance)
        self._runs_state: object = None  # the culling they were computed under
        self._hits: tuple | None = None  # the last camera pass's key and its kernels.CameraHits (camera)
        if materials is not None and len(materials) < len(points.material_paths):
            raise InputError(f"{len(points.material_paths)} materials are bound but {len(materials)} were given")
        entries = list(materials) if materials is not None else [None] * max(1, len(points.material_paths))
        self.scatters = np.array([is_subedit(m) for m in entries], bool)
        self.subedit_points = np.flatnonzero(self.scatters[points.material]).astype(np.int32)
        with wp.ScopedDevice(self.dev):
            self.surface = self._surface(materials)
            self.looks = _looks(points, materials, getattr(points, "color", None))
            if materials is not None and profiles and len(self.subedit_points):
                self.profiles = self._profiles(materials)
                self._gather(float(cutoff))

    def set_materials(self, materials: list) -> None:
        """Replace the points' materials (same order and kinds as ``points.material_paths``: SubEdit
        materials stay SubEdit), keeping the points, the BVH and the device: profiles, gather radii
        and the hash grid are rebuilt, the ``ior`` updated. Irradiance depends on the materials only
        through ``ior``, so it can be reused while that is unchanged."""
        kinds = np.array([is_subedit(m) for m in materials], bool)
        if kinds.shape != self.scatters.shape or np.any(kinds != self.scatters):
            raise InputError("set_materials: the new materials must keep each bound path's kind (SubEdit or not)")
        self._materials, self.culled = materials, None  # ranges and ior may change what a camera needs
        self._runs = {}  # the irradiance depends on ior
        iors = _iors(self.points, materials)
        if not np.array_equal(iors, self.surface.ior.numpy()):
            self._hits = None  # the mirror rays' Fresnel factor, which decides whether they are traced
        with wp.ScopedDevice(self.dev):
            self.surface.ior = wp.array(iors, dtype=wp.float32)
            if len(self.subedit_points):
                self.profiles = self._profiles(materials)
                self._gather(self.cutoff)

    def _surface(self, materials: list | None) -> kernels.Surface:
        points = self.points
        s = kernels.Surface()
        s.mesh, s.position, s.indices = self.mesh.id, self.mesh.points, self.mesh.indices
        s.normal = wp.array(points.normal, dtype=wp.vec3)
        s.area = wp.array(points.area, dtype=wp.float32)
        s.material = wp.array(points.material, dtype=wp.int32)
        s.ior = wp.array(_iors(points, materials), dtype=wp.float32)
        s.eps = float(SHADOW_EPS * max(points.size, 1e-12))
        return s

    def _profiles(self, materials: list) -> kernels.Profiles:
        """Flat texture arrays of all materials, each point's nearest texel and profile constants
        (an ordinary surface stands in as one black texel: its points are never gathered)."""
        points = self.points
        stand_in = SubEditMaterial(albedo=np.zeros((1, 1, 3)), range=np.ones((1, 1, 3)),
                                   shape=np.ones((1, 1, 3, 2)), max_radius=1.0, pixel_pitch=1.0)
        subedit = [m for m in materials if isinstance(m, SubEditMaterial)]
        materials = [m if isinstance(m, SubEditMaterial) else stand_in for m in materials]
        albedo = np.concatenate([m.albedo.reshape(-1, 3) for m in materials]).astype(np.float32)
        rng = np.concatenate([m.range.reshape(-1, 3) for m in materials]).astype(np.float32)
        if not np.all(rng > 0):
            raise InputError("every texel's range must be positive")
        log_shape = np.concatenate([np.log(np.maximum(m.shape.astype(np.float64), 1e-30)).reshape(-1)
                                    for m in materials]).astype(np.float32)
        w = np.array([m.width for m in materials], np.int32)
        h = np.array([m.height for m in materials], np.int32)
        n = np.array([m.shape_segments for m in materials], np.int32)  # each shape's own knots
        tex_off = np.concatenate([[0], np.cumsum(w * h)[:-1]]).astype(np.int32)
        shape_off = np.concatenate([[0], np.cumsum(w * h * 3 * (n + 1))[:-1]]).astype(np.int32)
        count = len(points)
        prof = kernels.Profiles()
        prof.log_shape = wp.array(log_shape, dtype=wp.float32)
        prof.segments = wp.zeros(count, dtype=wp.int32)
        prof.base = wp.zeros(count, dtype=wp.int32)
        prof.log_norm = wp.zeros(count, dtype=wp.vec3)
        prof.inv_alpha = wp.zeros(count, dtype=wp.vec3)
        texel = wp.zeros(count, dtype=wp.int32)
        wp.launch(kernels.lookup_texels, dim=count,
                  inputs=[wp.array(points.st, dtype=wp.vec2), self.surface.material, _ints(w), _ints(h), _ints(tex_off),
                          _ints(shape_off), _ints(n)],
                  outputs=[texel, prof])
        scale = np.array([m.scale for m in materials], np.float32)
        wp.launch(kernels.point_constants, dim=count,
                  inputs=[texel, self.surface.material, wp.array(scale, dtype=wp.float32), _vec3(albedo), _vec3(rng)],
                  outputs=[prof])
        self.max_range_mm = max(float(m.range.max()) * m.scale for m in subedit)
        return prof

    def _gather(self, cutoff: float) -> None:
        """The scatter pass's records, gather radii, self terms and hash grid (render.scatter)."""
        self.scatter_pass = ScatterPass(self.surface, self.profiles, self.subedit_points, self.points.position,
                                        cutoff, self.max_range_mm, self.mm_per_unit, self.dev, sequence=self.sequence)

    def cull(self, camera) -> dict[str, int]:
        """Restrict the irradiance and scattering passes to what ``camera`` needs (:func:`camera_culling`;
        None: everything), kept while the camera and the materials are unchanged. Returns the points
        each pass computes: ``{"points", "irradiance", "scatter"}`` (all SubEdit points when nothing is culled)."""
        total = len(self.subedit_points)
        full = {"points": total, "irradiance": total, "scatter": total}
        if camera is None or self.scatter_pass is None:
            self.culled = None
            return full
        key = _camera_key(camera)
        if self.culled is not None and self.culled.key == key:
            return {"points": total, "irradiance": self.culled.needed, "scatter": self.culled.visible}
        reach = self.cutoff * self.max_range_mm / self.mm_per_unit
        iors = _iors(self.points, self._materials)
        found = camera_culling(self.points, self.scatters, iors, camera, reach)
        if found is None:
            self.culled = _Culled(key, total, total)
            return full
        visible, needed = found
        culled = _Culled(key, len(visible), len(needed),
                         hashlib.blake2b(np.ascontiguousarray(needed, np.int64).tobytes(), digest_size=16).hexdigest())
        with wp.ScopedDevice(self.dev):
            material = np.full(len(self.points), len(self.scatters), np.int32)
            material[needed] = self.points.material[needed]
            culled.surface = _copy_struct(self.surface, kernels.Surface)
            culled.surface.material = _ints(material)
            culled.surface.ior = wp.array(np.append(iors, np.float32(1.0)), dtype=wp.float32)
            culled.looks = _copy_struct(self.looks, kernels.Looks)
            culled.looks.kind = _ints(np.append(self.looks.kind.numpy(), CULLED))
            culled.scatter_pass = ScatterPass(self.surface, self.profiles, needed, self.points.position, self.cutoff,
                                              self.max_range_mm, self.mm_per_unit, self.dev, sequence=self.sequence,
                                              queries=visible)
        self.culled = culled
        return {"points": total, "irradiance": culled.needed, "scatter": culled.visible}

    def irradiance(self, lights, chunks: int | None = None, runs: list[tuple[Hashable, int]] | None = None
                   ) -> wp.array:
        """E_j (N vec3) from :class:`~subedit.render.lights.Emitters` or scene lights (module notes, step 2).

        ``runs``: the emitters as consecutive runs, ``(key, count)`` per light in order
        (:class:`subedit.render.shot.LightCache`); a run's irradiance is kept under its key while this
        scene's culling and ``ior`` are the same, so a light unchanged since the last pass traces no ray,
        and E_j is the runs' irradiance added in order (the same sum whether kept or traced: a frame
        does not depend on the frames before it). ``chunks``: each run's emitters in about this many
        chunks, summed in order (None: :func:`irradiance_chunks`)."""
        em = lights if isinstance(lights, Emitters) else emitters(lights)
        self.emitters = em
        state = self.culled.key if self.culled else None
        if state != self._runs_state:
            self._runs, self._runs_state = {}, state
        with wp.ScopedDevice(self.dev):
            self._emitter_arrays = _emitter_arrays(em)
            if runs is None:
                return self._run_irradiance(0, len(em.kind), chunks)
            kept, parts, begin = {}, [], 0
            for key, count in runs:
                part = self._runs.get(key)
                if part is None:
                    part = self._run_irradiance(begin, begin + count, chunks)
                kept[key] = part
                parts.append(part)
                begin += count
            if begin != len(em.kind):
                raise ValueError(f"irradiance runs cover {begin} emitters of {len(em.kind)}")
            self._runs = kept  # the lights of this pass: a light gone is forgotten
            out = wp.clone(parts[0]) if parts else wp.zeros(len(self.points), dtype=wp.vec3)
            for part in parts[1:]:
                tiling.launch(kernels.accumulate_kernel, len(self.points), inputs=[part], outputs=[out])
        return out

    def _run_irradiance(self, begin: int, end: int, chunks: int | None) -> wp.array:
        """The irradiance of emitters ``begin`` to ``end`` of the last uploaded ones, at every point."""
        count = len(self.points)
        if chunks is None:
            chunks = irradiance_chunks(count, end - begin, self.dev)
        per_chunk, chunks = chunk_size(end - begin, chunks)
        partial = wp.empty((chunks, count), dtype=wp.vec3)
        surface, looks = ((self.culled.surface, self.culled.looks) if self.culled and self.culled.surface
                          else (self.surface, self.looks))
        tiling.launch(kernels.irradiance_kernel, chunks * count,
                      inputs=[surface, looks, self._emitter_arrays, self.far, begin, end, per_chunk],
                      outputs=[partial])
        if chunks == 1:
            return partial.reshape(count)  # E_j itself: the one chunk is every emitter of the run
        out = wp.empty(count, dtype=wp.vec3)
        tiling.launch(kernels.sum_chunks_kernel, count, inputs=[partial], outputs=[out])
        return out

    @property
    def far(self) -> float:
        """The length of rays towards directions (a thousand scene diagonals)."""
        return 1.0e3 * max(self.points.size, 1e-12)

    def scatter(self, e) -> tuple[wp.array, wp.array]:
        """B (N vec3) from the irradiance ``e`` (a device array or (N, 3) numpy) and each point's pair
        count; zero at ordinary surfaces' points (and everywhere when no SubEdit material is bound)."""
        if self.scatter_pass is None and len(self.subedit_points):
            raise InputError("scatter needs the points' materials")
        with wp.ScopedDevice(self.dev):
            e = e if isinstance(e, wp.array) else _vec3(e)
            out = wp.zeros(len(self.points), dtype=wp.vec3)
            pairs = wp.zeros(len(self.points), dtype=wp.int32)
            culled = self.culled.scatter_pass if self.culled else None
            if culled is not None:
                culled.run(e, out, pairs)
            elif len(self.subedit_points):
                self.scatter_pass.run(e, out, pairs)
        return out, pairs

    def _dome_map(self, env: Environment | None, background: bool) -> kernels.DomeMap:
        """:func:`_dome_map`, uploaded once while the environment is the same object (a static dome)."""
        if self._dome is None or self._dome[0] is not env or self._dome[1] != background:
            self._dome = (env, background, _dome_map(env, background))
        return self._dome[2]

    def camera_hits(self, camera, width: int, height: int) -> tuple[kernels.CameraView, kernels.CameraHits]:
        """The pixel rays of ``camera`` and their hits (:func:`kernels.camera_trace_kernel`), traced once
        and kept while the camera, the image size and this scene's ``ior`` are the same (the mesh and its
        cut-outs are this scene's own), so a frame whose camera holds still traces no camera ray. A
        moving camera traces into the last hits' arrays."""
        key = (_camera_key(camera), int(width), int(height))
        view = _camera_view(camera, width, height)
        last = self._hits
        if last is not None and last[0] == key:
            return view, last[1]
        count = width * height
        self._hits = None
        if last is not None and last[1].face.shape[0] == count:
            hits = last[1]
        else:
            del last  # its memory is free before the new arrays are allocated
            hits = kernels.CameraHits()
            with wp.ScopedDevice(self.dev):
                hits.face, hits.mirror_face = wp.empty(count, dtype=wp.int32), wp.empty(count, dtype=wp.int32)
                hits.hit, hits.normal = wp.empty(count, dtype=wp.vec3), wp.empty(count, dtype=wp.vec3)
                hits.mirror_hit, hits.mirror_normal = wp.empty(count, dtype=wp.vec3), wp.empty(count, dtype=wp.vec3)
        with wp.ScopedDevice(self.dev):
            tiling.launch(kernels.camera_trace_kernel, count, inputs=[self.surface, self.looks, self.far, view],
                          outputs=[hits])
        self._hits = (key, hits)
        return view, hits

    def camera(self, b, camera, width: int, height: int, targets: SpecularTargets | None = None,
               env: Environment | None = None, background: bool = True, lights=None) -> tuple[wp.array, wp.array]:
        """Radiance (H*W vec3, row-major from the top-left pixel) and alpha of ``camera`` (a
        :class:`subedit.usd.scene.Camera`) from the points' ``b`` (module notes, step 4): the
        :meth:`camera_hits` shaded. Ordinary surfaces are lit by ``lights`` (emitters or scene lights),
        else the last irradiance pass's."""
        targets = targets if targets is not None else specular_targets([])
        count = width * height
        with wp.ScopedDevice(self.dev):
            if lights is not None:
                em = _emitter_arrays(lights if isinstance(lights, Emitters) else emitters(lights))
            elif self.emitters is not None:
                em = self._emitter_arrays
            else:
                em = _emitter_arrays(emitters([]))
            b = b if isinstance(b, wp.array) else _vec3(b)
            view, hits = self.camera_hits(camera, width, height)
            out = wp.empty(count, dtype=wp.vec3)  # the kernel writes every pixel
            alpha = wp.empty(count, dtype=wp.float32)
            tiling.launch(kernels.camera_shade_kernel, count,
                          inputs=[self.surface, self.looks, b, em, self.far, view, _target_arrays(targets),
                                  self._dome_map(env, background), hits],
                          outputs=[out, alpha])
        return out, alpha


def irradiance_chunks(points: int, emitters: int, device) -> int:
    """How many chunks the irradiance pass splits the emitters into. On the CPU one (the tiles over
    points fill the cores); on CUDA as many as bring the threads, points x chunks, to one full wave
    of the GPU (:data:`IRRADIANCE_THREADS_PER_SM` per multiprocessor), each of at least
    :data:`MIN_CHUNK_EMITTERS`: a few tens of thousands of points, one thread each, leave most of an
    H100 idle while each thread traces a shadow ray per emitter."""
    dev = wp.get_device(device)
    if not dev.is_cuda or points == 0:
        return 1
    wanted = -(-dev.sm_count * IRRADIANCE_THREADS_PER_SM // points)
    return max(1, min(wanted, emitters // MIN_CHUNK_EMITTERS))


def chunk_size(emitters: int, chunks: int) -> tuple[int, int]:
    """``(per_chunk, chunks)`` for about ``chunks`` chunks of consecutive emitters: every chunk full but
    the last, and none empty (the count rounded down where rounding the size up leaves one empty)."""
    per_chunk = max(1, -(-emitters // max(1, chunks)))
    return per_chunk, max(1, -(-emitters // per_chunk))


def irradiance(points: ShadingPoints, lights, device: str = "cpu",
               materials: list[SubEditMaterial] | None = None) -> np.ndarray:
    """Irradiance ``E_j`` (N, 3) of every shading point (module notes, step 2). ``lights`` are
    :class:`subedit.render.lights.Emitters` or :class:`subedit.usd.scene.Light` (turned into emitters
    with the default sample counts). The Fresnel factor uses each point's material ``ior``
    (index-matched when ``materials`` is None)."""
    return DeviceScene(points, materials, 1.0, device, profiles=False).irradiance(lights).numpy()


def scatter(points: ShadingPoints, e: np.ndarray, materials: list[SubEditMaterial], device: str = "cpu",
            meters_per_unit: float = 0.01, cutoff: float = 1.0) -> np.ndarray:
    """Exitant radiance ``B`` (N, 3) at normal exitance (module notes, step 3) from the irradiance
    ``e`` (N, 3); ``materials[k]`` is the material of ``points.material_paths[k]``. ``cutoff`` as in
    :class:`DeviceScene`."""
    return DeviceScene(points, materials, meters_per_unit, device, cutoff).scatter(e)[0].numpy()


def camera_pass(points: ShadingPoints, b: np.ndarray, camera, width: int, height: int,
                materials: list | None = None, targets: SpecularTargets | None = None,
                env: Environment | None = None, background: bool = True, device: str = "cpu",
                lights=None) -> Image:
    """The image of ``camera`` at ``width x height`` from the shading points' radiance ``b`` (N, 3)
    (module notes, step 4); ``targets`` and ``env`` are what mirror rays (``ior > 1``) and missed
    rays see; ``materials`` give the ``ior`` and the ordinary surfaces, which ``lights`` (emitters
    or scene lights) light."""
    ds = DeviceScene(points, materials, 1.0, device, profiles=False)
    rgb, alpha = ds.camera(b, camera, width, height, targets, env, background, lights)
    return Image.from_device(rgb, alpha, width, height)
