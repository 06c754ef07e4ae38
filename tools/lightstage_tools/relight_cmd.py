"""Relight a reflectance field (or a published asset) under HDR environments (eq. 4).

FIELD: every camera (or --camera), in the capture camera's own pixel grid and colour space.
ASSET.usd: the published asset's texel field, relit straight from its compressed data.
Several --env and a turntable of --rotate angles are done in one pass over the data. Writes
OUT.exr (scene-linear, colour space in the header), --display OUT.png through OCIO, and the
filtered light map of each lighting (OUT_lightmap.exr / .png, like the insets of fig. 6).
"""

from __future__ import annotations

from pathlib import Path

from lightstage.core.errors import LightstageError
from lightstage_tools.argtypes import number, numbers
from lightstage_tools.verify import add_argument as add_verify_argument, verify


def add_arguments(p):
    p.add_argument("input", type=Path, help="reflectance field (FIELD) or published ASSET.usd")
    p.add_argument("--env", action="append", required=True, type=Path,
                   help="environment map (lat-long, angular probe or mirrored ball; any format "
                        "OpenImageIO reads); repeat for a batch")
    p.add_argument("--env-layout", default="auto", choices=["auto", "latlong", "angular", "mirrorball"])
    p.add_argument("--env-colorspace", help="colour space of the maps (default: from the file, "
                                            "else Linear Rec.709 (sRGB))")
    p.add_argument("--rotate", default="0", help="rotation(s) about +Y in degrees, e.g. 0,90,180")
    p.add_argument("--turntable", type=number(1, 3600, integer=True),
                   help="N rotations evenly over 360 degrees (1 to 3600)")
    p.add_argument("--exposure", type=number(-64, 64), default=0.0, help="exposure in stops")
    p.add_argument("--intensity", type=number(0), default=1.0, help="radiance scale")
    p.add_argument("--camera", help="only this camera of the field")
    p.add_argument("--out", type=Path, required=True, help="OUT.exr (scene-linear)")
    p.add_argument("--display", type=Path, help="also write a display image (PNG) through OCIO")
    p.add_argument("--display-name", help="OCIO display (default 'sRGB - Display')")
    p.add_argument("--view", help="OCIO view (default: the config's default view)")
    p.add_argument("--looks", help="OCIO looks to apply")
    p.add_argument("--ocio", help="OCIO config (default $OCIO, else ocio://default)")
    p.add_argument("--clothing-color", help="tint of the clothing's indirect light R,G,B "
                                            "(fields made by 'lightstage clothing')")
    p.add_argument("--local-light", type=Path,
                   help="per-pixel modulation image multiplying the lighting of each pixel "
                        "(dappled light, a shaft of light; approximate: changes to the "
                        "indirect light are not considered)")
    add_verify_argument(p)


def run(args):
    if args.verify:
        verify(args.input)
    from lightstage.relight.lighting import Lighting
    from lightstage.render.relight_job import RelightJob
    rotations = numbers(args.rotate, "--rotate")
    if args.turntable:
        if args.turntable < 1:
            raise LightstageError(None, "--turntable needs at least 1 step")
        rotations = [r + 360.0 * k / args.turntable for r in rotations for k in range(args.turntable)]
    job = RelightJob(args.input, camera=args.camera, ocio=args.ocio,
                     clothing_color=numbers(args.clothing_color, "--clothing-color")
                     if args.clothing_color else None, local_light=args.local_light)
    lightings = [Lighting.load(env, job.color_space, rotation=r, exposure=args.exposure,
                               intensity=args.intensity, layout=args.env_layout,
                               colorspace=args.env_colorspace, config=job.config)
                 for env in args.env for r in rotations]
    job.run(lightings, args.out, display=args.display, display_name=args.display_name,
            view=args.view, looks=args.looks, inputs=[Path(e) for e in args.env])
    return 0
