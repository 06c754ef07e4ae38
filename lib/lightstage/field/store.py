"""The reflectance field store: per camera, every pixel's reflectance function, on disk.

A FIELD is a Zarr v3 group (a directory)::

    FIELD/zarr.json                  attributes: format, version, light basis, light colour,
                                     cameras, tile size, provenance, geometry
    FIELD/geometry/<mesh>            a copy of the capture's geometry
    FIELD/<camera>/zarr.json         attributes: the (undistorted) camera, colour space, lights
                                     declared invalid and flagged at ingest
    FIELD/<camera>/reflectance       float32 (H, W, n_lights, 3), one chunk per pixel tile
                                     (T, T, n_lights, 3), uncompressed by default so that
                                     relighting streams it at memory speed
    FIELD/<camera>/valid             bool (n_lights,): lights usable for analysis
    FIELD/<camera>/mask              bool (H, W): the subject
    FIELD/<camera>/maps/<name>       per-pixel results (analysis: normal, albedo, ...), tiled
    FIELD/<camera>/done/<ty>_<tx>    marker files: tiles completely written (for resuming)
    FIELD/<camera>/integrity.json    every chunk written: its size and sha256 (see below)

Integrity: when a field is committed (and after analysis writes its maps) every chunk file of
a camera's arrays is recorded in ``<camera>/integrity.json`` with its size and sha256. Every
read checks that the chunks it needs which are recorded are present and of their recorded size
(a stat per chunk: cheap enough for streaming relights) and raises :class:`FieldError` naming
the chunk file otherwise; a chunk that was never written (a tile of fill values, outside the
subject) reads as zeros. :meth:`ReflectanceField.verify` checks the checksums too. Fields
written before the record existed still open, with a warning that they carry no checksums.

Reading is lazy, tile by tile: memory is bounded by the tile size, not the capture size.
After ingest the field is "as if lit by white light" (the light colour is divided out), in the
camera's scene-linear colour space, with the spec's radiometric convention.
"""

from __future__ import annotations

import json
import logging
import mmap
import os
import shutil
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightstage.core import writer
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.errors import FieldError

FORMAT = "lightstage-field"
def _zarr():
    """The zarr module, imported when a field is first opened or written (the readers of a
    published asset, such as ``lightstage render``, import this module for its tiles and never
    pay for zarr's import)."""
    import zarr
    return zarr


#: The field's format version, in its ``zarr.json`` attributes (``version``) and its writer
#: marker; a reader refuses another version, naming both.
VERSION = 1
#: core.writer's marker kind of an ingested field (a clothing field has its own).
OUTPUT_KIND = "field"
DEFAULT_TILE = 32
#: a camera's record of its written chunks (sizes and sha256), beside its zarr.json
INTEGRITY = "integrity.json"
#: the share of physical memory a field's kept mappings may hold (:meth:`ReflectanceField.keep_mapped`)
KEPT_MAPPINGS_SHARE = 0.25

log = logging.getLogger(__name__)
_WARNED: set[str] = set()      # fields warned about (once per process) for carrying no record


@dataclass(frozen=True)
class Tile:
    """A pixel tile: index ``(ty, tx)`` in the tile grid and its pixel bounds."""

    ty: int
    tx: int
    y0: int
    y1: int
    x0: int
    x1: int

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y1), slice(self.x0, self.x1)

    @property
    def shape(self) -> tuple[int, int]:
        return self.y1 - self.y0, self.x1 - self.x0

    @property
    def key(self) -> str:
        return f"{self.ty}_{self.tx}"


def tile_grid(height: int, width: int, tile: int) -> list[Tile]:
    """Row-major tiles covering an ``height x width`` image."""
    out = []
    for ty, y0 in enumerate(range(0, height, tile)):
        for tx, x0 in enumerate(range(0, width, tile)):
            out.append(Tile(ty, tx, y0, min(height, y0 + tile), x0, min(width, x0 + tile)))
    return out


class ReflectanceField:
    """A reflectance field store opened for reading or being written.

    Use :meth:`open` to read one, :meth:`create` to write one (written aside by
    :mod:`lightstage.core.writer` and swapped in by :meth:`commit`, so that a failure leaves any
    previous field untouched).
    """

    def __init__(self, path: Path, group: zarr.Group, output: writer.FolderOutput | None = None):
        self.path = Path(path)
        self._group = group
        self._output = output
        attrs = dict(group.attrs)
        self.basis = LightBasis.from_dict(attrs["basis"])
        self.tile = int(attrs["tile"])
        self._cameras: dict[str, Camera] = {}
        self._integrity: dict[str, dict | None] = {}
        self._kept: OrderedDict = OrderedDict()   # (camera, ty, tx) -> (mapped chunk, bytes)
        self._kept_bytes = 0
        self._kept_budget = 0
        self._kept_lock = threading.Lock()
        for name in attrs.get("cameras", []):
            try:
                self._cameras[name] = Camera.from_dict(dict(group[name].attrs)["camera"])
            except Exception as e:   # a damaged or missing camera zarr.json
                raise FieldError(self.path / name / "zarr.json",
                                 f"cannot read camera {name!r}: {e}") from None

    # -- opening and creating ------------------------------------------------------------------
    @classmethod
    def open(cls, path, mode: str = "r") -> "ReflectanceField":
        """Open an existing field (``mode`` ``r`` or ``r+`` to add analysis results)."""
        path = Path(path)
        if not (path / "zarr.json").is_file():
            raise FieldError(path, "not a reflectance field (no zarr.json); run "
                             "'lightstage ingest' first")
        try:
            group = _zarr().open_group(str(path), mode=mode, zarr_format=3)
        except Exception as e:  # zarr raises several types for corrupt metadata
            raise FieldError(path, f"cannot open field: {e}") from None
        attrs = dict(group.attrs)
        if attrs.get("format") != FORMAT:
            raise FieldError(path, f"format is {attrs.get('format')!r}, not {FORMAT!r}")
        if attrs.get("version") != VERSION:
            raise FieldError(path, f"field format version {attrs.get('version')}; this "
                             f"lightstage reads version {VERSION} (ingest the capture again)")
        if not attrs.get("complete", False):
            raise FieldError(path, "field is incomplete (an interrupted ingest?)")
        field = cls(path, group)
        unrecorded = [n for n in field.cameras if field._index(n) is None]
        if unrecorded and str(path.resolve()) not in _WARNED:
            _WARNED.add(str(path.resolve()))
            log.warning("%s: written before integrity records (camera(s) %s): its chunks carry "
                        "no sizes or checksums, missing chunks cannot be told from empty tiles",
                        path, ", ".join(unrecorded))
        return field

    @classmethod
    def create(cls, path, basis: LightBasis, *, tile: int = DEFAULT_TILE,
               light_color=(1.0, 1.0, 1.0), provenance: dict | None = None,
               in_place: bool = False, inputs=(), kind: str = OUTPUT_KIND
               ) -> "ReflectanceField":
        """Start writing a new field for ``path``.

        Unless ``in_place``, it is written aside (:func:`lightstage.core.writer.folder_output`:
        ``path`` must be absent or a field of this ``kind`` this tool wrote, and neither one of
        ``inputs`` nor around one) and only :meth:`commit` swaps it in.
        ``in_place`` writes at ``path`` directly (the pipeline's resumable work store).
        """
        final = Path(path)
        output = None
        if in_place:
            final.parent.mkdir(parents=True, exist_ok=True)
            target = final
        else:
            output = writer.folder_output(final, inputs=inputs, kind=kind,
                                          format_version=VERSION)
            target = output.path
        group = _zarr().open_group(str(target), mode="a" if in_place else "w", zarr_format=3)
        if "format" not in group.attrs:
            group.attrs.update({
                "format": FORMAT, "version": VERSION, "complete": False,
                "basis": basis.to_dict(), "tile": int(tile),
                "light_color_divided": [float(c) for c in light_color],
                "provenance": provenance or {}, "cameras": [], "geometry": None,
            })
        return cls(target, group, output)

    def commit(self) -> Path:
        """Mark the field complete and swap it in; returns its final path."""
        # re-read first: other handles (the plan's steps) may have written attributes since
        self._group = _zarr().open_group(str(self.path), mode="r+", zarr_format=3)
        for name in self._group.attrs.get("cameras", []):
            self.record_integrity(name)
        self._group.attrs["complete"] = True
        if self._output is None:
            return self.path
        final = self._output.commit()
        self.path = final
        self._output = None
        self._group = _zarr().open_group(str(final), mode="r+", zarr_format=3)
        return final

    def discard(self) -> None:
        """Remove a field that is being written aside (after a failure)."""
        if self._output is not None:
            self._output.discard()

    # -- cameras -------------------------------------------------------------------------------
    def add_camera(self, camera: Camera, *, color_space: str, declared_invalid=(),
                   source: dict | None = None) -> None:
        """Create a camera's arrays (reflectance, validity, mask)."""
        name = camera.name
        if name in self._group:
            g = self._group[name]
        else:
            g = self._group.create_group(name)
            n = len(self.basis)
            g.create_array("reflectance", shape=(camera.height, camera.width, n, 3),
                           chunks=(self.tile, self.tile, n, 3), dtype="float32",
                           compressors=None, fill_value=0.0,
                           dimension_names=("y", "x", "light", "rgb"))
            g.create_array("valid", shape=(n,), chunks=(n,), dtype="bool", fill_value=True)
            g.create_array("mask", shape=(camera.height, camera.width),
                           chunks=(self.tile, self.tile), dtype="bool", fill_value=False)
        g.attrs.update({"camera": camera.to_dict(), "color_space": color_space,
                        "declared_invalid": [int(i) for i in declared_invalid],
                        "flagged": {}, "source": source or {}})
        if name not in self._cameras:
            self._group.attrs["cameras"] = list(self._group.attrs["cameras"]) + [name]
        self._cameras[name] = camera

    @property
    def cameras(self) -> list[str]:
        return list(self._cameras)

    def camera(self, name: str) -> Camera:
        if name not in self._cameras:
            raise FieldError(self.path, f"no camera named {name!r} (cameras: "
                             f"{', '.join(self._cameras)})")
        return self._cameras[name]

    def camera_attrs(self, name: str) -> dict:
        self.camera(name)
        return dict(self._group[name].attrs)

    def color_space(self, name: str) -> str:
        return self.camera_attrs(name)["color_space"]

    @property
    def attrs(self) -> dict:
        return dict(self._group.attrs)

    def set_attrs(self, **values) -> None:
        """Set field-level attributes (e.g. ``kind="clothing"``, see lightstage.relight.clothing)."""
        self._group.attrs.update(values)

    def set_camera_attrs(self, name: str, **values) -> None:
        self.camera(name)
        self._group[name].attrs.update(values)

    # -- tiles ---------------------------------------------------------------------------------
    def tiles(self, name: str) -> list[Tile]:
        cam = self.camera(name)
        return tile_grid(cam.height, cam.width, self.tile)

    def _array(self, name: str, key: str):
        self.camera(name)
        try:
            return self._group[name][key]
        except KeyError:
            raise FieldError(self.path, f"camera {name!r} has no {key!r} (run the step that "
                             "writes it)") from None
        except Exception as e:   # a damaged array zarr.json
            raise FieldError(self.path / name / key / "zarr.json",
                             f"cannot open array: {e}") from None

    def read_tile(self, name: str, tile: Tile) -> np.ndarray:
        """Reflectance functions of a tile, ``float32 (h, w, n_lights, 3)``."""
        arr = self._array(name, "reflectance")
        return self._read(name, "reflectance", arr, (slice(tile.y0, tile.y1),
                                                     slice(tile.x0, tile.x1)))

    # -- integrity -----------------------------------------------------------------------------
    def _index(self, name: str) -> dict | None:
        """The camera's record of written chunks ``{array: {chunk key: [size, sha256]}}``, or
        None for a field written before the record existed (cached)."""
        if name not in self._integrity:
            p = self.path / name / INTEGRITY
            if not p.exists():
                self._integrity[name] = None
            else:
                try:
                    doc = json.loads(p.read_text())
                    arrays = doc["arrays"]
                    if not isinstance(arrays, dict) or not all(
                            isinstance(v, dict) for v in arrays.values()):
                        raise ValueError("'arrays' is not a mapping of mappings")
                except Exception as e:
                    raise FieldError(p, f"damaged integrity record: {e}") from None
                self._integrity[name] = arrays
        return self._integrity[name]

    def record_integrity(self, name: str, arrays=None) -> None:
        """Record the size and sha256 of every chunk file of the camera's arrays (``arrays``:
        relative array paths or prefixes such as ``"maps"`` to re-record, keeping the others; None:
        all of them) in ``<camera>/integrity.json``."""
        cam_dir = self.path / name
        old = {} if arrays is None else dict(self._read_index_file(name) or {})
        found = {}
        for meta in sorted(cam_dir.rglob("zarr.json")):
            rel = meta.parent.relative_to(cam_dir).as_posix()
            if rel == "." or not (meta.parent / "c").is_dir() and not _is_array(meta):
                continue
            if arrays is not None and not any(rel == a or rel.startswith(a + "/")
                                              for a in arrays):
                continue
            chunks = {}
            c = meta.parent / "c"
            if c.is_dir():
                for f in sorted(c.rglob("*")):
                    if f.is_file():
                        chunks[f.relative_to(c).as_posix()] = [f.stat().st_size,
                                                               writer.file_sha256(f)]
            found[rel] = chunks
        if arrays is not None:
            for rel in list(old):
                if any(rel == a or rel.startswith(a + "/") for a in arrays):
                    del old[rel]
        old.update(found)
        tmp = cam_dir / (INTEGRITY + ".tmp")
        tmp.write_text(json.dumps({"version": 1, "hash": "sha256", "arrays": old},
                                  sort_keys=True))
        os.replace(tmp, cam_dir / INTEGRITY)
        self._integrity.pop(name, None)

    def check_sizes(self, name: str, skip=()) -> None:
        """Every recorded chunk of the camera's arrays present and of its recorded size (a stat
        each), else FieldError naming the first bad one; arrays under a prefix in ``skip`` are
        not checked. A step that replaces results (analysis its maps) checks its inputs so
        first, so that damaged input is refused before anything earlier is replaced."""
        index = self._index(name)
        for rel, chunks in sorted((index or {}).items()):
            if any(rel == p or rel.startswith(p + "/") for p in skip):
                continue
            self._array(name, rel)              # its metadata readable
            base = self.path / name / rel / "c"
            for ck, entry in sorted(chunks.items()):
                _check_size(base / ck, entry[0])

    def _read_index_file(self, name: str):
        try:
            return self._index(name)
        except FieldError:
            return None

    def _check_chunks(self, name: str, key: str, arr, region) -> None:
        """Every recorded chunk of ``region`` (a tuple of slices over the first axes) is
        present and of its recorded size, else FieldError naming the chunk file."""
        index = self._index(name)
        if index is None:
            return
        recorded = index.get(key)
        if recorded is None:
            return          # an array made after the record (being written): nothing to check
        ranges = []
        for axis, n in enumerate(arr.shape):
            csize = arr.chunks[axis]
            sl = region[axis] if axis < len(region) else slice(None)
            start, stop, _ = sl.indices(n)
            if stop <= start:
                return
            ranges.append(range(start // csize, (stop - 1) // csize + 1))
        base = self.path / name / key / "c"
        for coords in np.ndindex(*[len(r) for r in ranges]):
            ck = "/".join(str(r[i]) for r, i in zip(ranges, coords))
            entry = recorded.get(ck)
            if entry is None:
                continue    # never written: fill values
            _check_size(base / ck, entry[0])

    def _read(self, name: str, key: str, arr, region) -> np.ndarray:
        self._check_chunks(name, key, arr, region)
        try:
            return np.asarray(arr[region])
        except Exception as e:   # a damaged chunk zarr cannot decode
            raise FieldError(self.path / name / key, f"cannot read chunk data: {e}") from None

    def verify(self) -> list[str]:
        """Check every recorded chunk of every camera: present, of its size and its sha256.
        Raises FieldError naming the first bad chunk; returns warnings (no record)."""
        warnings = []
        for name in self.cameras:
            index = self._index(name)
            if index is None:
                warnings.append(f"camera {name!r}: no integrity record (written before it "
                                "existed): no checksums to check")
                continue
            for key, chunks in sorted(index.items()):
                base = self.path / name / key / "c"
                for ck, (size, digest) in sorted(chunks.items()):
                    _check_size(base / ck, size)
                    if writer.file_sha256(base / ck) != digest:
                        raise FieldError(base / ck, "chunk checksum mismatch (sha256): the "
                                                    "file was changed or damaged")
        return warnings

    def keep_mapped(self, budget: int | None = None) -> None:
        """Keep the chunks :meth:`tile_view` maps between reads, up to ``budget`` bytes
        (default :data:`KEPT_MAPPINGS_SHARE` of physical memory; 0: none), the least recently
        read dropped first. For a session that reads the same field again and again (a
        turntable, the viewer): mapping a chunk afresh (page tables filled, then torn down)
        cost up to three times reading it here, so a kept chunk is read at memory speed. Off by
        default: a pipeline task reads each chunk once, and kept mappings count towards its
        resident size; and drop them (``keep_mapped(0)``) when the session is over: with a
        camera's 2.6 GiB still mapped, other memory-bound work in the process ran slower
        (the compressed relight of bench_relight at 0.6 of its rate). The chunks are the
        field's committed, read-only files."""
        if budget is None:
            budget = int(KEPT_MAPPINGS_SHARE * os.sysconf("SC_PAGE_SIZE")
                         * os.sysconf("SC_PHYS_PAGES"))
        with self._kept_lock:
            self._kept_budget = max(int(budget), 0)
            self._trim_kept()

    def _trim_kept(self) -> None:
        while self._kept and self._kept_bytes > self._kept_budget:
            _, (_, size) = self._kept.popitem(last=False)
            self._kept_bytes -= size

    def tile_view(self, name: str, tile: Tile) -> np.ndarray:
        """Like :meth:`read_tile`, without a copy where possible: an uncompressed chunk is
        memory-mapped straight from its file (the Zarr v3 ``bytes`` codec stores a chunk as
        raw little-endian values, edge chunks padded to the full chunk shape); kept between
        reads after :meth:`keep_mapped`."""
        key = (name, tile.ty, tile.tx)
        if self._kept_budget:
            with self._kept_lock:
                kept = self._kept.get(key)
            # a kept chunk's file that changed size since (truncated: reading its mapping past
            # the end would be a SIGBUS) is dropped, then mapped and checked afresh below
            if kept is not None:
                same = _size_or_none(self._chunk_path(name, tile)) == kept[1]
                with self._kept_lock:
                    if key in self._kept:
                        if same:
                            self._kept.move_to_end(key)
                        else:
                            self._kept_bytes -= self._kept.pop(key)[1]
                if same:
                    return kept[0]
        arr, raw = self._reflectance(name)
        if raw:
            chunk = self._chunk_path(name, tile)
            h, w = tile.shape
            expected = int(np.prod(arr.chunks)) * 4
            index = self._index(name)
            entry = None if index is None else index.get("reflectance", {}).get(
                f"{tile.ty}/{tile.tx}/0/0")
            if entry is not None:
                expected = entry[0]
            try:
                size = os.stat(chunk).st_size
            except FileNotFoundError:
                if entry is not None:
                    raise FieldError(chunk, f"chunk missing (recorded as written, {expected} "
                                            "bytes): the field is damaged") from None
                # Zarr writes no chunk that holds only the fill value (0): an empty tile
                return np.zeros((h, w) + tuple(arr.shape[2:]), np.float32)
            if size != expected or size != int(np.prod(arr.chunks)) * 4:
                raise FieldError(chunk, f"chunk is {size} bytes, expected {expected}: the "
                                        "field is damaged (truncated or extended)")
            view = _map_chunk(chunk, arr.chunks)[:h, :w]
            if self._kept_budget:
                with self._kept_lock:
                    if key not in self._kept:
                        self._kept[key] = (view, size)
                        self._kept_bytes += size
                        self._trim_kept()
            return view
        return self.read_tile(name, tile)

    def tile_is_empty(self, name: str, tile: Tile) -> bool:
        """Whether a tile holds only zeros (no chunk was written for it), when the store says
        so cheaply (uncompressed chunks); False when it cannot tell."""
        _, raw = self._reflectance(name)
        if not raw or self._chunk_path(name, tile).is_file():
            return False
        index = self._index(name)
        if index is not None and f"{tile.ty}/{tile.tx}/0/0" in index.get("reflectance", {}):
            raise FieldError(self._chunk_path(name, tile), "chunk missing (recorded as "
                                                           "written): the field is damaged")
        return True

    def _chunk_path(self, name: str, tile: Tile) -> Path:
        return self.path / name / "reflectance" / "c" / str(tile.ty) / str(tile.tx) / "0" / "0"

    def _reflectance(self, name: str):
        """The camera's reflectance array and whether its chunks are raw bytes (cached)."""
        cache = self.__dict__.setdefault("_reflectance_cache", {})
        if name not in cache:
            arr = self._array(name, "reflectance")
            cache[name] = (arr, _is_raw(arr))
        return cache[name]

    def write_tile(self, name: str, tile: Tile, data: np.ndarray) -> None:
        arr = self._array(name, "reflectance")
        arr[tile.y0:tile.y1, tile.x0:tile.x1] = np.asarray(data, dtype=np.float32)

    def mark_done(self, name: str, tile: Tile, step: str = "ingest") -> None:
        d = self.path / name / "done" / step
        d.mkdir(parents=True, exist_ok=True)
        (d / tile.key).touch()

    # -- per-camera arrays ---------------------------------------------------------------------
    def valid(self, name: str) -> np.ndarray:
        """Lights usable for analysis (not declared invalid, no flare, no bar)."""
        return self._read(name, "valid", self._array(name, "valid"), (slice(None),))

    def set_valid(self, name: str, valid: np.ndarray) -> None:
        self._array(name, "valid")[:] = np.asarray(valid, dtype=bool)

    def mask(self, name: str) -> np.ndarray:
        return self._read(name, "mask", self._array(name, "mask"), (slice(None), slice(None)))

    def write_mask(self, name: str, tile: Tile, mask: np.ndarray) -> None:
        self._array(name, "mask")[tile.y0:tile.y1, tile.x0:tile.x1] = mask

    # -- maps (analysis results and other per-pixel arrays) ------------------------------------
    def create_map(self, name: str, key: str, channels: tuple[int, ...] = (),
                   dtype: str = "float32", fill_value=0, compress: bool = True) -> None:
        """A per-pixel array ``(H, W, *channels)`` under ``<camera>/maps/<key>``, tiled like the
        reflectance. An earlier map of that name is replaced in one step (the new, empty array
        made aside and swapped in by :func:`lightstage.core.writer.replace_piece`): a reader
        sees the old map or the new one, never none."""
        cam = self.camera(name)
        g = self._group[name]
        if "maps" not in g:
            g.create_group("maps")
        with writer.replace_piece(self.path / name / "maps" / key) as tmp:
            _zarr().create_array(str(tmp), shape=(cam.height, cam.width) + tuple(channels),
                              chunks=(self.tile, self.tile) + tuple(channels), dtype=dtype,
                              fill_value=fill_value, compressors="auto" if compress else None,
                              zarr_format=3)
        if (self.path / name / INTEGRITY).exists():     # the old map's chunks are gone
            self.record_integrity(name, arrays=[f"maps/{key}"])

    def has_map(self, name: str, key: str) -> bool:
        g = self._group[name]
        if (self.path / name / "maps" / key / "zarr.json").is_file():
            self._map(name, key)            # present: a damaged one is an error, not absent
            return True
        return "maps" in g and key in g["maps"]

    def write_map(self, name: str, key: str, tile: Tile | None, data: np.ndarray) -> None:
        arr = self._map(name, key)
        if tile is None:
            arr[:] = data
        else:
            arr[tile.y0:tile.y1, tile.x0:tile.x1] = data

    def read_map(self, name: str, key: str, tile: Tile | None = None) -> np.ndarray:
        arr = self._map(name, key)
        region = ((slice(None), slice(None)) if tile is None
                  else (slice(tile.y0, tile.y1), slice(tile.x0, tile.x1)))
        return self._read(name, f"maps/{key}", arr, region)

    def _map(self, name: str, key: str):
        self.camera(name)
        g = self._group[name]
        try:
            if "maps" not in g or key not in g["maps"]:
                raise FieldError(self.path, f"camera {name!r} has no map {key!r} (run "
                                 "'lightstage analyze' first)")
            return g["maps"][key]
        except FieldError:
            raise
        except Exception as e:   # a damaged array zarr.json
            raise FieldError(self.path / name / "maps" / key / "zarr.json",
                             f"cannot open array: {e}") from None

    # -- geometry ------------------------------------------------------------------------------
    def set_geometry(self, source: Path) -> None:
        """Copy the capture's mesh into the field."""
        d = self.path / "geometry"
        d.mkdir(exist_ok=True)
        shutil.copy2(source, d / source.name)
        self._group.attrs["geometry"] = f"geometry/{source.name}"

    @property
    def geometry_path(self) -> Path | None:
        rel = self._group.attrs.get("geometry")
        return None if not rel else self.path / rel

    def summary(self) -> str:
        lines = [f"{self.path}: {len(self.basis)} lights "
                 f"({'grid %dx%d' % self.basis.grid if self.basis.grid else 'scattered'}), "
                 f"tile {self.tile}"]
        for name in self.cameras:
            cam = self.camera(name)
            a = self.camera_attrs(name)
            flagged = a.get("flagged", {})
            lines.append(f"  {name}: {cam.width}x{cam.height}, {a['color_space']}, "
                         f"invalid {len(a.get('declared_invalid', []))} declared, "
                         + ", ".join(f"{len(v)} {k}" for k, v in flagged.items()))
        return "\n".join(lines)


def _map_chunk(path: Path, shape) -> np.ndarray:
    """A read-only float32 view of a raw chunk file, its pages read in at once (MAP_POPULATE,
    faster than faulting them in one by one) where the platform has it."""
    flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
    with open(path, "rb") as f:
        m = mmap.mmap(f.fileno(), 0, flags=flags, prot=mmap.PROT_READ)
    return np.frombuffer(m, dtype="<f4").reshape(shape)


def _size_or_none(path: Path) -> int | None:
    try:
        return os.stat(path).st_size
    except FileNotFoundError:
        return None


def _check_size(path: Path, size: int) -> None:
    try:
        actual = os.stat(path).st_size
    except FileNotFoundError:
        raise FieldError(path, f"chunk missing (recorded as written, {size} bytes): the "
                               "field is damaged") from None
    if actual != size:
        raise FieldError(path, f"chunk is {actual} bytes, recorded as {size}: the field is "
                               "damaged (truncated or extended)")


def _is_array(meta: Path) -> bool:
    try:
        return json.loads(meta.read_text()).get("node_type") == "array"
    except Exception:
        return False


def _is_raw(arr) -> bool:
    """Whether an array's chunks are stored as plain little-endian bytes (no compression)."""
    from zarr.codecs import BytesCodec
    codecs = getattr(arr.metadata, "codecs", ())
    return (len(codecs) == 1 and isinstance(codecs[0], BytesCodec)
            and getattr(codecs[0].endian, "value", "little") == "little")
