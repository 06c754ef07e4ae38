"""Hostile USD stages for ``lightstage render`` (issue 14, the hostile-input suite): a shot whose
layers, references, payloads, camera, lights, meshes or flags are broken. Each must be refused
with exit status 2, one error line naming the culprit (the prim, the layer or the flag), no
traceback and no library line after it, and the previous render left exactly as it was. Run
in-process through the CLI's ``main``."""

from __future__ import annotations

import shutil
import numpy as np
import pytest
from conftest import assert_refused, run_cli, shared_asset, shot_stage, tree_hash

from lightstage.asset import plugin_path
from lightstage.core import imageio
from lightstage_tools.cli import main

plugin_path.register()
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux  # noqa: E402

pytestmark = pytest.mark.hostile

RES = ["--res", "16x12"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """``(asset, env, previous render)``: the shared tiny asset, a map, one good render."""
    _, asset = shared_asset(tmp_path_factory, "view-security-asset", grid=(8, 4),
                            size=(48, 36), seed=1, workers=1)
    root = tmp_path_factory.mktemp("hostile_stage")
    env = root / "env.exr"
    imageio.write_image(env, np.ones((16, 32, 3), np.float32))
    stage = shot_stage(root, asset, env)
    assert main(["render", str(stage)] + RES +
                ["--out", str(root / "render.exr"), "-q"]) == 0
    return asset, env, root / "render.exr"


# --- the edits: each takes (stage, folder, asset) and returns extra flags (or None) --------------
def sublayer_missing(stage, d, asset):
    stage.GetRootLayer().subLayerPaths.append("./lighting_missing.usda")


def sublayer_garbage(stage, d, asset):
    (d / "lighting.usda").write_text("#usda 1.0\n( this is not usda\n")
    stage.GetRootLayer().subLayerPaths.append("./lighting.usda")


def sublayer_cycle(stage, d, asset):
    (d / "a.usda").write_text('#usda 1.0\n(\n    subLayers = [@./shot.usda@]\n)\n')
    stage.GetRootLayer().subLayerPaths.append("./a.usda")


def reference_missing_prim(stage, d, asset):
    stage.GetPrimAtPath("/World/face").GetReferences().ClearReferences()
    stage.GetPrimAtPath("/World/face").GetReferences().AddReference(str(asset), "/nothing")


def payload_missing(stage, d, asset):
    stage.DefinePrim("/World/extra").GetPayloads().AddPayload("./extra_missing.usd")


def payload_garbage(stage, d, asset):
    (d / "extra.usd").write_bytes(b"PXR-USDC\x00\x00garbage")
    stage.DefinePrim("/World/extra").GetPayloads().AddPayload("./extra.usd")


def camera_missing(stage, d, asset):
    return ["--camera", "/World/nope"]


def camera_not_a_camera(stage, d, asset):
    return ["--camera", "/World/dome"]


def no_camera(stage, d, asset):
    stage.RemovePrim("/World/cam")


def camera_nan_transform(stage, d, asset):
    xf = UsdGeom.Xformable(stage.GetPrimAtPath("/World/cam"))
    xf.GetOrderedXformOps()[0].Set(Gf.Vec3d(float("nan"), 0, 0.6))


def camera_zero_focal(stage, d, asset):
    UsdGeom.Camera(stage.GetPrimAtPath("/World/cam")).CreateFocalLengthAttr(0.0)


def camera_negative_aperture(stage, d, asset):
    UsdGeom.Camera(stage.GetPrimAtPath("/World/cam")).CreateHorizontalApertureAttr(-20.0)


def camera_clipping_inverted(stage, d, asset):
    UsdGeom.Camera(stage.GetPrimAtPath("/World/cam")).CreateClippingRangeAttr(Gf.Vec2f(10, 1))


def dome_texture_missing(stage, d, asset):
    UsdLux.DomeLight(stage.GetPrimAtPath("/World/dome")).GetTextureFileAttr().Set(
        Sdf.AssetPath(str(d / "no_env.exr")))


def dome_intensity_nan(stage, d, asset):
    UsdLux.DomeLight(stage.GetPrimAtPath("/World/dome")).CreateIntensityAttr(float("nan"))


def dome_exposure_inf(stage, d, asset):
    UsdLux.DomeLight(stage.GetPrimAtPath("/World/dome")).CreateExposureAttr(float("inf"))


def sphere_light_negative_radius(stage, d, asset):
    light = UsdLux.SphereLight.Define(stage, "/World/key")
    light.CreateRadiusAttr(-1.0)
    UsdGeom.Xformable(light).AddTranslateOp().Set(Gf.Vec3d(0, 1, 1))


def light_color_nan(stage, d, asset):
    light = UsdLux.DistantLight.Define(stage, "/World/sun")
    light.CreateColorAttr(Gf.Vec3f(1, float("nan"), 1))


FLOOR = [(0, -1, 0), (1, -1, 0), (0, -1, 1)]


def triangle_mesh(stage, path: str, points=FLOOR, counts=(3,), indices=(0, 1, 2)):
    """A mesh of one triangle (or whatever broken topology the case hands in)."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(list(points))
    mesh.CreateFaceVertexCountsAttr(list(counts))
    mesh.CreateFaceVertexIndicesAttr(list(indices))
    return mesh


def mesh_nan_points(stage, d, asset):
    triangle_mesh(stage, "/World/floor", points=[(0, 0, 0), (1, 0, 0), (float("nan"), 0, 1)])


def mesh_index_out_of_range(stage, d, asset):
    triangle_mesh(stage, "/World/floor", indices=(0, 1, 7))


def mesh_counts_mismatch(stage, d, asset):
    triangle_mesh(stage, "/World/floor", counts=(4,))


def binding_to_nothing(stage, d, asset):
    prim = triangle_mesh(stage, "/World/other").GetPrim()
    prim.ApplyAPI("LightStageFieldBindingAPI")
    prim.CreateRelationship("lightStage:field").SetTargets(["/World/no_field"])


def units_zero(stage, d, asset):
    UsdGeom.SetStageMetersPerUnit(stage, 0.0)


def res_zero(stage, d, asset):
    return ["--res", "0x0"]


def res_words(stage, d, asset):
    return ["--res", "widexhigh"]


def res_huge(stage, d, asset):
    return ["--res", "100000x100000"]


def frames_backwards(stage, d, asset):
    return ["--frames", "10:1"]


def frames_words(stage, d, asset):
    return ["--frames", "a:b"]


def out_is_the_stage(stage, d, asset):
    return ["--out", str(d / "shot.usda")]


def out_is_a_folder(stage, d, asset):
    (d / "folder.exr").mkdir()
    return ["--out", str(d / "folder.exr")]


def ocio_config_missing(stage, d, asset):
    return ["--ocio", str(d / "no_config.ocio")]


# id, edit, culprits the error must name
CASES = [
    ("sublayer-missing", sublayer_missing, ["lighting_missing.usda"]),
    ("sublayer-garbage", sublayer_garbage, ["lighting.usda"]),
    ("sublayer-cycle", sublayer_cycle, ["a.usda"]),
    ("reference-missing-prim", reference_missing_prim, ["/World/face", "/nothing"]),
    ("payload-missing", payload_missing, ["/World/extra", "extra_missing.usd"]),
    ("payload-garbage", payload_garbage, ["/World/extra", "extra.usd"]),
    ("camera-missing", camera_missing, ["/World/nope"]),
    ("camera-not-a-camera", camera_not_a_camera, ["/World/dome"]),
    ("no-camera", no_camera, ["no camera"]),
    ("camera-nan-transform", camera_nan_transform, ["/World/cam"]),
    ("camera-zero-focal", camera_zero_focal, ["/World/cam", "focal"]),
    ("camera-negative-aperture", camera_negative_aperture, ["/World/cam", "aperture"]),
    ("camera-clipping-inverted", camera_clipping_inverted, ["/World/cam", "clipping"]),
    ("dome-texture-missing", dome_texture_missing, ["no_env.exr"]),
    ("dome-intensity-nan", dome_intensity_nan, ["/World/dome", "intensity"]),
    ("dome-exposure-inf", dome_exposure_inf, ["/World/dome", "exposure"]),
    ("sphere-light-negative-radius", sphere_light_negative_radius, ["/World/key", "radius"]),
    ("light-color-nan", light_color_nan, ["/World/sun", "color"]),
    ("mesh-nan-points", mesh_nan_points, ["/World/floor", "points"]),
    ("mesh-index-out-of-range", mesh_index_out_of_range, ["/World/floor", "index"]),
    ("mesh-counts-mismatch", mesh_counts_mismatch, ["/World/floor"]),
    ("binding-to-nothing", binding_to_nothing, ["/World/other", "/World/no_field"]),
    ("units-zero", units_zero, ["metersPerUnit"]),
    ("res-zero", res_zero, ["--res"]),
    ("res-words", res_words, ["--res"]),
    ("res-huge", res_huge, ["--res", "at most"]),
    ("frames-backwards", frames_backwards, ["--frames"]),
    ("frames-words", frames_words, ["--frames"]),
    ("out-is-the-stage", out_is_the_stage, ["shot.usda"]),
    ("out-is-a-folder", out_is_a_folder, ["folder.exr"]),
    ("ocio-config-missing", ocio_config_missing, ["no_config.ocio"]),
]


@pytest.mark.parametrize("name,edit,culprits", CASES, ids=[c[0] for c in CASES])
def test_render_refuses_stage(data, tmp_path, capfd, name, edit, culprits):
    asset, env, previous = data
    stage = Usd.Stage.Open(str(shot_stage(tmp_path, asset, env)))
    extra = edit(stage, tmp_path, asset) or []
    stage.GetRootLayer().Save()
    out = tmp_path / "render.exr"
    shutil.copy(previous, out)
    if "--out" not in extra:
        extra += ["--out", str(out)]
    watched = [out, tmp_path / "shot.usda"]
    before = [tree_hash(p) for p in watched]
    code, text = run_cli(["render", tmp_path / "shot.usda"] +
                         (RES if "--res" not in extra else []) + extra, capfd)
    assert_refused(code, text, *culprits)
    assert [tree_hash(p) for p in watched] == before, "a refused render changed a file"


def test_render_stage_not_usd(data, tmp_path, capfd):
    for name, content in (("empty.usda", b""), ("text.usda", b"hello\n"),
                          ("binary.usdc", b"PXR-USDC" + b"\x00" * 40)):
        (tmp_path / name).write_bytes(content)
        code, text = run_cli(["render", tmp_path / name] + RES +
                             ["--out", tmp_path / "r.exr"], capfd)
        assert_refused(code, text, name)
        assert not (tmp_path / "r.exr").exists()
