"""Fill the render cache of a published asset, before a farm renders it.

`lightstage render` and `view` keep what a face asset gives that depends on neither the view
nor the lighting (the specular lobes and slope operators of each texel tile, the layers'
codes and shadow maps, the texel geometry and light table) in the render cache, as a view
first needs it. This makes all of it at once, so that every render process that follows
reads it instead of making it: run it once after publishing, with the cache the farm's
processes use (a shared folder: `--cache DIR` or $LIGHTSTAGE_RENDER_CACHE). Prints the
entries made and the cache's size. The asset is only read.
"""

from __future__ import annotations

from pathlib import Path

from lightstage.core.errors import LightstageError


def add_arguments(p):
    from lightstage.render.cache import ENVIRONMENT
    p.add_argument("assets", type=Path, nargs="+", metavar="ASSET",
                   help="published asset (ASSET/ASSET.usd or its folder)")
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help=f"the render cache (default ${ENVIRONMENT}, else "
                        "$XDG_CACHE_HOME/lightstage/render, else ~/.cache/lightstage/render)")


def run(args):
    from lightstage.core.log import get_logger
    from lightstage.render.cache import default_root
    from lightstage.render.renderer import FaceAsset
    log = get_logger("lightstage.cache")
    root = args.cache if args.cache is not None else default_root()
    if root is None:
        raise LightstageError(None, "no render cache: $LIGHTSTAGE_RENDER_CACHE is 'off' and "
                                    "no --cache DIR was given")
    for asset in args.assets:
        face = FaceAsset(asset, root)
        done = face.fill_cache(desc=f"render cache {Path(asset).name}")
        if face.cache.failed:
            raise LightstageError(root, "the render cache cannot be written there (see the "
                                        "warning above)")
        folder = face.cache.folder
        size = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
        log.info("render cache of %s: %d entries made, %d already there; %s (%.0f MiB)", asset,
                 done["entries"], done["kept"], folder, size / 2**20)
        print(f"{asset}: {folder} ({done['entries']} entries made, {done['kept']} already "
              f"there, {size / 2**20:.0f} MiB)")
    return 0
