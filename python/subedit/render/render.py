"""The renderer's two passes (DESIGN.md section 5; Jensen and Buhler 2002) in Warp kernels.

1. :func:`shading_points`: every mesh vertex is a shading point with its world position,
   normal, ``st``, area ``A_j`` (one third of the adjacent triangles' areas, so the areas sum
   to the surface area) and material index; all triangles go into one ``wp.Mesh``.
2. :func:`irradiance`: ``E_j`` from every light's emitters (:mod:`subedit.lights`: directional
   ``E = emission max(0, n . l)``, point ``E = I max(0, n . l) / d^2``, area
   ``dE = L dA max(0, n . l) max(0, n_l . -l) / d^2``), each zero when a shadow ray from
   ``x_j + eps n_j`` towards it hits the mesh, times the Fresnel transmittance into the
   material normalised at normal incidence, ``Ft(theta_i) / Ft(0)`` with ``Ft = 1 - Fr``
   (unpolarised Fresnel reflectance from air into ``ior``; 1 when ``ior = 1``).
3. :func:`scatter`: the exitant radiance

       B(x_o) = 1/pi sum_j Rd(x_j, x_o) E_j A_j,   Rd(x_j, x_o) = sqrt(P_j(r) P_o(r))   (paper eq. 3-4)

   over the neighbours ``j`` within range (a ``wp.HashGrid``), the point itself included.
   **Quadrature**: each shading point stands for a disc of its area ``A`` (radius
   ``rho = sqrt(A / pi)``). Sampling peaked profiles (dipole-like, most energy within a fraction
   of a millimetre) at the vertices alone overestimates ``B`` several times over at edges of half
   the range, so the point's own term is its disc's exact energy ``E_o C G(rho / alpha)``
   (``G(u) = 2 pi int_0^u S v dv`` in closed form per log-linear segment), neighbours nearer than
   :data:`NEAR_DISCS` disc radii are averaged over their disc with the seven-point degree-5 disc
   rule (radius of the pair's mean area, so ``Rd A_o A_j`` stays symmetric), farther ones sampled
   at their centre. On a flat lattice with edges of half the smallest range this integrates the
   demo wax's profiles to within 3 % (1 % at a quarter; :func:`lattice_error`), where sampling
   every point at its centre makes the sum 2.4 to 3.8 times too large; profiles fitted to
   simulated captures, whose first segment holds the capture pixel's spike, reach 4-9 %.
   ``P(r) = C / alpha^2 S(r / alpha)`` (paper eq. 10), ``S`` interpolated in the
   log domain between its ``n + 1`` knots and zero beyond ``alpha``, exactly as
   :func:`subedit.profile.eval_params_profile`. Each point's ``(C, alpha, S)`` is the
   **nearest texel** of its material at its ``st`` (texel ``(x, y)`` covers
   ``[x / W, (x + 1) / W) x (1 - (y + 1) / H, 1 - y / H]``, ``st`` clamped to the texture, no
   wrap, no filtering). Distances: ``r_mm = r_scene * meters_per_unit * 1000`` real
   millimetres; a material's ``scale`` multiplies its scattering distances, so its profile at
   real distance ``r_mm`` is ``P(r_mm / scale) / scale^2`` (albedo kept). Areas are converted to
   mm^2 the same way, so ``Rd A`` is dimensionless and ``B`` has the units of ``E`` per sr.
   The outgoing Fresnel factor is normalised the same way as the incoming one and is 1 for a
   view along the normal: the camera pass multiplies ``B`` by ``Ft(theta_o) / Ft(0)``.
4. :func:`camera_pass`: one ray per pixel centre (the camera's frustum, clipped to its clipping
   range) against the ``wp.Mesh``; at a hit, ``B`` interpolated with the hit's barycentrics and
   the pixel is ``Ft(theta_o) / Ft(0) B + Fr(theta_o) L(reflected ray)`` (``theta_o`` against the
   interpolated normal; ``Fr = 0`` when ``ior = 1``), where the mirror ray sees the dome, sun
   discs, spheres and rectangles (:class:`subedit.lights.SpecularTargets`) unless the mesh
   blocks it. Pixels without a hit show the dome (or black).

The same kernels run on ``cpu`` and ``cuda``. :func:`tessellation_warnings` says when the
vertices are too sparse for the scattering range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..kernels.device import resolve_device, wp
from ..kernels.optics import fresnel_outside, fresnel_ratio
from ..model import profile
from ..model.material import EDGE_FRACTION, SubEditMaterial
from .lights import Emitters, Environment, SpecularTargets, emitters, specular_targets

#: Shadow-ray origin offset along the normal, relative to the scene's bounding-box diagonal.
SHADOW_EPS = 1.0e-4


#: Largest tolerated relative error of the scattering sum on a flat lattice (tessellation_warnings): above
#: the quadrature's 3 % at EDGE_FRACTION edges for smooth profiles (module notes), below the fits' 2-9 %.
LATTICE_TOLERANCE = 0.05

#: Hash-grid cells per axis.
GRID_DIM = 128

#: Neighbours nearer than this many disc radii (rho = sqrt(A / pi)) are integrated over their disc
#: (seven-point rule), farther ones sampled at their centre (scatter_kernel; lattice_error).
NEAR_DISCS = 4.0

#: ln 0 for the profile kernels: exp(0.5 LOG_ZERO + anything finite) underflows to 0.
LOG_ZERO = -1.0e30


# --------------------------------------------------------------------------- shading points
@dataclass
class ShadingPoints:
    """Shading points of all meshes, concatenated (numpy, float32 unless noted).

    ``position``/``normal`` (N, 3) world space, scene units; ``st`` (N, 2) (zeros where a mesh
    has none); ``area`` (N,) scene units^2; ``material`` (N,) int32 index into
    ``material_paths`` (the bound material prim paths, ``None`` for unbound meshes);
    ``triangles`` (T, 3) int32 into the points; ``size`` the bounding-box diagonal;
    ``mean_edge`` the mean triangle edge length (scene units).
    """

    position: np.ndarray
    normal: np.ndarray
    st: np.ndarray
    area: np.ndarray
    material: np.ndarray
    material_paths: list
    triangles: np.ndarray
    size: float
    mean_edge: float
    _meshes: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.position)

    def mesh(self, device: str = "cpu") -> wp.Mesh:
        """The ``wp.Mesh`` of all triangles on ``device`` (built once per device)."""
        dev = resolve_device(device)
        key = str(dev)
        if key not in self._meshes:
            pts = wp.array(self.position, dtype=wp.vec3, device=dev)
            idx = wp.array(self.triangles.reshape(-1), dtype=wp.int32, device=dev)
            self._meshes[key] = wp.Mesh(points=pts, indices=idx)
        return self._meshes[key]


def _vertex_areas(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    p = points.astype(np.float64)
    a = 0.5 * np.linalg.norm(np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]]), axis=1)
    out = np.zeros(len(p))
    for c in range(3):
        np.add.at(out, tris[:, c], a / 3.0)
    return out


def shading_points(scene, device: str = "cpu") -> ShadingPoints:
    """Per-vertex shading points of ``scene.meshes`` (see :class:`ShadingPoints`), with the
    ``wp.Mesh`` for visibility built on ``device``."""
    paths: list = []
    pos, nrm, st, area, mat, tris, edges = [], [], [], [], [], [], []
    offset = 0
    for m in scene.meshes:
        if m.material not in paths:
            paths.append(m.material)
        v = len(m.points)
        pos.append(m.points)
        nrm.append(m.normals)
        st.append(m.st if m.st is not None else np.zeros((v, 2), np.float32))
        area.append(_vertex_areas(m.points, m.triangles))
        mat.append(np.full(v, paths.index(m.material), np.int32))
        tris.append(m.triangles + offset)
        p = m.points.astype(np.float64)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            edges.append(np.linalg.norm(p[m.triangles[:, a]] - p[m.triangles[:, b]], axis=1))
        offset += v
    position = np.ascontiguousarray(np.concatenate(pos), np.float32)
    size = float(np.linalg.norm(position.max(axis=0) - position.min(axis=0)))
    points = ShadingPoints(
        position=position, normal=np.ascontiguousarray(np.concatenate(nrm), np.float32),
        st=np.ascontiguousarray(np.concatenate(st), np.float32),
        area=np.concatenate(area).astype(np.float32), material=np.concatenate(mat),
        material_paths=paths, triangles=np.ascontiguousarray(np.concatenate(tris), np.int32),
        size=size, mean_edge=float(np.concatenate(edges).mean()))
    points.mesh(device)
    return points


# --------------------------------------------------------------------------- kernels


@wp.kernel
def irradiance_kernel(mesh: wp.uint64, position: wp.array(dtype=wp.vec3), normal: wp.array(dtype=wp.vec3),
                      material: wp.array(dtype=wp.int32), ior: wp.array(dtype=float),
                      kind: wp.array(dtype=wp.int32), where: wp.array(dtype=wp.vec3),
                      light_normal: wp.array(dtype=wp.vec3), emission: wp.array(dtype=wp.vec3),
                      eps: float, far: float, out: wp.array(dtype=wp.vec3)):
    """E_j = sum_emitters V emission max(0, n . l) Ft(theta) / Ft(0), times 1 / d^2 for a point and
    max(0, n_l . -l) / d^2 for an area emitter (DESIGN.md section 5 step 2; lights.py); V = 0 when
    the shadow ray from x_j + eps n hits the mesh."""
    i = wp.tid()
    p = position[i]
    n = normal[i]
    origin = p + eps * n
    eta = ior[material[i]]
    e = wp.vec3(0.0)
    for k in range(kind.shape[0]):
        to_light = -where[k]
        falloff = float(1.0)
        max_t = far
        if kind[k] != 0:
            d = where[k] - p
            dist = wp.length(d)
            if dist <= 0.0:
                continue
            to_light = d / dist
            falloff = 1.0 / (dist * dist)
            if kind[k] == 2:
                falloff = falloff * wp.max(0.0, -wp.dot(light_normal[k], to_light))
            max_t = wp.length(where[k] - origin)
        cos = wp.dot(n, to_light)
        if cos <= 0.0 or falloff <= 0.0:
            continue
        hit = wp.mesh_query_ray(mesh, origin, to_light, max_t)
        if hit.result:
            continue
        e = e + emission[k] * (cos * falloff * fresnel_ratio(cos, eta))
    out[i] = e


@wp.kernel
def lookup_texels(st: wp.array(dtype=wp.vec2), material: wp.array(dtype=wp.int32),
                  tex_width: wp.array(dtype=wp.int32), tex_height: wp.array(dtype=wp.int32),
                  tex_offset: wp.array(dtype=wp.int32), shape_offset: wp.array(dtype=wp.int32),
                  segments: wp.array(dtype=wp.int32),
                  texel: wp.array(dtype=wp.int32), shape_base: wp.array(dtype=wp.int32)):
    """Nearest texel of st: x = floor(s W), y = floor((1 - t) H), clamped (texel centre at
    st = ((x + 0.5) / W, 1 - (y + 0.5) / H)); its flat index and the start of its log shapes."""
    i = wp.tid()
    m = material[i]
    w = tex_width[m]
    h = tex_height[m]
    x = wp.clamp(int(wp.floor(st[i][0] * float(w))), 0, w - 1)
    y = wp.clamp(int(wp.floor((1.0 - st[i][1]) * float(h))), 0, h - 1)
    local = y * w + x
    texel[i] = tex_offset[m] + local
    shape_base[i] = shape_offset[m] + local * 3 * (segments[m] + 1)


@wp.func
def log_profile_value(log_norm: float, inv_alpha: float, log_shape: wp.array(dtype=float), base: int, n: int,
                      r: float) -> float:
    """ln P(r) = ln(C / alpha^2) + ln S(r / alpha), ln S linear between the knots u_k = k / n and
    P = 0 (LOG_ZERO) beyond alpha (paper eq. 10; profile.eval_params_profile)."""
    u = r * inv_alpha
    if u > 1.0:
        return LOG_ZERO
    t = u * float(n)
    k = wp.min(int(t), n - 1)
    w = t - float(k)
    return log_norm + (1.0 - w) * log_shape[base + k] + w * log_shape[base + k + 1]


@wp.func
def log_profile_rgb(log_norm: wp.array(dtype=wp.vec3), inv_alpha: wp.array(dtype=wp.vec3),
                    log_shape: wp.array(dtype=float), i: int, base: int, n: int, r_mm: float) -> wp.vec3:
    """The three channels' ln P of point ``i`` at real distance ``r_mm``; ``log_norm`` and
    ``inv_alpha`` already hold the material's scale (ln(C / (scale alpha)^2), 1 / (scale alpha))."""
    a = inv_alpha[i]
    c = log_norm[i]
    return wp.vec3(log_profile_value(c[0], a[0], log_shape, base, n, r_mm),
                   log_profile_value(c[1], a[1], log_shape, base + (n + 1), n, r_mm),
                   log_profile_value(c[2], a[2], log_shape, base + 2 * (n + 1), n, r_mm))


@wp.func
def expm1_over_x(x: float) -> float:
    """(e^x - 1) / x, stable at x -> 0 (profile._expm1_over_x)."""
    if wp.abs(x) < 1.0e-4:
        return 1.0 + x / 2.0 + x * x / 6.0
    return (wp.exp(x) - 1.0) / x


@wp.func
def moment1_factor(x: float) -> float:
    """int_0^1 e^(x t) t dt = (e^x (x - 1) + 1) / x^2, stable at x -> 0 (profile._moment1_factor)."""
    if wp.abs(x) < 1.0e-3:
        return 0.5 + x / 3.0 + x * x / 8.0 + x * x * x / 30.0
    return (wp.exp(x) * (x - 1.0) + 1.0) / (x * x)


@wp.func
def disc_energy(log_shape: wp.array(dtype=float), base: int, n: int, u: float) -> float:
    """G(u) = 2 pi int_0^u S(v) v dv: the fraction of a profile's energy within u ranges of the entry
    point (1 at u >= 1 for a normalised shape), in closed form per log-linear segment
    (profile.segment_moments: e^a L (v0 E1(s) + L E2(s)) over a segment of length L from v0)."""
    h = 1.0 / float(n)
    total = float(0.0)
    for k in range(n):
        v0 = float(k) * h
        if v0 >= u:
            break
        a = log_shape[base + k]
        s = log_shape[base + k + 1] - a
        length = wp.min(h, u - v0)
        s = s * length / h  # the log-linear piece over the part of the segment inside u
        total = total + wp.exp(a) * length * (v0 * expm1_over_x(s) + length * moment1_factor(s))
    return 2.0 * wp.pi * total


@wp.kernel
def self_energy_kernel(area: wp.array(dtype=float), shape_base: wp.array(dtype=wp.int32),
                       material: wp.array(dtype=wp.int32), segments: wp.array(dtype=wp.int32),
                       log_norm: wp.array(dtype=wp.vec3), inv_alpha: wp.array(dtype=wp.vec3),
                       log_shape: wp.array(dtype=float), mm_per_unit: float, out: wp.array(dtype=wp.vec3)):
    """int_disc P dA = C G(rho / a) over the point's own disc of area A (radius rho = sqrt(A / pi), mm):
    the energy a point's own irradiance scatters out within its area (the scattering sum's self term,
    exact where a lattice sample P(0) A would not be: peaked profiles concentrate energy near r = 0)."""
    i = wp.tid()
    n = segments[material[i]]
    rho = wp.sqrt(area[i] / wp.pi) * mm_per_unit
    a = inv_alpha[i]
    c = log_norm[i]
    base = shape_base[i]
    e = wp.vec3(0.0)
    for ch in range(3):
        albedo = wp.exp(c[ch]) / (a[ch] * a[ch])  # C = e^(ln(C / a^2)) a^2
        e[ch] = albedo * disc_energy(log_shape, base + ch * (n + 1), n, wp.min(rho * a[ch], 1.0))
    out[i] = e


@wp.kernel
def point_constants(texel: wp.array(dtype=wp.int32), material: wp.array(dtype=wp.int32),
                    scale: wp.array(dtype=float), albedo: wp.array(dtype=wp.vec3), rng: wp.array(dtype=wp.vec3),
                    log_norm: wp.array(dtype=wp.vec3), inv_alpha: wp.array(dtype=wp.vec3)):
    """Per point, from its nearest texel: ln(C / a^2) and 1 / a with a = scale alpha, since
    P(r / scale) / scale^2 = C / a^2 S(r / a) (a material's scale stretches its distances)."""
    i = wp.tid()
    c = albedo[texel[i]]
    a = rng[texel[i]] * scale[material[i]]
    tiny = 1.0e-30  # a black texel: ln 0 kept finite
    log_norm[i] = wp.vec3(wp.log(wp.max(c[0], tiny) / (a[0] * a[0])), wp.log(wp.max(c[1], tiny) / (a[1] * a[1])),
                          wp.log(wp.max(c[2], tiny) / (a[2] * a[2])))
    inv_alpha[i] = wp.vec3(1.0 / a[0], 1.0 / a[1], 1.0 / a[2])


@wp.kernel
def profile_kernel(shape_base: wp.array(dtype=wp.int32), material: wp.array(dtype=wp.int32),
                   segments: wp.array(dtype=wp.int32), log_norm: wp.array(dtype=wp.vec3),
                   inv_alpha: wp.array(dtype=wp.vec3), log_shape: wp.array(dtype=float),
                   r_mm: wp.array(dtype=float), out: wp.array(dtype=wp.vec3)):
    """P_i(r_i) of each point's nearest texel (for tests and inspection)."""
    i = wp.tid()
    lp = log_profile_rgb(log_norm, inv_alpha, log_shape, i, shape_base[i], segments[material[i]], r_mm[i])
    out[i] = wp.vec3(wp.exp(lp[0]), wp.exp(lp[1]), wp.exp(lp[2]))


@wp.func
def pair_rd(log_norm: wp.array(dtype=wp.vec3), inv_alpha: wp.array(dtype=wp.vec3), log_shape: wp.array(dtype=float),
            o: int, bo: int, no: int, j: int, bj: int, nj: int, r_mm: float) -> wp.vec3:
    """Rd = sqrt(P_o(r) P_j(r)) = exp((ln P_o + ln P_j) / 2) per channel (paper eq. 4)."""
    lo = log_profile_rgb(log_norm, inv_alpha, log_shape, o, bo, no, r_mm)
    lj = log_profile_rgb(log_norm, inv_alpha, log_shape, j, bj, nj, r_mm)
    return wp.vec3(wp.exp(0.5 * (lo[0] + lj[0])), wp.exp(0.5 * (lo[1] + lj[1])), wp.exp(0.5 * (lo[2] + lj[2])))


@wp.kernel
def scatter_kernel(grid: wp.uint64, position: wp.array(dtype=wp.vec3), e: wp.array(dtype=wp.vec3),
                   area: wp.array(dtype=float), material: wp.array(dtype=wp.int32),
                   shape_base: wp.array(dtype=wp.int32), segments: wp.array(dtype=wp.int32),
                   log_norm: wp.array(dtype=wp.vec3), inv_alpha: wp.array(dtype=wp.vec3),
                   log_shape: wp.array(dtype=float), radius: wp.array(dtype=float),
                   self_energy: wp.array(dtype=wp.vec3), mm_per_unit: float,
                   out: wp.array(dtype=wp.vec3), pairs: wp.array(dtype=wp.int32)):
    """B(x_o) = 1/pi [sum_{j != o} Rd(o, j) E_j A_j + E_o int_disc P_o dA] over j within x_o's range,
    Rd = sqrt(P_j(r) P_o(r)) (paper eq. 3-4; Jensen and Buhler 2002), averaged over j's disc for
    near neighbours (module notes, quadrature); r and A in mm, mm^2."""
    tid = wp.tid()
    o = wp.hash_grid_point_id(grid, tid)
    p = position[o]
    bo = shape_base[o]
    no = segments[material[o]]
    query_r = radius[o]
    area_scale = mm_per_unit * mm_per_unit
    acc = wp.vec3(0.0)
    count = int(0)
    query = wp.hash_grid_query(grid, p, query_r)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j == o:
            acc = acc + wp.cw_mul(self_energy[o], e[o])
            count += 1
            continue
        d = wp.length(position[j] - p)
        if d <= query_r:
            r_mm = d * mm_per_unit
            bj = shape_base[j]
            nj = segments[material[j]]
            rho = wp.sqrt((area[o] + area[j]) / (2.0 * wp.pi)) * mm_per_unit
            rd = pair_rd(log_norm, inv_alpha, log_shape, o, bo, no, j, bj, nj, r_mm)
            if r_mm < NEAR_DISCS * rho:
                # j's disc (of the pair's mean area, so the weight stays symmetric) by the seven-point
                # degree-5 disc rule: its centre (1/4) and six points at rho sqrt(2/3) (1/8 each),
                # whose distances from o are r +- q and sqrt(r^2 + q^2 +- r q) (twice each).
                q = rho * 0.81649658
                across_far = wp.sqrt(r_mm * r_mm + q * q + r_mm * q)
                across_near = wp.sqrt(r_mm * r_mm + q * q - r_mm * q)
                rd = 0.25 * rd + 0.125 * (
                    pair_rd(log_norm, inv_alpha, log_shape, o, bo, no, j, bj, nj, r_mm + q)
                    + pair_rd(log_norm, inv_alpha, log_shape, o, bo, no, j, bj, nj, wp.abs(r_mm - q))) + 0.25 * (
                    pair_rd(log_norm, inv_alpha, log_shape, o, bo, no, j, bj, nj, across_far)
                    + pair_rd(log_norm, inv_alpha, log_shape, o, bo, no, j, bj, nj, across_near))
            acc = acc + wp.cw_mul(rd, e[j]) * (area[j] * area_scale)
            count += 1
    out[o] = acc / wp.pi
    pairs[o] = count


@wp.kernel
def point_radius(inv_alpha: wp.array(dtype=wp.vec3), cutoff: float, mm_per_unit: float,
                 out: wp.array(dtype=float)):
    """Query radius of a point in scene units: ``cutoff`` times its largest channel range (scaled)."""
    i = wp.tid()
    a = inv_alpha[i]
    out[i] = cutoff / (wp.min(a[0], wp.min(a[1], a[2])) * mm_per_unit)


@wp.func
def environment_radiance(env: wp.array2d(dtype=wp.vec3), world_to_dome: wp.mat33, d: wp.vec3) -> wp.vec3:
    """The dome's latlong radiance along world direction d, bilinear, wrapping in longitude
    (OpenEXR latlong convention; lights.latlong_coordinates)."""
    h = env.shape[0]
    w = env.shape[1]
    q = world_to_dome * d
    x = (wp.pi - wp.atan2(q[0], q[2])) / (2.0 * wp.pi) * float(w) - 0.5
    y = (0.5 * wp.pi - wp.asin(wp.clamp(q[1], -1.0, 1.0))) / wp.pi * float(h) - 0.5
    x0 = int(wp.floor(x))
    y0 = int(wp.floor(y))
    fx = x - float(x0)
    fy = y - float(y0)
    xa = ((x0 % w) + w) % w
    xb = (xa + 1) % w
    ya = wp.clamp(y0, 0, h - 1)
    yb = wp.clamp(y0 + 1, 0, h - 1)
    top = (1.0 - fx) * env[ya, xa] + fx * env[ya, xb]
    bottom = (1.0 - fx) * env[yb, xa] + fx * env[yb, xb]
    return (1.0 - fy) * top + fy * bottom


@wp.func
def target_radiance(kind: wp.array(dtype=wp.int32), centre: wp.array(dtype=wp.vec3), u: wp.array(dtype=wp.vec3),
                    v: wp.array(dtype=wp.vec3), param: wp.array(dtype=float), radiance: wp.array(dtype=wp.vec3),
                    o: wp.vec3, d: wp.vec3) -> wp.vec3:
    """Radiance of the lights a ray (o, d) sees (lights.SpecularTargets): a sun disc when d is within its
    half angle, a sphere it intersects, a rectangle it meets from the emitting (-Z) side."""
    out = wp.vec3(0.0)
    for k in range(kind.shape[0]):
        if kind[k] == 0:
            if wp.dot(d, centre[k]) >= param[k]:
                out = out + radiance[k]
        elif kind[k] == 1:
            oc = o - centre[k]
            b = wp.dot(oc, d)
            disc = b * b - (wp.dot(oc, oc) - param[k] * param[k])
            if disc >= 0.0 and -b + wp.sqrt(disc) > 0.0:
                out = out + radiance[k]
        else:
            z = wp.normalize(wp.cross(u[k], v[k]))  # the light's +Z; it emits along -Z
            dz = wp.dot(d, z)
            if dz > 0.0:
                t = wp.dot(centre[k] - o, z) / dz
                if t > 0.0:
                    q = o + t * d - centre[k]
                    a = wp.dot(q, u[k]) / wp.dot(u[k], u[k])
                    c = wp.dot(q, v[k]) / wp.dot(v[k], v[k])
                    if wp.abs(a) <= 1.0 and wp.abs(c) <= 1.0:
                        out = out + radiance[k]
    return out


@wp.kernel
def camera_kernel(mesh: wp.uint64, indices: wp.array(dtype=wp.int32), b: wp.array(dtype=wp.vec3),
                  normal: wp.array(dtype=wp.vec3), material: wp.array(dtype=wp.int32), ior: wp.array(dtype=float),
                  eye: wp.vec3, right: wp.vec3, up: wp.vec3, back: wp.vec3, lo: wp.vec2, hi: wp.vec2,
                  orthographic: int, width: int, height: int, near: float, far: float, eps: float,
                  env: wp.array2d(dtype=wp.vec3), world_to_dome: wp.mat33, has_env: int, background: int,
                  kind: wp.array(dtype=wp.int32), centre: wp.array(dtype=wp.vec3), u: wp.array(dtype=wp.vec3),
                  v: wp.array(dtype=wp.vec3), param: wp.array(dtype=float), radiance: wp.array(dtype=wp.vec3),
                  out: wp.array(dtype=wp.vec3), alpha: wp.array(dtype=float)):
    """Pixel = Ft(theta_o)/Ft(0) B(hit) + Fr(theta_o) L(reflected) (module notes, step 4). The ray
    through pixel (i, j)'s centre: window point (x, y) = lo + ((i + 0.5) / W, 1 - (j + 0.5) / H)
    (hi - lo) on the unit-distance plane (perspective) or the camera plane (orthographic);
    clipped to [near, far] in view depth t (d . forward)."""
    tid = wp.tid()
    i = tid % width
    j = tid // width
    x = lo[0] + (float(i) + 0.5) / float(width) * (hi[0] - lo[0])
    y = hi[1] - (float(j) + 0.5) / float(height) * (hi[1] - lo[1])
    o = eye
    d = wp.normalize(x * right + y * up - back)
    if orthographic != 0:
        o = eye + x * right + y * up
        d = wp.normalize(-back)
    depth_per_t = wp.dot(d, -wp.normalize(back))
    t0 = near / depth_per_t
    hit = wp.mesh_query_ray(mesh, o + t0 * d, d, far / depth_per_t - t0)
    colour = wp.vec3(0.0)
    a = float(0.0)
    if hit.result:
        f = hit.face
        i0 = indices[f * 3 + 0]
        i1 = indices[f * 3 + 1]
        i2 = indices[f * 3 + 2]
        w = 1.0 - hit.u - hit.v
        n = wp.normalize(hit.u * normal[i0] + hit.v * normal[i1] + w * normal[i2])
        cos_o = -wp.dot(n, d)
        if cos_o < 0.0:  # seen from behind its shading normal: shade the side facing the camera
            n = -n
            cos_o = -cos_o
        eta = ior[material[i0]]
        colour = fresnel_ratio(cos_o, eta) * (hit.u * b[i0] + hit.v * b[i1] + w * b[i2])
        fr = fresnel_outside(cos_o, eta)
        if fr > 0.0:
            p = o + (t0 + hit.t) * d
            r = d + 2.0 * cos_o * n
            origin = p + eps * hit.normal * wp.sign(wp.dot(hit.normal, r))
            blocked = wp.mesh_query_ray(mesh, origin, r, 1.0e30)
            if not blocked.result:
                spec = target_radiance(kind, centre, u, v, param, radiance, origin, r)
                if has_env != 0:
                    spec = spec + environment_radiance(env, world_to_dome, r)
                colour = colour + fr * spec
        a = 1.0
    elif has_env != 0 and background != 0:
        colour = environment_radiance(env, world_to_dome, d)
    out[tid] = colour
    alpha[tid] = a


# --------------------------------------------------------------------------- host side
def _iors(points: ShadingPoints, materials: list[SubEditMaterial] | None) -> np.ndarray:
    return np.array([m.ior for m in materials] if materials else [1.0] * max(1, len(points.material_paths)),
                    np.float32)


@dataclass
class Image:
    """A rendered image: ``rgb`` (H, W, 3) linear radiance and ``alpha`` (H, W), 1 where a ray hit the mesh."""

    rgb: np.ndarray
    alpha: np.ndarray


class DeviceScene:
    """Shading points, their materials' profiles and the acceleration structures, resident on one
    device, so a frame's passes launch kernels without host round trips (an interactive preview
    re-runs them for every light, camera or edit change on unchanged geometry).

    ``materials[k]`` is the material of ``points.material_paths[k]`` (``None``: index-matched, no
    profiles). With ``profiles`` off only the materials' ``ior`` is uploaded, for the irradiance
    and camera passes alone. ``cutoff`` scales every point's gather radius (1 gathers the whole
    profile, which is zero beyond its range).
    """

    def __init__(self, points: ShadingPoints, materials: list[SubEditMaterial] | None, meters_per_unit: float,
                 device: str = "cpu", cutoff: float = 1.0, profiles: bool = True):
        self.points = points
        self.dev = dev = resolve_device(device)
        self.mm_per_unit = float(meters_per_unit) * 1000.0
        self.mesh = points.mesh(device)
        self.eps = float(SHADOW_EPS * max(points.size, 1e-12))
        self.normal = wp.array(points.normal, dtype=wp.vec3, device=dev)
        self.material = wp.array(points.material, dtype=wp.int32, device=dev)
        self.ior = wp.array(_iors(points, materials), dtype=float, device=dev)
        self.area = wp.array(points.area, dtype=float, device=dev)
        self.grid = None
        if materials is not None and profiles:
            self._upload(materials)
            self.radius = wp.zeros(len(points), dtype=float, device=dev)
            wp.launch(point_radius, dim=len(points), device=dev,
                      inputs=[self.inv_alpha, float(cutoff), self.mm_per_unit], outputs=[self.radius])
            self.self_energy = wp.zeros(len(points), dtype=wp.vec3, device=dev)
            wp.launch(self_energy_kernel, dim=len(points), device=dev,
                      inputs=[self.area, self.shape_base, self.material, self.segments, self.log_norm,
                              self.inv_alpha, self.log_shape, self.mm_per_unit],
                      outputs=[self.self_energy])
            self.grid = wp.HashGrid(GRID_DIM, GRID_DIM, GRID_DIM, device=dev)
            self.grid.build(self.mesh.points, cutoff * self.max_range_mm / self.mm_per_unit)

    def _upload(self, materials: list[SubEditMaterial]) -> None:
        """Flat texture arrays of all materials, each point's nearest texel and profile constants."""
        points, dev = self.points, self.dev
        if len(materials) < len(points.material_paths):
            raise InputError(f"{len(points.material_paths)} materials are bound but {len(materials)} were given")
        albedo = np.concatenate([m.albedo.reshape(-1, 3) for m in materials]).astype(np.float32)
        rng = np.concatenate([m.range.reshape(-1, 3) for m in materials]).astype(np.float32)
        if not np.all(rng > 0):
            raise InputError("every texel's range must be positive")
        log_shape = np.concatenate([np.log(np.maximum(m.shape.astype(np.float64), 1e-30)).reshape(-1)
                                    for m in materials]).astype(np.float32)
        w = np.array([m.width for m in materials], np.int32)
        h = np.array([m.height for m in materials], np.int32)
        n = np.array([m.segments for m in materials], np.int32)
        tex_off = np.concatenate([[0], np.cumsum(w * h)[:-1]]).astype(np.int32)
        shape_off = np.concatenate([[0], np.cumsum(w * h * 3 * (n + 1))[:-1]]).astype(np.int32)
        count = len(points)
        self.segments = wp.array(n, dtype=wp.int32, device=dev)
        self.log_shape = wp.array(log_shape, dtype=float, device=dev)
        texel = wp.zeros(count, dtype=wp.int32, device=dev)
        self.shape_base = wp.zeros(count, dtype=wp.int32, device=dev)
        wp.launch(lookup_texels, dim=count, device=dev,
                  inputs=[wp.array(points.st, dtype=wp.vec2, device=dev), self.material,
                          wp.array(w, dtype=wp.int32, device=dev), wp.array(h, dtype=wp.int32, device=dev),
                          wp.array(tex_off, dtype=wp.int32, device=dev),
                          wp.array(shape_off, dtype=wp.int32, device=dev), self.segments],
                  outputs=[texel, self.shape_base])
        self.log_norm = wp.zeros(count, dtype=wp.vec3, device=dev)
        self.inv_alpha = wp.zeros(count, dtype=wp.vec3, device=dev)
        scale = np.array([m.scale for m in materials], np.float32)
        wp.launch(point_constants, dim=count, device=dev,
                  inputs=[texel, self.material, wp.array(scale, dtype=float, device=dev),
                          wp.array(albedo, dtype=wp.vec3, device=dev), wp.array(rng, dtype=wp.vec3, device=dev)],
                  outputs=[self.log_norm, self.inv_alpha])
        self.max_range_mm = max(float(m.range.max()) * m.scale for m in materials)

    def _vec3(self, x) -> wp.array:
        return wp.array(np.asarray(x, np.float32).reshape(-1, 3), dtype=wp.vec3, device=self.dev)

    def irradiance(self, lights) -> wp.array:
        """E_j (N vec3) from :class:`~subedit.lights.Emitters` or scene lights (module notes, step 2)."""
        em = lights if isinstance(lights, Emitters) else emitters(lights)
        out = wp.zeros(len(self.points), dtype=wp.vec3, device=self.dev)
        wp.launch(irradiance_kernel, dim=len(self.points), device=self.dev,
                  inputs=[self.mesh.id, self.mesh.points, self.normal, self.material, self.ior,
                          wp.array(em.kind, dtype=wp.int32, device=self.dev), self._vec3(em.where),
                          self._vec3(em.normal), self._vec3(em.emission), self.eps,
                          1.0e3 * max(self.points.size, 1e-12)],
                  outputs=[out])
        return out

    def scatter(self, e) -> tuple[wp.array, wp.array]:
        """B (N vec3) from the irradiance ``e`` (a device array or (N, 3) numpy) and each point's pair count."""
        if self.grid is None:
            raise InputError("scatter needs the points' materials")
        e = e if isinstance(e, wp.array) else self._vec3(e)
        out = wp.zeros(len(self.points), dtype=wp.vec3, device=self.dev)
        pairs = wp.zeros(len(self.points), dtype=wp.int32, device=self.dev)
        wp.launch(scatter_kernel, dim=len(self.points), device=self.dev,
                  inputs=[self.grid.id, self.mesh.points, e, self.area, self.material, self.shape_base,
                          self.segments, self.log_norm, self.inv_alpha, self.log_shape, self.radius,
                          self.self_energy, self.mm_per_unit],
                  outputs=[out, pairs])
        return out, pairs

    def profiles(self, r_mm: np.ndarray) -> np.ndarray:
        """Each point's P at its own real distance ``r_mm[i]`` (N, 3) (the scatter kernel's lookup)."""
        out = wp.zeros(len(self.points), dtype=wp.vec3, device=self.dev)
        wp.launch(profile_kernel, dim=len(self.points), device=self.dev,
                  inputs=[self.shape_base, self.material, self.segments, self.log_norm, self.inv_alpha, self.log_shape,
                          wp.array(np.asarray(r_mm, np.float32), dtype=float, device=self.dev)],
                  outputs=[out])
        return out.numpy()

    def camera(self, b, camera, width: int, height: int, targets: SpecularTargets | None = None,
               env: Environment | None = None, background: bool = True) -> tuple[wp.array, wp.array]:
        """Radiance (H*W vec3, row-major from the top-left pixel) and alpha of ``camera`` (a
        :class:`subedit.scene.Camera`) from the points' ``b`` (module notes, step 4)."""
        dev = self.dev
        fr = camera.frustum
        win = fr.GetWindow()
        view_inv = np.array(fr.ComputeViewInverse(), dtype=np.float64).reshape(4, 4)
        rows = [wp.vec3(*view_inv[k, :3].astype(np.float32)) for k in range(4)]
        near, far = camera.clipping_range
        targets = targets if targets is not None else specular_targets([])
        image = env.image if env is not None else np.zeros((1, 1, 3), np.float32)
        rotation = env.world_to_dome.T if env is not None else np.eye(3)  # column-vector form of the row-vector matrix
        b = b if isinstance(b, wp.array) else self._vec3(b)
        count = width * height
        out = wp.zeros(count, dtype=wp.vec3, device=dev)
        alpha = wp.zeros(count, dtype=float, device=dev)
        wp.launch(camera_kernel, dim=count, device=dev,
                  inputs=[self.mesh.id, self.mesh.indices, b, self.normal, self.material, self.ior,
                          rows[3], rows[0], rows[1], rows[2], wp.vec2(*win.GetMin()), wp.vec2(*win.GetMax()),
                          int(fr.GetProjectionType() != fr.Perspective), int(width), int(height), float(near),
                          float(far), self.eps,
                          wp.array(np.ascontiguousarray(image, np.float32), dtype=wp.vec3, device=dev),
                          wp.mat33(*np.asarray(rotation, np.float32).ravel()), int(env is not None), int(background),
                          wp.array(targets.kind, dtype=wp.int32, device=dev), self._vec3(targets.centre),
                          self._vec3(targets.u), self._vec3(targets.v),
                          wp.array(targets.param, dtype=float, device=dev), self._vec3(targets.radiance)],
                  outputs=[out, alpha])
        return out, alpha


def irradiance(points: ShadingPoints, lights, device: str = "cpu",
               materials: list[SubEditMaterial] | None = None) -> np.ndarray:
    """Irradiance ``E_j`` (N, 3) of every shading point (module notes, step 2). ``lights`` are
    :class:`subedit.lights.Emitters` or :class:`subedit.scene.Light` (turned into emitters with
    the default sample counts). The Fresnel factor uses each point's material ``ior``
    (index-matched when ``materials`` is None)."""
    return DeviceScene(points, materials, 1.0, device, profiles=False).irradiance(lights).numpy()


def scatter(points: ShadingPoints, e: np.ndarray, materials: list[SubEditMaterial], device: str = "cpu",
            meters_per_unit: float = 0.01, cutoff: float = 1.0) -> np.ndarray:
    """Exitant radiance ``B`` (N, 3) at normal exitance (module notes, step 3) from the irradiance
    ``e`` (N, 3); ``materials[k]`` is the material of ``points.material_paths[k]``. ``cutoff`` as in
    :class:`DeviceScene`."""
    return DeviceScene(points, materials, meters_per_unit, device, cutoff).scatter(e)[0].numpy()


def sample_profiles(points: ShadingPoints, materials: list[SubEditMaterial], r_mm: np.ndarray,
                    device: str = "cpu") -> np.ndarray:
    """``P(r_mm / scale) / scale^2`` (N, 3) of every point's nearest texel at its own real
    distance ``r_mm[i]`` (the scatter kernel's profile lookup, exposed for tests)."""
    return DeviceScene(points, materials, 1.0, device).profiles(r_mm)


def camera_pass(points: ShadingPoints, b: np.ndarray, camera, width: int, height: int,
                materials: list[SubEditMaterial] | None = None, targets: SpecularTargets | None = None,
                env: Environment | None = None, background: bool = True, device: str = "cpu") -> Image:
    """The image of ``camera`` at ``width x height`` from the shading points' radiance ``b`` (N, 3)
    (module notes, step 4); ``targets`` and ``env`` are what mirror rays (``ior > 1``) and missed
    rays see; ``materials`` give the ``ior``."""
    ds = DeviceScene(points, materials, 1.0, device, profiles=False)
    rgb, alpha = ds.camera(b, camera, width, height, targets, env, background)
    return Image(rgb.numpy().reshape(height, width, 3), alpha.numpy().reshape(height, width))


def lattice_error(material: SubEditMaterial, spacing_mm: float, texels: int = 8) -> float:
    """Largest relative error of the scattering sum on a regular grid of ``spacing_mm``: for the
    ``texels`` texels of smallest range and of most peaked shape (largest ``S(0)``), every channel,
    ``|sum / C - 1|`` where ``sum`` is the scatter pass's quadrature of ``2 pi int P r dr = C`` on a
    flat, uniformly lit plane (module notes: the point's own disc exactly, near neighbours by the
    seven-point disc rule, far ones at their centre), in the material's own distances times ``scale``."""
    alpha = material.range.reshape(-1, 3) * material.scale
    s0 = material.shape[..., 0].reshape(-1, 3)
    pick = np.unique(np.concatenate([np.argsort(alpha.min(axis=1))[:texels], np.argsort(-s0.max(axis=1))[:texels]]))
    worst = 0.0
    h = float(spacing_mm)
    rho = h / math.sqrt(math.pi)
    q = rho * math.sqrt(2.0 / 3.0)
    for t in pick:
        y, x = divmod(int(t), material.width)
        for c in range(3):
            a = float(alpha[t, c])
            k = int(np.ceil(a / h)) + 1
            if k > 400:  # spacing far below the range: the quadrature is accurate
                continue
            g = np.arange(-k, k + 1) * h
            r = np.hypot(*np.meshgrid(g, g)).ravel()
            r = r[r > 0]
            albedo, shape, rng = float(material.albedo[y, x, c]), material.shape[y, x, c], material.range[y, x, c]

            def p(radius, albedo=albedo, rng=rng, shape=shape):
                return profile.eval_params_profile(albedo, rng, shape, radius / material.scale)

            near = r < NEAR_DISCS * rho
            disc = 0.25 * p(r) + 0.125 * (p(r + q) + p(np.abs(r - q))) + 0.25 * (
                p(np.sqrt(r * r + q * q + r * q)) + p(np.sqrt(r * r + q * q - r * q)))
            total = float(np.where(near, disc, p(r)).sum()) * h * h / material.scale**2
            total += albedo * float(profile.disc_energy(shape, min(rho / a, 1.0)))
            worst = max(worst, abs(total / albedo - 1.0))
    return worst


def tessellation_warnings(points: ShadingPoints, materials: list[SubEditMaterial], meters_per_unit: float
                          ) -> list[str]:
    """Messages for a tessellation too coarse for the scattering. Two tests: the mean edge above
    :data:`EDGE_FRACTION` of the smallest range (scene units; finer detail of ``B`` cannot be shown
    between vertices), and :func:`lattice_error` at the vertex spacing ``sqrt(median area)`` above
    :data:`LATTICE_TOLERANCE` (the scattering sum itself is inaccurate)."""
    msgs = []
    mm_per_unit = meters_per_unit * 1000.0
    smallest = min(float(m.range.min()) * m.scale for m in materials) / mm_per_unit
    if points.mean_edge > EDGE_FRACTION * smallest:
        msgs.append(f"tessellation too coarse for subsurface scattering: mean edge {points.mean_edge:.4g} "
                    f"scene units, but the smallest scattering range is {smallest:.4g} scene units "
                    f"({smallest * mm_per_unit:.4g} mm); edges must be below {EDGE_FRACTION * smallest:.4g} "
                    f"scene units (subdivide about {math.ceil(points.mean_edge / (EDGE_FRACTION * smallest))}x)")
    spacing_mm = math.sqrt(float(np.median(points.area))) * mm_per_unit
    for k, m in enumerate(materials):
        err = lattice_error(m, spacing_mm)
        if err > LATTICE_TOLERANCE:
            name = points.material_paths[k] if k < len(points.material_paths) else k
            msgs.append(f"material {name}: at the vertex spacing of about {spacing_mm:.3g} mm the scattering "
                        f"sum is off by up to {100 * err:.1f} % of the albedo; refine the mesh until it is below "
                        f"{100 * LATTICE_TOLERANCE:g} %")
    return msgs

