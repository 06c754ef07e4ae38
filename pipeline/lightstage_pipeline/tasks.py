"""The pipeline's tasks: thin wrappers that run one library step on one piece of work (a batch
of lights, a pixel tile, a texel tile) and record that it is done.

Every task is idempotent (it writes the same bytes however often it runs, so a task rerun after
a worker died is harmless), skips work whose completion marker exists (so a rerun after a crash
resumes), and runs single-threaded (BLAS and numba limited to one thread) so that its result is
bit for bit the same on any worker and with any number of workers. Each returns a small report
(what it did, what it skipped) that the driver counts.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np


def deterministic(fn):
    """Run ``fn`` with BLAS and numba on one thread, in any process."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import numba
        from threadpoolctl import threadpool_limits
        previous = numba.get_num_threads()
        numba.set_num_threads(1)
        try:
            with threadpool_limits(1):
                return fn(*args, **kwargs)
        finally:
            numba.set_num_threads(previous)
    return wrapper


def marker(work: Path, *parts: str) -> Path:
    return Path(work).joinpath("done", *parts)


def is_done(work: Path, *parts: str) -> bool:
    return marker(work, *parts).is_file()


def mark_done(work: Path, *parts: str, data=None) -> None:
    m = marker(work, *parts)
    m.parent.mkdir(parents=True, exist_ok=True)
    tmp = m.with_name(f".{m.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data or {}))
    os.replace(tmp, m)


def work_field(path):
    """The pipeline's work field, opened for writing whether or not it is complete."""
    import zarr
    from lightstage.field.store import ReflectanceField
    return ReflectanceField(Path(path), zarr.open_group(str(path), mode="r+", zarr_format=3))


# --- ingest ----------------------------------------------------------------------------------

@deterministic
def decode_batch(work: str, plan, lights: list[int], batch: int) -> dict:
    """Pass 1 of ingest for a batch of lights: frames into the scratch file, thumbnails to
    ``work/thumbs/<camera>/<batch>.npy``."""
    from lightstage.field.ingest import decode_lights
    work = Path(work)
    if is_done(work, "decode", plan.camera, str(batch)):
        return {"step": "decode", "done": 0, "skipped": len(lights)}
    thumbs, clipped = decode_lights(plan, lights)
    out = work / "thumbs" / plan.camera / f"{batch}.npy"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{batch}.{os.getpid()}.tmp.npy")
    np.save(tmp, thumbs)
    os.replace(tmp, out)
    mark_done(work, "decode", plan.camera, str(batch), data={"clipped": clipped})
    return {"step": "decode", "done": len(lights), "skipped": 0, "clipped": clipped}


@deterministic
def find_unusable(work: str, field_path: str, plan, n_batches: int, detect: bool,
                  *decoded) -> dict:
    """One camera's unusable lights from all its thumbnails (after every decode task, which
    ``decoded`` lists so that the scheduler waits for them); written into the field."""
    from lightstage.field import artifacts
    from lightstage.capture.manifest import load
    from lightstage.field.ingest import mask_threshold, subject_mask, unusable_lights
    work = Path(work)
    cap = load(plan.capture)
    thumbs = np.concatenate([np.load(work / "thumbs" / plan.camera / f"{b}.npy")
                             for b in range(n_batches)])
    mask = subject_mask(plan, cap)
    flagged, valid = unusable_lights(plan, cap, thumbs, mask, detect)
    field = work_field(field_path)
    field.set_valid(plan.camera, valid)
    field.set_camera_attrs(plan.camera, flagged=flagged)
    threshold = None if mask is not None else mask_threshold(thumbs, valid)
    return {"valid": valid, "fill": artifacts.fill_matrix(cap.basis, valid), "mask": mask,
            "threshold": threshold}


@deterministic
def assemble(field_path: str, plan, tiles, unusable: dict) -> dict:
    """Pass 2 of ingest for some pixel tiles."""
    from lightstage.field.ingest import assemble_tile
    field = work_field(field_path)
    done = skipped = 0
    for tile in tiles:
        if field.is_done(plan.camera, tile, "ingest"):
            skipped += 1
            continue
        assemble_tile(plan, field, tile, unusable["fill"], unusable["valid"], unusable["mask"],
                      unusable["threshold"])
        done += 1
    return {"step": "ingest", "done": done, "skipped": skipped}


# --- analysis --------------------------------------------------------------------------------

def prepare_analysis(field, camera: str) -> None:
    """Create the camera's analysis maps unless they exist (a resumed run keeps them)."""
    from lightstage.analysis.tile import MAPS
    n = len(field.basis)
    for key, (channels, dtype) in MAPS.items():
        if not field.has_map(camera, key):
            field.create_map(camera, key, (n,) if channels is None else channels, dtype=dtype,
                             compress=True)


@deterministic
def analyze(field_path: str, camera: str, tiles, *_after) -> dict:
    """Skin-reflectance analysis (sections 4.1-4.4) of some pixel tiles, with the library's
    own tile step (what ``lightstage analyze`` runs)."""
    from lightstage.analysis import field_analysis
    field = work_field(field_path)
    done = skipped = 0
    for tile in tiles:
        if field.is_done(camera, tile, field_analysis.STEP):
            skipped += 1
            continue
        field_analysis.analyze_field_tile(field, camera, tile)
        done += 1
    return {"step": "analyze", "done": done, "skipped": skipped}


# --- bake, compress, publish ------------------------------------------------------------------

_BAKERS: dict = {}


def baker_for(field_path: str, options: dict):
    """This process's bake of the (complete) work field, made once per process."""
    from lightstage.field.store import ReflectanceField
    from lightstage.asset.publish import PublishOptions, make_baker
    key = (str(field_path), json.dumps(options, sort_keys=True, default=str))
    if key not in _BAKERS:
        field = ReflectanceField.open(field_path)
        _BAKERS[key] = (field, make_baker(field, PublishOptions(**options)))
    return _BAKERS[key]


@deterministic
def bake(work: str, field_path: str, camera: str, tiles: list[tuple[int, int]], part: int,
         options: dict) -> dict:
    """Bake and compress some texel tiles of a camera's layer into ``work/bake/<camera>/``."""
    from lightstage.texture.compress import DEFAULT_K, DEFAULT_METHOD, compress_layer
    work = Path(work)
    if is_done(work, "bake", camera, str(part)):
        return {"step": "bake", "done": 0, "skipped": len(tiles)}
    _, baker = baker_for(field_path, options)
    wanted = {tuple(t) for t in tiles}
    share = [t for t in baker.tiles() if (t.ty, t.tx) in wanted]
    layer = compress_layer(baker, camera, options.get("compression", DEFAULT_METHOD),
                           options.get("k", DEFAULT_K), tiles=share)
    layer.save(work / "bake" / camera / f"{part}.npz")
    mark_done(work, "bake", camera, str(part))
    return {"step": "bake", "done": len(tiles), "skipped": 0}


@deterministic
def publish(work: str, field_path: str, out: str, options: dict, parts: dict, *_after) -> str:
    """Assemble the layers from their pieces and publish the asset ``out``."""
    from lightstage.texture.compress import CompressedLayer
    from lightstage.asset.publish import PublishOptions, publish_layers
    field, baker = baker_for(field_path, options)
    layers = [CompressedLayer.merge([CompressedLayer.load(Path(work) / "bake" / cam / f"{i}.npz")
                                     for i in range(parts[cam])]) for cam in field.cameras]
    # the work field is temporary: the asset records the capture, not where the work ran
    opts = PublishOptions(**{"provenance": {"field": None, "pipeline": "lightstage pipeline"},
                             **options})
    return str(publish_layers(field, baker, layers, out, opts))
