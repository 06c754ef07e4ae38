"""Relighting a compressed component straight from its 8-bit codes (numba, every core).

The stored form (:mod:`lightstage.texture.compress`, PCA): per tile ``t`` of the texture a
coefficient is an integer code times a power of two per tile and coefficient,
``a_j = c_j 2^p_t,j`` (``|c_j| <= 127``), and a basis vector is an integer code times a power of
two per vector, ``B_t,j = b_t,j 2^e_t,j``. Eq. 4 on ``f = mu_t + sum_j a_j B_t,j`` under weights
``w_c = Lbar_c dOmega`` (a one-channel component's weights times its colour ``s_c``) is

    L_c = mu_t . w_c + sum_j c_j P_t,j,c,     P_t,j,c = 2^(p_t,j + e_t,j) (b_t,j . w_c)

so a lighting costs, per tile, ``K`` dot products of the 8-bit basis codes with the weights
(:func:`light_bases`: the lit bases ``P``, the powers of two folded in, exactly), and then per
texel ``K`` multiply-adds a channel of its 8-bit codes with ``P`` (:func:`relight_codes`):
what is read per texel is its ``K`` code bytes, a quarter of the float32 coefficients.

:class:`CodedComponent` holds a component in this form: the codes are recovered from the
stored values exactly (a value ``c 2^p`` divided by ``2^q``, ``q`` the smallest power that
brings the slice's largest magnitude within 127, is the integer ``c 2^(p - q)``), and checked
(:func:`coefficient_codes`, :func:`basis_codes`);
a component whose values are not such codes (an asset written before the quantisation, or the
DCT's half-float coefficients and cosine bases) keeps its float32 values, with unit powers,
and the same kernels relight it. :func:`relight_reference` is the numpy reference the kernels
are held equal to (tests/relight/test_relight_kernels.py).
"""

from __future__ import annotations

import numba
import numpy as np

from lightstage.texture.compress import COEFFICIENT_BITS, Component

#: the largest magnitude of an 8-bit signed code (``compress.COEFFICIENT_BITS``)
CODE_MAX = 2 ** (COEFFICIENT_BITS - 1) - 1
#: texel sets (their gathered codes) a :class:`CodedComponent` keeps
TEXEL_SETS = 4


class CodedComponent:
    """A :class:`lightstage.texture.compress.Component` in the form the kernels read.

    codes:       ``(H, W, K)`` int8 coefficient codes (float32 values where not codes)
    code_power:  ``(R, K)`` the coefficients' power of two per used tile (1 where float)
    basis:       ``(R, C, K, n)`` the used tiles' basis codes, channel-major (int8, or float32)
    basis_power: ``(R, K)`` their power of two per vector
    mean:        ``(R, C, n)`` float32 the used tiles' means (0 where none)
    tile_row:    ``(T,)`` int32 the row ``r`` of each tile among the used ones (-1: unused)
    tile, tiles_x: the tile edge in texels (0: one basis) and tiles per texture row
    colour:      ``(3,)`` a one-channel component's colour (ones for ``C = 3``)
    exact_codes: whether codes and bases are 8-bit codes (else float32 values)
    """

    def __init__(self, component: Component):
        comp = component
        H, W, K = comp.coefficients.shape
        T, _, n, C = comp.bases.shape
        used = comp.used_tiles().astype(np.int64)
        self.tile = int(comp.tile)
        self.tiles_x = -(-W // self.tile) if self.tile > 0 else 1
        self.tile_row = np.full(T, -1, np.int32)
        self.tile_row[used] = np.arange(len(used), dtype=np.int32)
        self.channels, self.k, self.n = C, K, n
        self.colour = (np.ones(3, np.float32) if C == 3 or comp.colour is None
                       else np.asarray(comp.colour, np.float32))
        bases = np.asarray(comp.bases, np.float32)
        coefficients = np.ascontiguousarray(comp.coefficients, np.float32)
        self.basis = np.empty((len(used), C, K, n), np.int8)
        self.basis_power = np.ones((len(used), K), np.float32)
        self.codes = np.empty((H, W, K), np.int8)
        power = np.ones((T, K), np.float32)
        bad = np.zeros(max(T, len(used) * K), np.bool_)
        basis_codes(bases, used, self.basis, self.basis_power, bad)
        if not bad.any():
            edge = self.tile if self.tile > 0 else max(H, W)
            coefficient_codes(coefficients, edge, self.tiles_x, self.tile_row >= 0, self.codes,
                              power, bad)
        self.exact_codes = not bad.any()
        if self.exact_codes:
            self.code_power = np.ascontiguousarray(power[used])
        else:                     # not 8-bit codes: the stored values themselves
            self.codes = coefficients
            self.code_power = np.ones((len(used), K), np.float32)
            self.basis = np.ascontiguousarray(np.moveaxis(bases[used], 3, 1))
            self.basis_power = np.ones((len(used), K), np.float32)
        self.mean = (np.zeros((len(used), C, n), np.float32) if comp.mean is None else
                     np.ascontiguousarray(np.moveaxis(comp.mean[used], 2, 1), np.float32))
        self._sets: list = []

    #: the arrays and the fields of :meth:`arrays`
    _ARRAYS = ("codes", "code_power", "basis", "basis_power", "mean", "tile_row", "colour")
    _FIELDS = ("tile", "tiles_x", "channels", "k", "n", "exact_codes")

    def arrays(self) -> tuple[dict, dict]:
        """``(arrays, meta)``: what :meth:`from_arrays` makes it again from (the renderer's
        cache, :mod:`lightstage.render.cache`)."""
        return ({k: getattr(self, k) for k in self._ARRAYS},
                {k: (bool if k == "exact_codes" else int)(getattr(self, k))
                 for k in self._FIELDS})

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict) -> "CodedComponent":
        """The component of :meth:`arrays`' ``(arrays, meta)`` (arrays used as given)."""
        self = cls.__new__(cls)
        for k in cls._ARRAYS:
            setattr(self, k, arrays[k])
        for k in cls._FIELDS:
            setattr(self, k, meta[k])
        self._sets = []
        return self

    def weight_rows(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 4 weights ``(L, n, 3)`` as the kernels take them: ``(3 L, n)`` float32 rows,
        output channel ``q = 3 l + c`` weighted by the colour, and the basis channel each
        row applies to ``(3 L,)``."""
        w = np.asarray(weights, np.float64)
        if w.ndim == 2:
            w = w[None]
        L, n, _ = w.shape
        rows = (w * self.colour[None, None, :]).transpose(0, 2, 1).reshape(3 * L, n)
        source = np.tile(np.arange(3) if self.channels == 3 else np.zeros(3, int), L)
        return np.ascontiguousarray(rows, np.float32), source.astype(np.int64)

    def lit(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The lit bases of every used tile ``P (R, 3 L, K)`` (powers folded in) and lit
        means ``(R, 3 L)`` for weights ``(L, n, 3)``: :func:`light_bases`."""
        rows, source = self.weight_rows(weights)
        R = len(self.basis)
        P = np.empty((R, len(rows), self.k), np.float32)
        M = np.empty((R, len(rows)), np.float32)
        if R:
            light_bases(self.basis, self.basis_power, self.code_power, self.mean, rows, source,
                        P, M)
        return P, M

    def texel_set(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The codes of texels ``(rows, cols)`` gathered, ``(m, K)`` contiguous, and the row
        of each texel's tile among the used ones ``(m,)`` (-1: its tile has no bases): what
        :func:`relight_codes` reads. The last :data:`TEXEL_SETS` sets are kept (a view's
        visible texels are relit again under the next lighting), found again by the same
        array objects (taken as unchanged) or equal contents."""
        for i, (r, c, found) in enumerate(self._sets):
            if (r is rows and c is cols) or (len(r) == len(rows) and np.array_equal(r, rows)
                                             and np.array_equal(c, cols)):
                self._sets.insert(0, self._sets.pop(i))
                return found
        rows = np.asarray(rows)
        cols = np.asarray(cols)
        if self.tile > 0:
            t = (rows // self.tile) * self.tiles_x + cols // self.tile
        else:
            t = np.zeros(len(rows), np.int64)
        found = (np.ascontiguousarray(self.codes[rows, cols]),
                 np.ascontiguousarray(self.tile_row[t], np.int32))
        self._sets.insert(0, (rows, cols, found))
        del self._sets[TEXEL_SETS:]
        return found

    def relight(self, lit: tuple[np.ndarray, np.ndarray], rows: np.ndarray, cols: np.ndarray,
                out: np.ndarray | None = None, index: np.ndarray | None = None) -> np.ndarray:
        """Texels ``(rows, cols)`` relit from their codes with lit bases from :meth:`lit`:
        ``float32 (L, m, 3)``, or added into ``out (L, N, 3)`` at ``index (m,)``."""
        P, M = lit
        codes, tile_rows = self.texel_set(rows, cols)
        L = P.shape[1] // 3
        if out is None:
            out = np.zeros((L, len(codes), 3), np.float32)
            index = np.arange(len(codes), dtype=np.int64)
        index = np.ascontiguousarray(index, np.int64)
        if len(codes):
            relight_codes(codes, tile_rows, P, M, index, out)
        return out


@numba.njit(inline="always")
def _power(peak):
    """The smallest power of two that brings ``peak`` within :data:`CODE_MAX` (1 for 0)."""
    if peak <= 0.0:
        return 1.0
    return 2.0 ** np.ceil(np.log2(peak / CODE_MAX))


@numba.njit(parallel=True, cache=True)
def basis_codes(bases, used, codes, power, bad):
    """The used tiles' bases ``(T, K, n, C)`` as int8 ``codes (R, C, K, n)`` times ``power
    (R, K)``, one power per basis vector; ``bad[r K + j]`` set where vector ``j`` of row ``r``
    is not such codes."""
    _, K, n, C = bases.shape
    R = len(used)
    for rj in numba.prange(R * K):
        r, j = rj // K, rj % K
        t = used[r]
        peak = 0.0
        for i in range(n):
            for c in range(C):
                peak = max(peak, abs(bases[t, j, i, c]))
        p = _power(peak)
        power[r, j] = p
        for i in range(n):
            for c in range(C):
                v = bases[t, j, i, c] / p            # a power of two: exact
                code = np.round(v)
                if code != v or abs(code) > CODE_MAX:
                    bad[rj] = True
                    code = 0.0
                codes[r, c, j, i] = np.int8(code)


@numba.njit(parallel=True, cache=True)
def coefficient_codes(coefficients, tile, tiles_x, has_bases, codes, power, bad):
    """The coefficient image ``(H, W, K)`` as int8 ``codes`` times ``power (T, K)``, one power
    per tile (edge ``tile``) and coefficient; ``bad[t]`` set where tile ``t``'s values are not
    such codes (or it has coefficients but no bases)."""
    H, W, K = coefficients.shape
    T = len(has_bases)
    for t in numba.prange(T):
        y0, x0 = (t // tiles_x) * tile, (t % tiles_x) * tile
        y1, x1 = min(y0 + tile, H), min(x0 + tile, W)
        peak = np.zeros(K)
        for y in range(y0, y1):
            for x in range(x0, x1):
                for j in range(K):
                    peak[j] = max(peak[j], abs(coefficients[y, x, j]))
        for j in range(K):
            power[t, j] = _power(peak[j])
            if peak[j] > 0.0 and not has_bases[t]:
                bad[t] = True
        for y in range(y0, y1):
            for x in range(x0, x1):
                for j in range(K):
                    v = coefficients[y, x, j] / power[t, j]
                    code = np.round(v)
                    if code != v or abs(code) > CODE_MAX:
                        bad[t] = True
                        code = 0.0
                    codes[y, x, j] = np.int8(code)


@numba.njit(parallel=True, fastmath=True, cache=True)
def light_bases(basis, basis_power, code_power, mean, weights, source, P, M):
    """``P[r, q, j] = 2^(p + e) (b_r,j(source q) . weights q)`` and ``M[r, q] = mu_r(source q)
    . weights q`` (the module doc), the tiles' basis vectors split over the threads. A
    one-channel component (every row's source 0, rows in threes: a lighting's ``R, G, B``)
    reads each basis vector once for its three rows."""
    R, C, K, n = basis.shape
    Q = weights.shape[0]
    for rj in numba.prange(R * K + R):
        if rj < R * K:
            r, j = rj // K, rj % K
            scale = basis_power[r, j] * code_power[r, j]
            if C == 1 and Q % 3 == 0:
                for q in range(0, Q, 3):
                    a0 = np.float32(0.0)
                    a1 = np.float32(0.0)
                    a2 = np.float32(0.0)
                    for i in range(n):
                        b = np.float32(basis[r, 0, j, i])
                        a0 += b * weights[q, i]
                        a1 += b * weights[q + 1, i]
                        a2 += b * weights[q + 2, i]
                    P[r, q, j] = a0 * scale
                    P[r, q + 1, j] = a1 * scale
                    P[r, q + 2, j] = a2 * scale
            else:
                for q in range(Q):
                    s = source[q]
                    acc = np.float32(0.0)
                    for i in range(n):
                        acc += np.float32(basis[r, s, j, i]) * weights[q, i]
                    P[r, q, j] = acc * scale
        else:
            r = rj - R * K
            for q in range(Q):
                s = source[q]
                acc = np.float32(0.0)
                for i in range(n):
                    acc += mean[r, s, i] * weights[q, i]
                M[r, q] = acc


@numba.njit(parallel=True, fastmath=True, cache=True)
def relight_codes(codes, tile_rows, P, M, index, out):
    """``out[l, index[i], c] += sum_j codes[i, j] P[r, 3 l + c, j] + M[r, 3 l + c]`` for
    texel ``i`` of tile row ``r = tile_rows[i]`` (eq. 4 from the codes: the module doc), the
    texels split over the threads in fours (four texels of one tile share each load of ``P``:
    twelve sums in registers); a texel of a tile without bases (``r < 0``) is left as it is."""
    m = codes.shape[0]
    for h in numba.prange((m + 3) // 4):
        i = 4 * h
        r = tile_rows[i]
        if (i + 3 < m and tile_rows[i + 1] == r and tile_rows[i + 2] == r
                and tile_rows[i + 3] == r):
            _relight_four(codes, r, P, M, i, index, out)
        else:
            for t in range(i, min(i + 4, m)):
                _relight_one(codes, tile_rows[t], P, M, t, index, out)


@numba.njit(parallel=True, fastmath=True, cache=True)
def relight_codes_two(codes, tile_rows, P, M, codes2, tile_rows2, P2, M2, index, out):
    """:func:`relight_codes` of two components of the same texels (a layer's diffuse and
    specular parts) in one pass: each texel's output is updated by both while it is in cache,
    and the texels are split over the threads once."""
    m = codes.shape[0]
    for h in numba.prange((m + 3) // 4):
        i = 4 * h
        for cs, trs, PP, MM in ((codes, tile_rows, P, M), (codes2, tile_rows2, P2, M2)):
            r = trs[i]
            if i + 3 < m and trs[i + 1] == r and trs[i + 2] == r and trs[i + 3] == r:
                _relight_four(cs, r, PP, MM, i, index, out)
            else:
                for t in range(i, min(i + 4, m)):
                    _relight_one(cs, trs[t], PP, MM, t, index, out)


def relight_layer(parts: list, lits: list, rows: np.ndarray, cols: np.ndarray,
                  out: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Texels ``(rows, cols)`` of a layer relit from its :class:`CodedComponent` ``parts``
    (the diffuse and specular, None where absent) with their lit bases ``lits``
    (:meth:`CodedComponent.lit`), added into ``out (L, N, 3)`` at ``index (m,)``: two
    components in one pass (:func:`relight_codes_two`)."""
    pairs = [(p, lit) for p, lit in zip(parts, lits) if p is not None]
    index = np.ascontiguousarray(index, np.int64)
    if len(rows) == 0:
        return out
    if len(pairs) == 2:
        (a, la), (b, lb) = pairs
        ca, ra = a.texel_set(rows, cols)
        cb, rb = b.texel_set(rows, cols)
        if ca.dtype == cb.dtype:
            relight_codes_two(ca, ra, la[0], la[1], cb, rb, lb[0], lb[1], index, out)
            return out
    for p, lit in pairs:
        p.relight(lit, rows, cols, out=out, index=index)
    return out


@numba.njit(inline="always")
def _relight_one(codes, r, P, M, i, index, out):
    if r < 0:
        return
    K = codes.shape[1]
    for l in range(P.shape[1] // 3):        # the three channels in one pass over the codes
        q = 3 * l
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        for j in range(K):
            a = np.float32(codes[i, j])
            a0 += a * P[r, q, j]
            a1 += a * P[r, q + 1, j]
            a2 += a * P[r, q + 2, j]
        o = index[i]
        out[l, o, 0] += a0 + M[r, q]
        out[l, o, 1] += a1 + M[r, q + 1]
        out[l, o, 2] += a2 + M[r, q + 2]


@numba.njit(inline="always")
def _add(out, l, o, v0, v1, v2):
    out[l, o, 0] += v0
    out[l, o, 1] += v1
    out[l, o, 2] += v2


@numba.njit(inline="always")
def _relight_four(codes, r, P, M, i, index, out):
    if r < 0:
        return
    K = codes.shape[1]
    for l in range(P.shape[1] // 3):
        q = 3 * l
        a0 = a1 = a2 = np.float32(0.0)
        b0 = b1 = b2 = np.float32(0.0)
        c0 = c1 = c2 = np.float32(0.0)
        d0 = d1 = d2 = np.float32(0.0)
        for j in range(K):
            p0, p1, p2 = P[r, q, j], P[r, q + 1, j], P[r, q + 2, j]
            a = np.float32(codes[i, j])
            b = np.float32(codes[i + 1, j])
            c = np.float32(codes[i + 2, j])
            d = np.float32(codes[i + 3, j])
            a0 += a * p0
            a1 += a * p1
            a2 += a * p2
            b0 += b * p0
            b1 += b * p1
            b2 += b * p2
            c0 += c * p0
            c1 += c * p1
            c2 += c * p2
            d0 += d * p0
            d1 += d * p1
            d2 += d * p2
        m0, m1, m2 = M[r, q], M[r, q + 1], M[r, q + 2]
        _add(out, l, index[i], a0 + m0, a1 + m1, a2 + m2)
        _add(out, l, index[i + 1], b0 + m0, b1 + m1, b2 + m2)
        _add(out, l, index[i + 2], c0 + m0, c1 + m1, c2 + m2)
        _add(out, l, index[i + 3], d0 + m0, d1 + m1, d2 + m2)


def relight_reference(component: Component, weights: np.ndarray, rows: np.ndarray,
                      cols: np.ndarray) -> np.ndarray:
    """The numpy reference of the kernels, in float64 from the stored values: ``(L, m, 3)``,
    ``L_c = mu_t . w_c + sum_j a_j (B_t,j . w_c)`` per texel (0 in a tile without bases)."""
    w = np.asarray(weights, np.float64)
    if w.ndim == 2:
        w = w[None]
    C = component.channels
    colour = (np.ones(3) if C == 3 or component.colour is None
              else np.asarray(component.colour, np.float64))
    t = component.tile_index(np.asarray(rows), np.asarray(cols))
    a = component.coefficients[rows, cols].astype(np.float64)               # (m, K)
    out = np.zeros((len(w), len(a), 3))
    used = set(component.used_tiles().tolist())
    for tile in np.unique(t):
        if int(tile) not in used:
            continue
        sel = t == tile
        B = component.bases[tile].astype(np.float64)                          # (K, n, C)
        mu = (np.zeros(B.shape[1:]) if component.mean is None
              else component.mean[tile].astype(np.float64))
        for c in range(3):
            s = c if C == 3 else 0
            wc = w[:, :, c] * colour[c]                                       # (L, n)
            out[:, sel, c] = (a[sel] @ (B[:, :, s] @ wc.T)).T + (mu[:, s] @ wc.T)[:, None]
    return out


@numba.njit(parallel=True, cache=True)
def code_sum(codes):
    """The sum of a ``(m, K)`` code array, rows split over the threads: one read of every
    byte (the floor a relight from the codes is measured against)."""
    m, K = codes.shape
    total = 0
    for i in numba.prange(m):
        s = 0
        for j in range(K):
            s += codes[i, j]
        total += s
    return total
