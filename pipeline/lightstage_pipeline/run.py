"""Capture to published asset on Dask: ``lightstage pipeline``, the Dask executor of the plan.

The graph is built by walking :data:`lightstage.plan.steps.PLAN` stage by stage (ingest,
analyze, publish): each step's pieces (light batches, pixel-tile groups, texel-tile groups, a
camera, or once) become tasks (:func:`.tasks.task`), each depending on the tasks of the step
before it for the same camera and on the results of the step it needs; a ``once`` step waits
for everything before it. The pieces of a stage are computed when it starts, from what the
stages before wrote (the subject mask, the bake's texel tiles). The steps are those of
``lightstage ingest``, ``analyze`` and ``publish``, run by the same :func:`run_piece`, with the
same :class:`lightstage.plan.options.PlanOptions`, so there is no second implementation.

Work lives in the work directory (default ``ASSET.work/`` beside the output, never inside the
asset)::

    WORK/pipeline.json      what the work is for (the capture's manifest checksum, options)
    WORK/field/             the reflectance field, written in place, tile by tile
    WORK/scratch/           light-major frames between decode and assemble
    WORK/pieces/<camera>/<ty>_<tx>.npz      the bake's compressed texel tiles, which the
                            publish assembles into the asset's files tile by tile
    WORK/done/<step>/<camera>/<piece>.pkl   each finished piece's result
    WORK/memory/<step>/<camera>/<piece>.json  each task's resident size before it and its
                            peak (``tasks.memory_records``)

A rerun after a crash does only what is missing; a worker that dies has its tasks rerun by
Dask; tasks write the same bytes wherever and however often they run, so the published asset
is identical bit for bit whatever the worker count and whatever failed on the way, and equal
to the in-process commands' asset but for the executor its provenance records.
``SOURCE_DATE_EPOCH`` (default 0 here) fixes the dates for the same reason.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path

from distributed import Client, LocalCluster, progress, wait

from lightstage.asset.layout import check_asset_output
from lightstage.capture import manifest as capmod
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger
from lightstage.core.provenance import source_date
from lightstage.field import ingest as ingesting
from lightstage.field.store import ReflectanceField
from lightstage.plan.options import INGEST, STAGES, PlanOptions
from lightstage.plan.steps import (
    ONCE, PLAN, Context, cameras, piece_size, pieces_folder, schedule, stage_steps,
    step_inputs,
)

from . import tasks

log = get_logger("pipeline")

#: How the asset's provenance names this executor.
EXECUTOR = "dask"


@dataclass
class PipelineOptions:
    plan: PlanOptions = dc_field(default_factory=PlanOptions)   # the steps' settings
    work: Path | None = None            # default: ASSET.work/ beside the output
    scheduler: str | None = None        # address of a dask.distributed scheduler
    memory_limit: str | None = None     # per worker of the embedded cluster, e.g. "2GiB"
    keep_work: bool = False             # keep the bake pieces and records (scratch goes per camera)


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


#: options that do not change what the work holds (how many run it, and how fast)
_NOT_IDENTITY = ("workers", "threads")


def _identity(cap: capmod.Capture, options: PlanOptions) -> dict:
    digest = hashlib.sha256(cap.manifest_path.read_bytes()).hexdigest()
    settings = {k: v for k, v in dataclasses.asdict(options).items() if k not in _NOT_IDENTITY}
    return json.loads(json.dumps({"capture": str(cap.root.resolve()),
                                  "manifest_sha256": digest, "options": settings},
                                 default=str))


def connect(opts: PipelineOptions):
    """A dask.distributed client: to ``opts.scheduler``, or an embedded LocalCluster of
    ``opts.plan.workers`` single-threaded worker processes (``None``: none, run in this
    process when ``workers`` is 0)."""
    if opts.scheduler:
        client = Client(opts.scheduler)
        log.info("connected to scheduler %s (%d workers)", opts.scheduler,
                 len(client.scheduler_info()["workers"]))
        return client, None
    kwargs = {"n_workers": opts.plan.workers, "threads_per_worker": 1, "processes": True,
              "dashboard_address": "127.0.0.1:0", "host": "127.0.0.1"}
    if opts.memory_limit:
        kwargs["memory_limit"] = opts.memory_limit
    cluster = LocalCluster(**kwargs)
    return Client(cluster), cluster


def run_pipeline(capture_path, out, opts: PipelineOptions | None = None,
                 plan=PLAN) -> PipelineReport:
    """Capture at ``capture_path`` to the published asset ``out`` (see the module doc), by
    ``plan`` (default: the plan)."""
    opts = opts or PipelineOptions()
    opts.plan.check()
    check_asset_output(out, [capture_path])         # refused before any work, not after it
    t0 = time.perf_counter()
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "0")      # reproducible unless told
    cap = capmod.load(capture_path)
    cap.check_frames_exist()
    work = Path(opts.work or work_dir_for(out))
    ident = _identity(cap, opts.plan)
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
    created = source_date(epoch)
    prov = ingesting.provenance(cap, field_path, created)
    ReflectanceField.create(field_path, cap.basis, tile=opts.plan.tile,
                            light_color=cap.color.tolist(),
                            provenance={**prov, "executor": EXECUTOR}, in_place=True)
    context = Context(capture=str(cap.root), field=str(field_path), work=str(work),
                      options=opts.plan, executor=EXECUTOR, epoch=epoch, out=str(out),
                      resumable=True)
    client, cluster = connect(opts) if opts.scheduler or opts.plan.workers else (None, None)
    dashboard = None
    if client is not None:
        dashboard = client.dashboard_link
        log.info("dask dashboard: %s", dashboard)
        print(f"dask dashboard: {dashboard}", flush=True)
    counts: dict = {}
    asset = None
    try:
        for stage in STAGES:
            results = _run_stage(client, stage_steps(plan, stage), context, counts)
            if stage == INGEST:     # every camera's tiles assembled: the field is complete
                context.open_field().commit()
            asset = (results.get("publish") or {}).get(None, [asset])[0]
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    if not opts.keep_work:
        shutil.rmtree(work / "scratch", ignore_errors=True)
        shutil.rmtree(pieces_folder(context), ignore_errors=True)
        shutil.rmtree(work / "done" / "bake", ignore_errors=True)     # their records with them
    seconds = time.perf_counter() - t0
    log.info("pipeline done in %.1f s: %s", seconds,
             ", ".join(f"{k} {v['done']} done, {v['skipped']} skipped" for k, v in counts.items()))
    return PipelineReport(Path(asset), work, counts, seconds, dashboard)


def _run_stage(client, steps, context: Context, counts: dict) -> dict:
    """Submit one stage's steps (or run them in this process without a client), wait, count.
    Returns per step and camera (None: once) its pieces' results."""
    done: dict = {}                     # step -> camera -> [(result, ran)] or futures
    sizes: dict = {}                    # step -> camera -> [items per piece]
    before: dict = {}                   # camera -> the futures of its previous step
    everything: list = []
    for step, camera, follows in schedule(steps, context):
        inputs = step_inputs(step, camera, done)
        after = everything if step.unit == ONCE else before.get(camera, [])
        if follows is not None:             # one camera at a time (steps.CAMERA_MAJOR)
            after = after + before.get(follows, [])
        pieces = step.pieces_of(context, camera)
        if client is None:
            got = [tasks.task(step, context, camera, i, p, inputs)
                   for i, p in enumerate(pieces)]
        else:
            got = [client.submit(tasks.task, step, context, camera, i, p, inputs, *after,
                                 key=f"{step.name}-{camera}-{i}-{context.run_id}",
                                 pure=False)
                   for i, p in enumerate(pieces)]
        done.setdefault(step.name, {})[camera] = got
        sizes.setdefault(step.name, {})[camera] = [piece_size(p) for p in pieces]
        everything = everything + got
        if not got:
            continue
        if step.unit == ONCE:
            before = {c: got for c in cameras(context, step.stage)}
        else:
            before[camera] = got
    if client is not None:
        if os.environ.get("LIGHTSTAGE_PROGRESS", "1") not in ("0", ""):
            progress(everything)
        wait(everything)
        done = {s: {c: [f.result() for f in fs] for c, fs in per.items()}
                for s, per in done.items()}
    for name, per in done.items():
        c = counts.setdefault(name, {"done": 0, "skipped": 0})
        for camera, pairs in per.items():
            for (_, ran), size in zip(pairs, sizes[name][camera]):
                c["done" if ran else "skipped"] += size
    return tasks.results(done)
