"""A display transform at interactive speed: an OCIO view baked into a guarded 3D table.

OCIO's exact CPU processor for the ACES 2.0 output transforms costs about 0.25 us a pixel on
each core (80 ms for a 720 x 480 frame on 2 cores). This module gives the same 8-bit codes
within one code value, at a few ms a frame, for any processor without dynamic properties (any
config, display, view and looks), and keeps OCIO's exact answer wherever a table could be wrong:

Shaper.   Each channel ``x`` maps to a table coordinate ``u = K (s(x) - s_0)``, with
          ``s(x) = e + x / 2^e - 1`` for ``x`` in ``[2^e, 2^(e+1))`` (log2 at the powers of two,
          linear in between: the float's exponent and mantissa, read from its bits, so the
          shaper is exact and costs no transcendental) and ``s(x) = e_lo - 1 + x / 2^e_lo``
          below ``2^e_lo`` (linear down to 0); ``s_0 = e_lo - 1``. The domain is
          ``[0, 2^e_hi)`` in each channel, ``K`` cells per unit of ``s`` (a :class:`Layout`;
          :data:`DEFAULT_LAYOUT`: ``K = 8``, ``e_lo = -8``, ``e_hi = 6``).
Table.    The exact processor's display values, clipped to [0, 1] and scaled to codes
          (``255 v``), at every node of the grid; tetrahedral interpolation between them (the
          cube split along its main diagonal into six tetrahedra, as OCIO's tetrahedral
          3D LUTs).
Guard.    The exact processor also runs once at the nodes of the grid twice as fine: each
          cell's centre, its faces' centres and its edges' midpoints. A cell where the table
          is more than :data:`GUARD_CODES` from the exact value at any of them is flagged.
          Pixels in a flagged cell, and pixels outside the domain (negative, NaN, infinite or
          ``>= 2^e_hi`` in any channel), go through the exact processor. The build costs
          ``(2 C + 1)^3`` exact pixels (14 M for the default layout, a few seconds).
Codes.    ``floor(v + 1/2)`` of the interpolated ``v`` (exact pixels: of ``255 clip(x)``),
          as 8-bit codes. Wherever the table's value is less than one code from the exact
          one the codes are at most one apart, which is the promise; the guard's half code
          leaves the other half for what the check points miss.
Cache.    Built tables are kept per processor (OCIO's cache ID, which names every op and
          parameter of the transform, the OCIO release and this table's layout) in memory
          and on disk under :func:`cache_folder`, written aside and swapped in
          (:mod:`lightstage.core.writer`). A damaged or foreign file there is rebuilt.

:func:`table` builds (or loads) the table of one exact transform, :func:`codes` applies it;
:func:`lightstage.core.colour.display_8bit` puts them behind the config, display and view
names. :func:`interpolate_reference` is the numpy twin of the kernel, for tests.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from lightstage.core import writer
from lightstage.core.log import get_logger

log = get_logger(__name__)

#: A cell whose table value is further than this from the exact one (in 8-bit codes) at any
#: of its check points is evaluated exactly. Half a code keeps interpolated codes within one
#: code of the exact ones (and leaves half a code for what the check points miss).
GUARD_CODES = 0.5
#: The 8-bit code scale.
CODE_MAX = 255
#: The tables' format on disk (part of the cache key, with the layout and the guard).
TABLE_FORMAT = 1
#: ``$LIGHTSTAGE_CACHE`` overrides the cache folder (``$XDG_CACHE_HOME/lightstage`` or
#: ``~/.cache/lightstage`` otherwise); the tables lie in its ``display`` subfolder.
CACHE_ENV = "LIGHTSTAGE_CACHE"

_JIT = dict(cache=True, nogil=True, error_model="numpy")
#: The interpolation may fuse multiply-adds (the guard measures the same arithmetic); nothing
#: else of fastmath, so NaN stays NaN in the domain test.
_INTERPOLATE_JIT = dict(_JIT, fastmath={"contract"})


@dataclass(frozen=True)
class Layout:
    """The table's grid: ``cells_per_octave`` cells per unit of the shaper on each axis, the
    shaper linear below ``2^low_octave`` (down to 0), the domain ending at ``2^high_octave``.
    """
    cells_per_octave: int = 8
    low_octave: int = -8
    high_octave: int = 6

    @property
    def s0(self) -> int:
        """``s`` at ``u = 0``: the linear part spans one unit below ``low_octave``."""
        return self.low_octave - 1

    @property
    def cells(self) -> int:
        """Cells per axis."""
        return self.cells_per_octave * (self.high_octave - self.s0)

    @property
    def nodes(self) -> int:
        return self.cells + 1

    def ints(self) -> tuple[int, int, int, int, int]:
        """What the kernels need, as integers: ``(K, 127 + s_0, cells, stride r, stride g)``
        of the flat table ``(nodes, nodes, nodes, 3)``."""
        n = self.nodes
        return (self.cells_per_octave, 127 + self.s0, self.cells, n * n * 3, n * 3)

    def floats(self) -> tuple:
        """And as float32: ``(2^high, 2^low, u per unit of x below 2^low, u per unit of the
        float's 23-bit mantissa)``."""
        k = self.cells_per_octave
        return (np.float32(2.0 ** self.high_octave), np.float32(2.0 ** self.low_octave),
                np.float32(k * 2.0 ** -self.low_octave), np.float32(k * 2.0 ** -23))


#: The layout of :func:`lightstage.core.colour.display_8bit`'s tables: 8 cells an octave from
#: 2^-8 (and linear below) to 2^6 = 64, 121^3 nodes (21 MiB). Inputs at or above 64 in a
#: channel (and negative ones) go through the exact transform.
DEFAULT_LAYOUT = Layout()


@dataclass(frozen=True)
class Table:
    """The baked transform: ``codes (N, N, N, 3)`` float32 (display values x 255 at the nodes;
    index ``[r, g, b]``) and ``flagged (C, C, C)`` bool (cells the exact transform evaluates),
    with the largest check-point error (codes) of the cells kept."""
    key: str
    layout: Layout
    codes: np.ndarray
    flagged: np.ndarray
    kept_error: float

    @property
    def flagged_fraction(self) -> float:
        return float(np.count_nonzero(self.flagged)) / self.flagged.size


# --- the shaper ------------------------------------------------------------------------------

def shaper_inverse(u, layout: Layout = DEFAULT_LAYOUT) -> np.ndarray:
    """The input ``x`` (float64) at table coordinate ``u`` (the shaper's inverse)."""
    s = layout.s0 + np.asarray(u, np.float64) / layout.cells_per_octave
    low = s < layout.low_octave
    e = np.floor(np.where(low, layout.low_octave, s))
    return np.where(low, (s - layout.s0) * 2.0 ** layout.low_octave, 2.0 ** e * (1.0 + s - e))


def shaper(x, layout: Layout = DEFAULT_LAYOUT) -> np.ndarray:
    """The table coordinate ``u`` (float64) of inputs ``x`` (numpy reference of the kernel's,
    which reads it from the float's bits); NaN outside the domain ``[0, 2^high_octave)``."""
    x = np.asarray(x, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.floor(np.log2(np.where(x > 0, x, 1.0)))
        # log2 can round across a power of two: settle the octave exactly
        e = np.where(2.0 ** e > x, e - 1, np.where(2.0 ** (e + 1) <= x, e + 1, e))
        low = 2.0 ** layout.low_octave
        s = np.where(x < low, layout.s0 + x / low, e + x / 2.0 ** e - 1)
        inside = (x >= 0) & (x < 2.0 ** layout.high_octave)
    return np.where(inside, (s - layout.s0) * layout.cells_per_octave, np.nan)


@numba.njit(**_JIT)
def _coordinate(x, bits, ints, floats):
    """``u`` (float32) of one float32 channel ``x`` (its bits ``bits`` as int32); -1 outside
    the domain."""
    high, low, per_low, per_mantissa = floats
    if bits < 0 or not x < high:                       # negative (sign bit), NaN, too large
        return np.float32(-1.0)
    if x < low:
        return x * per_low
    e = ((bits >> 23) & 0xFF) - ints[1]                # x = 2^e (1 + m); e counted from s_0
    return np.float32(ints[0] * e) + np.float32(bits & 0x7FFFFF) * per_mantissa


# --- tetrahedral interpolation ---------------------------------------------------------------

@numba.njit(**_INTERPOLATE_JIT)
def _interpolate(table, ur, ug, ub, ints):
    """The flat table at float32 coordinates ``(ur, ug, ub)`` (each in ``[0, cells]``):
    ``(flat index of the cell, r, g, b)``. The tetrahedron of the fractions' order: from the
    cell's first corner ``o`` one step along the axis of the largest fraction (corner ``a``),
    then along the middle one (corner ``b``, one step short of the last corner along the
    axis of the smallest), to the last corner, weighted ``1 - f1, f1 - f2, f2 - f3, f3`` by
    the fractions in falling order. Selects, not branches: the order changes from pixel to
    pixel and a mispredicted branch costs more than the arithmetic."""
    cells, sr, sg = ints[2], ints[3], ints[4]
    i = min(np.int32(ur), cells - 1)
    j = min(np.int32(ug), cells - 1)
    k = min(np.int32(ub), cells - 1)
    fr, fg, fb = ur - np.float32(i), ug - np.float32(j), ub - np.float32(k)
    r_over_g = fr > fg
    high, low = (fr, fg) if r_over_g else (fg, fr)
    step_high, step_low = (sr, sg) if r_over_g else (sg, sr)
    b_highest, b_lowest = fb > high, fb <= low
    f1, step_a = (fb, 3) if b_highest else (high, step_high)
    f3, step_last = (fb, 3) if b_lowest else (low, step_low)
    f2 = fr + fg + fb - f1 - f3
    w0, w1, w2 = np.float32(1.0) - f1, f1 - f2, f2 - f3
    o = i * sr + j * sg + k * 3
    last = o + sr + sg + 3
    a = o + step_a
    b = last - step_last
    v0 = w0 * table[o] + w1 * table[a] + w2 * table[b] + f3 * table[last]
    v1 = w0 * table[o + 1] + w1 * table[a + 1] + w2 * table[b + 1] + f3 * table[last + 1]
    v2 = w0 * table[o + 2] + w1 * table[a + 2] + w2 * table[b + 2] + f3 * table[last + 2]
    return (i * cells + j) * cells + k, v0, v1, v2


@numba.njit(**_JIT)
def _code(v):
    """The 8-bit code of a table value ``v`` (``255`` times the display value)."""
    return np.uint8(min(max(v + np.float32(0.5), np.float32(0.0)), np.float32(CODE_MAX)))


@numba.njit(inline="always", **_JIT)
def _pixel_codes(p, pixels, bits, table, flagged, ints, floats, out, exact):
    """8-bit codes of pixel ``p`` of ``pixels (n, 3)`` float32 into ``out[p]``; ``exact[p] =
    1`` where it needs the exact transform (outside the domain or in a flagged cell).
    ``table``: the flat table; ``flagged``: the flat cell flags (uint8). Black (all bits 0,
    a render's background) is the first node's value, exact, without interpolating."""
    if bits[p, 0] == 0 and bits[p, 1] == 0 and bits[p, 2] == 0:
        exact[p] = 0
        out[p, 0], out[p, 1], out[p, 2] = _code(table[0]), _code(table[1]), _code(table[2])
        return
    ur = _coordinate(pixels[p, 0], bits[p, 0], ints, floats)
    ug = _coordinate(pixels[p, 1], bits[p, 1], ints, floats)
    ub = _coordinate(pixels[p, 2], bits[p, 2], ints, floats)
    if ur < 0 or ug < 0 or ub < 0:
        exact[p] = 1
        return
    cell, v0, v1, v2 = _interpolate(table, ur, ug, ub, ints)
    if flagged[cell]:
        exact[p] = 1
        return
    exact[p] = 0
    out[p, 0], out[p, 1], out[p, 2] = _code(v0), _code(v1), _code(v2)


@numba.njit(parallel=True, **_JIT)
def _codes_kernel(pixels, bits, table, flagged, ints, floats, out, exact):
    """:func:`_pixel_codes` of every pixel, on numba's threads."""
    for p in numba.prange(pixels.shape[0]):
        _pixel_codes(p, pixels, bits, table, flagged, ints, floats, out, exact)


@numba.njit(**_JIT)
def _codes_serial(pixels, bits, table, flagged, ints, floats, out, exact):
    """:func:`_pixel_codes` of every pixel, on this thread (a few pixels: no threads woken)."""
    for p in range(pixels.shape[0]):
        _pixel_codes(p, pixels, bits, table, flagged, ints, floats, out, exact)


@numba.njit(parallel=True, **_JIT)
def _values_kernel(coords, table, ints, out):
    """The flat table (codes, unrounded) at float32 coordinates ``coords (n, 3)``."""
    for p in numba.prange(coords.shape[0]):
        _, out[p, 0], out[p, 1], out[p, 2] = _interpolate(table, coords[p, 0], coords[p, 1],
                                                          coords[p, 2], ints)


@numba.njit(parallel=True, **_JIT)
def _coordinates_kernel(pixels, bits, ints, floats, out):
    """The kernel's table coordinates of ``pixels (n, 3)`` (-1 outside the domain)."""
    for p in numba.prange(pixels.shape[0]):
        for c in range(3):
            out[p, c] = _coordinate(pixels[p, c], bits[p, c], ints, floats)


def coordinates(pixels, layout: Layout = DEFAULT_LAYOUT) -> np.ndarray:
    """The kernel's table coordinates ``u`` (float32) of ``pixels (n, 3)``, -1 outside the
    domain (for tests against :func:`shaper`)."""
    flat = np.ascontiguousarray(np.asarray(pixels, np.float32).reshape(-1, 3))
    out = np.empty(flat.shape, np.float32)
    _coordinates_kernel(flat, flat.view(np.int32), layout.ints(), layout.floats(), out)
    return out


def interpolate(codes: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """The kernel's tetrahedral interpolation of the table ``codes (N, N, N, 3)`` at table
    coordinates ``coords (n, 3)`` (float32, unrounded)."""
    n = codes.shape[0]
    ints = (0, 0, n - 1, n * n * 3, n * 3)
    coords = np.ascontiguousarray(coords, dtype=np.float32)
    out = np.empty_like(coords)
    _values_kernel(coords, np.ascontiguousarray(codes, dtype=np.float32).reshape(-1), ints,
                   out)
    return out


def interpolate_reference(codes: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Numpy twin of the kernel's tetrahedral interpolation at ``coords (n, 3)`` (float64):
    the walk from the cell's first corner to its last along the fractions in falling order
    (weights ``1 - f_1, f_1 - f_2, f_2 - f_3, f_3``)."""
    cells = codes.shape[0] - 1
    coords = np.asarray(coords, np.float64)
    cell = np.minimum(np.floor(coords).astype(np.int64), cells - 1)
    frac = coords - cell
    order = np.argsort(-frac, axis=1, kind="stable")
    f = np.take_along_axis(frac, order, axis=1)
    corner = cell.copy()
    value = codes[corner[:, 0], corner[:, 1], corner[:, 2]].astype(np.float64) * (1 - f[:, :1])
    rows = np.arange(len(coords))
    for step in range(3):
        corner[rows, order[:, step]] += 1
        weight = f[:, step] - (f[:, step + 1] if step < 2 else 0.0)
        value += codes[corner[:, 0], corner[:, 1], corner[:, 2]] * weight[:, None]
    return value


# --- building ---------------------------------------------------------------------------------

def _exact_codes(exact: Callable, pixels: np.ndarray) -> np.ndarray:
    """``255 clip(exact(pixels))`` in float32 (not rounded)."""
    return np.clip(exact(pixels), 0.0, 1.0).astype(np.float32) * np.float32(CODE_MAX)


def _block_max(error: np.ndarray, axis: int, cells: int) -> np.ndarray:
    """Along ``axis`` of a fine-grid array (``2 cells + 1`` long), the largest of each cell's
    three points (``2 i, 2 i + 1, 2 i + 2``): ``cells`` long."""
    take = lambda o: np.take(error, np.arange(o, o + 2 * cells, 2), axis=axis)  # noqa: E731
    return np.maximum(np.maximum(take(0), take(1)), take(2))


#: Check points inside each cell besides the half grid's, as fractions of the cell: the
#: centres of its eight octants (each inside one of the six tetrahedra, near a corner).
INTERIOR_POINTS = tuple((a, b, c) for a in (0.25, 0.75) for b in (0.25, 0.75)
                        for c in (0.25, 0.75))
#: Pixels of the fine grid the guard sends to the exact transform at once (about).
_GUARD_BATCH = 1 << 19


def build(key: str, exact: Callable, layout: Layout = DEFAULT_LAYOUT) -> Table:
    """The table and its guard for the exact transform ``exact`` (pixels (n, 3) -> display).

    Nodes first (``N^3`` exact pixels), then the grid twice as fine (the check points) plane
    by plane, so that the build holds the table and a few planes, not ``8 N^3`` pixels."""
    cells, n = layout.cells, layout.nodes
    fine = 2 * cells + 1
    nodes = shaper_inverse(np.arange(n), layout).astype(np.float32)
    grid = np.stack(np.meshgrid(nodes, nodes, nodes, indexing="ij"), axis=-1).reshape(-1, 3)
    codes = _exact_codes(exact, grid).reshape(n, n, n, 3)
    del grid
    axis = shaper_inverse(np.arange(fine) / 2.0, layout).astype(np.float32)
    u = (np.arange(fine) / 2.0).astype(np.float32)
    gb, gc = np.meshgrid(axis, axis, indexing="ij")
    ub, uc = np.meshgrid(u, u, indexing="ij")
    plane_error = np.empty((fine, cells, cells), np.float32)   # per plane, per (j, k) cell
    step = max(1, _GUARD_BATCH // (fine * fine))
    for a0 in range(0, fine, step):
        a = np.arange(a0, min(a0 + step, fine))
        shape = (len(a), fine, fine)
        pts = np.stack([np.broadcast_to(axis[a][:, None, None], shape),
                        np.broadcast_to(gb, shape), np.broadcast_to(gc, shape)], -1)
        want = _exact_codes(exact, pts.reshape(-1, 3))
        coords = np.stack([np.broadcast_to(u[a][:, None, None], shape),
                           np.broadcast_to(ub, shape), np.broadcast_to(uc, shape)], -1)
        got = interpolate(codes, coords.reshape(-1, 3))
        error = np.abs(got - want).max(axis=-1).reshape(shape)
        plane_error[a] = _block_max(_block_max(error, 1, cells), 2, cells)
    error = _block_max(plane_error, 0, cells)           # each cell's 27 check points
    # and its interior points (away from the half grid, inside the six tetrahedra)
    cell_axis = np.arange(cells, dtype=np.float32)
    rows = max(1, _GUARD_BATCH // (cells * cells))
    for offset in INTERIOR_POINTS:
        for i0 in range(0, cells, rows):
            i = cell_axis[i0:i0 + rows]
            u3 = np.stack(np.meshgrid(i + np.float32(offset[0]), cell_axis + np.float32(offset[1]),
                                      cell_axis + np.float32(offset[2]), indexing="ij"), -1)
            u3 = u3.reshape(-1, 3)
            want = _exact_codes(exact, shaper_inverse(u3, layout).astype(np.float32))
            got = interpolate(codes, u3)
            e = np.abs(got - want).max(axis=-1).reshape(len(i), cells, cells)
            np.maximum(error[i0:i0 + rows], e, out=error[i0:i0 + rows])
    flagged = error > GUARD_CODES
    kept = float(error[~flagged].max()) if np.any(~flagged) else 0.0
    return Table(key, layout, codes, flagged, kept)


# --- caching ----------------------------------------------------------------------------------

_lock = threading.Lock()
_tables: dict[str, Table] = {}
_building: dict[str, threading.Lock] = {}


def cache_folder() -> Path:
    """Where built tables are kept: ``$LIGHTSTAGE_CACHE/display``, else the user's cache
    folder (``$XDG_CACHE_HOME`` or ``~/.cache``) ``/lightstage/display``."""
    root = os.environ.get(CACHE_ENV)
    if not root:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(base, "lightstage")
    return Path(root) / "display"


def table_key(processor_id: str, ocio_version: str, layout: Layout = DEFAULT_LAYOUT) -> str:
    """The cache key of the table of one exact processor (OCIO's cache ID of it)."""
    text = json.dumps([TABLE_FORMAT, ocio_version, processor_id, layout.cells_per_octave,
                       layout.low_octave, layout.high_octave, GUARD_CODES])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _stamp(key: str) -> str:
    return json.dumps({**writer.json_stamp(), "kind": "display-table", "key": key})


def _is_table_file(path: Path) -> bool:
    try:
        with np.load(path) as f:
            return json.loads(str(f["stamp"]))["kind"] == "display-table"
    except Exception:
        return False


def _load(path: Path, key: str, layout: Layout) -> Table | None:
    """The table kept at ``path``; None (and a warning) if it is absent, damaged or not it."""
    try:
        with np.load(path) as f:
            if json.loads(str(f["stamp"])).get("key") != key:
                log.warning("%s: not the display table it is named for; building it again",
                            path)
                return None
            codes, flagged = f["codes"], f["flagged"]
            kept = float(f["kept_error"])
    except FileNotFoundError:
        return None
    except Exception as e:
        log.warning("%s: unreadable display table (%s); building it again", path, e)
        return None
    n, c = layout.nodes, layout.cells
    if (codes.shape != (n, n, n, 3) or codes.dtype != np.float32
            or flagged.shape != (c, c, c) or flagged.dtype != np.bool_
            or not np.all(np.isfinite(codes))):
        log.warning("%s: display table of the wrong shape; building it again", path)
        return None
    return Table(key, layout, codes, flagged, kept)


def _save(path: Path, tab: Table) -> None:
    try:
        with writer.file_output(path, ours=_is_table_file) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, stamp=np.array(_stamp(tab.key)), codes=tab.codes,
                         flagged=tab.flagged, kept_error=np.array(tab.kept_error))
    except Exception as e:                               # a cache: never fatal
        log.warning("could not keep the display table in %s: %s", path, e)


def table(key: str, exact: Callable[[np.ndarray], np.ndarray],
          layout: Layout = DEFAULT_LAYOUT) -> Table:
    """The table of the exact transform ``exact`` (pixels ``(n, 3)`` float32 -> display
    values), cached under ``key`` (:func:`table_key`) in memory and on disk; built once
    (threads asking for the same key meanwhile wait for it)."""
    with _lock:
        found = _tables.get(key)
        if found is not None:
            return found
        building = _building.setdefault(key, threading.Lock())
    with building:
        with _lock:
            found = _tables.get(key)
        if found is not None:
            return found
        path = cache_folder() / f"{key}.npz"
        found = _load(path, key, layout)
        if found is None:
            log.info("building the display table of this view (once; kept in %s)", path)
            t0 = time.perf_counter()
            found = build(key, exact, layout)
            log.info("display table built in %.1f s (%d^3 nodes, %.2f%% of cells exact)",
                     time.perf_counter() - t0, layout.nodes, 100 * found.flagged_fraction)
            _save(path, found)
        with _lock:
            _tables[key] = found
        return found


# --- applying ---------------------------------------------------------------------------------

#: From this many pixels on, :func:`codes` runs on numba's threads.
_PARALLEL_PIXELS = 16384


def codes(tab: Table, pixels, exact: Callable[[np.ndarray], np.ndarray],
          counts: dict | None = None) -> np.ndarray:
    """8-bit display codes ``(..., 3)`` uint8 of ``pixels (..., 3)`` through ``tab``; pixels
    the table does not cover go through ``exact``. ``counts``, if given, gets ``"exact"``: how
    many pixels did."""
    pixels = np.asarray(pixels, dtype=np.float32)
    if pixels.shape[-1:] != (3,):
        raise ValueError(f"pixels must have 3 channels in the last axis, got {pixels.shape}")
    flat = np.ascontiguousarray(pixels.reshape(-1, 3))
    out = np.empty(flat.shape, np.uint8)
    need = np.empty(len(flat), np.uint8)
    if len(flat):
        kernel = _codes_kernel if len(flat) >= _PARALLEL_PIXELS else _codes_serial
        kernel(flat, flat.view(np.int32), tab.codes.reshape(-1),
                      tab.flagged.reshape(-1).view(np.uint8), tab.layout.ints(),
                      tab.layout.floats(), out, need)
    rows = np.flatnonzero(need)
    if len(rows):
        out[rows] = exact_codes(exact(flat[rows]))
    if counts is not None:
        counts["exact"] = len(rows)
    return out.reshape(pixels.shape)


def exact_codes(display_values: np.ndarray) -> np.ndarray:
    """8-bit codes of exact display values: ``floor(255 clip(v) + 1/2)`` (NaN gives 0)."""
    v = np.clip(np.nan_to_num(np.asarray(display_values, np.float32), nan=0.0), 0.0, 1.0)
    return np.floor(v * np.float32(CODE_MAX) + np.float32(0.5)).astype(np.uint8)
