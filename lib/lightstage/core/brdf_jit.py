"""Scalar Torrance-Sparrow terms compiled with numba, for the per-sample loops of the analysis
(:mod:`lightstage.analysis.kernels`) and the renderer (:mod:`lightstage.render.shading`).
The same formulas as :mod:`lightstage.core.brdf` (numpy), which the tests hold them to."""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def fresnel(c, eta):
    """Unpolarised Fresnel reflectance of a dielectric of index ``eta`` at ``c = v . h``."""
    c = min(max(c, 1e-9), 1.0)
    g = math.sqrt(eta * eta - 1.0 + c * c)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


@njit(cache=True)
def vgroove_g(nh, nv, nl, vh):
    """V-groove shadowing and masking ``min(1, 2 (n.h)(n.v)/(v.h), 2 (n.h)(n.l)/(v.h))``."""
    inv = 2.0 * nh / max(vh, 1e-9)
    return min(max(min(inv * nv, inv * nl), 0.0), 1.0)
