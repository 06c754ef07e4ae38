"""Capture QA: what an operator checks while the subject is still on the stage (issue 17 item 6).

:func:`from_capture` decodes every frame of every camera into a thumbnail (the frames through
:class:`~lightstage.field.decode.FrameDecoder`, block-averaged as the ingest's thumbnails are,
nothing written), and runs the ingest's own decision on them
(:func:`lightstage.field.ingest.unusable_lights`: declared lights plus what
:mod:`lightstage.field.artifacts` detects, each with its reason); :func:`from_field` reads the
same from a field the ingest wrote (what it decided, recorded in the field). Either gives a
:class:`CaptureQA`, which :func:`write_report` writes as a folder (through
:mod:`lightstage.core.writer`: aside, swapped in whole, never over what is not ours)::

    index.html            the page: every section below
    contact_sheet.png     five telling frames per camera with their light maps (fig. 5)
    lights_<camera>.png   the light map, flagged lights coloured by reason
    report.json           every figure of the page

The page shows per camera: the flagged lights on the light map and one row per flagged light
naming it and its reasons; clipping (the subject's saturated share, frames at code 0) and the
noise floor (:mod:`lightstage.field.noise_floor`) per exposure pass; the LED intensity spread
the manifest declares; the lights filled for relighting and from which.
"""

from __future__ import annotations

import html
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import cv2
import numpy as np

from lightstage.capture import manifest as capmod
from lightstage.capture.manifest import Capture
from lightstage.core import pictures, writer
from lightstage.core.basis import LightBasis
from lightstage.core.colour import LUMINANCE
from lightstage.core.errors import FieldError
from lightstage.core.imageio import write_png
from lightstage.core.log import get_logger, progress
from lightstage.core.sphere import angles
from lightstage.field import artifacts, ingest
from lightstage.field.decode import FrameDecoder
from lightstage.field.store import ReflectanceField

log = get_logger(__name__)

#: The report folder's writer kind and format.
KIND = "qa-report"
FORMAT = 1
#: Lights whose passes are measured for a report made from a field (every light from a capture).
FIELD_SAMPLE_LIGHTS = 64
#: Subject tiles of a field read to measure the LEDs' residual spread (a report from a field).
FIELD_SAMPLE_TILES = 16
#: Light-map colours per reason (others: :data:`OTHER_COLOUR`); usable lights are grey.
REASON_COLOURS = {"declared": (0.55, 0.25, 0.95), "dead": (0.1, 0.1, 0.1),
                  "flare": (1.0, 0.85, 0.1), "glare": (1.0, 0.5, 0.0),
                  "occluder": (0.1, 0.6, 1.0), "bar": (0.1, 0.6, 1.0),
                  "operator": (1.0, 0.2, 0.6)}
OTHER_COLOUR = (1.0, 0.0, 0.0)
USABLE_COLOUR = (0.3, 0.3, 0.3)


@dataclass
class CameraQA:
    """One camera's QA figures."""

    camera: str
    flagged: dict                      # reason -> sorted light indices
    valid: np.ndarray                  # (n,) bool: usable for analysis
    sheet: dict                        # light -> frame (H, W, 3), for the contact sheet
    passes: list                       # per pass: dict of stop, lights, clipping figures
    noise: dict | None                 # NoiseFloor.summary(), None for float frames
    clipped_every_pass: int | None     # pixels clipped in every pass (None: not counted)
    filled: list                       # (light, [source lights], [weights])
    model: object = None               # the Camera (its azimuth centres the light map)
    led_residual: dict | None = None   # measured_spread() of the calibrated frames

    def reasons(self) -> dict[int, list[str]]:
        """light -> its reasons, for every flagged light."""
        out: dict[int, list[str]] = {}
        for reason, lights in self.flagged.items():
            for light in lights:
                out.setdefault(int(light), []).append(str(reason))
        return dict(sorted(out.items()))


@dataclass
class CaptureQA:
    """A capture's QA figures (:func:`from_capture` or :func:`from_field`)."""

    subject: str
    source: str                        # "thumbnails" or "field"
    basis: LightBasis
    exposures: list                    # the pass stops
    intensity: np.ndarray              # (n, 3) the declared LED output
    cameras: list = dc_field(default_factory=list)

    def intensity_spread(self) -> dict:
        """The declared per-light intensity: per channel min, median, max and relative
        standard deviation, and of the luminance."""
        lum = self.intensity @ LUMINANCE
        rows = {"R": self.intensity[:, 0], "G": self.intensity[:, 1],
                "B": self.intensity[:, 2], "luminance": lum}
        return {k: {"min": float(v.min()), "median": float(np.median(v)),
                    "max": float(v.max()),
                    "relative_sd": float(np.std(v) / max(np.mean(v), 1e-30))}
                for k, v in rows.items()}


def _pass_figures(decoder: FrameDecoder, measured: str) -> list[dict]:
    out = []
    for stop in sorted(decoder.pass_stats, reverse=True):
        stats = np.array([(s, z) for _, s, z in decoder.pass_stats[stop]])
        lights = [light for light, _, _ in decoder.pass_stats[stop]]
        sat = stats[:, 0]
        out.append({"stop": float(stop), "lights_measured": len(lights), "measured": measured,
                    "saturated_subject_mean": float(sat.mean()),
                    "saturated_subject_max": float(sat.max()),
                    "saturated_subject_worst_light": int(lights[int(np.argmax(sat))]),
                    "lights_over_warning": int(np.count_nonzero(
                        sat > capmod.SATURATION_WARN_FRACTION)),
                    "share_at_code_zero_mean": float(stats[:, 1].mean())})
    return out


def measured_spread(means: np.ndarray, basis: LightBasis, valid: np.ndarray, k: int = 8) -> dict:
    """What is left of the LEDs' spread after the declared calibration, measured on the
    calibrated frames: each usable lit light's mean over the subject ``means (n, 3)`` against
    the mean of its ``k`` nearest usable neighbours (the clean value varies smoothly over the
    sphere). Per channel the robust (1.4826 MAD) relative spread of ``m_i / prediction``, and
    the colour spread (B/G and R/G), in which the shading, common to the channels, cancels."""
    nbr, _ = basis.neighbours(min(k, len(basis) - 1))
    lum = means @ LUMINANCE
    use = valid.astype(float)
    w = use[nbr]
    pred = np.einsum("nk,nkc->nc", w, means[nbr]) / np.maximum(w.sum(axis=1), 1)[:, None]
    lit = valid & (w.sum(axis=1) >= 3) & (lum > 0.05 * np.median(lum[valid])) & \
        np.all(pred > 0, axis=1)
    if lit.sum() < 8:
        return {"lights": int(lit.sum())}
    ratio = means[lit] / pred[lit]

    def spread(x):
        return float(1.4826 * np.median(np.abs(x - np.median(x))))

    out = {"lights": int(lit.sum())}
    out.update({c: spread(ratio[:, q]) for q, c in enumerate("RGB")})
    out["B/G"] = spread(ratio[:, 2] / ratio[:, 1])
    out["R/G"] = spread(ratio[:, 0] / ratio[:, 1])
    return out


def _subject_means(frames: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """``(n, 3)`` mean of each frame ``(n, h, w, 3)`` over ``mask`` (all pixels if None)."""
    if mask is None or not mask.any():
        return frames.reshape(len(frames), -1, 3).mean(axis=1)
    return frames[:, mask].mean(axis=1)


def _filled(basis: LightBasis, valid: np.ndarray, flagged: dict) -> list:
    """``[(light, [source lights], [weights])]`` of the lights ingest fills: the unusable ones
    but those that keep their own frames less their added light
    (:func:`lightstage.field.artifacts.added_lights`)."""
    targets, sources, weights = artifacts.fill_except(artifacts.fill_matrix(basis, valid),
                                                      artifacts.added_lights(flagged))
    return [(int(t), [int(s) for s in src], [round(float(w), 4) for w in wts])
            for t, src, wts in zip(targets, sources, weights)]


def from_capture(cap: Capture | str | Path, threads: int = 1, detect: bool = True,
                 show_progress: bool = True) -> CaptureQA:
    """QA of a capture from its frames' thumbnails alone (no field is written)."""
    cap = cap if isinstance(cap, Capture) else capmod.load(cap)
    cap.check_frames_exist()
    qa = CaptureQA(cap.subject, "thumbnails", cap.basis, [e.stop for e in cap.exposures],
                   np.asarray(cap.intensity, np.float64))
    for spec in cap.cameras:
        layout = ingest.camera_layout(cap, spec, 64, cap.root)      # no scratch is made
        decoder = FrameDecoder(cap, spec)
        th, tw = layout.thumb_shape
        thumbs = np.zeros((cap.n_lights, th, tw, 3), np.float32)
        wanted = set(pictures.contact_sheet_lights(cap.basis, spec.camera))
        sheet = {}

        def decode(i):
            frame = decoder.frame(i)
            thumbs[i] = ingest._block_mean(frame, layout.thumb_factor)
            if i in wanted:
                sheet[i] = frame

        decoder.noise_floor                                          # once, before the threads
        with ThreadPoolExecutor(max(1, threads)) as pool:
            jobs = pool.map(decode, range(cap.n_lights))
            if show_progress:
                jobs = progress(jobs, total=cap.n_lights, desc=f"qa {spec.name}", unit="frame")
            list(jobs)
        flagged, valid = ingest.unusable_lights(layout, cap, thumbs, decoder.mask, detect)
        floor = decoder.noise_floor
        thumb_mask = ingest.thumbnail_mask(layout, decoder.mask)
        qa.cameras.append(CameraQA(
            spec.name, {k: sorted(int(v) for v in vs) for k, vs in flagged.items()}, valid,
            sheet, _pass_figures(decoder, "every light"),
            None if floor is None else floor.summary(),
            decoder.clipped_pixels if len(cap.exposures) > 1 else None,
            _filled(cap.basis, valid, flagged), spec.camera,
            measured_spread(_subject_means(thumbs, thumb_mask), cap.basis, valid)))
    return qa


def capture_of(field: ReflectanceField) -> Path:
    """The capture a field was ingested from (its provenance, relative to the field)."""
    rel = (field.attrs.get("provenance") or {}).get("capture")
    if rel is None:
        raise FieldError(field.path, "the field does not record its capture")
    return (Path(field.path) / rel).resolve()


def from_field(field_path, capture=None) -> CaptureQA:
    """QA of what an ingest decided (the flagged lights and why, the fills), from the field it
    wrote; clipping and the noise floor measured on the capture's frames of
    :data:`FIELD_SAMPLE_LIGHTS` lights spread over the set."""
    field = ReflectanceField.open(field_path)
    cap = capmod.load(capture or capture_of(field))
    qa = CaptureQA(cap.subject, "field", field.basis, [e.stop for e in cap.exposures],
                   np.asarray(cap.intensity, np.float64))
    n = len(field.basis)
    sample = np.unique(np.linspace(0, n - 1, min(n, FIELD_SAMPLE_LIGHTS)).astype(int))
    for name in field.cameras:
        spec = cap.camera(name)
        attrs = field.camera_attrs(name)
        valid = field.valid(name)
        wanted = pictures.contact_sheet_lights(field.basis, field.camera(name))
        sheet = {}
        cam = field.camera(name)
        for light in wanted:
            img = np.zeros((cam.height, cam.width, 3), np.float32)
            for tile in field.tiles(name):
                img[tile.y0:tile.y1, tile.x0:tile.x1] = field.read_tile(name, tile)[:, :, light]
            sheet[int(light)] = img
        mask = field.mask(name)
        tiles = [t for t in field.tiles(name) if mask[t.slices].any()]
        tiles = [tiles[i] for i in np.unique(np.linspace(0, len(tiles) - 1, min(
            len(tiles), FIELD_SAMPLE_TILES)).astype(int))] if tiles else []
        sums, count = np.zeros((n, 3)), 0
        for tile in tiles:
            m = mask[tile.slices]
            sums += field.read_tile(name, tile)[m].sum(axis=0)
            count += int(m.sum())
        decoder = FrameDecoder(cap, spec)
        for light in sample:
            decoder.frame(int(light))
        floor = decoder.noise_floor
        flagged = {k: sorted(int(v) for v in vs) for k, vs in (attrs.get("flagged") or {}).items()}
        qa.cameras.append(CameraQA(
            name, flagged, valid, sheet, _pass_figures(decoder, f"{len(sample)} lights"),
            None if floor is None else floor.summary(), attrs.get("clipped_pixels"),
            _filled(field.basis, valid, flagged), cam,
            measured_spread(sums / max(count, 1), field.basis, valid) if count else None))
    return qa


# --- the report ------------------------------------------------------------------------------

def light_map_image(basis: LightBasis, cam: CameraQA, scale: int = 8) -> np.ndarray:
    """The light map ``(h, w, 3)`` in [0, 1]: usable lights grey, flagged lights coloured by
    their first reason (:data:`REASON_COLOURS`), the camera's azimuth in the middle."""
    values = np.tile(np.asarray(USABLE_COLOUR, np.float32), (len(basis), 1))
    for light, reasons in cam.reasons().items():
        values[light] = REASON_COLOURS.get(reasons[0], OTHER_COLOUR)
    img = basis.as_image(values, width=128).astype(np.float32)
    img = pictures.centre_on_camera(img, cam.model)
    h, w = img.shape[:2]
    s = max(1, scale if basis.grid else 4)
    return cv2.resize(img, (w * s, h * s), interpolation=cv2.INTER_NEAREST)


def _table(headers, rows, cls="") -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in headers)
    body = "\n".join("<tr" + (f' class="{cls}"' if cls else "") + ">" +
                     "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in r) + "</tr>"
                     for r in rows)
    return f"<table><tr>{head}</tr>\n{body}</table>"


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if value is None:
        return "-"
    return str(value)


def report_data(qa: CaptureQA) -> dict:
    """Every figure of the report (what ``report.json`` holds)."""
    theta, phi = angles(qa.basis.directions)
    cams = []
    for cam in qa.cameras:
        cams.append({
            "camera": cam.camera, "usable_lights": int(np.count_nonzero(cam.valid)),
            "flagged": cam.flagged,
            "flagged_lights": [{"light": l, "reasons": r,
                                "theta_deg": round(float(np.degrees(theta[l])), 2),
                                "phi_deg": round(float(np.degrees(phi[l])), 2)}
                               for l, r in cam.reasons().items()],
            "passes": cam.passes, "noise_floor": cam.noise,
            "pixels_clipped_in_every_pass": cam.clipped_every_pass,
            "led_residual_spread": cam.led_residual,
            "filled": [{"light": t, "from": s, "weights": w} for t, s, w in cam.filled],
            "added_light_removed": artifacts.added_lights(cam.flagged).tolist()})
    return {"subject": qa.subject, "source": qa.source, "lights": len(qa.basis),
            "grid": list(qa.basis.grid) if qa.basis.grid else None,
            "exposures": qa.exposures, "intensity_spread": qa.intensity_spread(),
            "cameras": cams}


def report_html(qa: CaptureQA, data: dict) -> str:
    """The page (self-contained but for the PNGs beside it)."""
    e = html.escape
    parts = [f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>Capture QA: "
             f"{e(qa.subject)}</title><style>body{{font-family:sans-serif;margin:1.5em}}"
             "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;"
             "padding:2px 6px;font-size:90%}img{image-rendering:pixelated;max-width:100%}"
             ".swatch{display:inline-block;width:1em;height:1em;margin:0 4px}</style>"
             "</head><body>",
             f"<h1>Capture QA: {e(qa.subject)}</h1>",
             f"<p>{len(qa.basis)} lights ({e(_grid_text(qa.basis))}), {len(qa.cameras)} "
             f"camera(s), exposure passes at stops {e(', '.join(f'{s:+g}' for s in qa.exposures))}"
             f"; made from the {'frames thumbnails' if qa.source == 'thumbnails' else 'ingested field'}"
             f" by lightstage.</p>",
             "<h2>Contact sheet</h2><img src='contact_sheet.png' alt='contact sheet'>",
             "<h2>LED intensity spread (declared in the manifest)</h2>",
             _table(["channel", "min", "median", "max", "relative s.d."],
                    [[k, v["min"], v["median"], v["max"], v["relative_sd"]]
                     for k, v in data["intensity_spread"].items()])]
    legend = " ".join(f"<span class='swatch' style='background:{_css(c)}'></span>{e(r)}"
                      for r, c in REASON_COLOURS.items())
    for cam, cd in zip(qa.cameras, data["cameras"]):
        n = len(qa.basis)
        parts += [f"<h2>Camera {e(cam.camera)}</h2>",
                  f"<p>{cd['usable_lights']} of {n} lights usable; flagged: " +
                  (", ".join(f"{e(k)} {len(v)}" for k, v in cam.flagged.items()) or "none") +
                  "</p>",
                  f"<h3>Flagged lights on the light map</h3><img src='lights_{e(cam.camera)}.png'"
                  f" alt='light map {e(cam.camera)}'><p>{legend} <span class='swatch' "
                  f"style='background:{_css(USABLE_COLOUR)}'></span>usable</p>",
                  "<h3>Flagged lights and why</h3>",
                  _table(["camera", "light", "reasons", "theta (deg)", "phi (deg)"],
                         [[cam.camera, f["light"], ", ".join(f["reasons"]), f["theta_deg"],
                           f["phi_deg"]] for f in cd["flagged_lights"]], cls="flagged"),
                  "<h3>Clipping and noise floor per pass</h3>",
                  _table(["stop", "lights measured", "saturated share of subject (mean)",
                          "(max)", "worst light", "lights over the warning",
                          "share at code 0 (mean)"],
                         [[p["stop"], p["measured"], p["saturated_subject_mean"],
                           p["saturated_subject_max"], p["saturated_subject_worst_light"],
                           p["lights_over_warning"], p["share_at_code_zero_mean"]]
                          for p in cam.passes]),
                  "<p>Pixels clipped in every pass: "
                  f"{e(_fmt(cam.clipped_every_pass))}.</p>",
                  _noise_text(cam.noise),
                  _led_text(cam.led_residual),
                  f"<h3>What was filled</h3><p>{len(cam.filled)} light(s) filled for relighting"
                  " from their usable neighbours (analysis ignores them). The flare and glare"
                  " lights are not filled: each keeps its own frame less its added light,"
                  " estimated where the frame shows it (the background, the subject behind"
                  " the light) and spread between"
                  f" ({len(cd['added_light_removed'])} light(s):"
                  f" {e(' '.join(map(str, cd['added_light_removed'])) or 'none')}).</p>",
                  _table(["light", "from lights", "weights"],
                         [[t, " ".join(map(str, s)), " ".join(f"{w:.3f}" for w in ws)]
                          for t, s, ws in cam.filled])]
    parts.append("</body></html>\n")
    return "\n".join(parts)


def _noise_text(noise: dict | None) -> str:
    if noise is None:
        return "<p>Noise floor: float frames (nothing clipped at zero).</p>"
    rows = [[c, s, b, r] for c, s, b, r in zip("RGB", noise["sigma"], noise["black"],
                                             noise["black_over_sigma"])]
    return (f"<p>Noise floor (from the {html.escape(noise['source'])}), linear sensor units, "
            "removed at ingest:</p>" +
            _table(["channel", "read noise sigma", "black level", "black / sigma"], rows))


def _led_text(led: dict | None) -> str:
    if not led or "R" not in led:
        return "<p>LED spread left after calibration: not measured (too few lit lights).</p>"
    keys = ["R", "G", "B", "B/G", "R/G"]
    return ("<p>LED spread left after the declared calibration, measured on the frames "
            f"({led['lights']} lit lights, each against its usable neighbours; robust relative "
            "s.d.; the colour ratios are free of shading):</p>" +
            _table(keys, [[led[k] for k in keys]]))


def _grid_text(basis: LightBasis) -> str:
    return f"grid {basis.grid[0]} x {basis.grid[1]}" if basis.grid else "scattered"


def _css(c) -> str:
    return "rgb(" + ",".join(str(int(round(255 * v))) for v in c) + ")"


def write_report(qa: CaptureQA, out, inputs=()) -> Path:
    """Write the report folder ``out`` (see the module docstring); returns it."""
    data = report_data(qa)
    with writer.folder_output(out, inputs=inputs, kind=KIND, format_version=FORMAT) as tmp:
        tmp = Path(tmp)
        sheets = [{"camera": c.camera, "frames": c.sheet} for c in qa.cameras if c.sheet]
        if sheets:
            pictures.write_contact_sheet(tmp / "contact_sheet.png", sheets, qa.basis)
        for cam in qa.cameras:
            write_png(tmp / f"lights_{cam.camera}.png", light_map_image(qa.basis, cam))
        (tmp / "report.json").write_text(json.dumps({**writer.json_stamp(), **data}, indent=1))
        (tmp / "index.html").write_text(report_html(qa, data))
    log.info("wrote QA report %s", out)
    return Path(out)


def check_report_output(out, inputs=()) -> None:
    """Refuse ``out`` before any work (an input, or a folder that is not an earlier report)."""
    writer.check_output(out, inputs=inputs, kind=KIND)
