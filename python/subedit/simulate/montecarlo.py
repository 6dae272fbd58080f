"""Monte Carlo simulation of pencil beams on heterogeneous slabs, in Warp kernels (CPU and CUDA).

One thread traces one photon of one colour channel (analog transport: a photon is absorbed,
not weighted):

* it enters at its beam's pixel centre at normal incidence; with ``ior > 1`` it is specularly
  reflected with probability ``((n - 1) / (n + 1))^2`` (the capture holds only the diffuse part);
* inside, delta (Woodcock) tracking against the channel's majorant ``sigma_t_max`` samples free
  paths ``s = -ln(1 - xi) / sigma_t_max``; at a tentative collision the voxel's ``sigma_t`` makes
  it real with probability ``sigma_t / sigma_t_max``, and a real collision scatters with
  probability ``sigma_s / sigma_t`` (Henyey-Greenstein phase, parameter ``g``) or absorbs;
* at the top face it is reflected with the unpolarised Fresnel reflectance (total internal
  reflection included) or leaves; at the bottom (``z = depth``) the black backing takes it.

Exits through the top face within ``max_radius`` of the beam are counted in the pixel they
leave through. Tallies are integer atomics, so results are bit-identical for a given seed,
device and photon count whatever the thread order. ``Rd = count / (photons h^2)`` in 1/mm^2.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import capture
from ..kernels.device import resolve_device, wp
from ..kernels.optics import fresnel_reflectance
from .volumes import Volume

# Nothing differentiates the simulator: no adjoint kernels, which would double what LLVM (CPU) and NVRTC (CUDA) compile
# (docs/design.md section 8).
wp.set_module_options({"enable_backward": False})

# Per (beam, channel) outcome counters; they add up to the photons launched.
SPECULAR = wp.constant(0)
REFLECTED = wp.constant(1)
TRANSMITTED = wp.constant(2)
ABSORBED = wp.constant(3)
LOST = wp.constant(4)
OUTCOMES = ("specular", "reflected", "transmitted", "absorbed", "lost")

#: Photons per kernel launch: enough to fill a GPU, few enough to keep tallies small.
PHOTONS_PER_LAUNCH = 1 << 24


@wp.func
def sample_hg_cosine(g: float, xi: float) -> float:
    """Cosine of the Henyey-Greenstein scattering angle by inversion of its CDF."""
    if wp.abs(g) < 1.0e-3:
        return 2.0 * xi - 1.0
    t = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi)
    return wp.clamp((1.0 + g * g - t * t) / (2.0 * g), -1.0, 1.0)


@wp.func
def scatter_direction(d: wp.vec3, cos_t: float, phi: float) -> wp.vec3:
    """Turn unit direction ``d`` by polar angle ``acos(cos_t)`` and azimuth ``phi``."""
    sin_t = wp.sqrt(wp.max(0.0, 1.0 - cos_t * cos_t))
    # An orthonormal frame around d (Duff et al. 2017, branchless).
    sign = wp.where(d[2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + d[2])
    b = d[0] * d[1] * a
    t1 = wp.vec3(1.0 + sign * d[0] * d[0] * a, sign * b, -sign * d[0])
    t2 = wp.vec3(b, sign + d[1] * d[1] * a, -d[1])
    return wp.normalize(sin_t * (wp.cos(phi) * t1 + wp.sin(phi) * t2) + cos_t * d)


@wp.func
def voxel_index(p: float, size: float, n: int) -> int:
    """Voxel holding coordinate ``p``, clamped: the edge voxels extend beyond the grid."""
    return wp.clamp(int(wp.floor(p / size)), 0, n - 1)


@wp.kernel
def trace_photons(
    beams: wp.array2d(dtype=wp.int32),          # (B, 2) beam pixels (x, y)
    beam_image: wp.array(dtype=wp.int32),       # (B,) image of the batch each beam belongs to
    beam_seed: wp.array2d(dtype=wp.int32),      # (B, 3) RNG seed per beam and channel
    photons: int,                               # photons per beam and channel
    sigma_t: wp.array4d(dtype=float),           # (nz, ny, nx, 3) extinction, 1/mm
    albedo: wp.array4d(dtype=float),            # (nz, ny, nx, 3) sigma_s / sigma_t
    majorant: wp.array(dtype=float),            # (3,) max sigma_t per channel
    voxel: wp.vec3,                             # voxel size (dx, dy, dz), mm
    g: float,
    ior: float,
    pitch: float,
    width: int,
    height: int,
    max_radius: float,
    lateral_limit: float,                       # photons farther from their beam are lost, mm
    max_steps: int,
    counts: wp.array4d(dtype=wp.int32),         # (images, H, W, 3) exits per pixel
    outcomes: wp.array3d(dtype=wp.int32),       # (B, 3, 5) outcome counters
    steps: wp.array(dtype=wp.int64),            # (1,) tentative collisions, for throughput
):
    tid = wp.tid()
    b = tid // (3 * photons)
    c = (tid // photons) % 3
    state = wp.rand_init(beam_seed[b, c], tid % photons)

    nz = sigma_t.shape[0]
    ny = sigma_t.shape[1]
    nx = sigma_t.shape[2]
    depth = float(nz) * voxel[2]
    bx = (float(beams[b, 0]) + 0.5) * pitch
    by = (float(beams[b, 1]) + 0.5) * pitch

    # Specular reflection at normal incidence, R0 = ((n - 1) / (n + 1))^2.
    r0 = (ior - 1.0) / (ior + 1.0)
    if wp.randf(state) < r0 * r0:
        wp.atomic_add(outcomes, b, c, SPECULAR, 1)
        return

    pos = wp.vec3(bx, by, 0.0)
    d = wp.vec3(0.0, 0.0, 1.0)
    mu_max = majorant[c]
    outcome = int(LOST)
    n = int(0)
    while n < max_steps:
        n += 1
        s = -wp.log(1.0 - wp.randf(state)) / mu_max
        if pos[2] + s * d[2] >= depth:
            outcome = TRANSMITTED  # into the black backing
            break
        if pos[2] + s * d[2] <= 0.0:
            pos = pos + (-pos[2] / d[2]) * d  # onto the top face
            pos = wp.vec3(pos[0], pos[1], 0.0)
            if wp.randf(state) < fresnel_reflectance(-d[2], ior):
                d = wp.vec3(d[0], d[1], -d[2])  # a fresh free path follows: exponential memorylessness
                continue
            outcome = REFLECTED
            break
        pos = pos + s * d
        if wp.max(wp.abs(pos[0] - bx), wp.abs(pos[1] - by)) > lateral_limit:
            break
        ix = voxel_index(pos[0], voxel[0], nx)
        iy = voxel_index(pos[1], voxel[1], ny)
        iz = voxel_index(pos[2], voxel[2], nz)
        if wp.randf(state) * mu_max >= sigma_t[iz, iy, ix, c]:
            continue  # null collision
        if wp.randf(state) >= albedo[iz, iy, ix, c]:
            outcome = ABSORBED
            break
        d = scatter_direction(d, sample_hg_cosine(g, wp.randf(state)), 6.283185307 * wp.randf(state))

    wp.atomic_add(steps, 0, wp.int64(n))
    wp.atomic_add(outcomes, b, c, outcome, 1)
    if outcome == REFLECTED:
        px = int(wp.floor(pos[0] / pitch))
        py = int(wp.floor(pos[1] / pitch))
        ddx = float(px - beams[b, 0]) * pitch
        ddy = float(py - beams[b, 1]) * pitch
        inside = px >= 0 and px < width and py >= 0 and py < height
        if inside and ddx * ddx + ddy * ddy <= max_radius * max_radius * (1.0 + 1.0e-6):
            wp.atomic_add(counts, beam_image[b], py, px, c, 1)


@dataclass
class BeamTallies:
    """Integer results of one batch: exit counts per image pixel and outcomes per beam and channel."""

    counts: np.ndarray     # (images, H, W, 3) int32
    outcomes: np.ndarray   # (B, 3, 5) int32, indexed by SPECULAR ... LOST
    steps: int
    seconds: float


@dataclass
class SimulationStats:
    """Totals of a simulation run, for reports and ``--json``."""

    images: int
    beams: int
    photons: int
    steps: int
    seconds: float
    device: str
    outcomes: dict

    @property
    def photons_per_second(self) -> float:
        """Photon walks per second of kernel time."""
        return self.photons / self.seconds if self.seconds > 0 else float("inf")

    @property
    def steps_per_second(self) -> float:
        """Tentative collisions (photon steps) per second of kernel time."""
        return self.steps / self.seconds if self.seconds > 0 else float("inf")

    def as_dict(self) -> dict:
        """JSON-ready summary."""
        return {"images": self.images, "beams": self.beams, "photons": self.photons, "steps": self.steps,
                "seconds": self.seconds, "photons_per_second": self.photons_per_second,
                "steps_per_second": self.steps_per_second, "device": self.device, "outcomes": self.outcomes}


class SlabSimulator:
    """A volume uploaded to one Warp device, ready to trace batches of beams."""

    def __init__(self, volume: Volume, pixel_pitch: float, width: int, height: int, max_radius: float,
                 device: str = "cpu", lateral_limit: float | None = None, max_steps: int = 1_000_000):
        self.volume, self.device = volume, resolve_device(device)
        self.pitch, self.width, self.height, self.max_radius = float(pixel_pitch), width, height, float(max_radius)
        self.lateral_limit = float(lateral_limit if lateral_limit is not None else 3.0 * max_radius)
        self.max_steps = int(max_steps)
        sigma_t = (volume.sigma_s + volume.sigma_a).astype(np.float32)
        with np.errstate(invalid="ignore", divide="ignore"):
            albedo = np.where(sigma_t > 0, volume.sigma_s / sigma_t, 0.0).astype(np.float32)
        self.sigma_t = wp.array(sigma_t, dtype=float, device=self.device)
        self.albedo = wp.array(albedo, dtype=float, device=self.device)
        self.majorant = wp.array(sigma_t.max(axis=(0, 1, 2)), dtype=float, device=self.device)

    def trace(self, beams: np.ndarray, beam_image: np.ndarray, images: int, photons: int, seed: int,
              beam_stream: np.ndarray | None = None) -> BeamTallies:
        """Trace ``photons`` per beam and channel for ``beams`` (B, 2), tallying into ``images`` images.

        ``beam_stream`` numbers the beams globally (default 0..B-1): a beam's photons depend only
        on the seed and its stream number, not on how beams are batched into launches.
        """
        beams = np.ascontiguousarray(beams, dtype=np.int32).reshape(-1, 2)
        stream = np.arange(len(beams)) if beam_stream is None else np.asarray(beam_stream)
        total = len(beams) * 3 * photons
        if total >= 2**31:
            raise ValueError(f"{total} photons in one launch; split the beams into batches")
        dev = self.device
        counts = wp.zeros((images, self.height, self.width, 3), dtype=wp.int32, device=dev)
        outcomes = wp.zeros((len(beams), 3, 5), dtype=wp.int32, device=dev)
        steps = wp.zeros(1, dtype=wp.int64, device=dev)
        vol = self.volume
        start = time.perf_counter()
        wp.launch(trace_photons, dim=total, device=dev, inputs=[
            wp.array(beams, dtype=wp.int32, device=dev),
            wp.array(np.ascontiguousarray(beam_image, dtype=np.int32), dtype=wp.int32, device=dev),
            wp.array(stream_seeds(seed, stream), dtype=wp.int32, device=dev),
            int(photons), self.sigma_t, self.albedo, self.majorant,
            wp.vec3(*vol.voxel_size), float(vol.g), float(vol.ior), self.pitch, self.width, self.height,
            self.max_radius, self.lateral_limit, self.max_steps, counts, outcomes, steps])
        # numpy() waits for the launch, so the time is the kernel's, not just its queueing.
        counts, outcomes, steps = counts.numpy(), outcomes.numpy(), int(steps.numpy()[0])
        return BeamTallies(counts=counts, outcomes=outcomes, steps=steps, seconds=time.perf_counter() - start)


def stream_seeds(seed: int, streams: np.ndarray) -> np.ndarray:
    """Independent RNG seeds ``(B, 3)`` per beam stream and channel (splitmix32-style integer hash)."""
    x = (np.asarray(streams, dtype=np.uint64)[:, None] * 3 + np.arange(3, dtype=np.uint64)) ^ np.uint64(seed)
    x = (x * np.uint64(0x9E3779B97F4A7C15)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    x ^= x >> np.uint64(29)
    x = (x * np.uint64(0xBF58476D1CE4E5B9)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    x ^= x >> np.uint64(32)
    return (x & np.uint64(0x7FFFFFFF)).astype(np.int32)


def counts_to_rd(counts: np.ndarray, photons: int, pixel_pitch: float) -> np.ndarray:
    """Exit counts to ``Rd`` in 1/mm^2: the fraction of a beam's photons per pixel area."""
    return (counts / (photons * pixel_pitch**2)).astype(np.float32)


def batches(groups: list[np.ndarray], photons: int, limit: int = PHOTONS_PER_LAUNCH) -> list[list[int]]:
    """Consecutive image indices whose beams together stay under ``limit`` photons per launch."""
    out: list[list[int]] = [[]]
    load = 0
    for i, group in enumerate(groups):
        cost = len(group) * 3 * photons
        if out[-1] and load + cost > limit:
            out.append([])
            load = 0
        out[-1].append(i)
        load += cost
    return [b for b in out if b]


@dataclass
class ImageResult:
    """One simulated capture image: its beams, ``Rd`` (H, W, 3) in 1/mm^2, outcomes (beams, 3, 5)."""

    beams: np.ndarray
    rd: np.ndarray
    outcomes: np.ndarray


def simulate_images(simulator: SlabSimulator, groups: list[np.ndarray], photons: int, seed: int):
    """Trace image groups of beams in launches of bounded size; yield ``(images, tallies)`` per launch.

    Beams are numbered globally in group order, so the result does not depend on batching.
    """
    first_beam = np.cumsum([0] + [len(group) for group in groups])
    for batch in batches(groups, photons):
        beams = np.concatenate([groups[i] for i in batch])
        image_of = np.concatenate([np.full(len(groups[i]), j, dtype=np.int32) for j, i in enumerate(batch)])
        stream = np.concatenate([np.arange(first_beam[i], first_beam[i + 1]) for i in batch])
        tallies = simulator.trace(beams, image_of, len(batch), photons, seed, beam_stream=stream)
        rd = counts_to_rd(tallies.counts, photons, simulator.pitch)
        ends = np.cumsum([len(groups[i]) for i in batch])
        images = [ImageResult(groups[i], rd[j], tallies.outcomes[end - len(groups[i]):end])
                  for j, (i, end) in enumerate(zip(batch, ends, strict=True))]
        yield images, tallies


def simulate_capture(volume: Volume, folder, width: int, height: int, pixel_pitch: float, max_radius: float,
                     photons: int = 10_000, beams: str | np.ndarray = capture.DEFAULT_BEAMS, seed: int = 0,
                     device: str = "cpu",
                     provenance: dict | None = None, progress: Callable[[int, int], None] | None = None
                     ) -> SimulationStats:
    """Simulate a capture of ``volume`` and write it to ``folder`` in the capture format.

    Beams (a :func:`subedit.capture.beam_pattern` spec or an ``(N, 2)`` array) are multiplexed
    into as few images as the ``2 rs`` rule allows; ``photons`` are traced per beam and channel.
    The manifest's ``simulator`` key records ``provenance`` plus the run's settings and totals.
    """
    if photons < 1:
        raise ValueError("photons must be at least 1")
    beam_array = capture.beam_pattern(width, height, beams) if isinstance(beams, str) else capture.as_beams(beams)
    groups = capture.plan_images(beam_array, max_radius, pixel_pitch)
    simulator = SlabSimulator(volume, pixel_pitch, width, height, max_radius, device=device)
    totals = np.zeros(5, dtype=np.int64)
    steps, seconds, done = 0, 0.0, 0
    meta = {**(provenance or {}), "photons_per_beam_and_channel": int(photons), "seed": int(seed),
            "device": str(simulator.device), "g": volume.g, "ior": volume.ior, "depth_mm": volume.depth,
            "voxel_size_mm": list(volume.voxel_size), "grid": list(volume.shape)}
    with capture.CaptureWriter(folder, width, height, pixel_pitch, max_radius, extra={"simulator": meta},
                               ior=volume.ior) as writer:
        for images, tallies in simulate_images(simulator, groups, photons, seed):
            for image in images:
                writer.add_image(image.beams, image.rd)
                totals += image.outcomes.sum(axis=(0, 1))
            steps, seconds, done = steps + tallies.steps, seconds + tallies.seconds, done + len(images)
            if progress:
                progress(done, len(groups))
        outcomes = {name: int(n) for name, n in zip(OUTCOMES, totals, strict=True)}
        meta["outcomes"] = outcomes
    return SimulationStats(images=len(groups), beams=len(beam_array), photons=int(totals.sum()), steps=steps,
                           seconds=seconds, device=str(simulator.device), outcomes=outcomes)
