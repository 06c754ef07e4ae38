"""The relight tool's web server: the page, its files, and a small JSON/binary API over one
:class:`~.session.ViewSession`.

Python's ``http.server`` (``ThreadingHTTPServer``, HTTP/1.1 keep-alive, Nagle off), bound to
the loopback address by default. Every ``/api/`` request must carry the session's token
(``X-Lightstage-Token``, handed to the page in its HTML): another web site open in the same
browser cannot drive the tool (a cross-origin request with that header needs a CORS
pre-flight, which is refused), and a request whose ``Host`` is not this server's address
(DNS rebinding) is refused too.

API (bodies JSON unless said):

- ``GET /api/info``: menus and defaults (cameras with their orbits, environments, OCIO
  displays, views and looks, the light basis).
- ``POST /api/render`` ``{client, seq, state, impulse?}``: a frame, binary: a little-endian
  ``uint32`` header length, the header (JSON: ``seq``, ``width``, ``height``,
  ``lightmap: [w, h]``, ``timings`` in ms), the image as 8-bit RGBA, the light map as 8-bit
  RGBA. ``204`` when a newer request of the same client came in meanwhile (skipped).
- ``POST /api/env`` ``{path}``: check a typed environment path -> ``{path}`` (absolute).
- ``POST /api/upload?name=FILE`` (raw file body): keep a dropped environment -> ``{path}``.
- ``POST /api/export`` ``{state, kind: exr|png|layer, path}``: write the view or the lighting
  -> ``{written, command}``.

Errors the user can act on come back as ``400 {"error": "path: problem"}``.
"""

from __future__ import annotations

import ipaddress
import json
import secrets
import struct
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger

from .session import ViewSession, ViewState

log = get_logger("lightstage.view")

STATIC = Path(__file__).with_name("static")
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".png": "image/png",
                 ".svg": "image/svg+xml"}
#: Largest request body accepted (an uploaded environment map).
MAX_BODY = 1 << 30
TOKEN_HEADER = "X-Lightstage-Token"


class ViewServer(ThreadingHTTPServer):
    """The HTTP server of one :class:`ViewSession`; ``url`` is what to open."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, session: ViewSession, host: str = "127.0.0.1", port: int = 0):
        self.session = session
        self.token = secrets.token_urlsafe(24)
        super().__init__((host, port), Handler)
        self.host = host

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
        if ":" in shown:
            shown = f"[{shown}]"
        return f"http://{shown}:{port}/"

    def allowed_host(self, header: str | None) -> bool:
        """A request's ``Host`` names this server by address (``localhost`` or an IP literal:
        a loopback one, or with ``--host`` any): a host *name* pointing here is what a DNS
        rebinding attack would send."""
        if not header:
            return False
        name = header[1:header.find("]")] if header.startswith("[") else header.split(":")[0]
        if name == "localhost":
            return True
        try:
            address = ipaddress.ip_address(name)
        except ValueError:
            return False
        return address.is_loopback or not ipaddress.ip_address(
            self.server_address[0]).is_loopback


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    disable_nagle_algorithm = True
    server: ViewServer

    def log_message(self, fmt, *args):            # the package's log, not stderr lines
        log.debug("%s %s", self.address_string(), fmt % args)

    # -- replies --------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, content_type: str, headers: dict | None = None):
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj, status: int = 200):
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _error(self, status: int, message: str):
        self._json({"error": message}, status)

    def _body(self) -> bytes:
        n = int(self.headers.get("Content-Length") or 0)
        if n > MAX_BODY:
            raise LightstageError(None, f"request body of {n} bytes is larger than "
                                        f"{MAX_BODY} bytes")
        return self.rfile.read(n) if n else b""

    def _checked(self) -> bool:
        if not self.server.allowed_host(self.headers.get("Host")):
            self._error(HTTPStatus.FORBIDDEN, "unexpected Host header")
            return False
        if self.path.startswith("/api/") and \
                self.headers.get(TOKEN_HEADER) != self.server.token:
            self._error(HTTPStatus.FORBIDDEN, "missing or wrong session token")
            return False
        return True

    # -- GET: the page and its files ----------------------------------------------------------
    def do_GET(self):
        if not self._checked():
            return
        path = urlparse(self.path).path
        try:
            if path in ("/", "/index.html"):
                html = (STATIC / "index.html").read_text().replace(
                    "{{TOKEN}}", self.server.token)
                return self._send(200, html.encode(), CONTENT_TYPES[".html"])
            if path.startswith("/static/"):
                name = path[len("/static/"):]
                f = STATIC / name
                if "/" in name or name.startswith(".") or not f.is_file() or \
                        f.suffix not in CONTENT_TYPES:
                    return self._error(HTTPStatus.NOT_FOUND, f"{path}: not found")
                return self._send(200, f.read_bytes(), CONTENT_TYPES[f.suffix])
            if path == "/api/info":
                return self._json(self.server.session.info())
            return self._error(HTTPStatus.NOT_FOUND, f"{path}: not found")
        except LightstageError as e:
            return self._error(HTTPStatus.BAD_REQUEST, str(e))

    do_HEAD = do_GET

    # -- POST: the API ------------------------------------------------------------------------
    def do_POST(self):
        if not self._checked():
            return
        url = urlparse(self.path)
        session = self.server.session
        try:
            body = self._body()
            if url.path == "/api/upload":
                name = (parse_qs(url.query).get("name") or ["environment.hdr"])[0]
                return self._json({"path": session.upload(name, body)})
            req = json.loads(body or b"{}")
            if url.path == "/api/render":
                return self._render(req)
            if url.path == "/api/env":
                return self._json({"path": session.check_env(str(req.get("path", "")))})
            if url.path == "/api/export":
                return self._export(req)
            return self._error(HTTPStatus.NOT_FOUND, f"{url.path}: not found")
        except json.JSONDecodeError as e:
            return self._error(HTTPStatus.BAD_REQUEST, f"bad JSON: {e}")
        except LightstageError as e:
            return self._error(HTTPStatus.BAD_REQUEST, str(e))

    def _render(self, req: dict):
        t0 = time.perf_counter()
        state = ViewState.from_json(req.get("state") or {})
        impulse = req.get("impulse")
        seq = int(req.get("seq", 0))
        frame = self.server.session.render(state, None if impulse is None else int(impulse),
                                           str(req.get("client", "")), seq)
        if frame is None:                             # a newer request is waiting: skip
            return self._send(HTTPStatus.NO_CONTENT, b"", "application/octet-stream")
        H, W = frame.rgba.shape[:2]
        lh, lw = frame.lightmap_rgba.shape[:2]
        timings = dict(frame.timings, server=round(1e3 * (time.perf_counter() - t0), 2))
        header = json.dumps({"seq": seq, "width": W, "height": H, "lightmap": [lw, lh],
                             "timings": timings}).encode()
        body = b"".join([struct.pack("<I", len(header)), header, frame.rgba.tobytes(),
                         frame.lightmap_rgba.tobytes()])
        self._send(200, body, "application/octet-stream")

    def _export(self, req: dict):
        session = self.server.session
        state = ViewState.from_json(req.get("state") or {})
        kind = req.get("kind")
        raw = str(req.get("path") or "").strip()
        if not raw:
            raise LightstageError(None, "export needs a path")
        path = Path(raw).expanduser()
        if not path.is_absolute():
            path = Path.cwd() / path
        suffix = {"exr": ".exr", "png": ".png", "layer": ".usda"}.get(kind)
        if suffix is None:
            raise LightstageError(None, f"unknown export {kind!r}: exr, png or layer")
        if path.suffix.lower() not in ((".usda", ".usd", ".usdc") if kind == "layer" else (suffix,)):
            path = path.with_name(path.name + suffix)
        if kind == "layer":
            written = [session.export_layer(state, path)]
            command = session.render_command(str(written[0]), state)
        else:
            written = session.export_view(state, **{kind: path})
            command = None
        self._json({"written": [str(p) for p in written], "command": command})


def serve(session: ViewSession, host: str = "127.0.0.1", port: int = 0,
          ready=None) -> None:
    """Serve ``session`` until interrupted. ``ready(server)`` is called once it listens."""
    try:
        server = ViewServer(session, host, port)
    except BaseException:
        session.close()
        raise
    try:
        if ready is not None:
            ready(server)
        server.serve_forever(poll_interval=0.25)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        session.close()


def start(session: ViewSession, host: str = "127.0.0.1", port: int = 0) -> ViewServer:
    """Serve ``session`` from a background thread (tests, benchmarks); ``server.shutdown()``
    stops it."""
    server = ViewServer(session, host, port)
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1},
                     daemon=True, name="lightstage-view").start()
    return server
