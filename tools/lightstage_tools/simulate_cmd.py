"""Write a virtual light-stage capture with ground truth.

Renders a head (the shipped Lee Perry-Smith scan, or --mesh) with spatially varying skin
(diffuse chromaticity ramp, Torrance-Sparrow specular) and a torso, from each camera under
each light of the paper's 64 x 32 grid (or a scattered LED dome with --lights), with cast
shadows traced by Embree. Writes OUT/capture.json and frames in the capture format,
OUT/truth/ (maps and scene), a contact sheet and reflectance-function mosaics.
"""

from __future__ import annotations

from pathlib import Path

from lightstage.errors import LightstageError


def _pair(text: str, sep: str, what: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.lower().split(sep))
    except ValueError:
        raise LightstageError(None, f"{what} {text!r} is not of the form A{sep}B") from None
    if a < 1 or b < 1:
        raise LightstageError(None, f"{what} {text!r} must be positive")
    return a, b


def _floats(text: str, what: str, n: int | None = None) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise LightstageError(None, f"{what} {text!r} is not a list of numbers") from None
    if n is not None and len(vals) != n:
        raise LightstageError(None, f"{what} {text!r} needs {n} values")
    return vals


def add_arguments(p):
    p.add_argument("out", type=Path, help="capture directory to write (replaced atomically)")
    p.add_argument("--mesh", default="default",
                   help="head mesh: OBJ, PLY, glTF/GLB or USD (default: the shipped scan)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--grid", default="64x32", help="light grid N_THETAxN_PHI (default 64x32)")
    g.add_argument("--lights", type=int, help="N scattered lights (an LED dome) instead of a grid")
    p.add_argument("--size", default="360x240", help="image size WxH (default 360x240)")
    p.add_argument("--cameras", default="left:-30,right:30",
                   help="NAME:AZIMUTH[:ELEVATION[:DISTANCE]],... degrees and metres "
                        "(default left:-30,right:30 at 3 m)")
    p.add_argument("--light-color", default="1,1,1", help="light colour R,G,B (default 1,1,1)")
    p.add_argument("--artifacts", action="store_true",
                   help="what a real rig adds: lens flare, phi bar, sRGB 16-bit PNG frames with "
                        "noise, flat-field falloff, dark frame, lens distortion, per-light "
                        "intensity, dead lights")
    p.add_argument("--exposures", help="exposure passes as stops, e.g. -3,0 (16-bit frames; "
                                       "the longer passes clip their highlights)")
    p.add_argument("--seed", type=int, default=0, help="random seed (materials, noise)")
    p.add_argument("--encoding", choices=["linear", "srgb"],
                   help="code values of the frames (default linear; srgb with --artifacts)")
    p.add_argument("--format", choices=["exr", "png"],
                   help="frame files: float EXR or 16-bit PNG (default exr; png with "
                        "--artifacts or --exposures)")


def run(args):
    from lightstage.simulate.stage import SimulationOptions, parse_cameras, simulate
    opts = SimulationOptions(
        out=args.out, mesh=args.mesh,
        grid=None if args.lights else _pair(args.grid, "x", "--grid"),
        lights=args.lights, size=_pair(args.size, "x", "--size"),
        cameras=parse_cameras(args.cameras),
        light_color=tuple(_floats(args.light_color, "--light-color", 3)),
        artifacts=args.artifacts,
        exposures=_floats(args.exposures, "--exposures") if args.exposures else None,
        seed=args.seed, encoding=args.encoding, format=args.format)
    if opts.lights is not None and opts.lights < 4:
        raise LightstageError(None, "--lights needs at least 4 lights")
    if min(opts.light_color) <= 0:
        raise LightstageError(None, "--light-color must be positive in every channel")
    simulate(opts)
    return 0
