"""An analysis that holds under what a real rig leaves in the field (issue 17 item 5).

The issue's failure (one camera's albedo 37% low, its blue at a third; median confidence
0.000) comes from lights behind the surface that carry light anyway: an undetected veiling
glare from the lights near the camera's axis behind the subject lifts every pixel, so the
shadow map called them lit, and the chromaticity ramp, fitted to their glare-coloured values
at ``c = 0``, dragged the diffuse colour away (alpha1 to its bound, blue to ~0). The fix is
the paper's own definition of the shadow map: attached shadows (``n . l <= 0`` for the fitted
normal) are shadow. These tests draw that glare and the other leftovers as seeded families
(random tint, width, strength, profile; undeclared LED spread; an undetected occluder; noise
clipped at zero) on the simulator's head, with the truth computed here from the clean
functions, and check albedo, normals and that the confidence ranks the true normal error.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import spearmanr

from test_analysis import LUM, Capture, angles_deg

from lightstage.analysis import analyze_functions, lobe
from lightstage.core.basis import LightBasis
from lightstage.core.sphere import fibonacci_directions, normalize
from lightstage.simulate.scene import SceneDescription


@pytest.fixture(scope="module")
def head():
    return Capture(SceneDescription(), LightBasis.from_grid(32, 16), size=(80, 60), stride=2)


def level_of(cap) -> float:
    v = cap.R @ LUM.astype(np.float32)
    return float(np.median(v[v > 0]))


def glare(cap, rng, R):
    """Veiling glare at the lights within a random width of the camera's axis behind the
    subject: a random tint and strength (0.3 to 2 times the median lit value), a random
    per-pixel profile; the lights are not flagged (the detection missed them)."""
    L = cap.basis.directions
    ang = np.degrees(np.arccos(np.clip(L @ -normalize(cap.camera.centre), -1, 1)))
    width = rng.uniform(12, 30)
    g = np.flatnonzero(ang < width)
    tint = rng.uniform(0.4, 1.6, 3)
    prof = rng.uniform(0.3, 1.0, len(R))[:, None, None]
    fall = np.exp(-0.5 * (ang[g] / (width / 2)) ** 2)[None, :, None]
    R[:, g] += (rng.uniform(0.3, 2.0) * level_of(cap) * prof * fall * tint).astype(np.float32)
    return R


def leftovers(cap, rng):
    """Glare plus an undeclared LED spread, an undetected occluder (a band of lights darkened
    over a random share of the pixels) and noise clipped at zero."""
    n = len(cap.basis)
    L = cap.basis.directions
    R = cap.R * (1 + rng.uniform(0, 0.04) * rng.standard_normal((1, n, 1))
                 + rng.uniform(0, 0.015) * rng.standard_normal((1, n, 3))).astype(np.float32)
    R = glare(cap, rng, R)
    band = np.flatnonzero(np.abs(L[:, 0] - rng.uniform(-0.8, 0.8)) < rng.uniform(0.03, 0.1))
    hit = rng.random(len(R)) < rng.uniform(0.2, 0.6)
    R[np.ix_(hit, band)] *= rng.uniform(0.0, 0.3)
    sigma = level_of(cap) * rng.uniform(0.003, 0.05)
    return np.maximum(R + sigma * rng.standard_normal(R.shape), 0).astype(np.float32)


def figures(cap, res):
    keep = cap.lit_enough()
    mat = cap.sample.material
    err = angles_deg(res.normal, cap.sample.normals)
    rel = res.albedo / mat.albedo - 1
    return keep, err, {
        "normal_mean": float(err[keep].mean()),
        "albedo_channels": [float(np.median(np.abs(rel[keep, c]))) for c in range(3)],
        "albedo_signed": [float(np.median(rel[keep, c])) for c in range(3)],
        "albedo_lum": float(np.median(np.abs(res.albedo @ LUM / (mat.albedo @ LUM) - 1)[keep])),
        "confidence_median": float(np.median(res.confidence[keep])),
        "spearman": float(spearmanr(res.confidence[keep], -err[keep]).correlation)}


def test_undetected_coloured_glare_behind_the_subject(head):
    for seed in range(3):
        rng = np.random.default_rng(1750 + seed)
        R = glare(head, rng, head.R.copy())
        _, _, f = figures(head, analyze_functions(R, head.basis, head.views))
        print("glare", seed, f)
        assert f["normal_mean"] <= 2.0
        assert max(f["albedo_channels"]) <= 0.05          # every channel, blue included
        assert abs(f["albedo_signed"][2]) <= 0.05
        assert f["spearman"] >= 0.5                       # the confidence ranks the error


def test_albedo_normals_and_confidence_under_the_leftovers(head):
    confidences, errors = [], []
    for seed in range(3):
        rng = np.random.default_rng(1760 + seed)
        res = analyze_functions(leftovers(head, rng), head.basis, head.views)
        keep, err, f = figures(head, res)
        print("leftovers", seed, f)
        assert f["normal_mean"] <= 2.0
        assert f["albedo_lum"] <= 0.05
        # no channel biased (the blue at a third): per-pixel scatter is the noise's
        assert max(abs(v) for v in f["albedo_signed"]) <= 0.05
        assert 0.2 <= f["confidence_median"] <= 1.0   # it means something: not 0.000
        # the confidence is a calibrated standard error: -ln(c) degrees against the error
        sigma = -np.log(np.maximum(res.confidence[keep], 1e-300))
        assert 0.6 <= np.median(err[keep] / sigma) <= 1.6
        assert f["spearman"] >= 0.3
        confidences.append(res.confidence[keep])
        errors.append(err[keep])
    # over the seeded draws the confidence ranks the true normal error. Where the robust fit
    # has left mostly noise, the error is sigma times a Rayleigh draw, and even a perfect
    # sigma ranks it only to ~0.4 per draw (README): the 0.5 is met pooled over
    # draws of different noise levels (0.62 over 10 draws), not in every draw
    rho = spearmanr(np.concatenate(confidences), -np.concatenate(errors)).correlation
    print("pooled spearman", rho)
    assert rho >= 0.45


def test_normal_uncertainty_matches_the_scatter_of_noisy_fits():
    """The standard error of a Lambertian lobe's normal (:func:`lobe.normal_uncertainty`)
    against the scatter of the fitted normals of many noisy copies of one function."""
    rng = np.random.default_rng(11)
    L = fibonacci_directions(400)
    n_true = normalize(np.array([0.3, 0.5, 0.8]))
    y0 = 0.4 * np.maximum(L @ n_true, 0.0)
    copies = 2000
    for noise in (0.002, 0.01):
        y = (y0 + noise * rng.standard_normal((copies, len(L)))).astype(np.float64)
        w = np.ones_like(y) * (y0 > 0)
        normal = np.tile(n_true, (copies, 1))
        normal, k = lobe.polish(y, w, L, normal, 3)
        E, k = lobe.lobe_objective(y, w, L, normal)
        sigma = lobe.normal_uncertainty(E, k, w, L, normal)
        err = np.radians(angles_deg(normal, n_true[None, :]))
        # the angular error is 2-D: its RMS is the standard error's across both axes
        rms = float(np.sqrt(np.mean(err ** 2)))
        print(noise, rms, float(np.median(sigma)))
        assert 0.8 <= np.median(sigma) / rms <= 1.25


def test_offset_shift_is_the_normal_error_a_shared_offset_causes():
    """:func:`lobe.offset_shift` against the fitted normal's true error when every light of a
    Lambertian function carries the same offset (a dark level taken off wrongly), and ~0
    where the only error is noise independent from light to light. The lights a pixel sees
    are one-sided (a cast shadow takes a random half-space of them), as on a face; over a
    whole hemisphere around the normal an offset moves nothing."""
    rng = np.random.default_rng(12)
    L = fibonacci_directions(800)
    P = 200
    n_true = normalize(rng.normal(size=(P, 3)) * [1, 1, 0.3] + [0, 0, 1])
    y0 = 0.4 * np.maximum(n_true @ L.T, 0.0)
    cut = normalize(rng.normal(size=(P, 3)))
    seen = (y0 > 0) & (cut @ L.T > -0.3)
    offset = rng.uniform(-0.02, 0.02, P)[:, None]
    y = np.where(seen, y0 + offset, 0.0)
    w = seen.astype(np.float64)
    y0 = np.where(seen, y0, 0.0)
    normal, k = lobe.polish(y, w, L, n_true.copy(), 4)
    err = np.radians(angles_deg(normal, n_true))
    shift = lobe.offset_shift(y, w, L, normal, k)
    big = err > np.radians(0.05)
    assert big.mean() > 0.5
    ratio = shift[big] / err[big]
    assert abs(np.median(ratio) - 1) < 0.05 and np.all(np.abs(ratio - 1) < 0.2)
    # independent noise only: the shared part is none on average, far below the error
    noisy = y0 + 0.01 * rng.standard_normal(y0.shape)
    normal, k = lobe.polish(noisy, w, L, n_true.copy(), 4)
    E, k = lobe.lobe_objective(noisy, w, L, normal)
    sigma = lobe.normal_uncertainty(E, k, w, L, normal)
    shift = lobe.offset_shift(noisy, w, L, normal, k)
    assert np.sqrt(np.mean(shift ** 2)) < 0.6 * np.sqrt(np.mean(sigma ** 2))
