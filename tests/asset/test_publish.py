"""`lightstage publish` end to end: a simulated capture (the paper's 64 x 32 grid, two
cameras) -> ingest -> analyze -> publish at the default settings, and the issue's figures:
the asset at least 20x smaller than the raw half-float image-space field, its relit texture
within 40 dB PSNR of the relit uncompressed texel field under two real environments, a kill
during publish leaving the previous asset intact, a plain USD process opening it,
`lightstage validate` passing."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from importlib import resources
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import shared_asset

from lightstage.relight import environment
from lightstage.core import imageio
from lightstage.asset import layout, read, texel_field as texrelight
from lightstage.core import writer
from lightstage.plan import PlanOptions, ingest, publish_field
from lightstage.texture.bake import WHITE, Baker
from lightstage.texture.compress import DEFAULT_K, DEFAULT_METHOD, specular_k
from lightstage.field.store import ReflectanceField
from lightstage.core.metrics import psnr
from lightstage.relight.weighted_sum import eq4_weights, relight_functions
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate

REPO = Path(__file__).resolve().parents[2]
ENVMAPS = sorted(Path(str(resources.files("lightstage") / "data" / "envmaps")).glob("*.hdr"))


def cli(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "lightstage_tools.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600, **kwargs)


def temporaries(folder: Path) -> list[Path]:
    """What writers left under ``folder``: temporaries and their locks."""
    return [p for p in folder.rglob("*") if writer.TMP_TAG in p.name]


def copy_asset(root: Path, folder: Path) -> Path:
    """A copy of the asset at ``root`` (root layer and data folder) in ``folder``."""
    shutil.copy2(root, folder / root.name)
    shutil.copytree(layout.data_folder(root), folder / layout.data_folder(root).name)
    return folder / root.name


def folder_digest(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (hidden ones too) -> sha256."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    """The default asset of an analysed 64 x 32-grid capture at 160 x 120, two cameras."""
    return shared_asset(tmp_path_factory, "publish-e2e", grid=(64, 32), size=(160, 120), seed=3,
                        workers=2)


@pytest.mark.slow
def test_the_asset_is_50x_smaller_than_the_raw_field(published):
    """Every file of the asset counted (root layer, payload, maps, previews); 65x on the
    benchmark's capture at this size, 148x at the paper's 720 x 480 (docs/compression.md)."""
    field_path, asset = published
    field = ReflectanceField.open(field_path)
    n = len(field.basis)
    raw = sum(field.camera(c).width * field.camera(c).height * n * 3 * 2 for c in field.cameras)
    size = asset.stat().st_size + sum(p.stat().st_size for p in
                                      layout.data_folder(asset).rglob("*") if p.is_file())
    assert raw / size >= 50, f"{raw / size:.1f}x ({size / 1e6:.1f} MB for {raw / 1e6:.0f} MB)"


@pytest.mark.slow
def test_relit_asset_matches_the_uncompressed_texel_field_to_40_db(published):
    field_path, asset = published
    view = texrelight.open_texel_asset(asset)
    assert view.compression == DEFAULT_METHOD and view.k == DEFAULT_K
    assert [l.camera_name for l in view.layers] == ["left", "right"]
    basis = view.basis
    from lightstage_tools.benchmarks.bench_compress import sun_environment
    envs = [environment.load(p) for p in ENVMAPS] + [sun_environment(64)]
    maps = np.stack([environment.project(e, basis) for e in envs])
    weights = eq4_weights(basis, maps)
    relit = view.relight(weights)
    baker = Baker(field_path)                 # the same bake publish made, never compressed
    assert baker.texel_resolution == view.texel_resolution
    reference = texrelight.relight_baked(baker, weights)
    covered = view.image("coverage")[..., 0] > 0
    assert covered.sum() > 5000
    assert np.all(relit[:, ~covered] == 0)
    # the shipped environments, then the sharp sun: one light's error shows (44.9, 52.5 and
    # 41.0 dB on the benchmark's capture at this size)
    for k, name in enumerate([p.name for p in ENVMAPS] + ["sun"]):
        value = psnr(relit[k], reference[k], covered)
        assert value >= (42.0 if k < len(ENVMAPS) else 38.0), f"{name}: {value:.2f} dB"


@pytest.mark.slow
def test_layers_decode_to_the_baked_functions(published):
    field_path, asset = published
    view = texrelight.open_texel_asset(asset)
    baker = Baker(field_path)
    layer = view.layer("right")
    tile = next(t for t in view.tiles() if layer.decode_tile(t) is not None
                and len(layer.decode_tile(t)) > 1000)
    got = layer.decode_tile(tile)
    want = baker.layer_tile("right", tile)
    assert np.array_equal(got.rows, want.rows) and np.array_equal(got.cols, want.cols)
    assert np.allclose(got.weight, want.weight, atol=1e-3)             # half-float weights
    assert np.allclose(got.view_directions, want.view_directions, atol=1e-6)
    assert np.array_equal(got.shadow, want.shadow)                     # bits are exact
    # the decoded functions are what the layer relights from its coefficients
    R_got, R_want = got.reflectance(), want.reflectance()
    w = np.random.default_rng(0).uniform(0, 1, (2, len(view.basis), 3))
    assert np.allclose(relight_functions(R_got, w), layer.relight(w)[:, got.rows, got.cols],
                       rtol=1e-3, atol=1e-5)
    # and close to the bake: per function a few per cent (k = 96 of 6144 dimensions), under
    # a uniform sky about one per cent (1.07%: the 8-bit coefficient codes)
    rel = np.linalg.norm(R_got - R_want, axis=(1, 2)) / np.linalg.norm(R_want, axis=(1, 2))
    assert np.median(rel) < 0.15
    sky = np.repeat(view.basis.solid_angles[None, :, None], 3, axis=2)
    a, b = relight_functions(R_got, sky)[0], relight_functions(R_want, sky)[0]
    assert np.median(np.abs(a - b) / b) < 0.015
    assert np.allclose(got.diffuse + got.specular[..., None] * WHITE, R_got, atol=1e-6)
    # the analysis' specular part is there and not trivial
    assert want.specular.max() > 0 and not want.shadow.all()
    # the texel table recomputed from the published mesh is the bake's
    g = view.geometry()
    assert np.array_equal(g.prim, baker.geometry.prim)
    assert np.allclose(g.points, baker.geometry.points)


@pytest.mark.slow
def test_coefficients_are_tiled_half_float_zip_exrs(published):
    _, asset = published
    a = read.open_asset_view(asset)
    for layer in a.layers:
        for key in ("diffuse_coefficients", "specular_coefficients"):
            inp = oiio.ImageInput.open(str(layer.files[key]))
            spec = inp.spec()
            inp.close()
            # the specular component has its own, lower rank
            assert spec.nchannels == (DEFAULT_K if key == "diffuse_coefficients"
                                      else specular_k(DEFAULT_K))
            assert spec.format == oiio.TypeDesc(oiio.HALF)
            assert (spec.tile_width, spec.tile_height) == (64, 64)
            assert spec.get_string_attribute("compression") in ("zip", "zips")
        bits = layer.shadow_bits()
        assert bits.dtype == np.uint32 and bits.shape[2] == 2048 // 32
        bases, mean = layer.bases("diffuse")
        assert bases.dtype == np.float16 and bases.shape[1:] == (DEFAULT_K, 2048, 3)
        assert mean.shape == (bases.shape[0], 2048, 3)


@pytest.mark.slow
def test_validate_passes_and_a_plain_usd_process_opens_the_asset(published):
    _, asset = published
    proc = cli("validate", asset, "--strict")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    code = textwrap.dedent(f"""
        from pxr import Usd
        stage = Usd.Stage.Open({str(asset)!r})
        field = stage.GetPrimAtPath("/head/field")
        print(field.GetTypeName())
        for target in field.GetRelationship("lightStage:layers").GetTargets():
            layer = stage.GetPrimAtPath(target)
            d = layer.GetPrimDefinition()
            print(layer.GetName(), layer.GetTypeName(), layer.IsA(Usd.Typed),
                  bool(d.GetAttributeDefinition("lightStage:layer:coverage")),
                  layer.GetAttribute("lightStage:layer:camera").Get(),
                  layer.GetAttribute("lightStage:diffuse:coefficients").Get().resolvedPath != "")
    """)
    env = {"PXR_PLUGINPATH_NAME": str(REPO / "plugins" / "lightStage")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.split("\n")
    assert lines[0] == "LightStageReflectanceField"
    assert lines[1:3] == ["left LightStageFieldLayer True True left True",
                          "right LightStageFieldLayer True True right True"]


@pytest.mark.slow
def test_relight_command_writes_the_asset_texture(published, tmp_path):
    _, asset = published
    out = tmp_path / "tex.exr"
    proc = cli("relight", asset, "--env", ENVMAPS[1], "--out", out)
    assert proc.returncode == 0, proc.stderr
    written, _ = imageio.read_image(out)
    view = texrelight.open_texel_asset(asset)
    basis = view.basis
    weights = eq4_weights(basis, environment.project(environment.load(ENVMAPS[1]), basis)[None])
    assert written.shape == (*view.texel_resolution[::-1], 3)
    assert np.allclose(written, view.relight(weights)[0], rtol=1e-5, atol=1e-7)


def _kill_publish(field, out: Path, when: str) -> subprocess.CompletedProcess:
    """Start a publish of ``field`` onto ``out`` and SIGKILL it ``when`` = ``baking`` (once it
    has read the field) or ``writing`` (once its version's temporary folder exists)."""
    env = dict(os.environ, LIGHTSTAGE_PROGRESS="0")
    proc = subprocess.Popen([sys.executable, "-m", "lightstage_tools.cli", "publish", str(field),
                             "--out", str(out), "--k", "8", "--resolution", "96"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    seen = threading.Event()

    def watch():
        for line in proc.stderr:
            if "read field" in line:            # the publish stage begins: it bakes
                seen.set()
    threading.Thread(target=watch, daemon=True).start()
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        if when == "baking" and seen.is_set():
            break
        if when == "writing" and temporaries(layout.data_folder(out)):
            break
        time.sleep(0.002)
    assert proc.poll() is None, "the publish finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("when", ["baking", "writing"])
def test_a_kill_during_publish_leaves_the_previous_asset(published, tmp_path, when):
    field, asset = published
    out = copy_asset(asset, tmp_path)
    before = folder_digest(tmp_path)
    _kill_publish(field, out, when)
    # untouched, but for the killed publish's temporaries: its bake's pieces beside the asset
    # (from the moment it read the field) and, once it was writing, its version's folder
    assert {k: v for k, v in folder_digest(tmp_path).items() if writer.TMP_TAG not in k} == before
    data = layout.data_folder(out)
    left = [p for p in temporaries(tmp_path) if not p.is_relative_to(data)]
    assert all(p.relative_to(tmp_path).parts[0].startswith(f".{out.stem}.pieces.")
               for p in left), left
    assert bool(temporaries(data)) == (when == "writing")
    assert cli("validate", out).returncode == 0
    assert texrelight.open_texel_asset(out).k == DEFAULT_K
    # the next publish replaces the asset and clears what the killed one left
    proc = cli("publish", field, "--out", out, "--k", "8", "--resolution", "96")
    assert proc.returncode == 0, proc.stderr
    assert temporaries(tmp_path) == []
    assert [p.name for p in layout.data_folder(out).iterdir()] == ["v0002"]
    assert texrelight.open_texel_asset(out).k == 8


@pytest.fixture(scope="module")
def scattered_field(tmp_path_factory):
    root = tmp_path_factory.mktemp("scattered")
    cap = simulate(SimulationOptions(out=root / "cap", grid=None, lights=64, size=(48, 32),
                                     cameras=[CameraPlacement("left", -30)]))
    return ingest(cap, root / "field")


def test_publish_refuses_dct_on_a_scattered_basis(scattered_field, tmp_path):
    proc = cli("publish", scattered_field, "--out", tmp_path / "a.usd", "--compression", "dct")
    assert proc.returncode == 2
    assert "dct needs a grid basis" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_publish_takes_any_basis_with_pca_and_relights(scattered_field, tmp_path):
    root = publish_field(scattered_field, tmp_path / "dome.usd")
    view = texrelight.open_texel_asset(root)
    assert view.basis.grid is None and len(view.layers) == 1
    weights = eq4_weights(view.basis, np.ones((1, len(view.basis), 3)))
    relit = view.relight(weights)
    reference = texrelight.relight_baked(Baker(scattered_field), weights)
    covered = view.image("coverage")[..., 0] > 0
    assert psnr(relit[0], reference[0], covered) > 40
    assert cli("validate", root).returncode == 0


def test_publish_names_a_missing_field(tmp_path):
    proc = cli("publish", tmp_path / "nothing", "--out", tmp_path / "a.usd")
    assert proc.returncode == 2
    assert "nothing" in proc.stderr and "not a reflectance field" in proc.stderr


@pytest.mark.slow
def test_the_asset_has_the_permissions_of_ordinary_files(published):
    _, asset = published
    umask = os.umask(0)
    os.umask(umask)
    data = layout.data_folder(asset)
    for p in [asset, data, *data.rglob("*")]:
        want = (0o777 if p.is_dir() else 0o666) & ~umask
        assert p.stat().st_mode & 0o777 == want, p


@pytest.mark.slow
def test_a_dct_asset_relights_by_the_cosine_coefficients(published, tmp_path):
    from lightstage.texture.compress import DCTCodec, dct_relight_coefficients
    field, _ = published
    root = publish_field(field, tmp_path / "dct" / "head.usd",
                         PlanOptions(compression="dct", k=8, resolution=96))
    assert cli("validate", root).returncode == 0
    view = texrelight.open_texel_asset(root)
    assert (view.compression, view.k, view.tile_size) == ("dct", 8, 0)
    layer = view.layers[0]
    diffuse, specular = layer.component("diffuse"), layer.component("specular")
    assert diffuse.k == 3 * 8 and specular.k == 8                 # k per colour channel
    # Smith and Rowe: the relit value is the dot product of the function's DCT coefficients
    # with those of the weight image (transformed once)
    maps = environment.project(environment.load(ENVMAPS[0]), view.basis)[None]
    weights = eq4_weights(view.basis, maps)
    light = dct_relight_coefficients(DCTCodec(view.basis, 8), weights)[0]   # (k, 3)
    rows, cols = np.nonzero(layer.weight > 0)
    a_d = diffuse.coefficients[rows, cols].reshape(-1, 3, 8)
    a_s = specular.coefficients[rows, cols]
    dots = np.einsum("mck,kc->mc", a_d, light) + np.einsum("mk,kc->mc", a_s, light) * WHITE
    assert np.allclose(layer.relight(weights)[0, rows, cols], dots, rtol=2e-3, atol=1e-4)


# -- what publish may replace ------------------------------------------------------------------
def main(argv: list[str]) -> int:
    """The ``lightstage`` command in this process (its exit status; messages on stderr)."""
    from lightstage_tools.cli import main as lightstage
    return lightstage(argv)


def _user_shot(root: Path) -> Path:
    """``proj/shot/``: the user's own shot.usd (no lightstage marker), notes and textures."""
    from pxr import Usd, UsdGeom
    shot = root / "proj" / "shot"
    (shot / "textures").mkdir(parents=True)
    stage = Usd.Stage.CreateNew(str(shot / "shot.usd"))
    UsdGeom.Xform.Define(stage, "/shot")
    stage.GetRootLayer().Save()
    (shot / "notes.txt").write_text("precious")
    (shot / "textures" / "skin.exr").write_bytes(b"not really an image")
    return shot


@pytest.mark.parametrize("case", ["the input", "the input's parent", "inside the input",
                                  "a folder of user files", "the user's shot.usd",
                                  "an unrelated file"])
def test_publish_refuses_what_it_did_not_write(scattered_field, capsys, case):
    # the field and the user's files under one root, hashed before and after
    root = scattered_field.parent
    shot = root / "proj" / "shot"
    if not shot.exists():
        _user_shot(root)
    out = {"the input": scattered_field, "the input's parent": root,
           "inside the input": scattered_field / "face.usd", "a folder of user files": shot,
           "the user's shot.usd": shot / "shot.usd", "an unrelated file": shot / "notes.txt"}[case]
    before = folder_digest(root)
    assert main(["publish", str(scattered_field), "--out", str(out)]) == 2
    assert str(out) in capsys.readouterr().err
    assert folder_digest(root) == before                 # nothing changed, nothing added
    assert sorted(p.name for p in root.iterdir()) == ["cap", "field", "proj"]


def test_publish_beside_the_users_files_and_over_its_own_output(scattered_field, tmp_path):
    shot = _user_shot(tmp_path)
    users = folder_digest(shot)
    out = shot / "face.usd"
    for run in (1, 2):
        proc = cli("publish", scattered_field, "--out", out, "--resolution", "32")
        assert proc.returncode == 0, proc.stderr
        # the user's files untouched; the root layer at exactly --out, one version beside it
        assert {k: v for k, v in folder_digest(shot).items() if k in users} == users
        assert sorted(p.name for p in shot.iterdir()) == ["face.data", "face.usd", "notes.txt",
                                                          "shot.usd", "textures"]
        assert [p.name for p in layout.data_folder(out).iterdir()] == [f"v000{run}"]
        from pxr import Usd
        stage = Usd.Stage.Open(str(out))
        assert stage.GetPrimAtPath("/face/field").GetTypeName() == "LightStageReflectanceField"
        view = read.open_asset_view(out)
        assert view.directory == layout.data_folder(out) / f"v000{run}"
        assert all(p is None or view.directory in p.parents for p in view.files.values())
        assert all(view.directory in p.parents for layer in view.layers
                   for p in layer.files.values() if p is not None)
    assert temporaries(shot) == []


@pytest.mark.parametrize("case", ["the capture", "inside the capture", "the capture's parent"])
def test_the_pipeline_refuses_its_input_before_any_work(scattered_field, capsys, case):
    root = scattered_field.parent
    cap = root / "cap"
    out = {"the capture": cap, "inside the capture": cap / "face.usd",
           "the capture's parent": root}[case]
    before = folder_digest(root)
    assert main(["pipeline", str(cap), "--out", str(out), "--workers", "0"]) == 2
    assert str(out) in capsys.readouterr().err
    assert folder_digest(root) == before                 # no work folder, nothing written
