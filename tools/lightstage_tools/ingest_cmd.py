"""Turn a capture's frames into a reflectance field (Zarr store).

Reads the capture (capture.json and frames, per ../shared/spec/capture-format.md), linearises,
subtracts the dark frame, divides by the flat field, merges exposure passes to HDR,
undistorts, divides by the per-light intensity and the light colour; finds lens flare and the
phi bar; separates the polarised passes if the capture has them; writes FIELD atomically
(nothing is left at FIELD if it fails). The plan's ingest steps (see README, "The plan").
"""

from __future__ import annotations

from pathlib import Path

from lightstage_tools.plan_args import add_plan_arguments, plan_options

STAGES = ("ingest",)


def add_arguments(p):
    p.add_argument("capture", type=Path, help="capture directory (or its capture.json)")
    p.add_argument("--out", type=Path, required=True, help="reflectance field to write (FIELD)")
    p.add_argument("--report", type=Path, help="also write the capture QA report folder "
                                               "(as 'lightstage qa')")
    add_plan_arguments(p, STAGES)


def run(args):
    from lightstage.field import qa
    from lightstage.plan import ingest
    if args.report:
        qa.check_report_output(args.report, inputs=[args.capture, args.out])
    field = ingest(args.capture, args.out, plan_options(args, STAGES))
    if args.report:
        qa.write_report(qa.from_field(field), args.report, inputs=[args.capture, field])
    return 0
