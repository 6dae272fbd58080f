"""The scattering sum's quadrature and its error on a flat lattice (docs/design.md section 5 step 3).

Each shading point stands for a disc of its area ``A`` (radius ``rho = sqrt(A / pi)``). Sampling
peaked profiles (dipole-like, most energy within a fraction of a millimetre) at the vertices alone
overestimates ``B`` several times over at edges of half the range, so the scatter kernel
(:func:`subedit.render.kernels.scatter_kernel`) takes

* the point's own term as its disc's exact energy ``E_o C G(rho / alpha)`` (``G(u) = 2 pi int_0^u
  S v dv`` in closed form per log-linear segment);
* neighbours nearer than :data:`NEAR_DISCS` disc radii averaged over their disc with the
  seven-point degree-5 disc rule (radius of the pair's mean area, so ``Rd A_o A_j`` stays
  symmetric): the centre with weight 1/4 and six points at :data:`DISC_RULE_RADIUS` ``rho`` with
  1/8 each;
* farther ones sampled at their centre.

On a flat lattice with edges of half the smallest range this integrates the demo wax's profiles to
within 3 % (1 % at a quarter; :func:`lattice_error`), where sampling every point at its centre
makes the sum 2.4 to 3.8 times too large; profiles fitted to simulated captures, whose first
segment holds the capture pixel's spike, reach 4-9 %. :func:`tessellation_warnings` says when the
vertices are too sparse for the scattering range.
"""

from __future__ import annotations

import math

import numpy as np

from ..model import profile
from ..model.material import EDGE_FRACTION, SubEditMaterial
from .points import ShadingPoints

#: Largest tolerated relative error of the scattering sum on a flat lattice (tessellation_warnings): above
#: the quadrature's 3 % at EDGE_FRACTION edges for smooth profiles (module notes), below the fits' 2-9 %.
LATTICE_TOLERANCE = 0.05

#: Neighbours nearer than this many disc radii (rho = sqrt(A / pi)) are integrated over their disc
#: (seven-point rule), farther ones sampled at their centre (scatter_kernel; lattice_error).
NEAR_DISCS = 4.0

#: Radius of the seven-point disc rule's outer six points, in disc radii: sqrt(2 / 3).
DISC_RULE_RADIUS = math.sqrt(2.0 / 3.0)


def lattice_error(material: SubEditMaterial, spacing_mm: float, texels: int = 8) -> float:
    """Largest relative error of the scattering sum on a regular grid of ``spacing_mm``: for the
    ``texels`` texels of smallest range and of most peaked shape (largest ``S(0)``), every channel,
    ``|sum / C - 1|`` where ``sum`` is the scatter pass's quadrature of ``2 pi int P r dr = C`` on a
    flat, uniformly lit plane (module notes: the point's own disc exactly, near neighbours by the
    seven-point disc rule, far ones at their centre), in the material's own distances times ``scale``."""
    alpha = material.range.reshape(-1, 3) * material.scale
    s0 = material.shape[..., 0].reshape(-1, 3)
    pick = np.unique(np.concatenate([np.argsort(alpha.min(axis=1))[:texels], np.argsort(-s0.max(axis=1))[:texels]]))
    worst = 0.0
    h = float(spacing_mm)
    rho = h / math.sqrt(math.pi)
    q = rho * DISC_RULE_RADIUS
    for t in pick:
        y, x = divmod(int(t), material.width)
        k = np.ceil(alpha[t] / h).astype(np.int64) + 1
        use = k <= 400  # spacing far below the range: the quadrature is accurate
        if not use.any():
            continue
        # The grid's distinct radii, each with its count of lattice points; one square serves the three
        # channels, since points farther than a channel's range (plus a disc) add exactly nothing to it.
        span = np.arange(-int(k[use].max()), int(k[use].max()) + 1)
        squares, count = np.unique((span[:, None] ** 2 + span[None, :] ** 2).ravel(), return_counts=True)
        r, count = np.sqrt(squares[1:]) * h, count[1:]
        albedo, rng, shape = (material.albedo[y, x][use], material.range[y, x][use],
                              material.shape[y, x][use])

        def p(radius, albedo=albedo[:, None], rng=rng[:, None], shape=shape[:, None, :]):
            return profile.eval_params_profile(albedo, rng, shape, radius / material.scale)

        near = r < NEAR_DISCS * rho
        disc = 0.25 * p(r) + 0.125 * (p(r + q) + p(np.abs(r - q))) + 0.25 * (
            p(np.sqrt(r * r + q * q + r * q)) + p(np.sqrt(r * r + q * q - r * q)))
        total = (np.where(near, disc, p(r)) * count).sum(axis=1) * h * h / material.scale**2
        total += albedo * profile.disc_energy(shape, np.minimum(rho / alpha[t][use], 1.0))
        worst = max(worst, float(np.max(np.abs(total / albedo - 1.0))))
    return worst


def tessellation_warnings(points: ShadingPoints, materials: list[SubEditMaterial], meters_per_unit: float
                          ) -> list[str]:
    """Messages for a tessellation too coarse for the scattering. Two tests: the mean edge above
    :data:`EDGE_FRACTION` of the smallest range (scene units; finer detail of ``B`` cannot be shown
    between vertices), and :func:`lattice_error` at the vertex spacing ``sqrt(median area)`` above
    :data:`LATTICE_TOLERANCE` (the scattering sum itself is inaccurate)."""
    msgs = []
    mm_per_unit = meters_per_unit * 1000.0
    # Only SubEdit materials scatter: ordinary surfaces (docs/design.md section 5.6) are left out.
    subedit = [k for k, m in enumerate(materials) if isinstance(m, SubEditMaterial)]
    if not subedit:
        return msgs
    smallest = min(float(materials[k].range.min()) * materials[k].scale for k in subedit) / mm_per_unit
    edge = points.mean_edge if points.material_edge is None else float(np.max(points.material_edge[subedit]))
    if edge > EDGE_FRACTION * smallest:
        msgs.append(f"tessellation too coarse for subsurface scattering: mean edge {edge:.4g} "
                    f"scene units, but the smallest scattering range is {smallest:.4g} scene units "
                    f"({smallest * mm_per_unit:.4g} mm); edges must be below {EDGE_FRACTION * smallest:.4g} "
                    f"scene units (subdivide about {math.ceil(edge / (EDGE_FRACTION * smallest))}x)")
    spacing_mm = math.sqrt(float(np.median(points.area[np.isin(points.material, subedit)]))) * mm_per_unit
    for k in subedit:
        m = materials[k]
        err = lattice_error(m, spacing_mm)
        if err > LATTICE_TOLERANCE:
            name = points.material_paths[k] if k < len(points.material_paths) else k
            msgs.append(f"material {name}: at the vertex spacing of about {spacing_mm:.3g} mm the scattering "
                        f"sum is off by up to {100 * err:.1f} % of the albedo; refine the mesh until it is below "
                        f"{100 * LATTICE_TOLERANCE:g} %")
    return msgs
