"""Fitting captures into SubEdit materials (paper section 4.3): the Warp PCG solver and the fit around it.

Layer 4: may import :mod:`subedit.capture`, :mod:`subedit.kernels`, :mod:`subedit.io`,
:mod:`subedit.model` and :mod:`subedit.errors`; writing the result into USD is
:mod:`subedit.usd.material_io`'s job.

* :mod:`~subedit.fit.fitting` -- :func:`fit_capture` and :func:`fit_tensor`: weights, solve, fill, re-parameterise
* :mod:`~subedit.fit.solver` -- the normal equations and block-Jacobi PCG in Warp kernels
* :mod:`~subedit.fit.reference` -- the same least squares by scipy's ``lsqr`` (the baseline)
"""

from .fitting import (
           FORWARD,
           SHAPES,
           WEIGHTS,
           FitOptions,
           FitResult,
           fit_capture,
           fit_errors,
           fit_tensor,
           pair_weights,
           restrict_radius,
           stored_material,
)

__all__ = ["FORWARD", "SHAPES", "WEIGHTS", "FitOptions", "FitResult", "fit_capture", "fit_errors", "fit_tensor",
           "pair_weights", "restrict_radius", "stored_material"]
