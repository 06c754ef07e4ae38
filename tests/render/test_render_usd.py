"""Reading USD stages as a render delegate would: cameras, lights, units, change tracking."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.relight import environment
from lightstage.asset import plugin_path
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.render.scene import SceneReader, stage_from_usd
from lightstage.render.usdcamera import camera_from_usd, define_camera
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera

plugin_path.register()
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux  # noqa: E402


def capture_camera(size=(96, 64)):
    cam = make_camera(CameraPlacement("left", -30, 5), SimulationOptions(out=None, size=size))
    K = cam.K.copy()
    K[0, 2] += 3.25   # an off-centre principal point
    K[1, 2] -= 1.5
    return Camera(cam.name, cam.width, cam.height, K, cam.camera_from_world)


@pytest.mark.parametrize("units,up", [(1.0, "Y"), (0.01, "Z")])
def test_camera_round_trip_is_exact(units, up):
    cam = capture_camera()
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, units)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up == "Z" else UsdGeom.Tokens.y)
    M = stage_from_usd(stage)
    define_camera(stage, "/cam", cam, usd_from_stage=np.linalg.inv(M))
    back = camera_from_usd(stage.GetPrimAtPath("/cam"), Usd.TimeCode.Default(), cam.width,
                           cam.height, M)
    np.testing.assert_allclose(back.K, cam.K, atol=1e-9)
    np.testing.assert_allclose(back.camera_from_world, cam.camera_from_world, atol=1e-9)


def test_pixel_centres_match_usd_frustum():
    """Independently of our formulas: project points with USD's own frustum matrices."""
    cam = capture_camera()
    stage = Usd.Stage.CreateInMemory()
    usd_cam = define_camera(stage, "/cam", cam)
    g = usd_cam.GetCamera(Usd.TimeCode.Default())
    frustum = g.frustum
    view = np.array(frustum.ComputeViewMatrix(), np.float64).T
    proj = np.array(frustum.ComputeProjectionMatrix(), np.float64).T
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.1, (20, 3))
    u, v, _ = cam.project(pts)
    clip = proj @ view @ np.concatenate([pts, np.ones((20, 1))], 1).T
    ndc = clip[:2] / clip[3]
    # NDC -1..1 spans the image's outer pixel edges; pixel centres are at integers
    u_usd = (ndc[0] + 1) / 2 * cam.width - 0.5
    v_usd = (1 - ndc[1]) / 2 * cam.height - 0.5
    np.testing.assert_allclose(u, u_usd, atol=1e-6)
    np.testing.assert_allclose(v, v_usd, atol=1e-6)


def test_distant_light_energy_and_direction():
    stage = Usd.Stage.CreateInMemory()
    light = UsdLux.DistantLight.Define(stage, "/sun")
    light.CreateIntensityAttr(3.0)
    light.CreateColorAttr(Gf.Vec3f(1.0, 0.5, 0.25))
    light.CreateNormalizeAttr(True)
    # emits along -Z: the light sits along its +Z, here turned up and toward +X
    xf = UsdGeom.Xformable(light)
    xf.AddRotateYOp().Set(100.0)
    xf.AddRotateXOp().Set(-20.0)
    basis = LightBasis.from_grid(32, 16)
    rig = SceneReader(stage).items().lights
    lm = rig.light_map(basis)
    np.testing.assert_allclose((lm * basis.solid_angles[:, None]).sum(0), [3.0, 1.5, 0.75], rtol=1e-6)
    a, b = np.radians(100.0), np.radians(-20.0)
    toward = np.array([np.sin(a) * np.cos(b), -np.sin(b), np.cos(a) * np.cos(b)])
    assert np.argmax(lm[:, 0]) == basis.nearest(toward)
    assert np.count_nonzero(lm[:, 0]) <= 4   # a 0.53-degree sun fills one cell (or a corner)


def test_dome_light_rotation_and_scale(tmp_path):
    from lightstage.core import imageio
    env = np.random.default_rng(1).uniform(0.2, 2.0, (32, 64, 3)).astype(np.float32)
    imageio.write_image(tmp_path / "env.exr", env)
    stage = Usd.Stage.CreateNew(str(tmp_path / "s.usda"))
    dome = UsdLux.DomeLight.Define(stage, "/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath("env.exr"))
    dome.CreateTextureFormatAttr("latlong")
    dome.CreateIntensityAttr(2.0)
    dome.CreateExposureAttr(1.0)
    UsdGeom.Xformable(dome).AddRotateYOp().Set(45.0)
    stage.Save()
    basis = LightBasis.from_grid(32, 16)
    got = SceneReader(str(tmp_path / "s.usda")).items().lights.light_map(basis)
    want = environment.project(environment.from_array(env * 4.0).rotated(45.0), basis)
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_change_tracking_rereads_only_what_changed(tmp_path):
    stage = Usd.Stage.CreateInMemory()
    define_camera(stage, "/cam", capture_camera())
    UsdLux.DomeLight.Define(stage, "/dome")
    UsdGeom.Mesh.Define(stage, "/ground")
    reader = SceneReader(stage)
    first = reader.items().version
    UsdGeom.Xformable(stage.GetPrimAtPath("/cam")).GetOrderedXformOps()[0].Set(Gf.Matrix4d(1))
    second = reader.items().version
    assert second["cameras"] == first["cameras"] + 1
    assert second["geometry"] == first["geometry"] and second["lights"] == first["lights"]
    UsdLux.DomeLight(stage.GetPrimAtPath("/dome")).CreateIntensityAttr(3.0)
    third = reader.items().version
    assert third["lights"] == second["lights"] + 1 and third["geometry"] == second["geometry"]
