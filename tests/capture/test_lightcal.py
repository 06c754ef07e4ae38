"""Light calibration from a mirror sphere (``lightstage calibrate-lights``): directions recovered
from analytically rendered chrome-ball images agree with the lights they were rendered with, the
pinhole variant inverts its own geometry, and on the real Seitz chrome set the result agrees
with the set's own lights.txt to a few degrees."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lightstage.capture import manifest as capture, lightcal, photometric
from lightstage.core import imageio, sphere
from lightstage.core.errors import LightstageError

SEITZ = Path(photometric.__file__).parents[1] / "data" / "multilight" / "seitz"

W, H = 320, 240
CENTRE = (161.3, 118.7)       # deliberately off-grid
RADIUS = 100.4


def hemisphere_lights(n: int = 16, max_deg: float = 65.0) -> np.ndarray:
    """``n`` lights spread over the cap within ``max_deg`` of the view direction +Z."""
    d = sphere.fibonacci_directions(n, 0.0, np.radians(max_deg))    # about +Y
    return np.stack([d[:, 0], d[:, 2], d[:, 1]], axis=1)           # about +Z


def camera_codes(images: np.ndarray) -> np.ndarray:
    """What an 8-bit camera records: clipped (the highlights saturate) and quantised."""
    return np.round(np.clip(images, 0.0, 1.0) * 255) / 255


@pytest.fixture(scope="module")
def chrome():
    lights = hemisphere_lights()
    images = camera_codes(lightcal.render_mirror_sphere(lights, W, H, CENTRE, RADIUS))
    # the ball's coverage per pixel (anti-aliased), rendered by the same supersampling
    coverage = lightcal.render_mirror_sphere(lights[:1], W, H, CENTRE, RADIUS, ambient=1.0,
                                             light_radiance=1.0, reflectance=1.0)[0]
    return lights, images, coverage


def _errors(directions, lights) -> np.ndarray:
    return lightcal.angular_differences(directions, lights)


def test_renderer_puts_the_highlight_where_the_mirror_law_says(chrome):
    """Independent of the calibration code: the brightest pixel's normal bisects view and light."""
    lights, images, coverage = chrome
    assert np.all(images.max(axis=(1, 2)) == 1.0)                   # saturated highlights
    assert coverage.sum() == pytest.approx(np.pi * RADIUS ** 2, rel=1e-3)
    for l, img in zip(lights[:4], images[:4]):
        half = (l + [0, 0, 1]) / np.linalg.norm(l + [0, 0, 1])
        u = CENTRE[0] + RADIUS * half[0]
        v = CENTRE[1] - RADIUS * half[1]
        ys, xs = np.nonzero(img >= 0.999)
        assert np.hypot(xs.mean() - u, ys.mean() - v) < 1.0


@pytest.mark.parametrize("how", ["given", "mask", "images"])
def test_simulated_sphere_recovers_lights(chrome, how):
    lights, images, coverage = chrome
    if how == "given":
        ball = lightcal.OrthographicSphere(CENTRE, RADIUS)
    elif how == "mask":
        ball = lightcal.sphere_from_mask(coverage)
    else:
        ball = lightcal.find_sphere(images)
    assert np.hypot(ball.center[0] - CENTRE[0], ball.center[1] - CENTRE[1]) < 0.1
    assert ball.radius == pytest.approx(RADIUS, abs=0.1)
    found = [lightcal.find_highlight(img, ball) for img in images]
    err = _errors(np.stack([h.direction for h in found]), lights)
    print(f"simulated chrome sphere, sphere from {how}: max {err.max():.3f} deg, "
          f"mean {err.mean():.3f} deg over {len(lights)} lights")
    assert err.max() < 0.5
    assert all(h.confidence > 0.9 and h.saturated for h in found)


def test_rival_blob_and_hot_pixel_lower_nothing_but_confidence(chrome):
    lights, _, _ = chrome
    main, stray = lights[3], lights[10]
    img = lightcal.render_mirror_sphere([main], W, H, CENTRE, RADIUS)[0]
    img += lightcal.render_mirror_sphere([stray], W, H, CENTRE, RADIUS, light_radiance=0.6,
                                         ambient=0.0)[0]
    img[60, 150] = 1.0                                              # a hot pixel on the ball
    h = lightcal.find_highlight(camera_codes(img), lightcal.OrthographicSphere(CENTRE, RADIUS))
    assert _errors(h.direction[None], main[None])[0] < 0.5
    assert 0.0 < h.confidence < 0.9


def test_pinhole_sphere_inverts_its_geometry():
    """A pinhole camera at the origin, a ball 1 m ahead: for points on the ball, the pixel they
    project to must give back the reflection of the view about the point's normal."""
    K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    centre = np.array([0.05, -0.03, 1.0])
    radius = 0.08
    ball = lightcal.PinholeSphere(K, centre, radius)
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3))
    n[:, 2] = -np.abs(n[:, 2]) - 0.3                                # toward the camera (-z)
    n /= np.linalg.norm(n, axis=1)[:, None]
    point = centre + radius * n
    view = -point / np.linalg.norm(point, axis=1)[:, None]          # toward the camera
    keep = np.sum(n * view, axis=1) > 0.1                           # visible, not grazing
    n, point, view = n[keep], point[keep], view[keep]
    expected_camera = 2 * np.sum(n * view, axis=1)[:, None] * n - view
    expected = expected_camera * [1, -1, -1]                        # x right, y up, z to camera
    uvw = point @ K.T
    got, on = ball.reflected(uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2])
    assert on.all()
    np.testing.assert_allclose(got, expected, atol=1e-9)
    # far away and small, the pinhole ball looks orthographic along the optical axis
    far = lightcal.PinholeSphere(K, np.array([0, 0, 200.0]), 1.0)
    ortho = lightcal.OrthographicSphere((319.5, 239.5), 800.0 * 1.0 / 200.0)
    u, v = np.array([320.5, 318.0]), np.array([239.5, 241.0])
    np.testing.assert_allclose(far.reflected(u, v)[0], ortho.reflected(u, v)[0], atol=1e-2)


def test_seitz_chrome_agrees_with_its_lights_txt():
    pset = photometric.find_set(SEITZ / "chrome")
    cal = lightcal.calibrate(pset.images, mask=pset.mask)
    err = cal.compare(pset.directions, "lights.txt")
    print(f"Seitz chrome vs lights.txt: mean {err.mean():.2f} deg, median {np.median(err):.2f}, "
          f"max {err.max():.2f}")
    # the ball's mask: a circle of radius about 119.5 px about (253, 148)
    assert cal.sphere.radius == pytest.approx(119.5, abs=1.0)
    assert err.mean() < 5.0 and np.median(err) < 3.0
    assert np.all(cal.directions[:, 2] > 0.7)                       # all in front, as the set's


def _write_images(root: Path, images: np.ndarray) -> list[str]:
    root.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, img in enumerate(images):
        paths.append(str(root / f"ball.{i}.png"))
        imageio.write_image(paths[-1], np.repeat(img[..., None], 3, axis=2), dtype="uint8")
    return paths


def test_cli_writes_json_and_picture_and_feeds_import(chrome, tmp_path):
    lights, images, coverage = chrome
    paths = _write_images(tmp_path / "ball", images)
    imageio.write_png(tmp_path / "mask.png", coverage)
    ref = tmp_path / "truth.txt"
    np.savetxt(ref, lights)
    out = tmp_path / "lights.json"
    run = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "calibrate-lights",
                          *paths, "--out", str(out), "--mask", str(tmp_path / "mask.png"),
                          "--picture", str(tmp_path / "cal.png"), "--reference", str(ref)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "mean" in run.stdout
    doc = json.loads(out.read_text())
    assert doc["projection"] == "orthographic" and doc["images"] == paths
    assert _errors(np.array(doc["directions"]), lights).max() < 0.5
    assert len(doc["confidence"]) == len(lights)
    assert doc["sphere"]["radius"] == pytest.approx(RADIUS, abs=0.1)
    assert doc["reference"]["max_deg"] < 0.5
    pic, _ = imageio.read_image(tmp_path / "cal.png")
    assert pic.shape == (H, W, 3)

    # the calibration becomes a set's lights: a DiLiGenT-layout set of the ball
    set_dir = tmp_path / "ballPNG"
    set_dir.mkdir()
    for p in paths:
        Path(p).rename(set_dir / Path(p).name)
    (set_dir / "filenames.txt").write_text("\n".join(Path(p).name for p in paths) + "\n")
    np.savetxt(set_dir / "light_directions.txt", -lights)          # deliberately wrong
    cap_dir = photometric.import_set(photometric.find_set(set_dir), tmp_path / "cap",
                                     directions=out)
    np.testing.assert_allclose(capture.load(cap_dir).basis.directions, doc["directions"],
                               atol=1e-12)


def test_bad_images_are_errors_naming_the_file(chrome, tmp_path):
    lights, images, coverage = chrome
    paths = _write_images(tmp_path / "ball", images[:3])
    imageio.write_png(tmp_path / "small.png", np.zeros((100, 100, 3)))
    with pytest.raises(LightstageError) as e:
        lightcal.calibrate(paths + [str(tmp_path / "small.png")],
                           sphere=lightcal.OrthographicSphere(CENTRE, RADIUS))
    assert "small.png" in str(e.value) and "100x100" in str(e.value)
    dark = lightcal.render_mirror_sphere(lights[:1], W, H, CENTRE, RADIUS, light_radiance=0.0)
    dark_path = _write_images(tmp_path / "dark", camera_codes(dark))[0]
    with pytest.raises(LightstageError) as e:
        lightcal.calibrate(paths + [dark_path], sphere=lightcal.OrthographicSphere(CENTRE, RADIUS))
    assert dark_path in str(e.value) and "no highlight" in str(e.value)
    imageio.write_png(tmp_path / "empty_mask.png", np.zeros((H, W)))
    with pytest.raises(LightstageError) as e:
        lightcal.calibrate(paths, mask=tmp_path / "empty_mask.png")
    assert "empty_mask.png" in str(e.value)
