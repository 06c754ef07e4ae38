"""Import a photometric-stereo image set (Seitz or DiLiGenT layout) as an orthographic capture.

DIR is a DiLiGenT object folder (filenames.txt, light_directions.txt, light_intensities.txt,
mask.png, Normal_gt.mat), a Seitz listing (.../buddha.txt), a Seitz set folder (.../buddha,
with lights.txt and buddha.txt in its parent), or a folder holding lights.txt and the
listings (then --set picks one when there are several). The set's frame (x right, y up, z
toward the camera, image row 0 at the top) becomes the stage frame: one orthographic camera on
+Z looking toward -Z whose image spans --image-width metres. Frames are written as linear float
EXR with the set's values unchanged (integer codes scaled to [0, 1], times --scale), per-light
intensities go to lights.intensity, the mask to CAMERA/mask.png and ground-truth normals to
truth/CAMERA/normal.exr.
"""

from __future__ import annotations

from pathlib import Path

from lightstage.core.errors import LightstageError
from lightstage_tools.argtypes import number


def add_arguments(p):
    p.add_argument("dir", type=Path, help="the set: folder or Seitz listing file")
    p.add_argument("--out", type=Path, required=True,
                   help="capture directory to write (replaced atomically)")
    p.add_argument("--set", dest="set_name",
                   help="which Seitz set, when DIR holds several listings (e.g. buddha)")
    p.add_argument("--camera", default="front", help="the camera's name (default front)")
    p.add_argument("--image-width", type=number(0), default=0.1,
                   help="width of the image in the stage frame, metres: fixes K's pixels per "
                        "metre (default 0.1)")
    p.add_argument("--scale", type=number(0), default=1.0,
                   help="multiply every pixel value by this (default 1: values kept as they are)")
    p.add_argument("--lights", type=Path,
                   help="light directions to use instead of the set's: a calibrate-lights JSON "
                        "or a lights text file, in the set's frame")
    p.add_argument("--copy-frames", action="store_true",
                   help="copy the original images in as frames (integer codes, so ingest can "
                        "see clipping) instead of writing float EXR")


def run(args):
    from lightstage.capture import photometric
    if args.image_width <= 0:
        raise LightstageError(None, "--image-width must be positive")
    pset = photometric.find_set(args.dir, args.set_name)
    photometric.import_set(pset, args.out, camera=args.camera, image_width_m=args.image_width,
                           scale=args.scale, directions=args.lights,
                           copy_frames=args.copy_frames)
    return 0
