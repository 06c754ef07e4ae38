"""``make demo``: the whole chain on data the demo makes itself.

simulate a capture -> ingest it into a reflectance field -> relight it under two real
environments (EXR, PNG, light maps and a side-by-side sheet) -> ... Each step logs what it
read and wrote; everything lands in OUT (default ``out/demo``).
"""

from __future__ import annotations

import argparse
import os
import sys
from importlib import resources
from pathlib import Path

import numpy as np

from lightstage.core import imageio, log, pictures

ENVS = ("venice_sunset_1k.hdr", "royal_esplanade_1k.hdr")


def env_path(name: str) -> Path:
    return Path(str(resources.files("lightstage") / "data" / "envmaps" / name))


def relight_sheet(relit_dir: Path, out: Path, cameras=("left", "right")) -> None:
    """Side by side: each environment's relit cameras, with its filtered light map."""
    import cv2
    rows = []
    for env in ENVS:
        stem = Path(env).stem
        cells = []
        for cam in cameras:
            img, _ = imageio.read_image(relit_dir / f"relit_{cam}_{stem}.png", channels=3)
            cells.append(pictures.label(img, f"{cam}, {stem}"))
        lm, _ = imageio.read_image(relit_dir / f"relit_{stem}_lightmap.png", channels=3)
        h = cells[0].shape[0]
        lm = cv2.resize(lm, (2 * h, h), interpolation=cv2.INTER_NEAREST)
        cells.append(lm)
        widths = [c.shape[1] for c in cells]
        row = np.zeros((h, sum(widths) + 2 * len(cells), 3), np.float32)
        x = 0
        for c in cells:
            row[:, x:x + c.shape[1]] = c
            x += c.shape[1] + 2
        rows.append(row)
    imageio.write_png(out, np.concatenate(rows, axis=0))


def new_view_stage(out: Path, asset: Path, env: Path) -> Path:
    """A shot: the asset referenced, a camera between the capture cameras, a dome light."""
    from lightstage.asset import plugin_path
    plugin_path.register()
    from pxr import Sdf, Usd, UsdGeom, UsdLux
    from lightstage.render.usdcamera import define_camera
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
    w, h = 240, 160
    path = out / "shot.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.DefinePrim("/shot", "Xform")
    stage.DefinePrim("/shot/face").GetReferences().AddReference(
        str(Path(asset).relative_to(out)))
    cam = make_camera(CameraPlacement("front", 0.0, 5.0), SimulationOptions(out=None, size=(w, h)))
    define_camera(stage, "/shot/camera", cam)
    dome = UsdLux.DomeLight.Define(stage, "/shot/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(env)))
    dome.CreateTextureFormatAttr("latlong")
    stage.GetRootLayer().Save()
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--size", default="240x160", help="capture image size WxH")
    args = p.parse_args(argv)
    log.configure(0)
    os.environ.setdefault("LIGHTSTAGE_PROGRESS", "1")
    from lightstage_tools.cli import main as cli
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    capture, field, relit = out / "capture", out / "field", out / "relit"
    env_args = [a for e in ENVS for a in ("--env", env_path(e))]
    asset = out / "asset" / "face.usd"
    steps = [
        ["simulate", capture, "--size", args.size, "--seed", "1"],
        ["ingest", capture, "--out", field],
        ["relight", field, *env_args, "--out", relit / "relit.exr", "--display",
         relit / "relit.png"],
        ["analyze", field, "--maps", out / "maps"],
        ["publish", field, "--out", asset],
        ["validate", asset],
        ["relight", asset, "--env", env_path(ENVS[1]), "--out", out / "texture" / "relit.exr",
         "--display", out / "texture" / "relit.png"],
    ]
    for step in steps:
        print(f"\n$ lightstage {' '.join(map(str, step))}", flush=True)
        rc = cli([str(s) for s in step])
        if rc:
            return rc
    relight_sheet(relit, out / "relight_sheet.png")
    shot = new_view_stage(out, asset, env_path(ENVS[0]))
    step = ["render", shot, "--camera", "/shot/camera", "--res", args.size, "--out",
            out / "render" / "front.exr", "--display", out / "render" / "front.png"]
    print(f"\n$ lightstage {' '.join(map(str, step))}", flush=True)
    rc = cli([str(s) for s in step])
    if rc:
        return rc
    print(f"\ndemo done, in {out}/:\n"
          f"  capture/contact_sheet.png, capture/mosaic_left.png   the capture (figs. 5, 3)\n"
          f"  relight_sheet.png                                    relit under two environments\n"
          f"  relit/                                               scene-linear EXRs, PNGs, light maps\n"
          f"  maps/<camera>/*.png                                  normals, albedo, specular (fig. 14)\n"
          f"  asset/face.usd, asset/face.data/                     the published USD asset\n"
          f"  texture/relit.png                                    the asset relit in texture space\n"
          f"  render/front.png                                     a new view between the cameras\n"
          f"  shot.usda                                            the stage it was rendered from")
    return 0


if __name__ == "__main__":
    sys.exit(main())
