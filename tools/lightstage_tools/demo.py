"""``make demo``: the whole chain on data the demo makes itself.

Each step logs what it read and wrote; the pictures land in OUT (default ``out/demo``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lightstage import log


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
    capture = out / "capture"
    steps = [
        ["simulate", capture, "--size", args.size, "--seed", "1"],
    ]
    for step in steps:
        print(f"\n$ lightstage {' '.join(map(str, step))}", flush=True)
        rc = cli([str(s) for s in step])
        if rc:
            return rc
    print(f"\ndemo done: pictures in {out}/ (capture/contact_sheet.png, capture/mosaic_left.png)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
