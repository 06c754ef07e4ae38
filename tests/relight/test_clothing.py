"""Clothing colour changed after the capture (section 3.4, fig. 7), against simulated captures
in that colour: white minus black gives the indirect light, tinted and added to black."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lightstage.relight import environment
from lightstage.core import imageio, sphere
from lightstage.core.basis import LightBasis
from lightstage.relight.clothing import ClothingRelightable, make_clothing_field
from lightstage.core.errors import LightstageError
from lightstage.field.store import ReflectanceField
from lightstage.plan import ingest
from lightstage.core.metrics import psnr
from lightstage.relight.lighting import FieldRelightable
from lightstage.render.relight_job import open_relightable
from lightstage.relight.weighted_sum import eq4_weights
from lightstage.simulate.render import sample_camera, shade
from lightstage.simulate.scene import HEAD, TORSO, Scene, SceneDescription
from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera, simulate

WHITE, BLACK = (0.85, 0.85, 0.85), (0.03, 0.03, 0.03)
TINT = (0.75, 0.28, 0.08)          # an orange costume


def sky(width=128, height=64):
    """A smooth sky with light from below too, so the cloth is lit from many sides."""
    d = sphere.latlong_directions(width, height)
    L = 0.5 + 0.4 * d[..., 1:2] + 0.3 * d[..., 0:1] + 0.25 * d[..., 2:3]
    return np.clip(L * np.array([1.0, 0.95, 0.9]), 0.05, None).astype(np.float32)


def options(out, clothing):
    # low enough to see the chest and the underside of the chin
    return SimulationOptions(out=out, grid=(16, 8), size=(80, 80), clothing=clothing,
                             cameras=[CameraPlacement("left", -30, -10)], field_height=0.5,
                             target=(0.0, -0.12, 0.02), cloth_bounce=64)


@pytest.fixture(scope="module")
def fields(tmp_path_factory):
    root = tmp_path_factory.mktemp("clothing")
    out = {}
    for name, albedo in (("white", WHITE), ("black", BLACK), ("tint", TINT)):
        cap = simulate(options(root / f"cap_{name}", albedo))
        out[name] = (cap, ingest(cap, root / f"field_{name}"))
    out["clothing"] = make_clothing_field(out["white"][1], out["black"][1], root / "clothing",
                                          WHITE, BLACK)
    return out


def masks(cap):
    head = imageio.read_image(cap / "truth" / "left" / "mask.exr")[0][..., 0] > 0
    subject = imageio.read_image(cap / "truth" / "left" / "subject_mask.exr")[0][..., 0] > 0
    return head, subject


def basis_of(field_path):
    return ReflectanceField.open(field_path).basis


def weights_for(basis):
    return eq4_weights(basis, environment.project(environment.from_array(sky()), basis))


def test_indirect_light_is_one_bounce_linear_in_the_cloth_albedo():
    """The simulator's cloth bounce: zero for black-body cloth, exactly proportional to the
    cloth albedo, only on the head, and strong under the chin."""
    cam = make_camera(CameraPlacement("left", -30, -10), options(None, None))
    basis = LightBasis.from_grid(16, 8)
    parts = {}
    for albedo in ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), TINT):
        scene = Scene(SceneDescription(cloth_albedo=albedo, cloth_bounce=64))
        s = sample_camera(scene, cam)
        d, _ = shade(scene, s, basis.directions)
        parts[albedo] = (d, s)
    d0, s = parts[(0.0, 0.0, 0.0)]
    d1, _ = parts[(1.0, 1.0, 1.0)]
    dt, _ = parts[TINT]
    indirect = d1 - d0
    # the torso's own radiance is linear in its albedo too, so compare head and torso apart
    head, torso = s.part == HEAD, s.part == TORSO
    assert head.any() and torso.any()
    np.testing.assert_allclose((dt - d0)[head], indirect[head] * np.asarray(TINT), atol=2e-7)
    np.testing.assert_allclose(d0[torso], 0.0, atol=0)     # black cloth reflects nothing
    # the light the white cloth throws on the face under a uniform environment of radiance 1
    w = basis.solid_angles[None, :, None]
    direct = (d0 * w).sum(axis=1)[head].mean(axis=-1)
    extra = (indirect * w).sum(axis=1)[head].mean(axis=-1)
    share = extra / np.maximum(direct, 1e-9)
    print(f"indirect / direct light on the face, white cloth: median {np.median(share):.3f}, "
          f"99th percentile {np.percentile(share, 99):.3f}")
    assert np.all(extra >= 0)
    assert np.percentile(share, 99) > 0.05          # under the chin and jaw
    low = s.normals[head][:, 1] < -0.5              # facing down, toward the chest
    assert share[low].mean() > 4 * share[~low].mean()


def test_tinted_clothing_matches_a_capture_in_that_colour(fields):
    """White minus black, tinted orange and added to black, relit: the same image as a
    capture in orange clothing, ingested and relit the same way."""
    cap, tint_field = fields["tint"]
    head, subject = masks(cap)
    target = FieldRelightable(tint_field)
    w = weights_for(target.basis)
    truth = target.relight("left", w)[0]
    tinted = ClothingRelightable(fields["clothing"], clothing_color=TINT).relight("left", w)[0]
    black = FieldRelightable(fields["black"][1]).relight("left", w)[0]
    face, whole = psnr(tinted, truth, head), psnr(tinted, truth, subject)
    as_black = psnr(black, truth, head)
    print(f"tinted clothing vs capture in that colour: {face:.1f} dB over the face, "
          f"{whole:.1f} dB over head and torso (black clothing as captured: {as_black:.1f} dB "
          "over the face)")
    assert face >= 40 and whole >= 40
    assert as_black < face - 15                     # the indirect light is not negligible


def test_default_colour_is_the_black_capture_and_white_comes_back(fields):
    w = weights_for(basis_of(fields["black"][1]))
    black = FieldRelightable(fields["black"][1]).relight("left", w)[0]
    white = FieldRelightable(fields["white"][1]).relight("left", w)[0]
    clothing = fields["clothing"]
    np.testing.assert_allclose(ClothingRelightable(clothing).relight("left", w)[0], black,
                               atol=1e-6)
    again = ClothingRelightable(clothing, clothing_color=WHITE).relight("left", w)[0]
    np.testing.assert_allclose(again, white, atol=1e-5, rtol=1e-4)
    assert isinstance(open_relightable(clothing, clothing_color=TINT), ClothingRelightable)


def test_bad_clothing_inputs(fields, tmp_path, small_capture):
    white, black = fields["white"][1], fields["black"][1]
    with pytest.raises(LightstageError, match="must exceed"):
        make_clothing_field(white, black, tmp_path / "c", BLACK, WHITE)
    other = ingest(small_capture, tmp_path / "other")
    with pytest.raises(LightstageError, match="lights differ|cameras"):
        make_clothing_field(other, black, tmp_path / "c")
    assert not (tmp_path / "c").exists()
    with pytest.raises(LightstageError, match="clothing"):
        FieldRelightable(black, clothing_color=TINT)
    with pytest.raises(LightstageError, match="not a clothing field"):
        ClothingRelightable(black)


def test_cli_clothing_then_relight(fields, tmp_path):
    env = tmp_path / "sky.exr"
    imageio.write_image(env, sky())
    cli = [sys.executable, "-m", "lightstage_tools.cli"]
    field = tmp_path / "clothing"
    r = subprocess.run(cli + ["clothing", str(fields["white"][1]), str(fields["black"][1]),
                              "--out", str(field), "--white-albedo", "0.85",
                              "--black-albedo", "0.03,0.03,0.03"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "orange.exr"
    r = subprocess.run(cli + ["relight", str(field), "--env", str(env), "--out", str(out),
                              "--clothing-color", ",".join(map(str, TINT))],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    written = imageio.read_image(out)[0]
    w = weights_for(basis_of(field))
    expected = ClothingRelightable(field, clothing_color=TINT).relight("left", w)[0]
    np.testing.assert_allclose(written, expected, atol=1e-5, rtol=1e-4)
    r = subprocess.run(cli + ["relight", str(fields["black"][1]), "--env", str(env), "--out",
                              str(tmp_path / "x.exr"), "--clothing-color", "1,0,0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "lightstage clothing" in r.stderr
