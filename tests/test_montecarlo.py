"""The Monte Carlo slab simulator against independent theory, on the CPU device.

Statistical tolerances come from the photon count: an estimated fraction R of N analog photons
has standard error sqrt(R (1 - R) / N); assertions allow 4 standard errors (a false failure
once in ~16,000 runs, though runs are seeded and so repeat exactly) plus the reference's own
stated error.
"""

from __future__ import annotations

import numpy as np
import pytest
from subedit.model import analytic
from subedit.simulate import montecarlo as mc
from subedit.simulate.volumes import Volume

iad = pytest.importorskip("iadpython")


def slab(sigma_s, sigma_a, depth, g=0.0, ior=1.0, nx=1) -> Volume:
    """A homogeneous (or, with nx > 1, striped) slab of given coefficients; edges extend laterally."""
    s = np.broadcast_to(np.asarray(sigma_s, np.float32).reshape(1, 1, -1, 1), (1, 1, nx, 3))
    a = np.broadcast_to(np.asarray(sigma_a, np.float32).reshape(1, 1, -1, 1), (1, 1, nx, 3))
    return Volume(sigma_s=s, sigma_a=a, voxel_size=(1.0, 1.0, depth), g=g, ior=ior)


def fractions(volume: Volume, photons: int, seed: int = 1, beam=(0, 0)) -> tuple[np.ndarray, int]:
    """Outcome fractions (specular, reflected, transmitted, absorbed, lost) of one beam, all channels."""
    sim = mc.SlabSimulator(volume, pixel_pitch=1.0, width=1, height=1, max_radius=1.0, lateral_limit=1e9)
    tallies = sim.trace(np.array([beam]), np.array([0]), 1, photons, seed)
    total = tallies.outcomes.sum(axis=(0, 1))
    n = 3 * photons
    assert total.sum() == n  # every photon ends in exactly one outcome
    return total / n, n


def within(estimate: float, reference: float, n: int, reference_error: float = 0.0) -> bool:
    sigma = np.sqrt(max(reference * (1 - reference), 1e-12) / n)
    return abs(estimate - reference) <= 4 * sigma + reference_error


@pytest.mark.parametrize("ior,g,quad_pts", [(1.0, 0.0, 4), (1.4, 0.0, 16), (1.4, 0.8, 16)])
def test_thick_slab_reflectance_matches_adding_doubling(ior, g, quad_pts):
    """Total reflectance (specular + diffuse) of an optically thick slab, albedo 0.990099.

    iadpython's error is its angular quadrature: with 16 points at n = 1.4 it moves by < 3e-4
    when the points are doubled (index-matched it is converged at 4 points).
    """
    albedo = 0.990099
    f, n = fractions(slab(albedo, 1 - albedo, depth=1e4, g=g, ior=ior), photons=20000)
    reference = iad.Sample(a=albedo, b=1e4, g=g, n=ior, n_above=1.0, n_below=1.0, quad_pts=quad_pts).rt()[0]
    assert within(f[mc.SPECULAR] + f[mc.REFLECTED], reference, n, reference_error=3e-4)
    assert f[mc.TRANSMITTED] == 0 and f[mc.LOST] == 0
    if ior == 1.0:
        assert reference == pytest.approx(0.754, abs=1e-3)
        assert f[mc.SPECULAR] == 0
    else:
        assert within(f[mc.SPECULAR], ((ior - 1) / (ior + 1)) ** 2, n)


def test_finite_slab_reflectance_and_transmittance_match_adding_doubling():
    """An optically thin slab (b = 2, a = 0.9, g = 0.5), index-matched, black backing."""
    sigma_t, depth = 2.0, 1.0
    f, n = fractions(slab(0.9 * sigma_t, 0.1 * sigma_t, depth=depth, g=0.5), photons=20000)
    r, t = iad.Sample(a=0.9, b=sigma_t * depth, g=0.5, n=1.0, n_above=1.0, n_below=1.0).rt()[:2]
    assert within(f[mc.REFLECTED], r, n, 3e-4) and within(f[mc.TRANSMITTED], t, n, 3e-4)
    assert f[mc.REFLECTED] + f[mc.TRANSMITTED] + f[mc.ABSORBED] == pytest.approx(1.0, abs=1e-12)


def test_radial_profile_follows_the_dipole_far_from_the_source():
    """Rd(r) of a thick slab (sigma_s' = 2, sigma_a = 0.05 /mm) against Jensen et al.'s dipole.

    Beyond 6 transport mean free paths (r >= 3 mm) diffusion theory governs: the profile's decay
    rate must match the dipole's to within 5% (transport's asymptotic attenuation at this albedo
    differs from diffusion's sqrt(3 sigma_a sigma_t') by < 1%, the rest is the dipole's slowly
    converging near-field) on top of the fitted slope's statistical error; the amplitude
    within the classical dipole's known 20% near an index-matched boundary.
    """
    pitch, width, rs = 0.25, 49, 6.0
    sim = mc.SlabSimulator(slab(2.0, 0.05, depth=50.0), pixel_pitch=pitch, width=width, height=width, max_radius=rs)
    photons = 100000
    counts = sim.trace(np.array([[24, 24]]), np.array([0]), 1, photons, seed=3).counts[0].sum(axis=-1)
    yy, xx = np.mgrid[0:width, 0:width]
    radius = np.hypot(xx - 24, yy - 24) * pitch
    edges = np.arange(3.0, 6.01, 0.5)
    n = np.array([counts[(radius >= a) & (radius < b)].sum() for a, b in zip(edges[:-1], edges[1:], strict=True)])
    area = np.array([((radius >= a) & (radius < b)).sum() for a, b in zip(edges[:-1], edges[1:], strict=True)])
    measured = n / (3 * photons * area * pitch**2)
    dipole = np.array([analytic.dipole_rd(radius[(radius >= a) & (radius < b)], 2.0, 0.05).mean()
                       for a, b in zip(edges[:-1], edges[1:], strict=True)])
    centres = 0.5 * (edges[:-1] + edges[1:])
    weights = n  # Poisson: var(ln count) = 1 / count
    slope, _ = np.polyfit(centres, np.log(measured), 1, w=np.sqrt(weights))
    slope_dipole, _ = np.polyfit(centres, np.log(dipole), 1)
    x = centres - np.average(centres, weights=weights)
    slope_error = 1.0 / np.sqrt(np.sum(weights * x**2))
    assert abs(slope - slope_dipole) <= 0.05 * abs(slope_dipole) + 4 * slope_error
    assert np.all((measured / dipole > 0.8) & (measured / dipole < 1.2))


def test_exit_counts_agree_with_outcomes_and_are_deterministic():
    volume = slab([2.0, 1.0], [0.05, 0.3], depth=3.0, g=0.3, ior=1.3, nx=2)
    sim = mc.SlabSimulator(volume, pixel_pitch=0.5, width=8, height=6, max_radius=1e3)
    beams, image_of = np.array([[1, 1], [6, 4]]), np.array([0, 1])
    a = sim.trace(beams, image_of, 2, 3000, seed=7)
    b = sim.trace(beams, image_of, 2, 3000, seed=7)
    c = sim.trace(beams, image_of, 2, 3000, seed=8)
    assert np.array_equal(a.counts, b.counts) and np.array_equal(a.outcomes, b.outcomes) and a.steps == b.steps
    assert not np.array_equal(a.counts, c.counts)
    assert np.all(a.outcomes.sum(axis=-1) == 3000)
    # With a radius covering the sample, every diffuse exit over the sample lands in its beam's image.
    assert np.all(a.counts.sum(axis=(1, 2)) <= a.outcomes[:, :, mc.REFLECTED])


def test_batching_does_not_change_a_beams_photons():
    volume = slab(1.5, 0.1, depth=5.0)
    sim = mc.SlabSimulator(volume, pixel_pitch=0.5, width=10, height=10, max_radius=2.0)
    beams = np.array([[2, 2], [7, 7]])
    together = sim.trace(beams, np.array([0, 1]), 2, 2000, seed=4)
    alone = sim.trace(beams[1:], np.array([0]), 1, 2000, seed=4, beam_stream=np.array([1]))
    assert np.array_equal(together.counts[1], alone.counts[0])


def test_voxel_lookup_follows_the_grid():
    """Beams deep inside either half of a two-medium slab see that medium alone."""
    absorbing, clear = (0.5, 0.5), (1.0, 0.01)
    volume = Volume(sigma_s=np.array(absorbing[:1] + clear[:1], np.float32).reshape(1, 1, 2, 1).repeat(3, -1),
                    sigma_a=np.array(absorbing[1:] + clear[1:], np.float32).reshape(1, 1, 2, 1).repeat(3, -1),
                    voxel_size=(100.0, 100.0, 1e3))
    sim = mc.SlabSimulator(volume, pixel_pitch=1.0, width=200, height=1, max_radius=1.0, lateral_limit=40.0)
    tallies = sim.trace(np.array([[50, 0], [150, 0]]), np.array([0, 0]), 1, 10000, seed=5)
    reflect = tallies.outcomes[:, :, mc.REFLECTED].sum(axis=1) / 30000
    for (s, a), measured in zip((absorbing, clear), reflect, strict=True):
        ref = iad.Sample(a=s / (s + a), b=1e4, g=0.0, n=1.0, n_above=1.0, n_below=1.0).rt()[0]
        assert within(measured, ref, 30000, reference_error=3e-4)
