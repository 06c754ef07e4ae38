"""Calibrate light directions from chrome-sphere images (the highlights on a mirror ball).

CHROME_IMAGES are one image of the ball per light, in light order, or a single photometric-
stereo set (a folder or listing that import-ps reads, e.g. .../seitz/chrome), whose images and
mask are used. The ball is found from --mask (its circle fitted to sub-pixel precision) or,
without one, in the images. Each light is l = 2 (n.v) n - v for the ball's normal n at the
highlight, viewed orthographically along -Z (v = (0, 0, 1); x right, y up, z toward the camera,
image row 0 at the top) unless --pinhole gives the camera and the ball's position. Writes JSON
with the directions, per-image confidence, highlight pixels and the sphere; --picture draws
them; --reference compares with known directions.
"""

from __future__ import annotations

import sys
from pathlib import Path

from lightstage.core.errors import LightstageError
from lightstage_tools.argtypes import number, numbers


def add_arguments(p):
    p.add_argument("images", nargs="+", type=Path, metavar="CHROME_IMAGES",
                   help="chrome-sphere images, one per light in order, or one set folder/listing")
    p.add_argument("--out", type=Path, required=True, help="light calibration JSON to write")
    p.add_argument("--mask", type=Path, help="mask of the ball (non-zero = ball)")
    p.add_argument("--picture", type=Path, help="also write a PNG with the sphere and highlights")
    p.add_argument("--reference", type=Path,
                   help="known light directions (lights.txt, light_directions.txt or JSON) to "
                        "compare with; the angular differences are printed and stored")
    p.add_argument("--pinhole", metavar="FX,FY,CX,CY",
                   help="a pinhole camera's intrinsics instead of orthographic viewing (needs "
                        "--sphere-center and --sphere-radius)")
    p.add_argument("--sphere-center", metavar="X,Y,Z",
                   help="the ball's centre in camera coordinates (x right, y down, z forward), m")
    p.add_argument("--sphere-radius", type=number(0), help="the ball's radius, metres")


def run(args):
    import numpy as np
    from lightstage.capture import lightcal, photometric
    from lightstage.core import writer
    images, mask = list(args.images), args.mask
    if len(images) == 1 and (images[0].is_dir() or images[0].suffix.lower() == ".txt"):
        pset = photometric.find_set(images[0])
        images = pset.images
        mask = mask or pset.mask
    sphere = None
    if args.pinhole:
        if args.sphere_center is None or args.sphere_radius is None:
            raise LightstageError(None, "--pinhole needs --sphere-center and --sphere-radius")
        if args.sphere_radius <= 0:
            raise LightstageError(None, "--sphere-radius must be positive")
        fx, fy, cx, cy = numbers(args.pinhole, "--pinhole", 4)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        sphere = lightcal.PinholeSphere(K, np.array(numbers(args.sphere_center,
                                                            "--sphere-center", 3)),
                                        args.sphere_radius)
    elif args.sphere_center is not None or args.sphere_radius is not None:
        raise LightstageError(None, "--sphere-center and --sphere-radius go with --pinhole")
    inputs = [*args.images, mask, args.reference]
    writer.check_file_output(args.out, inputs=inputs)       # before any work
    if args.picture:
        writer.check_file_output(args.picture, inputs=inputs)
    calibration = lightcal.calibrate(images, mask=mask, sphere=sphere)
    if args.reference:
        diff = calibration.compare(photometric.read_directions(args.reference), args.reference)
        print(f"angular difference from {args.reference}: mean {diff.mean():.2f} deg, "
              f"median {np.median(diff):.2f}, max {diff.max():.2f} "
              f"(per light: {' '.join(f'{d:.2f}' for d in diff)})", file=sys.stdout)
    calibration.write(args.out, inputs=inputs)
    if args.picture:
        lightcal.write_picture(args.picture, lightcal.read_images(images), calibration,
                               inputs=inputs)
    return 0
