"""The renderer on a production stage (docs/design.md section 5.6): the demo shot against the same
shot with a floor, a subdivision-surface bunny and 50 instanced wax pebbles.

* **demo**: ``examples/shot.py``'s assembly of pymeshlab's bunny remeshed to the wax's shading-point
  spacing (``subedit mesh --for-material``: edges of half the smallest range), the demo wax
  (``model.analytic.demo_material``), the key and dome lights and the camera.
* **mixed**: the same shot where the bunny is remeshed at a 4x coarser base resolution and marked
  ``subdivisionScheme = catmullClark`` (the renderer refines it back to the spacing, two levels),
  plus a floor bound to a ``UsdPreviewSurface`` (diffuse, specular lobe) and a ``PointInstancer``
  of 50 small wax pebbles (a Catmull-Clark cube cage, refined too) scattered around the bunny.

Each shot is rendered by ``render.shot.render_frames`` (what ``subedit render`` runs: scene
extraction, subdivision, materials, device set-up and the three passes), once to compile the
kernels and then ``--repeats`` times; the best total and its passes are reported, with the shading
points per kind and the pairs. Prints a table and writes ``stages_<device>.json`` and a bar chart
``stages_<device>.png`` into ``--out``.

    python benchmarks/stages.py --device cpu --resolution 240x180
    python benchmarks/stages.py --device cuda --resolution 1920x1080
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
sys.path.insert(0, str(ROOT / "examples"))

import pymeshlab  # noqa: E402
import shot as example_shot  # noqa: E402  (examples/shot.py)
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade  # noqa: E402
from subedit.mesh import prep  # noqa: E402
from subedit.model import analytic  # noqa: E402
from subedit.model.material import EDGE_FRACTION  # noqa: E402
from subedit.render import shot  # noqa: E402
from subedit.usd import material_io  # noqa: E402

OUT = ROOT / "docs" / "benchmarks"
PEBBLES = 50
#: The bunny's base mesh in the mixed shot: edges this many times the spacing (refined back by subdivision).
COARSE = 4.0


def bunny() -> Path:
    return Path(pymeshlab.__file__).parent / "tests" / "sample_meshes" / "bunny.obj"


def build(folder: Path, resolution: tuple[int, int]) -> tuple[Path, Path, dict]:
    """The demo shot and the mixed shot in ``folder`` (module notes), and what it took to build them."""
    material = material_io.write_material(analytic.demo_material(64, 64), folder / "wax.usda", "Wax")
    spacing_mm = EDGE_FRACTION * float(analytic.demo_material(64, 64).range.min())
    t = time.perf_counter()
    fine = prep.prepare_mesh(bunny(), folder / "bunny.usda", edge_length_mm=spacing_mm, uv="planar", units="m",
                             scale=0.25, name="Bunny")
    coarse = prep.prepare_mesh(bunny(), folder / "bunny_coarse.usda", edge_length_mm=COARSE * spacing_mm,
                               uv="planar", units="m", scale=0.25, name="Bunny")
    meshing = time.perf_counter() - t
    demo = example_shot.build_shot(folder / "demo.usda", folder / "bunny.usda", material, resolution, (1, 1))
    mixed = example_shot.build_shot(folder / "mixed.usda", folder / "bunny_coarse.usda", material, resolution, (1, 1))
    _dress(mixed)
    return demo, mixed, {"meshing_s": meshing, "bunny_vertices": fine.vertices_after,
                         "coarse_bunny_vertices": coarse.vertices_after}


def _dress(path: Path) -> None:
    """The mixed shot's additions, in its root layer: subdivision, floor, pebbles."""
    stage = Usd.Stage.Open(str(path))
    model = stage.GetPrimAtPath("/Shot/Model")
    UsdGeom.Mesh(model).GetSubdivisionSchemeAttr().Set(UsdGeom.Tokens.catmullClark)
    box = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"]).ComputeWorldBound(model)
    lo, hi = box.ComputeAlignedRange().GetMin(), box.ComputeAlignedRange().GetMax()
    size = max(hi[0] - lo[0], hi[2] - lo[2])
    centre = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2]))

    floor = UsdGeom.Mesh.Define(stage, "/Shot/Set/Floor")
    half = 1.5 * size
    floor.CreatePointsAttr([Gf.Vec3f(centre[0] + x * half, lo[1], centre[1] + z * half)
                            for x, z in ((-1, -1), (-1, 1), (1, 1), (1, -1))])
    floor.CreateFaceVertexCountsAttr([4])
    floor.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    floor.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    look = UsdShade.Material.Define(stage, "/Shot/Looks/Floor")
    surface = UsdShade.Shader.Define(stage, "/Shot/Looks/Floor/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.45, 0.42, 0.4))
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.4)
    look.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(floor.GetPrim()).Bind(look)

    pebbles = UsdGeom.PointInstancer.Define(stage, "/Shot/Set/Pebbles")
    side = size / 15.0
    cube = UsdGeom.Mesh.Define(stage, "/Shot/Set/Pebbles/Protos/Pebble")
    cube.CreatePointsAttr([Gf.Vec3f(x * side / 2, (y + 1) * side / 2, z * side / 2)
                           for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)])
    cube.CreateFaceVertexCountsAttr([4] * 6)
    cube.CreateFaceVertexIndicesAttr([0, 2, 3, 1, 4, 5, 7, 6, 0, 1, 5, 4, 2, 6, 7, 3, 0, 4, 6, 2, 1, 3, 7, 5])
    cube.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.catmullClark)
    st = UsdGeom.PrimvarsAPI(cube).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    st.Set([Gf.Vec2f(0.25 + 0.5 * ((k >> 0) & 1), 0.25 + 0.5 * ((k >> 1) & 1)) for k in range(8)])
    UsdShade.MaterialBindingAPI.Apply(cube.GetPrim()).Bind(UsdShade.Material(stage.GetPrimAtPath("/Shot/Looks/Wax")))
    rng = np.random.default_rng(18)
    angle = rng.uniform(0, 2 * math.pi, PEBBLES)
    radius = size * rng.uniform(0.65, 1.3, PEBBLES)
    pebbles.CreatePrototypesRel().SetTargets([cube.GetPath()])
    pebbles.CreateProtoIndicesAttr([0] * PEBBLES)
    pebbles.CreatePositionsAttr([Gf.Vec3f(centre[0] + r * math.cos(a), lo[1], centre[1] + r * math.sin(a))
                                 for r, a in zip(radius, angle, strict=True)])
    spin = rng.uniform(0, math.pi, PEBBLES)
    pebbles.CreateOrientationsAttr([Gf.Quath(math.cos(s / 2), 0.0, math.sin(s / 2), 0.0) for s in spin])
    pebbles.CreateScalesAttr([Gf.Vec3f(float(k)) for k in rng.uniform(0.7, 1.3, PEBBLES)])
    stage.GetRootLayer().Save()


def measure(path: Path, device: str, repeats: int) -> dict:
    """Best of ``repeats`` renders (after one that compiles the kernels): passes, points, pairs."""
    options = shot.RenderOptions(device=device)
    next(shot.render_frames(path, [1.0], options=options))
    best = None
    for _ in range(repeats):
        frame = next(shot.render_frames(path, [1.0], options=options))
        if best is None or frame.seconds["total"] < best.seconds["total"]:
            best = frame
    return {"seconds": best.seconds, "shading_points": best.shading_points, "pairs": best.pairs,
            "points_by_kind": best.points_by_kind, "resolution": list(best.resolution), "warnings": best.warnings}


def chart(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    passes = list(shot.PASSES)
    fig, ax = plt.subplots(figsize=(7, 3.4))
    bottom = np.zeros(2)
    names = ["demo", "mixed"]
    for name in passes:
        values = np.array([record[n]["seconds"].get(name, 0.0) for n in names])
        ax.barh(names, values, left=bottom, label=name)
        bottom += values
    ax.set_xlabel(f"seconds per frame ({record['device']}, {record['demo']['resolution'][0]}x"
                  f"{record['demo']['resolution'][1]})")
    ax.legend(ncol=6, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.35))
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--resolution", default="240x180", help="WxH of both shots")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=OUT, help="folder for the JSON and chart")
    args = parser.parse_args()
    resolution = tuple(int(v) for v in args.resolution.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        demo, mixed, built = build(Path(tmp), resolution)
        record = {"device": args.device, **built, "demo": measure(demo, args.device, args.repeats),
                  "mixed": measure(mixed, args.device, args.repeats)}
    print(f"{'shot':6s} {'points':>9s} {'subedit':>9s} {'preview':>8s} {'pairs':>12s} " +
          " ".join(f"{p:>10s}" for p in shot.PASSES) + f" {'total':>8s}")
    for name in ("demo", "mixed"):
        r = record[name]
        print(f"{name:6s} {r['shading_points']:9d} {r['points_by_kind']['subedit']:9d} "
              f"{r['points_by_kind']['preview']:8d} {r['pairs']:12d} " +
              " ".join(f"{r['seconds'].get(p, 0.0):10.3f}" for p in shot.PASSES) + f" {r['seconds']['total']:8.3f}")
    args.out.mkdir(parents=True, exist_ok=True)
    tag = args.device.split(":")[0]
    (args.out / f"stages_{tag}.json").write_text(json.dumps(record, indent=1) + "\n")
    chart(record, args.out / f"stages_{tag}.png")
    print(f"wrote {args.out / f'stages_{tag}.json'} and {args.out / f'stages_{tag}.png'}")
    return 0


if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main))
