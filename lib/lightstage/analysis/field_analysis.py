"""The analysis of a whole reflectance field: every camera, every pixel tile, the results
written back into the field as per-pixel maps (what ``lightstage analyze FIELD`` does).

For each camera the subject-mask pixels of each tile are analysed (:func:`.tile.analyze_tile`)
with the view direction of every pixel taken from the camera (a pinhole's pixel ray reversed;
an orthographic camera's constant ``-forward``), and the maps of :data:`.tile.MAPS` are
written under ``FIELD/<camera>/maps/`` (``normal``, ``albedo``, ``specular_energy``,
``roughness``, ``alpha0``, ``alpha1``, ``confidence``, ``specular_normal``,
``specular_intensity``, ``method``, and per light ``shadow`` (bool) and ``specular`` (float32,
the coefficient along the light's unit chromaticity ``s``; ``D = R - specular s``)). Pixels
outside the mask are 0. Tiles go to a pool of worker processes, each opening the field
itself and writing its own tiles (a tile is one chunk of every map, so writers never share a
file).
"""

from __future__ import annotations

import multiprocessing
import os
import time
import weakref
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict

import numpy as np

from lightstage.core import brdf
from lightstage.core.camera import Camera
from lightstage.field.store import ReflectanceField, Tile
from lightstage.core.log import get_logger, progress
from lightstage.analysis.functions import METHOD_NAMES, AnalysisOptions
from lightstage.field import polarized
from lightstage.analysis.tile import MAPS, analyze_polarized_tile, analyze_tile

log = get_logger(__name__)

#: The step name of the field's done-markers for analysed tiles.
STEP = "analyze"


def tile_views(camera: Camera, tile: Tile) -> np.ndarray:
    """Unit vectors ``(h, w, 3)`` from the surface seen by each pixel of ``tile`` toward the
    camera: the pixel ray reversed (for an orthographic camera the same for every pixel)."""
    v, u = np.mgrid[tile.y0:tile.y1, tile.x0:tile.x1].astype(np.float64)
    _, directions = camera.rays(u, v)
    return -directions


def analyze_field(path, *, cameras=None, workers: int = 2, eta: float = brdf.SKIN_ETA,
                  options: AnalysisOptions | None = None) -> dict[str, dict]:
    """Analyse every camera (or ``cameras``) of the field at ``path`` and write its maps.

    Parameters
    ----------
    path : the reflectance field (opened ``r+``).
    cameras : names of the cameras to analyse (default: all).
    workers : processes analysing tiles in parallel (1: in this process; at most a quarter
        of the tiles). They are spawned (not forked: the parent holds zarr's I/O thread), so a
        script calling this with ``workers > 1`` needs the ``if __name__ == "__main__":``
        guard.
    eta : index of refraction of the specular reflection.
    options : :class:`.AnalysisOptions`.

    Returns a summary per camera: pixels analysed, functions per second, methods used, median
    confidence.
    """
    opts = options or AnalysisOptions()
    field = ReflectanceField.open(path, mode="r+")
    names = list(cameras) if cameras else field.cameras
    for name in names:
        field.camera(name)                      # unknown names fail before any work
    summary = {}
    for name in names:
        summary[name] = _analyze_camera(field, name, workers, eta, opts)
    return summary


def _analyze_camera(field: ReflectanceField, name: str, workers: int, eta: float,
                    opts: AnalysisOptions) -> dict:
    n = len(field.basis)
    for key, (channels, dtype) in MAPS.items():
        ch = (n,) if channels is None else channels
        field.create_map(name, key, ch, dtype=dtype, compress=True)
    mask = field.mask(name)
    valid = field.valid(name)
    tiles = [t for t in field.tiles(name) if mask[t.y0:t.y1, t.x0:t.x1].any()]
    pixels = int(mask.sum())
    t0 = time.perf_counter()
    counts = np.zeros(len(METHOD_NAMES), dtype=np.int64)
    conf = []
    # a worker process costs a few seconds to start (imports, the compiled kernels): not
    # worth it for a handful of tiles
    workers = max(1, min(workers, len(tiles) // 4))
    log.info("analysing camera %s: %d subject pixels in %d tiles, %d of %d lights valid, "
             "%d worker(s)", name, pixels, len(tiles), int(valid.sum()), n, workers)
    jobs = [(str(field.path), name, t, eta, opts) for t in tiles]
    _CAMERA.pop(field, None)                            # a new run: the mask may be new
    bar = progress(total=len(tiles), desc=f"analyze {name}", unit="tile")
    if workers > 1 and len(tiles) > 1:
        # spawned, not forked: the parent may hold threads (OpenImageIO, zarr) and locks
        with ProcessPoolExecutor(max_workers=workers,
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            for c, q in pool.map(_tile_job, jobs):
                counts += c
                conf.append(q)
                bar.update(1)
    else:
        for job in jobs:
            c, q = _tile_job(job, field)
            counts += c
            conf.append(q)
            bar.update(1)
    bar.close()
    seconds = time.perf_counter() - t0
    confidence = np.concatenate(conf) if conf else np.zeros(0)
    methods = {METHOD_NAMES[k]: int(v) for k, v in enumerate(counts) if v}
    field.set_camera_attrs(name, analysis={
        "eta": eta, "options": {k: (list(v) if isinstance(v, tuple) else v)
                                for k, v in asdict(opts).items()},
        "methods": methods, "seconds": round(seconds, 3)})
    log.info("camera %s: %d functions in %.1f s (%.0f per second), methods %s, median "
             "confidence %.3f", name, pixels, seconds, pixels / max(seconds, 1e-9), methods,
             float(np.median(confidence)) if len(confidence) else 0.0)
    return {"pixels": pixels, "seconds": seconds, "methods": methods,
            "median_confidence": float(np.median(confidence)) if len(confidence) else 0.0}


#: per process: the fields opened by worker jobs (by path), and per field object the camera,
#: mask and valid lights of each camera (read once, not once per tile)
_OPEN: dict[str, ReflectanceField] = {}
_CAMERA: "weakref.WeakKeyDictionary[ReflectanceField, dict]" = weakref.WeakKeyDictionary()


def analyze_field_tile(field: ReflectanceField, camera: str, tile: Tile,
                       eta: float = brdf.SKIN_ETA, options: AnalysisOptions | None = None):
    """Analyse one tile of a camera of an open field (``r+``) and write its maps (created
    beforehand, e.g. by :func:`analyze_field` or the pipeline), then its done-marker.

    Returns ``(method counts (3,), confidences of the tile's mask pixels)``."""
    opts = options or AnalysisOptions()
    per_field = _CAMERA.setdefault(field, {})
    if camera not in per_field:
        per_field[camera] = (field.camera(camera), field.mask(camera), field.valid(camera))
    cam, full_mask, valid = per_field[camera]
    mask = full_mask[tile.y0:tile.y1, tile.x0:tile.x1]
    if polarized.has_polarized(field, camera):
        D, S = polarized.separation(field, camera, tile)
        maps = analyze_polarized_tile(D, S, mask, tile_views(cam, tile), field.basis, valid, eta,
                                      opts)
    else:
        data = field.tile_view(camera, tile)
        maps = analyze_tile(data, mask, tile_views(cam, tile), field.basis, valid, eta, None,
                            opts)
    for key, value in maps.items():
        field.write_map(camera, key, tile, value)
    field.mark_done(camera, tile, STEP)
    counts = np.bincount(maps["method"][mask], minlength=len(METHOD_NAMES))
    return counts, maps["confidence"][mask]


def _tile_job(job, field: ReflectanceField | None = None):
    """:func:`analyze_field_tile` for a pickled ``(path, camera, tile, eta, options)`` job,
    in a worker process (which opens the field once) or with ``field`` given."""
    path, name, tile, eta, opts = job
    if field is None:
        field = _OPEN.get(path)
        if field is None:
            field = _OPEN[path] = ReflectanceField.open(path, mode="r+")
    return analyze_field_tile(field, name, tile, eta, opts)


def worker_count(requested: int | None) -> int:
    """The number of worker processes: as requested, else 2 (at most the CPUs)."""
    if requested is not None:
        return max(1, int(requested))
    return max(1, min(2, os.cpu_count() or 1))
