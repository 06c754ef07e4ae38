"""Relighting from the original viewpoints (the paper's section 3.3, eq. 4).

``Lhat(x, y) = sum_i R_xy(i) Lbar_i dOmega_i`` per colour channel, where ``Lbar_i`` is the
environment's mean radiance over light ``i``'s cell (``environment.project``) and
``dOmega_i`` the cell's solid angle. The field is streamed tile by tile (memory-mapped where its
chunks are uncompressed) and every requested lighting is applied in the same pass, so a batch
of environments or a turntable reads the field once.

Per tile the products for all lightings are one matrix product: the tile's functions as a
``(pixels, n * 3)`` matrix times a block matrix ``(n * 3, 3 K)`` holding each lighting's
weights on its own channel (:func:`channel_matrix`). :func:`relight_field` shares the tiles
among ``numba.get_num_threads()`` threads, each mapping its tile's chunk and relighting it
(both release the GIL), so that the page mapping of one tile overlaps the arithmetic of
another: for one lighting with a compiled kernel (:func:`relight_rows`, held equal to the
matrix product by tests/relight/test_relight_kernels.py) that reads each pixel's ``n * 3``
values once, in order, with its three sums in registers; for several with the matrix product
on one BLAS thread per tile (the kernel's weights, ``3 K`` rows of ``n * 3``, would no longer
stay in the cache). Before, every tile was mapped and then multiplied on OpenBLAS's threads,
one after the other: 0.63 of the memory's streaming rate at 720 x 480 x 2048 lights.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext

import numba
import numpy as np
from threadpoolctl import threadpool_limits

from lightstage.core.basis import LightBasis
from lightstage.field.store import ReflectanceField
from lightstage.core.log import get_logger, progress

log = get_logger(__name__)


def eq4_weights(basis: LightBasis, light_maps: np.ndarray) -> np.ndarray:
    """``Lbar_i dOmega_i`` (eq. 4) for light maps ``(K, n, 3)`` or ``(n, 3)``."""
    light_maps = np.asarray(light_maps, dtype=np.float64)
    return light_maps * basis.solid_angles[:, None]


def channel_matrix(weights: np.ndarray) -> np.ndarray:
    """Block weights ``(n * 3, 3 K)``: entry ``[i * 3 + c, k * 3 + c] = weights[k, i, c]``."""
    weights = np.asarray(weights).reshape(-1, weights.shape[-2], 3)
    K, n, _ = weights.shape
    W = np.zeros((n, 3, K, 3), np.float32)
    for c in range(3):
        W[:, c, :, c] = weights[:, :, c].T
    return W.reshape(n * 3, K * 3)


def relight_functions(functions: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Relight reflectance functions ``(..., n, 3)`` with weights ``(K, n, 3)`` (eq. 4):
    returns ``(K, ..., 3)``."""
    weights = np.asarray(weights)
    if weights.ndim == 2:
        weights = weights[None]
    shape = functions.shape[:-2]
    n = functions.shape[-2]
    flat = functions.reshape(-1, n * 3)
    out = flat @ channel_matrix(weights)                      # (P, 3K)
    K = len(weights)
    return np.moveaxis(out.reshape(shape + (K, 3)), -2, 0)


@numba.njit(nogil=True, fastmath=True, cache=True)
def relight_rows(R, rows, out, y0, x0, w):
    """Eq. 4 for a tile's pixels: ``out[k, y0 + p // w, x0 + p % w, c] = R[p] . rows[3 k + c]``
    for functions ``R (pixels, n * 3)`` and the rows of the transposed :func:`channel_matrix`
    (the zeros of the other channels multiply too: three sums share each value read)."""
    P, N = R.shape
    K = rows.shape[0] // 3
    for p in range(P):
        y, x = y0 + p // w, x0 + p % w
        for k in range(K):
            a0 = np.float32(0.0)
            a1 = np.float32(0.0)
            a2 = np.float32(0.0)
            for q in range(N):
                v = R[p, q]
                a0 += v * rows[3 * k, q]
                a1 += v * rows[3 * k + 1, q]
                a2 += v * rows[3 * k + 2, q]
            out[k, y, x, 0] = a0
            out[k, y, x, 1] = a1
            out[k, y, x, 2] = a2


def relight_field(field: ReflectanceField, camera: str, weights: np.ndarray,
                  desc: str | None = None, threads: int | None = None) -> np.ndarray:
    """Relit images ``float32 (K, H, W, 3)`` of one camera of a field, one per lighting in
    ``weights (K, n, 3)`` (already multiplied by the solid angles: see :func:`eq4_weights`).
    ``threads``: tiles relit at once (default ``numba.get_num_threads()``)."""
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 2:
        weights = weights[None]
    if weights.shape[1] != len(field.basis):
        raise ValueError(f"weights for {weights.shape[1]} lights, field has {len(field.basis)}")
    cam = field.camera(camera)
    K = len(weights)
    out = np.zeros((K, cam.height, cam.width, 3), np.float32)
    W = channel_matrix(weights)
    rows = np.ascontiguousarray(W.T)
    # background tiles (no chunk stored) stay 0
    tiles = [t for t in field.tiles(camera) if not field.tile_is_empty(camera, t)]

    def relight_tile(tile) -> None:
        R = field.tile_view(camera, tile)
        h, w = tile.shape
        if not (R.flags.c_contiguous and R.dtype == np.float32):
            R = np.ascontiguousarray(R, np.float32)   # an edge tile's view of its chunk
        flat = R.reshape(h * w, -1)
        if K == 1:
            relight_rows(flat, rows, out, tile.y0, tile.x0, w)
        else:
            out[:, tile.y0:tile.y1, tile.x0:tile.x1] = np.moveaxis(
                (flat @ W).reshape(h, w, K, 3), 2, 0)

    threads = max(1, min(int(threads or numba.get_num_threads()), len(tiles)))
    # several tiles at once: one BLAS thread each (the limit is the process's while it holds)
    blas = threadpool_limits(1, user_api="blas") if K > 1 and threads > 1 else nullcontext()
    bar = progress(total=len(tiles), desc=desc or f"relight {camera}", unit="tile")
    with bar, blas, ThreadPoolExecutor(max(threads, 1)) as pool:
        for _ in pool.map(relight_tile, tiles):
            bar.update()
    return out
