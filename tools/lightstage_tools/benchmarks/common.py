"""Helpers shared by the benchmarks: timing, peak memory of a child process, test data."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path


def timed(fn, *args, repeat: int = 1, **kwargs):
    """``(best seconds, result)`` of ``fn(*args, **kwargs)`` over ``repeat`` runs."""
    best, result = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        best = min(best, time.perf_counter() - t0)
    return best, result


def peak_rss_mib() -> float:
    """This process's peak resident memory (MiB): ``VmHWM``, which starts afresh with the
    process image (``ru_maxrss`` would carry the parent's peak over fork and exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def first_touch_seconds_per_gib(mib: int = 256) -> float:
    """Seconds a GiB of fresh memory costs a new process to touch (``np.ones`` of ``mib``
    MiB in a child process, scaled): what every figure of a process that grows pays on this
    machine. About 0.1 to 0.3 on a workstation; a VM whose host takes back freed memory
    charges far more (3.5 here after 20 idle seconds), and varies with what ran before."""
    code = ("import time, numpy as np; t = time.perf_counter(); "
            f"a = np.ones({mib} << 18, np.float32); print(time.perf_counter() - t)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(r.stdout.strip()) * 1024.0 / mib


def run_measured(argv: list[str]) -> tuple[float, float]:
    """Run ``lightstage ARGV`` in a child process; returns ``(seconds, peak resident memory
    in MiB)`` of that process (its own VmHWM, reported as it exits)."""
    import os
    import tempfile
    fd, report = tempfile.mkstemp(suffix=".peak")
    os.close(fd)
    code = ("import atexit, sys, runpy; from lightstage_tools.benchmarks.common import "
            "peak_rss_mib; path = sys.argv.pop(1); "
            "atexit.register(lambda: open(path, 'w').write(str(peak_rss_mib()))); "
            "sys.argv[0] = 'lightstage'; runpy.run_module('lightstage_tools.cli', "
            "run_name='__main__')")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, report, *map(str, argv)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seconds = time.perf_counter() - t0
    try:
        peak = float(Path(report).read_text() or "nan")
    finally:
        os.unlink(report)
    if proc.returncode:
        raise RuntimeError(f"lightstage {' '.join(map(str, argv))} failed:\n{proc.stderr}")
    return seconds, peak


def capture(work: Path, name: str, *args) -> Path:
    """A simulated capture under ``work`` (made once, reused by later runs)."""
    out = work / name
    stamp = out / ".bench-args.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == list(map(str, args)):
        return out
    run_measured(["simulate", out, *args])
    stamp.write_text(json.dumps(list(map(str, args))))
    return out
