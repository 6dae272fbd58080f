"""Fresnel optics: the Warp device functions (simulator and renderer) against the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
from subedit.kernels import optics as wp_optics
from subedit.kernels.device import resolve_device, wp
from subedit.model import optics


@wp.kernel
def _reflectance(cos_i: wp.array(dtype=float), eta: float, out: wp.array(dtype=float)):
    i = wp.tid()
    out[i] = wp_optics.fresnel_reflectance(cos_i[i], eta)


def _device_reflectance(cos_i: np.ndarray, eta: float) -> np.ndarray:
    device = resolve_device("cpu")
    out = wp.zeros(len(cos_i), dtype=float, device=device)
    wp.launch(_reflectance, dim=len(cos_i), inputs=[wp.array(cos_i.astype(np.float32), device=device), eta],
              outputs=[out], device=device)
    return out.numpy()


@pytest.mark.parametrize("eta", [1.0 / 1.4, 1.0, 1.4])
def test_device_reflectance_matches_numpy(eta):
    """Same formula in float32 on the device, compared at the same (float32) incidence cosines.

    Away from the critical angle the two agree to a few float32 ulps of a value in [0, 1] (1e-6).
    Towards it, float32 rounding of ``1 - sin_t^2`` (6e-8 absolute) is amplified by
    ``1 / (1 - sin_t^2)`` through ``cos_t = sqrt(1 - sin_t^2)``, times R's sensitivity to
    ``cos_t`` (under 16 here): hence ``1e-6 + 16 * 6e-8 / (1 - sin_t^2)``.
    """
    cos_i = np.linspace(0.0, 1.0, 201).astype(np.float32).astype(np.float64)
    expected = optics.fresnel_reflectance(cos_i, eta)
    margin = np.abs(1.0 - eta * eta * (1.0 - cos_i * cos_i))
    tolerance = 1e-6 + 16 * 6e-8 / np.maximum(margin, 1e-12)
    assert np.all(np.abs(_device_reflectance(cos_i, eta) - expected) <= tolerance)


def test_reflectance_closed_forms():
    """Normal incidence ((eta - 1) / (eta + 1))^2, grazing 1, total internal reflection past the critical angle."""
    eta = 1.4
    assert optics.fresnel_reflectance(1.0, eta) == pytest.approx(((eta - 1) / (eta + 1)) ** 2, rel=1e-12)
    assert optics.fresnel_reflectance(0.0, 1.0 / eta) == pytest.approx(1.0)
    critical = np.sqrt(1.0 - 1.0 / eta**2)  # cosine of the critical angle leaving the denser medium
    assert optics.fresnel_reflectance(critical * 0.99, eta) == 1.0
    assert optics.fresnel_reflectance(critical * 1.01, eta) < 1.0
    assert optics.fresnel_reflectance(np.array([0.3, 0.7]), 1.0) == pytest.approx([0.0, 0.0])
