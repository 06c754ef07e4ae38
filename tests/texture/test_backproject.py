"""The back-projected bake (lightstage.texture.backproject): it keeps constants, its tile-local
rows equal the whole-texture recursion, and each step brings the render at the camera closer to
the camera's image, measured on a UV sphere with a band-limited random image."""

from __future__ import annotations

import cv2
import numpy as np
import scipy.sparse

from lightstage.core.camera import Camera
from lightstage.core.raytrace import Tracer
from lightstage.texture import space as texture
from lightstage.texture.backproject import BackProjection, texel_footprint

from test_texture import uv_sphere  # the UV sphere of the texture tests (same folder)

SIZE = 160


def _setup(resolution=None):
    mesh = uv_sphere(radius=0.1, rings=64, segments=128)
    cam = Camera.look_at("front", (0.0, 0.05, 0.6), (0.0, 0.0, 0.0), SIZE, SIZE, 500.0)
    tracer = Tracer([mesh])
    origins, dirs = cam.rays()
    mask = tracer.intersect(origins, dirs).valid
    mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    if resolution is None:
        resolution = texture.default_resolution(mesh, [cam], [mask])
    g = texture.texel_geometry(mesh, resolution, resolution)
    view = texture.texel_view(g, cam, mask, tracer)
    held = view.weight > 0
    rows, cols = np.nonzero(held)
    taps = view.taps(rows, cols, mask)
    A = scipy.sparse.csr_matrix(
        (taps.weights.ravel(), (np.repeat(rows * resolution + cols, 4),
                                (taps.rows * SIZE + taps.cols).ravel())),
        shape=(resolution ** 2, SIZE * SIZE))
    footprint = texel_footprint(mesh, cam, g.shape, tracer, mask)
    return BackProjection.build(A, footprint, held.ravel()), held.ravel(), mask


def test_constants_are_kept_and_tile_rows_equal_the_whole_recursion():
    bp, held, _ = _setup()
    texels = np.flatnonzero(held)
    ones = np.ones(bp.A.shape[1])
    for steps in (0, 1, 2):
        assert np.allclose(bp.operator(texels, steps) @ ones, 1.0, atol=1e-9)
    # the whole-texture recursion, written out: M_{k+1} = M_k + A D (E - B M_k)
    D = scipy.sparse.diags((np.diff(bp.B.indptr) > 0).astype(float))
    AD = bp.A @ D
    M = bp.A
    whole = []
    for _ in range(2):
        M = (M + AD - AD @ (bp.B @ M)).tocsr()
        whole.append(M)
    some = texels[::7]
    for steps in (1, 2):
        diff = (bp.operator(some, steps) - whole[steps - 1][some]).toarray()
        assert np.abs(diff).max() < 1e-12


def test_each_step_brings_the_render_at_the_camera_closer_to_its_image():
    bp, held, mask = _setup()
    rng = np.random.default_rng(3)
    # detail at two to three pixels: what a bilinear round trip blurs
    image = cv2.GaussianBlur(rng.normal(size=(SIZE, SIZE)), (0, 0), 1.0)
    image = 0.5 + image / image.std() * 0.1
    I = image.ravel()
    reached = (np.diff(bp.B.indptr) > 0) & mask.ravel()
    texels = np.flatnonzero(held)
    errors = []
    for steps in (0, 1, 2):
        T = np.zeros(bp.A.shape[0])
        T[texels] = bp.operator(texels, steps) @ I
        rendered = bp.B @ T
        errors.append(np.sqrt(np.mean((rendered - I)[reached] ** 2)))
    print("round-trip rms error by back-projection steps 0, 1, 2:",
          ", ".join(f"{e:.4f}" for e in errors))
    assert errors[1] < 0.75 * errors[0]
    assert errors[2] < errors[1]
