"""The orthonormal frame about a unit normal: pbrt-v4's ``Frame::FromZ``, the one place the
package completes a direction ``n`` to a right-handed frame ``(s, t, n)``.

The construction is Duff et al. 2017, "Building an Orthonormal Basis, Revisited" (JCGT 6(1)),
as pbrt-v4's ``CoordinateSystem``: with ``sign = copysign(1, n_z)``, ``a = -1 / (sign + n_z)``
and ``b = n_x n_y a``::

    s = (1 + sign n_x^2 a,  sign b,          -sign n_x)
    t = (b,                 sign + n_y^2 a,  -n_y)

No helper axis and no cross product: exact to rounding for every unit ``n`` (the only
discontinuity is the sign flip at ``n_z = 0``), and at ``n = +z`` the frame is the identity.
Everything that needs tangents of a normal (hemisphere and cone sampling, the lobe fit's
neighbouring normals, a texel's fallback tangent) takes them from here.

Two forms of the one formula: :func:`frame_from_z_scalar`, a numba function of three floats
for the kernels' per-sample loops, and :func:`frame_from_z`, over arrays ``(..., 3)``, which
runs that same scalar function over the rows (compiled, cached on disk).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = dict(cache=True, nogil=True)


@njit(**_JIT)
def frame_from_z_scalar(nx, ny, nz):
    """The tangents ``(s_x, s_y, s_z, t_x, t_y, t_z)`` of the unit normal ``(nx, ny, nz)``:
    ``(s, t, n)`` is right-handed and orthonormal (Duff et al. 2017; see the module)."""
    sign = math.copysign(1.0, nz)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return 1.0 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny


@njit(**_JIT)
def _frames(n, s, t):
    for i in range(n.shape[0]):
        s[i, 0], s[i, 1], s[i, 2], t[i, 0], t[i, 1], t[i, 2] = frame_from_z_scalar(
            n[i, 0], n[i, 1], n[i, 2])


def frame_from_z(n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(s, t, n)``, float64 ``(..., 3)`` each: unit tangents ``s, t`` completing each unit
    normal ``n (..., 3)`` to a right-handed orthonormal frame (``s x t = n``). A point given
    in the frame as ``(x, y, z)`` is ``x s + y t + z n`` in the frame of ``n``."""
    n = np.asarray(n, dtype=np.float64)
    flat = np.ascontiguousarray(n.reshape(-1, 3))
    s = np.empty_like(flat)
    t = np.empty_like(flat)
    _frames(flat, s, t)
    return s.reshape(n.shape), t.reshape(n.shape), n
