"""The appendix: HDR passes that record the lights seen directly (the relit background is the
light map), and environment matting of a glass sphere composited against a high-resolution
background, against the simulator's direct render of that background."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lightstage.capture import manifest as capture
from lightstage.capture.matte_region import MatteRegion
from lightstage.relight import environment, matte
from lightstage.core import colour, imageio, sphere
from lightstage.core.errors import LightstageError
from lightstage.field.store import ReflectanceField
from lightstage.plan import PlanOptions, ingest
from lightstage.core.metrics import psnr
from lightstage.relight.weighted_sum import eq4_weights, relight_field, relight_functions
from lightstage.simulate import optics, truth
from lightstage.simulate.scene import Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate

STOPS = [-6.0, -3.0, 0.0]
GAIN = 6.0   # the simulator's sensor gain with several passes (the flat field says so)


def functions(field, camera):
    """Every pixel's reflectance function ``(H, W, n, 3)`` (small fields only)."""
    cam = field.camera(camera)
    out = np.zeros((cam.height, cam.width, len(field.basis), 3), np.float32)
    for tile in field.tiles(camera):
        out[tile.slices] = field.read_tile(camera, tile)
    return out


def scene_of(cap):
    return Scene(SceneDescription.from_json(cap / "truth" / "scene.json"),
                 base_dir=cap / "truth")


def smooth_sky(width=256, height=128):
    d = sphere.latlong_directions(width, height)
    L = 0.6 + 0.5 * d[..., 1:2] + 0.3 * d[..., 0:1] + 0.2 * d[..., 2:3] ** 2
    return np.clip(L * np.array([0.9, 1.0, 1.2]), 0.05, None).astype(np.float32)


@pytest.fixture(scope="module")
def hdr(tmp_path_factory):
    """The head against the backdrop, three exposure passes of 16-bit frames."""
    root = tmp_path_factory.mktemp("hdr")
    cap = simulate(SimulationOptions(out=root / "cap", grid=(16, 8), size=(96, 64),
                                     cameras=[CameraPlacement("left", -30)], backdrop=True,
                                     exposures=STOPS))
    # the lights seen directly are not lens flare: no artifact detection
    return cap, ingest(cap, root / "field", PlanOptions(detect_artifacts=False))


def test_hdr_merge_recovers_the_lights_seen_directly(hdr):
    cap_dir, field_path = hdr
    cap = capture.load(cap_dir)
    cam = cap.cameras[0].camera
    field = ReflectanceField.open(field_path)
    # lights behind the subject, whose cells the camera sees past the head
    seen = np.flatnonzero(field.basis.directions[:, 2] < -0.3)
    ideal = truth.render_frames(scene_of(cap_dir), cam, field.basis, seen)
    merged = functions(field, "left")[:, :, seen].transpose(2, 0, 1, 3)
    clip = 1.0 / GAIN                            # the base pass's clip level, in radiance
    bright = ideal > 1.0                         # the lights themselves
    assert bright.any() and ideal.max() > 20 * clip
    base = np.stack([cap.read_frame("left", int(i))[0] for i in seen]) / GAIN
    rel = np.abs(merged - ideal)[bright] / ideal[bright]
    print(f"lights seen directly: up to {ideal.max():.1f} (base pass clips at {clip:.3f}); "
          f"HDR merge error median {np.median(rel):.1e}, max {rel.max():.1e}")
    assert rel.max() < 2e-3
    assert base.max() <= clip + 1e-6              # the base pass alone clips them
    np.testing.assert_allclose(merged, ideal, atol=2e-4, rtol=2e-3)   # the face too


def test_relit_background_is_the_light_map(hdr):
    """Relighting shows the environment's light map in the background ("a low-resolution
    version of the lighting environment"): each background pixel is Lbar of the cell it looks
    into. Checked where the pixel's whole footprint lies in one cell (the cell is computed
    here from the ray directions of its corners)."""
    cap_dir, field_path = hdr
    cam = capture.load(cap_dir).cameras[0].camera
    field = ReflectanceField.open(field_path)
    env = environment.from_array(smooth_sky() * (1 + 0.5 * sphere.latlong_directions(256, 128)[..., :1] ** 2))
    Lbar = environment.project(env, field.basis)
    relit = relight_field(field, "left", eq4_weights(field.basis, Lbar))[0]
    n_theta, n_phi = field.basis.grid

    def cells(du, dv):
        u, v = cam.pixel_grid()
        _, d = cam.rays(u + du, v + dv)
        theta, phi = sphere.angles(d)
        j = np.floor(theta / (2 * np.pi / n_theta)).astype(int) % n_theta
        k = np.floor(phi / (np.pi / n_phi)).astype(int)
        return k * n_theta + j

    corners = np.stack([cells(du, dv) for du in (-0.5, 0.5) for dv in (-0.5, 0.5)])
    one_cell = np.all(corners == corners[0], axis=0)
    subject = imageio.read_image(cap_dir / "left" / "mask.png")[0][..., 0] > 0
    background = one_cell & ~subject & ~np.roll(subject, 1, 0) & ~np.roll(subject, -1, 0) \
        & ~np.roll(subject, 1, 1) & ~np.roll(subject, -1, 1)
    assert background.sum() > 500
    expected = Lbar[corners[0]]
    err = np.abs(relit - expected)[background].max() / expected[background].max()
    print(f"relit background vs the light map: max relative error {err:.1e} over "
          f"{background.sum()} pixels")
    assert err < 2e-3
    # with the base pass alone the lights would be clipped: a dim, wrong background
    clipped = relight_functions(np.minimum(functions(field, "left"), 1.0 / GAIN),
                                eq4_weights(field.basis, Lbar))[0]
    err_clipped = np.abs(clipped - expected)[background].max() / expected[background].max()
    print(f"  with the base pass alone (clipped): max relative error {err_clipped:.2f}")
    assert err_clipped > 0.5


# --- environment matting -------------------------------------------------------------------

OBJECT = (0.26, 0.0, 0.1)


@pytest.fixture(scope="module")
def glass(tmp_path_factory):
    """A glass sphere beside the head, seen against the backdrop by a camera aimed at it;
    float frames (unclipped, HDR by nature) and the coded backdrop passes."""
    root = tmp_path_factory.mktemp("glass")
    cap = simulate(SimulationOptions(out=root / "cap", grid=(32, 16), size=(128, 96),
                                     cameras=[CameraPlacement("front", 0)], object="glass",
                                     object_center=OBJECT, object_radius=0.055, matte=True,
                                     target=OBJECT, field_height=0.16))
    field = ingest(cap, root / "field", PlanOptions(detect_artifacts=False))
    return cap, field, matte.extract(cap)


def background_image(size=512):
    x, y = np.meshgrid((np.arange(size) + 0.5) / size, (np.arange(size) + 0.5) / size)
    return np.stack([0.5 + 0.4 * np.sin(12 * np.pi * x), 0.5 + 0.4 * np.sin(9 * np.pi * y),
                     0.5 + 0.3 * np.cos(20 * np.pi * (x + y))], -1).astype(np.float32)


def test_matte_recovers_the_backdrop_seen_directly(glass):
    """Where the camera sees the backdrop directly, the matte's rectangle is the cell of the
    Gray code the pixel's ray falls in, and the coefficient is 1."""
    cap_dir, _, m = glass
    cam = capture.load(cap_dir).cameras[0].camera
    region = MatteRegion(m.region.theta0, m.region.theta1, m.region.phi0, m.region.phi1)
    _, d = cam.rays()
    x, y, inside = region.coordinates(d)
    direct = inside & (np.abs(m.rho - 1).max(axis=-1) < 1e-5)
    assert direct.sum() > 2000
    cell = 1.0 / (1 << m.bits[0])
    for lo, hi, true in ((m.x0, m.x1, x), (m.y0, m.y1, y)):
        assert np.all(lo[direct] <= true[direct] + 1e-6) and np.all(true[direct] <= hi[direct] + 1e-6)
        assert np.all(hi[direct] - lo[direct] <= 2 * cell + 1e-6)
    # through the glass: attenuated by Fresnel reflection and absorption, never amplified
    sphere_px = m.covered & ~direct
    assert sphere_px.sum() > 1000
    lum = m.rho @ colour.LUMINANCE
    assert np.all(lum[sphere_px] <= 1 + 1e-5) and np.median(lum[sphere_px]) > 0.5


def test_matte_composite_matches_a_direct_render(glass):
    """The glass sphere relit by a smooth sky with a detailed background behind it: the
    composite (the field relit by the lights outside the region, plus the background through
    the matte) against the simulator's trace of the same scene with that background."""
    cap_dir, field_path, m = glass
    field = ReflectanceField.open(field_path)
    env = environment.from_array(smooth_sky(512, 256))
    bg = background_image()
    result = matte.composite(m, field, env, bg)
    region = MatteRegion(m.region.theta0, m.region.theta1, m.region.phi0, m.region.phi1)

    def radiance(dirs):
        out = env.radiance_at(dirs)
        x, y, inside = region.coordinates(dirs)
        c = np.clip((x * bg.shape[1]).astype(int), 0, bg.shape[1] - 1)
        r = np.clip((y * bg.shape[0]).astype(int), 0, bg.shape[0] - 1)
        out[inside] = bg[r[inside], c[inside]]
        return out

    scene = scene_of(cap_dir)
    cam = capture.load(cap_dir).cameras[0].camera
    expected = truth.render_optics(scene, cam, radiance)
    seen = optics.trace_escapes(scene, cam).mask()
    value = psnr(result.image, expected, seen)
    low_res = psnr(result.foreground + result.region_lights, expected, seen)
    sphere_px = seen & (np.abs(m.rho - 1).max(axis=-1) > 1e-5)
    on_sphere = psnr(result.image, expected, sphere_px)
    print(f"matte composite vs direct render: {value:.1f} dB ({on_sphere:.1f} dB on the "
          f"sphere); relighting alone (low-resolution background): {low_res:.1f} dB")
    assert value >= 30 and on_sphere >= 28
    assert low_res < value - 10


def test_matte_region_must_fall_on_cells(glass):
    _, field_path, m = glass
    field = ReflectanceField.open(field_path)
    bad = matte.EnvironmentMatte(m.camera, m.x0, m.x1, m.y0, m.y1, m.rho,
                                 MatteRegion(130.0, 225.0, 45.0, 135.0), m.bits)
    with pytest.raises(LightstageError, match="cell boundaries"):
        matte.composite(bad, field, environment.from_array(smooth_sky()))


def test_fit_intervals_finds_known_rectangles():
    """Zongker et al.'s interval search on exact stripe coverages of known intervals."""
    bits = 8
    table = matte.gray_table(bits)
    rng = np.random.default_rng(3)
    lo = rng.integers(0, 250, 400)
    hi = np.minimum(lo + rng.integers(1, 40, 400), 256)
    f = np.stack([table[:, a:b].mean(axis=1) for a, b in zip(lo, hi)])
    got_lo, got_hi = matte.fit_intervals(f, bits)
    model = np.stack([table[:, a:b].mean(axis=1) for a, b in zip(got_lo, got_hi)])
    # the fit reproduces the observations (ambiguous intervals with equal coverage may differ)
    assert np.abs(model - f).max() < 1e-9
    single = hi - lo == 1
    assert np.all(got_lo[single] == lo[single]) and np.all(got_hi[single] == hi[single])
    assert np.mean((got_lo == lo) & (got_hi == hi)) > 0.9


def test_cli_matte_and_composite(glass, tmp_path, hdr):
    cap_dir, field_path, m = glass
    cli = [sys.executable, "-m", "lightstage_tools.cli"]
    out = tmp_path / "matte.exr"
    r = subprocess.run(cli + ["matte", str(cap_dir), "--out", str(out)], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    again = matte.EnvironmentMatte.read(out)
    np.testing.assert_array_equal(again.x0, m.x0)
    np.testing.assert_array_equal(again.rho, m.rho)
    assert again.region == m.region and again.bits == m.bits
    env = tmp_path / "sky.exr"
    imageio.write_image(env, smooth_sky(512, 256))
    comp = tmp_path / "comp.exr"
    r = subprocess.run(cli + ["matte-composite", str(out), "--field", str(field_path), "--env",
                              str(env), "--out", str(comp), "--parts"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    expected = matte.composite(m, ReflectanceField.open(field_path),
                               environment.load(env))
    np.testing.assert_allclose(imageio.read_image(comp)[0], expected.image, atol=1e-5)
    assert (tmp_path / "comp_matte.exr").is_file()
    r = subprocess.run(cli + ["matte", str(hdr[0]), "--out", str(tmp_path / "no.exr")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "x-environment-matte" in r.stderr


def test_glass_conserves_energy_and_chrome_mirrors():
    """The object's optics: a clear glass sphere passes all light on (Fresnel reflection plus
    refraction, total internal reflection included; paths that hit the subject aside), and a
    chrome sphere sends each ray along its mirror direction with the chrome's reflectance."""
    from lightstage.simulate.stage import make_camera
    opts = SimulationOptions(out=None, size=(64, 48), target=OBJECT, field_height=0.14)
    cam = make_camera(CameraPlacement("front", 0), opts)
    clear = Scene(SceneDescription(object="glass", object_center=OBJECT, object_radius=0.055,
                                   object_tint=(1.0, 1.0, 1.0), backdrop=True))
    esc = optics.trace_escapes(clear, cam)
    total = esc.accumulate(np.ones(len(esc.pixel)))[..., 0].reshape(-1)[esc.pixels]
    # the sphere's pixels: weight 1 unless a path ended on the head beside it
    o, d = cam.rays()
    on_sphere = optics._sphere_t(o.reshape(-1, 3)[esc.pixels], d.reshape(-1, 3)[esc.pixels],
                                 np.asarray(OBJECT), 0.055, far=False) < np.inf
    assert on_sphere.sum() > 500
    assert np.all(total <= 1 + 1e-9)
    assert np.median(total[on_sphere]) > 1 - 1e-3
    tint = (0.9, 0.8, 0.7)
    chrome = Scene(SceneDescription(object="chrome", object_center=OBJECT, object_radius=0.055,
                                    object_tint=tint, optics_samples=1, backdrop=True))
    esc = optics.trace_escapes(chrome, cam)
    o, d = cam.rays()
    o, d = o.reshape(-1, 3)[esc.pixel], d.reshape(-1, 3)[esc.pixel]
    t = optics._sphere_t(o, d, np.asarray(OBJECT), 0.055, far=False)
    hit = np.isfinite(t)
    n = sphere.normalize(o[hit] + d[hit] * t[hit, None] - np.asarray(OBJECT))
    mirror = d[hit] - 2 * np.sum(d[hit] * n, axis=1, keepdims=True) * n
    np.testing.assert_allclose(esc.direction[hit], mirror, atol=1e-6)
    np.testing.assert_allclose(esc.weight[hit], np.broadcast_to(tint, (hit.sum(), 3)), atol=1e-12)
    np.testing.assert_allclose(esc.direction[~hit], d[~hit], atol=1e-12)   # the backdrop


def test_matte_through_a_real_camera(tmp_path):
    """With the rig's artifacts (16-bit sRGB, flat field, dark frame, lens distortion) the
    coded passes go through the same calibration as the frames and still decode."""
    cap = simulate(SimulationOptions(out=tmp_path / "cap", grid=(8, 4), size=(96, 72),
                                     cameras=[CameraPlacement("front", 0)], object="glass",
                                     object_center=OBJECT, object_radius=0.055, matte=True,
                                     target=OBJECT, field_height=0.16, artifacts=True,
                                     matte_bits=(8, 8)))
    m = matte.extract(cap)
    cam = capture.load(cap).cameras[0].camera
    _, d = cam.rays()
    x, y, inside = MatteRegion().coordinates(d)
    direct = inside & (np.abs(m.rho - 1).max(axis=-1) < 0.02)
    assert direct.sum() > 2000
    for lo, hi, true in ((m.x0, m.x1, x), (m.y0, m.y1, y)):
        centre = 0.5 * (lo + hi)
        assert np.percentile(np.abs(centre - true)[direct], 99) * 256 < 2.0   # code cells
