"""Recover a camera's response curve from an exposure series (Debevec and Malik 1997).

Writes the curve as the capture format's response CSV (code, r, g, b; top code -> 1), for a
camera's "encoding": {"response": "..."}.
"""

from __future__ import annotations

from pathlib import Path

from lightstage.core.errors import LightstageError
from lightstage_tools.argtypes import number


def add_arguments(p):
    p.add_argument("images", nargs="+", type=Path, help="8-bit images of a static scene")
    p.add_argument("--exposures", required=True,
                   help="exposure times T1,T2,... (one per image, any proportional unit)")
    p.add_argument("--out", type=Path, required=True, help="response CSV to write")
    p.add_argument("--samples", type=number(1, 10**7, integer=True), default=200, help="pixels sampled (default 200)")
    p.add_argument("--smoothness", type=number(0), default=10.0, help="curve smoothness (lambda)")


def run(args):
    from lightstage.capture import response
    from lightstage.core import writer
    from lightstage.core.log import get_logger
    try:
        times = [float(t) for t in args.exposures.split(",")]
    except ValueError:
        raise LightstageError(None, f"--exposures {args.exposures!r} is not a list of numbers") from None
    if len(times) != len(args.images):
        raise LightstageError(None, f"{len(args.images)} images but {len(times)} exposure times")
    if len(times) < 2 or min(times) <= 0:
        raise LightstageError(None, "need at least two positive exposure times")
    writer.check_file_output(args.out, inputs=args.images)  # before any work
    curve = response.calibrate(response.read_images(args.images), times, args.samples,
                               args.smoothness)
    response.write_csv(args.out, curve, inputs=args.images)
    get_logger("calibrate").info("wrote %s (256 codes x 3 channels)", args.out)
    return 0
