"""Bake a reflectance field into texture space, compress it and publish it as a USD asset.

FIELD's cameras are resampled into the texels of the mesh's UV layout (the field's geometry,
or --mesh), one layer per camera with its blend weight; each layer's diffuse and specular
parts are compressed (per-tile PCA, or the paper's DCT of the 64 x 32 reflectance-function
images) and written as tiled half-float EXRs with their bases beside them; the shadow maps as
packed bits; the fitted maps blended over the cameras. What the analysis decided (eta, the
separation, the flagged lights) comes from the field. The asset is written aside, validated
and swapped into place atomically: a failure or a kill leaves any previous version intact.
"""

from __future__ import annotations

from pathlib import Path

from lightstage_tools.plan_args import add_plan_arguments, plan_options
from lightstage_tools.verify import add_argument as add_verify_argument, verify

STAGES = ("publish",)


def add_arguments(p):
    p.add_argument("field", type=Path, help="reflectance field (made by 'lightstage ingest', "
                                            "analysed by 'lightstage analyze' if possible)")
    p.add_argument("--out", type=Path, required=True, help="the asset's root layer ASSET.usd")
    add_plan_arguments(p, STAGES)
    add_verify_argument(p)


def run(args):
    from lightstage.plan import publish_field
    if args.verify:
        verify(args.field)
    print(publish_field(args.field, args.out, plan_options(args, STAGES)))
    return 0
