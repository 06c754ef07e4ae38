"""Fitting the diffuse chromaticity ramp of eqs. 6-7 to a reflectance function (section 4.2).

Eq. 6 moves the diffuse chromaticity along the great circle through ``d0`` and the light's
chromaticity ``s``::

    d(c) = normalize(d0 + f (d0 - s)),   f = alpha0 c + alpha1 (1 - c),   c = cos(theta_i) cos(theta_r)

so a function's diffuse colours lie on one arc. Write ``d0 = cos(theta) s + sin(theta) u`` with
``u`` the unit hue direction perpendicular to ``s``; dividing eq. 6 by ``1 + f`` and writing
``g = f / (1 + f)``, the colour's position along the arc, as the tangent of its angle ``psi``
from ``s``, is::

    t(c) = tan(psi) = sin(theta) / (cos(theta) - g(c))

Each observed value ``R_i`` gives ``t_i = (R_i . u) / (R_i . s)`` at ``c_i`` (its component off the
arc is noise to eq. 6). The fit minimises ``sum_i omega_i cos^4(psi_i) (t_i - t(c_i))^2`` over
``(theta, alpha0, alpha1)`` (``cos^4`` makes it, to first order, the least-squares fit of the
angles ``psi``, with no arctangent per value); the weights ``omega_i`` carry the shadow map and
down-weight values near the mirror direction (specular highlights are the light's colour and
pull ``t`` toward 0).

**Fast evaluation.** ``t(c)`` is smooth on ``[0, 1]``, so a candidate's model is represented by
its values at the ``K + 1`` Chebyshev nodes (its interpolant of degree ``K`` in ``x = 2c - 1``):
with the per-function moments ``mu_k = sum omega' T_k(x_i)`` (``k <= 2K``) and
``nu_k = sum omega' t_i T_k(x_i)``, the residual of a candidate with Chebyshev coefficients
``a`` is ``sum omega' t^2 - 2 a . nu + a^T M a`` with ``M_jk = (mu_{j+k} + mu_{|j-k|}) / 2``:
the values are visited once, and every candidate of the searches costs ``O(K^2)`` per
function whatever the number of lights. ``theta`` (and in :func:`solve` ``alpha1``) is solved
for each candidate by Gauss-Newton (the model is nearly linear in both).

**What the data determine.** To first order ``psi(c) ~ theta (1 + f(c))``: scaling ``theta`` by
``k`` and ``1 + alpha`` by ``1 / k`` leaves the arc almost unchanged (a change of ``alpha0`` by
0.04 moves the colours by a few 1e-6). The data fix the ramp's level and slope (``alpha1`` and
the colour at normal incidence) well; they fix ``alpha0`` (equivalently how saturated ``d0`` is
beyond the most saturated colour seen) only through eq. 6's small curvature, i.e. only from
values entirely free of specular reflection, with very little noise. The fit therefore runs
in two stages:

1. :func:`fit_slope` with ``alpha0`` held (at the paper's typical 0): a coarse direct search
   over ``alpha1`` then Gauss-Newton, on all lit values, the specular ones down-weighted;
2. :func:`fit_gauge`: a coarse-to-fine direct search over ``alpha0`` (``alpha1`` and ``theta``
   solved for each candidate along the near-degenerate valley) on the values that a fitted
   Torrance-Sparrow lobe predicts to be free of specular reflection, scoring
   ``n_eff RSS / RSS_0 + (alpha0 / sigma_prior)^2`` (``RSS_0`` the residual at ``alpha0 = 0``):
   where the data resolve ``alpha0`` it moves there, where noise or too few values leave it
   undetermined it stays near 0.

Then :func:`fit_slope` once more with ``alpha0`` at its final value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightstage.core.sphere import normalize

#: Degree of the Chebyshev interpolant of a candidate ramp.
DEGREE = 8
#: Bounds of the ramp parameters (1 + f must stay positive).
ALPHA_MIN, ALPHA_MAX = -0.9, 1.0


def _nodes(degree: int = DEGREE) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev points of the first kind ``c_j`` (mapped to [0, 1]) and the matrix ``Q``
    taking values at them to Chebyshev coefficients."""
    N = degree + 1
    j = np.arange(N)
    x = np.cos(np.pi * (j + 0.5) / N)
    T = np.cos(np.outer(np.arange(N), np.arccos(x)))                     # T[k, j] = T_k(x_j)
    Q = (2.0 / N) * T
    Q[0] *= 0.5
    return 0.5 * (x + 1.0), Q


_NODES_C, _Q = _nodes()


@dataclass
class RampMoments:
    """Per-function sufficient statistics of the ramp fit (see the module docstring)."""

    M: np.ndarray          # (P, K+1, K+1)  sum omega T_j T_k
    nu: np.ndarray         # (P, K+1)       sum omega (t - t_ref) T_k
    tau: np.ndarray        # (P,)           sum omega (t - t_ref)^2
    psi_ref: np.ndarray    # (P,)           weighted mean of t (the reference subtracted)
    weight: np.ndarray     # (P,)           sum omega
    n_eff: np.ndarray      # (P,)           Kish's effective sample count
    c_span: np.ndarray     # (P,)           weighted spread of c (2 standard deviations)
    _nodal: tuple | None = None

    @classmethod
    def of(cls, psi: np.ndarray, c: np.ndarray, omega: np.ndarray, degree: int = DEGREE
           ) -> "RampMoments":
        """Moments of samples ``psi`` (the arc coordinates ``t``), ``c, omega (P, m)``
        (``omega`` including the ``cos^4`` factor; 0: unused)."""
        omega = omega.astype(np.float64)
        psi = psi.astype(np.float64)
        W = omega.sum(axis=1)
        Wsafe = np.maximum(W, 1e-300)
        psi_ref = (omega * psi).sum(axis=1) / Wsafe
        dpsi = psi - psi_ref[:, None]
        x = 2.0 * np.clip(c.astype(np.float64), 0.0, 1.0) - 1.0
        K = degree
        mu = np.empty((len(psi), 2 * K + 1))
        nu = np.empty((len(psi), K + 1))
        t_prev, t = np.ones_like(x), x
        wp = omega * dpsi
        mu[:, 0] = W
        nu[:, 0] = wp.sum(axis=1)
        for k in range(1, 2 * K + 1):
            mu[:, k] = (omega * t).sum(axis=1)
            if k <= K:
                nu[:, k] = (wp * t).sum(axis=1)
            t_prev, t = t, 2.0 * x * t - t_prev
        tau = (wp * dpsi).sum(axis=1)
        n_eff = W * W / np.maximum((omega * omega).sum(axis=1), 1e-300)
        cm = (omega * c).sum(axis=1) / Wsafe
        cv = (omega * (c - cm[:, None]) ** 2).sum(axis=1) / Wsafe
        return cls.from_raw(mu, nu, tau, psi_ref, W, n_eff, 2.0 * np.sqrt(np.maximum(cv, 0.0)))

    def take(self, index) -> "RampMoments":
        """The moments of the functions ``index``."""
        return RampMoments(self.M[index], self.nu[index], self.tau[index],
                           self.psi_ref[index], self.weight[index], self.n_eff[index],
                           self.c_span[index])

    @classmethod
    def from_raw(cls, mu, nu, tau, psi_ref, weight, n_eff, c_span) -> "RampMoments":
        """From the Chebyshev moments ``mu (P, 2K+1)`` and the rest (see the attributes)."""
        K = nu.shape[1] - 1
        j = np.arange(K + 1)
        M = 0.5 * (mu[:, j[:, None] + j[None, :]] + mu[:, np.abs(j[:, None] - j[None, :])])
        return cls(M, nu, tau, psi_ref, weight, n_eff, c_span)


def _nodal(mom: "RampMoments"):
    """The moments in nodal form ``(Q^T M Q, Q^T nu)`` (cached on the object)."""
    if mom._nodal is None:
        mom._nodal = (np.ascontiguousarray(_Q.T @ mom.M @ _Q),
                      np.ascontiguousarray((mom.nu @ _Q)))
    return mom._nodal


def ramp_coordinate(theta, g):
    """``t = sin(theta) / (cos(theta) - g)`` and ``dt / dtheta``, ``dt / dg``."""
    ct, st = np.cos(theta), np.sin(theta)
    den = np.maximum(ct - g, 1e-6)
    t = st / den
    return t, (1.0 - g * ct) / (den * den), st / (den * den)


def _g_nodes(alpha0, alpha1):
    """``g = f / (1 + f)`` at the Chebyshev nodes, shape ``alpha.shape + (K+1,)``."""
    f = alpha0[..., None] * _NODES_C + alpha1[..., None] * (1.0 - _NODES_C)
    return f / np.maximum(1.0 + f, 1e-6)


def residual(mom: RampMoments, theta, alpha0, alpha1, iterations: int = 3, kernels=None):
    """Solve ``theta`` by Gauss-Newton for each candidate and return ``(theta, RSS)``.

    ``theta, alpha0, alpha1`` have shape ``(P, C)`` (C candidates per function);
    ``kernels``: the compiled :mod:`.kernels` module to use, or None for numpy."""
    if kernels is not None:
        Mn, nun = _nodal(mom)
        shape = np.broadcast_shapes(np.shape(theta), np.shape(alpha0), np.shape(alpha1))
        _, th, rss = kernels.ramp_solve(
            Mn, nun, mom.tau, mom.psi_ref, _NODES_C,
            np.ascontiguousarray(np.broadcast_to(alpha0, shape), dtype=np.float64),
            np.ascontiguousarray(np.broadcast_to(alpha1, shape), dtype=np.float64),
            np.ascontiguousarray(np.broadcast_to(theta, shape), dtype=np.float64),
            iterations, False, ALPHA_MIN, ALPHA_MAX, np.zeros(len(mom.tau)), 0.0)
        return th, rss
    g = _g_nodes(alpha0, alpha1)                                           # (P, C, N)
    th = theta[..., None]
    ref = mom.psi_ref[:, None, None]
    for _ in range(iterations):
        psi, dpsi, _ = ramp_coordinate(th, g)
        a = (psi - ref) @ _Q.T                                             # (P, C, N)
        b = dpsi @ _Q.T
        Ma = a @ mom.M
        Mb = b @ mom.M
        num = (b @ mom.nu[:, :, None])[..., 0] - np.sum(b * Ma, axis=-1)
        den = np.sum(b * Mb, axis=-1)
        step = np.where(den > 0, num / np.maximum(den, 1e-300), 0.0)
        th = th + np.clip(step, -0.2, 0.2)[..., None]
    psi, _, _ = ramp_coordinate(th, g)
    a = (psi - ref) @ _Q.T
    Ma = a @ mom.M
    rss = (mom.tau[:, None] - 2.0 * (a @ mom.nu[:, :, None])[..., 0]
           + np.sum(a * Ma, axis=-1))
    return th[..., 0], np.maximum(rss, 0.0)


def solve(mom: RampMoments, alpha0, alpha1, theta, iterations: int = 4, kernels=None,
          prior_weight=None, prior_mean: float = 0.0):
    """Gauss-Newton on ``(theta, alpha1)`` with ``alpha0`` held, for every candidate.

    ``alpha0, alpha1, theta`` have shape ``(P, C)``; returns ``(alpha1, theta, rss)`` of that
    shape. The model is nearly linear in both (module docstring), so a few steps from a
    nearby start converge; steps are limited to 0.2 in each and ``alpha1`` to its bounds.
    ``prior_weight (P,)``: adds ``prior_weight (alpha1 - prior_mean)^2`` to the residual
    minimised (``rss`` returned without it). ``kernels``: the compiled :mod:`.kernels` module
    to use, or None for numpy."""
    P = len(mom.tau)
    lam = np.zeros(P) if prior_weight is None else np.asarray(prior_weight, dtype=np.float64)
    if kernels is not None:
        Mn, nun = _nodal(mom)
        shape = np.broadcast_shapes(np.shape(theta), np.shape(alpha0), np.shape(alpha1))
        return kernels.ramp_solve(
            Mn, nun, mom.tau, mom.psi_ref, _NODES_C,
            np.ascontiguousarray(np.broadcast_to(alpha0, shape), dtype=np.float64),
            np.ascontiguousarray(np.broadcast_to(alpha1, shape), dtype=np.float64),
            np.ascontiguousarray(np.broadcast_to(theta, shape), dtype=np.float64),
            iterations, True, ALPHA_MIN, ALPHA_MAX, lam, float(prior_mean))
    alpha0 = np.asarray(alpha0, dtype=np.float64)
    a1 = np.array(alpha1, dtype=np.float64)
    th = np.array(theta, dtype=np.float64)
    ref = mom.psi_ref[:, None, None]
    one_minus_c = 1.0 - _NODES_C
    for _ in range(iterations):
        f = alpha0[..., None] * _NODES_C + a1[..., None] * one_minus_c
        opf = np.maximum(1.0 + f, 1e-6)
        g = f / opf
        psi, d_theta, d_g = ramp_coordinate(th[..., None], g)
        d_alpha1 = d_g / (opf * opf) * one_minus_c
        a = (psi - ref) @ _Q.T
        b1 = d_theta @ _Q.T
        b2 = d_alpha1 @ _Q.T
        Ma = a @ mom.M
        Mb1 = b1 @ mom.M
        Mb2 = b2 @ mom.M
        g1 = (b1 @ mom.nu[:, :, None])[..., 0] - np.sum(b1 * Ma, axis=-1)
        g2 = (b2 @ mom.nu[:, :, None])[..., 0] - np.sum(b2 * Ma, axis=-1)
        h11 = np.sum(b1 * Mb1, axis=-1)
        h12 = np.sum(b1 * Mb2, axis=-1)
        h22 = np.sum(b2 * Mb2, axis=-1) + lam[:, None]
        g2 = g2 - lam[:, None] * (a1 - prior_mean)
        det = h11 * h22 - h12 * h12
        ok = det > 1e-12 * np.maximum(h11 * h22, 1e-300)
        safe = np.where(ok, det, 1.0)
        s1 = np.where(ok, (h22 * g1 - h12 * g2) / safe,
                      np.where(h11 > 0, g1 / np.maximum(h11, 1e-300), 0.0))
        s2 = np.where(ok, (h11 * g2 - h12 * g1) / safe, 0.0)
        th = th + np.clip(s1, -0.2, 0.2)
        a1 = np.clip(a1 + np.clip(s2, -0.2, 0.2), ALPHA_MIN, ALPHA_MAX)
    th, rss = residual(mom, th, alpha0, a1, iterations=0)
    return a1, th, rss


def _pick(score, *arrays):
    best = np.argmin(score, axis=1)
    rows = np.arange(len(best))
    return tuple(a[rows, best] for a in arrays) + (score[rows, best],)


def fit_slope(mom: RampMoments, alpha0: np.ndarray, theta: np.ndarray,
              alpha1: np.ndarray | None = None, *, coarse: int = 9,
              iterations: int = 4, prior_mean: float = -0.25, prior_sigma: float = 0.35,
              kernels=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``alpha1`` and ``theta`` with ``alpha0`` held: a coarse direct search over ``alpha1``
    (``coarse`` values over ``[ALPHA_MIN, 0.7]``, ``theta`` solved for each), then
    Gauss-Newton on both (:func:`solve`), then Gauss-Newton again with a weak prior on
    ``alpha1`` scaled like a chi-square (``n_eff RSS / RSS_min + ((alpha1 - mean) / sigma)^2``):
    where noise leaves the ramp's slope undetermined (few values, a short range of ``c``) it
    keeps ``alpha1`` and with it ``d0`` from running off along the slope; with clean data
    (``RSS_min`` ~ 0) it changes nothing.

    Parameters
    ----------
    mom : the moments of the values fitted.
    alpha0 : (P,) held fixed.
    theta : (P,) starting angle of ``d0`` from ``s``.
    alpha1 : (P,) a starting value instead of the coarse search (None: search).
    iterations : Gauss-Newton steps.
    prior_mean, prior_sigma : the prior on ``alpha1`` (skin desaturates toward grazing angles:
        alpha1 < 0, the paper, section 4.1).
    kernels : the compiled :mod:`.kernels` module to use, or None for numpy.

    Returns ``(alpha1, theta, rss)``, each ``(P,)``.
    """
    P = len(alpha0)
    if alpha1 is None:
        grid = np.broadcast_to(np.linspace(ALPHA_MIN + 0.05, 0.7, coarse), (P, coarse))
        a0 = np.broadcast_to(alpha0[:, None], grid.shape)
        th, rss = residual(mom, np.broadcast_to(theta[:, None], grid.shape), a0, grid, 4,
                           kernels)
        alpha1, theta, _ = _pick(rss, grid, th)
    a1, th, rss = solve(mom, alpha0[:, None], alpha1[:, None], theta[:, None], iterations,
                        kernels)
    rss_min = np.maximum(rss[:, 0], 1e-300)
    lam = rss_min / (np.maximum(mom.n_eff, 1.0) * prior_sigma ** 2)
    a1, th, rss = solve(mom, alpha0[:, None], a1, th, 3, kernels, lam, prior_mean)
    return a1[:, 0], th[:, 0], rss[:, 0]


def valley(alpha1, alpha0_from, alpha0_to):
    """``alpha1`` moved along the near-degenerate direction: ``(1 + alpha)`` scales together."""
    return (1.0 + alpha1) * (1.0 + alpha0_to) / (1.0 + alpha0_from) - 1.0


def fit_gauge(mom: RampMoments, alpha1: np.ndarray, theta: np.ndarray, *,
              prior_sigma: float = 0.05, span: float = 0.2, coarse: int = 9,
              levels: int = 5, min_samples: float = 20.0, kernels=None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coarse-to-fine direct search over ``alpha0`` (stage 2 of the fit), ``alpha1`` and
    ``theta`` solved for each candidate by Gauss-Newton from the :func:`valley` start.

    The score of a candidate is ``n_eff RSS / RSS_0 + (alpha0 / prior_sigma)^2`` with ``RSS_0``
    the residual at ``alpha0 = 0``: a chi-square with the noise estimated at the held gauge,
    plus the prior (the paper: alpha0 is typically near 0). Where the values resolve eq. 6's
    curvature the data term dominates; where noise hides it the prior keeps ``alpha0`` small.

    Parameters
    ----------
    mom : moments of the values free of specular reflection.
    alpha1, theta : (P,) the stage-1 answer at ``alpha0 = 0``.
    prior_sigma : width of the prior on ``alpha0``.
    span, coarse : the first level tries ``coarse`` values over ``[-span, span]``; each later
        level tries 4 neighbours at half the previous spacing.
    levels : number of levels.
    min_samples : functions with fewer effective samples keep ``alpha0 = 0``.
    kernels : the compiled :mod:`.kernels` module to use, or None for numpy.

    Returns ``(alpha0, alpha1, theta)``, each ``(P,)``; ``alpha1`` and ``theta`` from these
    values (the caller may refit them on more values).
    """
    P = len(alpha1)
    alpha0 = np.zeros(P)
    alpha1 = np.array(alpha1, dtype=np.float64)
    theta = np.array(theta, dtype=np.float64)
    idx = np.flatnonzero(mom.n_eff >= min_samples)
    if len(idx) == 0:
        return alpha0, alpha1, theta
    sub = mom.take(idx)
    Q = len(idx)
    zero = np.zeros((Q, 1))
    a1_0, th_0, rss0 = solve(sub, zero, alpha1[idx, None], theta[idx, None], 3, kernels)
    rss0 = np.maximum(rss0[:, 0], 1e-14 * np.maximum(sub.weight, 1e-300))
    scale = sub.n_eff / rss0
    cand = np.broadcast_to(np.linspace(-span, span, coarse), (Q, coarse))
    spacing = 2.0 * span / (coarse - 1)
    a0c = np.zeros(Q)
    a1c = thc = best_score = None           # the best so far, from the first level on
    for level in range(levels + 1):
        if level:
            spacing *= 0.5
            cand = np.clip(a0c[:, None] + spacing * np.array([-2.0, -1.0, 1.0, 2.0]), -0.5, 0.5)
        a1, th, rss = solve(sub, cand, valley(a1_0, 0.0, cand),
                            np.broadcast_to(th_0, cand.shape), 3, kernels)
        score = scale[:, None] * rss + (cand / prior_sigma) ** 2
        if level:
            # keep the current best unless a neighbour beats it
            score = np.concatenate([best_score[:, None], score], axis=1)
            cand = np.concatenate([a0c[:, None], cand], axis=1)
            a1 = np.concatenate([a1c[:, None], a1], axis=1)
            th = np.concatenate([thc[:, None], th], axis=1)
        a0c, a1c, thc, best_score = _pick(score, cand, a1, th)
    alpha0[idx], alpha1[idx], theta[idx] = a0c, a1c, thc
    return alpha0, alpha1, theta


def hue_axis(R: np.ndarray, omega: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Unit direction ``u (P, 3)`` perpendicular to ``s`` toward each function's colours
    (specular reflection, along ``s``, does not change it)."""
    perp = R - (R @ s)[..., None] * s
    u = np.einsum("pm,pmc->pc", omega.astype(R.dtype), perp).astype(np.float64)
    return normalize(u - (u @ s)[:, None] * s)


def arc_coordinates(R: np.ndarray, u: np.ndarray, s: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The arc coordinate ``t = tan(psi) = (R . u) / (R . s)`` of each value ``(P, m)`` and the
    weight factor ``cos^4(psi)`` that makes a least-squares fit of ``t`` one of ``psi``."""
    R = R.astype(np.float64)
    along_s = R @ s
    along_u = np.einsum("pmc,pc->pm", R, u)
    safe = np.where(along_s > 1e-30, along_s, 1.0)
    t = np.where(along_s > 1e-30, along_u / safe, 0.0)
    cos2 = along_s * along_s / np.maximum(along_s * along_s + along_u * along_u, 1e-300)
    return t, np.where(along_s > 1e-30, cos2 * cos2, 0.0)


def base_chromaticity(theta: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``d0 = cos(theta) s + sin(theta) u`` (P, 3)."""
    return normalize(np.cos(theta)[:, None] * s + np.sin(theta)[:, None] * u)
