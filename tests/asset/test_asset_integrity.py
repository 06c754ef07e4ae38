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
from conftest import damage, run_cli

from lightstage.asset import integrity
from lightstage.core import imageio
from lightstage.core.errors import AssetError

V = Path("head.data/v0001")
COEF = V / "field/left/diffuse_coefficients.exr"
SHADOW = V / "field/left/shadow_maps.exr"
NPZ = V / "field/left/diffuse_bases.npz"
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
    return root / "assets", env


@pytest.fixture
def asset(base, tmp_path):
    copy = tmp_path / "assets"
    shutil.copytree(base[0], copy)
    return copy


def _damage(path: Path, how: str) -> None:
    damage(path, how, b"garbage, not USD\n")


def _scene(folder: Path, asset: Path) -> Path:
    """A stage referencing the asset at /World/face, with a camera and a dome light."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux
    path = folder / "shot.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.DefinePrim("/World/face").GetReferences().AddReference(str(asset))
    cam = UsdGeom.Camera.Define(stage, "/World/cam")
    UsdGeom.Xformable(cam).AddTranslateOp().Set(Gf.Vec3d(0, 0, 0.6))
    dome = UsdLux.DomeLight.Define(stage, "/World/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(folder / "env.exr")))
    dome.CreateTextureFormatAttr("latlong")
    stage.GetRootLayer().Save()
    return path


def _relight(asset, env, tmp_path):
    return ["relight", asset / ROOT, "--env", env, "--out", tmp_path / "out.exr"]


def _validate(asset, env, tmp_path):
    return ["validate", asset / ROOT]


def _render(asset, env, tmp_path):
    shutil.copy(env, tmp_path / "env.exr")
    return ["render", _scene(tmp_path, asset / ROOT), "--camera", "/World/cam",
            "--res", "32x24", "--out", tmp_path / "render.exr"]


@pytest.mark.parametrize("piece,how", [
    (COEF, "truncate"), (COEF, "delete"), (SHADOW, "truncate"), (NPZ, "truncate"),
    (NPZ, "extend"), (PAYLOAD, "delete"), (PAYLOAD, "truncate"),
    (V / "maps/albedo.exr", "truncate"), (V / integrity.MANIFEST, "garbage"),
])
@pytest.mark.parametrize("command", [_validate, _relight, _render])
def test_damaged_file(base, asset, tmp_path, capsys, piece, how, command):
    _damage(asset / piece, how)
    code, text = run_cli(command(asset, base[1], tmp_path), capsys)
    assert code == 2, text
    assert str(piece.relative_to(V) if piece != ROOT else piece) in text
    assert "Traceback" not in text


@pytest.mark.parametrize("command", [_validate, _relight, _render])
def test_garbage_root_layer(base, asset, tmp_path, capsys, command):
    _damage(asset / ROOT, "garbage")
    code, text = run_cli(command(asset, base[1], tmp_path), capsys)
    assert code == 2, text
    assert "head.usd" in text and "Traceback" not in text


def test_render_missing_asset_names_prim_and_file(base, asset, tmp_path, capsys):
    argv = _render(asset, base[1], tmp_path)
    shutil.rmtree(asset)
    code, text = run_cli(argv, capsys)
    assert code == 2, text
    assert "/World/face" in text and "head.usd" in text and "Traceback" not in text


def test_validate_checks_checksums(base, asset, tmp_path, capsys):
    _damage(asset / SHADOW, "flip")
    code, text = run_cli(_validate(asset, base[1], tmp_path), capsys)
    assert code == 2, text                   # a finding (error): the asset is bad input
    assert "shadow_maps.exr" in text and "checksum" in text


def test_undamaged_copy_works(base, asset, tmp_path, capsys):
    record = json.loads((asset / V / integrity.MANIFEST).read_text())["files"]
    assert "head_payload.usd" in record and "field/left/diffuse_coefficients.exr" in record
    for command in (_validate, _relight, _render):
        code, text = run_cli(command(asset, base[1], tmp_path), capsys)
        assert code == 0, text
        assert "WARNING" not in text


def test_old_asset_without_record_opens_with_warning(base, asset, tmp_path, capsys, caplog):
    (asset / V / integrity.MANIFEST).unlink()
    with caplog.at_level(logging.WARNING):
        code, text = run_cli(_relight(asset, base[1], tmp_path), capsys)
    assert code == 0, text
    assert "no sizes or checksums" in caplog.text + text
    code, text = run_cli(_validate(asset, base[1], tmp_path), capsys)
    assert code == 0 and "no record" in text
    # without a record a truncated image is still found by validate's full decode
    _damage(asset / SHADOW, "truncate")
    code, text = run_cli(_validate(asset, base[1], tmp_path), capsys)
    assert code != 0 and "shadow_maps.exr" in text and "Traceback" not in text


def test_check_raises_asset_error_naming_file(asset):
    _damage(asset / COEF, "extend")
    with pytest.raises(AssetError) as e:
        integrity.check(asset / V)
    assert str(asset / COEF) in str(e.value)


def test_relight_verify_checks_checksums(base, asset, tmp_path, capsys):
    code, text = run_cli(_relight(asset, base[1], tmp_path) + ["--verify"], capsys)
    assert code == 0, text
    _damage(asset / SHADOW, "flip")
    code, text = run_cli(_relight(asset, base[1], tmp_path) + ["--verify"], capsys)
    assert code == 2, text
    assert "shadow_maps.exr" in text and "checksum" in text and "Traceback" not in text
