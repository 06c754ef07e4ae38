"""Skin reflectance analysis (sections 4.2-4.4): functions analysed per second on one core, for
1024 head functions over the paper's 2048-light grid and over a 300-light scattered dome, with
the compiled (numba) kernels and with the numpy reference implementation; and the ``analyze``
command on a small simulated field (simulate -> ingest -> analyze, two worker processes).

The functions are rendered by the simulator in memory (the default head, the ``left`` camera).
BLAS (the coarse direct search's matrix products) and numba are held to one thread, so the
rates are per core; times are the best of three calls after a warm-up call (compilation).
"""

from __future__ import annotations

import shutil
import time

import numpy as np

from .common import capture, run_measured

P = 1024


def functions(basis, P=P):
    """``P`` head reflectance functions over ``basis`` and their view directions."""
    from lightstage.simulate import render
    from lightstage.simulate.scene import HEAD, Scene, SceneDescription
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
    scene = Scene(SceneDescription())
    cam = make_camera(CameraPlacement("left", -30.0), SimulationOptions(out=None, size=(160, 108)))
    sample = render.sample_camera(scene, cam)
    head = np.flatnonzero(sample.part == HEAD)
    sample = sample.subset(head[np.linspace(0, len(head) - 1, P).astype(int)])
    R = np.zeros((P, len(basis), 3), np.float32)
    for b in range(0, len(basis), 128):
        d, s = render.shade(scene, sample, basis.directions[b:b + 128])
        R[:, b:b + 128] = d + s
    return R, sample.views


def rate(R, basis, views, backend: str, repeat: int = 3) -> tuple[float, float]:
    """Functions per second of wall-clock time and per CPU-second of this process (best of
    ``repeat`` after a warm-up on a few functions). On a machine shared with other jobs the
    CPU-time figure is the one that measures the code."""
    from lightstage.analysis import AnalysisOptions, analyze_functions
    opts = AnalysisOptions(backend=backend)
    analyze_functions(R[:16], basis, views[:16], options=opts)
    wall = cpu = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        analyze_functions(R, basis, views, options=opts)
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return len(R) / wall, len(R) / cpu


def run(work, report):
    from threadpoolctl import threadpool_limits
    import numba
    from lightstage.core import sphere
    from lightstage.core.basis import LightBasis
    grid = LightBasis.from_grid(64, 32)
    dome = LightBasis.scattered(sphere.fibonacci_directions(300, 0.0, np.radians(150)))
    numba.set_num_threads(1)
    with threadpool_limits(1):
        for basis, lights in ((grid, "2048 lights"), (dome, "300 scattered lights")):
            R, views = functions(basis)
            fast = rate(R, basis, views, "numba")
            report.add(f"analyze {P} functions x {lights} (numba)", fast[0], "fn/s")
            report.add("  per CPU-second", fast[1], "fn/s")
            slow = rate(R[:256], basis, views[:256], "numpy", repeat=1)
            report.add("  the same with the numpy reference", slow[0], "fn/s")
            report.add("  per CPU-second", slow[1], "fn/s")
            report.add("  numba / numpy (CPU time)", fast[1] / slow[1], "x")
    # the command end to end (two worker processes; includes their start-up)
    cap = capture(work, "cap_32x16", "--grid", "32x16", "--size", "160x108", "--cameras",
                  "left:-30")
    field = work / "field"
    shutil.rmtree(field, ignore_errors=True)
    run_measured(["ingest", cap, "--out", field])
    seconds, peak = run_measured(["analyze", field, "--maps", work / "maps"])
    from lightstage.field.store import ReflectanceField
    pixels = int(ReflectanceField.open(field).mask("left").sum())
    report.add(f"lightstage analyze: {pixels} pixels x 512 lights, 2 workers", seconds, "s")
    report.add("  functions per second (with start-up)", pixels / seconds, "fn/s")
    report.add("  peak memory (main process)", peak, "MiB")
