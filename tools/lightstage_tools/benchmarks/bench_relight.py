"""Ingest and relighting at the paper's capture size: a 720 x 480, 2048-light field (one
camera) and the asset published from it.

- ingest: frames per second and peak memory;
- the field relit (``relight_field``): seconds per frame, bytes streamed and that rate as a
  fraction of the streaming bandwidth measured by this same run (a numpy sum over an
  in-memory array, one and two threads), beside the previous implementation (every tile
  mapped, then multiplied on OpenBLAS's threads, one after the other) in the same run;
- the asset relit from its compressed coefficients (``relight_kernel``) at the texels its
  720 x 480 camera sees (the layer's texels): frames per second under a new lighting each
  frame (the bases lit, then the texels) and under a kept lighting (the texels only), each
  with its ratio to the floor measured in the same run (one read of the visible texels'
  8-bit codes by a compiled sum over both cores; and of the codes and the bases' codes),
  beside the numpy path it replaces;
- the ``relight`` command: time and peak memory.

The capture and the asset are made once and cached under ``--out``; the field is ingested
afresh (its time is a figure)."""

from __future__ import annotations

import shutil
import threading
import time
from importlib import resources
from pathlib import Path

import numpy as np

from .common import capture, run_measured

#: lightings of the turntables the relights cycle through (one per frame)
TURNS = 8
#: rounds that alternate a relight and its floor (the machine is shared: a ratio is taken
#: within a round, and the median of the rounds' reported)
ROUNDS = 5


class Streaming:
    """Read bandwidth (bytes/s) of a reduction over an in-memory array larger than any cache,
    with one thread and with ``threads`` threads (numpy releases the GIL in reductions)."""

    def __init__(self, gib: float = 2.0, threads: int = 2):
        self.array = np.ones(int(gib * 2 ** 30 / 4), np.float32)
        self.parts = np.array_split(self.array, threads)

    def _many(self):
        ts = [threading.Thread(target=p.sum) for p in self.parts]
        for t in ts:
            t.start()
        for t in ts:
            t.join()

    def measure(self, repeat: int = 3) -> tuple[float, float]:
        best1 = min(_time(self.array.sum) for _ in range(repeat))
        bestn = min(_time(self._many) for _ in range(repeat))
        return self.array.nbytes / best1, self.array.nbytes / bestn


def streaming_bandwidth(gib: float = 2.0, threads: int = 2) -> tuple[float, float]:
    """:class:`Streaming` measured once: ``(one thread, threads)`` bytes/s."""
    return Streaming(gib, threads).measure()


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _best(fn, repeat: int) -> float:
    return min(_time(fn) for _ in range(repeat))


def serial_blas_relight(field, camera: str, weights: np.ndarray) -> np.ndarray:
    """The previous ``relight_field`` (before issue 16), the baseline: every tile mapped, then
    its ``(pixels, n 3) x (n 3, 3 K)`` block product on OpenBLAS's threads, one tile after
    the other."""
    from lightstage.relight.weighted_sum import channel_matrix
    cam = field.camera(camera)
    K = len(weights)
    out = np.zeros((K, cam.height, cam.width, 3), np.float32)
    W = channel_matrix(weights)
    for tile in field.tiles(camera):
        if field.tile_is_empty(camera, tile):
            continue
        R = field.tile_view(camera, tile)
        h, w = tile.shape
        out[:, tile.y0:tile.y1, tile.x0:tile.x1] = np.moveaxis(
            (R.reshape(h * w, -1) @ W).reshape(h, w, K, 3), 2, 0)
    return out


def run(work: Path, report):
    from lightstage.field.store import ReflectanceField
    from lightstage.relight import environment
    cap = capture(work, "cap720", "--size", "720x480", "--cameras", "left:-30")
    field_path = work / "field720"
    shutil.rmtree(field_path, ignore_errors=True)
    seconds, peak = run_measured(["ingest", cap, "--out", field_path])
    report.add("ingest 720x480 x 2048 lights", seconds, "s")
    report.add("  ingest frames per second", 2048 / seconds, "frames/s")
    report.add("  ingest peak memory", peak, "MiB")

    field = ReflectanceField.open(field_path)
    env_path = Path(str(resources.files("lightstage") / "data" / "envmaps" / "venice_sunset_1k.hdr"))
    env = environment.load(env_path)
    maps = np.stack([environment.project(env.rotated(a), field.basis)
                     for a in np.arange(TURNS) * 360.0 / TURNS])
    streaming = Streaming()
    field_relight(field, maps, streaming, report)
    del streaming
    compressed_relight(work, cap, field_path, maps, report)

    out = work / "relit.exr"
    seconds, peak = run_measured(["relight", field_path, "--env", env_path, "--out", out])
    report.add("relight command (load, project, relight, write)", seconds, "s")
    report.add("  relight peak memory", peak, "MiB")


def field_relight(field, maps: np.ndarray, streaming: Streaming, report) -> None:
    """The uncompressed field relit: rate against the streaming bandwidth, in rounds that
    alternate the two (the machine is shared: a ratio within one round is what holds)."""
    from lightstage.relight.weighted_sum import eq4_weights, relight_field
    w1 = eq4_weights(field.basis, maps[:1])
    w8 = eq4_weights(field.basis, maps)
    relight_field(field, "left", w1)                     # warm the page cache (and compile)
    # each chunk mapped afresh (a field opened for one pass), then kept mapped as a relighting
    # session keeps them (ReflectanceField.keep_mapped): the rounds below
    fresh = _best(lambda: relight_field(field, "left", w1), 2)
    field.keep_mapped()
    relight_field(field, "left", w1)
    # what a pass reads: the tiles that hold data (Zarr stores no chunk for an empty tile)
    tiles = [t for t in field.tiles("left") if not field.tile_is_empty("left", t)]
    nbytes = sum(h * w for h, w in (t.shape for t in tiles)) * len(field.basis) * 3 * 4
    # rounds of (streaming, relight, previous relight): the ratios are taken within a round
    rounds = []
    for _ in range(ROUNDS):
        bw = max(streaming.measure(repeat=2))
        t = _time(lambda: relight_field(field, "left", w1))
        rounds.append((bw, t, _time(lambda: serial_blas_relight(field, "left", w1))))
    bw1, bw2 = streaming.measure()
    t1 = min(r[1] for r in rounds)
    before = min(r[2] for r in rounds)
    ratio = float(np.median([nbytes / r[1] / r[0] for r in rounds]))
    ratio_before = float(np.median([nbytes / r[2] / r[0] for r in rounds]))
    t8 = _best(lambda: relight_field(field, "left", w8), 2)
    t8_before = _best(lambda: serial_blas_relight(field, "left", w8), 2)
    report.add("relight: tiles with data / all tiles", len(tiles) / len(field.tiles("left")), "ratio")
    report.add("relight: bytes streamed per pass", nbytes / 2 ** 30, "GiB")
    report.add("relight: seconds per frame (1 lighting per pass)", t1, "s",
               "chunks kept mapped (a relighting session)")
    report.add("  each chunk mapped afresh (one pass of a newly opened field)", fresh, "s",
               f"rate / streaming {nbytes / fresh / bw2:.2f}")
    report.add(f"relight: seconds per frame ({TURNS}-step turntable, one pass)", t8 / TURNS, "s")
    report.add("relight: streaming rate", nbytes / t1 / 1e9, "GB/s")
    report.add("streaming bandwidth, numpy sum, 1 thread", bw1 / 1e9, "GB/s")
    report.add("streaming bandwidth, numpy sum, 2 threads", bw2 / 1e9, "GB/s")
    report.add("relight rate / streaming bandwidth", ratio, "ratio",
               f"median of {ROUNDS} rounds; aim >= 0.7")
    report.add("  before (serial, BLAS threads; on the kept mappings): rate / streaming", ratio_before,
               "ratio", f"best {before:.3f} s a frame")
    report.add(f"  before: seconds per frame ({TURNS}-step turntable)", t8_before / TURNS, "s")
    # the session is over: its mappings go (with 2.6 GiB of chunks still mapped, the
    # compressed relight that follows ran at 0.6 of its rate here, for reasons not found)
    field.keep_mapped(0)


def prepared_asset(work: Path, cap: Path, field_path: Path) -> Path:
    """The asset published at the defaults from the analysed 720 x 480 field (made once per
    capture, cached)."""
    from lightstage.plan import PlanOptions, analyze_field, publish_field
    root = work / "asset720" / "head.usd"
    stamp = work / "asset720.bench-published"
    if root.is_file() and stamp.is_file() and (
            stamp.stat().st_mtime >= (cap / "capture.json").stat().st_mtime):
        return root
    shutil.rmtree(root.parent, ignore_errors=True)
    analyze_field(field_path, PlanOptions(workers=2))
    publish_field(field_path, root)
    stamp.touch()
    return root


def compressed_relight(work: Path, cap: Path, field_path: Path, maps: np.ndarray,
                       report) -> None:
    """The asset relit from its codes at the texels its camera sees, a new lighting each
    frame (the turntable's), against the floor of reading those texels' codes once."""
    from lightstage.asset.relight_kernel import code_sum, relight_layer
    from lightstage.asset.texel_field import open_texel_asset
    from lightstage.relight.weighted_sum import eq4_weights
    asset = open_texel_asset(prepared_asset(work, cap, field_path))
    layer = asset.layers[0]
    rows, cols = layer.texels()
    parts = [layer.coded(which) for which in ("diffuse", "specular")]
    parts = [p for p in parts if p is not None]
    comps = [layer.component(which) for which in ("diffuse", "specular")]
    weights = [eq4_weights(asset.basis, m[None]).astype(np.float32) for m in maps]
    out = np.zeros((1, len(rows), 3), np.float32)
    index = np.arange(len(rows))

    def frame(w, lit=None):
        out[:] = 0.0
        relight_layer(parts, [p.lit(w) for p in parts] if lit is None else lit, rows, cols,
                      out, index)

    turn = iter(range(10 ** 9))
    frame(weights[0])                                               # compile, read in
    lit = [p.lit(weights[0]) for p in parts]
    # the floors: one read of the visible texels' codes, and of those codes and the bases'
    codes = [np.ascontiguousarray(p.codes[rows, cols]) for p in parts]
    bases = [p.basis.reshape(-1, p.basis.shape[-1]) for p in parts]
    for c in codes + bases:
        code_sum(c)
    rounds = []
    for _ in range(ROUNDS):
        floor = _best(lambda: [code_sum(c) for c in codes], 3)
        floor_bases = _best(lambda: [code_sum(c) for c in codes + bases], 3)
        new = [_time(lambda: frame(weights[next(turn) % TURNS])) for _ in range(TURNS)]
        kept = [_time(lambda: frame(None, lit)) for _ in range(TURNS)]
        rounds.append((floor, floor_bases, float(np.median(new)), float(np.median(kept))))
    r = np.array(rounds)
    t_floor, t_floor_bases, t_new, t_kept = np.median(r, axis=0)
    ratio_new = float(np.median(r[:, 0] / r[:, 2]))
    ratio_new_bases = float(np.median(r[:, 1] / r[:, 2]))
    ratio_kept = float(np.median(r[:, 0] / r[:, 3]))
    mask = layer.weight > 0
    before = _best(lambda: [c.relight(weights[0], mask) for c in comps if c is not None], 3)
    code_bytes = sum(c.nbytes for c in codes)
    basis_bytes = sum(b.nbytes for b in bases)
    k = "/".join(str(p.k) for p in parts)
    report.add(f"compressed relight: visible texels of the 720x480 camera (k = {k})", len(rows),
               "texels", "8-bit codes" if all(p.exact_codes for p in parts) else "float values")
    report.add("  codes read per frame / basis codes lit per lighting",
               f"{code_bytes / 1e6:.1f} / {basis_bytes / 1e6:.1f}", "MB")
    report.add("  frames/s, a new lighting each frame (bases lit, then texels)", 1 / t_new,
               "frames/s", f"median of {ROUNDS} x {TURNS}; aim >= 200")
    report.add("  frames/s, lighting kept (texels only)", 1 / t_kept, "frames/s",
               f"median of {ROUNDS} x {TURNS}")
    report.add("  floor: one read of the codes (compiled sum, 2 threads)", 1 / t_floor,
               "frames/s", f"{code_bytes / t_floor / 1e9:.1f} GB/s")
    report.add("  floor: codes and basis codes read once", 1 / t_floor_bases, "frames/s")
    report.add("  new lighting: rate / floor of the codes", ratio_new, "ratio",
               "median of the rounds' ratios")
    report.add("  new lighting: rate / floor of codes and bases", ratio_new_bases, "ratio")
    report.add("  lighting kept: rate / floor of the codes", ratio_kept, "ratio")
    report.add("  before (numpy, Component.relight): frames/s", 1 / before, "frames/s",
               f"{before / t_new:.1f}x slower than a new lighting now")
