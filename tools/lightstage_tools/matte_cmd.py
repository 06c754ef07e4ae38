"""Compute the environment matte of a capture's coded backdrop passes (Zongker et al. 1999).

For each pixel of one camera: the backdrop rectangle it sees (reflected or refracted) and its
RGB coefficient, from the black, white and Gray-code stripe passes declared under the
manifest's "x-environment-matte" ('lightstage simulate --object glass --matte' writes them).
Writes MATTE.exr (channels x0 x1 y0 y1 rho.R rho.G rho.B; region and bits in the header).
Composite it with 'lightstage matte-composite'.
"""

from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    p.add_argument("capture", type=Path, help="capture directory with coded backdrop passes")
    p.add_argument("--out", type=Path, required=True, help="MATTE.exr to write")
    p.add_argument("--camera", help="camera (default: the first)")


def run(args):
    from lightstage.core import writer
    from lightstage.relight import matte
    writer.check_file_output(args.out, inputs=[args.capture])      # before any work
    matte.extract(args.capture, args.camera).write(args.out, inputs=[args.capture])
    return 0
