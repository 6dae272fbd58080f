"""The Warp renderer (paper section 6; Jensen and Buhler 2002): shading points, two passes, frames of a shot.

Layer 5, the top of the library: may import every other layer.

* :mod:`~subedit.render.render` -- shading points, the irradiance, scattering and camera kernels
* :mod:`~subedit.render.lights` -- UsdLux lights as deterministic emitters
* :mod:`~subedit.render.shot` -- frames of a shot: materials baked, passes run and timed
"""
