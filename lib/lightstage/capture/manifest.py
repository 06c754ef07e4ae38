"""Reading and validating a capture (``../shared/spec/capture-format.md``, version 1).

A capture is a directory with ``capture.json`` (the manifest), one image per camera per light,
and optional calibration images, masks and geometry. :func:`load` parses and checks the
manifest completely before any pixel is read; :meth:`Capture.read_frame` reads and checks one
frame. Every problem is a :class:`~lightstage.core.errors.CaptureError` naming the file (the manifest,
or the frame) and what is wrong with it.

Beyond the spec, documented in the README:

* unknown keys are errors (they are usually typos, ``"flatfield"`` for ``"flat_field"``), except
  extension keys that start with ``x-`` or ``x_``, which any exporter may add;
* a frame may have 1 (grey, repeated to RGB), 3 or 4 (alpha ignored) channels;
* a response CSV has rows ``code, radiance`` or ``code, r, g, b``, optionally a header row;
  codes above 1 are read as 8-bit (up to 255) or 16-bit (up to 65535) code values.
"""

from __future__ import annotations

import json
import math
import os
import string
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from lightstage.core import imageio, sphere
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.errors import CaptureError, tf_message
from lightstage.core.log import get_logger, native_messages

log = get_logger(__name__)

FORMAT = "lightstage-capture"
VERSION = 1
MANIFEST = "capture.json"
OUTPUT_KIND = "capture"   # core.writer's marker kind for a capture this tool wrote
DEFAULT_COLOR_SPACE = "Linear Rec.709 (sRGB)"
#: A warning is logged when more than this share of the subject mask is saturated in a frame.
SATURATION_WARN_FRACTION = 0.02
#: A normalised integer code at or above this value counts as saturated (clipped).
SATURATION_LEVEL = 0.999
#: The largest camera width or height accepted (sizes are checked against the frames too).
MAX_SIDE = 1 << 16
#: The longest file or folder name (bytes) and path the file systems we write to accept.
MAX_NAME_BYTES = 255
MAX_PATH_BYTES = 4000

_TOP_KEYS = {"format", "version", "subject", "lights", "cameras", "frames", "exposures",
             "polarized", "geometry", "projection"}
_LIGHT_KEYS = {"grid", "directions", "solid_angles", "intensity", "color"}
_CAMERA_KEYS = {"name", "width", "height", "K", "distortion", "world_to_camera", "encoding",
                "color_space", "flat_field", "dark_frame", "invalid_lights", "projection", "mask"}
_PATTERN_FIELDS = {"camera", "light"}


# --- small typed pieces of a manifest --------------------------------------------------------

@dataclass(frozen=True)
class Encoding:
    """How code values relate to radiance: ``linear``, ``srgb``, ``gamma`` or ``response``."""

    kind: str = "linear"
    gamma: float = 1.0
    response: np.ndarray | None = None  # (n, 1 + channels): code in [0, 1], radiance...

    def to_linear(self, pixels: np.ndarray) -> np.ndarray:
        """Linear radiance (up to the flat field's gain) from code values in [0, 1]."""
        x = np.asarray(pixels, dtype=np.float32)
        if self.kind == "linear":
            return x
        if self.kind == "srgb":  # IEC 61966-2-1
            return np.where(x <= 0.04045, x / 12.92,
                            np.power(np.maximum((x + 0.055) / 1.055, 0.0), 2.4)).astype(np.float32)
        if self.kind == "gamma":
            return np.power(np.maximum(x, 0.0), self.gamma).astype(np.float32)
        codes = self.response[:, 0]
        out = np.empty_like(x)
        n_resp = self.response.shape[1] - 1
        for c in range(x.shape[-1]):
            curve = self.response[:, 1 + min(c, n_resp - 1)]
            out[..., c] = np.interp(x[..., c], codes, curve)
        return out


@dataclass(frozen=True)
class ExposurePass:
    """One exposure pass: its frames pattern and its ``stop`` relative to the base pass."""

    stop: float
    frames: str


@dataclass(frozen=True)
class CameraSpec:
    """A manifest camera entry: the geometric camera plus how to read its frames."""

    camera: Camera
    encoding: Encoding = Encoding()
    color_space: str = DEFAULT_COLOR_SPACE
    flat_field: Path | None = None
    dark_frame: Path | None = None
    invalid_lights: tuple[int, ...] = ()
    mask: Path | None = None

    @property
    def name(self) -> str:
        return self.camera.name


@dataclass
class Capture:
    """A validated capture: its manifest, light basis, cameras and frame locations."""

    root: Path
    manifest: dict
    basis: LightBasis
    intensity: np.ndarray            # (n, 3) per-light RGB output scale
    color: np.ndarray                # (3,) light colour in the camera's colour space
    cameras: list[CameraSpec]
    exposures: list[ExposurePass]    # sorted with the base (stop 0) first
    polarized: dict[str, str] | None = None
    geometry: Path | None = None
    subject: str = ""
    manifest_path: Path = field(init=False)

    def __post_init__(self):
        self.manifest_path = self.root / MANIFEST

    # -- lookups -------------------------------------------------------------------------------
    @property
    def n_lights(self) -> int:
        return len(self.basis)

    def camera(self, name: str) -> CameraSpec:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise CaptureError(self.manifest_path, f"no camera named {name!r} "
                           f"(cameras: {', '.join(c.name for c in self.cameras)})")

    def frame_path(self, camera: str, light: int, pattern: str | None = None) -> Path:
        """The file of ``light``'s frame for ``camera`` (base pass unless ``pattern``)."""
        pattern = pattern or self.exposures[0].frames
        rel = pattern.format(camera=camera, light=light)
        return resolve_inside(self.root, rel, self.manifest_path, "frame")

    # -- pixels --------------------------------------------------------------------------------
    def read_frame(self, camera: str, light: int, pattern: str | None = None) -> tuple[np.ndarray, bool]:
        """Code values ``float32 (H, W, 3)`` of one frame, checked, and whether the file holds
        integer codes (so that code 1.0 means clipped)."""
        path = self.frame_path(camera, light, pattern)
        return self.read_camera_image(camera, path, "frame")

    def read_camera_image(self, camera: str, path: Path, what: str) -> tuple[np.ndarray, bool]:
        """Read an image that must match ``camera``'s size: a frame, flat field or dark frame."""
        cam = self.camera(camera).camera
        if not path.is_file():
            raise CaptureError(path, f"{what} missing (camera {camera!r})")
        info = imageio.image_info(path, CaptureError)
        if (info.width, info.height) != (cam.width, cam.height):
            raise CaptureError(path, f"{what} is {info.width}x{info.height}, camera {camera!r} "
                               f"is {cam.width}x{cam.height}")
        if info.channels not in (1, 3, 4):
            raise CaptureError(path, f"{what} has {info.channels} channels; expected 1, 3 or 4")
        pixels, info = imageio.read_image(path, CaptureError, channels=3)
        if not np.all(np.isfinite(pixels)):
            bad = int(np.count_nonzero(~np.isfinite(pixels).all(axis=-1)))
            raise CaptureError(path, f"{what} has {bad} pixel(s) that are NaN or Inf")
        is_integer = info.format.startswith(("uint", "int"))
        return pixels, is_integer

    def read_mask(self, camera: str) -> np.ndarray | None:
        """The camera's subject mask ``bool (H, W)``, or None when the capture has none."""
        spec = self.camera(camera)
        if spec.mask is None:
            return None
        pixels, _ = self.read_camera_image(camera, spec.mask, "mask")
        return np.any(pixels > 0, axis=-1)

    def check_saturation(self, path: Path, codes: np.ndarray, is_integer: bool,
                         mask: np.ndarray | None) -> float:
        """Share of the subject mask (or image) clipped in a frame; warns above the limit."""
        if not is_integer:
            return 0.0
        clipped = np.any(codes >= SATURATION_LEVEL, axis=-1)
        region = mask if mask is not None else np.ones(clipped.shape, dtype=bool)
        share = float(clipped[region].mean()) if region.any() else 0.0
        if share > SATURATION_WARN_FRACTION:
            log.warning("%s: saturated over %.1f%% of the subject mask", path, 100 * share)
        return share

    def patterns(self) -> list[str]:
        """Every frames pattern of the capture: each exposure pass, then polarised passes."""
        out = [ex.frames for ex in self.exposures]
        out += list((self.polarized or {}).values())
        return list(dict.fromkeys(out))

    def check_frames_exist(self) -> None:
        """Fail early, before any processing (and before anything is allocated for the sizes
        the manifest declares), when a frame of any pass is missing, or when the first frame
        of a pass, the flat field, dark frame or mask is not the camera's declared size (every
        other frame is checked as it is read)."""
        for cam in self.cameras:
            for pattern in self.patterns():
                for i in range(self.n_lights):
                    path = self.frame_path(cam.name, i, pattern)
                    if not path.is_file():
                        raise CaptureError(path, f"frame missing (camera {cam.name!r}, light {i})")
                self.check_image_size(cam.name, self.frame_path(cam.name, 0, pattern), "frame")
            for what, path in (("flat field", cam.flat_field), ("dark frame", cam.dark_frame),
                               ("mask", cam.mask)):
                if path is not None:
                    self.check_image_size(cam.name, path, what)

    def check_image_size(self, camera: str, path: Path, what: str) -> None:
        """The header of ``path`` must give ``camera``'s declared size (pixels are not read)."""
        cam = self.camera(camera).camera
        info = imageio.image_info(path, CaptureError)
        if (info.width, info.height) != (cam.width, cam.height):
            raise CaptureError(path, f"{what} is {info.width}x{info.height}, camera {camera!r} "
                               f"is declared {cam.width}x{cam.height} in {self.manifest_path}")


# --- loading ---------------------------------------------------------------------------------

def load(path) -> Capture:
    """Open and validate the capture at ``path`` (the directory or its ``capture.json``)."""
    path = Path(path)
    root = path.parent if path.name == MANIFEST or path.is_file() else path
    manifest_path = root / MANIFEST
    if not root.is_dir():
        raise CaptureError(root, "capture directory not found")
    if not manifest_path.is_file():
        raise CaptureError(manifest_path, "manifest missing")
    try:
        with open(manifest_path, encoding="utf-8") as f:
            manifest = json.load(f)
    except json.JSONDecodeError as e:
        raise CaptureError(manifest_path, f"not valid JSON: {e}") from None
    except RecursionError:
        raise CaptureError(manifest_path, "not a usable manifest: JSON nested too deeply") from None
    except UnicodeDecodeError as e:
        raise CaptureError(manifest_path, f"not UTF-8 text: {e.reason} at byte {e.start}") from None
    except ValueError as e:       # e.g. an integer of more digits than Python converts
        raise CaptureError(manifest_path, f"not a usable manifest: {e}") from None
    except OSError as e:
        raise CaptureError(manifest_path, f"cannot read: {e.strerror}") from None
    return parse(manifest, root)


def parse(manifest: dict, root: Path) -> Capture:
    """Validate a manifest already read from ``root/capture.json``."""
    root = Path(root)
    mpath = root / MANIFEST
    m = _Checker(mpath)
    m.object(manifest, "the manifest")
    m.keys(manifest, _TOP_KEYS, "the manifest")
    for key in ("format", "version", "lights", "cameras", "frames"):
        if key not in manifest:
            m.fail(f"required key {key!r} missing")
    if manifest["format"] != FORMAT:
        m.fail(f"'format' is {manifest['format']!r}, expected {FORMAT!r}")
    version = m.integer(manifest["version"], "version")
    if version != VERSION:
        m.fail(f"'version' {version} is not supported (this reader knows version {VERSION})")

    # lights
    lights = m.object(manifest["lights"], "lights")
    m.keys(lights, _LIGHT_KEYS, "lights")
    if "directions" not in lights:
        m.fail("required key 'lights.directions' missing")
    directions = m.matrix(lights["directions"], "lights.directions", cols=3)
    n = len(directions)
    if n == 0:
        m.fail("'lights.directions' is empty")
    norms = np.linalg.norm(directions, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
    if len(bad):
        m.fail(f"light direction {bad[0]} is not unit length (|d| = {norms[bad[0]]:.6f}); "
               f"{len(bad)} direction(s) in all")
    directions = directions / norms[:, None]
    dup = _duplicate(directions)
    if dup is not None:
        m.fail(f"light directions {dup[0]} and {dup[1]} are duplicates")
    grid = None
    if lights.get("grid") is not None:
        g = m.vector(lights["grid"], "lights.grid", length=2, integer=True)
        grid = (int(g[0]), int(g[1]))
        if grid[0] * grid[1] != n or min(grid) < 1:
            m.fail(f"'lights.grid' {grid[0]}x{grid[1]} does not match {n} light directions")
        if not np.allclose(sphere.grid_directions(*grid), directions, atol=2e-3):
            m.fail(f"'lights.directions' are not the {grid[0]}x{grid[1]} grid in the spec's "
                   "index order i = k * n_theta + j")
    if lights.get("solid_angles") is not None:
        solid = m.vector(lights["solid_angles"], "lights.solid_angles", length=n)
        if np.any(solid <= 0):
            m.fail("'lights.solid_angles' must all be positive")
        basis = LightBasis(directions, solid, grid)
    elif grid:
        basis = LightBasis.from_grid(*grid)
    else:
        basis = LightBasis.scattered(directions)
    intensity = np.ones((n, 3))
    if lights.get("intensity") is not None:
        intensity = m.matrix(lights["intensity"], "lights.intensity", cols=3, rows=n)
        if np.any(intensity <= 0):
            m.fail("'lights.intensity' must all be positive")
    color = np.ones(3)
    if lights.get("color") is not None:
        color = m.vector(lights["color"], "lights.color", length=3)
        if np.any(color <= 0):
            m.fail("'lights.color' must be positive in every channel")

    # frames and passes
    frames = m.pattern(manifest["frames"], "frames")
    exposures = [ExposurePass(0.0, frames)]
    if manifest.get("exposures") is not None:
        passes = m.array(manifest["exposures"], "exposures")
        exposures = []
        for k, ex in enumerate(passes):
            ex = m.object(ex, f"exposures[{k}]")
            m.keys(ex, {"stop", "frames"}, f"exposures[{k}]")
            if "stop" not in ex:
                m.fail(f"'exposures[{k}]' has no 'stop'")
            stop = m.number(ex["stop"], f"exposures[{k}].stop")
            pattern = m.pattern(ex["frames"], f"exposures[{k}].frames") if "frames" in ex else frames
            exposures.append(ExposurePass(stop, pattern))
        stops = [e.stop for e in exposures]
        if 0.0 not in stops:
            m.fail("'exposures' has no base pass at stop 0")
        if len(set(stops)) != len(stops):
            m.fail("'exposures' has two passes at the same stop")
        exposures.sort(key=lambda e: (e.stop != 0.0, -e.stop))
    polarized = None
    if manifest.get("polarized") is not None:
        pol = m.object(manifest["polarized"], "polarized")
        m.keys(pol, {"cross", "parallel"}, "polarized")
        if set(pol) != {"cross", "parallel"}:
            m.fail("'polarized' needs both 'cross' and 'parallel' patterns")
        polarized = {k: m.pattern(v, f"polarized.{k}") for k, v in pol.items()}

    # cameras
    cams = m.array(manifest["cameras"], "cameras")
    if not cams:
        m.fail("'cameras' is empty")
    top_projection = manifest.get("projection", "pinhole")
    cameras = []
    names = set()
    for k, c in enumerate(cams):
        cameras.append(_parse_camera(m, c, k, n, root, top_projection))
        if cameras[-1].name in names:
            m.fail(f"two cameras are named {cameras[-1].name!r}")
        names.add(cameras[-1].name)

    geometry = None
    if manifest.get("geometry") is not None:
        rel = m.string(manifest["geometry"], "geometry")
        geometry = resolve_inside(root, rel, mpath, "geometry")
        if not geometry.is_file():
            raise CaptureError(geometry, "geometry file missing")
        if geometry.suffix.lower() not in (".obj", ".ply", ".usd", ".usda", ".usdc", ".usdz",
                                           ".glb", ".gltf"):
            raise CaptureError(geometry, f"unsupported geometry format {geometry.suffix!r}")
        if geometry.suffix.lower() in (".usd", ".usda", ".usdc", ".usdz"):
            check_usd_inside(root, geometry)
        else:
            check_mesh_inside(root, geometry)
    subject = m.string(manifest.get("subject", ""), "subject")
    # every frame pattern must stay inside the capture for every camera (files are checked
    # again, symlinks included, as they are read)
    for pattern in [e.frames for e in exposures] + list((polarized or {}).values()):
        for cam in cameras:
            resolve_inside(root, pattern.format(camera=cam.name, light=0), mpath, "frames")
    return Capture(root, manifest, basis, intensity, color, cameras, exposures, polarized,
                   geometry, subject)


def _parse_camera(m: "_Checker", c, k: int, n_lights: int, root: Path, top_projection) -> CameraSpec:
    where = f"cameras[{k}]"
    c = m.object(c, where)
    m.keys(c, _CAMERA_KEYS, where)
    for key in ("name", "width", "height", "K", "world_to_camera"):
        if key not in c:
            m.fail(f"required key '{where}.{key}' missing")
    name = m.string(c["name"], f"{where}.name")
    if not name or "/" in name or "\\" in name or name in (".", ".."):
        m.fail(f"'{where}.name' {name!r} is not a usable folder name")
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in name):
        m.fail(f"'{where}.name' {name!r} has a NUL or control character")
    if len(name.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES - 32:
        m.fail(f"'{where}.name' is {len(name)} characters long; a camera name names folders "
               f"and files, at most {MAX_NAME_BYTES - 32} bytes")
    where = f"camera {name!r}"
    width = m.integer(c["width"], f"{where} width")
    height = m.integer(c["height"], f"{where} height")
    if width < 1 or height < 1:
        m.fail(f"{where} has size {width}x{height}")
    if width > MAX_SIDE or height > MAX_SIDE:
        m.fail(f"{where} has size {width}x{height}; the largest supported side is {MAX_SIDE}")
    K = m.matrix(c["K"], f"{where} K", rows=3, cols=3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        m.fail(f"{where} K is not an upper-triangular intrinsics matrix with fx, fy > 0")
    w2c = m.matrix(c["world_to_camera"], f"{where} world_to_camera", rows=4, cols=4)
    R = w2c[:3, :3]
    if not np.allclose(w2c[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) \
            or np.linalg.det(R) < 0:
        m.fail(f"{where} world_to_camera is not a rigid transform (rotation and translation)")
    distortion = None
    if c.get("distortion") is not None:
        distortion = m.vector(c["distortion"], f"{where} distortion")
        if len(distortion) not in (4, 5, 8, 12, 14):
            m.fail(f"{where} distortion has {len(distortion)} coefficients; OpenCV takes "
                   "4, 5, 8, 12 or 14")
    projection = m.string(c.get("projection", top_projection), f"{where} projection")
    if projection not in ("pinhole", "orthographic"):
        m.fail(f"{where} projection {projection!r} is neither 'pinhole' nor 'orthographic'")
    camera = Camera(name, width, height, K, w2c, distortion, projection)
    encoding = _parse_encoding(m, c.get("encoding", "linear"), where, root)
    color_space = m.string(c.get("color_space", DEFAULT_COLOR_SPACE), f"{where} color_space")
    flat = dark = mask = None
    if c.get("flat_field") is not None:
        flat = resolve_inside(root, m.string(c["flat_field"], f"{where} flat_field"), m.path,
                              f"{where} flat_field")
        if not flat.is_file():
            raise CaptureError(flat, f"flat field of {where} missing")
    if c.get("dark_frame") is not None:
        dark = resolve_inside(root, m.string(c["dark_frame"], f"{where} dark_frame"), m.path,
                              f"{where} dark_frame")
        if not dark.is_file():
            raise CaptureError(dark, f"dark frame of {where} missing")
    if c.get("mask") is not None:
        mask = resolve_inside(root, m.string(c["mask"], f"{where} mask"), m.path, f"{where} mask")
        if not mask.is_file():
            raise CaptureError(mask, f"mask of {where} missing")
    else:
        default_mask = resolve_inside(root, f"{name}/mask.png", m.path, f"{where} mask")
        mask = default_mask if default_mask.is_file() else None
    invalid = ()
    if c.get("invalid_lights") is not None:
        inv = m.vector(c["invalid_lights"], f"{where} invalid_lights", integer=True)
        if len(inv) and (inv.min() < 0 or inv.max() >= n_lights):
            m.fail(f"{where} invalid_lights has an index outside 0..{n_lights - 1}")
        invalid = tuple(sorted(set(int(i) for i in inv)))
        if len(invalid) == n_lights:
            m.fail(f"{where} invalid_lights lists every light; at least one must be usable")
    return CameraSpec(camera, encoding, color_space, flat, dark, invalid, mask)


def _parse_encoding(m: "_Checker", enc, where: str, root: Path) -> Encoding:
    if isinstance(enc, str):
        if enc == "linear":
            return Encoding("linear")
        if enc == "srgb":
            return Encoding("srgb")
        m.fail(f"{where} encoding {enc!r} is unknown (linear, srgb, {{'gamma': g}} or "
               "{'response': 'file.csv'})")
    enc = m.object(enc, f"{where} encoding")
    if set(enc) == {"gamma"}:
        g = m.number(enc["gamma"], f"{where} encoding gamma")
        if g <= 0:
            m.fail(f"{where} encoding gamma must be positive")
        return Encoding("gamma", gamma=g)
    if set(enc) == {"response"}:
        path = resolve_inside(root, m.string(enc["response"], f"{where} response"), m.path,
                              f"{where} response")
        return Encoding("response", response=read_response_csv(path))
    m.fail(f"{where} encoding {json.dumps(enc)} is unknown (linear, srgb, {{'gamma': g}} or "
           "{'response': 'file.csv'})")


def read_response_csv(path: Path) -> np.ndarray:
    """A response curve ``(n, 1 + channels)``: code in [0, 1], then radiance per channel."""
    if not path.is_file():
        raise CaptureError(path, "response curve missing")
    rows = []
    with open(path, encoding="utf-8") as f:
        for line_no, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = [p.strip() for p in line.split(",")]
            try:
                rows.append([float(p) for p in parts])
            except ValueError:
                if rows:
                    raise CaptureError(path, f"line {line_no} is not numbers: {line!r}") from None
                continue  # header row
    if len(rows) < 2:
        raise CaptureError(path, "response curve needs at least two rows")
    widths = {len(r) for r in rows}
    if len(widths) != 1 or widths.pop() not in (2, 4):
        raise CaptureError(path, "response rows must be 'code, radiance' or 'code, r, g, b'")
    table = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(table)):
        raise CaptureError(path, "response curve has NaN or Inf values")
    if np.any(np.diff(table[:, 0]) <= 0):
        raise CaptureError(path, "response codes must increase strictly")
    top = table[:, 0].max()
    scale = 1.0 if top <= 1.0 else 255.0 if top <= 255.0 else 65535.0
    table[:, 0] /= scale
    if np.any(np.diff(table[:, 1:], axis=0) < 0):
        raise CaptureError(path, "response curve must not decrease")
    return table


def resolve_inside(root: Path, rel: str, manifest: Path, what: str) -> Path:
    """``root / rel``, refusing paths that escape ``root`` (``..``, absolute paths, symlinks),
    and names no file system takes (a NUL, a name over 255 bytes, a path too long)."""
    if "\x00" in rel:
        raise CaptureError(manifest, f"{what} path {rel!r} has a NUL character")
    long = [part for part in rel.split("/")
            if len(part.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES]
    if long:
        raise CaptureError(manifest, f"{what} path has a name of {len(long[0])} characters "
                           f"({long[0][:40]!r}...); file names are at most {MAX_NAME_BYTES} bytes")
    if len(os.fsencode(os.path.join(root, rel))) > MAX_PATH_BYTES:
        raise CaptureError(manifest, f"{what} path {rel[:60]!r}... is too long")
    if os.path.isabs(rel):
        raise CaptureError(manifest, f"{what} path {rel!r} is absolute; manifest paths are "
                           "relative to the capture directory")
    candidate = root / rel
    real_root = os.path.realpath(root)
    real = os.path.realpath(candidate)
    if os.path.commonpath([real_root, real]) != real_root:
        raise CaptureError(manifest, f"{what} path {rel!r} escapes the capture directory")
    return candidate


def check_usd_inside(root: Path, path: Path) -> None:
    """A USD file of the capture must be self-contained: every layer of its layer stack
    (sublayers), every reference and payload, and every asset path (textures, ...) of every
    layer it brings in must resolve to a file inside the capture folder, as every other path
    of a capture must. USD composition would otherwise get around that confinement."""
    with native_messages(log, os.fspath(path)):
        _check_usd_inside(root, path)


def _check_usd_inside(root: Path, path: Path) -> None:
    from pxr import Sdf, Tf, UsdUtils  # here: only USD geometry needs USD
    real_root = os.path.realpath(root)

    def inside(p: str) -> bool:
        real = os.path.realpath(p)
        return os.path.commonpath([real_root, real]) == real_root

    try:
        layer = Sdf.Layer.FindOrOpen(os.fspath(path))
    except Tf.ErrorException as e:
        raise CaptureError(path, f"geometry is not a readable USD layer: "
                           f"{tf_message(e)}") from None
    if layer is None:
        raise CaptureError(path, "geometry is not a readable USD layer")
    # the raw paths as written, layer by layer (so the message names the culprit as written)
    seen, todo = set(), [layer]
    while todo:
        lay = todo.pop()
        if lay.identifier in seen:
            continue
        seen.add(lay.identifier)
        where = lay.realPath or lay.identifier
        if lay.realPath and not inside(lay.realPath):
            raise CaptureError(path, f"geometry brings in the layer {where!r}, outside the "
                               "capture directory")
        for raw in lay.GetExternalReferences():
            if not raw:
                continue
            resolved = lay.ComputeAbsolutePath(raw)
            if "://" in resolved or not inside(resolved.split("[")[0]):
                raise CaptureError(path, f"{os.path.basename(where)} refers to {raw!r}, outside "
                                   "the capture directory (USD sublayers, references, payloads "
                                   "and asset paths must stay inside the capture)")
            try:
                child = Sdf.Layer.FindOrOpen(resolved)
            except Tf.ErrorException:
                child = None
            if child is not None:
                todo.append(child)
    # and what USD itself resolves (asset paths of every layer included)
    try:
        layers, assets, unresolved = UsdUtils.ComputeAllDependencies(os.fspath(path))
    except Tf.ErrorException as e:
        raise CaptureError(path, f"geometry's USD dependencies cannot be computed: "
                           f"{tf_message(e)}") from None
    for lay in layers:
        if lay.realPath and not inside(lay.realPath.split("[")[0]):
            raise CaptureError(path, f"geometry brings in the layer {lay.realPath!r}, outside "
                               "the capture directory")
    for asset in assets:
        if not inside(str(asset).split("[")[0]):
            raise CaptureError(path, f"geometry refers to the asset {str(asset)!r}, outside the "
                               "capture directory")
    if unresolved:
        first = str(unresolved[0])
        if not inside(first.split("[")[0]):
            raise CaptureError(path, f"geometry refers to {first!r}, outside the capture "
                               "directory (USD asset paths must stay inside the capture)")
        raise CaptureError(path, f"geometry refers to {str(unresolved[0])!r}, which does not "
                           "resolve to a file in the capture directory")


#: the statements of a Wavefront material library that name a file (the file is the last word)
MTL_FILE_STATEMENTS = ("map_", "bump", "disp", "decal", "refl", "norm")


def check_mesh_inside(root: Path, path: Path) -> None:
    """A mesh file of the capture must be self-contained too: an OBJ's material libraries
    (``mtllib``) and the texture files they name, and a glTF's external buffers and images,
    must be files inside the capture folder (the mesh loader would otherwise read them from
    anywhere). A data URI of a glTF is inside by definition."""
    real_root = os.path.realpath(root)

    def check(owner: Path, raw: str) -> None:
        if "\x00" in raw:
            raise CaptureError(path, f"{owner.name} names a file with a NUL character")
        if "://" in raw or os.path.isabs(raw) or raw.startswith("~"):
            raise CaptureError(path, f"{owner.name} refers to {raw!r}, outside the capture "
                               "directory (mesh materials, textures and buffers must stay "
                               "inside the capture)")
        real = os.path.realpath(owner.parent / raw)
        if os.path.commonpath([real_root, real]) != real_root:
            raise CaptureError(path, f"{owner.name} refers to {raw!r}, outside the capture "
                               "directory (mesh materials, textures and buffers must stay "
                               "inside the capture)")

    suffix = path.suffix.lower()
    if suffix == ".obj":
        for mtl in _words_after(path, ("mtllib",), whole_rest=True):
            for name in mtl.split():
                check(path, name)
                lib = path.parent / name
                if lib.is_file():
                    for tex in _words_after(lib, MTL_FILE_STATEMENTS):
                        check(lib, tex)
    elif suffix in (".gltf", ".glb"):
        for uri in _gltf_uris(path):
            if not uri.startswith("data:"):
                check(path, unquote(uri))


def _words_after(path: Path, statements: tuple[str, ...], whole_rest: bool = False):
    """The file named by each line of ``path`` that starts with one of ``statements``: the
    last word of the line (the rest of the line when ``whole_rest``)."""
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise CaptureError(path, f"cannot read: {e.strerror}") from None
    for line in text.splitlines():
        words = line.split()
        if len(words) > 1 and words[0].lower().startswith(statements):
            yield " ".join(words[1:]) if whole_rest else words[-1]


def _gltf_uris(path: Path) -> list[str]:
    """The ``uri`` of every buffer and image of a glTF (``.gltf`` JSON or ``.glb``)."""
    try:
        data = path.read_bytes()
        if path.suffix.lower() == ".glb":
            # 12-byte header, then chunks (length, type); the first chunk is the JSON
            if len(data) < 20 or data[:4] != b"glTF":
                raise CaptureError(path, "not a binary glTF (no glTF header)")
            length = int.from_bytes(data[12:16], "little")
            data = data[20:20 + length]
        doc = json.loads(data.decode("utf-8", "replace"))
    except OSError as e:
        raise CaptureError(path, f"cannot read: {e.strerror}") from None
    except (ValueError, RecursionError):
        raise CaptureError(path, "glTF JSON cannot be parsed") from None
    if not isinstance(doc, dict):
        raise CaptureError(path, "glTF JSON is not an object")
    uris = []
    for key in ("buffers", "images"):
        items = doc.get(key) or []
        for item in items if isinstance(items, list) else []:
            if isinstance(item, dict) and isinstance(item.get("uri"), str):
                uris.append(item["uri"])
    return uris


def _duplicate(directions: np.ndarray, tol: float = 1e-6):
    from scipy.spatial import cKDTree
    pairs = cKDTree(directions).query_pairs(tol, output_type="ndarray")
    if len(pairs):
        i, j = sorted(pairs[0])
        return int(i), int(j)
    return None


class _Checker:
    """Type checks for manifest values; every failure names the manifest and the key."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, problem: str):
        raise CaptureError(self.path, problem)

    def _type(self, where, expected, value):
        self.fail(f"'{where}' must be {expected}, not {type(value).__name__} {json.dumps(value)[:40]}")

    def keys(self, obj: dict, allowed: set, where: str):
        for key in obj:
            if key not in allowed and not key.startswith(("x-", "x_")):
                self.fail(f"unknown key {key!r} in {where} (extension keys start with 'x-')")

    def object(self, v, where):
        if not isinstance(v, dict):
            self._type(where, "an object", v)
        return v

    def array(self, v, where):
        if not isinstance(v, list):
            self._type(where, "an array", v)
        return v

    def string(self, v, where):
        if not isinstance(v, str):
            self._type(where, "a string", v)
        return v

    def number(self, v, where) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self._type(where, "a finite number", v)
        return float(v)

    def integer(self, v, where) -> int:
        if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
            self._type(where, "an integer", v)
        return int(v)

    def vector(self, v, where, length=None, integer=False) -> np.ndarray:
        self.array(v, where)
        conv = self.integer if integer else self.number
        out = np.asarray([conv(x, f"{where}[{i}]") for i, x in enumerate(v)],
                         dtype=np.int64 if integer else np.float64)
        if length is not None and len(out) != length:
            self.fail(f"'{where}' has {len(out)} values, expected {length}")
        return out

    def matrix(self, v, where, rows=None, cols=None) -> np.ndarray:
        self.array(v, where)
        out = [self.vector(r, f"{where}[{i}]", length=cols) for i, r in enumerate(v)]
        if rows is not None and len(out) != rows:
            self.fail(f"'{where}' has {len(out)} rows, expected {rows}")
        return np.asarray(out, dtype=np.float64).reshape(len(out), cols or -1)

    def pattern(self, v, where) -> str:
        self.string(v, where)
        try:
            fields = [f for _, f, _, _ in string.Formatter().parse(v) if f is not None]
        except ValueError as e:
            self.fail(f"'{where}' pattern {v!r} is malformed: {e}")
        unknown = [f for f in fields if f.split(":")[0] not in _PATTERN_FIELDS]
        if unknown:
            self.fail(f"'{where}' pattern {v!r} has unknown field {{{unknown[0]}}} "
                      "(only {camera} and {light})")
        if "light" not in fields:
            self.fail(f"'{where}' pattern {v!r} has no {{light}} field")
        try:
            v.format(camera="c", light=0)
        except (ValueError, KeyError, IndexError) as e:
            self.fail(f"'{where}' pattern {v!r} cannot be formatted: {e}")
        return v
