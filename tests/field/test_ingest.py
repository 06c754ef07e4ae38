"""Ingest: captures into reflectance fields, exact in absolute radiometry."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from lightstage.capture import manifest as capture
from lightstage.core import imageio
from lightstage.field.store import ReflectanceField
from lightstage.plan import ingest
from lightstage.core.metrics import psnr
from lightstage.relight.weighted_sum import eq4_weights, relight_field
from lightstage.simulate.render import sample_camera
from lightstage.simulate.scene import Scene, SceneDescription
from lightstage.simulate.stage import SimulationOptions, simulate
from lightstage.simulate.truth import render_basis


def scene_of(cap_dir):
    return Scene(SceneDescription.from_json(cap_dir / "truth" / "scene.json"),
                 base_dir=cap_dir / "truth")


def basis_truth(cap_dir, field, camera, light_map):
    scene = scene_of(cap_dir)
    cam = capture.load(cap_dir).camera(camera).camera
    return render_basis(scene, sample_camera(scene, cam), field.basis, light_map).total


def face_mask(cap_dir, camera, erode: int = 0):
    """The head in the truth camera; ``erode`` pixels off its rim where a resampled (undistorted)
    image blends the face with the background."""
    m, _ = imageio.read_image(cap_dir / "truth" / camera / "mask.exr")
    m = m[..., 0] > 0
    if erode:
        import cv2
        m = cv2.erode(m.astype(np.uint8), np.ones((2 * erode + 1,) * 2, np.uint8)) > 0
    return m


@pytest.fixture(scope="module")
def small_field(small_capture, tmp_path_factory):
    return ingest(small_capture, tmp_path_factory.mktemp("field") / "small.field")


def test_field_holds_the_frames(small_capture, small_field):
    cap = capture.load(small_capture)
    field = ReflectanceField.open(small_field)
    assert field.cameras == ["left", "right"] and len(field.basis) == cap.n_lights
    assert field.valid("left").all() and field.valid("right").all()  # a clean capture
    for name in field.cameras:
        for i in (0, 37, cap.n_lights - 1):
            frame, _ = cap.read_frame(name, i)
            img = np.zeros_like(frame)
            for tile in field.tiles(name):
                img[tile.y0:tile.y1, tile.x0:tile.x1] = field.read_tile(name, tile)[:, :, i]
            np.testing.assert_array_equal(img, frame)
        subject, _ = imageio.read_image(small_capture / name / "mask.png")
        np.testing.assert_array_equal(field.mask(name), subject[..., 0] > 0)
    assert field.geometry_path.is_file()
    assert field.attrs["provenance"]["manifest_sha256"]


def test_tile_view_equals_read_tile(small_field):
    field = ReflectanceField.open(small_field)
    for tile in field.tiles("left"):
        np.testing.assert_array_equal(field.tile_view("left", tile), field.read_tile("left", tile))


def test_kept_mappings_read_the_same_within_their_budget(small_field):
    """keep_mapped: a kept chunk reads as the file does, the relight is unchanged, and the
    mappings kept never exceed the budget (least recently read dropped)."""
    fresh = ReflectanceField.open(small_field)
    field = ReflectanceField.open(small_field)
    tiles = [t for t in field.tiles("left") if not field.tile_is_empty("left", t)]
    chunk_bytes = int(np.prod(fresh._reflectance("left")[0].chunks)) * 4
    field.keep_mapped(3 * chunk_bytes)
    for _ in range(2):
        for tile in tiles:
            np.testing.assert_array_equal(field.tile_view("left", tile),
                                          fresh.read_tile("left", tile))
            assert len(field._kept) <= 3 and field._kept_bytes <= 3 * chunk_bytes
    assert [k[1:] for k in field._kept] == [(t.ty, t.tx) for t in tiles[-3:]]
    again = field.tile_view("left", tiles[-1])
    assert again is field.tile_view("left", tiles[-1])          # kept: the same mapping
    w = np.random.default_rng(3).random((2, len(field.basis), 3))
    field.keep_mapped()
    np.testing.assert_array_equal(relight_field(field, "left", w, desc=""),
                                  relight_field(fresh, "left", w, desc=""))
    field.keep_mapped(0)
    assert not field._kept and field._kept_bytes == 0


def test_a_kept_chunk_truncated_since_is_an_error_naming_it(small_field, tmp_path):
    """A chunk file cut short after it was kept mapped is not read through its old mapping
    (past the file's end: a SIGBUS) but refused as damaged, naming the file."""
    import shutil
    from lightstage.core.errors import LightstageError
    copy = tmp_path / "copy.field"
    shutil.copytree(small_field, copy)
    field = ReflectanceField.open(copy)
    field.keep_mapped()
    tile = next(t for t in field.tiles("left") if not field.tile_is_empty("left", t))
    field.tile_view("left", tile)
    chunk = field._chunk_path("left", tile)
    with open(chunk, "r+b") as f:
        f.truncate(chunk.stat().st_size // 2)
    with pytest.raises(LightstageError, match="damaged"):
        field.tile_view("left", tile)
    assert not field._kept and field._kept_bytes == 0


def test_impulse_light_map_reproduces_the_frame(small_capture, small_field):
    field = ReflectanceField.open(small_field)
    cap = capture.load(small_capture)
    i = 45
    light_map = np.zeros((len(field.basis), 3))
    light_map[i] = 1.0 / field.basis.solid_angles[i]
    img = relight_field(field, "left", eq4_weights(field.basis, light_map))[0]
    frame, _ = cap.read_frame("left", i)
    np.testing.assert_allclose(img, frame, rtol=1e-5, atol=1e-7)


def test_relighting_is_linear(small_field):
    field = ReflectanceField.open(small_field)
    rng = np.random.default_rng(2)
    a, b = rng.uniform(0, 1, (2, len(field.basis), 3))
    w = eq4_weights(field.basis, np.stack([a, b, 2 * a - 0.5 * b]))
    r = relight_field(field, "right", w)
    np.testing.assert_allclose(r[2], 2 * r[0] - 0.5 * r[1], rtol=1e-4, atol=1e-6)


def test_relight_matches_light_basis_truth(small_capture, small_field):
    """Exactness: >= 60 dB against the simulator's light-basis truth over the face."""
    field = ReflectanceField.open(small_field)
    rng = np.random.default_rng(5)
    light_map = rng.uniform(0.2, 2.0, (len(field.basis), 3))
    for name in field.cameras:
        relit = relight_field(field, name, eq4_weights(field.basis, light_map))[0]
        truth = basis_truth(small_capture, field, name, light_map)
        value = psnr(relit, truth, face_mask(small_capture, name))
        print(f"{name}: relit vs light-basis truth {value:.1f} dB")
        assert value >= 60


@pytest.fixture(scope="module")
def artifact_capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("art") / "cap"
    simulate(SimulationOptions(out=out, grid=(32, 16), size=(96, 64), artifacts=True, seed=4))
    return out


@pytest.mark.slow
def test_artifacts_are_found_and_relighting_survives(artifact_capture, tmp_path):
    field_path = ingest(artifact_capture, tmp_path / "art.field")
    field = ReflectanceField.open(field_path)
    truth_arts = json.loads((artifact_capture / "truth" / "artifacts.json").read_text())
    rng = np.random.default_rng(1)
    light_map = rng.uniform(0.5, 1.5, (len(field.basis), 3))
    for name in field.cameras:
        flagged = field.camera_attrs(name)["flagged"]
        # truth: every unusable light and why (energy over the subject above the threshold)
        unusable = {int(i): why for i, why in truth_arts[name]["unusable"].items()}
        given = {i: k for k, v in flagged.items() for i in v}
        for reason in ("glare", "occluder"):
            true = {i for i, why in unusable.items() if why == reason}
            found = true & set(given)
            right = [i for i in found if given[i] in (reason, "dead")]
            print(f"{name} {reason}: true {sorted(true)} found {sorted(found)}")
            # the phi bar of this set is wide (60% of the frame): about a third of its lights
            # are still missed (see docs/artifacts.md)
            bound = 0.75 if reason == "glare" else 0.6
            assert len(found) >= bound * len(true) and len(right) >= 0.75 * len(found)
        clean = set(truth_arts[name]["clean"]) & set(given)
        assert len(clean) <= 0.02 * len(field.basis), clean
        assert set(flagged["declared"]) == set(truth_arts[name]["dead"])
        relit = relight_field(field, name, eq4_weights(field.basis, light_map))[0]
        truth = basis_truth(artifact_capture, field, name, light_map)
        # the lens distortion is undone by resampling: leave out the face's 1-pixel rim
        value = psnr(relit, truth, face_mask(artifact_capture, name, erode=1))
        print(f"{name}: relit with artifacts vs light-basis truth {value:.1f} dB")
        assert value >= 40


@pytest.mark.slow
def test_srgb_png_capture_relights_like_its_linear_twin(tmp_path):
    common = dict(grid=(16, 8), size=(64, 48), seed=3)
    lin = simulate(SimulationOptions(out=tmp_path / "lin", **common))
    srgb = simulate(SimulationOptions(out=tmp_path / "srgb", encoding="srgb", format="png", **common))
    rng = np.random.default_rng(0)
    light_map = rng.uniform(0.5, 1.5, (16 * 8, 3))
    results = []
    for cap_dir in (lin, srgb):
        f = ReflectanceField.open(ingest(cap_dir, tmp_path / (cap_dir.name + ".field")))
        results.append(relight_field(f, "left", eq4_weights(f.basis, light_map))[0])
    # 16-bit sRGB codes: half a code step is at most 0.5 * 2.4 / 65535 in linear value (the
    # decoding's steepest slope, at code 1), divided by the declared gain, per frame, summed
    # over the lights with the eq. 4 weights
    gain = float(imageio.read_image(srgb / "left" / "flatfield.exr")[0].max())
    w = (light_map * f.basis.solid_angles[:, None]).sum(axis=0).max()
    bound = 0.5 * 2.4 / 65535 / gain * w
    assert np.abs(results[0] - results[1]).max() <= bound
    assert np.abs(results[0] - results[1]).max() > 0  # really different files


@pytest.mark.slow
def test_clipped_long_pass_merges_to_unclipped_truth(tmp_path):
    out = simulate(SimulationOptions(out=tmp_path / "hdr", grid=(16, 8), size=(64, 48),
                                     exposures=[-3.0, 0.0], seed=2))
    cap = capture.load(out)
    codes, _ = cap.read_frame("left", 40)
    assert (codes >= 0.999).any()  # the base pass clips
    field = ReflectanceField.open(ingest(out, tmp_path / "hdr.field"))
    light_map = np.ones((len(field.basis), 3))
    merged = relight_field(field, "left", eq4_weights(field.basis, light_map))[0]
    truth = basis_truth(out, field, "left", light_map)
    mask = face_mask(out, "left")
    merged_db = psnr(merged, truth, mask)
    # the same capture read as if it had only its (clipping) base pass
    m = json.loads((out / "capture.json").read_text())
    del m["exposures"]
    (out / "capture.json").write_text(json.dumps(m))
    base_only = ReflectanceField.open(ingest(out, tmp_path / "base.field"))
    clipped = relight_field(base_only, "left", eq4_weights(field.basis, light_map))[0]
    clipped_db = psnr(clipped, truth, mask)
    print(f"HDR merge {merged_db:.1f} dB, base pass alone {clipped_db:.1f} dB")
    assert merged_db >= 55 and merged_db > clipped_db + 10


def test_failed_ingest_leaves_nothing(small_capture, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(small_capture, broken)
    (broken / "right" / "0100.exr").unlink()
    out = tmp_path / "out.field"
    r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "ingest", str(broken),
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and "0100.exr" in r.stderr and "missing" in r.stderr
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["broken"]


def test_failed_ingest_keeps_the_previous_field(small_capture, small_field, tmp_path):
    out = tmp_path / "keep.field"
    shutil.copytree(small_field, out)
    broken = tmp_path / "broken"
    shutil.copytree(small_capture, broken)
    img = np.full((64, 96, 3), np.nan, np.float32)
    imageio.write_image(broken / "left" / "0003.exr", img)
    with pytest.raises(Exception, match="NaN"):
        ingest(broken, out)
    assert ReflectanceField.open(out).cameras == ["left", "right"]
