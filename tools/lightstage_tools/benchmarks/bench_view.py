"""``lightstage view`` (docs/view.md): time from an interaction to the updated image at
720 x 480, in the browser and on the server, at a capture camera and at an orbit (new) view.

Data: the asset published at the defaults from the compression benchmark's capture at the
paper's size (64 x 32 grid, two cameras at 720 x 480, ingested and analysed; made once and
cached). ``LIGHTSTAGE_BENCH_VIEW_SIZE=160x120`` takes the small one instead (the figures are
labelled with the size). Environment: the first shipped map, 1024 x 512.

- **server**: :meth:`ViewSession.render` per step (authoring the stage, reading the changed
  lights or camera, rendering, the OCIO display transform to 8 bits), median of 20 steps of
  2 degrees of dome rotation or 0.1 stop of exposure, after a warm-up at the same view; with
  the config's default view (ACES 2.0 SDR in ocio://default) and with "Un-tone-mapped".
- **browser**: Debian's Chromium (headless, Playwright), the server started as
  ``lightstage view``: ``performance.now()`` from the input event (a 4-pixel rotation drag
  step, an exposure edit) to the new image drawn into the canvas, median of 20 steps, each
  waited for.

The screenshot of docs/view.md is taken here (``WORK/view.png``). Run alone:
``python -m lightstage_tools.bench --only view``.
"""

from __future__ import annotations

import dataclasses
import shutil
import statistics
import time
from pathlib import Path

from lightstage_tools.viewer.launch import CHROMIUM, CHROMIUM_ARGS, viewer_process

from lightstage_tools.benchmarks.bench_compress import prepared_field

RES = (720, 480)
STEPS = 20


def prepared_asset(work: Path, size: tuple[int, int] = (160, 120)) -> Path:
    """The asset published at the defaults from the benchmark capture at ``size`` (the
    compression benchmark's analysed field; made once, reused): ``asset`` for 160 x 120,
    ``asset<width>`` otherwise."""
    from lightstage.plan import publish_field
    field = prepared_field(work, size)
    folder = work / ("asset" if tuple(size) == (160, 120) else f"asset{size[0]}")
    root = folder / "head.usd"
    stamp = folder / ".bench-published"
    if not stamp.is_file() or stamp.stat().st_mtime < (field / ".bench-analysed").stat().st_mtime:
        shutil.rmtree(folder, ignore_errors=True)
        publish_field(field, root)
        stamp.touch()
    return root


def server_steps(session, state, change, steps=STEPS) -> dict:
    """Median timings (ms) of ``steps`` renders, each after ``change(state, i)``."""
    session.render(state)                                 # warm: this view, this lighting
    rows = []
    for i in range(1, steps + 1):
        rows.append(session.render(change(state, i)).timings)
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def server_figures(asset: Path, report) -> None:
    from lightstage.core import colour
    from lightstage_tools.viewer.session import ViewSession, ViewState, orbit_from_camera
    session = ViewSession(asset, RES)
    try:
        info = session.info()
        cam = session.cameras[info["cameras"][0]["name"]]
        orbit = dataclasses.replace(orbit_from_camera(cam, *RES), azimuth=20.0, elevation=10.0)
        display = colour.default_display(session.config)
        views = [session.config.getDefaultView(display)]
        if "Un-tone-mapped" in colour.views(session.config, display):
            views.append("Un-tone-mapped")
        rotate = lambda s, i: dataclasses.replace(s, rotation=s.rotation + 2.0 * i)  # noqa: E731
        expose = lambda s, i: dataclasses.replace(s, exposure=0.1 * i)  # noqa: E731
        move = lambda s, i: dataclasses.replace(s, orbit=dataclasses.replace(  # noqa: E731
            s.orbit, azimuth=s.orbit.azimuth + 2.0 * i))
        for view in views:
            base = ViewState(env=info["env"], camera=cam.name, display=display, view=view)
            at_orbit = dataclasses.replace(base, camera="orbit", orbit=orbit)
            for what, state, change in (
                    ("capture camera, rotation step", base, rotate),
                    ("capture camera, exposure step", base, expose),
                    ("orbit view, rotation step", at_orbit, rotate),
                    ("orbit view, exposure step", at_orbit, expose),
                    ("orbit drag step (a new view each step)", at_orbit, move)):
                t = server_steps(session, state, change)
                report.add(f"server {what} [{view}]", t["total"], "ms",
                           f"render {t['render']:.1f}, display {t['display']:.1f}, "
                           f"stage {t['stage']:.1f}")
        import resource
        report.add("server process peak resident size", resource.getrusage(
            resource.RUSAGE_SELF).ru_maxrss / 1024.0, "MiB", "aim <= 4096 (issue 16)")
    finally:
        session.close()


def browser_figures(asset: Path, work: Path, report) -> None:
    from playwright.sync_api import sync_playwright
    if not CHROMIUM.is_file():
        report.add("browser figures", "skipped", "", f"no {CHROMIUM} (make browser)")
        return
    with viewer_process(asset, work, RES) as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1110, "height": 820})
        page.goto(url)
        page.evaluate("window.lightstage.ready")
        page.evaluate("window.lightstage.idle()")
        box = page.locator("#view").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2

        def steps(step):
            """``STEPS`` inputs, each waited for: (browser latencies, server timings)."""
            n = len(page.evaluate("window.lightstage.stats.latencies"))
            for i in range(STEPS):
                step(i)
                page.evaluate("window.lightstage.idle()")
            st = page.evaluate("window.lightstage.stats")
            return st["latencies"][n:n + STEPS], st["server"][n:n + STEPS]

        def drag(orbit=False):
            page.mouse.move(x, y)
            if orbit:
                page.keyboard.down("Shift")
            page.mouse.down()
            page.mouse.move(x + 4, y)                      # warm: this view
            page.evaluate("window.lightstage.idle()")
            try:
                return steps(lambda i: page.mouse.move(x + 4 * (i + 2), y))
            finally:
                page.mouse.up()
                if orbit:
                    page.keyboard.up("Shift")
                page.evaluate("window.lightstage.idle()")

        def exposure(i):
            page.fill("#exposure-num", f"{0.1 * (i + 1):.1f}")
            page.press("#exposure-num", "Tab")

        view = page.evaluate("window.lightstage.state.view")
        for what, measure in (
                ("capture camera, rotation drag step", drag),
                ("capture camera, exposure edit", lambda: steps(exposure)),
                ("orbit drag step (a new view each step)", lambda: drag(orbit=True)),
                ("orbit view, rotation drag step", drag)):
            latencies, server = measure()
            report.add(f"browser {what} [{view}]", statistics.median(latencies), "ms",
                       f"server {statistics.median(s['server'] for s in server):.1f} "
                       f"(render {statistics.median(s['render'] for s in server):.1f}, "
                       f"display {statistics.median(s['display'] for s in server):.1f})")
        screenshot(page, work / "view.png")
        browser.close()


def screenshot(page, path: Path) -> None:
    """The page back at the first capture camera, wiping against the frame of the light 30
    degrees above the camera, as a small PNG (256 colours)."""
    page.select_option("#camera", index=0)
    for sel, value in (("#rotation-num", 35), ("#exposure-num", 0.5)):
        page.fill(sel, str(value))
        page.press(sel, "Tab")
    light = page.evaluate("""() => {
        const o = window.lightstage.info.cameras[0].orbit, r = Math.PI / 180;
        const a = o.azimuth * r, e = (o.elevation + 30) * r;
        const w = [Math.sin(a) * Math.cos(e), Math.sin(e), Math.cos(a) * Math.cos(e)];
        const L = window.lightstage.info.light_directions;
        let best = 0, dot = -2;
        L.forEach((d, i) => { const t = d[0] * w[0] + d[1] * w[1] + d[2] * w[2];
                              if (t > dot) { dot = t; best = i; } });
        return best; }""")
    page.check("#wipe-on")
    page.fill("#wipe-light", str(light))
    page.press("#wipe-light", "Tab")
    page.evaluate("document.getElementById('wipe-pos').value = 0.5;"
                  "document.getElementById('wipe-pos').dispatchEvent(new Event('input'));"
                  "document.activeElement.blur(); window.scrollTo(0, 0)")
    page.evaluate("window.lightstage.idle()")
    page.screenshot(path=str(path), full_page=True)
    from PIL import Image
    Image.open(path).convert("RGB").quantize(256, dither=Image.Dither.NONE).save(
        path, optimize=True)


def session_start(asset: Path, cache: Path | None) -> dict:
    """Seconds to open a :class:`ViewSession` on ``asset`` with the render cache ``cache``
    (None: none), to its first image (the first capture camera, the default view) and to its
    first orbit view (20 degrees round, 10 up), in this process."""
    from lightstage.core import colour
    from lightstage_tools.viewer.session import ViewSession, ViewState, orbit_from_camera
    t = time.perf_counter()
    session = ViewSession(asset, RES, cache=cache)
    out = {"open": time.perf_counter() - t}
    try:
        info = session.info()
        cam = session.cameras[info["cameras"][0]["name"]]
        display = colour.default_display(session.config)
        base = ViewState(env=info["env"], camera=cam.name, display=display,
                         view=session.config.getDefaultView(display))
        t = time.perf_counter()
        session.render(base)
        out["first image"] = time.perf_counter() - t
        orbit = dataclasses.replace(orbit_from_camera(cam, *RES), azimuth=20.0, elevation=10.0)
        t = time.perf_counter()
        session.render(dataclasses.replace(base, camera="orbit", orbit=orbit))
        out["first orbit view"] = time.perf_counter() - t
    finally:
        session.close()
    return out


def session_start_figures(asset: Path, work: Path, report) -> None:
    """:func:`session_start` in a new process each: without the render cache, filling an
    empty one, and reading it (a later session on the same asset)."""
    import json
    import shutil
    import subprocess
    import sys
    cache = work / "render_cache"
    shutil.rmtree(cache, ignore_errors=True)
    for label, folder in (("without the render cache", None),
                          ("the first session (fills the render cache)", cache),
                          ("a later session (reads it)", cache)):
        argv = [sys.executable, "-m", "lightstage_tools.benchmarks.bench_view",
                "--session-start", str(asset)] + ([] if folder is None else
                                                  ["--cache", str(folder)])
        r = subprocess.run(argv, capture_output=True, text=True)
        if r.returncode:
            raise RuntimeError(r.stderr)
        t = json.loads(r.stdout.strip().splitlines()[-1])
        report.add(f"viewer start, {label}: first image / first orbit view",
                   f"{t['first image']:.2f} / {t['first orbit view']:.2f}", "s",
                   f"session opened in {t['open']:.2f} s")
    shutil.rmtree(cache, ignore_errors=True)


def asset_size() -> tuple[int, int]:
    """The capture size of the view and render benchmarks' asset: the paper's, or
    ``$LIGHTSTAGE_BENCH_VIEW_SIZE`` (``WxH``)."""
    import os
    from lightstage_tools.benchmarks.bench_compress import PAPER_SIZE
    size = os.environ.get("LIGHTSTAGE_BENCH_VIEW_SIZE")
    return tuple(int(v) for v in size.split("x")) if size else PAPER_SIZE


def run(work: Path, report) -> None:
    import os
    size = asset_size()
    asset = prepared_asset(work.parent / "compress", size)   # the compression bench's data
    report.add("asset", f"published from 2 cameras x {size[0]}x{size[1]} x 2048 lights", "")
    load = os.getloadavg()[0]
    session_start_figures(asset, work, report)
    server_figures(asset, report)
    browser_figures(asset, work, report)
    report.add("load average (1 min) before / after", f"{load:.1f} / {os.getloadavg()[0]:.1f}",
               "", "other work on the machine slows every figure")
    report.add("screenshot", str(work / "view.png"))


if __name__ == "__main__":
    import argparse
    import json
    parser = argparse.ArgumentParser(description="bench_view's parts: --session-start ASSET "
                                     "prints session_start's seconds as JSON")
    parser.add_argument("--session-start", type=Path, metavar="ASSET", required=True)
    parser.add_argument("--cache", type=Path, help="the render cache (default: none)")
    args = parser.parse_args()
    print(json.dumps(session_start(args.session_start, args.cache)))
