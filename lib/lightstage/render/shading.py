"""Resynthesis for a new view as an operator on the lighting (numba): the renderer's inner loop.

For a fixed view the relit value of a texel is linear in the light map ``Lbar``:
``value(t, c) = sum_l B[c, t, l] Lbar[l, c]``. :func:`resynthesis_operator` builds ``B`` once
per view (all the geometry, eqs. 6-7 and 9), :func:`relight_operator` relights with it (eq. 4):
a dome rotation or an exposure change at a fixed view costs one pass over ``B``, a new view
one build. For each texel seen from a new view ``vn`` the relit value under lighting ``k`` is

* diffuse: ``sum_l W[k, l] D_vn(l)``, ``D_vn`` being each sample's chromaticity shifted from
  the ramp at ``theta_r0`` to the ramp at ``theta_rn`` (eqs. 6-7, magnitude kept), as
  :func:`lightstage.viewsynth.shift_diffuse` does, but to first order in the change of ``f``:
  ``D_vn(l) = D(l) + (f_n - f_0) dD/df``. Since ``f_n - f_0 = (alpha0 - alpha1) cos_i
  (cos_rn - cos_r0)``, the relit diffuse is ``base + (alpha0 - alpha1) (cos_rn - cos_r0)
  slope`` with ``base`` and ``slope`` sums over the lights. On the simulator's skin, a 60-degree move's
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
def resynthesis_operator(D, S, lit, normal, v0, vn, alpha0, alpha1, shift, L, solid, lut, eta,
                         s_rgb, with_base, with_diffuse, with_specular, B):
    """The relighting of texels seen from ``vn`` as weights on the lighting: adds to
    ``B (3, T, n)`` (float32) so that ``value(t, c) = sum_l B[c, t, l] Lbar[l, c]`` for any
    light map ``Lbar (n, 3)`` (module docstring): the first-order chroma shift
    ``shift[t] dD/df c_i dOmega_l`` of the diffuse samples ``D (T, n, 3)`` (``shift``:
    :func:`shift_factor`; ``f`` of eq. 7 at ``v0`` from ``alpha0``, ``alpha1``), the base
    ``D dOmega_l`` when ``with_base``, and eq. 9's specular lobe of ``S (T, n)`` moved to
    ``l_p`` times the light colour ``s_rgb``. ``lit (T, n)`` is the shadow map;
    ``with_diffuse`` / ``with_specular`` leave a part out."""
    T, n = S.shape
    s0, s1, s2 = s_rgb[0], s_rgb[1], s_rgb[2]
    for t in numba.prange(T):
        nx, ny, nz = normal[t, 0], normal[t, 1], normal[t, 2]
        ax, ay, az = v0[t, 0], v0[t, 1], v0[t, 2]
        bx, by, bz = vn[t, 0], vn[t, 1], vn[t, 2]
        nv0 = nx * ax + ny * ay + nz * az
        nvn = nx * bx + ny * by + nz * bz
        cr0 = min(max(nv0, 0.0), 1.0)
        a0, a1, dz = alpha0[t], alpha1[t], shift[t]
        for l in range(n):
            # -- diffuse (eqs. 6-7): the base and the first-order shift of its chromaticity
            d0, d1, d2 = D[t, l, 0], D[t, l, 1], D[t, l, 2]
            if with_diffuse and with_base:
                B[0, t, l] += d0 * solid[l]
                B[1, t, l] += d1 * solid[l]
                B[2, t, l] += d2 * solid[l]
            m = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            ci = min(max(nx * L[l, 0] + ny * L[l, 1] + nz * L[l, 2], 0.0), 1.0)
            if with_diffuse and m > 0.0 and dz != 0.0:
                f0 = a0 * ci * cr0 + a1 * (1.0 - ci * cr0)              # eq. 7 at v0
                c0, c1, c2 = d0 / m, d1 / m, d2 / m
                cs = c0 * s0 + c1 * s1 + c2 * s2
                # |u| of eq. 6 at f0, from the observed chromaticity (see undo_ramp)
                r = -f0 * cs + np.sqrt(max(f0 * f0 * cs * cs + 1.0 + 2.0 * f0, 0.0))
                q = r * (1.0 + f0)
                if q > 1e-12:
                    # d(m c)/df = -m (s - c (c . s)) / (r (1 + f0)); times c_i = df/d(alpha-part)
                    g = -dz * ci * m / q * solid[l]
                    B[0, t, l] += g * (s0 - c0 * cs)
                    B[1, t, l] += g * (s1 - c1 * cs)
                    B[2, t, l] += g * (s2 - c2 * cs)
            # -- specular (eq. 9): sample q = l seen at l_p from vn
            sq = S[t, l]
            if not with_specular or sq <= 0.0 or nv0 <= 0.0 or nvn <= 0.0:
                continue
            if abs(ax - bx) + abs(ay - by) + abs(az - bz) < 1e-12:
                e = sq * solid[l]                    # the source view: the sample itself (eq. 4)
                B[0, t, l] += e * s0
                B[1, t, l] += e * s1
                B[2, t, l] += e * s2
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
            B[0, t, p] += e * s0
            B[1, t, p] += e * s1
            B[2, t, p] += e * s2


def shift_factor(normal, v0, vn, alpha0, alpha1) -> np.ndarray:
    """``(alpha0 - alpha1) (cos theta_rn - cos theta_r0)``: the change of eq. 7's ``f`` per
    unit ``cos theta_i``, which multiplies the diffuse slope term."""
    cr0 = np.clip(np.sum(normal * v0, axis=-1), 0.0, 1.0)
    crn = np.clip(np.sum(normal * vn, axis=-1), 0.0, 1.0)
    return (alpha0 - alpha1) * (crn - cr0)


#: :func:`relight_operator` builds ``B`` in texel chunks of at most this many bytes.
CHUNK_BYTES = 64 << 20


def operator_inputs(normal, v0, vn, alpha0, alpha1):
    """The per-texel arrays :func:`resynthesis_operator` takes, contiguous float64, with the
    chroma-shift factor (:func:`shift_factor`)."""
    f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
    normal, v0, vn, alpha0, alpha1 = map(f64, (normal, v0, vn, alpha0, alpha1))
    return normal, v0, vn, alpha0, alpha1, f64(shift_factor(normal, v0, vn, alpha0, alpha1))


def build_operator(D, S, lit, normal, v0, vn, alpha0, alpha1, basis: LightBasis, eta: float,
                   lut: np.ndarray | None = None, s_rgb=None, with_base: bool = True,
                   components=("diffuse", "specular")) -> np.ndarray:
    """``B (3, T, n)`` float32 of :func:`resynthesis_operator` for texels seen from ``vn``;
    ``components`` leaves out the diffuse (its base and shift) or the specular part."""
    from ..skin import WHITE
    T, n = len(S), len(basis)
    B = np.zeros((3, T, n), np.float32)
    if T == 0:
        return B
    s_rgb = np.asarray(WHITE if s_rgb is None else s_rgb, np.float64)
    normal, v0, vn, alpha0, alpha1, shift = operator_inputs(normal, v0, vn, alpha0, alpha1)
    resynthesis_operator(np.ascontiguousarray(D, np.float32), np.ascontiguousarray(S, np.float32),
                         np.ascontiguousarray(lit, np.bool_), normal, v0, vn, alpha0, alpha1,
                         shift, basis.directions, basis.solid_angles,
                         light_lookup(basis) if lut is None else lut, float(eta), s_rgb,
                         bool(with_base), "diffuse" in components, "specular" in components, B)
    return B


def relight_operator(B: np.ndarray, light_maps: np.ndarray) -> np.ndarray:
    """``(K, T, 3)`` float64: eq. 4 of the operator ``B`` (:func:`build_operator`) under
    light maps ``(K, n, 3)``: ``out[k, t, c] = sum_l B[c, t, l] Lbar[k, l, c]``, one float32
    matrix product per channel (BLAS: a pass over ``B`` at memory speed)."""
    n = B.shape[2]
    lm = np.asarray(light_maps, dtype=np.float32).reshape(-1, n, 3)
    out = np.empty((len(lm), B.shape[1], 3))
    for c in range(3):
        out[:, :, c] = (B[c] @ np.ascontiguousarray(lm[:, :, c].T)).T
    return out


def relight_resynthesized(D, S, lit, normal, v0, vn, alpha0, alpha1, basis: LightBasis,
                          light_maps: np.ndarray, eta: float, lut: np.ndarray | None = None,
                          s_rgb=None, with_base: bool = True,
                          components=("diffuse", "specular")) -> np.ndarray:
    """Relit values ``(K, T, 3)`` (float64) of texels seen from ``vn`` under light maps
    ``(K, n, 3)`` (mean radiance per cell): ``base + shift_factor * slope + specular`` (the
    module docstring), built and applied in texel chunks of :data:`CHUNK_BYTES` (the same
    values as one :func:`build_operator` of all the texels and :func:`relight_operator`)."""
    n = len(basis)
    light_maps = np.asarray(light_maps, dtype=np.float64).reshape(-1, n, 3)
    T = len(S)
    out = np.zeros((len(light_maps), T, 3))
    lut = light_lookup(basis) if lut is None else lut
    step = max(1, CHUNK_BYTES // (12 * n))
    for a in range(0, T, step):
        sl = slice(a, a + step)
        B = build_operator(D[sl], S[sl], lit[sl], normal[sl], v0[sl], vn[sl], alpha0[sl],
                           alpha1[sl], basis, eta, lut, s_rgb, with_base, components)
        out[:, sl] = relight_operator(B, light_maps)
    return out
