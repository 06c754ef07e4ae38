"""The paper's skin reflectance model, diffuse part (section 4.1, eqs. 6-7).

Chromaticities are unit RGB vectors. ``d0`` is a representative diffuse chromaticity, ``s``
the light source's chromaticity (white after ingest divides out the light colour).
"""

from __future__ import annotations

import numpy as np

from lightstage.core.sphere import normalize

#: Chromaticity of white light: the field's light colour after ingest.
WHITE = np.full(3, 1.0 / np.sqrt(3.0))


def ramp_f(alpha0, alpha1, cos_i, cos_r) -> np.ndarray:
    """``f(theta_i, theta_r) = alpha0 cos_i cos_r + alpha1 (1 - cos_i cos_r)`` (eq. 7)."""
    c = np.asarray(cos_i) * np.asarray(cos_r)
    return alpha0 * c + alpha1 * (1.0 - c)


def diffuse_chromaticity(d0, f, s=WHITE) -> np.ndarray:
    """``normalize(d0 + f (d0 - s))`` (eq. 6); a negative ``f`` desaturates toward ``s``.

    ``d0 (..., 3)``, ``f (...)``, ``s (3,)``."""
    f = np.asarray(f)[..., None]
    return normalize(d0 + f * (d0 - s))


def undo_ramp(c, f, s=WHITE) -> np.ndarray:
    """The chromaticity ``d0`` that eq. 6 shifts to ``c`` at ramp value ``f``.

    eq. 6 gives ``c = k (d0 (1 + f) - f s)`` for some ``k > 0``; with ``x = 1/k``,
    ``|x c + f s| = 1 + f`` fixes ``x`` and ``d0 = (x c + f s) / (1 + f)``."""
    f = np.asarray(f, dtype=np.float64)[..., None]
    c = normalize(np.asarray(c, dtype=np.float64))
    cs = np.sum(c * s, axis=-1, keepdims=True)
    disc = np.maximum((f * cs) ** 2 - f * f + (1.0 + f) ** 2, 0.0)
    x = -f * cs + np.sqrt(disc)
    return normalize(x * c + f * s)
