"""The virtual light stage: writes a capture in the interchange format, with ground truth.

``simulate(options)`` builds the scene, renders every camera under every light and writes::

    OUT/capture.json                 the manifest
    OUT/<camera>/<light>.exr|png     frames (and per exposure pass, ev<stop>/...)
    OUT/<camera>/mask.png            subject mask (head and torso)
    OUT/<camera>/flatfield.exr, dark.png      with --artifacts
    OUT/face.obj                     the head mesh in the stage frame, with UVs
    OUT/truth/scene.json             how to rebuild the scene (for truth from any camera)
    OUT/truth/<camera>/*.exr         normal, albedo, specular, roughness, alpha0, alpha1,
                                     specular_energy, mask, subject_mask, depth
    OUT/truth/artifacts.json         lights with flare and bar (with --artifacts)
    OUT/contact_sheet.png, OUT/mosaic_<camera>.png     pictures (paper figs. 5 and 3)
    OUT/<camera>/cross/, parallel/   polarised passes (with --polarized, manifest "polarized")
    OUT/matte/<camera>/<pattern>.exr coded backdrop patterns for environment matting (with
                                     --matte; manifest extension "x-environment-matte")

Options beyond the plain capture (the paper's section 3.4, fig. 9 and appendix):
``clothing`` (cloth colour and one bounce of its light onto the face, .interreflection),
``backdrop`` and ``object`` (the light stage seen behind the subject and through a glass or
chrome sphere, .optics), ``polarized`` (cross- and parallel-polarised passes) and ``matte``.

The capture is written aside and swapped in whole by :mod:`lightstage.core.writer`, so an
interrupted run leaves no half capture; OUT may only be absent or a capture this tool wrote.
"""

from __future__ import annotations

import dataclasses
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lightstage.capture import manifest as capture
from lightstage.capture.matte_region import MatteRegion
from lightstage.core import colour, imageio, pictures, writer
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger, progress
from lightstage.core.sphere import fibonacci_directions
from lightstage.simulate import artifacts as art
from lightstage.simulate import optics
from lightstage.simulate.render import SurfaceSample, sample_camera, shade
from lightstage.simulate.scene import Scene, SceneDescription
from lightstage.simulate.truth import truth_maps

log = get_logger(__name__)

#: Lights rendered together: bounds memory at (pixels, LIGHT_BATCH, 3) float32 per array.
LIGHT_BATCH = 32


@dataclass
class CameraPlacement:
    """A camera on a circle around the subject, aimed at the face."""

    name: str
    azimuth: float              # degrees, from +Z toward +X
    elevation: float = 0.0      # degrees above the horizon
    distance: float = 3.0       # metres (the paper: about three metres)


@dataclass
class SimulationOptions:
    out: Path
    mesh: str = "default"
    grid: tuple[int, int] | None = (64, 32)
    lights: int | None = None                 # scattered LED dome instead of the grid
    size: tuple[int, int] = (360, 240)
    cameras: list[CameraPlacement] = field(default_factory=lambda: [
        CameraPlacement("left", -30.0), CameraPlacement("right", 30.0)])
    light_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    artifacts: bool = False
    #: seeded artifact families (simulate.artifacts.FAMILIES) instead of the fixed set
    artifact_families: list[str] | None = None
    exposures: list[float] | None = None      # stops, e.g. [-3, 0]
    seed: int = 0
    encoding: str | None = None               # linear | srgb (default: srgb with artifacts)
    format: str | None = None                 # exr | png (16-bit)
    field_height: float = 0.34                # metres of the subject the image height spans
    target: tuple[float, float, float] = (0.0, -0.02, 0.02)
    scene: SceneDescription | None = None
    #: cloth albedo RGB of the torso, with one bounce of its light onto the face (section 3.4)
    clothing: tuple[float, float, float] | None = None
    cloth_bounce: int = 64                    # hemisphere rays per head point (with clothing)
    #: the light stage seen where the camera sees no subject (lights fill their cells)
    backdrop: bool = False
    #: "glass" or "chrome": a sphere seen against the backdrop (implies the backdrop)
    object: str | None = None
    object_center: tuple[float, float, float] | None = None
    object_radius: float | None = None
    #: cross- and parallel-polarised passes (fig. 9): cross = D / 2, parallel = D / 2 + S
    polarized: bool = False
    #: coded backdrop patterns for environment matting (needs backdrop or object)
    matte: bool = False
    matte_bits: tuple[int, int] = (9, 9)
    matte_region: tuple[float, float, float, float] = (135.0, 225.0, 45.0, 135.0)


def parse_cameras(spec: str) -> list[CameraPlacement]:
    """``NAME:AZIMUTH[:ELEVATION[:DISTANCE]]`` entries separated by commas, e.g.
    ``left:-30,right:30`` (degrees, metres)."""
    out = []
    for entry in spec.split(","):
        parts = entry.strip().split(":")
        if len(parts) < 2 or not parts[0]:
            raise LightstageError(None, f"--cameras entry {entry!r} is not NAME:AZIMUTH[:ELEVATION[:DISTANCE]]")
        try:
            values = [float(p) for p in parts[1:]]
        except ValueError:
            raise LightstageError(None, f"--cameras entry {entry!r} has a non-numeric angle") from None
        out.append(CameraPlacement(parts[0], *values))
    if len({c.name for c in out}) != len(out):
        raise LightstageError(None, f"--cameras {spec!r} names a camera twice")
    return out


def make_basis(options: SimulationOptions) -> LightBasis:
    if options.lights:
        # an LED dome: the upper 80% of the sphere, as domes leave room for the floor
        return LightBasis.scattered(fibonacci_directions(options.lights, 0.0, np.radians(150)))
    return LightBasis.from_grid(*options.grid)


def make_camera(p: CameraPlacement, options: SimulationOptions) -> Camera:
    W, H = options.size
    az, el = np.radians(p.azimuth), np.radians(p.elevation)
    target = np.asarray(options.target)
    eye = target + p.distance * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    focal = (H / 2) / (options.field_height / 2 / p.distance)
    return Camera.look_at(p.name, eye, target, W, H, focal)


def simulate(options: SimulationOptions) -> Path:
    """Write a capture to ``options.out``; returns its path."""
    out = Path(options.out)
    inputs = [Path(options.mesh)] if Path(options.mesh).exists() else []
    writer.check_output(out, inputs=inputs, kind=capture.OUTPUT_KIND)     # before any work
    rng = np.random.default_rng(options.seed)
    desc = scene_description(options)
    scene = Scene(desc)
    if options.matte and not optics.active(scene):
        raise LightstageError(None, "--matte needs a backdrop to show the patterns on "
                              "(--backdrop or --object)")
    basis = make_basis(options)
    cameras = [make_camera(p, options) for p in options.cameras]
    color = np.asarray(options.light_color, dtype=np.float64)
    intensity = art.light_intensity(len(basis), rng) if options.artifacts else np.ones((len(basis), 3))
    stops = sorted(set(options.exposures or [0.0]), reverse=True)
    if 0.0 not in stops:
        raise LightstageError(None, f"--exposures {options.exposures} has no base pass at stop 0")
    ext = options.format or ("png" if options.artifacts or len(stops) > 1 else "exr")
    encoding = options.encoding or ("srgb" if options.artifacts else "linear")
    if ext == "exr" and (options.artifacts or len(stops) > 1):
        raise LightstageError(None, "--artifacts and --exposures write 16-bit PNG frames "
                              "(clipping is only defined for integer frames)")
    # sensor gain (declared in the flat field): with several passes the longer ones clip
    # (an integer capture of one pass is exposed so that even grazing highlights do not clip)
    gain = 6.0 if len(stops) > 1 else 3.0 if options.artifacts else 0.25 if ext == "png" else 1.0

    with writer.folder_output(out, inputs=inputs, kind=capture.OUTPUT_KIND,
                              format_version=capture.VERSION) as tmp:
        manifest = {
            "format": capture.FORMAT, "version": capture.VERSION,
            "subject": f"lightstage simulate (seed {options.seed})",
            "lights": {"grid": list(basis.grid) if basis.grid else None,
                       "directions": basis.directions.round(12).tolist(),
                       "solid_angles": basis.solid_angles.tolist(),
                       "color": color.tolist()},
            "cameras": [], "frames": "{camera}/{light:04d}." + ext,
            "geometry": "face.obj",
        }
        if basis.grid is None:
            del manifest["lights"]["grid"]
        if options.artifacts:
            manifest["lights"]["intensity"] = intensity.round(6).tolist()
        if len(stops) > 1:
            manifest["exposures"] = [{"stop": 0}] + [
                {"stop": s, "frames": f"{{camera}}/ev{s:+g}/{{light:04d}}.{ext}"} for s in stops if s != 0]
        if options.polarized:
            manifest["polarized"] = {k: f"{{camera}}/{k}/{{light:04d}}.{ext}"
                                     for k in ("cross", "parallel")}
        if options.matte:
            region = MatteRegion(*options.matte_region)
            manifest["x-environment-matte"] = {
                "frames": "matte/{camera}/{pattern}." + ext, "code": "gray",
                "bits": list(options.matte_bits), "region": region.to_dict(),
                "patterns": [p[0] for p in optics.matte_patterns(options.matte_bits)],
                "level": matte_level(ext, gain)}
        scene.head.write_obj(tmp / "face.obj")
        (tmp / "truth").mkdir()
        desc_saved = SceneDescription(**{**desc.__dict__, "mesh": "../face.obj",
                                         "world_from_mesh": np.eye(4).tolist()})
        desc_saved.to_json(tmp / "truth" / "scene.json")
        truth_artifacts = {}
        sheets, mosaics = [], {}
        for cam in cameras:
            entry, sheet, mosaic, truth_art = _render_camera(
                scene, cam, basis, color, intensity, options, rng, tmp, stops, ext, encoding,
                gain)
            manifest["cameras"].append(entry)
            sheets.append(sheet)
            mosaics[cam.name] = mosaic
            if truth_art:
                truth_artifacts[cam.name] = truth_art
        if truth_artifacts:
            (tmp / "truth" / "artifacts.json").write_text(json.dumps(truth_artifacts, indent=1))
        (tmp / "capture.json").write_text(json.dumps(manifest, indent=1))
        pictures.write_contact_sheet(tmp / "contact_sheet.png", sheets, basis)
        for name, m in mosaics.items():
            imageio.write_png(tmp / f"mosaic_{name}.png", m)
    log.info("wrote capture %s: %d camera(s) x %d lights, %dx%d", out, len(cameras),
             len(basis), *options.size)
    return out


def scene_description(options: SimulationOptions) -> SceneDescription:
    """The scene ``options`` ask for: ``options.scene`` (or the default subject) with the
    clothing, backdrop and object options applied."""
    desc = options.scene or SceneDescription(mesh=options.mesh, seed=options.seed)
    changes = {}
    if options.clothing is not None:
        changes.update(cloth_albedo=tuple(float(c) for c in options.clothing),
                       cloth_bounce=int(options.cloth_bounce))
    if options.backdrop or options.object:
        changes["backdrop"] = True
    if options.object:
        changes["object"] = options.object
        if options.object_center is not None:
            changes["object_center"] = tuple(options.object_center)
        if options.object_radius is not None:
            changes["object_radius"] = float(options.object_radius)
    return dataclasses.replace(desc, **changes) if changes else desc


def _render_camera(scene, cam: Camera, basis, color, intensity, options, rng, tmp: Path, stops,
                   ext, encoding, gain):
    """Render, degrade and write one camera's frames; returns its manifest entry, its frames
    for the contact sheet, its reflectance-function mosaic and its artifact truth."""
    with ThreadPoolExecutor(2) as encoders:  # OpenImageIO encodes files off the GIL
        pending = []
        result = _render_camera_frames(scene, cam, basis, color, intensity, options, rng, tmp,
                                       stops, ext, encoding, gain, encoders, pending)
        for job in pending:
            job.result()
    return result


def _render_camera_frames(scene, cam, basis, color, intensity, options, rng, tmp, stops, ext,
                          encoding, gain, encoders, pending):
    (tmp / cam.name).mkdir()
    arts = (art.camera_artifacts(basis, cam, rng, gain, options.artifact_families)
            if options.artifacts else None)
    # the ideal (undistorted) camera gives the truth; a distorting lens sees other rays
    ideal = sample_camera(scene, cam)
    if arts is not None:
        u, v = cam.pixel_grid()
        pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
        und = cv2.undistortPoints(pts, cam.K, arts.distortion, P=cam.K).reshape(cam.height, cam.width, 2)
        seen = sample_camera(scene, cam, und[..., 0], und[..., 1])
    else:
        seen = ideal
    escapes = None
    if optics.active(scene):  # the backdrop and the object, through the same (lens) rays
        escapes = optics.trace_escapes(scene, cam, *((und[..., 0], und[..., 1])
                                                      if arts is not None else ()))
    truth_dir = tmp / "truth" / cam.name
    truth_dir.mkdir(parents=True)
    for name, img in truth_maps(scene, ideal).items():
        imageio.write_image(truth_dir / f"{name}.exr", img)
    subject = seen.to_image(np.ones(len(seen), np.float32))
    if arts is not None:
        arts.set_subject(subject, len(basis))
    imageio.write_png(tmp / cam.name / "mask.png", subject)
    entry = cam.to_dict()
    entry["encoding"] = encoding
    entry["color_space"] = "Linear Rec.709 (sRGB)"
    flat = None
    if arts is None and gain != 1.0:
        flat = np.full((cam.height, cam.width), gain, np.float32)
        imageio.write_image(tmp / cam.name / "flatfield.exr", flat)
        entry["flat_field"] = f"{cam.name}/flatfield.exr"
    if arts is not None:
        entry["distortion"] = arts.distortion.tolist()
        imageio.write_image(tmp / cam.name / "flatfield.exr", arts.flat)
        entry["flat_field"] = f"{cam.name}/flatfield.exr"
        if arts.dark_declared:
            imageio.write_image(tmp / cam.name / "dark.png", art.srgb_encode(arts.dark),
                                dtype="uint16")
            entry["dark_frame"] = f"{cam.name}/dark.png"
        entry["invalid_lights"] = arts.dead_lights
    # reflectance functions of a sparse pixel lattice, for the fig. 3 mosaic
    lattice = _mosaic_lattice(ideal)
    present = np.flatnonzero(lattice >= 0)
    functions = np.zeros((len(lattice), len(basis), 3), np.float32)
    sheet_lights = pictures.contact_sheet_lights(basis, cam)
    bar_hides = []
    sheet = {}
    for start in progress(range(0, len(basis), LIGHT_BATCH), desc=f"simulate {cam.name}",
                          unit="batch"):
        idx = np.arange(start, min(len(basis), start + LIGHT_BATCH))
        d, s = shade(scene, seen, basis.directions[idx])
        clean = d + s                                                       # (P, B, 3)
        backdrop = None if escapes is None else optics.light_frames(escapes, basis, idx)
        if seen is ideal:
            functions[np.ix_(present, idx)] = clean[lattice[present]]
        else:
            dl, sl = shade(scene, ideal.subset(lattice[present]), basis.directions[idx])
            functions[np.ix_(present, idx)] = dl + sl
        while len(pending) > 4 * LIGHT_BATCH:  # bound the frames waiting to be written
            pending.pop(0).result()
        for b, i in enumerate(idx):
            frame = seen.to_image(clean[:, b])
            if backdrop is not None:
                frame = frame + backdrop[b]
            encode = art.srgb_encode if encoding == "srgb" else None
            if options.polarized:
                # ideal polarisers: the specular reflection (and the lights seen directly or
                # through the object) keep the light's polarisation, the diffuse light is
                # depolarised, so the camera's polariser passes half of it either way
                half = seen.to_image(0.5 * d[:, b])
                parallel = half + seen.to_image(s[:, b])
                if backdrop is not None:
                    parallel = parallel + backdrop[b]
                for kind, img in (("cross", half), ("parallel", parallel)):
                    pending.extend(_write_polarized(encoders, tmp, cam, i, kind, img, color,
                                                    intensity[i], flat, arts, ext, encode, rng))
            if arts is None:
                linear = frame * color * (1.0 if flat is None else flat[..., None])
                for stop in stops:
                    sensor = linear * 2.0 ** stop
                    if ext != "exr":
                        sensor = np.clip(sensor, 0, 1)
                    pending.append(encoders.submit(_write_pass, tmp, cam.name, i, stop, sensor,
                                                 ext, encode))
            else:
                for stop, codes in _degrade(cam, i, frame, color, intensity[i], arts, stops, rng):
                    pending.append(encoders.submit(_write_pass, tmp, cam.name, i, stop, codes, ext,
                                                 encode))
            if i in sheet_lights:
                sheet[int(i)] = frame * color
            if arts is not None and i in arts.bar_lights:
                off = float(arts.bar_offset[np.flatnonzero(arts.bar_lights == i)[0]])
                hidden = art.bar_image(cam, off).reshape(-1)[seen.pixel] < 0.5
                lum = clean[:, b] @ colour.LUMINANCE
                lit = lum > 0.05 * max(lum.max(initial=0.0), 1e-12)
                if len(lit) and np.mean(hidden & lit) > 0.02:
                    bar_hides.append(int(i))
    truth_art = None
    if arts is not None:
        # "bar": the bar lights whose band hides a visible share of the lit subject (the
        # others darken only background or unlit skin, which changes nothing)
        truth_art = {"flare": arts.flare_lights.tolist(), "bar": sorted(bar_hides),
                     "bar_all": arts.bar_lights.tolist(), "dead": arts.dead_lights}
        truth_art.update(arts.truth_dict())
        arts.write_signal(truth_dir)
    if options.matte:
        _write_matte_patterns(tmp, cam, escapes, options, ext, encoding, gain, flat, arts)
    mosaic = pictures.reflectance_mosaic(functions, _lattice_shape(ideal), basis, cam)
    return entry, {"camera": cam.name, "frames": sheet}, mosaic, truth_art


def _write_polarized(encoders, tmp, cam, i, kind, radiance, color, intensity, flat, arts,
                     ext, encode, rng):
    """Queue one polarised frame (base exposure only); returns the pending writes."""
    path = tmp / cam.name / kind / f"{i:04d}.{ext}"
    path.parent.mkdir(exist_ok=True)
    if arts is None:
        sensor = radiance * color * (1.0 if flat is None else flat[..., None])
        if ext != "exr":
            sensor = np.clip(sensor, 0, 1)
    else:
        sensor = next(art.degrade(cam, i, radiance, color, intensity, arts, [0.0], rng,
                                  record=False))[1]
    if encode is not None:
        sensor = encode(sensor)
    return [encoders.submit(imageio.write_image, path, sensor,
                          dtype="uint16" if ext == "png" else "float")]


def matte_level(ext: str, gain: float) -> float:
    """Radiance of the lit stripes of the matting patterns: 1, or for integer frames low
    enough that the camera's gain does not clip them."""
    return 1.0 if ext == "exr" else 0.5 / gain


def _write_matte_patterns(tmp, cam, escapes, options, ext, encoding, gain, flat, arts) -> None:
    """The coded backdrop patterns (Zongker et al. 1999), through the same camera as the
    frames (flat field, dark frame, encoding; no noise): every light off, the matte region
    of the backdrop showing each stripe pattern at radiance :func:`matte_level`."""
    d = tmp / "matte" / cam.name
    d.mkdir(parents=True, exist_ok=True)
    region = MatteRegion(*options.matte_region)
    level = matte_level(ext, gain)
    for name, axis, bit in optics.matte_patterns(options.matte_bits):
        img = optics.pattern_image(escapes, region, options.matte_bits, axis,
                                   1 if name == "white" else bit, level)
        if arts is not None:
            img = img * arts.flat[..., None] + arts.dark
        elif flat is not None:
            img = img * flat[..., None]
        if ext != "exr":
            img = np.clip(img, 0, 1)
        if encoding == "srgb":
            img = art.srgb_encode(img)
        imageio.write_image(d / f"{name}.{ext}", img, dtype="uint16" if ext == "png" else "float")


def _write_pass(tmp, cam_name, light, stop, codes, ext, encode):
    sub = "" if stop == 0 else f"ev{stop:+g}/"
    path = tmp / cam_name / f"{sub}{light:04d}.{ext}"
    if encode is not None:
        codes = encode(codes)
    imageio.write_image(path, codes, dtype="uint16" if ext == "png" else "float")


def _degrade(cam, i, frame, color, intensity, arts, stops, rng):
    """The linear sensor values, clipped, of light ``i``'s frame in each exposure pass."""
    yield from art.degrade(cam, i, frame, color, intensity, arts, stops, rng)


def _lattice(sample: SurfaceSample, rows: int = 14) -> tuple[np.ndarray, np.ndarray]:
    """Pixel rows and columns of a regular lattice over the subject's bounding box, ``rows``
    high (the paper's fig. 3 samples 15 x 44 pixels of a 480 x 720 image)."""
    H, W = sample.shape
    if len(sample) == 0:  # the camera sees no subject (e.g. only the object and backdrop)
        return np.array([H // 2]), np.array([W // 2])
    y, x = np.divmod(sample.pixel, W)
    y0, y1, x0, x1 = y.min(), y.max() + 1, x.min(), x.max() + 1
    rows = max(1, min(rows, y1 - y0))
    step = (y1 - y0) / rows
    cols = max(1, int(round((x1 - x0) / step)))
    ys = (y0 + (np.arange(rows) + 0.5) * step).astype(int)
    xs = (x0 + (np.arange(cols) + 0.5) * (x1 - x0) / cols).astype(int)
    return ys, xs


def _lattice_shape(sample: SurfaceSample) -> tuple[int, int]:
    ys, xs = _lattice(sample)
    return len(ys), len(xs)


def _mosaic_lattice(sample: SurfaceSample) -> np.ndarray:
    """Indices into ``sample`` of the pixels on the mosaic lattice (-1 where a lattice pixel
    misses the subject)."""
    ys, xs = _lattice(sample)
    H, W = sample.shape
    want = (ys[:, None] * W + xs[None, :]).ravel()
    lookup = np.full(H * W, -1)
    lookup[sample.pixel] = np.arange(len(sample))
    return lookup[want]
