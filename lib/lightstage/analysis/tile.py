"""The analysis of one pixel tile of a reflectance field: its masked pixels in batches, the
results scattered back into per-pixel maps."""

from __future__ import annotations

import numpy as np

from lightstage.core import brdf, colour
from lightstage.analysis import specular
from lightstage.analysis.functions import METHOD_POLARIZED, AnalysisOptions, analyze_functions
from lightstage.core.basis import LightBasis
from lightstage.core.skin import WHITE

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


def analyze_polarized_tile(diffuse: np.ndarray, specular_rgb: np.ndarray, mask: np.ndarray,
                           views: np.ndarray, basis: LightBasis, valid=None,
                           eta: float = brdf.SKIN_ETA, options: AnalysisOptions | None = None
                           ) -> dict[str, np.ndarray]:
    """The analysis of a tile whose parts the polarised passes separated (fig. 9): the
    cross-polarised diffuse part ``D (h, w, n, 3)`` is analysed for the shadow map, the normal,
    the albedo and the chromaticity ramp (it holds no highlight to separate); the specular part
    ``S s`` is the parallel minus the cross pass, whose coefficient along the white ``s`` gives
    the specular energy, the specular normal and the roughness directly.

    Returns the maps of :func:`analyze_tile`, ``method`` :data:`METHOD_POLARIZED`."""
    maps = analyze_tile(diffuse, mask, views, basis, valid, eta, None, options)
    h, w, n = diffuse.shape[:3]
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    S = np.clip(np.asarray(specular_rgb, np.float64) @ WHITE, 0.0, None)        # (h, w, n)
    S = S * maps["shadow"] * valid
    m = np.asarray(mask, bool)
    Sm = S[m]
    L, dOmega = basis.directions[valid], basis.solid_angles[valid]
    flat_views = np.broadcast_to(views, (h, w, 3))[m] if np.ndim(views) == 3 else \
        np.broadcast_to(np.asarray(views).reshape(3), (int(m.sum()), 3))
    normal = maps["normal"][m].astype(np.float64)
    s_lum = float(colour.LUMINANCE @ WHITE)
    energy = np.zeros((h, w), np.float32)
    energy[m] = s_lum * specular.specular_energy(Sm[:, valid], dOmega)
    rough, rho, _ = specular.fit_lobe(Sm[:, valid], L, dOmega, normal, flat_views, eta)
    l_peak, has = specular.peak_direction(Sm[:, valid], L, dOmega)
    n_spec = np.where(has[:, None], specular.specular_normal(l_peak, flat_views), normal)
    maps["specular"] = S.astype(np.float32)
    maps["specular_energy"] = energy
    maps["roughness"][m] = rough
    maps["specular_intensity"][m] = s_lum * rho
    maps["specular_normal"][m] = n_spec
    maps["method"][m] = METHOD_POLARIZED
    return maps
