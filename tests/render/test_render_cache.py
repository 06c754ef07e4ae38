"""The render cache (:mod:`lightstage.render.cache`): a renderer reading a face asset's lobes,
slope operators, codes, shadow maps and light table from it gives the pixels of one that
makes them; a changed asset file or damaged entry is never read; the commands use it."""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from lightstage.render import cache as rcache
from lightstage.render.renderer import Renderer
from tests.conftest import assert_refused, damage, run_cli
from tests.render.test_view_operator import _render, _stage

pytestmark = pytest.mark.slow           # the shared published asset (tests/tools/test_view.py's)


@pytest.fixture(scope="module")
def view_asset(tmp_path_factory):
    from tests.conftest import shared_asset
    return shared_asset(tmp_path_factory, "view-asset", grid=(16, 8), size=(160, 120), seed=1,
                        workers=1)[1]


@pytest.fixture
def asset_copy(view_asset, tmp_path):
    """The shared asset copied (its files' times kept), for tests that change its files."""
    folder = tmp_path / "asset"
    shutil.copytree(view_asset.parent, folder)
    return folder / view_asset.name


def _face(renderer):
    return next(iter(renderer._faces.values()))


def _entries(folder):
    """The entries under a cache folder, named as the renderer names them (``lobes/0_3``)."""
    return sorted(p.parent.relative_to(folder).as_posix().split("/", 1)[1]
                  for p in folder.rglob(rcache.ENTRY))


def test_a_cached_render_gives_the_pixels_of_one_without(view_asset, tmp_path):
    """At a new view (lobes moved, slope operators) and after a camera move, a renderer that
    fills the cache and a fresh one that reads it back give exactly the pixels of a renderer
    without one; the second reads every entry it needs (no miss) and adds none."""
    root = tmp_path / "cache"
    plain, filling, reading = Renderer(), Renderer(root), None
    for azimuth in (10.0, 40.0):
        want = _render(plain, _stage(view_asset, tmp_path, azimuth))
        got = _render(filling, _stage(view_asset, tmp_path, azimuth))
        assert want.face.sum() > 200
        np.testing.assert_array_equal(got.rgb, want.rgb)
    written = _entries(root)
    kinds = {name.split("/")[0] for name in written}
    assert {"lobes", "slopes", "layer0", "layer1", "light_table"} <= kinds, written
    assert _face(filling).cache.misses >= len(written) and _face(filling).cache.hits == 0
    reading = Renderer(root)
    for azimuth in (10.0, 40.0):
        want = _render(plain, _stage(view_asset, tmp_path, azimuth))
        got = _render(reading, _stage(view_asset, tmp_path, azimuth))
        np.testing.assert_array_equal(got.rgb, want.rgb)
    assert _face(reading).cache.misses == 0 and _face(reading).cache.hits > 0
    assert _entries(root) == written


def test_a_changed_asset_file_is_a_new_key_and_the_old_folder_goes(asset_copy, tmp_path):
    """Rewriting one of the asset's files (same bytes, a new modification time) gives another
    key: nothing is read from the old folder, which is removed when the first entry of the new
    key is written; a folder of the cache that records another asset stays."""
    root = tmp_path / "cache"
    first = Renderer(root)
    want = _render(first, _stage(asset_copy, tmp_path, 10.0))
    old = _face(first).cache.folder
    other = root / ("0" * 64)
    other.mkdir()
    (other / rcache.OWNER).write_text('{"asset": "/elsewhere/head.usd"}')
    coverage = next(asset_copy.parent.rglob("coverage.exr"))
    stamp = coverage.stat()
    os.utime(coverage, ns=(stamp.st_atime_ns, stamp.st_mtime_ns + 10**9))
    second = Renderer(root)
    got = _render(second, _stage(asset_copy, tmp_path, 10.0))
    new = _face(second).cache
    assert new.folder != old and new.hits == 0
    np.testing.assert_array_equal(got.rgb, want.rgb)
    assert not old.exists() and other.is_dir()


@pytest.mark.parametrize("how", ["truncate", "garbage", "delete"])
def test_a_damaged_entry_is_made_again_never_read(view_asset, tmp_path, caplog, how):
    """A cached array truncated, overwritten or removed: the entry is reported (a warning
    naming it), made again, and the pixels are those of a renderer without a cache."""
    root = tmp_path / "cache"
    want = _render(Renderer(root), _stage(view_asset, tmp_path, 10.0))
    entry = sorted(p.parent for p in root.rglob(rcache.ENTRY) if p.parent.parent.name == "lobes")[0]
    damage(entry / "code.npy", how)
    with caplog.at_level(logging.WARNING, logger="lightstage.render.cache"):
        renderer = Renderer(root)
        got = _render(renderer, _stage(view_asset, tmp_path, 10.0))
    np.testing.assert_array_equal(got.rgb, want.rgb)
    assert any(str(entry) in r.getMessage() and "damaged" in r.getMessage()
               for r in caplog.records), caplog.text
    assert _face(renderer).cache.misses == 1
    assert (entry / rcache.ENTRY).is_file() and (entry / "code.npy").is_file()


def test_a_cache_that_cannot_be_written_is_skipped(view_asset, tmp_path, caplog):
    """A cache folder that cannot be made (a file where it should be): one warning naming it,
    the frame rendered as without a cache, the file untouched."""
    blocked = tmp_path / "not-a-folder"
    blocked.write_bytes(b"mine")
    want = _render(Renderer(), _stage(view_asset, tmp_path, 10.0))
    with caplog.at_level(logging.WARNING, logger="lightstage.render.cache"):
        got = _render(Renderer(blocked), _stage(view_asset, tmp_path, 10.0))
    np.testing.assert_array_equal(got.rgb, want.rgb)
    warned = [r for r in caplog.records if "cannot be written" in r.getMessage()]
    assert len(warned) == 1 and str(blocked) in warned[0].getMessage()
    assert blocked.read_bytes() == b"mine"


def test_the_default_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(rcache.ENVIRONMENT, str(tmp_path / "mine"))
    assert rcache.default_root() == tmp_path / "mine"
    monkeypatch.setenv(rcache.ENVIRONMENT, "off")
    assert rcache.default_root() is None
    monkeypatch.delenv(rcache.ENVIRONMENT)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert rcache.default_root() == tmp_path / "xdg" / "lightstage" / "render"


def test_render_command_fills_its_cache_and_no_cache_writes_none(view_asset, tmp_path, capfd,
                                                                 monkeypatch):
    """``lightstage render --cache DIR`` leaves the asset's entries in DIR, and a second
    process gives the same image from them; ``--no-cache`` writes no cache at all (not even
    in ``$LIGHTSTAGE_RENDER_CACHE``)."""
    from lightstage.core import imageio
    from pxr import Usd
    stage = _stage(view_asset, tmp_path, 10.0)
    path = tmp_path / "shot.usda"
    stage.GetRootLayer().Export(str(path))
    assert Usd.Stage.Open(str(path))
    root = tmp_path / "cache"
    common = ["render", path, "--camera", "/cam", "--res", "96x64"]
    for name in ("a.exr", "b.exr"):
        code, text = run_cli([*common, "--out", tmp_path / name, "--cache", root], capfd)
        assert code == 0, text
    assert _entries(root)
    a, b = (imageio.read_image(tmp_path / n)[0] for n in ("a.exr", "b.exr"))
    np.testing.assert_array_equal(a, b)
    env_root = tmp_path / "env-cache"
    monkeypatch.setenv(rcache.ENVIRONMENT, str(env_root))
    code, text = run_cli([*common, "--out", tmp_path / "c.exr", "--no-cache"], capfd)
    assert code == 0, text
    code, text = run_cli([*common, "--out", tmp_path / "d.exr", "--no-cache", "--cache", root],
                         capfd)
    assert code == 2 and "not allowed with argument" in text and not (tmp_path / "d.exr").exists()
    code, text = run_cli([*common, "--out", tmp_path / "e.exr", "--cache", tmp_path / "e.exr"],
                         capfd)                   # the cache would take the output's place
    assert_refused(code, text, tmp_path / "e.exr", "names an output")
    assert not (tmp_path / "e.exr").exists()
    assert not env_root.exists()
    np.testing.assert_array_equal(imageio.read_image(tmp_path / "c.exr")[0], a)


def test_a_render_process_ends_without_teardown_after_its_output(view_asset, tmp_path):
    """``lightstage render`` as a process (:func:`lightstage_tools.cli.process_main`): it
    ends without the interpreter's teardown, yet its image is whole and its log is flushed
    (the "wrote" line with ``-v``); a bad stage still exits 2 with its one error line."""
    import subprocess
    import sys
    from lightstage.core import imageio
    path = tmp_path / "shot.usda"
    stage = _stage(view_asset, tmp_path, 10.0)
    stage.GetRootLayer().Export(str(path))
    out = tmp_path / "frame.exr"
    r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "-v", "render", str(path),
                        "--camera", "/cam", "--res", "96x64", "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"wrote {out}" in r.stderr
    want = _render(Renderer(), _stage(view_asset, tmp_path, 10.0))
    np.testing.assert_allclose(imageio.read_image(out)[0][..., :3], want.rgb, rtol=1e-6,
                               atol=1e-7)
    r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "render",
                        str(tmp_path / "missing.usda"), "--out", str(tmp_path / "x.exr")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "missing.usda" in r.stderr and "Traceback" not in r.stderr


def test_cache_command_fills_every_tile_so_no_view_makes_any(view_asset, tmp_path, capfd,
                                                              monkeypatch):
    """``lightstage cache ASSET --cache DIR`` makes every entry: renders from views all round
    the face then read the cache only (no miss), with the pixels of a renderer without one
    (which opens the asset by its payload's absolute path, the command by a relative path to
    its root layer: one key); run again it makes none; a missing asset is refused (exit 2,
    named)."""
    root = tmp_path / "cache"
    monkeypatch.chdir(view_asset.parent.parent)
    relative = Path(view_asset.parent.name) / view_asset.name
    code, text = run_cli(["cache", relative, "--cache", root], capfd)
    assert code == 0, text
    made = len(_entries(root))
    assert f"{made} entries made" in text or made > 0
    renderer = Renderer(root)
    for azimuth in (-60.0, 0.0, 35.0, 70.0):       # exact: run_cli made them in this process
        got = _render(renderer, _stage(view_asset, tmp_path, azimuth))
        want = _render(Renderer(), _stage(view_asset, tmp_path, azimuth))
        np.testing.assert_array_equal(got.rgb, want.rgb)
    assert _face(renderer).cache.misses == 0 and _face(renderer).cache.hits > 0
    code, text = run_cli(["cache", view_asset, "--cache", root], capfd)
    assert code == 0 and "0 entries made" in text, text
    assert len(_entries(root)) == made
    code, text = run_cli(["cache", tmp_path / "missing.usd", "--cache", root], capfd)
    assert_refused(code, text, "missing.usd")
    inside = view_asset.parent / "head.data" / "v0001" / "cache"
    before = sorted(p.name for p in inside.parent.iterdir())
    code, text = run_cli(["cache", relative, "--cache", inside], capfd)
    assert_refused(code, text, inside, "inside the asset")
    assert sorted(p.name for p in inside.parent.iterdir()) == before
    blocked = tmp_path / "a-file"
    blocked.write_bytes(b"mine")
    code, text = run_cli(["cache", relative, "--cache", blocked], capfd)
    assert_refused(code, text, blocked, "cannot be written")
    assert blocked.read_bytes() == b"mine"


def test_two_processes_filling_one_cache_at_once(view_asset, tmp_path):
    """Two ``lightstage cache`` processes on one asset and one cache at the same time (as a
    farm's first frames): both succeed, every entry is whole (no temporary folder left), and
    a render then reads it only, with the pixels of a renderer without one in this process
    within float rounding (entries made in another process may differ by an ulp: the BLAS
    products of the decoding sum in the order its threads take, 3e-8 relative seen)."""
    import subprocess
    import sys
    root = tmp_path / "cache"
    argv = [sys.executable, "-m", "lightstage_tools.cli", "-q", "cache", str(view_asset),
            "--cache", str(root)]
    running = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for _ in range(2)]
    for p in running:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    assert not [p for p in root.rglob("*.tmp")]
    renderer = Renderer(root)
    got = _render(renderer, _stage(view_asset, tmp_path, 25.0))
    want = _render(Renderer(), _stage(view_asset, tmp_path, 25.0))
    np.testing.assert_allclose(got.rgb, want.rgb, rtol=1e-6, atol=1e-7 * want.rgb.max())
    assert _face(renderer).cache.misses == 0
