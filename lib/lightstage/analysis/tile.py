"""The analysis of one pixel tile of a reflectance field: its masked pixels in batches, the
results scattered back into per-pixel maps."""

from __future__ import annotations

import numpy as np

from .. import brdf
from ..basis import LightBasis
from .functions import AnalysisOptions, analyze_functions

#: Map name -> (channels, dtype) of what :func:`analyze_tile` returns; ``None`` channels
#: means one per light.
MAPS = {
    "normal": ((3,), "float32"),
    "albedo": ((3,), "float32"),
    "specular_energy": ((), "float32"),
    "roughness": ((), "float32"),
    "alpha0": ((), "float32"),
    "alpha1": ((), "float32"),
    "confidence": ((), "float32"),
    "specular_normal": ((3,), "float32"),
    "specular_intensity": ((), "float32"),
    "method": ((), "uint8"),
    "shadow": (None, "bool"),
    "specular": (None, "float32"),
}


def analyze_tile(tile: np.ndarray, mask: np.ndarray, views: np.ndarray, basis: LightBasis,
                 valid=None, eta: float = brdf.SKIN_ETA, light_color=None,
                 options: AnalysisOptions | None = None) -> dict[str, np.ndarray]:
    """Analyse the masked pixels of a tile of reflectance functions.

    Parameters
    ----------
    tile : (h, w, n, 3) reflectance functions of the tile's pixels.
    mask : (h, w) bool, the pixels to analyse (the subject); others get zeros.
    views : (h, w, 3) per-pixel unit vectors toward the camera, or (3,) for all (an
        orthographic camera).
    basis, valid, eta, light_color, options : as :func:`analyze_functions`; the pixels go
        through it in batches of ``options.batch``.

    Returns a dict of maps (see :data:`MAPS`): ``(h, w)``, ``(h, w, 3)`` or ``(h, w, n)``.
    """
    opts = options or AnalysisOptions()
    tile = np.asarray(tile)
    h, w, n = tile.shape[:3]
    mask = np.asarray(mask, dtype=bool).reshape(h, w)
    views = np.asarray(views, dtype=np.float64)
    flat_views = np.broadcast_to(views, (h, w, 3)).reshape(-1, 3) if views.ndim == 3 \
        else np.broadcast_to(views.reshape(3), (h * w, 3))
    maps = {}
    for key, (channels, dtype) in MAPS.items():
        shape = (h * w,) + ((n,) if channels is None else channels)
        maps[key] = np.zeros(shape, dtype=dtype)
    pixels = np.flatnonzero(mask.ravel())
    flat = tile.reshape(h * w, n, 3)
    for start in range(0, len(pixels), max(1, opts.batch)):
        idx = pixels[start:start + opts.batch]
        res = analyze_functions(flat[idx], basis, flat_views[idx], valid, eta, light_color,
                                opts)
        for key in MAPS:
            maps[key][idx] = getattr(res, key)
    return {key: value.reshape((h, w) + value.shape[1:]) for key, value in maps.items()}
