"""Polarised passes (fig. 9, section 5): cross = D / 2, parallel = D / 2 + S, separated at
ingest, against the simulator's true diffuse and specular parts; and compared with the
colour-space separation of section 4.2 (lightstage.analysis)."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.capture import manifest as capture
from lightstage.core import imageio
from lightstage.field import polarized
from lightstage.core.errors import CaptureError
from lightstage.field.store import ReflectanceField
from lightstage.plan import PlanOptions, ingest
from lightstage.simulate.render import sample_camera, shade
from lightstage.simulate.scene import HEAD, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate


def full(field, camera, read):
    cam = field.camera(camera)
    out = np.zeros((cam.height, cam.width, len(field.basis), 3), np.float32)
    for tile in field.tiles(camera):
        out[tile.slices] = read(tile)
    return out


@pytest.fixture(scope="module")
def pol(tmp_path_factory):
    root = tmp_path_factory.mktemp("pol")
    cap = simulate(SimulationOptions(out=root / "cap", grid=(16, 8), size=(96, 64),
                                     cameras=[CameraPlacement("left", -30)], polarized=True,
                                     light_color=(1.0, 0.9, 0.8)))
    field_path = ingest(cap, root / "field", PlanOptions(detect_artifacts=False))
    field = ReflectanceField.open(field_path)
    R = full(field, "left", lambda t: field.read_tile("left", t))
    parts = [full(field, "left", lambda t: polarized.separation(field, "left", t)[k])
             for k in range(2)]
    # the truth: the simulator's diffuse and specular parts of the head's pixels
    scene = Scene(SceneDescription.from_json(cap / "truth" / "scene.json"), base_dir=cap / "truth")
    cam = capture.load(cap).cameras[0].camera
    s = sample_camera(scene, cam)
    s = s.subset(np.flatnonzero(s.part == HEAD))
    d_true, s_true = shade(scene, s, field.basis.directions)
    y, x = np.divmod(s.pixel, cam.width)
    return {"cap": cap, "field": field, "R": R[y, x], "D": parts[0][y, x], "S": parts[1][y, x],
            "D_true": d_true, "S_true": s_true, "views": s.views, "yx": (y, x)}


def test_passes_are_declared_and_follow_the_model(pol):
    cap = capture.load(pol["cap"])
    assert set(cap.polarized) == {"cross", "parallel"}
    field = pol["field"]
    assert polarized.has_polarized(field, "left")
    cross, _ = cap.read_frame("left", 37, cap.polarized["cross"])
    parallel, _ = cap.read_frame("left", 37, cap.polarized["parallel"])
    base, _ = cap.read_frame("left", 37)
    # cross + parallel = D + S = the unpolarised frame (all in the capture's units)
    np.testing.assert_allclose(cross + parallel, base, atol=1e-6)
    assert np.all(parallel >= cross - 1e-7)


def test_polarised_separation_is_the_true_diffuse_and_specular(pol):
    scale = float(np.abs(pol["D_true"]).max())
    np.testing.assert_allclose(pol["D"], pol["D_true"], atol=1e-5 * scale)
    np.testing.assert_allclose(pol["S"], pol["S_true"], atol=1e-5 * scale)
    np.testing.assert_allclose(pol["D"] + pol["S"], pol["R"], atol=1e-5 * scale)
    # S is white after ingest (the light colour divided out); its coefficient along s
    coeff = pol["S"] @ np.full(3, 1 / np.sqrt(3))
    white = np.repeat(coeff[..., None] / np.sqrt(3), 3, axis=-1)
    np.testing.assert_allclose(white, pol["S"], atol=1e-5 * scale)


def relative_rms(estimate, truth, weight):
    e = (np.asarray(estimate, np.float64) - truth) * weight[..., None]
    return float(np.sqrt(np.sum(e * e) / np.sum((truth * weight[..., None]) ** 2)))


def test_polarised_beats_colour_space_separation(pol):
    """Against the true parts: the colour-space separation (lightstage.analysis, section
    4.2) and the polarised one, on the same head pixels and lights."""
    analysis = pytest.importorskip("lightstage.analysis")
    field = pol["field"]
    res = analysis.analyze_functions(pol["R"], field.basis, pol["views"])
    S_cs = res.specular_rgb()
    D_cs = pol["R"] - S_cs
    w = np.ones(pol["R"].shape[:2])
    figures = {
        "colour-space": (relative_rms(D_cs, pol["D_true"], w), relative_rms(S_cs, pol["S_true"], w)),
        "polarised": (relative_rms(pol["D"], pol["D_true"], w),
                      relative_rms(pol["S"], pol["S_true"], w)),
    }
    E_true = (pol["S_true"] @ np.ones(3) / 3 * field.basis.solid_angles).sum(axis=1)
    for name, S in (("colour-space", S_cs), ("polarised", pol["S"])):
        E = (S @ np.ones(3) / 3 * field.basis.solid_angles).sum(axis=1)
        figures[name] += (float(np.median(np.abs(E - E_true) / np.maximum(E_true, 1e-9))),)
    for name, (d, s, e) in figures.items():
        print(f"{name:>12} separation: diffuse error {100 * d:.2f}%, specular error "
              f"{100 * s:.2f}% (relative RMS), specular energy error {100 * e:.2f}% (median)")
    assert figures["polarised"][0] < 1e-4 and figures["polarised"][1] < 1e-4
    assert figures["colour-space"][1] > 10 * figures["polarised"][1]


def test_missing_polarised_frame_is_an_error(pol, tmp_path):
    import shutil
    cap = tmp_path / "cap"
    shutil.copytree(pol["cap"], cap)
    victim = cap / "left" / "parallel" / "0005.exr"
    victim.unlink()
    with pytest.raises(CaptureError, match="0005"):
        ingest(cap, tmp_path / "field")
    assert not (tmp_path / "field").exists()


def test_cli_simulate_options(tmp_path):
    """The simulator's options for these techniques, through the command line."""
    import json
    import subprocess
    import sys
    cli = [sys.executable, "-m", "lightstage_tools.cli", "simulate"]
    out = tmp_path / "cap"
    r = subprocess.run(cli + [str(out), "--grid", "8x4", "--size", "32x24", "--polarized",
                              "--clothing", "0.5,0.2,0.1", "--cloth-bounce", "16",
                              "--object", "chrome:0.25,0,0.1,0.04", "--matte",
                              "--matte-bits", "5,4"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    manifest = json.loads((out / "capture.json").read_text())
    assert set(manifest["polarized"]) == {"cross", "parallel"}
    assert manifest["x-environment-matte"]["bits"] == [5, 4]
    assert len(manifest["x-environment-matte"]["patterns"]) == 2 + 5 + 4
    scene = SceneDescription.from_json(out / "truth" / "scene.json")
    assert scene.cloth_albedo == (0.5, 0.2, 0.1) and scene.cloth_bounce == 16
    assert scene.object == "chrome" and scene.backdrop and scene.object_radius == 0.04
    capture.load(out).check_frames_exist()
    for bad in (["--clothing", "purple"], ["--matte"]):
        r = subprocess.run(cli + [str(tmp_path / "bad"), "--grid", "8x4", "--size", "16x16",
                                  *bad], capture_output=True, text=True)
        assert r.returncode == 2 and "error" in r.stderr, bad
    assert not (tmp_path / "bad").exists()


def test_analyze_uses_the_polarised_separation(pol, tmp_path):
    """`lightstage analyze` on a field with polarised passes takes their separation: every
    subject pixel is marked so, the per-light specular part is the passes' own, and the
    specular energy follows the truth closely."""
    import shutil
    from lightstage.plan import PlanOptions, analyze_field
    from lightstage.analysis.functions import METHOD_POLARIZED
    path = tmp_path / "field"
    shutil.copytree(pol["field"].path, path)
    analyze_field(path, PlanOptions(workers=1))
    field = ReflectanceField.open(path)
    mask = field.mask("left")
    method = field.read_map("left", "method")
    assert np.all(method[mask] == METHOD_POLARIZED)
    y, x = pol["yx"]
    # the truth under the same light basis: the simulator's specular part summed with dOmega
    truth = (pol["S_true"][..., 1] * field.basis.solid_angles).sum(axis=1)
    inside = mask[y, x]
    energy = field.read_map("left", "specular_energy")[y, x]
    r = np.corrcoef(energy[inside], truth[inside])[0, 1]
    rel = np.median(np.abs(energy[inside] - truth[inside]) / np.maximum(truth[inside], 1e-9))
    normal = field.read_map("left", "normal")[y, x]
    n_true = imageio.read_image(pol["cap"] / "truth" / "left" / "normal.exr")[0][y, x]
    from lightstage.core.metrics import angular_error_deg
    err = angular_error_deg(normal[inside], n_true[inside]).mean()
    print(f"analysis with polarised passes: specular energy r = {r:.4f} (median error "
          f"{100 * rel:.2f}%), normals {err:.2f} deg")
    assert r > 0.99 and rel < 0.02 and err < 3
