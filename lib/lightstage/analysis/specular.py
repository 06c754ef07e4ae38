"""What the specular part of a reflectance function tells: its energy, the specular normal
and an approximate roughness (paper section 4.2 and figs. 12(c), 14(d)).

``S_i`` is the specular part's coefficient along the light's chromaticity at light ``i``
(radiance under unit irradiance, the capture convention).

- **Specular energy** ``rho_s = sum_i S_i dOmega_i`` (fig. 14(d)): the specular part of the
  pixel under a uniform environment of radiance 1 (eq. 4 with ``Lbar = 1``).
- **Specular normal** ``n_s = normalize(l_peak + v)`` (fig. 12(c)): the halfway vector of the
  specular peak's direction and the view. ``l_peak`` is the ``S dOmega``-weighted mean
  direction of the lights within :data:`PEAK_FRACTION` of the peak value (sub-light accuracy).
- **Roughness**: the Torrance-Sparrow lobe with a Beckmann distribution (section 4.1; the
  model in :mod:`lightstage.core.brdf`), ``S = rho_s D(h) G F / (4 n.v)`` with
  ``D = exp(-tan^2(theta_h) / m^2) / (pi m^2 cos^4(theta_h))``, is linear in
  ``x = tan^2(theta_h)`` after taking logarithms::

      ln(S 4 (n.v) cos^4(theta_h) / (G F)) = ln(rho_s / (pi m^2)) - x / m^2

  so a weighted line fit (weights ``S dOmega``, over the lights where ``S`` exceeds
  :data:`LOBE_FRACTION` of its peak and ``theta_h < 60`` degrees) gives Beckmann's ``m`` and the
  specular intensity ``rho_s`` of the lobe. It is an approximation for preview materials: the
  paper takes the microfacet distribution from the data instead.
"""

from __future__ import annotations

import numpy as np

from lightstage.core import brdf
from lightstage.core.sphere import normalize

#: Lights above this fraction of the peak define the peak direction.
PEAK_FRACTION = 0.5
#: Lights above this fraction of the peak enter the roughness fit.
LOBE_FRACTION = 0.03
#: Roughness where the lobe cannot be fitted (no or too little specular reflection).
DEFAULT_ROUGHNESS = 0.35
ROUGHNESS_RANGE = (0.03, 1.0)


def specular_energy(S: np.ndarray, solid_angles: np.ndarray) -> np.ndarray:
    """``rho_s = sum_i S_i dOmega_i`` for ``S (P, m)`` and ``solid_angles (m,)``: the specular
    part under a uniform environment of radiance 1. (A row-wise sum, not a BLAS product: the
    result of a function must not depend on the batch it came in, for bit-identical runs.)"""
    return np.sum(S.astype(np.float64) * np.asarray(solid_angles, dtype=np.float64), axis=1)


def peak_direction(S: np.ndarray, lights: np.ndarray, solid_angles: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The specular peak's direction ``l_peak (P, 3)`` and whether there is a peak ``(P,)``.

    The ``S dOmega``-weighted mean direction of the lights with ``S >= PEAK_FRACTION *
    max(S)`` that lie within 30 degrees of the brightest one."""
    peak = np.max(S, axis=1) if S.shape[1] else np.zeros(len(S))
    top = np.argmax(S, axis=1) if S.shape[1] else np.zeros(len(S), dtype=int)
    l_top = lights[top]                                                    # (P, 3)
    near = (l_top @ lights.T) > np.cos(np.radians(30.0))                    # (P, m)
    w = np.where((S >= PEAK_FRACTION * peak[:, None]) & near, S, 0.0) * solid_angles
    l_peak = normalize(w.astype(np.float64) @ lights)
    has = peak > 0
    return np.where(has[:, None], l_peak, l_top), has


def specular_normal(l_peak: np.ndarray, views: np.ndarray) -> np.ndarray:
    """``n_s = normalize(l_peak + v)`` (fig. 12(c))."""
    return normalize(l_peak + views)


def fit_lobe(S: np.ndarray, lights: np.ndarray, solid_angles: np.ndarray, normal: np.ndarray,
             views: np.ndarray, eta: float = brdf.SKIN_ETA, *, max_half_angle: float = 60.0,
             min_samples: int = 3, fraction: float = LOBE_FRACTION
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Beckmann roughness ``m`` and intensity ``rho_s`` of each function's specular lobe.

    Parameters
    ----------
    S : (P, m) specular coefficients (0 where shadowed or unused).
    lights : (m, 3); solid_angles : (m,).
    normal : (P, 3) the surface normal the lobe is centred on; views : (P, 3).
    eta : index of refraction of the Fresnel term.
    max_half_angle : degrees; lights whose halfway vector is further from the normal are not
        used.
    min_samples : fewer usable lights give the default roughness and ``rho_s = 0``.
    fraction : lights with ``S`` below this fraction of its peak are not used.

    Returns ``(m (P,), rho_s (P,), fitted (P,) bool)``.
    """
    S = S.astype(np.float64)
    n = normal[:, None, :]
    v = views[:, None, :]
    l = lights[None, :, :]
    h = normalize(v + l)
    n_dot_h = np.sum(n * h, axis=-1)
    n_dot_l = np.sum(n * l, axis=-1)
    n_dot_v = np.clip(np.sum(normal * views, axis=-1), 1e-3, 1.0)[:, None]
    v_dot_h = np.sum(v * h, axis=-1)
    peak = np.max(S, axis=1, initial=0.0)[:, None]
    use = ((S > fraction * peak) & (S > 0) & (n_dot_l > 0)
           & (n_dot_h > np.cos(np.radians(max_half_angle))))
    G = brdf.vgroove_g(n_dot_h, n_dot_v, n_dot_l, v_dot_h)
    F = brdf.fresnel(v_dot_h, eta)
    use &= G > 1e-3
    cos_h = np.clip(n_dot_h, 1e-3, 1.0)
    x = (1.0 - cos_h ** 2) / cos_h ** 2                                     # tan^2(theta_h)
    with np.errstate(divide="ignore", invalid="ignore"):
        y = np.log(S * 4.0 * n_dot_v * cos_h ** 4 / (G * F))
    w = np.where(use, S * solid_angles, 0.0)
    x = np.where(use, x, 0.0)
    y = np.where(use, y, 0.0)
    W = w.sum(axis=1)
    Wx, Wy = (w * x).sum(axis=1), (w * y).sum(axis=1)
    Wxx, Wxy = (w * x * x).sum(axis=1), (w * x * y).sum(axis=1)
    det = W * Wxx - Wx * Wx
    count = np.count_nonzero(use, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = (W * Wxy - Wx * Wy) / det
        icpt = (Wy - slope * Wx) / W
    fitted = (count >= min_samples) & (det > 1e-12 * np.maximum(W * Wxx, 1e-300)) & (slope < 0)
    m = np.where(fitted, np.sqrt(-1.0 / np.where(fitted, slope, -1.0)), DEFAULT_ROUGHNESS)
    m = np.clip(m, *ROUGHNESS_RANGE)
    rho_s = np.where(fitted, np.pi * m * m * np.exp(np.where(fitted, icpt, 0.0)), 0.0)
    return m, rho_s, fitted


def lobe_prediction(lights: np.ndarray, normal: np.ndarray, views: np.ndarray, m: np.ndarray,
                    rho_s: np.ndarray, eta: float = brdf.SKIN_ETA) -> np.ndarray:
    """The fitted lobe's specular coefficient ``(P, m)`` at every light (no shadowing):
    ``rho_s D G F / (4 n.v)`` (:func:`lightstage.core.brdf.specular_radiance`)."""
    return brdf.specular_radiance(normal[:, None, :], views[:, None, :], lights[None, :, :],
                                  m[:, None], rho_s[:, None], eta)
