"""The plan: the steps described once and run by both executors.

- a step added to the plan (here, in the test alone) runs in this process and on Dask;
- ``--eta`` chosen at analysis survives into the asset and the renderer uses it;
- the Dask pipeline's asset equals ``ingest`` + ``analyze`` + ``publish``'s: every data file
  byte for byte and every USD attribute but the recorded executor, on a plain, an
  ``--artifacts`` and a ``--polarized`` capture.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lightstage.asset import integrity, plugin_path
from lightstage.field.store import ReflectanceField
from lightstage.plan import PLAN, PlanOptions, Step, analyze_field, ingest, publish_field
from lightstage.plan.options import ANALYZE
from lightstage.plan.steps import CAMERA, plan_table
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera, simulate

plugin_path.register()
from pxr import Sdf, Usd  # noqa: E402

#: tiny captures: 16 x 8 lights at 48 x 32 pixels, two cameras
SIZE = (48, 32)
OPTIONS = dict(tile=16, tiles_per_task=2, texel_tiles_per_task=1, workers=1, k=8)
EPOCH = "1700000000"


def small_capture(root: Path, **kw) -> Path:
    return simulate(SimulationOptions(out=root / "cap", grid=(16, 8), size=SIZE, seed=3, **kw))


def in_process(cap: Path, root: Path, options: PlanOptions, plan=PLAN) -> Path:
    field = ingest(cap, root / "field", options, plan=plan)
    analyze_field(field, options, plan=plan)
    return publish_field(field, root / "a" / "face.usd", options, plan=plan)


# --- a step added to the plan runs in both executors -----------------------------------------

def _count_valid(context, camera, piece, inputs):
    """The test's step: record the camera's valid lights and who ran it."""
    field = context.open_field()
    n = int(field.valid(camera).sum())
    field.set_camera_attrs(camera, test_step={"valid": n, "executor": context.executor})
    return n


TEST_STEP = Step("count valid", ANALYZE, CAMERA, reads="valid lights", writes="test_step",
                 decides="-", run=_count_valid)


@pytest.mark.slow
def test_a_step_added_to_the_plan_runs_in_both_executors(tmp_path, monkeypatch):
    from distributed import LocalCluster
    from lightstage_pipeline import PipelineOptions, run_pipeline
    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)
    after = [s.name for s in PLAN].index("record") + 1
    plan = PLAN[:after] + (TEST_STEP,) + PLAN[after:]
    cap = small_capture(tmp_path)
    in_process(cap, tmp_path, PlanOptions(**OPTIONS), plan=plan)
    # a real Dask cluster, its worker in this process (the test's step is not importable
    # by another process)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster:
        report = run_pipeline(cap, tmp_path / "b" / "face.usd",
                              PipelineOptions(plan=PlanOptions(**OPTIONS), work=tmp_path / "w",
                                              scheduler=cluster.scheduler_address), plan=plan)
    assert report.counts["count valid"] == {"done": 2, "skipped": 0}
    n = 16 * 8                             # a clean capture: every light usable
    for field, executor in ((tmp_path / "field", "in-process"), (tmp_path / "w" / "field", "dask")):
        f = ReflectanceField.open(field)
        for camera in f.cameras:
            assert f.camera_attrs(camera)["test_step"] == {"valid": n, "executor": executor}
    # and the real plan does not have it
    field = ingest(cap, tmp_path / "plain", PlanOptions(**OPTIONS))
    analyze_field(field, PlanOptions(**OPTIONS))
    assert "test_step" not in ReflectanceField.open(field).camera_attrs("left")


def _scratch_seen(context, camera, piece, inputs):
    """The test's step: which cameras' scratch frames are on disk as this camera's decode
    begins."""
    here = sorted(p.name for p in (Path(context.work) / "scratch").glob(".*.frames.scratch")
                  if p.stat().st_blocks)
    context.open_field().set_camera_attrs(camera, scratch_seen=here)
    return None


def test_ingest_runs_one_camera_at_a_time_with_one_camera_s_scratch_on_disk(tmp_path):
    """In the in-process executor (the Dask one: tests/plan/test_pipeline.py) each camera's
    ingest steps run before the next camera's, the first camera's scratch removed by
    ``release`` before the second's frames are decoded; the analysis stays step by step."""
    from lightstage.capture import manifest as capmod
    from lightstage.plan.local import Context, run_local
    from lightstage.plan.options import INGEST
    from lightstage.plan.steps import schedule, stage_steps
    cap = small_capture(tmp_path)
    at = [s.name for s in PLAN].index("decode")
    plan = PLAN[:at] + (Step("seen", INGEST, CAMERA, reads="-", writes="-", decides="-",
                             run=_scratch_seen),) + PLAN[at:]
    field = ReflectanceField.create(tmp_path / "field", capmod.load(cap).basis, tile=16,
                                    in_place=True)
    context = Context(capture=str(cap), field=str(field.path), work=str(tmp_path / "work"),
                      options=PlanOptions(**OPTIONS), executor="test")
    order = [(s.name, c, f) for s, c, f in schedule(stage_steps(plan, INGEST), context)]
    per_camera = ["seen", "decode", "unusable", "assemble", "release", "polarized"]
    assert order == ([("cameras", None, None)]
                     + [(n, "left", None) for n in per_camera]
                     + [(n, "right", "left" if n == "seen" else None) for n in per_camera]
                     + [("geometry", None, None)])
    run_local(stage_steps(plan, INGEST), context)
    seen = {c: context.open_field().camera_attrs(c)["scratch_seen"] for c in ("left", "right")}
    assert seen == {"left": [], "right": []}      # left's scratch is gone before right's decode
    assert not list((tmp_path / "work" / "scratch").glob(".*.frames.scratch"))
    context.open_field().commit()
    analysis = [(s.name, c) for s, c, _ in schedule(stage_steps(PLAN, ANALYZE), context)]
    assert analysis[:2] == [("prepare", "left"), ("prepare", "right")]


def test_readme_shows_the_plan():
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert plan_table() in readme, "README's table of the plan's steps is out of date"


# --- eta: analysis -> field -> asset -> renderer ---------------------------------------------

def shot(root: Path, asset: Path, camera) -> Path:
    """A stage referencing the asset, with ``camera`` and a dome light."""
    from importlib import resources
    from pxr import UsdGeom, UsdLux
    from lightstage.render.scene import stage_from_usd
    from lightstage.render.usdcamera import define_camera
    stage = Usd.Stage.CreateNew(str(root / "shot.usda"))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.DefinePrim("/World/face").GetReferences().AddReference(str(asset))
    define_camera(stage, "/World/cam", camera, usd_from_stage=np.linalg.inv(stage_from_usd(stage)))
    dome = UsdLux.DomeLight.Define(stage, "/World/dome")
    env = resources.files("lightstage") / "data" / "envmaps" / "royal_esplanade_1k.hdr"
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(env)))
    dome.CreateTextureFormatAttr("latlong")
    stage.GetRootLayer().Save()
    return root / "shot.usda"


@pytest.mark.slow
def test_eta_survives_analyze_publish_render(tmp_path):
    from lightstage.asset.read import open_asset_view
    from lightstage.render.renderer import Renderer
    from lightstage.render.scene import SceneReader
    cap = small_capture(tmp_path)
    options = dataclasses.replace(PlanOptions(**OPTIONS), eta=1.6)
    root = in_process(cap, tmp_path, options)
    field = ReflectanceField.open(tmp_path / "field")
    assert {field.camera_attrs(c)["analysis"]["eta"] for c in field.cameras} == {1.6}
    assert open_asset_view(root).eta == pytest.approx(1.6)
    # a new view 20 degrees beside the capture cameras: Fresnel's ratio is not 1 there
    camera = make_camera(CameraPlacement("new", 20.0, 10.0), SimulationOptions(out=None, size=SIZE))
    reader = SceneReader(str(shot(tmp_path, root, camera)))
    items, view = reader.items(), reader.camera("/World/cam", resolution=SIZE)

    def render(eta=None):
        renderer = Renderer()
        face = renderer.face(items.faces[0])
        if eta is None:
            assert face.eta == pytest.approx(1.6)          # read from the asset
        else:
            face.eta = eta
        return renderer.render(items, view, components=("specular",)).rgb

    # lightStage:eta is a float attribute: the asset holds 1.6 as a 32-bit float
    with_asset, at_default, explicit = render(), render(1.4), render(float(np.float32(1.6)))
    assert np.abs(with_asset).max() > 0
    assert np.abs(with_asset - at_default).max() > 1e-4 * np.abs(with_asset).max()
    np.testing.assert_array_equal(with_asset, explicit)


# --- the two executors' assets are equal ------------------------------------------------------

CAPTURES = {"plain": {}, "artifacts": {"artifacts": True}, "polarized": {"polarized": True}}


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as c:
        yield c


@pytest.fixture(scope="module", params=list(CAPTURES))
def both(request, tmp_path_factory, cluster):
    """One capture of each kind through both executors: (kind, capture, the in-process root
    layer, the pipeline's)."""
    from lightstage_pipeline import PipelineOptions, run_pipeline
    root = tmp_path_factory.mktemp(request.param)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOURCE_DATE_EPOCH", EPOCH)
        cap = small_capture(root, **CAPTURES[request.param])
        a = in_process(cap, root, PlanOptions(**OPTIONS))
        report = run_pipeline(cap, root / "b" / "face.usd",
                              PipelineOptions(plan=PlanOptions(**OPTIONS), work=root / "work",
                                              scheduler=cluster.scheduler_address))
    return request.param, cap, a, report.asset


USD_LAYERS = (".usd", ".usda", ".usdc")


def data_files(root: Path) -> dict[str, bytes]:
    """Every file of the asset at ``root`` but its USD layers (compared attribute by attribute,
    since they record the executor), by path relative to the root layer's folder; the version's
    record of its files (``files.json``) without its entries for those layers."""
    out = {}
    for p in root.parent.rglob("*"):
        if not p.is_file() or p.suffix in USD_LAYERS:
            continue
        data = p.read_bytes()
        if p.name == integrity.MANIFEST:
            record = json.loads(data)
            files = record["files"]
            for name in [n for n in files if Path(n).suffix in USD_LAYERS]:
                del files[name]
            data = json.dumps(record, sort_keys=True).encode()
        out[str(p.relative_to(root.parent))] = data
    return out


def _plain(value):
    if isinstance(value, Sdf.AssetPath):
        return value.path
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    try:
        return np.asarray(value).tolist()
    except (TypeError, ValueError):
        return str(value)


def attributes(root: Path) -> dict:
    """Every attribute and relationship of the composed stage, the provenance parsed; returns
    them and the recorded executor (taken out)."""
    stage = Usd.Stage.Open(str(root))
    assert stage, f"Usd.Stage.Open({root}) failed"
    out, executor = {}, None
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            value = _plain(attr.Get())
            if attr.GetName() == "lightStage:provenance:capture":
                value = json.loads(value)
                executor = value.pop("executor")
            out[f"{prim.GetPath()}.{attr.GetName()}"] = value
        for rel in prim.GetRelationships():
            out[f"{prim.GetPath()}.{rel.GetName()}"] = [str(t) for t in rel.GetTargets()]
    return out, executor


@pytest.mark.slow
def test_pipeline_asset_equals_the_in_process_one(both):
    kind, cap, a, b = both
    assert b == b.parent / "face.usd"
    files_a, files_b = data_files(a), data_files(b)
    assert sorted(files_a) == sorted(files_b)
    differ = [name for name in files_a if files_a[name] != files_b[name]]
    assert differ == [], f"{kind}: {len(differ)} of {len(files_a)} data files differ: {differ}"
    attrs_a, executor_a = attributes(a)
    attrs_b, executor_b = attributes(b)
    assert (executor_a, executor_b) == ("in-process", "dask")
    differ = [k for k in sorted(set(attrs_a) | set(attrs_b)) if attrs_a.get(k) != attrs_b.get(k)]
    assert differ == [], f"{kind}: attributes differ: {differ}"


@pytest.mark.slow
def test_what_the_steps_decided_is_in_the_asset(both):
    """Flagged lights, the separation, eta and the colour space, as the field holds them."""
    from lightstage.asset.read import open_asset_view
    kind, cap, a, _ = both
    field = ReflectanceField.open(cap.parent / "field")
    view = open_asset_view(a)
    assert view.color_space == field.color_space("left")
    for layer in view.layers:
        attrs = field.camera_attrs(layer.camera_name)
        assert layer.analysis["flagged"] == attrs["flagged"]
        assert layer.analysis["analysis"]["separation"] == (
            "polarized" if kind == "polarized" else "color")
        assert layer.analysis["analysis"]["eta"] == 1.4 == pytest.approx(view.eta)
    if kind == "artifacts":
        truth = json.loads((cap / "truth" / "artifacts.json").read_text())
        for layer in view.layers:          # the manifest declares the simulator's dead lights
            assert layer.analysis["flagged"]["declared"] == sorted(truth[layer.camera_name]["dead"])
            assert layer.analysis["validLights"] <= 16 * 8 - len(truth[layer.camera_name]["dead"])


# --- the publish assembles the layer files tile by tile ---------------------------------------

@pytest.mark.slow
def test_streamed_layer_files_equal_the_whole_layer(tmp_path, monkeypatch):
    """The layer files the publish assembles from the bake's texel-tile pieces hold exactly
    the whole layer :func:`compress_layer` computes in memory (coefficients, bases, means,
    view directions, shadow bits, coverage), over a texture of several tiles, for 1 and 3
    texel tiles per task (and the two assets are byte-identical)."""
    from lightstage.asset.publish import make_baker
    from lightstage.core import imageio
    from lightstage.texture.compress import compress_layer
    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)
    cap = small_capture(tmp_path)
    base = dict(OPTIONS, resolution=150, preview_env=["none"], workers=1)
    field = ingest(cap, tmp_path / "field", PlanOptions(**base))
    analyze_field(field, PlanOptions(**base))
    roots = [publish_field(field, tmp_path / name / "face.usd",
                           PlanOptions(**dict(base, texel_tiles_per_task=per)))
             for name, per in (("one", 1), ("three", 3))]
    files = [data_files(r) for r in roots]
    assert sorted(files[0]) == sorted(files[1])
    assert [n for n in files[0] if files[0][n] != files[1][n]] == []
    baker = make_baker(ReflectanceField.open(field), resolution=150)
    assert len(baker.tiles()) == 9                          # 150 texels: 3 x 3 tiles of 64
    version = next((roots[0].parent / "face.data").glob("v*"))
    for camera in baker.cameras:
        layer = compress_layer(baker, camera, "pca", OPTIONS["k"])
        folder = version / "field" / camera
        read = lambda name: imageio.read_image(folder / name, AssertionError)[0]  # noqa: E731
        np.testing.assert_array_equal(read("diffuse_coefficients.exr"),
                                      layer.diffuse.coefficients)
        np.testing.assert_array_equal(read("specular_coefficients.exr"),
                                      layer.specular.coefficients)
        np.testing.assert_array_equal(read("specular_view_directions.exr"),
                                      layer.view_directions)
        np.testing.assert_array_equal(read("coverage.exr")[..., 0],
                                      layer.weight.astype(np.float16).astype(np.float32))
        np.testing.assert_array_equal(
            imageio.read_image(folder / "shadow_maps.exr", AssertionError, dtype="uint32")[0],
            layer.shadow_bits)
        for name, component in (("diffuse", layer.diffuse), ("specular", layer.specular)):
            with np.load(folder / f"{name}_bases.npz") as z:
                np.testing.assert_array_equal(z["bases"].astype(np.float32), component.bases)
                np.testing.assert_array_equal(z["mean"].astype(np.float32), component.mean)
        assert np.abs(layer.diffuse.coefficients).max() > 0      # not an empty layer
