"""Warp foundations shared by the kernel layers: device choice and common device functions.

Layer 2: may import :mod:`subedit.model` and :mod:`subedit.errors`; uses Warp only. The
simulator's, the solver's and the renderer's kernels live with their layers; what more than one
of them needs is here.

* :mod:`~subedit.kernels.device` -- Warp device selection, :func:`resolve_device`
* :mod:`~subedit.kernels.optics` -- Fresnel reflectance and transmittance as ``@wp.func``
* :mod:`~subedit.kernels.tiling` -- CPU launches split into tiles run on every core (the renderer's passes, the fit)
"""
