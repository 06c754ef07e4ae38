"""Field integrity: a damaged chunk or array metadata is an error naming the file, never zeros
or a traceback; a tile never written still reads as zeros; old fields (no record) still open."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_refused, damage, run_cli, tree_hash

from lightstage.core import imageio
from lightstage.core.errors import FieldError
from lightstage.field.store import INTEGRITY, ReflectanceField
from lightstage_tools.cli import main

pytestmark = pytest.mark.hostile

CHUNK = Path("left/reflectance/c/0/1/0/0")
MASK = Path("left/mask/c/0/1")
MAP = Path("left/maps/normal/c/0/1/0")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tiny analysed field, an environment map, and each command's previous output (what a
    refused command must leave exactly as it was), made once for the module."""
    from lightstage.plan import PlanOptions, analyze_field, ingest, publish_field
    from lightstage.simulate.stage import SimulationOptions, simulate
    root = tmp_path_factory.mktemp("integrity")
    cap = simulate(SimulationOptions(out=root / "cap", grid=(8, 4), size=(48, 32)))
    field = ingest(cap, root / "field")
    analyze_field(field, PlanOptions(workers=1))
    env = root / "env.exr"
    imageio.write_image(env, np.ones((16, 32, 3), np.float32))
    previous = root / "previous"
    previous.mkdir()
    assert main(["relight", str(field), "--env", str(env), "--out", str(previous / "out.exr"),
                 "-q"]) == 0
    publish_field(field, previous / "asset" / "head.usd")
    return Path(field), env, previous


@pytest.fixture
def field(base, tmp_path):
    copy = tmp_path / "field"
    shutil.copytree(base[0], copy)
    shutil.copytree(base[2], tmp_path, dirs_exist_ok=True)   # the previous outputs
    return copy


# each command: its arguments, and what it must leave as it was when refused (the field
# itself for analyze, which writes into it)
def _relight(field, env, tmp_path):
    return ["relight", field, "--env", env, "--out", tmp_path / "out.exr"], tmp_path / "out.exr"


def _analyze(field, env, tmp_path):
    return ["analyze", field], field


def _publish(field, env, tmp_path):
    return (["publish", field, "--out", tmp_path / "asset" / "head.usd"], tmp_path / "asset")


def refused(command, field, env, tmp_path, capfd, culprit, extra=()):
    """Run ``command`` on the damaged field: refused, naming ``culprit``, nothing lost."""
    argv, previous = command(field, env, tmp_path)
    before = tree_hash(previous)
    code, text = run_cli(argv + list(extra), capfd)
    assert_refused(code, text, culprit)
    assert tree_hash(previous) == before, "a refused command changed its previous output"
    return text


@pytest.mark.parametrize("how,command", [
    ("delete", _relight), ("truncate", _relight), ("empty", _relight), ("extend", _relight),
    ("delete", _analyze), ("truncate", _analyze), ("extend", _analyze),
    ("delete", _publish), ("truncate", _publish),
])
def test_damaged_reflectance_chunk(base, field, tmp_path, capfd, how, command):
    damage(field / CHUNK, how)
    refused(command, field, base[1], tmp_path, capfd, field / CHUNK)


@pytest.mark.parametrize("piece,how,command", [
    (MASK, "delete", _analyze), (MASK, "delete", _publish), (MASK, "truncate", _analyze),
    (MAP, "delete", _publish), (MAP, "truncate", _publish), (MAP, "extend", _publish),
    (Path("left/reflectance/zarr.json"), "garbage", _relight),
    (Path("left/reflectance/zarr.json"), "garbage", _analyze),
    (Path("left/mask/zarr.json"), "garbage", _publish),
    (Path("left/maps/normal/zarr.json"), "garbage", _publish),
    (Path("left/zarr.json"), "garbage", _relight),
    (Path("left") / INTEGRITY, "garbage", _relight),
])
def test_damaged_pieces(base, field, tmp_path, capfd, piece, how, command):
    damage(field / piece, how)
    refused(command, field, base[1], tmp_path, capfd, field / piece)


def test_undamaged_copy_works(base, field, tmp_path, capfd):
    code, text = run_cli(_relight(field, base[1], tmp_path)[0], capfd)
    assert code == 0, text
    assert "WARNING" not in text
    assert ReflectanceField.open(field).verify() == []


def test_verify_finds_changed_bytes(field):
    chunk = field / CHUNK
    data = bytearray(chunk.read_bytes())
    data[100] ^= 0xFF                      # same size: only the checksum tells
    chunk.write_bytes(bytes(data))
    f = ReflectanceField.open(field)
    f.tile_view("left", f.tiles("left")[1])        # the per-read check is size only
    with pytest.raises(FieldError) as e:
        f.verify()
    assert str(chunk) in str(e.value) and "checksum" in str(e.value)


def test_tile_never_written_reads_as_zeros(field):
    # a tile of fill values has no chunk and no record (outside the subject)
    (field / CHUNK).unlink()
    index = json.loads((field / "left" / INTEGRITY).read_text())
    del index["arrays"]["reflectance"]["0/1/0/0"]
    (field / "left" / INTEGRITY).write_text(json.dumps(index))
    f = ReflectanceField.open(field)
    tile = f.tiles("left")[1]
    assert f.tile_is_empty("left", tile)
    assert not f.tile_view("left", tile).any()
    assert not f.read_tile("left", tile).any()
    assert f.tile_view("left", f.tiles("left")[0]).any()


def test_old_field_without_record_opens_with_warning(field, caplog):
    for p in field.glob("*/" + INTEGRITY):
        p.unlink()
    with caplog.at_level(logging.WARNING, logger="lightstage.field.store"):
        f = ReflectanceField.open(field)
    assert "no sizes or checksums" in caplog.text
    assert f.tile_view("left", f.tiles("left")[0]).any()
    assert f.verify()                       # warnings: nothing to check
    # a truncated raw chunk is still refused by its size
    damage(field / CHUNK, "truncate")
    with pytest.raises(FieldError, match="bytes"):
        f.tile_view("left", f.tiles("left")[1])


@pytest.mark.parametrize("command", [_relight, _analyze, _publish])
def test_verify_flag_checks_checksums(base, field, tmp_path, capfd, command):
    chunk = field / CHUNK
    data = bytearray(chunk.read_bytes())
    data[100] ^= 0xFF
    chunk.write_bytes(bytes(data))
    text = refused(command, field, base[1], tmp_path, capfd, chunk, ["--verify"])
    assert "checksum" in text
