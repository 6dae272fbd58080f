"""SubEdit: editable measured heterogeneous subsurface scattering in USD (Song et al., SIGGRAPH 2009).

Importing the package registers the SubEdit USD schema plugin, which must happen before the
first USD stage is opened in the process; :class:`subedit.errors.SchemaError` says so if not.
(On a machine without usd-core, such as a GPU node that only runs kernels from a source
checkout, there can be no stage: the package then imports for its array and kernel modules.)

Modules, by what they hold:

* :mod:`subedit.profile` -- profile math: log profiles, (albedo, range, shape), distances
* :mod:`subedit.material` -- the :class:`SubEditMaterial` value
* :mod:`subedit.textures` -- EXR texture I/O (OpenImageIO)
* :mod:`subedit.usd_io` -- materials in USD stages
* :mod:`subedit.validation` -- ``pxr.UsdValidation`` validators behind ``subedit check``
* :mod:`subedit.analytic` -- dipole profiles and procedural materials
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
