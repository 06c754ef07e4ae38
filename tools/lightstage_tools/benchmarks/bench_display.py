"""The display transform (docs: README "Display transform"): OCIO's exact processor against
``colour.display_8bit`` (the guarded table of :mod:`lightstage.core.display_fast`) on real
renders at 720 x 480.

Data: the asset the compression benchmark publishes (as the view benchmark), rendered by the
viewer's session at 720 x 480: a capture camera under the first shipped map, the dome turned
90 degrees, the same at +2 stops, and an orbit (new) view. Each frame is the whole image
(background included), as ``lightstage render --display`` transforms it; "surface only" fills
the frame with the first frame's surface pixels (no black background: the table's worst case).

- **build**: the table of each view built afresh (its cache file, written by this benchmark
  under ``WORK/cache``, removed first), then read back from disk in a fresh memory cache.
- **exact**: ``colour.display`` (OCIO's CPU processor with OPTIMIZATION_LOSSLESS, on the
  package's threads) rounded to codes; also OCIO's default-optimised processor, for scale.
- **fast**: ``colour.display_8bit``, median of 20 calls; its ratio to the exact transform in
  the same run; the pixels that went through the exact processor; the largest difference from
  the exact codes (the promise: at most 1).

Wall times on a shared machine are lifted by other work: the load average is printed, and
CPU time per call beside each wall time. Run alone: ``python -m lightstage_tools.bench --only
display``.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from pathlib import Path

import numpy as np

RES = (720, 480)
REPEAT = 20


def frames(asset: Path) -> dict[str, np.ndarray]:
    """Scene-linear renders ``(480, 720, 3)`` of the asset by the viewer's session."""
    from lightstage_tools.viewer.session import ViewSession, ViewState, orbit_from_camera
    session = ViewSession(asset, RES)
    try:
        info = session.info()
        cam = session.cameras[info["cameras"][0]["name"]]
        orbit = dataclasses.replace(orbit_from_camera(cam, *RES), azimuth=20.0, elevation=10.0)
        base = ViewState(env=info["env"], camera=cam.name)
        states = {"capture camera": base,
                  "dome turned 90": dataclasses.replace(base, rotation=90.0),
                  "dome turned 90, +2 stops": dataclasses.replace(base, rotation=90.0,
                                                                  exposure=2.0),
                  "orbit view": dataclasses.replace(base, camera="orbit", orbit=orbit)}
        out = {}
        for name, state in states.items():
            frame = session.render(state)
            out[name] = frame.rgb
        # the worst case for the table: every pixel a surface's (the first frame's surface
        # pixels, in image order, repeated to fill the frame)
        first = session.render(base)
        hit = first.rgb.reshape(-1, 3)[first.alpha.reshape(-1) > 0]
        out["surface only"] = np.resize(hit, (RES[0] * RES[1], 3)).reshape(RES[1], RES[0], 3)
        return out
    finally:
        session.close()


def median_timed(fn, repeat: int) -> tuple[float, float, object]:
    """Median wall and CPU seconds of ``fn()`` over ``repeat`` calls, and its last result."""
    wall, cpu, result = [], [], None
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        result = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), result


def run(work: Path, report) -> None:
    import PyOpenColorIO as ocio
    from lightstage.core import colour, display_fast
    from .bench_view import prepared_asset
    asset = prepared_asset(work.parent / "compress")   # the compression bench's data
    load = os.getloadavg()[0]
    images = frames(asset)
    cache = work / "cache"
    os.environ[display_fast.CACHE_ENV] = str(cache)
    cfg = colour.config()
    display = colour.default_display(cfg)
    views = [cfg.getDefaultView(display)]
    if "Un-tone-mapped" in colour.views(cfg, display):
        views.append("Un-tone-mapped")
    space = colour.LINEAR_REC709
    for view in views:
        proc = colour._display_processor(cfg, space, display, view, None)
        key = display_fast.table_key(proc.getCacheID(), ocio.__version__)
        path = display_fast.cache_folder() / f"{key}.npz"
        if path.is_file():
            path.unlink()                              # this benchmark's own earlier file
        display_fast._tables.pop(key, None)
        t0 = time.perf_counter()
        colour.display_8bit(np.zeros((1, 3), np.float32), space, display, view, config=cfg)
        built = time.perf_counter() - t0
        tab = display_fast._tables[key]
        display_fast._tables.pop(key)
        t0 = time.perf_counter()
        colour.display_8bit(np.zeros((1, 3), np.float32), space, display, view, config=cfg)
        loaded = time.perf_counter() - t0
        report.add(f"table build [{view}]", built, "s",
                   f"{display_fast.DEFAULT_LAYOUT.nodes}^3 nodes, "
                   f"{100 * tab.flagged_fraction:.2f}% of cells exact; read back from disk "
                   f"{1e3 * loaded:.0f} ms ({path.stat().st_size / 2**20:.0f} MiB)")
        fast_proc = proc_default(cfg, space, display, view)
        for name, rgb in images.items():
            flat = np.ascontiguousarray(rgb.reshape(-1, 3))
            exact_wall, exact_cpu, exact = median_timed(
                lambda: display_fast.exact_codes(colour.display(flat, space, display, view,
                                                                config=cfg)), 5)
            default_wall, _, _ = median_timed(lambda: colour._apply(fast_proc, flat), 5)
            counts = {}
            fast_wall, fast_cpu, fast = median_timed(
                lambda: colour.display_8bit(flat, space, display, view, config=cfg,
                                            counts=counts), REPEAT)
            diff = np.abs(fast.astype(int) - exact.astype(int))
            report.add(f"display_8bit, {name} [{view}]", 1e3 * fast_wall, "ms",
                       f"{exact_wall / fast_wall:.1f}x faster than exact "
                       f"({1e3 * exact_wall:.1f} ms; OCIO default-optimised "
                       f"{1e3 * default_wall:.1f} ms); CPU {1e3 * fast_cpu:.1f} vs "
                       f"{1e3 * exact_cpu:.1f} ms; {counts['exact']} of {len(flat)} px exact; "
                       f"max {diff.max()} code, {np.count_nonzero(diff)} channels off by 1")
    report.add("load average (1 min) before / after", f"{load:.1f} / {os.getloadavg()[0]:.1f}",
               "", "other work on the machine slows every figure")


def proc_default(cfg, space, display, view):
    """OCIO's default-optimised CPU processor of the view (fast pow/log/exp approximations)."""
    import PyOpenColorIO as ocio
    from lightstage.core import colour
    t = ocio.DisplayViewTransform(src=colour.colorspace(space, cfg), display=display, view=view)
    return cfg.getProcessor(t).getDefaultCPUProcessor()
