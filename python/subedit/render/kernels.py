"""The renderer's Warp records and kernels (docs/design.md section 5; Jensen and Buhler 2002), in one
module so that a fresh machine compiles them once.

Records (``@wp.struct``) group what the kernels read, so each kernel takes a handful of
parameters: :class:`Surface` (the shading points and their ``wp.Mesh``), :class:`Profiles` (each
point's profile, from its material's nearest texel), :class:`Looks` (ordinary surfaces: each
material's kind and UsdPreviewSurface parameters, their textures, each point's ``st`` and colour),
:class:`EmitterArrays` (the irradiance's emitters), :class:`CameraView` (the pixel rays),
:class:`TargetArrays` and :class:`DomeMap` (what mirror and missed rays see).
Each record is a **struct of arrays**: threads of a launch read the
same field of neighbouring points, which keeps loads coalesced on CUDA, each field is filled
directly from numpy or by one kernel, and the profiles' log shapes (a variable number of knots
per material) stay one flat pool the per-point ``base`` indexes.
The scatter pass is the exception: it gathers neighbours, so each SubEdit point is one
:class:`ScatterPoint` record (array of structs, in hash-grid order; docs/design.md section 5.10),
read once per pair into registers, since a near pair evaluates both profiles up to five times.

Kernels, in the order a frame runs them:

1. :func:`lookup_texels`, :func:`point_constants`, :func:`point_radius`, :func:`self_energy_kernel`:
   each point's :class:`Profiles` fields, gather radius and self term (once per scene).
2. :func:`irradiance_kernel`: ``E_j`` with shadow rays and Fresnel transmittance (step 2), light by
   light, in chunks of the emitters on CUDA, summed in order by :func:`sum_chunks_kernel` and
   :func:`accumulate_kernel`.
3. :func:`scatter_points_kernel` and :func:`grid_slots_kernel` (the records and the query order, once per
   scene), :func:`scatter_kernel`:
   ``B(x_o) = 1/pi sum_j Rd(x_j, x_o) E_j A_j`` over a ``wp.HashGrid`` (step 3, paper eq. 3-4; the
   quadrature of :mod:`subedit.render.quadrature`), storing the pair weights on request, and
   :func:`scatter_cached_kernel`, the same sum from the stored weights, sized by
   :func:`scatter_count_kernel` when the first scatter stores them (section 5.10).
4. :func:`camera_trace_kernel`: one ray per pixel and its mirror ray, traced into a :class:`CameraHits`
   (kept while the camera and the geometry are the same), then :func:`camera_shade_kernel`: ``B``
   interpolated at the hit plus what the mirror ray sees (step 4); ordinary surfaces shaded at the
   hit (docs/design.md section 5.6).

Ordinary (non-SubEdit) surfaces take no part in steps 1-3: the irradiance kernel leaves them at
zero and the scatter pass runs over the SubEdit points alone. Every ray (shadow, camera, mirror)
passes through their cut-out parts (:func:`trace`).
"""

from __future__ import annotations

from ..kernels.device import wp
from ..kernels.optics import fresnel_outside, fresnel_ratio
from .quadrature import DISC_RULE_RADIUS, NEAR_DISCS

# Nothing differentiates the renderer: no adjoint kernels, which would double what LLVM (CPU) and NVRTC (CUDA) compile
# (docs/design.md section 8).
wp.set_module_options({"enable_backward": False})

#: ln 0 for the profile kernels: exp(0.5 LOG_ZERO + anything finite) underflows to 0.
LOG_ZERO = -1.0e30


# --------------------------------------------------------------------------- records
@wp.struct
class Surface:
    """The shading points on the device: ``mesh`` the ``wp.Mesh`` id of all triangles (its points are
    ``position``, its flat triangle ``indices``), per point ``normal``, ``area`` (scene units^2) and
    ``material`` index, per material its ``ior``; ``eps`` the shadow-ray offset (scene units)."""

    mesh: wp.uint64
    position: wp.array(dtype=wp.vec3)
    indices: wp.array(dtype=wp.int32)
    normal: wp.array(dtype=wp.vec3)
    area: wp.array(dtype=wp.float32)
    material: wp.array(dtype=wp.int32)
    ior: wp.array(dtype=wp.float32)
    eps: wp.float32


#: Material kinds in :class:`Looks`: a SubEdit material, an ordinary (UsdPreviewSurface) surface.
SUBEDIT, ORDINARY = 0, 1

#: Cut-out layers a ray passes through before it counts as blocked.
MAX_CUTOUTS = 8

#: Smallest roughness of the specular lobe (a perfect mirror's lobe has no width for point lights).
MIN_ROUGHNESS = 0.05


@wp.struct
class Looks:
    """Ordinary surfaces on the device (docs/design.md section 5.6). Per material: ``kind``
    (:data:`SUBEDIT`, :data:`ORDINARY`), ``diffuse`` colour, ``diffuse_tex`` its texture (-1: none)
    and ``diffuse_channel`` (-1 rgb, else one channel broadcast), ``use_color`` whether the points'
    ``color`` multiplies it, ``opacity`` and ``opacity_tex``/``opacity_channel``, the ``cutout``
    threshold, ``emissive``, ``f0`` (normal-incidence specular reflectance of the dielectric part),
    ``metallic`` and ``roughness``. Per texture: ``tex_offset`` into ``texels`` (RGBA),
    ``tex_width``/``tex_height``, ``tex_wrap`` (4 wrap_s + wrap_t: 0 repeat, 1 clamp, 2 mirror, 3
    black). Per point: ``st`` and ``color``. ``cutouts`` 0 when no surface can be cut out (rays then
    take one BVH query)."""

    kind: wp.array(dtype=wp.int32)
    diffuse: wp.array(dtype=wp.vec3)
    diffuse_tex: wp.array(dtype=wp.int32)
    diffuse_channel: wp.array(dtype=wp.int32)
    use_color: wp.array(dtype=wp.int32)
    opacity: wp.array(dtype=wp.float32)
    opacity_tex: wp.array(dtype=wp.int32)
    opacity_channel: wp.array(dtype=wp.int32)
    cutout: wp.array(dtype=wp.float32)
    emissive: wp.array(dtype=wp.vec3)
    f0: wp.array(dtype=wp.vec3)
    metallic: wp.array(dtype=wp.float32)
    roughness: wp.array(dtype=wp.float32)
    tex_offset: wp.array(dtype=wp.int32)
    tex_width: wp.array(dtype=wp.int32)
    tex_height: wp.array(dtype=wp.int32)
    tex_wrap: wp.array(dtype=wp.int32)
    texels: wp.array(dtype=wp.vec4)
    st: wp.array(dtype=wp.vec2)
    color: wp.array(dtype=wp.vec3)
    cutouts: wp.int32


@wp.struct
class Profiles:
    """One profile per point, from its material's nearest texel, with the material's ``scale`` folded in:
    ``log_norm`` ln(C / a^2) and ``inv_alpha`` 1 / a per channel (a = scale alpha, mm), ``segments`` the shape's
    own segments m (knots ``k / m``; ``SubEditMaterial.shape_segments``), ``base`` the index in ``log_shape``
    (all materials' ln S knots, channel-major per texel) of the point's first knot."""

    log_norm: wp.array(dtype=wp.vec3)
    inv_alpha: wp.array(dtype=wp.vec3)
    segments: wp.array(dtype=wp.int32)
    base: wp.array(dtype=wp.int32)
    log_shape: wp.array(dtype=wp.float32)


@wp.struct
class PointProfile:
    """One point's fields of :class:`Profiles` as values: gathered once per point, so the scatter
    loop's many profile evaluations (up to ten per near pair) read them from registers, not memory."""

    log_norm: wp.vec3
    inv_alpha: wp.vec3
    segments: int
    base: int


@wp.struct
class ScatterPoint:
    """One SubEdit point as the scatter loop reads a neighbour (docs/design.md section 5.10): position
    (scene units), area (mm^2) and profile fields in one 48-byte record, so a neighbour costs one or
    two cache lines instead of one per field of :class:`Surface` and :class:`Profiles`."""

    position: wp.vec3
    area_mm2: float
    log_norm: wp.vec3
    inv_alpha: wp.vec3
    segments: int
    base: int


@wp.struct
class EmitterArrays:
    """:class:`subedit.render.lights.Emitters` on the device, one entry per emitter."""

    kind: wp.array(dtype=wp.int32)
    where: wp.array(dtype=wp.vec3)
    normal: wp.array(dtype=wp.vec3)
    emission: wp.array(dtype=wp.vec3)


@wp.struct
class CameraView:
    """Pixel rays of a ``width x height`` image: the eye and the view's ``right``/``up``/``back`` axes
    (world), the frustum window ``lo``..``hi`` (on the unit-distance plane, or the camera plane when
    ``orthographic``), the clipping range ``near``..``far`` (view depth)."""

    eye: wp.vec3
    right: wp.vec3
    up: wp.vec3
    back: wp.vec3
    lo: wp.vec2
    hi: wp.vec2
    orthographic: wp.int32
    width: wp.int32
    height: wp.int32
    near: wp.float32
    far: wp.float32


#: :class:`CameraHits` face codes: the ray hit nothing; the mirror ray was not traced (no SubEdit hit,
#: or a Fresnel reflectance of 0). A ray that ends in more than MAX_CUTOUTS cut-outs keeps face -1.
MISSED = wp.constant(-2)
NOT_TRACED = wp.constant(-3)


@wp.struct
class CameraHits:
    """Each pixel's camera-ray hit and its mirror ray's (:func:`camera_trace_kernel`): ``face`` (or
    :data:`MISSED`), ``hit`` = (bu, bv, t) with t from the near plane, and ``normal`` the face's geometric
    normal; the same three for the mirror ray, or :data:`NOT_TRACED`. They depend on the camera, the
    mesh, its cut-outs and ``ior`` only, so a frame that changes none of them shades them again
    without tracing (docs/design.md section 5.8)."""

    face: wp.array(dtype=wp.int32)
    hit: wp.array(dtype=wp.vec3)
    normal: wp.array(dtype=wp.vec3)
    mirror_face: wp.array(dtype=wp.int32)
    mirror_hit: wp.array(dtype=wp.vec3)
    mirror_normal: wp.array(dtype=wp.vec3)


@wp.struct
class TargetArrays:
    """:class:`subedit.render.lights.SpecularTargets` on the device, one entry per target."""

    kind: wp.array(dtype=wp.int32)
    centre: wp.array(dtype=wp.vec3)
    u: wp.array(dtype=wp.vec3)
    v: wp.array(dtype=wp.vec3)
    param: wp.array(dtype=wp.float32)
    radiance: wp.array(dtype=wp.vec3)


@wp.struct
class DomeMap:
    """The dome's latlong ``image`` and ``world_to_dome`` rotation (column-vector form); ``present`` 0
    without a dome, ``background`` 0 when missed rays show black instead of the dome."""

    image: wp.array2d(dtype=wp.vec3)
    world_to_dome: wp.mat33
    present: wp.int32
    background: wp.int32


# --------------------------------------------------------------------------- profiles
@wp.kernel
def lookup_texels(st: wp.array(dtype=wp.vec2), material: wp.array(dtype=wp.int32),
                  tex_width: wp.array(dtype=wp.int32), tex_height: wp.array(dtype=wp.int32),
                  tex_offset: wp.array(dtype=wp.int32), shape_offset: wp.array(dtype=wp.int32),
                  material_segments: wp.array(dtype=wp.int32),
                  texel: wp.array(dtype=wp.int32), prof: Profiles):
    """Nearest texel of st: x = floor(s W), y = floor((1 - t) H), clamped (texel centre at
    st = ((x + 0.5) / W, 1 - (y + 0.5) / H)); its flat index, n and the start of its log shapes."""
    i = wp.tid()
    m = material[i]
    w = tex_width[m]
    h = tex_height[m]
    x = wp.clamp(int(wp.floor(st[i][0] * float(w))), 0, w - 1)
    y = wp.clamp(int(wp.floor((1.0 - st[i][1]) * float(h))), 0, h - 1)
    local = y * w + x
    n = material_segments[m]
    texel[i] = tex_offset[m] + local
    prof.segments[i] = n
    prof.base[i] = shape_offset[m] + local * 3 * (n + 1)


@wp.kernel
def point_constants(texel: wp.array(dtype=wp.int32), material: wp.array(dtype=wp.int32),
                    scale: wp.array(dtype=float), albedo: wp.array(dtype=wp.vec3), rng: wp.array(dtype=wp.vec3),
                    prof: Profiles):
    """Per point, from its nearest texel: ln(C / a^2) and 1 / a with a = scale alpha, since
    P(r / scale) / scale^2 = C / a^2 S(r / a) (a material's scale stretches its distances)."""
    i = wp.tid()
    c = albedo[texel[i]]
    a = rng[texel[i]] * scale[material[i]]
    tiny = 1.0e-30  # a black texel: ln 0 kept finite
    prof.log_norm[i] = wp.vec3(wp.log(wp.max(c[0], tiny) / (a[0] * a[0])),
                               wp.log(wp.max(c[1], tiny) / (a[1] * a[1])),
                               wp.log(wp.max(c[2], tiny) / (a[2] * a[2])))
    prof.inv_alpha[i] = wp.vec3(1.0 / a[0], 1.0 / a[1], 1.0 / a[2])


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
def point_profile(prof: Profiles, i: int) -> PointProfile:
    """Point ``i``'s profile fields."""
    point = PointProfile()
    point.log_norm = prof.log_norm[i]
    point.inv_alpha = prof.inv_alpha[i]
    point.segments = prof.segments[i]
    point.base = prof.base[i]
    return point


@wp.func
def log_profile_rgb(point: PointProfile, log_shape: wp.array(dtype=float), r_mm: float) -> wp.vec3:
    """The three channels' ln P of a point at real distance ``r_mm`` (the scale already in
    ``log_norm`` and ``inv_alpha``: ln(C / (scale alpha)^2), 1 / (scale alpha))."""
    a = point.inv_alpha
    c = point.log_norm
    n = point.segments
    base = point.base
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
def self_energy_kernel(surface: Surface, prof: Profiles, mm_per_unit: float, out: wp.array(dtype=wp.vec3)):
    """int_disc P dA = C G(rho / a) over the point's own disc of area A (radius rho = sqrt(A / pi), mm):
    the energy a point's own irradiance scatters out within its area (the scattering sum's self term,
    exact where a lattice sample P(0) A would not be: peaked profiles concentrate energy near r = 0)."""
    i = wp.tid()
    n = prof.segments[i]
    rho = wp.sqrt(surface.area[i] / wp.pi) * mm_per_unit
    a = prof.inv_alpha[i]
    c = prof.log_norm[i]
    base = prof.base[i]
    e = wp.vec3(0.0)
    for ch in range(3):
        albedo = wp.exp(c[ch]) / (a[ch] * a[ch])  # C = e^(ln(C / a^2)) a^2
        e[ch] = albedo * disc_energy(prof.log_shape, base + ch * (n + 1), n, wp.min(rho * a[ch], 1.0))
    out[i] = e


@wp.kernel
def point_radius(prof: Profiles, cutoff: float, mm_per_unit: float, out: wp.array(dtype=float)):
    """Query radius of a point in scene units: ``cutoff`` times its largest channel range (scaled)."""
    i = wp.tid()
    a = prof.inv_alpha[i]
    out[i] = cutoff / (wp.min(a[0], wp.min(a[1], a[2])) * mm_per_unit)


# --------------------------------------------------------------------------- rays through cut-outs
@wp.func
def wrap_coord(x: int, n: int, mode: int) -> int:
    """Texel index x of a texture n wide under a wrap mode (0 repeat, 1 clamp, 2 mirror; 3 black: -1 outside)."""
    if mode == 0:
        return ((x % n) + n) % n
    if mode == 2:
        period = 2 * n
        m = ((x % period) + period) % period
        if m >= n:
            m = period - 1 - m
        return m
    if mode == 3 and (x < 0 or x >= n):
        return -1
    return wp.clamp(x, 0, n - 1)


@wp.func
def texel(looks: Looks, t: int, x: int, y: int) -> wp.vec4:
    w = looks.tex_width[t]
    h = looks.tex_height[t]
    wrap = looks.tex_wrap[t]
    xi = wrap_coord(x, w, wrap // 4)
    yi = wrap_coord(y, h, wrap % 4)
    if xi < 0 or yi < 0:
        return wp.vec4(0.0)
    return looks.texels[looks.tex_offset[t] + yi * w + xi]


@wp.func
def sample_texture(looks: Looks, t: int, st: wp.vec2) -> wp.vec4:
    """Bilinear lookup of texture t at st (UsdUVTexture: s right, t up, the image's first row at t = 1)."""
    x = st[0] * float(looks.tex_width[t]) - 0.5
    y = (1.0 - st[1]) * float(looks.tex_height[t]) - 0.5
    x0 = int(wp.floor(x))
    y0 = int(wp.floor(y))
    fx = x - float(x0)
    fy = y - float(y0)
    top = (1.0 - fx) * texel(looks, t, x0, y0) + fx * texel(looks, t, x0 + 1, y0)
    bottom = (1.0 - fx) * texel(looks, t, x0, y0 + 1) + fx * texel(looks, t, x0 + 1, y0 + 1)
    return (1.0 - fy) * top + fy * bottom


@wp.func
def channel(v: wp.vec4, c: int) -> float:
    if c < 0:
        return v[0]
    return v[c]


@wp.func
def hit_st(surface: Surface, looks: Looks, face: int, bu: float, bv: float) -> wp.vec2:
    """st at barycentrics (bu, bv) of a triangle (weights bu, bv, 1 - bu - bv on its corners, as wp.mesh_query_ray)."""
    i0 = surface.indices[face * 3 + 0]
    i1 = surface.indices[face * 3 + 1]
    i2 = surface.indices[face * 3 + 2]
    return bu * looks.st[i0] + bv * looks.st[i1] + (1.0 - bu - bv) * looks.st[i2]


@wp.func
def cut_out(surface: Surface, looks: Looks, face: int, bu: float, bv: float) -> bool:
    """Whether an ordinary surface's opacity at the hit is below its cut-out threshold."""
    m = surface.material[surface.indices[face * 3]]
    if looks.kind[m] != ORDINARY:
        return False
    opacity = looks.opacity[m]
    t = looks.opacity_tex[m]
    if t >= 0:
        opacity = channel(sample_texture(looks, t, hit_st(surface, looks, face, bu, bv)), looks.opacity_channel[m])
    return opacity < looks.cutout[m]


@wp.func
def trace(surface: Surface, looks: Looks, origin: wp.vec3, d: wp.vec3, max_t: float):
    """The first hit along (origin, d) within max_t that is not cut out, up to MAX_CUTOUTS layers:
    (hit, t, face, bu, bv, geometric normal), t from origin."""
    if looks.cutouts == 0:
        q = wp.mesh_query_ray(surface.mesh, origin, d, max_t)
        return q.result, q.t, q.face, q.u, q.v, q.normal
    start = float(0.0)
    for _layer in range(MAX_CUTOUTS):
        q = wp.mesh_query_ray(surface.mesh, origin + start * d, d, max_t - start)
        if not q.result:
            return False, max_t, int(-1), 0.0, 0.0, wp.vec3(0.0)
        if not cut_out(surface, looks, q.face, q.u, q.v):
            return True, start + q.t, q.face, q.u, q.v, q.normal
        start = start + q.t + surface.eps
    return True, start, int(-1), 0.0, 0.0, wp.vec3(0.0)


@wp.func
def unblocked(surface: Surface, looks: Looks, origin: wp.vec3, d: wp.vec3, max_t: float) -> bool:
    """V = 1 when nothing but cut-outs lies along (origin, d) within max_t."""
    if looks.cutouts == 0:  # the closest-hit query: on the CPU 3x faster than mesh_query_ray_anyhit here
        return not wp.mesh_query_ray(surface.mesh, origin, d, max_t).result
    hit, t, face, bu, bv, ng = trace(surface, looks, origin, d, max_t)
    return not hit


# --------------------------------------------------------------------------- irradiance
@wp.func
def emitter_geometry(em: EmitterArrays, k: int, p: wp.vec3, far: float):
    """Emitter k seen from p: the unit direction towards it, its falloff (1 for a direction, 1 / d^2 for
    a point, max(0, n_l . -l) / d^2 for an area sample; 0 when it cannot light p) and the distance to it."""
    to_light = -em.where[k]
    falloff = float(1.0)
    max_t = far
    if em.kind[k] != 0:
        d = em.where[k] - p
        dist = wp.length(d)
        if dist <= 0.0:
            return to_light, 0.0, 0.0
        to_light = d / dist
        falloff = 1.0 / (dist * dist)
        if em.kind[k] == 2:
            falloff = falloff * wp.max(0.0, -wp.dot(em.normal[k], to_light))
        max_t = dist
    return to_light, falloff, max_t


@wp.kernel
def irradiance_kernel(surface: Surface, looks: Looks, em: EmitterArrays, far: float, begin: int, end: int,
                      per_chunk: int, first: int, out: wp.array2d(dtype=wp.vec3)):
    """E_j = sum_emitters V emission max(0, n . l) Ft(theta) / Ft(0), times 1 / d^2 for a point and
    max(0, n_l . -l) / d^2 for an area emitter (docs/design.md section 5 step 2; lights.py); V = 0 when
    the shadow ray from x_j + eps n hits the mesh (cut-outs let it through). Zero at ordinary surfaces'
    points, which take no part in the scattering (section 5.6).

    ``out[c, i]`` sums chunk c of emitters ``begin`` to ``end`` (``per_chunk`` consecutive emitters,
    the last chunk what is left) for point i; thread tid + ``first`` = c N + i (a tile of them,
    kernels.tiling), so neighbouring threads trace the same emitter from neighbouring points. With one
    chunk ``out[0]`` is the run's E_j; more chunks fill a GPU, summed by :func:`sum_chunks_kernel`."""
    t = wp.tid() + first
    count = out.shape[1]
    c = t / count
    i = t - c * count
    m = surface.material[i]
    if looks.kind[m] != SUBEDIT:
        out[c, i] = wp.vec3(0.0)
        return
    p = surface.position[i]
    n = surface.normal[i]
    origin = p + surface.eps * n
    eta = surface.ior[m]
    e = wp.vec3(0.0)
    for k in range(begin + c * per_chunk, wp.min(end, begin + (c + 1) * per_chunk)):
        to_light = -em.where[k]
        falloff = float(1.0)
        max_t = far
        if em.kind[k] != 0:
            d = em.where[k] - p
            dist = wp.length(d)
            if dist <= 0.0:
                continue
            to_light = d / dist
            falloff = 1.0 / (dist * dist)
            if em.kind[k] == 2:
                falloff = falloff * wp.max(0.0, -wp.dot(em.normal[k], to_light))
            max_t = wp.length(em.where[k] - origin)
        cos = wp.dot(n, to_light)
        if cos <= 0.0 or falloff <= 0.0:
            continue
        # The one query inline when nothing can be cut out: through a function it is 1.5-2x slower on the CPU.
        visible = False
        if looks.cutouts == 0:
            visible = not wp.mesh_query_ray(surface.mesh, origin, to_light, max_t).result
        else:  # one trace through the cut-outs, not the plain query as well
            visible = unblocked(surface, looks, origin, to_light, max_t)
        if visible:
            e = e + em.emission[k] * (cos * falloff * fresnel_ratio(cos, eta))
    out[c, i] = e


@wp.kernel
def sum_chunks_kernel(partial: wp.array2d(dtype=wp.vec3), first: int, out: wp.array(dtype=wp.vec3)):
    """E_j = sum_c partial[c, j], chunk by chunk in order (a fixed order: the same sum every run, which
    atomic adds would not give)."""
    i = wp.tid() + first
    e = wp.vec3(0.0)
    for c in range(partial.shape[0]):
        e = e + partial[c, i]
    out[i] = e


@wp.kernel
def accumulate_kernel(part: wp.array(dtype=wp.vec3), first: int, out: wp.array(dtype=wp.vec3)):
    """out_j += part_j: E_j as the sum of each light's irradiance, light by light in order."""
    i = wp.tid() + first
    out[i] = out[i] + part[i]


# --------------------------------------------------------------------------- scattering
@wp.func
def pair_rd(po: PointProfile, pj: PointProfile, log_shape: wp.array(dtype=float), r_mm: float) -> wp.vec3:
    """Rd = sqrt(P_o(r) P_j(r)) = exp((ln P_o + ln P_j) / 2) per channel (paper eq. 4)."""
    lo = log_profile_rgb(po, log_shape, r_mm)
    lj = log_profile_rgb(pj, log_shape, r_mm)
    return wp.vec3(wp.exp(0.5 * (lo[0] + lj[0])), wp.exp(0.5 * (lo[1] + lj[1])), wp.exp(0.5 * (lo[2] + lj[2])))


@wp.func
def disc_rule_rd(po: PointProfile, pj: PointProfile, log_shape: wp.array(dtype=float), r_mm: float,
                 rho: float, centre: wp.vec3) -> wp.vec3:
    """Rd averaged over j's disc of radius rho by the seven-point degree-5 disc rule: its centre (1/4,
    ``centre`` = Rd at r, which the caller has for every pair) and six points at q = rho sqrt(2/3)
    (1/8 each), whose distances from o are r +- q and sqrt(r^2 + q^2 +- r q) (twice each)
    (module notes of subedit.render.quadrature)."""
    q = rho * DISC_RULE_RADIUS
    across_far = wp.sqrt(r_mm * r_mm + q * q + r_mm * q)
    across_near = wp.sqrt(r_mm * r_mm + q * q - r_mm * q)
    return 0.25 * centre + 0.125 * (
        pair_rd(po, pj, log_shape, r_mm + q) + pair_rd(po, pj, log_shape, wp.abs(r_mm - q))) + 0.25 * (
        pair_rd(po, pj, log_shape, across_far) + pair_rd(po, pj, log_shape, across_near))


@wp.kernel
def scatter_points_kernel(surface: Surface, prof: Profiles, radius: wp.array(dtype=float),
                          self_energy: wp.array(dtype=wp.vec3), scene_index: wp.array(dtype=wp.int32),
                          mm_per_unit: float, pts: wp.array(dtype=ScatterPoint),
                          self_weight: wp.array(dtype=wp.vec3), query_radius: wp.array(dtype=float)):
    """Slot g of the scatter pass's point order (docs/design.md section 5.10): the point's record, its
    gather radius and its self term's weight W_oo = int_disc P_o dA / pi (section 5.4)."""
    g = wp.tid()
    i = scene_index[g]
    rec = ScatterPoint()
    rec.position = surface.position[i]
    rec.area_mm2 = surface.area[i] * mm_per_unit * mm_per_unit
    rec.log_norm = prof.log_norm[i]
    rec.inv_alpha = prof.inv_alpha[i]
    rec.segments = prof.segments[i]
    rec.base = prof.base[i]
    pts[g] = rec
    self_weight[g] = self_energy[i] / wp.pi
    query_radius[g] = radius[i]


@wp.func
def record_profile(rec: ScatterPoint) -> PointProfile:
    """A scatter record's profile fields (no memory read: the record is already a value)."""
    point = PointProfile()
    point.log_norm = rec.log_norm
    point.inv_alpha = rec.inv_alpha
    point.segments = rec.segments
    point.base = rec.base
    return point


@wp.func
def pair_weight(po: PointProfile, area_o: float, rec: ScatterPoint, log_shape: wp.array(dtype=float), r_mm: float
                ) -> wp.vec3:
    """W_oj = Rd(o, j) A_j / pi, Rd averaged over j's disc (of the pair's mean area, so the weight stays
    symmetric) when r < NEAR_DISCS disc radii (docs/design.md section 5.4), else sampled at the centre."""
    pj = record_profile(rec)
    rho = wp.sqrt((area_o + rec.area_mm2) / (2.0 * wp.pi))
    # The centre term unconditionally, the rest of the rule for near pairs only: one branch
    # instead of two whole ones is 7 % faster on an H100 at 10^6 points.
    rd = pair_rd(po, pj, log_shape, r_mm)
    if r_mm < NEAR_DISCS * rho:
        rd = disc_rule_rd(po, pj, log_shape, r_mm, rho, rd)
    return rd * (rec.area_mm2 / wp.pi)


#: Near pairs a scatter thread sets aside during its candidate loop and sums after it (docs/design.md
#: section 5.10). About 16 neighbours lie within NEAR_DISCS disc radii whatever the tessellation (the
#: disc radius shrinks with the spacing); beyond this many the rest are summed in place.
NEAR_BUFFER = 32

NearSlots = wp.types.vector(length=NEAR_BUFFER, dtype=wp.int32)


@wp.func
def add_pair(acc: wp.vec3, w: wp.vec3, e_j: wp.vec3, j: int, k: int, store: bool, cols: wp.array(dtype=wp.int32),
             weights: wp.array(dtype=wp.vec3)) -> wp.vec3:
    """acc + W_oj E_j, and the pair's slot and weight stored at ``k`` when the table is being built
    (``store``: within the point's span of the table, sized by an earlier run's count)."""
    if store:
        cols[k] = j
        weights[k] = w
    return acc + wp.cw_mul(w, e_j)


@wp.kernel
def scatter_kernel(grid: wp.uint64, pts: wp.array(dtype=ScatterPoint), log_shape: wp.array(dtype=float),
                   self_weight: wp.array(dtype=wp.vec3), query_radius: wp.array(dtype=float),
                   scene_index: wp.array(dtype=wp.int32), e: wp.array(dtype=wp.vec3), mm_per_unit: float,
                   cell: float, offsets: wp.array(dtype=wp.int32), queries: wp.array(dtype=wp.int32), first: int,
                   out: wp.array(dtype=wp.vec3), pairs: wp.array(dtype=wp.int32), cols: wp.array(dtype=wp.int32),
                   weights: wp.array(dtype=wp.vec3)):
    """B(x_o) = sum_{j within x_o's range} W_oj E_j, W_oj = Rd(o, j) A_j / pi (pair_weight; Rd =
    sqrt(P_j(r) P_o(r)), paper eq. 3-4, docs/design.md sections 5.3, 5.4) and W_oo = int_disc P_o dA / pi
    (the self term), in the points' grid order (``e`` and the records indexed by slot, B written at
    the scene's index). Near pairs (the seven-point rule's) are set aside and summed after the
    candidate loop, so on CUDA a warp's lanes run the costly rule together rather than one branch
    each (section 5.10). ``cell`` > 0 queries every point with that radius (the grid's cell, so lanes
    of one cell walk the same candidates on CUDA), else with its own. Thread q computes B at slot
    ``queries[q]`` (every slot, or the visible points of a culled pass, in the grid's order: section 5.9).
    With ``offsets`` of more than one entry each pair's slot and weight are also stored from
    ``offsets[q]`` (scatter_cached_kernel's table), in the order they are summed."""
    q = wp.tid() + first
    g = queries[q]
    rec_o = pts[g]
    p = rec_o.position
    po = record_profile(rec_o)
    own_r = query_radius[g]
    k = int(0)
    end = int(0)
    if offsets.shape[0] > 1:
        k = offsets[q]
        end = offsets[q + 1]
    acc = wp.vec3(0.0)
    near = NearSlots()
    n_near = int(0)
    query = wp.hash_grid_query(grid, p, wp.max(cell, own_r))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        w = wp.vec3(0.0)
        if j == g:
            w = self_weight[g]
        else:
            rec = pts[j]
            d = wp.length(rec.position - p)
            if d > own_r:
                continue
            r_mm = d * mm_per_unit
            if n_near < NEAR_BUFFER and r_mm < NEAR_DISCS * wp.sqrt((rec_o.area_mm2 + rec.area_mm2) / (2.0 * wp.pi)):
                near[n_near] = j
                n_near += 1
                continue
            w = pair_weight(po, rec_o.area_mm2, rec, log_shape, r_mm)
        acc = add_pair(acc, w, e[j], j, k, k < end, cols, weights)
        k += 1
    for m in range(n_near):
        j = near[m]
        rec = pts[j]
        w = pair_weight(po, rec_o.area_mm2, rec, log_shape, wp.length(rec.position - p) * mm_per_unit)
        acc = add_pair(acc, w, e[j], j, k, k < end, cols, weights)
        k += 1
    out[scene_index[g]] = acc
    if offsets.shape[0] > 1:
        k -= offsets[q]
    pairs[scene_index[g]] = k


@wp.kernel
def scatter_count_kernel(grid: wp.uint64, pts: wp.array(dtype=ScatterPoint), query_radius: wp.array(dtype=float),
                         cell: float, queries: wp.array(dtype=wp.int32), first: int, counts: wp.array(dtype=wp.int32)):
    """The pairs scatter_kernel sums at slot ``queries[q]`` (itself and every candidate within its radius,
    by the same query and the same comparison), without a profile evaluated: the table's sizes before
    the first scatter, when that scatter is to store it (docs/design.md section 5.10). Query order."""
    q = wp.tid() + first
    g = queries[q]
    p = pts[g].position
    own_r = query_radius[g]
    k = int(0)
    query = wp.hash_grid_query(grid, p, wp.max(cell, own_r))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j == g or not (wp.length(pts[j].position - p) > own_r):  # scatter_kernel's test, negated
            k += 1
    counts[q] = k


@wp.kernel
def scatter_cached_kernel(offsets: wp.array(dtype=wp.int32), cols: wp.array(dtype=wp.int32),
                          weights: wp.array(dtype=wp.vec3), scene_index: wp.array(dtype=wp.int32),
                          e: wp.array(dtype=wp.vec3), queries: wp.array(dtype=wp.int32), first: int,
                          out: wp.array(dtype=wp.vec3), pairs: wp.array(dtype=wp.int32)):
    """B(x_o) = sum_j W_oj E_j from the stored table of scatter_kernel (docs/design.md section 5.10): the
    same weights summed in the same order, so the same B to the last bit, without a profile evaluated.
    Row q of the table is slot ``queries[q]``'s."""
    q = wp.tid() + first
    g = queries[q]
    acc = wp.vec3(0.0)
    for k in range(offsets[q], offsets[q + 1]):
        acc = acc + wp.cw_mul(weights[k], e[cols[k]])
    out[scene_index[g]] = acc
    pairs[scene_index[g]] = offsets[q + 1] - offsets[q]


@wp.kernel
def grid_slots_kernel(grid: wp.uint64, slots: wp.array(dtype=wp.int32)):
    """The scatter pass's slots in the hash grid's order (its cells'), the order queries run in."""
    tid = wp.tid()
    slots[tid] = wp.hash_grid_point_id(grid, tid)


@wp.kernel
def gather_vec3(src: wp.array(dtype=wp.vec3), index: wp.array(dtype=wp.int32), dst: wp.array(dtype=wp.vec3)):
    """dst[g] = src[index[g]]: the irradiance in the scatter pass's point order."""
    g = wp.tid()
    dst[g] = src[index[g]]


# --------------------------------------------------------------------------- camera
@wp.func
def environment_radiance(dome: DomeMap, d: wp.vec3) -> wp.vec3:
    """The dome's latlong radiance along world direction d, bilinear, wrapping in longitude
    (OpenEXR latlong convention; lights.latlong_coordinates)."""
    h = dome.image.shape[0]
    w = dome.image.shape[1]
    q = dome.world_to_dome * d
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
    top = (1.0 - fx) * dome.image[ya, xa] + fx * dome.image[ya, xb]
    bottom = (1.0 - fx) * dome.image[yb, xa] + fx * dome.image[yb, xb]
    return (1.0 - fy) * top + fy * bottom


@wp.func
def target_radiance(targets: TargetArrays, o: wp.vec3, d: wp.vec3) -> wp.vec3:
    """Radiance of the lights a ray (o, d) sees (lights.SpecularTargets): a sun disc when d is within its
    half angle, a sphere it intersects, a rectangle it meets from the emitting (-Z) side."""
    out = wp.vec3(0.0)
    for k in range(targets.kind.shape[0]):
        centre = targets.centre[k]
        if targets.kind[k] == 0:
            if wp.dot(d, centre) >= targets.param[k]:
                out = out + targets.radiance[k]
        elif targets.kind[k] == 1:
            oc = o - centre
            b = wp.dot(oc, d)
            disc = b * b - (wp.dot(oc, oc) - targets.param[k] * targets.param[k])
            if disc >= 0.0 and -b + wp.sqrt(disc) > 0.0:
                out = out + targets.radiance[k]
        else:
            u = targets.u[k]
            v = targets.v[k]
            z = wp.normalize(wp.cross(u, v))  # the light's +Z; it emits along -Z
            dz = wp.dot(d, z)
            if dz > 0.0:
                t = wp.dot(centre - o, z) / dz
                if t > 0.0:
                    q = o + t * d - centre
                    a = wp.dot(q, u) / wp.dot(u, u)
                    c = wp.dot(q, v) / wp.dot(v, v)
                    if wp.abs(a) <= 1.0 and wp.abs(c) <= 1.0:
                        out = out + targets.radiance[k]
    return out


@wp.func
def pixel_ray(cam: CameraView, tid: int):
    """Origin and unit direction of the ray through pixel tid's centre: window point
    (x, y) = lo + ((i + 0.5) / W, 1 - (j + 0.5) / H) (hi - lo) on the unit-distance plane from the eye
    (perspective) or on the camera plane along -back (orthographic)."""
    i = tid % cam.width
    j = tid // cam.width
    x = cam.lo[0] + (float(i) + 0.5) / float(cam.width) * (cam.hi[0] - cam.lo[0])
    y = cam.hi[1] - (float(j) + 0.5) / float(cam.height) * (cam.hi[1] - cam.lo[1])
    o = cam.eye
    d = wp.normalize(x * cam.right + y * cam.up - cam.back)
    if cam.orthographic != 0:
        o = cam.eye + x * cam.right + y * cam.up
        d = wp.normalize(-cam.back)
    return o, d


@wp.func
def ggx_specular(f0: wp.vec3, roughness: float, n: wp.vec3, v: wp.vec3, to_light: wp.vec3) -> wp.vec3:
    """The specular lobe's BRDF F D G / (4 cos_l cos_v): GGX D with alpha = roughness^2, Smith-Schlick G
    with k = (roughness + 1)^2 / 8, Schlick F from f0 (as UsdPreviewSurface's reference shading)."""
    h = wp.normalize(to_light + v)
    nh = wp.max(wp.dot(n, h), 0.0)
    nl = wp.max(wp.dot(n, to_light), 1.0e-6)
    nv = wp.max(wp.dot(n, v), 1.0e-6)
    r = wp.max(roughness, MIN_ROUGHNESS)
    a2 = r * r * r * r
    q = nh * nh * (a2 - 1.0) + 1.0
    dist = a2 / (wp.pi * q * q)
    k = (r + 1.0) * (r + 1.0) / 8.0
    geom = nl / (nl * (1.0 - k) + k) * nv / (nv * (1.0 - k) + k)
    f = f0 + (wp.vec3(1.0) - f0) * wp.pow(1.0 - wp.max(wp.dot(v, h), 0.0), 5.0)
    return f * (dist * geom / (4.0 * nl * nv))


@wp.func
def ordinary_radiance(surface: Surface, looks: Looks, em: EmitterArrays, far: float, face: int, bu: float,
                      bv: float, face_normal: wp.vec3, p: wp.vec3, d: wp.vec3) -> wp.vec3:
    """An ordinary surface seen along d at p (docs/design.md section 5.6):
    L = emissive + sum_emitters V E_k (base (1 - metallic) / pi + f_spec(l_k, v)), E_k the emitter's
    irradiance emission max(0, n . l) falloff, base the diffuse colour (times its texture and the
    points' colour), f_spec :func:`ggx_specular` with f0 blended to base by metallic."""
    i0 = surface.indices[face * 3 + 0]
    i1 = surface.indices[face * 3 + 1]
    i2 = surface.indices[face * 3 + 2]
    w = 1.0 - bu - bv
    m = surface.material[i0]
    n = wp.normalize(bu * surface.normal[i0] + bv * surface.normal[i1] + w * surface.normal[i2])
    ng = wp.normalize(face_normal)
    if wp.dot(ng, d) > 0.0:  # shade the side facing the ray
        ng = -ng
    if wp.dot(n, ng) < 0.0:
        n = -n
    base = looks.diffuse[m]
    t = looks.diffuse_tex[m]
    if t >= 0:
        texel_value = sample_texture(looks, t, hit_st(surface, looks, face, bu, bv))
        c = looks.diffuse_channel[m]
        if c < 0:
            base = wp.cw_mul(base, wp.vec3(texel_value[0], texel_value[1], texel_value[2]))
        else:
            base = base * texel_value[c]
    if looks.use_color[m] != 0:
        base = wp.cw_mul(base, bu * looks.color[i0] + bv * looks.color[i1] + w * looks.color[i2])
    metal = looks.metallic[m]
    f0 = (1.0 - metal) * looks.f0[m] + metal * base
    diffuse = base * ((1.0 - metal) / wp.pi)
    v = -d
    origin = p + surface.eps * ng
    colour = looks.emissive[m]
    for k in range(em.kind.shape[0]):
        to_light, falloff, max_t = emitter_geometry(em, k, p, far)
        cos = wp.dot(n, to_light)
        if cos <= 0.0 or falloff <= 0.0 or wp.dot(ng, to_light) <= 0.0:
            continue
        if em.kind[k] != 0:
            max_t = wp.length(em.where[k] - origin)
        if unblocked(surface, looks, origin, to_light, max_t):
            brdf = diffuse + ggx_specular(f0, looks.roughness[m], n, v, to_light)
            colour = colour + wp.cw_mul(brdf, em.emission[k]) * (cos * falloff)
    return colour


@wp.func
def subedit_radiance(surface: Surface, b: wp.array(dtype=wp.vec3), face: int, bu: float, bv: float,
                     n: wp.vec3, cos_o: float) -> wp.vec3:
    """Ft(theta_o)/Ft(0) B(hit), B interpolated with the hit's barycentrics (step 4)."""
    i0 = surface.indices[face * 3 + 0]
    i1 = surface.indices[face * 3 + 1]
    i2 = surface.indices[face * 3 + 2]
    eta = surface.ior[surface.material[i0]]
    return fresnel_ratio(cos_o, eta) * (bu * b[i0] + bv * b[i1] + (1.0 - bu - bv) * b[i2])


@wp.func
def shading_normal(surface: Surface, face: int, bu: float, bv: float, d: wp.vec3):
    """The interpolated normal facing the ray d and its cosine with -d (flipped when seen from behind)."""
    i0 = surface.indices[face * 3 + 0]
    i1 = surface.indices[face * 3 + 1]
    i2 = surface.indices[face * 3 + 2]
    n = wp.normalize(bu * surface.normal[i0] + bv * surface.normal[i1] + (1.0 - bu - bv) * surface.normal[i2])
    cos_o = -wp.dot(n, d)
    if cos_o < 0.0:
        n = -n
        cos_o = -cos_o
    return n, cos_o


@wp.func
def seen_radiance(surface: Surface, looks: Looks, b: wp.array(dtype=wp.vec3), em: EmitterArrays, far: float,
                  face: int, bu: float, bv: float, face_normal: wp.vec3, p: wp.vec3, d: wp.vec3) -> wp.vec3:
    """What a mirror ray sees at a hit: an ordinary surface shaded, a SubEdit one's Ft/Ft(0) B (one bounce)."""
    if looks.kind[surface.material[surface.indices[face * 3]]] == ORDINARY:
        return ordinary_radiance(surface, looks, em, far, face, bu, bv, face_normal, p, d)
    n, cos_o = shading_normal(surface, face, bu, bv, d)
    return subedit_radiance(surface, b, face, bu, bv, n, cos_o)


@wp.func
def mirror_ray(surface: Surface, m: int, n: wp.vec3, cos_o: float, face_normal: wp.vec3, p: wp.vec3, d: wp.vec3):
    """Fr(theta_o) at a SubEdit hit p of material m (shading normal n) and the mirror ray: its origin,
    offset off the face to the side it leaves, and its direction r = d + 2 cos_o n."""
    fr = fresnel_outside(cos_o, surface.ior[m])
    r = d + 2.0 * cos_o * n
    return fr, p + surface.eps * face_normal * wp.sign(wp.dot(face_normal, r)), r


@wp.func
def shade_hit(surface: Surface, looks: Looks, b: wp.array(dtype=wp.vec3), em: EmitterArrays, far: float,
              targets: TargetArrays, dome: DomeMap, face: int, bu: float, bv: float, face_normal: wp.vec3,
              p: wp.vec3, d: wp.vec3, f2: int, mirror_hit: wp.vec3, mirror_normal: wp.vec3) -> wp.vec3:
    """Ft(theta_o)/Ft(0) B + Fr(theta_o) L(reflected) where ray direction d hits a SubEdit ``face`` at p,
    barycentrics (bu, bv) (docs/design.md section 5 step 4): B and the shading normal interpolated; the
    mirror ray (its face ``f2``, (bu, bv, t) and normal from :func:`camera_trace_kernel`) sees the targets and
    the dome, or the surface it hits (:func:`seen_radiance`). An ordinary surface is shaded by
    :func:`ordinary_radiance` (section 5.6)."""
    m = surface.material[surface.indices[face * 3]]
    if looks.kind[m] == ORDINARY:
        return ordinary_radiance(surface, looks, em, far, face, bu, bv, face_normal, p, d)
    n, cos_o = shading_normal(surface, face, bu, bv, d)
    colour = subedit_radiance(surface, b, face, bu, bv, n, cos_o)
    if f2 != NOT_TRACED:
        fr, origin, r = mirror_ray(surface, m, n, cos_o, face_normal, p, d)
        if f2 >= 0:
            colour = colour + fr * seen_radiance(surface, looks, b, em, far, f2, mirror_hit[0], mirror_hit[1],
                                                 mirror_normal, origin + mirror_hit[2] * r, r)
        elif f2 == MISSED:
            spec = target_radiance(targets, origin, r)
            if dome.present != 0:
                spec = spec + environment_radiance(dome, r)
            colour = colour + fr * spec
    return colour


@wp.func
def depth_per_t(cam: CameraView, d: wp.vec3) -> float:
    """View depth per unit of ray parameter along the pixel ray d (d . forward): the clipping range's
    planes lie at t = near / depth_per_t and far / depth_per_t."""
    return wp.dot(d, -wp.normalize(cam.back))


@wp.kernel
def camera_trace_kernel(surface: Surface, looks: Looks, far: float, cam: CameraView, first: int, hits: CameraHits):
    """The ray through pixel tid's centre, clipped to [near, far] in view depth, through cut-outs, and at a
    SubEdit hit with Fr(theta_o) > 0 its mirror ray (docs/design.md section 5 step 4), into ``hits``.
    Pixel tid + ``first`` (a tile of the image, kernels.tiling). The rays are traced in the kernel's body,
    not a function: on the CPU every call copies the Surface and Looks records (1.5 KB)."""
    tid = wp.tid() + first
    o, d = pixel_ray(cam, tid)
    per_t = depth_per_t(cam, d)
    t0 = cam.near / per_t
    hit, t, face, bu, bv, ng = False, float(0.0), int(-1), float(0.0), float(0.0), wp.vec3(0.0)
    if looks.cutouts == 0:  # trace's first case inline: through a function the query is 10 % slower on the CPU
        q = wp.mesh_query_ray(surface.mesh, o + t0 * d, d, cam.far / per_t - t0)
        hit, t, face, bu, bv, ng = bool(q.result), float(q.t), int(q.face), float(q.u), float(q.v), wp.vec3(q.normal)
    else:
        hit, t, face, bu, bv, ng = trace(surface, looks, o + t0 * d, d, cam.far / per_t - t0)
    f2 = NOT_TRACED
    if not hit:
        face = MISSED
    elif face >= 0:
        m = surface.material[surface.indices[face * 3]]
        if looks.kind[m] != ORDINARY:
            n, cos_o = shading_normal(surface, face, bu, bv, d)
            fr, origin, r = mirror_ray(surface, m, n, cos_o, ng, o + (t0 + t) * d, d)
            if fr > 0.0:
                hit2, t2, f2, u2, v2, n2 = trace(surface, looks, origin, r, far)
                if not hit2:
                    f2 = MISSED
                hits.mirror_hit[tid] = wp.vec3(u2, v2, t2)
                hits.mirror_normal[tid] = n2
    hits.face[tid] = face
    hits.hit[tid] = wp.vec3(bu, bv, t)
    hits.normal[tid] = ng
    hits.mirror_face[tid] = f2


@wp.kernel
def camera_shade_kernel(surface: Surface, looks: Looks, b: wp.array(dtype=wp.vec3), em: EmitterArrays, far: float,
                        cam: CameraView, targets: TargetArrays, dome: DomeMap, hits: CameraHits, first: int,
                        out: wp.array(dtype=wp.vec3), alpha: wp.array(dtype=float)):
    """Pixel = Ft(theta_o)/Ft(0) B(hit) + Fr(theta_o) L(reflected) (docs/design.md section 5 step 4), or an
    ordinary surface's radiance (section 5.6), at pixel tid's hits (:func:`camera_trace_kernel`; no ray
    traced but an ordinary surface's shadow rays); rays that miss show the dome (background on) or
    black, with alpha 0. Pixel tid + ``first``."""
    tid = wp.tid() + first
    o, d = pixel_ray(cam, tid)
    face = hits.face[tid]
    colour = wp.vec3(0.0)
    a = float(0.0)
    if face >= 0:
        h = hits.hit[tid]
        p = o + (cam.near / depth_per_t(cam, d) + h[2]) * d  # camera_trace_kernel's hit point, to the bit
        f2 = hits.mirror_face[tid]
        mirror_hit = wp.vec3(0.0)
        mirror_normal = wp.vec3(0.0)
        if f2 >= 0:  # read only where written
            mirror_hit = hits.mirror_hit[tid]
            mirror_normal = hits.mirror_normal[tid]
        colour = shade_hit(surface, looks, b, em, far, targets, dome, face, h[0], h[1], hits.normal[tid], p, d, f2,
                           mirror_hit, mirror_normal)
        a = 1.0
    elif face == MISSED and dome.present != 0 and dome.background != 0:
        colour = environment_radiance(dome, d)
    out[tid] = colour
    alpha[tid] = a
