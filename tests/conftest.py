"""Shared fixtures: small simulated captures and simple meshes, made once per test session."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("LIGHTSTAGE_PROGRESS", "0")


@pytest.fixture(scope="session", autouse=True)
def render_cache_folder(tmp_path_factory) -> Path:
    """The commands' render cache (``lightstage render``, ``view``) in the session's temporary
    folder, never the user's ``~/.cache``."""
    folder = tmp_path_factory.mktemp("render_cache")
    previous = os.environ.get("LIGHTSTAGE_RENDER_CACHE")
    os.environ["LIGHTSTAGE_RENDER_CACHE"] = str(folder)
    yield folder
    if previous is None:
        os.environ.pop("LIGHTSTAGE_RENDER_CACHE", None)
    else:
        os.environ["LIGHTSTAGE_RENDER_CACHE"] = previous


def make_sphere_obj(path: Path, radius: float = 0.1, subdivisions: int = 4) -> Path:
    import trimesh
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    # spherical UVs so the mesh can also serve as capture geometry
    v = s.vertices / radius
    uv = np.stack([0.5 + np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi), np.arccos(np.clip(v[:, 1], -1, 1)) / np.pi], 1)
    from lightstage.core.mesh import Mesh
    Mesh(s.vertices, s.faces, uv, s.vertices / radius, "sphere").write_obj(path)
    return path


@pytest.fixture(scope="session")
def sphere_obj(tmp_path_factory) -> Path:
    return make_sphere_obj(tmp_path_factory.mktemp("mesh") / "sphere.obj")


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory) -> Path:
    """The default head on a 16 x 8 grid at 96 x 64, two cameras, clean."""
    from lightstage.simulate.stage import SimulationOptions, simulate
    out = tmp_path_factory.mktemp("cap") / "small"
    simulate(SimulationOptions(out=out, grid=(16, 8), size=(96, 64)))
    return out


def shared_asset(tmp_path_factory, name: str, *, grid, size, seed: int, workers: int
                 ) -> tuple[Path, Path]:
    """``(field, asset)``: a capture simulated at ``grid`` x ``size``, ingested, analysed and
    published once per test session under ``name``; pytest-xdist workers share it through a
    lock on the session's folder (tests only read it)."""
    import fcntl
    from lightstage.plan import PlanOptions, analyze_field, ingest, publish_field
    from lightstage.simulate.stage import SimulationOptions, simulate
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent                        # the session's folder, above the workers'
    root = base / name
    root.mkdir(exist_ok=True)
    field, asset = root / "field", root / "assets" / "head.usd"
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (root / ".done").is_file():
            cap = simulate(SimulationOptions(out=root / "cap", grid=grid, size=size, seed=seed))
            ingest(cap, field)
            analyze_field(field, PlanOptions(workers=workers))
            assert publish_field(field, asset) == asset
            (root / ".done").touch()
    return field, asset


def damage(path: Path, how: str, garbage: bytes = b"\x00garbage{") -> None:
    """Damage a file as a disk, a copy or a user might: ``delete``, ``truncate`` (to half),
    ``empty``, ``extend`` (100 zero bytes more), ``garbage`` (replaced by ``garbage``) or
    ``flip`` (one byte changed, same size: only a checksum tells)."""
    if how == "delete":
        path.unlink()
    elif how == "truncate":
        os.truncate(path, path.stat().st_size // 2)
    elif how == "empty":
        os.truncate(path, 0)
    elif how == "extend":
        with open(path, "ab") as f:
            f.write(b"\0" * 100)
    elif how == "garbage":
        path.write_bytes(garbage)
    elif how == "flip":
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    else:
        raise ValueError(f"unknown damage {how!r}")


def run_cli(argv, capture) -> tuple[int, str]:
    """``lightstage ARGV`` in this process: its exit code and everything it printed
    (``capture``: pytest's ``capfd``, which sees what libraries print on the file descriptors
    too, or ``capsys``)."""
    from lightstage_tools.cli import main
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:             # argparse's usage errors (exit 2, as in a process)
        code = e.code
    out = capture.readouterr()
    return code, out.out + out.err


def tree_hash(path: Path) -> str:
    """sha256 over a file, or over a folder's names and file contents: "nothing lost" is this
    hash unchanged by a refused command."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_file():
        h.update(path.read_bytes())
        return h.hexdigest()
    for p in sorted(path.rglob("*")):
        h.update(str(p.relative_to(path)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def assert_refused(code: int, text: str, *culprits) -> None:
    """A hostile case's outcome: exit 2, every culprit (a file, a prim, a problem) named in the
    one error line, no traceback, and no library line printed after the error."""
    assert code == 2, text
    assert "Traceback" not in text, text
    errors = [line for line in text.splitlines() if ": error: " in line]
    assert errors, text
    for culprit in culprits:
        assert any(str(culprit) in line for line in errors), (culprit, text)
    last = text.strip().splitlines()[-1]
    assert not last.startswith(("PNG", "EXR", "OpenImageIO", "libpng", "Warning:", "Error:")), \
        text


def shot_stage(folder: Path, asset: Path, env: Path, name: str = "shot.usda"):
    """A saved shot ``folder / name`` (its path): the asset referenced at /World/face, a camera
    at /World/cam 0.6 m in front of it, a dome light at /World/dome with the lat-long ``env``."""
    from lightstage.asset import plugin_path
    plugin_path.register()
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux
    stage = Usd.Stage.CreateNew(str(Path(folder) / name))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetDefaultPrim(stage.DefinePrim("/World", "Xform"))
    stage.DefinePrim("/World/face").GetReferences().AddReference(str(asset))
    cam = UsdGeom.Camera.Define(stage, "/World/cam")
    UsdGeom.Xformable(cam).AddTranslateOp().Set(Gf.Vec3d(0, 0, 0.6))
    dome = UsdLux.DomeLight.Define(stage, "/World/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(env)))
    dome.CreateTextureFormatAttr("latlong")
    stage.GetRootLayer().Save()
    return Path(stage.GetRootLayer().realPath)
