"""Local light (section 3.4): per-pixel illumination as an approximate relighting mode."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lightstage.relight import environment
from lightstage.core import imageio, sphere
from lightstage.core.errors import LightstageError
from lightstage.field.store import ReflectanceField
from lightstage.plan import ingest
from lightstage.relight.local_light import combine, load_modulation, modulate, relight_local
from lightstage.relight.weighted_sum import eq4_weights, relight_field


@pytest.fixture(scope="module")
def field(small_capture, tmp_path_factory):
    return ReflectanceField.open(ingest(small_capture, tmp_path_factory.mktemp("local") / "f"))


def sky(width=64, height=32):
    d = sphere.latlong_directions(width, height)
    return np.clip(0.6 + 0.4 * d[..., 1:2] + 0.2 * d[..., 0:1], 0.05, None) * np.ones(3)


def sun(direction, width=64, height=32, radiance=40.0):
    d = sphere.latlong_directions(width, height)
    img = np.zeros((height, width, 3))
    img[d @ sphere.normalize(np.asarray(direction)) > np.cos(np.radians(8))] = radiance
    return img


def weights(field, *envs):
    return np.stack([eq4_weights(field.basis, environment.project(environment.from_array(e),
                                                                  field.basis)) for e in envs])


def test_uniform_modulation_is_ordinary_relighting(field):
    w = weights(field, sky())
    plain = relight_field(field, "left", w)[0]
    cam = field.camera("left")
    ones = np.ones((cam.height, cam.width, 1), np.float32)
    np.testing.assert_allclose(relight_local(field, "left", w, ones), plain, rtol=1e-6, atol=1e-7)
    half = np.full((cam.height, cam.width), 0.5, np.float32)
    np.testing.assert_allclose(modulate(relight_field(field, "left", w), half)[0],
                               0.5 * plain, rtol=1e-6, atol=1e-7)


def test_half_lit_modulation_is_the_half_masked_image(field):
    """A shaft of sunlight over the left half of the image and sky everywhere: exactly the
    sky image plus the sun image masked to the left half."""
    w = weights(field, sky(), sun([0.5, 0.6, 0.6]))
    sky_img, sun_img = relight_field(field, "left", w)
    cam = field.camera("left")
    lit = np.zeros((cam.height, cam.width), np.float32)
    lit[:, : cam.width // 2] = 1.0
    coeff = np.stack([np.ones_like(lit), lit], axis=-1)                # (H, W, K)
    got = relight_local(field, "left", w, coeff)
    np.testing.assert_allclose(got, sky_img + sun_img * lit[..., None], rtol=1e-6, atol=1e-7)
    # outside the shaft the sun adds nothing at all; inside it adds all of it
    assert np.array_equal(got[:, cam.width // 2:], sky_img[:, cam.width // 2:])
    assert sun_img[:, : cam.width // 2].max() > 0.01
    # per-channel coefficients: a red-tinted shaft
    tinted = np.stack([np.ones(lit.shape + (3,)), lit[..., None] * [1.0, 0.2, 0.1]], axis=2)
    got = relight_local(field, "left", w, tinted)
    np.testing.assert_allclose(got, sky_img + sun_img * lit[..., None] * [1.0, 0.2, 0.1],
                               rtol=1e-5, atol=1e-6)


def test_bad_local_light_inputs(field, tmp_path):
    w = weights(field, sky())
    with pytest.raises(ValueError, match="do not fit"):
        combine(relight_field(field, "left", w), np.ones((3, 3, 1)))
    bad = tmp_path / "bad.exr"
    imageio.write_image(bad, -np.ones((64, 96, 3), np.float32))
    with pytest.raises(LightstageError, match="negative"):
        load_modulation(bad, 96, 64)
    tall = tmp_path / "tall.png"
    imageio.write_png(tall, np.ones((96, 64, 3)))
    with pytest.raises(LightstageError, match="aspect"):
        load_modulation(tall, 96, 64)
    big = tmp_path / "big.png"                        # the same aspect: resampled
    imageio.write_png(big, np.ones((128, 192)))
    assert load_modulation(big, 96, 64).shape == (64, 96, 3)


def test_cli_local_light(field, tmp_path):
    cam = field.camera("left")
    env = tmp_path / "sky.exr"
    imageio.write_image(env, sky().astype(np.float32))
    leaves = np.ones((cam.height, cam.width), np.float32)
    yy, xx = np.mgrid[: cam.height, : cam.width]
    leaves[((xx // 6 + yy // 6) % 2) == 0] = 0.25          # dappled
    mod = tmp_path / "leaves.exr"
    imageio.write_image(mod, leaves)
    out = tmp_path / "dappled.exr"
    cli = [sys.executable, "-m", "lightstage_tools.cli"]
    r = subprocess.run(cli + ["relight", str(field.path), "--env", str(env), "--camera", "left",
                              "--local-light", str(mod), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    w = eq4_weights(field.basis, environment.project(environment.load(env), field.basis))
    expected = relight_field(field, "left", w)[0] * leaves[..., None]
    np.testing.assert_allclose(imageio.read_image(out)[0], expected, rtol=1e-5, atol=1e-6)
    r = subprocess.run(cli + ["relight", str(field.path), "--env", str(env), "--local-light",
                              str(tmp_path / "none.exr"), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "none.exr" in r.stderr


def test_local_light_misses_the_indirect_light_it_changes():
    """Not physically valid, as the paper says: a shaft of sunlight on the chest only. In the
    simulator (white clothing, one bounce) the lit cloth throws light onto the chin; local
    relighting lights exactly the pixels in the shaft and so leaves the chin dark."""
    from lightstage.simulate.interreflection import cloth_bounce
    from lightstage.simulate.render import sample_camera, shade
    from lightstage.simulate.scene import HEAD, TORSO, Scene, SceneDescription
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
    cam = make_camera(CameraPlacement("left", -30, -10),
                      SimulationOptions(out=None, size=(80, 80), field_height=0.5,
                                        target=(0.0, -0.12, 0.02)))
    scene = Scene(SceneDescription(cloth_albedo=(0.85, 0.85, 0.85), cloth_bounce=64))
    s = sample_camera(scene, cam)
    sun_dir = sphere.normalize(np.array([[-0.3, 0.5, 0.8]]))
    y_cut = float(scene.torso.bounds[1, 1]) + 0.002          # the shaft: below the chest's top

    def shaft(points):
        return (points[:, 1] < y_cut).astype(np.float64)

    d, sp = shade(scene, s, sun_dir)                          # the sun everywhere (a frame)
    frame = s.to_image(d[:, 0] + sp[:, 0])
    m = s.to_image(shaft(s.points))                           # the shaft's footprint, per pixel
    local = combine(frame[None], m[..., None])
    # the truth: direct light only inside the shaft, and the cloth lit only inside it
    d_direct, sp_direct = shade(Scene(SceneDescription(cloth_albedo=(0.85,) * 3)), s, sun_dir)
    bounce = cloth_bounce(scene, s, sun_dir, cloth_light=shaft)
    truth = s.to_image((d_direct[:, 0] + sp_direct[:, 0]) * shaft(s.points)[:, None]
                       + bounce[:, 0])
    head = s.to_image((s.part == HEAD).astype(np.float32)) > 0
    torso = s.to_image((s.part == TORSO).astype(np.float32)) > 0
    np.testing.assert_allclose(local[torso], truth[torso], atol=1e-6)   # the lit cloth itself
    missed = truth[head].sum() - local[head].sum()
    print(f"shaft of light on the chest: the face receives {truth[head].max():.4f} "
          f"(peak, under the chin) of indirect light that local relighting leaves out "
          f"({truth[head].sum() / max(truth[torso].sum(), 1e-12):.1%} of the light on the chest)")
    assert np.all(local[head] == 0) and missed > 0 and truth[head].max() > 0.01 * truth.max()
