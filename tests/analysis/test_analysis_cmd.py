"""``lightstage analyze``: simulate -> ingest -> analyze, the maps against the simulator's
truth maps."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.core import imageio, skin
from lightstage.field.store import ReflectanceField
from lightstage_tools.cli import main

LUM = np.array([0.2126, 0.7152, 0.0722])


@pytest.fixture(scope="module")
def analysed(small_capture, tmp_path_factory):
    """The conftest's small capture (16 x 8 lights, 96 x 64, two cameras) ingested and
    analysed with --maps."""
    work = tmp_path_factory.mktemp("analyze")
    field = work / "small.field"
    assert main(["ingest", str(small_capture), "--out", str(field)]) == 0
    assert main(["analyze", str(field), "--maps", str(work / "maps")]) == 0
    return small_capture, field, work / "maps"


def truth(cap, camera, key):
    img, _ = imageio.read_image(cap / "truth" / camera / f"{key}.exr")
    return img


@pytest.mark.slow
@pytest.mark.parametrize("camera", ["left", "right"])
def test_maps_match_the_truth(analysed, camera):
    cap, field_path, maps = analysed
    mask = truth(cap, camera, "mask")[..., 0] > 0.5
    m = {k: imageio.read_image(maps / camera / f"{k}.exr")[0] for k in
         ("normal", "albedo", "specular", "roughness", "alpha0", "alpha1", "shadow_fraction",
          "confidence")}
    err = np.degrees(np.arccos(np.clip(np.sum(m["normal"] * truth(cap, camera, "normal"), -1),
                                       -1, 1)))[mask]
    lum_t = (truth(cap, camera, "albedo") @ LUM)[mask]
    albedo = np.median(np.abs((m["albedo"] @ LUM)[mask] - lum_t) / lum_t)
    energy = np.corrcoef(m["specular"][..., 0][mask],
                         truth(cap, camera, "specular_energy")[..., 0][mask])[0, 1]
    a1 = np.median(np.abs(m["alpha1"] - truth(cap, camera, "alpha1"))[..., 0][mask])
    print(f"\n[analyze {camera}, 16x8 lights] {mask.sum()} head pixels: normal mean "
          f"{err.mean():.3f} deg, albedo luminance {100 * albedo:.2f}%, specular energy r "
          f"{energy:.3f}, alpha1 {a1:.4f}")
    assert err.mean() <= 3.0
    assert albedo <= 0.05
    # 22.5-degree light cells sample a specular lobe only a few times: the energy's sum over
    # the lights is a coarse quadrature here (r >= 0.9 on the paper's 64 x 32, test_analysis)
    assert energy >= 0.6
    assert a1 <= 0.05
    # normal maps are unit vectors on the subject, 0 elsewhere; pictures were written
    field = ReflectanceField.open(field_path)
    subject = field.mask(camera)
    norm = np.linalg.norm(m["normal"], axis=-1)
    assert np.allclose(norm[subject], 1.0, atol=1e-5) and np.all(norm[~subject] == 0)
    assert np.all((m["shadow_fraction"] >= 0) & (m["shadow_fraction"] <= 1))
    for png in ("normal.png", "albedo.png", "specular.png"):
        assert (maps / camera / png).stat().st_size > 0


@pytest.mark.slow
def test_field_maps_split_the_functions(analysed):
    _, field_path, _ = analysed
    field = ReflectanceField.open(field_path)
    name = field.cameras[0]
    n = len(field.basis)
    for tile in field.tiles(name):
        mask = field.mask(name)[tile.y0:tile.y1, tile.x0:tile.x1]
        if not mask.any():
            continue
        R = field.read_tile(name, tile)
        S = field.read_map(name, "specular", tile)
        lit = field.read_map(name, "shadow", tile)
        assert S.shape == R.shape[:3] and S.dtype == np.float32 and lit.dtype == bool
        assert lit.shape[-1] == n
        assert np.all(S >= 0) and np.all(S[~mask] == 0) and not lit[~mask].any()
        D = R - S[..., None] * skin.WHITE.astype(np.float32)
        assert D.min() >= -1e-6                      # the diffuse part is not negative
        assert np.all(S[~lit] == 0)                 # no specular part in shadow
        break
    attrs = field.camera_attrs(name)["analysis"]
    assert attrs["methods"].get("colour", 0) > 0.9 * field.mask(name).sum()


@pytest.mark.slow
def test_one_worker_gives_the_same_maps(analysed):
    _, field_path, _ = analysed
    field = ReflectanceField.open(field_path)
    before = {k: field.read_map("right", k) for k in ("normal", "albedo", "shadow")}
    assert main(["analyze", str(field_path), "--camera", "right", "--workers", "1"]) == 0
    field = ReflectanceField.open(field_path)
    for key, value in before.items():
        assert np.array_equal(field.read_map("right", key), value), key


def test_not_a_field_is_an_error(tmp_path, capsys):
    assert main(["analyze", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "lightstage analyze: error:" in err and "not a reflectance field" in err


def test_tile_views_reverse_the_pixel_rays():
    from lightstage.analysis.field_analysis import tile_views
    from lightstage.core.camera import Camera
    from lightstage.field.store import Tile
    tile = Tile(1, 2, 32, 40, 64, 75)
    for projection in ("pinhole", "orthographic"):
        cam = Camera.look_at("c", [0.5, 0.2, 3.0], [0, 0, 0], 96, 64,
                             200.0 if projection == "pinhole" else 300.0, projection=projection)
        v = tile_views(cam, tile)
        y, x = np.mgrid[tile.y0:tile.y1, tile.x0:tile.x1]
        origins, dirs = cam.rays(x.astype(float), y.astype(float))
        points = origins + 2.7 * dirs                       # surface points on the rays
        assert v.shape == (8, 11, 3)
        assert np.allclose(v, cam.view_directions(points), atol=1e-12)
