"""`lightstage view`'s door, tried as a hostile but fair client would: real HTTP on loopback
against the command as a TD starts it (its own process, one per module), malformed requests
written byte by byte on raw sockets.

Every hostile request of the table must get an HTTP 4xx with a JSON ``{"error": ...}`` naming
the problem (never a dropped connection), the security headers, no token in the reply, no
traceback in the server's log, and nothing written outside the export directory. Then: the
printed URL's token traded for a cookie, half-open and idle connections timed out, uploads
streamed under their caps and removed with the session, an export under the export
directory written."""

from __future__ import annotations

import http.client
import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_asset

from lightstage.core import imageio
from lightstage_tools.viewer.launch import viewer_process
from lightstage_tools.viewer.server import HEADER_TIMEOUT

RES = (64, 48)
MAX_UPLOAD = 200 << 10
MAX_TOTAL = 300 << 10
SECRET = "SECRET-CONTENT-do-not-echo"


pytestmark = pytest.mark.hostile

@pytest.fixture(scope="module")
def asset(tmp_path_factory) -> Path:
    """A tiny published asset (8 x 4 lights at 48 x 36)."""
    return shared_asset(tmp_path_factory, "view-security-asset", grid=(8, 4), size=(48, 36),
                        seed=1, workers=1)[1]


@dataclass
class Viewer:
    url: str              # as printed, with the token
    port: int
    token: str
    root: Path            # everything the test owns; only export/ may gain files
    export: Path
    outside: Path
    log: Path
    env: str = ""         # a shipped environment (from /api/info)
    uploads: set = field(default_factory=set)

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


def tree(v: Viewer) -> dict:
    """Every file under the test's folder but the export directory and the server's log,
    with its size and mtime."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(v.root):
        d = Path(dirpath)
        if d == v.export or v.export in d.parents:
            continue
        for n in filenames + [x for x in dirnames if (d / x).is_symlink()]:
            if d / n == v.log:
                continue
            st = os.lstat(d / n)
            out[str(d / n)] = (st.st_size, st.st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def viewer(asset, tmp_path_factory):
    root = tmp_path_factory.mktemp("view-security")
    work, export, outside = root / "work", root / "export", root / "outside"
    for d in (work, export, outside):
        d.mkdir()
    (outside / "keep.txt").write_text("untouched\n")
    (outside / "folder.hdr").mkdir()
    (outside / "secret.hdr").write_text(SECRET * 4)       # named like a map, not an image
    (export / "escape").symlink_to(outside)               # a link out of the export dir
    extra = ["--export-dir", export, "--max-upload", str(MAX_UPLOAD),
             "--max-uploads-total", str(MAX_TOTAL)]
    try:
        with viewer_process(asset, work, RES, extra) as url:
            port = int(url.split(":")[2].split("/")[0])
            v = Viewer(url, port, url.split("token=")[1], root, export, outside,
                       work / "view.log")
            status, _, info = exchange(v, request(v, "GET", "/api/info"))
            assert status == 200, info
            v.env = json.loads(info)["env"]
            yield v
    except RuntimeError as e:
        pytest.fail(str(e))
    # the session's uploads are gone with it
    for folder in v.uploads:
        assert not folder.exists(), f"{folder} left behind"
    assert "Traceback" not in v.log_text()


# -- raw HTTP --------------------------------------------------------------------------------

def request(v: Viewer, method: str, target: str, body: bytes | str | None = None,
            headers: dict | None = None, token: bool = True, host: str | None = None,
            length: bool = True) -> bytes:
    """The bytes of an HTTP/1.1 request: ``Host`` this server, the token header unless
    ``token=False``, ``Content-Length`` of the body unless ``length=False``."""
    if isinstance(body, str):
        body = body.encode()
    lines = [f"{method} {target} HTTP/1.1", f"Host: {host or f'127.0.0.1:{v.port}'}"]
    if token:
        lines.append(f"X-Lightstage-Token: {v.token}")
    if body is not None and length:
        lines.append(f"Content-Length: {len(body)}")
    lines += [f"{k}: {x}" for k, x in (headers or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + (body or b"")


class HalfClose(bytes):
    """A request after which the client stops sending (``shutdown(SHUT_WR)``)."""


def exchange(v: Viewer, data: bytes, timeout: float = 30.0):
    """Send ``data`` on a fresh connection and read one reply: ``(status, headers, body)``;
    a connection closed without a reply raises."""
    with socket.create_connection(("127.0.0.1", v.port), timeout=timeout) as s:
        s.sendall(data)
        if isinstance(data, HalfClose):
            s.shutdown(socket.SHUT_WR)
        r = http.client.HTTPResponse(s)
        r.begin()
        return r.status, {k.lower(): x for k, x in r.getheaders()}, r.read()


def api(v: Viewer, path: str, obj, **kw):
    body = obj if isinstance(obj, (bytes, str)) else json.dumps(obj)
    return exchange(v, request(v, "POST", path, body, **kw))


def state(v: Viewer, **changes) -> dict:
    s = {"env": v.env, "camera": "left", "rotation": 0, "exposure": 0, "intensity": 1,
         "components": "both", "output": "beauty"}
    s.update(changes)
    return s


def orbit(**changes) -> dict:
    o = {"azimuth": 10, "elevation": 5, "distance": 1.0, "target": [0, 0.1, 0], "focal": 60}
    o.update(changes)
    return o


def render(**kw):
    return lambda v: request(v, "POST", "/api/render", json.dumps(
        {"client": "t", "seq": 1, "state": state(v, **kw)}))


def render_raw(text: str):
    return lambda v: request(v, "POST", "/api/render", text)


def export(path, kind="png"):
    return lambda v: request(v, "POST", "/api/export", json.dumps(
        {"kind": kind, "path": path(v) if callable(path) else path, "state": state(v)}))


def env(path):
    return lambda v: request(v, "POST", "/api/env", json.dumps(
        {"path": path(v) if callable(path) else path}))


def raw(data: bytes):
    return lambda v: data


LONG = "x" * 300
CASES = [
    # (id, request, status, what the error says)
    ("absolute-form info, no token",
     lambda v: request(v, "GET", f"http://127.0.0.1:{v.port}/api/info", token=False), 403, "token"),
    ("absolute-form export, no token",
     lambda v: request(v, "POST", f"http://127.0.0.1:{v.port}/api/export",
                       json.dumps({"kind": "png", "path": "x", "state": {}}), token=False),
     403, "token"),
    ("absolute-form upload, no token",
     lambda v: request(v, "POST", f"http://127.0.0.1:{v.port}/api/upload?name=a.hdr", "xx",
                       token=False), 403, "token"),
    ("absolute-form env, no token, upper-case scheme",
     lambda v: request(v, "POST", f"HTTP://127.0.0.1:{v.port}/api/env", '{"path": "/x.hdr"}',
                       token=False), 403, "token"),
    ("absolute-form naming another host",
     lambda v: request(v, "GET", "http://attacker.example/api/info"), 403, "host"),
    ("absolute-form with user info naming another host",
     lambda v: request(v, "GET", f"http://127.0.0.1:{v.port}@attacker.example/api/info"),
     403, "host"),
    ("absolute-form https",
     lambda v: request(v, "GET", f"https://127.0.0.1:{v.port}/api/info"), 400, "target"),
    ("Host with user info",
     lambda v: request(v, "GET", "/api/info", host=f"127.0.0.1:{v.port}@attacker.example"),
     403, "Host"),
    ("Host an IPv6 loopback literal with a bad port",
     lambda v: request(v, "GET", "/api/info", host="[::1]:99999999"), 403, "Host"),
    ("absolute-form with a bad port",
     lambda v: request(v, "GET", "http://127.0.0.1:99999999/api/info"), 400, "absolute"),
    ("page without the token", lambda v: request(v, "GET", "/", token=False), 403, "token"),
    ("page with a wrong token",
     lambda v: request(v, "GET", "/?token=wrong", token=False), 403, "token"),
    ("static file without the token",
     lambda v: request(v, "GET", "/static/viewer.js", token=False), 403, "token"),
    ("info with a wrong cookie",
     lambda v: request(v, "GET", "/api/info", token=False,
                       headers={"Cookie": f"lightstage_token_{v.port}=nope"}), 403, "token"),
    ("the token in the query of an API call",
     lambda v: request(v, "GET", f"/api/info?token={v.token}", token=False), 403, "token"),
    ("DNS rebinding Host",
     lambda v: request(v, "GET", "/api/info", host="attacker.example:80"), 403, "Host"),
    ("no Host", raw(b"GET /api/info HTTP/1.0\r\n\r\n"), 403, "Host"),
    ("POST from another origin",
     lambda v: request(v, "POST", "/api/env", '{"path": "/x.hdr"}',
                       headers={"Origin": "http://evil.example"}), 403, "origin"),
    ("POST from a null origin",
     lambda v: request(v, "POST", "/api/env", '{"path": "/x.hdr"}',
                       headers={"Origin": "null"}), 403, "origin"),
    ("POST from this host on another port",
     lambda v: request(v, "POST", "/api/env", '{"path": "/x.hdr"}',
                       headers={"Origin": f"http://127.0.0.1:{v.port + 1}"}), 403, "origin"),
    ("POST with the cookie and no Origin",
     lambda v: request(v, "POST", "/api/env", '{"path": "/x.hdr"}', token=False,
                       headers={"Cookie": f"lightstage_token_{v.port}={v.token}"}),
     403, "Origin"),
    ("POST cross-site by Sec-Fetch-Site",
     lambda v: request(v, "POST", "/api/env", '{"path": "/x.hdr"}',
                       headers={"Sec-Fetch-Site": "cross-site"}), 403, "site"),
    ("Content-Length -1",
     lambda v: request(v, "POST", "/api/env", '{"path": "/x.hdr"}', length=False,
                       headers={"Content-Length": "-1"}), 400, "Content-Length"),
    ("Content-Length not a number",
     lambda v: request(v, "POST", "/api/env", "{}", length=False,
                       headers={"Content-Length": "abc"}), 400, "Content-Length"),
    ("Content-Length +5",
     lambda v: request(v, "POST", "/api/env", "{}", length=False,
                       headers={"Content-Length": "+2"}), 400, "Content-Length"),
    ("Content-Length huge",
     lambda v: request(v, "POST", "/api/env", "{}", length=False,
                       headers={"Content-Length": "9" * 40}), 400, "Content-Length"),
    ("two Content-Lengths",
     lambda v: request(v, "POST", "/api/env", "{}", length=False,
                       headers={"Content-Length": "2", "content-length": "3"}),
     400, "Content-Length"),
    ("chunked body",
     lambda v: request(v, "POST", "/api/env", "2\r\n{}\r\n0\r\n\r\n", length=False,
                       headers={"Transfer-Encoding": "chunked"}), 411, "Content-Length"),
    ("JSON body over the limit (headers only)",
     lambda v: request(v, "POST", "/api/render", None, headers={"Content-Length": "5000000"}),
     413, "larger than"),
    ("body shorter than declared",
     lambda v: HalfClose(request(v, "POST", "/api/env", '{"p', length=False,
                                 headers={"Content-Length": "10"})), 400, "ended"),
    ("GET with a body", lambda v: request(v, "GET", "/api/info", "abc"), 400, "body"),
    ("body []", render_raw("[]"), 400, "JSON object"),
    ("body null", render_raw("null"), 400, "JSON object"),
    ('body "str"', render_raw('"str"'), 400, "JSON object"),
    ("body 5", render_raw("5"), 400, "JSON object"),
    ("body not JSON", render_raw("{"), 400, "bad JSON"),
    ("body not UTF-8", render_raw(b'{"a": "\xff\xfe"}'), 400, "bad JSON"),
    ("body nested 100000 deep", render_raw("[" * 100000 + "]" * 100000), 400, "JSON"),
    ("body NaN", render_raw('{"seq": 1, "state": {"env": "x", "rotation": NaN}}'), 400, "NaN"),
    ("body Infinity", render_raw('{"seq": 1, "state": {"env": "x", "exposure": Infinity}}'),
     400, "Infinity"),
    ("body 1e999", render_raw('{"seq": 1, "state": {"env": "x", "intensity": 1e999}}'),
     400, "finite"),
    ("body integer of 5000 digits", render_raw('{"seq": ' + "9" * 5000 + "}"), 400, "JSON"),
    ("seq x", lambda v: request(v, "POST", "/api/render",
                                json.dumps({"seq": "x", "state": state(v)})), 400, "seq"),
    ("seq -1", lambda v: request(v, "POST", "/api/render",
                                 json.dumps({"seq": -1, "state": state(v)})), 400, "seq"),
    ("client a list", lambda v: request(v, "POST", "/api/render",
                                        json.dumps({"client": [1], "state": state(v)})),
     400, "client"),
    ("state str", render_raw('{"seq": 1, "state": "str"}'), 400, "state"),
    ("state list", render_raw('{"seq": 1, "state": [1, 2]}'), 400, "state"),
    ("state without env", render_raw('{"seq": 1, "state": {"rotation": 1}}'), 400, "env"),
    ("impulse abc", lambda v: request(v, "POST", "/api/render", json.dumps(
        {"seq": 1, "impulse": "abc", "state": state(v)})), 400, "impulse"),
    ("impulse Infinity", render_raw('{"seq": 1, "impulse": Infinity, "state": {"env": "x"}}'),
     400, "Infinity"),
    ("impulse 1.5", lambda v: request(v, "POST", "/api/render", json.dumps(
        {"seq": 1, "impulse": 1.5, "state": state(v)})), 400, "impulse"),
    ("impulse out of range", lambda v: request(v, "POST", "/api/render", json.dumps(
        {"seq": 1, "impulse": 10 ** 6, "state": state(v)})), 400, "out of range"),
    ("rotation a string", render(rotation="1"), 400, "rotation"),
    ("exposure true", render(exposure=True), 400, "exposure"),
    ("exposure 1e300", render(exposure=1e300), 400, "exposure"),
    ("intensity -1", render(intensity=-1), 400, "intensity"),
    ("orbit target of 2", render(camera="orbit", orbit=orbit(target=[0, 0])), 400,
     "orbit.target"),
    ("orbit target of strings", render(camera="orbit", orbit=orbit(target=["a", 0, 0])), 400,
     "orbit.target"),
    ("orbit a list", render(camera="orbit", orbit=[1, 2, 3]), 400, "orbit"),
    ("orbit azimuth a string", render(camera="orbit", orbit=orbit(azimuth="1")), 400,
     "orbit.azimuth"),
    ("orbit distance missing", render(camera="orbit", orbit=orbit(distance=None)), 400,
     "orbit.distance"),
    ("orbit focal 0", render(camera="orbit", orbit=orbit(focal=0)), 400, "orbit.focal"),
    ("orbit azimuth NaN", render_raw(
        '{"seq": 1, "state": {"env": "x", "camera": "orbit", "orbit": {"azimuth": NaN, '
        '"elevation": 0, "distance": 1, "target": [0, 0, 0], "focal": 50}}}'), 400, "NaN"),
    ("orbit elevation -Infinity", render_raw(
        '{"seq": 1, "state": {"env": "x", "camera": "orbit", "orbit": {"azimuth": 0, '
        '"elevation": -Infinity, "distance": 1, "target": [0, 0, 0], "focal": 50}}}'),
     400, "Infinity"),
    ("orbit distance 1e400", render_raw(
        '{"seq": 1, "state": {"env": "x", "camera": "orbit", "orbit": {"azimuth": 0, '
        '"elevation": 0, "distance": 1e400, "target": [0, 0, 0], "focal": 50}}}'),
     400, "finite"),
    ("orbit camera without its orbit", render(camera="orbit"), 400, "orbit"),
    ("unknown camera", render(camera="nope"), 400, "no camera"),
    ("unknown components", render(components="all"), 400, "components"),
    ("unknown output", render(output="depth"), 400, "output"),
    ("unknown OCIO display", render(display="nope"), 400, "no display"),
    ("unknown OCIO view", render(view="nope"), 400, "no view"),
    ("unknown OCIO look", render(looks="+nope"), 400, "no look"),
    ("display a number", render(display=5), 400, "display"),
    ("state env 5000 characters", render(env="/" + "a" * 5000 + ".hdr"), 400, "longer than"),
    ("state env /etc/passwd", render(env="/etc/passwd"), 400, "not an environment map"),
    ("env 5000 characters", env("/" + "a" * 5000 + ".hdr"), 400, "longer than"),
    ("env name 300 characters", env("/tmp/" + LONG + ".hdr"), 400, "longer than"),
    ("env NUL", env("/tmp/a\0.hdr"), 400, "NUL"),
    ("env a list", env(["/tmp/a.hdr"]), 400, "string"),
    ("env a number", env(5), 400, "string"),
    ("env empty", env(""), 400, "empty"),
    ("env /etc/passwd", env("/etc/passwd"), 400, "not an environment map"),
    ("env /proc/self/environ", env("/proc/self/environ"), 400, "not an environment map"),
    ("env /dev/zero", env("/dev/zero"), 400, "not an environment map"),
    ("env a folder", env(lambda v: str(v.outside / "folder.hdr")), 400, "not found"),
    ("env missing", env("/nonexistent/map.hdr"), 400, "not found"),
    ("env a non-image named .hdr", env(lambda v: str(v.outside / "secret.hdr")), 400,
     "not an image"),
    ("export path NUL", export("a\0b"), 400, "NUL"),
    ("export path 300 characters", export(LONG), 400, "longer than"),
    ("export path 5000 characters", export("a/" * 2500), 400, "longer than"),
    ("export path under /proc", export("/proc/self/cwd/x"), 400, "outside the export"),
    ("export path /proc/self/mem", export("/proc/self/mem", "layer"), 400,
     "outside the export"),
    ("export path a list", export(["list"]), 400, "string"),
    ("export path a number", export(7), 400, "string"),
    ("export path missing", export(None), 400, "needs a path"),
    ("export path empty", export("  "), 400, "empty"),
    ("export path ..", export("../outside/x"), 400, "outside the export"),
    ("export path absolute outside", export(lambda v: str(v.outside / "x")), 400,
     "outside the export"),
    ("export path through a link out", export("escape/x", "exr"), 400, "outside the export"),
    ("export path home", export("~/x"), 400, "outside the export"),
    ("export path the export dir", export(lambda v: str(v.export) + "/.", "layer"), 400,
     "outside the export"),
    ("export into a missing folder", export("no/such/x"), 400, "does not exist"),
    ("export kind gif", export("x", "gif"), 400, "unknown export"),
    ("export kind a list", export("x", ["png"]), 400, "unknown export"),
    ("upload over the per-upload cap (headers only)",
     lambda v: request(v, "POST", "/api/upload?name=big.exr", None,
                       headers={"Content-Length": str(MAX_UPLOAD + 1)}), 413, "limit"),
    ("upload of 3 GB declared (headers only)",
     lambda v: request(v, "POST", "/api/upload?name=big.exr", None,
                       headers={"Content-Length": str(3 << 30)}), 413, "limit"),
    ("upload not a map suffix",
     lambda v: request(v, "POST", "/api/upload?name=x.txt", "abc"), 400, "not an environment"),
    ("upload name a path", lambda v: request(v, "POST", "/api/upload?name=..", "abc"), 400,
     "not a file name"),
    ("upload name 300 characters",
     lambda v: request(v, "POST", f"/api/upload?name={LONG}.hdr", "abc"), 400, "longer than"),
    ("upload name NUL", lambda v: request(v, "POST", "/api/upload?name=a%00.hdr", "abc"), 400,
     "NUL"),
    ("upload a non-image", lambda v: request(v, "POST", "/api/upload?name=x.hdr", SECRET * 4),
     400, "not an image"),
    ("upload shorter than declared",
     lambda v: HalfClose(request(v, "POST", "/api/upload?name=x.hdr", "abc", length=False,
                                 headers={"Content-Length": "10"})), 400, "ended"),
    ("garbage request line", raw(b"GARBAGE\r\n\r\n"), 400, "request"),
    ("HTTP/0.9 request", raw(b"GET /\r\n"), 400, "HTTP/0.9"),
    ("bad HTTP version", raw(b"GET / HTTP/1.x\r\n\r\n"), 400, "version"),
    ("unknown method", lambda v: request(v, "DELETE", "/api/info"), 405, "not allowed"),
    ("made-up method", lambda v: request(v, "BREW", "/"), 405, "not allowed"),
    ("target *", lambda v: request(v, "GET", "*"), 400, "request target"),
    ("target authority form", lambda v: request(v, "GET", f"127.0.0.1:{v.port}"), 400,
     "request target"),
    ("target with a control character", lambda v: request(v, "GET", "/api/\x01info"), 400,
     "control"),
    ("request line of 70000 bytes", lambda v: request(v, "GET", "/" + "a" * 70000), 414,
     "too long"),
    ("header of 70000 bytes",
     lambda v: request(v, "GET", "/api/info", headers={"X-Big": "a" * 70000}), 431, "long"),
    ("200 headers", lambda v: request(v, "GET", "/api/info",
                                      headers={f"X-H{i}": "1" for i in range(200)}),
     431, "headers"),
    ("unknown API call", lambda v: request(v, "POST", "/api/shell", "{}"), 404, "not found"),
    ("static path escape", lambda v: request(v, "GET", "/static/../session.py"), 404,
     "not found"),
    ("static dot file", lambda v: request(v, "GET", "/static/.hidden.js"), 404, "not found"),
    ("double slash", lambda v: request(v, "GET", "//api/info", token=False), 403, "token"),
]


@pytest.mark.parametrize("name, make, status, says", CASES, ids=[c[0] for c in CASES])
def test_hostile_request_is_refused_with_a_json_error(viewer, name, make, status, says):
    before = tree(viewer)
    log_before = len(viewer.log_text())
    got, headers, body = exchange(viewer, make(viewer))
    assert got == status, (got, body[:300])
    assert headers["content-type"] == "application/json"
    error = json.loads(body)["error"]
    assert says.lower() in error.lower(), error
    assert viewer.token not in body.decode()
    assert headers["content-security-policy"].endswith("object-src 'none'")
    assert "frame-ancestors 'none'" in headers["content-security-policy"]
    assert headers["x-content-type-options"] == "nosniff"
    assert SECRET not in error and SECRET.encode().hex()[:8] not in error
    assert tree(viewer) == before, "something was written outside"
    assert list(viewer.export.iterdir()) == [viewer.export / "escape"]
    assert "Traceback" not in viewer.log_text()[log_before:]


def test_the_printed_url_trades_the_token_for_a_cookie(viewer):
    base, query = viewer.url.split("?")
    assert query == f"token={viewer.token}" and base == f"http://127.0.0.1:{viewer.port}/"
    status, headers, body = exchange(viewer, request(viewer, "GET", f"/?{query}", token=False))
    assert status == 303 and headers["location"] == "/" and body == b""
    cookie = headers["set-cookie"]
    name_value, *attrs = [p.strip() for p in cookie.split(";")]
    assert name_value == f"lightstage_token_{viewer.port}={viewer.token}"
    assert {"HttpOnly", "SameSite=Strict", "Path=/"} <= set(attrs)
    # the cookie opens the page (which does not carry the token) and the API
    jar = {"Cookie": name_value}
    status, headers, page = exchange(viewer, request(viewer, "GET", "/", token=False,
                                                     headers=jar))
    assert status == 200 and b"<canvas" in page and viewer.token.encode() not in page
    assert "frame-ancestors 'none'" in headers["content-security-policy"]
    status, _, info = exchange(viewer, request(viewer, "GET", "/api/info", token=False,
                                               headers=jar))
    assert status == 200
    assert json.loads(info)["export_dir"] == os.path.realpath(viewer.export)
    # a same-origin POST with the cookie: Origin this server
    status, _, reply = exchange(viewer, request(
        viewer, "POST", "/api/env", json.dumps({"path": "/nonexistent.hdr"}), token=False,
        headers={**jar, "Origin": f"http://127.0.0.1:{viewer.port}"}))
    assert status == 400 and b"/nonexistent.hdr: environment map not found" in reply
    # absolute form, with the token: routed like origin form
    status, _, info = exchange(viewer, request(viewer, "GET",
                                               f"http://127.0.0.1:{viewer.port}/api/info"))
    assert status == 200 and "cameras" in json.loads(info)


def test_keep_alive_survives_refusals_of_read_bodies(viewer):
    """A refused request whose body was read leaves the connection usable."""
    with socket.create_connection(("127.0.0.1", viewer.port), timeout=30) as s:
        for body in ("[]", '{"path": 5}', '{"path": "/nonexistent.hdr"}'):
            s.sendall(request(viewer, "POST", "/api/env", body))
            r = http.client.HTTPResponse(s)
            r.begin()
            assert r.status == 400 and "error" in json.loads(r.read())


def test_half_open_and_idle_connections_time_out(viewer):
    """40 connections that stop mid-headers, one trickling a byte a second and 5 silent
    ones: the server still answers others at once, and within its header timeout each
    half-open one gets a 408 and is closed, each silent one closed."""
    conns = []
    try:
        for i in range(40):
            s = socket.create_connection(("127.0.0.1", viewer.port), timeout=HEADER_TIMEOUT + 5)
            s.sendall(f"GET /api/info HTTP/1.1\r\nHost: 127.0.0.1:{viewer.port}\r\n".encode())
            conns.append(s)
        silent = [socket.create_connection(("127.0.0.1", viewer.port),
                                           timeout=HEADER_TIMEOUT + 5) for _ in range(5)]
        trickle = socket.create_connection(("127.0.0.1", viewer.port), timeout=2)
        t0 = time.monotonic()
        status, _, _ = exchange(viewer, request(viewer, "GET", "/api/info"), timeout=10)
        assert status == 200 and time.monotonic() - t0 < 3
        closed = None
        for i in range(int(HEADER_TIMEOUT + 5)):                  # a byte a second
            try:
                trickle.sendall(b"GET /api/info HTTP/1.1\r\n"[i:i + 1] or b"X")
                time.sleep(1)
            except OSError:
                closed = time.monotonic() - t0
                break
            trickle.settimeout(0.01)
            try:
                if trickle.recv(1 << 16) is not None:
                    closed = time.monotonic() - t0
                    break
            except (TimeoutError, BlockingIOError):
                pass
        assert closed is not None and closed < HEADER_TIMEOUT + 3, closed
        for s in conns:
            r = http.client.HTTPResponse(s)
            r.begin()
            assert r.status == 408 and "too long" in json.loads(r.read())["error"]
            assert s.recv(1) == b""
        for s in silent:
            assert s.recv(1) == b""                      # closed, no reply owed
        assert time.monotonic() - t0 < HEADER_TIMEOUT + 4
    finally:
        for s in conns:
            s.close()


def noise_hdr(path: Path, seed: int) -> Path:
    """A lat-long Radiance HDR of noise (RLE leaves it about 128 KiB)."""
    rng = np.random.default_rng(seed)
    imageio.write_image(path, rng.uniform(0.01, 4.0, (128, 256, 3)).astype(np.float32))
    return path


def test_uploads_are_streamed_under_their_caps_and_kept_for_the_session(viewer, tmp_path):
    files = [noise_hdr(tmp_path / f"n{i}.hdr", i) for i in range(3)]
    sizes = [f.stat().st_size for f in files]
    assert all(MAX_UPLOAD // 2 < n < MAX_UPLOAD for n in sizes), sizes
    assert sizes[0] + sizes[1] < MAX_TOTAL < sum(sizes)
    kept = []
    for f in files[:2]:
        status, _, reply = exchange(viewer, request(
            viewer, "POST", f"/api/upload?name={f.name}", f.read_bytes()))
        assert status == 200, reply
        path = Path(json.loads(reply)["path"])
        assert path.read_bytes() == f.read_bytes() and path.name == f.name
        viewer.uploads.add(path.parent.parent)
        kept.append(path)
    # a refused upload gives its share back; the third no longer fits in the total
    status, _, reply = exchange(viewer, request(viewer, "POST", "/api/upload?name=bad.hdr",
                                                b"not an image at all\n" * 50))
    assert status == 400 and b"not an image" in reply
    status, headers, reply = exchange(viewer, request(
        viewer, "POST", f"/api/upload?name={files[2].name}", files[2].read_bytes()))
    assert status == 413 and b"total" in reply, reply
    folder = kept[0].parent.parent
    assert sorted(p.name for p in folder.rglob("*.hdr")) == ["n0.hdr", "n1.hdr"]
    # an uploaded map is an environment the views can use
    status, _, reply = api(viewer, "/api/env", {"path": str(kept[0])})
    assert status == 200 and json.loads(reply)["path"] == str(kept[0])


def test_an_export_under_the_export_dir_is_written(viewer):
    status, _, reply = exchange(viewer, export("look")(viewer))
    assert status == 200, reply
    written = json.loads(reply)["written"]
    assert written == [os.path.realpath(viewer.export / "look.png")]
    px, _ = imageio.read_image(viewer.export / "look.png")
    assert px.shape[:2] == (RES[1], RES[0])
    (viewer.export / "look.png").unlink()


def test_an_upload_is_streamed_to_disk_not_held_in_memory(asset, tmp_path):
    """64 MiB posted to the real server (in this process, to measure it): Python's peak
    allocation stays a few MiB while it streams to disk; refused as no image, the file and
    its share of the session's total are given back, and the session's folder goes with it."""
    import tracemalloc
    from lightstage_tools.viewer import ViewSession, start
    session = ViewSession(asset, RES, export_dir=tmp_path, max_upload=1 << 30)
    server = start(session)
    try:
        size, chunk = 64 << 20, b"\0" * (1 << 20)
        tracemalloc.start()
        conn = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=60)
        conn.request("POST", "/api/upload?name=big.exr", body=(chunk for _ in range(64)),
                     headers={"Content-Length": str(size), "X-Lightstage-Token": server.token})
        r = conn.getresponse()
        body = r.read()
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        conn.close()
        assert r.status == 400 and b"big.exr: not an image" in body, body
        assert peak < 16 << 20, f"peak {peak / 2 ** 20:.1f} MiB for a 64 MiB upload"
        assert session.uploaded == 0 and not any(session.upload_dir.iterdir())
    finally:
        server.shutdown()
        server.server_close()
        session.close()
    assert not session.upload_dir.exists()
