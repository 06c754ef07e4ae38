"""Resynthesis for a new view as operators on the lighting (numba): the renderer's inner loop.

For a fixed view the relit value of a texel is linear in the light map ``Lbar (n, 3)`` (mean
radiance per cell, eq. 4's weights ``W = Lbar dOmega``). For each texel seen from a new view
``vn`` it is

* diffuse: ``sum_l W[l] D_vn(l)``, ``D_vn`` being each sample's chromaticity shifted from
  the ramp at ``theta_r0`` to the ramp at ``theta_rn`` (eqs. 6-7, magnitude kept), as
  :func:`lightstage.render.viewsynth.shift_diffuse` does, but to first order in the change of ``f``:
  ``D_vn(l) = D(l) + (f_n - f_0) dD/df``. Since ``f_n - f_0 = (alpha0 - alpha1) cos_i
  (cos_rn - cos_r0)``, the relit diffuse is ``base + shift * slope`` with
  ``shift = (alpha0 - alpha1) (cos_rn - cos_r0)`` (:func:`shift_factor`, the only
  view-dependent factor) and ``slope = sum_l G[:, l] Lbar[l]``, ``G = dD/df c_i dOmega``
  (:func:`chroma_slope_operator`: per texel and light, independent of the view). On the
  simulator's skin, a 60-degree move's shift (2.7% of the relit diffuse) is reproduced to
  0.06% (L1; tests/render/test_render_shading.py);
* specular: eq. 9 integrated over the sphere by the change of variables ``l_p -> l_q`` (the
  reflection of ``vn`` about ``H`` maps the new lights onto the original ones): each original
  sample ``q`` with a specular part is visited once, its light ``l_p = 2 (H . vn) H - vn`` for
  ``H = normalize(v0 + l_q)`` found, and it adds ``S_q * ratio(eq. 9) * J * dOmega_q`` to
  the weight of ``Lbar(l_p)`` (times the light's colour), where ``J = dOmega_p / dOmega_q =
  (vn . H) / (v0 . H)`` and the cell of ``l_p`` comes from a lookup table; the shadow map at
  ``l_p`` keeps the lobe out of shadowed directions (4.4) (:func:`specular_operator`: per
  texel and view).

Both are matrices on the light map, so the renderer builds them once (the specular one per
view, the slope one per texel) and a dome turn or an exposure change costs a pass over them
(:func:`relight_specular`, :func:`relight_slope`). At ``vn = v0`` everything reduces to
``sum_l W[l] R(l)``: a source view is reproduced exactly.

Kept for later lightings, an operator is held reduced (:class:`ReducedOperator`, made by
:func:`reduce_operator`), so that its memory does not grow as texels x lights: its texels
in groups (runs of one compression tile, at most a chunk), each group's rows ``X (m, n)``
replaced by their leading right singular vectors ``V_g (r_g, n)`` (the group's lobes as a
function of the light: neighbouring texels' lobes move together, so a few directions hold
them) and per texel the coefficients ``U = X V_g^T (m, r_g)``. A lighting is then "lit" on
each group's directions once (``V_g Lbar``: ``r_g x n`` multiply-adds a group) and a texel
costs ``r_g`` multiply-adds per channel. The rank is the least that keeps the group's
discarded energy (squared Frobenius norm) within :data:`REDUCED_ERROR` squared of its whole,
at most :data:`REDUCED_RANK`; the reduction is the lighting-independent truncated SVD, so
under any light map ``L`` the relit error of a group is at most ``||X - U V_g|| ||L||``
(:attr:`ReducedOperator.error` holds the largest relative ``||X - U V_g|| / ||X||``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from lightstage.core.basis import LightBasis
from lightstage.core.brdf_jit import fresnel, vgroove_g
from lightstage.core.skin import WHITE
from lightstage.texture.compress import principal_axes

#: Cells per side of the octahedral direction -> light table (about 1.2e-5 sr a cell).
LUT_WIDTH = 1024
#: Rows of the table looked up together (:func:`light_lookup`).
LUT_BAND = 64


def octahedral_directions(width: int, rows: slice = slice(None)) -> np.ndarray:
    """Unit directions ``(width, width, 3)`` of the cell centres of an octahedral map (the
    inverse of :func:`_lookup`'s mapping: ``u = x / |d|_1``, ``v = z / |d|_1`` on the upper
    half, the lower half folded over the diagonals); ``rows``: a band of the map's rows."""
    c = (np.arange(width) + 0.5) / width * 2.0 - 1.0
    v, u = np.meshgrid(c[rows], c, indexing="ij")
    y = 1.0 - np.abs(u) - np.abs(v)
    lower = y < 0
    fu = np.where(lower, (1.0 - np.abs(v)) * np.where(u >= 0, 1.0, -1.0), u)
    fv = np.where(lower, (1.0 - np.abs(u)) * np.where(v >= 0, 1.0, -1.0), v)
    d = np.stack([fu, y, fv], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def light_lookup(basis: LightBasis, width: int = LUT_WIDTH) -> np.ndarray:
    """Nearest light of every cell of a ``width x width`` octahedral map (``int32``), for the
    kernel's direction -> cell lookups (no trigonometry per look-up). Made by bands of
    :data:`LUT_BAND` rows: the whole map's directions and their temporaries would be some
    150 MiB of float64 for a 4 MiB table."""
    lut = np.empty((width, width), np.int32)
    for r0 in range(0, width, LUT_BAND):
        band = slice(r0, min(r0 + LUT_BAND, width))
        lut[band] = basis.nearest(octahedral_directions(width, band))
    return lut


@numba.njit(cache=True, inline="always")
def _lookup(lut, x, y, z):
    """The table entry of direction ``(x, y, z)`` (any length): its octahedral map cell."""
    N = lut.shape[0]
    s = abs(x) + abs(y) + abs(z)
    u, v = x / s, z / s
    if y < 0.0:                                  # the lower half, folded over the diagonals
        su = 1.0 if u >= 0.0 else -1.0
        sv = 1.0 if v >= 0.0 else -1.0
        u, v = (1.0 - abs(v)) * su, (1.0 - abs(u)) * sv
    col = min(max(int((u + 1.0) * 0.5 * N), 0), N - 1)
    row = min(max(int((v + 1.0) * 0.5 * N), 0), N - 1)
    return lut[row, col]


@numba.njit(parallel=True, cache=True)
def chroma_slope_operator(D, normal, v0, alpha0, alpha1, L, solid, s_rgb, G):
    """``G (3, T, n)`` (float32): per texel and light the first-order change of the diffuse
    sample ``D (T, n, 3)`` with eq. 7's ``f``, ``dD/df c_i dOmega_l`` (``f`` at the texel's
    own view ``v0`` from ``alpha0``, ``alpha1``; ``s_rgb`` the light's colour). Independent
    of the new view, which only scales it (:func:`shift_factor`)."""
    T, n, _ = D.shape
    s0, s1, s2 = s_rgb[0], s_rgb[1], s_rgb[2]
    for t in numba.prange(T):
        nx, ny, nz = normal[t, 0], normal[t, 1], normal[t, 2]
        cr0 = min(max(nx * v0[t, 0] + ny * v0[t, 1] + nz * v0[t, 2], 0.0), 1.0)
        a0, a1 = alpha0[t], alpha1[t]
        for l in range(n):
            ci = min(nx * L[l, 0] + ny * L[l, 1] + nz * L[l, 2], 1.0)
            if ci <= 0.0:
                continue                                   # below the horizon: c_i = 0
            d0, d1, d2 = D[t, l, 0], D[t, l, 1], D[t, l, 2]
            m = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if m <= 0.0:
                continue
            f0 = a0 * ci * cr0 + a1 * (1.0 - ci * cr0)              # eq. 7 at v0
            c0, c1, c2 = d0 / m, d1 / m, d2 / m
            cs = c0 * s0 + c1 * s1 + c2 * s2
            # |u| of eq. 6 at f0, from the observed chromaticity (see undo_ramp)
            r = -f0 * cs + np.sqrt(max(f0 * f0 * cs * cs + 1.0 + 2.0 * f0, 0.0))
            q = r * (1.0 + f0)
            if q <= 1e-12:
                continue
            # d(m c)/df = -m (s - c (c . s)) / (r (1 + f0)); times c_i = df/d(alpha-part)
            g = -ci * m / q * solid[l]
            G[0, t, l] = g * (s0 - c0 * cs)
            G[1, t, l] = g * (s1 - c1 * cs)
            G[2, t, l] = g * (s2 - c2 * cs)


@numba.njit(parallel=True, cache=True)
def specular_operator(S, lit, normal, v0, vn, L, solid, lut, eta, Bs):
    """``Bs (T, n)`` (float32): per texel the weight of each light's ``Lbar`` in the specular
    part seen from ``vn`` (eq. 9 by the change of variables of the module docstring), for a
    white light (the light's colour multiplies it in :func:`relight_specular`). ``S (T, n)``
    the specular samples seen from ``v0``, ``lit (T, n)`` the shadow map."""
    T, n = S.shape
    for t in numba.prange(T):
        nx, ny, nz = normal[t, 0], normal[t, 1], normal[t, 2]
        ax, ay, az = v0[t, 0], v0[t, 1], v0[t, 2]
        bx, by, bz = vn[t, 0], vn[t, 1], vn[t, 2]
        nv0 = nx * ax + ny * ay + nz * az
        nvn = nx * bx + ny * by + nz * bz
        if nv0 <= 0.0 or nvn <= 0.0:
            continue
        same = abs(ax - bx) + abs(ay - by) + abs(az - bz) < 1e-12
        for l in range(n):
            sq = S[t, l]
            if sq <= 0.0:
                continue
            if same:                  # the source view: the sample itself (eq. 4)
                Bs[t, l] += sq * solid[l]
                continue
            lx, ly, lz = L[l, 0], L[l, 1], L[l, 2]
            n_lq = nx * lx + ny * ly + nz * lz
            if n_lq <= 0.0:
                continue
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
            if n_lp <= 0.0:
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
            Bs[t, p] += sq * ratio * (h_vn / h_v0) * solid[l]       # eq. 9 x J x dOmega_q


def shift_factor(normal, v0, vn, alpha0, alpha1) -> np.ndarray:
    """``(alpha0 - alpha1) (cos theta_rn - cos theta_r0)``: the change of eq. 7's ``f`` per
    unit ``cos theta_i``, which multiplies the diffuse slope term."""
    cr0 = np.clip(np.sum(normal * v0, axis=-1), 0.0, 1.0)
    crn = np.clip(np.sum(normal * vn, axis=-1), 0.0, 1.0)
    return (alpha0 - alpha1) * (crn - cr0)


#: :func:`relight_resynthesized` builds the operators in texel chunks of at most this many
#: bytes.
CHUNK_BYTES = 64 << 20


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.float64)


def build_slope(D, normal, v0, alpha0, alpha1, basis: LightBasis, s_rgb=None) -> np.ndarray:
    """``G (3, T, n)`` float32 of :func:`chroma_slope_operator` for diffuse samples
    ``D (T, n, 3)``."""
    G = np.zeros((3, len(D), len(basis)), np.float32)
    if len(D):
        chroma_slope_operator(np.ascontiguousarray(D, np.float32), _f64(normal), _f64(v0),
                              _f64(alpha0), _f64(alpha1), basis.directions, basis.solid_angles,
                              _f64(WHITE if s_rgb is None else s_rgb), G)
    return G


def build_specular(S, lit, normal, v0, vn, basis: LightBasis, eta: float,
                   lut: np.ndarray | None = None) -> np.ndarray:
    """``Bs (T, n)`` float32 of :func:`specular_operator` for specular samples ``S (T, n)``
    seen from ``v0``, moved to ``vn``."""
    Bs = np.zeros((len(S), len(basis)), np.float32)
    if len(S):
        specular_operator(np.ascontiguousarray(S, np.float32), np.ascontiguousarray(lit, np.bool_),
                          _f64(normal), _f64(v0), _f64(vn), basis.directions,
                          basis.solid_angles, light_lookup(basis) if lut is None else lut,
                          float(eta), Bs)
    return Bs


def _maps(light_maps, n) -> np.ndarray:
    return np.asarray(light_maps, dtype=np.float32).reshape(-1, n, 3)


def relight_slope(G, light_maps: np.ndarray) -> np.ndarray:
    """``slope (K, T, 3)`` float64 = ``sum_l G[c, t, l] Lbar[k, l, c]`` under light maps
    ``(K, n, 3)``: one float32 matrix product per channel (a pass over ``G``)."""
    T, n = G[0].shape
    lm = _maps(light_maps, n)
    out = np.empty((len(lm), T, 3))
    for c in range(3):
        out[:, :, c] = (G[c] @ np.ascontiguousarray(lm[:, :, c].T)).T
    return out


def relight_specular(Bs: np.ndarray, light_maps: np.ndarray, s_rgb=None) -> np.ndarray:
    """``(K, T, 3)`` float64: the specular part ``s_c sum_p Bs[t, p] Lbar[k, p, c]`` under
    light maps ``(K, n, 3)`` (one matrix product)."""
    lm = _maps(light_maps, Bs.shape[1])
    s_rgb = np.asarray(WHITE if s_rgb is None else s_rgb, np.float64)
    K, n = lm.shape[:2]
    out = np.asarray(Bs @ lm.transpose(1, 0, 2).reshape(n, K * 3)).reshape(Bs.shape[0], K, 3)
    return out.transpose(1, 0, 2).astype(np.float64) * s_rgb


def relight_resynthesized(D, S, lit, normal, v0, vn, alpha0, alpha1, basis: LightBasis,
                          light_maps: np.ndarray, eta: float, lut: np.ndarray | None = None,
                          s_rgb=None, with_base: bool = True,
                          components=("diffuse", "specular")) -> np.ndarray:
    """Relit values ``(K, T, 3)`` (float64) of texels seen from ``vn`` under light maps
    ``(K, n, 3)`` (mean radiance per cell): ``base + shift * slope + specular`` (the module
    docstring; ``with_base=False`` leaves the base out, ``components`` the diffuse or the
    specular part), with the operators built and applied in texel chunks of
    :data:`CHUNK_BYTES`."""
    n = len(basis)
    light_maps = np.asarray(light_maps, dtype=np.float64).reshape(-1, n, 3)
    T = len(S)
    out = np.zeros((len(light_maps), T, 3))
    lut = light_lookup(basis) if lut is None else lut
    step = max(1, CHUNK_BYTES // (16 * n))
    shift = shift_factor(_f64(normal), _f64(v0), _f64(vn), _f64(alpha0), _f64(alpha1))
    W = light_maps * basis.solid_angles[None, :, None]
    for a in range(0, T, step):
        sl = slice(a, a + step)
        if "diffuse" in components:
            G = build_slope(D[sl], normal[sl], v0[sl], alpha0[sl], alpha1[sl], basis, s_rgb)
            out[:, sl] += shift[sl, None] * relight_slope(G, light_maps)
            if with_base:
                out[:, sl] += np.einsum("tlc,klc->ktc", np.asarray(D[sl], np.float64), W)
        if "specular" in components:
            Bs = build_specular(S[sl], lit[sl], normal[sl], v0[sl], vn[sl], basis, eta, lut)
            out[:, sl] += relight_specular(Bs, light_maps, s_rgb)
    return out


# -- reduced operators (lighting-independent, memory texels x rank + groups x rank x lights) ------
#: The most singular directions a group of a reduced operator keeps (:func:`reduce_operator`):
#: the specular lobes, and the chroma-shift slopes (smooth in the light, and scaled by the
#: small :func:`shift_factor`, so that few directions are plenty).
REDUCED_RANK = 48
SLOPE_RANK = 16
#: A group keeps the fewest directions whose discarded part of its operator is at most this
#: fraction of the whole (Frobenius norm).
REDUCED_ERROR = 0.02
#: The randomised SVD's extra directions and power iterations (:func:`.compress.principal_axes`).
REDUCED_OVERSAMPLE = 8
REDUCED_ITERATIONS = 1


@dataclass
class ReducedOperator:
    """An operator on the lighting (``planes x T x n``: 1 for :func:`build_specular`'s, 3 for
    :func:`build_slope`'s channels) in reduced form (the module doc).

    groups:  ``(start, stop, V)`` per group of texels ``start:stop``: its orthonormal light
             directions ``V (r, n)`` float32, shared by the planes
    U:       ``(planes, T, R)`` float32 coefficients (a group's first ``r`` columns are used)
    error:   the largest relative discarded norm ``||X - U V|| / ||X||`` of a group
    """

    groups: list
    U: np.ndarray
    error: float

    @property
    def nbytes(self) -> int:
        return int(self.U.nbytes + sum(V.nbytes for _, _, V in self.groups))

    def dense(self) -> np.ndarray:
        """The operator it stands for, ``(planes, T, n)`` float32 (for checks)."""
        P, T, _ = self.U.shape
        n = self.groups[0][2].shape[1] if self.groups else 0
        out = np.zeros((P, T, n), np.float32)
        for a, b, V in self.groups:
            out[:, a:b] = self.U[:, a:b, :len(V)] @ V
        return out


def reduce_operator(op: np.ndarray, groups, rank: int = REDUCED_RANK,
                    tolerance: float = REDUCED_ERROR) -> ReducedOperator:
    """The :class:`ReducedOperator` of a dense operator ``op`` (``(T, n)`` or
    ``(planes, T, n)``) with its texels in ``groups`` (``(start, stop)`` runs covering
    ``range(T)``): per group the leading right singular vectors of its rows (all planes
    together) by a randomised SVD, truncated to the fewest holding all but ``tolerance``
    of the group's norm (at most ``rank``)."""
    planes = np.asarray(op, np.float32)
    planes = planes if planes.ndim == 3 else planes[None]
    P, T, n = planes.shape
    U = np.zeros((P, T, rank), np.float32)
    out, worst = [], 0.0
    for a, b in groups:
        X = planes[:, a:b].reshape(-1, n)
        total = float(np.einsum("ij,ij->", X, X, dtype=np.float64))
        if total <= 0.0:
            out.append((a, b, np.zeros((0, n), np.float32)))
            continue
        V = principal_axes(X, min(rank, n), REDUCED_OVERSAMPLE, REDUCED_ITERATIONS)
        C = X @ V.T                                              # (P m, rank)
        energy = np.einsum("ij,ij->j", C, C, dtype=np.float64)  # sigma_j^2, decreasing
        kept = np.cumsum(energy)
        r = int(np.searchsorted(kept, (1.0 - tolerance ** 2) * total)) + 1
        r = min(r, len(V))
        worst = max(worst, float(np.sqrt(max(total - kept[r - 1], 0.0) / total)))
        out.append((a, b, np.ascontiguousarray(V[:r])))
        U[:, a:b, :r] = C[:, :r].reshape(P, b - a, r)
    used = max([len(V) for _, _, V in out] + [1])
    return ReducedOperator(out, np.ascontiguousarray(U[:, :, :used]), worst)


def relight_reduced(op: ReducedOperator, light_map: np.ndarray, s_rgb=None) -> np.ndarray:
    """``(T, 3)`` float64 under one light map ``Lbar (n, 3)``: for a one-plane (specular)
    operator ``s_c sum_p op[t, p] Lbar[p, c]`` (:func:`relight_specular`), for a three-plane
    (slope) one ``sum_p op[c, t, p] Lbar[p, c]`` (:func:`relight_slope`). Each group's
    directions are lit once (``V Lbar``), then ``r`` multiply-adds a texel and channel."""
    lm = np.asarray(light_map, np.float32).reshape(-1, 3)
    P, T, _ = op.U.shape
    out = np.zeros((T, 3))
    for a, b, V in op.groups:
        if not len(V):
            continue
        lit = V @ lm                                           # (r, 3): the group lit once
        if P == 1:
            out[a:b] = op.U[0, a:b, :len(V)] @ lit
        else:
            for c in range(3):
                out[a:b, c] = op.U[c, a:b, :len(V)] @ lit[:, c]
    if P == 1:
        out *= np.asarray(WHITE if s_rgb is None else s_rgb, np.float64)
    return out
