"""Write a virtual light-stage capture with ground truth.

Renders a head (the shipped Lee Perry-Smith scan, or --mesh) with spatially varying skin
(diffuse chromaticity ramp, Torrance-Sparrow specular) and a torso, from each camera under
each light of the paper's 64 x 32 grid (or a scattered LED dome with --lights), with cast
shadows traced by Embree. Writes OUT/capture.json and frames in the capture format,
OUT/truth/ (maps and scene), a contact sheet and reflectance-function mosaics.

Beyond the plain capture (the paper's section 3.4, fig. 9 and appendix): --clothing dresses the
torso in a colour with one bounce of its light onto the face; --backdrop shows the stage's
lights where the camera sees no subject (use --exposures to capture them in HDR); --object adds
a glass or chrome sphere; --polarized writes cross- and parallel-polarised passes; --matte
writes coded backdrop patterns for environment matting.
"""

from __future__ import annotations

from pathlib import Path

from lightstage.core.errors import LightstageError
from lightstage_tools.argtypes import numbers


def _pair(text: str, sep: str, what: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.lower().split(sep))
    except ValueError:
        raise LightstageError(None, f"{what} {text!r} is not of the form A{sep}B") from None
    if a < 1 or b < 1:
        raise LightstageError(None, f"{what} {text!r} must be positive")
    return a, b


def add_arguments(p):
    p.add_argument("out", type=Path, help="capture directory to write (swapped in whole; it may replace "
                   "only a capture lightstage wrote)")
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
    p.add_argument("--families", help="seeded artifact families instead of the fixed flare, "
                   "bar and dead lights (implies --artifacts), comma separated: flare (compact "
                   "spots), ghost, glare_floor (veiling glare with a floor), glare (peaking over "
                   "the subject, no floor), occluder (a bar of random width for a curve of "
                   "lights), led (undeclared LED spread, dead lights), noise (black level at "
                   "or above zero, dark frame declared or not), exposure (random passes unless "
                   "--exposures); truth/artifacts.json lists every unusable light and why")
    p.add_argument("--exposures", help="exposure passes as stops, e.g. -3,0 (16-bit frames; "
                                       "the longer passes clip their highlights)")
    p.add_argument("--seed", type=int, default=0, help="random seed (materials, noise)")
    p.add_argument("--encoding", choices=["linear", "srgb"],
                   help="code values of the frames (default linear; srgb with --artifacts)")
    p.add_argument("--clothing", help="cloth colour of the torso, R,G,B albedo or white|black, "
                                      "with one bounce of its light onto the face")
    p.add_argument("--cloth-bounce", type=int, default=64,
                   help="hemisphere rays per head point for the cloth's light (default 64)")
    p.add_argument("--backdrop", action="store_true",
                   help="pixels that see no subject see the light stage (each light fills its "
                        "cell of directions, radiance 1/solid angle)")
    p.add_argument("--object", help="glass|chrome[:X,Y,Z,R]: a sphere (metres) seen against "
                                    "the backdrop (implies --backdrop)")
    p.add_argument("--polarized", action="store_true",
                   help="also write cross- and parallel-polarised passes (fig. 9)")
    p.add_argument("--matte", action="store_true",
                   help="also write coded backdrop patterns for environment matting")
    p.add_argument("--matte-bits", default="9,9", help="Gray-code bits in x,y (default 9,9)")
    p.add_argument("--matte-region", default="135,225,45,135",
                   help="backdrop region THETA0,THETA1,PHI0,PHI1 degrees (default "
                        "135,225,45,135: behind the subject)")
    p.add_argument("--format", choices=["exr", "png"],
                   help="frame files: float EXR or 16-bit PNG (default exr; png with "
                        "--artifacts or --exposures)")


def _clothing(text: str | None):
    if text is None:
        return None
    from lightstage.relight.clothing import BLACK_ALBEDO, WHITE_ALBEDO
    named = {"white": WHITE_ALBEDO, "black": BLACK_ALBEDO}
    if text.lower() in named:
        return tuple(named[text.lower()])
    vals = numbers(text, "--clothing")
    if len(vals) == 1:
        vals = vals * 3
    if len(vals) != 3 or min(vals) < 0 or max(vals) > 1:
        raise LightstageError(None, f"--clothing {text!r} is not white, black or an R,G,B "
                              "albedo in [0, 1]")
    return tuple(vals)


def _families(text: str | None) -> list[str] | None:
    if text is None:
        return None
    from lightstage.simulate.artifacts import FAMILIES
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in FAMILIES]
    if unknown or not names:
        raise LightstageError(None, f"--families {text!r}: choose from {', '.join(FAMILIES)}")
    return names


def _object(text: str | None):
    if text is None:
        return None, None, None
    kind, _, place = text.partition(":")
    if kind not in ("glass", "chrome"):
        raise LightstageError(None, f"--object {text!r}: the object is glass or chrome")
    if not place:
        return kind, None, None
    vals = numbers(place, "--object position", 4)
    if vals[3] <= 0:
        raise LightstageError(None, f"--object {text!r}: the radius must be positive")
    return kind, tuple(vals[:3]), vals[3]


def run(args):
    from lightstage.simulate.stage import SimulationOptions, parse_cameras, simulate
    kind, centre, radius = _object(args.object)
    bits = tuple(int(b) for b in numbers(args.matte_bits, "--matte-bits", 2))
    if min(bits) < 1 or max(bits) > 16:
        raise LightstageError(None, f"--matte-bits {args.matte_bits!r} must be 1 to 16")
    region = tuple(numbers(args.matte_region, "--matte-region", 4))
    if not (region[0] < region[1] and region[2] < region[3]):
        raise LightstageError(None, f"--matte-region {args.matte_region!r} is empty")
    families = _families(args.families)
    exposures = numbers(args.exposures, "--exposures") if args.exposures else None
    if families and "exposure" in families:
        families.remove("exposure")
        if exposures is None:
            import numpy as np
            exposures = [0.0, float(-np.random.default_rng(args.seed).integers(1, 5))]
    if args.cloth_bounce < 1:
        raise LightstageError(None, "--cloth-bounce needs at least 1 ray")
    opts = SimulationOptions(
        out=args.out, mesh=args.mesh,
        grid=None if args.lights else _pair(args.grid, "x", "--grid"),
        lights=args.lights, size=_pair(args.size, "x", "--size"),
        cameras=parse_cameras(args.cameras),
        light_color=tuple(numbers(args.light_color, "--light-color", 3)),
        artifacts=args.artifacts or families is not None, artifact_families=families,
        exposures=exposures,
        seed=args.seed, encoding=args.encoding, format=args.format,
        clothing=_clothing(args.clothing), cloth_bounce=args.cloth_bounce,
        backdrop=args.backdrop, object=kind, object_center=centre, object_radius=radius,
        polarized=args.polarized, matte=args.matte, matte_bits=bits, matte_region=region)
    if opts.lights is not None and opts.lights < 4:
        raise LightstageError(None, "--lights needs at least 4 lights")
    if min(opts.light_color) <= 0:
        raise LightstageError(None, "--light-color must be positive in every channel")
    simulate(opts)
    return 0
