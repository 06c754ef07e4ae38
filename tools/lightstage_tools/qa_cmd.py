"""Capture QA report from the frames' thumbnails alone, while the subject is on the stage.

Decodes every frame of every camera into a thumbnail (nothing else is written), finds the
unusable lights as ingest would (declared, and those the artifact detection flags, each with
its reason), and writes the report folder DIR: index.html with the contact sheet, the flagged
lights on the light map and why, clipping and the noise floor per camera and pass, the LED
intensity spread, and what ingest will fill. The same report comes from 'lightstage ingest
--report DIR' and 'lightstage pipeline --report DIR'.
"""

from __future__ import annotations

import os
from pathlib import Path


def add_arguments(p):
    p.add_argument("capture", type=Path, help="capture directory (or its capture.json)")
    p.add_argument("--report", type=Path, required=True, help="report folder to write (DIR)")
    p.add_argument("--threads", type=int, default=max(1, min(4, os.cpu_count() or 1)),
                   help="frame-decoding threads")
    p.add_argument("--no-detect", action="store_true",
                   help="only the declared lights (no lens flare or occluder detection)")


def run(args):
    from lightstage.capture import manifest
    from lightstage.core.errors import LightstageError
    from lightstage.field import qa
    if args.threads < 1:
        raise LightstageError(None, f"--threads {args.threads}: at least 1")
    cap = manifest.load(args.capture)
    qa.check_report_output(args.report, inputs=[cap.root])
    result = qa.from_capture(cap, threads=args.threads, detect=not args.no_detect)
    qa.write_report(result, args.report, inputs=[cap.root])
    for cam in result.cameras:
        counts = ", ".join(f"{k} {len(v)}" for k, v in cam.flagged.items() if v) or "none"
        print(f"camera {cam.camera}: {int(cam.valid.sum())} of {len(cam.valid)} lights usable; "
              f"flagged: {counts}")
    print(f"wrote {args.report / 'index.html'}")
    return 0
