"""Relighting under environments, against the simulator's independent direct integration."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lightstage.capture import manifest as capture
from lightstage.relight import environment
from lightstage.core import imageio, sphere
from lightstage.field.store import ReflectanceField
from lightstage.plan import ingest
from lightstage.core.metrics import psnr
from lightstage.relight.weighted_sum import eq4_weights, relight_field
from lightstage.simulate.render import sample_camera
from lightstage.simulate.scene import Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate
from lightstage.simulate.truth import render_environment


@pytest.fixture(scope="module")
def grid_field(tmp_path_factory):
    """The paper's 64 x 32 grid, one camera, small images."""
    root = tmp_path_factory.mktemp("grid")
    cap = simulate(SimulationOptions(out=root / "cap", grid=(64, 32), size=(64, 48),
                                     cameras=[CameraPlacement("left", -30)], seed=7))
    return cap, ingest(cap, root / "field")


def smooth_sky(width=256, height=128):
    d = sphere.latlong_directions(width, height)
    L = 0.6 + 0.5 * d[..., 1:2] + 0.3 * d[..., 0:1] + 0.2 * d[..., 2:3] ** 2
    return np.clip(L * np.array([0.9, 1.0, 1.2]), 0.05, None)


def with_sun(sky, direction, radius_deg=0.5, total=20.0):
    h, w = sky.shape[:2]
    d = sphere.latlong_directions(w, h)
    inside = d @ sphere.normalize(np.asarray(direction)) > np.cos(np.radians(radius_deg))
    sa = np.repeat(sphere.latlong_solid_angles(w, h)[:, None], w, axis=1)
    out = sky.copy()
    out[inside] += total / sa[inside].sum()     # a sun of integral `total`, whatever its pixels
    return out


def truth_and_relit(cap_dir, field_path, env_array, rotation=0.0):
    field = ReflectanceField.open(field_path)
    env = environment.from_array(env_array).rotated(rotation)
    relit = relight_field(field, "left", eq4_weights(field.basis, environment.project(env, field.basis)))[0]
    scene = Scene(SceneDescription.from_json(cap_dir / "truth" / "scene.json"), base_dir=cap_dir / "truth")
    cam = capture.load(cap_dir).camera("left").camera
    rot_img = env.rotated_image()
    truth = render_environment(scene, sample_camera(scene, cam), rot_img, samples=32768).total
    mask = imageio.read_image(cap_dir / "truth" / "left" / "mask.exr")[0][..., 0] > 0
    return relit, truth, mask


@pytest.mark.slow
def test_smooth_environment_matches_direct_integration(grid_field):
    cap, field = grid_field
    relit, truth, mask = truth_and_relit(cap, field, smooth_sky())
    value = psnr(relit, truth, mask)
    print(f"smooth environment: relit vs direct integration {value:.1f} dB")
    assert value >= 35


@pytest.mark.slow
def test_sharp_sun_figure_is_reported(grid_field):
    """A 0.5-degree sun is far smaller than a 5.6-degree light cell: the basis aliases it
    (the paper's section 3.4); the figure is reported, and a smooth sky does better."""
    cap, field = grid_field
    sunny = with_sun(smooth_sky(512, 256), [0.5, 0.6, 0.7])
    relit, truth, mask = truth_and_relit(cap, field, sunny)
    value = psnr(relit, truth, mask)
    print(f"sharp sun (0.5 deg): relit vs direct integration {value:.1f} dB")
    assert np.isfinite(value) and value > 15
    # same total energy through the basis and through direct integration (no loss, no gain)
    assert relit[mask].mean() == pytest.approx(truth[mask].mean(), rel=0.05)


def test_rotation_by_one_cell_shifts_the_light_map(grid_field):
    cap, field_path = grid_field
    field = ReflectanceField.open(field_path)
    n_theta, n_phi = field.basis.grid
    env = environment.from_array(smooth_sky() * (1 + 0.5 * np.random.default_rng(0).uniform(size=(128, 256, 1))))
    a = environment.project(env, field.basis).reshape(n_phi, n_theta, 3)
    b = environment.project(env.rotated(360.0 / n_theta), field.basis).reshape(n_phi, n_theta, 3)
    np.testing.assert_allclose(b, np.roll(a, 1, axis=1), rtol=1e-6, atol=1e-9)
    ra = relight_field(field, "left", eq4_weights(field.basis, np.roll(a, 1, axis=1).reshape(-1, 3)))
    rb = relight_field(field, "left", eq4_weights(field.basis, b.reshape(-1, 3)))
    np.testing.assert_allclose(ra, rb, rtol=1e-5, atol=1e-7)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "lightstage_tools.cli", *map(str, args)],
                          capture_output=True, text=True)


def test_relight_command_batch_and_display(small_capture, tmp_path):
    field = tmp_path / "f"
    assert run_cli("ingest", small_capture, "--out", field).returncode == 0
    env = tmp_path / "sky.exr"
    imageio.write_image(env, smooth_sky(64, 32))
    r = run_cli("relight", field, "--env", env, "--rotate", "0,90", "--camera", "left",
                "--out", tmp_path / "out" / "relit.exr", "--display", tmp_path / "out" / "relit.png")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert {"relit_r0.exr", "relit_r90.exr", "relit_r0.png", "relit_r90.png",
            "relit_r0_lightmap.exr", "relit_r90_lightmap.exr"} <= set(names), names
    a, info = imageio.read_image(tmp_path / "out" / "relit_r0.exr")
    b, _ = imageio.read_image(tmp_path / "out" / "relit_r90.exr")
    assert a.shape == (64, 96, 3) and np.abs(a - b).max() > 1e-3
    from lightstage.core import colour
    assert colour.file_colorspace(info) == "Linear Rec.709 (sRGB)"  # tagged in the header
    png, _ = imageio.read_image(tmp_path / "out" / "relit_r0.png")
    assert 0 < png.max() <= 1


@pytest.mark.parametrize("case", ["nan", "aspect", "colorspace", "missing"])
def test_relight_bad_inputs(small_capture, tmp_path, case):
    field = tmp_path / "f"
    assert run_cli("ingest", small_capture, "--out", field).returncode == 0
    env = tmp_path / "env.exr"
    sky = smooth_sky(64, 32)
    extra = []
    if case == "nan":
        sky[3, 4, 1] = np.nan
    if case == "aspect":
        sky = sky[:, :48]
        extra = ["--env-layout", "latlong"]
    if case == "colorspace":
        extra = ["--env-colorspace", "Not A Colour Space"]
    imageio.write_image(env, sky)
    if case == "missing":
        env = tmp_path / "nope.hdr"
    r = run_cli("relight", field, "--env", env, *extra, "--out", tmp_path / "o.exr")
    assert r.returncode == 2, r.stderr
    word = {"nan": "nan", "aspect": "2:1", "colorspace": "not a colour space", "missing": "nope.hdr"}[case]
    assert word in r.stderr.lower(), r.stderr
    assert not (tmp_path / "o.exr").exists()
