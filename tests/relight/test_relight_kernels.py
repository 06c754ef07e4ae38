"""The relight kernels against numpy references computed here: the compressed component relit
from its 8-bit codes (lightstage.asset.relight_kernel) and the field relit tile by tile
(lightstage.relight.weighted_sum), both equal to float64 sums and to the results of the numpy
paths they replace, to float32 rounding."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.asset.relight_kernel import (
    CODE_MAX, CodedComponent, code_sum, relight_layer, relight_reference,
)
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.field.store import ReflectanceField
from lightstage.relight.weighted_sum import channel_matrix, relight_field, relight_rows
from lightstage.texture import compress

GRID = (16, 8)
WHITE = np.full(3, 1 / np.sqrt(3))


@pytest.fixture(scope="module")
def basis():
    return LightBasis.from_grid(*GRID)


def encoded(basis, codec, C, colour, rng, W=150, H=90, share=0.4):
    """A component over a ``W x H`` texture (not a whole number of 64-texel tiles) of random
    functions at a random ``share`` of the texels, encoded tile by tile as publish does; and
    the texel mask."""
    enc = compress.ComponentEncoder(codec, (W, H), C, colour)
    texels = rng.random((H, W)) < share
    n = len(basis)
    for ty in range(0, H, compress.PCA_TILE):
        for tx in range(0, W, compress.PCA_TILE):
            rows, cols = np.nonzero(texels[ty:ty + 64, tx:tx + 64])
            if len(rows):
                F = rng.uniform(0, 0.2, (len(rows), n, C)) * rng.uniform(0.1, 3.0)
                enc.add(rows + ty, cols + tx, F.astype(np.float32))
    return enc.finish(), texels


def close(got, want):
    """Equal to float32 rounding: sums of some 10^2 to 10^3 float32 products."""
    scale = np.abs(want).max()
    assert scale > 0
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6 * scale)


@pytest.mark.parametrize("method, options, exact", [
    ("pca", {}, True),                                             # 8-bit codes (the default)
    ("pca", {"coefficient_bits": None, "basis_bits": None}, False),   # before the quantisation
    ("dct", {}, False),                                            # half floats, one basis
])
def test_compressed_relight_equals_the_reference(basis, method, options, exact,
                                                 rng=np.random.default_rng(3)):
    codec = compress.make_codec(method, basis, 6, **options)
    for C, colour in ((3, None), (1, WHITE)):
        comp, texels = encoded(basis, codec, C, colour, rng)
        coded = CodedComponent(comp)
        assert coded.exact_codes == exact
        if exact:
            # the codes are the stored values exactly: code times the tile's power of two
            assert coded.codes.dtype == np.int8 and np.abs(coded.codes).max() <= CODE_MAX
            rows, cols = np.nonzero(np.ones(comp.shape, bool))
            r = coded.tile_row[comp.tile_index(rows, cols)]
            assert np.all(r >= 0)
            values = coded.codes[rows, cols] * coded.code_power[r]
            assert np.array_equal(values, comp.coefficients[rows, cols])
            B = coded.basis.astype(np.float32) * coded.basis_power[:, None, :, None]
            assert np.array_equal(np.moveaxis(B, 1, 3), comp.bases[comp.used_tiles()])
        weights = rng.uniform(0, 2, (3, len(basis), 3))
        rows, cols = np.nonzero(texels)
        want = relight_reference(comp, weights, rows, cols)            # float64, numpy
        got = coded.relight(coded.lit(weights), rows, cols)
        assert got.shape == want.shape == (3, len(rows), 3)
        close(got, want)
        close(comp.relight(weights, texels)[:, rows, cols], want)     # the numpy path, as before
        # the reference itself, from the decoded functions summed over the lights (eq. 4)
        F = comp.decode(rows, cols).astype(np.float64)
        F = F * (WHITE if C == 1 else 1.0)
        close(np.einsum("mnc,lnc->lmc", F, weights), want)
        # added into an image at given indices, a texel subset in any order
        pick = rng.permutation(len(rows))[: len(rows) // 3]
        out = np.ones((3, comp.shape[0] * comp.shape[1], 3), np.float32)
        index = rows[pick] * comp.shape[1] + cols[pick]
        coded.relight(coded.lit(weights), rows[pick], cols[pick], out=out, index=index)
        close(out[:, index] - 1.0, want[:, pick])
        untouched = np.ones(out.shape[1], bool)
        untouched[index] = False
        assert np.all(out[:, untouched] == 1.0)
        # texel sets of one length, kept and reused: each relights its own texels
        lit = coded.lit(weights)
        for _ in range(2):
            for seed in (1, 2):
                order = np.random.default_rng(seed).permutation(len(rows))
                close(coded.relight(lit, rows[order].copy(), cols[order].copy()),
                      want[:, order])


@pytest.mark.parametrize("lightings", [1, 2])
def test_a_layer_relit_in_one_pass_equals_its_components_apart(basis, lightings,
                                                               rng=np.random.default_rng(7)):
    """relight_layer (diffuse and specular in one pass over the texels) adds the same as the
    two components' references, at a texel subset in any order."""
    codec, specular_codec = compress.layer_codecs("pca", basis, 6)
    diffuse, texels = encoded(basis, codec, 3, None, rng, share=0.5)
    specular, _ = encoded(basis, specular_codec, 1, WHITE, rng, share=1.0)
    parts = [CodedComponent(diffuse), CodedComponent(specular)]
    rows, cols = np.nonzero(texels)
    pick = rng.permutation(len(rows))[: 2 * len(rows) // 3]
    rows, cols = rows[pick], cols[pick]
    weights = rng.uniform(0, 2, (lightings, len(basis), 3))
    want = sum(relight_reference(c, weights, rows, cols) for c in (diffuse, specular))
    W = diffuse.shape[1]
    out = np.zeros((lightings, diffuse.shape[0] * W, 3), np.float32)
    relight_layer(parts, [p.lit(weights) for p in parts], rows, cols, out, rows * W + cols)
    close(out[:, rows * W + cols], want)
    assert np.count_nonzero(np.any(out != 0, axis=(0, 2))) <= len(rows)
    alone = np.zeros_like(out)                     # one part: the same as its own relight
    relight_layer([parts[0], None], [parts[0].lit(weights), None], rows, cols, alone,
                  rows * W + cols)
    close(alone[:, rows * W + cols], relight_reference(diffuse, weights, rows, cols))


def test_a_texel_in_a_tile_without_bases_stays_as_it_is(basis, rng=np.random.default_rng(4)):
    codec = compress.make_codec("pca", basis, 4)
    enc = compress.ComponentEncoder(codec, (128, 64), 3)
    rows, cols = np.nonzero(rng.random((64, 64)) < 0.5)
    enc.add(rows, cols, rng.uniform(0, 0.2, (len(rows), len(basis), 3)).astype(np.float32))
    comp = enc.finish()                                   # tile 0 encoded, tile 1 empty
    coded = CodedComponent(comp)
    assert coded.exact_codes and list(coded.tile_row) == [0, -1]
    weights = rng.uniform(0, 1, (1, len(basis), 3))
    r = np.r_[rows, [5, 6]]
    c = np.r_[cols, [70, 100]]                            # two texels in the empty tile
    got = coded.relight(coded.lit(weights), r, c)
    close(got, relight_reference(comp, weights, r, c))
    assert np.all(got[:, -2:] == 0.0)


def test_code_sum_reads_every_code(rng=np.random.default_rng(5)):
    codes = rng.integers(-127, 128, (1001, 96)).astype(np.int8)
    assert code_sum(codes) == int(codes.astype(np.int64).sum())


def test_relight_rows_equals_the_channel_matrix_product(rng=np.random.default_rng(6)):
    n, h, w = 37, 5, 7
    R = rng.uniform(-1, 1, (h * w, n * 3)).astype(np.float32)
    weights = rng.uniform(0, 1, (1, n, 3))
    out = np.full((1, 9, 11, 3), -1.0, np.float32)
    W = channel_matrix(weights)
    relight_rows(R, np.ascontiguousarray(W.T), out, 2, 3, w)
    want = (R.astype(np.float64) @ W.astype(np.float64)).reshape(h, w, 3)
    close(out[0, 2:2 + h, 3:3 + w], want)
    outside = np.ones((9, 11), bool)
    outside[2:2 + h, 3:3 + w] = False
    assert np.all(out[0][outside] == -1.0)                # only the tile's pixels written


@pytest.fixture(scope="module")
def small_field(tmp_path_factory, basis):
    """A field of one 45 x 30 camera in 16-pixel tiles (edge tiles on both sides) with two
    empty tiles (no chunk stored) and its functions."""
    rng = np.random.default_rng(7)
    n = len(basis)
    cam = Camera.look_at("left", [0, 0, 5], [0, 0, 0], 45, 30, 60.0)
    functions = rng.uniform(0, 0.3, (30, 45, n, 3)).astype(np.float32)
    functions[:16, :16] = 0.0                              # an empty tile: no chunk
    functions[16:, 32:] = 0.0                              # an empty edge tile
    path = tmp_path_factory.mktemp("field") / "field"
    field = ReflectanceField.create(path, basis, tile=16)
    field.add_camera(cam, color_space="Linear Rec.709 (sRGB)")
    for t in field.tiles("left"):
        if np.any(functions[t.y0:t.y1, t.x0:t.x1]):
            field.write_tile("left", t, functions[t.y0:t.y1, t.x0:t.x1])
    return ReflectanceField.open(field.commit()), functions


@pytest.mark.parametrize("lightings, threads", [(1, 1), (1, 2), (3, 1), (3, 2)])
def test_relight_field_equals_the_eq4_sum(small_field, basis, lightings, threads,
                                          rng=np.random.default_rng(8)):
    field, functions = small_field
    assert sum(field.tile_is_empty("left", t) for t in field.tiles("left")) == 2
    weights = rng.uniform(0, 1, (lightings, len(basis), 3))
    got = relight_field(field, "left", weights, threads=threads)
    want = np.einsum("yxnc,knc->kyxc", functions.astype(np.float64), weights)
    assert got.shape == (lightings, 30, 45, 3) and got.dtype == np.float32
    close(got, want)
    assert np.all(got[:, :16, :16] == 0.0)
