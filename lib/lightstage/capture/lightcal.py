"""Light directions from a mirror sphere's highlights (what a rig without a known mechanism needs).

A chrome ball photographed under each light shows that light as a small bright spot. Where the
spot sits on the ball gives the ball's normal ``n`` there, and the light lies along the mirror
reflection of the view direction ``v`` about it::

    l = 2 (n . v) n - v                                    (law of reflection)

Frame: the one photometric-stereo sets use and ``lightstage import-ps`` makes the stage frame,
x right, y up, z toward the camera, image row 0 at the top, pixel centres at integer
coordinates. Under **orthographic** viewing (the default) ``v = (0, 0, 1)`` everywhere, and a
pixel ``(u, v_px)`` on a ball of image centre ``(cx, cy)`` and radius ``r`` pixels has the normal
``n = ((u - cx) / r, -(v_px - cy) / r, sqrt(1 - n_x^2 - n_y^2))``. A **pinhole** camera is
supported when its ``K`` and the ball's centre and radius in camera coordinates are known
(:class:`PinholeSphere`): each pixel's ray then meets the ball at its own point and has its own
``v``. A small sphere far from a pinhole is close to orthographic; a large one seen from near is
not (the error grows with the angle the ball subtends).

Each highlight's direction is the radiance-weighted mean of the reflected directions over the
brightest blob's pixels. For a mirror ball in orthographic view equal image areas reflect equal
solid angles (the image area of a patch is ``r^2 n_z dOmega_n`` and its reflected solid angle
``4 n_z dOmega_n``), so this is the centroid of the light's own radiance on the sphere of
directions: unbiased for a round light at any position, and robust to a clipped (saturated)
highlight, whose plateau weighs evenly.

:func:`render_mirror_sphere` renders such images analytically (small disc lights, ambient,
supersampling) for tests and pictures.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lightstage.core import colour, imageio, writer
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger
from lightstage.core.sphere import normalize

log = get_logger(__name__)

FORMAT = "lightstage-light-calibration"
FRAME = ("x right, y up, z toward the camera (the stage frame of an import-ps capture); image "
         "row 0 at the top, pixel centres at integer coordinates")
#: A highlight must stand this far (share of full scale) above the sphere's median.
MIN_CONTRAST = 0.05
#: ``world_from_camera`` of a camera on +Z looking toward -Z with image y down = stage -Y.
FRONT_WORLD_FROM_CAMERA = np.diag([1.0, -1.0, -1.0])


class LightCalibrationError(LightstageError):
    """Chrome-sphere images from which the lights cannot be calibrated."""


def reflect(n: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Mirror reflection of the unit view vector ``v`` about the unit normal ``n``:
    ``l = 2 (n . v) n - v`` (both ``(..., 3)``, broadcast)."""
    return 2.0 * np.sum(n * v, axis=-1, keepdims=True) * n - v


# --- the sphere as the camera sees it --------------------------------------------------------

@dataclass(frozen=True)
class OrthographicSphere:
    """A mirror ball seen orthographically along -Z: its image circle, in pixels.

    center:  ``(cx, cy)`` the circle's centre (pixel-centre convention).
    radius:  the circle's radius in pixels.
    source:  where the circle came from (``mask``, ``images``, ``given``), for the record.
    """

    center: tuple[float, float]
    radius: float
    source: str = "given"

    projection = "orthographic"

    def normals(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals ``(..., 3)`` of the ball at pixels ``(u, v)`` and where they are on it."""
        x = (np.asarray(u, dtype=np.float64) - self.center[0]) / self.radius
        y = -(np.asarray(v, dtype=np.float64) - self.center[1]) / self.radius
        rho2 = x * x + y * y
        on = rho2 < 1.0
        z = np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0))
        return np.stack([x, y, z], axis=-1), on

    def reflected(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Directions ``(..., 3)`` the ball reflects into pixels ``(u, v)``, and where valid."""
        n, on = self.normals(u, v)
        return reflect(n, np.array([0.0, 0.0, 1.0])), on

    def region(self, width: int, height: int, margin: float = 1.0) -> np.ndarray:
        """Pixels ``bool (H, W)`` whose centres lie at least ``margin`` pixels inside the rim."""
        u, v = np.meshgrid(np.arange(width), np.arange(height))
        d = np.hypot(u - self.center[0], v - self.center[1])
        return d <= self.radius - margin

    def to_dict(self) -> dict:
        return {"center": [float(self.center[0]), float(self.center[1])],
                "radius": float(self.radius), "source": self.source}


@dataclass(frozen=True)
class PinholeSphere:
    """A mirror ball of known position seen by an OpenCV pinhole camera.

    K:                  3x3 intrinsics (pixel centres at integer coordinates).
    center:             the ball's centre in camera coordinates (x right, y down, z forward),
                        metres.
    radius:             the ball's radius, metres.
    world_from_camera:  3x3 rotation taking camera-frame directions to the output frame. The
                        default (``diag(1, -1, -1)``) is the frame of a camera on +Z looking
                        toward -Z: x right, y up, z toward the camera, like the orthographic case.
    """

    K: np.ndarray
    center: np.ndarray
    radius: float
    world_from_camera: np.ndarray = field(default_factory=lambda: FRONT_WORLD_FROM_CAMERA.copy())
    source: str = "given"

    projection = "pinhole"

    def _hits(self, u, v):
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        K = np.asarray(self.K, dtype=np.float64)
        x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
        y = (v - K[1, 2]) / K[1, 1]
        ray = normalize(np.stack([x, y, np.ones_like(x)], axis=-1))       # camera frame
        c = np.asarray(self.center, dtype=np.float64)
        b = ray @ c                                                        # ray . centre
        disc = b * b - (c @ c - self.radius ** 2)
        on = disc > 0
        t = b - np.sqrt(np.maximum(disc, 0.0))                             # nearer hit
        point = t[..., None] * ray
        return ray, point, on

    def reflected(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Directions ``(..., 3)`` (output frame) the ball reflects into pixels ``(u, v)``."""
        ray, point, on = self._hits(u, v)
        n = normalize(point - np.asarray(self.center, dtype=np.float64))
        light_camera = reflect(n, -ray)                                    # view = -ray
        return light_camera @ np.asarray(self.world_from_camera).T, on

    def region(self, width: int, height: int, margin: float = 1.0) -> np.ndarray:
        """Pixels whose rays meet the ball, shrunk by ``margin`` pixels (erosion)."""
        u, v = np.meshgrid(np.arange(width), np.arange(height))
        _, _, on = self._hits(u, v)
        k = int(np.ceil(margin))
        if k > 0:
            on = cv2.erode(on.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
        return on

    @property
    def image_circle(self) -> tuple[tuple[float, float], float]:
        """The ball's image centre and approximate radius in pixels (for pictures)."""
        c = np.asarray(self.center, dtype=np.float64)
        K = np.asarray(self.K, dtype=np.float64)
        p = K @ (c / c[2])
        return (float(p[0]), float(p[1])), float(K[0, 0] * self.radius / np.linalg.norm(c))

    def to_dict(self) -> dict:
        centre_px, radius_px = self.image_circle
        return {"center": list(centre_px), "radius": radius_px, "source": self.source,
                "K": np.asarray(self.K).tolist(),
                "center_camera_m": np.asarray(self.center, dtype=float).tolist(),
                "radius_m": float(self.radius),
                "world_from_camera": np.asarray(self.world_from_camera).tolist()}


# --- finding the sphere ----------------------------------------------------------------------

def edge_points(alpha: np.ndarray, level: float = 0.5) -> np.ndarray:
    """Sub-pixel points ``(k, 2)`` (x, y) where ``alpha (H, W)`` crosses ``level`` between
    horizontally or vertically adjacent pixel centres (linear interpolation)."""
    a = np.asarray(alpha, dtype=np.float64)
    pts = []
    for axis in (1, 0):
        lo = a[:, :-1] if axis == 1 else a[:-1, :]
        hi = a[:, 1:] if axis == 1 else a[1:, :]
        cross = (lo - level) * (hi - level) < 0
        ys, xs = np.nonzero(cross)
        t = (level - lo[ys, xs]) / (hi[ys, xs] - lo[ys, xs])
        if axis == 1:
            pts.append(np.stack([xs + t, ys], axis=1))
        else:
            pts.append(np.stack([xs, ys + t], axis=1))
    return np.concatenate(pts).astype(np.float64)


def fit_circle(points: np.ndarray) -> tuple[float, float, float]:
    """Centre and radius of the circle through ``points (k, 2)``: an algebraic (Kasa) fit,
    refined geometrically with a robust (soft-L1) loss so that stray edge points (a stand, a
    reflection) pull little."""
    from scipy.optimize import least_squares
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 3:
        raise ValueError("a circle needs at least three points")
    A = np.column_stack([2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))])
    sol, *_ = np.linalg.lstsq(A, (p ** 2).sum(axis=1), rcond=None)
    cx, cy = sol[0], sol[1]
    r = np.sqrt(max(sol[2] + cx * cx + cy * cy, 1e-12))

    def residuals(q):
        return np.hypot(p[:, 0] - q[0], p[:, 1] - q[1]) - q[2]

    fit = least_squares(residuals, [cx, cy, r], loss="soft_l1", f_scale=1.0)
    return float(fit.x[0]), float(fit.x[1]), float(abs(fit.x[2]))


def _largest_component(binary: np.ndarray) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    if n < 2:
        return np.zeros(binary.shape, dtype=bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    blob = labels == best
    # fill holes (a highlight, a dark reflection): background not connected to the border
    _, outside = cv2.connectedComponents((~blob).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([outside[0], outside[-1], outside[:, 0], outside[:, -1]]))
    return blob | (~blob & ~np.isin(outside, border))


def sphere_from_mask(mask: np.ndarray, source: str = "mask") -> OrthographicSphere:
    """The ball's image circle from a mask ``(H, W)`` (values in [0, 1]; anti-aliased edges are
    used to sub-pixel precision): the edge of its largest blob, fitted with a circle."""
    alpha = np.clip(np.asarray(mask, dtype=np.float64), 0.0, 1.0)
    blob = _largest_component(alpha >= 0.5)
    if blob.sum() < 30:
        raise ValueError("the mask has no blob large enough to be a sphere")
    near = cv2.dilate(blob.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    pts = edge_points(np.where(near, alpha, 0.0))
    cx, cy, r = fit_circle(pts)
    return OrthographicSphere((cx, cy), r, source)


def find_sphere(luminance: np.ndarray) -> OrthographicSphere:
    """The ball's image circle from its images alone ``(n, H, W)``.

    The per-pixel median over the images keeps the ball's dim reflection of the room and drops
    the highlights (each pixel holds one in at most a few images). When Otsu's threshold of
    that image leaves one round blob (a ball brighter than a dark background, as under
    ambient light), its outline is fitted with a circle and refined to where the image crosses
    the threshold, to a fraction of a pixel. Otherwise (a faint ball, a stand, a background as
    bright as the ball) OpenCV's Hough transform picks the most circular edge, good to a pixel
    or two. A mask is more reliable for real sets; this is for when there is none.
    """
    stack = np.asarray(luminance, dtype=np.float32)
    base = np.median(stack, axis=0) if len(stack) >= 3 else stack.min(axis=0)
    top = float(np.percentile(base, 99.5))
    if top <= 0:
        raise ValueError("the images are black where the sphere should be")
    stretched = np.clip(base / top, 0.0, 1.0)
    circle = _otsu_circle(stretched)
    source = "images (threshold)"
    if circle is None:
        circle = _hough_circle(np.sqrt(stretched))                 # lift the dim reflection
        source = "images (Hough)"
    if circle is None:
        raise ValueError("no round blob or circular edge stands out")
    cx, cy, r = circle
    if r < 5:
        raise ValueError(f"the circle found is too small (radius {r:.1f} px)")
    return OrthographicSphere((cx, cy), r, source)


def _otsu_circle(image: np.ndarray):
    """A circle fitted to the outline of the largest Otsu blob of ``image`` (values in [0, 1]),
    refined on where the image crosses the rim's mid-level (halfway between the ball just
    inside and the background just outside); None when the blob is not round."""
    codes = np.round(image * 255).astype(np.uint8)
    _, binary = cv2.threshold(codes, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    blob = _largest_component(binary > 0)
    if blob.sum() < 30:
        return None
    cx, cy, r = fit_circle(edge_points(blob.astype(np.float64)))
    u, v = np.meshgrid(np.arange(image.shape[1]), np.arange(image.shape[0]))
    inside = np.hypot(u - cx, v - cy) <= r
    if (blob & inside).sum() / max((blob | inside).sum(), 1) < 0.9:
        return None
    # the rim's own mid-level: halfway between the ball just inside and the background outside
    d = np.hypot(u - cx, v - cy) - r
    ring = np.abs(d) <= 3.0
    mid = 0.5 * (np.median(image[(d > -5) & (d < -2)]) + np.median(image[(d > 2) & (d < 5)]))
    pts = edge_points(image, level=float(mid))
    row = np.clip(np.round(pts[:, 1]).astype(int), 0, image.shape[0] - 1)
    col = np.clip(np.round(pts[:, 0]).astype(int), 0, image.shape[1] - 1)
    near = ring[row, col]
    return fit_circle(pts[near]) if near.sum() > 20 else (cx, cy, r)


def _hough_circle(image: np.ndarray):
    """The strongest circle of OpenCV's Hough transform (gradient variant), or None."""
    codes = cv2.GaussianBlur(np.round(image * 255).astype(np.uint8), (5, 5), 1.5)
    found = cv2.HoughCircles(codes, cv2.HOUGH_GRADIENT_ALT, dp=1.5, minDist=20, param1=300,
                             param2=0.8, minRadius=10, maxRadius=0)
    if found is None:
        return None
    cx, cy, r = (float(x) for x in found[0][0])
    return cx, cy, r


# --- highlights ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Highlight:
    """One image's highlight.

    direction:   unit light direction ``(3,)`` (output frame).
    pixel:       ``(u, v)`` radiance-weighted centroid of the highlight, pixels.
    confidence:  in [0, 1]: 1 for one clear, compact blob well inside the rim; lower when a
                 second blob competes, the highlight is faint, or it sits near the rim (where a
                 pixel of error turns the direction most, and the light grazes the ball).
    peak:        the brightest luminance on the ball.
    area:        pixels in the blob above half the peak's height over the background.
    saturated:   whether the blob's peak is clipped (>= 0.999 of full scale).
    """

    direction: np.ndarray
    pixel: tuple[float, float]
    confidence: float
    peak: float
    area: int
    saturated: bool

    def to_dict(self) -> dict:
        return {"pixel": [float(self.pixel[0]), float(self.pixel[1])],
                "confidence": float(self.confidence), "peak": float(self.peak),
                "area": int(self.area), "saturated": bool(self.saturated)}


def find_highlight(luminance: np.ndarray, sphere, name: str = "image") -> Highlight:
    """The highlight of one image ``(H, W)`` on ``sphere`` (:class:`OrthographicSphere` or
    :class:`PinholeSphere`).

    The ball's pixels at least a pixel inside the rim are searched; the background level is
    their median; the blobs above half the peak's height over it are found (8-connected), and
    the one with the most energy above the background is the highlight (a hot pixel or a
    weaker stray reflection loses). Its direction is the weighted mean of the reflected
    directions over the blob grown by two pixels (to take in its anti-aliased edge), weights
    the luminance above the background. Raises ValueError when no highlight stands out.
    """
    L = np.asarray(luminance, dtype=np.float64)
    H, W = L.shape
    region = sphere.region(W, H, margin=1.0)
    if region.sum() < 10:
        raise ValueError("the sphere covers too few pixels")
    values = L[region]
    background = float(np.median(values))
    peak = float(values.max())
    if peak - background < MIN_CONTRAST:
        raise ValueError(f"no highlight on the sphere (brightest {peak:.3f}, "
                         f"median {background:.3f})")
    threshold = background + 0.5 * (peak - background)
    binary = ((L >= threshold) & region).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    energy = np.bincount(labels.ravel(), weights=np.clip(L - background, 0, None).ravel(),
                         minlength=n)[1:]
    order = np.argsort(energy)[::-1]
    best = 1 + int(order[0])
    blob = labels == best
    grown = cv2.dilate(blob.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    ys, xs = np.nonzero(grown)
    w = np.clip(L[ys, xs] - background, 0.0, None)
    dirs, on = sphere.reflected(xs.astype(np.float64), ys.astype(np.float64))
    w = w * on
    if w.sum() <= 0:
        raise ValueError("the highlight has no weight on the sphere")
    direction = normalize((w[:, None] * dirs).sum(axis=0))
    pixel = (float((w * xs).sum() / w.sum()), float((w * ys).sum() / w.sum()))
    # confidence: unambiguous x bright enough x away from the rim
    rival = float(energy[order[1]] / energy[order[0]]) if len(order) > 1 else 0.0
    contrast = float(np.clip((peak - background) / (4 * MIN_CONTRAST), 0.0, 1.0))
    n_view = normalize(direction + _view_of(sphere, pixel))       # the ball's normal there
    facing = float(np.clip(n_view @ _view_of(sphere, pixel) / 0.3, 0.0, 1.0))
    rim = region & ~sphere.region(W, H, margin=3.0)
    touches_rim = bool((blob & rim).any())
    confidence = (1.0 - rival) * contrast * facing * (0.5 if touches_rim else 1.0)
    return Highlight(direction, pixel, float(confidence), peak, int(stats[best, cv2.CC_STAT_AREA]),
                     bool(L[blob].max() >= 0.999))


def _view_of(sphere, pixel) -> np.ndarray:
    """The unit vector toward the camera at ``pixel`` (output frame)."""
    if sphere.projection == "orthographic":
        return np.array([0.0, 0.0, 1.0])
    ray, _, _ = sphere._hits(np.array(pixel[0]), np.array(pixel[1]))
    return -(np.asarray(sphere.world_from_camera) @ ray)


# --- calibration -----------------------------------------------------------------------------

@dataclass
class LightCalibration:
    """Light directions recovered from chrome-sphere images, with what they rest on."""

    directions: np.ndarray              # (n, 3) unit, output frame
    images: list[str]
    sphere: OrthographicSphere | PinholeSphere
    highlights: list[Highlight]
    reference: dict | None = None       # set by compare(): the known lights and the differences

    @property
    def confidence(self) -> np.ndarray:
        return np.array([h.confidence for h in self.highlights])

    def to_dict(self) -> dict:
        return {
            "format": FORMAT, "version": 1,
            "frame": FRAME,
            "projection": self.sphere.projection,
            "view": [0.0, 0.0, 1.0] if self.sphere.projection == "orthographic" else "per pixel",
            "directions": self.directions.tolist(),
            "images": list(self.images),
            "confidence": self.confidence.tolist(),
            "highlights": [h.to_dict() for h in self.highlights],
            "sphere": self.sphere.to_dict(),
            **({"reference": self.reference} if self.reference else {}),
        }

    def compare(self, known: np.ndarray, source: str = "") -> np.ndarray:
        """Angular differences (degrees) from ``known (n, 3)`` light directions, recorded in
        :attr:`reference` (and the JSON) with their mean, median and maximum."""
        known = np.asarray(known, dtype=np.float64)
        if known.shape != self.directions.shape:
            raise LightCalibrationError(source or None, f"{len(known)} reference directions "
                                        f"for {len(self.directions)} images")
        diff = angular_differences(self.directions, known)
        self.reference = {"source": str(source), "differences_deg": diff.tolist(),
                          "mean_deg": float(diff.mean()), "median_deg": float(np.median(diff)),
                          "max_deg": float(diff.max())}
        return diff

    def write(self, path, inputs=()) -> None:
        """Write the calibration as JSON (atomically; never over one of ``inputs`` or a file
        this tool did not write), stamped by the writer."""
        path = Path(path)
        text = json.dumps({**self.to_dict(), **writer.json_stamp()}, indent=1)
        # one line per vector: collapse the innermost arrays of numbers
        text = re.sub(r"\[\s*([-+0-9.eE]+(?:,\s*[-+0-9.eE]+)*)\s*\]",
                      lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]",
                      text)
        with writer.file_output(path, inputs=inputs) as tmp:
            Path(tmp).write_text(text + "\n")
        log.info("wrote %s: %d light directions", path, len(self.directions))


def luminance_of(pixels: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance ``(H, W)`` of an ``(H, W, 3)`` image."""
    return colour.luminance(np.asarray(pixels, dtype=np.float32))


def read_images(paths) -> np.ndarray:
    """Luminance ``(n, H, W)`` of chrome-sphere images, all of one size."""
    stack, size = [], None
    for path in paths:
        pixels, info = imageio.read_image(path, LightCalibrationError, channels=3)
        if size is None:
            size = (info.width, info.height)
        elif (info.width, info.height) != size:
            raise LightCalibrationError(path, f"is {info.width}x{info.height}; the first image "
                                        f"is {size[0]}x{size[1]}")
        if not np.all(np.isfinite(pixels)):
            raise LightCalibrationError(path, "has NaN or Inf pixels")
        stack.append(luminance_of(pixels))
    if not stack:
        raise LightCalibrationError(None, "no chrome-sphere images given")
    return np.stack(stack)


def calibrate(images, mask=None, sphere=None) -> LightCalibration:
    """Light directions from chrome-sphere images.

    images:  image paths (one per light, in light order).
    mask:    a mask image path (or array) of the ball: its circle is fitted to sub-pixel
             precision. Without it (and without ``sphere``) the ball is found in the images
             (:func:`find_sphere`).
    sphere:  an :class:`OrthographicSphere` or :class:`PinholeSphere` to use as it is.
    """
    paths = [Path(p) for p in images]
    stack = read_images(paths)
    H, W = stack.shape[1:]
    if sphere is None:
        if mask is not None:
            if isinstance(mask, (str, Path)):
                pixels, info = imageio.read_image(mask, LightCalibrationError, channels=3)
                if (info.width, info.height) != (W, H):
                    raise LightCalibrationError(mask, f"mask is {info.width}x{info.height}; "
                                                f"the images are {W}x{H}")
                mask_pixels = pixels.max(axis=-1)
            else:
                mask_pixels = np.asarray(mask, dtype=np.float64)
            try:
                sphere = sphere_from_mask(mask_pixels)
            except ValueError as e:
                raise LightCalibrationError(mask if isinstance(mask, (str, Path)) else None,
                                            f"cannot find the sphere in the mask: {e}") from None
        else:
            try:
                sphere = find_sphere(stack)
            except ValueError as e:
                raise LightCalibrationError(paths[0], f"cannot find the sphere in the images "
                                            f"({e}); give a mask") from None
    log.info("sphere: %s", sphere.to_dict())
    highlights = []
    for path, lum in zip(paths, stack):
        try:
            h = find_highlight(lum, sphere)
        except ValueError as e:
            raise LightCalibrationError(path, str(e)) from None
        if h.confidence < 0.5:
            log.warning("%s: low confidence %.2f in the highlight at (%.1f, %.1f)", path,
                        h.confidence, *h.pixel)
        highlights.append(h)
    directions = np.stack([h.direction for h in highlights])
    return LightCalibration(directions, [str(p) for p in paths], sphere, highlights)


def angular_differences(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles in degrees between corresponding unit directions of ``a`` and ``b`` ``(n, 3)``."""
    a = normalize(np.asarray(a, dtype=np.float64))
    b = normalize(np.asarray(b, dtype=np.float64))
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def write_picture(path, luminance: np.ndarray, calibration: LightCalibration,
                  inputs=()) -> None:
    """A PNG of the brightest of the images (tone-mapped), the sphere's outline (green) and each
    highlight (a cross with its light index; yellow when confident, red below 0.5)."""
    stack = np.asarray(luminance, dtype=np.float32)
    base = np.sqrt(np.clip(stack.max(axis=0), 0.0, 1.0))
    canvas = np.ascontiguousarray(np.repeat((base * 255).astype(np.uint8)[..., None], 3, axis=2))
    shift = 4                                                   # sub-pixel drawing, 1/16 px
    s = 1 << shift
    sphere = calibration.sphere
    if sphere.projection == "orthographic":
        centre, radius = sphere.center, sphere.radius
        cv2.circle(canvas, (int(round(centre[0] * s)), int(round(centre[1] * s))),
                   int(round(radius * s)), (0, 200, 0), 1, cv2.LINE_AA, shift)
    else:
        on = sphere.region(canvas.shape[1], canvas.shape[0], margin=0.0).astype(np.uint8)
        contours, _ = cv2.findContours(on, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(canvas, contours, -1, (0, 200, 0), 1, cv2.LINE_AA)
    for i, h in enumerate(calibration.highlights):
        bgr = (0, 230, 255) if h.confidence >= 0.5 else (0, 0, 255)
        cv2.drawMarker(canvas, (int(round(h.pixel[0])), int(round(h.pixel[1]))), bgr,
                       cv2.MARKER_CROSS, 7, 1, cv2.LINE_AA)
        cv2.putText(canvas, str(i), (int(h.pixel[0]) + 4, int(h.pixel[1]) - 4),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.3, bgr, 1, cv2.LINE_AA)
    imageio.write_png(path, canvas[..., ::-1].astype(np.float32) / 255.0, inputs=inputs)
    log.info("wrote %s", path)


# --- a renderer for tests and pictures -------------------------------------------------------

def render_mirror_sphere(directions, width: int, height: int, center, radius: float, *,
                         light_radius_deg: float = 2.0, light_radiance: float = 4.0,
                         ambient: float = 0.05, reflectance: float = 0.8,
                         background: float = 0.0, supersample: int = 4) -> np.ndarray:
    """Images ``float32 (n, H, W)`` of a mirror ball seen orthographically along -Z, one per
    light, rendered analytically.

    directions:        ``(n, 3)`` unit light directions (x right, y up, z toward the camera).
    width, height:     image size in pixels.
    center, radius:    the ball's image circle, pixels (pixel centres at integer coordinates).
    light_radius_deg:  each light is a disc of this angular radius, of uniform radiance
                       ``light_radiance``.
    ambient:           radiance of the rest of the sky (uniform).
    reflectance:       the mirror's reflectance (chrome is about 0.6 to 0.8).
    background:        value of pixels off the ball.
    supersample:       sub-samples per pixel along each axis (anti-aliasing of the rim and of
                       the lights' edges): each pixel is the mean of ``supersample^2`` rays.

    Values are not clipped: clip and quantise them to mimic a camera.
    """
    d = normalize(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
    s = int(supersample)
    offsets = (np.arange(s) + 0.5) / s - 0.5
    u = np.arange(width)[None, :, None, None] + offsets[None, None, None, :]
    v = np.arange(height)[:, None, None, None] + offsets[None, None, :, None]
    u, v = np.broadcast_arrays(u, v)                               # (H, W, s, s)
    sphere = OrthographicSphere(tuple(center), float(radius))
    r, on = sphere.reflected(u, v)                                 # (H, W, s, s, 3)
    cos_disc = np.cos(np.radians(light_radius_deg))
    out = np.empty((len(d), height, width), dtype=np.float32)
    for i, l in enumerate(d):
        inside = (r @ l) >= cos_disc
        sample = np.where(on, reflectance * np.where(inside, light_radiance, ambient), background)
        out[i] = sample.mean(axis=(2, 3))
    return out
