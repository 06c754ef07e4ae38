"""Relighting from the original viewpoints (the paper's section 3.3, eq. 4).

``Lhat(x, y) = sum_i R_xy(i) Lbar_i dOmega_i`` per colour channel, where ``Lbar_i`` is the
environment's mean radiance over light ``i``'s cell (``environment.project``) and
``dOmega_i`` the cell's solid angle. The field is streamed tile by tile (memory-mapped where its
chunks are uncompressed) and every requested lighting is applied in the same pass, so a batch
of environments or a turntable reads the field once.

Per tile the products for all lightings are one matrix product: the tile's functions as a
``(pixels, n * 3)`` matrix times a block matrix ``(n * 3, 3 K)`` holding each lighting's
weights on its own channel.
"""

from __future__ import annotations

import numpy as np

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


def relight_field(field: ReflectanceField, camera: str, weights: np.ndarray,
                  desc: str | None = None) -> np.ndarray:
    """Relit images ``float32 (K, H, W, 3)`` of one camera of a field, one per lighting in
    ``weights (K, n, 3)`` (already multiplied by the solid angles: see :func:`eq4_weights`)."""
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 2:
        weights = weights[None]
    if weights.shape[1] != len(field.basis):
        raise ValueError(f"weights for {weights.shape[1]} lights, field has {len(field.basis)}")
    cam = field.camera(camera)
    K = len(weights)
    out = np.zeros((K, cam.height, cam.width, 3), np.float32)
    W = channel_matrix(weights)
    for tile in progress(field.tiles(camera), desc=desc or f"relight {camera}", unit="tile"):
        if field.tile_is_empty(camera, tile):
            continue                                   # background: stays 0
        R = field.tile_view(camera, tile)
        h, w = tile.shape
        flat = R.reshape(h * w, -1)
        out[:, tile.y0:tile.y1, tile.x0:tile.x1] = np.moveaxis(
            (flat @ W).reshape(h, w, K, 3), 2, 0)
    return out
