"""The distributed pipeline: capture to published asset on a real LocalCluster (processes,
loopback) at 1 and 2 workers, each under a memory limit: the time, the throughput ratio
1 -> 2 workers, each worker's peak resident memory (the largest task peak, VmHWM measured
inside each task: ``lightstage_pipeline.tasks.memory_records``), the step that peaked, and
the disk the work and the asset took.

The capture is the paper's by default (2 cameras x 720 x 480 pixels x 2048 lights, 64 x 32
grid), made once and cached under the benchmark's folder (``out/bench/pipeline/``). Smaller
sizes for a small machine (the figures are labelled with the size)::

    LIGHTSTAGE_BENCH_PIPELINE_SIZE=160x120 LIGHTSTAGE_BENCH_PIPELINE_GRID=32x16 \\
    LIGHTSTAGE_BENCH_PIPELINE_MEMORY=2GiB  python -m lightstage_tools.bench --only pipeline

``LIGHTSTAGE_BENCH_PIPELINE_WORKERS`` (default ``1,2``) chooses the worker counts.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from .common import capture

#: the paper's capture: 720 x 480 cameras under 2048 lights (64 x 32)
PAPER_SIZE, PAPER_GRID = "720x480", "64x32"


def _disk_bytes(*paths: Path) -> int:
    """Bytes the files under ``paths`` take on disk (allocated blocks: a sparse scratch file
    counts what was written into it)."""
    total = 0
    for root in paths:
        for p in (root.rglob("*") if root.exists() else ()):
            try:
                if p.is_file():
                    total += p.stat().st_blocks * 512
            except OSError:             # removed while we looked
                pass
    return total


class DiskPeak:
    """The largest :func:`_disk_bytes` of ``paths`` while the ``with`` block runs, sampled
    every ``interval`` seconds by a thread."""

    def __init__(self, *paths: Path, interval: float = 5.0):
        self.paths, self.interval, self.peak = paths, interval, 0

    def __enter__(self):
        import threading
        self._stop = threading.Event()

        def sample():
            while True:
                self.peak = max(self.peak, _disk_bytes(*self.paths))
                if self._stop.wait(self.interval):
                    return
        self._thread = threading.Thread(target=sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _disk_bytes(*self.paths))


def run(work: Path, report):
    from distributed import LocalCluster
    from lightstage.plan import PlanOptions
    from lightstage_pipeline import PipelineOptions, run_pipeline
    from lightstage_pipeline.tasks import memory_records
    size = os.environ.get("LIGHTSTAGE_BENCH_PIPELINE_SIZE", PAPER_SIZE)
    grid = os.environ.get("LIGHTSTAGE_BENCH_PIPELINE_GRID", PAPER_GRID)
    limit = os.environ.get("LIGHTSTAGE_BENCH_PIPELINE_MEMORY", "2GiB")
    counts = [int(n) for n in os.environ.get("LIGHTSTAGE_BENCH_PIPELINE_WORKERS",
                                             "1,2").split(",")]
    (w, h), (gt, gp) = ([int(v) for v in s.split("x")] for s in (size, grid))
    n = gt * gp
    label = f"{size} x {n} lights"
    cap = capture(work, f"cap-{size}-{grid}", "--size", size, "--grid", grid)
    field_bytes = 2 * w * h * n * 3 * 4
    report.add(f"capture: 2 cameras x {label}; field (float32)", field_bytes / 2 ** 20, "MiB")
    seconds = {}
    for workers in counts:
        out = work / f"asset{workers}" / "face.usd"
        shutil.rmtree(out.parent, ignore_errors=True)
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          host="127.0.0.1", dashboard_address=None,
                          memory_limit=limit) as cluster:
            t0 = time.perf_counter()
            with DiskPeak(out.parent) as disk_peak:
                result = run_pipeline(cap, out, PipelineOptions(
                    plan=PlanOptions(workers=workers), scheduler=cluster.scheduler_address,
                    keep_work=True))
            seconds[workers] = time.perf_counter() - t0
        records = memory_records(result.work)
        disk = _disk_bytes(result.work, out.with_suffix(".data"))
        peaks: dict = {}
        for r in records:
            if r["peak_kib"] and r["peak_kib"] > peaks.get(r["pid"], {"peak_kib": 0})["peak_kib"]:
                peaks[r["pid"]] = r
        worst = max(peaks.values(), key=lambda r: r["peak_kib"])
        report.add(f"pipeline at {label}, {workers} worker(s) ({limit} each): capture to asset",
                   seconds[workers], "s")
        report.add("  frames ingested per second", 2 * n / seconds[workers], "frames/s")
        report.add("  peak memory per worker (max over workers)", worst["peak_kib"] / 1024,
                   "MiB", f"in {worst['step']}; limit {limit}; field "
                   f"{field_bytes / 2 ** 20:.0f} MiB")
        increase = max(records, key=lambda r: r["peak_kib"] - r["rest_kib"])
        report.add("  largest rise of one task over its worker's resting size",
                   (increase["peak_kib"] - increase["rest_kib"]) / 1024, "MiB",
                   f"{increase['step']} {increase['camera'] or ''}")
        report.add("  disk: work (field, scratch, pieces) and asset", disk / 2 ** 30, "GiB",
                   f"at the end; at peak {disk_peak.peak / 2 ** 30:.1f} GiB (sampled every "
                   f"{disk_peak.interval:g} s; aim 20 GB)")
        steps: dict = {}
        for r in records:
            steps[r["step"]] = steps.get(r["step"], 0.0) + r["seconds"]
        report.add("  task seconds per step", ", ".join(f"{k} {v:.0f}" for k, v in
                                                       steps.items()), "s")
        shutil.rmtree(result.work, ignore_errors=True)          # one run's disk at a time
    if 1 in seconds and 2 in seconds:
        report.add(f"throughput 2 workers / 1 worker at {label}", seconds[1] / seconds[2], "x",
                   "target >= 1.8 at the paper's size")
