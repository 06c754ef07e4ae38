"""Compression of texel reflectance functions, relightable straight from the coefficients.

A component of a layer (the diffuse ``D``, ``C = 3`` colour channels, or the specular ``S``,
``C = 1``, in the light's colour) is stored as a **coefficient image** ``a (H, W, K)`` and
**bases** ``B (T, K, n, C)`` with an optional mean ``mu (T, n, C)`` per tile ``t`` of the
texture (``T = 1``: one basis for the whole texture). A texel's function is

    f(i, c) = mu_t(i, c) + sum_j a_j B_t,j(i, c)

and, since relighting (eq. 4) is linear, its relit value under eq. 4 weights
``w_i,c = Lbar_i,c dOmega_i`` is

    L_c = sum_i f(i, c) w_i,c = mu_t . w_c + sum_j a_j (B_t,j . w_c)

so a relight projects the weights onto the bases once per tile (``K`` dot products over the
lights) and then costs ``K`` multiply-adds per texel and channel (:meth:`Component.relight`).
A one-channel component carries a colour ``s`` (the white light's unit chromaticity for the
specular part, whose RGB is ``S s``): its weights are ``w_i,c s_c``.

Two methods (:data:`METHODS`):

- ``pca``: per tile of :data:`PCA_TILE` texels and component, the mean and the first ``k``
  principal components of the tile's functions (``K = k``), in the plain metric of the light
  samples: the error they minimise is the relit error under a single light (a point light of
  power ``P`` in light ``i``'s cell has eq. 4 weight ``Lbar_i dOmega_i = P`` whatever the
  cell's size), which is what a sun makes of an environment. (The solid-angle metric,
  ``sqrt(dOmega_i)`` per light, minimises the error under a uniform sky instead; it loses
  3 dB under the sunny environment, see docs/compression.md.) A randomised SVD (Halko,
  Martinsson and Tropp 2011: Gaussian sketch, two power iterations) finds them.
- ``dct``: the paper's section 3.3 with Smith and Rowe's compressed-domain product: a grid
  basis's reflectance function is an ``n_phi x n_theta`` (32 x 64) image per channel
  (:meth:`lightstage.core.basis.LightBasis.as_image`); its orthonormal 2D DCT
  (``scipy.fft.dctn(norm="ortho")``) keeps the ``k`` lowest frequencies in JPEG zig-zag order
  per colour channel (``K = C k``: channel ``c``'s coefficients are ``c k .. c k + k - 1``).
  The bases are the retained cosine images sampled at the lights (the same for every texel:
  ``T = 1``, no mean), so the reconstruction above holds unchanged; and because the DCT is
  orthonormal, ``B_j . w`` is coefficient ``j`` of the DCT of the weight image: the relit value
  is the dot product of the function's and the light map's DCT coefficients
  (:func:`dct_relight_coefficients`). A scattered basis has no such image: "dct needs a grid
  basis".

Coefficients, bases and means are stored as half floats (coefficients in tiled multi-channel
EXRs, bases in ``.npz`` archives beside them): :func:`quantise` applies that rounding, so the
figures measured in memory are those of the published asset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft

from lightstage.core import writer
from lightstage.core.basis import LightBasis, pool_cells
from lightstage.core.errors import LightstageError
from lightstage.core.skin import WHITE

METHODS = ("pca", "dct")
#: the defaults of `lightstage publish` (chosen from the table in docs/compression.md)
DEFAULT_METHOD = "pca"
DEFAULT_K = 96
#: texels per edge of a PCA tile (and of the coefficient EXRs' tiles)
PCA_TILE = 64
#: the specular component's PCA rank as a fraction of the diffuse ``k`` (one channel, and
#: smoother over the face: it needs fewer components for the same relit error)
SPECULAR_RANK = 0.5
#: PCA coefficients: integer codes of at most this many bits (sign included) per tile and
#: coefficient, the step folded into the bases
COEFFICIENT_BITS = 8
#: PCA bases: integer codes of this many bits per basis vector, times a power of two
BASIS_BITS = 8
#: the coefficients' quantisation noise as a fraction of the tile's truncation error (energy):
#: 0.1 costs about 0.4 dB of relit PSNR
QUANTISATION_NOISE = 0.1


def quantise(x: np.ndarray) -> np.ndarray:
    """Round to half precision (as stored), returned as float32."""
    return np.asarray(x, dtype=np.float32).astype(np.float16).astype(np.float32)


def specular_k(k: int) -> int:
    """The specular component's rank for a diffuse rank ``k`` (:data:`SPECULAR_RANK`)."""
    return max(1, int(round(k * SPECULAR_RANK)))


def power_of_two_codes(x: np.ndarray, bits: int, axis: int = -1) -> np.ndarray:
    """``x`` rounded to signed integer codes of ``bits`` bits times a power of two per slice
    along ``axis`` (the smallest that holds the slice's largest magnitude). With ``bits`` at
    most 11 and the powers in half's range, every value is exactly a half float: stored as
    halves, the values keep only ``bits`` significant bits (which deflate packs), and no
    reader needs a scale."""
    x = np.asarray(x, dtype=np.float64)
    top = 2 ** (bits - 1) - 1
    peak = np.max(np.abs(x), axis=axis, keepdims=True)
    e = np.ceil(np.log2(np.maximum(peak, 1e-30) / top))
    e = np.clip(e, -24, 15)                      # half's subnormal step .. its largest power
    step = np.exp2(e)
    return (np.clip(np.round(x / step), -top, top) * step).astype(np.float32)


@dataclass
class Encoded:
    """One tile of a component: ``coefficients (m, K)``, ``bases (K, n, C)``, ``mean (n, C)``
    or None."""

    coefficients: np.ndarray
    bases: np.ndarray
    mean: np.ndarray | None


# -- PCA --------------------------------------------------------------------------------------------
def principal_axes(X: np.ndarray, k: int, oversample: int = 10, iterations: int = 2,
                   seed: int = 0) -> np.ndarray:
    """The first ``k`` right singular vectors of ``X (m, d)`` as rows ``(k, d)`` (rows of
    zeros past the rank). Exact (an eigen-decomposition of the smaller Gram matrix) when
    ``X`` is small, else a randomised SVD with ``oversample`` extra directions and
    ``iterations`` power iterations; the tall thin matrices are orthonormalised by Cholesky
    QR, twice (CholeskyQR2: the small Gram matrices in float64), which costs matrix products
    only."""
    X = np.asarray(X, dtype=np.float32)
    m, d = X.shape
    out = np.zeros((k, d), np.float32)
    if m == 0:
        return out
    r = min(k + oversample, m, d)
    if min(m, d) <= max(512, 2 * r):
        if m <= d:
            gram = (X.astype(np.float64) @ X.T.astype(np.float64))
            values, vectors = np.linalg.eigh(gram)
            order = np.argsort(values)[::-1][:k]
            values, vectors = values[order], vectors[:, order]
            keep = values > values.max(initial=0.0) * 1e-12
            axes = (vectors[:, keep].T @ X.astype(np.float64)) / np.sqrt(values[keep])[:, None]
        else:
            cov = X.T.astype(np.float64) @ X.astype(np.float64)
            values, vectors = np.linalg.eigh(cov)
            order = np.argsort(values)[::-1][:k]
            keep = values[order] > values.max(initial=0.0) * 1e-12
            axes = vectors[:, order][:, keep].T
        out[:len(axes)] = axes
        return _signed(out)
    rng = np.random.default_rng(seed)
    Y = _orthonormal(X @ rng.standard_normal((d, r)).astype(np.float32))
    for _ in range(iterations):
        Z = _orthonormal(X.T @ Y)
        Y = _orthonormal(X @ Z)
    B = (Y.T @ X).astype(np.float64)                       # (r, d): X ~ Y B
    values, vectors = np.linalg.eigh(B @ B.T)              # B B^T = U S^2 U^T
    order = np.argsort(values)[::-1]
    values, vectors = values[order], vectors[:, order]
    keep = min(k, int(np.sum(values > values.max(initial=0.0) * 1e-10)))
    vt = (vectors[:, :keep].T @ B) / np.sqrt(values[:keep])[:, None]    # rows of V^T
    out[:keep] = vt
    return _signed(out)


def _signed(axes: np.ndarray) -> np.ndarray:
    """``axes`` with each row's sign fixed (its largest-magnitude entry positive): a singular
    vector's sign is arbitrary, and eigen-solvers pick it from rounding, which differs with
    the BLAS's thread count; fixed, the same data gives the same bases in every process."""
    if len(axes) == 0:
        return axes
    lead = axes[np.arange(len(axes)), np.argmax(np.abs(axes), axis=1)]
    return axes * np.where(lead < 0, -1.0, 1.0).astype(axes.dtype)[:, None]


def _orthonormal(Y: np.ndarray) -> np.ndarray:
    """An orthonormal basis of the columns of a tall ``Y (m, r)`` (CholeskyQR2)."""
    for _ in range(2):
        gram = Y.T.astype(np.float64) @ Y.astype(np.float64)
        gram += np.eye(len(gram)) * (1e-12 * np.trace(gram) + 1e-300)
        L = np.linalg.cholesky(gram)
        Y = (Y @ np.linalg.inv(L).T.astype(np.float32))
    return Y


class PCACodec:
    """Per-tile principal components (see the module doc).

    basis:         the light basis
    k:             components per tile and component
    solid_angle:   decompose in the solid-angle metric instead of the plain one
    """

    method = "pca"

    def __init__(self, basis: LightBasis, k: int, oversample: int = 10, iterations: int = 2,
                 solid_angle: bool = False, coefficient_bits: int | None = COEFFICIENT_BITS,
                 basis_bits: int | None = BASIS_BITS, noise: float = QUANTISATION_NOISE):
        if k < 1:
            raise ValueError(f"k = {k}: at least one component")
        for bits in (coefficient_bits, basis_bits):
            if bits is not None and not 2 <= bits <= 11:
                raise ValueError(f"{bits} bits: between 2 and 11 (exact in a half float)")
        self.basis, self.k = basis, int(k)
        self.oversample, self.iterations = oversample, iterations
        self.coefficient_bits, self.basis_bits, self.noise = coefficient_bits, basis_bits, noise
        self.tile = PCA_TILE
        self._metric = (np.sqrt(basis.solid_angles) if solid_angle
                        else np.ones(len(basis))).astype(np.float32)

    def coefficient_count(self, channels: int) -> int:
        return self.k

    def encode(self, functions: np.ndarray) -> Encoded:
        """Bases, mean and coefficients of one tile's functions ``(m, n, C)``."""
        F = np.asarray(functions, dtype=np.float32)
        m, n, C = F.shape
        metric = np.repeat(self._metric, C)                       # per (i, c), i major
        flat = np.all(metric == 1.0)
        mean = quantise(F.mean(axis=0)).reshape(-1)                     # as stored
        X = F.reshape(m, n * C) - mean                                  # centred on it
        if not flat:
            X *= metric
        axes = principal_axes(X, self.k, self.oversample, self.iterations)  # (k, n C)
        plain = axes if flat else axes / metric                         # back to plain values
        if self.coefficient_bits is not None:
            steps = self._steps(X, axes)
            # what the coefficient keeps: code 2^p stays exact in a half float
            power = np.exp2(np.clip(np.floor(np.log2(steps)), -24, 8))
            plain = plain * (steps / power)[:, None]
        bases = (quantise(plain) if self.basis_bits is None
                 else power_of_two_codes(plain, self.basis_bits))
        # coefficients of the stored (rounded) bases: least squares in the metric
        Bm = bases if flat else bases * metric                          # (k, n C)
        gram = (Bm @ Bm.T).astype(np.float64)
        gram += np.eye(self.k) * (1e-12 * max(np.trace(gram), 1e-300) / self.k)
        coefficients = np.linalg.lstsq(gram, (Bm @ X.T).astype(np.float64), rcond=None)[0].T
        if self.coefficient_bits is not None:
            top = 2 ** (self.coefficient_bits - 1) - 1
            coefficients = np.clip(np.round(coefficients / power), -top, top) * power
        return Encoded(coefficients.astype(np.float32), bases.reshape(self.k, n, C),
                       mean.reshape(n, C))

    def _steps(self, X: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """The quantisation step of each coefficient ``(k,)`` of a tile (``X`` centred, in
        the metric; ``axes`` orthonormal rows): a uniform step ``d`` for all, whose noise
        ``k d^2 / 12`` per texel is :attr:`noise` times the tile's mean truncation error,
        widened where a coefficient's range needs more than :attr:`coefficient_bits` bits
        (the relit error of the noise is the same in every coefficient: the axes are
        orthonormal). :meth:`encode` folds the step into the bases but for its power of two
        ``2^p``, which the stored coefficient keeps (``code 2^p``, exact in a half float), so
        both keep the magnitudes of unit bases and of true coefficients."""
        A = X @ axes.T                                                   # (m, k)
        live = np.any(axes != 0, axis=1)
        truncation = max(float(np.mean(np.sum(X.astype(np.float64) ** 2, axis=1)
                                       - np.sum(A.astype(np.float64) ** 2, axis=1))), 0.0)
        k = max(int(live.sum()), 1)
        step = np.sqrt(12.0 * self.noise * truncation / k)
        top = 2 ** (self.coefficient_bits - 1) - 1
        steps = np.maximum(step, np.max(np.abs(A), axis=0, initial=0.0) / top)
        return np.where(steps > 0, steps, 1.0).astype(np.float64)


# -- DCT --------------------------------------------------------------------------------------------
def zigzag(rows: int, cols: int) -> np.ndarray:
    """``(rows cols, 2)`` frequency indices ``(r, c)`` of a ``rows x cols`` DCT in JPEG zig-zag
    order: by anti-diagonal ``r + c``, alternating direction."""
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    r, c = r.ravel(), c.ravel()
    s = r + c
    order = np.lexsort((np.where(s % 2 == 0, -r, r), s))
    return np.stack([r[order], c[order]], axis=1)


def dct_cosines(grid: tuple[int, int], k: int) -> np.ndarray:
    """The ``k`` lowest-frequency orthonormal 2D DCT-II basis images of an
    ``n_phi x n_theta`` grid, sampled at the lights: ``(k, n)`` in light index order
    ``i = row n_theta + column`` (row phi, column theta)."""
    n_theta, n_phi = grid
    if k > n_theta * n_phi:
        raise ValueError(f"k = {k} exceeds the {n_theta * n_phi} frequencies of the grid")
    freq = zigzag(n_phi, n_theta)[:k]
    eye = np.zeros((k, n_phi, n_theta))
    eye[np.arange(k), freq[:, 0], freq[:, 1]] = 1.0
    # the inverse transform of a unit coefficient is that frequency's basis image
    images = scipy.fft.idctn(eye, axes=(1, 2), norm="ortho")
    return images.reshape(k, n_theta * n_phi)


class DCTCodec:
    """The k lowest 2D-DCT frequencies of a grid basis's function images, per channel."""

    method = "dct"

    def __init__(self, basis: LightBasis, k: int):
        if not basis.is_grid:
            raise LightstageError(None, "dct needs a grid basis (the light basis is scattered; "
                                        "use --compression pca)")
        n_theta, n_phi = basis.grid
        if not 1 <= k <= n_theta * n_phi:
            raise ValueError(f"k = {k}: between 1 and {n_theta * n_phi}")
        self.basis, self.k = basis, int(k)
        self.tile = 0
        self.frequencies = zigzag(n_phi, n_theta)[:k]
        self.cosines = dct_cosines(basis.grid, k).astype(np.float32)   # (k, n)

    def coefficient_count(self, channels: int) -> int:
        return self.k * channels

    def bases(self, channels: int) -> np.ndarray:
        """``(C k, n, C)``: cosine ``j`` in channel ``c`` is basis ``c k + j``."""
        n = len(self.basis)
        out = np.zeros((channels, self.k, n, channels), np.float32)
        for c in range(channels):
            out[c, :, :, c] = self.cosines
        return quantise(out.reshape(channels * self.k, n, channels))

    def transform(self, functions: np.ndarray) -> np.ndarray:
        """``(m, C k)``: the retained DCT coefficients of functions ``(m, n, C)``."""
        F = np.asarray(functions, dtype=np.float32)
        m, n, C = F.shape
        n_theta, n_phi = self.basis.grid
        images = F.reshape(m, n_phi, n_theta, C)                        # as_image's layout
        spectrum = scipy.fft.dctn(images, axes=(1, 2), norm="ortho")    # (m, n_phi, n_theta, C)
        kept = spectrum[:, self.frequencies[:, 0], self.frequencies[:, 1], :]   # (m, k, C)
        return np.moveaxis(kept, 2, 1).reshape(m, C * self.k)

    def encode(self, functions: np.ndarray) -> Encoded:
        C = np.shape(functions)[-1]
        return Encoded(self.transform(functions), self.bases(C), None)


def dct_relight_coefficients(codec: DCTCodec, weights: np.ndarray) -> np.ndarray:
    """The light side of Smith and Rowe's compressed-domain product: the DCT of the eq. 4
    weight images ``(L, n, 3)`` (the light map times dOmega), transformed once, its retained
    frequencies ``(L, k, 3)``. The relit value of a function is the dot product of its
    coefficients with these (orthonormality: ``<f, w> = <DCT f, DCT w>``)."""
    w = np.asarray(weights, dtype=np.float64)
    L, n, C = w.shape
    n_theta, n_phi = codec.basis.grid
    spectrum = scipy.fft.dctn(w.reshape(L, n_phi, n_theta, C), axes=(1, 2), norm="ortho")
    return spectrum[:, codec.frequencies[:, 0], codec.frequencies[:, 1], :]


def make_codec(method: str, basis: LightBasis, k: int, **options):
    """The codec of ``method`` (``pca`` or ``dct``) with ``k`` coefficients; ``options`` go
    to :class:`PCACodec` (``coefficient_bits``, ``basis_bits``, ``noise``)."""
    if method == "pca":
        return PCACodec(basis, k, **options)
    if method == "dct":
        return DCTCodec(basis, k)
    raise LightstageError(None, f"unknown compression {method!r} (choose from "
                                f"{', '.join(METHODS)})")


# -- a component: coefficient image and bases -------------------------------------------------------
@dataclass
class Component:
    """A compressed component over a ``W x H`` texture.

    coefficients:  ``float32 (H, W, K)`` (half-rounded); 0 where the layer has no texel
    bases:         ``float32 (T, K, n, C)`` per tile, row-major over the texture's tiles
                   (``T = 1`` and ``tile = 0``: one basis for the whole texture)
    mean:          ``(T, n, C)`` or None
    tile:          tile edge in texels (0: one basis)
    colour:        ``(3,)`` RGB of a one-channel component (None for C = 3)
    """

    coefficients: np.ndarray
    bases: np.ndarray
    mean: np.ndarray | None
    tile: int
    colour: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.coefficients.shape[:2]

    @property
    def k(self) -> int:
        return self.coefficients.shape[2]

    @property
    def channels(self) -> int:
        return self.bases.shape[-1]

    def tile_index(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Row-major tile index of texels ``(rows, cols)``."""
        if self.tile <= 0:
            return np.zeros(np.shape(rows), np.int64)
        W = self.shape[1]
        return (np.asarray(rows) // self.tile) * (-(-W // self.tile)) + np.asarray(cols) // self.tile

    def decode(self, rows: np.ndarray, cols: np.ndarray, out: np.ndarray | None = None
               ) -> np.ndarray:
        """The functions ``(m, n, C)`` of texels ``(rows, cols)``, reconstructed: per tile one
        ``(s, K) x (K, n C)`` product written in place (texels grouped by tile, any order).
        ``out``: a float32 buffer of at least ``m n C`` values to write them into (reused
        across calls, it spares the pages of a fresh array)."""
        t = self.tile_index(rows, cols)
        order = np.argsort(t, kind="stable")
        grouped = not np.any(np.diff(t) < 0)            # already in tile order: no shuffle
        a = self.coefficients[rows, cols] if grouped else self.coefficients[rows[order],
                                                                             cols[order]]
        ts = t if grouped else t[order]
        K, n, C = self.bases.shape[1:]
        out = (np.empty((len(a), n * C), np.float32) if out is None
               else out.reshape(-1)[:len(a) * n * C].reshape(len(a), n * C))
        starts = np.flatnonzero(np.r_[True, ts[1:] != ts[:-1]]) if len(ts) else []
        for i, a0 in enumerate(starts):
            a1 = starts[i + 1] if i + 1 < len(starts) else len(ts)
            tile = ts[a0]
            np.matmul(a[a0:a1], self.bases[tile].reshape(K, n * C), out=out[a0:a1])
            if self.mean is not None:
                out[a0:a1] += self.mean[tile].reshape(1, n * C)
        out = out.reshape(len(a), n, C)
        if grouped:
            return out
        result = np.empty_like(out)
        result[order] = out
        return result

    def pooled(self, cell: np.ndarray, weight: np.ndarray, n_cells: int) -> "Component":
        """The component over cells of the lights, light ``i`` in cell ``cell[i]`` (every
        cell holding one at least) with weight ``weight[i]``: each tile's bases and mean
        summed over a cell's lights with their weights, so that :meth:`decode` gives
        ``sum_i weight_i f_i`` per cell (a cell's mean where the weights are the lights'
        shares of its solid angle) for a ``K x n_cells`` product a texel. The coefficients
        are shared, not copied."""
        pool_cells(np.zeros((len(cell), 1)), cell, weight, n_cells)   # the cells, checked

        def pool(values: np.ndarray) -> np.ndarray:          # (..., n, C) -> (..., cells, C)
            out = np.zeros(values.shape[:-2] + (n_cells, values.shape[-1]), np.float32)
            for t in self.used_tiles():                      # tile by tile: small temporaries
                out[t] = pool_cells(values[t], cell, weight, n_cells, axis=-2)
            return out

        return Component(self.coefficients, pool(self.bases),
                         None if self.mean is None else pool(self.mean), self.tile, self.colour)

    def project(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The eq. 4 weights ``(L, n, 3)`` projected onto every tile's bases and mean:
        ``P (T, K, L, 3)`` with ``P[t, j, l, c] = B_t,j(., c) . w_l(., c)`` (for a one-channel
        component ``B_t,j(., 0) . w_l(., c) s_c``) and ``M (T, L, 3)`` likewise."""
        w = np.asarray(weights, dtype=np.float32)
        L, n, _ = w.shape
        T, K = self.bases.shape[:2]
        used = self.used_tiles()
        bases, mean = self._channel_major()

        def dot(values: list[np.ndarray]) -> np.ndarray:   # per channel (R, n) -> (R, L, 3)
            R = len(values[0])
            if self.channels == 3:
                out = np.empty((R, L, 3), np.float32)
                for c in range(3):
                    out[:, :, c] = values[c] @ w[:, :, c].T
                return out
            colour = np.ones(3) if self.colour is None else np.asarray(self.colour)
            lw = (w * colour.astype(np.float32)).transpose(1, 0, 2).reshape(n, L * 3)
            return (values[0] @ lw).reshape(R, L, 3)

        P = np.zeros((T, K, L, 3), np.float32)
        M = np.zeros((T, L, 3), np.float32)
        if len(used):
            P[used] = dot(bases).reshape(len(used), K, L, 3)
            if mean is not None:
                M[used] = dot(mean)
        return P, M

    def _channel_major(self):
        """The used tiles' bases (and means) per colour channel, contiguous ``(R, n)``
        matrices for the projection's matrix products (made once)."""
        if getattr(self, "_channels_cache", None) is None:
            used = self.used_tiles()
            n = self.bases.shape[2]
            b = self.bases[used].reshape(-1, n, self.channels)
            bases = [np.ascontiguousarray(b[:, :, c], np.float32) for c in range(self.channels)]
            mean = None
            if self.mean is not None:
                m = self.mean[used]
                mean = [np.ascontiguousarray(m[:, :, c], np.float32)
                        for c in range(self.channels)]
            self._channels_cache = (bases, mean)
        return self._channels_cache

    def used_tiles(self) -> np.ndarray:
        """Indices of the tiles that have bases (a layer reaches only some)."""
        if getattr(self, "_used", None) is None:
            nonzero = np.any(self.bases.reshape(len(self.bases), -1) != 0, axis=1)
            if self.mean is not None:
                nonzero |= np.any(self.mean.reshape(len(self.mean), -1) != 0, axis=1)
            self._used = np.flatnonzero(nonzero)
        return self._used

    def relight(self, weights: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Relit texture ``float32 (L, H, W, 3)`` under eq. 4 weights ``(L, n, 3)``, straight
        from the coefficients (``K`` multiply-adds per texel and channel).

        mask:  ``(H, W)`` the texels to relight (a layer's, where its weight is positive);
               the others are 0. Without it every texel is relit (texels whose coefficients
               are all 0 get their tile's mean)."""
        weights = np.asarray(weights)
        if weights.ndim == 2:
            weights = weights[None]
        P, M = self.project(weights)
        L = weights.shape[0]
        H, W = self.shape
        K = self.k
        if mask is None:
            mask = np.ones((H, W), bool)
        index, runs, coefficients = self._compact(np.asarray(mask, bool))
        values = np.empty((len(index), L * 3), np.float32)
        for t, start, stop in runs:                 # one small matrix product per tile
            np.matmul(coefficients[start:stop], P[t].reshape(K, L * 3), out=values[start:stop])
            values[start:stop] += M[t].reshape(-1)
        out = np.zeros((H * W, L * 3), np.float32)
        out[index] = values
        return np.ascontiguousarray(np.moveaxis(out.reshape(H, W, L, 3), 2, 0))

    def _compact(self, mask: np.ndarray):
        """The masked texels grouped by tile: flat texel indices, ``(tile, start, stop)`` runs
        and their coefficients ``(m, K)`` in that order (cached for the last mask)."""
        key = (mask.shape, hash(np.packbits(mask).tobytes()))
        cached = getattr(self, "_compact_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        rows, cols = np.nonzero(mask)
        tiles = self.tile_index(rows, cols)
        order = np.argsort(tiles, kind="stable")
        rows, cols, tiles = rows[order], cols[order], tiles[order]
        starts = np.flatnonzero(np.diff(tiles, prepend=-1)) if len(tiles) else np.zeros(0, int)
        stops = np.append(starts[1:], len(tiles))
        runs = [(int(tiles[a]), int(a), int(b)) for a, b in zip(starts, stops)]
        index = rows * self.shape[1] + cols
        result = (index, runs, np.ascontiguousarray(self.coefficients[rows, cols]))
        self._compact_cache = (key, result)
        return result


class ComponentEncoder:
    """Builds a :class:`Component` tile by tile.

    codec:       a :class:`PCACodec` or :class:`DCTCodec`
    resolution:  ``(width, height)`` of the texture
    channels:    C (3 for the diffuse part, 1 for the specular)
    colour:      RGB of a one-channel component
    """

    def __init__(self, codec, resolution: tuple[int, int], channels: int, colour=None):
        self.codec = codec
        W, H = resolution
        self.channels = channels
        self.K = codec.coefficient_count(channels)
        self.coefficients = np.zeros((H, W, self.K), np.float32)
        self.colour = None if colour is None else np.asarray(colour, np.float64)
        n = len(codec.basis)
        if codec.tile > 0:
            T = codec.tile
            count = (-(-H // T)) * (-(-W // T))
            self.bases = np.zeros((count, self.K, n, channels), np.float32)
            self.mean = np.zeros((count, n, channels), np.float32)
        else:
            self.bases = codec.bases(channels)[None]
            self.mean = None
        self.tile = codec.tile

    def add(self, rows: np.ndarray, cols: np.ndarray, functions: np.ndarray) -> None:
        """Encode the functions ``(m, n, C)`` of texels ``(rows, cols)``, all in one tile of
        the codec's (any texels for a codec with one basis)."""
        functions = np.asarray(functions, dtype=np.float32).reshape(len(rows), -1, self.channels)
        enc = self.codec.encode(functions)
        if self.tile > 0:
            W = self.coefficients.shape[1]
            t = int(rows[0] // self.tile) * (-(-W // self.tile)) + int(cols[0] // self.tile)
            self.bases[t] = enc.bases
            self.mean[t] = enc.mean
        self.coefficients[rows, cols] = quantise(enc.coefficients)

    def place(self, piece: "TileLayer", window, coefficients, bases, mean) -> None:
        """Put one tile's compressed part (a :class:`TileLayer`'s) in place."""
        self.coefficients[window] = coefficients
        if self.tile > 0 and bases is not None:
            W = self.coefficients.shape[1]
            t = piece.ty * (-(-W // self.tile)) + piece.tx
            self.bases[t] = bases
            if mean is not None:
                self.mean[t] = mean

    def finish(self) -> Component:
        return Component(self.coefficients, self.bases, self.mean, self.tile, self.colour)


# -- a layer: one camera's compressed functions -----------------------------------------------------
@dataclass
class CompressedLayer:
    """One source camera's layer, compressed: what the asset stores for it.

    camera:           the source camera's name
    weight:           ``(H, W)`` the camera's blend weight (0 where it has no texel)
    diffuse:          the ``D`` component (C = 3)
    specular:         the ``S`` component (C = 1, colour ``s``)
    view_directions:  ``(H, W, 3)`` ``v0`` (0 where empty)
    shadow_bits:      ``uint32 (H, W, ceil(n / 32))`` packed shadow maps
                      (:func:`pack_shadow_bits` layout)
    """

    camera: str
    weight: np.ndarray
    diffuse: Component
    specular: Component
    view_directions: np.ndarray
    shadow_bits: np.ndarray

    def relight(self, weights: np.ndarray) -> np.ndarray:
        """``(L, H, W, 3)``: the layer relit, ``D`` and ``S s`` together (0 where empty)."""
        mask = self.weight > 0
        return self.diffuse.relight(weights, mask) + self.specular.relight(weights, mask)

    @classmethod
    def merge(cls, parts: list["CompressedLayer"]) -> "CompressedLayer":
        """The layer from pieces compressed over disjoint texel tiles (``compress_layer(...,
        tiles=...)``): every array is the sum of the pieces' (exact: each value comes from
        one piece, the others hold zeros there)."""
        first = parts[0]

        def total(get):
            out = get(first).copy()
            for p in parts[1:]:
                out += get(p)
            return out

        def component(get):
            c = get(first)
            return Component(total(lambda p: get(p).coefficients), total(lambda p: get(p).bases),
                             None if c.mean is None else total(lambda p: get(p).mean), c.tile,
                             c.colour)

        return cls(first.camera, first.weight.copy(), component(lambda p: p.diffuse),
                   component(lambda p: p.specular), total(lambda p: p.view_directions),
                   total(lambda p: p.shadow_bits))

    def save(self, path) -> None:
        """Write the layer (or a piece of it) to an ``.npz``, atomically, as a piece of an
        output the caller owns (:func:`lightstage.core.writer.replace_piece`)."""
        arrays = {"weight": self.weight, "views": self.view_directions, "bits": self.shadow_bits}
        for name, c in (("diffuse", self.diffuse), ("specular", self.specular)):
            arrays[f"{name}_coefficients"] = c.coefficients
            arrays[f"{name}_bases"] = c.bases
            if c.mean is not None:
                arrays[f"{name}_mean"] = c.mean
            arrays[f"{name}_tile"] = np.array(c.tile)
            if c.colour is not None:
                arrays[f"{name}_colour"] = c.colour
        with writer.replace_piece(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, camera=np.array(self.camera), **arrays)

    @classmethod
    def load(cls, path) -> "CompressedLayer":
        z = np.load(path)

        def component(name):
            get = lambda key: z[key] if key in z.files else None  # noqa: E731
            return Component(z[f"{name}_coefficients"], z[f"{name}_bases"], get(f"{name}_mean"),
                             int(z[f"{name}_tile"]), get(f"{name}_colour"))

        return cls(str(z["camera"]), z["weight"], component("diffuse"), component("specular"),
                   z["views"], z["bits"])


# -- the shadow map's storage: one bit per light ----------------------------------------------

def shadow_channels(n_lights: int) -> int:
    """Words of a packed shadow map: one 32-bit word per 32 lights."""
    return -(-int(n_lights) // 32)


def pack_shadow_bits(visible: np.ndarray) -> np.ndarray:
    """Per-light visibility ``bool (..., n)`` packed as the asset's shadow map stores it:
    ``uint32 (..., ceil(n / 32))``, light ``i`` in bit ``i mod 32`` of word ``i // 32``."""
    visible = np.asarray(visible, dtype=bool)
    n = visible.shape[-1]
    padded = np.zeros(visible.shape[:-1] + (32 * shadow_channels(n),), bool)
    padded[..., :n] = visible
    return np.packbits(padded, axis=-1, bitorder="little").view("<u4").astype(np.uint32)


def unpack_shadow_bits(bits: np.ndarray, n_lights: int) -> np.ndarray:
    """The inverse of :func:`pack_shadow_bits`: ``bool (..., n_lights)``."""
    words = np.ascontiguousarray(np.asarray(bits).astype("<u4"))
    unpacked = np.unpackbits(words.view(np.uint8), axis=-1, bitorder="little")
    return unpacked[..., :n_lights].astype(bool)


def layer_codecs(method: str, basis: LightBasis, k: int, specular_rank: int | None = None,
                 **options):
    """The codecs of a layer's diffuse and specular components (PCA: the specular has its
    own, lower rank, :data:`SPECULAR_RANK`; dct: one codec for both)."""
    if method != "pca" and (options or specular_rank is not None):
        raise ValueError("a specular rank and quantisation options are the PCA's")
    codec = make_codec(method, basis, k, **options)
    specular_codec = (make_codec(method, basis, specular_rank or specular_k(k), **options)
                      if method == "pca" else codec)
    return codec, specular_codec


@dataclass
class TileLayer:
    """One camera's layer over one texel tile, compressed: a piece of a
    :class:`CompressedLayer` (what a pipeline task writes, and the asset's files are assembled
    from tile by tile). Values are those the asset stores: coefficients, bases and means as
    half floats (exact: the codecs round them so).

    camera:                  the source camera's name
    ty, tx, y0, y1, x0, x1:  the texel tile (``Tile``'s index and bounds)
    diffuse, specular:       ``(coefficients (h, w, K), bases (K, n, C), mean (n, C) or
                             None)``; bases and mean None for a codec with one basis (dct:
                             the same for every tile, :meth:`Component` of the layer)
    view_directions:         ``float32 (h, w, 3)``
    shadow_bits:             ``uint32 (h, w, words)``
    """

    camera: str
    ty: int
    tx: int
    y0: int
    y1: int
    x0: int
    x1: int
    diffuse: tuple
    specular: tuple
    view_directions: np.ndarray
    shadow_bits: np.ndarray

    def save(self, path) -> None:
        """Write the piece to an ``.npz`` (uncompressed: a scratch piece), atomically
        (:func:`lightstage.core.writer.replace_piece`)."""
        arrays = {"camera": np.array(self.camera),
                  "tile": np.array([self.ty, self.tx, self.y0, self.y1, self.x0, self.x1]),
                  "views": self.view_directions, "bits": self.shadow_bits}
        for name, (coefficients, bases, mean) in (("diffuse", self.diffuse),
                                                  ("specular", self.specular)):
            arrays[f"{name}_coefficients"] = coefficients
            if bases is not None:
                arrays[f"{name}_bases"] = bases
            if mean is not None:
                arrays[f"{name}_mean"] = mean
        with writer.replace_piece(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)

    @classmethod
    def load(cls, path, parts=None) -> "TileLayer":
        """The piece at ``path``; ``parts``: only these arrays (``diffuse_coefficients``,
        ``diffuse_bases``, ``views``, ...), the others None (a reader of one file reads only
        its part)."""
        with np.load(path) as z:
            def get(key):
                if key not in z.files or (parts is not None and key not in parts):
                    return None
                return z[key]
            ty, tx, y0, y1, x0, x1 = (int(v) for v in z["tile"])
            return cls(str(z["camera"]), ty, tx, y0, y1, x0, x1,
                       tuple(get(f"diffuse_{p}") for p in ("coefficients", "bases", "mean")),
                       tuple(get(f"specular_{p}") for p in ("coefficients", "bases", "mean")),
                       get("views"), get("bits"))


def compress_tiles(baker, camera: str, method: str = DEFAULT_METHOD, k: int = DEFAULT_K,
                   tiles=None, specular_rank: int | None = None, **options):
    """Bake and compress one camera's layer tile by tile: yields a :class:`TileLayer` per
    texel tile the camera sees (of ``tiles``, default all), holding one tile's functions at a
    time. ``specular_rank``: the PCA rank of the specular component (default
    :func:`specular_k`); ``options``: the PCA's quantisation (:func:`make_codec`)."""
    codec, specular_codec = layer_codecs(method, baker.basis, k, specular_rank, **options)
    if codec.tile and codec.tile != baker.tile:
        raise ValueError(f"the bake's tile ({baker.tile}) must be the PCA tile ({codec.tile})")
    words = shadow_channels(len(baker.basis))
    for lt in baker.layer_tiles(camera, desc=f"bake+{method} {camera}", tiles=tiles):
        t = lt.tile
        h, w = t.shape
        lr, lc = lt.local

        def encode(c, functions):
            enc = c.encode(functions)
            K = enc.coefficients.shape[1]
            coefficients = np.zeros((h, w, K), np.float16)
            coefficients[lr, lc] = enc.coefficients            # exact halves (the codecs')
            if not c.tile:                                     # one basis: the layer's
                return coefficients, None, None
            return (coefficients, enc.bases.astype(np.float16),
                    None if enc.mean is None else enc.mean.astype(np.float16))

        views = np.zeros((h, w, 3), np.float32)
        views[lr, lc] = lt.view_directions
        bits = np.zeros((h, w, words), np.uint32)
        bits[lr, lc] = pack_shadow_bits(lt.shadow)
        yield TileLayer(camera, t.ty, t.tx, t.y0, t.y1, t.x0, t.x1,
                        encode(codec, lt.diffuse), encode(specular_codec, lt.specular[..., None]),
                        views, bits)


def compress_layer(baker, camera: str, method: str = DEFAULT_METHOD, k: int = DEFAULT_K,
                   tiles=None, specular_rank: int | None = None, **options) -> CompressedLayer:
    """Bake and compress one camera's layer tile by tile (memory: one tile's functions, plus
    the whole layer this returns), from the pieces of :func:`compress_tiles`.
    ``specular_rank``: the PCA rank of the specular component (default :func:`specular_k`);
    ``options``: the PCA's quantisation (:func:`make_codec`).

    tiles: only these texel tiles (the others stay empty): a share of the work, the pieces
    added up by :meth:`CompressedLayer.merge` (their texels and tiles are disjoint, so the sum
    is exactly the whole layer's)."""
    codec, specular_codec = layer_codecs(method, baker.basis, k, specular_rank, **options)
    resolution = baker.texel_resolution
    W, H = resolution
    diffuse = ComponentEncoder(codec, resolution, 3)
    specular = ComponentEncoder(specular_codec, resolution, 1, colour=WHITE)
    views = np.zeros((H, W, 3), np.float32)
    bits = np.zeros((H, W, shadow_channels(len(baker.basis))), np.uint32)
    for piece in compress_tiles(baker, camera, method, k, tiles, specular_rank, **options):
        window = (slice(piece.y0, piece.y1), slice(piece.x0, piece.x1))
        for encoder, part in ((diffuse, piece.diffuse), (specular, piece.specular)):
            encoder.place(piece, window, *part)
        views[window] = piece.view_directions
        bits[window] = piece.shadow_bits
    return CompressedLayer(camera, baker.weight(camera).copy(), diffuse.finish(),
                           specular.finish(), views, bits)


class Blend:
    """Layers' relit textures ``(L, H, W, 3)`` blended by their weights ``(H, W)`` (section
    4.5: the cameras blended over their overlap), added one layer at a time (so a caller
    need hold one layer's data at a time); :meth:`result` is 0 where no layer has the
    texel."""

    def __init__(self):
        self.total = 0.0        # sum of the weights (float64)
        self.out = 0.0          # sum of weight x relit (float32)

    def add(self, relit: np.ndarray, weight: np.ndarray) -> None:
        self.total = self.total + np.asarray(weight, np.float64)
        self.out = self.out + relit * np.asarray(weight, np.float32)[None, :, :, None]

    def result(self) -> np.ndarray:
        total = np.asarray(self.total)
        scale = np.where(total > 0, 1.0 / np.maximum(total, 1e-30), 0.0).astype(np.float32)
        return self.out * scale[None, :, :, None]


def blend(relit: list[np.ndarray], weights: list[np.ndarray]) -> np.ndarray:
    """:class:`Blend` of the layers' relit textures ``relit`` by their ``weights``."""
    acc = Blend()
    for r, w in zip(relit, weights):
        acc.add(r, w)
    return acc.result()
