"""Artifact families (issue 17 items 1-3): detection recall and false positives, and the error
of the filled lights against the truth, per family over many seeded draws at 64 x 48 with the
paper's full 64 x 32 = 2048-light grid.

Each draw: one family drawn from its seed (simulate.artifacts.draw_family) on the clean frames
of the virtual stage (rendered once per camera), through the simulator's own sensor model
(simulate.artifacts.degrade: flat field, black level, noise, clipping, exposure passes), then
decoded in memory as ingest decodes (dark frame subtracted, flat field and exposure divided,
unclipped passes merged, declared LED intensity divided out; the 16-bit quantisation and the
lens distortion are left out) and given to ingest's own detection and fill
(field.artifacts.detect, fill_matrix). At 64 x 48 the thumbnails ingest detects on are the
frames themselves.

Figures: recall over the truly unusable lights (truth: artifact energy over the subject >= 2%
of the median light's level), false positives over the clean lights (< 0.5%) as a share of all
2048 lights, and the RMS error over the subject of the filled lights against the clean truth,
as a share of the median light's level, for the spline fill and the nearest-neighbour blend of
earlier versions on the same flagged lights: the median and the worst 5% of draws.

Then what the flags cost downstream, against the **oracle** (the truly unusable lights known,
filled the same way; the noise floor is not removed in either, see the noise-floor table):
the relit PSNR over the subject against the clean frames relit, under the two shipped
environments and a strong backlight (a 5-degree sun on the camera's axis behind the subject,
where the flare clusters are, over a sky at 2% of its radiance), as dB below the oracle's;
and the analysis (:func:`lightstage.analysis.analyze_functions` with the flagged lights
invalid) of the head's pixels lit by at least 5% of the lights: the mean normal error in
degrees, the median relative error of the albedo's luminance against the simulator's, and the
Spearman rank correlation of the per-pixel confidence with minus the true normal error.

``LIGHTSTAGE_BENCH_ARTIFACT_DRAWS`` (default 50) and ``LIGHTSTAGE_BENCH_ARTIFACT_SEED`` (the
first seed, default 9000: the README's table; seeds 0-115, 2000-2079, 3000-3049, 6100-6109
and 8000-8049 were used while developing, 1000-1049, 3000-3049 and 7000-7049 gave the tables
before it) set the draws.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from importlib import resources

import numpy as np
from scipy.stats import spearmanr

from lightstage.analysis import analyze_functions
from lightstage.core.colour import LUMINANCE
from lightstage.core.metrics import angular_error_deg, psnr
from lightstage.core.sphere import normalize
from lightstage.field import artifacts as fa
from lightstage.relight import environment
from lightstage.simulate import artifacts as sa
from lightstage.simulate.render import sample_camera
from lightstage.simulate.scene import HEAD, Scene
from lightstage.simulate.stage import (CameraPlacement, SimulationOptions, make_basis,
                                       make_camera, scene_description)
from lightstage.simulate.truth import render_frames

SIZE = (64, 48)
CAMERAS = (CameraPlacement("left", -30.0), CameraPlacement("right", 30.0))
#: The shipped environments the relit figures are under, besides the backlight.
ENVIRONMENTS = ("royal_esplanade_1k.hdr", "venice_sunset_1k.hdr")
#: The backlight: a sun of this radius (degrees) on the camera's axis behind the subject, over
#: a sky at this share of the sun's radiance.
BACKLIGHT_DEG, BACKLIGHT_SKY = 5.0, 0.02
#: Head pixels lit by less than this share of the lights are left out of the analysis figures.
MIN_LIT_SHARE = 0.05


@dataclass
class View:
    """One camera of the clean stage: its clean frames ``(n, H, W, 3)``, the subject mask,
    the light maps times solid angles ``(name, (n, 3))`` the relit figures use, and the
    simulator's truth at the subject's pixels in mask order (normals, albedo, views, head)."""

    camera: object
    clean: np.ndarray
    subject: np.ndarray
    lightings: list
    normals: np.ndarray
    albedo: np.ndarray
    views: np.ndarray
    head: np.ndarray


def lightings(basis, camera):
    """``[(name, Lbar * dOmega (n, 3))]``: the shipped environments and the backlight."""
    out = []
    for name in ENVIRONMENTS:
        env = environment.load(str(resources.files("lightstage") / "data" / "envmaps" / name))
        out.append((name.split("_1k")[0], environment.project(env, basis)
                    * basis.solid_angles[:, None]))
    behind = -normalize(camera.centre)
    sun = basis.directions @ behind >= np.cos(np.radians(BACKLIGHT_DEG))
    sun[np.argmax(basis.directions @ behind)] = True
    L = np.full((len(basis), 3), BACKLIGHT_SKY)
    L[sun] = 1.0
    out.append(("backlight", L * basis.solid_angles[:, None]))
    return out


def clean_stage(work):
    """The light basis and a :class:`View` of each camera, its clean frames rendered once."""
    opts = SimulationOptions(out=work / "unused", size=SIZE)
    basis = make_basis(opts)
    scene = Scene(scene_description(opts))
    out = []
    for p in CAMERAS:
        cam = make_camera(p, opts)
        cache = work / f"clean_{p.name}_{SIZE[0]}x{SIZE[1]}.npy"
        if cache.exists():
            frames = np.load(cache)
        else:
            frames = render_frames(scene, cam, basis, np.arange(len(basis)))
            np.save(cache, frames)
        sample = sample_camera(scene, cam)
        subject = sample.to_image(np.ones(len(sample), np.float32)).reshape(SIZE[::-1]) > 0
        order = np.argsort(sample.pixel)                       # the mask's row-major order
        out.append(View(cam, frames, subject, lightings(basis, cam), sample.normals[order],
                        sample.material.albedo[order], sample.views[order],
                        sample.part[order] == HEAD))
    return basis, out


def one_draw(family, seed, basis, view):
    """Detection and fill of one seeded draw; returns a dict of figures."""
    cam, clean, subject = view.camera, view.clean, view.subject
    rng = np.random.default_rng(seed)
    n = len(basis)
    stops = [0.0]
    gain = 3.0
    draw_stops = sa.draw_family(family, basis, cam, np.random.default_rng(seed)).stops
    if draw_stops:
        stops, gain = sorted(draw_stops, reverse=True), 6.0
    arts = sa.camera_artifacts(basis, cam, rng, gain, [family])
    arts.set_subject(subject, n)
    intensity = sa.light_intensity(n, rng)
    color = np.ones(3)
    dark = arts.dark if arts.dark_declared else 0.0
    frames = np.zeros_like(clean)
    for i in range(n):
        total = np.zeros(clean.shape[1:])
        weight = np.zeros(clean.shape[1:3] + (1,))
        shortest = None
        for stop, values in sa.degrade(cam, i, clean[i], color, intensity[i], arts, stops, rng):
            est = (values - dark) / arts.flat[..., None] / 2.0 ** stop
            ok = ~np.any(values >= 1.0, axis=-1, keepdims=True)
            total += ok * 2.0 ** stop * est
            weight += ok * 2.0 ** stop
            if shortest is None or stop < shortest[0]:
                shortest = (stop, est)
        merged = total / np.maximum(weight, 1e-30)
        none = weight[..., 0] == 0
        merged[none] = shortest[1][none]
        frames[i] = merged / intensity[i]
    truth = arts.truth
    unusable = np.array(sorted(truth.unusable()), int)
    clean_set = truth.clean()
    t0 = time.perf_counter()
    found = fa.detect(frames, basis, np.zeros(n, bool), subject)
    seconds = time.perf_counter() - t0
    flagged = np.zeros(n, bool)
    for v in found.values():
        flagged[v] = True
    res = {"unusable": len(unusable), "seconds": seconds,
           "recall": float(flagged[unusable].mean()) if len(unusable) else np.nan,
           "fp": float(np.count_nonzero(flagged[clean_set])) / n,
           "reasons_ok": _reasons_ok(found, truth.unusable()),
           "fp_lights": {k: sorted(set(v.tolist()) & set(clean_set.tolist()))
                         for k, v in found.items()}}
    if os.environ.get("LIGHTSTAGE_BENCH_ARTIFACT_DEBUG"):
        missed = sorted(set(unusable.tolist()) - set(np.flatnonzero(flagged).tolist()))
        print(family, seed, "missed", [(i, truth.unusable()[i], round(truth.energy[i] / truth.reference, 3)) for i in missed],
              "fp", res["fp_lights"])
    level = truth.reference
    F = frames[:, subject].transpose(1, 0, 2).copy()                  # (P, n, 3)
    C = clean[:, subject].transpose(1, 0, 2)
    added = fa.added_lights(found)
    oracle = np.zeros(n, bool)
    oracle[unusable] = True
    additive = np.array([i for i, why in truth.unusable().items()
                         if set(why.split("+")) <= {"flare", "glare"}], int)
    ours = ingest_fill(frames, basis, ~flagged, added, subject)
    best = ingest_fill(frames, basis, ~oracle, additive, subject)
    for name, filled in (("fill", ours),
                         ("sectors", fa.apply_fill(F.copy(), fa.fill_matrix(basis, ~flagged,
                                                                           spline=False))),
                         ("nearest", fa.apply_fill(F.copy(), fa.nearest_fill_matrix(
                             basis, ~flagged)))):
        targets = np.flatnonzero(flagged)
        if len(targets) == 0:
            res[name] = np.nan
            continue
        err = (filled[:, targets] - C[:, targets]) @ LUMINANCE
        # relative to the truth's RMS over those lights, or the median light's level where
        # the filled lights are dark (a relative error of nothing is meaningless)
        res[name] = float(np.sqrt(np.mean(err ** 2) / max(np.mean((C[:, targets] @ LUMINANCE)
                                                                  ** 2), level ** 2)))
    res.update(downstream(ours, best, F, C, flagged, basis, view))
    return res


def ingest_fill(frames, basis, valid, added, subject):
    """The subject's functions ``(P, n, 3)`` as ingest leaves them (field.ingest's
    assemble_tile on the whole frame as one tile): the lights not ``valid`` filled from usable
    ones, then the ``added`` ones (flare, glare) given back their own frames less the added
    light estimated from the thumbnails (here the frames themselves)."""
    block = np.ascontiguousarray(frames.transpose(1, 2, 0, 3))
    fa.fill_tile(block, fa.fill_matrix(basis, valid),
                 fa.estimate_added(frames, basis, added, valid, subject))
    return block[subject]


def downstream(ours, best, F, C, flagged, basis, view) -> dict:
    """The relit dB below the oracle per lighting, and the analysis' normal and albedo errors,
    of a draw's subject functions (``F (P, n, 3)`` as read, ``C`` clean; ``ours`` and the
    oracle's ``best`` as ingest fills them) with ``flagged`` lights unusable."""
    out = {}
    for name, L in view.lightings:
        truth = np.einsum("pnc,nc->pc", C, L)
        out["relit_" + name] = (psnr(np.einsum("pnc,nc->pc", best, L), truth)
                                - psnr(np.einsum("pnc,nc->pc", ours, L), truth))
    keep = view.head & ((C @ LUMINANCE > 0).mean(axis=1) >= MIN_LIT_SHARE)
    res = analyze_functions(F[keep], basis, view.views[keep], valid=~flagged)
    err = angular_error_deg(res.normal, view.normals[keep])
    out["normal_deg"] = float(err.mean())
    out["spearman"] = float(spearmanr(res.confidence, -err).correlation)
    out["albedo"] = float(np.median(np.abs(res.albedo @ LUMINANCE
                                           / (view.albedo[keep] @ LUMINANCE) - 1)))
    return out


def _reasons_ok(found, truth_reasons) -> float:
    """Share of the truly unusable lights found that were given the true reason."""
    given = {int(i): k for k, v in found.items() for i in v}
    hits = [i for i in truth_reasons if i in given]
    if not hits:
        return np.nan
    return float(np.mean([given[i] in truth_reasons[i].split("+") for i in hits]))


def _stats(values):
    v = np.asarray([x for x in values if np.isfinite(x)])
    if len(v) == 0:
        return np.nan, np.nan, 0
    return float(np.median(v)), v, len(v)


def run(work, report, families=None, draws=None, first_seed=None):
    draws = draws or int(os.environ.get("LIGHTSTAGE_BENCH_ARTIFACT_DRAWS", 50))
    first_seed = first_seed if first_seed is not None else int(
        os.environ.get("LIGHTSTAGE_BENCH_ARTIFACT_SEED", 9000))
    basis, cams = clean_stage(work)
    for family in families or list(sa.FAMILIES):
        rows = []
        for k in range(draws):
            rows.append(one_draw(family, first_seed + k, basis, cams[k % len(cams)]))
        tag = f"{family} ({draws} draws, seeds {first_seed}-{first_seed + draws - 1})"
        rec = [r["recall"] for r in rows]
        med, v, m = _stats(rec)
        if m:
            report.add(f"{tag}: recall median", med)
            report.add(f"  recall worst 5% (5th percentile)", float(np.percentile(v, 5)))
            report.add(f"  draws with unusable lights / mean count", f"{m} / "
                       f"{np.mean([r['unusable'] for r in rows]):.1f}")
            _, rv, rm = _stats([r["reasons_ok"] for r in rows])
            if rm:
                report.add(f"  right reason (mean share of lights found)", float(np.mean(rv)))
        else:
            report.add(f"{tag}: no unusable lights in truth", "-")
        fp = np.array([r["fp"] for r in rows])
        report.add(f"  false positives median (share of {len(basis)} lights)",
                   float(np.median(fp)))
        report.add(f"  false positives worst 5% (95th percentile)", float(np.percentile(fp, 95)))
        for name, label in (("fill", "spline fill"), ("sectors", "sector blend"),
                            ("nearest", "nearest blend")):
            med, v, m = _stats([r[name] for r in rows])
            if m:
                report.add(f"  {label} relative RMS error: median", med)
                report.add(f"  {label}: worst 5% (95th percentile)", float(np.percentile(v, 95)))
        for name, _ in cams[0].lightings:
            d = np.array([r["relit_" + name] for r in rows])
            report.add(f"  relit under {name}, dB below the oracle: median / worst 5%",
                       f"{np.median(d):.3f} / {np.percentile(d, 95):.3f}")
            report.add(f"    draws within 0.5 dB of the oracle", float(np.mean(d <= 0.5)))
        for key, label, limit in (("normal_deg", "normal error, mean deg", 2.0),
                                  ("albedo", "albedo luminance error, median", 0.05),
                                  ("spearman", "Spearman(confidence, -normal error)", None)):
            for c, view in enumerate(cams):
                v = np.array([r[key] for k, r in enumerate(rows) if k % len(cams) == c])
                if limit is None:       # larger is better
                    report.add(f"  {view.camera.name}: {label}: median / worst 5% / draws "
                               f">= 0.5", f"{np.median(v):.3f} / {np.percentile(v, 5):.3f} / "
                               f"{np.mean(v >= 0.5):.2f}")
                    continue
                report.add(f"  {view.camera.name}: {label}: median / worst 5% / draws within "
                           f"{limit:g}", f"{np.median(v):.4f} / {np.percentile(v, 95):.4f} / "
                           f"{np.mean(v <= limit):.2f}")
        report.add("  detect seconds per draw (median)",
                   float(np.median([r["seconds"] for r in rows])), "s")


if __name__ == "__main__":
    import sys
    from pathlib import Path
    from lightstage_tools.bench import Report
    fams = sys.argv[1].split(",") if len(sys.argv) > 1 else None
    nd = int(sys.argv[2]) if len(sys.argv) > 2 else 6
    seed = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    w = Path("out/bench/artifacts")
    w.mkdir(parents=True, exist_ok=True)
    run(w, Report(), fams, nd, seed)
