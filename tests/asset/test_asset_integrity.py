"""Asset integrity: every data file recorded with its size and sha256 (files.json); readers
check presence and size, validate checks checksums and decodes everything; render fails on a
face whose asset, payload or root layer is damaged. Each damage: exit 2 (validate lists its
findings and exits 2 too), the file named, no traceback."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_refused, damage, run_cli, shot_stage, tree_hash

from lightstage.asset import integrity
from lightstage.core import imageio
from lightstage.core.errors import AssetError
from lightstage_tools.cli import main

pytestmark = pytest.mark.hostile

V = Path("head.data/v0001")
COEF = V / "field/left/diffuse_coefficients.exr"
SHADOW = V / "field/left/shadow_maps.exr"
NPZ = V / "field/left/diffuse_bases.npz"
VIEW_DIRECTIONS = V / "field/left/specular_view_directions.exr"
COVERAGE = V / "field/left/coverage.exr"
PAYLOAD = V / "head_payload.usd"
ROOT = Path("head.usd")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tiny published asset and an environment map, made once for the module."""
    from lightstage.plan import PlanOptions, analyze_field, ingest, publish_field
    from lightstage.simulate.stage import SimulationOptions, simulate
    root = tmp_path_factory.mktemp("asset_integrity")
    cap = simulate(SimulationOptions(out=root / "cap", grid=(8, 4), size=(48, 32)))
    field = ingest(cap, root / "field")
    analyze_field(field, PlanOptions(workers=1))
    publish_field(field, root / "assets" / "head.usd")
    env = root / "env.exr"
    imageio.write_image(env, np.ones((16, 32, 3), np.float32))
    # each command's previous output, which a refused command must leave exactly as it was
    previous = root / "previous"
    previous.mkdir()
    for command in (_relight, _render):
        argv, _ = command(root / "assets", env, previous)
        assert main([str(a) for a in argv] + ["-q"]) == 0
    return root / "assets", env, previous


@pytest.fixture
def asset(base, tmp_path):
    copy = tmp_path / "assets"
    shutil.copytree(base[0], copy)
    for name in ("out.exr", "render.exr"):
        shutil.copy(base[2] / name, tmp_path / name)
    return copy


def _damage(path: Path, how: str) -> None:
    damage(path, how, b"garbage, not USD\n")


# each command: its arguments, and what it must leave as it was when refused
def _relight(asset, env, tmp_path):
    return (["relight", asset / ROOT, "--env", env, "--out", tmp_path / "out.exr"],
            tmp_path / "out.exr")


def _validate(asset, env, tmp_path):
    return ["validate", asset / ROOT], asset


def _render(asset, env, tmp_path):
    shutil.copy(env, tmp_path / "env.exr")
    stage = shot_stage(tmp_path, asset / ROOT, tmp_path / "env.exr")
    return (["render", stage, "--camera", "/World/cam",
             "--res", "32x24", "--out", tmp_path / "render.exr"], tmp_path / "render.exr")


def refused(command, asset, env, tmp_path, capfd, *culprits, extra=()):
    """Run ``command`` on the damaged asset: refused, naming the culprits, nothing lost."""
    argv, previous = command(asset, env, tmp_path)
    before = tree_hash(previous)
    code, text = run_cli(list(argv) + list(extra), capfd)
    assert_refused(code, text, *culprits)
    assert tree_hash(previous) == before, "a refused command changed its previous output"
    return text


@pytest.mark.parametrize("piece,how", [
    (COEF, "truncate"), (COEF, "delete"), (SHADOW, "truncate"), (NPZ, "truncate"),
    (NPZ, "extend"), (PAYLOAD, "delete"), (PAYLOAD, "truncate"),
    (V / "maps/albedo.exr", "truncate"), (V / integrity.MANIFEST, "garbage"),
    (VIEW_DIRECTIONS, "delete"),
])
@pytest.mark.parametrize("command", [_validate, _relight, _render])
def test_damaged_file(base, asset, tmp_path, capfd, piece, how, command):
    _damage(asset / piece, how)
    refused(command, asset, base[1], tmp_path, capfd, piece.relative_to(V))


@pytest.mark.parametrize("command", [_validate, _relight, _render])
def test_garbage_root_layer(base, asset, tmp_path, capfd, command):
    _damage(asset / ROOT, "garbage")
    refused(command, asset, base[1], tmp_path, capfd, "head.usd")


def test_render_missing_asset_names_prim_and_file(base, asset, tmp_path, capfd):
    shutil.rmtree(asset)
    refused(_render, asset, base[1], tmp_path, capfd, "/World/face", "head.usd")


def test_render_names_the_face_prim_for_a_missing_file(base, asset, tmp_path, capfd):
    # an asset published before files.json: the missing file is found as it is read
    (asset / V / integrity.MANIFEST).unlink()
    _damage(asset / COEF, "delete")
    refused(_render, asset, base[1], tmp_path, capfd, "/World/face", COEF.name, "not found")
    refused(_relight, asset, base[1], tmp_path, capfd, COEF.name, "not found")


def test_validate_checks_checksums(base, asset, tmp_path, capfd):
    _damage(asset / SHADOW, "flip")
    refused(_validate, asset, base[1], tmp_path, capfd, "shadow_maps.exr", "checksum")


def test_undamaged_copy_works(base, asset, tmp_path, capfd):
    record = json.loads((asset / V / integrity.MANIFEST).read_text())["files"]
    assert "head_payload.usd" in record and "field/left/diffuse_coefficients.exr" in record
    for command in (_validate, _relight, _render):
        code, text = run_cli(command(asset, base[1], tmp_path)[0], capfd)
        assert code == 0, text
        assert "WARNING" not in text


def test_old_asset_without_record_opens_with_warning(base, asset, tmp_path, capfd, caplog):
    (asset / V / integrity.MANIFEST).unlink()
    with caplog.at_level(logging.WARNING):
        code, text = run_cli(_relight(asset, base[1], tmp_path)[0], capfd)
    assert code == 0, text
    assert "no sizes or checksums" in caplog.text + text
    code, text = run_cli(_validate(asset, base[1], tmp_path)[0], capfd)
    assert code == 0 and "no record" in text
    # without a record a truncated image is still found by validate's full decode
    _damage(asset / SHADOW, "truncate")
    refused(_validate, asset, base[1], tmp_path, capfd, "shadow_maps.exr")


def test_check_raises_asset_error_naming_file(asset):
    _damage(asset / COEF, "extend")
    with pytest.raises(AssetError) as e:
        integrity.check(asset / V)
    assert str(asset / COEF) in str(e.value)


def test_relight_verify_checks_checksums(base, asset, tmp_path, capfd):
    code, text = run_cli(_relight(asset, base[1], tmp_path)[0] + ["--verify"], capfd)
    assert code == 0, text
    _damage(asset / SHADOW, "flip")
    refused(_relight, asset, base[1], tmp_path, capfd, "shadow_maps.exr", "checksum",
            extra=["--verify"])


@pytest.mark.parametrize("command", [_validate, _relight, _render])
def test_wrong_size_coverage_map(base, asset, tmp_path, capfd, command):
    # an asset without records (published before them), so that only the readers' own checks
    # of the image against the texture's size can tell
    (asset / V / integrity.MANIFEST).unlink()
    imageio.write_image(asset / COVERAGE, np.ones((7, 5, 1), np.float32))
    refused(command, asset, base[1], tmp_path, capfd, "coverage.exr")
