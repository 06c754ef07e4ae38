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

from lightstage import imageio, log, pictures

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
    steps = [
        ["simulate", capture, "--size", args.size, "--seed", "1"],
        ["ingest", capture, "--out", field],
        ["relight", field, *env_args, "--out", relit / "relit.exr", "--display",
         relit / "relit.png"],
    ]
    for step in steps:
        print(f"\n$ lightstage {' '.join(map(str, step))}", flush=True)
        rc = cli([str(s) for s in step])
        if rc:
            return rc
    relight_sheet(relit, out / "relight_sheet.png")
    print(f"\ndemo done, in {out}/:\n"
          f"  capture/contact_sheet.png, capture/mosaic_left.png   the capture (figs. 5, 3)\n"
          f"  relight_sheet.png                                    relit under two environments\n"
          f"  relit/                                               scene-linear EXRs, PNGs, light maps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
