"""Ingest and relighting of a 720 x 480, 2048-light field (one camera): seconds per relit frame,
bytes streamed and that as a fraction of the streaming bandwidth measured by this same run,
ingest frames per second, peak memory of ingest and of relight."""

from __future__ import annotations

import shutil
import threading
import time
from importlib import resources
from pathlib import Path

import numpy as np

from .common import capture, run_measured


def streaming_bandwidth(gib: float = 2.0, threads: int = 2) -> tuple[float, float]:
    """Read bandwidth (bytes/s) of a reduction over an in-memory array larger than any cache,
    with one thread and with ``threads`` threads (numpy releases the GIL in reductions)."""
    a = np.ones(int(gib * 2 ** 30 / 4), np.float32)
    best1 = min(_time(lambda: a.sum()) for _ in range(3))
    parts = np.array_split(a, threads)

    def many():
        ts = [threading.Thread(target=p.sum) for p in parts]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
    bestn = min(_time(many) for _ in range(3))
    return a.nbytes / best1, a.nbytes / bestn


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run(work: Path, report):
    from lightstage.relight import environment
    from lightstage.field.store import ReflectanceField
    from lightstage.relight.weighted_sum import eq4_weights, relight_field
    cap = capture(work, "cap720", "--size", "720x480", "--cameras", "left:-30")
    field_path = work / "field720"
    shutil.rmtree(field_path, ignore_errors=True)
    seconds, peak = run_measured(["ingest", cap, "--out", field_path])
    report.add("ingest 720x480 x 2048 lights", seconds, "s")
    report.add("  ingest frames per second", 2048 / seconds, "frames/s")
    report.add("  ingest peak memory", peak, "MiB")

    field = ReflectanceField.open(field_path)
    env_path = Path(str(resources.files("lightstage") / "data" / "envmaps" / "venice_sunset_1k.hdr"))
    env = environment.load(env_path)
    maps = np.stack([environment.project(env.rotated(a), field.basis) for a in range(0, 360, 45)])
    w1 = eq4_weights(field.basis, maps[:1])
    w8 = eq4_weights(field.basis, maps)
    relight_field(field, "left", w1)                     # warm the page cache
    t1 = min(_time(lambda: relight_field(field, "left", w1)) for _ in range(3))
    t8 = min(_time(lambda: relight_field(field, "left", w8)) for _ in range(2))
    # what a pass reads: the tiles that hold data (Zarr stores no chunk for an empty tile)
    tiles = [t for t in field.tiles("left") if not field.tile_is_empty("left", t)]
    nbytes = sum(h * w for h, w in (t.shape for t in tiles)) * len(field.basis) * 3 * 4
    report.add("relight: tiles with data / all tiles", len(tiles) / len(field.tiles("left")), "ratio")
    bw1, bw2 = streaming_bandwidth()
    ref = max(bw1, bw2)
    report.add("relight: seconds per frame (1 lighting per pass)", t1, "s")
    report.add("relight: seconds per frame (8-step turntable, one pass)", t8 / 8, "s")
    report.add("relight: bytes streamed per pass", nbytes / 2 ** 30, "GiB")
    report.add("relight: streaming rate", nbytes / t1 / 1e9, "GB/s")
    report.add("streaming bandwidth, numpy sum, 1 thread", bw1 / 1e9, "GB/s")
    report.add("streaming bandwidth, numpy sum, 2 threads", bw2 / 1e9, "GB/s")
    report.add("relight rate / streaming bandwidth", nbytes / t1 / ref, "ratio",
               "aim >= 0.5")
    out = work / "relit.exr"
    seconds, peak = run_measured(["relight", field_path, "--env", env_path, "--out", out])
    report.add("relight command (load, project, relight, write)", seconds, "s")
    report.add("  relight peak memory", peak, "MiB")
