"""The pipeline's task: one piece of one step of the plan, as a Dask task.

:func:`task` unwraps the results of the tasks it was given (its inputs, and those it only waits
for) and runs the piece with :func:`lightstage.plan.steps.run_piece`, exactly as the in-process
executor does: single-threaded (BLAS and numba on one thread, so its bytes are the same on any
worker and with any number of workers), idempotent (it writes the same bytes however often it
runs, so a task rerun after a worker died is harmless), and resumable (its result is kept in
the work store, so a rerun after a crash skips it).

Each task also records when it ran (``start``, ``end``: wall-clock seconds) and its worker's
memory: the resident size before it ran (``VmRSS`` read
just after the reset) and the peak while it ran (Linux's ``VmHWM``, reset at the task's start
through ``/proc/self/clear_refs``), in ``WORK/memory/<step>/<camera>/<piece>.json``; the memory
test and the benchmark read them (:func:`memory_records`). The kernel resets ``VmHWM`` to the
size at the reset and raises it only lazily (when it is read, and when pages are unmapped), so
the resting size read a moment later (a few pages more: the read itself, the worker's other
threads) can be above it, and a task during which the process shrank (the worker releasing an
earlier task's data) would read a peak below its resting size; the resting size was itself
resident while the task ran, so the recorded peak is the larger of the two (the rise over the
resting size, the figure the memory test bounds, is then never negative and never inflated).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from lightstage.core.writer import replace_piece
from lightstage.plan.steps import run_piece


def results(done):
    """The results inside ``(result, ran)`` pairs, as nested as they came (a list of them, or
    a dict camera -> list)."""
    if isinstance(done, dict):
        return {k: results(v) for k, v in done.items()}
    if isinstance(done, list):
        return [r for r, _ in done]
    return done


def task(step, context, camera, index, piece, inputs, *after):
    """One piece of ``step`` (see the module docstring); ``after``: tasks to wait for."""
    rest = _reset_peak()
    t0, start = time.perf_counter(), time.time()
    out = run_piece(step, context, camera, index, piece, results(inputs))
    record = {"step": step.name, "camera": camera, "index": index, "pid": os.getpid(),
              "ran": bool(out[1]), "seconds": time.perf_counter() - t0,
              "start": start, "end": time.time(),
              "rest_kib": rest, "peak_kib": _peak_since(rest)}
    path = Path(context.work) / "memory" / step.name / (camera or "_") / f"{index}.json"
    with replace_piece(path) as tmp:
        Path(tmp).write_text(json.dumps(record))
    return out


def _status_kib(key: str) -> int | None:
    """A ``/proc/self/status`` figure in KiB (None where there is none: not Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _peak_since(rest: int | None) -> int | None:
    """The peak resident size in KiB since :func:`_reset_peak` returned ``rest``: ``VmHWM``,
    or ``rest`` where the kernel's lazily kept mark is below it (see the module doc)."""
    peak = _status_kib("VmHWM")
    if peak is None or rest is None:
        return peak
    return max(peak, rest)


def _reset_peak() -> int | None:
    """Reset this process's peak resident size to its current size (``clear_refs`` 5);
    returns that size in KiB."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return None
    return _status_kib("VmRSS")


def memory_records(work) -> list[dict]:
    """Every task's memory record of the pipeline run in ``work`` (see the module doc)."""
    return [json.loads(p.read_text()) for p in sorted(Path(work, "memory").glob("*/*/*.json"))]
