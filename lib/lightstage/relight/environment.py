"""Lighting environments: lat-long radiance maps, and their projection onto a light basis.

The central type is :class:`Environment`: scene-linear radiance ``float32 (h, w, 3)`` in a
lat-long layout, in a stated working colour space, with a rotation about +Y kept as a number
(never resampled into the pixels). The conventions are the capture spec's ("Environment maps"):

- **Lat-long** (OpenEXR / UsdLuxDomeLight): +Y up (row 0 is the zenith), the image centre looks
  along +Z, the column a quarter width left of the centre along +X, the edges along -Z. Column
  ``u`` in [0, 1) is azimuth ``theta = 2 pi (0.5 - u)``, row ``v`` inclination ``phi = pi v``
  (:mod:`lightstage.core.sphere`).
- **Angular probes and mirrored balls** are as a camera on +Z, looking toward -Z with +Y up, sees
  the probe: image ``u`` right (+X), ``v`` up (+Y) over [-1, 1], the centre looks along +Z and
  the rim along -Z. With ``a = acos(d_z)`` and ``q = sqrt(d_x^2 + d_y^2)``: angular map
  ``(u, v) = (d_x, d_y) (a / pi) / q``, mirrored ball ``(u, v) = (d_x, d_y) sin(a / 2) / q``.
  :func:`load` turns them into lat-longs.
- **Rotation** about +Y by the right-hand rule: a positive angle turns +Z toward +X. The rotated
  environment's radiance in direction ``w`` is the original's in ``R^-1 w``.

:func:`project` filters an environment down to a light basis: ``Lbar_i``, the mean radiance
over light ``i``'s cell, so that relighting is eq. 4, ``sum_i R_i Lbar_i dOmega_i``. On the
paper's grid the weights are the exact solid angles of the overlaps of pixels and cells.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse
from scipy.spatial import cKDTree

from lightstage.core import colour, imageio, sphere
from lightstage.core.basis import LightBasis
from lightstage.core.errors import EnvironmentMapError, LightstageError
from lightstage.core.log import get_logger

log = get_logger(__name__)

TWO_PI = sphere.TWO_PI
LAYOUTS = ("auto", "latlong", "angular", "mirrorball")
#: Share of a map's energy that negative pixel values may carry before :func:`load` refuses it
#: (smaller negatives, e.g. filter ringing around a sun, are clamped to 0 with a warning).
NEGATIVE_TOLERANCE = 1e-3


# --- The central type ------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Environment:
    """A lighting environment: lat-long radiance plus a rotation about +Y.

    radiance:      ``float32 (h, w, 3)`` scene-linear radiance, lat-long layout (see module
                   docstring); stored read-only.
    color_space:   the OCIO colour space of ``radiance`` (the working space).
    source:        where it came from (a path), or None.
    rotation_deg:  rotation about +Y, right-hand rule (positive turns +Z toward +X), applied
                   analytically by :func:`project` and :meth:`radiance_at`, so any angle is
                   exact; :meth:`rotated_image` gives the resampled pixels for pictures.
    metadata:      what :func:`load` learnt (file layout, file colour space, size).
    """

    radiance: np.ndarray
    color_space: str = colour.LINEAR_REC709
    source: str | None = None
    rotation_deg: float = 0.0
    metadata: dict = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        r = self.radiance
        if not (isinstance(r, np.ndarray) and r.dtype == np.float32 and r.flags.c_contiguous
                and not r.flags.writeable):
            r = np.array(r, dtype=np.float32, copy=True, order="C")
            r.flags.writeable = False
        if r.ndim != 3 or r.shape[2] != 3 or r.shape[0] < 1 or r.shape[1] < 1:
            raise ValueError(f"radiance must be (h, w, 3), got {r.shape}")
        object.__setattr__(self, "radiance", r)
        object.__setattr__(self, "rotation_deg", float(self.rotation_deg) % 360.0)

    def __repr__(self) -> str:
        return (f"Environment({self.width}x{self.height}, {self.color_space!r}, "
                f"rotation_deg={self.rotation_deg:g}, source={self.source!r})")

    # -- shape ---------------------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.radiance.shape[1]

    @property
    def height(self) -> int:
        return self.radiance.shape[0]

    # -- new environments from this one ---------------------------------------------------------
    def rotated(self, degrees: float) -> "Environment":
        """This environment turned by ``degrees`` about +Y (right-hand rule: positive turns +Z
        toward +X), on top of any rotation it has. Exact: nothing is resampled."""
        return dataclasses.replace(self, rotation_deg=self.rotation_deg + float(degrees))

    def scaled(self, k: float) -> "Environment":
        """Radiance times ``k`` (``k >= 0``)."""
        k = float(k)
        if not np.isfinite(k) or k < 0:
            raise ValueError(f"scale must be finite and >= 0, got {k}")
        return dataclasses.replace(self, radiance=self.radiance * np.float32(k), _cache={})

    def exposed(self, ev: float) -> "Environment":
        """Radiance times ``2^ev`` (photographic stops)."""
        return self.scaled(2.0 ** float(ev))

    # -- queries -------------------------------------------------------------------------------
    def rotated_image(self) -> np.ndarray:
        """The lat-long pixels of the rotated environment, ``float32 (h, w, 3)``.

        A rotation by ``alpha`` about +Y shifts the image left by ``alpha / 360`` of its width.
        A fractional shift is resampled exactly for the piecewise-constant map (each new pixel
        is the mean over its footprint, a blend of two neighbours), so the integral is kept.
        """
        shift = self.rotation_deg / 360.0 * self.width
        whole = int(np.floor(shift))
        frac = np.float32(shift - whole)
        img = np.roll(self.radiance, -whole, axis=1)
        if frac:
            img = (1 - frac) * img + frac * np.roll(img, -1, axis=1)
        return np.ascontiguousarray(img, dtype=np.float32)

    def radiance_at(self, w) -> np.ndarray:
        """Radiance ``(..., 3)`` of the (rotated) environment in unit directions ``w (..., 3)``:
        the pixel the direction falls in (the map is constant over each pixel)."""
        w = np.asarray(w, dtype=np.float64)
        world_from_original = sphere.rotation_y(self.rotation_deg)
        original = w @ world_from_original  # R^-1 w for every row (R orthonormal)
        u, v = sphere.latlong_coordinates(original)
        col = np.floor(u * self.width).astype(np.int64) % self.width
        row = np.clip(np.floor(v * self.height).astype(np.int64), 0, self.height - 1)
        return self.radiance[row, col].astype(np.float64)

    def integral(self) -> np.ndarray:
        """``(3,)`` integral of radiance over the sphere: ``sum L dOmega`` (rotation-invariant)."""
        sa = sphere.latlong_solid_angles(self.width, self.height)
        return np.einsum("hwc,h->c", self.radiance.astype(np.float64), sa)

    def write(self, path) -> None:
        """Write the rotated lat-long as a float EXR tagged with its colour space, atomically."""
        imageio.write_image(path, self.rotated_image(),
                            attributes={"oiio:ColorSpace": self.color_space})
        log.info("wrote environment %s (%dx%d, %s)", path, self.width, self.height,
                 self.color_space)


def from_array(latlong, color_space: str = colour.LINEAR_REC709, source: str | None = None,
               rotation_deg: float = 0.0) -> Environment:
    """An environment from a lat-long array ``(h, w, 3)`` (or ``(h, w)`` grey) of radiance.

    color_space: the array's colour space (kept as the environment's working space).
    Any ``h, w`` are accepted (the layout's maths does not need 2:1); values must be finite.
    """
    a = np.asarray(latlong, dtype=np.float32)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"a lat-long must be (h, w, 3) or (h, w), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{int(np.sum(~np.isfinite(a)))} non-finite radiance values")
    return Environment(a, color_space, source, rotation_deg)


def constant(value, width: int = 64, height: int = 32,
             color_space: str = colour.LINEAR_REC709) -> Environment:
    """A uniform environment of radiance ``value`` (a number or RGB)."""
    rgb = np.broadcast_to(np.asarray(value, dtype=np.float32), (3,))
    return from_array(np.broadcast_to(rgb, (height, width, 3)), color_space, source="constant")


# --- Reading files ---------------------------------------------------------------------------

def _is_pfm(path: str) -> bool:
    with open(path, "rb") as f:
        return f.read(2) in (b"PF", b"Pf")


def _rgb(pixels: np.ndarray, info: imageio.ImageInfo, path: str) -> np.ndarray:
    c = pixels.shape[2]
    if c == 1:
        return np.repeat(pixels, 3, axis=2)
    if c == 2:
        raise EnvironmentMapError(path, "has 2 channels; an environment map needs 1 (grey) "
                                        "or 3 or more (RGB, extra channels ignored)")
    names = [n.split(".")[-1].upper() for n in info.channel_names]
    if all(x in names for x in "RGB"):
        return pixels[..., [names.index("R"), names.index("G"), names.index("B")]]
    return pixels[..., :3]


def _check_values(pixels: np.ndarray, path: str, solid_angle: np.ndarray) -> np.ndarray:
    bad = ~np.isfinite(pixels)
    if bad.any():
        bad_px = bad.any(axis=2)
        row, col = np.argwhere(bad_px)[0]
        kinds = "/".join(k for k, m in (("NaN", np.isnan(pixels)), ("Inf", np.isinf(pixels)))
                         if m.any())
        raise EnvironmentMapError(path, f"has {int(bad_px.sum())} pixel(s) with {kinds} values "
                                        f"(the first at row {row}, column {col})")
    neg = pixels < 0
    if neg.any():
        weight = solid_angle[..., None]
        negative = float(np.sum(np.where(neg, -pixels, 0.0) * weight))
        positive = float(np.sum(np.where(neg, 0.0, pixels) * weight))
        share = negative / max(positive + negative, 1e-300)
        lowest = float(pixels.min())
        if share > NEGATIVE_TOLERANCE:
            raise EnvironmentMapError(
                path, f"has {int(neg.any(axis=2).sum())} pixel(s) with negative radiance (down "
                      f"to {lowest:.4g}), {100 * share:.2g}% of the map's energy: radiance "
                      f"cannot be negative (is this a data map, or in another colour space?)")
        log.warning("%s: clamped %d slightly negative pixel value(s) (down to %.3g, %.2g%% of "
                    "the energy) to 0", path, int(neg.sum()), lowest, 100 * share)
        pixels = np.maximum(pixels, 0.0)
    return pixels


def _layout(layout: str, width: int, height: int, path: str) -> str:
    if layout not in LAYOUTS:
        raise EnvironmentMapError(path, f"unknown layout {layout!r}; use one of "
                                        f"{', '.join(LAYOUTS)}")
    if layout == "auto":
        if width == 2 * height:
            return "latlong"
        if width == height:
            return "angular"
        raise EnvironmentMapError(path, f"is {width}x{height}: a lat-long map must be 2:1 and "
                                        "an angular probe or mirrored ball 1:1")
    if layout == "latlong" and width != 2 * height:
        raise EnvironmentMapError(path, f"is {width}x{height}, not 2:1 as a lat-long map must be")
    if layout in ("angular", "mirrorball") and width != height:
        raise EnvironmentMapError(path, f"is {width}x{height}, not square as a {layout} probe "
                                        "must be")
    return layout


def _resolution(resolution, default_width: int) -> tuple[int, int]:
    if resolution is None:
        w = int(default_width)
        return w, max(1, w // 2)
    if np.ndim(resolution) == 0:
        return _resolution((int(resolution), max(1, int(resolution) // 2)), default_width)
    w, h = (int(x) for x in resolution)
    if w < 1 or h < 1:
        raise ValueError(f"resolution must be positive, got {w}x{h}")
    return w, h


def load(path, *, layout: str = "auto", colorspace: str | None = None,
         working_space: str = colour.LINEAR_REC709, config=None, resolution=None,
         supersample: int = 4) -> Environment:
    """Read an environment map from any file OpenImageIO reads (.hdr, .exr, .pfm, .tif, ...).

    path:           the image file.
    layout:         ``"auto"`` (2:1 is a lat-long, 1:1 an angular probe, as Debevec's probes
                    are), ``"latlong"``, ``"angular"`` or ``"mirrorball"``.
    colorspace:     the file's colour space, overriding what the file says (the CLI's
                    ``--env-colorspace``); otherwise :func:`lightstage.core.colour.file_colorspace`,
                    and for untagged files ``"Linear Rec.709 (sRGB)"`` (the spec's default).
    working_space:  the scene-linear colour space the radiance is converted to (OCIO).
    config:         the OCIO config (None: ``$OCIO`` or the built-in one).
    resolution:     lat-long size of the result, ``width`` (height = width / 2) or
                    ``(width, height)``. Probes default to width = 2 x the probe's diameter;
                    lat-longs keep their size unless given (resampling keeps every output
                    pixel's mean radiance exact for the piecewise-constant map).
    supersample:    sub-samples per axis and lat-long pixel when converting a probe (bilinear
                    look-ups, weighted by their exact solid angles).

    A PFM file's rows are flipped back (PFM stores them bottom-to-top and OpenImageIO 3.2
    returns them as stored). Bad input raises :class:`EnvironmentMapError` naming the file:
    unreadable, NaN/Inf pixels, significantly negative radiance, a size that does not fit the
    layout, an unknown colour space, 2 channels.
    """
    path = os.fspath(path)
    cfg = colour.as_config(config)
    pixels, info = imageio.read_image(path, error=EnvironmentMapError)
    if _is_pfm(path):
        pixels = pixels[::-1]  # OIIO returns PFM rows as stored: bottom to top
    pixels = _rgb(pixels, info, path)
    height, width = pixels.shape[:2]
    layout = _layout(layout, width, height, path)

    try:
        if colorspace is not None:
            src = colour.colorspace(colorspace, cfg)
        else:
            src = colour.file_colorspace(info, cfg) or colour.LINEAR_REC709
        dst = colour.colorspace(working_space, cfg)
    except LightstageError as e:
        raise EnvironmentMapError(path, e.problem) from None
    if not colour.is_scene_linear(dst, cfg):
        raise EnvironmentMapError(path, f"working space {dst!r} is not scene-linear")

    if layout == "latlong":
        solid_angle = np.repeat(sphere.latlong_solid_angles(width, height)[:, None], width, 1)
    else:
        solid_angle = np.ones((height, width))
    pixels = _check_values(pixels, path, solid_angle)
    pixels = colour.convert(pixels, src, dst, cfg)

    if layout == "latlong":
        latlong = pixels
        if resolution is not None:
            w, h = _resolution(resolution, width)
            if (w, h) != (width, height):
                latlong = resample_latlong(pixels, w, h)
    else:
        w, h = _resolution(resolution, 2 * width)
        latlong = probe_to_latlong(pixels, layout, w, h, supersample)

    log.info("read environment %s: %dx%d %s, %s -> %s%s", path, width, height, layout, src, dst,
             "" if latlong.shape[:2] == (height, width)
             else f", as a {latlong.shape[1]}x{latlong.shape[0]} lat-long")
    meta = {"layout": layout, "file_colorspace": src, "file_size": (width, height),
            "channels": info.channels}
    return Environment(latlong, dst, str(Path(path)), 0.0, meta)


# --- Probes to lat-long ----------------------------------------------------------------------

def probe_coordinates(w, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """Probe image coordinates ``(u, v)`` in [-1, 1] (u right = +X, v up = +Y) of directions
    ``w (..., 3)`` for an ``"angular"`` map or a ``"mirrorball"`` (capture spec)."""
    w = np.asarray(w, dtype=np.float64)
    dx, dy, dz = w[..., 0], w[..., 1], w[..., 2]
    a = np.arccos(np.clip(dz, -1.0, 1.0))
    q = np.hypot(dx, dy)
    if layout == "angular":
        r = a / np.pi
    elif layout == "mirrorball":
        r = np.sin(a / 2.0)
    else:
        raise ValueError(f"not a probe layout: {layout!r}")
    tiny = q < 1e-12
    scale = np.where(tiny, 0.0, r / np.where(tiny, 1.0, q))
    u = dx * scale
    v = dy * scale
    # straight back (-Z, q = 0): any point of the rim; take the right-hand one
    u = np.where(tiny & (dz < 0), 1.0, u)
    return u, v


def probe_to_latlong(probe: np.ndarray, layout: str, width: int, height: int,
                     supersample: int = 4) -> np.ndarray:
    """A lat-long ``float32 (height, width, 3)`` from a square probe image ``(n, n, 3)``.

    Each lat-long pixel is the mean of ``supersample^2`` bilinear look-ups into the probe
    (``cv2.remap``), weighted by the exact solid angles of their sub-pixels, so the map's
    integral is kept closely (up to the probe's own resolution).
    """
    n = probe.shape[0]
    s = max(1, int(supersample))
    src = np.ascontiguousarray(probe, dtype=np.float32)
    total = np.zeros((height, width, 3), np.float64)
    weight_total = np.zeros((height, 1, 1), np.float64)
    col = np.arange(width, dtype=np.float64)
    row = np.arange(height, dtype=np.float64)
    for sy in range(s):
        phi_lo = np.pi * (row + sy / s) / height
        phi_hi = np.pi * (row + (sy + 1) / s) / height
        weight = (np.cos(phi_lo) - np.cos(phi_hi))[:, None, None]  # exact sub-row band area
        phi = 0.5 * (phi_lo + phi_hi)
        for sx in range(s):
            theta = TWO_PI * (0.5 - (col + (sx + 0.5) / s) / width)
            tt, pp = np.meshgrid(theta, phi)
            u, v = probe_coordinates(sphere.direction(tt, pp), layout)
            map_x = ((u + 1.0) * 0.5 * n - 0.5).astype(np.float32)
            map_y = ((1.0 - v) * 0.5 * n - 0.5).astype(np.float32)
            sample = cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
            total += weight * sample
            weight_total += weight
    return (total / weight_total).astype(np.float32)


# --- Exact overlaps of lat-long pixels and grid cells ----------------------------------------

def _circular_overlap(a_lo, a_len, b_lo, b_len) -> np.ndarray:
    """Length ``(m, k)`` of the overlap of arcs ``[a_lo, a_lo + a_len]`` (m,) and
    ``[b_lo, b_lo + b_len]`` (k,) on the circle of circumference 2 pi (arcs shorter than 2 pi)."""
    a0 = np.mod(np.asarray(a_lo, np.float64), TWO_PI)[:, None]
    b0 = np.mod(np.asarray(b_lo, np.float64), TWO_PI)[None, :]
    a1 = a0 + np.asarray(a_len, np.float64).reshape(-1, 1)
    b1 = b0 + np.asarray(b_len, np.float64).reshape(1, -1)
    out = np.zeros(np.broadcast_shapes(a0.shape, b0.shape))
    for k in (-1.0, 0.0, 1.0):
        out += np.maximum(0.0, np.minimum(a1, b1 + k * TWO_PI) - np.maximum(a0, b0 + k * TWO_PI))
    return out


def theta_overlaps(n_theta: int, width: int, rotation: float = 0.0) -> np.ndarray:
    """``(n_theta, width)`` azimuth overlap (radians) of grid column ``j``'s cell
    ``[j, j + 1] 2 pi / n_theta`` with lat-long column ``c`` of an environment rotated by
    ``rotation`` radians (right-hand rule about +Y: the column's interval moves by +rotation).

    Column ``c`` covers ``theta in [2 pi (0.5 - (c + 1) / width), 2 pi (0.5 - c / width)]``.
    """
    dtheta_cell = TWO_PI / n_theta
    dtheta_px = TWO_PI / width
    cells = np.arange(n_theta) * dtheta_cell
    pixels = TWO_PI * (0.5 - (np.arange(width) + 1.0) / width) + rotation
    return _circular_overlap(cells, dtheta_cell, pixels, dtheta_px)


def phi_overlaps(n_phi: int, height: int) -> np.ndarray:
    """``(n_phi, height)`` solid-angle factor of grid row ``k`` and lat-long row ``r``:
    ``cos(phi_lo) - cos(phi_hi)`` over the overlap of their inclination bands (0 if none).
    Times the azimuth overlap this is the exact solid angle of a pixel-cell intersection."""
    cell = np.arange(n_phi + 1) * np.pi / n_phi
    row = np.arange(height + 1) * np.pi / height
    lo = np.maximum(cell[:-1, None], row[None, :-1])
    hi = np.minimum(cell[1:, None], row[None, 1:])
    # cos(lo) - cos(hi), written so that thin bands near the poles lose no precision
    band = 2.0 * np.sin(0.5 * (hi + lo)) * np.sin(0.5 * (hi - lo))
    return np.where(hi > lo, band, 0.0)


def resample_latlong(latlong: np.ndarray, width: int, height: int) -> np.ndarray:
    """A lat-long at ``width x height`` whose every pixel is the exact mean radiance of the
    source over its footprint (area-weighted; the integral is kept)."""
    h, w = latlong.shape[:2]
    # An output column c' covers theta [pi - (c' + 1) d, pi - c' d]: a "cell" starting there.
    d = TWO_PI / width
    starts = np.pi - (np.arange(width) + 1.0) * d
    src_starts = TWO_PI * (0.5 - (np.arange(w) + 1.0) / w)
    theta = _circular_overlap(starts, d, src_starts, TWO_PI / w)
    phi = phi_overlaps(height, h)
    c = latlong.shape[2]
    mixed = (phi @ latlong.reshape(h, w * c).astype(np.float64)).reshape(height, w, c)
    out = np.matmul(theta[None], mixed)
    out /= (phi.sum(1)[:, None, None] * theta.sum(1)[None, :, None])
    return out.astype(np.float32)


# --- Projection weights ----------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class GridWeights:
    """Exact projection weights of a ``width x height`` lat-long onto an ``n_theta x n_phi``
    grid: the solid angle of pixel ``(r, c)`` inside cell ``(k, j)`` is
    ``phi[k, r] * theta[j, c]`` (separable, non-negative).

    shift: whole grid columns the light map is rolled by (the part of the rotation that is a
    multiple of the cell width, kept exact); ``theta`` holds the remaining sub-cell rotation.
    """

    phi: np.ndarray        # (n_phi, height)
    theta: np.ndarray      # (n_theta, width)
    shift: int = 0

    @property
    def solid_angles(self) -> np.ndarray:
        """``(n,)`` area of each cell as the weights see it (sum of its pixel overlaps)."""
        area = np.outer(self.phi.sum(1), self.theta.sum(1))
        return np.roll(area, self.shift, axis=1).reshape(-1)

    def reduce_phi(self, radiance: np.ndarray) -> np.ndarray:
        """``(n_phi, width, 3)``: the rows of ``radiance`` folded into the grid's bands."""
        h, w, c = radiance.shape
        flat = radiance.reshape(h, w * c).astype(np.float64, copy=False)
        return (self.phi @ flat).reshape(-1, w, c)

    def apply(self, radiance: np.ndarray, reduced: np.ndarray | None = None) -> np.ndarray:
        """``Lbar (n, 3)``: mean radiance over each cell of the lat-long ``radiance``."""
        if reduced is None:
            reduced = self.reduce_phi(radiance)
        total = np.matmul(self.theta[None], reduced)          # (n_phi, n_theta, 3)
        area = np.outer(self.phi.sum(1), self.theta.sum(1))[..., None]
        lbar = np.roll(total / area, self.shift, axis=1)
        return lbar.reshape(-1, total.shape[2])

    def dense(self) -> np.ndarray:
        """``(n, height, width)`` weights (for tests and pictures; large)."""
        w = np.einsum("kr,jc->kjrc", self.phi, self.theta)
        w = np.roll(w, self.shift, axis=1)
        return w.reshape(-1, self.phi.shape[1], self.theta.shape[1])


@dataclass(frozen=True, eq=False)
class ScatteredWeights:
    """Projection weights onto a scattered basis: ``matrix (n, height * width)`` sparse, entry
    ``(i, p)`` the solid angle of the sub-pixels of pixel ``p`` that fall in light ``i``'s cell
    (nearest light, within the basis's cell radius)."""

    matrix: scipy.sparse.csr_matrix
    fallback: np.ndarray   # (n,) flat pixel index under each light (for cells with no samples)

    @property
    def solid_angles(self) -> np.ndarray:
        """``(n,)`` sampled area of each cell."""
        return np.asarray(self.matrix.sum(axis=1)).reshape(-1)

    def apply(self, radiance: np.ndarray) -> np.ndarray:
        """``Lbar (n, 3)``: mean radiance over each cell of the lat-long ``radiance``."""
        flat = radiance.reshape(-1, radiance.shape[2]).astype(np.float64, copy=False)
        total = self.matrix @ flat
        area = self.solid_angles
        empty = area <= 0
        lbar = total / np.where(empty, 1.0, area)[:, None]
        lbar[empty] = flat[self.fallback[empty]]
        return lbar

    def dense(self) -> np.ndarray:
        return self.matrix.toarray()


_weights_cache: OrderedDict = OrderedDict()
_weights_lock = threading.Lock()
_CACHE_SIZE = 16


def _basis_key(basis: LightBasis) -> tuple:
    if basis.is_grid:
        return ("grid",) + tuple(basis.grid)
    digest = hashlib.sha1(np.ascontiguousarray(basis.directions).tobytes()).hexdigest()
    return ("scattered", digest)


def _cached(key, build):
    with _weights_lock:
        if key in _weights_cache:
            _weights_cache.move_to_end(key)
            return _weights_cache[key]
    value = build()
    with _weights_lock:
        _weights_cache[key] = value
        while len(_weights_cache) > _CACHE_SIZE:
            _weights_cache.popitem(last=False)
    return value


def _split_rotation(rotation_deg: float, n_theta: int) -> tuple[int, float]:
    """A rotation as whole grid columns plus a remainder in [0, one column), in radians."""
    q = (rotation_deg % 360.0) * n_theta / 360.0
    whole = round(q)
    if abs(q - whole) > 1e-9:
        whole = int(np.floor(q))
    rest = max(0.0, (q - whole)) * TWO_PI / n_theta
    return int(whole) % n_theta, rest


def project_weights(basis: LightBasis, width: int, height: int, rotation_deg: float = 0.0,
                    supersample: int | None = None):
    """The weights that :func:`project` uses for a ``width x height`` lat-long rotated by
    ``rotation_deg`` (cached): :class:`GridWeights` for a grid basis, else
    :class:`ScatteredWeights`.

    supersample: sub-samples per axis and pixel for a scattered basis (default: adaptive, so
                 that the smallest cell gets about 256 of them; 1 to 16).
    """
    rotation_deg = float(rotation_deg) % 360.0
    if basis.is_grid:
        n_theta, n_phi = basis.grid
        shift, rest = _split_rotation(rotation_deg, n_theta)
        phi = _cached(("phi", n_phi, height), lambda: phi_overlaps(n_phi, height))
        theta = _cached(("theta", n_theta, width, rest),
                        lambda: theta_overlaps(n_theta, width, rest))
        return GridWeights(phi, theta, shift)
    if supersample is None:
        pixel_equator = (TWO_PI / width) * (np.pi / height)
        smallest = max(float(np.min(basis.solid_angles)), 1e-12)
        supersample = int(np.clip(np.ceil(np.sqrt(256.0 * pixel_equator / smallest)), 1, 16))
    key = ("scattered",) + _basis_key(basis) + (width, height, rotation_deg, int(supersample))
    return _cached(key, lambda: _scattered_weights(basis, width, height, rotation_deg,
                                                   int(supersample)))


def _scattered_weights(basis: LightBasis, width: int, height: int, rotation_deg: float,
                       s: int) -> ScatteredWeights:
    n = len(basis)
    chord_max = 2.0 * np.sin(0.5 * basis.cell_radius())
    world_from_original = sphere.rotation_y(rotation_deg)
    rotated_lights = basis.directions @ world_from_original  # R^-1 l_i
    tree = cKDTree(rotated_lights)
    # Sub-sample columns (theta) are the same for every row; rows go band by band.
    sub_u = (np.arange(width * s) + 0.5) / (width * s)
    theta = TWO_PI * (0.5 - sub_u)
    sub_col_pixel = np.arange(width * s) // s
    dtheta = TWO_PI / (width * s)
    rows, cols, vals = [], [], []
    rows_per_chunk = max(1, int(2_000_000 // (width * s * s)))
    for r0 in range(0, height, rows_per_chunk):
        r1 = min(height, r0 + rows_per_chunk)
        sub_rows = np.arange(r0 * s, r1 * s)
        phi_lo = np.pi * sub_rows / (height * s)
        phi_hi = np.pi * (sub_rows + 1) / (height * s)
        area = dtheta * (np.cos(phi_lo) - np.cos(phi_hi))          # exact sub-pixel solid angle
        phi = 0.5 * (phi_lo + phi_hi)
        tt, pp = np.meshgrid(theta, phi)
        d = sphere.direction(tt, pp).reshape(-1, 3)
        chord, light = tree.query(d, workers=-1)
        inside = chord <= chord_max
        pixel = ((sub_rows // s)[:, None] * width + sub_col_pixel[None, :]).reshape(-1)
        weight = np.broadcast_to(area[:, None], tt.shape).reshape(-1)
        rows.append(light[inside])
        cols.append(pixel[inside])
        vals.append(weight[inside])
    matrix = scipy.sparse.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(n, width * height)).tocsr()
    matrix.sum_duplicates()
    # The pixel under each light (in the original map's frame), for cells no sample reached.
    u, v = sphere.latlong_coordinates(rotated_lights)
    fallback = (np.clip(np.floor(v * height), 0, height - 1).astype(np.int64) * width
                + np.floor(u * width).astype(np.int64) % width)
    return ScatteredWeights(matrix, fallback)


def project(env: Environment, basis: LightBasis, *, supersample: int | None = None
            ) -> np.ndarray:
    """``Lbar (n, 3)`` float64: the environment's mean radiance over each light's cell.

    Relighting is then eq. 4, ``sum_i R_i Lbar_i dOmega_i`` with ``dOmega_i =
    basis.solid_angles``. The map is taken as constant over each pixel and the environment's
    rotation is applied exactly:

    - **Grid** basis: the weight of pixel ``(r, c)`` in cell ``(k, j)`` is the exact solid angle
      of their intersection, ``(theta-overlap) x (cos phi_a - cos phi_b over the phi-overlap)``,
      separable into two small matrices (:class:`GridWeights`), wrapped at the seam; so
      ``sum_i Lbar_i dOmega_i`` is the map's integral to rounding. A rotation shifts the theta
      intervals; by a multiple of ``360 / n_theta`` degrees it rolls the light map exactly.
    - **Scattered** basis (an LED dome, a photometric-stereo set): light ``i``'s cell is its
      spherical Voronoi cell restricted to within ``basis.cell_radius()`` of ``l_i`` (the
      capture spec's definition). Sub-pixels are given to their nearest light and dropped
      beyond the radius; ``Lbar_i`` is their solid-angle-weighted mean. Directions outside
      every cell (e.g. below a one-sided dome) contribute nothing. A cell no sub-pixel reaches
      (a map much coarser than the lights) takes the pixel under the light.

    supersample: sub-samples per axis and pixel for a scattered basis (default adaptive).
    Weights are cached per basis, size and rotation; for a grid the band-folded map is also
    cached on the environment, so re-projecting a turned environment costs one small product.
    """
    weights = project_weights(basis, env.width, env.height, env.rotation_deg, supersample)
    if isinstance(weights, GridWeights):
        key = ("phi-reduced", basis.grid[1])
        reduced = env._cache.get(key)
        if reduced is None:
            reduced = weights.reduce_phi(env.radiance)
            env._cache[key] = reduced
        return weights.apply(env.radiance, reduced)
    return weights.apply(env.radiance)


def light_map_image(basis: LightBasis, light_map: np.ndarray, width: int | None = None,
                    weighted: bool = False) -> np.ndarray:
    """The filtered light map as an image ``(rows, columns, 3)``, as under the paper's fig. 6:
    rows phi (top = light from above), columns theta increasing to the right. A grid gives one
    pixel per light; a scattered basis is splatted to a ``width x width / 2`` lat-long by
    nearest light (:meth:`LightBasis.as_image`).

    weighted: show ``Lbar_i dOmega_i`` instead of ``Lbar_i``: eq. 5's "dA normalized light map",
              whose dot product with a reflectance function is the relit pixel.
    """
    values = np.asarray(light_map, dtype=np.float64).reshape(len(basis), -1)
    if weighted:
        values = values * basis.solid_angles[:, None]
    return basis.as_image(values, width).astype(np.float32)
