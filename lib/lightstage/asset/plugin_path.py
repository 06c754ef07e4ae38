"""Registration of the lightStage USD schema plugin for this process.

USD discovers plugins through ``PXR_PLUGINPATH_NAME``, read once when ``pxr`` builds its plugin
registry (on the first ``from pxr import Sdf/Usd/...``); and it builds its schema registry, the
list of prim types and API schemas, once, on first use (e.g. the first ``Usd.Stage``).
:func:`register` therefore

- adds the plugin folder (absolute: usd-core takes a relative entry relative to its own
  library folder, not the working directory) to ``PXR_PLUGINPATH_NAME``, for this process if
  ``pxr`` is not imported yet and for every child process;
- and, when ``pxr`` is already imported, registers the folder with ``Plug.Registry`` directly,
  which works as long as the schema registry is not built yet.

:func:`require` says whether that worked. ``lightstage.asset.names`` calls :func:`register` on import
and the ``lightstage`` command calls it before running a subcommand.

The folder is the package's own copy (``lightstage/plugin/lightStage``, for installs that are
not editable) or the repository's ``plugins/lightStage``; both are written by ``make schema``.
"""

from __future__ import annotations

import os
import sys
from importlib import resources
from pathlib import Path

from lightstage.core.errors import AssetError

#: the prim type whose presence in the schema registry shows the plugin is registered
PROBE_TYPE = "LightStageReflectanceField"


def _candidates() -> list[Path]:
    """Where the plugin may be: the repository's (a source checkout), the package's copy."""
    return [Path(__file__).resolve().parents[3] / "plugins" / "lightStage",
            Path(str(resources.files("lightstage") / "plugin" / "lightStage")).resolve()]


def plugin_dir() -> Path | None:
    """The folder holding the lightStage plugInfo.json, or None when it is not built."""
    for c in _candidates():
        if (c / "plugInfo.json").is_file():
            return c
    return None


def register() -> None:
    """Make the lightStage schema visible to this process and its children (see above)."""
    d = plugin_dir()
    if d is None:
        return
    current = os.environ.get("PXR_PLUGINPATH_NAME", "")
    parts = [p for p in current.split(os.pathsep) if p]
    known = {str(c) for c in _candidates()}
    if any(os.path.isabs(p) and str(Path(p).resolve()) in known for p in parts):
        return  # the user's variable names one of our copies already: do not add a second
    os.environ["PXR_PLUGINPATH_NAME"] = os.pathsep.join([str(d)] + parts)
    if "pxr.Plug" in sys.modules or "pxr.Usd" in sys.modules:
        # pxr has read the variable already; a second registration of a folder is a no-op
        from pxr import Plug
        Plug.Registry().RegisterPlugins(str(d))


def require(error=None) -> None:
    """Raise ``error(None, problem)`` (default :class:`~lightstage.core.errors.AssetError`) unless
    USD knows the lightStage types in this process."""
    register()
    from pxr import Usd
    if Usd.SchemaRegistry().FindConcretePrimDefinition(PROBE_TYPE) is not None:
        return
    error = error or AssetError
    d = plugin_dir()
    if d is None:
        raise error(None, "the lightStage USD plugin is not built: run `make schema`")
    raise error(d, "USD does not know the lightStage schema: its schema registry was built "
                   "before the plugin was registered; import lightstage.asset.names (or call "
                   "lightstage.asset.plugin_path.register()) before using pxr.Usd, or set "
                   f"PXR_PLUGINPATH_NAME={d}")
