"""Skin reflectance analysis (paper sections 4.1-4.4) against the simulator's ground truth and
analytic cases.

The simulated captures are rendered in memory (no files): the default head seen by the
``left`` camera, every head pixel of a 120 x 80 image (every second one), its reflectance
functions summed from ``render.shade`` over the lights. The issue's targets (its "done when")
are asserted on the clean 64 x 32 capture and the figures printed (``pytest -s`` shows them).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from lightstage.core import skin, sphere
from lightstage.analysis import (
    METHOD_COLOUR, METHOD_GREY, AnalysisOptions, analyze_functions, analyze_tile, lobe, ramp,
    separation, specular,
)
from lightstage.core.basis import LightBasis
from lightstage.simulate import artifacts as art
from lightstage.simulate import render, truth
from lightstage.simulate.scene import HEAD, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera

SIZE = (120, 80)
STRIDE = 2
LUM = np.array([0.2126, 0.7152, 0.0722])


# --- simulated captures -----------------------------------------------------------------------

class Capture:
    """Reflectance functions of the head pixels of one camera, with the scene's truth."""

    def __init__(self, desc: SceneDescription, basis: LightBasis, size=SIZE, stride=STRIDE,
                 energy: bool = True):
        self.scene = Scene(desc)
        self.basis = basis
        self.camera = make_camera(CameraPlacement("left", -30.0),
                                  SimulationOptions(out=None, size=size))
        sample = render.sample_camera(self.scene, self.camera)
        self.sample = sample.subset(np.flatnonzero(sample.part == HEAD)[::stride])
        P, n = len(self.sample), len(basis)
        self.R = np.zeros((P, n, 3), np.float32)
        for b in range(0, n, 128):
            d, s = render.shade(self.scene, self.sample, basis.directions[b:b + 128])
            self.R[:, b:b + 128] = d + s
        self.energy = truth.specular_energy(self.scene, self.sample) if energy else None
        # the truth's lit lights: the simulator's value is > 0 exactly where a light reaches
        self.true_lit = (self.R @ LUM.astype(np.float32)) > 0

    @property
    def views(self):
        return self.sample.views

    def lit_enough(self, fraction=0.05) -> np.ndarray:
        """Pixels lit by at least ``fraction`` of the lights (the issue lets the others out
        of the averages, not out of the maps)."""
        return self.true_lit.mean(axis=1) >= fraction


def degrade(cap: Capture, seed: int = 0, gain: float = 3.0):
    """What a real rig adds, emulated in memory: sensor noise (shot and read noise of the
    simulator's camera at the given gain), a 0.3% per-light calibration residual, and about 2%
    of the lights unusable (the lens-flare lights, the phi bar's thin curve of lights, two
    dead lights), their values corrupted as the rig corrupts them and marked invalid."""
    rng = np.random.default_rng(seed)
    arts = art.camera_artifacts(cap.basis, cap.camera, rng, gain)
    n = len(cap.basis)
    valid = np.ones(n, dtype=bool)
    valid[arts.flare_lights] = False
    valid[arts.bar_lights] = False
    valid[arts.dead_lights] = False
    R = cap.R.copy()
    R[:, arts.bar_lights] *= art.BAR_TRANSMISSION
    R[:, arts.flare_lights] += 0.05
    R[:, arts.dead_lights] = 0.0
    R *= (1.0 + 0.003 * rng.standard_normal((1, n, 3))).astype(np.float32)
    linear = gain * R
    linear += np.sqrt(np.maximum(linear, 0.0) / 20000.0 + 1e-8) * rng.standard_normal(R.shape)
    return (linear / gain).astype(np.float32), valid, arts


def cone_basis(camera, count: int, half_angle: float = 50.0) -> LightBasis:
    """A one-sided photometric-stereo set: ``count`` lights in a cone toward the camera."""
    d = sphere.fibonacci_directions(count, 0.0, np.radians(half_angle))    # a cap about +Y
    axis = sphere.normalize(camera.centre)
    y = np.array([0.0, 1.0, 0.0])
    v, c = np.cross(y, axis), float(y @ axis)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    world_from_cap = np.eye(3) + vx + vx @ vx / (1.0 + c)
    return LightBasis.scattered(d @ world_from_cap.T)


def angles_deg(a, b) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def photometric_stereo(R, basis, valid=None) -> np.ndarray:
    """Plain least-squares photometric stereo over all (valid) lights: ``n ~ pinv(L) lum(R)``."""
    valid = np.ones(len(basis), bool) if valid is None else valid
    b = (R[:, valid] @ LUM.astype(np.float32)) @ np.linalg.pinv(basis.directions[valid]).T
    return sphere.normalize(b)


def figures(name, cap: Capture, res, keep, valid=None):
    """The issue's figures of a result over the pixels ``keep``; printed, returned."""
    mat = cap.sample.material
    err = angles_deg(res.normal, cap.sample.normals)[keep]
    ps = angles_deg(photometric_stereo(cap.R, cap.basis, valid), cap.sample.normals)[keep]
    lum_true = mat.albedo @ LUM
    f = {
        "normal_mean": float(np.mean(err)), "normal_median": float(np.median(err)),
        "normal_p95": float(np.percentile(err, 95)),
        "ps_mean": float(np.nanmean(ps)),
        "albedo_lum": float(np.median(np.abs(res.albedo @ LUM - lum_true)[keep] / lum_true[keep])),
        "alpha0": float(np.median(np.abs(res.alpha0 - mat.alpha0)[keep])),
        "alpha1": float(np.median(np.abs(res.alpha1 - mat.alpha1)[keep])),
        "alpha0_if_zero": float(np.median(np.abs(mat.alpha0)[keep])),
        "roughness": float(np.median(np.abs(res.roughness - mat.roughness)[keep] / mat.roughness[keep])),
        "specular_normal": float(np.median(angles_deg(res.specular_normal, cap.sample.normals)[keep])),
    }
    if cap.energy is not None:
        f["energy_pearson"] = float(np.corrcoef(res.specular_energy[keep], cap.energy[keep])[0, 1])
        f["energy_ratio"] = float(np.median(res.specular_energy[keep] / np.maximum(cap.energy[keep], 1e-9)))
    print(f"\n[{name}] {keep.sum()} of {len(keep)} pixels, {len(cap.basis)} lights: "
          + ", ".join(f"{k} {v:.4g}" for k, v in f.items()))
    return f


@pytest.fixture(scope="module")
def grid_capture():
    return Capture(SceneDescription(), LightBasis.from_grid(64, 32))


@pytest.fixture(scope="module")
def grid_result(grid_capture):
    return analyze_functions(grid_capture.R, grid_capture.basis, grid_capture.views)


# --- the targets on the clean 64 x 32 capture -----------------------------------------

def test_clean_grid_meets_the_targets(grid_capture, grid_result):
    keep = grid_capture.lit_enough()
    f = figures("clean 64x32", grid_capture, grid_result, keep)
    assert f["normal_mean"] <= 3.0
    assert f["albedo_lum"] <= 0.05
    assert f["energy_pearson"] >= 0.9
    assert f["alpha0"] <= 0.02
    assert f["alpha1"] <= 0.05
    # the method must beat plain least-squares photometric stereo over all lights
    assert f["normal_mean"] < 0.5 * f["ps_mean"]
    # approximate roughness for previews: within 10% at the median
    assert f["roughness"] <= 0.1
    # every pixel gets a unit normal and a confidence in [0, 1]
    assert np.allclose(np.linalg.norm(grid_result.normal, axis=1), 1.0)
    assert np.all((grid_result.confidence >= 0) & (grid_result.confidence <= 1))
    assert np.mean(grid_result.method == METHOD_COLOUR) > 0.95


def test_diffuse_plus_specular_is_the_function(grid_capture, grid_result):
    R = grid_capture.R
    S = grid_result.specular_rgb()
    D = grid_result.diffuse(R)
    assert S.shape == R.shape and D.shape == R.shape
    assert np.all(grid_result.specular >= 0)
    assert np.array_equal(D + S.astype(np.float64), R.astype(np.float64))
    # the specular part is the light's colour (white), the diffuse part is not negative
    assert np.allclose(S[..., 0], S[..., 2]) and np.allclose(S[..., 0], S[..., 1])
    assert D.min() >= -1e-7
    # specular energy is the specular part under a uniform environment of radiance 1
    energy = (S @ LUM.astype(np.float32)).astype(np.float64) @ grid_capture.basis.solid_angles
    assert np.allclose(grid_result.specular_energy, energy, rtol=1e-5, atol=1e-9)


def test_shadow_map_flags_cast_shadows(grid_capture, grid_result):
    """Pixels under the chin and the nose: compare the shadow map with the traced visibility."""
    cap = grid_capture
    L = cap.basis.directions
    cos_i = cap.sample.normals @ L.T
    facing = cos_i > 0.4
    vis = render.visibility(cap.scene, cap.sample, L, facing) > 0
    blocked = facing & ~vis
    # the pixels with the most cast-shadowed lights that still see a good part of the sky
    lit_count = np.count_nonzero(facing & vis, axis=1)
    score = np.where(lit_count > 100, np.count_nonzero(blocked, axis=1), 0)
    worst = np.argsort(-score)[:20]
    assert score[worst[-1]] > 100                        # real cast shadows were found
    lit = grid_result.shadow[worst]
    shadowed_ok = np.mean(~lit[blocked[worst]])
    lit_ok = np.mean(lit[(facing & vis)[worst]])
    pts = cap.sample.points[worst]
    print(f"\n[shadow map] {len(worst)} pixels around y = {pts[:, 1].mean():.3f} m, "
          f"{blocked[worst].sum()} cast-shadowed lights: {100 * shadowed_ok:.1f}% flagged shadow; "
          f"{(facing & vis)[worst].sum()} lit: {100 * lit_ok:.1f}% flagged lit")
    assert shadowed_ok >= 0.98
    assert lit_ok >= 0.95


# --- artifacts, other light sets, a grey subject ----------------------------------------------

def test_artifacts_noise_and_invalid_lights(grid_capture):
    R, valid, arts = degrade(grid_capture)
    assert 0.01 <= np.mean(~valid) <= 0.04 and len(arts.bar_lights) > 5
    res = analyze_functions(R, grid_capture.basis, grid_capture.views, valid)
    keep = grid_capture.lit_enough()
    f = figures("artifacts 64x32", grid_capture, res, keep, valid)
    assert f["normal_mean"] <= 5.0
    assert f["normal_mean"] < 0.5 * f["ps_mean"]
    assert f["albedo_lum"] <= 0.05
    assert f["energy_pearson"] >= 0.8
    assert not np.any(res.shadow[:, ~valid]) and not np.any(res.specular[:, ~valid])


def test_invalid_lights_are_ignored_entirely(grid_capture):
    """Garbage at invalid lights changes nothing: the answer equals that of the basis
    without those lights."""
    cap = grid_capture
    rng = np.random.default_rng(3)
    valid = rng.random(len(cap.basis)) > 0.05
    sel = np.arange(0, len(cap.R), 7)
    R = cap.R[sel].copy()
    R[:, ~valid] = rng.random((len(sel), np.count_nonzero(~valid), 3)) * 10
    opts = AnalysisOptions(fill_invalid_energy=False)
    a = analyze_functions(R, cap.basis, cap.views[sel], valid, options=opts)
    sub = LightBasis(cap.basis.directions[valid], cap.basis.solid_angles[valid])
    b = analyze_functions(R[:, valid], sub, cap.views[sel], options=opts)
    for key in ("normal", "albedo", "alpha0", "alpha1", "specular_energy", "roughness"):
        assert np.allclose(getattr(a, key), getattr(b, key), rtol=1e-6, atol=1e-9), key
    assert np.array_equal(a.shadow[:, valid], b.shadow)


def test_scattered_dome(grid_capture):
    cap = Capture(SceneDescription(), LightBasis.scattered(
        sphere.fibonacci_directions(300, 0.0, np.radians(150))))
    res = analyze_functions(cap.R, cap.basis, cap.views)
    f = figures("scattered 300", cap, res, cap.lit_enough())
    assert f["normal_mean"] <= 3.0
    assert f["albedo_lum"] <= 0.05
    assert f["energy_pearson"] >= 0.9
    assert f["normal_mean"] < 0.5 * f["ps_mean"]


@pytest.mark.parametrize("count", [12, 20])
def test_sparse_one_sided_set(grid_capture, count):
    basis = cone_basis(grid_capture.camera, count)
    cap = Capture(SceneDescription(), basis, energy=False)
    res = analyze_functions(cap.R, cap.basis, cap.views)
    keep = np.count_nonzero(cap.true_lit, axis=1) >= 6
    f = figures(f"one-sided {count}", cap, res, keep)
    assert keep.mean() > 0.8
    assert f["normal_mean"] <= 3.0
    assert f["normal_mean"] < f["ps_mean"]


@pytest.fixture(scope="module")
def grey_capture():
    return Capture(SceneDescription(skin_albedo=(0.4, 0.4, 0.4),
                                    skin_overrides={"alpha0": 0.0, "alpha1": 0.0}),
                   LightBasis.from_grid(64, 32))


def test_grey_subject_falls_back_and_keeps_good_normals(grey_capture, caplog):
    cap = grey_capture
    with caplog.at_level(logging.INFO, logger="lightstage"):
        res = analyze_functions(cap.R, cap.basis, cap.views)
    grey = res.method == METHOD_GREY
    # cheeks and lips keep some colour in the simulator's skin: those may stay in colour mode
    assert grey.mean() > 0.7
    messages = [r.getMessage() for r in caplog.records if "grey fallback" in r.getMessage()]
    assert len(messages) == 1 and f"{grey.sum()} of {len(grey)}" in messages[0]
    keep = cap.lit_enough() & grey
    f = figures("grey subject (fallback pixels)", cap, res, keep)
    assert f["normal_mean"] <= 3.0
    assert f["albedo_lum"] <= 0.05
    assert f["normal_mean"] < 0.5 * f["ps_mean"]
    assert np.all(res.alpha0[grey] == 0) and np.all(res.alpha1[grey] == 0)
    D = res.diffuse(cap.R)
    assert np.array_equal(D + res.specular_rgb().astype(np.float64), cap.R.astype(np.float64))


@pytest.mark.parametrize("which", ["grid", "grey"])
def test_numpy_and_numba_backends_agree(which, request):
    cap = request.getfixturevalue(f"{which}_capture")
    sel = np.arange(0, len(cap.R), 11)
    a = analyze_functions(cap.R[sel], cap.basis, cap.views[sel],
                          options=AnalysisOptions(backend="numpy"))
    b = analyze_functions(cap.R[sel], cap.basis, cap.views[sel],
                          options=AnalysisOptions(backend="numba"))
    assert np.percentile(angles_deg(a.normal, b.normal), 95) < 0.01
    assert np.percentile(np.abs(a.albedo - b.albedo) / b.albedo, 95) < 5e-3
    # the direct searches may tip differently where candidates score within rounding
    assert np.median(np.abs(a.alpha1 - b.alpha1)) < 1e-4
    assert np.mean(np.abs(a.alpha1 - b.alpha1) < 1e-3) > 0.8
    assert np.percentile(np.abs(a.specular_energy - b.specular_energy)
                         / np.maximum(b.specular_energy, 1e-3), 90) < 1e-2
    assert np.mean(a.shadow == b.shadow) > 0.999


# --- the pieces on analytic cases -------------------------------------------------------------

def test_separation_recovers_diffuse_and_specular_parts():
    rng = np.random.default_rng(0)
    s = skin.WHITE
    d = sphere.normalize(np.array([[0.8, 0.5, 0.3], [0.3, 0.6, 0.7]]))
    a_d = rng.uniform(0.01, 0.3, (2, 50))
    a_s = np.where(rng.random((2, 50)) < 0.5, rng.uniform(0, 0.5, (2, 50)), 0.0)
    R = (a_d[..., None] * d[:, None, :] + a_s[..., None] * s).astype(np.float32)
    D, S = separation.separate(R, d, s)
    assert np.allclose(S, a_s, atol=1e-5)
    assert np.allclose(D, a_d[..., None] * d[:, None, :], atol=1e-5)
    # the uniform chromaticity from the median ratios of mid-bright values
    d0 = separation.initial_chromaticity(R, R @ LUM.astype(np.float32), np.ones((2, 50), bool),
                                         0.0, 10.0)
    assert np.all(angles_deg(d0, d) < 3.0)


def test_lambertian_lobe_direct_search_finds_the_normal():
    rng = np.random.default_rng(1)
    basis = LightBasis.from_grid(32, 16)
    n_true = sphere.normalize(rng.normal(size=(40, 3)))
    n_true[:, 2] = np.abs(n_true[:, 2])
    y = (0.3 * np.maximum(n_true @ basis.directions.T, 0)).astype(np.float32)
    w = ((y > 0.02) * basis.solid_angles).astype(np.float32)
    views = np.tile([0.0, 0.0, 1.0], (40, 1))
    normal, _ = lobe.direct_search(y, w, basis.directions, views)
    assert np.max(angles_deg(normal, n_true)) < 1.0                     # direct search alone
    normal, k = lobe.polish(y, w, basis.directions, normal)
    assert np.max(angles_deg(normal, n_true)) < 1e-3
    assert np.allclose(k, 0.3, rtol=1e-4)


def test_ramp_fit_recovers_alpha_on_exact_chromaticities():
    rng = np.random.default_rng(2)
    P = 30
    s = skin.WHITE
    d0 = sphere.normalize(np.array([0.56, 0.37, 0.29]) * rng.uniform(0.9, 1.1, (P, 3)))
    a0 = rng.uniform(-0.06, 0.06, P)
    a1 = rng.uniform(-0.6, -0.1, P)
    c = np.tile(np.linspace(0.02, 0.9, 200), (P, 1)) * rng.uniform(0.6, 1.0, (P, 1))
    f = skin.ramp_f(a0[:, None], a1[:, None], c, 1.0)
    chroma = skin.diffuse_chromaticity(d0[:, None, :], f) * rng.uniform(0.05, 0.3, (P, 200, 1))
    omega = np.ones((P, 200))
    u = ramp.hue_axis(chroma, omega, s)
    t, cos4 = ramp.arc_coordinates(chroma, u, s)
    mom = ramp.RampMoments.of(t, c, omega * cos4)
    theta0 = np.full(P, 0.2)
    fit_a1, theta, _ = ramp.fit_slope(mom, np.zeros(P), theta0)
    fit_a0, _, _ = ramp.fit_gauge(mom, fit_a1, theta)
    fit_a1, theta, _ = ramp.fit_slope(mom, fit_a0, theta, ramp.valley(fit_a1, 0.0, fit_a0))
    assert np.median(np.abs(fit_a0 - a0)) < 2e-3
    assert np.median(np.abs(fit_a1 - a1)) < 2e-3
    assert np.all(angles_deg(ramp.base_chromaticity(theta, u, s), d0) < 0.2)


def test_roughness_from_a_beckmann_lobe():
    basis = LightBasis.from_grid(64, 32)
    P = 6
    normal = np.tile(sphere.normalize(np.array([0.1, 0.2, 1.0])), (P, 1))
    views = np.tile(sphere.normalize(np.array([-0.4, 0.0, 1.0])), (P, 1))
    m_true = np.linspace(0.15, 0.5, P)
    S = specular.lobe_prediction(basis.directions, normal, views, m_true, np.full(P, 0.7))
    m, rho_s, fitted = specular.fit_lobe(S, basis.directions, basis.solid_angles, normal, views)
    assert fitted.all()
    assert np.allclose(m, m_true, rtol=1e-3)
    assert np.allclose(rho_s, 0.7, rtol=1e-3)
    l_peak, has = specular.peak_direction(S, basis.directions, basis.solid_angles)
    n_s = specular.specular_normal(l_peak, views)
    # the peak of a sharp lobe is at the mirror direction; a rough one's moves off-specular
    assert has.all() and np.all(angles_deg(n_s, normal)[m_true <= 0.25] < 1.0)


# --- tiles and bad input ------------------------------------------------------------------------

def test_analyze_tile_fills_the_mask_only(grid_capture, grid_result):
    cap = grid_capture
    h, w = 4, 5
    idx = np.arange(h * w) * 3
    tile = cap.R[idx].reshape(h, w, len(cap.basis), 3)
    mask = np.ones((h, w), bool)
    mask[0, :2] = False
    views = cap.views[idx].reshape(h, w, 3)
    maps = analyze_tile(tile, mask, views, cap.basis, options=AnalysisOptions(batch=7))
    assert maps["normal"].shape == (h, w, 3) and maps["shadow"].shape == (h, w, len(cap.basis))
    assert np.all(maps["normal"][~mask] == 0) and np.all(maps["confidence"][~mask] == 0)
    flat = np.flatnonzero(mask.ravel())
    ref = analyze_functions(cap.R[idx[flat]], cap.basis, cap.views[idx[flat]])
    assert np.allclose(maps["normal"].reshape(-1, 3)[flat], ref.normal, atol=1e-5)
    assert np.array_equal(maps["shadow"].reshape(h * w, -1)[flat], ref.shadow)
    # one view direction for every pixel (an orthographic camera)
    v = sphere.normalize(cap.views[idx].mean(axis=0))
    one = analyze_tile(tile, mask, v, cap.basis)
    each = analyze_tile(tile, mask, np.broadcast_to(v, (h, w, 3)), cap.basis)
    assert np.array_equal(one["normal"], each["normal"])


def test_bad_input_is_refused():
    basis = LightBasis.from_grid(8, 4)
    with pytest.raises(ValueError, match="shape"):
        analyze_functions(np.zeros((3, 31, 3), np.float32), basis, [0, 0, 1])
    with pytest.raises(ValueError, match="backend"):
        analyze_functions(np.ones((3, 32, 3), np.float32), basis, [0, 0, 1],
                          options=AnalysisOptions(backend="cuda"))
    dark = analyze_functions(np.zeros((2, 32, 3), np.float32), basis, [0, 0, 1])
    assert np.all(dark.confidence == 0) and np.allclose(np.linalg.norm(dark.normal, axis=1), 1)
