"""``lightstage render``: the published asset in a USD stage, from capture cameras and new ones,
against ``lightstage relight`` and the simulator's independent ground truth."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from lightstage.capture import manifest as capmod
from lightstage.relight import environment
from lightstage.core import imageio, sphere
from lightstage.asset import plugin_path
from lightstage.core.metrics import psnr
from lightstage.render.scene import SceneReader
from lightstage.render.renderer import Renderer
from lightstage.render.usdcamera import define_camera
from lightstage.simulate.render import sample_camera
from lightstage.simulate.scene import HEAD, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera, simulate
from lightstage.simulate.truth import render_environment

plugin_path.register()
from pxr import Sdf, Usd, UsdGeom, UsdLux  # noqa: E402

pytestmark = pytest.mark.slow
SIZE = (160, 120)


def cli(*args):
    r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "-q", *map(str, args)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    root = tmp_path_factory.mktemp("render")
    cap = simulate(SimulationOptions(out=root / "cap", grid=(32, 16), size=SIZE, seed=5))
    cli("ingest", cap, "--out", root / "field")
    cli("analyze", root / "field")
    # about four texels per camera pixel on the face: the render at a capture camera samples
    # the texels that sampled its pixels, and two bilinear resamplings at the default density
    # (one texel per pixel) blur the skin texture (see README, "Rendering")
    cli("publish", root / "field", "--out", root / "face.usd", "--resolution", "512")
    return root, cap


def env_path():
    from importlib import resources
    return str(resources.files("lightstage") / "data" / "envmaps" / "royal_esplanade_1k.hdr")


def shot(root, camera, name="shot.usda", rotate=0.0, units=1.0, up="Y"):
    """A stage referencing the asset, with a camera and a dome light."""
    stage = Usd.Stage.CreateNew(str(root / name))
    UsdGeom.SetStageMetersPerUnit(stage, units)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up == "Z" else UsdGeom.Tokens.y)
    face = stage.DefinePrim("/World/face")
    face.GetReferences().AddReference(str(root / "face.usd"))
    from lightstage.render.scene import stage_from_usd
    M = stage_from_usd(stage)
    if up == "Z" or units != 1.0:
        # the asset is in metres, +Y up: USD composes it as it is, the reader corrects it
        pass
    define_camera(stage, "/World/cam", camera, usd_from_stage=np.linalg.inv(M))
    dome = UsdLux.DomeLight.Define(stage, "/World/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(env_path()))
    dome.CreateTextureFormatAttr("latlong")
    if up == "Z":
        UsdGeom.Xformable(dome).AddRotateXOp().Set(90.0)   # the dome's pole along the stage's +Z
    if rotate:
        UsdGeom.Xformable(dome).AddRotateYOp().Set(rotate)
    stage.GetRootLayer().Save()
    return root / name


def face_mask(cap, camera, erode=1):
    m = imageio.read_image(cap / "truth" / camera / "mask.exr")[0][..., 0] > 0
    return cv2.erode(m.astype(np.uint8), np.ones((2 * erode + 1,) * 2, np.uint8)) > 0 if erode else m


def test_capture_camera_reproduces_relight(chain):
    """A stage camera exactly at a capture camera reproduces `lightstage relight FIELD`."""
    root, cap = chain
    cam = capmod.load(cap).camera("left").camera
    stage = shot(root, cam)
    cli("render", stage, "--camera", "/World/cam", "--res", f"{SIZE[0]}x{SIZE[1]}", "--out",
        root / "render_left.exr")
    cli("relight", root / "field", "--env", env_path(), "--camera", "left", "--out",
        root / "relit_left.exr")
    a = imageio.read_image(root / "render_left.exr")[0][..., :3]
    b = imageio.read_image(root / "relit_left.exr")[0]
    value = psnr(a, b, face_mask(cap, "left"))
    print(f"render at the capture camera vs relight FIELD: {value:.1f} dB "
          f"(face, without its 1-pixel rim)")
    assert value >= 40


@pytest.mark.parametrize("azimuth,label", [(0.0, "between"), (50.0, "20 degrees outside")])
def test_new_view_against_direct_integration(chain, azimuth, label):
    root, cap = chain
    opts = SimulationOptions(out=None, size=SIZE)
    cam = make_camera(CameraPlacement("new", azimuth, 0.0), opts)
    reader = SceneReader(str(shot(root, cam, f"new_{int(azimuth)}.usda")))
    result = Renderer().render(reader.items(), reader.camera("/World/cam", resolution=SIZE))
    scene = Scene(SceneDescription.from_json(cap / "truth" / "scene.json"), base_dir=cap / "truth")
    s = sample_camera(scene, cam)
    env = environment.load(env_path())
    truth = render_environment(scene, s, env.rotated_image(), samples=8192).total
    head = s.to_image((s.part == HEAD).astype(np.float32)) > 0
    head = cv2.erode(head.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    value = psnr(result.rgb, truth, head)
    print(f"new view {label} (azimuth {azimuth:g}): {value:.1f} dB against direct integration")
    assert value >= (30 if azimuth == 0.0 else 24)


def test_specular_highlight_moves_with_the_view(chain):
    """Under one small light, the specular-only render follows the truth's highlight as the
    camera moves: each view correlates best with its own truth."""
    root, cap = chain
    opts = SimulationOptions(out=None, size=SIZE)
    scene = Scene(SceneDescription.from_json(cap / "truth" / "scene.json"), base_dir=cap / "truth")
    sun = np.zeros((64, 128, 3), np.float32)
    d = sphere.latlong_directions(128, 64)
    sun[d @ sphere.normalize(np.array([0.3, 0.5, 1.0])) > np.cos(np.radians(8))] = 20.0
    imageio.write_image(root / "sun.exr", sun)
    renders, truths = [], []
    for az in (-20.0, 20.0):
        cam = make_camera(CameraPlacement("c", az, 0.0), opts)
        stage = Usd.Stage.CreateNew(str(root / f"spec_{int(az)}.usda"))
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        stage.DefinePrim("/face").GetReferences().AddReference(str(root / "face.usd"))
        define_camera(stage, "/cam", cam)
        dome = UsdLux.DomeLight.Define(stage, "/dome")
        dome.CreateTextureFileAttr(Sdf.AssetPath(str(root / "sun.exr")))
        reader = SceneReader(stage)
        res = Renderer().render(reader.items(), reader.camera("/cam", resolution=SIZE),
                                components=("specular",))
        s = sample_camera(scene, cam)
        t = render_environment(scene, s, sun, samples=4096).specular
        head = (s.to_image((s.part == HEAD).astype(np.float32)) > 0)
        renders.append(res.rgb[..., 1] * head)
        truths.append(t[..., 1] * head)
    corr = np.array([[np.corrcoef(r.ravel(), t.ravel())[0, 1] for t in truths] for r in renders])
    print(f"specular-only render vs truth highlight, correlation (rows: views): {corr.round(3).tolist()}")
    assert corr[0, 0] > corr[0, 1] and corr[1, 1] > corr[1, 0]


def test_time_sampled_camera_renders_a_sequence(chain, tmp_path):
    root, cap = chain
    cam = capmod.load(cap).camera("right").camera
    stage = Usd.Stage.Open(str(shot(root, cam, "seq.usda")))
    for frame, az in ((1, 10.0), (2, 20.0), (3, 30.0)):
        c = make_camera(CameraPlacement("c", az, 0.0), SimulationOptions(out=None, size=(64, 48)))
        define_camera(stage, "/World/cam", c, time=frame)
    stage.Save()
    cli("render", root / "seq.usda", "--camera", "/World/cam", "--res", "64x48", "--frames",
        "1:3", "--out", tmp_path / "seq.exr", "--display", tmp_path / "seq.png")
    imgs = [imageio.read_image(tmp_path / f"seq.{f:04d}.exr")[0] for f in (1, 2, 3)]
    assert all(i.shape == (48, 64, 4) for i in imgs)
    assert np.abs(imgs[0] - imgs[2]).max() > 1e-3
    assert (tmp_path / "seq.0002.png").is_file()


def test_stage_in_centimetres_with_z_up(chain):
    """The same view from a stage in centimetres and +Z up gives the same picture."""
    root, cap = chain
    cam = capmod.load(cap).camera("left").camera
    a = SceneReader(str(shot(root, cam, "m.usda")))
    b = SceneReader(str(shot(root, cam, "cm.usda", units=0.01, up="Z")))
    ra = Renderer().render(a.items(), a.camera("/World/cam", resolution=SIZE))
    rb = Renderer().render(b.items(), b.camera("/World/cam", resolution=SIZE))
    assert ra.face.sum() > 100
    assert psnr(rb.rgb, ra.rgb, ra.face) > 50


def test_turning_the_dome_at_a_kept_view(chain):
    """A dome rotation at an unchanged new view relights through the view's kept reduced
    operators (lightstage.render.shading.reduce_operator) and gives the pixels a fresh
    renderer, which builds and reduces its own, renders of the rotated stage."""
    root, cap = chain
    cam = make_camera(CameraPlacement("new", 15.0, 5.0), SimulationOptions(out=None, size=SIZE))
    stage = Usd.Stage.Open(str(shot(root, cam, "turn.usda")))
    reader, kept = SceneReader(stage), Renderer()
    before = kept.render(reader.items(), reader.camera("/World/cam", resolution=SIZE)).rgb

    def reduced(renderer):
        return [op for v in renderer._views.values() for c in v["items"].values()
                for e in c.get("texels", ([],))[0] for name in ("specular_op", "slope_op")
                if name in e for _, op in e[name]]

    ops = reduced(kept)
    assert ops, "no operator was kept for the view"
    UsdGeom.Xformable(stage.GetPrimAtPath("/World/dome")).AddRotateYOp().Set(40.0)
    after = kept.render(reader.items(), reader.camera("/World/cam", resolution=SIZE)).rgb
    assert all(any(op is o for o in reduced(kept)) for op in ops)    # relit, not rebuilt
    fresh = SceneReader(str(shot(root, cam, "turn_fresh.usda", rotate=40.0)))
    want = Renderer().render(fresh.items(), fresh.camera("/World/cam", resolution=SIZE)).rgb
    change = np.abs(after - before).max()
    err = np.abs(after - want).max()
    print(f"dome turned 40 degrees at a kept view: image changed by {change:.4f}, "
          f"differs from a fresh render by {err:.2e}; kept operators "
          f"{sum(op.nbytes for op in ops) / 2**20:.1f} MiB")
    assert change > 1e-2 * before.max()
    np.testing.assert_allclose(after, want, rtol=1e-5, atol=1e-6 * want.max())
