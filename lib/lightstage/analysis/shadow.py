"""Shadow maps of reflectance functions by brightness thresholding (paper section 4.4).

A reflectance function of a point that is not on the convex hull of the face is dark for the
lights that something else blocks (cast shadows) and for the lights behind its own surface
(attached shadows). The paper finds those lights "using brightness thresholding on the
original reflectance function" and runs the separation and fits "on the reflectance function
modulated by the shadow map". Here a light is *lit* for a function when its luminance exceeds
a fraction of that function's own bright level::

    floor     = max(epsilon * max(lum), k_noise * sigma_noise)
    bright    = percentile_q(lum over the valid lights above floor)
    threshold = max(tau * bright, floor)
    lit_i     = valid_i and lum_i > threshold

The bright level is a percentile of the function's non-dark values, not of all values (a
function lit by a few percent of the lights still gets a sensible level) and not its maximum
(a specular highlight, at grazing views a hundred times the diffuse level, would flag most of
the lit lights as shadow). ``sigma_noise`` is estimated from the function itself: in a shadow
the signal is zero, so the negative samples are pure noise and their RMS is the noise's
standard deviation (a half-normal's RMS equals sigma); a noise-free function has none.

Lights whose direct light is weak (``n . l`` below about ``tau`` times the bright level) come
out "shadowed" too: they carry little information about the normal and are better left out of
the fits.
"""

from __future__ import annotations

import numpy as np

from lightstage.analysis.separation import masked_quantile

def bright_level(lum: np.ndarray, percentile: float = 75.0, epsilon: float = 1e-3,
                 floor: np.ndarray | None = None) -> np.ndarray:
    """Each function's bright level ``(P,)`` from its luminances ``lum (P, m)`` over the valid
    lights: the ``percentile`` of its values above ``floor`` (default ``epsilon`` times its
    largest value); 0 for a function without such values."""
    if floor is None:
        floor = epsilon * np.max(lum, axis=1, initial=0.0)
    return masked_quantile(lum, lum > floor[:, None], percentile / 100.0, empty=0.0)


def noise_from_negatives(lum: np.ndarray) -> np.ndarray:
    """Noise standard deviation ``(P,)`` of each function, the RMS of its negative samples
    (0 where there are none, e.g. noise-free data)."""
    neg = np.minimum(lum, 0.0)
    count = np.count_nonzero(neg, axis=1)
    return np.sqrt(np.sum(neg * neg, axis=1) / np.maximum(count, 1))


def shadow_map(lum: np.ndarray, *, tau: float = 0.1, percentile: float = 75.0,
               epsilon: float = 1e-3, k_noise: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """The shadow map of functions given their luminances over the valid lights.

    Parameters
    ----------
    lum : (P, m) luminance of each function at each valid light.
    tau : fraction of the bright level below which a light counts as shadowed.
    percentile, epsilon : define the bright level (:func:`bright_level`).
    k_noise : the threshold is at least this many noise standard deviations.

    Returns
    -------
    lit : (P, m) bool, True where the light reaches the point (the shadow map, True = lit).
    bright : (P,) the bright level used.
    """
    floor = np.maximum(epsilon * np.max(lum, axis=1, initial=0.0),
                       k_noise * noise_from_negatives(lum))
    bright = bright_level(lum, percentile, floor=floor)
    threshold = np.maximum(tau * bright, floor)
    lit = lum > threshold[:, None]
    return lit, bright
