"""View synthesis (eq. 9 and the chroma shift) against the simulator's own renders of the
same surface points seen from another camera."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage import skin, sphere, viewsynth
from lightstage.basis import LightBasis
from lightstage.simulate.render import SurfaceSample, sample_camera, shade, visibility
from lightstage.simulate.scene import HEAD, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera


def functions(scene, sample, basis):
    d, s = [], []
    for start in range(0, len(basis), 256):
        a, b = shade(scene, sample, basis.directions[start:start + 256])
        d.append(a)
        s.append(b)
    return np.concatenate(d, 1), np.concatenate(s, 1)


@pytest.fixture(scope="module")
def two_views():
    scene = Scene(SceneDescription())
    opts = SimulationOptions(out=None, size=(64, 48))
    left = make_camera(CameraPlacement("left", -30), opts)
    right = make_camera(CameraPlacement("right", 30), opts)
    s = sample_camera(scene, left)
    s = s.subset(np.flatnonzero((s.part == HEAD) & (s.normals[:, 2] > 0.5))[::3])
    # the same surface points as the right camera sees them
    vn = right.view_directions(s.points)
    s_right = SurfaceSample(right, s.pixel, s.part, s.points, s.normals, s.geom_normals, vn,
                            s.depth, s.material, s.uv)
    basis = LightBasis.from_grid(64, 32)
    return scene, s, s_right, basis


def test_same_view_is_identity(two_views):
    scene, s, _, basis = two_views
    D, S = functions(scene, s, basis)
    out = viewsynth.resynthesize(D, S[..., 0] * np.sqrt(3), s.normals, s.views, s.views,
                                 s.material.alpha0, s.material.alpha1, basis)
    np.testing.assert_allclose(out, D + S, rtol=1e-4, atol=1e-6)


def test_resynthesis_for_the_other_camera(two_views):
    """Fig. 12's check with true separated parts: left's functions for right's view."""
    scene, s, s_right, basis = two_views
    D, S = functions(scene, s, basis)
    D2, S2 = functions(scene, s_right, basis)
    target = D2 + S2
    lit = visibility(scene, s, basis.directions) > 0   # the true shadow map
    spec = viewsynth.resynthesize_specular(S[..., 0] * np.sqrt(3), s.normals, s.views,
                                           s_right.views, basis, lit=lit)
    diff = viewsynth.shift_diffuse(D, s.normals, s.views, s_right.views, s.material.alpha0,
                                   s.material.alpha1, basis)
    synth = diff + spec[..., None] / np.sqrt(3)
    e_synth = np.sqrt(np.mean((synth - target) ** 2))
    e_copy = np.sqrt(np.mean(((D + S) - target) ** 2))
    e_spec = np.sqrt(np.mean((spec / np.sqrt(3) - S2[..., 0]) ** 2))
    e_spec_copy = np.sqrt(np.mean((S[..., 0] - S2[..., 0]) ** 2))
    e_diff = np.sqrt(np.mean((diff - D2) ** 2))
    e_diff_copy = np.sqrt(np.mean((D - D2) ** 2))
    print(f"left->right: RMS {e_synth:.2e} resynthesised vs {e_copy:.2e} copied; "
          f"specular {e_spec:.2e} vs {e_spec_copy:.2e}; diffuse {e_diff:.2e} vs {e_diff_copy:.2e}")
    assert e_synth < 0.3 * e_copy
    assert e_spec < 0.3 * e_spec_copy
    assert e_diff < e_diff_copy


def test_interpolation_reproduces_grid_samples():
    basis = LightBasis.from_grid(16, 8)
    rng = np.random.default_rng(0)
    values = rng.uniform(size=(5, len(basis)))
    got = viewsynth.interpolate_functions(basis, values, np.broadcast_to(basis.directions, (5, len(basis), 3)))
    np.testing.assert_allclose(got, values, atol=1e-9)
