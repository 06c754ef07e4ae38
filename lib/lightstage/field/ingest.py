"""Ingest: a capture's frames into a reflectance field (the paper's section 3.2).

The library functions of the ingest steps of :mod:`lightstage.plan` (which runs them, in this
process or on Dask). For each camera, in two passes over the data so that memory stays bounded
by one frame and then by one pixel tile:

0. :func:`add_camera`: the camera's arrays in the field (its colour space checked against the
   OCIO config) and its :class:`CameraLayout` (pixel tiles, thumbnail size, scratch file).
1. :func:`decode_lights`, per batch of lights (threads: OpenImageIO decodes off the GIL): each
   frame through :class:`lightstage.field.decode.FrameDecoder` (linearise, dark frame, flat
   field, HDR merge, undistort, light intensity and colour), tile by tile into a light-major
   scratch file; a block-averaged thumbnail is kept.
2. :func:`unusable_lights` on the thumbnails (:mod:`lightstage.field.artifacts`): those the
   manifest declares, plus lens flare and the phi bar, which "appear in the same places across
   images".
3. :func:`assemble_tile`, per pixel tile: the reflectance functions gathered from the scratch
   file, unusable lights filled from their neighbours (for relighting; analysis ignores them),
   the tile and its subject mask written to the field.
"""

from __future__ import annotations

import errno
import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightstage import __version__
from lightstage.field import artifacts
from lightstage.capture import manifest as capmod
from lightstage.core import colour
from lightstage.core.camera import Camera
from lightstage.capture.manifest import Capture, CameraSpec
from lightstage.core.errors import CaptureError, LightstageError
from lightstage.field.decode import FrameDecoder
from lightstage.field.store import ReflectanceField, Tile
from lightstage.core.log import get_logger, progress

log = get_logger(__name__)

#: Thumbnails for artifact detection are at most this many pixels across.
THUMB_TARGET = 96


def provenance(cap: Capture, field_path, created: str) -> dict:
    """What the field records of its capture: the capture's folder relative to the field (no
    absolute path, so that fields made in different places compare equal), the manifest's
    checksum, the subject, ``created`` (the plan's date) and the tool."""
    digest = hashlib.sha256(cap.manifest_path.read_bytes()).hexdigest()
    return {"capture": os.path.relpath(cap.root.resolve(), Path(field_path).resolve()),
            "manifest_sha256": digest, "subject": cap.subject, "created": created,
            "tool": f"lightstage {__version__}"}


def _check_colorspace(cap: Capture, spec: CameraSpec) -> None:
    """The camera's colour space must be one the OCIO config knows (aliases and interop names
    resolve as everywhere else, :func:`lightstage.core.colour.colorspace`); a config that does
    not load is reported as such, naming the config."""
    cfg = colour.config()
    try:
        colour.colorspace(spec.color_space, cfg)
    except LightstageError as e:
        raise CaptureError(cap.manifest_path, f"camera {spec.name!r} color_space: "
                                              f"{e.problem}") from None


# --- per camera ------------------------------------------------------------------------------

@dataclass
class CameraLayout:
    """How one camera's ingest is laid out, in a form that travels to other processes: its
    pixel tiles, its thumbnail size and its light-major scratch file."""

    capture: str          # the capture directory
    camera: str
    n_lights: int
    tile: int
    height: int
    width: int
    thumb_factor: int
    scratch: str          # the light-major scratch file

    @property
    def n_ty(self) -> int:
        return -(-self.height // self.tile)

    @property
    def n_tx(self) -> int:
        return -(-self.width // self.tile)

    @property
    def thumb_shape(self) -> tuple[int, int]:
        return -(-self.height // self.thumb_factor), -(-self.width // self.thumb_factor)


def camera_layout(cap: Capture, spec: CameraSpec, tile: int, scratch_dir) -> CameraLayout:
    """The layout of ``spec``'s ingest with pixel tiles of ``tile`` and its scratch file in
    ``scratch_dir``."""
    cam = spec.camera
    factor = max(1, int(np.ceil(max(cam.width, cam.height) / THUMB_TARGET)))
    scratch = Path(scratch_dir) / f".{cam.name}.frames.scratch"
    return CameraLayout(str(cap.root), cam.name, cap.n_lights, tile, cam.height, cam.width,
                        factor, str(scratch))


def add_camera(cap: Capture, spec: CameraSpec, field: ReflectanceField,
               layout: CameraLayout) -> None:
    """Create the camera's arrays in the field (the undistorted camera, its colour space,
    where its calibration came from: paths relative to the capture) and its empty scratch."""
    _check_colorspace(cap, spec)
    cam = spec.camera
    ideal = Camera(cam.name, cam.width, cam.height, cam.K, cam.camera_from_world, None,
                   cam.projection)

    def relative(path):
        return os.path.relpath(path, cap.root) if path else None

    field.add_camera(ideal, color_space=spec.color_space, declared_invalid=spec.invalid_lights,
                     source={"encoding": spec.encoding.kind, "distortion":
                             None if cam.distortion is None else cam.distortion.tolist(),
                             "flat_field": relative(spec.flat_field),
                             "dark_frame": relative(spec.dark_frame),
                             "exposures": [e.stop for e in cap.exposures]})
    LightMajorScratch.create(Path(layout.scratch), layout.n_lights, layout.n_ty, layout.n_tx,
                             layout.tile)


def decode_lights(layout: CameraLayout, lights, cap: Capture | None = None, threads: int = 1,
                  show_progress: bool = False) -> tuple[np.ndarray, int]:
    """Pass 1 for some lights: decode each frame into the scratch file. Returns their
    thumbnails ``(len(lights), th, tw, 3)`` and the count of pixels clipped in every pass."""
    cap = cap or capmod.load(layout.capture)
    decoder = FrameDecoder(cap, cap.camera(layout.camera))
    scratch = LightMajorScratch(Path(layout.scratch), layout.n_lights, layout.n_ty, layout.n_tx,
                                layout.tile)
    lights = list(lights)
    th, tw = layout.thumb_shape
    thumbs = np.zeros((len(lights), th, tw, 3), np.float32)
    T = layout.tile

    def decode(k):
        frame = decoder.frame(lights[k])
        padded = np.zeros((layout.n_ty * T, layout.n_tx * T, 3), np.float32)
        padded[:layout.height, :layout.width] = frame
        scratch.write_frame(lights[k], padded.reshape(layout.n_ty, T, layout.n_tx, T, 3)
                            .transpose(0, 2, 1, 3, 4))
        thumbs[k] = _block_mean(frame, layout.thumb_factor)

    try:
        if threads > 1:
            with ThreadPoolExecutor(threads) as pool:
                jobs = pool.map(decode, range(len(lights)))
                if show_progress:
                    jobs = progress(jobs, total=len(lights), desc=f"ingest {layout.camera}",
                                    unit="frame")
                list(jobs)
        else:
            for k in range(len(lights)):
                decode(k)
    finally:
        scratch.close()
    return thumbs, decoder.clipped_pixels


def subject_mask(layout: CameraLayout, cap: Capture | None = None) -> np.ndarray | None:
    """The capture's subject mask for the camera, undistorted, or None."""
    cap = cap or capmod.load(layout.capture)
    return FrameDecoder(cap, cap.camera(layout.camera)).mask


def unusable_lights(layout: CameraLayout, cap: Capture, thumbs: np.ndarray,
                    mask: np.ndarray | None, detect: bool = True,
                    operator: dict | None = None) -> tuple[dict, np.ndarray]:
    """Lights to leave out of analysis and why: declared, dead, flare, glare, occluder, and
    the operator's choice (:func:`read_lights_file`), which wins: ``operator`` lights marked
    unusable are flagged ``"operator"``, those marked usable are taken out of every other
    reason (declared included) and listed under ``"operator_usable"``. Returns the flags and
    ``valid (n,)``."""
    spec = cap.camera(layout.camera)
    n = layout.n_lights
    thumb_mask = thumbnail_mask(layout, mask)
    forced_bad, forced_good = _operator_lights(operator, layout.camera, n)
    declared = np.zeros(n, bool)
    declared[list(spec.invalid_lights)] = True
    declared &= ~forced_good
    flagged = {"declared": np.flatnonzero(declared).tolist()}
    if detect:
        found = artifacts.detect(thumbs, cap.basis, declared | forced_bad, thumb_mask)
        flagged.update({k: sorted(set(v.tolist()) - set(forced_good.nonzero()[0].tolist()))
                        for k, v in found.items()})
    if forced_bad.any() or forced_good.any():
        flagged["operator"] = np.flatnonzero(forced_bad).tolist()
        flagged["operator_usable"] = np.flatnonzero(forced_good).tolist()
    for kind, lights in flagged.items():
        if len(lights) and kind != "declared":
            log.info("camera %s: %s: %d light(s): %s", layout.camera, kind, len(lights),
                     _ranges(lights))
    valid = np.ones(n, bool)
    for kind, lights in flagged.items():
        if kind != "operator_usable":
            valid[lights] = False
    if not valid.any():
        raise CaptureError(cap.manifest_path, f"camera {layout.camera!r}: none of its {n} lights "
                           "is usable (" + ", ".join(f"{len(v)} {k}" for k, v in flagged.items()
                                                    if k != "operator_usable")
                           + "); nothing to fill the others from")
    log.info("camera %s: %d of %d lights usable; the others are filled from usable neighbours",
             layout.camera, int(valid.sum()), n)
    return flagged, valid


def read_lights_file(path) -> dict:
    """The operator's choice of lights (``ingest --lights-file``), a JSON file::

        {"unusable": {"left": [12, 13], "*": [40]}, "usable": {"right": [7]}}

    camera name (or ``"*"``: every camera) -> light indices; either key may be left out. A
    light both usable and unusable for one camera is an error, as are a missing file, bad
    JSON, unknown keys and indices that are not integers (a :class:`LightstageError` naming
    the file)."""
    import json
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise LightstageError(path, "--lights-file: not found") from None
    except (OSError, ValueError) as e:
        raise LightstageError(path, f"--lights-file: not readable JSON ({e})") from None
    if not isinstance(data, dict) or set(data) - {"usable", "unusable"}:
        raise LightstageError(path, "--lights-file: expected an object with 'usable' and/or "
                              "'unusable' (camera -> light indices)")
    out = {}
    for key in ("usable", "unusable"):
        per = data.get(key, {})
        if not isinstance(per, dict) or not all(
                isinstance(v, list) and all(isinstance(i, int) and not isinstance(i, bool)
                                            and i >= 0 for i in v) for v in per.values()):
            raise LightstageError(path, f"--lights-file: {key!r} must map camera names to "
                                  "lists of non-negative light indices")
        out[key] = {str(c): sorted(set(v)) for c, v in per.items()}
    for cam in set(out["usable"]) | set(out["unusable"]) | {"*"}:
        both = (set(out["usable"].get(cam, [])) | set(out["usable"].get("*", []))) & \
               (set(out["unusable"].get(cam, [])) | set(out["unusable"].get("*", [])))
        if both and (cam in out["usable"] or cam in out["unusable"]):
            raise LightstageError(path, f"--lights-file: light(s) {sorted(both)} marked both "
                                  f"usable and unusable for camera {cam!r}")
    out["path"] = str(path)
    return out


def _operator_lights(operator: dict | None, camera: str, n: int):
    bad, good = np.zeros(n, bool), np.zeros(n, bool)
    if not operator:
        return bad, good
    for key, arr in (("unusable", bad), ("usable", good)):
        for cam in ("*", camera):
            for i in operator.get(key, {}).get(cam, []):
                if i >= n:
                    raise LightstageError(operator.get("path"), f"--lights-file: light {i} "
                                          f"of camera {camera!r}: the capture has {n} lights")
                arr[i] = True
    return bad, good


def thumbnail_mask(layout: CameraLayout, mask: np.ndarray | None) -> np.ndarray | None:
    """The subject ``mask`` at thumbnail size (a block more than half in it), or None."""
    if mask is None:
        return None
    return _block_mean(mask.astype(np.float32)[..., None], layout.thumb_factor)[..., 0] > 0.5


def added_light(layout: CameraLayout, cap: Capture, thumbs: np.ndarray, mask, flagged: dict,
                valid: np.ndarray) -> artifacts.AddedLight:
    """The added light of the lights flagged flare or glare (detection never flags the
    operator's or declared lights), estimated from the thumbnails
    (:func:`lightstage.field.artifacts.estimate_added`), for :func:`assemble_tile` to take
    off their own frames."""
    lights = artifacts.added_lights(flagged)
    if len(lights):
        log.info("camera %s: the added light of %d flare / glare light(s) is taken off their "
                 "own frames", layout.camera, len(lights))
    return artifacts.estimate_added(thumbs, cap.basis, lights, valid,
                                    thumbnail_mask(layout, mask), layout.thumb_factor)


def mask_threshold(thumbs: np.ndarray, valid: np.ndarray) -> float:
    """Where the frames see something, when the capture has no mask: a mean luminance over the
    usable lights above 1e-3 of its 99th percentile."""
    mean_lum = colour.luminance(thumbs[valid].mean(axis=0))
    return 1e-3 * max(float(np.percentile(mean_lum, 99)), 1e-12)


def assemble_tile(layout: CameraLayout, field: ReflectanceField, tile: Tile, fill, valid,
                  mask: np.ndarray | None, threshold: float | None, step: str = "ingest",
                  added: artifacts.AddedLight | None = None) -> None:
    """Pass 2 for one tile: gather every light's tile from the scratch file, fill the unusable
    lights, take the ``added`` light (:func:`added_light`) off the flare and glare lights'
    own frames, write the tile and its mask, mark it done."""
    scratch = LightMajorScratch(Path(layout.scratch), layout.n_lights, layout.n_ty, layout.n_tx,
                                layout.tile)
    try:
        h, w = tile.shape
        block = np.ascontiguousarray(scratch.read_tile(tile.ty, tile.tx)[:, :h, :w]
                                     .transpose(1, 2, 0, 3))
    finally:
        scratch.close()
    block = artifacts.fill_tile(block, fill, added, tile.y0, tile.x0)
    field.write_tile(layout.camera, tile, block)
    if mask is not None:
        m = mask[tile.y0:tile.y1, tile.x0:tile.x1]
    else:
        m = colour.luminance(block[:, :, valid]).mean(axis=2) > threshold
    field.write_mask(layout.camera, tile, m)
    field.mark_done(layout.camera, tile, step)


class LightMajorScratch:
    """Calibrated frames on disk, light-major and tiled: light ``i``'s tile ``(ty, tx)`` is one
    contiguous block, so pass 1 writes whole frames and pass 2 gathers one tile of every light
    with ``n`` small reads. Plain file I/O (not a memory map) keeps a process's resident memory
    to a frame and a tile, and lets several processes write their lights into one file."""

    def __init__(self, path: Path, n: int, n_ty: int, n_tx: int, tile: int):
        self.path = Path(path)
        self.n, self.n_ty, self.n_tx, self.tile = n, n_ty, n_tx, tile
        self.block = tile * tile * 3 * 4
        self.frame_bytes = n_ty * n_tx * self.block
        self.fd = os.open(self.path, os.O_RDWR)

    @classmethod
    def create(cls, path: Path, n: int, n_ty: int, n_tx: int, tile: int) -> None:
        """Make the (sparse) file, sized for every light."""
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                _injected_fault("scratch", path)
                os.ftruncate(fd, n * n_ty * n_tx * tile * tile * 3 * 4)
            finally:
                os.close(fd)
        except OSError as e:
            raise write_failed(path, e) from None

    def write_frame(self, light: int, tiles: np.ndarray) -> None:
        """``tiles (n_ty, n_tx, T, T, 3)`` float32 of one light."""
        data = np.ascontiguousarray(tiles, dtype=np.float32).tobytes()
        try:
            _injected_fault("scratch", self.path)
            if os.pwrite(self.fd, data, light * self.frame_bytes) != len(data):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(self.path))
        except OSError as e:
            raise write_failed(self.path, e) from None

    def read_tile(self, ty: int, tx: int) -> np.ndarray:
        """Tile ``(ty, tx)`` of every light: ``(n, T, T, 3)`` float32."""
        out = np.empty((self.n, self.tile, self.tile, 3), np.float32)
        view = memoryview(out).cast("B")
        offset = (ty * self.n_tx + tx) * self.block
        for i in range(self.n):
            os.preadv(self.fd, [view[i * self.block:(i + 1) * self.block]],
                      i * self.frame_bytes + offset)
        return out

    def close(self) -> None:
        os.close(self.fd)


#: A test hook: ``LIGHTSTAGE_FAULT=<errno name>@<site>`` (e.g. ``ENOSPC@scratch``) makes the
#: writes at that site fail with that error, as the file system would (``OSError``).
FAULT_ENV = "LIGHTSTAGE_FAULT"


def _injected_fault(site: str, path) -> None:
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    name, _, where = spec.partition("@")
    if where == site and hasattr(errno, name):
        code = getattr(errno, name)
        raise OSError(code, os.strerror(code), os.fspath(path))


def write_failed(path, e: OSError) -> LightstageError:
    """The error for a failed write of ``path``: a full disk, a file too large for the file
    system, a quota, said as such."""
    problem = {errno.ENOSPC: "disk full (no space left on device)",
               errno.EDQUOT: "disk quota exceeded",
               errno.EFBIG: "file too large for the file system"}.get(e.errno, e.strerror)
    return LightstageError(path, f"cannot write: {problem}")


def _block_mean(img: np.ndarray, factor: int) -> np.ndarray:
    """Mean over ``factor x factor`` blocks (the last partial blocks averaged too)."""
    H, W, C = img.shape
    th, tw = -(-H // factor), -(-W // factor)
    pad = np.zeros((th * factor, tw * factor, C), np.float64)
    cnt = np.zeros((th * factor, tw * factor, 1), np.float64)
    pad[:H, :W] = img
    cnt[:H, :W] = 1
    s = pad.reshape(th, factor, tw, factor, C).sum(axis=(1, 3))
    c = cnt.reshape(th, factor, tw, factor, 1).sum(axis=(1, 3))
    return (s / np.maximum(c, 1)).astype(np.float32)


def _ranges(values) -> str:
    values = sorted(int(v) for v in values)
    if len(values) > 12:
        return ", ".join(map(str, values[:12])) + f", ... ({len(values)})"
    return ", ".join(map(str, values))
