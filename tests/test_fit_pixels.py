"""The albedo against the capture's energy at a pitch finer than the knots allow without a prior (issue 15,
docs/design.md section 2.8): the curvature prior of the noise-aware objective, and the pixel-area rule of
the pixels beyond the first ring (``FitOptions.far_nodes``)."""

from __future__ import annotations

import numpy as np
import pytest
from subedit import capture, fit
from subedit.errors import OptionError
from subedit.model import stencil
from subedit.simulate import montecarlo, volumes

# The slab; pitch 0.25 mm with rs 1.5 mm: 24 segments put 4 knots in a pixel, and the window
# (113 pixels) covers the disc to 0.1 % (113.1 pi-pixels), so the lattice's own term stays out of the check.
SLAB = volumes.Settings(sigma_s=(2.0,) * 3, sigma_a=(0.02,) * 3, g=0.0, depth=10.0)
PITCH, RS, SIZE, PHOTONS = 0.25, 1.5, 14, 4000


@pytest.fixture(scope="module")
def fine(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fine") / "cap"
    volume = volumes.library_entry("homogeneous").volume(SIZE, SIZE, PITCH, SLAB)
    montecarlo.simulate_capture(volume, folder, SIZE, SIZE, PITCH, RS, photons=PHOTONS, seed=1)
    return capture.ingest(folder)


def whole_windows(tensor) -> np.ndarray:
    """Beams whose window lies wholly inside the sample (the benchmark's rows)."""
    reach = int(np.floor(RS / PITCH * (1 + 1e-9)))
    xy = tensor.point_xy()
    return ((xy >= reach) & (xy < np.array([tensor.width, tensor.height]) - reach)).all(axis=1) & tensor.captured


def energy_and_noise(tensor) -> tuple[float, float]:
    """Mean window energy ``sum Rd h^2`` of the whole-window beams and the relative standard deviation of
    that mean under the capture's Monte Carlo noise: each beam and channel keeps a binomial share ``p``
    of its ``N`` photons, relative std ``sqrt((1 - p) / (p N))``, over the beam-channels averaged."""
    rows = whole_windows(tensor)
    energy = tensor.rd[rows].sum(axis=1) * PITCH**2          # (beams, 3) = p
    rel = np.sqrt((1 - energy) / (energy * PHOTONS))
    return float(energy.mean()), float(np.sqrt((rel**2).mean() / energy.size))


def test_albedo_equals_the_energy_at_a_pitch_finer_than_the_knots(fine):
    """Goal: albedo within 1.5 % of the capture's energy. Asserted at 3 sigma of that energy's Monte Carlo
    noise (about 1.3 % here, tighter than the goal), for the whole-window beams and over every texel of the
    homogeneous sample (edge texels, whose windows are cut, included). Without the prior the knots finer than
    a pixel zig-zag on the noise and the monotone step cuts every rise: 4.3 % low (6.2 % over all texels)."""
    energy, noise = energy_and_noise(fine)
    assert noise < 0.005
    rows = whole_windows(fine)
    result = fit.fit_tensor(fine, fit.FitOptions())
    albedo = result.material.albedo.reshape(-1, 3)
    assert albedo[rows].mean() == pytest.approx(energy, rel=3 * noise)
    assert albedo.mean() == pytest.approx(energy, rel=3 * noise)
    before = fit.fit_tensor(fine, fit.FitOptions(curvature_prior=None)).material.albedo.reshape(-1, 3)
    assert before[rows].mean() < (1 - 0.03) * energy


def test_far_pixels_averaged_over_their_area(fine):
    """``far_nodes`` models every pixel beyond the first ring by its area too: the albedo keeps the goal
    (3 sigma as above), the fit's own forward model is then the pixel mean (within the 4-node rule's error,
    checked in the next test), and the knots stay monotone (no zig-zag: the prior ties them)."""
    energy, noise = energy_and_noise(fine)
    result = fit.fit_tensor(fine, fit.FitOptions(far_nodes=4))
    assert result.material.albedo.reshape(-1, 3)[whole_windows(fine)].mean() == pytest.approx(energy, rel=3 * noise)
    rising = np.diff(result.phat[..., 1:], axis=-1) > 1e-6   # knot 0 may sit below knot 1 (section 2.6)
    assert rising.mean() < 0.05
    with pytest.raises(OptionError, match="far_nodes"):
        fit.FitOptions(far_nodes=0).check()
    with pytest.raises(OptionError, match="curvature_prior"):
        fit.FitOptions(curvature_prior=0.0).check()


def test_far_pixel_rule_matches_fine_quadrature():
    """The 4-node rule of far pixels against a 256^2 midpoint rule of the same pixels at pitch 0.5, for the
    slab's diffusion far field e^(-0.35 r) / r. A node stands for a quarter of the pixel's radial extent D
    (0.13-0.17 mm) at the bin's mean radius, exact for f linear over the bin: the error is about
    (f'' / f) D^2 / 24 <= 2.8 x 0.17^2 / 24 = 0.34 %; the centre sample misses the pixel's curvature,
    (h^2 / 24) (f'' + f' / r) / f, by 0.3-1.5 %, several times more: what the rule is for."""
    offsets = np.array([[2, 0], [2, 1], [3, 3], [4, 0], [6, 2], [8, 1]])
    radii, weights = stencil.pixel_quadrature(offsets, 0.5, nodes=4)
    t = (np.arange(256) + 0.5) / 256 - 0.5
    sx, sy = np.meshgrid(t, t)
    f = lambda r: np.exp(-0.35 * r) / r  # noqa: E731
    for k, (dx, dy) in enumerate(offsets):
        fine_mean = f(np.hypot(dx + sx, dy + sy) * 0.5).mean()
        rule = (weights[k] * f(radii[k])).sum() / fine_mean - 1
        centre = f(np.hypot(dx, dy) * 0.5) / fine_mean - 1
        assert abs(rule) < 3.4e-3
        assert abs(centre) > 4 * abs(rule)


def test_the_prior_weighs_against_the_photon_statistics(fine):
    """The prior's weight is relative to the pairs' mean Poisson weight W = Rd^2 / (f (Rd + f)), which lies
    between Rd / (2 f) and Rd / f for Rd >= f: a floor f 1e-4 as low (1e4 times the counts, as a noise-free
    capture's float32 floor gives) cuts the weight 1e4 to 2e4 times, leaving such a fit to lambda."""
    floor = fit.fitting.noise_floor(fine)
    observed = fine.observed()
    rd = np.where(observed, fine.rd, np.float32(0))
    knots_per_pixel = PITCH * 24 / RS
    weight = fit.fitting.curvature_weight(rd, observed, floor, knots_per_pixel, 1.0)
    assert weight > 1.0  # at 4000 photons it dominates lambda^2 = 1e-4 by far
    low = fit.fitting.curvature_weight(rd, observed, floor * 1e-4, knots_per_pixel, 1.0)
    assert 0.5e-4 * weight <= low <= 1e-4 * weight
    assert fit.fitting.curvature_weight(rd, observed, floor, knots_per_pixel, None) == 0.0
