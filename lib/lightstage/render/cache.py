"""The render cache: what the renderer makes of a face asset that depends on neither the view
nor the lighting, kept on disk between processes, as a renderer keeps its converted textures
(Arnold's auto-tx, RenderMan's ``.tex``): a farm runs one process a frame, and each would
otherwise decode the same specular lobes and build the same slope operators again.

What it holds (:class:`lightstage.render.renderer.FaceAsset` decides, the entries are named
by it): per layer and compression tile the specular lobes (:func:`.shading.lobe_samples`) and
the reduced chroma-shift slope operators (:func:`.shading.reduce_operator`), per layer its
components' 8-bit codes (:class:`lightstage.asset.relight_kernel.CodedComponent`) and packed
shadow maps, and the asset's texel geometry and light table (:func:`.shading.light_lookup`).
``lightstage cache ASSET`` makes every entry of an asset at once
(:meth:`~lightstage.render.renderer.FaceAsset.fill_cache`). Each is exactly what the
renderer would compute (the same arrays, so the same pixels), stored uncompressed and mapped
by the processes that use it (copy-on-write: nothing written back).

Where: ``$LIGHTSTAGE_RENDER_CACHE``, else ``$XDG_CACHE_HOME/lightstage/render``, else
``~/.cache/lightstage/render`` (:func:`default_root`). An asset's entries lie in
``ROOT/<key>/``, ``key`` a sha256 of :data:`FORMAT`, the renderer's parameters (the code that
makes the entries) and every file of the asset's version (its real path, size and
modification time): a changed file, or other code, gives another folder, never a stale entry.
An entry is a folder of ``.npy`` files and ``entry.json`` (what it holds), written in a
temporary folder beside it and renamed into place, so a reader sees a whole entry or none; of
two processes writing the same entry, the first rename stands. A damaged entry (a file
missing, truncated or of another shape than ``entry.json`` says) is never read as zeros: it is
logged as a warning naming it, removed, and made again. The cache only ever deletes what it
wrote (the folders of its keys, each naming the asset's version folder in ``asset.json``):
when the first entry under a new key is written, the older keys of the same version folder
go (another version of the asset keeps its own). The whole cache
folder may be deleted at any time; it is made again as the renderer needs it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from lightstage.core.log import get_logger

log = get_logger(__name__)

#: The layout of an entry; raised when it changes (older folders are then not read).
FORMAT = 1
#: The environment variable naming the cache folder (``off``: no cache).
ENVIRONMENT = "LIGHTSTAGE_RENDER_CACHE"
#: An entry's description file.
ENTRY = "entry.json"
#: The file of a key's folder naming the asset it was made from.
OWNER = "asset.json"


def default_root() -> Path | None:
    """The cache folder: ``$LIGHTSTAGE_RENDER_CACHE`` (None when it is ``off``), else
    ``$XDG_CACHE_HOME/lightstage/render``, else ``~/.cache/lightstage/render``."""
    named = os.environ.get(ENVIRONMENT)
    if named:
        return None if named.strip().lower() == "off" else Path(named).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "lightstage" / "render"


def asset_key(files, parameters: dict) -> str:
    """The key of an asset's entries: sha256 of :data:`FORMAT`, ``parameters`` (the
    renderer's settings the entries depend on, JSON-able) and each of ``files`` (the paths
    the renderer reads) with its size and modification time (a missing file: none)."""
    h = hashlib.sha256()
    h.update(json.dumps({"format": FORMAT, "parameters": parameters}, sort_keys=True).encode())
    for path in sorted({os.path.realpath(p) for p in files if p is not None}):
        try:                                    # each file once, however it was named
            st = os.stat(path)
            stamp = f"{st.st_size} {st.st_mtime_ns}"
        except OSError:
            stamp = "missing"
        h.update(f"\n{path} {stamp}".encode())
    return h.hexdigest()


class RenderCache:
    """An asset's entries in a cache folder.

    root:   the cache folder (:func:`default_root`)
    key:    the asset's key (:func:`asset_key`): its entries lie in ``root / key``
    asset:  what the entries are made from (the asset's version folder), recorded in
            ``root / key / OWNER`` when the first entry is written; the folders of other keys
            recording the same (made from its earlier files, or by other code) are removed
            then: they would never be read. Another version of the asset is another owner:
            a shot that still references it keeps its entries
    """

    def __init__(self, root: Path, key: str, asset: Path | None = None):
        self.root = Path(root)
        self.key = key
        self.folder = self.root / key
        self.asset = None if asset is None else os.path.realpath(asset)
        self.hits = 0
        self.misses = 0
        self._warned = False
        self._claimed = False

    @property
    def failed(self) -> bool:
        """Whether an entry could not be written (the folder not writable, the disk full)."""
        return self._warned

    def _claim(self) -> None:
        """Make the key's folder, record its asset, and remove the stale folders of the same
        asset (entries of this cache only: folders with an :data:`OWNER` naming it)."""
        if self._claimed:
            return
        self._claimed = True
        if not self.folder.is_dir():
            log.info("render cache: writing %s's entries under %s", self.asset or "the asset",
                     self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.asset is None:
            return
        owner = self.folder / OWNER
        if not owner.is_file():
            tmp = self.folder / f".{OWNER}.{uuid.uuid4().hex[:12]}.tmp"
            tmp.write_text(json.dumps({"asset": self.asset}))
            os.replace(tmp, owner)
        for other in self.root.iterdir():
            if other == self.folder or not (other / OWNER).is_file():
                continue
            try:
                stale = json.loads((other / OWNER).read_text()).get("asset") == self.asset
            except (OSError, ValueError, AttributeError):
                continue
            if stale:
                log.info("render cache: removing %s (made from earlier files of %s, or by "
                         "other code)", other, self.asset)
                shutil.rmtree(other, ignore_errors=True)

    def _entry(self, name: str) -> Path:
        return self.folder / name

    def load(self, name: str) -> tuple[dict, dict] | None:
        """Entry ``name``'s arrays (mapped copy-on-write) and its ``meta`` dict, or None when it
        is not there (or was damaged: then logged, removed, and None)."""
        folder = self._entry(name)
        described = folder / ENTRY
        if not described.is_file():
            self.misses += 1
            return None
        try:
            entry = json.loads(described.read_text())
            arrays = {}
            for key, (dtype, shape) in entry["arrays"].items():
                # copy-on-write: the pages are the file's, shared by every process that
                # maps it, and the kernels see ordinary (writeable) arrays
                a = np.load(folder / f"{key}.npy", mmap_mode="c",
                            allow_pickle=False).view(np.ndarray)
                if a.dtype != np.dtype(dtype) or list(a.shape) != list(shape):
                    raise ValueError(f"{key}.npy is {a.dtype} {list(a.shape)}, the entry "
                                     f"says {dtype} {list(shape)}")
                arrays[key] = a
        except Exception as e:                  # damaged: never read as zeros
            log.warning("render cache entry %s is damaged (%s); removed, made again", folder,
                        str(e).splitlines()[0] if str(e) else type(e).__name__)
            shutil.rmtree(folder, ignore_errors=True)
            self.misses += 1
            return None
        self.hits += 1
        return arrays, entry.get("meta", {})

    def save(self, name: str, arrays: dict, meta: dict | None = None) -> None:
        """Write entry ``name`` (``arrays``: name -> array; ``meta``: JSON-able) beside its
        place and rename it into place; an entry already there (another process's) stands.
        A cache folder that cannot be written is logged once and the entry skipped: the
        render goes on without it."""
        folder = self._entry(name)
        if (folder / ENTRY).is_file():
            return
        if folder.exists():                     # a part of ours left without its description
            shutil.rmtree(folder, ignore_errors=True)
        tmp = folder.parent / f".{folder.name}.{uuid.uuid4().hex[:12]}.tmp"
        try:
            self._claim()
            tmp.mkdir(parents=True)
            described = {}
            for key, a in arrays.items():
                a = np.ascontiguousarray(a)
                np.save(tmp / f"{key}.npy", a, allow_pickle=False)
                described[key] = [a.dtype.str, list(a.shape)]
            (tmp / ENTRY).write_text(json.dumps({"arrays": described, "meta": meta or {}}))
            try:
                os.rename(tmp, folder)
            except OSError:                     # written meanwhile by another process
                shutil.rmtree(tmp, ignore_errors=True)
        except OSError as e:
            shutil.rmtree(tmp, ignore_errors=True)
            if not self._warned:
                log.warning("render cache %s cannot be written (%s); rendering without it",
                            self.root, e.strerror or e)
                self._warned = True
