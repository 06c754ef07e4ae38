"""Render a USD stage with lightStage faces from any camera under its UsdLux lights.

Reads the stage as Hydra's scene delegate would (UsdGeomCamera, UsdLuxDomeLight, distant and
sphere lights, meshes bound to a lightStage field, other meshes with a simple fallback; the
stage's metersPerUnit and upAxis; UsdRender settings), resynthesises the faces' reflectance
functions for the view (eq. 9, chroma shift), relights them and blends the capture cameras.
Writes scene-linear EXR (RGBA) and, with --display, an OCIO display image.
"""

from __future__ import annotations

from pathlib import Path

from lightstage.core.errors import LightstageError


#: The process ends without the interpreter's teardown once the frames are written
#: (:func:`lightstage_tools.cli.process_main`): a farm runs a process a frame.
EXIT_WITHOUT_TEARDOWN = True

#: the largest image side ``--res`` takes (a 32k frame is 12 GB of float RGB)
MAX_SIDE = 32768


def add_arguments(p):
    p.add_argument("stage", type=Path, help="USD stage (e.g. a shot referencing the asset)")
    p.add_argument("--camera", help="camera prim path (default: the render settings', else the first)")
    p.add_argument("--out", type=Path, default=Path("render.exr"), help="OUT.exr (default render.exr)")
    p.add_argument("--display", type=Path, help="also write a display image (PNG) through OCIO")
    p.add_argument("--res", help="resolution WxH (default: UsdRender settings, else 720x480)")
    p.add_argument("--frames", help="A:B renders frames A to B (time codes) as OUT.####.exr")
    p.add_argument("--display-name", help="OCIO display (default 'sRGB - Display')")
    p.add_argument("--view", help="OCIO view (default: the config's default)")
    p.add_argument("--looks", help="OCIO looks")
    p.add_argument("--ocio", help="OCIO config (default: the stage's colorConfiguration, $OCIO, "
                                  "ocio://default)")
    add_cache_arguments(p)


def add_cache_arguments(p):
    """``--cache DIR`` / ``--no-cache``: the render cache (also ``lightstage view``'s)."""
    from lightstage.render.cache import ENVIRONMENT
    p = p.add_mutually_exclusive_group()
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help="render cache: what a face asset gives that depends on neither the view "
                        f"nor the lighting, kept for later processes (default ${ENVIRONMENT}, "
                        "else $XDG_CACHE_HOME/lightstage/render, else "
                        "~/.cache/lightstage/render)")
    p.add_argument("--no-cache", action="store_true",
                   help="no render cache: everything made in this process")


def cache_folder(args):
    """The render cache's folder the arguments ask for (None: none)."""
    from lightstage.render.cache import default_root
    if args.no_cache:
        return None
    return args.cache if args.cache is not None else default_root()


def run(args):
    from lightstage.render.job import RenderJob
    res = None
    if args.res:
        try:
            res = tuple(int(x) for x in args.res.lower().split("x"))
            assert len(res) == 2 and min(res) > 0
        except (ValueError, AssertionError):
            raise LightstageError(None, f"--res {args.res!r} is not WxH") from None
        if max(res) > MAX_SIDE:
            raise LightstageError(None, f"--res {args.res!r}: a side is at most {MAX_SIDE} "
                                  "pixels")
    frames = None
    if args.frames:
        try:
            a, b = (int(x) for x in args.frames.split(":"))
        except ValueError:
            raise LightstageError(None, f"--frames {args.frames!r} is not A:B") from None
        if b < a:
            raise LightstageError(None, f"--frames {args.frames!r}: the last frame is before "
                                  "the first")
        frames = (a, b)
    cache = cache_folder(args)
    if cache is not None:                 # the cache is written from the asset's first read
        from lightstage.render.job import frame_path
        outputs = [frame_path(p, t) for p in (args.out, args.display) if p is not None
                   for t in ([None] if frames is None else range(frames[0], frames[1] + 1))]
        if any(Path(cache).resolve() == Path(o).resolve() for o in outputs):
            raise LightstageError(cache, "--cache names an output of this render")
    job = RenderJob(args.stage, args.camera, res, args.ocio, cache=cache)
    job.run(args.out, args.display, frames, args.display_name, args.view, args.looks)
    return 0
