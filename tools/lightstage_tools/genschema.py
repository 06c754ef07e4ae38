"""Generate the lightStage USD plugin from ``schemas/schema.usda`` (``make schema``).

Runs usd-core's own ``usdGenSchema.py`` (in a subprocess, with this environment's Python) on
the schema into a fresh folder, replaces the ``@PLUG_INFO_...@`` placeholders it leaves in
``plugInfo.json`` with the paths of a codeless plugin (no library; resources and root in the
plugin's own folder), and installs the two files (``generatedSchema.usda``,
``plugInfo.json``) into:

    plugins/lightStage/                 what PXR_PLUGINPATH_NAME=plugins/lightStage finds
    lib/lightstage/plugin/lightStage/   the same files inside the package, for installs that
                                        are not editable (lightstage.asset.plugin_path looks there)

``python -m lightstage_tools.genschema --check`` regenerates into a temporary folder and exits
with status 1, printing a diff, when the committed files differ from what the schema gives.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from lightstage.core import writer

REPO = Path(__file__).resolve().parents[2]
SCHEMA = REPO / "schemas" / "schema.usda"
#: where the generated files go; the first is the one --check compares against
TARGETS = (REPO / "plugins" / "lightStage", REPO / "lib" / "lightstage" / "plugin" / "lightStage")
GENERATED = ("generatedSchema.usda", "plugInfo.json")

#: a codeless plugin: no shared library, its resources (generatedSchema.usda) beside plugInfo
PLACEHOLDERS = {
    "@PLUG_INFO_LIBRARY_PATH@": "",
    "@PLUG_INFO_RESOURCE_PATH@": ".",
    "@PLUG_INFO_ROOT@": ".",
}
LIBRARY_NAME = "lightStage"


class GenerationError(RuntimeError):
    """usdGenSchema failed or produced something this tool does not expect."""


def usd_gen_schema_script() -> Path:
    """usd-core's ``usdGenSchema.py`` (shipped in the ``pxr.Usd`` package folder)."""
    import importlib.util
    spec = importlib.util.find_spec("pxr")
    if spec is None or not spec.submodule_search_locations:
        raise GenerationError("usd-core (pxr) is not installed in this environment")
    script = Path(list(spec.submodule_search_locations)[0]) / "Usd" / "usdGenSchema.py"
    if not script.is_file():
        raise GenerationError(f"{script}: usdGenSchema.py not found in usd-core")
    return script


def fix_plug_info(text: str) -> str:
    """plugInfo.json with its build-system placeholders replaced by the codeless plugin's
    relative paths; checks the plugin's name and that no placeholder is left."""
    for placeholder, value in PLACEHOLDERS.items():
        text = text.replace(placeholder, value)
    if "@PLUG_INFO_" in text:
        raise GenerationError(f"plugInfo.json keeps an unknown placeholder: {text}")
    # the file starts with '#' comment lines that plugInfo readers accept and json does not
    body = json.loads("".join(l for l in text.splitlines(True) if not l.lstrip().startswith("#")))
    names = [p.get("Name") for p in body.get("Plugins", [])]
    if names != [LIBRARY_NAME]:
        raise GenerationError(f"plugInfo.json names plugins {names}, expected [{LIBRARY_NAME!r}]")
    return text


def generate(out_dir: Path, schema: Path = SCHEMA) -> None:
    """Run usdGenSchema on ``schema`` into the empty folder ``out_dir`` and fix plugInfo.json.

    The generator runs with no plugin path of ours set, so that it reads only usd-core's own
    schemas (ours would otherwise be registered twice)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.pop("PXR_PLUGINPATH_NAME", None)
    cmd = [sys.executable, str(usd_gen_schema_script()), "--quiet", str(schema), str(out_dir)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0 or any(not (out_dir / f).is_file() for f in GENERATED):
        raise GenerationError(f"usdGenSchema failed (status {proc.returncode}):\n"
                              f"{proc.stdout}{proc.stderr}")
    plug_info = out_dir / "plugInfo.json"
    plug_info.write_text(fix_plug_info(plug_info.read_text()))


def install(generated: Path, target: Path) -> None:
    """Copy the generated files into ``target``, each replaced atomically."""
    for name in GENERATED:
        with writer.replace_piece(target / name) as tmp:
            shutil.copyfile(generated / name, tmp)


def differences(generated: Path, target: Path) -> str:
    """A unified diff between ``target``'s files and freshly generated ones ('' if equal)."""
    out = []
    for name in GENERATED:
        new = (generated / name).read_text().splitlines(True)
        old_path = target / name
        old = old_path.read_text().splitlines(True) if old_path.is_file() else []
        out.extend(difflib.unified_diff(old, new, fromfile=str(old_path),
                                        tofile=f"{name} (from {SCHEMA.name})"))
    return "".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lightstage_tools.genschema",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="exit 1 with a diff when the committed files are out of date")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="lightstage-genschema-") as tmp:
        generated = Path(tmp)
        try:
            generate(generated)
        except GenerationError as e:
            print(f"genschema: error: {e}", file=sys.stderr)
            return 2
        if args.check:
            stale = [(t, d) for t in TARGETS if (d := differences(generated, t))]
            for target, diff in stale:
                print(f"genschema: {target} is out of date with {SCHEMA}; run `make schema`",
                      file=sys.stderr)
                sys.stdout.write(diff)
            return 1 if stale else 0
        for target in TARGETS:
            install(generated, target)
            print(f"genschema: wrote {target.relative_to(REPO)}/{{{','.join(GENERATED)}}}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
