"""Torrance-Sparrow microfacet reflection (paper section 4.1) over numpy arrays, shared by the
simulator, the analysis' references and view synthesis. Equations as restated in
``../shared/paper/equations.md``.

All functions broadcast over leading axes; vectors are unit length along the last axis. The
terms ``F``, ``G`` and ``D`` are defined once, in :mod:`lightstage.core.brdf_jit`; here they
are those same functions compiled as ufuncs, so numpy and numba code cannot disagree.
"""

from __future__ import annotations

import numpy as np
from numba import vectorize

from lightstage.core import brdf_jit
from lightstage.core.sphere import normalize

#: The skin's index of refraction (air-oil interface) unless an asset says otherwise.
SKIN_ETA = 1.4

_UFUNC = dict(cache=True, nopython=True)


def dot(a, b) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def halfway(v, l) -> np.ndarray:
    """``h = normalize(v + l)``."""
    return normalize(v + l)


# The terms over arrays: brdf_jit's scalar functions compiled as numpy ufuncs (they broadcast
# and take any float dtype; float32 inputs compute in float64).

@vectorize(**_UFUNC)
def fresnel(c, eta):
    """Unpolarised Fresnel reflectance (:func:`lightstage.core.brdf_jit.fresnel`)."""
    return brdf_jit.fresnel(c, eta)


@vectorize(**_UFUNC)
def vgroove_g(n_dot_h, n_dot_v, n_dot_l, v_dot_h):
    """V-groove shadowing and masking ``G`` (:func:`lightstage.core.brdf_jit.vgroove_g`)."""
    return brdf_jit.vgroove_g(n_dot_h, n_dot_v, n_dot_l, v_dot_h)


@vectorize(**_UFUNC)
def beckmann(n_dot_h, m):
    """Beckmann distribution ``D`` (:func:`lightstage.core.brdf_jit.beckmann`)."""
    return brdf_jit.beckmann(n_dot_h, m)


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
