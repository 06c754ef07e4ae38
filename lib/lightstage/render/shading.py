"""Resynthesis and relighting fused, per texel (numba): the renderer's inner loop.

For each texel seen from a new view ``vn`` the relit value under lighting ``k`` is

* diffuse: ``sum_l W[k, l] D_vn(l)``, ``D_vn`` being each sample's chromaticity shifted from
  the ramp at ``theta_r0`` to the ramp at ``theta_rn`` (eqs. 6-7, magnitude kept), as
  :func:`lightstage.viewsynth.shift_diffuse` does, but to first order in the change of ``f``:
  ``D_vn(l) = D(l) + (f_n - f_0) dD/df``. Since ``f_n - f_0 = (alpha0 - alpha1) cos_i
  (cos_rn - cos_r0)``, the relit diffuse is ``base + (alpha0 - alpha1) (cos_rn - cos_r0)
  slope`` with ``base`` and ``slope`` sums over the lights that depend on the lighting only:
  after a camera move only that scalar changes. On the simulator's skin, a 60-degree move's
  shift (2.7% of the relit diffuse) is reproduced to 0.06% (L1; tests/test_render_shading.py);
* specular: eq. 9 integrated over the sphere by the change of variables ``l_p -> l_q`` (the
  reflection of ``vn`` about ``H`` maps the new lights onto the original ones): each original
  sample ``q`` with a specular part is visited once, its light ``l_p = 2 (H . vn) H - vn`` for
  ``H = normalize(v0 + l_q)`` found, and it adds
  ``S_q * ratio(eq. 9) * J * Lbar(l_p) * dOmega_q`` where ``J = dOmega_p / dOmega_q =
  (vn . H) / (v0 . H)`` and ``Lbar(l_p)`` is the lighting's mean radiance in the cell of
  ``l_p`` (a lookup table); the shadow map at ``l_p`` keeps the lobe out of shadowed directions
  (4.4). Only samples with a specular part are visited, so the cost follows the lobe's size.

At ``vn = v0`` both reduce to ``sum_l W[k, l] R(l)``: a source view is reproduced exactly.
"""

from __future__ import annotations

import numba
import numpy as np

from ..basis import LightBasis
from ..brdf_jit import fresnel, vgroove_g
from ..sphere import latlong_directions

LUT_WIDTH = 1024


def light_lookup(basis: LightBasis, width: int = LUT_WIDTH) -> np.ndarray:
    """Nearest light of every pixel of a ``width x width/2`` lat-long (``int32``), for the
    kernel's direction -> cell lookups."""
    d = latlong_directions(width, width // 2)
    return basis.nearest(d).astype(np.int32)


@numba.njit(cache=True, inline="always")
def _lookup(lut, x, y, z):
    W = lut.shape[1]
    H = lut.shape[0]
    theta = np.arctan2(x, z)
    if theta < 0:
        theta += 2 * np.pi
    u = 0.5 - theta / (2 * np.pi)
    u = u - np.floor(u)
    phi = np.arccos(min(max(y, -1.0), 1.0))
    col = min(int(u * W), W - 1)
    row = min(int(phi / np.pi * H), H - 1)
    return lut[row, col]


@numba.njit(parallel=True, cache=True)
def diffuse_terms(D, normal, v0, alpha0, alpha1, L, W, s_rgb, base, slope):
    """Per texel and lighting: ``base = sum_l W D_l`` and ``slope = sum_l W dD_l/df * c_i``
    (the first-order chroma shift, see :func:`relight_resynthesized`); both depend on the
    lighting, not on the new view."""
    T, n, _ = D.shape
    K = W.shape[0]
    s0, s1, s2 = s_rgb[0], s_rgb[1], s_rgb[2]
    for t in numba.prange(T):
        nx, ny, nz = normal[t, 0], normal[t, 1], normal[t, 2]
        cr0 = min(max(nx * v0[t, 0] + ny * v0[t, 1] + nz * v0[t, 2], 0.0), 1.0)
        a0 = alpha0[t]
        a1 = alpha1[t]
        acc = np.zeros((K, 3))
        sl = np.zeros((K, 3))
        for l in range(n):
            d0, d1, d2 = D[t, l, 0], D[t, l, 1], D[t, l, 2]
            for k in range(K):
                acc[k, 0] += W[k, l, 0] * d0
                acc[k, 1] += W[k, l, 1] * d1
                acc[k, 2] += W[k, l, 2] * d2
            m = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if m <= 0.0:
                continue
            ci = min(max(nx * L[l, 0] + ny * L[l, 1] + nz * L[l, 2], 0.0), 1.0)
            f0 = a0 * ci * cr0 + a1 * (1.0 - ci * cr0)              # eq. 7 at v0
            c0, c1, c2 = d0 / m, d1 / m, d2 / m
            cs = c0 * s0 + c1 * s1 + c2 * s2
            # |u| of eq. 6 at f0, from the observed chromaticity (see undo_ramp)
            r = -f0 * cs + np.sqrt(max(f0 * f0 * cs * cs + 1.0 + 2.0 * f0, 0.0))
            q = r * (1.0 + f0)
            if q <= 1e-12:
                continue
            # d(m c)/df = -m (s - c (c . s)) / (r (1 + f0)); times c_i = df/d(alpha-part)
            g = -ci * m / q
            g0, g1, g2 = g * (s0 - c0 * cs), g * (s1 - c1 * cs), g * (s2 - c2 * cs)
            for k in range(K):
                sl[k, 0] += W[k, l, 0] * g0
                sl[k, 1] += W[k, l, 1] * g1
                sl[k, 2] += W[k, l, 2] * g2
        for k in range(K):
            for c in range(3):
                base[k, t, c] = acc[k, c]
                slope[k, t, c] = sl[k, c]


@numba.njit(parallel=True, cache=True)
def specular_splat(S, lit, normal, v0, vn, L, Lbar, solid, lut, eta, s_rgb, out):
    """Per texel and lighting, the specular part seen from ``vn`` (module docstring), added to
    ``out (K, T, 3)``."""
    T, n = S.shape
    K = Lbar.shape[0]
    s0, s1, s2 = s_rgb[0], s_rgb[1], s_rgb[2]
    for t in numba.prange(T):
        nx, ny, nz = normal[t, 0], normal[t, 1], normal[t, 2]
        ax, ay, az = v0[t, 0], v0[t, 1], v0[t, 2]
        bx, by, bz = vn[t, 0], vn[t, 1], vn[t, 2]
        nv0 = nx * ax + ny * ay + nz * az
        nvn = nx * bx + ny * by + nz * bz
        if nv0 <= 0.0 or nvn <= 0.0:
            continue
        same = abs(ax - bx) + abs(ay - by) + abs(az - bz) < 1e-12
        acc = np.zeros((K, 3))
        for l in range(n):
            sq = S[t, l]
            if sq <= 0.0:
                continue
            if same:               # the source view: the sample itself (eq. 4)
                e = sq * solid[l]
                for k in range(K):
                    acc[k, 0] += e * s0 * Lbar[k, l, 0]
                    acc[k, 1] += e * s1 * Lbar[k, l, 1]
                    acc[k, 2] += e * s2 * Lbar[k, l, 2]
                continue
            lx, ly, lz = L[l, 0], L[l, 1], L[l, 2]
            hx, hy, hz = ax + lx, ay + ly, az + lz
            hn = np.sqrt(hx * hx + hy * hy + hz * hz)
            if hn < 1e-9:
                continue
            hx, hy, hz = hx / hn, hy / hn, hz / hn
            h_v0 = hx * ax + hy * ay + hz * az
            h_vn = hx * bx + hy * by + hz * bz
            if h_v0 <= 0.0 or h_vn <= 0.0:
                continue
            px, py, pz = 2 * h_vn * hx - bx, 2 * h_vn * hy - by, 2 * h_vn * hz - bz
            n_lp = nx * px + ny * py + nz * pz
            n_lq = nx * lx + ny * ly + nz * lz
            if n_lp <= 0.0 or n_lq <= 0.0:
                continue
            p = _lookup(lut, px, py, pz)
            if not lit[t, p]:
                continue
            nh = nx * hx + ny * hy + nz * hz
            g_old = vgroove_g(nh, nv0, n_lq, h_v0)
            if g_old <= 1e-6:
                continue
            g_new = vgroove_g(nh, nvn, n_lp, h_vn)
            ratio = (g_new * fresnel(h_vn, eta) * nv0) / (g_old * fresnel(h_v0, eta) * nvn)
            e = sq * ratio * (h_vn / h_v0) * solid[l]                 # eq. 9 x J x dOmega_q
            for k in range(K):
                acc[k, 0] += e * s0 * Lbar[k, p, 0]
                acc[k, 1] += e * s1 * Lbar[k, p, 1]
                acc[k, 2] += e * s2 * Lbar[k, p, 2]
        for k in range(K):
            out[k, t, 0] += acc[k, 0]
            out[k, t, 1] += acc[k, 1]
            out[k, t, 2] += acc[k, 2]


def shift_factor(normal, v0, vn, alpha0, alpha1) -> np.ndarray:
    """``(alpha0 - alpha1) (cos theta_rn - cos theta_r0)``: the change of eq. 7's ``f`` per
    unit ``cos theta_i``, which multiplies the diffuse slope term."""
    cr0 = np.clip(np.sum(normal * v0, axis=-1), 0.0, 1.0)
    crn = np.clip(np.sum(normal * vn, axis=-1), 0.0, 1.0)
    return (alpha0 - alpha1) * (crn - cr0)


def relight_resynthesized(D, S, lit, normal, v0, vn, alpha0, alpha1, basis: LightBasis,
                          light_maps: np.ndarray, eta: float, lut: np.ndarray | None = None,
                          s_rgb=None) -> np.ndarray:
    """Relit values ``(K, T, 3)`` of texels seen from ``vn`` under light maps ``(K, n, 3)``
    (mean radiance per cell): ``base + shift_factor * slope + specular`` (see
    :func:`diffuse_terms`, :func:`specular_splat`)."""
    from ..skin import WHITE
    light_maps = np.asarray(light_maps, dtype=np.float64).reshape(-1, len(basis), 3)
    K, T = len(light_maps), len(S)
    W = light_maps * basis.solid_angles[None, :, None]
    s_rgb = np.asarray(WHITE if s_rgb is None else s_rgb, np.float64)
    base = np.zeros((K, T, 3))
    slope = np.zeros((K, T, 3))
    out = np.zeros((K, T, 3))
    if T == 0:
        return out.astype(np.float32)
    normal = np.ascontiguousarray(normal, np.float64)
    v0 = np.ascontiguousarray(v0, np.float64)
    vn = np.ascontiguousarray(vn, np.float64)
    diffuse_terms(np.ascontiguousarray(D, np.float32), normal, v0,
                  np.ascontiguousarray(alpha0, np.float64), np.ascontiguousarray(alpha1, np.float64),
                  basis.directions, W, s_rgb, base, slope)
    specular_splat(np.ascontiguousarray(S, np.float32), np.ascontiguousarray(lit, np.bool_),
                   normal, v0, vn, basis.directions, light_maps, basis.solid_angles,
                   light_lookup(basis) if lut is None else lut, float(eta), s_rgb, out)
    out += base + shift_factor(normal, v0, vn, alpha0, alpha1)[None, :, None] * slope
    return out.astype(np.float32)
