"""Lambertian lobes fitted to reflectance functions: the surface normal and albedo
(paper section 4.2, "fit a Lambertian lobe to the diffuse component, using a coarse-to-fine
direct search").

The lobe of normal ``n`` and scale ``k`` predicts ``y_i = k max(n . l_i, 0)`` for the value
``y_i`` the function has at light ``l_i`` (here the magnitude ``|D_i|`` of the diffuse part:
eq. 6's chromaticity ramp changes the colour of ``D`` with angle but not its length, so the
magnitude is Lambertian even where no single channel is). With per-sample weights ``w_i``
(the light's solid angle ``dOmega_i`` on the lit, valid lights: the fit is then a least-squares
fit over the sphere, independent of how densely the lights sample it), the best ``k`` for a
given ``n`` is closed-form, so the search is over ``n`` alone::

    k(n) = sum w y c / sum w c^2,      c_i = max(n . l_i, 0)
    E(n) = sum w y^2 - (sum w y c)^2 / sum w c^2

:func:`direct_search` maximises ``(sum w y c)^2 / sum w c^2`` over a Fibonacci set of
candidate normals for all functions at once (two matrix products ``(P, m) @ (m, K)``, on a
subset of the lights), then refines each function's best candidate with stencils of 8
neighbours at halving angular steps. :func:`polish` finishes in closed form: on the set of
lights the lobe faces (``n . l > 0``) the model is linear, ``y ~ b . l`` with ``b = k n``, and
one weighted least-squares solve per function (a 3x3 system) is a Gauss-Newton step of the
clamped model; two or three steps converge to the exact optimum of ``E`` near the search's
answer. A step is kept only where it lowers ``E``.

:func:`robust_fit` is the grey fallback of section 4.2's separation: where the diffuse colour
is too close to the light's for colour-space analysis, the lobe is fitted to the whole
function's magnitude by iteratively reweighted least squares with Tukey's biweight, so that
the specular highlight (bright outliers) and unflagged shadow (dark outliers) drop out.
"""

from __future__ import annotations

import numpy as np

from lightstage.analysis.separation import masked_quantile
from lightstage.core.frame import frame_from_z
from lightstage.core.sphere import fibonacci_directions, normalize

#: Unit (x, y, z) products used to assemble sum w l l^T as one matrix product.
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def lobe_objective(y: np.ndarray, w: np.ndarray, lights: np.ndarray, normal: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The residual ``E(n)`` and the best scale ``k(n)`` of each function's lobe.

    Parameters
    ----------
    y : (P, m) the values fitted (diffuse magnitudes); w : (P, m) weights (0 = unused).
    lights : (m, 3) unit light directions; normal : (P, 3) unit normals.

    Returns ``(E (P,), k (P,))``.
    """
    c = np.maximum(normal.astype(y.dtype) @ lights.T.astype(y.dtype), 0.0)
    wc = w * c
    num = np.sum(wc * y, axis=1, dtype=np.float64)
    den = np.sum(wc * c, axis=1, dtype=np.float64)
    total = np.sum(w * y * y, axis=1, dtype=np.float64)
    k = np.where(den > 0, np.maximum(num, 0.0) / np.maximum(den, 1e-300), 0.0)
    return total - k * num, k


def direct_search(y: np.ndarray, w: np.ndarray, lights: np.ndarray, views: np.ndarray, *,
                  candidates: int = 256, search_lights: int = 512,
                  steps_deg=(6.0, 3.0, 1.5), facing: float = -0.2,
                  rng_seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Coarse-to-fine direct search for each function's lobe normal.

    Parameters
    ----------
    y : (P, m) values fitted; w : (P, m) weights (0 = unused); lights : (m, 3).
    views : (P, 3) unit directions toward the camera: a visible surface faces the camera, so
        candidates with ``n . v < facing`` are not considered.
    candidates : size of the coarse Fibonacci set of normals over the sphere.
    search_lights : the coarse level uses at most this many lights (a fixed random subset),
        the refinement levels use all.
    steps_deg : angular steps of the refinement levels (8 neighbours each).
    rng_seed : seed of the light subset.

    Returns ``(normal (P, 3), k (P,))`` (``k`` None when ``steps_deg`` is empty: the coarse
    candidate only).
    """
    P, m = y.shape
    dtype = y.dtype
    L = lights.astype(dtype)
    # -- coarse: every function against every candidate, two matrix products
    N = fibonacci_directions(candidates).astype(dtype)                   # (K, 3)
    if m > search_lights:
        sub = np.sort(np.random.default_rng(rng_seed).choice(m, search_lights, replace=False))
    else:
        sub = slice(None)
    C = np.maximum(L[sub] @ N.T, 0.0)                                    # (ms, K)
    ws = w[:, sub]
    num = (ws * y[:, sub]) @ C                                            # (P, K)
    den = ws @ (C * C)
    score = np.where((num > 0) & (den > 0), num * num / np.maximum(den, 1e-30), 0.0)
    score[(views.astype(dtype) @ N.T) < facing] = -1.0
    normal = N[np.argmax(score, axis=1)].astype(np.float64)
    # -- refine: 8 neighbours at each step around the current best
    if not len(steps_deg):
        return normal, None
    return refine(y, w, lights, normal, steps_deg)


def polish(y: np.ndarray, w: np.ndarray, lights: np.ndarray, normal: np.ndarray,
           iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form Gauss-Newton steps of the clamped Lambertian lobe from ``normal``.

    Each step solves ``b = (sum w' l l^T)^-1 sum w' y l`` with ``w' = w [n . l > 0]`` (3x3 per
    function, assembled with matrix products), takes ``n = b / |b|``, and keeps the new
    normal only where it lowers ``E``. Functions with an ill-conditioned system (all lights
    in a line) keep their normal.

    Parameters: as :func:`lobe_objective`, plus the number of ``iterations``.
    Returns ``(normal (P, 3), k (P,))``.
    """
    dtype = y.dtype
    L = lights.astype(dtype)
    LL = np.stack([L[:, i] * L[:, j] for i, j in _PAIRS], axis=1)         # (m, 6)
    E, k = lobe_objective(y, w, lights, normal)
    normal = normal.copy()
    for _ in range(iterations):
        active = w * ((normal.astype(dtype) @ L.T) > 0)
        mom = (active @ LL).astype(np.float64)                             # (P, 6)
        rhs = ((active * y) @ L).astype(np.float64)                        # (P, 3)
        M = np.empty((len(y), 3, 3))
        for q, (i, j) in enumerate(_PAIRS):
            M[:, i, j] = M[:, j, i] = mom[:, q]
        trace = np.trace(M, axis1=1, axis2=2)
        ok = np.linalg.det(M) > 1e-9 * np.maximum(trace, 1e-300) ** 3
        b = np.zeros_like(rhs)
        if np.any(ok):
            b[ok] = np.linalg.solve(M[ok], rhs[ok][..., None])[..., 0]
        size = np.linalg.norm(b, axis=1)
        ok &= size > 0
        trial = np.where(ok[:, None], b / np.maximum(size, 1e-300)[:, None], normal)
        E_trial, k_trial = lobe_objective(y, w, lights, trial)
        better = ok & (E_trial < E)
        normal[better] = trial[better]
        E = np.where(better, E_trial, E)
        k = np.where(better, k_trial, k)
        if not np.any(better):
            break
    return normal, k


def robust_fit(y: np.ndarray, w: np.ndarray, lights: np.ndarray, views: np.ndarray,
               normal: np.ndarray, *, iterations: int = 8, tukey: float = 4.685,
               scale_floor: float = 0.01, step=None, kernels=None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust Lambertian lobe by iteratively reweighted least squares (the grey fallback).

    Starting from ``normal``, each iteration computes the residuals ``r = y - k max(n.l, 0)``
    of the weighted samples, a robust scale ``sigma = 1.4826 median |r|`` (at least
    ``scale_floor`` times the lobe's peak ``k``), Tukey biweights ``(1 - (r / (tukey sigma))^2)^2``
    (zero beyond ``tukey sigma``: specular highlights and stray shadow), and a refit by a
    short direct search around the current normal plus a closed-form step.

    Parameters: as :func:`polish`; ``views (P, 3)``; ``step(y, w, lights, normal)`` the refit
    returning ``(normal, k)`` (default: :func:`refine` at 2 and 1 degrees then one
    :func:`polish` step); ``kernels`` the compiled :mod:`.kernels` module for the
    reweighting, or None for numpy.
    Returns ``(normal (P, 3), k (P,), robust_weights (P, m))`` where the robust weights
    include ``w``.
    """
    dtype = y.dtype
    L = lights.astype(dtype)
    _, k = lobe_objective(y, w, lights, normal)
    rw = w
    for it in range(iterations):
        if kernels is not None:
            rw = kernels.tukey_weights(y, w, lights, normal, k, tukey, scale_floor)
        else:
            model = k.astype(dtype)[:, None] * np.maximum(normal.astype(dtype) @ L.T, 0.0)
            r = y - model
            sigma = 1.4826 * masked_quantile(np.abs(r), w > 0, 0.5)
            sigma = np.maximum(sigma, scale_floor * k).astype(dtype)
            u = np.clip(r / (tukey * np.maximum(sigma, 1e-30))[:, None], -1.0, 1.0)
            rw = w * ((1 - u * u) ** 2).astype(dtype)
        if step is None:
            normal, _ = refine(y, rw, lights, normal, steps_deg=(2.0, 1.0))
            normal, k = polish(y, rw, lights, normal, iterations=1)
        else:
            normal, k = step(y, rw, lights, normal)
    return normal, k, rw


def refine(y: np.ndarray, w: np.ndarray, lights: np.ndarray, normal: np.ndarray,
           steps_deg=(2.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """The refinement levels of :func:`direct_search` from each function's ``normal``: at each
    angular step, the best of the normal and its 8 neighbours ``cos(step) n + sin(step)
    (cos psi t1 + sin psi t2)``, ``psi`` in multiples of 45 degrees.

    Returns ``(normal (P, 3), k (P,))``."""
    P, m = y.shape
    dtype = y.dtype
    L = lights.astype(dtype)
    wy = w * y
    psi = np.arange(8) * (np.pi / 4)
    normal = normal.copy()
    for step in np.radians(np.asarray(steps_deg, dtype=np.float64)):
        t1, t2, _ = frame_from_z(normal)
        a = normal.astype(dtype) @ L.T
        b1 = t1.astype(dtype) @ L.T
        b2 = t2.astype(dtype) @ L.T
        c = np.maximum(a, 0.0)
        bn = np.sum(wy * c, axis=1, dtype=np.float64)
        bd = np.sum(w * c * c, axis=1, dtype=np.float64)
        best = np.where((bn > 0) & (bd > 0), bn ** 2 / np.maximum(bd, 1e-300), 0.0)
        choice = np.full(P, -1)
        cs, sn = np.cos(step), np.sin(step)
        for k, p in enumerate(psi):
            ck = np.maximum(cs * a + (sn * np.cos(p)) * b1 + (sn * np.sin(p)) * b2, 0.0)
            nk = np.sum(wy * ck, axis=1, dtype=np.float64)
            dk = np.sum(w * ck * ck, axis=1, dtype=np.float64)
            sk = np.where((nk > 0) & (dk > 0), nk ** 2 / np.maximum(dk, 1e-300), 0.0)
            better = sk > best
            best = np.where(better, sk, best)
            choice = np.where(better, k, choice)
        moved = choice >= 0
        if np.any(moved):
            p = psi[choice[moved]]
            normal[moved] = (cs * normal[moved] + sn * (np.cos(p)[:, None] * t1[moved]
                                                        + np.sin(p)[:, None] * t2[moved]))
        normal = normalize(normal)
    _, k = lobe_objective(y, w, lights, normal)
    return normal, k


def normal_uncertainty(E: np.ndarray, k: np.ndarray, w: np.ndarray, lights: np.ndarray,
                       normal: np.ndarray) -> np.ndarray:
    """The standard error ``(P,)`` in radians of each lobe's normal, from its fit.

    On the lights the lobe faces the model is linear, ``y ~ b . l`` with ``b = k n``, so the
    weighted least-squares covariance of ``b`` is ``s^2 M^-1`` with ``M = sum w l l^T`` and
    ``s^2 = E / (m_active - 3)`` the residual per light (noise, and whatever the lobe does not
    explain: a glare, an occluder, specular reflection left in ``D``). The normal's angular
    error is the part of ``b``'s error across ``n``: ``sqrt(tr(P M^-1 P) s^2) / k`` with
    ``P = I - n n^T``. Functions with fewer than 4 active lights or no lobe get ``pi``."""
    c = normal @ lights.T
    wa = np.where((w > 0) & (c > 0), w, 0.0).astype(np.float64)
    count = np.count_nonzero(wa, axis=1)
    prods = np.stack([lights[:, a] * lights[:, b] for a, b in _PAIRS], axis=1)   # (m, 6)
    s6 = wa @ prods                                                              # (P, 6)
    M = np.empty((len(w), 3, 3))
    for q, (a, b) in enumerate(_PAIRS):
        M[:, a, b] = M[:, b, a] = s6[:, q]
    ridge = 1e-12 * np.maximum(np.trace(M, axis1=1, axis2=2), 1e-300)
    M += ridge[:, None, None] * np.eye(3)
    Minv = np.linalg.inv(M)
    across = np.trace(Minv, axis1=1, axis2=2) - np.einsum("pi,pij,pj->p", normal, Minv, normal)
    s2 = np.clip(E, 0.0, None) / np.maximum(count - 3, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.sqrt(np.clip(across, 0.0, None) * s2) / k
    ok = (count >= 4) & (k > 0) & np.isfinite(sigma)
    return np.where(ok, np.minimum(sigma, np.pi), np.pi)


def offset_shift(y: np.ndarray, w: np.ndarray, lights: np.ndarray, normal: np.ndarray,
                 k: np.ndarray) -> np.ndarray:
    """The angle ``(P,)`` in radians by which an error common to all of a function's lights
    moves its lobe's normal, with that error as the function's values show it.

    :func:`normal_uncertainty` counts errors independent from light to light. An error
    shared by a pixel's lights (a dark level or black level taken off wrongly, noise clipped
    at zero, a glare or a separation error that lifts every light alike) does not average out
    over them: an offset ``c`` on every value the lobe faces moves ``b = k n`` by
    ``M^-1 u c`` (``u = sum w l``, ``M = sum w l l^T``), toward the lights' mean direction,
    and the residuals do not show it (the tilted lobe absorbs most of it). The offset is
    read from the function itself: ``y ~ b . l + c`` fitted by weighted least squares on the
    lights the lobe faces, and ``c^2`` less its own variance from the residuals (``s^2
    [M4^-1]_cc``, so that independent noise alone gives none on average). The angle is the
    part of the shift across ``n``: ``|P M^-1 u| sqrt(max(c^2 - var c, 0)) / k`` with ``P =
    I - n n^T``. Functions with fewer than 5 active lights or no lobe get 0."""
    c = normal @ lights.T
    wa = np.where((w > 0) & (c > 0), w, 0.0).astype(np.float64)
    count = np.count_nonzero(wa, axis=1)
    l4 = np.concatenate([lights, np.ones((len(lights), 1))], axis=1).astype(np.float64)
    pairs = [(a, b) for a in range(4) for b in range(a, 4)]
    s10 = wa @ np.stack([l4[:, a] * l4[:, b] for a, b in pairs], axis=1)         # (P, 10)
    M4 = np.empty((len(w), 4, 4))
    for q, (a, b) in enumerate(pairs):
        M4[:, a, b] = M4[:, b, a] = s10[:, q]
    ridge = 1e-12 * np.maximum(np.trace(M4, axis1=1, axis2=2), 1e-300)
    M4 += ridge[:, None, None] * np.eye(4)
    ya = np.where(wa > 0, y, 0.0)
    wy = wa * ya
    rhs = wy @ l4                                                                 # (P, 4)
    M4inv = np.linalg.inv(M4)
    fit = np.einsum("pij,pj->pi", M4inv, rhs)
    offset = fit[:, 3]
    # the residual variance of the four-term fit, and the offset's own variance from it
    total = np.sum(wy * ya, axis=1)
    s2 = np.clip(total - np.einsum("pi,pi->p", fit, rhs), 0.0, None) / np.maximum(count - 4, 1)
    shared = np.clip(offset ** 2 - s2 * M4inv[:, 3, 3], 0.0, None)
    # the three-term fit's sensitivity to an offset: M^-1 u, across the normal
    M = M4[:, :3, :3]
    u = M4[:, :3, 3]
    g = np.linalg.solve(M, u[..., None])[..., 0]
    g -= np.einsum("pi,pi->p", g, normal)[:, None] * normal
    with np.errstate(divide="ignore", invalid="ignore"):
        angle = np.linalg.norm(g, axis=1) * np.sqrt(shared) / k
    ok = (count >= 5) & (k > 0) & np.isfinite(angle)
    return np.where(ok, np.minimum(angle, np.pi), 0.0)
