"""Reading and validating captures: the manifest round-trips, and every bad input that the
capture spec lists is a clear error naming the file and the problem."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from lightstage.capture import manifest as capture
from lightstage.core import imageio, sphere
from lightstage.core.errors import CaptureError

W, H = 8, 6


def write_capture(root: Path, grid=(4, 2), ext="exr", **overrides) -> dict:
    """A tiny valid capture: one camera, a 4 x 2 grid, constant frames."""
    root.mkdir(parents=True, exist_ok=True)
    d = sphere.grid_directions(*grid)
    manifest = {
        "format": "lightstage-capture", "version": 1, "subject": "test",
        "lights": {"grid": list(grid), "directions": d.tolist()},
        "cameras": [{"name": "cam", "width": W, "height": H,
                     "K": [[10, 0, (W - 1) / 2], [0, 10, (H - 1) / 2], [0, 0, 1]],
                     "world_to_camera": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 3], [0, 0, 0, 1]]}],
        "frames": "{camera}/{light:04d}." + ext,
    }
    manifest.update(overrides)
    for i in range(len(d)):
        imageio.write_image(root / "cam" / f"{i:04d}.{ext}", np.full((H, W, 3), 0.1 + 0.01 * i),
                            dtype="float" if ext == "exr" else "uint16")
    (root / "capture.json").write_text(json.dumps(manifest))
    return manifest


def rewrite(root: Path, edit) -> None:
    m = json.loads((root / "capture.json").read_text())
    edit(m)
    (root / "capture.json").write_text(json.dumps(m))


def expect_error(root: Path, where: str, *words: str, read_frames: bool = False):
    with pytest.raises(CaptureError) as e:
        cap = capture.load(root)
        if read_frames:
            cap.check_frames_exist()
            for i in range(cap.n_lights):
                cap.read_frame("cam", i)
    msg = str(e.value)
    assert where in msg, msg
    for w in words:
        assert w in msg.lower(), msg
    return msg


def test_valid_capture_loads(tmp_path):
    write_capture(tmp_path)
    cap = capture.load(tmp_path)
    assert cap.n_lights == 8 and cap.basis.grid == (4, 2)
    assert cap.basis.solid_angles.sum() == pytest.approx(4 * np.pi)
    frame, is_int = cap.read_frame("cam", 3)
    assert frame.shape == (H, W, 3) and not is_int
    np.testing.assert_allclose(frame, 0.13, rtol=1e-6)


def test_manifest_round_trip(small_capture):
    """What the simulator writes reads back to the same basis, cameras and frames."""
    m = json.loads((small_capture / "capture.json").read_text())
    cap = capture.load(small_capture)
    np.testing.assert_allclose(cap.basis.directions, m["lights"]["directions"], atol=1e-12)
    np.testing.assert_allclose(cap.basis.solid_angles, m["lights"]["solid_angles"])
    assert [c.name for c in cap.cameras] == [c["name"] for c in m["cameras"]]
    for c, mc in zip(cap.cameras, m["cameras"]):
        np.testing.assert_allclose(c.camera.K, mc["K"])
        np.testing.assert_allclose(c.camera.camera_from_world, mc["world_to_camera"])
        assert c.camera.to_dict()["K"] == mc["K"]
    assert cap.geometry.name == "face.obj"
    again = capture.parse(json.loads(json.dumps(m)), small_capture)
    np.testing.assert_array_equal(again.basis.directions, cap.basis.directions)


def test_missing_frame(tmp_path):
    write_capture(tmp_path)
    os.unlink(tmp_path / "cam" / "0005.exr")
    expect_error(tmp_path, "0005.exr", "missing", read_frames=True)


def test_unreadable_frame(tmp_path):
    write_capture(tmp_path)
    (tmp_path / "cam" / "0002.exr").write_bytes(b"this is not an image")
    expect_error(tmp_path, "0002.exr", "cannot", read_frames=True)


def test_frame_wrong_size(tmp_path):
    write_capture(tmp_path)
    imageio.write_image(tmp_path / "cam" / "0001.exr", np.zeros((H + 1, W, 3)))
    expect_error(tmp_path, "0001.exr", f"{W}x{H + 1}", read_frames=True)


def test_frame_wrong_channel_count(tmp_path):
    write_capture(tmp_path)
    imageio.write_image(tmp_path / "cam" / "0004.exr", np.zeros((H, W, 2)))
    expect_error(tmp_path, "0004.exr", "2 channels", read_frames=True)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_frame_nan_or_inf(tmp_path, bad):
    write_capture(tmp_path)
    f = np.full((H, W, 3), 0.2)
    f[2, 3, 1] = bad
    imageio.write_image(tmp_path / "cam" / "0006.exr", f)
    expect_error(tmp_path, "0006.exr", "nan or inf", read_frames=True)


def test_non_unit_direction(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m["lights"]["directions"][3].__setitem__(0, 0.9))
    expect_error(tmp_path, "capture.json", "direction 3", "unit")


def test_duplicate_direction(tmp_path):
    write_capture(tmp_path, grid=(4, 2))
    def edit(m):
        del m["lights"]["grid"]
        m["lights"]["directions"][5] = m["lights"]["directions"][2]
    rewrite(tmp_path, edit)
    expect_error(tmp_path, "capture.json", "2 and 5", "duplicate")


def test_pattern_without_light(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m.__setitem__("frames", "{camera}/frame.exr"))
    expect_error(tmp_path, "capture.json", "frames", "{light}")


def test_pattern_with_unknown_field(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m.__setitem__("frames", "{cam}/{light:04d}.exr"))
    expect_error(tmp_path, "capture.json", "{cam}", "unknown field")


def test_key_of_wrong_type(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m["cameras"][0].__setitem__("width", "8"))
    expect_error(tmp_path, "capture.json", "width", "integer")


def test_unknown_key(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m["cameras"][0].__setitem__("flatfield", "cam/ff.exr"))
    expect_error(tmp_path, "capture.json", "flatfield", "unknown key")


def test_extension_keys_are_allowed(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m.__setitem__("x-rig", {"serial": 7}))
    assert capture.load(tmp_path).n_lights == 8


def test_missing_required_key(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m["cameras"][0].pop("K"))
    expect_error(tmp_path, "capture.json", "cameras[0].k", "missing")


def test_path_escaping_with_dotdot(tmp_path):
    write_capture(tmp_path / "cap")
    rewrite(tmp_path / "cap", lambda m: m.__setitem__("frames", "../{camera}/{light:04d}.exr"))
    expect_error(tmp_path / "cap", "capture.json", "escapes")


def test_absolute_path_refused(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m.__setitem__("geometry", str(tmp_path / "face.obj")))
    expect_error(tmp_path, "capture.json", "absolute")


def test_path_escaping_through_symlink(tmp_path):
    outside = tmp_path / "outside"
    write_capture(outside)
    cap = tmp_path / "cap"
    write_capture(cap)
    (cap / "link").symlink_to(outside / "cam", target_is_directory=True)
    rewrite(cap, lambda m: m.__setitem__("frames", "link/{light:04d}.exr"))
    expect_error(cap, "capture.json", "escapes")


def test_grid_mismatch(tmp_path):
    write_capture(tmp_path)
    rewrite(tmp_path, lambda m: m["lights"].__setitem__("grid", [2, 4]))
    expect_error(tmp_path, "capture.json", "grid")


def test_bad_manifest_json(tmp_path):
    write_capture(tmp_path)
    (tmp_path / "capture.json").write_text("{ not json")
    expect_error(tmp_path, "capture.json", "json")


def test_saturation_warns(tmp_path, caplog):
    write_capture(tmp_path, ext="png")
    imageio.write_image(tmp_path / "cam" / "0003.png", np.ones((H, W, 3)), dtype="uint16")
    cap = capture.load(tmp_path)
    codes, is_int = cap.read_frame("cam", 3)
    with caplog.at_level(logging.WARNING, logger="lightstage"):
        share = cap.check_saturation(cap.frame_path("cam", 3), codes, is_int, None)
    assert share == 1.0 and "saturated" in caplog.text and "0003.png" in caplog.text
    codes, is_int = cap.read_frame("cam", 2)
    assert cap.check_saturation(cap.frame_path("cam", 2), codes, is_int, None) == 0.0


def test_response_csv(tmp_path):
    write_capture(tmp_path)
    rows = "code,r,g,b\n" + "\n".join(f"{c},{(c / 255) ** 2},{(c / 255) ** 2},{(c / 255) ** 2.2}"
                                        for c in range(256))
    (tmp_path / "cam" / "response.csv").write_text(rows)
    rewrite(tmp_path, lambda m: m["cameras"][0].__setitem__("encoding", {"response": "cam/response.csv"}))
    enc = capture.load(tmp_path).camera("cam").encoding
    np.testing.assert_allclose(enc.to_linear(np.array([[0.5, 0.5, 0.5]])), [[0.25, 0.25, 0.5 ** 2.2]],
                               rtol=2e-3)


def test_srgb_encoding_inverts_encoder():
    from lightstage.simulate.artifacts import srgb_encode
    x = np.linspace(0, 1, 101)[:, None].repeat(3, 1)
    np.testing.assert_allclose(capture.Encoding("srgb").to_linear(srgb_encode(x)), x, atol=1e-6)
