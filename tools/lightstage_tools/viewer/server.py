"""The relight tool's web server: the page, its files, and a small JSON/binary API over one
:class:`~.session.ViewSession`.

Python's ``http.server`` (``ThreadingHTTPServer``, HTTP/1.1 keep-alive, Nagle off), bound to
the loopback address by default.

Security model (see the README's viewer section):

- **Token.** Every request needs the session's token. ``lightstage view`` prints the URL with
  it (``/?token=...``, as Jupyter does); ``GET /?token=...`` trades it for an ``HttpOnly``,
  ``SameSite=Strict`` cookie and redirects to the clean ``/``. Scripts may send it as
  ``X-Lightstage-Token`` instead. A tokenless request gets a 403 and never the token. The
  request target is parsed once (origin form ``/path?query`` or absolute form
  ``http://host:port/path``), and that parsed path is what is both checked and routed.
- **Origin and Host.** A ``Host`` (or an absolute-form authority) that is not this server's
  address is refused (DNS rebinding); every ``POST`` must come from this server's origin
  (``Origin``), or, with no ``Origin``, carry the token header (not only the cookie).
  Responses forbid framing (``Content-Security-Policy: frame-ancestors 'none'``) and
  sniffing (``X-Content-Type-Options: nosniff``).
- **Limits.** ``Content-Length`` must be a byte count (anything else, or a chunked body, is a
  400); JSON bodies are at most :data:`MAX_JSON` bytes; uploads are streamed to disk under
  the session's per-upload and total caps (413 beyond them) and removed with the session;
  the request line and headers must arrive within :data:`HEADER_TIMEOUT` seconds (else 408 and
  the connection is closed), each read of a body within :data:`BODY_TIMEOUT`.
- **Refusals.** Every malformed request gets a 4xx with ``{"error": "..."}``; non-finite
  numbers are refused; exports go only under the session's export directory; environment
  paths must be images OpenImageIO opens; no message echoes a file's contents.

API (bodies JSON objects unless said):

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

Errors the user can act on come back as ``4xx {"error": "path: problem"}``.
"""

from __future__ import annotations

import io
import ipaddress
import json
import math
import re
import secrets
import socket
import struct
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger

from .session import UploadRefused, ViewSession, ViewState

log = get_logger("lightstage.view")

STATIC = Path(__file__).with_name("static")
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".png": "image/png",
                 ".svg": "image/svg+xml"}
#: Largest JSON request body (a view state is well under a kilobyte).
MAX_JSON = 1 << 20
#: Seconds for a request line and its headers to arrive (an idle keep-alive connection is
#: closed after as long).
HEADER_TIMEOUT = 5.0
#: Seconds any one read of a body (or write of a reply) may wait.
BODY_TIMEOUT = 30.0
TOKEN_HEADER = "X-Lightstage-Token"
#: Sent with every response.
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data: blob:; "
                               "frame-ancestors 'none'; base-uri 'none'; form-action 'none'; "
                               "object-src 'none'",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Cache-Control": "no-store",
}


class HTTPProblem(Exception):
    """A request refused with ``status`` and ``{"error": message}``."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = int(status)
        self.message = message


class ViewServer(ThreadingHTTPServer):
    """The HTTP server of one :class:`ViewSession`; ``url`` is its address, ``login_url``
    what to open (with the token)."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, session: ViewSession, host: str = "127.0.0.1", port: int = 0):
        self.session = session
        self.token = secrets.token_urlsafe(24)
        super().__init__((host, port), Handler)
        self.host = host
        self.cookie_name = f"lightstage_token_{self.server_address[1]}"

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
        if ":" in shown:
            shown = f"[{shown}]"
        return f"http://{shown}:{port}/"

    @property
    def login_url(self) -> str:
        """The URL to open: it carries the token, which the page trades for a cookie."""
        return f"{self.url}?token={self.token}"

    def token_ok(self, value: str | None) -> bool:
        return bool(value) and secrets.compare_digest(value.encode(), self.token.encode())

    def allowed_host(self, header: str | None) -> bool:
        """A request's ``Host`` names this server by address (``localhost`` or an IP literal:
        a loopback one, or with ``--host`` any): a host *name* pointing here is what a DNS
        rebinding attack would send."""
        if not header or any(c in header for c in "@/\\?# "):    # no user info, no path
            return False
        try:
            u = urlsplit("//" + header)
            name = u.hostname
            u.port
        except ValueError:
            return False
        if not name:
            return False
        if name == "localhost":
            return True
        try:
            address = ipaddress.ip_address(name)
        except ValueError:
            return False
        return address.is_loopback or not ipaddress.ip_address(
            self.server_address[0]).is_loopback

    def allowed_origin(self, origin: str) -> bool:
        """``Origin`` is this server: ``http``, an allowed host, this port."""
        try:
            u = urlsplit(origin)
            port = u.port or 80
        except ValueError:
            return False
        return (u.scheme == "http" and self.allowed_host(u.netloc) and
                port == self.server_address[1] and not u.path and not u.query)

    def handle_error(self, request, client_address):
        """One line in the log, never a traceback on stderr (the traceback at debug level)."""
        import sys
        e = sys.exc_info()[1]
        if isinstance(e, (ConnectionError, TimeoutError)):
            log.debug("connection from %s: %s", client_address[0], e)
            return
        log.error("request from %s failed: %s: %s", client_address[0], type(e).__name__, e)
        log.debug("request failed", exc_info=True)


class _DeadlineIO(io.RawIOBase):
    """The socket as the raw stream under ``rfile``: while ``deadline`` is set (the request
    line and headers), every read waits only for what is left of it, so a client that
    trickles bytes is cut off too; ``got`` says whether any byte came meanwhile."""

    def __init__(self, sock):
        self.sock = sock
        self.deadline: float | None = None
        self.got = False

    def readable(self):
        return True

    def readinto(self, b):
        if self.deadline is not None:
            left = self.deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("request headers took too long")
            self.sock.settimeout(left)
        n = self.sock.recv_into(b)
        self.got = self.got or n > 0
        return n


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"{text} is not a finite number")
    return v


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    default_request_version = "HTTP/1.0"      # error replies to garbage carry a status line
    disable_nagle_algorithm = True
    server: ViewServer

    def log_message(self, fmt, *args):            # the package's log, not stderr lines
        log.debug("%s %s", self.address_string(), fmt % args)

    # -- reading a request --------------------------------------------------------------------
    def setup(self):
        super().setup()
        self.rfile.close()
        self._raw = _DeadlineIO(self.connection)
        self.rfile = io.BufferedReader(self._raw, 1 << 16)

    def handle_one_request(self):
        self._pending = 0             # body bytes declared and not read (close after reply)
        self._linger = False          # a body of unknown size may follow: drain after reply
        self.target_path, self.target_query = "", ""
        self.command, self.requestline, self.request_version = "", "", "HTTP/1.0"
        self._replied = False
        self.raw_requestline = b""
        clock = self._raw
        clock.deadline, clock.got = time.monotonic() + HEADER_TIMEOUT, False
        try:
            try:
                self.raw_requestline = self.rfile.readline(65537)
                if len(self.raw_requestline) > 65536:
                    self._linger = self.close_connection = True
                    self.send_error(HTTPStatus.REQUEST_URI_TOO_LONG, "request line too long")
                    return
                if not self.raw_requestline:
                    self.close_connection = True
                    return
                parsed = self.parse_request()
            finally:
                clock.deadline = None
            if not parsed:
                return
            self.connection.settimeout(BODY_TIMEOUT)
            method = getattr(self, "do_" + self.command, None)
            if method is None:
                self._linger = self.close_connection = True
                self.send_error(HTTPStatus.METHOD_NOT_ALLOWED,
                                f"method {self.command[:20]!r} not allowed: GET or POST")
                return
            method()
            self.wfile.flush()
        except TimeoutError:
            self.close_connection = True
            if (clock.got or self.raw_requestline) and not self._replied:
                try:
                    self.connection.settimeout(1.0)
                    self.send_error(HTTPStatus.REQUEST_TIMEOUT, "request took too long")
                    self.wfile.flush()
                except OSError:
                    pass
        finally:
            if self._pending:
                self.close_connection = True

    def parse_request(self) -> bool:
        """The base class's parsing (request line, headers), then the target's; any error
        here replies and closes the connection (what follows cannot be trusted)."""
        self._parsing = True
        try:
            words = str(self.raw_requestline, "iso-8859-1").split()
            if len(words) == 2:                       # HTTP/0.9: it would wait for headers
                self.requestline = " ".join(words)[:200]
                self.send_error(HTTPStatus.BAD_REQUEST, "HTTP/0.9 requests are not served")
                return False
            if not super().parse_request():
                return False
            try:
                self._parse_target()
            except HTTPProblem as e:
                self.send_error(e.status, e.message)
                return False
            return True
        finally:
            self._parsing = False

    def _parse_target(self) -> None:
        """``self.path`` -> ``target_path``, ``target_query``, once: origin form
        (``/path?query``) or absolute form (``http://host:port/path?query``, whose authority
        must then be this server, as ``Host`` must)."""
        target = self.path
        if any(ord(c) < 0x21 or ord(c) == 0x7f for c in target):
            raise HTTPProblem(HTTPStatus.BAD_REQUEST, "request target has control characters")
        if target.startswith("/"):
            path, _, query = target.partition("?")
        elif target[:7].lower() == "http://":
            try:
                u = urlsplit(target)
                u.port
            except ValueError:
                raise HTTPProblem(HTTPStatus.BAD_REQUEST, "bad absolute request target") from None
            if not self.server.allowed_host(u.netloc):
                raise HTTPProblem(HTTPStatus.FORBIDDEN, "unexpected host in the request target")
            path, query = u.path or "/", u.query
        else:
            raise HTTPProblem(HTTPStatus.BAD_REQUEST,
                              "request target must be /path or http://host:port/path")
        path = path.partition("#")[0]
        if not self.server.allowed_host(self.headers.get("Host")):
            raise HTTPProblem(HTTPStatus.FORBIDDEN, "unexpected Host header")
        self.target_path, self.target_query = path, query

    def _auth(self) -> str | None:
        """How the request proves the token: ``"header"``, ``"cookie"`` or None."""
        if self.server.token_ok(self.headers.get(TOKEN_HEADER)):
            return "header"
        for cookie in self.headers.get_all("Cookie") or []:
            for part in cookie.split(";"):
                name, _, value = part.strip().partition("=")
                if name == self.server.cookie_name and self.server.token_ok(value):
                    return "cookie"
        return None

    def _require_auth(self) -> str:
        how = self._auth()
        if how is None:
            raise HTTPProblem(HTTPStatus.FORBIDDEN, "missing or wrong session token: open the "
                              "URL that 'lightstage view' printed (it ends in ?token=...)")
        return how

    def _length(self) -> int:
        """The declared body size: one non-negative decimal ``Content-Length`` (0 if none)."""
        if self.headers.get("Transfer-Encoding"):
            self._linger = self.close_connection = True
            raise HTTPProblem(HTTPStatus.LENGTH_REQUIRED,
                              "Transfer-Encoding is not supported: send a Content-Length")
        values = {v.strip() for v in self.headers.get_all("Content-Length") or []}
        if not values:
            return 0
        value = values.pop()
        if values or not re.fullmatch(r"[0-9]{1,18}", value):
            self._linger = self.close_connection = True
            raise HTTPProblem(HTTPStatus.BAD_REQUEST,
                              f"Content-Length {value[:40]!r} is not a byte count")
        self._pending = int(value)
        return self._pending

    def _read_json(self, n: int) -> dict:
        if n > MAX_JSON:
            raise HTTPProblem(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                              f"request body of {n} bytes is larger than {MAX_JSON} bytes")
        body = self.rfile.read(n) if n else b""
        if len(body) != n:
            self._pending = 0
            self.close_connection = True
            raise HTTPProblem(HTTPStatus.BAD_REQUEST,
                              f"request body ended after {len(body)} of {n} bytes")
        self._pending = 0
        if not body.strip():
            return {}
        try:
            req = json.loads(body, parse_float=_finite_float, parse_constant=_no_constant)
        except RecursionError:
            raise HTTPProblem(HTTPStatus.BAD_REQUEST, "bad JSON: nested too deeply") from None
        except ValueError as e:          # JSONDecodeError, UnicodeDecodeError, the hooks'
            raise HTTPProblem(HTTPStatus.BAD_REQUEST, f"bad JSON: {str(e)[:200]}") from None
        if not isinstance(req, dict):
            raise HTTPProblem(HTTPStatus.BAD_REQUEST, f"the request body must be a JSON "
                              f"object, not {type(req).__name__}")
        return req

    # -- replies --------------------------------------------------------------------------------
    def end_headers(self):
        for k, v in SECURITY_HEADERS.items():
            self.send_header(k, v)
        if self._pending or self._linger or self.close_connection:
            self.send_header("Connection", "close")
            self.close_connection = True
        super().end_headers()

    def _send(self, status: int, body: bytes, content_type: str, headers: dict | None = None):
        self._replied = True
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj, status: int = 200):
        self._send(status, json.dumps(obj).encode(), "application/json")

    def send_error(self, code, message=None, explain=None):
        """Every error, the base class's own too (bad request line, header too long): JSON."""
        code = int(code)
        if getattr(self, "_parsing", True):          # the rest of the request is unread
            self.close_connection = self._linger = True
        text = message or HTTPStatus(code).phrase
        self.log_error("%d %s", code, text)
        try:
            self._json({"error": str(text)}, code)
        except OSError:
            self.close_connection = True

    def _guarded(self, work):
        """Run ``work()``; problems become their status, a user error 400, anything else a
        logged 500 (one line; never a dropped connection)."""
        try:
            work()
        except HTTPProblem as e:
            self.send_error(e.status, e.message)
        except UploadRefused as e:
            self.send_error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, str(e))
        except LightstageError as e:
            self.send_error(HTTPStatus.BAD_REQUEST, str(e))
        except ConnectionError:
            self.close_connection = True
        except TimeoutError:                          # a body that stopped coming
            self.close_connection = True
            if not self._replied:
                try:
                    self.connection.settimeout(1.0)
                    self.send_error(HTTPStatus.REQUEST_TIMEOUT, "request body took too long")
                except OSError:
                    pass
        except Exception as e:                                      # noqa: BLE001
            log.error("%s %s failed: %s: %s", self.command, self.target_path,
                      type(e).__name__, e)
            log.debug("request failed", exc_info=True)
            self.send_error(HTTPStatus.INTERNAL_SERVER_ERROR,
                            f"internal error ({type(e).__name__})")

    # -- GET: the page and its files ----------------------------------------------------------
    def do_GET(self):
        self._guarded(self._get)

    do_HEAD = do_GET

    def _get(self):
        path = self.target_path
        if self._length():
            self._linger = True
            raise HTTPProblem(HTTPStatus.BAD_REQUEST, "a GET has no body")
        if path in ("/", "/index.html"):
            given = parse_qs(self.target_query).get("token")
            if given is not None:                    # the printed URL: trade it for a cookie
                if not self.server.token_ok(given[0]):
                    raise HTTPProblem(HTTPStatus.FORBIDDEN, "wrong session token")
                cookie = (f"{self.server.cookie_name}={self.server.token}; HttpOnly; "
                          f"SameSite=Strict; Path=/")
                return self._send(HTTPStatus.SEE_OTHER, b"", "text/plain",
                                  {"Location": "/", "Set-Cookie": cookie})
            self._require_auth()
            return self._send(200, (STATIC / "index.html").read_bytes(), CONTENT_TYPES[".html"])
        self._require_auth()
        if path.startswith("/static/"):
            name = path[len("/static/"):]
            f = STATIC / name
            if "/" in name or "\\" in name or name.startswith(".") or not f.is_file() or \
                    f.suffix not in CONTENT_TYPES:
                raise HTTPProblem(HTTPStatus.NOT_FOUND, f"{path[:200]}: not found")
            return self._send(200, f.read_bytes(), CONTENT_TYPES[f.suffix])
        if path == "/api/info":
            return self._json(self.server.session.info())
        raise HTTPProblem(HTTPStatus.NOT_FOUND, f"{path[:200]}: not found")

    # -- POST: the API ------------------------------------------------------------------------
    def do_POST(self):
        self._guarded(self._post)

    def _post(self):
        n = self._length()                  # refused before the body is read: closed after
        how = self._require_auth()
        origin = self.headers.get("Origin")
        if origin is not None:
            if not self.server.allowed_origin(origin):
                raise HTTPProblem(HTTPStatus.FORBIDDEN, "request from another origin")
        elif how != "header":
            raise HTTPProblem(HTTPStatus.FORBIDDEN, "a request with only the cookie must "
                              "carry its Origin")
        if self.headers.get("Sec-Fetch-Site") not in (None, "same-origin", "none"):
            raise HTTPProblem(HTTPStatus.FORBIDDEN, "request from another site")
        path = self.target_path
        session = self.server.session
        if path == "/api/upload":
            name = (parse_qs(self.target_query).get("name") or ["environment.hdr"])[0]
            result = session.upload(name, self._body_reader(), n)
            self._pending = 0
            return self._json({"path": result})
        if path not in ("/api/render", "/api/env", "/api/export"):
            raise HTTPProblem(HTTPStatus.NOT_FOUND, f"{path[:200]}: not found")
        req = self._read_json(n)
        if path == "/api/render":
            return self._render(req)
        if path == "/api/env":
            return self._json({"path": session.check_env(req.get("path", ""))})
        return self._export(req)

    def _body_reader(self):
        """``read(k)`` of the body that keeps ``_pending`` up to date."""
        handler = self

        class Reader:
            def read(self, k: int) -> bytes:
                data = handler.rfile.read(min(k, handler._pending))
                handler._pending -= len(data)
                return data
        return Reader()

    def _render(self, req: dict):
        t0 = time.perf_counter()
        state = ViewState.from_json(req.get("state") or {})
        impulse = req.get("impulse")
        if impulse is not None and (isinstance(impulse, bool) or not isinstance(impulse, int)):
            raise LightstageError(None, f"impulse must be a light's index (an integer), not "
                                        f"{type(impulse).__name__}")
        seq = req.get("seq", 0)
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2 ** 53:
            raise LightstageError(None, "seq must be a non-negative integer")
        client = req.get("client", "")
        if not isinstance(client, str) or len(client) > 64:
            raise LightstageError(None, "client must be a string of at most 64 characters")
        frame = self.server.session.render(state, impulse, client, seq)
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
        kind = req.get("kind")
        if kind not in ("exr", "png", "layer"):
            raise LightstageError(None, f"unknown export {str(kind)[:40]!r}: exr, png or layer")
        path = session.export_target(req.get("path"), kind)
        state = ViewState.from_json(req.get("state") or {})
        if kind == "layer":
            written = [session.export_layer(state, path)]
            command = session.render_command(str(written[0]), state)
        else:
            written = session.export_view(state, **{kind: path})
            command = None
        self._json({"written": [str(p) for p in written], "command": command})

    def finish(self):
        """After a reply that left a body unread: stop writing and drain a little, so the
        client reads the reply rather than a connection reset."""
        try:
            super().finish()
        finally:
            if getattr(self, "_pending", 0) or getattr(self, "_linger", False):
                try:
                    self.connection.shutdown(socket.SHUT_WR)
                    self.connection.settimeout(1.0)
                    drained, until = 0, time.monotonic() + 1.0
                    while drained < (16 << 20) and time.monotonic() < until:
                        chunk = self.connection.recv(1 << 16)
                        if not chunk:
                            break
                        drained += len(chunk)
                except OSError:
                    pass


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
