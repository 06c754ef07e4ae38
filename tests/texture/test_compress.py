"""Compression of texel reflectance functions (lightstage.texture.compress), against answers computed
independently: exact low-rank data, numpy's SVD, scipy's DCT, direct eq. 4 sums."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.fft

from lightstage.texture import compress
from lightstage.core.basis import LightBasis
from lightstage.core.errors import LightstageError
from lightstage.relight.weighted_sum import relight_functions
from lightstage.core.sphere import fibonacci_directions

GRID = (16, 8)


@pytest.fixture(scope="module")
def basis():
    return LightBasis.from_grid(*GRID)


def low_rank(rng, m, n, C, rank, scale=0.1):
    """Functions ``(m, n, C)`` = mean + rank-``rank`` combination (a PCA's exact model)."""
    mean = rng.uniform(0.0, scale, (n * C,))
    axes = rng.normal(size=(rank, n * C)) * scale
    coeff = rng.normal(size=(m, rank))
    return (mean + coeff @ axes).reshape(m, n, C).astype(np.float32)


def test_pca_reproduces_data_of_its_own_rank(basis, rng=np.random.default_rng(1)):
    n = len(basis)
    for C, m in ((3, 900), (1, 40)):            # randomised SVD, and the exact small path
        F = low_rank(rng, m, n, C, rank=6)
        enc = compress.PCACodec(basis, 6, coefficient_bits=None, basis_bits=None).encode(F)
        assert enc.bases.shape == (6, n, C) and enc.mean.shape == (n, C)
        rec = np.tensordot(compress.quantise(enc.coefficients), enc.bases, axes=(1, 0)) + enc.mean
        # half-float storage: relative error of a few 1e-4
        assert np.abs(rec - F).max() <= 3e-3 * np.abs(F).max()


def test_pca_error_is_that_of_the_optimal_truncation(basis, rng=np.random.default_rng(2)):
    n = len(basis)
    F = low_rank(rng, 1500, n, 3, rank=40) + rng.normal(0, 1e-3, (1500, n, 3)).astype(np.float32)
    k = 12
    X = F.reshape(len(F), -1).astype(np.float64)
    Xc = X - X.mean(axis=0)
    s = np.linalg.svd(Xc, compute_uv=False)
    optimal = np.sqrt(np.sum(s[k:] ** 2))                      # Eckart-Young
    enc = compress.PCACodec(basis, k, coefficient_bits=None, basis_bits=None).encode(F)
    rec = np.tensordot(enc.coefficients, enc.bases, axes=(1, 0)) + enc.mean
    error = np.linalg.norm((rec.reshape(len(F), -1) - X))
    assert optimal <= error <= 1.02 * optimal
    # quantised (the default): the coefficients' noise is QUANTISATION_NOISE of the truncation
    # error's energy, the 8-bit bases add little: within sqrt(1 + noise) of the optimum (3%)
    enc = compress.PCACodec(basis, k).encode(F)
    rec = np.tensordot(enc.coefficients, enc.bases, axes=(1, 0)) + enc.mean
    error = np.linalg.norm((rec.reshape(len(F), -1) - X))
    assert optimal <= error <= 1.03 * np.sqrt(1.0 + compress.QUANTISATION_NOISE) * optimal


def test_quantised_pca_stores_small_integer_codes(basis, rng=np.random.default_rng(7)):
    """Coefficients: codes of at most COEFFICIENT_BITS bits times a power of two per
    coefficient; bases: BASIS_BITS-bit codes times a power of two per vector; both exact in a
    half float (what the EXR and the .npz store), and the reconstruction close to the data
    for exactly low-rank data (no truncation error: the 8-bit ranges set the steps)."""
    n = len(basis)
    F = low_rank(rng, 700, n, 3, rank=5)
    enc = compress.PCACodec(basis, 8).encode(F)
    a, B = enc.coefficients, enc.bases.reshape(8, -1)
    assert np.array_equal(compress.quantise(a), a) and np.array_equal(compress.quantise(B), B)
    for j in range(8):
        live = a[:, j][a[:, j] != 0]
        if len(live):
            unit = np.min(np.abs(live))
            codes = a[:, j] / 2.0 ** np.floor(np.log2(unit))
            assert np.allclose(codes, np.round(codes)) and np.abs(codes).max() <= 127
        b = B[j][B[j] != 0]
        if len(b):
            codes = B[j] / 2.0 ** np.floor(np.log2(np.min(np.abs(b))))
            assert (np.allclose(codes, np.round(codes))
                    and np.abs(codes).max() <= 2 ** (compress.BASIS_BITS - 1) - 1)
    rec = np.tensordot(a, enc.bases, axes=(1, 0)) + enc.mean
    X = F.reshape(len(F), -1)
    snr = 10 * np.log10(np.sum((X - X.mean(0)) ** 2) / np.sum((rec.reshape(len(F), -1) - X) ** 2))
    # 8-bit codes on both sides of the product, steps set by the peaks (peak / rms ~ 3.5):
    # about 6 dB a bit less 11 dB each, 36 to 38 dB together
    assert snr > 34


def test_power_of_two_codes_are_exact_half_floats(rng=np.random.default_rng(8)):
    x = rng.normal(size=(4, 300)) * np.array([[1e-3], [1.0], [30.0], [1e-6]])
    for bits in (8, 10):
        q = compress.power_of_two_codes(x, bits)
        assert np.array_equal(q.astype(np.float16).astype(np.float32), q)
        top = 2 ** (bits - 1) - 1
        for row, xr in zip(q, x):
            # the smallest power that holds the row, but no finer than half's 2^-24
            step = 2.0 ** max(np.ceil(np.log2(np.abs(xr).max() / top)), -24)
            assert np.abs(row - xr).max() <= 0.5 * step + 1e-6 * np.abs(xr).max()
            assert np.abs(row / step).max() <= top


def test_specular_rank(basis):
    assert compress.specular_k(compress.DEFAULT_K) == round(compress.DEFAULT_K
                                                           * compress.SPECULAR_RANK)
    assert compress.specular_k(1) == 1


def test_zigzag_is_jpegs_order():
    # the JPEG standard's zig-zag sequence of an 8 x 8 block, first 15 entries (row, column)
    jpeg = [(0, 0), (0, 1), (1, 0), (2, 0), (1, 1), (0, 2), (0, 3), (1, 2), (2, 1), (3, 0),
            (4, 0), (3, 1), (2, 2), (1, 3), (0, 4)]
    assert [tuple(x) for x in compress.zigzag(8, 8)[:15]] == jpeg
    z = compress.zigzag(4, 6)
    assert len({tuple(x) for x in z}) == 24 and np.all(np.diff(z.sum(axis=1)) >= 0)


def test_dct_cosines_are_orthonormal_and_are_scipys_transform(basis, rng=np.random.default_rng(3)):
    k = 20
    B = compress.dct_cosines(basis.grid, k)
    assert np.allclose(B @ B.T, np.eye(k), atol=1e-12)
    # coefficient j of scipy's orthonormal DCT of a function image is its dot product with B_j
    f = rng.normal(size=len(basis))
    spectrum = scipy.fft.dctn(basis.as_image(f), norm="ortho")
    freq = compress.zigzag(GRID[1], GRID[0])[:k]
    assert np.allclose(B @ f, spectrum[freq[:, 0], freq[:, 1]], atol=1e-12)


def test_dct_relights_in_the_compressed_domain(basis, rng=np.random.default_rng(4)):
    k = 10
    codec = compress.DCTCodec(basis, k)
    # functions in the span of the k lowest cosines come back exactly (up to half rounding)
    coeff = rng.normal(size=(50, 3, k))
    F = np.einsum("mck,kn->mnc", coeff, codec.cosines).astype(np.float32)
    enc = codec.encode(F)
    assert enc.coefficients.shape == (50, 3 * k) and enc.mean is None
    assert np.allclose(enc.coefficients, coeff.reshape(50, 3 * k), atol=1e-5)
    rec = np.tensordot(enc.coefficients, enc.bases, axes=(1, 0))
    assert np.abs(rec - F).max() <= 2e-3 * np.abs(F).max()
    # the relit value is the dot product of the function's and the light map's coefficients
    weights = rng.uniform(0, 1, (2, len(basis), 3))
    light = compress.dct_relight_coefficients(codec, weights)             # (L, k, 3)
    dots = np.einsum("mck,lkc->lmc", enc.coefficients.reshape(50, 3, k), light)
    assert np.allclose(dots, relight_functions(F.astype(np.float64), weights), rtol=1e-4,
                       atol=1e-6)


def test_dct_needs_a_grid_basis():
    scattered = LightBasis.scattered(fibonacci_directions(64, 0.0, np.radians(150)))
    with pytest.raises(LightstageError, match="dct needs a grid basis"):
        compress.make_codec("dct", scattered, 8)
    compress.make_codec("pca", scattered, 8)          # PCA takes any basis


@pytest.mark.parametrize("method", ["pca", "dct"])
def test_relighting_from_coefficients_equals_relighting_the_decoded_functions(
        basis, method, rng=np.random.default_rng(5)):
    """Component.relight (bases projected once per tile, k multiply-adds per texel) against
    eq. 4 summed over the decoded functions, on a texture that is not a whole number of
    tiles, for a colour and a light-coloured component."""
    codec = compress.make_codec(method, basis, 6)
    W, H = 150, 90
    n = len(basis)
    white = np.full(3, 1 / np.sqrt(3))
    for C, colour in ((3, None), (1, white)):
        enc = compress.ComponentEncoder(codec, (W, H), C, colour)
        texels = rng.random((H, W)) < 0.4
        for ty in range(0, H, compress.PCA_TILE):
            for tx in range(0, W, compress.PCA_TILE):
                rows, cols = np.nonzero(texels[ty:ty + 64, tx:tx + 64])
                if len(rows):
                    enc.add(rows + ty, cols + tx,
                            rng.uniform(0, 0.2, (len(rows), n, C)).astype(np.float32))
        comp = enc.finish()
        weights = rng.uniform(0, 2, (3, n, 3))
        relit = comp.relight(weights)
        rows, cols = np.nonzero(texels)
        F = comp.decode(rows, cols).astype(np.float64)
        if C == 1:
            F = F * white
        expected = relight_functions(F, weights)                        # (L, m, 3)
        assert np.allclose(relit[:, rows, cols], expected, rtol=1e-4, atol=1e-5)
        masked = comp.relight(weights, texels)                          # only a layer's texels
        assert np.allclose(masked[:, rows, cols], expected, rtol=1e-4, atol=1e-5)
        assert np.all(masked[:, ~texels] == 0)


@pytest.mark.parametrize("shape", [(7, 75), (2, 3, 32), (4, 1), (3, 2, 65)])
def test_shadow_bits_pack_one_light_per_bit(shape, rng=np.random.default_rng(6)):
    visible = rng.random(shape) > 0.5
    n = shape[-1]
    bits = compress.pack_shadow_bits(visible)
    assert bits.dtype == np.uint32 and bits.shape == shape[:-1] + (-(-n // 32),)
    assert compress.shadow_channels(n) == bits.shape[-1]
    # light i is bit i % 32 of word i // 32: the words summed from their bits, independently
    expected = np.zeros(bits.shape, np.uint64)
    for i in range(n):
        expected[..., i // 32] += visible[..., i].astype(np.uint64) << np.uint64(i % 32)
    assert np.array_equal(bits, expected)
    assert np.array_equal(compress.unpack_shadow_bits(bits, n), visible)
    # the padding bits above light n - 1 are zero: only light 31 of 32 set reads 1 << 31
    one = np.zeros((1, 32), bool)
    one[0, 31] = True
    assert compress.pack_shadow_bits(one).tolist() == [[1 << 31]]


def test_blend_weights_the_layers():
    a = np.full((1, 2, 2, 3), 1.0, np.float32)
    b = np.full((1, 2, 2, 3), 3.0, np.float32)
    wa = np.array([[1.0, 0.0], [0.25, 0.0]])
    wb = np.array([[1.0, 2.0], [0.75, 0.0]])
    out = compress.blend([a, b], [wa, wb])
    assert np.allclose(out[0, ..., 0], [[2.0, 3.0], [2.5, 0.0]])


def test_pooled_component_decodes_each_cells_weighted_sum(rng=np.random.default_rng(11)):
    """Component.pooled: decoding the pooled component gives, per cell, the weighted sum of
    the decoded functions over its lights (summed here light by light), for a colour and a
    one-channel component; a cell without a light is an error."""
    basis = LightBasis.from_grid(16, 8)
    coarse, cell = basis.merged(2)
    weight = basis.solid_angles / coarse.solid_angles[cell]
    n = len(basis)
    for C in (3, 1):
        enc = compress.ComponentEncoder(compress.make_codec("pca", basis, 5), (100, 70), C)
        rows, cols = np.nonzero(rng.random((70, 100)) < 0.5)
        enc.add(rows, cols, rng.uniform(0, 0.2, (len(rows), n, C)).astype(np.float32))
        comp = enc.finish()
        F = comp.decode(rows, cols).astype(np.float64)
        want = np.zeros((len(rows), len(coarse), C))
        for i in range(n):
            want[:, cell[i]] += F[:, i] * weight[i]
        got = comp.pooled(cell, weight, len(coarse)).decode(rows, cols)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
        # stored uncompressed (method none): the same sums of its functions
        from lightstage.asset.texel_field import RawComponent
        image = np.zeros((70, 100, n * C), np.float32)
        image[rows, cols] = F.reshape(len(rows), -1)
        raw = RawComponent(image, n).pooled(cell, weight, len(coarse))
        np.testing.assert_allclose(raw.decode(rows, cols), want, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError):
        comp.pooled(cell, weight, len(coarse) + 1)
