"""Files of the toolkit: EXR textures, display images through OpenColorIO, atomic publication.

Layer 2: may import :mod:`subedit.model` and :mod:`subedit.errors`; uses OpenImageIO and
OpenColorIO, never USD or Warp.

* :mod:`~subedit.io.atomic` -- the one way outputs are written: aside, then renamed into place
* :mod:`~subedit.io.textures` -- material textures as EXR (channels looked up by name)
* :mod:`~subedit.io.images` -- rendered frames (linear EXR, OCIO display images) and images read in
* :mod:`~subedit.io.colour` -- which OCIO config is in use ($OCIO, the stage's, the built-in) and its roles
"""
