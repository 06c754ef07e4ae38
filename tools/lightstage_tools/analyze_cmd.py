"""Analyse a reflectance field's skin reflectance: normals, albedo, specular, shadow maps.

For every camera of FIELD and every pixel of its subject mask (paper sections 4.2-4.4): the
shadow map by brightness thresholding, the specular/diffuse separation (the polarised passes'
where the field has them, else the colour-space separation with the fitted chromaticity ramp,
alpha0 and alpha1 of eq. 7), the surface normal and diffuse albedo of a Lambertian lobe, the
specular energy, specular normal and an approximate roughness. The results are written into
FIELD as maps (FIELD/<camera>/maps/...), and what the analysis decided (eta, the separation,
the methods used) into the camera's attributes, where 'lightstage publish' reads them; with
--maps DIR also as EXR images and fig. 14-style pictures in DIR/<camera>/.
"""

from __future__ import annotations

from pathlib import Path

from lightstage_tools.plan_args import add_plan_arguments, plan_options
from lightstage_tools.verify import add_argument as add_verify_argument, verify

STAGES = ("analyze",)


def add_arguments(p):
    p.add_argument("field", type=Path, help="reflectance field (made by 'lightstage ingest')")
    p.add_argument("--maps", type=Path, metavar="DIR",
                   help="also write EXR maps and PNG pictures to DIR/<camera>/")
    add_plan_arguments(p, STAGES)
    add_verify_argument(p)


def run(args):
    from lightstage.analysis.export import OUTPUT_KIND, write_maps
    from lightstage.core import writer
    from lightstage.field.store import ReflectanceField
    from lightstage.plan import analyze_field
    options = plan_options(args, STAGES)
    if args.verify:
        verify(args.field)
    if args.maps:                                      # refused before the analysis runs
        writer.check_output(args.maps, inputs=[args.field], kind=OUTPUT_KIND)
    analyze_field(args.field, options)
    if args.maps:
        write_maps(ReflectanceField.open(args.field), args.maps, options.cameras)
    return 0
