"""The virtual light stage against analytic answers."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from lightstage.core import brdf, imageio, skin, sphere
from lightstage.capture import manifest as capture
from lightstage.core.basis import LightBasis
from lightstage.simulate.render import sample_camera, shade, visibility
from lightstage.simulate.scene import HEAD, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera, simulate
from lightstage.simulate.truth import render_basis, render_environment, specular_energy

LAMBERT = {"specular": 0.0, "alpha0": 0.0, "alpha1": 0.0}


def hemisphere_grid(n=200):
    t = (np.arange(n) + 0.5) / n * (np.pi / 2)
    p = (np.arange(2 * n) + 0.5) / (2 * n) * (2 * np.pi)
    T, P = np.meshgrid(t, p, indexing="ij")
    L = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1)
    dA = np.sin(T) * (np.pi / 2 / n) * (np.pi / n)
    return L, dA


def sphere_scene(sphere_obj, albedo=(0.7, 0.5, 0.3)):
    desc = SceneDescription(mesh=str(sphere_obj), world_from_mesh=np.eye(4).tolist(),
                            torso=False, skin_overrides={**LAMBERT, "albedo": list(albedo)})
    return Scene(desc)


def front_camera(size=(64, 64), distance=1.0, field=0.25, azimuth=0.0):
    opts = SimulationOptions(out=None, size=size, field_height=field, target=(0, 0, 0))
    return make_camera(CameraPlacement("front", azimuth, 0.0, distance), opts)


def test_lambertian_sphere_frames(sphere_obj, tmp_path):
    """Frames written to disk equal albedo / pi * max(n . l, 0)."""
    albedo = np.array([0.7, 0.5, 0.3])
    desc = SceneDescription(mesh=str(sphere_obj), world_from_mesh=np.eye(4).tolist(),
                            torso=False, skin_overrides={**LAMBERT, "albedo": albedo.tolist()})
    out = simulate(SimulationOptions(out=tmp_path / "cap", grid=(8, 4), size=(48, 48),
                                     cameras=[CameraPlacement("front", 0, 0, 1.0)],
                                     field_height=0.25, target=(0, 0, 0), scene=desc))
    cap = capture.load(out)
    normal, _ = imageio.read_image(out / "truth" / "front" / "normal.exr")
    mask, _ = imageio.read_image(out / "truth" / "front" / "mask.exr")
    inside = mask[..., 0] > 0
    assert inside.sum() > 500
    # the interpolated normals are those of a sphere
    depth, _ = imageio.read_image(out / "truth" / "front" / "depth.exr")
    cam = cap.cameras[0].camera
    o, d = cam.rays()
    p = o + d * (depth[..., :1] / (d @ cam.forward)[..., None])
    exact = sphere.normalize(p)
    cos_err = np.sum(exact[inside] * normal[inside], axis=-1)
    assert np.degrees(np.arccos(np.clip(cos_err, -1, 1))).max() < 1.0
    for i in range(cap.n_lights):
        frame, _ = cap.read_frame("front", i)
        cos = normal @ cap.basis.directions[i]
        expected = albedo / np.pi * np.maximum(cos, 0.0)[..., None]
        ok = inside & (np.abs(cos) > 0.05)  # the terminator is the mesh's, not the sphere's
        np.testing.assert_allclose(frame[ok], expected[ok], atol=2e-6, rtol=1e-5)
        assert np.all(frame[~inside] == 0)


def test_torso_shadows_lowest_lights_on_jaw():
    """Fig. 4(b): the shoulders and torso block the lowest lights under the jaw."""
    cam = front_camera((128, 96), distance=3.0, field=0.4)
    with_torso = Scene(SceneDescription())
    without = Scene(SceneDescription(torso=False))
    basis = LightBasis.from_grid(64, 32)
    low = np.flatnonzero(sphere.angles(basis.directions)[1] > np.radians(160))
    s = sample_camera(with_torso, cam)
    jaw = (s.part == HEAD) & (s.normals[:, 1] < -0.6) & (s.normals[:, 2] > 0.2)
    assert jaw.sum() > 10
    s = s.subset(np.flatnonzero(jaw))
    lit = (s.normals @ basis.directions[low].T) > 0.0
    v_with = visibility(with_torso, s, basis.directions[low], lit)
    s2 = sample_camera(without, cam).subset(np.flatnonzero(jaw))
    v_without = visibility(without, s2, basis.directions[low], lit)
    frac_with = v_with[lit].mean()
    frac_without = v_without[lit].mean()
    print(f"jaw: lowest lights visible {frac_with:.1%} with torso, {frac_without:.1%} without")
    assert frac_with < 0.15
    assert frac_without > frac_with + 0.4


@pytest.mark.parametrize("m", [0.1, 0.2, 0.3, 0.45, 0.6])
def test_specular_lobe_never_reflects_more_than_it_receives(m):
    """Directional albedo of the Torrance-Sparrow lobe (rho_s = 1) is at most 1 at every
    incidence, with Fresnel and even with F = 1."""
    L, dA = hemisphere_grid(300)
    n = np.array([0.0, 0.0, 1.0])
    for deg in [0, 20, 40, 60, 75, 85, 89, 89.9]:
        a = np.radians(deg)
        v = np.array([np.sin(a), 0.0, np.cos(a)])
        alb = np.sum(brdf.specular_radiance(n, v, L, m, 1.0) * dA)
        h = brdf.halfway(v, L)
        G = brdf.vgroove_g(h @ n, v @ n, L @ n, h @ v)
        white = np.sum(brdf.beckmann(h @ n, m) * G / (4 * max(v @ n, 1e-4)) * dA)
        assert alb <= 1.0 and white <= 1.0 + 2e-3, (deg, alb, white)


def test_fresnel_matches_known_values():
    # normal incidence ((eta - 1) / (eta + 1))^2 and total reflection at grazing
    assert brdf.fresnel(1.0, 1.4) == pytest.approx((0.4 / 2.4) ** 2, rel=1e-6)
    assert brdf.fresnel(1e-6, 1.4) == pytest.approx(1.0, abs=1e-3)


def test_default_skin_reflects_less_than_it_receives():
    """Diffuse plus specular directional albedo of the default skin stays below 1 per channel,
    at every view angle, integrated numerically over the hemisphere of light directions."""
    scene = Scene(SceneDescription())
    pts = scene.head.vertices[::40]
    mat = scene.skin.evaluate(pts)
    L, dA = hemisphere_grid(120)
    n = np.array([0.0, 0.0, 1.0])
    worst = 0.0
    for deg in [0, 45, 75, 88, 89.5]:
        a = np.radians(deg)
        v = np.array([np.sin(a), 0.0, np.cos(a)])
        cos_i = L[..., 2]
        for k in range(0, len(mat), 7):
            f = skin.ramp_f(mat.alpha0[k], mat.alpha1[k], cos_i, v[2])
            chroma = skin.diffuse_chromaticity(sphere.normalize(mat.albedo[k]), f)
            diff = np.linalg.norm(mat.albedo[k]) * chroma * (cos_i / np.pi)[..., None]
            spec = brdf.specular_radiance(n, v, L, mat.roughness[k], mat.specular[k], mat.eta)
            total = np.sum((diff + spec[..., None]) * dA[..., None], axis=(0, 1))
            worst = max(worst, total.max())
    print(f"default skin: largest directional albedo {worst:.3f}")
    assert worst < 1.0


def test_uniform_environment_on_white_lambertian_gives_one(sphere_obj):
    """Radiance 1 from every direction on an unshadowed white Lambertian surface reads 1, by
    direct integration and by the light basis with true solid angles."""
    scene = sphere_scene(sphere_obj, (1.0, 1.0, 1.0))
    s = sample_camera(scene, front_camera((32, 32)))
    env = np.ones((64, 128, 3))
    direct = render_environment(scene, s, env, samples=8192).total
    inside = s.to_image(np.ones(len(s))) > 0
    assert abs(direct[inside].mean() - 1.0) < 0.005
    assert np.abs(direct[inside] - 1.0).max() < 0.03
    basis = LightBasis.from_grid(64, 32)
    by_basis = render_basis(scene, s, basis, np.ones((len(basis), 3))).total
    assert np.abs(by_basis[inside] - 1.0).max() < 0.01


def test_direct_integration_agrees_with_sum_of_frames():
    """For an environment constant over each grid cell, integrating the image directly and
    summing the frames with eq. 4's weights agree (up to the midpoint rule within a cell)."""
    scene = Scene(SceneDescription())
    cam = front_camera((64, 48), distance=3.0, field=0.32)
    s = sample_camera(scene, cam)
    s = s.subset(np.flatnonzero(s.part == HEAD))
    n_theta, n_phi = 64, 32
    basis = LightBasis.from_grid(n_theta, n_phi)
    rng = np.random.default_rng(3)
    cells = np.exp(rng.normal(0, 0.5, (n_phi, n_theta, 3)))
    cells = cells * (1 + 0.5 * np.cos(np.linspace(0, np.pi, n_phi)))[:, None, None]
    # lat-long with 4 x 4 pixels per cell; column u = 0.5 - theta / 2pi
    env = np.repeat(np.repeat(cells, 4, axis=0), 4, axis=1)
    j = (np.arange(4 * n_theta) + 0.5) / (4 * n_theta)
    theta_index = np.floor(np.mod(0.5 - j, 1.0) * n_theta).astype(int)
    env = cells[np.repeat(np.arange(n_phi), 4)][:, theta_index]
    light_map = cells.reshape(-1, 3)
    direct = render_environment(scene, s, env, samples=32768).total
    frames = render_basis(scene, s, basis, light_map).total
    inside = s.to_image(np.ones(len(s))) > 0
    rel = np.sqrt(np.mean((direct[inside] - frames[inside]) ** 2)) / frames[inside].mean()
    bias = direct[inside].mean() / frames[inside].mean() - 1
    print(f"direct vs basis: relative RMS {rel:.4f}, bias {bias:+.4f}")
    assert rel < 0.03 and abs(bias) < 0.01


def test_capture_frames_are_the_light_basis_truth(small_capture):
    """Summing the frames written to disk with any weights gives the basis truth."""
    cap = capture.load(small_capture)
    desc = SceneDescription.from_json(small_capture / "truth" / "scene.json")
    scene = Scene(desc, base_dir=small_capture / "truth")
    rng = np.random.default_rng(0)
    light_map = rng.uniform(0, 2, (cap.n_lights, 3))
    for spec in cap.cameras:
        truth = render_basis(scene, sample_camera(scene, spec.camera), cap.basis, light_map).total
        summed = np.zeros_like(truth)
        for i in range(cap.n_lights):
            frame, _ = cap.read_frame(spec.name, i)
            summed += frame * light_map[i] * cap.basis.solid_angles[i]
        np.testing.assert_allclose(summed, truth, atol=1e-5, rtol=1e-4)


def test_specular_energy_matches_dense_integration():
    scene = Scene(SceneDescription())
    s = sample_camera(scene, front_camera((40, 30), distance=3.0, field=0.3))
    s = s.subset(np.flatnonzero(s.part == HEAD)[::3])
    fast = specular_energy(scene, s, samples=256)
    dirs = sphere.fibonacci_directions(16384)
    slow = np.zeros(len(s))
    for start in range(0, len(dirs), 512):
        _, spec = shade(scene, s, dirs[start:start + 512])
        slow += spec[..., 0].sum(axis=1) * (4 * np.pi / len(dirs))
    ok = slow > 0.01
    rel = np.abs(fast[ok] - slow[ok]) / slow[ok]
    print(f"specular energy: median relative difference {np.median(rel):.4f}")
    assert np.median(rel) < 0.03 and np.corrcoef(fast, slow)[0, 1] > 0.99


def test_mesh_formats_load_the_same(sphere_obj, tmp_path):
    import trimesh
    from pxr import Usd, UsdGeom, Vt
    from lightstage.core import mesh as meshio
    ref = meshio.load(sphere_obj)
    tm = trimesh.Trimesh(ref.vertices, ref.faces, process=False)
    tm.export(tmp_path / "s.ply")
    tm.export(tmp_path / "s.glb")
    stage = Usd.Stage.CreateNew(str(tmp_path / "s.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    m = UsdGeom.Mesh.Define(stage, "/s")
    # centimetres, Z up: (x, y, z)_stage = (x, z, -y)_usd / 100
    pts = np.stack([ref.vertices[:, 0], -ref.vertices[:, 2], ref.vertices[:, 1]], 1) * 100
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    m.CreateFaceVertexCountsAttr([3] * len(ref.faces))
    m.CreateFaceVertexIndicesAttr(ref.faces.ravel().tolist())
    stage.Save()
    for name in ("s.ply", "s.glb", "s.usda"):
        got = meshio.load(tmp_path / name)
        assert len(got.faces) == len(ref.faces), name
        np.testing.assert_allclose(got.bounds, ref.bounds, atol=1e-5, err_msg=name)
    assert ref.uvs is not None and len(ref.uvs) == len(ref.vertices)


def run_cli(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", *map(str, args)],
                       capture_output=True, text=True)
    if check:
        assert r.returncode == 0, r.stderr
    return r


@pytest.mark.slow
def test_cli_simulate_with_artifacts_and_exposures(tmp_path):
    out = tmp_path / "cap"
    run_cli("simulate", out, "--grid", "8x4", "--size", "48x32", "--artifacts",
            "--exposures", "-2,0", "--light-color", "1,0.9,0.8", "--seed", "5")
    cap = capture.load(out)
    assert [e.stop for e in cap.exposures] == [0.0, -2.0]
    assert cap.cameras[0].encoding.kind == "srgb" and cap.cameras[0].flat_field is not None
    np.testing.assert_allclose(cap.color, [1, 0.9, 0.8])
    cap.check_frames_exist()
    codes, is_int = cap.read_frame("left", 0, cap.exposures[1].frames)
    assert is_int and codes.shape == (32, 48, 3)
    arts = json.loads((out / "truth" / "artifacts.json").read_text())
    assert set(arts) == {"left", "right"} and all(arts[c]["bar"] for c in arts)
    for pic in ("contact_sheet.png", "mosaic_left.png", "mosaic_right.png"):
        img, _ = imageio.read_image(out / pic)
        assert img.max() > 0.5, pic
    mosaic, _ = imageio.read_image(out / "mosaic_left.png")
    rows, cols = (mosaic.shape[0] - 1) // (4 + 1), (mosaic.shape[1] - 1) // (8 + 1)
    assert rows >= 10 and cols >= 5 and mosaic.shape[:2] == (1 + rows * 5, 1 + cols * 9)
    for name in ("normal", "albedo", "specular", "roughness", "alpha0", "alpha1",
                 "specular_energy", "mask", "depth"):
        img, _ = imageio.read_image(out / "truth" / "left" / f"{name}.exr")
        assert img.shape[:2] == (32, 48)


def test_cli_simulate_scattered_lights(tmp_path):
    out = tmp_path / "dome"
    run_cli("simulate", out, "--lights", "40", "--size", "32x24", "--cameras", "front:0")
    cap = capture.load(out)
    assert cap.basis.grid is None and cap.n_lights == 40
    assert 0.6 * 4 * np.pi < cap.basis.solid_angles.sum() <= 4 * np.pi + 1e-6


def test_cli_bad_arguments_fail_clearly(tmp_path):
    r = run_cli("simulate", tmp_path / "x", "--size", "12by8", check=False)
    assert r.returncode == 2 and "--size" in r.stderr
    r = run_cli("simulate", tmp_path / "x", "--mesh", tmp_path / "nope.obj", check=False)
    assert r.returncode == 2 and "nope.obj" in r.stderr


def test_every_subcommand_has_help():
    from lightstage_tools.cli import COMMANDS
    for name in COMMANDS:
        r = run_cli(name, "--help")
        assert "usage: lightstage " + name in r.stdout
