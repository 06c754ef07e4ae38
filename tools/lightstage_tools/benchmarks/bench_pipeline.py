"""The distributed pipeline: capture to published asset at 1 and 2 workers (throughput), and
the peak memory per worker for a capture whose field is larger than that peak."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from .common import capture


def _peak_mib():
    from lightstage_tools.benchmarks.common import peak_rss_mib
    return peak_rss_mib()


def run(work: Path, report):
    from distributed import Client, LocalCluster
    from lightstage_pipeline import PipelineOptions, run_pipeline
    cap = capture(work, "cap", "--size", "240x160", "--grid", "64x32")
    field_bytes = 2 * 240 * 160 * 2048 * 3 * 4
    report.add("capture: 2 cameras x 2048 lights at 240x160; field size", field_bytes / 2 ** 20, "MiB")
    for n in (1, 2):
        out = work / f"asset{n}" / f"asset{n}.usd"
        shutil.rmtree(out.parent, ignore_errors=True)
        shutil.rmtree(work / f"asset{n}.work", ignore_errors=True)
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, memory_limit="4GiB") as cluster:
            t0 = time.perf_counter()
            run_pipeline(cap, out, PipelineOptions(scheduler=cluster.scheduler_address))
            seconds = time.perf_counter() - t0
            with Client(cluster) as client:
                peaks = client.run(_peak_mib)
        report.add(f"pipeline, {n} worker(s): capture to asset", seconds, "s")
        report.add("  frames ingested per second", 2 * 2048 / seconds, "frames/s")
        report.add("  peak memory per worker (max over workers)", max(peaks.values()), "MiB",
                   f"field {field_bytes / 2 ** 20:.0f} MiB")
