"""The orthonormal frame about a normal (lightstage.core.frame): one construction, two forms."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.core.frame import frame_from_z, frame_from_z_scalar


def unit_normals(rng, count):
    n = rng.normal(size=(count, 3))
    special = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0],
               [0.6, 0.8, 0.0], [0.6, 0.8, -0.0], [1e-9, 0, -1], [0.9, 0, 0.43588989435406733]]
    n = np.concatenate([np.asarray(special, np.float64), n])
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_the_frame_is_right_handed_and_orthonormal(rng=np.random.default_rng(3)):
    n = unit_normals(rng, 2000)
    s, t, n_out = frame_from_z(n)
    assert n_out is not None and np.array_equal(n_out, n)
    for a, b in ((s, s), (t, t)):
        np.testing.assert_allclose(np.sum(a * b, -1), 1.0, atol=1e-14)
    for a, b in ((s, t), (s, n), (t, n)):
        np.testing.assert_allclose(np.sum(a * b, -1), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.cross(s, t), n, atol=1e-14)           # s x t = n


def test_the_frame_of_z_is_the_identity_and_local_coordinates_map_back():
    s, t, n = frame_from_z([0.0, 0.0, 1.0])
    assert s.tolist() == [1.0, 0.0, 0.0] and t.tolist() == [0.0, 1.0, 0.0]
    # a direction given in the frame of a normal: x s + y t + z n; its coordinates come back
    s, t, n = frame_from_z(np.array([0.0, np.sqrt(0.5), -np.sqrt(0.5)]))
    local = np.array([0.3, -0.4, np.sqrt(1 - 0.25)])
    w = local[0] * s + local[1] * t + local[2] * n
    np.testing.assert_allclose([w @ s, w @ t, w @ n], local, atol=1e-15)


@pytest.mark.parametrize("shape", [(3,), (5, 3), (2, 4, 3)])
def test_the_frame_keeps_the_leading_shape(shape, rng=np.random.default_rng(4)):
    n = rng.normal(size=shape)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    s, t, _ = frame_from_z(n.astype(np.float32))
    assert s.shape == t.shape == shape and s.dtype == np.float64


def test_the_scalar_form_is_the_array_form(rng=np.random.default_rng(5)):
    n = unit_normals(rng, 50)
    s, t, _ = frame_from_z(n)
    for i, (x, y, z) in enumerate(n):
        assert frame_from_z_scalar(x, y, z) == (*s[i], *t[i])
