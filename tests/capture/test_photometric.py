"""Importing photometric-stereo sets (``lightstage import-ps``): the shipped Seitz buddha and a
synthetic DiLiGenT-layout sphere become orthographic captures that the capture reader accepts,
in the set's own frame (x right, y up, z toward the camera), with the set's pixel values kept;
bad sets are clear errors naming the file."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lightstage.capture import manifest as capture, photometric
from lightstage.core import imageio, writer
from lightstage.core.errors import LightstageError
from lightstage_tools import cli

SEITZ = Path(photometric.__file__).parents[1] / "data" / "multilight" / "seitz"


def _codes(path: Path) -> np.ndarray:
    """The file's pixels as RGB values in [0, 1] (OpenImageIO normalises integer codes)."""
    pixels, _ = imageio.read_image(path, channels=3)
    return pixels


def _pixel_points(cam) -> np.ndarray:
    """Stage-frame (x, y) of every pixel's ray, ``(H, W, 2)``, from the capture's camera."""
    origins, _ = cam.rays()
    return origins[..., :2]


# --- Seitz --------------------------------------------------------------------------------------

def test_seitz_buddha_imports(tmp_path):
    pset = photometric.find_set(SEITZ / "buddha")
    out = photometric.import_set(pset, tmp_path / "buddha")
    cap = capture.load(out)
    assert cap.n_lights == 12 and cap.basis.grid is None
    spec = cap.camera("front")
    cam = spec.camera
    assert cam.projection == "orthographic"
    assert json.loads((out / "capture.json").read_text())["projection"] == "orthographic"
    assert (cam.width, cam.height) == (512, 340)
    # K: pixels per metre for a 0.1 m wide image, principal point at the image centre
    np.testing.assert_allclose(cam.K, [[5120, 0, 255.5], [0, 5120, 169.5], [0, 0, 1]])
    # a camera on +Z looking toward -Z, image x = stage +X, image y (down) = stage -Y
    np.testing.assert_allclose(cam.camera_from_world[:3, :3], np.diag([1, -1, -1]), atol=1e-12)
    np.testing.assert_allclose(cam.forward, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(cam.view_directions(np.zeros((1, 3))), [[0, 0, 1]], atol=1e-12)
    xy = _pixel_points(cam)
    assert xy[0, 0, 0] < 0 < xy[0, -1, 0] and xy[0, 0, 1] > 0 > xy[-1, 0, 1]
    np.testing.assert_allclose(xy[0, -1, 0] - xy[0, 0, 0], 0.1 * 511 / 512)
    # the lights are lights.txt's, in the same frame
    known = np.loadtxt(SEITZ / "lights.txt", skiprows=1)
    np.testing.assert_allclose(cap.basis.directions, known / np.linalg.norm(known, axis=1)[:, None],
                               atol=1e-12)
    assert np.all(cap.basis.solid_angles > 0)
    # the mask and the frames are the set's, values unchanged
    src_mask = _codes(SEITZ / "buddha" / "buddha.mask.png")[..., 0] >= 0.5
    np.testing.assert_array_equal(cap.read_mask("front"), src_mask)
    for i in (0, 7, 11):
        frame, is_integer = cap.read_frame("front", i)
        assert not is_integer and frame.shape == (340, 512, 3)
        np.testing.assert_array_equal(frame, _codes(SEITZ / "buddha" / f"buddha.{i}.png"))
    assert not (out / "truth").exists()


def test_seitz_folder_forms(tmp_path):
    for where, name in [(SEITZ / "buddha", None), (SEITZ / "buddha.txt", None),
                        (SEITZ, "buddha"), (SEITZ / "chrome", None)]:
        pset = photometric.find_set(where, name)
        assert pset.layout == "seitz" and len(pset) == 12 and pset.mask is not None
        assert pset.name == (name or where.stem)
        assert all(p.is_file() for p in pset.images)
    with pytest.raises(LightstageError) as e:
        photometric.find_set(SEITZ)
    assert str(SEITZ) in str(e.value) and "buddha, chrome" in str(e.value)


def test_seitz_copy_frames_keep_codes(tmp_path):
    pset = photometric.find_set(SEITZ / "chrome")
    cap = capture.load(photometric.import_set(pset, tmp_path / "c", copy_frames=True))
    frame, is_integer = cap.read_frame("front", 3)
    assert is_integer and cap.frame_path("front", 3).suffix == ".png"
    np.testing.assert_array_equal(frame, _codes(SEITZ / "chrome" / "chrome.3.png"))


def _seitz_copy(tmp_path: Path) -> Path:
    root = tmp_path / "seitz"
    shutil.copytree(SEITZ, root)
    return root


@pytest.mark.parametrize("damage, where, words", [
    ("listing", "buddha.txt", ("missing",)),
    ("count", "lights.txt", ("11 light directions", "12 images")),
    ("unreadable", "buddha.3.png", ("cannot",)),
    ("size", "buddha.5.png", ("256x170", "512x340")),
    ("entry", "buddha.txt", ("line 5", "not found")),
    ("degenerate", "lights.txt", ("degenerate",)),
])
def test_seitz_bad_input_names_the_file(tmp_path, damage, where, words):
    root = _seitz_copy(tmp_path)
    out = tmp_path / "out"
    target = root / "buddha"
    if damage == "listing":
        (root / "buddha.txt").unlink()
    if damage == "count":
        lines = (root / "lights.txt").read_text().splitlines()
        (root / "lights.txt").write_text("\n".join(["11"] + lines[1:12]) + "\n")
    elif damage == "unreadable":
        (root / "buddha" / "buddha.3.png").write_bytes(b"not a png at all")
    elif damage == "size":
        (root / "buddha" / "buddha.5.png").unlink()        # the set's own file: not ours
        imageio.write_png(root / "buddha" / "buddha.5.png", np.zeros((170, 256, 3)))
    elif damage == "entry":
        (root / "buddha" / "buddha.3.png").unlink()
    elif damage == "degenerate":
        lines = (root / "lights.txt").read_text().splitlines()
        lines[4] = "0 0 0"
        (root / "lights.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(LightstageError) as e:
        photometric.import_set(photometric.find_set(target), out)
    msg = str(e.value)
    assert where in msg, msg
    for w in words:
        assert w in msg, msg
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_cli_error_exit_status(tmp_path):
    root = _seitz_copy(tmp_path)
    (root / "buddha" / "buddha.3.png").write_bytes(b"junk")
    out = tmp_path / "out"
    with writer.folder_output(out, kind="capture", format_version=1) as previous:
        (previous / "keep.txt").write_text("previous")       # an earlier output of ours
    run = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "import-ps",
                          str(root / "buddha"), "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.startswith("lightstage import-ps: error: ") and "buddha.3.png" in run.stderr
    assert (out / "keep.txt").read_text() == "previous"        # nothing half-written


def test_cli_import_with_calibrated_lights(tmp_path):
    lights = np.loadtxt(SEITZ / "lights.txt", skiprows=1)
    rotated = lights[:, [1, 0, 2]]                              # any other valid set
    (tmp_path / "lights.json").write_text(json.dumps({"directions": rotated.tolist()}))
    assert cli.main(["import-ps", str(SEITZ / "buddha"), "--out", str(tmp_path / "cap"),
                     "--lights", str(tmp_path / "lights.json"), "--camera", "ortho",
                     "--image-width", "0.2"]) == 0
    cap = capture.load(tmp_path / "cap")
    np.testing.assert_allclose(cap.basis.directions,
                               rotated / np.linalg.norm(rotated, axis=1)[:, None], atol=1e-12)
    assert cap.camera("ortho").camera.K[0, 0] == pytest.approx(512 / 0.2)
    (tmp_path / "short.json").write_text(json.dumps({"directions": rotated[:5].tolist()}))
    with pytest.raises(LightstageError) as e:
        photometric.import_set(photometric.find_set(SEITZ / "buddha"), tmp_path / "cap2",
                               directions=tmp_path / "short.json")
    assert "short.json" in str(e.value) and "5 light directions" in str(e.value)


# --- DiLiGenT -----------------------------------------------------------------------------------

W, H = 72, 56
CENTRE_PX = (40.0, 24.0)      # off the image centre, so that a sign error in x or y shows
RADIUS_PX = 21.3
ALBEDO = np.array([0.9, 0.7, 0.5])


def _image_normals() -> tuple[np.ndarray, np.ndarray]:
    """Normals of an orthographic sphere in the set's frame, computed from pixel indices."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x = (u - CENTRE_PX[0]) / RADIUS_PX
    y = -(v - CENTRE_PX[1]) / RADIUS_PX                 # row 0 at the top: y up
    inside = x * x + y * y < 1.0
    n = np.stack([x, y, np.sqrt(np.clip(1 - x * x - y * y, 0, 1))], axis=-1)
    return np.where(inside[..., None], n, 0.0), inside


def _lights() -> np.ndarray:
    rng = np.random.default_rng(3)
    d = rng.normal(size=(10, 3))
    d[:, 2] = np.abs(d[:, 2]) + 1.0
    return d / np.linalg.norm(d, axis=1)[:, None]


def write_diligent(root: Path, gt: str = "mat") -> dict:
    """A DiLiGenT-layout set of a Lambertian sphere: image = intensity * albedo/pi * max(n.l, 0)
    as 16-bit PNGs, with the light intensities, the mask and ground-truth normals."""
    from scipy.io import savemat
    root.mkdir(parents=True)
    n, inside = _image_normals()
    lights = _lights()
    intensity = np.random.default_rng(4).uniform(0.6, 1.4, size=(len(lights), 3))
    names = []
    for i, l in enumerate(lights):
        img = intensity[i] * ALBEDO / np.pi * np.clip(n @ l, 0, None)[..., None]
        names.append(f"{i + 1:03d}.png")
        imageio.write_image(root / names[-1], img, dtype="uint16")
    (root / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(root / "light_directions.txt", lights)
    np.savetxt(root / "light_intensities.txt", intensity)
    imageio.write_png(root / "mask.png", inside.astype(np.float32))
    if gt == "mat":
        savemat(root / "Normal_gt.mat", {"Normal_gt": n})
    elif gt == "txt":
        np.savetxt(root / "normal.txt", n.reshape(-1, 3))
    elif gt == "png":
        imageio.write_image(root / "Normal_gt.png", np.where(inside[..., None], (n + 1) / 2, 0),
                            dtype="uint16")
    return {"lights": lights, "intensity": intensity, "normals": n, "inside": inside}


@pytest.mark.parametrize("gt", ["mat", "txt", "png"])
def test_diligent_sphere_imports_with_radiometry_and_frame(tmp_path, gt):
    truth = write_diligent(tmp_path / "ballPNG", gt)
    assert cli.main(["import-ps", str(tmp_path / "ballPNG"), "--out", str(tmp_path / "cap")]) == 0
    cap = capture.load(tmp_path / "cap")
    cam = cap.camera("front").camera
    assert cam.projection == "orthographic" and (cam.width, cam.height) == (W, H)
    np.testing.assert_allclose(cap.basis.directions, truth["lights"], atol=1e-9)
    np.testing.assert_allclose(cap.intensity, truth["intensity"], rtol=1e-9)

    # the sphere's normals recomputed from the capture's own camera: the pixel's stage point
    # relative to the sphere's centre (pixel CENTRE_PX mapped through the same camera)
    xy = _pixel_points(cam)
    fx = cam.K[0, 0]
    centre = np.array([(CENTRE_PX[0] - cam.K[0, 2]) / fx, -(CENTRE_PX[1] - cam.K[1, 2]) / fx])
    p = (xy - centre) / (RADIUS_PX / fx)
    inside = (p ** 2).sum(-1) < 1.0
    n = np.dstack([p, np.sqrt(np.clip(1 - (p ** 2).sum(-1), 0, 1))])
    np.testing.assert_array_equal(cap.read_mask("front"), inside)

    # ingest's convention: frame / lights.intensity = albedo/pi max(n.l, 0), as the set stored it
    for i, l in enumerate(truth["lights"]):
        frame, _ = cap.read_frame("front", i)
        expected = ALBEDO / np.pi * np.clip(n @ l, 0, None)[..., None] * inside[..., None]
        np.testing.assert_allclose(frame / cap.intensity[i], expected, atol=4e-5)
    # a white Lambertian facing the light reads 1/pi: the pixel whose normal is closest to l
    i = 0
    l = truth["lights"][i]
    k = np.unravel_index(np.argmax(np.where(inside, n @ l, -1)), inside.shape)
    frame, _ = cap.read_frame("front", i)
    assert (frame[k] / cap.intensity[i] / ALBEDO) == pytest.approx(np.full(3, 1 / np.pi), rel=2e-3)

    # ground-truth normals, in the stage frame
    gt_normals, _ = imageio.read_image(tmp_path / "cap" / "truth" / "front" / "normal.exr")
    tol = 2e-4 if gt == "png" else 1e-6
    np.testing.assert_allclose(gt_normals[inside], n[inside], atol=tol)
    assert np.all(gt_normals[~inside] == 0)


def test_diligent_scale_and_bad_input(tmp_path):
    truth = write_diligent(tmp_path / "ballPNG", gt="none")
    pset = photometric.find_set(tmp_path / "ballPNG")
    cap = capture.load(photometric.import_set(pset, tmp_path / "cap", scale=2.0))
    frame, _ = cap.read_frame("front", 2)
    np.testing.assert_allclose(frame, 2.0 * _codes(tmp_path / "ballPNG" / "003.png"), rtol=1e-6)
    assert not (tmp_path / "cap" / "truth").exists()
    assert len(truth["lights"]) == cap.n_lights

    # light directions and images disagree in count
    np.savetxt(tmp_path / "ballPNG" / "light_directions.txt", truth["lights"][:9])
    with pytest.raises(LightstageError) as e:
        photometric.find_set(tmp_path / "ballPNG")
    assert "light_directions.txt" in str(e.value) and "9 light directions" in str(e.value)
    np.savetxt(tmp_path / "ballPNG" / "light_directions.txt", truth["lights"])
    # a listed image is missing
    (tmp_path / "ballPNG" / "004.png").unlink()
    with pytest.raises(LightstageError) as e:
        photometric.find_set(tmp_path / "ballPNG")
    assert "filenames.txt" in str(e.value) and "004.png" in str(e.value)
    # not a set at all
    with pytest.raises(LightstageError) as e:
        photometric.find_set(tmp_path)
    assert str(tmp_path) in str(e.value) and "filenames.txt" in str(e.value)
