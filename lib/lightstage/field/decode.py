"""One light's frame from a capture's files, in the field's units (the paper's section 3.2).

:class:`FrameDecoder` is the radiometric calibration every frame of a camera goes through,
whatever it is decoded for (the reflectance field in :mod:`lightstage.field.ingest`, the
polarised passes in :mod:`lightstage.field.polarized`, a matte): read every exposure pass,
linearise (the camera's ``encoding``), subtract the dark frame (integer frames: the black
level and the clipped-noise floor, :mod:`lightstage.field.noise_floor`), divide by the flat
field as it is, merge the passes to HDR (clipped pixels of a pass ignored; each pass divided by 2^stop),
undistort with OpenCV, divide by the light's intensity and by the light colour.
"""

from __future__ import annotations

import cv2
import numpy as np

from lightstage.capture import manifest as capmod
from lightstage.capture.manifest import Capture, CameraSpec
from lightstage.core.errors import CaptureError
from lightstage.field import noise_floor as floors

#: per process, each camera's noise floor (estimated once, not once per decoder)
_FLOORS: dict = {}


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
        self._floor: floors.NoiseFloor | None | bool = False      # False: not estimated yet
        #: per exposure stop, ``(light, saturated share of the subject, share at code 0)`` of
        #: every integer frame decoded (what a QA report shows per camera and pass)
        self.pass_stats: dict[float, list[tuple[int, float, float]]] = {}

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

    @property
    def noise_floor(self) -> floors.NoiseFloor | None:
        """The camera's clipped-noise floor (:mod:`lightstage.field.noise_floor`), estimated
        from :data:`~lightstage.field.noise_floor.SAMPLE_LIGHTS` frames of the base pass spread
        over the lights, the dark frame and the pixels outside the subject mask; None for float
        frames (they hold negative values: nothing is clipped) and where the pixels taken as
        dark are not (:func:`~lightstage.field.noise_floor.is_dark`): then the dark frame
        alone is subtracted (:meth:`linear`)."""
        if self._floor is False:
            ex = min(self.cap.exposures, key=lambda e: abs(e.stop))
            key = (str(self.cap.manifest_path), self.spec.name, ex.frames)
            if key not in _FLOORS:
                _FLOORS[key] = self._estimate_floor(ex)
            self._floor = _FLOORS[key]
        return self._floor

    def _estimate_floor(self, ex) -> floors.NoiseFloor | None:
        n = self.cap.n_lights
        lights = np.unique(np.linspace(0, n - 1, min(n, floors.SAMPLE_LIGHTS)).astype(int))
        frames = []
        for light in lights:
            codes, is_int = self.cap.read_frame(self.spec.name, int(light), ex.frames)
            if not is_int:
                return None
            frames.append(self.spec.encoding.to_linear(codes))
        outside = None if self.capture_mask is None else ~self.capture_mask
        floor = floors.estimate(np.stack(frames), self.dark, outside)
        return floor

    def signal(self, codes: np.ndarray, is_int: bool) -> np.ndarray:
        """:meth:`linear`, with an integer frame's black level and clipped-noise floor removed
        in the linear domain (:meth:`.noise_floor.NoiseFloor.remove`) instead of the dark
        frame alone."""
        floor = self.noise_floor if is_int else None
        if floor is None:
            return self.linear(codes)
        x = floor.remove(self.spec.encoding.to_linear(codes))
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
            if is_int:
                self._record_pass(ex.stop, light, codes)
            if ex.stop == shortest_stop:  # clipped here, the value is lost in every pass
                self.cap.check_saturation(self.cap.frame_path(self.spec.name, light, ex.frames),
                                          codes, is_int, self.capture_mask)
            estimate = self.signal(codes, is_int) / (2.0 ** ex.stop)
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
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is refused just below
            frame = self.undistort(total.astype(np.float32))
            frame /= (self.cap.intensity[light] * self.cap.color).astype(np.float32)
        self._check_range(frame, light)
        return frame

    def _record_pass(self, stop: float, light: int, codes: np.ndarray) -> None:
        saturated = np.any(codes >= capmod.SATURATION_LEVEL, axis=-1)
        region = self.capture_mask
        share = float(saturated[region].mean()) if region is not None and region.any() \
            else float(saturated.mean())
        self.pass_stats.setdefault(stop, []).append(
            (int(light), share, float(np.mean(codes <= 0.0))))

    def _check_range(self, frame: np.ndarray, light: int) -> None:
        """Refuse a frame whose calibrated values overflow float32 (a finite code divided by
        a small intensity, a flat field or an exposure stop), or come so near its limit that
        a sum over the lights would: the field would hold Inf."""
        limit = np.finfo(np.float32).max / max(self.cap.n_lights, 1)
        with np.errstate(invalid="ignore"):
            bad = ~(np.abs(frame) <= limit)
        if bad.any():
            y, x = np.argwhere(bad.any(axis=-1))[0]
            path = self.cap.frame_path(self.spec.name, light, self.cap.exposures[0].frames)
            raise CaptureError(path, f"{int(bad.any(axis=-1).sum())} pixel(s) overflow after "
                               f"calibration (pixel x={x}, y={y} becomes {frame[y, x].max():.3g}; "
                               f"intensity {self.cap.intensity[light].tolist()}, the limit is "
                               f"{limit:.3g}, float32's largest value over {self.cap.n_lights} "
                               "lights)")

