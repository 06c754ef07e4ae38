"""Registration of the lightStage USD schema plugin for this process.

USD discovers plugins through ``PXR_PLUGINPATH_NAME``; this module adds the repository's (or
the installed package's) ``plugins/lightStage`` folder to it before ``pxr`` is first imported.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path


def plugin_dir() -> Path | None:
    """The folder holding the lightStage plugInfo.json, or None when it is not built."""
    candidates = [Path(str(resources.files("lightstage") / "plugin" / "lightStage")),
                  Path(__file__).resolve().parents[2] / "plugins" / "lightStage"]
    for c in candidates:
        if (c / "plugInfo.json").is_file():
            return c
    return None


def register() -> None:
    d = plugin_dir()
    if d is None:
        return
    current = os.environ.get("PXR_PLUGINPATH_NAME", "")
    parts = [p for p in current.split(os.pathsep) if p]
    if str(d) not in parts:
        os.environ["PXR_PLUGINPATH_NAME"] = os.pathsep.join([str(d)] + parts)
