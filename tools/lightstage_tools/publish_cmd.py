"""Bake a reflectance field into texture space, compress it and publish it as a USD asset.

FIELD's cameras are resampled into the texels of the mesh's UV layout (the field's geometry,
or --mesh), one layer per camera with its blend weight; each layer's diffuse and specular
parts are compressed (per-tile PCA, or the paper's DCT of the 64 x 32 reflectance-function
images) and written as tiled half-float EXRs with their bases beside them; the shadow maps as
packed bits; the fitted maps blended over the cameras. The asset (ASSET/ASSET.usd and its
files) is written aside, validated and swapped into place atomically: a failure or a kill
leaves any previous version intact.
"""

from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    from lightstage.texture.compress import DEFAULT_K, DEFAULT_METHOD, METHODS
    p.add_argument("field", type=Path, help="reflectance field (made by 'lightstage ingest', "
                                            "analysed by 'lightstage analyze' if possible)")
    p.add_argument("--out", type=Path, required=True,
                   help="the asset: ASSET.usd or its folder ASSET/ (the folder is named for "
                        "the asset and replaced as a whole)")
    p.add_argument("--mesh", type=Path, help="mesh with UVs in the stage frame (default: the "
                                             "field's geometry, the capture's mesh)")
    p.add_argument("--compression", default=DEFAULT_METHOD, choices=METHODS,
                   help=f"pca (per 64-texel tile) or dct (needs the grid; default {DEFAULT_METHOD})")
    p.add_argument("--k", type=int, default=DEFAULT_K,
                   help=f"coefficients per texel and component (dct: per colour channel; "
                        f"default {DEFAULT_K})")
    p.add_argument("--resolution", type=int,
                   help="texture edge in texels (default: about one texel per camera pixel "
                        "on the face)")
    p.add_argument("--version", default="1", help="the asset's version (assetInfo)")


def run(args):
    from lightstage.core.errors import LightstageError
    from lightstage.asset.publish import PublishOptions, publish_field
    if args.k < 1:
        raise LightstageError(None, f"--k {args.k}: at least 1")
    if args.resolution is not None and args.resolution < 8:
        raise LightstageError(None, f"--resolution {args.resolution}: at least 8 texels")
    root = publish_field(args.field, args.out,
                         PublishOptions(mesh=args.mesh, compression=args.compression, k=args.k,
                                        resolution=args.resolution, version=args.version))
    print(root)
    return 0
