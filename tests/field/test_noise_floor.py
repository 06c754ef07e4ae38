"""The clipped-noise floor (issue 17 item 4): integer frames clip negative noise at zero, so a
sum over many lights reads above the truth where the signal is near zero. Seeded draws of
integer frames (Poisson-free read noise clipped at zero, a black level drawn at random: at zero,
a few sigma above, with and without a dark frame), estimated and removed by
:mod:`lightstage.field.noise_floor`, relit under a uniform environment and checked against the
truth computed here from the noise-free signal."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.capture.manifest import Encoding
from lightstage.core import sphere
from lightstage.field import noise_floor as nf

H, W = 48, 64
LIGHTS = 256
CODE = 65535.0


def srgb_encode(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def integer_frames(signal, black, sigma, rng):
    """What a 16-bit sRGB camera writes, linearised again: clip(round(encode(s + b + n)))."""
    linear = signal + black + sigma * rng.standard_normal(signal.shape)
    codes = np.round(srgb_encode(linear) * CODE) / CODE
    return Encoding("srgb").to_linear(codes.astype(np.float32))


def scene(rng):
    """A Lambertian ball of random albedo on a black background: ``(signal (n, H, W, 3) in
    sensor units, subject (H, W), weights (n,))`` with the eq. 4 weights of a uniform
    environment of radiance 1 (they sum to 4 pi)."""
    yy, xx = np.mgrid[0:H, 0:W]
    cx, cy, r = W / 2 + rng.uniform(-4, 4), H / 2 + rng.uniform(-3, 3), rng.uniform(15, 20)
    dx, dy = (xx - cx) / r, (yy - cy) / r
    inside = dx * dx + dy * dy < 1
    nz = np.sqrt(np.clip(1 - dx * dx - dy * dy, 0, 1))
    normal = np.stack([dx, -dy, nz], -1)
    albedo = rng.uniform(0.2, 0.8, 3)
    lights = sphere.fibonacci_directions(LIGHTS)
    gain = rng.uniform(1.0, 4.0)
    shade = np.clip(np.einsum("hwc,nc->nhw", normal, lights), 0, None) * inside
    signal = gain * shade[..., None] * albedo / np.pi
    weights = np.full(LIGHTS, 4 * np.pi / LIGHTS)
    return signal.astype(np.float32), inside, weights, gain


def relight(frames, weights):
    return np.tensordot(weights, frames, axes=1)


#: (name, black level in sigmas, dark frame: the mean of clipped dark exposures, the black
#: level itself (noise-free), or none)
CASES = [("black at zero, dark frame", 0.0, "mean"), ("black above, dark frame", 3.0, "mean"),
         ("black at zero, dark frame = black level", 0.0, "level"),
         ("black above, dark frame = black level", 1.0, "level"),
         ("black at zero, no dark frame", 0.0, None), ("black above, no dark frame", 2.0, None)]


@pytest.mark.parametrize("name,black_sigmas,with_dark", CASES)
def test_floor_is_estimated_and_removed(name, black_sigmas, with_dark):
    got = []
    for seed in range(3):
        rng = np.random.default_rng(1700 + seed)
        signal, inside, weights, gain = scene(rng)
        sigma = rng.uniform(2e-4, 1e-3)
        black = np.full(3, black_sigmas * sigma * rng.uniform(0.7, 1.3))
        frames = np.stack([integer_frames(s, black, sigma, rng) for s in signal])
        # the dark frame: the mean of dark exposures, itself lifted by the clip, or the black
        # level itself
        dark = (np.mean([integer_frames(np.zeros((H, W, 3)), black, sigma, rng)
                         for _ in range(64)], axis=0) if with_dark == "mean" else
                np.broadcast_to(black, (H, W, 3)).astype(np.float32) if with_dark == "level"
                else None)
        outside = ~inside
        sample = frames[np.linspace(0, LIGHTS - 1, nf.SAMPLE_LIGHTS).astype(int)]
        floor = nf.estimate(sample, dark, outside)
        assert floor.source.startswith("dark frame" if with_dark else "dark pixels")
        if with_dark and black_sigmas < 1.5:                # the two kinds tell apart
            assert floor.source.endswith("(the black level)") == (with_dark == "level")
        np.testing.assert_allclose(floor.sigma, sigma, rtol=0.06)
        truth = relight(signal, weights) / gain
        fixed = relight(np.stack([floor.remove(f) for f in frames]), weights) / gain
        naive = relight(frames - (dark if with_dark else 0.0), weights) / gain
        lum_truth = truth.mean(-1)
        face = inside & (lum_truth > 0)
        darkest = face & (lum_truth <= np.percentile(lum_truth[face], 10))
        bright = face & (lum_truth >= np.percentile(lum_truth[face], 50))
        bg = ~inside
        figures = {
            "background": float(np.mean(fixed[bg])),
            "background_naive": float(np.mean(naive[bg])),
            "darkest": float(np.mean(fixed[darkest]) / np.mean(truth[darkest]) - 1),
            "darkest_naive": float(np.mean(naive[darkest]) / np.mean(truth[darkest]) - 1),
            "bright": float(np.mean(fixed[bright]) / np.mean(truth[bright]) - 1),
            "bright_naive": float(np.mean(naive[bright]) / np.mean(truth[bright]) - 1),
        }
        got.append(figures)
        print(name, seed, {k: round(v, 6) for k, v in figures.items()})
        assert abs(figures["background"]) < 1e-4
        assert abs(figures["darkest"]) < 0.01
        assert abs(figures["bright"]) < 2e-3                       # real signal not biased
    if not with_dark:
        # the test can fail: without the floor removed the lift is far outside the target
        assert min(abs(g["background_naive"]) for g in got) > 3e-4


def test_clipped_mean_closed_form_and_inverse():
    rng = np.random.default_rng(3)
    sigma = 0.01
    for mu in (-0.02, -0.005, 0.0, 0.004, 0.03):
        x = np.maximum(0.0, mu + sigma * rng.standard_normal(400_000))
        assert abs(nf.clipped_mean(mu, sigma) - x.mean()) < 3 * x.std() / np.sqrt(len(x))
    mu = np.linspace(-0.04, 0.06, 101)
    np.testing.assert_allclose(nf.clipped_mean_inverse(nf.clipped_mean(mu, sigma), sigma), mu,
                               atol=2e-6)
    # no noise: nothing is lifted, and nothing changes
    np.testing.assert_array_equal(nf.clipped_mean(mu, 0.0), np.maximum(mu, 0.0))
    floor = nf.NoiseFloor(np.zeros(3), np.full(3, 0.002), "dark frame")
    x = rng.uniform(0, 1, (8, 8, 3)).astype(np.float32)
    np.testing.assert_allclose(floor.remove(x), x - np.float32(0.002), atol=1e-7)


def test_noise_line_recovers_offset_and_sigma_under_heavy_clipping():
    rng = np.random.default_rng(5)
    for offset in (-0.5, 0.0, 1.0, 4.0):
        v = np.maximum(0.0, offset + rng.standard_normal(100_000))
        o, s = nf.noise_line(v)
        assert abs(o - offset) < 0.03 and abs(s - 1.0) < 0.03, (offset, o, s)


@pytest.mark.slow
def test_ingest_removes_the_floor_end_to_end(tmp_path):
    """Through the ingest: a clean 16-bit sRGB capture, and its twin whose frames carry a
    black level and read noise clipped at zero (no dark frame): relit under a uniform
    environment, the twin's background is within 1e-4 of zero and the face's darkest decile
    within 1% of the clean capture's."""
    import json
    import shutil
    from lightstage.capture import manifest as capmod
    from lightstage.core import imageio
    from lightstage.field.store import ReflectanceField
    from lightstage.plan import ingest
    from lightstage.relight.weighted_sum import eq4_weights, relight_field
    from lightstage.simulate.stage import SimulationOptions, simulate
    clean = simulate(SimulationOptions(out=tmp_path / "clean", grid=(16, 8), size=(64, 48),
                                       encoding="srgb", format="png", seed=5))
    noisy = tmp_path / "noisy"
    shutil.copytree(clean, noisy)
    (noisy / ".lightstage-output.json").unlink(missing_ok=True)
    cap = capmod.load(noisy)
    rng = np.random.default_rng(1717)
    sigma, black = 4e-4, 0.6e-4
    for spec in cap.cameras:
        for light in range(cap.n_lights):
            path = cap.frame_path(spec.name, light)
            codes, _ = cap.read_frame(spec.name, light)
            linear = Encoding("srgb").to_linear(codes) + black + sigma * rng.standard_normal(
                codes.shape)
            imageio.write_image(path, srgb_encode(linear), dtype="uint16", inputs=())
    fields = [ReflectanceField.open(ingest(c, tmp_path / f"{c.name}.field")) for c in (clean, noisy)]
    weights = eq4_weights(fields[0].basis, np.ones((cap.n_lights, 3)))
    for spec in cap.cameras:
        truth, got = (relight_field(f, spec.name, weights)[0] for f in fields)
        subject, _ = imageio.read_image(clean / "truth" / spec.name / "mask.exr")
        subject = subject[..., 0] > 0
        import cv2
        bg = cv2.dilate(subject.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
        face = cv2.erode(subject.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        lum = truth.mean(-1)
        darkest = face & (lum <= np.percentile(lum[face], 10))
        background = float(np.mean(got[bg]))
        dark_err = float(np.mean(got[darkest]) / np.mean(truth[darkest]) - 1)
        print(spec.name, "background", background, "darkest decile", dark_err)
        assert abs(background) < 1e-4
        assert abs(dark_err) < 0.01


@pytest.mark.parametrize("seed", range(4))
def test_lights_that_light_the_dark_pixels_are_not_taken_for_noise(seed):
    """A backdrop: the pixels outside the subject see a few lights directly (a random share of
    them, under half, at full scale). Those lights are left out (the mean of the dark pixels
    tells them, a median misses a share under half) and the floor is the read noise's; a dark
    set lit in most lights is refused (None), not fitted."""
    rng = np.random.default_rng(200 + seed)
    signal, inside, _, _ = scene(rng)
    n = nf.SAMPLE_LIGHTS
    sigma = rng.uniform(2e-4, 1e-3) * (seed % 2)                  # noise-free or not
    black = np.full(3, rng.uniform(0.0, 2.0) * sigma)
    sample = signal[np.linspace(0, LIGHTS - 1, n).astype(int)].copy()
    outside = ~inside
    seen = rng.choice(n, int(rng.integers(1, n // 8)), replace=False)
    for i in seen:                                   # each lights a random share of the backdrop
        lit = outside & (rng.uniform(size=(H, W)) < rng.uniform(0.2, 0.49))
        sample[i][lit] = 1.0
    frames = np.stack([integer_frames(s, black, sigma, rng) for s in sample])
    floor = nf.estimate(frames, None, outside)
    assert floor is not None
    np.testing.assert_allclose(floor.sigma, sigma, rtol=0.06, atol=1e-6)
    assert np.all(np.abs(floor.black - black) < 0.05 * sigma + 1e-6)
    # every light lights some of the dark pixels: not a dark set
    for i in range(n):
        lit = outside & (rng.uniform(size=(H, W)) < rng.uniform(0.05, 0.3))
        sample[i][lit] = 1.0
    frames = np.stack([integer_frames(s, black, sigma, rng) for s in sample])
    assert nf.estimate(frames, None, outside) is None
