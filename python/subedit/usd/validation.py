"""Validation of stages with SubEdit materials through ``pxr.UsdValidation``.

The project's validators are registered with USD's validation registry under the keyword
:data:`KEYWORD` (names ``subedit:...``), so any host that runs UsdValidation with that keyword
gets them; :func:`validate_stage` runs them together with USD's own core, shading, geometry and
missing-reference validators and returns plain :class:`Finding` records.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from pxr import Sdf, Sdr, Tf, Usd, UsdShade, UsdValidation

from ..errors import InputError
from ..io import colour, textures
from . import schema
from .material_io import (
    TEXTURE_ROLES,
    authored_color_configuration,
    has_material_api,
    resolved_color_configuration,
    stage_colour_config,
)
from .tokens import (
    ALBEDO,
    ALLOWED_TOKENS,
    CLASS_PREFIX,
    FIT_ERROR,
    FIT_ERROR_MAP,
    IOR,
    MASK,
    MAX_RADIUS,
    OP_BASE,
    PIXEL_PITCH,
    RANGE,
    SCALE,
    SCRIBBLE_POINTS,
    SCRIBBLE_VALUES,
    SEGMENTS,
    SHAPE,
    SHAPE_SEGMENTS,
)

KEYWORD = "SubEditValidators"

#: Keywords of USD's own validators that apply to material and shot stages.
BUILTIN_KEYWORDS = ("UsdCoreValidators", "UsdShadeValidators", "UsdGeomValidators")
BUILTIN_VALIDATORS = ("usdUtilsValidators:MissingReferenceValidator",)

_SEVERITY = {
    UsdValidation.ValidationErrorType.Error: "error",
    UsdValidation.ValidationErrorType.Warn: "warning",
    UsdValidation.ValidationErrorType.Info: "info",
}


@dataclass(frozen=True)
class Finding:
    """One problem found in a stage: which check, how severe, what, and where."""

    validator: str
    name: str
    severity: str
    message: str
    sites: tuple[str, ...]

    def as_dict(self) -> dict:
        """JSON-ready form (``subedit check --json``)."""
        return {**asdict(self), "sites": list(self.sites)}


def _error(name: str, prim: Usd.Prim, message: str, prop: str | None = None,
           kind: UsdValidation.ValidationErrorType = UsdValidation.ValidationErrorType.Error
           ) -> UsdValidation.ValidationError:
    path = prim.GetPath().AppendProperty(prop) if prop else prim.GetPath()
    site = UsdValidation.ValidationErrorSite(prim.GetStage(), path)
    return UsdValidation.ValidationError(name, kind, [site], message)


def _subedit_schema_names(prim: Usd.Prim) -> tuple[str, list[str]]:
    """The prim's type name and the SubEdit API schema names authored in its ``apiSchemas``.

    Unknown schemas have no Tf type to test with ``IsA``, so these go by the schema's class prefix.
    """
    listop = prim.GetMetadata("apiSchemas")
    apis = listop.ApplyOperations([]) if listop is not None else []
    return prim.GetTypeName(), [name for name in apis if name.startswith(CLASS_PREFIX)]


def check_schema_registered(stage: Usd.Stage, time_range=None) -> list:
    """Prims naming SubEdit schemas that USD does not know (plugin missing, too old or registered late)."""
    errors = []
    known = schema.is_registered()
    if not known:
        errors.append(_error("SchemaNotRegistered", stage.GetPseudoRoot(),
                             "the SubEdit schema plugin is not registered in this process"))
    for prim in stage.TraverseAll():
        type_name, apis = _subedit_schema_names(prim)
        applied = set(prim.GetAppliedSchemas())
        unknown = [name for name in apis if name not in applied]
        if type_name.startswith(CLASS_PREFIX) and prim.GetPrimTypeInfo().GetSchemaType().isUnknown:
            unknown.insert(0, type_name)
        if unknown:
            errors.append(_error(
                "SchemaNotRegistered", prim,
                f"{prim.GetPath()} uses {', '.join(unknown)}, which USD does not know: the SubEdit "
                "schema plugin is missing, older than this stage, or was registered after the stage opened"))
    return errors


def check_color_configuration(stage: Usd.Stage, time_range=None) -> list:
    """An authored ``colorConfiguration`` resolves to a file and parses as an OpenColorIO config."""
    authored = authored_color_configuration(stage)
    if authored is None:
        return []
    root = stage.GetPseudoRoot()
    resolved = resolved_color_configuration(stage)
    if resolved is None:
        return [_error("ColorConfigurationNotFound", root,
                       f"colorConfiguration @{authored}@ does not resolve to a file "
                       f"(colour falls back to {'$OCIO' if colour.env_config_name() else 'the built-in config'})")]
    try:
        config = colour.resolve_config(resolved)
    except InputError as exc:
        return [_error("ColorConfigurationUnreadable", root, f"colorConfiguration @{authored}@: {exc}")]
    missing = []
    for role in colour.ROLES:
        try:
            config.role(role)
        except InputError:
            missing.append(role)
    if missing:
        return [_error("ColorConfigurationRoles", root, f"colorConfiguration @{authored}@ ({resolved}) defines no "
                       f"colour space for role(s) {', '.join(missing)}")]
    return []


def check_texture_color_spaces(prim: Usd.Prim, time_range=None) -> list:
    """Texture attributes' ``colorSpace`` metadata names colour spaces of the config in use."""
    if not has_material_api(prim):
        return []
    try:
        config = stage_colour_config(prim.GetStage())
    except InputError:
        return []  # reported once, by check_color_configuration
    errors = []
    for name in TEXTURE_ROLES:
        attr = prim.GetAttribute(name)
        authored = attr.GetColorSpace() if attr and attr.HasAuthoredValue() else ""
        if authored and config.color_space(authored) is None:
            errors.append(_error("UnknownColorSpace", prim, f"{prim.GetPath()}.{name}: colour space {authored!r} is "
                                 f"not in OCIO config {config.name}", name))
    return errors


def check_api_on_material(prim: Usd.Prim, time_range=None) -> list:
    """SubEditMaterialAPI belongs on UsdShade.Material prims only."""
    if has_material_api(prim) and not prim.IsA(UsdShade.Material):
        return [_error("ApiNotOnMaterial", prim,
                       f"{prim.GetPath()} has {schema.MATERIAL_API} but is a {prim.GetTypeName() or 'typeless prim'}, "
                       "not a Material")]
    return []


def _positive(prim: Usd.Prim, name: str, required: bool) -> list:
    value = prim.GetAttribute(name).Get()
    if value is None:
        return [_error("MissingValue", prim, f"{prim.GetPath()}.{name} has no value", name)] if required else []
    if not (math.isfinite(value) and value > 0):
        return [_error("NotPositive", prim, f"{prim.GetPath()}.{name} = {value} must be positive", name)]
    return []


def check_material_parameters(prim: Usd.Prim, time_range=None) -> list:
    """Scalars of SubEditMaterialAPI: positive radius, pitch, scale, ior, segments; shape segments 0 or a
    multiple of segments; finite fit error."""
    if not has_material_api(prim):
        return []
    errors = []
    for name in (MAX_RADIUS, PIXEL_PITCH):
        errors += _positive(prim, name, required=True)
    for name in (SCALE, IOR, SEGMENTS):
        errors += _positive(prim, name, required=False)
    n, m = prim.GetAttribute(SEGMENTS).Get(), prim.GetAttribute(SHAPE_SEGMENTS).Get()
    if m and n and n > 0 and (m < 0 or m % n):
        errors.append(_error("ShapeSegmentsMismatch", prim, f"{prim.GetPath()}.{SHAPE_SEGMENTS} = {m} is not a "
                             f"multiple of {SEGMENTS} = {n} (0 means the same)", SHAPE_SEGMENTS))
    fit = prim.GetAttribute(FIT_ERROR).Get()
    if fit is not None and not all(math.isfinite(e) and e >= 0 for e in fit):
        errors.append(_error("BadFitError", prim,
                             f"{prim.GetPath()}.{FIT_ERROR} = {tuple(fit)} must be finite and >= 0", FIT_ERROR))
    return errors


def _load_texture(prim: Usd.Prim, name: str, reader, errors: list):
    attr = prim.GetAttribute(name)
    value = attr.Get()
    if value is None or not value.path:
        errors.append(_error("MissingTexture", prim, f"{prim.GetPath()}.{name} is not authored", name))
        return None
    if not value.resolvedPath:
        errors.append(_error("MissingTexture", prim, f"{prim.GetPath()}.{name}: @{value.path}@ not found", name))
        return None
    try:
        return reader(value.resolvedPath)
    except InputError as exc:
        errors.append(_error("UnreadableTexture", prim, f"{prim.GetPath()}.{name}: {exc}", name))
        return None


def _value_problems(prim: Usd.Prim, name: str, data: np.ndarray, what: str, strict: bool) -> list:
    bad_finite = int(np.count_nonzero(~np.isfinite(data)))
    low = data <= 0 if strict else data < 0
    bad_sign = int(np.count_nonzero(low & np.isfinite(data)))
    errors = []
    if bad_finite:
        errors.append(_error("NonFiniteValues", prim,
                             f"{prim.GetPath()}.{name}: {bad_finite} non-finite {what} values", name))
    if bad_sign:
        errors.append(_error("NegativeValues", prim, f"{prim.GetPath()}.{name}: {bad_sign} {what} values "
                             f"{'<= 0' if strict else '< 0'}", name))
    return errors


def check_material_textures(prim: Usd.Prim, time_range=None) -> list:
    """The three textures exist, read, have the right channels for the shape's segments (``shapeSegments``,
    else ``segments``), agree in size, hold sane values."""
    if not has_material_api(prim):
        return []
    errors: list = []
    fit_segments = prim.GetAttribute(SEGMENTS).Get()
    authored = prim.GetAttribute(SHAPE_SEGMENTS).Get()
    segments, knots_attr = (authored, SHAPE_SEGMENTS) if authored else (fit_segments, SEGMENTS)
    albedo = _load_texture(prim, ALBEDO, textures.read_rgb, errors)
    rng = _load_texture(prim, RANGE, textures.read_rgb, errors)
    shape_file = _load_texture(prim, SHAPE, textures.read_exr, errors)
    shape = None
    if shape_file is not None:
        pixels, names, spec = shape_file
        found = textures.shape_segments(names)
        header = textures.header_shape_segments(spec)
        header_n = spec.getattribute(textures.SEGMENTS_ATTR)
        if authored and fit_segments and (authored < 0 or authored % fit_segments):
            pass  # an inconsistent shapeSegments is MaterialParameters' one finding, not a second one here
        elif found is None or len(names) != 3 * (segments + 1) or found != segments:
            errors.append(_error("ShapeChannelMismatch", prim,
                                 f"{prim.GetPath()}.{SHAPE}: {len(names)} channels"
                                 f"{f' (knots up to s{found:02d})' if found is not None else ''}, but "
                                 f"{knots_attr} = {segments} needs {3 * (segments + 1)}", SHAPE))
        elif header is not None and header != segments:
            errors.append(_error("ShapeChannelMismatch", prim, f"{prim.GetPath()}.{SHAPE}: header says "
                                 f"{header} shape segments, {knots_attr} = {segments}", SHAPE))
        elif header_n is not None and int(header_n) != fit_segments:
            errors.append(_error("ShapeChannelMismatch", prim, f"{prim.GetPath()}.{SHAPE}: header says "
                                 f"{header_n} segments, {SEGMENTS} = {fit_segments}", SHAPE))
        else:
            shape = pixels
        radius = spec.getattribute(textures.MAX_RADIUS_ATTR)
        authored = prim.GetAttribute(MAX_RADIUS).Get()
        if radius is not None and authored is not None and not math.isclose(radius, authored, rel_tol=1e-6):
            errors.append(_error("MaxRadiusMismatch", prim, f"{prim.GetPath()}.{SHAPE}: header maxRadius {radius} "
                                 f"differs from {MAX_RADIUS} = {authored}", SHAPE))
    loaded = {ALBEDO: albedo, RANGE: rng, SHAPE: shape_file[0] if shape_file is not None else None}
    if prim.GetAttribute(FIT_ERROR_MAP).HasAuthoredValue():
        error_file = _load_texture(prim, FIT_ERROR_MAP, textures.read_exr, errors)
        if error_file is not None:
            if error_file[1] != ["Y"]:
                errors.append(_error("ErrorMapChannels", prim, f"{prim.GetPath()}.{FIT_ERROR_MAP}: channels "
                                     f"{', '.join(error_file[1])}, expected Y", FIT_ERROR_MAP))
            loaded[FIT_ERROR_MAP] = error_file[0]
    sizes = {name: data.shape[1::-1] for name, data in loaded.items() if data is not None}
    if len(set(sizes.values())) > 1:
        listing = ", ".join(f"{name.split(':')[1]} {w}x{h}" for name, (w, h) in sizes.items())
        errors.append(_error("TextureSizeMismatch", prim, f"{prim.GetPath()}: texture sizes disagree ({listing})"))
    if albedo is not None:
        errors += _value_problems(prim, ALBEDO, albedo, "albedo", strict=False)
    if rng is not None:
        errors += _value_problems(prim, RANGE, rng, "range", strict=True)
    if shape is not None:
        errors += _value_problems(prim, SHAPE, shape, "shape", strict=True)
    return errors


def _token_problems(prim: Usd.Prim) -> list:
    """Token-valued properties (single tokens and token arrays) holding tokens the schema does not allow."""
    errors = []
    for name, allowed in ALLOWED_TOKENS.get(prim.GetTypeName(), {}).items():
        value = prim.GetAttribute(name).Get()
        values = [value] if isinstance(value, str) else list(value or [])
        bad = [v for v in values if v not in allowed]
        if bad:
            errors.append(_error("UnknownToken", prim, f"{prim.GetPath()}.{name} = {', '.join(map(str, bad))} is "
                                 f"not one of {', '.join(allowed)}", name))
    return errors


def check_op_parameters(prim: Usd.Prim, time_range=None) -> list:
    """Edit ops: tokens among the allowed ones, scribbles paired and in [0, 1], mask present and readable."""
    if not prim.IsA(Tf.Type.FindByName(OP_BASE)):
        return []
    errors = _token_problems(prim)
    points = prim.GetAttribute(SCRIBBLE_POINTS).Get()
    values = prim.GetAttribute(SCRIBBLE_VALUES).Get()
    if (points is not None or values is not None) and len(points or []) != len(values or []):
        errors.append(_error("ScribbleMismatch", prim, f"{prim.GetPath()}: {len(points or [])} scribble points but "
                             f"{len(values or [])} values", SCRIBBLE_VALUES))
    elif values is not None and not all(0.0 <= v <= 1.0 for v in values):
        errors.append(_error("ScribbleValues", prim, f"{prim.GetPath()}.{SCRIBBLE_VALUES} must lie in [0, 1]",
                             SCRIBBLE_VALUES))
    if prim.GetAttribute(MASK).HasAuthoredValue():
        _load_texture(prim, MASK, textures.read_exr, errors)
    return errors


_STAGE_VALIDATORS = {"subedit:SchemaRegistered": check_schema_registered,
                     "subedit:ColorConfiguration": check_color_configuration}
_PRIM_VALIDATORS = {
    "subedit:TextureColorSpaces": check_texture_color_spaces,
    "subedit:ApiOnMaterial": check_api_on_material,
    "subedit:MaterialParameters": check_material_parameters,
    "subedit:MaterialTextures": check_material_textures,
    "subedit:OpParameters": check_op_parameters,
}


def _skip_pseudo_root(fn):
    def task(prim, time_range):
        return [] if prim.IsPseudoRoot() else fn(prim, time_range)
    return task


def register_validators() -> None:
    """Register the SubEdit validators with USD's validation registry (idempotent)."""
    registry = UsdValidation.ValidationRegistry()
    for name, fn in _STAGE_VALIDATORS.items():
        if not registry.HasValidator(name):
            meta = UsdValidation.ValidatorMetadata(name=name, doc=fn.__doc__, keywords=[KEYWORD])
            registry.RegisterStageValidator(meta, fn)
    for name, fn in _PRIM_VALIDATORS.items():
        if not registry.HasValidator(name):
            meta = UsdValidation.ValidatorMetadata(name=name, doc=fn.__doc__, keywords=[KEYWORD])
            registry.RegisterPrimValidator(meta, _skip_pseudo_root(fn))


def validators(include_builtin: bool = True) -> list:
    """The validators :func:`validate_stage` runs: SubEdit's, plus USD's own when asked."""
    register_validators()
    registry = UsdValidation.ValidationRegistry()
    keywords = [KEYWORD, *BUILTIN_KEYWORDS] if include_builtin else [KEYWORD]
    names = [meta.name for meta in registry.GetValidatorMetadataForKeywords(keywords) if not meta.isSuite]
    if include_builtin:
        names += [name for name in BUILTIN_VALIDATORS if registry.HasValidator(name)]
    return list(registry.GetOrLoadValidatorsByName(sorted(set(names))))


def _site(site: UsdValidation.ValidationErrorSite) -> str:
    if site.IsProperty():
        return str(site.GetProperty().GetPath())
    if site.IsPrim():
        return str(site.GetPrim().GetPath())
    layer = site.GetLayer()
    return layer.identifier if layer else str(Sdf.Path.absoluteRootPath)


#: USD's finding for a shader whose ``info:id`` its shader registry (Sdr) does not know.
MISSING_SHADER_ID = "MissingShaderIdInRegistry"


def _upstream_shaders(output: UsdShade.Output) -> set[str]:
    """Paths of the shaders feeding ``output``, transitively."""
    found: set[str] = set()
    pending = [output]
    while pending:
        sources, _ = pending.pop().GetConnectedSources()
        for info in sources:
            prim = info.source.GetPrim()
            path = str(prim.GetPath())
            if path in found or not prim.IsA(UsdShade.Shader):
                continue
            found.add(path)
            pending += [i for i in UsdShade.Shader(prim).GetInputs() if i.HasConnectedSource()]
    return found


def render_context_shaders(stage: Usd.Stage) -> dict[str, str]:
    """Shaders (path -> render context) that feed only render-context outputs of materials, such as
    ``outputs:mtlx:surface`` or ``outputs:ri:surface``, and no universal output."""
    contexts: dict[str, set[str]] = {}
    universal: set[str] = set()
    for prim in stage.Traverse():
        if not prim.IsA(UsdShade.Material):
            continue
        for output in UsdShade.Material(prim).GetOutputs():
            context, _, _ = output.GetBaseName().rpartition(":")
            shaders = _upstream_shaders(output)
            if context:
                for path in shaders:
                    contexts.setdefault(path, set()).add(context)
            else:
                universal |= shaders
    return {path: ",".join(sorted(names)) for path, names in contexts.items() if path not in universal}


def unregistered_shaders(stage: Usd.Stage) -> dict[str, str]:
    """Render-context shaders (path -> "context: id") whose ``info:id`` this USD's shader registry lacks:
    the renderer's plugins (MaterialX, RenderMan) are not installed here, so USD cannot check them."""
    registry = Sdr.Registry()
    found = {}
    for path, context in render_context_shaders(stage).items():
        shader_id = UsdShade.Shader(stage.GetPrimAtPath(path)).GetShaderId()
        if shader_id and registry.GetShaderNodeByIdentifier(shader_id) is None:
            found[path] = f"{context}: {shader_id}"
    return found


def _site_prims(sites: list[str]) -> set[str]:
    """The prim paths of finding sites (a layer site is kept as it is, so it never matches a prim)."""
    return {str(Sdf.Path(s).GetPrimPath()) if Sdf.Path.IsValidPathString(s) else s for s in sites}


def validate_stage(stage: Usd.Stage, include_builtin: bool = True) -> list[Finding]:
    """Run the validators on ``stage`` and return the findings, most severe first, in a stable order.

    Shaders of other renderers' render contexts that this USD's registry does not know are not
    findings of the stage (:func:`unregistered_shaders` lists them; ``subedit check`` says so).
    """
    context = UsdValidation.ValidationContext(validators(include_builtin))
    unchecked = unregistered_shaders(stage)
    findings = []
    for error in context.Validate(stage):
        if error.HasNoError():
            continue
        sites = [_site(s) for s in error.GetSites()]
        if error.GetName() == MISSING_SHADER_ID and _site_prims(sites) <= unchecked.keys() and sites:
            continue
        validator = error.GetValidator()
        findings.append(Finding(
            validator=validator.GetMetadata().name if validator else "",
            name=error.GetName(),
            severity=_SEVERITY.get(error.GetType(), "info"),
            message=error.GetMessage(),
            sites=tuple(sites)))
    rank = {"error": 0, "warning": 1, "info": 2}
    return sorted(set(findings), key=lambda f: (rank[f.severity], f.sites, f.validator, f.name, f.message))
