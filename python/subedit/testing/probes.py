"""Direct probes of the renderer for tests and benchmarks (never imported by the library).

* :func:`sample_profiles`: the scatter kernel's per-point profile lookup at chosen distances.
* :func:`camera_rays`: an independent numpy form of the camera kernel's pixel rays.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf

from ..kernels.device import wp
from ..model.material import SubEditMaterial
from ..render import kernels
from ..render.passes import DeviceScene
from ..render.points import ShadingPoints
from ..usd.geometry import matrix, normalise, transform_points
from ..usd.scene import Camera

# Nothing differentiates these probes: no adjoint kernels, which would double what LLVM (CPU) and NVRTC (CUDA) compile
# (docs/design.md section 8).
wp.set_module_options({"enable_backward": False})


@wp.kernel
def profile_kernel(prof: kernels.Profiles, r_mm: wp.array(dtype=float), out: wp.array(dtype=wp.vec3)):
    """P_i(r_i) of each point's nearest texel: exp of the scatter kernel's ln P (kernels.log_profile_rgb)."""
    i = wp.tid()
    lp = kernels.log_profile_rgb(kernels.point_profile(prof, i), prof.log_shape, r_mm[i])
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


def camera_rays(camera: Camera, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """World-space rays through the pixel centres of a ``width x height`` image, row-major
    from the top-left pixel (image y down): origins (H*W, 3) and unit directions (H*W, 3).
    Directions are those of ``frustum.ComputePickRay(ndc)`` with
    ``ndc = (2 (i + 0.5) / W - 1, 1 - 2 (j + 0.5) / H)`` and each ray lies on the pick ray's
    line, but the origin is the eye (perspective) or the point on the camera's z = 0 plane
    (orthographic), not Gf's start point pushed ``near`` along the ray: the renderer clips
    with ``clipping_range`` itself (the view-space depth of a hit is ``t * -d_view.z``).
    The frustum window is stretched to the image: conform it first (:meth:`Camera.conformed`)."""
    fr = camera.frustum
    win = fr.GetWindow()
    lo, hi = np.array(win.GetMin()), np.array(win.GetMax())
    i = (np.arange(width) + 0.5) / width
    j = (np.arange(height) + 0.5) / height
    x = lo[0] + i * (hi[0] - lo[0])
    y = hi[1] - j * (hi[1] - lo[1])
    xx, yy = np.meshgrid(x, y)  # (H, W)
    n = xx.size
    view_inv = matrix(fr.ComputeViewInverse())
    if fr.GetProjectionType() == Gf.Frustum.Perspective:
        local_dir = np.stack([xx.ravel(), yy.ravel(), -np.ones(n)], axis=1)
        local_org = np.zeros((n, 3))
    else:
        local_dir = np.tile([0.0, 0.0, -1.0], (n, 1))
        local_org = np.stack([xx.ravel(), yy.ravel(), np.zeros(n)], axis=1)
    origins = transform_points(local_org, view_inv)
    directions = normalise(local_dir @ view_inv[:3, :3])
    return origins, directions
