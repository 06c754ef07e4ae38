"""New viewpoints: seconds per 720 x 480 frame of `lightstage render`'s renderer, the first
frame (asset loaded, lighting projected, every visible texel resynthesised) and after a camera
move (the renderer's caches kept: only view-dependent work redone), and after turning the
dome. The asset is the compression benchmark's (64 x 32 grid, two cameras at 160 x 120)."""

from __future__ import annotations

import statistics
import time
from importlib import resources
from pathlib import Path

RES = (720, 480)


def run(work: Path, report):
    from lightstage.asset import plugin_path
    plugin_path.register()
    from pxr import Sdf, Usd, UsdGeom, UsdLux
    from lightstage.render.renderer import Renderer
    from lightstage.render.scene import SceneReader
    from lightstage.render.usdcamera import define_camera
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
    from .bench_view import prepared_asset
    asset = prepared_asset(work.parent / "compress")
    env = str(resources.files("lightstage") / "data" / "envmaps" / "royal_esplanade_1k.hdr")
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.DefinePrim("/face").GetReferences().AddReference(str(asset))
    opts = SimulationOptions(out=None, size=RES)

    def camera(az):
        define_camera(stage, "/cam", make_camera(CameraPlacement("c", az, 0.0), opts))

    camera(0.0)
    dome = UsdLux.DomeLight.Define(stage, "/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(env))
    rot = UsdGeom.Xformable(dome).AddRotateYOp()
    rot.Set(0.0)
    reader = SceneReader(stage)
    renderer = Renderer()

    def frame():
        t0 = time.perf_counter()
        res = renderer.render(reader.items(), reader.camera("/cam", resolution=RES))
        return time.perf_counter() - t0, res

    first, res = frame()
    report.add("new view (azimuth 0), first frame 720x480", first, "s",
               f"{int(res.face.sum())} face pixels, {res.stats.get('texels', 0)} texels")
    moves = []
    for k in range(1, 6):
        camera(2.0 * k)
        moves.append(frame()[0])
    report.add("after a camera move (2 degrees), median of 5", statistics.median(moves), "s",
               "aim < 1 s")
    turns = []
    for k in range(1, 4):
        rot.Set(15.0 * k)
        turns.append(frame()[0])
    report.add("after turning the dome (15 degrees), median of 3", statistics.median(turns), "s")
