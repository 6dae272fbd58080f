"""SubEdit: editable measured heterogeneous subsurface scattering in USD (Song et al., SIGGRAPH 2009).

Importing the package registers the SubEdit USD schema plugin, which must happen before the
first USD stage is opened in the process; :class:`subedit.errors.SchemaError` says so if not.
(On a machine without usd-core, such as a GPU node that only runs kernels from a source
checkout, there can be no stage: the package then imports for its array and kernel modules.)

Subpackages, from the bottom layer up; a module imports only from its own subpackage or lower
layers (``tests/test_layers.py`` checks it; docs/design.md section 8 describes each module):

0. :mod:`subedit.errors` -- the exceptions every layer raises
1. :mod:`subedit.model` -- profile math, the material value, media, optics, the stencil tensor (numpy, scipy)
2. :mod:`subedit.io` -- EXR textures, OCIO display images, atomic publication;
   :mod:`subedit.kernels` -- Warp device choice and shared device functions
3. :mod:`subedit.capture` -- the capture format, writer, ingest, export and synthesis;
   :mod:`subedit.usd` -- the schema plugin, materials, stages, scene extraction, validation, frame specs
4. :mod:`subedit.simulate` -- the Monte Carlo simulator; :mod:`subedit.fit` -- fitting captures;
   :mod:`subedit.edit` -- edit ops, selection, the USD edit stack, baking;
   :mod:`subedit.mesh` -- mesh preparation
5. :mod:`subedit.render` -- the Warp renderer and frames of a shot

:mod:`subedit.testing` holds helpers for tests and benchmarks; the library never imports it.
"""

try:
    import pxr  # noqa: F401
except ImportError:  # no USD here: nothing to register, and the USD modules will not import
    PLUGIN_PATH = None
else:
    from .usd.schema import register as _register_schema

    PLUGIN_PATH = _register_schema()

from .errors import InputError, SchemaError, SubEditError  # noqa: E402
from .model.material import SubEditMaterial  # noqa: E402

__version__ = "0.1.0"
__all__ = ["InputError", "PLUGIN_PATH", "SchemaError", "SubEditError", "SubEditMaterial", "__version__"]
