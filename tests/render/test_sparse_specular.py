"""The per-view specular operator kept as its entries (lightstage.render.shading.sparse_specular):
held equal to a numpy reference of eq. 9's change of variables written here, relit as its
dense form is, its 16-bit codes within half a step, and as close to the simulator's own
specular at the new view as that reference."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.core import skin
from lightstage.core.basis import LightBasis
from lightstage.render import shading
from lightstage.simulate.render import sample_camera, shade, visibility
from lightstage.simulate.scene import HEAD, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
from lightstage.texture.compress import pack_shadow_bits
from tests.render.test_view_operator import light_maps as view_light_maps

ETA = 1.4


@pytest.fixture(scope="module")
def texels():
    """The head seen from azimuth -30 (its pixels as texels), its specular samples and
    shadow maps on the 64 x 32 grid, the new view from azimuth 15 (5 up), and the
    simulator's own specular part seen from there."""
    scene = Scene(SceneDescription())
    opts = SimulationOptions(out=None, size=(48, 36))
    left = make_camera(CameraPlacement("left", -30), opts)
    new = make_camera(CameraPlacement("new", 15, 5), opts)
    s = sample_camera(scene, left)
    s = s.subset(np.flatnonzero((s.part == HEAD) & (s.normals[:, 2] > 0.3)))
    basis = LightBasis.from_grid(64, 32)
    vn = new.view_directions(s.points)
    sp, truth = [], []
    moved = s.subset(np.arange(len(s)))
    moved.views = vn
    for a in range(0, len(basis), 512):
        sp.append(shade(scene, s, basis.directions[a:a + 512])[1])
        truth.append(shade(scene, moved, basis.directions[a:a + 512])[1])
    S = np.concatenate(sp, 1)[..., 0] * np.sqrt(3)
    truth = np.concatenate(truth, 1)[..., 0] * np.sqrt(3)
    lit = visibility(scene, s, basis.directions) > 0
    return s, basis, S, lit, vn, truth * lit


def light_maps(basis):
    """A sky, random cells and a sun (test_view_operator's), named."""
    return list(zip(("sky", "random", "sun"), view_light_maps(basis)))


def _fresnel(c, eta):
    c = np.clip(c, 1e-9, 1.0)
    g = np.sqrt(eta * eta - 1.0 + c * c)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def _vgroove(nh, nv, nl, vh):
    inv = 2.0 * nh / np.maximum(vh, 1e-9)
    return np.clip(np.minimum(inv * nv, inv * nl), 0.0, 1.0)


def octahedral_cell(d, N):
    """The cell ``(row, col)`` of directions ``d (m, 3)`` in an ``N x N`` octahedral map (the
    inverse of shading.octahedral_directions)."""
    d = d / np.abs(d).sum(1, keepdims=True)
    u, v = d[:, 0], d[:, 2]
    lower = d[:, 1] < 0
    u, v = (np.where(lower, (1 - np.abs(v)) * np.where(u >= 0, 1, -1), u),
            np.where(lower, (1 - np.abs(u)) * np.where(v >= 0, 1, -1), v))
    col = np.clip(((u + 1) * 0.5 * N).astype(int), 0, N - 1)
    row = np.clip(((v + 1) * 0.5 * N).astype(int), 0, N - 1)
    return row, col


def reference_lobe(S, solid, floor):
    """A texel's lobe as eq. 9 moves it, in float64 numpy: ``S_q dOmega_q`` on the samples
    at least ``floor`` times its largest, scaled to keep its positive sum; 0 elsewhere."""
    S = np.asarray(S, np.float64)
    weights = np.where(S > 0, S, 0.0) * solid
    keep = (S >= floor * S.max(1, keepdims=True)) & (S > 0)
    kept = np.where(keep, weights, 0.0)
    gain = weights.sum(1, keepdims=True) / np.maximum(kept.sum(1, keepdims=True), 1e-300)
    return kept * gain


def reference_operator(S, lit, normal, v0, vn, basis, eta, floor=None):
    """Eq. 9 by the change of variables l_q -> l_p in float64 numpy over each texel's lobe
    (:func:`reference_lobe` at ``floor``, default shading.LOBE_FLOOR), the new light that
    of l_p's cell in the renderer's table (shading.light_lookup, checked on its own in
    test_render_shading.py): ``(T, n)``."""
    T, n = S.shape
    lobe = reference_lobe(S, basis.solid_angles, shading.LOBE_FLOOR if floor is None else floor)
    L = basis.directions
    lut = shading.light_lookup(basis)
    out = np.zeros((T, n))
    nv0 = np.sum(normal * v0, -1)
    nvn = np.sum(normal * vn, -1)
    for t in range(T):
        if nv0[t] <= 0 or nvn[t] <= 0:
            continue
        q = np.flatnonzero(lobe[t] > 0)
        lq = L[q]
        H = v0[t] + lq
        H /= np.linalg.norm(H, axis=1, keepdims=True)
        h_v0, h_vn = H @ v0[t], H @ vn[t]
        lp = 2 * h_vn[:, None] * H - vn[t]
        n_lq, n_lp, nh = lq @ normal[t], lp @ normal[t], H @ normal[t]
        g_old = _vgroove(nh, nv0[t], n_lq, h_v0)
        g_new = _vgroove(nh, nvn[t], n_lp, h_vn)
        p = lut[octahedral_cell(lp, len(lut))]
        ok = (n_lq > 0) & (h_v0 > 0) & (h_vn > 0) & (n_lp > 0) & (g_old > 1e-6) & lit[t, p]
        ratio = (g_new * _fresnel(h_vn, eta) * nv0[t]) / (
            np.maximum(g_old, 1e-6) * _fresnel(h_v0, eta) * nvn[t])
        w = lobe[t, q] * ratio * h_vn / np.maximum(h_v0, 1e-9)
        np.add.at(out[t], p[ok], w[ok])
    return out


def _op(texels, vn=None):
    s, basis, S, lit, vn0, _ = texels
    return shading.sparse_specular(S, pack_shadow_bits(lit), s.normals, s.views,
                                   vn0 if vn is None else vn, basis, ETA)


def _psnr(x, ref):
    return 20 * np.log10(np.abs(ref).max() / np.sqrt(np.mean((x - ref) ** 2)))


def test_sparse_operator_is_the_reference_change_of_variables(texels):
    """Relit under a sky, random cells and a sun, the kernel's operator (float32 geometry,
    the light table, 16-bit codes) is the numpy reference's to within 1e-3 (relative L1)
    and 50 dB; the entries are a fraction of the lights."""
    s, basis, S, lit, vn, _ = texels
    op = _op(texels)
    ref = reference_operator(S, lit, s.normals, s.views, vn, basis, ETA)
    assert op.start[-1] == pytest.approx(np.count_nonzero(ref), rel=0.02)
    assert op.start[-1] < 0.5 * S.size
    for name, lm in light_maps(basis):
        got = shading.relight_sparse(op, lm)
        want = (ref @ lm) * skin.WHITE
        rel = np.abs(got - want).sum() / np.abs(want).sum()
        print(f"sparse vs numpy reference, {name}: L1 {rel:.2e}, {_psnr(got, want):.1f} dB")
        assert rel < 1e-4 and _psnr(got, want) > 90


def test_relight_sparse_is_the_dense_relight(texels):
    """relight_sparse equals the dense form's matrix product (relight_specular) for every
    light map, and build_specular is that dense form."""
    s, basis, S, lit, vn, _ = texels
    op = _op(texels)
    dense = op.dense()
    np.testing.assert_array_equal(dense, shading.build_specular(S, lit, s.normals, s.views, vn,
                                                                basis, ETA))
    for _, lm in light_maps(basis):
        want = shading.relight_specular(dense, lm[None])[0]
        np.testing.assert_allclose(shading.relight_sparse(op, lm), want, rtol=1e-5,
                                   atol=1e-6 * np.abs(want).max())


def _kernel_entries(texels, cells, n_cells):
    """specular_entries of the texels onto ``cells`` (of ``n_cells``): ``cell``, ``weight``
    ``(T, n)``, ``count``, ``top`` ``(T,)`` as the kernel writes them."""
    s, basis, S, lit, vn, _ = texels
    T, n = S.shape
    cell, weight = np.empty((T, n), np.int32), np.empty((T, n), np.float32)
    count, top = np.zeros(T, np.int32), np.zeros(T, np.float32)
    lobe = shading.lobe_samples(S, basis.solid_angles)
    shading.specular_entries(lobe.start, lobe.index, lobe.code, lobe.scale,
                             np.arange(T, dtype=np.int64), pack_shadow_bits(lit), s.normals,
                             s.views, vn, basis.directions, shading.light_lookup(basis), ETA,
                             cells, n_cells, cell, weight, count, top)
    return cell, weight, count, top


def test_codes_are_within_half_a_step_of_the_weights(texels):
    """Each coded weight is within half its texel's step (1/131070 of the largest) of the
    float weight specular_entries computed; and a texel's lights are each listed once."""
    T, n = texels[2].shape
    cell, weight, count, top = _kernel_entries(texels, np.arange(n, dtype=np.int32), n)
    op = _op(texels)
    np.testing.assert_array_equal(np.diff(op.start), count)
    for t in range(0, T, 7):
        a, b = op.start[t], op.start[t + 1]
        np.testing.assert_array_equal(op.index[a:b], cell[t, :count[t]])
        assert len(set(op.index[a:b])) == b - a
        got = op.code[a:b].astype(np.float64) * np.float64(op.scale[t])
        assert np.all(np.abs(got - weight[t, :count[t]]) <= 0.5 * op.scale[t] * (1 + 1e-6))
        if count[t]:
            assert top[t] == weight[t, :count[t]].max()


def test_source_view_gives_the_samples(texels):
    """At the samples' own view the operator is the lobe, ``S dOmega`` (eq. 4) on the
    samples above the floor scaled to keep the sum, shadows and all."""
    s, basis, S, lit, vn, _ = texels
    op = _op(texels, vn=s.views)
    want = reference_lobe(S, basis.solid_angles, shading.LOBE_FLOOR)
    want[np.sum(s.normals * s.views, -1) <= 0] = 0
    lobe = shading.lobe_samples(S, basis.solid_angles)
    np.testing.assert_allclose(op.dense(), want,
                               atol=0.5 * (op.scale.max() + lobe.scale.max()) * (1 + 1e-3))


@pytest.mark.parametrize("floor", [0.0, 0.01, 0.05])
def test_lobe_samples_keep_the_samples_above_the_floor_and_their_sum(texels, floor):
    """lobe_samples keeps exactly the samples at least ``floor`` times the texel's largest
    (all the positive ones at 0), each within half a code step of the reference lobe, and
    the texel's positive sum ``sum S dOmega`` to within those steps."""
    _, basis, S, _, _, _ = texels
    lobe = shading.lobe_samples(S, basis.solid_angles, floor)
    want = reference_lobe(S, basis.solid_angles, floor)
    got = lobe.dense()
    kept = np.zeros(S.shape, bool)
    kept[np.repeat(np.arange(len(S)), np.diff(lobe.start)), lobe.index] = True
    np.testing.assert_array_equal(kept, want > 0)
    if floor == 0.0:
        np.testing.assert_array_equal(kept, S > 0)
    else:
        assert lobe.start[-1] < np.count_nonzero(S > 0)
    step = lobe.scale[:, None].astype(np.float64)
    assert np.all(np.abs(got - want) <= 0.5 * step * (1 + 1e-3) + 1e-6 * want)  # float32 S
    total = (np.where(S > 0, S, 0) * basis.solid_angles).sum(1)
    np.testing.assert_allclose(got.sum(1), total,
                               atol=float(0.5 * (step[:, 0] * np.diff(lobe.start)).max()))


def test_folded_lobes_move_as_their_samples_do(texels):
    """Lobes folded over the old view's terms of eq. 9 (what the renderer keeps) keep the
    same samples and, moved to the new view, give the operator of the plain lobes: on the
    lights and on merged cells within 1e-4 (relative L2) and 80 dB relit."""
    s, basis, S, lit, vn, _ = texels
    plain = shading.lobe_samples(S, basis.solid_angles)
    folded = shading.lobe_samples(S, basis.solid_angles, normal=s.normals, v0=s.views,
                                  directions=basis.directions, eta=ETA)
    assert folded.folded and not plain.folded
    np.testing.assert_array_equal(folded.start, plain.start)
    np.testing.assert_array_equal(folded.index, plain.index)
    bits = pack_shadow_bits(lit)
    for cells in (None, shading.LightCells.of(basis, shading.LOBE_CELL_DEGREES)):
        a, b = (shading.moved_lobes(x, None, bits, s.normals, s.views, vn, basis, ETA,
                                    cells=cells) for x in (plain, folded))
        A, B = a.dense(), b.dense()
        assert np.linalg.norm(A - B) <= 1e-4 * np.linalg.norm(A)
        for _, lm in light_maps(basis):
            lm = lm if cells is None else cells.light_map(lm)
            assert _psnr(shading.relight_sparse(b, lm), shading.relight_sparse(a, lm)) > 80


def test_as_close_to_the_truth_as_the_reference(texels):
    """Against the simulator's own specular part seen from the new view, the operator's
    relit specular is within 0.05 dB of the numpy reference's under a sky, random cells and
    a sun; and the reference on the lobes above the floor within 0.2 dB of the reference on
    every positive sample (the README's accuracy budget for the renderer's changes)."""
    s, basis, S, lit, vn, truth = texels
    ref = reference_operator(S, lit, s.normals, s.views, vn, basis, ETA)
    whole = reference_operator(S, lit, s.normals, s.views, vn, basis, ETA, floor=0.0)
    op = _op(texels)
    for name, lm in light_maps(basis):
        want = (truth * basis.solid_angles) @ lm * skin.WHITE
        db = [_psnr(x, want) for x in (shading.relight_sparse(op, lm), (ref @ lm) * skin.WHITE,
                                       (whole @ lm) * skin.WHITE)]
        print(f"specular at the new view vs the simulator's, {name}: sparse operator "
              f"{db[0]:.2f} dB, numpy reference {db[1]:.2f} dB, every positive sample "
              f"{db[2]:.2f} dB")
        assert db[0] >= db[1] - 0.05
        assert db[1] >= db[2] - 0.2


def _float_entries(texels, cells, n_cells):
    """specular_entries' float weights ``(T, n_cells)`` (dense) onto ``cells``."""
    cell, weight, count, _ = _kernel_entries(texels, cells, n_cells)
    T = len(count)
    out = np.zeros((T, n_cells))
    for t in range(T):
        out[t, cell[t, :count[t]]] = weight[t, :count[t]]
    return out


def test_lobe_cells_of_the_paper_grid():
    """The paper's 64 x 32 grid is kept on 2 x 2 blocks (11.25 degrees), a 32 x 16 grid on
    its lights; the cells' light map is each cell's mean radiance, so ``sum Lbar dOmega``
    is kept."""
    cells = shading.LightCells.of(LightBasis.from_grid(64, 32), shading.LOBE_CELL_DEGREES)
    assert cells.basis.grid == (32, 16)
    small = LightBasis.from_grid(32, 16)
    assert shading.LightCells.of(small, shading.LOBE_CELL_DEGREES).basis.grid == (32, 16)
    assert shading.LightCells.of(small, shading.SLOPE_CELL_DEGREES).basis.grid == (16, 8)
    basis = LightBasis.from_grid(64, 32)
    for _, lm in light_maps(basis):
        pooled = cells.light_map(lm)
        np.testing.assert_allclose(pooled.T @ cells.basis.solid_angles,
                                   lm.T @ basis.solid_angles, rtol=1e-12)
        block = np.flatnonzero(cells.cell == cells.cell[0])
        assert pooled[cells.cell[0]] == pytest.approx(
            (lm[block] * basis.solid_angles[block, None]).sum(0)
            / basis.solid_angles[block].sum(), rel=1e-12)


def test_merged_operator_sums_its_lights_weights(texels):
    """On merged cells, a texel's entry for a cell is the sum of the weights its lights get
    on their own (moved, shadowed at the light), within half the texel's code step."""
    s, basis, S, lit, vn, _ = texels
    cells = shading.LightCells.of(basis, shading.LOBE_CELL_DEGREES)
    fine = _float_entries(texels, np.arange(len(basis), dtype=np.int32), len(basis))
    want = np.stack([np.bincount(cells.cell, f, len(cells)) for f in fine])
    np.testing.assert_allclose(_float_entries(texels, cells.cell, len(cells)), want,
                               rtol=1e-5, atol=1e-9)
    op = shading.sparse_specular(S, pack_shadow_bits(lit), s.normals, s.views, vn, basis,
                                 ETA, cells=cells)
    assert op.n == len(cells)
    got = op.dense()
    assert np.all(np.abs(got - want) <= 0.5 * op.scale[:, None] * (1 + 1e-3) + 1e-6 * want)
    per_texel = np.diff(op.start).mean()
    print(f"entries a texel: {np.count_nonzero(fine, 1).mean():.0f} on the lights, "
          f"{per_texel:.0f} on the merged cells")
    assert per_texel < 0.5 * np.count_nonzero(fine, 1).mean()


def test_merged_cells_as_close_to_the_truth(texels):
    """Against the simulator's own specular part seen from the new view, the operator on
    merged cells (relit by the cells' mean radiance) is within 0.1 dB of the lights' own
    under a sky and random cells, and closer under a sun (its samples land unevenly on the
    lights; a cell averages that out)."""
    s, basis, S, lit, vn, truth = texels
    cells = shading.LightCells.of(basis, shading.LOBE_CELL_DEGREES)
    fine = _op(texels)
    merged = shading.sparse_specular(S, pack_shadow_bits(lit), s.normals, s.views, vn, basis,
                                     ETA, cells=cells)
    for name, lm in light_maps(basis):
        want = (truth * basis.solid_angles) @ lm * skin.WHITE
        db = [_psnr(shading.relight_sparse(fine, lm), want),
              _psnr(shading.relight_sparse(merged, cells.light_map(lm)), want)]
        print(f"specular at the new view vs the simulator's, {name}: lights {db[0]:.2f} dB, "
              f"merged cells {db[1]:.2f} dB")
        assert db[1] >= db[0] - (0.0 if name == "sun" else 0.1)
