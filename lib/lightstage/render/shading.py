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
  reflection of ``vn`` about ``H`` maps the new lights onto the original ones): each sample
  ``q`` of the texel's lobe (:func:`lobe_samples`: the samples above :data:`LOBE_FLOOR` of
  its largest, scaled to keep its sum; made once per texel, independent of the view) is
  visited once, its light ``l_p = 2 (H . vn) H - vn`` for
  ``H = normalize(v0 + l_q)`` found, and it adds ``S_q * ratio(eq. 9) * J * dOmega_q`` to
  the weight of ``Lbar(l_p)`` (times the light's colour), where ``J = dOmega_p / dOmega_q =
  (vn . H) / (v0 . H)`` and the cell of ``l_p`` comes from a lookup table; the shadow map at
  ``l_p`` keeps the lobe out of shadowed directions (4.4) (:func:`specular_entries`: per
  texel and view).

Both are matrices on the light map, so the renderer builds them once (the specular one per
view, the slope one per texel) and a dome turn costs a pass over them (:func:`entry_sums`;
the slopes by :meth:`SlopeBank.relight`, :func:`relight_reduced` of many reduced operators
at once), the parts then added into the blend by :func:`blend_source` and
:func:`blend_resynthesized`. At ``vn = v0`` everything reduces to ``sum_l W[l] R(l)`` on
the lobes (with a floor of 0, every positive sample: a source view is reproduced exactly;
the renderer relights a layer's own view straight from its coefficients anyway).

Both are kept on cells of merged lights (:class:`LightCells`) and relit by the cells' mean
radiance: the specular one on 2 x 2 lights of the paper's grid (:data:`LOBE_CELL_DEGREES`;
the lobe moved light by light, its shadow maps read at each light, its weights summed per
cell), the slope one on 4 x 4 from the diffuse samples pooled onto the cells
(:data:`SLOPE_CELL_DEGREES`).

The specular operator is kept as its entries (:class:`SparseOperator`, made by
:func:`moved_lobes` from the texels' kept :class:`Lobes`, or by :func:`sparse_specular` from
their samples): a texel's row is nonzero only on the cells its moved lobe lands
on, each once, its weight a 16-bit code against the texel's largest (within 1/131070 of
it). Its memory is 4 bytes an entry, about 130 of the 512 cells on skin (its lobe covers
some 330 of 2048 lights), and it is exact up to those codes. The kernel
(:func:`specular_entries`) gathers a texel's lobe samples (kept as a :class:`SparseOperator`
on the lights too, 4 bytes a sample) and moves them in a branch-free loop
(:func:`_moved_lobe`) that vectorises.

The slope operator is smooth in the light and scaled by the small :func:`shift_factor`, so it
is held reduced (:class:`ReducedOperator`, made by :func:`reduce_operator`): its texels in
groups (runs of one compression tile, at most a chunk), each group's rows ``X (m, n)``
replaced by their leading right singular vectors ``V_g (r_g, n)`` and per texel the
coefficients ``U = X V_g^T (m, r_g)``. A lighting is then "lit" on each group's directions
once (``V_g Lbar``: ``r_g x n`` multiply-adds a group) and a texel costs ``r_g``
multiply-adds per channel. The rank is the least that keeps the group's discarded energy
(squared Frobenius norm) within :data:`REDUCED_ERROR` squared of its whole, at most the rank
asked for; the reduction is the lighting-independent truncated SVD, so under any light map
``L`` the relit error of a group is at most ``||X - U V_g|| ||L||``
(:attr:`ReducedOperator.error` holds the largest relative ``||X - U V_g|| / ||X||``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from lightstage.core.basis import LightBasis, pool_cells
from lightstage.core.brdf_jit import fresnel, vgroove_g
from lightstage.core.skin import WHITE
from lightstage.texture.compress import pack_shadow_bits, principal_axes

#: Cells per side of the octahedral direction -> light table (about 2e-5 sr a cell: on the
#: paper's grid 97% of looked-up lights are the nearest, the others within 0.41 degrees of
#: it; tests/render/test_render_shading.py).
LUT_WIDTH = 768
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
    """Nearest light of every cell of a ``width x width`` octahedral map (``uint16``; ``int32``
    past 65536 lights: half the table the kernels read at every sample), for the
    kernel's direction -> cell lookups (no trigonometry per look-up). Made by bands of
    :data:`LUT_BAND` rows: the whole map's directions and their temporaries would be some
    150 MiB of float64 for a 4 MiB table."""
    lut = np.empty((width, width), np.uint16 if len(basis) <= 1 << 16 else np.int32)
    for r0 in range(0, width, LUT_BAND):
        band = slice(r0, min(r0 + LUT_BAND, width))
        lut[band] = basis.nearest(octahedral_directions(width, band))
    return lut


@numba.njit(cache=True, inline="always", error_model="numpy")
def _cell(x, y, z, N):
    """The flat index ``row * N + col`` of direction ``(x, y, z)`` (any length) in an
    ``N x N`` octahedral map (:func:`octahedral_directions` inverts it), branch-free so
    that a loop over directions vectorises."""
    s = abs(x) + abs(y) + abs(z)
    u, v = x / s, z / s
    lower = y < 0.0                              # the lower half, folded over the diagonals
    fu = (1.0 - abs(v)) * (1.0 if u >= 0.0 else -1.0)
    fv = (1.0 - abs(u)) * (1.0 if v >= 0.0 else -1.0)
    u = fu if lower else u
    v = fv if lower else v
    col = min(max(np.int32((u + 1.0) * 0.5 * N), 0), N - 1)
    row = min(max(np.int32((v + 1.0) * 0.5 * N), 0), N - 1)
    return row * N + col


@numba.njit(cache=True, inline="always")
def _lookup(lut, x, y, z):
    """The table entry of direction ``(x, y, z)`` (any length): its octahedral map cell."""
    N = lut.shape[0]
    c = _cell(x, y, z, N)
    return lut[c // N, c % N]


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


@numba.njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def _half_vector(lx, ly, lz, ax, ay, az):
    """``H = normalize(v0 + l_q)`` in float32 (the half vector of the samples' own view)."""
    hx, hy, hz = ax + lx, ay + ly, az + lz
    inv = np.float32(1.0) / np.sqrt(hx * hx + hy * hy + hz * hz + np.float32(1e-30))
    return hx * inv, hy * inv, hz * inv


@numba.njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def _old_view_terms(nx, ny, nz, lx, ly, lz, hx, hy, hz, ax, ay, az, nv0, eta):
    """What eq. 9 divides a sample seen from ``v0`` by: ``G(v0, l_q) F(H . v0) (H . v0)``
    (the V-groove term and Fresnel of the old view, and the Jacobian's denominator), 0
    where the sample has no specular part to move (``n . l_q``, ``H . v0`` or ``G`` not
    positive)."""
    n_lq = nx * lx + ny * ly + nz * lz
    h_v0 = hx * ax + hy * ay + hz * az
    nh = nx * hx + ny * hy + nz * hz
    g_old = vgroove_g(nh, nv0, n_lq, h_v0)
    ok = (n_lq > 0.0) & (h_v0 > 0.0) & (g_old > 1e-6)
    return max(g_old, 1e-6) * fresnel(h_v0, eta) * max(h_v0, 1e-9) if ok else 0.0


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def _moved_lobe(lx, ly, lz, w0, nx, ny, nz, ax, ay, az, bx, by, bz, eta, N, cell, weight, c,
                folded):
    """:func:`specular_entries`' inner loop over one texel's ``c`` lobe samples, their
    directions ``l_q = (lx, ly, lz)[:c]`` and weights ``w0[:c]`` gathered (``S_q dOmega_q``,
    or with ``folded`` that divided by :func:`_old_view_terms` already, as
    :func:`lobe_samples` keeps it for the renderer): each one's weight on the light map
    (eq. 9 x J x dOmega_q; 0 where it has none) into ``weight[:c]`` and the octahedral map
    cell of its light ``l_p`` into ``cell[:c]``. Contiguous and branch-free (the geometry in
    float32, the shared Fresnel and V-groove terms in float64), so that it vectorises;
    ``weight`` must not be ``w0``: an array that may alias another keeps LLVM from
    vectorising the loop (it then runs 3 to 4 times slower)."""
    nv0 = nx * ax + ny * ay + nz * az
    nvn = nx * bx + ny * by + nz * bz
    scale = nv0 / nvn
    for j in range(c):
        hx, hy, hz = _half_vector(lx[j], ly[j], lz[j], ax, ay, az)
        h_vn = hx * bx + hy * by + hz * bz
        two = np.float32(2.0) * h_vn
        px, py, pz = two * hx - bx, two * hy - by, two * hz - bz    # l_p = 2 (H . vn) H - vn
        n_lp = nx * px + ny * py + nz * pz
        nh = nx * hx + ny * hy + nz * hz
        g_new = vgroove_g(nh, nvn, n_lp, h_vn)
        if folded:
            old = 1.0
        else:
            old = _old_view_terms(nx, ny, nz, lx[j], ly[j], lz[j], hx, hy, hz, ax, ay, az,
                                  nv0, eta)
        ok = (h_vn > 0.0) & (n_lp > 0.0) & (old > 0.0)
        # eq. 9 x J x dOmega_q
        w = w0[j] * g_new * fresnel(h_vn, eta) * scale * h_vn / max(old, 1e-30)
        weight[j] = w if ok else 0.0
        cell[j] = _cell(px, py, pz, N)


@numba.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def _lobe_sums(S, solid, floor, largest, count, total, kept):
    """Per texel of ``S (T, n)``: its largest sample into ``largest``, how many samples its
    lobe keeps (:func:`lobe_samples`: positive and at least ``floor`` times the largest) into
    ``count``, and over its positive samples and its kept ones the sums of ``S_q dOmega_q``
    (``solid (n,)`` float32) into ``total`` and ``kept`` (float64). Branch-free passes, so
    that they vectorise."""
    T, n = S.shape
    zero = np.float32(0.0)
    for t in numba.prange(T):
        top = zero
        for l in range(n):
            top = max(top, S[t, l])
        largest[t] = top
        at_least = np.float32(floor) * top
        c = 0
        whole = 0.0                                # float64 sums: the gain to 1e-7
        part = 0.0
        for l in range(n):
            v = S[t, l] * solid[l]
            keep = (S[t, l] > zero) & (S[t, l] >= at_least)
            c += np.int64(keep)
            whole += np.float64(max(v, zero))
            part += np.float64(v if keep else zero)
        count[t] = c
        total[t] = whole
        kept[t] = part


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _lobe_fill(S, solid, floor, largest, start, total, kept, index, code, scale, normal, v0, L,
               eta, folded):
    """:func:`lobe_samples`' entries from :func:`_lobe_sums`' largest samples and sums:
    texel ``t``'s kept
    samples ``S_q dOmega_q``, scaled by its positive sum over its kept sum (with ``folded``
    divided by :func:`_old_view_terms` of its ``normal`` and ``v0 (T, 3)``, the lights ``L
    (n, 3)`` float32 and ``eta``), as 16-bit codes against its largest (``scale[t]`` the
    weight of code 1)."""
    T, n = S.shape
    for t in numba.prange(T):
        at_least = np.float32(floor) * largest[t]
        gain = total[t] / kept[t] if kept[t] > 0.0 else 0.0
        a = start[t]
        c = start[t + 1] - a
        value = np.empty(c)
        k = 0
        for l in range(n):
            if S[t, l] > 0.0 and S[t, l] >= at_least:
                index[a + k] = l
                value[k] = np.float64(S[t, l] * solid[l]) * gain
                k += 1
        if folded:                                 # over the old view's terms, gathered
            nx, ny, nz = (np.float32(normal[t, 0]), np.float32(normal[t, 1]),
                          np.float32(normal[t, 2]))
            ax, ay, az = np.float32(v0[t, 0]), np.float32(v0[t, 1]), np.float32(v0[t, 2])
            nv0 = nx * ax + ny * ay + nz * az
            lx, ly, lz = np.empty(c, np.float32), np.empty(c, np.float32), np.empty(c, np.float32)
            for j in range(c):
                q = index[a + j]
                lx[j], ly[j], lz[j] = L[q, 0], L[q, 1], L[q, 2]
            for j in range(c):                     # branch-free: it vectorises
                hx, hy, hz = _half_vector(lx[j], ly[j], lz[j], ax, ay, az)
                old = _old_view_terms(nx, ny, nz, lx[j], ly[j], lz[j], hx, hy, hz, ax, ay, az,
                                      nv0, eta)
                value[j] = value[j] / old if old > 0.0 else 0.0
        best = 0.0
        for j in range(c):
            best = max(best, value[j])
        step = best / CODE_MAX
        scale[t] = step
        inv = 1.0 / step if step > 0.0 else 0.0
        for j in range(c):
            code[a + j] = min(int(value[j] * inv + 0.5), CODE_MAX)


def lobe_samples(S, solid: np.ndarray, floor: float | None = None, normal=None, v0=None,
                 directions=None, eta: float | None = None) -> "Lobes":
    """The specular lobe that eq. 9 moves, per texel: its samples ``S_q dOmega_q`` (``S (T,
    n)`` the specular samples seen from ``v0``, ``solid (n,)`` the lights' solid angles) at
    least ``floor`` (default :data:`LOBE_FLOOR`) times the texel's largest, scaled so that
    they keep the texel's positive sum, as :class:`Lobes` on the lights. With the texels'
    ``normal`` and ``v0 (T, 3)``, the lights' ``directions (n, 3)`` and ``eta``, folded:
    each divided by the old view's terms of eq. 9. It does not depend on the new view, so the
    renderer keeps it per texel for every view (:meth:`lightstage.render.renderer.
    FaceAsset.lobes`)."""
    S = np.ascontiguousarray(S, np.float32)
    T, n = S.shape
    if n > CODE_MAX + 1:
        raise ValueError(f"a sparse operator indexes at most {CODE_MAX + 1} lights, not {n}")
    floor = LOBE_FLOOR if floor is None else float(floor)
    solid = np.ascontiguousarray(solid, np.float32)
    folded = normal is not None
    if folded:
        normal, v0 = _f64(normal), _f64(v0)
        L = np.ascontiguousarray(directions, np.float32)
    else:
        normal = v0 = np.zeros((T, 3))
        L = np.zeros((n, 3), np.float32)
    count, largest = np.zeros(T, np.int64), np.zeros(T, np.float32)
    total, kept = np.zeros(T), np.zeros(T)
    if T:
        _lobe_sums(S, solid, floor, largest, count, total, kept)
    start = np.zeros(T + 1, np.int64)
    np.cumsum(count, out=start[1:])
    index = np.empty(start[-1], np.uint16)
    code = np.empty(start[-1], np.uint16)
    scale = np.zeros(T, np.float32)
    if T:
        _lobe_fill(S, solid, floor, largest, start, total, kept, index, code, scale, normal,
                   v0, L, float(eta or 0.0), folded)
    return Lobes(start, index, code, scale, n, folded)


@numba.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def specular_entries(start, index, code, scale, rows, bits, normal, v0, vn, L, lut, eta, cells,
                     n_cells, cell, weight, count, top, folded=False):
    """The specular part seen from ``vn`` as entries on the light map (eq. 9 by the change
    of variables of the module docstring), for a white light: texel ``t``'s are the cells
    ``cell[t, :count[t]]`` (each once) with weights ``weight[t, :count[t]]`` of their
    ``Lbar``, ``top[t]`` the largest. Texel ``t``'s lobe is row ``rows[t]`` of the lobe
    samples ``(start, index, code, scale)`` (a :class:`SparseOperator` made by
    :func:`lobe_samples`: lights ``l_q`` and ``S_q dOmega_q``, or with ``folded`` that over
    the old view's terms, :func:`_old_view_terms`); ``bits (T, ceil(n / 32))``
    uint32: the texels' packed shadow maps (light ``p`` lit where bit ``p % 32`` of word
    ``p // 32`` is set); ``cells (n,)`` int32: the cell (of ``n_cells``) each light's
    weight goes to (:class:`LightCells`; ``arange(n)``: the lights themselves); ``cell``,
    ``weight`` ``(T, >= lobe size)`` int32 / float32, ``count (T,)`` int32 and ``top (T,)``
    float32, written. The samples are gathered, moved by :func:`_moved_lobe`
    (vectorised), their lights looked up, the shadowed ones left out (4.4; at the light,
    before any merging) and the weights of a cell summed."""
    T = len(rows)
    N = lut.shape[0]
    flat = lut.ravel()
    for t in numba.prange(T):
        count[t] = 0
        top[t] = 0.0
        nx, ny, nz = np.float32(normal[t, 0]), np.float32(normal[t, 1]), np.float32(normal[t, 2])
        ax, ay, az = np.float32(v0[t, 0]), np.float32(v0[t, 1]), np.float32(v0[t, 2])
        bx, by, bz = np.float32(vn[t, 0]), np.float32(vn[t, 1]), np.float32(vn[t, 2])
        if nx * ax + ny * ay + nz * az <= 0.0 or nx * bx + ny * by + nz * bz <= 0.0:
            continue
        same = (abs(v0[t, 0] - vn[t, 0]) + abs(v0[t, 1] - vn[t, 1])
                + abs(v0[t, 2] - vn[t, 2])) < 1e-12
        r = rows[t]
        a = start[r]
        c = start[r + 1] - a
        step = scale[r]
        g = np.empty((4, c), np.float32)           # l_q and S_q dOmega_q, gathered
        lights = np.empty(c, np.int32)
        for j in range(c):
            q = np.int32(index[a + j])
            lights[j] = q
            g[0, j] = L[q, 0]
            g[1, j] = L[q, 1]
            g[2, j] = L[q, 2]
            g[3, j] = np.float32(code[a + j]) * step
        w = np.empty(c, np.float32)                # distinct from g: so that it vectorises
        same = same and not folded
        if same:                                   # the source view: the samples (eq. 4)
            for j in range(c):
                w[j] = g[3, j]
        else:                                      # lights[j] becomes l_p's table cell
            _moved_lobe(g[0], g[1], g[2], g[3], nx, ny, nz, ax, ay, az, bx, by, bz, eta, N,
                        lights, w, c, folded)
        acc = np.zeros(n_cells, np.float32)
        for j in range(c):                         # the light of l_p, if lit (4.4), its cell
            p = lights[j] if same else flat[lights[j]]
            lit = np.float32(1.0) if same else np.float32((bits[t, p >> 5] >> (p & 31)) & 1)
            acc[cells[p]] += w[j] * lit
        k = 0
        best = np.float32(0.0)
        for q in range(n_cells):                   # the cells it lands on, in order
            if acc[q] > 0.0:
                cell[t, k] = q
                weight[t, k] = acc[q]
                best = max(best, acc[q])
                k += 1
        count[t] = k
        top[t] = best


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _pack(cell, weight, start, scale, index, code):
    """The merged entries into the operator's arrays: 16-bit codes of ``weight / scale``."""
    for t in numba.prange(len(scale)):
        a = start[t]
        inv = 1.0 / scale[t] if scale[t] > 0.0 else 0.0
        for k in range(start[t + 1] - a):
            index[a + k] = cell[t, k]
            code[a + k] = min(int(weight[t, k] * inv + 0.5), CODE_MAX)


@numba.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def _relight_entries(start, index, code, scale, lm, out):
    """``out[t, c] = scale[t] sum_k code[k] lm[index[k], c]`` over texel ``t``'s entries
    (``lm (n, 3)`` float32), two entries a step on two sets of sums, so that the adds of one
    do not wait on the other's (written out: numba does not unroll this loop by itself)."""
    for t in numba.prange(len(scale)):
        r0 = g0 = b0 = r1 = g1 = b1 = np.float32(0.0)
        k, stop = start[t], start[t + 1]
        while k + 1 < stop:
            p, w = index[k], np.float32(code[k])
            q, v = index[k + 1], np.float32(code[k + 1])
            r0 += w * lm[p, 0]
            g0 += w * lm[p, 1]
            b0 += w * lm[p, 2]
            r1 += v * lm[q, 0]
            g1 += v * lm[q, 1]
            b1 += v * lm[q, 2]
            k += 2
        if k < stop:
            p, w = index[k], np.float32(code[k])
            r0 += w * lm[p, 0]
            g0 += w * lm[p, 1]
            b0 += w * lm[p, 2]
        out[t, 0] = (r0 + r1) * scale[t]
        out[t, 1] = (g0 + g1) * scale[t]
        out[t, 2] = (b0 + b1) * scale[t]


#: The largest 16-bit code of a :class:`SparseOperator`'s weights.
CODE_MAX = 65535


@dataclass
class SparseOperator:
    """An operator on the lighting (``T x n``, lighting-independent) kept as its nonzero
    entries: texel ``t``'s are the lights ``index[start[t]:start[t + 1]]`` with weights
    ``code * scale[t]`` (16-bit codes of each weight against the texel's largest, so within
    ``scale[t] / 2``, 1/131070 of the largest, of the weight itself). Its memory is 4 bytes an
    entry: the specular lobes' samples (what eq. 9 moves), not texels x lights.

    start:  ``(T + 1,)`` int64 offsets
    index:  ``(E,)`` uint16 lights
    code:   ``(E,)`` uint16 weights' codes
    scale:  ``(T,)`` float32 weight of code 1 per texel
    n:      the lights of the light map it applies to
    """

    start: np.ndarray
    index: np.ndarray
    code: np.ndarray
    scale: np.ndarray
    n: int

    def __len__(self) -> int:
        return len(self.scale)

    @property
    def nbytes(self) -> int:
        return int(self.start.nbytes + self.index.nbytes + self.code.nbytes + self.scale.nbytes)

    def dense(self) -> np.ndarray:
        """The operator it stands for, ``(T, n)`` float32 (for checks and the dense path)."""
        out = np.zeros((len(self), self.n), np.float32)
        rows = np.repeat(np.arange(len(self)), np.diff(self.start))
        out[rows, self.index] = self.code * self.scale[rows]
        return out

    def arrays(self) -> tuple[dict, dict]:
        """``(arrays, meta)``: what :meth:`from_arrays` makes it again from (the render
        cache's entry, :mod:`.cache`)."""
        return ({"start": self.start, "index": self.index, "code": self.code,
                 "scale": self.scale}, {"n": int(self.n)})

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict):
        """The operator of :meth:`arrays`' ``(arrays, meta)`` (arrays used as given)."""
        return cls(arrays["start"], arrays["index"], arrays["code"], arrays["scale"],
                   int(meta["n"]))


@dataclass
class Lobes(SparseOperator):
    """Texels' specular lobes (:func:`lobe_samples`), a :class:`SparseOperator` on the
    lights: with ``folded``, each sample's ``S_q dOmega_q`` already divided by the old
    view's terms of eq. 9 (:func:`_old_view_terms`: they do not depend on the new view), so
    moving it to a view (:func:`moved_lobes`) computes only the new view's."""

    folded: bool = False

    def arrays(self) -> tuple[dict, dict]:
        arrays, meta = super().arrays()
        return arrays, {**meta, "folded": bool(self.folded)}

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict) -> "Lobes":
        return cls(arrays["start"], arrays["index"], arrays["code"], arrays["scale"],
                   int(meta["n"]), bool(meta["folded"]))


#: Texels :func:`moved_lobes` moves in one kernel call (its scratch, ``2 x BLOCK x cells``
#: words, 4 MiB on the paper's grid, is reused from block to block; 256 a block had cost a
#: tenth of a new view in the calls' overhead).
BLOCK = 1024


#: The widest (degrees of ``theta``) a cell of the lights may be that a view's specular
#: operator is kept on (:class:`LightCells`): the paper's 64 x 32 grid with its cells merged
#: 2 x 2 (11.25 degrees), a 32 x 16 grid as it is. Skin's lobe spans some 330 of the paper's
#: 2048 lights, so a cell holds a part of it; the lobe's weights, moved light by light (the
#: shadow maps read at each light), are summed per cell: a third of the entries to relight
#: and keep. Against the simulator's own specular at a new view
#: (tests/render/test_sparse_specular.py) the merged operator is as close as the lights' own
#: under a sky and closer under a sun: the change of variables lands a texel's samples
#: unevenly on the lights (some get two, some none), which a cell averages out. Cells of
#: 4 x 4 lights (22.5 degrees) let a sun leak past shadow edges.
LOBE_CELL_DEGREES = 12.0
#: A texel's specular samples below this fraction of its largest are left out of the lobe
#: that eq. 9 moves (:func:`lobe_samples`), the others scaled to keep the texel's positive
#: sum ``sum S_q dOmega_q``: the lobe's tail and the compression's noise around it (on the
#: paper-size asset a texel has some 670 positive samples of 2048, 330 of them above 1% of
#: its largest). Each moved sample costs the same, so this halves a new view's specular
#: operator. Against the simulator's direct integration the small asset's renders moved by
#: -0.01 to +0.14 dB, and the test's specular alone under a sun lost 0.13 dB (3%: 0.45 dB;
#: README, "New views").
LOBE_FLOOR = 0.01
#: The same for the chroma-shift slope operators (:func:`chroma_slope_operator`), made from
#: the diffuse samples pooled onto the cells (:meth:`lightstage.texture.compress.Component.pooled`:
#: ``G`` is of degree 1 in ``D``, so the pooled samples give each cell's slope but for the
#: change of chromaticity and ``cos theta_i`` within it): the paper's grid merged 4 x 4
#: (22.5 degrees, 128 cells), a sixteenth of the decoding and of the operator to reduce.
#: The slopes are smooth in the light and scaled by the small :func:`shift_factor`; reduced,
#: their error against the dense slopes on the lights is of the order of the reduction on
#: the lights' own (tests/render/test_view_operator.py), and the renders against the
#: simulator's direct integration are as close or closer (README, "New views").
SLOPE_CELL_DEGREES = 24.0


@dataclass(frozen=True)
class LightCells:
    """Cells of the light basis that an operator on the lighting is kept on: the grid with
    blocks of ``factor x factor`` lights merged (:meth:`.LightBasis.merged`, the largest
    power of two whose cells stay within the degrees asked for; the lights themselves for a
    scattered set). An operator on the cells is relit by the cells' mean radiance
    (:meth:`light_map`).

    cell:    ``(n,)`` int32 the cell of each light
    weight:  ``(n,)`` each light's share of its cell's solid angle
    basis:   the cells as a light basis (directions, solid angles)
    """

    cell: np.ndarray
    weight: np.ndarray
    basis: LightBasis

    @classmethod
    def of(cls, basis: LightBasis, max_degrees: float) -> "LightCells":
        """The merged grid of ``basis`` whose cells span at most ``max_degrees`` of
        ``theta`` (e.g. :data:`LOBE_CELL_DEGREES`, :data:`SLOPE_CELL_DEGREES`)."""
        factor = 1
        if basis.grid:
            n_theta, n_phi = basis.grid
            while (n_theta % (2 * factor) == 0 and n_phi % (2 * factor) == 0
                   and 360.0 * 2 * factor / n_theta <= max_degrees):
                factor *= 2
        merged, cell = basis.merged(factor)
        weight = basis.solid_angles / merged.solid_angles[cell]
        return cls(cell, weight, merged)

    def __len__(self) -> int:
        return len(self.basis)

    def light_map(self, light_map: np.ndarray) -> np.ndarray:
        """``(cells, 3)`` float64: the mean radiance ``Lbar (n, 3)`` over each cell."""
        lm = np.asarray(light_map, np.float64).reshape(len(self.cell), -1)
        return pool_cells(lm, self.cell, self.weight, len(self))


def sparse_specular(S, bits, normal, v0, vn, basis: LightBasis, eta: float,
                    lut: np.ndarray | None = None, cells: LightCells | None = None,
                    floor: float | None = None) -> SparseOperator:
    """The :class:`SparseOperator` of the specular part of texels seen from ``vn``: their
    lobes (:func:`lobe_samples` of ``S (T, n)``, the specular samples seen from ``v0``, at
    ``floor``) moved by :func:`moved_lobes`; ``bits (T, ceil(n / 32))`` their packed shadow
    maps (:func:`lightstage.texture.compress.pack_shadow_bits`; None: all lit)."""
    samples = lobe_samples(S, basis.solid_angles, floor)
    return moved_lobes(samples, None, bits, normal, v0, vn, basis, eta, lut, cells)


def moved_lobes(samples: Lobes, rows, bits, normal, v0, vn, basis: LightBasis,
                eta: float, lut: np.ndarray | None = None, cells: LightCells | None = None
                ) -> SparseOperator:
    """The :class:`SparseOperator` of the specular part of ``T`` texels seen from ``vn``
    (:func:`specular_entries`, then coded), from their lobes: texel ``t``'s is row
    ``rows[t]`` of ``samples`` (:func:`lobe_samples`; None: row ``t``); ``normal``, ``v0``,
    ``vn`` ``(T, 3)`` (folded lobes with the normal and ``v0`` they were folded with);
    ``bits (T, ceil(n / 32))`` uint32 their packed shadow maps (None: all
    lit); ``cells``: the cells it is kept on (:class:`LightCells`, relit by its
    :meth:`LightCells.light_map`; None: the lights themselves)."""
    n = len(basis)
    T = len(normal)
    rows = np.arange(T, dtype=np.int64) if rows is None else np.asarray(rows, np.int64)
    cell_of = np.arange(n, dtype=np.int32) if cells is None else cells.cell
    n_cells = n if cells is None else len(cells)
    if n_cells > CODE_MAX + 1:
        raise ValueError(f"a sparse operator indexes at most {CODE_MAX + 1} lights, not {n_cells}")
    lut = light_lookup(basis) if lut is None else lut
    directions = np.ascontiguousarray(basis.directions, np.float32)   # gathered as float32
    block = min(T, BLOCK)
    all_lit = np.full((block, -(-n // 32)), 0xFFFFFFFF, np.uint32)
    cell = np.empty((block, n_cells), np.int32)
    weight = np.empty((block, n_cells), np.float32)
    counts, scales, indices, codes = [], [], [], []
    for a in range(0, T, BLOCK):
        sl = slice(a, min(a + BLOCK, T))
        m = sl.stop - sl.start
        count, top = np.zeros(m, np.int32), np.zeros(m, np.float32)
        specular_entries(samples.start, samples.index, samples.code, samples.scale, rows[sl],
                         all_lit[:m] if bits is None else np.ascontiguousarray(bits[sl], np.uint32),
                         _f64(normal[sl]), _f64(v0[sl]), _f64(vn[sl]), directions,
                         lut, float(eta), cell_of, n_cells, cell, weight, count, top,
                         getattr(samples, "folded", False))
        start = np.zeros(m + 1, np.int64)
        np.cumsum(count, out=start[1:])
        scale = (top / CODE_MAX).astype(np.float32)
        index = np.empty(start[-1], np.uint16)
        code = np.empty(start[-1], np.uint16)
        _pack(cell, weight, start, scale, index, code)
        counts.append(count)
        scales.append(scale)
        indices.append(index)
        codes.append(code)
    start = np.zeros(T + 1, np.int64)
    if T:
        np.cumsum(np.concatenate(counts), out=start[1:])

    def joined(parts, dtype):
        return np.concatenate(parts) if parts else np.zeros(0, dtype)

    return SparseOperator(start, joined(indices, np.uint16), joined(codes, np.uint16),
                          joined(scales, np.float32), n_cells)


def entry_sums(op: SparseOperator, light_map: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out (T, 3)`` float32 (contiguous, written and returned) ``= sum_p op[t, p]
    Lbar[p, c]`` under one light map ``Lbar (n, 3)``, the light's colour left out (a pass
    over the entries, both cores)."""
    lm = np.ascontiguousarray(np.asarray(light_map, np.float32).reshape(op.n, 3))
    if len(op):
        _relight_entries(op.start, op.index, op.code, op.scale, lm, out)
    return out


def relight_sparse(op: SparseOperator, light_map: np.ndarray, s_rgb=None) -> np.ndarray:
    """``(T, 3)`` float64: ``s_c sum_p op[t, p] Lbar[p, c]`` under one light map
    ``Lbar (n, 3)`` (:func:`entry_sums`)."""
    out = entry_sums(op, light_map, np.empty((len(op), 3), np.float32))
    return out.astype(np.float64) * np.asarray(WHITE if s_rgb is None else s_rgb, np.float64)


@numba.njit(parallel=True, cache=True, error_model="numpy")
def blend_source(total, index, share, diffuse, specular, use_diffuse, use_specular):
    """``total[index[i]] += share[i] (diffuse[i] + specular[i])`` (the parts used): a
    layer's texels seen from its own camera added into the blend (4.5) with their shares;
    ``index`` holds each texel once."""
    for i in numba.prange(len(index)):
        t, w = index[i], share[i]
        for c in range(3):
            v = 0.0
            if use_diffuse:
                v += diffuse[i, c]
            if use_specular:
                v += specular[i, c]
            total[t, c] += w * v


@numba.njit(parallel=True, cache=True, error_model="numpy")
def blend_resynthesized(total, index, share, base, specular, s_rgb, shift, slopes, at,
                        use_diffuse, use_specular):
    """``total[index[i]] += share[i] (base[i] + shift[i] slopes[at[i]] + s_rgb
    specular[i])`` (the diffuse or specular parts used): a layer's texels seen from another
    view, resynthesised (the module doc: the diffuse base and its chroma shift, the moved
    lobe's sums), added into the blend (4.5) with their shares; ``index`` holds each texel
    once."""
    for i in numba.prange(len(index)):
        t, w = index[i], share[i]
        for c in range(3):
            v = 0.0
            if use_diffuse:
                v += base[i, c] + shift[i] * slopes[at[i], c]
            if use_specular:
                v += s_rgb[c] * specular[i, c]
            total[t, c] += w * v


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
                   lut: np.ndarray | None = None, floor: float | None = None) -> np.ndarray:
    """``Bs (T, n)`` float32: the specular operator of samples ``S (T, n)`` seen from ``v0``,
    moved to ``vn``, with shadow maps ``lit (T, n)`` bool, dense (:func:`sparse_specular`'s
    operator at ``floor``, whose weights it is)."""
    bits = pack_shadow_bits(np.asarray(lit, bool)).astype(np.uint32) if len(S) else None
    return sparse_specular(S, bits, normal, v0, vn, basis, eta, lut, floor=floor).dense()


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
                          components=("diffuse", "specular"),
                          floor: float | None = None) -> np.ndarray:
    """Relit values ``(K, T, 3)`` (float64) of texels seen from ``vn`` under light maps
    ``(K, n, 3)`` (mean radiance per cell): ``base + shift * slope + specular`` (the module
    docstring; ``with_base=False`` leaves the base out, ``components`` the diffuse or the
    specular part; ``floor``: the lobes' :data:`LOBE_FLOOR`), with the operators built and
    applied in texel chunks of :data:`CHUNK_BYTES`."""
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
            Bs = build_specular(S[sl], lit[sl], normal[sl], v0[sl], vn[sl], basis, eta, lut,
                                floor)
            out[:, sl] += relight_specular(Bs, light_maps, s_rgb)
    return out


# -- reduced operators (lighting-independent, memory texels x rank + groups x rank x lights) ------
#: The most singular directions a group of a reduced operator keeps (:func:`reduce_operator`)
#: unless told, and the renderer's for the chroma-shift slopes (smooth in the light, and
#: scaled by the small :func:`shift_factor`, so that few directions are plenty).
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

    def arrays(self) -> tuple[dict, dict]:
        """``(arrays, meta)``: what :meth:`from_arrays` makes it again from (the render
        cache's entry, :mod:`.cache`): ``U``, each group's ``(start, stop, rank)`` and the
        groups' directions stacked."""
        n = next((V.shape[1] for _, _, V in self.groups), 0)
        bounds = np.array([(a, b, len(V)) for a, b, V in self.groups], np.int64).reshape(-1, 3)
        V = (np.concatenate([V for _, _, V in self.groups]) if self.groups
             else np.zeros((0, n), np.float32))
        return {"U": self.U, "groups": bounds, "V": V}, {"error": float(self.error)}

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict) -> "ReducedOperator":
        """The operator of :meth:`arrays`' ``(arrays, meta)``."""
        V = arrays["V"]
        cuts = np.concatenate([[0], np.cumsum(arrays["groups"][:, 2])])
        groups = [(int(a), int(b), V[cuts[i]:cuts[i + 1]])
                  for i, (a, b, _) in enumerate(arrays["groups"])]
        return cls(groups, arrays["U"], float(meta["error"]))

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


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _relight_bank(U, lit, bounds, out):
    """``out[t, c] = sum_r U[c, t, r] lit[g, r, c]`` for the texels ``t`` of each group
    ``g`` (``bounds[g]``: its texels' start and stop)."""
    R = U.shape[2]
    for g in numba.prange(len(bounds)):
        for t in range(bounds[g, 0], bounds[g, 1]):
            for c in range(3):
                acc = 0.0
                for r in range(R):
                    acc += U[c, t, r] * lit[g, r, c]
                out[t, c] = acc


@dataclass
class SlopeBank:
    """Three-plane reduced operators (:class:`ReducedOperator`) of many texels gathered into
    one, relit in one pass (:meth:`relight`): what the renderer keeps of a layer's
    chroma-shift slope operators.

    rows, cols:  ``(T,)`` the texels
    U:           ``(3, T, R)`` float32 coefficients (zero past a group's rank)
    V:           ``(G, R, n)`` float32 each group's light directions (zero rows past its rank)
    bounds:      ``(G, 2)`` int64 each group's texels ``start:stop``
    position:    ``(H, W)`` int32 each texel's row in the bank (-1: not in it), or None
    version:     what the bank's maker counts it as
    """

    rows: np.ndarray
    cols: np.ndarray
    U: np.ndarray
    V: np.ndarray
    bounds: np.ndarray
    position: np.ndarray | None
    version: int = 0

    @classmethod
    def of(cls, parts, shape: tuple[int, int] | None, version: int = 0) -> "SlopeBank":
        """The bank of ``parts`` (``(rows, cols, ReducedOperator)`` each, texels of a
        ``shape (H, W)`` map, each in one part; None: no :attr:`position` map, the caller
        keeps its own)."""
        parts = [(r, q, op) for r, q, op in parts if len(r)]
        R = max([op.U.shape[2] for _, _, op in parts] + [1])
        n = next((Vg.shape[1] for _, _, op in parts for _, _, Vg in op.groups), 0)
        T = sum(len(r) for r, _, _ in parts)
        U = np.zeros((3, T, R), np.float32)
        V, bounds, at = [], [], 0
        for r, _, op in parts:
            U[:, at:at + len(r), :op.U.shape[2]] = op.U
            for a, b, Vg in op.groups:
                if len(Vg):
                    padded = np.zeros((R, n), np.float32)
                    padded[:len(Vg)] = Vg
                    V.append(padded)
                    bounds.append((at + a, at + b))
            at += len(r)
        rows = np.concatenate([r for r, _, _ in parts]) if parts else np.zeros(0, np.int64)
        cols = np.concatenate([q for _, q, _ in parts]) if parts else np.zeros(0, np.int64)
        position = None
        if shape is not None:
            position = np.full(shape, -1, np.int32)
            position[rows, cols] = np.arange(len(rows), dtype=np.int32)
        return cls(rows, cols, U, np.stack(V) if V else np.zeros((0, R, n), np.float32),
                   np.array(bounds, np.int64).reshape(-1, 2), position, version)

    @property
    def nbytes(self) -> int:
        return int(self.U.nbytes + self.V.nbytes)

    def relight(self, light_map: np.ndarray) -> np.ndarray:
        """``(T, 3)`` float64 slopes under one light map ``Lbar (n, 3)``: each group's
        directions lit once (``V Lbar``), then ``R`` multiply-adds a texel and channel, as
        :func:`relight_reduced` of each part."""
        out = np.zeros((len(self.rows), 3))
        if len(self.bounds):
            G, R, n = self.V.shape
            lit = self.V.reshape(G * R, n) @ np.asarray(light_map, np.float32).reshape(n, 3)
            _relight_bank(self.U, lit.reshape(G, R, 3).astype(np.float64), self.bounds, out)
        return out
