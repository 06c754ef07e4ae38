"""The pipeline's task: one piece of one step of the plan, as a Dask task.

:func:`task` unwraps the results of the tasks it was given (its inputs, and those it only waits
for) and runs the piece with :func:`lightstage.plan.steps.run_piece`, exactly as the in-process
executor does: single-threaded (BLAS and numba on one thread, so its bytes are the same on any
worker and with any number of workers), idempotent (it writes the same bytes however often it
runs, so a task rerun after a worker died is harmless), and resumable (its result is kept in
the work store, so a rerun after a crash skips it).
"""

from __future__ import annotations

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
    return run_piece(step, context, camera, index, piece, results(inputs))

