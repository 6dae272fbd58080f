"""The SubEdit model: profile math, the material value, media and optics, the stencil and its tensor.

Layer 1, the bottom of the library: numpy and scipy only, so it imports where Warp, USD,
OpenImageIO, OpenColorIO and pymeshlab are absent (a test blocks them). It may import
:mod:`subedit.errors` and nothing else of the package.

* :mod:`~subedit.model.profile` -- log profiles ``Phat``, (albedo, range, shape), profile distance
* :mod:`~subedit.model.material` -- the :class:`~subedit.model.material.SubEditMaterial` value
* :mod:`~subedit.model.stencil` -- the fixed stencil of pairs and the measured :class:`StencilTensor`
* :mod:`~subedit.model.media` -- homogeneous media (optical coefficients) of the sample library
* :mod:`~subedit.model.optics` -- Fresnel reflectance in numpy
* :mod:`~subedit.model.analytic` -- dipole profiles and procedural materials (analytic ground truth)
* :mod:`~subedit.model.values` -- checks of plain numbers shared by the layers
"""
