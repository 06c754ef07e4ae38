"""Capture to published asset on Dask: ``lightstage pipeline``.

The graph, per camera: decode batches of lights (pass 1 of ingest) -> find the unusable lights
-> assemble pixel tiles (pass 2) -> analyse pixel tiles; then, per camera and group of texel
tiles, bake and compress; then assemble the layers and publish. Every
task is a thin wrapper of the library's own step (:mod:`.tasks`), so there is no second
implementation. Work lives in the work directory (default ``ASSET.work/`` beside the output,
never inside the asset)::

    WORK/pipeline.json     what the work is for (the capture's manifest checksum, settings)
    WORK/field/            the reflectance field, written in place, tile by tile
    WORK/scratch/          light-major frames between the two ingest passes
    WORK/thumbs/           frame thumbnails (for flare and bar detection)
    WORK/bake/             compressed pieces of each camera's layer
    WORK/done/             completion markers of light batches and bake pieces

Completed tiles are marked in the field (``<camera>/done/<step>/``), so a rerun after a crash
does only what is missing; a worker that dies has its tasks rerun by Dask; tasks write the
same bytes wherever and however often they run, so the published asset is identical bit for
bit whatever the worker count and whatever failed on the way. ``SOURCE_DATE_EPOCH`` (default
0) fixes the timestamps inside the asset's files for the same reason.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path

from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger

from . import tasks

log = get_logger("pipeline")


@dataclass
class PipelineOptions:
    work: Path | None = None            # default: ASSET.work/ beside the output
    scheduler: str | None = None        # address of a dask.distributed scheduler
    workers: int | None = None          # embedded cluster: worker processes (0: in process)
    memory_limit: str | None = None     # per worker, e.g. "2GiB"
    tile: int = 32                      # pixel tile of the field
    batch: int = 64                     # lights decoded per task
    tiles_per_task: int = 4             # pixel tiles per assemble / analyse task
    texel_tiles_per_task: int = 4       # texel tiles (64 x 64) per bake task
    detect_artifacts: bool = True
    publish: dict = dc_field(default_factory=dict)   # lightstage.asset.publish.PublishOptions
    keep_work: bool = False


@dataclass
class PipelineReport:
    asset: Path
    work: Path
    counts: dict                        # step -> {"done": n, "skipped": n}
    seconds: float
    dashboard: str | None = None


def work_dir_for(out: Path) -> Path:
    """The default work directory: ``ASSET.work/`` beside the root layer ``ASSET.usd``."""
    return Path(out).with_suffix(".work")


def _identity(cap_path: Path, opts: PipelineOptions) -> dict:
    manifest = Path(cap_path) / "capture.json"
    digest = hashlib.sha256(manifest.read_bytes()).hexdigest()
    return {"capture": str(Path(cap_path).resolve()), "manifest_sha256": digest,
            "tile": opts.tile, "batch": opts.batch, "detect": opts.detect_artifacts}


def connect(opts: PipelineOptions):
    """A dask.distributed client: to ``opts.scheduler``, or an embedded LocalCluster sized to
    the machine (one single-threaded worker process per core unless ``opts.workers``)."""
    from distributed import Client, LocalCluster
    if opts.scheduler:
        client = Client(opts.scheduler)
        log.info("connected to scheduler %s (%d workers)", opts.scheduler,
                 len(client.scheduler_info()["workers"]))
        return client, None
    n = opts.workers if opts.workers is not None else max(1, os.cpu_count() or 1)
    kwargs = {"n_workers": n, "threads_per_worker": 1, "processes": True,
              "dashboard_address": "127.0.0.1:0", "host": "127.0.0.1"}
    if opts.memory_limit:
        kwargs["memory_limit"] = opts.memory_limit
    cluster = LocalCluster(**kwargs)
    client = Client(cluster)
    return client, cluster


def run_pipeline(capture_path, out, opts: PipelineOptions | None = None) -> PipelineReport:
    """Capture at ``capture_path`` to the published asset ``out`` (see the module doc)."""
    from lightstage.capture import manifest as capmod
    from lightstage.field.store import ReflectanceField
    from lightstage.field.ingest import LightMajorScratch, plan_camera, provenance
    opts = opts or PipelineOptions()
    t0 = time.perf_counter()
    os.environ.setdefault("SOURCE_DATE_EPOCH", "0")
    cap = capmod.load(capture_path)
    cap.check_frames_exist()
    work = Path(opts.work or work_dir_for(out))
    ident = _identity(cap.root, opts)
    stamp = work / "pipeline.json"
    if stamp.is_file():
        previous = json.loads(stamp.read_text())
        if previous != ident:
            raise LightstageError(work, "holds work for another capture or other settings; "
                                  "remove it or choose another --work")
        log.info("resuming in %s", work)
    else:
        if work.exists() and any(work.iterdir()):
            raise LightstageError(work, "exists and is not a lightstage pipeline work directory")
        work.mkdir(parents=True, exist_ok=True)
        stamp.write_text(json.dumps(ident, indent=1))
    field_path = work / "field"
    prov = provenance(cap)
    prov.pop("created", None)        # the asset must not depend on when the work ran
    field = ReflectanceField.create(field_path, cap.basis, tile=opts.tile,
                                    light_color=cap.color.tolist(), provenance=prov,
                                    in_place=True)
    plans = []
    for spec in cap.cameras:
        plan = plan_camera(cap, spec, field, work / "scratch")
        if not Path(plan.scratch).is_file():
            LightMajorScratch.create(Path(plan.scratch), plan.n_lights, plan.n_ty, plan.n_tx,
                                     plan.tile)
        plans.append(plan)
    if cap.geometry is not None and field.geometry_path is None:
        field.set_geometry(cap.geometry)

    client, cluster = connect(opts) if opts.workers != 0 else (None, None)
    dashboard = None
    if client is not None:
        dashboard = client.dashboard_link
        log.info("dask dashboard: %s", dashboard)
        print(f"dask dashboard: {dashboard}", flush=True)
    try:
        counts = _run_graph(client, work, field_path, plans, cap, opts)
        # the field is complete once every camera's tiles are assembled and analysed
        tasks.work_field(field_path).commit()
        asset = _publish(client, work, field_path, out, opts, counts)
        counts["publish"] = {"done": 1, "skipped": 0}
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    if not opts.keep_work:
        shutil.rmtree(work / "scratch", ignore_errors=True)
    seconds = time.perf_counter() - t0
    log.info("pipeline done in %.1f s: %s", seconds,
             ", ".join(f"{k} {v['done']} done, {v['skipped']} skipped" for k, v in counts.items()))
    return PipelineReport(Path(asset), work, counts, seconds, dashboard)


def _run_graph(client, work, field_path, plans, cap, opts) -> dict:
    """Submit the ingest and analysis tasks (or run them in this process) and count them."""
    from lightstage.field.store import tile_grid
    counts = {}

    def add(report):
        c = counts.setdefault(report["step"], {"done": 0, "skipped": 0})
        c["done"] += report["done"]
        c["skipped"] += report["skipped"]

    futures = []
    for plan in plans:
        lights = list(range(plan.n_lights))
        batches = [lights[i:i + opts.batch] for i in range(0, len(lights), opts.batch)]
        tiles = tile_grid(plan.height, plan.width, plan.tile)
        groups = [tiles[i:i + opts.tiles_per_task] for i in range(0, len(tiles), opts.tiles_per_task)]
        if client is None:
            for b, batch in enumerate(batches):
                add(tasks.decode_batch(str(work), plan, batch, b))
            unusable = tasks.find_unusable(str(work), str(field_path), plan, len(batches),
                                           opts.detect_artifacts)
            for g in groups:
                add(tasks.assemble(str(field_path), plan, g, unusable))
            tasks.prepare_analysis(tasks.work_field(field_path), plan.camera)
            for g in groups:
                add(tasks.analyze(str(field_path), plan.camera, g))
            continue
        decoded = [client.submit(tasks.decode_batch, str(work), plan, batch, b,
                                 key=f"decode-{plan.camera}-{b}", pure=False)
                   for b, batch in enumerate(batches)]
        unusable = client.submit(tasks.find_unusable, str(work), str(field_path), plan,
                                 len(batches), opts.detect_artifacts, *decoded,
                                 key=f"unusable-{plan.camera}", pure=False)
        assembled = [client.submit(tasks.assemble, str(field_path), plan, g, unusable,
                                   key=f"assemble-{plan.camera}-{i}", pure=False)
                     for i, g in enumerate(groups)]
        prepared = client.submit(_prepare, str(field_path), plan.camera, *assembled,
                                 key=f"prepare-{plan.camera}", pure=False)
        analysed = [client.submit(tasks.analyze, str(field_path), plan.camera, g, prepared,
                                  key=f"analyze-{plan.camera}-{i}", pure=False)
                    for i, g in enumerate(groups)]
        futures += decoded + assembled + analysed
    if client is not None:
        from distributed import progress, wait
        if os.environ.get("LIGHTSTAGE_PROGRESS", "1") not in ("0", ""):
            progress(futures)
        wait(futures)
        for f in futures:
            add(f.result())
    return counts


def _prepare(field_path, camera, *_after):
    tasks.prepare_analysis(tasks.work_field(field_path), camera)
    return True


def _publish(client, work, field_path, out, opts, counts) -> str:
    """Bake and compress texel tiles per camera (tasks), then assemble and publish."""
    field, baker = tasks.baker_for(str(field_path), opts.publish)
    keys = [(t.ty, t.tx) for t in baker.tiles()]
    groups = [keys[i:i + opts.texel_tiles_per_task]
              for i in range(0, len(keys), opts.texel_tiles_per_task)]
    parts = {cam: len(groups) for cam in field.cameras}
    jobs = [(str(work), str(field_path), cam, g, i, opts.publish)
            for cam in field.cameras for i, g in enumerate(groups)]
    c = counts.setdefault("bake", {"done": 0, "skipped": 0})
    if client is None:
        reports = [tasks.bake(*job) for job in jobs]
        root = tasks.publish(str(work), str(field_path), str(out), opts.publish, parts)
    else:
        from distributed import progress, wait
        baked = [client.submit(tasks.bake, *job, key=f"bake-{job[2]}-{job[4]}", pure=False)
                 for job in jobs]
        published = client.submit(tasks.publish, str(work), str(field_path), str(out),
                                  opts.publish, parts, *baked, key="publish", pure=False)
        if os.environ.get("LIGHTSTAGE_PROGRESS", "1") not in ("0", ""):
            progress(baked + [published])
        wait(baked + [published])
        reports = [b.result() for b in baked]
        root = published.result()
    for r in reports:
        c["done"] += r["done"]
        c["skipped"] += r["skipped"]
    return root
