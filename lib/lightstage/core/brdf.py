"""Torrance-Sparrow microfacet reflection (paper section 4.1), shared by the simulator and
view synthesis. Equations as restated in ``../shared/paper/equations.md``.

All functions broadcast over leading axes; vectors are unit length along the last axis.
"""

from __future__ import annotations

import numpy as np

from lightstage.core.sphere import normalize

#: The skin's index of refraction (air-oil interface) unless an asset says otherwise.
SKIN_ETA = 1.4


def dot(a, b) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def halfway(v, l) -> np.ndarray:
    """``h = normalize(v + l)``."""
    return normalize(v + l)


def fresnel(c, eta: float = SKIN_ETA) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a dielectric of index ``eta`` at ``c = v . h``."""
    c = np.clip(c, 1e-9, 1.0)
    g = np.sqrt(eta * eta - 1.0 + c * c)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def vgroove_g(n_dot_h, n_dot_v, n_dot_l, v_dot_h) -> np.ndarray:
    """V-groove shadowing and masking ``G = min(1, 2 (n.h)(n.v)/(v.h), 2 (n.h)(n.l)/(v.h))``."""
    inv = 2.0 * n_dot_h / np.maximum(v_dot_h, 1e-9)
    return np.clip(np.minimum(inv * n_dot_v, inv * n_dot_l), 0.0, 1.0)


def beckmann(n_dot_h, m) -> np.ndarray:
    """Beckmann microfacet distribution, normalised so that ``int D (n.h) dw_h = 1``."""
    c2 = np.clip(n_dot_h, 1e-6, 1.0) ** 2
    m2 = np.asarray(m) ** 2
    tan2 = (1.0 - c2) / c2
    return np.where(n_dot_h > 0, np.exp(-tan2 / m2) / (np.pi * m2 * c2 * c2), 0.0)


def specular_radiance(n, v, l, m, rho_s, eta: float = SKIN_ETA) -> np.ndarray:
    """Radiance reflected toward ``v`` by the specular lobe under unit irradiance at normal
    incidence from ``l`` (the capture's radiometric convention):
    ``rho_s D G F / (4 (n . v))`` for ``n.l > 0``, i.e. the BRDF times ``cos theta_i`` (eq. 8)."""
    h = halfway(v, l)
    n_dot_l = dot(n, l)
    n_dot_v = dot(n, v)
    n_dot_h = dot(n, h)
    v_dot_h = dot(v, h)
    G = vgroove_g(n_dot_h, n_dot_v, n_dot_l, v_dot_h)
    F = fresnel(v_dot_h, eta)
    D = beckmann(n_dot_h, m)
    value = rho_s * D * G * F / (4.0 * np.maximum(n_dot_v, 1e-4))
    return np.where((n_dot_l > 0) & (n_dot_v > 0), value, 0.0)
