"""The one safe writer (lightstage.core.writer): refusals, the atomic swap, permissions, markers,
and stale temporaries left by a really killed writer versus a live one."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from lightstage.core import imageio, writer
from lightstage.core.errors import LightstageError
from lightstage.core.writer import OutputRefused


def tree(root: Path) -> dict:
    """Every entry under ``root`` (hidden ones too): relative path -> file bytes or 'dir'."""
    out = {}
    for p in sorted(root.rglob("*")):
        out[str(p.relative_to(root))] = "dir" if p.is_dir() else p.read_bytes()
    return out


def write_ours(out: Path, kind: str = "field", content: str = "1") -> None:
    with writer.folder_output(out, kind=kind, format_version=1) as tmp:
        (tmp / "data").write_text(content)


# -- refusals -----------------------------------------------------------------------------------
@pytest.fixture
def user_files(tmp_path):
    """A user's input folder beside a user's folder and a user's file."""
    (tmp_path / "cap").mkdir()
    (tmp_path / "cap" / "capture.json").write_text("{}")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    (tmp_path / "notes.txt").write_text("mine too")
    return tmp_path


@pytest.mark.parametrize("out, reason", [
    ("cap", "is the command's input"),
    ("cap/field", "lies inside the command's input"),
    (".", "contains the command's input"),
    ("mine", "was not written by lightstage"),
    ("notes.txt", "is a file"),
])
def test_check_output_refuses_inputs_and_what_is_not_ours(user_files, out, reason):
    before = tree(user_files)
    with pytest.raises(OutputRefused) as e:
        with writer.folder_output(user_files / out, inputs=[user_files / "cap"], kind="field",
                                  format_version=1) as tmp:
            (tmp / "data").write_text("never")
    assert reason in str(e.value) and str(user_files / out) in str(e.value)
    assert tree(user_files) == before


def test_paths_are_compared_resolved(user_files, monkeypatch):
    """A relative path, a ``..`` detour and a symlink to the input are all the input."""
    monkeypatch.chdir(user_files / "mine")
    (user_files / "link").symlink_to(user_files / "cap")
    for out in ("../cap", "../mine/../cap", str(user_files / "link")):
        with pytest.raises(OutputRefused, match="is the command's input"):
            writer.check_output(out, inputs=[user_files / "cap"], kind="field")


def test_another_kind_of_our_output_is_refused(tmp_path):
    write_ours(tmp_path / "out", kind="capture")
    with pytest.raises(OutputRefused, match="holds a lightstage 'capture' output"):
        writer.check_output(tmp_path / "out", kind="field")
    (tmp_path / "out" / writer.MARKER).write_text("not json")
    with pytest.raises(OutputRefused, match="not written by lightstage"):
        writer.check_output(tmp_path / "out", kind="capture")


# -- folder outputs -----------------------------------------------------------------------------
def test_folder_output_writes_its_marker_and_replaces_only_its_own_output(tmp_path):
    out = tmp_path / "out"
    write_ours(out, content="old")
    marker = json.loads((out / writer.MARKER).read_text())
    assert marker["tool"] == "lightstage" and marker["kind"] == "field" and marker["format"] == 1
    inode = out.stat().st_ino
    with writer.folder_output(out, kind="field", format_version=1) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".out.lightstage-tmp-")
        assert (out / "data").read_text() == "old"          # the old output stands meanwhile
        (tmp / "data").write_text("new")
        new_inode = tmp.stat().st_ino
    assert (out / "data").read_text() == "new"
    assert out.stat().st_ino == new_inode != inode          # the temporary itself, swapped in
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_failed_write_leaves_the_old_output_and_no_temporary(tmp_path):
    out = tmp_path / "out"
    write_ours(out, content="old")
    before = tree(tmp_path)
    with pytest.raises(RuntimeError):
        with writer.folder_output(out, kind="field", format_version=1) as tmp:
            (tmp / "data").write_text("half")
            raise RuntimeError("the step failed")
    assert tree(tmp_path) == before


def test_something_appearing_at_out_during_the_work_is_not_replaced(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(OutputRefused):
        with writer.folder_output(out, kind="field", format_version=1) as tmp:
            (tmp / "data").write_text("new")
            out.mkdir()
            (out / "user.txt").write_text("appeared")
    assert tree(tmp_path) == {"out": "dir", "out/user.txt": b"appeared"}


def test_exchange_swaps_two_folders_in_one_step(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x").write_text("a")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "y").write_text("b")
    writer.exchange(tmp_path / "a", tmp_path / "b")
    assert os.listdir(tmp_path / "a") == ["y"] and os.listdir(tmp_path / "b") == ["x"]
    with pytest.raises(FileExistsError):
        writer.move_new(tmp_path / "a", tmp_path / "b")


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_outputs_get_the_umask_permissions(tmp_path, umask):
    old = os.umask(umask)
    try:
        with writer.folder_output(tmp_path / "out", kind="field", format_version=1) as tmp:
            (tmp / "sub").mkdir()
            imageio.write_image(tmp / "sub" / "a.exr", np.zeros((2, 2, 3), np.float32))
        with writer.file_output(tmp_path / "b.json") as tmp:
            tmp.write_text(json.dumps(writer.json_stamp()))
    finally:
        os.umask(old)
    for folder in (tmp_path / "out", tmp_path / "out" / "sub"):
        assert folder.stat().st_mode & 0o777 == 0o777 & ~umask
    for f in (tmp_path / "out" / "sub" / "a.exr", tmp_path / "b.json",
              tmp_path / "out" / writer.MARKER):
        assert f.stat().st_mode & 0o777 == 0o666 & ~umask


# -- single files -------------------------------------------------------------------------------
def test_images_carry_the_stamp_and_replace_only_stamped_images(tmp_path):
    ours, theirs = tmp_path / "ours.exr", tmp_path / "theirs.exr"
    imageio.write_image(ours, np.zeros((2, 2, 3), np.float32))
    inp = oiio.ImageInput.open(str(ours))
    assert inp.spec().getattribute("Software") == writer.image_stamp()["Software"]
    inp.close()
    imageio.write_image(ours, np.ones((2, 2, 3), np.float32))          # ours: replaced
    assert imageio.read_image(ours)[0].min() == 1.0
    out = oiio.ImageOutput.create(str(theirs))                          # a user's image
    out.open(str(theirs), oiio.ImageSpec(2, 2, 3, oiio.FLOAT))
    out.write_image(np.full((2, 2, 3), 5, np.float32))
    out.close()
    before = theirs.read_bytes()
    with pytest.raises(OutputRefused, match="not written by lightstage"):
        imageio.write_image(theirs, np.ones((2, 2, 3), np.float32))
    with pytest.raises(OutputRefused, match="is the command's input"):
        imageio.write_png(ours, np.ones((2, 2, 3)), inputs=[ours])
    assert theirs.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ours.exr", "theirs.exr"]


def test_json_and_csv_stamps_are_recognised(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"x": 1, **writer.json_stamp()}))
    (tmp_path / "b.json").write_text(json.dumps({"x": 1}))
    (tmp_path / "a.csv").write_text(writer.csv_stamp() + "code,r\n0,0\n")
    (tmp_path / "b.csv").write_text("code,r\n0,0\n")
    (tmp_path / "c.txt").write_text(writer.csv_stamp())
    assert [writer.is_our_file(tmp_path / n) for n in ("a.json", "b.json", "a.csv", "b.csv",
                                                       "c.txt")] == [True, False, True, False,
                                                                     False]


def test_replace_piece_swaps_a_folder_or_a_file_inside_an_output(tmp_path):
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "old").write_text("old")
    with writer.replace_piece(tmp_path / "maps") as tmp:
        tmp.mkdir()
        (tmp / "new").write_text("new")
    with writer.replace_piece(tmp_path / "a.npz") as tmp:
        tmp.write_bytes(b"1")
    with pytest.raises(RuntimeError):
        with writer.replace_piece(tmp_path / "a.npz") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError
    assert tree(tmp_path) == {"a.npz": b"1", "maps": "dir", "maps/new": b"new"}


# -- stale temporaries --------------------------------------------------------------------------
CHILD = """
    import sys, time
    from pathlib import Path
    from lightstage.core import writer
    with writer.folder_output(Path(sys.argv[1]), kind="field", format_version=1) as tmp:
        (tmp / "partial").write_text("half a field")
        print("ready", flush=True)
        time.sleep(60)
"""


def _child(out: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(CHILD), str(out)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def test_clean_stale_removes_a_killed_writers_temporary_never_a_live_ones(tmp_path):
    write_ours(tmp_path / "out", content="old")
    killed, live = _child(tmp_path / "out"), _child(tmp_path / "out")
    try:
        killed.send_signal(signal.SIGKILL)
        killed.wait(timeout=30)
        names = {p.name for p in tmp_path.iterdir()}
        assert len(names) == 5                         # out, and two temporaries with locks
        locks = {json.loads((tmp_path / n).read_text())["pid"]: n for n in names
                 if n.endswith(".lock")}
        assert set(locks) == {killed.pid, live.pid}
        assert {"host", "start"} <= json.loads((tmp_path / locks[live.pid]).read_text()).keys()
        removed = writer.clean_stale(tmp_path)
        assert [p.name + ".lock" for p in removed] == [locks[killed.pid]]
        left = sorted(p.name for p in tmp_path.iterdir())
        assert len(left) == 3 and "out" in left         # the live writer's pair is untouched
        live_tmp = next(tmp_path / n for n in left if n != "out" and not n.endswith(".lock"))
        assert (live_tmp / "partial").read_text() == "half a field"
        assert (tmp_path / "out" / "data").read_text() == "old"
    finally:
        live.kill()
        live.wait(timeout=30)
    write_ours(tmp_path / "out", content="new")             # the next run cleans up the rest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (tmp_path / "out" / "data").read_text() == "new"



def test_without_exchange_or_unnamed_files_two_renames_still_replace_our_output(tmp_path,
                                                                              monkeypatch):
    """File systems without renameat2's flags or O_TMPFILE (NFS): the fallbacks."""
    write_ours(tmp_path / "out", content="old")

    def unsupported(*args):
        raise OSError(errno.EINVAL, "not here")
    monkeypatch.setattr(writer, "_renameat2", unsupported)
    monkeypatch.setattr(writer, "_unnamed_file", lambda folder: None)
    write_ours(tmp_path / "out", content="new")
    write_ours(tmp_path / "other", content="first")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other", "out"]
    assert (tmp_path / "out" / "data").read_text() == "new"


@pytest.mark.parametrize("tile", [None, 16])
def test_bands_read_an_image_whole_in_any_band_size_and_name_a_damaged_band(tmp_path, tile):
    """read_bands' bands, stacked, are the file's pixels (scanline and tiled EXRs, bands not
    a multiple of the tile); a file cut short is an error naming the file and the rows, from
    read_bands and from check_image (the asset validator's decode)."""
    rng = np.random.default_rng(3)
    pixels = rng.random((70, 50, 5)).astype(np.float32)
    path = tmp_path / "a.exr"
    imageio.write_image(path, pixels, tile=tile)
    for rows in (1, 7, 33, 100):
        bands = list(imageio.read_bands(path, band_rows=rows))
        assert [y0 for y0, _ in bands] == sorted({y0 for y0, _ in bands})
        assert max(len(b) for _, b in bands) <= max(rows, tile or 1) * 2
        np.testing.assert_array_equal(np.concatenate([b for _, b in bands]), pixels)
    assert imageio.check_image(path).channels == 5
    cut = tmp_path / "cut.exr"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    for attempt in (lambda: list(imageio.read_bands(cut, band_rows=8)),
                    lambda: imageio.check_image(cut)):
        with pytest.raises(LightstageError) as e:
            attempt()
        assert "cut.exr" in str(e.value) and "cannot read pixels (rows" in str(e.value)
