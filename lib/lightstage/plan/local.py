"""The in-process executor: ``lightstage ingest``, ``analyze`` and ``publish``, each running
its stage's slice of :data:`lightstage.plan.steps.PLAN` in this process.

Steps run in plan order (camera by camera in ingest: :func:`lightstage.plan.steps.schedule`);
a step's pieces run one after another, except those of a step marked
``spread`` (the analysis' pixel tiles), which go to ``options.workers`` spawned worker
processes (spawned, not forked: the parent holds zarr's and OpenImageIO's threads; a script
calling these with ``workers > 1`` needs the ``if __name__ == "__main__":`` guard). Every piece
runs through :func:`lightstage.plan.steps.run_piece`, as on Dask, so both executors write the
same bytes.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from lightstage.asset import publish as publishing
from lightstage.asset.layout import check_asset_output
from lightstage.capture import manifest as capmod
from lightstage.core import writer
from lightstage.core.log import get_logger, progress
from lightstage.core.provenance import source_date
from lightstage.field import ingest as ingesting
from lightstage.field.store import ReflectanceField
from lightstage.plan.options import ANALYZE, INGEST, PUBLISH, PlanOptions
from lightstage.plan.steps import (
    PLAN, Context, cameras, piece_size, run_piece, schedule, stage_steps, step_inputs,
)

log = get_logger(__name__)

#: How the asset's provenance names this executor.
EXECUTOR = "in-process"


def run_local(steps, context: Context) -> tuple[dict, dict]:
    """Run ``steps`` (one stage's, in order) in this process.

    Returns ``(counts, results)``: per step ``{"done": items, "skipped": items}`` and per step
    and camera (None for a ``once`` step) the list of its pieces' results."""
    counts: dict = {}
    results: dict = {}
    pool = None
    try:
        for step, camera, _ in schedule(steps, context):   # in order: nothing to wait for
            t0 = time.perf_counter()
            c = counts.setdefault(step.name, {"done": 0, "skipped": 0})
            bar = progress(desc=step.name if camera is None else f"{step.name} {camera}",
                           unit="piece")
            inputs = step_inputs(step, camera, results)
            pieces = step.pieces_of(context, camera)
            jobs = [(step, context, camera, i, p, inputs) for i, p in enumerate(pieces)]
            workers = context.options.workers
            if step.spread and workers > 1 and len(pieces) >= 2 * workers:
                if pool is None:
                    pool = ProcessPoolExecutor(
                        max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
                running = pool.map(_run, jobs)
            else:
                running = map(_run, jobs)
            done = []
            for result in running:
                done.append(result)
                bar.update(1)
            results.setdefault(step.name, {})[camera] = [r for r, _ in done]
            for (_, _, _, _, p, _), (_, ran) in zip(jobs, done):
                c["done" if ran else "skipped"] += piece_size(p)
            bar.close()
            log.debug("step %s %s: %s in %.2f s", step.name, camera or "", c,
                      time.perf_counter() - t0)
    finally:
        if pool is not None:
            pool.shutdown()
    return counts, results


def _run(job):
    return run_piece(*job)


def ingest(capture_path, out_path, options: PlanOptions | None = None, plan=PLAN) -> Path:
    """Turn the capture at ``capture_path`` into a reflectance field at ``out_path`` (the
    ingest stage of ``plan``, by default the plan). The field is written aside and moved into
    place at the end: a
    failure leaves nothing at ``out_path``."""
    options = (options or PlanOptions()).check()
    t0 = time.perf_counter()
    cap = capmod.load(capture_path)
    log.info("read %s: %d camera(s), %d lights (%s), %d exposure pass(es)", cap.manifest_path,
             len(cap.cameras), cap.n_lights,
             "grid %dx%d" % cap.basis.grid if cap.basis.grid else "scattered",
             len(cap.exposures))
    cap.check_frames_exist()
    created = source_date()
    prov = ingesting.provenance(cap, out_path, created)
    field = ReflectanceField.create(out_path, cap.basis, tile=options.tile, inputs=[cap.root],
                                    light_color=cap.color.tolist(),
                                    provenance={**prov, "executor": EXECUTOR})
    try:
        work = field.path / ".work"
        context = Context(capture=str(cap.root), field=str(field.path), work=str(work),
                          options=options, executor=EXECUTOR,
                          epoch=os.environ.get("SOURCE_DATE_EPOCH"))
        run_local(stage_steps(plan, INGEST), context)
        shutil.rmtree(work)                         # the scratch frames, inside our temporary
        final = field.commit()
    except BaseException:
        field.discard()
        raise
    log.info("wrote field %s in %.1f s", final, time.perf_counter() - t0)
    return final


def analyze_field(field_path, options: PlanOptions | None = None, plan=PLAN) -> dict[str, dict]:
    """Analyse every camera (or ``options.cameras``) of the field at ``field_path`` and write
    its maps (the analysis stage of ``plan``). Returns each camera's ``analysis`` attributes."""
    options = (options or PlanOptions()).check()
    field = ReflectanceField.open(field_path, mode="r+")
    for name in options.cameras or []:
        field.camera(name)                      # unknown names fail before any work
    context = Context(capture=None, field=str(field.path), work=str(field.path / ".work"),
                      options=options, executor=EXECUTOR,
                      epoch=os.environ.get("SOURCE_DATE_EPOCH"))
    run_local(stage_steps(plan, ANALYZE), context)
    done = ReflectanceField.open(field_path, mode="r+")
    for c in cameras(context, ANALYZE):
        done.record_integrity(c, arrays=["maps"])     # the new maps' sizes and checksums
    field = ReflectanceField.open(field_path)
    return {c: field.camera_attrs(c).get("analysis", {}) for c in cameras(context, ANALYZE)}


def publish_field(field_path, out, options: PlanOptions | None = None, plan=PLAN) -> Path:
    """Bake, compress and publish the field at ``field_path`` as the asset ``out`` (the
    publish stage of ``plan``); returns the root layer."""
    options = (options or PlanOptions()).check()
    check_asset_output(out, [field_path])           # refused before any work, not after it
    t0 = time.perf_counter()
    field = ReflectanceField.open(field_path)
    log.info("read field %s: %d camera(s), %d lights", field.path, len(field.cameras),
             len(field.basis))
    publishing.check_field(field, options.compression, options.k)
    # the bake's pieces: a temporary folder beside the output (locked while we run; a later
    # writer there removes it if we die), always removed
    pieces = writer.folder_output(Path(out).with_name(f"{Path(out).stem}.pieces"),
                                  inputs=[field.path], kind="lightstage-pieces",
                                  format_version=1)
    try:
        context = Context(capture=None, field=str(field.path), work=str(pieces.path),
                          options=options, executor=EXECUTOR,
                          epoch=os.environ.get("SOURCE_DATE_EPOCH"), out=str(out))
        _, results = run_local(stage_steps(plan, PUBLISH), context)
    finally:
        pieces.discard()
    (root,) = results["publish"][None]
    log.info("wrote %s in %.1f s", root, time.perf_counter() - t0)
    return Path(root)
