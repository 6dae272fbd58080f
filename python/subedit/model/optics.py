"""Fresnel optics of a smooth dielectric boundary, in numpy (the Warp versions are in :mod:`subedit.kernels.optics`)."""

from __future__ import annotations

import numpy as np


def fresnel_diffuse_reflectance(eta: float) -> float:
    """Diffuse Fresnel reflectance ``Fdr`` (Egan and Hilgeman fit, as used by Jensen et al. 2001)."""
    return -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta


def fresnel_reflectance(cos_i: np.ndarray, eta: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance at incidence cosine ``cos_i`` for relative index ``eta``
    (incident side over transmitted side), 1 under total internal reflection."""
    cos_i = np.clip(np.asarray(cos_i, dtype=np.float64), 0.0, 1.0)
    sin_t2 = eta * eta * (1.0 - cos_i * cos_i)
    cos_t = np.sqrt(np.maximum(1.0 - sin_t2, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):  # 0 / 0 at grazing incidence, where TIR answers
        r_s = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
        r_p = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    return np.where(sin_t2 >= 1.0, 1.0, 0.5 * (r_s * r_s + r_p * r_p))
