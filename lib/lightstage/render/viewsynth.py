"""Reflectance functions for a new viewpoint (the paper's section 4.3, eq. 9, and 4.4).

Inputs per surface point: the separated diffuse ``D (n, 3)`` and specular ``S (n)`` parts of
its reflectance function (``S`` is the scalar along the light's unit chromaticity ``s``, so the
specular RGB is ``S s``), the normal ``n``, the chroma-ramp parameters ``alpha0, alpha1``, the
original view ``v0`` and the new view ``vn`` (unit vectors from the point toward the cameras),
the index of refraction ``eta`` and the per-light shadow map.

Specular: for each light ``l_p`` of the new function, ``H = normalize(vn + l_p)`` and
``l_q = 2 (H . v0) H - v0`` is the light that lit the same microfacets from ``v0``; then eq. 9::

    S_vn(l_p) = S_v0(l_q) G(vn, l_p, n) F(vn, l_p) (v0 . n) / (G(v0, l_q, n) F(v0, l_q) (vn . n))

with ``S_v0(l_q)`` interpolated from the samples (bilinear on the grid, wrapped in theta; inverse
distance over the nearest lights for scattered sets), done on the view-independent
microfacet form of the samples (fig. 12(e)). The shadow map keeps lobes out of
shadowed directions (4.4): ``S_vn(l_p) = 0`` where light ``p`` is shadowed.

Diffuse: each sample's chromaticity is shifted from the original view to the new one with the
fitted ramp (eqs. 6-7), "using the actual sample chromaticity in place of d0": undo the shift
of ``f(theta_i, theta_r0)``, apply that of ``f(theta_i, theta_rn)``; the magnitude is kept.

When ``vn == v0`` both transforms are the identity, so a source view is reproduced exactly.
"""

from __future__ import annotations

import numpy as np

from lightstage.core import brdf, skin
from lightstage.core.basis import LightBasis
from lightstage.core.sphere import TWO_PI, angles, normalize

#: Lights resynthesised together (bounds temporaries at points x batch).
BATCH = 256


def interpolate_functions(basis: LightBasis, values: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Values ``(P, n)`` of sampled functions at directions ``w (P, B, 3)``: bilinear in
    (theta, phi) between grid cell centres (wrapped in theta, clamped at the poles), or an
    inverse-distance blend of the 4 nearest lights of a scattered set. Returns ``(P, B)``."""
    P, B = w.shape[:2]
    if basis.grid:
        n_theta, n_phi = basis.grid
        theta, phi = angles(w)
        x = theta / TWO_PI * n_theta - 0.5
        y = np.clip(phi / np.pi * n_phi - 0.5, 0.0, n_phi - 1.0)
        x0 = np.floor(x).astype(np.int64)
        y0 = np.minimum(np.floor(y).astype(np.int64), n_phi - 2) if n_phi > 1 else np.zeros_like(x0)
        fx = x - x0
        fy = y - y0 if n_phi > 1 else np.zeros_like(y)
        j0, j1 = x0 % n_theta, (x0 + 1) % n_theta
        k0, k1 = y0, np.minimum(y0 + 1, n_phi - 1)
        rows = np.arange(P)[:, None]
        v00 = values[rows, k0 * n_theta + j0]
        v01 = values[rows, k0 * n_theta + j1]
        v10 = values[rows, k1 * n_theta + j0]
        v11 = values[rows, k1 * n_theta + j1]
        return ((1 - fy) * ((1 - fx) * v00 + fx * v01) + fy * ((1 - fx) * v10 + fx * v11))
    chord, idx = basis._tree.query(w.reshape(-1, 3), k=4)
    wt = 1.0 / np.maximum(chord, 1e-9)
    wt /= wt.sum(axis=1, keepdims=True)
    rows = np.repeat(np.arange(P), B)[:, None]
    return np.sum(values[rows, idx] * wt, axis=1).reshape(P, B)


def resynthesize_specular(S: np.ndarray, normals: np.ndarray, v0: np.ndarray, vn: np.ndarray,
                          basis: LightBasis, eta: float = brdf.SKIN_ETA,
                          lit: np.ndarray | None = None) -> np.ndarray:
    """The specular parts ``(P, n)`` seen from ``vn`` (eq. 9); ``lit (P, n)``: shadow map
    (True = lit), or None.

    As the paper does (fig. 12(e)), each sample is first made independent of the original view:
    ``P_q = S_v0(l_q) (v0 . n) / (G(v0, l_q, n) F(v0, l_q))`` is (up to a constant) the
    microfacet distribution at the halfway vector of ``v0`` and ``l_q``. ``P`` is smooth where
    ``S`` has the kink of ``G`` at grazing light, so it is ``P`` that is interpolated at
    ``l_q``, each sample weighted by its ``G`` (a sample seen through strong masking says
    little about ``P``): ``P(l_q) = interp(P G) / interp(G)``, exact at the samples. Then
    ``S_vn(l_p) = P(l_q) G(vn, l_p, n) F(vn, l_p) / (vn . n)``, which is eq. 9."""
    P, n = S.shape
    L = basis.directions
    nv0 = np.sum(normals * v0, axis=-1)[:, None]
    nvn = np.sum(normals * vn, axis=-1)[:, None]
    # the view-independent form of the original samples
    h0 = normalize(v0[:, None] + L[None])                                   # (P, n, 3)
    G0 = brdf.vgroove_g(np.sum(h0 * normals[:, None], -1), nv0, normals @ L.T,
                        np.sum(h0 * v0[:, None], -1))
    F0 = brdf.fresnel(np.sum(h0 * v0[:, None], -1), eta)
    above = ((normals @ L.T) > 0) & (nv0 > 0)
    # P_q G_q (what is interpolated, with G_q itself as the weight): S (v0 . n) / F
    weighted = np.where(above, S * np.maximum(nv0, 0) / np.maximum(F0, 1e-12), 0.0)
    G0 = np.where(above, G0, 0.0)
    out = np.zeros((P, n), np.float32)
    for start in range(0, n, BATCH):
        l_p = L[start:start + BATCH][None]                                   # (1, B, 3)
        H = normalize(vn[:, None] + l_p)                                     # (P, B, 3)
        h_v0 = np.sum(H * v0[:, None], axis=-1)
        l_q = 2.0 * h_v0[..., None] * H - v0[:, None]
        nh = np.sum(H * normals[:, None], axis=-1)
        n_lp = np.sum(normals[:, None] * l_p, axis=-1)
        h_vn = np.sum(H * vn[:, None], axis=-1)
        G_new = brdf.vgroove_g(nh, nvn, n_lp, h_vn)
        F_new = brdf.fresnel(h_vn, eta)
        weight = interpolate_functions(basis, G0, l_q)
        value = interpolate_functions(basis, weighted, l_q) / np.maximum(weight, 1e-12)
        ok = (n_lp > 0) & (weight > 1e-6) & (h_v0 > 0) & (nvn > 0)
        out[:, start:start + BATCH] = np.where(                             # eq. 9
            ok, value * G_new * F_new / np.maximum(nvn, 1e-6), 0.0)
    if lit is not None:
        out *= lit
    return out


def shift_diffuse(D: np.ndarray, normals: np.ndarray, v0: np.ndarray, vn: np.ndarray,
                  alpha0: np.ndarray, alpha1: np.ndarray, basis: LightBasis,
                  s: np.ndarray = skin.WHITE) -> np.ndarray:
    """The diffuse parts ``(P, n, 3)`` with each sample's chromaticity moved from the ramp at
    ``theta_r0`` to the ramp at ``theta_rn`` (eqs. 6-7; magnitudes kept)."""
    cos_i = np.clip(normals @ basis.directions.T, 0.0, 1.0)                  # (P, n)
    cos_r0 = np.clip(np.sum(normals * v0, axis=-1), 0.0, 1.0)[:, None]
    cos_rn = np.clip(np.sum(normals * vn, axis=-1), 0.0, 1.0)[:, None]
    a0, a1 = alpha0[:, None], alpha1[:, None]
    f0 = skin.ramp_f(a0, a1, cos_i, cos_r0)
    fn = skin.ramp_f(a0, a1, cos_i, cos_rn)
    magnitude = np.linalg.norm(D, axis=-1, keepdims=True)
    d0 = skin.undo_ramp(D, f0, s)                                            # eq. 6 undone
    moved = skin.diffuse_chromaticity(d0, fn, s)                             # eq. 6 at vn
    same = np.isclose(f0, fn)[..., None] | (magnitude == 0)
    return np.where(same, D, magnitude * moved).astype(np.float32)


def resynthesize(D, S, normals, v0, vn, alpha0, alpha1, basis: LightBasis,
                 eta: float = brdf.SKIN_ETA, lit=None) -> np.ndarray:
    """Full reflectance functions ``(P, n, 3)`` for the new view: shifted diffuse plus the
    eq. 9 specular along the white light's chromaticity."""
    diffuse = shift_diffuse(D, normals, v0, vn, alpha0, alpha1, basis)
    spec = resynthesize_specular(S, normals, v0, vn, basis, eta, lit)
    return diffuse + spec[..., None] * skin.WHITE.astype(np.float32)
