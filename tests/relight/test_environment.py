"""Environment maps: orientation, file formats, probes, projection onto light bases, bad input.

Truths are computed here from the capture spec's formulas (lat-long and probe layouts, pixel
solid angles, rotations), not from the module under test.
"""

from __future__ import annotations

import glob
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from lightstage.relight import environment
from lightstage.core import imageio, sphere
from lightstage.core.basis import LightBasis
from lightstage.core.errors import EnvironmentMapError

REPO = Path(__file__).resolve().parents[2]
SHIPPED = sorted(glob.glob(str(REPO / "lib/lightstage/data/envmaps/*.hdr"))
                 + glob.glob("/work/shared/data/envmaps/*.hdr"))


# --- independent truths ----------------------------------------------------------------------

def pixel_solid_angles(width, height):
    """(height, width) solid angle of every lat-long pixel, from the layout's definition."""
    edges = np.pi * np.arange(height + 1) / height
    band = (2 * np.pi / width) * (np.cos(edges[:-1]) - np.cos(edges[1:]))
    return np.repeat(band[:, None], width, axis=1)


def integral(latlong):
    return np.einsum("hwc,hw->c", latlong.astype(np.float64),
                     pixel_solid_angles(latlong.shape[1], latlong.shape[0]))


def latlong_pixel_directions(width, height):
    """Directions through pixel centres, straight from the spec's words: row 0 is +Y, the
    centre column looks along +Z, a quarter width left of it along +X."""
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    theta = 2 * np.pi * (0.5 - u)          # u = 0.5 -> +Z, u = 0.25 -> +X
    phi = np.pi * v
    tt, pp = np.meshgrid(theta, phi)
    return np.stack([np.sin(pp) * np.sin(tt), np.cos(pp), np.sin(pp) * np.cos(tt)], -1)


def smooth(d):
    """A smooth, asymmetric RGB radiance function of direction."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([1.0 + 0.5 * x + 0.3 * y + 0.2 * z,
                     1.2 - 0.4 * x + 0.5 * y * z + 0.3 * x * x,
                     0.8 + 0.6 * z + 0.2 * x * y], -1)


def rot_y(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def write_pfm(path, img):
    """A PFM by hand: header, then little-endian rows from the bottom row to the top one."""
    h, w, _ = img.shape
    with open(path, "wb") as f:
        f.write(f"PF\n{w} {h}\n-1.0\n".encode())
        f.write(np.ascontiguousarray(img[::-1], dtype="<f4").tobytes())


def write_exr(path, img, attributes=None):
    imageio.write_image(path, img, attributes=attributes)


def random_map(rng, width, height):
    return (rng.gamma(0.7, 1.0, size=(height, width, 3)) + 0.01).astype(np.float32)


# --- orientation -----------------------------------------------------------------------------

@pytest.mark.parametrize("axis", ["+X", "-X", "+Y", "+Z"])
def test_bright_spot_lights_the_light_in_its_direction(axis):
    w, h = 360, 180
    img = np.full((h, w, 3), 0.01, np.float32)
    if axis == "+X":
        img[h // 2 - 2:h // 2 + 2, w // 4 - 2:w // 4 + 2] = 100.0      # quarter width left
        truth = np.array([1.0, 0, 0])
    elif axis == "-X":
        img[h // 2 - 2:h // 2 + 2, 3 * w // 4 - 2:3 * w // 4 + 2] = 100.0
        truth = np.array([-1.0, 0, 0])
    elif axis == "+Y":
        img[0] = 100.0                                                 # top row
        truth = np.array([0, 1.0, 0])
    else:
        img[h // 2 - 2:h // 2 + 2, w // 2 - 2:w // 2 + 2] = 100.0      # image centre
        truth = np.array([0, 0, 1.0])
    # an odd grid puts a light centre on +-X; +Z and +Y are cell corners/rows of every grid
    basis = LightBasis.from_grid(18, 9)
    lbar = environment.project(environment.from_array(img), basis)[:, 0]
    hot = lbar > 0.5 * lbar.max()
    mean_dir = sphere.normalize((lbar[hot, None] * basis.directions[hot]).sum(0))
    assert mean_dir @ truth > 0.999
    if axis in ("+X", "-X"):
        assert basis.directions[np.argmax(lbar)] @ truth > 0.999
    if axis == "+Y":  # only the top band of lights, all alike
        assert np.all(basis.directions[hot][:, 1] > np.cos(np.pi / 9) - 1e-9)
        assert hot.sum() == 18


def test_radiance_at_follows_the_layout():
    w, h = 64, 32
    img = np.zeros((h, w, 3), np.float32)
    img[..., 0] = np.arange(w)[None, :]
    img[..., 1] = np.arange(h)[:, None]
    env = environment.from_array(img)
    d = latlong_pixel_directions(w, h)
    assert np.array_equal(env.radiance_at(d), img)


def test_same_map_in_exr_hdr_pfm_loads_identically(tmp_path):
    rng = np.random.default_rng(1)
    w, h = 128, 64
    img = random_map(rng, w, h)
    img[0:3, :] = 50.0                       # a bright sky row at the top: orientation check
    write_exr(tmp_path / "m.exr", img)
    imageio.write_image(tmp_path / "m.hdr", img)
    write_pfm(tmp_path / "hand.pfm", img)
    imageio.write_image(tmp_path / "oiio.pfm", img)  # OIIO's writer, for the round trip
    exr = environment.load(tmp_path / "m.exr")
    hdr = environment.load(tmp_path / "m.hdr")
    hand = environment.load(tmp_path / "hand.pfm")
    own = environment.load(tmp_path / "oiio.pfm")
    assert np.array_equal(exr.radiance, img)
    assert np.array_equal(hand.radiance, img)
    assert np.array_equal(own.radiance, img)
    # RGBE: 8-bit mantissas sharing the largest channel's exponent
    assert np.all(np.abs(hdr.radiance - img) <= img.max(axis=2, keepdims=True) / 128)
    for env in (exr, hdr, hand, own):
        assert env.color_space == "Linear Rec.709 (sRGB)"
        assert env.radiance[0].mean() > 10 * env.radiance[-1].mean()


def test_grey_single_channel_map_becomes_rgb(tmp_path):
    img = np.linspace(0.1, 2.0, 64 * 32, dtype=np.float32).reshape(32, 64)
    write_exr(tmp_path / "grey.exr", img)
    env = environment.load(tmp_path / "grey.exr")
    assert env.radiance.shape == (32, 64, 3)
    for c in range(3):
        assert np.array_equal(env.radiance[..., c], img)


# --- probes ----------------------------------------------------------------------------------

SPOT = sphere.normalize(np.array([0.6, 0.45, 0.55]))   # right, up, in front


def spot(d, width_rad=0.06, peak=200.0):
    ang = np.arccos(np.clip(d @ SPOT, -1, 1))
    return peak * np.exp(-0.5 * (ang / width_rad) ** 2)


def analytic(d):
    return smooth(d) + spot(d)[..., None]


def probe_image(n, layout):
    """A probe built from the spec's definition: pixel (x, y) -> (u, v) in [-1, 1], u right,
    v up; r = |(u, v)|; angular r = a / pi, mirrored ball r = sin(a / 2), a = angle from +Z."""
    u = 2 * (np.arange(n) + 0.5) / n - 1
    v = 1 - 2 * (np.arange(n) + 0.5) / n
    uu, vv = np.meshgrid(u, v)
    r = np.hypot(uu, vv)
    a = np.pi * r if layout == "angular" else 2 * np.arcsin(np.clip(r, 0, 1))
    s = np.where(r > 0, np.sin(a) / np.maximum(r, 1e-12), 0.0)
    d = np.stack([uu * s, vv * s, np.cos(a)], -1)
    img = analytic(d)
    img[r > 1] = 0.0
    return img.astype(np.float32)


@pytest.mark.parametrize("layout", ["angular", "mirrorball"])
def test_probe_converts_to_the_analytic_latlong(tmp_path, layout):
    n = 400
    path = tmp_path / f"{layout}.exr"
    write_exr(path, probe_image(n, layout))
    env = environment.load(path, layout="auto" if layout == "angular" else layout)
    assert env.radiance.shape == (n, 2 * n, 3)           # default width 2 x diameter
    assert env.metadata["layout"] == layout
    d = latlong_pixel_directions(2 * n, n)
    truth = smooth(d)
    # compare the smooth part away from the spot and away from the rim (-Z), where a probe
    # has no resolution left (a mirrored ball least of all)
    behind = np.degrees(np.arccos(np.clip(d[..., 2], -1, 1)))
    keep = (behind < (150 if layout == "angular" else 120)) & (spot(d) < 1e-3)
    rel = np.abs(env.radiance - truth)[keep] / truth[keep]
    assert np.median(rel) < 2e-4
    assert np.percentile(rel, 99) < 2e-3
    # the spot lands where it should: the brightest pixel's direction, and the column and row
    # that the spec's lat-long formula gives for SPOT
    row, col = np.unravel_index(np.argmax(env.radiance[..., 0]), env.radiance.shape[:2])
    assert d[row, col] @ SPOT > np.cos(np.radians(0.5))
    theta = np.arctan2(SPOT[0], SPOT[2])
    assert abs(col - (0.5 - theta / (2 * np.pi)) * 2 * n) < 2
    assert abs(row - np.arccos(SPOT[1]) / np.pi * n) < 2
    # and the spot's energy is kept (analytic: 2 pi sigma^2 peak for a narrow Gaussian)
    got = integral(env.radiance)[0] - integral(smooth(d).astype(np.float32))[0]
    sigma, peak = 0.06, 200.0
    truth_spot = 2 * np.pi * sigma ** 2 * peak * (1 - sigma ** 2 / 3)  # curvature correction
    assert got == pytest.approx(truth_spot, rel=0.01)


@pytest.mark.parametrize("layout,rtol", [("angular", 1e-4), ("mirrorball", 3e-3)])
def test_probe_total_integral(tmp_path, layout, rtol):
    n = 300
    write_exr(tmp_path / "p.exr", probe_image(n, layout))
    env = environment.load(tmp_path / "p.exr", layout=layout, resolution=(512, 256))
    assert env.radiance.shape == (256, 512, 3)
    # analytic: the sphere integrals of 1, x^2 are 4 pi, 4 pi / 3 (odd terms vanish); the
    # narrow Gaussian spot's is 2 pi sigma^2 peak (1 - sigma^2 / 3 + ...)
    sigma, peak = 0.06, 200.0
    truth = 4 * np.pi * np.array([1.0, 1.2 + 0.3 / 3, 0.8]) \
        + 2 * np.pi * sigma ** 2 * peak * (1 - sigma ** 2 / 3 + sigma ** 4 / 15)
    assert np.allclose(integral(env.radiance), truth, rtol=rtol)


# --- projection ------------------------------------------------------------------------------

@pytest.mark.parametrize("size,grid,rotation", [
    ((1000, 500), (64, 32), 0.0),
    ((74, 37), (64, 32), 0.0),
    ((1024, 512), (37, 19), 0.0),
    ((300, 150), (48, 24), 13.7),
    ((999, 333), (64, 32), 200.1),
])
def test_grid_projection_keeps_the_integral(size, grid, rotation):
    rng = np.random.default_rng(sum(size) + grid[0])
    img = random_map(rng, *size)
    env = environment.from_array(img).rotated(rotation)
    basis = LightBasis.from_grid(*grid)
    lbar = environment.project(env, basis)
    assert lbar.shape == (len(basis), 3)
    total = (lbar * basis.solid_angles[:, None]).sum(0)
    assert np.allclose(total, integral(img), rtol=1e-9)     # exact overlaps: rounding only
    weights = environment.project_weights(basis, size[0], size[1], rotation)
    assert weights.phi.min() >= 0 and weights.theta.min() >= 0
    assert np.allclose(weights.solid_angles, basis.solid_angles, rtol=1e-12)


def test_grid_weights_are_exact_overlap_solid_angles():
    """Each dense weight equals the solid angle of pixel-cell overlap, measured by brute force
    on a much finer lat-long grid."""
    w, h, n_theta, n_phi = 20, 10, 6, 3
    weights = environment.project_weights(LightBasis.from_grid(n_theta, n_phi), w, h).dense()
    fine_w, fine_h = w * 60, h * 60
    d = latlong_pixel_directions(fine_w, fine_h)
    theta = np.mod(np.arctan2(d[..., 0], d[..., 2]), 2 * np.pi)
    phi = np.arccos(d[..., 1])
    cell = (np.floor(phi / (np.pi / n_phi)) * n_theta
            + np.floor(theta / (2 * np.pi / n_theta))).astype(int)
    pixel = (np.arange(fine_h)[:, None] // 60) * w + (np.arange(fine_w)[None, :] // 60)
    brute = np.zeros((n_theta * n_phi, h * w))
    np.add.at(brute, (cell.ravel(), np.broadcast_to(pixel, cell.shape).ravel()),
              pixel_solid_angles(fine_w, fine_h).ravel())
    assert np.allclose(weights.reshape(len(brute), -1), brute, atol=1e-12, rtol=1e-9)


def test_constant_map_gives_constant_light_map():
    rgb = np.array([0.3, 1.7, 4.0])
    for size in ((1000, 500), (37, 18)):
        env = environment.constant(rgb, *size).rotated(21.0)
        for basis in (LightBasis.from_grid(64, 32), LightBasis.from_grid(7, 5),
                      LightBasis.scattered(sphere.fibonacci_directions(150))):
            lbar = environment.project(env, basis)
            assert np.allclose(lbar, rgb[None, :].astype(np.float32), rtol=1e-12, atol=0)


def test_rotating_by_one_cell_rolls_the_light_map_exactly():
    rng = np.random.default_rng(3)
    env = environment.from_array(random_map(rng, 1000, 500))
    for n_theta, n_phi in ((64, 32), (7, 5)):
        basis = LightBasis.from_grid(n_theta, n_phi)
        base = environment.project(env, basis).reshape(n_phi, n_theta, 3)
        for k in (1, 3):
            turned = environment.project(env.rotated(k * 360.0 / n_theta), basis)
            # positive turns +Z toward +X: theta grows, so light j+k gets what j had
            assert np.allclose(turned.reshape(n_phi, n_theta, 3), np.roll(base, k, axis=1),
                               rtol=1e-13, atol=0)


def test_rotation_matches_an_independently_rotated_map():
    # a fine map of an analytic function, and the same function rotated (radiance in w is the
    # original's in R^-1 w), both sampled at pixel centres
    w, h = 2048, 1024
    d = latlong_pixel_directions(w, h)
    angle = 17.3
    original = environment.from_array(smooth(d))
    rotated_truth = environment.from_array(smooth(d @ rot_y(angle)))   # row-vector R^-1 w
    basis = LightBasis.from_grid(32, 16)
    got = environment.project(original.rotated(angle), basis)
    want = environment.project(rotated_truth, basis)
    assert np.allclose(got, want, rtol=2e-4)
    # the resampled picture agrees too
    assert np.allclose(original.rotated(angle).rotated_image(), rotated_truth.radiance,
                       rtol=5e-3)


def test_rotation_sense_turns_front_toward_plus_x():
    w, h = 256, 128
    img = np.full((h, w, 3), 0.01, np.float32)
    img[h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1] = 50.0       # a spot at +Z
    env = environment.from_array(img).rotated(90.0)
    basis = LightBasis.from_grid(18, 9)
    lbar = environment.project(env, basis)[:, 0]
    assert basis.directions[np.argmax(lbar)] @ np.array([1.0, 0, 0]) > 0.999
    picture = env.rotated_image()
    row, col = np.unravel_index(np.argmax(picture[..., 0]), picture.shape[:2])
    assert abs(col + 0.5 - w / 4) <= 1                          # a quarter width left: +X
    assert np.allclose(env.radiance_at(np.array([1.0, 0, 0])), 50.0)


def test_scattered_projection_matches_the_covered_integral():
    """Scattered cells (spec: Voronoi cell within cell_radius of the light). The truth is a
    brute-force integral over a much finer grid of directions, with nearest lights found by
    dot products and cells cut at the radius, independently of the module."""
    rng = np.random.default_rng(5)
    w, h = 256, 128
    img = random_map(rng, w, h)
    img[h - 20:] += 5.0                                   # a bright floor below a dome
    env = environment.from_array(img)
    fine_w, fine_h = 1024, 512
    fd = latlong_pixel_directions(fine_w, fine_h).reshape(-1, 3)
    fsa = pixel_solid_angles(fine_w, fine_h).reshape(-1)
    frad = img[(np.arange(fine_h) * h // fine_h)[:, None],
               (np.arange(fine_w) * w // fine_w)[None, :]].reshape(-1, 3).astype(np.float64)
    for dirs in (sphere.fibonacci_directions(200),
                 sphere.fibonacci_directions(160, 0.0, np.radians(150))):
        basis = LightBasis.scattered(dirs)
        radius = basis.cell_radius()
        nearest = np.empty(len(fd), int)
        best = np.empty(len(fd))
        for s in range(0, len(fd), 200_000):
            dots = fd[s:s + 200_000] @ dirs.T
            nearest[s:s + 200_000] = np.argmax(dots, 1)
            best[s:s + 200_000] = np.max(dots, 1)
        covered = best >= np.cos(radius)
        truth = (frad[covered] * fsa[covered, None]).sum(0)
        lbar = environment.project(env, basis)
        assert lbar.min() > 0
        assert np.allclose((lbar * basis.solid_angles[:, None]).sum(0), truth, rtol=1e-3)
        # per light: the mean over each cell
        cell_sum = np.zeros((len(dirs), 3))
        cell_area = np.zeros(len(dirs))
        np.add.at(cell_sum, nearest[covered], frad[covered] * fsa[covered, None])
        np.add.at(cell_area, nearest[covered], fsa[covered])
        per_light = cell_sum / cell_area[:, None]
        assert np.median(np.abs(lbar / per_light - 1)) < 1e-2
        assert np.max(np.abs(lbar / per_light - 1)) < 5e-2
        weights = environment.project_weights(basis, w, h)
        assert weights.matrix.data.min() > 0


def test_scattered_rotation_applies_the_inverse_to_samples():
    w, h = 256, 128
    d = latlong_pixel_directions(w, h)
    basis = LightBasis.scattered(sphere.fibonacci_directions(120))
    got = environment.project(environment.from_array(smooth(d)).rotated(40.0), basis)
    want = environment.project(environment.from_array(smooth(d @ rot_y(40.0))), basis)
    assert np.allclose(got, want, rtol=5e-3)


@pytest.mark.parametrize("path", SHIPPED, ids=[Path(p).name for p in SHIPPED])
def test_shipped_maps_load_and_project(path):
    env = environment.load(path)
    assert env.radiance.shape[1] == 2 * env.radiance.shape[0]
    assert env.color_space == "Linear Rec.709 (sRGB)"
    basis = LightBasis.from_grid(64, 32)
    lbar = environment.project(env, basis)
    assert np.all(np.isfinite(lbar)) and lbar.min() >= 0
    assert np.allclose((lbar * basis.solid_angles[:, None]).sum(0), integral(env.radiance),
                       rtol=1e-9)


def test_light_map_image_layout():
    basis = LightBasis.from_grid(16, 8)
    lbar = np.arange(len(basis) * 3, dtype=float).reshape(-1, 3)
    img = environment.light_map_image(basis, lbar)
    assert img.shape == (8, 16, 3)
    assert np.array_equal(img[2, 5], lbar[2 * 16 + 5])            # i = k n_theta + j
    weighted = environment.light_map_image(basis, lbar, weighted=True)
    assert np.allclose(weighted[2, 5], lbar[2 * 16 + 5] * basis.solid_angles[2 * 16 + 5])
    dome = LightBasis.scattered(sphere.fibonacci_directions(50))
    assert environment.light_map_image(dome, np.ones((50, 3)), width=32).shape == (16, 32, 3)


def test_exposure_and_scale():
    env = environment.constant([1.0, 2.0, 3.0], 8, 4)
    assert np.allclose(env.exposed(2).radiance, 4 * env.radiance)
    assert np.allclose(env.scaled(0.5).radiance, 0.5 * env.radiance)
    # a scaled environment is projected afresh (no stale cache)
    basis = LightBasis.from_grid(4, 2)
    environment.project(env, basis)
    assert np.allclose(environment.project(env.exposed(1), basis), [[2.0, 4.0, 6.0]] * 8)


def test_resolution_resamples_exactly(tmp_path):
    rng = np.random.default_rng(9)
    img = random_map(rng, 200, 100)
    write_exr(tmp_path / "m.exr", img)
    env = environment.load(tmp_path / "m.exr", resolution=64)
    assert env.radiance.shape == (32, 64, 3)
    assert np.allclose(integral(env.radiance), integral(img), rtol=1e-6)


# --- bad input -------------------------------------------------------------------------------

def test_nan_pixels_are_an_error_naming_the_file(tmp_path):
    img = np.ones((32, 64, 3), np.float32)
    img[3, 7, 1] = np.nan
    img[5, 9, 0] = np.inf
    path = tmp_path / "nan.exr"
    write_exr(path, img)
    with pytest.raises(EnvironmentMapError, match="2 pixel") as e:
        environment.load(path)
    assert str(path) in str(e.value) and "NaN" in str(e.value) and "Inf" in str(e.value)


@pytest.mark.parametrize("shape,layout,words", [
    ((100, 300), "auto", "2:1"),
    ((100, 300), "latlong", "2:1"),
    ((64, 128), "angular", "square"),
    ((64, 64), "latlong", "2:1"),
])
def test_wrong_aspect_ratio(tmp_path, shape, layout, words):
    path = tmp_path / "odd.exr"
    write_exr(path, np.ones(shape + (3,), np.float32))
    with pytest.raises(EnvironmentMapError, match=words) as e:
        environment.load(path, layout=layout)
    assert str(path) in str(e.value)


def test_unknown_colour_space_and_layout(tmp_path):
    path = tmp_path / "m.exr"
    write_exr(path, np.ones((32, 64, 3), np.float32))
    with pytest.raises(EnvironmentMapError, match="unknown colour space 'NoSuchSpace'") as e:
        environment.load(path, colorspace="NoSuchSpace")
    assert str(path) in str(e.value) and "ACEScg" in str(e.value)
    with pytest.raises(EnvironmentMapError, match="unknown layout"):
        environment.load(path, layout="cubemap")


def test_unreadable_missing_and_two_channel_files(tmp_path):
    garbage = tmp_path / "garbage.exr"
    garbage.write_bytes(b"this is not an image at all" * 10)
    with pytest.raises(EnvironmentMapError) as e:
        environment.load(garbage)
    assert str(garbage) in str(e.value)
    missing = tmp_path / "missing.hdr"
    with pytest.raises(EnvironmentMapError, match="not found") as e:
        environment.load(missing)
    assert str(missing) in str(e.value)
    two = tmp_path / "two.exr"
    write_exr(two, np.ones((32, 64, 2), np.float32))
    with pytest.raises(EnvironmentMapError, match="2 channels"):
        environment.load(two)


def test_negative_radiance(tmp_path):
    img = np.ones((32, 64, 3), np.float32)
    img[10:20] = -0.5
    path = tmp_path / "neg.exr"
    write_exr(path, img)
    with pytest.raises(EnvironmentMapError, match="negative radiance") as e:
        environment.load(path)
    assert str(path) in str(e.value)
    # a few tiny negatives (filter ringing) are clamped, not refused
    img = np.ones((32, 64, 3), np.float32)
    img[16, 3, 1] = -1e-3
    write_exr(path, img)
    env = environment.load(path)
    assert env.radiance.min() == 0.0 and env.radiance[16, 3, 1] == 0.0


def test_truncated_file(tmp_path):
    path = tmp_path / "m.exr"
    write_exr(path, np.random.default_rng(0).random((64, 128, 3)).astype(np.float32))
    data = path.read_bytes()
    cut = tmp_path / "cut.exr"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(EnvironmentMapError) as e:
        environment.load(cut)
    assert str(cut) in str(e.value)


def test_oiio_reads_pfm_bottom_up(tmp_path):
    """The reason load() flips PFMs: OpenImageIO returns a PFM's rows as stored."""
    img = np.zeros((4, 8, 3), np.float32)
    img[0] = 1.0
    path = str(tmp_path / "t.pfm")
    write_pfm(path, img)
    inp = oiio.ImageInput.open(path)
    raw = np.asarray(inp.read_image(0, 0, 0, 3, oiio.FLOAT))
    inp.close()
    loaded = environment.load(path, layout="latlong").radiance
    assert raw[-1, 0, 0] == 1.0 and loaded[0, 0, 0] == 1.0


# --- streaming: maps of any size in bounded memory -------------------------------------------

def written_map(tmp_path, fmt, width=96, height=48, seed=11):
    """A random map with a bright sun, written as ``fmt``; returns (path, the pixels the file
    holds, read whole by OpenImageIO)."""
    rng = np.random.default_rng(seed)
    img = random_map(rng, width, height)
    img[5:8, 60:64] = 5e4                                   # full HDR range
    path = tmp_path / f"m.{fmt}"
    if fmt == "pfm":
        write_pfm(path, img)
        return path, img
    if fmt == "half.exr":                                   # read as float16 when streamed
        imageio.write_image(path, img, dtype="half")
    else:
        write_exr(path, img)
    held, _ = imageio.read_image(path)
    return path, held


def direct_projection(img, basis, rotation):
    """Lbar by a direct numpy sum of the dense pixel-cell weights (checked against brute force
    above), independent of the module's band folding."""
    h, w = img.shape[:2]
    weights = environment.project_weights(basis, w, h, rotation)
    dense = weights.dense().reshape(len(basis), h * w)
    flat = img.reshape(-1, 3).astype(np.float64)
    area = dense.sum(1)
    lbar = dense @ flat / np.where(area > 0, area, 1.0)[:, None]
    if not basis.is_grid:
        empty = area <= 0
        lbar[empty] = flat[weights.fallback[empty]]
    return lbar


BASES = {"grid64x32": LightBasis.from_grid(64, 32), "grid7x5": LightBasis.from_grid(7, 5),
         "dome": LightBasis.scattered(sphere.fibonacci_directions(120))}


@pytest.mark.parametrize("fmt", ["exr", "half.exr", "hdr", "pfm"])
@pytest.mark.parametrize("band_rows", [1, 5, 17, 48])
def test_streamed_light_map_equals_the_whole_image_projection(tmp_path, fmt, band_rows):
    path, img = written_map(tmp_path, fmt)
    streamed = environment.load(path, stream=True, band_rows=band_rows)
    assert streamed.pixels is None and streamed.metadata["streamed"]
    assert (streamed.width, streamed.height) == (96, 48)
    for name, basis in BASES.items():
        for rotation in (0.0, 13.7, 200.1):
            got = environment.project(streamed.rotated(rotation), basis)
            want = direct_projection(img, basis, rotation)
            assert np.allclose(got, want, rtol=1e-12, atol=1e-12 * want.max()), (name, rotation)
            whole = environment.project(environment.from_array(img).rotated(rotation), basis)
            assert np.allclose(got, whole, rtol=1e-12, atol=1e-12 * want.max()), (name, rotation)


def test_streamed_exposure_scale_and_turns_reuse_the_first_pass(tmp_path):
    path, img = written_map(tmp_path, "exr")
    env = environment.load(path, stream=True, band_rows=8)
    basis = LightBasis.from_grid(16, 8)
    base = environment.project(env, basis)
    again = environment.load(path, stream=True, band_rows=8)   # relight loads once per rotation
    assert again._cache is env._cache
    path.unlink()                          # a turn, an exposure: no second read of the file
    lit = environment.project(env.rotated(45.0).exposed(1.5).scaled(0.25), basis)
    want = direct_projection(img, basis, 45.0) * 2 ** 1.5 * 0.25
    assert np.allclose(lit, want, rtol=1e-12)
    assert np.allclose(environment.project(env.rotated(360.0 / 16), basis).reshape(8, 16, 3),
                       np.roll(base.reshape(8, 16, 3), 1, axis=1), rtol=1e-12)
    # a coarser grid whose band edges are the first's: summed from its bands, no re-read
    coarse = LightBasis.from_grid(5, 4)
    assert np.allclose(environment.project(env.rotated(7.0), coarse),
                       direct_projection(img, coarse, 7.0), rtol=1e-12)


def test_streamed_colour_conversion_equals_the_whole_image(tmp_path):
    path = tmp_path / "aces.exr"
    rng = np.random.default_rng(4)
    write_exr(path, random_map(rng, 64, 32), attributes={"oiio:ColorSpace": "ACEScg"})
    whole = environment.load(path, stream=False)
    streamed = environment.load(path, stream=True, band_rows=3)
    assert whole.metadata["file_colorspace"] == streamed.metadata["file_colorspace"] == "ACEScg"
    assert streamed.color_space == whole.color_space == "Linear Rec.709 (sRGB)"
    basis = LightBasis.from_grid(8, 4)
    assert np.allclose(environment.project(streamed.rotated(10), basis),
                       environment.project(whole.rotated(10), basis), rtol=1e-12)
    assert not np.allclose(whole.radiance, imageio.read_image(path)[0])   # it was converted


def test_streamed_preview_keeps_the_integral_and_directions(tmp_path, monkeypatch):
    monkeypatch.setattr(environment, "PREVIEW_SIZE", (32, 16))
    path, img = written_map(tmp_path, "exr")
    env = environment.load(path, stream=True, band_rows=7)
    assert env.radiance.shape == (16, 32, 3)
    assert np.allclose(env.integral(), integral(img), rtol=1e-6)      # a float32 picture
    assert np.allclose(env.radiance, environment.resample_latlong(img, 32, 16), rtol=1e-6)
    assert np.allclose(env.exposed(1).radiance, 2 * env.radiance)
    assert env.rotated(90).rotated_image().shape == (16, 32, 3)


def test_streaming_is_the_default_over_the_size_limit(tmp_path, monkeypatch):
    path, img = written_map(tmp_path, "hdr")
    assert environment.load(path).pixels is not None
    monkeypatch.setattr(environment, "STREAM_PIXELS", 96 * 48 - 1)
    env = environment.load(path)
    assert env.stream is not None and env.pixels is None
    basis = LightBasis.from_grid(12, 6)
    assert np.allclose(environment.project(env, basis), direct_projection(img, basis, 0.0),
                       rtol=1e-12)
    # a resampled size is made while streaming, exactly
    small = environment.load(path, resolution=(32, 16))
    assert np.allclose(small.radiance, environment.resample_latlong(img, 32, 16), rtol=1e-6)


def test_tiled_exr_streams_by_tile_rows(tmp_path):
    rng = np.random.default_rng(8)
    img = random_map(rng, 80, 40)
    path = str(tmp_path / "tiled.exr")
    spec = oiio.ImageSpec(80, 40, 3, oiio.FLOAT)
    spec.tile_width = spec.tile_height = 16
    out = oiio.ImageOutput.create(path)
    assert out.open(path, spec)
    assert out.write_image(img)
    out.close()
    basis = LightBasis.from_grid(10, 5)
    for rows in (1, 16, 20, 40):
        env = environment.load(path, stream=True, band_rows=rows)
        assert np.allclose(environment.project(env.rotated(33), basis),
                           direct_projection(img, basis, 33.0), rtol=1e-12)


def test_streamed_bad_pixels_raise_naming_the_file(tmp_path):
    img = np.ones((32, 64, 3), np.float32)
    img[3, 7, 1] = np.nan
    img[25, 9, 0] = np.inf
    path = tmp_path / "nan.exr"
    write_exr(path, img)
    env = environment.load(path, stream=True, band_rows=4)    # the header only
    with pytest.raises(EnvironmentMapError, match="2 pixel") as e:
        environment.project(env, LightBasis.from_grid(8, 4))
    assert str(path) in str(e.value) and "NaN/Inf" in str(e.value)
    assert "row 3, column 7" in str(e.value)
    img = np.ones((32, 64, 3), np.float32)
    img[10:20] = -0.5
    write_exr(path, img)
    with pytest.raises(EnvironmentMapError, match="negative radiance"):
        environment.project(environment.load(path, stream=True, band_rows=5),
                            LightBasis.from_grid(8, 4))


def test_probes_are_read_whole_under_a_size_limit(tmp_path, monkeypatch):
    path = tmp_path / "probe.exr"
    write_exr(path, probe_image(64, "angular"))
    assert environment.load(path, resolution=(64, 32)).radiance.shape == (32, 64, 3)
    monkeypatch.setattr(environment, "MAX_PROBE_SIDE", 32)
    with pytest.raises(EnvironmentMapError, match="64x64 angular probe") as e:
        environment.load(path)
    assert str(path) in str(e.value) and "lat-long" in str(e.value)


def test_dome_texture_streamed_under_a_general_rotation(tmp_path, monkeypatch):
    from lightstage.render.usdlights import DomeItem
    monkeypatch.setattr(environment, "PREVIEW_SIZE", (48, 24))
    path, img = written_map(tmp_path, "exr")
    env = environment.load(path, stream=True)
    basis = LightBasis.from_grid(12, 6)
    turn = DomeItem("/dome", env, sphere.rotation_y(30.0))
    assert np.allclose(turn.light_map(basis), direct_projection(img, basis, 30.0), rtol=1e-12)
    tilt = np.array([[1.0, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    lm = DomeItem("/dome", env, tilt).light_map(basis)      # resampled from the preview
    small = environment.from_array(environment.resample_latlong(img, 48, 24))
    assert np.allclose(lm, DomeItem("/dome", small, tilt).light_map(basis), rtol=1e-6)


def test_truncated_streamed_file_raises_naming_it(tmp_path):
    path = tmp_path / "m.exr"
    write_exr(path, np.random.default_rng(0).random((64, 128, 3)).astype(np.float32))
    cut = tmp_path / "cut.exr"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    env = environment.load(cut, stream=True, band_rows=4)
    with pytest.raises(EnvironmentMapError) as e:
        environment.project(env, LightBasis.from_grid(8, 4))
    assert str(cut) in str(e.value)
