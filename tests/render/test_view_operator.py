"""The reduced operator on the lighting (lightstage.render.shading.reduce_operator, which the
renderer keeps of each tile's chroma-shift slopes): what it keeps of an operator, against the
dense operator it stands for and the simulator's own shading at the new view; and what the
renderer keeps across frames (its operators, its views within their byte budget)."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.core import skin
from lightstage.core.basis import LightBasis
from lightstage.render import shading
from lightstage.render.renderer import _grouped_chunks
from lightstage.render.shading import (
    build_slope, build_specular, reduce_operator, relight_reduced, relight_slope,
    relight_specular,
)
from lightstage.simulate.render import sample_camera, shade, visibility
from lightstage.simulate.scene import HEAD, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera

SIZE = (64, 48)
BLOCK = 16          # pixels per edge of a group (as texels of one tile would be)


@pytest.fixture(scope="module")
def texels():
    """The head seen by a camera at azimuth -30 (its pixels as texels, grouped by 16 x 16
    blocks), its specular samples and shadow maps on the 64 x 32 grid, the new view from
    azimuth 15, and the simulator's own specular part seen from there."""
    scene = Scene(SceneDescription())
    opts = SimulationOptions(out=None, size=SIZE)
    left = make_camera(CameraPlacement("left", -30), opts)
    new = make_camera(CameraPlacement("new", 15, 5), opts)
    s = sample_camera(scene, left)
    s = s.subset(np.flatnonzero((s.part == HEAD) & (s.normals[:, 2] > 0.3)))
    y, x = np.divmod(s.pixel, SIZE[0])
    block = (y // BLOCK) * (-(-SIZE[0] // BLOCK)) + x // BLOCK
    order = np.argsort(block, kind="stable")
    s, block = s.subset(order), block[order]
    basis = LightBasis.from_grid(64, 32)
    vn = new.view_directions(s.points)
    sp, truth, dif = [], [], []
    for a in range(0, len(basis), 512):
        d, spec = shade(scene, s, basis.directions[a:a + 512])
        sp.append(spec)
        dif.append(d)
        # the simulator's specular seen from vn: the same shading with the view moved
        moved = s.subset(np.arange(len(s)))
        moved.views = vn
        truth.append(shade(scene, moved, basis.directions[a:a + 512])[1])
    S = np.concatenate(sp, 1)[..., 0] * np.sqrt(3)
    truth = np.concatenate(truth, 1)[..., 0] * np.sqrt(3)
    D = np.concatenate(dif, 1)
    lit = visibility(scene, s, basis.directions) > 0
    return s, block, basis, S, lit, vn, truth * lit, D


def groups_of(block):
    starts = np.flatnonzero(np.r_[True, block[1:] != block[:-1]])
    return list(zip(starts, np.append(starts[1:], len(block))))


def light_maps(basis, seed=0):
    """Three light maps: smooth sky, random cells, and one very bright cell (a sun)."""
    rng = np.random.default_rng(seed)
    L = basis.directions
    sky = 0.5 + 0.5 * np.abs(L @ [0.3, 0.8, 0.5])[:, None] * [1.0, 0.9, 0.8]
    noise = rng.uniform(0.0, 1.0, (len(basis), 3))
    sun = np.full((len(basis), 3), 0.02)
    sun[basis.nearest(np.array([[0.2, 0.5, 0.85]]))[0]] = [400.0, 380.0, 350.0]
    return [sky, noise, sun]


def test_exactly_low_rank_groups_are_kept_exactly():
    """Groups whose rows span r directions are reproduced to float rounding with rank r."""
    rng = np.random.default_rng(3)
    n, groups, rows = 300, [(0, 40), (40, 41), (41, 140)], []
    ranks = [3, 1, 7]
    for (a, b), r in zip(groups, ranks):
        rows.append(rng.standard_normal((b - a, r)) @ rng.standard_normal((r, n)))
    op = np.concatenate(rows).astype(np.float32)
    red = reduce_operator(op, groups, rank=16, tolerance=1e-2)
    assert [len(V) for _, _, V in red.groups] == ranks
    np.testing.assert_allclose(red.dense()[0], op, atol=2e-5 * np.abs(op).max())
    assert red.error < 1e-3
    lm = rng.uniform(0, 1, (n, 3))
    np.testing.assert_allclose(relight_reduced(red, lm), relight_specular(op, lm[None])[0],
                               rtol=1e-4, atol=1e-4 * np.abs(op).max())


def test_relight_reduced_is_the_dense_relight_of_what_it_keeps(texels):
    """relight_reduced equals relight_specular / relight_slope of the operator it stands for
    (its dense() form), for one plane and for three."""
    s, block, basis, S, lit, vn, truth, D = texels
    Bs = build_specular(S, lit, s.normals, s.views, vn, basis, 1.4)
    G = build_slope(D, s.normals, s.views, s.material.alpha0, s.material.alpha1, basis)
    groups = groups_of(block)
    for lm in light_maps(basis):
        red = reduce_operator(Bs, groups)
        want = relight_specular(red.dense()[0], lm[None])[0]
        np.testing.assert_allclose(relight_reduced(red, lm), want, rtol=1e-4,
                                   atol=1e-5 * np.abs(want).max())
        red = reduce_operator(G, groups)
        want = relight_slope(red.dense(), lm[None])[0]
        np.testing.assert_allclose(relight_reduced(red, lm), want, rtol=1e-4,
                                   atol=1e-5 * np.abs(want).max())


def test_slope_bank_relights_as_its_parts(texels):
    """A SlopeBank of several reduced slope operators relights each texel as relight_reduced
    of its own part does, and places every texel at its row."""
    s, block, basis, S, lit, vn, truth, D = texels
    G = build_slope(D, s.normals, s.views, s.material.alpha0, s.material.alpha1, basis)
    groups = groups_of(block)
    half = groups[len(groups) // 2][0]
    rows, cols = np.divmod(np.arange(len(S)), 1000)
    parts = [(rows[:half], cols[:half], reduce_operator(G[:, :half], groups_of(block[:half]),
                                                        rank=8)),
             (rows[half:], cols[half:], reduce_operator(G[:, half:], groups_of(block[half:]),
                                                        rank=16))]
    bank = shading.SlopeBank.of(parts, (rows.max() + 1, 1000), version=2)
    assert bank.version == 2 and len(bank.rows) == len(S)
    np.testing.assert_array_equal(bank.position[rows, cols], np.arange(len(S)))
    for lm in light_maps(basis):
        want = np.concatenate([relight_reduced(op, lm) for _, _, op in parts])
        np.testing.assert_allclose(bank.relight(lm), want, rtol=1e-4,
                                   atol=1e-5 * np.abs(want).max())


def test_stated_error_bounds_the_discarded_part(texels):
    """The error a reduction states is its groups' largest relative discarded norm, measured
    here from the dense operator; each group is within the tolerance or at the rank cap; and
    under any light map a group's relit error is at most ||X - U V|| ||L|| (per channel)."""
    s, block, basis, S, lit, vn, truth, D = texels
    Bs = build_specular(S, lit, s.normals, s.views, vn, basis, 1.4)
    groups = groups_of(block)
    red = reduce_operator(Bs, groups, rank=24, tolerance=0.05)
    dense = red.dense()[0]
    worst = 0.0
    for (a, b), (_, _, V) in zip(groups, red.groups):
        X, R = Bs[a:b].astype(np.float64), dense[a:b].astype(np.float64)
        rel = np.linalg.norm(X - R) / max(np.linalg.norm(X), 1e-30)
        worst = max(worst, rel)
        assert rel <= 0.05 + 1e-4 or len(V) == 24
        for lm in light_maps(basis):
            got = relight_reduced(red, lm)[a:b]
            exact = relight_specular(Bs[a:b], lm[None])[0]
            bound = np.linalg.norm(X - R) * np.linalg.norm(lm, axis=0) * skin.WHITE
            assert np.all(np.linalg.norm(got - exact, axis=0) <= bound * (1 + 1e-3) + 1e-9)
    assert abs(red.error - worst) <= 1e-3 * max(worst, 1e-6)


def test_reduced_specular_is_as_close_to_the_truth_as_the_dense_one(texels):
    """Against the simulator's own specular part seen from the new view (eq. 4 of its
    samples there), the reduced operator's relit specular is within 0.2 dB of the dense
    operator's under a sky, random cells and a sun."""
    s, block, basis, S, lit, vn, truth, D = texels
    Bs = build_specular(S, lit, s.normals, s.views, vn, basis, 1.4)
    red = reduce_operator(Bs, groups_of(block))
    for name, lm in zip(("sky", "random", "sun"), light_maps(basis)):
        want = (truth * basis.solid_angles) @ lm * skin.WHITE
        dense = relight_specular(Bs, lm[None])[0]
        got = relight_reduced(red, lm)
        peak = want.max()
        db = [20 * np.log10(peak / np.sqrt(np.mean((x - want) ** 2))) for x in (dense, got)]
        print(f"specular at the new view vs the simulator's, {name}: dense operator "
              f"{db[0]:.2f} dB, reduced {db[1]:.2f} dB (stated error {red.error:.3f})")
        assert db[1] >= db[0] - 0.2


def test_grouped_chunks_cover_runs_within_the_step():
    tiles = np.array([0] * 5 + [3] * 12 + [1] * 2 + [7])
    chunks = _grouped_chunks(tiles, 6)
    seen = []
    for sl, groups in chunks:
        assert sl.stop - sl.start <= 6
        for a, b in groups:
            idx = np.arange(sl.start + a, sl.start + b)
            assert len(set(tiles[idx])) == 1
            seen.extend(idx)
        assert groups[0][0] == 0 and groups[-1][1] == sl.stop - sl.start
    assert seen == list(range(len(tiles)))
    assert shading.REDUCED_RANK >= 1


@pytest.fixture(scope="module")
def view_asset(tmp_path_factory):
    from tests.conftest import shared_asset
    return shared_asset(tmp_path_factory, "view-asset", grid=(16, 8), size=(160, 120), seed=1,
                        workers=1)[1]


def _stage(asset, folder, azimuth, rotation=0.0, exposure=0.0):
    from lightstage.asset import plugin_path
    plugin_path.register()
    from pxr import Sdf, Usd, UsdGeom, UsdLux
    from importlib import resources
    from lightstage.render.usdcamera import define_camera
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.DefinePrim("/face").GetReferences().AddReference(str(asset))
    cam = make_camera(CameraPlacement("new", azimuth, 8.0), SimulationOptions(out=None,
                                                                             size=(96, 64)))
    define_camera(stage, "/cam", cam)
    dome = UsdLux.DomeLight.Define(stage, "/dome")
    env = resources.files("lightstage") / "data" / "envmaps" / "royal_esplanade_1k.hdr"
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(env)))
    dome.CreateExposureAttr(exposure)
    UsdGeom.Xformable(dome).AddRotateYOp().Set(rotation)
    return stage


def _render(renderer, stage):
    from lightstage.render.scene import SceneReader
    reader = SceneReader(stage)
    return renderer.render(reader.items(), reader.camera("/cam", resolution=(96, 64)))


@pytest.mark.slow           # the shared published asset (tests/tools/test_view.py's)
def test_kept_operators_give_a_fresh_renders_pixels(view_asset, tmp_path, monkeypatch):
    """One renderer through a new view, a camera move, a dome turn and an exposure change
    (its specular and reduced slope operators kept and reused) gives the pixels of a fresh
    renderer that renders the last stage at once; and both are close to the render through
    the dense slope operators."""
    from lightstage.render import renderer as rmod
    kept = rmod.Renderer()
    _render(kept, _stage(view_asset, tmp_path, 10.0))
    _render(kept, _stage(view_asset, tmp_path, 14.0))
    _render(kept, _stage(view_asset, tmp_path, 14.0, rotation=35.0))
    got = _render(kept, _stage(view_asset, tmp_path, 14.0, rotation=35.0, exposure=0.5))
    assert got.face.sum() > 200
    want = _render(rmod.Renderer(), _stage(view_asset, tmp_path, 14.0, 35.0, 0.5))
    np.testing.assert_allclose(got.rgb, want.rgb, rtol=1e-5, atol=1e-6 * want.rgb.max())

    def dense(op, groups, rank=None, tolerance=None):      # the operator itself, as a
        P = np.asarray(op, np.float32)                     # "reduction" onto every light
        P = P if P.ndim == 3 else P[None]
        eye = np.eye(P.shape[2], dtype=np.float32)
        return shading.ReducedOperator([(a, b, eye) for a, b in groups], P.copy(), 0.0)

    monkeypatch.setattr(rmod, "reduce_operator", dense)
    exact = _render(rmod.Renderer(), _stage(view_asset, tmp_path, 14.0, 35.0, 0.5))
    from lightstage.core.metrics import psnr
    value = psnr(got.rgb, exact.rgb, exact.face)
    print(f"reduced against dense operators at a new view: {value:.1f} dB over the face")
    assert value >= 40


@pytest.mark.slow           # the shared published asset (tests/tools/test_view.py's)
def test_kept_views_stay_within_their_byte_budget(view_asset, tmp_path, monkeypatch):
    """With room for none, a renderer keeps only its current view (and still gives a fresh
    renderer's pixels); by default it keeps the last two, their specular operators' bytes
    counted."""
    from lightstage.render import renderer as rmod
    default = rmod.Renderer()
    for azimuth in (10.0, 14.0):
        _render(default, _stage(view_asset, tmp_path, azimuth))
    assert len(default._views) == 2
    assert all(rmod._kept_bytes(v) > 0 for v in default._views.values())
    monkeypatch.setattr(rmod, "VIEW_BYTES", 1)
    tight = rmod.Renderer()
    _render(tight, _stage(view_asset, tmp_path, 10.0))
    got = _render(tight, _stage(view_asset, tmp_path, 14.0, rotation=20.0))
    assert len(tight._views) == 1
    want = _render(rmod.Renderer(), _stage(view_asset, tmp_path, 14.0, rotation=20.0))
    np.testing.assert_array_equal(got.rgb, want.rgb)


@pytest.mark.slow           # the shared published asset (tests/tools/test_view.py's)
def test_kept_lobes_are_the_decoded_ones_and_do_not_change_the_pixels(view_asset, tmp_path,
                                                                      monkeypatch):
    """A face's kept specular lobes (FaceAsset.lobes) are lobe_samples of the layer's decoded
    specular at those texels, folded with their normals and view directions; with room
    for one tile's (every other one dropped and made again) a renderer through two views
    gives the pixels of one that keeps them all, and its lobes stay within the budget but
    for the one tile."""
    from lightstage.render import renderer as rmod
    default = rmod.Renderer()
    _render(default, _stage(view_asset, tmp_path, 10.0))
    want = _render(default, _stage(view_asset, tmp_path, 16.0))
    fa = next(iter(default._faces.values()))
    assert fa._lobes and fa._lobe_bytes == sum(v[3].nbytes + v[2].nbytes
                                               for v in fa._lobes.values())
    (c, tile), (r0, c0, place, samples) = next(iter(fa._lobes.items()))
    rows, cols = np.nonzero(place >= 0)
    layer = fa.asset.layers[c]
    got, at = fa.lobes(c, tile, rows + r0, cols + c0)
    S, _ = layer.decode_specular(rows + r0, cols + c0)
    ref = shading.lobe_samples(S, fa.basis.solid_angles, normal=fa.normals[rows + r0, cols + c0],
                               v0=layer.view_directions[rows + r0, cols + c0],
                               directions=fa.basis.directions, eta=fa.eta)
    assert got.folded
    np.testing.assert_array_equal(got.dense()[at], ref.dense())
    monkeypatch.setattr(rmod, "LOBE_BYTES", 1)
    tight = rmod.Renderer()
    _render(tight, _stage(view_asset, tmp_path, 10.0))
    np.testing.assert_array_equal(_render(tight, _stage(view_asset, tmp_path, 16.0)).rgb,
                                  want.rgb)
    assert len(next(iter(tight._faces.values()))._lobes) == 1


@pytest.mark.slow           # the shared published asset (tests/tools/test_view.py's)
def test_slopes_added_in_batches_are_the_banks_of_them_all(view_asset):
    """A layer's slope operators added tile by tile are kept in chunks (one bank a batch,
    FaceAsset.slope_bank), and its slopes and each texel's place in them are those of one
    bank of every tile's operator."""
    from lightstage.render import renderer as rmod
    fa = rmod.FaceAsset(view_asset)
    lm = 0.5 + 0.5 * np.abs(fa.basis.directions @ [0.3, 0.8, 0.5])[:, None] * [1.0, 0.9, 0.8]
    fa.set_lighting("test", lm)
    layer = fa.asset.layers[0]
    tiles = np.unique(rmod._tile_of(fa, *np.nonzero(layer.weight > 0)))
    assert len(tiles) >= 2
    for tile in tiles[:len(tiles) // 2]:
        fa.slope_operator(0, int(tile))
    first = fa.slopes(0).copy()
    for tile in tiles[len(tiles) // 2:]:
        fa.slope_operator(0, int(tile))
    bank = fa.slope_bank(0)
    assert len(bank.chunks) == 2 and bank.version == len(tiles)
    parts = [(r[sl], q[sl], op) for key in sorted(fa._slope_ops)
             for r, q, ops in [fa._slope_ops[key]] for sl, op in ops]
    whole = shading.SlopeBank.of(parts, fa.shape)
    got = fa.slopes(0)
    rows, cols = whole.rows, whole.cols
    np.testing.assert_allclose(got[bank.position[rows, cols]],
                               whole.relight(fa.slope_light_map), rtol=1e-12, atol=0)
    np.testing.assert_array_equal(got[:len(first)], first)     # the first chunk kept


def test_channel_scale_finds_only_multiples():
    """_channel_scale finds ``k`` where a light map is another times a colour, and nothing
    for a turned map, a zero channel that becomes lit, or another shape."""
    from lightstage.render.renderer import _channel_scale
    rng = np.random.default_rng(3)
    base = rng.random((512, 3))
    k = np.array([2.0 ** 0.5, 0.25, 3.0])
    np.testing.assert_allclose(_channel_scale(base, base * k), k, rtol=1e-12)
    assert _channel_scale(base, np.roll(base, 1, axis=0)) is None
    dark = base.copy()
    dark[:, 1] = 0.0
    assert _channel_scale(dark, base) is None
    np.testing.assert_allclose(_channel_scale(dark, dark * k), [k[0], 0.0, k[2]])
    assert _channel_scale(base, base[:256]) is None


@pytest.mark.slow           # the shared published asset (tests/tools/test_view.py's)
def test_exposure_change_scales_the_kept_texels(view_asset, tmp_path, monkeypatch):
    """At a kept view an exposure change relights nothing (the kept texels scaled: the
    render is linear in the light map) and gives a fresh renderer's pixels; a dome turn
    after it relights."""
    from lightstage.render import renderer as rmod
    relit = []
    texels = rmod.Renderer._texels
    monkeypatch.setattr(rmod.Renderer, "_texels",
                        lambda self, *a, **k: relit.append(1) or texels(self, *a, **k))
    kept = rmod.Renderer()
    _render(kept, _stage(view_asset, tmp_path, 12.0))
    got = _render(kept, _stage(view_asset, tmp_path, 12.0, exposure=-0.7))
    assert len(relit) == 1
    want = _render(rmod.Renderer(), _stage(view_asset, tmp_path, 12.0, exposure=-0.7))
    np.testing.assert_allclose(got.rgb, want.rgb, rtol=1e-5, atol=1e-6 * want.rgb.max())
    _render(kept, _stage(view_asset, tmp_path, 12.0, rotation=30.0, exposure=-0.7))
    assert len(relit) == 3


def test_slopes_on_pooled_cells_are_close_to_the_lights_own(texels):
    """The renderer's chroma-shift slopes: from the diffuse samples pooled onto its slope
    cells (each cell's mean, 4 x 4 lights), reduced, relit by the cells' mean radiance.
    Against the dense slopes on the lights themselves under a sky and a sun, their error
    (L2, and of the relit diffuse at the 99th percentile for a 30-degree move) is of the
    order of that of the reduction on the lights (the renderer's form before the cells):
    within twice its L2 and 1.25 times its pixel error. Under the sun both are large at
    the 99th percentile: in the sun's shadow the diffuse is the faint sky's alone."""
    s, block, basis, S, lit, vn, truth, D = texels
    cells = shading.LightCells.of(basis, shading.SLOPE_CELL_DEGREES)
    assert cells.basis.grid == (16, 8)
    pooled = np.zeros((len(D), len(cells), 3))
    for i in range(len(basis)):                  # the cells' means, summed here light by light
        pooled[:, cells.cell[i]] += D[:, i] * basis.solid_angles[i]
    pooled /= cells.basis.solid_angles[None, :, None]
    a0, a1 = s.material.alpha0, s.material.alpha1
    G = build_slope(D, s.normals, s.views, a0, a1, basis)
    Gc = build_slope(pooled.astype(np.float32), s.normals, s.views, a0, a1, cells.basis)
    on_cells = reduce_operator(Gc, groups_of(block), shading.SLOPE_RANK)
    on_lights = reduce_operator(G, groups_of(block), shading.SLOPE_RANK)
    turn = np.radians(30.0)
    R = np.array([[np.cos(turn), 0, np.sin(turn)], [0, 1, 0], [-np.sin(turn), 0, np.cos(turn)]])
    shift = shading.shift_factor(s.normals, s.views, s.views @ R.T, a0, a1)[:, None]
    for name, lm in zip(("sky", "sun"), light_maps(basis)[::2]):
        want = relight_slope(G, lm[None])[0]
        diffuse = np.einsum("tlc,lc->tc", D, lm * basis.solid_angles[:, None]).sum(1)

        def errors(got):
            pixel = np.abs(shift * (got - want)).sum(1) / np.maximum(diffuse, 1e-12)
            return np.linalg.norm(got - want) / np.linalg.norm(want), np.percentile(pixel, 99)

        cells_err = errors(relight_reduced(on_cells, cells.light_map(lm)))
        lights_err = errors(relight_reduced(on_lights, lm))
        print(f"slopes vs the dense ones on the lights, {name}: on pooled cells L2 "
              f"{cells_err[0]:.3f}, pixel p99 {cells_err[1]:.1e}; reduced on the lights L2 "
              f"{lights_err[0]:.3f}, pixel p99 {lights_err[1]:.1e}")
        assert cells_err[0] <= 2 * lights_err[0] + 0.005
        assert cells_err[1] <= 1.25 * lights_err[1] + 1e-4
