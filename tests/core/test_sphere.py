"""Directions, grids, solid angles and lat-long conventions (capture spec, "Frames and units")."""

import numpy as np
import pytest

from lightstage.core import sphere
from lightstage.core.basis import LightBasis


def test_direction_convention():
    # theta from +Z toward +X, phi from +Y
    np.testing.assert_allclose(sphere.direction(0.0, np.pi / 2), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(sphere.direction(np.pi / 2, np.pi / 2), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(sphere.direction(0.3, 0.0), [0, 1, 0], atol=1e-12)
    w = sphere.direction(1.1, 2.0)
    t, p = sphere.angles(w)
    assert t == pytest.approx(1.1) and p == pytest.approx(2.0)


def test_grid_index_order_and_solid_angles():
    n_theta, n_phi = 64, 32
    d = sphere.grid_directions(n_theta, n_phi)
    # i = k * n_theta + j: the light spins in theta, then steps down in phi
    t, p = sphere.angles(d[[0, 1, n_theta]])
    assert t[1] - t[0] == pytest.approx(2 * np.pi / n_theta)
    assert p[2] - p[0] == pytest.approx(np.pi / n_phi)
    a = sphere.grid_solid_angles(n_theta, n_phi)
    assert a.sum() == pytest.approx(4 * np.pi, rel=1e-12)
    # the paper's dA = sin(phi) up to dtheta dphi
    _, phi = sphere.grid_angles(n_theta, n_phi)
    np.testing.assert_allclose(a / np.sin(phi), a[0] / np.sin(phi[0]), rtol=2e-3)


def test_voronoi_full_sphere_tiles_it():
    d = sphere.fibonacci_directions(300)
    a = sphere.voronoi_solid_angles(d)
    assert a.sum() == pytest.approx(4 * np.pi, rel=1e-3)
    assert np.all(a > 0)


def test_voronoi_one_sided_set_claims_no_empty_sky():
    # a photometric-stereo dome: 40 lights within 40 degrees of the camera axis
    d = sphere.fibonacci_directions(40, 0.0, np.radians(40))[:, [0, 2, 1]] * [1, -1, 1]
    assert np.all(d[:, 2] >= np.cos(np.radians(40)) - 1e-9) and len(d) == 40
    a = sphere.voronoi_solid_angles(d)
    cap = 2 * np.pi * (1 - np.cos(np.radians(40)))
    # the cells cover the dome and a rim of at most 1.5 median spacings, not the whole sphere
    r = sphere.cell_radius(d)
    assert cap * 0.9 < a.sum() < 2 * np.pi * (1 - np.cos(np.radians(40) + r))
    assert a.sum() < 0.2 * 4 * np.pi


def test_voronoi_exact_for_octahedron():
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    a = sphere.voronoi_solid_angles(d)
    # each cell is a spherical square of area 4pi/6, but the spec restricts it to within 1.5 x
    # 90 degrees of its light: nothing is cut
    np.testing.assert_allclose(a, 4 * np.pi / 6, rtol=1e-6)


def test_latlong_convention():
    W, H = 64, 32
    d = sphere.latlong_directions(W, H)
    # centre column looks along +Z, a quarter width left of centre along +X, edges along -Z
    np.testing.assert_allclose(d[H // 2, W // 2], [0, 0, 1], atol=0.1)
    np.testing.assert_allclose(d[H // 2, W // 4], [1, 0, 0], atol=0.1)
    assert d[H // 2, 0, 2] < -0.99
    assert d[0, 0, 1] > 0.99
    assert sphere.latlong_solid_angles(W, H).sum() * W == pytest.approx(4 * np.pi)
    u, v = sphere.latlong_coordinates(d)
    np.testing.assert_allclose(u * W - 0.5, np.arange(W)[None, :].repeat(H, 0), atol=1e-9)
    np.testing.assert_allclose(v * H - 0.5, np.arange(H)[:, None].repeat(W, 1), atol=1e-9)


def test_rotation_turns_z_toward_x():
    np.testing.assert_allclose(sphere.rotation_y(90) @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_basis_image_layout():
    b = LightBasis.from_grid(8, 4)
    img = b.as_image(np.arange(32))
    assert img.shape == (4, 8)
    assert img[1, 3] == 1 * 8 + 3


def test_merged_grid_cells_are_the_coarser_grid():
    """Merging 2 x 2 blocks of the 64 x 32 grid gives the 32 x 16 grid: each merged cell's
    solid angle is the sum of its lights', and each light lies inside its merged cell (its
    theta and phi within the coarser cell's bounds)."""
    b = LightBasis.from_grid(64, 32)
    coarse, cell = b.merged(2)
    assert coarse.grid == (32, 16) and len(cell) == len(b)
    np.testing.assert_allclose(np.bincount(cell, b.solid_angles, len(coarse)),
                               coarse.solid_angles, rtol=1e-12)
    theta, phi = sphere.grid_angles(64, 32)
    k, j = cell // 32, cell % 32
    assert np.all((theta >= j * 2 * np.pi / 32) & (theta < (j + 1) * 2 * np.pi / 32))
    assert np.all((phi >= k * np.pi / 16) & (phi < (k + 1) * np.pi / 16))
    assert np.all(np.bincount(cell) == 4)
    same, ident = b.merged(1)
    assert same is b and np.array_equal(ident, np.arange(len(b)))
    with pytest.raises(ValueError):
        LightBasis.from_grid(6, 4).merged(4)
