"""The Monte Carlo simulator: heterogeneous slabs, the sample library, and captures traced in Warp.

Layer 4: may import :mod:`subedit.capture` (it writes captures), :mod:`subedit.kernels`,
:mod:`subedit.io`, :mod:`subedit.model` and :mod:`subedit.errors`.

* :mod:`~subedit.simulate.volumes` -- voxel slabs and the library of procedural samples
* :mod:`~subedit.simulate.montecarlo` -- the photon-tracing kernel and :func:`simulate_capture`
"""
