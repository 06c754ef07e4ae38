"""The fast display transform (core.display_fast, colour.display_8bit) against OCIO's exact one.

Ground truth is OCIO's own CPU processor of the DisplayViewTransform, built here with
OPTIMIZATION_LOSSLESS (OCIO's exact arithmetic), not through lightstage. Inputs are chosen to be
hard for a table: log-uniform colours over the whole domain, saturated primaries and secondaries
at every intensity (where ACES 2.0's gamut compression bends), near-neutrals, values at the
table's cell boundaries and nodes, and out-of-domain values (negative, NaN, inf, huge).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import PyOpenColorIO as ocio
import pytest

from lightstage.core import colour, display_fast, imageio
from lightstage.core.display_fast import Layout

#: A coarse layout: fast to build (73^3 check points); its guard flags many cells.
COARSE = Layout(cells_per_octave=4, low_octave=-4, high_octave=4)


@pytest.fixture(autouse=True)
def cache_dir(tmp_path, monkeypatch):
    """Each test keeps its tables in its own folder (and starts with none in memory)."""
    monkeypatch.setenv(display_fast.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(display_fast, "_tables", {})
    return tmp_path / "cache" / "display"


def exact_processor(config: str, src: str, display: str, view: str, looks: str = ""):
    """OCIO's exact CPU processor of the view, built here from OCIO alone."""
    cfg = ocio.Config.CreateFromFile(config)
    t = ocio.DisplayViewTransform(src=src, display=display, view=view)
    if looks:
        p = ocio.LegacyViewingPipeline()
        p.setDisplayViewTransform(t)
        p.setLooksOverrideEnabled(True)
        p.setLooksOverride(looks)
        proc = p.getProcessor(cfg)
    else:
        proc = cfg.getProcessor(t)
    return proc.getOptimizedCPUProcessor(ocio.BIT_DEPTH_F32, ocio.BIT_DEPTH_F32,
                                         ocio.OPTIMIZATION_LOSSLESS)


def exact_8bit(proc, pixels) -> np.ndarray:
    """The exact codes: ``floor(255 clip(v) + 1/2)`` of OCIO's values (NaN as 0)."""
    v = np.ascontiguousarray(np.asarray(pixels, np.float32).reshape(-1, 3)).copy()
    proc.applyRGB(v)
    v = np.clip(np.nan_to_num(v, nan=0.0), 0.0, 1.0)
    return np.floor(v * np.float32(255) + np.float32(0.5)).astype(np.uint8).reshape(
        np.shape(pixels))


def hard_colours(rng, n: int, top: float) -> np.ndarray:
    """``n`` colours hard for a table, up to ``top`` in each channel."""
    lo = 1e-5
    loguniform = np.exp(rng.uniform(np.log(lo), np.log(top), (n, 3)))
    # saturated: one or two channels at a level, the others 1e-4 .. 1e-1 of it
    level = np.exp(rng.uniform(np.log(1e-3), np.log(top), (n, 1)))
    mask = rng.random((n, 3)) < 0.5
    ratio = np.exp(rng.uniform(np.log(1e-4), np.log(1e-1), (n, 3)))
    saturated = level * np.where(mask, 1.0, ratio)
    # near-neutrals and exact zeros in some channels
    grey = np.exp(rng.uniform(np.log(lo), np.log(top), (n, 1))) * rng.uniform(0.9, 1.1, (n, 3))
    zeros = np.where(rng.random((n, 3)) < 0.4, 0.0, loguniform)
    return np.concatenate([loguniform, saturated, grey, zeros]).astype(np.float32)


def grid_points(layout: Layout, rng, n: int) -> np.ndarray:
    """Inputs at the table's nodes, cell boundaries and centres (quarter-cell steps)."""
    u = rng.integers(0, 4 * layout.cells, (n, 3)) / 4.0
    return display_fast.shaper_inverse(u, layout).astype(np.float32)


def out_of_domain(layout: Layout) -> np.ndarray:
    top = 2.0 ** layout.high_octave
    return np.array([[-0.1, 0.2, 0.3], [0.2, -1e-8, 0.3], [np.nan, 0.5, 0.5],
                     [0.5, np.inf, 0.5], [top, 0.1, 0.1], [1e9, 1e9, 1e9], [-np.inf, 0, 0],
                     [0.0, 0.0, -0.0]], np.float32)


# --- the pieces ------------------------------------------------------------------------------

def test_shaper_of_the_kernel_matches_the_reference_and_its_inverse():
    rng = np.random.default_rng(3)
    for layout in (display_fast.DEFAULT_LAYOUT, COARSE):
        top = 2.0 ** layout.high_octave
        x = np.concatenate([np.exp(rng.uniform(np.log(1e-9), np.log(top), 3000)),
                            2.0 ** np.arange(-30, layout.high_octave), [0.0, 1e-45, 1e-40],
                            np.nextafter(np.float32(top), np.float32(0)) * np.ones(1)])
        x = x.astype(np.float32)
        got = display_fast.coordinates(np.repeat(x[:, None], 3, 1), layout)[:, 0]
        want = display_fast.shaper(x.astype(np.float64), layout)
        assert np.all(np.isfinite(want)) and np.all(got >= 0)
        assert np.allclose(got, want, rtol=2e-7, atol=1e-6)
        # nodes and half-nodes come back exactly: the table is indexed where it was built
        # (the last node, 2^high_octave, is outside the domain)
        u = np.arange(2 * layout.cells) / 2.0
        back = display_fast.coordinates(np.repeat(display_fast.shaper_inverse(u, layout)
                                                  .astype(np.float32)[:, None], 3, 1), layout)
        assert np.array_equal(back[:, 0], u.astype(np.float32))
        # outside the domain: -1 in the kernel, NaN in the reference
        bad = out_of_domain(layout)[:7]
        flagged = (display_fast.coordinates(bad, layout) < 0).any(axis=1)
        assert flagged.all()
        assert np.isnan(display_fast.shaper(bad.astype(np.float64), layout)).any(axis=1).all()


def test_interpolation_kernel_matches_numpy_reference_and_is_exact_on_affine_tables():
    rng = np.random.default_rng(5)
    n = 7
    codes = rng.uniform(0, 255, (n, n, n, 3)).astype(np.float32)
    coords = rng.uniform(0, n - 1, (20000, 3))
    coords[:2000] = np.round(coords[:2000] * 2) / 2              # ties and boundaries
    coords[2000:2100] = n - 1                                    # the last node
    coords[2100:2200, 0] = coords[2100:2200, 1]                  # equal fractions
    got = display_fast.interpolate(codes, coords)
    want = display_fast.interpolate_reference(codes, coords.astype(np.float32))
    assert np.abs(got - want).max() < 2e-3
    # at the nodes: the nodes' values
    nodes = rng.integers(0, n, (500, 3))
    assert np.allclose(display_fast.interpolate(codes, nodes.astype(np.float32)),
                       codes[nodes[:, 0], nodes[:, 1], nodes[:, 2]], atol=1e-4)
    # an affine table is reproduced everywhere (any tetrahedral split is exact on it)
    m = rng.normal(size=(3, 3))
    i = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).astype(np.float64)
    affine = (i @ m.T + 7.0).astype(np.float32)
    assert np.allclose(display_fast.interpolate(affine, coords), coords @ m.T + 7.0,
                       atol=2e-3)


# --- the promise -----------------------------------------------------------------------------

VIEWS = [
    # (config, source space, display, view, looks)
    ("ocio://default", colour.LINEAR_REC709, "sRGB - Display", "ACES 2.0 - SDR 100 nits (Rec.709)",
     ""),
    ("ocio://default", "ACEScg", "Display P3 - Display", "ACES 2.0 - SDR 100 nits (P3 D65)", ""),
    ("ocio://default", colour.LINEAR_REC709, "sRGB - Display", "Un-tone-mapped", ""),
    ("ocio://studio-config-latest", "ACEScg", "Rec.2100-PQ - Display",
     "ACES 2.0 - HDR 1000 nits (P3 D65)", ""),
    ("ocio://default", "ACEScg", "sRGB - Display", "ACES 2.0 - SDR 100 nits (Rec.709)",
     "ACES 1.3 Reference Gamut Compression"),
]


@pytest.mark.parametrize("config, src, display, view, looks", VIEWS,
                         ids=["aces2-srgb", "aces2-p3", "untonemapped", "studio-pq-hdr",
                              "aces2-look"])
def test_any_view_through_a_coarse_table_is_within_one_code(config, src, display, view, looks):
    """The guard, not the table's resolution, keeps the promise: a coarse table of any config's
    view, checked on inputs hard for a table."""
    proc = exact_processor(config, src, display, view, looks)
    exact = lambda px: np.asarray(colour._apply(proc, px))  # noqa: E731
    key = display_fast.table_key(proc.getCacheID() + "coarse", ocio.__version__, COARSE)
    tab = display_fast.table(key, exact, COARSE)
    assert 0.0 < tab.flagged_fraction < 0.8
    rng = np.random.default_rng(11)
    pixels = np.concatenate([hard_colours(rng, 20000, 2.0 ** COARSE.high_octave),
                             grid_points(COARSE, rng, 20000), out_of_domain(COARSE)])
    counts = {}
    got = display_fast.codes(tab, pixels, exact, counts)
    diff = np.abs(got.astype(int) - exact_8bit(proc, pixels).astype(int))
    print(f"{view}: {100 * tab.flagged_fraction:.1f}% of cells exact, {counts['exact']} of "
          f"{len(pixels)} pixels exact, max {diff.max()} code, {np.count_nonzero(diff)} "
          f"channels 1 code apart")
    assert diff.max() <= 1
    assert counts["exact"] < 0.8 * len(pixels)              # the table did most of them
    # out-of-domain pixels are the exact processor's, to the code
    bad = out_of_domain(COARSE)
    assert np.array_equal(display_fast.codes(tab, bad, exact), exact_8bit(proc, bad))


@pytest.mark.slow
def test_display_8bit_of_the_default_view_is_within_one_code_of_ocio(cache_dir):
    """The default table of ``ocio://default``'s default view (ACES 2.0 SDR), as the render
    command and the viewer use it, on hard inputs; kept on disk and read back the same."""
    cfg = colour.config("ocio://default")
    display = colour.default_display(cfg)
    view = cfg.getDefaultView(display)
    proc = exact_processor("ocio://default", colour.LINEAR_REC709, display, view)
    rng = np.random.default_rng(7)
    layout = display_fast.DEFAULT_LAYOUT
    pixels = np.concatenate([hard_colours(rng, 50000, 2.0 ** layout.high_octave),
                             grid_points(layout, rng, 50000), out_of_domain(layout)])
    counts = {}
    got = colour.display_8bit(pixels, colour.LINEAR_REC709, config=cfg, counts=counts)
    want = exact_8bit(proc, pixels)
    diff = np.abs(got.astype(int) - want.astype(int))
    print(f"{counts['exact']} of {len(pixels)} exact; max {diff.max()} code, "
          f"{np.count_nonzero(diff)} channels 1 code apart")
    assert got.dtype == np.uint8 and got.shape == pixels.shape
    assert diff.max() <= 1
    assert counts["exact"] < 0.1 * len(pixels)
    # the float transform rounds to the same codes
    assert np.array_equal(display_fast.exact_codes(colour.display(pixels, colour.LINEAR_REC709,
                                                                  config=cfg)), want)
    # kept on disk; a fresh process's table (read back) gives the very same codes
    files = list(cache_dir.glob("*.npz"))
    assert len(files) == 1
    display_fast._tables.clear()
    assert np.array_equal(colour.display_8bit(pixels, colour.LINEAR_REC709, config=cfg), got)


def test_damaged_or_foreign_cache_files_are_rebuilt_and_left_alone(cache_dir, caplog):
    proc = exact_processor("ocio://default", colour.LINEAR_REC709, "sRGB - Display",
                           "Un-tone-mapped")
    exact = lambda px: np.asarray(colour._apply(proc, px))  # noqa: E731
    key = display_fast.table_key(proc.getCacheID(), ocio.__version__, COARSE)
    first = display_fast.table(key, exact, COARSE)
    path = cache_dir / f"{key}.npz"
    assert path.is_file()
    display_fast._tables.clear()
    again = display_fast.table(key, exact, COARSE)
    assert np.array_equal(again.codes, first.codes)
    assert np.array_equal(again.flagged, first.flagged)
    # a user's file in its place: warned about, not replaced; the table is built in memory
    path.write_bytes(b"not a table")
    display_fast._tables.clear()
    rebuilt = display_fast.table(key, exact, COARSE)
    assert np.array_equal(rebuilt.codes, first.codes)
    assert path.read_bytes() == b"not a table"
    assert "unreadable display table" in caplog.text


def test_views_with_dynamic_properties_use_the_exact_processor():
    """A view whose exposure is a dynamic property: no table (its values may change)."""
    cfg = ocio.Config.CreateRaw()
    cfg.addColorSpace(ocio.ColorSpace(name="linear"))
    ec = ocio.ExposureContrastTransform(exposure=1.0, dynamicExposure=True)
    cfg.addColorSpace(ocio.ColorSpace(name="lit", fromReference=ec))
    cfg.addDisplayView("screen", "dynamic", "lit")
    cfg.setActiveDisplays("screen")
    cfg.setActiveViews("dynamic")
    px = np.array([[0.1, 0.2, 0.3], [0.4, 0.45, 0.5]], np.float32)
    counts = {}
    got = colour.display_8bit(px, "linear", "screen", "dynamic", config=cfg, counts=counts)
    assert counts["exact"] == len(px)
    assert not display_fast._tables
    want = np.floor(np.clip(px * 2.0, 0, 1) * 255 + 0.5).astype(np.uint8)
    assert np.array_equal(got, want)


# --- one transform for the page and the render command ---------------------------------------

@pytest.mark.slow
def test_viewer_page_and_render_command_write_the_same_codes(tmp_path_factory, tmp_path):
    """One orbit view under a turned, exposed dome: the viewer's 8-bit image and
    ``lightstage render --display`` of the layer it exports, 0 code values apart."""
    import dataclasses
    from conftest import shared_asset
    from lightstage_tools.viewer.session import ViewSession, ViewState, orbit_from_camera
    asset = shared_asset(tmp_path_factory, "view-asset", grid=(16, 8), size=(160, 120), seed=1,
                         workers=2)[1]
    res = (180, 120)
    session = ViewSession(asset, res, export_dir=tmp_path)
    try:
        info = session.info()
        cam = session.cameras[info["cameras"][0]["name"]]
        orbit = dataclasses.replace(orbit_from_camera(cam, *res), azimuth=25.0, elevation=8.0)
        state = ViewState(env=info["env"], camera="orbit", orbit=orbit, rotation=40.0,
                          exposure=1.5)
        frame = session.render(state)
        layer = session.export_layer(state, tmp_path / "look.usda")
    finally:
        session.close()
    out = tmp_path / "look.png"
    r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "render", str(layer),
                        "--camera", "/cam", "--res", f"{res[0]}x{res[1]}",
                        "--out", str(tmp_path / "look.exr"), "--display", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    png, _ = imageio.read_image(out)
    written = np.rint(png[..., :3] * 255).astype(np.uint8)
    exr, _ = imageio.read_image(tmp_path / "look.exr")
    assert np.count_nonzero(frame.alpha > 0) > 0.05 * frame.alpha.size
    diff = np.abs(written.astype(int) - frame.rgba[..., :3].astype(int))
    print(f"linear images {np.abs(exr[..., :3] - frame.rgb).max():.3g} apart; codes "
          f"{diff.max()} apart")
    assert np.array_equal(exr[..., :3], frame.rgb)
    assert diff.max() == 0
