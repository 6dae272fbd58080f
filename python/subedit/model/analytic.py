"""Analytic scattering profiles and procedural heterogeneous materials built from them.

The homogeneous profiles come from the classical dipole of Jensen et al. 2001 (the model the
paper's related work starts from). For a homogeneous medium ``Rd(xi, xo) = R(|xi - xo|)``,
so the SubEdit profile is ``P = R`` itself. A heterogeneous material is made by blending the
volume coefficients of two media with a smooth, seeded procedural pattern and taking each
texel's local dipole profile: analytic ground truth for demos and tests, not a simulation
(the Monte Carlo simulator is for that).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from . import profile
from .material import SubEditMaterial
from .media import BLUE_WAX, YELLOW_WAX, Medium
from .optics import fresnel_diffuse_reflectance


def dipole_rd(r: np.ndarray, sigma_s_prime: np.ndarray, sigma_a: np.ndarray, eta: float = 1.0) -> np.ndarray:
    """Dipole diffuse reflectance ``Rd(r)`` in 1/mm^2 (Jensen et al. 2001, eq. 4); inputs broadcast."""
    sigma_s_prime, sigma_a = np.asarray(sigma_s_prime, float), np.asarray(sigma_a, float)
    sigma_t = sigma_a + sigma_s_prime
    alpha_p = sigma_s_prime / sigma_t
    sigma_tr = np.sqrt(3.0 * sigma_a * sigma_t)
    fdr = fresnel_diffuse_reflectance(eta)
    a = (1.0 + fdr) / (1.0 - fdr)
    z_r = 1.0 / sigma_t
    z_v = z_r * (1.0 + 4.0 / 3.0 * a)
    r = np.asarray(r, dtype=np.float64)
    d_r = np.sqrt(r * r + z_r * z_r)
    d_v = np.sqrt(r * r + z_v * z_v)
    real = z_r * (sigma_tr * d_r + 1.0) * np.exp(-sigma_tr * d_r) / d_r**3
    virtual = z_v * (sigma_tr * d_v + 1.0) * np.exp(-sigma_tr * d_v) / d_v**3
    return alpha_p / (4.0 * np.pi) * (real + virtual)


def dipole_total_reflectance(sigma_s_prime: np.ndarray, sigma_a: np.ndarray, eta: float = 1.0) -> np.ndarray:
    """Closed-form ``2 pi int_0^inf Rd(r) r dr`` of the dipole (Jensen et al. 2001, eq. 5)."""
    sigma_s_prime, sigma_a = np.asarray(sigma_s_prime, float), np.asarray(sigma_a, float)
    alpha_p = sigma_s_prime / (sigma_a + sigma_s_prime)
    fdr = fresnel_diffuse_reflectance(eta)
    a = (1.0 + fdr) / (1.0 - fdr)
    root = np.sqrt(3.0 * (1.0 - alpha_p))
    return alpha_p / 2.0 * (1.0 + np.exp(-4.0 / 3.0 * a * root)) * np.exp(-root)


def dipole_log_profile(sigma_s_prime: np.ndarray, sigma_a: np.ndarray, max_radius: float,
                       segments: int, eta: float = 1.0) -> np.ndarray:
    """Dipole profiles sampled as log profiles on the radial knots; coefficients ``(...)`` give ``(..., n+1)``."""
    r = profile.knots(max_radius, segments)
    return np.log(dipole_rd(r, np.asarray(sigma_s_prime)[..., None], np.asarray(sigma_a)[..., None], eta))


def smooth_noise(height: int, width: int, feature: float, seed: int) -> np.ndarray:
    """Seeded band-limited noise in [0, 1]: white noise blurred to ``feature`` texels, rescaled."""
    rng = np.random.default_rng(seed)
    field = gaussian_filter(rng.standard_normal((height, width)), sigma=feature, mode="wrap")
    lo, hi = field.min(), field.max()
    return (field - lo) / (hi - lo) if hi > lo else np.zeros_like(field)


def marble_pattern(height: int, width: int, seed: int = 0, veins: float = 3.0, sharpness: float = 6.0) -> np.ndarray:
    """Blend weight in [0, 1] of marble-like veins: a turbulent sine band, sharpened by a logistic."""
    y, x = np.mgrid[0:height, 0:width]
    turbulence = smooth_noise(height, width, feature=max(height, width) / 10.0, seed=seed)
    phase = 2.0 * np.pi * veins * ((x + y) / (width + height) + 0.35 * turbulence)
    return 1.0 / (1.0 + np.exp(-sharpness * np.sin(phase)))


def blended_material(weight: np.ndarray, medium_a: Medium, medium_b: Medium, max_radius: float,
                     pixel_pitch: float, segments: int = 24, eta: float = 1.0) -> SubEditMaterial:
    """Material whose texel ``x`` has the dipole profile of ``(1 - w) medium_a + w medium_b``.

    The media's ``sigma_s`` are taken as reduced scattering coefficients (the library's media
    have ``g = 0``). Coefficients blend linearly, as a mixture of the two media in the volume
    would; the result is re-parameterised to (albedo, range, shape) like a fitted material.
    """
    w = np.asarray(weight, dtype=np.float64)[..., None]
    s = (1.0 - w) * np.asarray(medium_a.sigma_s) + w * np.asarray(medium_b.sigma_s)
    a = (1.0 - w) * np.asarray(medium_a.sigma_a) + w * np.asarray(medium_b.sigma_a)
    phat = dipole_log_profile(s, a, max_radius, segments, eta)
    return SubEditMaterial.from_log_profiles(phat, max_radius=max_radius, pixel_pitch=pixel_pitch, ior=eta)


def demo_material(width: int = 64, height: int = 64, seed: int = 7, segments: int = 24) -> SubEditMaterial:
    """The embedded default: yellow wax with blue-wax veins, 0.5 mm texels, 12 mm maximum radius."""
    return blended_material(marble_pattern(height, width, seed=seed), YELLOW_WAX, BLUE_WAX,
                            max_radius=12.0, pixel_pitch=0.5, segments=segments)
