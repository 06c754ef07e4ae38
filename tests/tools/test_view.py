"""`lightstage view` end to end in a real headless Chromium (Debian's /usr/bin/chromium, driven
by Playwright): the server is started as the command a TD runs, the page is used with the
mouse and its controls, and what the canvas shows is read back and compared with
`lightstage render` (a separate process) of stages the test writes itself, through the same
OCIO view: equal within 8-bit rounding (one code value). The asset is a small one (the
simulator's head on a 16 x 8 grid at 160 x 120, analysed and published)."""

from __future__ import annotations

import base64
import json
import math
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_asset

from lightstage.core import colour, imageio
from lightstage.relight import environment
from lightstage.asset import plugin_path, read
from lightstage_tools.viewer.launch import CHROMIUM, CHROMIUM_ARGS, viewer_process

RES = (360, 240)          # 3:2 from 4:3 capture cameras: the aperture conform is exercised too


def cli(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "lightstage_tools.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600, **kwargs)


@pytest.fixture(scope="module")
def asset(tmp_path_factory) -> Path:
    """A published asset of a 16 x 8-grid capture at 160 x 120, two cameras."""
    return shared_asset(tmp_path_factory, "view-asset", grid=(16, 8), size=(160, 120), seed=1,
                        workers=2)[1]


@pytest.fixture(scope="module")
def server(asset, tmp_path_factory):
    """`lightstage view ASSET --port 0 --export-dir BASETEMP` as a TD starts it; yields the
    URL it prints (with the session's token). Exports may go anywhere under pytest's base
    temporary folder (each test's tmp_path)."""
    try:
        with viewer_process(asset, tmp_path_factory.mktemp("view"), RES,
                            ["--export-dir", tmp_path_factory.getbasetemp()]) as url:
            yield url
    except RuntimeError as e:
        pytest.fail(str(e))


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright
    if not CHROMIUM.is_file():
        pytest.fail("needs Debian's Chromium at /usr/bin/chromium (make browser)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser, server):
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server)
    page.evaluate("window.lightstage.ready")
    idle(page)
    yield page
    page.close()
    assert not errors, errors


def idle(page):
    page.evaluate("window.lightstage.idle()")


def wait_for(page, expression: str, timeout: float = 30.0):
    """Poll ``expression`` in the page until it is true (Playwright's ``wait_for_function``
    evaluates a string with ``eval``, which the page's Content-Security-Policy forbids)."""
    import time
    until = time.monotonic() + timeout
    while not page.evaluate(expression):
        assert time.monotonic() < until, f"timed out waiting for {expression}"
        page.wait_for_timeout(50)


def canvas(page, selector="#view") -> np.ndarray:
    """The pixels a canvas shows, ``uint8 (H, W, 3)``, read back with getImageData."""
    w, h, b64 = page.evaluate("""(sel) => {
        const c = document.querySelector(sel);
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let s = '';
        for (let i = 0; i < d.length; i += 0x8000) s += String.fromCharCode.apply(null, d.subarray(i, i + 0x8000));
        return [c.width, c.height, btoa(s)];
    }""", selector)
    return np.frombuffer(base64.b64decode(b64), np.uint8).reshape(h, w, 4)[..., :3]


def state(page) -> dict:
    return page.evaluate("JSON.parse(JSON.stringify(window.lightstage.state))")


def drag(page, dx, dy=0, shift=False, steps=6):
    box = page.locator("#view").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    if shift:
        page.keyboard.down("Shift")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + dx, y + dy, steps=steps)
    page.mouse.up()
    if shift:
        page.keyboard.up("Shift")
    idle(page)


def set_number(page, selector, value):
    page.fill(selector, str(value))
    page.press(selector, "Tab")          # blur: the input's change event
    idle(page)


def reference_stage(path: Path, asset: Path, camera=None, env=None, rotation=0.0, exposure=0.0,
                    intensity=1.0, distant=None) -> Path:
    """A shot stage written by hand: the asset referenced, a capture camera (or any) at /cam,
    a DomeLight, or instead a normalised DistantLight of unit illuminance toward
    ``distant``."""
    plugin_path.register()
    from pxr import Sdf, Usd, UsdGeom, UsdLux
    from lightstage.render.usdcamera import define_camera
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.DefinePrim("/head").GetReferences().AddReference(str(asset))
    define_camera(stage, "/cam", camera)
    if distant is None:
        dome = UsdLux.DomeLight.Define(stage, "/env")
        dome.CreateTextureFileAttr(Sdf.AssetPath(str(env)))
        dome.CreateTextureFormatAttr("latlong")
        dome.CreateExposureAttr(float(exposure))
        dome.CreateIntensityAttr(float(intensity))
        UsdGeom.Xformable(dome).AddRotateYOp(UsdGeom.XformOp.PrecisionDouble).Set(float(rotation))
    else:
        sun = UsdLux.DistantLight.Define(stage, "/sun")
        sun.CreateNormalizeAttr(True)
        sun.CreateIntensityAttr(1.0)
        sun.CreateAngleAttr(0.5)
        d = np.asarray(distant, float)
        xf = UsdGeom.Xformable(sun)            # +Z of the light toward d (it emits along -Z)
        xf.AddRotateYOp(UsdGeom.XformOp.PrecisionDouble).Set(math.degrees(math.atan2(d[0], d[2])))
        xf.AddRotateXOp(UsdGeom.XformOp.PrecisionDouble).Set(-math.degrees(math.asin(d[1])))
    stage.Save()
    return path


def render_png(stage: Path, out: Path, view: str | None = None, camera="/cam") -> np.ndarray:
    """`lightstage render STAGE --display PNG` in its own process, as 8-bit RGB."""
    args = ["render", stage, "--camera", camera, "--res", f"{RES[0]}x{RES[1]}",
            "--out", out.with_suffix(".exr"), "--display", out]
    if view:
        args += ["--view", view]
    r = cli(*args)
    assert r.returncode == 0, r.stderr
    px, _ = imageio.read_image(out)
    return np.rint(px[..., :3] * 255).astype(np.uint8)


def assert_same_8bit(shown: np.ndarray, want: np.ndarray, what: str):
    diff = np.abs(shown.astype(int) - want.astype(int))
    print(f"{what}: max difference {diff.max()} code values, {np.count_nonzero(diff)} of "
          f"{diff.size} channels differ")
    assert shown.shape == want.shape
    assert diff.max() <= 1, f"{what}: {diff.max()} code values apart"


def other_view(page) -> str:
    """A view of the current display other than its default (exercises the menu)."""
    views = page.evaluate("window.lightstage.info.ocio.views[window.lightstage.state.display]")
    default = page.evaluate("window.lightstage.state.view")
    choices = [v for v in views if v != default]
    return "Un-tone-mapped" if "Un-tone-mapped" in choices else choices[0]


@pytest.mark.slow
def test_page_shows_the_asset_and_a_drag_turns_the_environment(page, asset, tmp_path):
    first = canvas(page)
    assert first.shape == (RES[1], RES[0], 3)
    assert np.count_nonzero(first.max(-1) > 30) > 0.05 * first.shape[0] * first.shape[1], \
        "no face in the first image"
    drag(page, 40)
    s = state(page)
    assert s["rotation"] == pytest.approx(20.0, abs=0.01)   # 0.5 degree per pixel
    second = canvas(page)
    assert np.abs(second.astype(int) - first.astype(int)).max() > 10, "the drag changed nothing"
    # the exposure and another view through the controls, then the very same look, authored
    # by hand, through `lightstage render`
    set_number(page, "#exposure-num", 0.5)
    set_number(page, "#intensity-num", 1.25)
    view = other_view(page)
    page.select_option("#view-transform", view)
    idle(page)
    s = state(page)
    assert (s["exposure"], s["intensity"], s["view"]) == (0.5, 1.25, view)
    shown = canvas(page)
    cam = read.open_asset_view(asset).cameras[0]
    assert s["camera"] == cam.name
    ref = reference_stage(tmp_path / "ref.usda", asset, cam, s["env"], s["rotation"],
                          s["exposure"], s["intensity"])
    assert_same_8bit(shown, render_png(ref, tmp_path / "ref.png", view), "view vs render")
    # the light map beside the image: the environment projected on the asset's basis
    basis = read.open_asset_view(asset).basis
    env = environment.load(s["env"]).rotated(s["rotation"]).exposed(0.5).scaled(1.25)
    img = environment.light_map_image(basis, environment.project(env, basis), 256)
    want = np.rint(np.clip(colour.display(img, colour.LINEAR_REC709, s["display"], view), 0, 1)
                   * 255).astype(np.uint8)
    assert_same_8bit(canvas(page, "#lightmap"), want, "light map")


@pytest.mark.slow
def test_orbit_view_and_exported_layers_reproduce_the_view(page, tmp_path):
    before = canvas(page)
    drag(page, 30, -12, shift=True)                      # shift-drag: orbit the camera
    s = state(page)
    assert s["camera"] == "orbit"
    assert s["orbit"]["azimuth"] != pytest.approx(
        page.evaluate("window.lightstage.info.cameras[0].orbit.azimuth"))
    drag(page, 24)                                       # and turn the environment
    shown = canvas(page)
    assert np.abs(shown.astype(int) - before.astype(int)).max() > 10
    page.fill("#export-path", str(tmp_path / "look"))
    for kind in ("layer", "exr", "png"):
        page.evaluate("window.lightstage.stats.exported = null")
        page.click(f"#export-{kind}")
        wait_for(page, "window.lightstage.stats.exported !== null")
    layer = tmp_path / "look.usda"
    text = layer.read_text()
    for token in ("DomeLight", "xformOp:rotateY", "inputs:exposure", "inputs:intensity",
                  "inputs:texture:file", "references", "Camera"):
        assert token in text, token
    # `lightstage render` of the exported layer is the view shown
    assert_same_8bit(shown, render_png(layer, tmp_path / "layer.png"), "exported layer")
    # the exported PNG is the view; the EXR its scene-linear pixels, tagged
    png, _ = imageio.read_image(tmp_path / "look.png")
    assert_same_8bit(shown, np.rint(png[..., :3] * 255).astype(np.uint8), "exported PNG")
    exr, info = imageio.read_image(tmp_path / "look.exr")
    assert info.channel_names == ["R", "G", "B", "A"]
    assert colour.file_colorspace(info) == colour.LINEAR_REC709
    again = colour.display(exr[..., :3], colour.LINEAR_REC709, s["display"], s["view"])
    assert_same_8bit(shown, np.rint(again * 255).astype(np.uint8), "exported EXR")


@pytest.mark.slow
def test_wipe_against_a_lights_captured_frame(page, asset, tmp_path):
    view = read.open_asset_view(asset)
    cam = view.cameras[0]
    # the light nearest the camera's direction lights the face it sees
    light = int(view.basis.nearest(cam.centre / np.linalg.norm(cam.centre)))
    a = canvas(page)
    page.check("#wipe-on")
    set_number(page, "#wipe-light", light)
    page.evaluate("document.getElementById('wipe-pos').value = 1;"
                  "document.getElementById('wipe-pos').dispatchEvent(new Event('input'))")
    idle(page)
    b = canvas(page)
    # B: the frame as published, i.e. the asset under a light map 1/dOmega at that light; a
    # normalised distant light of unit illuminance toward it has exactly that light map
    ref = reference_stage(tmp_path / "frame.usda", asset, cam,
                          distant=view.basis.directions[light])
    assert_same_8bit(b, render_png(ref, tmp_path / "frame.png"), "wipe B vs render")
    page.evaluate("document.getElementById('wipe-pos').value = 0.5;"
                  "document.getElementById('wipe-pos').dispatchEvent(new Event('input'))")
    half = canvas(page)
    split = round(0.5 * RES[0])
    assert np.array_equal(half[:, :split], b[:, :split])
    assert np.array_equal(half[:, split:], a[:, split:])


@pytest.mark.slow
def test_dropped_and_typed_environments(page, asset, tmp_path):
    # a small lat-long with a bright warm patch toward the camera side, dropped on the image
    h, w = 32, 64
    env = np.full((h, w, 3), 0.2, np.float32)
    env[8:16, 20:30] = [6.0, 3.0, 1.0]
    path = tmp_path / "patch.hdr"
    imageio.write_image(path, env)
    before = canvas(page)
    page.evaluate("""([b64, name]) => {
        const bin = atob(b64), u8 = new Uint8Array(bin.length);
        for (let i = 0; i < bin.length; i++) u8[i] = bin.charCodeAt(i);
        const dt = new DataTransfer();
        dt.items.add(new File([u8], name));
        const vp = document.getElementById('viewport');
        vp.dispatchEvent(new DragEvent('dragover', {dataTransfer: dt, bubbles: true, cancelable: true}));
        vp.dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true, cancelable: true}));
    }""", [base64.b64encode(path.read_bytes()).decode(), "patch.hdr"])
    wait_for(page, "window.lightstage.state.env.endsWith('patch.hdr')")
    idle(page)
    s = state(page)
    assert Path(s["env"]) != path and Path(s["env"]).read_bytes() == path.read_bytes()
    assert page.locator("#env option:checked").inner_text() == "patch.hdr (dropped)"
    shown = canvas(page)
    assert np.abs(shown.astype(int) - before.astype(int)).max() > 10
    cam = read.open_asset_view(asset).cameras[0]
    ref = reference_stage(tmp_path / "patch.usda", asset, cam, path, s["rotation"],
                          s["exposure"], s["intensity"])
    assert_same_8bit(shown, render_png(ref, tmp_path / "patch.png"), "dropped environment")
    # a typed path that does not exist is refused, naming it; the image stays
    page.fill("#env-path", str(tmp_path / "missing.hdr"))
    page.click("#env-load")
    wait_for(page, "document.getElementById('env-error').textContent.length > 0")
    assert "missing.hdr" in page.inner_text("#env-error")
    assert "not found" in page.inner_text("#env-error")
    assert state(page)["env"] == s["env"]
    # a typed path that exists is used
    page.fill("#env-path", str(path))
    page.click("#env-load")
    wait_for(page, f"window.lightstage.state.env === {json.dumps(str(path))}")
    idle(page)
    assert page.inner_text("#env-error") == ""


@pytest.mark.slow
def test_components_add_up_and_maps_show_the_fitted_data(page, tmp_path):
    def export(name):
        page.fill("#export-path", str(tmp_path / name))
        page.evaluate("window.lightstage.stats.exported = null")
        page.click("#export-exr")
        wait_for(page, "window.lightstage.stats.exported !== null")
        return imageio.read_image(tmp_path / f"{name}.exr")[0]

    parts = {}
    for value in ("both", "diffuse", "specular"):
        page.check(f'input[name="components"][value="{value}"]')
        idle(page)
        parts[value] = export(value)[..., :3]
    assert parts["specular"].max() > 0 and parts["diffuse"].max() > 0
    np.testing.assert_allclose(parts["diffuse"] + parts["specular"], parts["both"],
                               atol=1e-5 * parts["both"].max())
    page.check('input[name="components"][value="both"]')
    page.check('input[name="output"][value="normal"]')
    idle(page)
    n = export("normal")
    face = n[..., 3] > 0
    length = np.linalg.norm(n[..., :3][face], axis=-1)
    assert np.median(np.abs(length - 1)) < 1e-3             # unit normals
    shown = canvas(page).astype(np.float64) / 255
    np.testing.assert_allclose(shown[face], np.clip(0.5 + 0.5 * n[..., :3][face], 0, 1),
                               atol=0.5 / 255 + 1e-6)       # shown as 0.5 + 0.5 n
    page.check('input[name="output"][value="albedo"]')
    idle(page)
    albedo = export("albedo")
    assert 0 < albedo[..., :3][face].mean() < 1


def _post(url, body: bytes, headers: dict):
    req = urllib.request.Request(url, data=body, headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


@pytest.mark.slow
def test_the_api_refuses_requests_without_the_token(server):
    base, token = server.split("?token=")
    body = json.dumps({"kind": "layer", "path": "x.usda", "state": {"env": "x"}}).encode()
    status, reply = _post(base + "api/export", body, {"Content-Type": "application/json"})
    assert status == 403 and b"token" in reply
    try:                                        # the page no longer hands the token out
        urllib.request.urlopen(base, timeout=30)
        raise AssertionError("the page was served without the token")
    except urllib.error.HTTPError as e:
        assert e.code == 403 and token.encode() not in e.read()
    status, reply = _post(base + "api/env", json.dumps({"path": "/nonexistent.hdr"}).encode(),
                          {"X-Lightstage-Token": token})
    assert status == 400 and b"/nonexistent.hdr: environment map not found" in reply
    status, _ = _post(base + "api/env", b"{}", {"X-Lightstage-Token": token,
                                                "Host": "attacker.example:80"})
    assert status == 403                                        # DNS rebinding


@pytest.mark.slow
def test_the_printed_url_is_traded_for_an_httponly_cookie(browser, server, tmp_path_factory):
    """Chromium opens the printed URL: the server sets an HttpOnly, SameSite=Strict cookie
    and redirects to the clean URL, where the page works; script cannot read the cookie, a
    tokenless visit gets nothing, and a cross-site POST (a forged export) is refused."""
    base, token = server.split("?token=")
    context = browser.new_context()
    try:
        page = context.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        r = page.goto(base)                                     # no token: no page
        assert r.status == 403 and token not in page.content()
        r = page.goto(server)
        assert r.status == 200 and page.url == base             # redirected, token gone
        page.evaluate("window.lightstage.ready")
        idle(page)
        assert page.evaluate("window.lightstage.stats.frames") >= 1 and not errors
        assert token not in page.content()
        assert page.evaluate("document.cookie") == ""           # HttpOnly
        (cookie,) = [c for c in context.cookies() if c["name"].startswith("lightstage_token")]
        assert cookie["value"] == token and cookie["httpOnly"]
        assert cookie["sameSite"] == "Strict" and cookie["path"] == "/"
        # the page's own requests carry it: an export through the page works
        out = tmp_path_factory.mktemp("cookie")
        page.fill("#export-path", str(out / "mine"))
        page.evaluate("window.lightstage.stats.exported = null")
        page.click("#export-png")
        wait_for(page, "window.lightstage.stats.exported !== null")
        assert (out / "mine.png").is_file()
        # another site in the same browser: the cookie is not sent, Origin is not ours
        forged = context.new_page()
        forged.goto("about:blank")
        look = state(page)
        forged.evaluate("""([url, path, look]) => fetch(url, {method: 'POST', mode: 'no-cors',
            credentials: 'include', headers: {'Content-Type': 'text/plain'},
            body: JSON.stringify({kind: 'png', path: path, state: look})}).catch(() => null)""",
                        [base + "api/export", str(out / "forged"), look])
        r = forged.goto(base.replace("127.0.0.1", "localhost"))  # another site: no cookie
        assert r.status == 403
        assert not (out / "forged.png").exists()
    finally:
        context.close()


def test_view_names_a_missing_asset(tmp_path):
    r = cli("view", tmp_path / "nothing.usd", "--port", "0")
    assert r.returncode == 2
    assert "lightstage view: error:" in r.stderr and "nothing" in r.stderr
