"""Photometric-stereo data through the whole chain (import-ps -> ingest -> analyze): a set in
DiLiGenT's layout with known normals, and the real Seitz buddha (12 lights)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from lightstage.core import brdf, imageio, sphere
from lightstage.plan import PlanOptions, analyze_field
from lightstage.field.store import ReflectanceField
from lightstage.plan import ingest
from lightstage.core.metrics import angular_error_deg
from lightstage.capture.photometric import find_set, import_set

pytestmark = pytest.mark.slow


def least_squares_normals(field: ReflectanceField, camera: str) -> np.ndarray:
    """Plain photometric stereo over all lights: ``n ~ pinv(L) lum(R)`` per pixel."""
    L = field.basis.directions
    cam = field.camera(camera)
    out = np.zeros((cam.height, cam.width, 3))
    pinv = np.linalg.pinv(L)
    for t in field.tiles(camera):
        lum = field.read_tile(camera, t) @ np.array([0.2126, 0.7152, 0.0722])
        out[t.y0:t.y1, t.x0:t.x1] = sphere.normalize(lum @ pinv.T)
    return out


def write_shiny_sphere(root: Path, n_lights: int = 20, size: int = 64) -> dict:
    """A DiLiGenT-layout set of an orthographic sphere with a coloured diffuse albedo and a
    Torrance-Sparrow highlight, attached shadows, 16-bit PNGs."""
    root.mkdir(parents=True)
    r = 0.45 * size
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    x, y = (u - (size - 1) / 2) / r, -(v - (size - 1) / 2) / r
    inside = x * x + y * y < 0.98
    n = np.stack([x, y, np.sqrt(np.clip(1 - x * x - y * y, 0, 1))], -1)
    lights = sphere.fibonacci_directions(n_lights, 0.0, np.radians(55))[:, [0, 2, 1]] * [1, -1, 1]
    lights = lights @ sphere.rotation_y(8).T
    view = np.array([0.0, 0.0, 1.0])
    names = []
    albedo = np.array([0.7, 0.45, 0.3])
    for i, l in enumerate(lights):
        diffuse = albedo / np.pi * np.clip(n @ l, 0, None)[..., None]
        spec = brdf.specular_radiance(n, view, l, 0.25, 1.0)[..., None]
        img = np.where(inside[..., None], 0.8 * (diffuse + spec), 0.0)
        names.append(f"{i + 1:03d}.png")
        imageio.write_image(root / names[-1], img, dtype="uint16")
    (root / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(root / "light_directions.txt", lights)
    imageio.write_png(root / "mask.png", inside.astype(np.float32))
    from scipy.io import savemat
    savemat(root / "Normal_gt.mat", {"Normal_gt": np.where(inside[..., None], n, 0)})
    return {"normals": n, "inside": inside}


def test_normals_beat_least_squares_where_ground_truth_exists(tmp_path):
    truth = write_shiny_sphere(tmp_path / "shinyPNG")
    cap = import_set(find_set(tmp_path / "shinyPNG"), tmp_path / "cap")
    field_path = ingest(cap, tmp_path / "field")
    analyze_field(field_path, PlanOptions(workers=1))
    field = ReflectanceField.open(field_path)
    ours = field.read_map("front", "normal")
    ls = least_squares_normals(field, "front")
    gt = imageio.read_image(tmp_path / "cap" / "truth" / "front" / "normal.exr")[0]
    m = truth["inside"] & field.mask("front")
    e_ours = angular_error_deg(ours[m], gt[m]).mean()
    e_ls = angular_error_deg(ls[m], gt[m]).mean()
    print(f"shiny sphere, 20 lights: mean normal error {e_ours:.2f} deg (analysis) vs "
          f"{e_ls:.2f} deg (least squares over all lights)")
    assert e_ours < e_ls


def test_seitz_buddha_analyses_into_plausible_maps(tmp_path):
    seitz = Path(str(resources.files("lightstage") / "data" / "multilight" / "seitz"))
    cap = import_set(find_set(seitz / "buddha"), tmp_path / "buddha")
    field_path = ingest(cap, tmp_path / "field", )
    analyze_field(field_path, PlanOptions(workers=1))
    field = ReflectanceField.open(field_path)
    mask = field.mask("front")
    n = field.read_map("front", "normal")[mask]
    albedo = field.read_map("front", "albedo")[mask]
    ls = least_squares_normals(field, "front")[mask]
    facing = np.mean(n[:, 2] > 0)
    agree = np.median(angular_error_deg(n, ls))
    print(f"Seitz buddha: {mask.sum()} pixels, {facing:.1%} of normals face the camera, "
          f"median {agree:.1f} deg from plain least squares; albedo luminance median "
          f"{np.median(albedo @ [0.2126, 0.7152, 0.0722]):.3f}")
    assert facing > 0.95
    assert agree < 15
    assert np.all(np.isfinite(albedo)) and np.median(albedo) > 0
