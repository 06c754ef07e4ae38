"""Ingest: a capture's frames into a reflectance field (the paper's section 3.2).

For each camera, in two passes over the data so that memory stays bounded by one frame and
then by one pixel tile:

1. Per light (threads: OpenImageIO decodes off the GIL): read every exposure pass, linearise
   (the camera's ``encoding``), subtract the dark frame, divide by the flat field as it is,
   merge the passes to HDR (clipped pixels of a pass ignored; each pass divided by 2^stop),
   undistort with OpenCV, divide by the light's intensity and by the light colour. The frame
   goes tile by tile into a scratch file (light-major), and a block-averaged thumbnail is kept.
2. Unusable lights are found on the thumbnails (:mod:`lightstage.field.artifacts`): those the
   manifest declares, plus lens flare and the phi bar, which "appear in the same places across
   images". Per pixel tile the reflectance functions are gathered from the scratch file,
   unusable lights filled from their neighbours (for relighting; analysis ignores them), and
   the tile written to the field.

The field is written aside and moved into place at the end: a failure leaves nothing at OUT.
"""

from __future__ import annotations

import hashlib
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lightstage import __version__
from lightstage.field import artifacts
from lightstage.capture import manifest as capmod
from lightstage.core.camera import Camera
from lightstage.capture.manifest import Capture, CameraSpec
from lightstage.core.errors import CaptureError
from lightstage.field.store import DEFAULT_TILE, ReflectanceField, Tile
from lightstage.core.log import get_logger, progress

log = get_logger(__name__)

#: Thumbnails for artifact detection are at most this many pixels across.
THUMB_TARGET = 96
LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


@dataclass
class IngestOptions:
    tile: int = DEFAULT_TILE
    detect_artifacts: bool = True
    threads: int = max(1, min(4, os.cpu_count() or 1))


def ingest(capture_path, out_path, options: IngestOptions | None = None) -> Path:
    """Turn the capture at ``capture_path`` into a reflectance field at ``out_path``."""
    options = options or IngestOptions()
    t0 = time.perf_counter()
    cap = capmod.load(capture_path)
    log.info("read %s: %d camera(s), %d lights (%s), %d exposure pass(es)", cap.manifest_path,
             len(cap.cameras), cap.n_lights,
             "grid %dx%d" % cap.basis.grid if cap.basis.grid else "scattered",
             len(cap.exposures))
    cap.check_frames_exist()
    for spec in cap.cameras:
        _check_colorspace(cap, spec)
    field = ReflectanceField.create(out_path, cap.basis, tile=options.tile,
                                    light_color=cap.color.tolist(),
                                    provenance=provenance(cap))
    try:
        for spec in cap.cameras:
            ingest_camera(cap, spec, field, options)
        if cap.polarized:  # cross- and parallel-polarised passes: the separated parts (fig. 9)
            from lightstage.field.polarized import ingest_polarized
            for spec in cap.cameras:
                ingest_polarized(cap, spec, field, options.threads)
        if cap.geometry is not None:
            field.set_geometry(cap.geometry)
        final = field.commit()
    except BaseException:
        field.discard()
        raise
    log.info("wrote field %s in %.1f s", final, time.perf_counter() - t0)
    return final


def provenance(cap: Capture) -> dict:
    digest = hashlib.sha256(cap.manifest_path.read_bytes()).hexdigest()
    return {"capture": str(cap.root.resolve()), "manifest_sha256": digest,
            "subject": cap.subject, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "tool": f"lightstage {__version__}"}


def _check_colorspace(cap: Capture, spec: CameraSpec) -> None:
    try:
        from lightstage.core import colour
    except ImportError:  # colour management not built yet
        return
    try:
        cfg = colour.config()
        if cfg.getColorSpace(spec.color_space) is None:
            raise CaptureError(cap.manifest_path, f"camera {spec.name!r} color_space "
                               f"{spec.color_space!r} is not in the OCIO config")
    except AttributeError:
        return


# --- per camera ------------------------------------------------------------------------------

class FrameDecoder:
    """Turns one light's files into a radiometrically calibrated, undistorted frame."""

    def __init__(self, cap: Capture, spec: CameraSpec):
        self.cap, self.spec = cap, spec
        cam = spec.camera
        self.shape = (cam.height, cam.width)
        self.dark = self._calibration(spec.dark_frame, "dark frame", linearise=True)
        self.flat = self._calibration(spec.flat_field, "flat field", linearise=False)
        if self.flat is not None:
            if np.any(self.flat <= 0):
                raise CaptureError(spec.flat_field, "flat field has zero or negative pixels")
        self.maps = None
        if cam.distortion is not None:
            self.maps = cv2.initUndistortRectifyMap(cam.K, cam.distortion, None, cam.K,
                                                    (cam.width, cam.height), cv2.CV_32FC1)
        self.capture_mask = cap.read_mask(spec.name)   # in the captured (distorted) image
        self.mask = self.capture_mask
        if self.mask is not None and self.maps is not None:
            self.mask = self.undistort(self.mask.astype(np.float32)[..., None],
                                       cv2.INTER_NEAREST)[..., 0] > 0.5
        self.clipped_pixels = 0

    def _calibration(self, path, what, linearise):
        if path is None:
            return None
        pixels, is_int = self.cap.read_camera_image(self.spec.name, path, what)
        if linearise and is_int:
            pixels = self.spec.encoding.to_linear(pixels)
        return pixels

    def undistort(self, img: np.ndarray, interpolation=cv2.INTER_LINEAR) -> np.ndarray:
        if self.maps is None:
            return img
        out = cv2.remap(img, self.maps[0], self.maps[1], interpolation,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out.reshape(img.shape)

    def linear(self, codes: np.ndarray) -> np.ndarray:
        """Linearise, subtract the dark frame, divide by the flat field."""
        x = self.spec.encoding.to_linear(codes)
        if self.dark is not None:
            x = x - self.dark
        if self.flat is not None:
            x = x / self.flat
        return x

    def frame(self, light: int) -> np.ndarray:
        """Light ``light``'s frame in the field's units (HDR-merged, undistorted, white)."""
        total = np.zeros(self.shape + (3,), np.float64)
        weight = np.zeros(self.shape + (1,), np.float64)
        shortest = None
        shortest_stop = min(e.stop for e in self.cap.exposures)
        for ex in self.cap.exposures:
            codes, is_int = self.cap.read_frame(self.spec.name, light, ex.frames)
            if ex.stop == shortest_stop:  # clipped here, the value is lost in every pass
                self.cap.check_saturation(self.cap.frame_path(self.spec.name, light, ex.frames),
                                          codes, is_int, self.capture_mask)
            estimate = self.linear(codes) / (2.0 ** ex.stop)
            if len(self.cap.exposures) == 1:
                total, weight = estimate.astype(np.float64), None
                break
            ok = np.ones(self.shape + (1,), bool) if not is_int else \
                ~np.any(codes >= capmod.SATURATION_LEVEL, axis=-1, keepdims=True)
            w = ok * (2.0 ** ex.stop)  # longer exposures carry less noise
            total += w * estimate
            weight += w
            if shortest is None or ex.stop < shortest[0]:
                shortest = (ex.stop, estimate)
        if weight is not None:
            none = weight[..., 0] == 0
            self.clipped_pixels += int(none.sum())
            merged = total / np.maximum(weight, 1e-30)
            merged[none] = shortest[1][none]
            total = merged
        frame = self.undistort(total.astype(np.float32))
        frame /= (self.cap.intensity[light] * self.cap.color).astype(np.float32)
        return frame


@dataclass
class CameraPlan:
    """What it takes to ingest one camera, in a form that travels to other processes (the
    distributed pipeline runs the steps below as tasks)."""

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


def plan_camera(cap: Capture, spec: CameraSpec, field: ReflectanceField,
                scratch_dir: Path | None = None) -> CameraPlan:
    """Create the camera's arrays in the field and describe its ingest."""
    cam = spec.camera
    T = field.tile
    ideal = Camera(cam.name, cam.width, cam.height, cam.K, cam.camera_from_world, None,
                   cam.projection)
    field.add_camera(ideal, color_space=spec.color_space, declared_invalid=spec.invalid_lights,
                     source={"encoding": spec.encoding.kind, "distortion":
                             None if cam.distortion is None else cam.distortion.tolist(),
                             "flat_field": str(spec.flat_field) if spec.flat_field else None,
                             "dark_frame": str(spec.dark_frame) if spec.dark_frame else None,
                             "exposures": [e.stop for e in cap.exposures]})
    factor = max(1, int(np.ceil(max(cam.width, cam.height) / THUMB_TARGET)))
    scratch = Path(scratch_dir or field.path / cam.name) / f".{cam.name}.frames.scratch"
    return CameraPlan(str(cap.root), cam.name, cap.n_lights, T, cam.height, cam.width, factor,
                      str(scratch))


def decode_lights(plan: CameraPlan, lights, cap: Capture | None = None, threads: int = 1,
                  show_progress: bool = False) -> tuple[np.ndarray, int]:
    """Pass 1 for some lights: decode each frame into the scratch file. Returns their
    thumbnails ``(len(lights), th, tw, 3)`` and the count of pixels clipped in every pass."""
    cap = cap or capmod.load(plan.capture)
    decoder = FrameDecoder(cap, cap.camera(plan.camera))
    scratch = LightMajorScratch(Path(plan.scratch), plan.n_lights, plan.n_ty, plan.n_tx,
                                plan.tile)
    lights = list(lights)
    th, tw = plan.thumb_shape
    thumbs = np.zeros((len(lights), th, tw, 3), np.float32)
    T = plan.tile

    def decode(k):
        frame = decoder.frame(lights[k])
        padded = np.zeros((plan.n_ty * T, plan.n_tx * T, 3), np.float32)
        padded[:plan.height, :plan.width] = frame
        scratch.write_frame(lights[k], padded.reshape(plan.n_ty, T, plan.n_tx, T, 3)
                            .transpose(0, 2, 1, 3, 4))
        thumbs[k] = _block_mean(frame, plan.thumb_factor)

    try:
        if threads > 1:
            with ThreadPoolExecutor(threads) as pool:
                jobs = pool.map(decode, range(len(lights)))
                if show_progress:
                    jobs = progress(jobs, total=len(lights), desc=f"ingest {plan.camera}",
                                    unit="frame")
                list(jobs)
        else:
            for k in range(len(lights)):
                decode(k)
    finally:
        scratch.close()
    return thumbs, decoder.clipped_pixels


def subject_mask(plan: CameraPlan, cap: Capture | None = None) -> np.ndarray | None:
    """The capture's subject mask for the camera, undistorted, or None."""
    cap = cap or capmod.load(plan.capture)
    return FrameDecoder(cap, cap.camera(plan.camera)).mask


def unusable_lights(plan: CameraPlan, cap: Capture, thumbs: np.ndarray,
                    mask: np.ndarray | None, detect: bool = True) -> tuple[dict, np.ndarray]:
    """Lights to leave out of analysis: declared, flare and bar. Returns the flags and
    ``valid (n,)``."""
    spec = cap.camera(plan.camera)
    n = plan.n_lights
    thumb_mask = None if mask is None else _block_mean(
        mask.astype(np.float32)[..., None], plan.thumb_factor)[..., 0] > 0.5
    declared = np.zeros(n, bool)
    declared[list(spec.invalid_lights)] = True
    flagged = {"declared": sorted(int(i) for i in spec.invalid_lights)}
    if detect:
        found = artifacts.detect(thumbs, cap.basis, declared, thumb_mask)
        flagged.update({k: v.tolist() for k, v in found.items()})
        for kind, lights in found.items():
            if len(lights):
                log.info("camera %s: %s in %d light(s): %s", plan.camera, kind, len(lights),
                         _ranges(lights))
    valid = ~declared
    for kind in ("flare", "bar"):
        valid[flagged.get(kind, [])] = False
    log.info("camera %s: %d of %d lights usable; the others are filled from neighbours",
             plan.camera, int(valid.sum()), n)
    return flagged, valid


def mask_threshold(thumbs: np.ndarray, valid: np.ndarray) -> float:
    """Where the frames see something, when the capture has no mask: a mean luminance over the
    usable lights above 1e-3 of its 99th percentile."""
    mean_lum = np.tensordot(thumbs[valid].mean(axis=0), LUMA, axes=1)
    return 1e-3 * max(float(np.percentile(mean_lum, 99)), 1e-12)


def assemble_tile(plan: CameraPlan, field: ReflectanceField, tile: Tile, fill, valid,
                  mask: np.ndarray | None, threshold: float | None, step: str = "ingest") -> None:
    """Pass 2 for one tile: gather every light's tile from the scratch file, fill the unusable
    lights, write the tile and its mask, mark it done."""
    scratch = LightMajorScratch(Path(plan.scratch), plan.n_lights, plan.n_ty, plan.n_tx,
                                plan.tile)
    try:
        h, w = tile.shape
        block = np.ascontiguousarray(scratch.read_tile(tile.ty, tile.tx)[:, :h, :w]
                                     .transpose(1, 2, 0, 3))
    finally:
        scratch.close()
    block = artifacts.apply_fill(block, fill)
    field.write_tile(plan.camera, tile, block)
    if mask is not None:
        m = mask[tile.y0:tile.y1, tile.x0:tile.x1]
    else:
        m = (block[:, :, valid] @ LUMA).mean(axis=2) > threshold
    field.write_mask(plan.camera, tile, m)
    field.mark_done(plan.camera, tile, step)


def ingest_camera(cap: Capture, spec: CameraSpec, field: ReflectanceField,
                  options: IngestOptions) -> None:
    """Both passes for one camera, in this process (frames decoded on a thread pool)."""
    plan = plan_camera(cap, spec, field)
    LightMajorScratch.create(Path(plan.scratch), plan.n_lights, plan.n_ty, plan.n_tx, plan.tile)
    t0 = time.perf_counter()
    thumbs, clipped = decode_lights(plan, range(plan.n_lights), cap, options.threads,
                                    show_progress=True)
    seconds = time.perf_counter() - t0
    log.info("camera %s: read %d frames x %d pass(es) in %.1f s (%.0f frames/s)", plan.camera,
             plan.n_lights, len(cap.exposures), seconds, plan.n_lights / max(seconds, 1e-9))
    if clipped:
        log.warning("camera %s: %d pixel(s) clipped in every exposure pass (kept as the "
                    "shortest pass's clipped value)", plan.camera, clipped)
    mask = subject_mask(plan, cap)
    flagged, valid = unusable_lights(plan, cap, thumbs, mask, options.detect_artifacts)
    field.set_valid(plan.camera, valid)
    field.set_camera_attrs(plan.camera, flagged=flagged)
    fill = artifacts.fill_matrix(cap.basis, valid)
    threshold = None if mask is not None else mask_threshold(thumbs, valid)
    for tile in progress(field.tiles(plan.camera), desc=f"tiles {plan.camera}", unit="tile"):
        assemble_tile(plan, field, tile, fill, valid, mask, threshold)
    os.unlink(plan.scratch)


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
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.ftruncate(fd, n * n_ty * n_tx * tile * tile * 3 * 4)
        finally:
            os.close(fd)

    def write_frame(self, light: int, tiles: np.ndarray) -> None:
        """``tiles (n_ty, n_tx, T, T, 3)`` float32 of one light."""
        data = np.ascontiguousarray(tiles, dtype=np.float32).tobytes()
        os.pwrite(self.fd, data, light * self.frame_bytes)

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
