"""Artifact families (issue 17 items 1-3): each family drawn from seeds on the virtual stage's
clean frames at 64 x 48 with the full 2048-light grid, through the simulator's sensor model,
found by ingest's detection with the right reason, filled from usable lights only (flare and
glare lights keeping their own frames less the added light), relit within 0.5 dB of the oracle
and analysed within the issue's bounds; the operator's lights file wins; the shipped
photometric-stereo set and clean captures flag no light. The full figures (>= 50 draws per family) are ``bench --only artifacts``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lightstage.capture import manifest as capture
from lightstage.capture import photometric
from lightstage.core.basis import LightBasis
from lightstage.core.colour import LUMINANCE
from lightstage.core.errors import LightstageError
from lightstage.field import artifacts as fa
from lightstage.field.ingest import read_lights_file
from lightstage.plan.local import ingest
from lightstage.field.store import ReflectanceField
from lightstage.simulate import artifacts as sa
from lightstage.simulate.stage import SimulationOptions, simulate
from lightstage_tools.benchmarks import bench_artifacts as bench

#: The seed of each family's test draw (the benchmark's final figures use seeds from 1000).
SEED = 7


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    basis, cams = bench.clean_stage(tmp_path_factory.mktemp("clean"))
    return basis, cams


@pytest.mark.slow
@pytest.mark.parametrize("family", list(sa.FAMILIES))
def test_family_is_found_with_its_reason_and_filled(stage, family):
    basis, cams = stage
    for seed in (SEED,):
        r = bench.one_draw(family, seed, basis, cams[list(sa.FAMILIES).index(family) % len(cams)])
        print(family, seed, {k: v for k, v in r.items() if k != "fp_lights"})
        assert r["fp"] <= 0.01                                       # <= 1% of the lights
        if r["unusable"]:
            assert r["recall"] >= 0.95
            assert r["reasons_ok"] >= 0.8
        if np.isfinite(r["fill"]):
            assert r["fill"] <= 1.05 * r["nearest"] + 1e-9
        # what the flags cost downstream: relit within 0.5 dB of the oracle (the truly
        # unusable lights known) under each lighting, a backlight included; the analysis'
        # normals and albedo against the simulator's
        for key in (k for k in r if k.startswith("relit_")):
            assert r[key] <= 0.5, key
        assert r["normal_deg"] <= 2.0 and r["albedo"] <= 0.05


def test_truth_defines_unusable_by_the_stated_threshold():
    subject = np.zeros((4, 4), bool)
    subject[1:3, 1:3] = True
    t = sa.ArtifactTruth(3, subject)
    ones = np.ones((4, 4, 3))
    for i in range(3):
        t.record(i, ones, ones, None)                        # every light's level is 1
    t.record(0, ones, ones * (1 + 1.5 * sa.UNUSABLE_SHARE), "glare")
    t.record(1, ones, ones * (1 - 0.5 * sa.UNUSABLE_SHARE), "occluder")
    assert t.unusable() == {0: "glare"} and list(t.clean()) == [2]


def test_fill_uses_usable_lights_only_and_reproduces_linear_functions():
    basis = LightBasis.from_grid(64, 32)
    valid = np.ones(len(basis), bool)
    hole = np.flatnonzero(basis.directions @ np.array([0.0, 0.0, 1.0]) > np.cos(np.radians(20)))
    valid[hole] = False
    targets, sources, weights = fa.fill_matrix(basis, valid)
    assert set(targets) == set(hole) and valid[sources].all()
    np.testing.assert_allclose(weights.sum(axis=1), 1, atol=1e-9)
    f = 0.3 + basis.directions @ np.array([0.2, -0.1, 0.5])           # linear in direction
    filled = fa.apply_fill(np.where(valid, f, 99.0)[:, None].repeat(3, 1).copy(),
                           (targets, sources, weights))
    near = fa.apply_fill(np.where(valid, f, 99.0)[:, None].repeat(3, 1).copy(),
                         fa.nearest_fill_matrix(basis, valid))
    err, err_near = (np.abs(x[hole, 0] - f[hole]).max() for x in (filled, near))
    print(f"linear function over a 20-degree hole: spline {err:.2e}, nearest blend {err_near:.2e}")
    assert err < 0.75 * err_near


def _largest_gap_deg(basis, i, pairs):
    """The largest gap (degrees) between the axes of ``pairs`` at light ``i``, as angles
    modulo 180 in a tangent frame of the light (any frame: gaps do not depend on it)."""
    d = basis.directions[i]
    e1 = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    axis = np.array([basis.directions[a] - basis.directions[c] for a, c in pairs])
    theta = np.sort(np.degrees(np.arctan2(axis @ e2, axis @ e1)) % 180)
    return float(np.max(np.diff(np.concatenate([theta, [theta[0] + 180]]))))


def test_pairs_balanced_over_orientations_cross_a_row_near_the_pole():
    """Near the pole of the paper's latitude-longitude grid the lights of a row are several
    times closer than the rows: the nearest opposite pairs all run along the row (and so along
    a band of lights one occluder shadows). Balanced, the first pairs cross it in every
    orientation; both are opposite pairs of the light's neighbours."""
    basis = LightBasis.from_grid(64, 32)
    i = 30 * 64 + 5                                        # two rows above the lower pole
    nearest = fa.opposite_pairs(basis, k=60, max_pairs=24)[i]
    balanced = fa.opposite_pairs(basis, k=60, max_pairs=24, orientations=6)[i]
    assert _largest_gap_deg(basis, i, nearest[:6]) > 120       # all within 60 degrees
    assert _largest_gap_deg(basis, i, balanced[:6]) < 60        # one in each 30 degrees
    assert set(balanced) <= set(fa.opposite_pairs(basis, k=60, max_pairs=10 ** 6)[i])
    for a, c in balanced:                       # on opposite sides of the light
        ta, tc = (basis.directions[x] - basis.directions[i] for x in (a, c))
        assert ta @ tc < 0


def test_lights_file_is_checked(tmp_path):
    good = tmp_path / "lights.json"
    good.write_text(json.dumps({"unusable": {"left": [3]}, "usable": {"*": [5]}}))
    assert read_lights_file(good)["unusable"] == {"left": [3]}
    for text in ("{", json.dumps({"flagged": {}}), json.dumps({"usable": {"left": [-1]}}),
                 json.dumps({"usable": {"left": [2]}, "unusable": {"left": [2]}})):
        bad = tmp_path / "bad.json"
        bad.write_text(text)
        with pytest.raises(LightstageError):
            read_lights_file(bad)


@pytest.mark.slow
def test_operator_choice_wins_and_clean_capture_flags_nothing(tmp_path):
    cap = tmp_path / "cap"
    simulate(SimulationOptions(out=cap, grid=(64, 32), size=(48, 32), artifacts=True,
                               artifact_families=["glare"], seed=21, cameras=[
                                   bench.CAMERAS[0]]))
    truth = json.loads((cap / "truth" / "artifacts.json").read_text())["left"]
    assert (cap / "truth" / "left" / "signal.npy").exists()
    found = ingest(cap, tmp_path / "f1")
    flagged = ReflectanceField.open(found).camera_attrs("left")["flagged"]
    found_bad = {i for k, v in flagged.items() for i in v}
    unusable = {int(i) for i in truth["unusable"]}
    print("unusable", sorted(unusable), "flagged", flagged)
    assert len(unusable & found_bad) >= 0.95 * len(unusable)
    keep = sorted(found_bad)[:1]
    lights = tmp_path / "lights.json"
    lights.write_text(json.dumps({"unusable": {"left": [0, 1]}, "usable": {"*": keep}}))
    from lightstage.plan.options import PlanOptions
    f2 = ingest(cap, tmp_path / "f2", PlanOptions(lights_file=lights).check())
    field = ReflectanceField.open(f2)
    attrs = field.camera_attrs("left")["flagged"]
    valid = field.valid("left")
    assert attrs["operator"] == [0, 1] and not valid[[0, 1]].any()
    assert attrs["operator_usable"] == keep and valid[keep].all()
    # a clean capture at the same size flags no light
    clean = tmp_path / "clean"
    simulate(SimulationOptions(out=clean, grid=(64, 32), size=(48, 32), seed=21,
                               cameras=[bench.CAMERAS[0]]))
    f3 = ReflectanceField.open(ingest(clean, tmp_path / "f3"))
    assert f3.valid("left").all(), f3.camera_attrs("left")["flagged"]


@pytest.mark.slow
def test_clean_capture_at_160_x_120_flags_nothing(tmp_path):
    """A clean capture whose thumbnails are larger than the benchmark's frames (80 x 60): its
    grazing lights' shadows are notches against the pairs that straddle their terminators, and
    no light is flagged (one had been, as an occluder, by a rule for dim rim lights)."""
    from lightstage.field import qa
    cap = tmp_path / "clean"
    simulate(SimulationOptions(out=cap, grid=(64, 32), size=(160, 120), seed=1701,
                               cameras=[bench.CAMERAS[0]]))
    result = qa.from_capture(cap, threads=2, show_progress=False)
    for cam in result.cameras:
        assert cam.valid.all(), cam.flagged


def test_shipped_photometric_set_flags_nothing(tmp_path):
    seitz = Path(photometric.__file__).parents[1] / "data" / "multilight" / "seitz"
    pset = photometric.find_set(seitz / "buddha")
    out = photometric.import_set(pset, tmp_path / "buddha")
    f = ReflectanceField.open(ingest(capture.load(out).root, tmp_path / "buddha.field"))
    for name in f.cameras:
        assert f.valid(name).all(), f.camera_attrs(name)["flagged"]


def _blob_stage(seed):
    """Frames ``(n, 24, 32, 3)`` of a sphere-like subject lit by a clamped cosine (its
    normals point toward the viewer, tilted across it), a dark background, and a seeded smooth
    blob of added light on some lights; the clean frames and the added lights."""
    rng = np.random.default_rng(seed)
    basis = LightBasis.from_grid(16, 8)
    H, W = 24, 32
    yy, xx = np.mgrid[0:H, 0:W]
    u, v = (xx - W / 2) / (0.35 * W), (yy - H / 2) / (0.45 * H)
    subject = u ** 2 + v ** 2 < 1
    normal = np.stack([u, -v, np.sqrt(np.clip(1 - u ** 2 - v ** 2, 0, 1))], -1)
    shade = np.clip(normal @ basis.directions.T, 0, None) * subject[..., None]    # (H, W, n)
    clean = (shade.transpose(2, 0, 1)[..., None] * rng.uniform(0.3, 0.8, 3)).astype(np.float32)
    added = np.flatnonzero(basis.directions @ np.array([0.0, 0.0, -1.0]) > 0.8)
    cx, cy, r = rng.uniform(8, 24), rng.uniform(6, 18), rng.uniform(3, 8)
    blob = np.exp(-0.5 * ((xx - cx) ** 2 + (yy - cy) ** 2) / r ** 2).astype(np.float32)
    frames = clean.copy()
    frames[added] += rng.uniform(0.05, 0.3) * blob[None, ..., None]
    return basis, frames, clean, subject, added


def test_added_light_is_taken_off_its_own_frame():
    """A smooth blob of added light on the lights behind a subject is estimated from the pixels
    whose clean value is known (the background; the subject where the light is behind it) and
    taken off: the lights keep their own frames, closer to the truth than the fill."""
    for seed in range(3):
        basis, frames, clean, subject, added = _blob_stage(seed)
        valid = np.ones(len(basis), bool)
        valid[added] = False
        raw = np.ascontiguousarray(frames.transpose(1, 2, 0, 3))
        fill = fa.fill_matrix(basis, valid)
        filled_only = fa.apply_fill(raw.copy(), fill)
        est = fa.estimate_added(frames, basis, added, valid, subject)
        block = fa.fill_tile(raw.copy(), fill, est)
        truth = clean.transpose(1, 2, 0, 3)[:, :, added]
        err, err_fill, err_raw = (float(np.sqrt(np.mean((x[:, :, added] - truth) ** 2)))
                                  for x in (block, filled_only, raw))
        print(f"seed {seed}: RMS against the clean frames: added light taken off {err:.4f}, "
              f"filled {err_fill:.4f}, as read {err_raw:.4f}")
        assert err < 0.6 * err_raw and err < 0.85 * err_fill
        # where the clean value is known (the background; the subject where the light is
        # behind it), it is given back
        normal = fa.first_moment_normals(
            (frames @ LUMINANCE.astype(np.float32))[:, subject], basis.directions, valid)
        behind = np.zeros((len(added),) + subject.shape, bool)
        behind[:, subject] = (normal @ basis.directions[added].T < -fa.BEHIND_COS).T
        known = (~subject[None] | behind).transpose(1, 2, 0)
        assert known[subject].mean() > 0.3
        assert np.abs(block[:, :, added] - truth)[known].max() <= 1e-6
        # no light that was not flagged added changes
        np.testing.assert_array_equal(block[:, :, valid],
                                      frames.transpose(1, 2, 0, 3)[:, :, valid])


def test_added_light_is_the_same_tile_by_tile():
    """The estimate is held at thumbnail size and read bilinearly per tile: any tiling of the
    frame gives the same pixels as the whole frame at once."""
    basis, frames, _, subject, added = _blob_stage(5)
    thumbs = frames.reshape(len(frames), 12, 2, 16, 2, 3).mean(axis=(2, 4))
    valid = np.ones(len(basis), bool)
    valid[added] = False
    est = fa.estimate_added(thumbs, basis, added, valid, None, factor=2)
    whole = est.at(0, 24, 0, 32)
    assert whole.shape == (len(added), 24, 32, 3)
    for y0, y1, x0, x1 in ((0, 8, 0, 8), (5, 24, 9, 31), (16, 24, 24, 32)):
        np.testing.assert_array_equal(est.at(y0, y1, x0, x1), whole[:, y0:y1, x0:x1])
