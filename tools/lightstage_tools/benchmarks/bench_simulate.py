"""The virtual light stage: 2 cameras x 2048 lights at 360 x 240 (issue: "within a few minutes
on 2 cores"), and 720 x 480 for one camera."""

from __future__ import annotations

import shutil

from .common import run_measured


def run(work, report):
    for size, cams in (("360x240", "left:-30,right:30"), ("720x480", "left:-30")):
        out = work / f"cap_{size}"
        shutil.rmtree(out, ignore_errors=True)
        seconds, peak = run_measured(["simulate", out, "--size", size, "--cameras", cams])
        n_cams = cams.count(",") + 1
        report.add(f"simulate {n_cams} camera(s) x 2048 lights at {size}", seconds, "s")
        report.add("  frames per second", n_cams * 2048 / seconds, "frames/s")
        report.add("  peak memory", peak, "MiB")
        shutil.rmtree(out, ignore_errors=True)
