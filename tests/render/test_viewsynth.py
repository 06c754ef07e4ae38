"""View synthesis (eq. 9 and the chroma shift) against the simulator's own renders of the
same surface points seen from another camera."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.core import skin, sphere
from lightstage.render import viewsynth
from lightstage.core.basis import LightBasis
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


@pytest.mark.slow
def test_fig12_left_resynthesised_for_right(tmp_path):
    """The paper's fig. 12 check on analysed data: the left camera's reflectance functions,
    separated by the analysis, resynthesised for the right camera's view, against the right
    camera's actual functions at the same surface points."""
    from lightstage.core import mesh as meshio
    from lightstage.plan import analyze_field
    from lightstage.field.store import ReflectanceField
    from lightstage.plan import ingest
    from lightstage.core.raytrace import Tracer
    from lightstage.simulate.stage import simulate
    cap = simulate(SimulationOptions(out=tmp_path / "cap", grid=(64, 32), size=(96, 64), seed=2))
    field_path = ingest(cap, tmp_path / "field")
    analyze_field(field_path)
    field = ReflectanceField.open(field_path)
    left, right = field.camera("left"), field.camera("right")
    mesh = meshio.load(field.geometry_path)
    tracer = Tracer([mesh])
    # left subject pixels -> surface points -> right pixels (visible, inside the image)
    mask = field.mask("left")
    o, d = left.rays()
    hits = tracer.intersect(o, d)
    ys, xs = np.nonzero(mask & hits.valid)
    pts = o[ys, xs] + d[ys, xs] * hits.t[ys, xs][:, None]
    u, v, _ = right.project(pts)
    to_cam = right.centre - pts
    dist = np.linalg.norm(to_cam, axis=1)
    seen = ~tracer.occluded(pts + 1e-4 * sphere.normalize(to_cam), sphere.normalize(to_cam), dist - 2e-3)
    # the right camera's functions at the exact projection: bilinear over its 4 pixels
    u0, v0i = np.floor(u).astype(int), np.floor(v).astype(int)
    inside = (u0 >= 0) & (u0 + 1 < right.width) & (v0i >= 0) & (v0i + 1 < right.height)
    rmask = field.mask("right")
    corners_in = np.ones(len(u), bool)
    for dy in (0, 1):
        for dx in (0, 1):
            corners_in &= rmask[(v0i + dy).clip(0, right.height - 1), (u0 + dx).clip(0, right.width - 1)]
    keep = inside & seen & corners_in
    ys, xs, u, v, pts = ys[keep], xs[keep], u[keep], v[keep], pts[keep]
    assert len(ys) > 30

    full = {}
    for cam in ("left", "right"):
        c = field.camera(cam)
        arr = np.zeros((c.height, c.width, len(field.basis), 3), np.float32)
        for t in field.tiles(cam):
            arr[t.y0:t.y1, t.x0:t.x1] = field.read_tile(cam, t)
        full[cam] = arr

    def gather(cam, ry, rx, key=None):
        if key is None:
            return full[cam][ry, rx]
        return field.read_map(cam, key)[ry, rx]

    R_left = gather("left", ys, xs)
    fu, fv = u - np.floor(u), v - np.floor(v)
    u0, v0i = np.floor(u).astype(int), np.floor(v).astype(int)
    R_right = sum(((fu if dx else 1 - fu) * (fv if dy else 1 - fv))[:, None, None]
                  * gather("right", v0i + dy, u0 + dx) for dy in (0, 1) for dx in (0, 1))
    S = gather("left", ys, xs, "specular")
    D = R_left - S[..., None] * skin.WHITE.astype(np.float32)
    normal = sphere.normalize(gather("left", ys, xs, "normal"))
    a0, a1 = gather("left", ys, xs, "alpha0"), gather("left", ys, xs, "alpha1")
    lit = gather("left", ys, xs, "shadow").astype(bool)
    v0, vn = left.view_directions(pts), right.view_directions(pts)
    basis = field.basis
    synth = viewsynth.resynthesize(D, S, normal, v0, vn, a0, a1, basis, lit=lit)
    valid = field.valid("left") & field.valid("right")
    err = np.sqrt(np.mean((synth - R_right)[:, valid] ** 2))
    err_copy = np.sqrt(np.mean((R_left - R_right)[:, valid] ** 2))
    print(f"fig. 12: left->right RMS error {err:.4e} resynthesised, {err_copy:.4e} copied "
          f"({len(ys)} points)")
    assert err < err_copy
