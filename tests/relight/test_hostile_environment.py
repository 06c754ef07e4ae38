"""Hostile environment maps and lighting flags (issue 14, the hostile-input suite): each case is
an environment file, colour setting or lighting flag a user might hand ``relight`` (on a field
and on a published asset) or ``render`` (as a dome light's texture). Every one must be refused
with exit status 2, one error line naming the culprit, no traceback, and the command's previous
output left exactly as it was. Run in-process through the CLI's ``main``."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_refused, run_cli, shared_asset, shot_stage, tree_hash

from lightstage.core import imageio
from lightstage_tools.cli import main

pytestmark = pytest.mark.hostile


def _write(folder: Path, name: str, pixels) -> Path:
    path = folder / name
    imageio.write_image(path, np.asarray(pixels, np.float32))
    return path


def _with_pixel(value, shape=(16, 32, 3)):
    a = np.ones(shape, np.float32)
    a[3, 4, 1] = value
    return a


def _cut(folder: Path, source: Path, name: str, keep: float) -> Path:
    data = source.read_bytes()
    path = folder / name
    path.write_bytes(data[: int(len(data) * keep)])
    return path


def _hdr(folder: Path) -> Path:
    import OpenImageIO as oiio
    path = folder / "ok.hdr"
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(32, 16, 3, oiio.FLOAT))
    out.write_image(np.ones((16, 32, 3), np.float32))
    out.close()
    return path


# --- the maps: each makes its file in the folder and returns (path, culprits) --------------------
def missing(d):
    return d / "missing.exr", ["missing.exr", "not found"]


def empty(d):
    (d / "empty.exr").write_bytes(b"")
    return d / "empty.exr", ["empty.exr", "cannot open image"]


def truncated_exr(d):
    return _cut(d, _write(d, "whole.exr", np.ones((16, 32, 3))), "cut.exr", 0.5), ["cut.exr"]


def truncated_hdr(d):
    return _cut(d, _hdr(d), "cut.hdr", 0.5), ["cut.hdr", "cannot read pixels"]


def truncated_png(d):
    import OpenImageIO as oiio
    whole = d / "whole.png"
    out = oiio.ImageOutput.create(str(whole))
    out.open(str(whole), oiio.ImageSpec(64, 32, 3, oiio.UINT8))
    out.write_image(np.random.default_rng(0).integers(0, 255, (32, 64, 3), np.uint8))
    out.close()
    return _cut(d, whole, "cut.png", 0.5), ["cut.png"]


def text_as_exr(d):
    (d / "text.exr").write_text("an environment, honestly\n")
    return d / "text.exr", ["text.exr", "not an OpenEXR file"]


def text_as_hdr(d):
    (d / "text.hdr").write_text("#?RADIANCE\nnot really\n")
    return d / "text.hdr", ["text.hdr"]


def directory(d):
    (d / "dir.exr").mkdir()
    return d / "dir.exr", ["dir.exr"]


def nan_pixel(d):
    return _write(d, "nan.exr", _with_pixel(np.nan)), ["nan.exr", "NaN"]


def inf_pixel(d):
    return _write(d, "inf.exr", _with_pixel(np.inf)), ["inf.exr", "Inf"]


def negative_radiance(d):
    return _write(d, "neg.exr", _with_pixel(-5.0)), ["neg.exr", "negative radiance"]


def wrong_aspect(d):
    return _write(d, "aspect.exr", np.ones((10, 32, 3))), ["aspect.exr", "2:1"]


def two_channels(d):
    return _write(d, "two.exr", np.ones((16, 32, 2))), ["two.exr", "2 channels"]


def long_name(d):
    return d / ("e" * 300 + ".exr"), ["e" * 40]


def nul_in_name(d):
    return Path(str(d / "env") + "\x00.exr"), ["NUL"]


MAPS = [missing, empty, truncated_exr, truncated_hdr, truncated_png, text_as_exr, text_as_hdr, directory,
        nan_pixel, inf_pixel, negative_radiance, wrong_aspect, two_channels, long_name,
        nul_in_name]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """``(field, asset, env, previous)``: the shared tiny field and asset, a good map, and the
    previous output of each command (what a refused command must leave as it was)."""
    field, asset = shared_asset(tmp_path_factory, "view-security-asset", grid=(8, 4),
                                size=(48, 36), seed=1, workers=1)
    root = tmp_path_factory.mktemp("hostile_env")
    env = _write(root, "ok.exr", np.ones((16, 32, 3)))
    previous = root / "previous"
    previous.mkdir()
    for name, source in (("field", field), ("asset", asset)):
        (previous / name).mkdir()
        assert main(["relight", str(source), "--env", str(env), "--out",
                     str(previous / name / "out.exr"), "-q"]) == 0
    stage = shot_stage(root, asset, env)
    assert main(["render", str(stage), "--res", "16x12", "--out", str(previous / "render.exr"),
                 "-q"]) == 0
    return field, asset, env, previous


def _previous(data, tmp_path: Path, name: str) -> Path:
    """A copy of the previous output ``name`` (``field``, ``asset``: relight's folder of
    images, whose --out is ``out.exr``; ``render.exr``); returns the --out to give."""
    if name.endswith(".exr"):
        shutil.copy(data[3] / name, tmp_path / name)
        return tmp_path / name
    shutil.copytree(data[3] / name, tmp_path / name)
    return tmp_path / name / "out.exr"


def _refused(argv, out: Path, capfd, culprits) -> None:
    """Refused, naming the culprits; everything beside --out (its previous images) unchanged."""
    before = tree_hash(out.parent)
    code, text = run_cli(argv, capfd)
    assert_refused(code, text, *culprits)
    assert tree_hash(out.parent) == before, "a refused command changed its previous output"


@pytest.mark.parametrize("source", ["field", "asset"])
@pytest.mark.parametrize("make", MAPS, ids=[m.__name__ for m in MAPS])
def test_relight_refuses_map(data, tmp_path, capfd, make, source):
    env, culprits = make(tmp_path)
    out = _previous(data, tmp_path, source)
    inp = data[0] if source == "field" else data[1]
    _refused(["relight", inp, "--env", env, "--out", out], out, capfd, culprits)


RENDER_MAPS = [missing, truncated_exr, truncated_png, text_as_exr, nan_pixel, negative_radiance, wrong_aspect]


@pytest.mark.parametrize("make", RENDER_MAPS, ids=[m.__name__ for m in RENDER_MAPS])
def test_render_refuses_dome_texture(data, tmp_path, capfd, make):
    env, culprits = make(tmp_path)
    stage = shot_stage(tmp_path, data[1], env)
    out = _previous(data, tmp_path, "render.exr")
    _refused(["render", stage, "--res", "16x12", "--out", out], out, capfd,
             [c for c in culprits if c != "not found"])


# --- colour settings and lighting flags -----------------------------------------------------------
def _garbage_config(d):
    (d / "garbage.ocio").write_text("this: [is not an ocio config\n")
    return d / "garbage.ocio"


FLAGS = [
    ("colour-space-unknown", ["--env-colorspace", "bogus"], {}, ["bogus", "unknown colour space"]),
    ("ocio-garbage", [], {"OCIO": _garbage_config}, ["garbage.ocio", "OpenColorIO config"]),
    ("ocio-missing", [], {"OCIO": lambda d: d / "nothere.ocio"}, ["nothere.ocio"]),
    ("ocio-flag-garbage", ["--ocio", _garbage_config], {}, ["garbage.ocio"]),
    ("rotate-nan", ["--rotate", "nan"], {}, ["--rotate", "finite"]),
    ("rotate-not-numbers", ["--rotate", "1,x"], {}, ["--rotate", "not a list of numbers"]),
    ("exposure-inf", ["--exposure", "inf"], {}, ["--exposure", "finite"]),
    ("exposure-huge", ["--exposure", "1e6"], {}, ["--exposure", "at most"]),
    ("intensity-negative", ["--intensity", "-1"], {}, ["--intensity", "at least 0"]),
    ("turntable-zero", ["--turntable", "0"], {}, ["--turntable", "at least 1"]),
    ("turntable-huge", ["--turntable", "1000000000"], {}, ["--turntable", "at most"]),
    ("layout-angular-not-square", ["--env-layout", "angular"], {}, ["rect.exr", "not square"]),
    ("display-view-unknown", ["--display", "DISPLAY", "--view", "No Such View"], {},
     ["No Such View"]),
    ("looks-unknown", ["--display", "DISPLAY", "--looks", "no-such-look"], {}, ["no-such-look"]),
]


@pytest.mark.parametrize("name,flags,env,culprits", FLAGS, ids=[f[0] for f in FLAGS])
def test_relight_refuses_setting(data, tmp_path, capfd, monkeypatch, name, flags, env, culprits):
    for key, make in env.items():
        monkeypatch.setenv(key, os.fspath(make(tmp_path)))
    out = _previous(data, tmp_path, "field")
    args = [out.parent / "display.png" if f == "DISPLAY" else f(tmp_path) if callable(f) else f
            for f in flags]
    env_map = tmp_path / "rect.exr" if "angular" in args else data[2]
    if "angular" in args:
        _write(tmp_path, "rect.exr", np.ones((16, 20, 3)))
    _refused(["relight", data[0], "--env", env_map, "--out", out] + args, out, capfd, culprits)
