"""The Torrance-Sparrow terms (lightstage.core.brdf_jit, and brdf's ufuncs of them) against
closed forms computed here."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.core import brdf, brdf_jit


def fresnel_sp(cos_i, n1, n2):
    """Unpolarised Fresnel reflectance from the s- and p-polarised amplitudes (Snell's law)."""
    sin_t = n1 / n2 * np.sqrt(np.maximum(0.0, 1.0 - cos_i ** 2))
    tir = sin_t >= 1.0
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin_t ** 2))
    rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)
    rp = (n2 * cos_i - n1 * cos_t) / (n2 * cos_i + n1 * cos_t)
    return np.where(tir, 1.0, 0.5 * (rs ** 2 + rp ** 2))


@pytest.mark.parametrize("n1, n2", [(1.0, 1.4), (1.0, 1.33), (1.0, 1.5), (1.5, 1.0)])
def test_fresnel_is_the_s_and_p_average(n1, n2):
    c = np.linspace(0.01, 1.0, 200)
    np.testing.assert_allclose(brdf.fresnel(c, n2 / n1), fresnel_sp(c, n1, n2), rtol=1e-12,
                               atol=1e-15)


def test_fresnel_at_normal_incidence_and_total_internal_reflection():
    for eta in (1.33, 1.4, 2.0):
        assert brdf_jit.fresnel(1.0, eta) == pytest.approx(((eta - 1) / (eta + 1)) ** 2)
    assert brdf_jit.fresnel(0.5, 1.0) == pytest.approx(0.0, abs=1e-15)       # no interface
    # glass to air beyond the critical angle (cos < sqrt(1 - 1/1.5^2) = 0.745)
    assert brdf_jit.fresnel(0.5, 1 / 1.5) == 1.0
    assert brdf.fresnel(np.array([0.2, 0.7]), 1 / 1.5).tolist() == [1.0, 1.0]


@pytest.mark.parametrize("m", [0.08, 0.3, 0.6])
def test_beckmann_is_normalised_over_the_hemisphere(m):
    # int D(h) (n.h) dw_h = 2 pi int_0^{pi/2} D(cos theta) cos theta sin theta dtheta = 1
    theta = np.linspace(0.0, np.pi / 2, 200001)
    f = brdf.beckmann(np.cos(theta), m) * np.cos(theta) * np.sin(theta)
    assert 2 * np.pi * np.trapezoid(f, theta) == pytest.approx(1.0, rel=1e-6)
    assert brdf.beckmann(np.array([-0.5, 0.0]), m).tolist() == [0.0, 0.0]     # below the surface
    # the closed form at one angle: exp(-tan^2 / m^2) / (pi m^2 cos^4)
    c = np.cos(0.3)
    expected = np.exp(-np.tan(0.3) ** 2 / m ** 2) / (np.pi * m ** 2 * c ** 4)
    assert brdf_jit.beckmann(c, m) == pytest.approx(expected, rel=1e-12)


def test_vgroove_g_is_the_smaller_of_shadowing_and_masking():
    assert brdf_jit.vgroove_g(1.0, 1.0, 1.0, 1.0) == 1.0                # head-on: no loss
    nh, nv, nl, vh = 0.9, 0.2, 0.7, 0.6                                 # grazing view: masking
    assert brdf_jit.vgroove_g(nh, nv, nl, vh) == pytest.approx(2 * nh * nv / vh)
    nh, nv, nl, vh = 0.9, 0.7, 0.1, 0.6                                 # grazing light: shadowing
    assert brdf_jit.vgroove_g(nh, nv, nl, vh) == pytest.approx(2 * nh * nl / vh)
    assert brdf_jit.vgroove_g(0.9, -0.1, 0.5, 0.6) == 0.0               # clipped at 0


def test_the_ufuncs_broadcast_and_equal_the_scalar_terms(rng=np.random.default_rng(0)):
    c = rng.uniform(0.0, 1.0, (4, 1)).astype(np.float32)
    eta = np.array([1.3, 1.4, 1.5])
    F = brdf.fresnel(c, eta)
    assert F.shape == (4, 3) and F.dtype == np.float64
    assert F[2, 1] == brdf_jit.fresnel(float(c[2, 0]), 1.4)
    nh, nv, nl, vh = rng.uniform(0.05, 1.0, (4, 20))
    G = brdf.vgroove_g(nh, nv, nl, vh)
    assert G.tolist() == [brdf_jit.vgroove_g(*a) for a in zip(nh, nv, nl, vh)]
