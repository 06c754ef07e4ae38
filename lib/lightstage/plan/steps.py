"""The plan: the steps from a capture to a published asset, described once, as data.

Each :class:`Step` names what it reads, what it writes and what it decides, the unit of work it
runs over (:data:`UNITS`: once per camera, per batch of lights, per group of pixel tiles, per
group of texel tiles, or once for the whole capture) and the library function that does the
work. :data:`PLAN` lists them in data order; the executors walk it: :mod:`lightstage.plan.local`
in this process (``lightstage ingest``, ``analyze`` and ``publish``, each running its stage's
slice) and ``lightstage_pipeline`` on Dask (``lightstage pipeline``, the whole plan). A step
added here runs in both.

What a step decides is written where the next steps and the asset read it, never re-defaulted
downstream: the flagged lights and why (the field's camera attributes ``flagged``), the subject
mask threshold, the separation and ``eta`` (``analysis``), the colour space; ``publish`` reads
them from the field into the asset.

A step's ``run(context, camera, piece, inputs)`` does one piece (``camera`` is None for a
``once`` step) and returns a small picklable result; ``inputs`` are the results of the step it
``needs`` (for a ``once`` step: a dict camera -> results). Pieces are computed when the step's
stage starts (:func:`pieces`), from what the stages before it wrote.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numba
import numpy as np
import zarr
from threadpoolctl import threadpool_limits

from lightstage.analysis import field_analysis
from lightstage.asset import publish as publishing
from lightstage.capture import manifest as capmod
from lightstage.capture.manifest import Capture
from lightstage.core.writer import replace_piece
from lightstage.field import artifacts, ingest, polarized
from lightstage.field.store import ReflectanceField, tile_grid
from lightstage.plan.options import ANALYZE, INGEST, PUBLISH, PlanOptions
from lightstage.texture import compress

#: The units a step runs over.
CAMERA, LIGHT_BATCH, PIXEL_TILES, TEXEL_TILES, ONCE = (
    "camera", "light batch", "pixel tiles", "texel tiles", "once")
UNITS = (CAMERA, LIGHT_BATCH, PIXEL_TILES, TEXEL_TILES, ONCE)


@dataclass(frozen=True)
class Step:
    """One step of the plan (see the module docstring)."""

    name: str
    stage: str                      # the command whose slice it belongs to (options.STAGES)
    unit: str                       # one of UNITS
    reads: str
    writes: str
    decides: str
    run: Callable                   # run(context, camera, piece, inputs) -> result
    pieces: Callable | None = None  # (context, camera) -> pieces; None: one piece (None)
    needs: str | None = None        # the step whose results are this one's inputs
    applies: Callable | None = None  # (context, camera) -> bool; None: always
    spread: bool = False            # worth spreading over worker processes in this process
    resumable: bool = True          # a resumed run reuses its stored result

    def pieces_of(self, context: "Context", camera: str | None) -> list:
        if self.applies is not None and not self.applies(context, camera):
            return []
        return [None] if self.pieces is None else list(self.pieces(context, camera))


@dataclass
class Context:
    """Where one run of the plan reads and writes, and with which options: small and
    picklable, so that it travels to every task.

    capture:  the capture folder (the ingest stage)
    field:    the reflectance field the steps write into (being written or complete)
    work:     the work store: scratch files and, when ``resumable``, each piece's result
    out:      the asset's root layer (the publish stage)
    executor: which executor runs the plan (recorded in the asset's provenance)
    epoch:    ``SOURCE_DATE_EPOCH`` where the run started, set again around every piece (the
              dates in its files; workers started elsewhere do not have it), or None
    """

    capture: str | None
    field: str
    work: str
    options: PlanOptions
    executor: str
    out: str | None = None
    resumable: bool = False
    epoch: str | None = None
    run_id: str = ""

    def __post_init__(self):
        self.run_id = self.run_id or secrets.token_hex(8)

    def cap(self) -> Capture:
        return _cached(("capture", self.run_id), lambda: capmod.load(self.capture))

    def open_field(self) -> ReflectanceField:
        """The field the plan writes, opened for writing whether or not it is complete."""
        return ReflectanceField(Path(self.field),
                                zarr.open_group(self.field, mode="r+", zarr_format=3))

    def layout(self, camera: str) -> ingest.CameraLayout:
        cap = self.cap()
        return ingest.camera_layout(cap, cap.camera(camera), self.options.tile,
                                    Path(self.work) / "scratch")

    def baker(self):
        """This process's bake of the (complete) field, made once per run and process."""
        o = self.options
        return _cached(("baker", self.run_id), lambda: publishing.make_baker(
            ReflectanceField.open(self.field), o.mesh, o.resolution))


_CACHE: dict = {}


def _cached(key, make):
    if key not in _CACHE:
        if len(_CACHE) > 8:
            _CACHE.clear()
        _CACHE[key] = make()
    return _CACHE[key]


#: Stages whose per-camera steps run one camera at a time (a camera's first step waits for
#: the last step of the camera before it), so that one camera's scratch frames are on disk at
#: a time: ingest (a camera's scratch is as large as its float32 field; 8.5 GB at the paper's
#: 720 x 480 x 2048 lights).
CAMERA_MAJOR = (INGEST,)


def schedule(steps, context: Context) -> list[tuple[Step, str | None, str | None]]:
    """``steps`` (one stage's, in plan order) in the order the executors submit them:
    ``(step, camera, follows)``, ``camera`` None for a ``once`` step. Each run of consecutive
    per-camera steps goes step by step over the cameras, or, in a :data:`CAMERA_MAJOR` stage,
    camera by camera; then ``follows`` names the camera whose run this camera's first step
    waits for (None: nothing beyond its own previous step)."""
    out: list = []
    i = 0
    while i < len(steps):
        if steps[i].unit == ONCE:
            out.append((steps[i], None, None))
            i += 1
            continue
        j = i
        while j < len(steps) and steps[j].unit != ONCE:
            j += 1
        run, names = steps[i:j], cameras(context, steps[i].stage)
        if steps[i].stage in CAMERA_MAJOR:
            out += [(s, c, names[k - 1] if k and m == 0 else None)
                    for k, c in enumerate(names) for m, s in enumerate(run)]
        else:
            out += [(s, c, None) for s in run for c in names]
        i = j
    return out


def step_inputs(step: Step, camera: str | None, done: dict):
    """What ``step`` gets as ``inputs`` for ``camera`` from ``done`` (step name -> camera ->
    results, as the executors keep them): the results of the step it ``needs`` (for a
    ``once`` step all cameras', a dict), or None."""
    if step.needs is None:
        return None
    if step.unit == ONCE:
        return done.get(step.needs, {})
    return done.get(step.needs, {}).get(camera, [])


def cameras(context: Context, stage: str) -> list[str]:
    """The cameras the plan runs over in ``stage``: the capture's (ingest), the field's
    (analysis: ``options.cameras`` if given; publish)."""
    if stage == INGEST:
        return [spec.name for spec in context.cap().cameras]
    names = ReflectanceField.open(context.field).cameras
    if stage == ANALYZE and context.options.cameras:
        return list(context.options.cameras)
    return names


# --- running one piece: the same in both executors -------------------------------------------

def run_piece(step: Step, context: Context, camera: str | None, index: int, piece, inputs,
              *_after):
    """Run one piece of ``step`` with BLAS and numba on one thread (so that the bytes it
    writes are the same in any process and with any number of workers). With
    ``context.resumable`` a piece whose result is in the work store is not run again, and a
    finished piece's result is stored there (written aside and swapped in). ``_after``: the
    results of tasks that must have finished first (the Dask executor's dependencies).

    Returns ``(result, done)``: ``done`` is False when the stored result was reused."""
    stored = Path(context.work) / "done" / step.name / (camera or "_") / f"{index}.pkl"
    resumable = context.resumable and step.resumable
    if resumable and stored.is_file():
        return pickle.loads(stored.read_bytes()), False
    previous = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        with threadpool_limits(1), _source_date_epoch(context.epoch):
            result = step.run(context, camera, piece, inputs)
    finally:
        numba.set_num_threads(previous)
    if resumable:
        with replace_piece(stored) as tmp:
            Path(tmp).write_bytes(pickle.dumps(result))
    return result, True


@contextlib.contextmanager
def _source_date_epoch(epoch: str | None):
    """``SOURCE_DATE_EPOCH`` as the run's, while a piece runs (the dates in its files)."""
    previous = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch is None:
        os.environ.pop("SOURCE_DATE_EPOCH", None)
    else:
        os.environ["SOURCE_DATE_EPOCH"] = epoch
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("SOURCE_DATE_EPOCH", None)
        else:
            os.environ["SOURCE_DATE_EPOCH"] = previous


def piece_size(piece) -> int:
    """How many items (lights, tiles) a piece holds, for the executors' counts."""
    return len(piece) if isinstance(piece, (list, tuple)) else 1


# --- ingest ----------------------------------------------------------------------------------

def _light_batches(context: Context, camera: str) -> list[list[int]]:
    n, b = context.cap().n_lights, context.options.batch
    return [list(range(i, min(n, i + b))) for i in range(0, n, b)]


def _groups(items: list, per: int) -> list[list]:
    return [items[i:i + per] for i in range(0, len(items), per)]


def _pixel_tiles(context: Context, camera: str) -> list[list[tuple[int, int]]]:
    layout = context.layout(camera)
    keys = [(t.ty, t.tx) for t in tile_grid(layout.height, layout.width, layout.tile)]
    return _groups(keys, context.options.tiles_per_task)


def _add_cameras(context, camera, piece, inputs):
    # once, not per camera: the field's list of cameras is one attribute, written by one task
    cap, field = context.cap(), context.open_field()
    for spec in cap.cameras:
        ingest.add_camera(cap, spec, field, context.layout(spec.name))
    return None


def _decode(context, camera, lights, inputs):
    thumbs, clipped = ingest.decode_lights(context.layout(camera), lights, context.cap(),
                                           context.options.threads)
    return {"thumbs": thumbs, "clipped": clipped}


def _unusable(context, camera, piece, decoded):
    cap, layout = context.cap(), context.layout(camera)
    thumbs = np.concatenate([d["thumbs"] for d in decoded])
    mask = ingest.subject_mask(layout, cap)
    o = context.options
    operator = ingest.read_lights_file(o.lights_file) if o.lights_file else None
    flagged, valid = ingest.unusable_lights(layout, cap, thumbs, mask, o.detect_artifacts,
                                            operator)
    threshold = None if mask is not None else ingest.mask_threshold(thumbs, valid)
    field = context.open_field()
    field.set_valid(camera, valid)
    field.set_camera_attrs(camera, flagged=flagged, mask_threshold=threshold,
                           clipped_pixels=int(sum(d["clipped"] for d in decoded)))
    added = ingest.added_light(layout, cap, thumbs, mask, flagged, valid)
    return {"valid": valid, "mask": mask, "threshold": threshold, "added": added}


def _assemble(context, camera, keys, unusable):
    (found,) = unusable
    field, layout = context.open_field(), context.layout(camera)
    fill = artifacts.fill_matrix(field.basis, found["valid"])
    tiles = {(t.ty, t.tx): t for t in field.tiles(camera)}
    for key in keys:
        ingest.assemble_tile(layout, field, tiles[tuple(key)], fill, found["valid"],
                             found["mask"], found["threshold"], added=found["added"])
    return None


def _release(context, camera, piece, inputs):
    # every tile of the camera is in the field: its scratch frames are no longer read
    Path(context.layout(camera).scratch).unlink(missing_ok=True)
    return None


def _polarized(context, camera, piece, inputs):
    cap = context.cap()
    polarized.ingest_polarized(cap, cap.camera(camera), context.open_field(),
                               Path(context.work) / "scratch", context.options.threads)
    return None


def _geometry(context, camera, piece, inputs):
    cap = context.cap()
    if cap.geometry is not None:
        context.open_field().set_geometry(cap.geometry)
    return None


# --- analysis --------------------------------------------------------------------------------

def _masked_tiles(context: Context, camera: str) -> list[list[tuple[int, int]]]:
    field = ReflectanceField.open(context.field)
    mask = field.mask(camera)
    keys = [(t.ty, t.tx) for t in field.tiles(camera) if mask[t.slices].any()]
    return _groups(keys, context.options.tiles_per_task)


def _prepare_analysis(context, camera, piece, inputs):
    o = context.options
    field_analysis.prepare_camera(context.open_field(), camera, o.eta, o.analysis,
                                  o.separation)
    return None


def _analyze(context, camera, keys, inputs):
    field = context.open_field()
    tiles = {(t.ty, t.tx): t for t in field.tiles(camera)}
    counts, confidences = [], []
    for key in keys:
        c, q = field_analysis.analyze_field_tile(field, camera, tiles[tuple(key)],
                                                 context.options.analysis)
        counts.append(c)
        confidences.append(q)
    return {"counts": np.sum(counts, axis=0), "confidence": np.concatenate(confidences)}


def _record_analysis(context, camera, piece, analysed):
    counts = np.sum([a["counts"] for a in analysed], axis=0) if analysed else np.zeros(3)
    confidence = np.concatenate([a["confidence"] for a in analysed]) if analysed else []
    field_analysis.record_camera(context.open_field(), camera, counts,
                                 float(np.median(confidence)) if len(confidence) else 0.0)
    return None


# --- bake, compress, publish -----------------------------------------------------------------

def _texel_tiles(context: Context, camera: str) -> list[list[tuple[int, int]]]:
    keys = [(t.ty, t.tx) for t in context.baker().tiles()]
    return _groups(keys, context.options.texel_tiles_per_task)


def pieces_folder(context: Context) -> Path:
    """Where the bake's tasks write the layers' texel-tile pieces (in the work store)."""
    return Path(context.work) / "pieces"


def _bake(context, camera, keys, inputs):
    baker = context.baker()
    wanted = {tuple(k) for k in keys}
    share = [t for t in baker.tiles() if (t.ty, t.tx) in wanted]
    return publishing.save_pieces(baker, camera, pieces_folder(context), share,
                                  compression=context.options.compression,
                                  k=context.options.k)


def _publish(context, camera, piece, baked):
    baker = context.baker()
    field = baker.field
    tiles = {c: [tuple(t) for part in baked.get(c, []) for t in part] for c in field.cameras}
    o = context.options
    return str(publishing.publish_pieces(
        field, baker, pieces_folder(context), tiles, context.out, compression=o.compression,
        k=o.k, version=o.version, mesh=o.mesh, executor=context.executor,
        previews=o.preview_envs()))


def _has_passes(context: Context, camera: str) -> bool:
    return bool(context.cap().polarized)


#: The plan, in data order.
PLAN: tuple[Step, ...] = (
    Step("cameras", INGEST, ONCE, reads="the manifest's cameras", writes="each camera's "
         "arrays and attributes in the field; its scratch file", decides="the colour spaces "
         "(checked against the OCIO config), the undistorted cameras", run=_add_cameras),
    Step("decode", INGEST, LIGHT_BATCH, reads="every exposure pass of each light, dark frame, "
         "flat field", writes="calibrated frames into the scratch file; thumbnails",
         decides="pixels clipped in every pass", run=_decode, pieces=_light_batches),
    Step("unusable", INGEST, CAMERA, reads="the thumbnails, the subject mask",
         writes="valid lights, flagged lights", decides="flagged lights and why (declared, "
         "flare, bar); the mask threshold", run=_unusable, needs="decode"),
    Step("assemble", INGEST, PIXEL_TILES, reads="the scratch file, the valid lights",
         writes="reflectance and mask tiles", decides="fills of the unusable lights",
         run=_assemble, pieces=_pixel_tiles, needs="unusable"),
    Step("release", INGEST, CAMERA, reads="-", writes="removes the camera's scratch file "
         "(before the next camera's frames are decoded)", decides="-", run=_release),
    Step("polarized", INGEST, CAMERA, reads="the cross- and parallel-polarised passes",
         writes="polarized_diffuse, polarized_specular maps", decides="that the field has "
         "polarisation-separated parts", run=_polarized, applies=_has_passes),
    Step("geometry", INGEST, ONCE, reads="the capture's mesh", writes="the field's geometry",
         decides="-", run=_geometry),
    Step("prepare", ANALYZE, CAMERA, reads="the field's maps", writes="empty analysis maps; "
         "the camera's analysis attributes", decides="eta, the separation (polarised or "
         "colour space), the analysis options", run=_prepare_analysis),
    Step("analyze", ANALYZE, PIXEL_TILES, reads="reflectance (or the polarised parts), mask, "
         "valid lights", writes="normal, albedo, specular, shadow, ... maps",
         decides="the method per pixel", run=_analyze, pieces=_masked_tiles, spread=True),
    Step("record", ANALYZE, CAMERA, reads="the tiles' method counts and confidences",
         writes="the camera's analysis attributes", decides="methods used, median confidence",
         run=_record_analysis, needs="analyze"),
    Step("bake", PUBLISH, TEXEL_TILES, reads="the field, its maps, the mesh",
         writes="compressed pieces of the camera's layer", decides="texel weights; bases",
         run=_bake, pieces=_texel_tiles, spread=True),
    Step("publish", PUBLISH, ONCE, reads="the layers' pieces; the field's attributes",
         writes="the USD asset", decides="- (eta, separation, flagged lights, colour space "
         "come from the field)", run=_publish, needs="bake", resumable=False),
)


def stage_steps(plan, stage: str) -> list[Step]:
    """The steps of ``plan`` in ``stage`` (one command's slice), in order."""
    return [s for s in plan if s.stage == stage]


def plan_table(plan=PLAN) -> str:
    """The plan as a Markdown table (README's pipeline section shows it)."""
    rows = ["| step | stage | unit | reads | writes | decides |",
            "|---|---|---|---|---|---|"]
    rows += [f"| `{s.name}` | {s.stage} | {s.unit} | {s.reads} | {s.writes} | {s.decides} |"
             for s in plan]
    return "\n".join(rows)
