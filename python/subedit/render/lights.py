"""UsdLux lights (:class:`subedit.usd.scene.Light`) as what the renderer's kernels evaluate.

Irradiance (docs/design.md section 5 step 2) needs ``E = int L V cos`` at every shading point. Each
light becomes a fixed, deterministic set of **emitters**, so the irradiance kernel is one loop
of shadow rays and the same scene always renders the same image:

* ``distant``: one directional emitter carrying the illuminance ``E`` (``scene.Light``).
* ``point``: one point emitter of intensity ``I`` (``E = I cos / d^2``).
* ``sphere`` (radius > 0) and ``rect``: ``area_samples`` area emitters on the light's surface,
  each ``L dA`` with its own normal, ``dE = L dA cos_s cos_l / d^2`` (``cos_l`` clipped at 0, so
  only the side of the light facing the point emits). Sphere samples lie on a Fibonacci
  lattice, rectangle samples at the centres of a square-ish grid of equal cells. A rect light's
  ``texture`` multiplies ``L`` per cell (area-averaged by OpenImageIO's resize); ``s`` runs along
  the light's +X, ``t`` along +Y (the image's top row at +Y), the light emits along its -Z.
* ``dome``: ``dome_samples`` directional emitters on a Fibonacci sphere, each
  ``L(w_k) 4 pi / K`` (uniform solid angle per sample), so ``E = sum_k L_k V_k max(0, n . w_k)
  4 pi / K``. ``L`` is the latlong texture (OpenEXR convention, as UsdLux's DomeLight: +Y the top
  pole, longitude 0 along +Z and pi/2 along +X, pixel x from longitude +pi to -pi) resized to
  about one texel per sample, times the light's emission; the light's transform rotates the dome.

Mirror reflection (``ior > 1``) and the camera's background need radiance along a ray instead:
:class:`SpecularTargets` holds the sun discs of distant lights with an ``angle`` (radiance
``E / Omega``), spheres and rectangles (mean radiance), and :class:`Environment` the dome's
latlong image.
"""

from __future__ import annotations

import math
import os
import stat
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io import limits

#: Emitter kinds of the irradiance kernel.
DIRECTIONAL, POINT, AREA = 0, 1, 2

#: Specular target kinds of the camera kernel.
DISC, SPHERE, RECT = 0, 1, 2

#: Largest latlong image kept for the camera pass (background and reflections), in texels wide.
ENVIRONMENT_WIDTH = 1024


@dataclass(frozen=True)
class Emitters:
    """Emitter arrays for the irradiance kernel (float32, one row per emitter).

    ``kind`` (M,) int32; ``where`` (M, 3) the direction photons travel (directional) or the
    position (point, area); ``normal`` (M, 3) the emitting side's normal (area only);
    ``emission`` (M, 3): illuminance, intensity or ``L dA``.
    """

    kind: np.ndarray
    where: np.ndarray
    normal: np.ndarray
    emission: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)


@dataclass(frozen=True)
class SpecularTargets:
    """Lights a mirror ray can see: ``kind`` (M,), ``centre`` (M, 3) (direction towards a sun disc),
    ``u``/``v`` (M, 3) a rectangle's half-extent vectors, ``param`` (M,) cos of a disc's half angle or
    a sphere's radius, ``radiance`` (M, 3)."""

    kind: np.ndarray
    centre: np.ndarray
    u: np.ndarray
    v: np.ndarray
    param: np.ndarray
    radiance: np.ndarray


@dataclass(frozen=True)
class Environment:
    """The dome seen along rays: ``image`` (H, W, 3) radiance (texture times emission) and
    ``world_to_dome`` (3, 3) rotating world directions (row vectors) into the dome's frame."""

    image: np.ndarray
    world_to_dome: np.ndarray


def fibonacci_sphere(count: int) -> np.ndarray:
    """``count`` unit vectors of near-equal spacing (the Fibonacci lattice), deterministic."""
    k = np.arange(count) + 0.5
    y = 1.0 - 2.0 * k / count
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=1)


def latlong_direction(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Dome-frame unit directions of latlong image coordinates ``x, y`` in [0, 1] (OpenEXR convention)."""
    lon = math.pi - 2.0 * math.pi * np.asarray(x)
    lat = 0.5 * math.pi - math.pi * np.asarray(y)
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)


def latlong_coordinates(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`latlong_direction`: image coordinates in [0, 1] of dome-frame directions."""
    d = np.asarray(d, dtype=np.float64)
    lon = np.arctan2(d[..., 0], d[..., 2])
    lat = np.arcsin(np.clip(d[..., 1], -1.0, 1.0))
    return (math.pi - lon) / (2.0 * math.pi), (0.5 * math.pi - lat) / math.pi


#: Light textures read, by file (and its size and modification time) and the size asked, most recent
#: last: a light whose transform is animated (a turning dome) derives its emitters again every frame
#: (render.shot.LightCache) and reads its texture once.
_TEXTURES: OrderedDict[tuple, np.ndarray] = OrderedDict()
#: How many light textures :data:`_TEXTURES` keeps.
TEXTURE_CACHE = 8


def read_texture(path: str, width: int | None = None, height: int | None = None) -> np.ndarray:
    """An RGB float image (H, W, 3, read-only) through OpenImageIO, resized (area-filtered) when asked;
    read once while the file keeps its size and modification time (:data:`_TEXTURES`)."""
    st = _texture_stat(path)
    key = (os.path.realpath(path), st.st_mtime_ns, st.st_size, width, height)
    image = _TEXTURES.get(key)
    if image is None:
        image = _read_texture(path, width, height)
        image.setflags(write=False)
        _TEXTURES[key] = image
        while len(_TEXTURES) > TEXTURE_CACHE:
            _TEXTURES.popitem(last=False)
    else:
        _TEXTURES.move_to_end(key)
    return image


def _texture_stat(path: str) -> os.stat_result:
    """The light texture's ``stat``; :class:`InputError` unless it is a regular file (a FIFO or a device
    would block the reader or never end: design 6.5)."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise InputError(f"{path}: cannot read light texture ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: cannot read light texture (not a regular file)")
    return st


def _read_texture(path: str, width: int | None, height: int | None) -> np.ndarray:
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(path)
    if buf.has_error or buf.spec().nchannels < 1:
        raise InputError(f"{path}: cannot read light texture ({buf.geterror().strip() or 'no channels'})")
    spec = buf.spec()
    # The whole source is decoded, even to be resized: bound it before it is read (design 6.5).
    limits.check_image_size(spec.width, spec.height, 4.0 * spec.nchannels, f"{path}: light texture")
    if width and height and (spec.width, spec.height) != (width, height):
        roi = oiio.ROI(0, width, 0, height, 0, 1, 0, spec.nchannels)
        buf = oiio.ImageBufAlgo.resize(buf, roi=roi)
    pixels = np.asarray(buf.get_pixels(oiio.FLOAT), dtype=np.float32).reshape(buf.spec().height, buf.spec().width, -1)
    if pixels.shape[2] == 1:
        pixels = np.repeat(pixels, 3, axis=2)
    return pixels[..., :3]


def _texture_shape(path: str) -> tuple[int, int]:
    import OpenImageIO as oiio

    _texture_stat(path)
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise InputError(f"{path}: cannot read light texture ({oiio.geterror().strip()})")
    spec = inp.spec()
    inp.close()
    return spec.width, spec.height


def _rotation(m: np.ndarray) -> np.ndarray:
    """The orthonormal rotation of a row-vector world matrix (scale and shear removed)."""
    u, _, vt = np.linalg.svd(m[:3, :3])
    return u @ vt


def _grid(count: int) -> tuple[int, int]:
    nx = max(1, int(round(math.sqrt(count))))
    return nx, max(1, int(math.ceil(count / nx)))


def dome_radiance(light, directions: np.ndarray, texels: int | None = None) -> np.ndarray:
    """Radiance (N, 3) of a dome light along world ``directions`` (N, 3) (towards the sky), from its
    texture resized to about ``texels`` texels (nearest texel), or its constant emission."""
    if not light.texture:
        return np.broadcast_to(light.emission, (len(directions), 3)).astype(np.float64)
    w, h = _texture_shape(light.texture)
    if texels:
        h = max(1, min(h, int(round(math.sqrt(texels / 2.0)))))
        w = 2 * h
    image = read_texture(light.texture, w, h)
    local = directions @ _rotation(light.transform).T  # world -> dome frame (row vectors)
    x, y = latlong_coordinates(local)
    ix = np.clip((x * image.shape[1]).astype(int), 0, image.shape[1] - 1)
    iy = np.clip((y * image.shape[0]).astype(int), 0, image.shape[0] - 1)
    return image[iy, ix].astype(np.float64) * light.emission


def _sphere_emitters(light, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    unit = fibonacci_sphere(count)
    m = light.transform
    pos = (unit * light.radius) @ m[:3, :3] + m[3, :3]
    nrm = unit @ np.linalg.inv(m[:3, :3]).T
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    area = 4.0 * math.pi * light.radius**2 * abs(np.linalg.det(m[:3, :3])) ** (2.0 / 3.0)
    return pos, nrm, np.tile(light.emission * (area / count), (count, 1))


def _rect_cells(light, count: int) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Cell centres (world), the emitting normal, the world area of a cell and the texture per cell."""
    nx, ny = _grid(count)
    sx = (np.arange(nx) + 0.5) / nx
    sy = (np.arange(ny) + 0.5) / ny
    ss, tt = np.meshgrid(sx, sy)  # row 0 at t = low (-Y)
    local = np.stack([(ss.ravel() - 0.5) * light.width, (tt.ravel() - 0.5) * light.height,
                      np.zeros(ss.size)], axis=1)
    m = light.transform
    pos = local @ m[:3, :3] + m[3, :3]
    normal = -m[2, :3] / np.linalg.norm(m[2, :3])
    area = float(np.linalg.norm(np.cross(m[0, :3] * light.width, m[1, :3] * light.height)))
    tex = np.ones((ss.size, 3))
    if light.texture:
        image = read_texture(light.texture, nx, ny)  # image row 0 is the top (+Y)
        tex = image[::-1].reshape(-1, 3).astype(np.float64)
    return pos, normal, area / (nx * ny), tex


def emitters(lights, dome_samples: int = 128, area_samples: int = 16) -> Emitters:
    """The emitters of ``lights`` (module notes)."""
    kind, where, normal, emission = [], [], [], []

    def add(k: int, w, n, e) -> None:
        w = np.atleast_2d(w)
        kind.append(np.full(len(w), k, np.int32))
        where.append(w)
        normal.append(np.broadcast_to(n, w.shape))
        emission.append(np.broadcast_to(e, w.shape))

    for lt in lights:
        if lt.kind == "distant":
            add(DIRECTIONAL, lt.direction, (0.0, 0.0, 0.0), lt.emission)
        elif lt.kind == "point":
            add(POINT, lt.position, (0.0, 0.0, 0.0), lt.emission)
        elif lt.kind == "sphere":
            pos, nrm, e = _sphere_emitters(lt, area_samples)
            add(AREA, pos, nrm, e)
        elif lt.kind == "rect":
            pos, nrm, cell, tex = _rect_cells(lt, area_samples)
            add(AREA, pos, nrm, tex * lt.emission * cell)
        elif lt.kind == "dome":
            up = fibonacci_sphere(dome_samples)  # towards the sky
            radiance = dome_radiance(lt, up, texels=dome_samples)
            add(DIRECTIONAL, -up, (0.0, 0.0, 0.0), radiance * (4.0 * math.pi / dome_samples))
    if not kind:
        none = np.zeros((0, 3), np.float32)
        return Emitters(kind=np.zeros(0, np.int32), where=none, normal=none, emission=none)

    def rows(parts: list) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate(parts), np.float32)

    return Emitters(kind=np.concatenate(kind), where=rows(where), normal=rows(normal), emission=rows(emission))


def specular_targets(lights) -> SpecularTargets:
    """Sun discs, spheres and rectangles a mirror ray can hit (module notes)."""
    rows = []
    zero = np.zeros(3)
    for lt in lights:
        if lt.kind == "distant" and lt.angle > 0:
            half = math.radians(lt.angle) / 2.0
            solid = 2.0 * math.pi * (1.0 - math.cos(half))
            rows.append((DISC, -lt.direction, zero, zero, math.cos(half), lt.emission / solid))
        elif lt.kind == "sphere":
            scale = abs(np.linalg.det(lt.transform[:3, :3])) ** (1.0 / 3.0)
            rows.append((SPHERE, lt.position, zero, zero, lt.radius * scale, lt.emission))
        elif lt.kind == "rect":
            m = lt.transform
            mean = read_texture(lt.texture).reshape(-1, 3).mean(axis=0) if lt.texture else np.ones(3)
            rows.append((RECT, lt.position, m[0, :3] * lt.width / 2, m[1, :3] * lt.height / 2, 0.0,
                         lt.emission * mean))
    kind, centre, u, v, param, radiance = zip(*rows, strict=True) if rows else ((),) * 6

    def vec3(col: tuple) -> np.ndarray:
        return np.array(col, np.float32).reshape(-1, 3)

    return SpecularTargets(kind=np.array(kind, np.int32), centre=vec3(centre), u=vec3(u), v=vec3(v),
                           param=np.array(param, np.float32), radiance=vec3(radiance))


def environment(lights, max_width: int = ENVIRONMENT_WIDTH) -> Environment | None:
    """The first dome light's latlong radiance for the camera pass, or None without a dome."""
    dome = next((lt for lt in lights if lt.kind == "dome"), None)
    if dome is None:
        return None
    if dome.texture:
        w, h = _texture_shape(dome.texture)
        if w > max_width:
            w, h = max_width, max(1, max_width // 2)
        image = read_texture(dome.texture, w, h) * dome.emission.astype(np.float32)
    else:
        image = np.broadcast_to(dome.emission.astype(np.float32), (1, 2, 3)).copy()
    return Environment(image=np.ascontiguousarray(image, np.float32),
                       world_to_dome=_rotation(dome.transform).T.astype(np.float32))
