"""Relight a scene with a high-resolution background seen through its environment matte.

The paper's appendix: the field relit by every light outside the matte's backdrop region,
plus the background image seen through the matte (reflected and refracted), where the matte
covers a pixel (elsewhere the region's lights relight the field as usual). The background is
--background IMAGE (scene-linear, covering the region) or, by default, the environment's own
pixels over the region. Writes OUT.exr, and with --parts OUT_foreground.exr, OUT_matte.exr.
"""

from __future__ import annotations

from pathlib import Path

from lightstage_tools.argtypes import number


def add_arguments(p):
    p.add_argument("matte", type=Path, help="MATTE.exr from 'lightstage matte'")
    p.add_argument("--field", type=Path, required=True,
                   help="the scene's reflectance field (an HDR capture, 'lightstage ingest')")
    p.add_argument("--env", type=Path, required=True, help="lighting environment (lat-long, "
                                                          "angular probe or mirrored ball)")
    p.add_argument("--env-layout", default="auto", choices=["auto", "latlong", "angular", "mirrorball"])
    p.add_argument("--rotate", type=number(), default=0.0, help="rotation about +Y, degrees")
    p.add_argument("--exposure", type=number(-64, 64), default=0.0, help="exposure in stops")
    p.add_argument("--background", type=Path,
                   help="background image over the matte region (default: cut from --env)")
    p.add_argument("--out", type=Path, required=True, help="OUT.exr (scene-linear)")
    p.add_argument("--parts", action="store_true", help="also write the foreground and matte parts")
    p.add_argument("--display", type=Path, help="also write a display image (PNG) through OCIO")


def run(args):
    from lightstage.core import colour, imageio, writer
    from lightstage.relight import matte
    from lightstage.core.errors import LightstageError
    from lightstage.field.store import ReflectanceField
    from lightstage.relight.lighting import Lighting, exr_attributes
    inputs = [args.matte, args.field, args.env, args.background]
    outs = [args.out, args.display]
    if args.parts:
        outs += [_part(args.out, name) for name in ("foreground", "matte")]
    for out in outs:
        if out is not None:
            writer.check_file_output(out, inputs=inputs)       # before any work
    m = matte.EnvironmentMatte.read(args.matte)
    field = ReflectanceField.open(args.field)
    space = field.color_space(m.camera)
    lighting = Lighting.load(args.env, space, rotation=args.rotate, exposure=args.exposure,
                             layout=args.env_layout)
    background = None
    if args.background is not None:
        background, _ = imageio.read_image(args.background, LightstageError, channels=3)
    result = matte.composite(m, field, lighting.lit, background, path=args.matte)
    attrs = exr_attributes(space)
    imageio.write_image(args.out, result.image, attributes=attrs, inputs=inputs)
    if args.parts:
        for name, img in (("foreground", result.foreground), ("matte", result.matte)):
            imageio.write_image(_part(args.out, name), img, attributes=attrs, inputs=inputs)
    if args.display is not None:
        imageio.write_png(args.display, colour.display(result.image, space), inputs=inputs)
    return 0


def _part(out: Path, name: str) -> Path:
    """Where ``--parts`` writes a part: ``OUT_<name>.exr``."""
    return out.with_name(f"{out.stem}_{name}{out.suffix}")
