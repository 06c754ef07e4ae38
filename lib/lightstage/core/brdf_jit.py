"""The Torrance-Sparrow terms (paper section 4.1), each defined once, here, as a scalar numba
function: the analysis kernels (:mod:`lightstage.analysis.kernels`) and the renderer's
operators (:mod:`lightstage.render.shading`) call them in their per-sample loops, and
:mod:`lightstage.core.brdf` compiles the same functions into numpy ufuncs (``numba.vectorize``)
for array code. One formula per term in the source; no numpy twin to keep in step.

Arguments are cosines between unit vectors (``n.h``, ``v.h``, ...), ``eta`` a relative index of
refraction, ``m`` the Beckmann roughness (the RMS microfacet slope). Division follows numpy's
rules (``error_model="numpy"``): no exception inside a kernel.
"""

from __future__ import annotations

import math

from numba import njit

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@njit(**_JIT)
def fresnel(c, eta):
    """Unpolarised Fresnel reflectance at ``c = cos`` of the angle of incidence (``v . h``) on
    a dielectric of relative index ``eta = n_2 / n_1`` (Cook and Torrance's form: ``g^2 = eta^2
    - 1 + c^2``, ``F = 1/2 ((g - c) / (g + c))^2 (1 + ((c (g + c) - 1) / (c (g - c) + 1))^2)``);
    1 under total internal reflection (``g^2 < 0``, only for ``eta < 1``)."""
    c = min(max(c, 1e-9), 1.0)
    g2 = eta * eta - 1.0 + c * c
    if g2 < 0.0:
        return 1.0
    g = math.sqrt(g2)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


@njit(**_JIT)
def vgroove_g(n_dot_h, n_dot_v, n_dot_l, v_dot_h):
    """V-groove shadowing and masking ``G = min(1, 2 (n.h)(n.v)/(v.h), 2 (n.h)(n.l)/(v.h))``,
    clipped at 0."""
    inv = 2.0 * n_dot_h / max(v_dot_h, 1e-9)
    return min(max(min(inv * n_dot_v, inv * n_dot_l), 0.0), 1.0)


@njit(**_JIT)
def beckmann(n_dot_h, m):
    """Beckmann microfacet distribution ``D = exp(-tan^2(theta_h) / m^2) / (pi m^2
    cos^4(theta_h))``, normalised so that ``int D (n.h) dw_h = 1``; 0 for ``n.h <= 0``."""
    if not n_dot_h > 0.0:
        return 0.0
    c2 = min(max(n_dot_h, 1e-6), 1.0) ** 2
    m2 = m * m
    tan2 = (1.0 - c2) / c2
    if tan2 > 700.0 * m2:     # exp(-tan2 / m2) below 1e-304: 0 (and no underflow flag raised)
        return 0.0
    return math.exp(-tan2 / m2) / (math.pi * m2 * c2 * c2)
