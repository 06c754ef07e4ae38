"""Camera rays (lightstage.core.camera): every pixel's ray, as the renderer asks for it each
view, equals the rays through the pixel grid computed from scratch, for several poses of the
same intrinsics (the pixel directions in the camera's frame are kept across poses)."""

from __future__ import annotations

import numpy as np

from lightstage.core.camera import Camera


def _look(eye, target=(0.0, 0.0, 0.0)):
    """``camera_from_world`` of a camera at ``eye`` looking at ``target`` (+y up, +z ahead)."""
    eye = np.asarray(eye, float)
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross([0.0, 1.0, 0.0], f)
    r /= np.linalg.norm(r)
    u = np.cross(f, r)
    R = np.stack([r, -u, f])                # camera rows: x right, y down, z ahead
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, -R @ eye
    return M


def _from_scratch(cam: Camera):
    """Rays through every pixel centre written out here: ``K^-1 (u, v, 1)`` turned into the
    world and made unit, from the camera's centre."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(float)
    pix = np.stack([u, v, np.ones_like(u)], -1)
    d = pix @ np.linalg.inv(cam.K).T @ cam.camera_from_world[:3, :3]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    centre = -cam.camera_from_world[:3, :3].T @ cam.camera_from_world[:3, 3]
    return np.broadcast_to(centre, d.shape), d


def test_every_pixels_rays_for_several_poses_of_one_camera():
    K = [[90.0, 0.0, 31.5], [0.0, 88.0, 23.25], [0.0, 0.0, 1.0]]
    for eye in ([0.0, 0.1, 2.0], [1.2, 0.4, 1.5], [-2.0, -0.3, 0.5]):
        cam = Camera("c", 64, 48, K, _look(eye))
        origins, directions = cam.rays()
        want_o, want_d = _from_scratch(cam)
        np.testing.assert_allclose(directions, want_d, atol=1e-12)
        np.testing.assert_allclose(origins, want_o, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, atol=1e-12)
        u, v = cam.pixel_grid()                     # the explicit grid: the same rays
        np.testing.assert_allclose(cam.rays(u, v)[1], directions, atol=1e-12)
        directions[0, 0] = 0.0                      # a caller's copy, not the kept one
        assert np.all(cam.rays()[1][0, 0] != 0.0)


def test_a_pose_that_scales_still_gives_unit_rays():
    M = _look([0.5, 0.2, 2.0])
    M[:3, :3] *= 2.0                                # not a pure turn
    cam = Camera("c", 32, 24, [[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]], M)
    np.testing.assert_allclose(np.linalg.norm(cam.rays()[1], axis=-1), 1.0, atol=1e-12)
