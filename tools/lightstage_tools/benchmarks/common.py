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


def run_measured(argv: list[str]) -> tuple[float, float]:
    """Run ``python -m lightstage_tools.cli ARGV`` in a child process; returns
    ``(seconds, peak resident memory in MiB)`` of that process (wait4's ru_maxrss)."""
    import os
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "lightstage_tools.cli", *map(str, argv)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    stderr = proc.stderr.read().decode()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f"lightstage {' '.join(map(str, argv))} failed:\n{stderr}")
    return seconds, usage.ru_maxrss / 1024.0


def capture(work: Path, name: str, *args) -> Path:
    """A simulated capture under ``work`` (made once, reused by later runs)."""
    out = work / name
    stamp = out / ".bench-args.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == list(map(str, args)):
        return out
    run_measured(["simulate", out, *args])
    stamp.write_text(json.dumps(list(map(str, args))))
    return out
