"""The renderer's resynthesis operator (lightstage.render.shading) against the array-level
view synthesis (lightstage.render.viewsynth) and eq. 4."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.core import skin
from lightstage.render import viewsynth
from lightstage.core.basis import LightBasis
from lightstage.relight.weighted_sum import eq4_weights, relight_functions
from lightstage.render.shading import relight_resynthesized
from lightstage.simulate.render import sample_camera, shade, visibility
from lightstage.simulate.scene import HEAD, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera


@pytest.fixture(scope="module")
def texels():
    scene = Scene(SceneDescription())
    opts = SimulationOptions(out=None, size=(48, 32))
    left = make_camera(CameraPlacement("left", -30), opts)
    right = make_camera(CameraPlacement("right", 30), opts)
    s = sample_camera(scene, left)
    s = s.subset(np.flatnonzero((s.part == HEAD) & (s.normals[:, 2] > 0.4)))
    basis = LightBasis.from_grid(64, 32)
    d, sp = [], []
    for a in range(0, len(basis), 512):
        x, y = shade(scene, s, basis.directions[a:a + 512])
        d.append(x)
        sp.append(y)
    D, S = np.concatenate(d, 1), np.concatenate(sp, 1)[..., 0] * np.sqrt(3)
    lit = visibility(scene, s, basis.directions) > 0
    vn = right.view_directions(s.points)
    rng = np.random.default_rng(0)
    lm = 0.5 + 0.5 * np.abs(basis.directions @ [0.3, 0.8, 0.5])[:, None] * [1.0, 0.9, 0.8]
    lm = np.stack([lm, rng.uniform(0.2, 1.0, (len(basis), 3))])
    return s, D, S, lit, vn, basis, lm


def test_source_view_is_exact(texels):
    """At the samples' own view, with every positive specular sample in the lobes (floor 0),
    the resynthesis is eq. 4 of the functions. (The renderer relights a layer's texels seen
    from its own camera straight from the coefficients, renderer.SAME_VIEW_COS.)"""
    s, D, S, lit, vn, basis, lm = texels
    got = relight_resynthesized(D, S, lit, s.normals, s.views, s.views, s.material.alpha0,
                                s.material.alpha1, basis, lm, 1.4, floor=0.0)
    want = relight_functions(D + S[..., None] * skin.WHITE, eq4_weights(basis, lm))
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-7)


def test_new_view_matches_viewsynth(texels):
    s, D, S, lit, vn, basis, lm = texels
    got = relight_resynthesized(D, np.zeros_like(S), lit, s.normals, s.views, vn,
                                s.material.alpha0, s.material.alpha1, basis, lm, 1.4)
    Dn = viewsynth.shift_diffuse(D, s.normals, s.views, vn, s.material.alpha0, s.material.alpha1, basis)
    exact = relight_functions(Dn, eq4_weights(basis, lm))
    base = relight_functions(D, eq4_weights(basis, lm))
    err = np.abs(got - exact).sum() / np.abs(exact).sum()
    shift = np.abs(exact - base).sum() / np.abs(exact).sum()
    print(f"diffuse chroma shift left->right: {shift:.4f} of the relit diffuse, first order "
          f"off by {err:.5f} (L1), max {np.abs(got - exact).max() / exact.max():.4f} of the peak")
    assert err < 0.05 * shift and np.abs(got - exact).max() < 0.01 * exact.max()
    # specular: the change of variables agrees with eq. 9 gathered on the new lights
    spec = relight_resynthesized(np.zeros_like(D), S, lit, s.normals, s.views, vn,
                                 s.material.alpha0, s.material.alpha1, basis, lm[:1], 1.4)[0]
    Sn = viewsynth.resynthesize_specular(S, s.normals, s.views, vn, basis, lit=lit)
    gathered = relight_functions(Sn[..., None] * skin.WHITE, eq4_weights(basis, lm[:1]))[0]
    rel = np.abs(spec - gathered).sum() / np.abs(gathered).sum()
    print(f"specular relit: change of variables vs gather, relative L1 {rel:.4f}")
    assert rel < 0.05


def test_operators_are_the_relighting_for_any_lighting(texels, monkeypatch):
    """The operators built once for a view relight every light map as the chunked path does,
    and a sum of light maps as the sum of their relightings (eq. 4 is linear)."""
    from lightstage.render import shading
    s, D, S, lit, vn, basis, lm = texels
    a0, a1 = s.material.alpha0, s.material.alpha1
    G = shading.build_slope(D, s.normals, s.views, a0, a1, basis)
    Bs = shading.build_specular(S, lit, s.normals, s.views, vn, basis, 1.4)
    assert G.shape == (3, len(S), len(basis)) and Bs.shape == (len(S), len(basis))
    shift = shading.shift_factor(s.normals, s.views, vn, a0, a1)[None, :, None]

    def relit(maps):
        return shift * shading.relight_slope(G, maps) + shading.relight_specular(Bs, maps)

    whole = relit(lm)
    monkeypatch.setattr(shading, "CHUNK_BYTES", 16 * len(basis) * 7)    # 7 texels a chunk
    chunked = shading.relight_resynthesized(D, S, lit, s.normals, s.views, vn, a0, a1, basis,
                                            lm, 1.4, with_base=False)
    np.testing.assert_allclose(chunked, whole, rtol=1e-5, atol=1e-6 * np.abs(whole).max())
    summed = relit(lm[0] + 2 * lm[1])[0]
    np.testing.assert_allclose(summed, whole[0] + 2 * whole[1], rtol=1e-5,
                               atol=1e-7 * np.abs(summed).max())
    assert np.abs(whole[0] - whole[1]).max() > 1e-2 * np.abs(whole).max()


def test_octahedral_light_lookup():
    """The kernel's direction -> light table: every cell centre maps back to its own cell, and
    a looked-up light is the nearest one or a neighbour within a table cell of it."""
    from lightstage.core import sphere
    from lightstage.render import shading
    ident = np.arange(64 * 64, dtype=np.int32).reshape(64, 64)
    centres = shading.octahedral_directions(64).reshape(-1, 3)
    assert [shading._lookup(ident, *d) for d in centres] == list(range(64 * 64))
    basis = LightBasis.from_grid(64, 32)
    lut = shading.light_lookup(basis)
    d = sphere.normalize(np.random.default_rng(3).normal(size=(5000, 3)))
    got = np.array([shading._lookup(lut, *x) for x in d])
    nearest = basis.nearest(d)
    def angle(i):
        return np.degrees(np.arccos(np.clip(np.sum(basis.directions[i] * d, -1), -1, 1)))

    extra = angle(got) - angle(nearest)
    print(f"octahedral lookup: {np.mean(got == nearest):.4f} the nearest light, at most "
          f"{extra.max():.3f} degrees farther")
    assert np.mean(got == nearest) > 0.95 and extra.max() < 0.5
