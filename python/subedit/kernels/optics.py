"""Fresnel optics as Warp device functions, shared by the simulator's and the renderer's kernels.

``fresnel_reflectance`` is the unpolarised reflectance of a smooth dielectric boundary; the others
express it from the outside of a medium of index ``eta`` (air outside), as the renderer needs it.
:func:`subedit.model.optics.fresnel_reflectance` is the same formula in numpy.
"""

from __future__ import annotations

from .device import wp


@wp.func
def fresnel_reflectance(cos_i: float, eta: float) -> float:
    """Unpolarised Fresnel reflectance leaving a medium of relative index ``eta`` (inside/outside)."""
    sin_t2 = eta * eta * (1.0 - cos_i * cos_i)
    if sin_t2 >= 1.0:
        return 1.0  # total internal reflection
    cos_t = wp.sqrt(1.0 - sin_t2)
    r_s = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    r_p = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    return 0.5 * (r_s * r_s + r_p * r_p)



@wp.func
def fresnel_outside(cos_i: float, eta: float) -> float:
    """Fr of light arriving from outside a medium of relative index ``eta`` (inside / outside) at
    incidence cosine ``cos_i``: the simulator's unpolarised Fresnel with relative index 1 / eta."""
    if eta == 1.0:
        return 0.0
    return fresnel_reflectance(wp.clamp(cos_i, 0.0, 1.0), 1.0 / eta)


@wp.func
def fresnel_transmittance(cos_i: float, eta: float) -> float:
    """Ft = 1 - Fr into the medium (the same both ways through the interface, by reciprocity)."""
    return 1.0 - fresnel_outside(cos_i, eta)


@wp.func
def fresnel_ratio(cos_i: float, eta: float) -> float:
    """Ft(theta) / Ft(0), Ft(0) = 1 - ((eta - 1) / (eta + 1))^2; 1 for an index-matched surface."""
    if eta == 1.0:
        return 1.0
    f0 = (eta - 1.0) / (eta + 1.0)
    return fresnel_transmittance(cos_i, eta) / (1.0 - f0 * f0)
