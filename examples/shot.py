"""The example shot: a SubEdit material on a mesh, lit and framed, as a USD assembly layer.

Writes OUT_assembly.usda (default prim ``/Shot``) holding

* ``/Shot/Model``: a reference to the prepared mesh layer (``subedit mesh``), bound to
* ``/Shot/Looks/Wax``: a reference to the fitted material layer (``subedit fit``), with a variant
  set ``look``: ``wax`` (the material as fitted) and ``soft-wax`` (``subedit:scale = 2``: every
  scattering distance doubled, a more translucent wax);
* ``/Shot/Lights/Key``: a distant key light (illuminance 3, ``normalize``) sweeping from 35 to
  55 degrees over the frame range, and ``/Shot/Lights/Fill``: a uniform dome (radiance 0.12);
* ``/Shot/Camera``: a 50 mm lens framing the model from the front (+Z), and
* ``/Render/Settings`` (the stage's ``renderSettingsPrimPath``): resolution, the camera and a
  product ``renders/shot.####.exr``; ``startTimeCode``/``endTimeCode`` give the frame range.

and OUT.usda, the shot: a root layer with the same stage metadata over the assembly, where
department layers (``lookdev_a.usda`` ...) are then inserted by ``subedit edit --add-sublayer``.

    python examples/shot.py OUT.usda --model bunny.usda --material material/yellow_wax.usda
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import subedit  # noqa: F401  (registers the schema before any stage is opened)
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade
from subedit.io import atomic, colour
from subedit.usd import material_io, stage_io

LOOKS = {"wax": 1.0, "soft-wax": 2.0}


def _relative(target: Path, layer: Path) -> str:
    return "./" + os.path.relpath(target, layer.parent).replace(os.sep, "/")


def model_bounds(model: Path) -> Gf.Range3d:
    """World bounds of the model layer's default prim, in its own units."""
    stage = Usd.Stage.Open(str(model))
    return UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"]).ComputeWorldBound(
        stage.GetDefaultPrim()).ComputeAlignedRange()


def build_shot(out: Path, model: Path, material: Path, resolution: tuple[int, int] = (480, 360),
               frames: tuple[int, int] = (1, 3), embed_config: bool = False) -> Path:
    """Write the assembly (module notes) as ``OUT_assembly.usda`` and the shot ``out``: a root layer
    with the same stage metadata whose only sublayer is the assembly, so department layers can be
    inserted above it (``subedit edit --add-sublayer``) without rewriting the layer that defines
    the material. Returns ``out``."""
    out = Path(out)
    assembly = out.with_name(f"{out.stem}_assembly{out.suffix}")
    _write(assembly, lambda stage: _author_shot(stage, assembly, model, material, resolution, frames, embed_config))

    def root(stage: Usd.Stage) -> None:
        source = Usd.Stage.Open(str(assembly))
        for key in ("defaultPrim", "metersPerUnit", "upAxis", "startTimeCode", "endTimeCode",
                    "renderSettingsPrimPath", "colorConfiguration", "colorManagementSystem"):
            if source.HasAuthoredMetadata(key):
                stage.SetMetadata(key, source.GetMetadata(key))
        stage.GetRootLayer().subLayerPaths.append(_relative(assembly, out))

    return _write(out, root)


def _write(out: Path, author) -> Path:
    """Author a new layer beside ``out`` (so its relative references resolve meanwhile), then rename it."""
    with atomic.replace_file(out, "layer") as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        author(stage)
        if not stage.GetRootLayer().Save():
            raise OSError(f"cannot save {tmp}")
    return out


def _author_shot(stage: Usd.Stage, out: Path, model: Path, material: Path, resolution: tuple[int, int],
                 frames: tuple[int, int], embed_config: bool = False) -> None:
    model_stage = Usd.Stage.Open(str(model))
    mpu = UsdGeom.GetStageMetersPerUnit(model_stage)
    bounds = model_bounds(model)
    centre, size = bounds.GetMidpoint(), bounds.GetSize()
    shot = UsdGeom.Xform.Define(stage, "/Shot")
    # OCIO is named as the colour management system; a config file (a copy of the one in use:
    # $OCIO, else the built-in) only on request, so the studio's $OCIO governs by default.
    config = _relative(colour.write_color_config(out.parent), out) if embed_config else None
    stage_io.set_stage_metadata(stage, "Shot", mpu, color_config=config, up_axis=UsdGeom.GetStageUpAxis(model_stage))
    stage.SetStartTimeCode(frames[0])
    stage.SetEndTimeCode(frames[1])
    shot.GetPrim().SetKind("assembly")

    model_prim = stage.DefinePrim("/Shot/Model")
    model_prim.GetReferences().AddReference(_relative(model, out))
    look = UsdShade.Material.Define(stage, "/Shot/Looks/Wax")
    look.GetPrim().GetReferences().AddReference(_relative(material, out))
    UsdShade.MaterialBindingAPI.Apply(model_prim).Bind(look)
    variants = look.GetPrim().GetVariantSets().AddVariantSet("look")
    for name, scale in LOOKS.items():
        variants.AddVariant(name)
        variants.SetVariantSelection(name)
        with variants.GetVariantEditContext():
            look.GetPrim().GetAttribute(material_io.SCALE).Set(scale)
    variants.SetVariantSelection("wax")

    key = UsdLux.DistantLight.Define(stage, "/Shot/Lights/Key")
    key.CreateIntensityAttr(3.0)
    key.CreateNormalizeAttr(True)
    key.CreateAngleAttr(1.0)
    sweep = key.AddRotateYOp()
    sweep.Set(35.0, frames[0])
    sweep.Set(55.0, frames[1])
    key.AddRotateXOp().Set(-30.0)
    fill = UsdLux.DomeLight.Define(stage, "/Shot/Lights/Fill")
    fill.CreateIntensityAttr(0.12)

    cam = UsdGeom.Camera.Define(stage, "/Shot/Camera")
    width, height = resolution
    aperture = 36.0  # mm of film
    focal = 50.0
    # Distance so the model's larger side fills 80 % of the frame's width or height.
    fov = 2 * math.atan(0.5 * aperture / focal)
    span = max(size[0], size[1] * width / height) / 0.8
    distance = 0.5 * span / math.tan(fov / 2) + 0.5 * size[2]
    cam.AddTranslateOp().Set(Gf.Vec3d(centre[0], centre[1], centre[2] + distance))
    per_mm = 1.0 / (100.0 * mpu)  # USD camera lengths are in tenths of a scene unit
    cam.CreateFocalLengthAttr(focal * per_mm)
    cam.CreateHorizontalApertureAttr(aperture * per_mm)
    cam.CreateVerticalApertureAttr(aperture * height / width * per_mm)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1 * distance, 10.0 * distance))

    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(width, height))
    settings.CreateCameraRel().SetTargets([cam.GetPath()])
    product = UsdRender.Product.Define(stage, "/Render/Products/Beauty")
    product.CreateProductNameAttr("renders/shot.####.exr")
    settings.CreateProductsRel().SetTargets([product.GetPath()])
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the assembly layer to write")
    parser.add_argument("--model", type=Path, required=True, help="mesh layer from subedit mesh")
    parser.add_argument("--material", type=Path, required=True, help="material layer from subedit fit")
    parser.add_argument("--resolution", default="480x360", help="render settings resolution WxH")
    parser.add_argument("--frames", default="1:3", help="frame range START:END")
    parser.add_argument("--embed-config", action="store_true",
                        help="copy the OCIO config in use beside the layer and name it as its colorConfiguration")
    args = parser.parse_args()
    w, h = (int(v) for v in args.resolution.split("x"))
    start, end = (int(v) for v in args.frames.split(":"))
    print(f"wrote {build_shot(args.out, args.model, args.material, (w, h), (start, end), args.embed_config)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
