"""Compiled inner loops (numba) where vectorised numpy cannot stream data at memory speed.

Each kernel has a numpy twin in the module that calls it; ``make bench`` measures both.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(parallel=True, fastmath=True, cache=True)
def relight_pixels(functions, weights, out):
    """eq. 4 for every pixel and lighting: ``out[k, p, c] = sum_i functions[p, i, c] *
    weights[k, i, c]``, reading ``functions (P, n, 3)`` float32 exactly once (pixels in
    parallel, each pixel's lights in order)."""
    P, n, _ = functions.shape
    K = weights.shape[0]
    for p in numba.prange(P):
        acc = np.zeros((K, 3), np.float32)
        for i in range(n):
            r0 = functions[p, i, 0]
            r1 = functions[p, i, 1]
            r2 = functions[p, i, 2]
            for k in range(K):
                acc[k, 0] += r0 * weights[k, i, 0]
                acc[k, 1] += r1 * weights[k, i, 1]
                acc[k, 2] += r2 * weights[k, i, 2]
        for k in range(K):
            out[k, p, 0] = acc[k, 0]
            out[k, p, 1] = acc[k, 1]
            out[k, p, 2] = acc[k, 2]
