"""The record of an asset's data files: ``NAME.data/vNNNN/files.json`` lists every file of the
version folder (the payload, the field's images and bases, the maps and previews) with its size
and sha256, written when the version is published.

Readers (:func:`lightstage.asset.read.open_asset_view`) check that every recorded file is
present and of its size (a stat per file) and raise :class:`AssetError` naming the file;
:func:`lightstage.asset.validate.validate` checks the checksums too. Assets published before the
record existed still open, with a warning that they carry no checksums.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from lightstage.core.errors import AssetError
from lightstage.core.writer import file_sha256

MANIFEST = "files.json"
log = logging.getLogger(__name__)
_WARNED: set[str] = set()


def record(folder) -> Path:
    """Write the record of every file under ``folder`` (a version folder being written)."""
    folder = Path(folder)
    files = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.name.startswith(".") and p.name != MANIFEST:
            files[p.relative_to(folder).as_posix()] = [p.stat().st_size, file_sha256(p)]
    out = folder / MANIFEST
    tmp = folder / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps({"version": 1, "hash": "sha256", "files": files}, indent=1,
                              sort_keys=True))
    os.replace(tmp, out)
    return out


def load(folder) -> dict | None:
    """``{relative path: [size, sha256]}`` of a version folder, None when it has no record
    (published before it existed); AssetError when the record is damaged."""
    p = Path(folder) / MANIFEST
    if not p.exists():
        return None
    try:
        files = json.loads(p.read_text())["files"]
        if not isinstance(files, dict) or not all(
                isinstance(v, list) and len(v) == 2 and isinstance(v[0], int)
                and isinstance(v[1], str) for v in files.values()):
            raise ValueError("'files' is not a mapping of [size, sha256]")
    except Exception as e:
        raise AssetError(p, f"damaged record of the asset's files: {e}") from None
    return files


def problems(folder, checksums: bool = False) -> list[tuple[Path, str]]:
    """``(file, problem)`` for every recorded file of ``folder`` that is missing, of another
    size or (``checksums``) another sha256; ``[(record, "no record ...")]`` when there is none
    (a warning, not an error: see :func:`check`)."""
    folder = Path(folder)
    files = load(folder)
    if files is None:
        return []
    out = []
    for rel, (size, digest) in sorted(files.items()):
        p = folder / rel
        try:
            actual = os.stat(p).st_size
        except FileNotFoundError:
            out.append((p, f"missing (recorded as written, {size} bytes): the asset is damaged"))
            continue
        if actual != size:
            out.append((p, f"is {actual} bytes, recorded as {size}: the asset is damaged "
                           "(truncated or extended)"))
        elif checksums and file_sha256(p) != digest:
            out.append((p, "checksum mismatch (sha256): the file was changed or damaged"))
    return out


def check(folder, checksums: bool = False) -> bool:
    """Raise AssetError naming the first damaged file of the version ``folder``; returns
    whether the folder has a record (warning once per folder when it has none)."""
    bad = problems(folder, checksums)
    if bad:
        raise AssetError(*bad[0])
    has = (Path(folder) / MANIFEST).exists()
    if not has and str(folder) not in _WARNED:
        _WARNED.add(str(folder))
        log.warning("%s: published before file records: its files carry no sizes or "
                    "checksums (publish it again to add them)", folder)
    return has
