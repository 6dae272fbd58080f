"""Homogeneous media: optical coefficients of the constituents that the procedural samples are made of.

Shared by the analytic profiles (:mod:`subedit.model.analytic`) and the simulator's sample
library (:mod:`subedit.simulate.volumes`), so a dipole material and a Monte Carlo capture of the
same name describe the same medium.
"""

from __future__ import annotations

from dataclasses import dataclass

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Medium:
    """Homogeneous coefficients of one constituent, 1/mm per RGB channel."""

    sigma_s: RGB
    sigma_a: RGB


# Constituents (reduced scattering, absorption; 1/mm). Wax-like media after Jensen et al. 2001's
# measured ranges scaled to a few-mm range; the stone and jade media are of the same order.
YELLOW_WAX = Medium(sigma_s=(2.2, 2.0, 1.8), sigma_a=(0.035, 0.09, 0.45))
BLUE_WAX = Medium(sigma_s=(1.6, 1.9, 2.2), sigma_a=(0.40, 0.12, 0.04))
WHITE_MARBLE = Medium(sigma_s=(3.0, 3.0, 3.0), sigma_a=(0.02, 0.025, 0.035))
GREEN_MARBLE = Medium(sigma_s=(1.6, 1.9, 1.7), sigma_a=(0.30, 0.07, 0.20))
STONE_BASE = Medium(sigma_s=(2.0, 1.8, 1.6), sigma_a=(0.12, 0.13, 0.16))
STONE_WHITE = Medium(sigma_s=(4.0, 4.0, 4.0), sigma_a=(0.01, 0.01, 0.012))
STONE_BLUE = Medium(sigma_s=(2.0, 2.2, 2.6), sigma_a=(0.60, 0.25, 0.03))
JADE = Medium(sigma_s=(1.0, 1.3, 1.0), sigma_a=(0.22, 0.04, 0.16))
JADE_VEIN = Medium(sigma_s=(2.5, 2.5, 2.5), sigma_a=(1.2, 0.9, 1.0))
HOMOGENEOUS = Medium(sigma_s=(2.0, 2.0, 2.0), sigma_a=(0.05, 0.05, 0.05))
#: The light-blocking wall of Figure 5b: strongly absorbing, so few photons cross it.
WALL = Medium(sigma_s=(1.0, 1.0, 1.0), sigma_a=(20.0, 20.0, 20.0))
