"""Direct probes of the renderer for tests and benchmarks (never imported by the library).

* :func:`sample_profiles`: the scatter kernel's per-point profile lookup at chosen distances.
"""

from __future__ import annotations

import numpy as np

from ..kernels.device import wp
from ..model.material import SubEditMaterial
from ..render import kernels
from ..render.passes import DeviceScene
from ..render.points import ShadingPoints


@wp.kernel
def profile_kernel(prof: kernels.Profiles, r_mm: wp.array(dtype=float), out: wp.array(dtype=wp.vec3)):
    """P_i(r_i) of each point's nearest texel: exp of the scatter kernel's ln P (kernels.log_profile_rgb)."""
    i = wp.tid()
    lp = kernels.log_profile_rgb(prof, i, r_mm[i])
    out[i] = wp.vec3(wp.exp(lp[0]), wp.exp(lp[1]), wp.exp(lp[2]))


def sample_profiles(points: ShadingPoints, materials: list[SubEditMaterial], r_mm: np.ndarray,
                    device: str = "cpu") -> np.ndarray:
    """``P(r_mm / scale) / scale^2`` (N, 3) of every point's nearest texel at its own real
    distance ``r_mm[i]`` (the scatter kernel's profile lookup)."""
    ds = DeviceScene(points, materials, 1.0, device)
    with wp.ScopedDevice(ds.dev):
        out = wp.zeros(len(points), dtype=wp.vec3)
        wp.launch(profile_kernel, dim=len(points),
                  inputs=[ds.profiles, wp.array(np.asarray(r_mm, np.float32), dtype=wp.float32)], outputs=[out])
    return out.numpy()
