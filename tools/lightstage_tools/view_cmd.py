"""Relight a published asset interactively in the browser (a local web app).

Serves a page (on the loopback address unless --host says otherwise; the URL is printed) that
shows the asset through the same stage, scene reader and renderer as 'lightstage render': an
environment (the shipped maps, a path, or a dropped .hdr/.exr) turned by dragging on the
image, exposure and intensity, the filtered light map, the OCIO display, view and looks, the
capture cameras and a free orbit (view synthesis), diffuse / specular / both, the normal,
albedo and specular-energy maps, an A/B wipe against a light's captured frame, and export of
the view (EXR, PNG) and of the lighting as a USD layer that 'lightstage render' reproduces.

The printed URL carries the session's token (open it; the page trades it for a cookie):
every request without it is refused. Exports are written only under --export-dir.
"""

from __future__ import annotations

import signal
from pathlib import Path

from lightstage.core.errors import LightstageError
from lightstage_tools.argtypes import number
from lightstage_tools.render_cmd import add_cache_arguments, cache_folder


def add_arguments(p):
    p.add_argument("asset", type=Path, help="published asset (ASSET/ASSET.usd or its folder)")
    p.add_argument("--port", type=number(0, 65535, integer=True), default=8765,
                   help="TCP port (default 8765; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--res", default="720x480", help="rendered view WxH (default 720x480)")
    p.add_argument("--env", type=Path, help="initial environment map (default: a shipped one)")
    p.add_argument("--ocio", help="OCIO config (default $OCIO, else ocio://default)")
    p.add_argument("--export-dir", type=Path,
                   help="exports are written only under this folder (default: the working "
                        "directory)")
    p.add_argument("--max-upload", default="2G",
                   help="largest dropped environment file (default 2G; K, M, G suffixes)")
    p.add_argument("--max-uploads-total", default="8G",
                   help="all of the session's dropped files together (default 8G)")
    add_cache_arguments(p)


def parse_size(text: str, flag: str) -> int:
    """``2G``, ``500M``, ``64K`` or a byte count."""
    units = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    t = str(text).strip().upper().removesuffix("B")
    unit = t[-1:] if t[-1:] in units and t[-1:] else ""
    try:
        n = int(float(t[:len(t) - len(unit)]) * units[unit])
    except (ValueError, OverflowError):
        n = -1
    if n < 0:
        raise LightstageError(None, f"{flag} {text!r}: not a size (e.g. 2G, 500M)")
    return n


def run(args):
    from lightstage.core.log import get_logger
    from lightstage_tools.viewer import ViewSession, serve
    try:
        res = tuple(int(x) for x in args.res.lower().split("x"))
        assert len(res) == 2 and min(res) > 0
    except (ValueError, AssertionError):
        raise LightstageError(None, f"--res {args.res!r} is not WxH") from None
    if not 0 <= args.port <= 65535:
        raise LightstageError(None, f"--port {args.port}: not a TCP port")
    max_upload = parse_size(args.max_upload, "--max-upload")
    max_total = parse_size(args.max_uploads_total, "--max-uploads-total")
    export_dir = args.export_dir if args.export_dir is not None else Path.cwd()
    if not export_dir.is_dir():
        raise LightstageError(export_dir, "--export-dir: not a folder")
    session = ViewSession(args.asset, res, args.ocio, args.env, export_dir=export_dir,
                          max_upload=max_upload, max_uploads_total=max_total,
                          cache=cache_folder(args))

    def stop(signum, frame):            # SIGTERM as Ctrl-C: the session cleans up
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, stop)

    def ready(server):
        if server.server_address[0] not in ("127.0.0.1", "::1", "localhost"):
            get_logger("lightstage.view").warning(
                "listening on %s: anyone who can reach it can read and write files as you",
                server.server_address[0])
        print(f"lightstage view: {server.login_url}  (Ctrl-C to stop)", flush=True)

    try:
        serve(session, args.host, args.port, ready)
    except OSError as e:
        raise LightstageError(None, f"cannot listen on {args.host}:{args.port}: "
                                    f"{e.strerror or e}") from None
    return 0
