"""The distributed pipeline (the plan's Dask executor) on a real dask.distributed cluster on
loopback: identical results whatever the workers, a worker killed mid-run, a whole run
interrupted and resumed. (That its asset equals the in-process commands': tests/plan/test_plan.py.)"""

from __future__ import annotations

import filecmp
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from lightstage.capture import manifest as capmod
from lightstage.simulate.stage import SimulationOptions, simulate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return simulate(SimulationOptions(out=tmp_path_factory.mktemp("pipe") / "cap", grid=(32, 16),
                                      size=(96, 64), seed=3))


#: the reference's plan options: a texture of 3 x 3 texel tiles, a task per tile
PLAN = dict(tile=16, batch=64, tiles_per_task=1, texel_tiles_per_task=1, resolution=150)


def options(workers=None, **kw):
    from lightstage.plan import PlanOptions
    from lightstage_pipeline import PipelineOptions
    plan = dict(PLAN)
    if workers is not None:
        plan["workers"] = workers
    return PipelineOptions(plan=PlanOptions(**plan), **kw)


def done_pieces(work: Path, step: str) -> list[Path]:
    """The pieces of ``step`` whose results the work store holds (not a temporary)."""
    return [p for p in (work / "done" / step).glob("*/*.pkl") if not p.name.startswith(".")]


def same_tree(a: Path, b: Path) -> list[str]:
    """Files that differ (or exist on one side only) between two assets (root layers ``a``,
    ``b``: the layers and their data folders)."""
    diff = [a.name] if not filecmp.cmp(a, b, shallow=False) else []
    a, b = a.with_suffix(".data"), b.with_suffix(".data")
    cmp = filecmp.dircmp(a, b)

    def walk(c, prefix=""):
        diff.extend(prefix + n for n in c.left_only + c.right_only + c.funny_files)
        _, mismatch, errors = filecmp.cmpfiles(c.left, c.right, c.common_files, shallow=False)
        diff.extend(prefix + n for n in mismatch + errors)
        for name, sub in c.subdirs.items():
            walk(sub, prefix + name + "/")
    walk(cmp)
    return diff


@pytest.fixture(scope="module")
def reference(capture, tmp_path_factory):
    """The single-process path (the same tasks, run in this process)."""
    from lightstage_pipeline import run_pipeline
    out = tmp_path_factory.mktemp("ref") / "face.usd"
    report = run_pipeline(capture, out, options(workers=0))
    return report


def test_two_workers_identical_to_single_process(capture, reference, tmp_path):
    from distributed import LocalCluster
    from lightstage_pipeline import run_pipeline
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        report = run_pipeline(capture, tmp_path / "face.usd",
                              options(scheduler=cluster.scheduler_address))
    assert report.counts["assemble"]["done"] > 0
    assert same_tree(reference.asset, report.asset) == []


def test_killed_worker_still_gives_the_identical_asset(capture, reference, tmp_path):
    from distributed import Client, LocalCluster
    from lightstage_pipeline import run_pipeline
    killed = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        client = Client(cluster)
        work = tmp_path / "face.work"

        def kill_one():
            # wait until the run is under way (some pixel tiles assembled), then kill a worker
            deadline = time.time() + 120
            while time.time() < deadline:
                if len(done_pieces(work, "assemble")) >= 3:
                    pids = client.run(os.getpid)
                    pid = sorted(pids.values())[0]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
                time.sleep(0.02)

        t = threading.Thread(target=kill_one)
        t.start()
        report = run_pipeline(capture, tmp_path / "face.usd",
                              options(scheduler=cluster.scheduler_address, work=work))
        t.join()
        client.close()
    assert killed, "the run finished before a worker could be killed"
    assert same_tree(reference.asset, report.asset) == []


def test_interrupted_run_resumes_with_only_the_remaining_tiles(capture, reference, tmp_path):
    out, work = tmp_path / "face.usd", tmp_path / "face.work"
    code = ("import sys; from lightstage.plan import PlanOptions; "
            "from lightstage_pipeline import PipelineOptions, run_pipeline; "
            "run_pipeline(sys.argv[1], sys.argv[2], PipelineOptions(work=sys.argv[3], "
            "plan=PlanOptions(workers=0, tile=16, batch=64, tiles_per_task=1, "
            "texel_tiles_per_task=1, resolution=150)))")
    env = dict(os.environ, LIGHTSTAGE_PROGRESS="0")
    proc = subprocess.Popen([sys.executable, "-c", code, str(capture), str(out), str(work)],
                            env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if len(done_pieces(work, "assemble")) >= 5:
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.wait()
    assert proc.returncode != 0, "the run finished before it could be interrupted"
    assert not out.exists()                              # nothing published
    done_before = len(done_pieces(work, "assemble"))
    batches_before = len(done_pieces(work, "decode"))
    from lightstage.field.store import tile_grid
    total = 2 * len(tile_grid(64, 96, 16))
    from lightstage_pipeline import run_pipeline
    report = run_pipeline(capture, out, options(workers=0, work=work))
    print(f"interrupted after {done_before} of {total} tiles; the rerun assembled "
          f"{report.counts['assemble']['done']} and skipped "
          f"{report.counts['assemble']['skipped']}")
    assert report.counts["assemble"]["skipped"] == done_before
    assert report.counts["assemble"]["done"] == total - done_before
    # frames decoded before the interruption are not decoded again (batches of 64 lights)
    assert report.counts["decode"]["skipped"] == 64 * batches_before
    assert report.counts["decode"]["done"] + report.counts["decode"]["skipped"] == 2 * 512
    assert same_tree(reference.asset, report.asset) == []


def test_work_of_another_capture_is_refused(capture, reference, tmp_path):
    import json
    from lightstage.core.errors import LightstageError
    from lightstage_pipeline import run_pipeline
    work = tmp_path / "w"
    work.mkdir()
    (work / "pipeline.json").write_text(json.dumps({"capture": "elsewhere"}))
    with pytest.raises(LightstageError, match="another capture"):
        run_pipeline(capture, tmp_path / "x.usd", options(workers=0, work=work))


# --- results identical whatever the tiles per task and the workers ---------------------------

def test_one_worker_and_more_tiles_per_task_give_the_identical_asset(capture, reference,
                                                                     tmp_path):
    """A one-worker cluster, 3 pixel tiles and 3 texel tiles per task (the reference: this
    process, 1 and 1): the same asset, byte for byte."""
    from distributed import LocalCluster
    from lightstage.plan import PlanOptions
    from lightstage_pipeline import PipelineOptions, run_pipeline
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        report = run_pipeline(capture, tmp_path / "face.usd", PipelineOptions(
            plan=PlanOptions(**dict(PLAN, tiles_per_task=3, texel_tiles_per_task=3)),
            scheduler=cluster.scheduler_address))
    assert report.counts["bake"]["done"] == reference.counts["bake"]["done"] >= 4
    assert same_tree(reference.asset, report.asset) == []


# --- each task's memory is bounded by its tile, not by the camera ----------------------------

#: the memory test's capture: 2 cameras of 256 x 160 pixels under 32 x 16 lights
BIG = dict(size=(256, 160), grid=(32, 16))
#: what a task may add to its worker's resting size, in texel tiles' functions
#: (64 x 64 texels x n lights x 3 float32)
MARGIN_TILES = 7


def _load_libraries():
    """What every task's process loads once (USD, MaterialX, the asset writers): part of a
    worker's resting size, not of a task's data. (The writers import USD and MaterialX only
    when they first write, so those are named here.)"""
    import MaterialX  # noqa: F401
    from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdValidation  # noqa: F401

    import lightstage.asset.look  # noqa: F401
    import lightstage.asset.validate  # noqa: F401
    import lightstage.asset.write  # noqa: F401
    import lightstage.plan.steps  # noqa: F401
    return True


def test_each_task_peak_memory_is_bounded_by_the_tile_not_the_camera(tmp_path):
    """A two-worker cluster: every task's peak resident size (VmHWM, reset as it starts)
    stays within its worker's resting size (before the task) plus MARGIN_TILES texel tiles'
    functions, while one camera's field is larger than that margin (a task holding a camera's
    field, its whole bake or whole-size layer arrays would fail)."""
    from distributed import Client, LocalCluster
    from lightstage.plan import PlanOptions
    from lightstage_pipeline import PipelineOptions, run_pipeline
    from lightstage_pipeline.tasks import memory_records
    cap = simulate(SimulationOptions(out=tmp_path / "cap", seed=5, **BIG))
    (w, h), (gt, gp) = BIG["size"], BIG["grid"]
    n = gt * gp
    tile_bytes = 64 * 64 * n * 3 * 4
    margin = MARGIN_TILES * tile_bytes
    camera_bytes = w * h * n * 3 * 4
    assert camera_bytes > margin
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        with Client(cluster) as client:
            client.run(_load_libraries)
        report = run_pipeline(cap, tmp_path / "face.usd", PipelineOptions(
            plan=PlanOptions(tile=32, batch=32, tiles_per_task=1, texel_tiles_per_task=1,
                             preview_env=["none"]),
            scheduler=cluster.scheduler_address))
    records = memory_records(report.work)
    assert len({r["pid"] for r in records}) == 2            # both workers ran tasks
    assert {r["step"] for r in records} >= {"decode", "assemble", "analyze", "bake", "publish"}
    assert all(r["peak_kib"] >= r["rest_kib"] > 0 for r in records)
    worst = max(records, key=lambda r: r["peak_kib"] - r["rest_kib"])
    print(f"camera field {camera_bytes / 2**20:.0f} MiB, margin {margin / 2**20:.0f} MiB; "
          f"largest increase {(worst['peak_kib'] - worst['rest_kib']) / 1024:.0f} MiB "
          f"({worst['step']} {worst['camera']} {worst['index']})")
    over = [(r["step"], r["camera"], r["index"], (r["peak_kib"] - r["rest_kib"]) // 1024)
            for r in records if (r["peak_kib"] - r["rest_kib"]) * 1024 > margin]
    assert over == [], f"tasks over the margin of {margin / 2**20:.0f} MiB (MiB): {over}"
    # ingest goes one camera at a time: the second camera's frames are decoded only once the
    # first camera's scratch is released, so one camera's scratch is on disk at a time
    first, second = [s.name for s in capmod.load(cap).cameras]
    released = [r for r in records if r["step"] == "release" and r["camera"] == first]
    assert len(released) == 1
    decodes = [r for r in records if r["step"] == "decode" and r["camera"] == second]
    assert decodes and min(r["start"] for r in decodes) >= released[0]["end"]
    assert max(r["end"] for r in records if r["step"] == "assemble"
               and r["camera"] == first) <= released[0]["start"]
