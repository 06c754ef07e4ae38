"""Where an asset's files go on disk, and how a new version takes the place of the old.

``lightstage publish FIELD --out X.usd`` writes::

    X.usd                  the root layer, exactly where --out says (Usd.Stage.Open(X.usd)
                           works): /X, kind component, assetInfo, and a payload
                           ./X.data/v0003/X_payload.usd; its customLayerData["lightstage"]
                           marks it as ours and names its format and its version folder
    X.data/                the asset's data: nothing but its versions (and, while one is
                           written, a writer's temporary)
    X.data/v0003/          one version: the payload layer and every file it references
                           (:mod:`lightstage.asset.write`), relative to it, with the
                           folder marker of :mod:`lightstage.core.writer` (kind asset-data)

A new version is put in place in three steps, each of which leaves an asset that opens whole:

1. its data folder ``vNNNN`` (one more than any there) is written aside and renamed into
   ``X.data/`` (:func:`lightstage.core.writer.folder_output`): the old root does not see it;
2. the root layer is written aside, validated, and renamed over ``X.usd``
   (:func:`lightstage.core.writer.file_output`): readers now see the new version only;
3. the superseded versions are removed (:func:`remove_superseded`).

A kill between the steps leaves the old asset or the new one, whole, plus a version folder or
temporary that nothing references; the next write removes it. A command replaces only what
this tool wrote: an ``X.usd`` without our marker, an ``X.data/`` holding anything but our
versions, or an ``X.usd`` that is (or lies in, or holds) an input is refused
(:func:`check_asset_output`).

Assets in the old ``X/X.usd`` layout (format 1: the root layer and its files in one folder
named for the asset) still open; :func:`asset_root` finds their root layer.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterable

from lightstage import __version__
from lightstage.asset import plugin_path
from lightstage.core import writer
from lightstage.core.errors import AssetError
from lightstage.core.log import get_logger

log = get_logger(__name__)

#: the layout this module writes (customLayerData["lightstage"]["format"]); 1 was X/X.usd
FORMAT = 2
#: the formats it reads
READABLE_FORMATS = (1, 2)
#: the root layer's customLayerData key and the marker's kind
LAYER_DATA_KEY = "lightstage"
ROOT_KIND = "asset"
DATA_KIND = "asset-data"
ROOT_SUFFIX = ".usd"
DATA_SUFFIX = ".data"
_VERSION = re.compile(r"^v(\d{4,})$")


def data_folder(root) -> Path:
    """``X.data/`` beside the root layer ``X.usd``."""
    root = Path(root)
    return root.with_name(root.stem + DATA_SUFFIX)


def payload_name(name: str) -> str:
    """The payload layer's file name in a version folder (and in an old-layout folder)."""
    return f"{name}_payload.usd"


def version_name(number: int) -> str:
    """The folder of version ``number``: ``v0003``."""
    return f"v{int(number):04d}"


def versions(data: Path) -> dict[int, Path]:
    """The version folders in ``data`` by number (none if it does not exist)."""
    if not data.is_dir():
        return {}
    found = {}
    for entry in data.iterdir():
        m = _VERSION.match(entry.name)
        if m and entry.is_dir():
            found[int(m.group(1))] = entry
    return found


def next_version(data: Path) -> str:
    """The folder name of the next version: one more than any in ``data``."""
    return version_name(max(versions(data), default=0) + 1)


def root_marker(data_version: str) -> dict:
    """customLayerData["lightstage"] of a root layer whose data are ``X.data/<data_version>``."""
    return {"tool": writer.TOOL, "kind": ROOT_KIND, "format": FORMAT,
            "lightstage": __version__, "data": data_version}


def layer_marker(path) -> dict | None:
    """The lightstage marker in a USD layer's customLayerData (metadata only is read), or
    None when there is none: the layer is not ours (or not a readable layer at all)."""
    plugin_path.register()
    from pxr import Sdf, Tf
    try:
        layer = Sdf.Layer.OpenAsAnonymous(os.fspath(path), metadataOnly=True)
    except Tf.ErrorException:
        return None
    if layer is None:
        return None
    marker = dict(layer.customLayerData).get(LAYER_DATA_KEY)
    if isinstance(marker, dict) and marker.get("tool") == writer.TOOL:
        return dict(marker)
    return None


def is_our_root_layer(path) -> bool:
    """Whether ``path`` is a root layer this tool wrote (its customLayerData marker)."""
    marker = layer_marker(path)
    return marker is not None and marker.get("kind") == ROOT_KIND


def check_asset_output(out, inputs: Iterable = ()) -> Path:
    """Refuse (:class:`lightstage.core.writer.OutputRefused`) an ``--out`` the asset may not be
    written to, before any work starts; returns the root layer's path (``out``, absolute).

    Refused: a path that does not name ``NAME.usd`` with NAME a valid USD prim name; a folder;
    an input, a path inside one or around one; an existing file that is not a root layer this
    tool wrote; an ``X.data`` that is a file or holds anything but our version folders (and
    writers' temporaries).
    """
    plugin_path.register()
    from pxr import Sdf
    out = Path(out)
    if os.path.isdir(out):
        raise writer.OutputRefused(out, f"is a folder; --out names the asset's root layer, "
                                        f"e.g. {out / (out.name + ROOT_SUFFIX)}")
    if out.suffix != ROOT_SUFFIX:
        raise writer.OutputRefused(out, f"--out names the asset's root layer NAME{ROOT_SUFFIX}, "
                                        f"not a {out.suffix or 'suffix-less'} path")
    if not Sdf.Path.IsValidIdentifier(out.stem):
        raise writer.OutputRefused(out, f"the asset's name {out.stem!r} is not a valid USD prim "
                                        "name (letters, digits and underscores, not starting "
                                        "with a digit)")
    inputs = list(inputs)
    old_layout = out.parent.name == out.stem and (out.parent / payload_name(out.stem)).is_file()
    if out.is_file() and old_layout and not is_our_root_layer(out):
        raise writer.OutputRefused(out, "is an asset in the old NAME/NAME.usd layout (format 1), "
                                        "which publish does not replace; publish to "
                                        f"{out.parent.with_suffix(ROOT_SUFFIX)} and remove the "
                                        "old folder by hand")
    root = writer.check_file_output(out, inputs=inputs, ours=is_our_root_layer)
    data = data_folder(root)
    writer.check_inputs(data, inputs)
    if os.path.lexists(data):
        if not data.is_dir() or data.is_symlink():
            raise writer.OutputRefused(data, "exists and is not the asset's data folder; move "
                                             "it away or choose another --out")
        for entry in sorted(data.iterdir()):
            ours = (writer.TMP_TAG in entry.name or
                    (_VERSION.match(entry.name) and entry.is_dir()
                     and (writer.read_folder_marker(entry) or {}).get("kind") == DATA_KIND))
            if not ours:
                raise writer.OutputRefused(data, f"holds {entry.name}, which lightstage did not "
                                                 "write; move it away or choose another --out")
    return root


def remove_superseded(data: Path, keep: str) -> list[Path]:
    """Remove every version folder in ``data`` but ``keep`` (after the root layer points at
    ``keep``); each is renamed aside first, so a kill midway leaves a stale temporary for the
    next write to remove, never a half-removed version."""
    removed = []
    for _, folder in sorted(versions(data).items()):
        if folder.name != keep:
            writer.remove_aside(folder)
            removed.append(folder)
            log.debug("removed the superseded version %s", folder)
    return removed


def asset_root(path) -> Path:
    """The root layer of an asset given as its root layer ``X.usd``, or in the old layout
    (format 1) as its folder ``X/`` or as the ``X.usd`` beside that folder."""
    path = Path(path)
    if path.is_dir():
        return path / f"{path.name}{ROOT_SUFFIX}"
    inside = path.with_suffix("") / path.name
    if not path.exists() and path.suffix and inside.is_file():
        return inside
    return path


def check_format(root: Path, layer) -> int:
    """The layout format of an open root layer (1 when it has no marker: the old layout);
    raises :class:`AssetError` naming both versions for one this lightstage cannot read."""
    marker = dict(layer.customLayerData).get(LAYER_DATA_KEY)
    version = int(marker.get("format", 1)) if isinstance(marker, dict) else 1
    if version not in READABLE_FORMATS:
        raise AssetError(root, f"written in lightstage asset format {version}; this lightstage "
                               f"({__version__}) reads formats "
                               f"{', '.join(map(str, READABLE_FORMATS))}")
    return version


def version_folder(root: Path, layer) -> Path:
    """The folder of the version an open root layer references (``X.data/vNNNN``; the old
    layout's ``X/``): where its payload and files lie."""
    marker = dict(layer.customLayerData).get(LAYER_DATA_KEY)
    data = marker.get("data") if isinstance(marker, dict) else None
    return Path(root).parent / data if data else Path(root).parent
