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

**Maps of any size in bounded memory.** A lat-long file of more than :data:`STREAM_PIXELS`
pixels is not held: :func:`load` reads its header and returns a *streamed* environment, which
:func:`project` reads band by band (OpenImageIO scanlines, or tile rows of a tiled file; PFM
rows flipped), checking, converting (OCIO) and folding each band into the grid's inclination
bands with the same exact overlap weights (:func:`_phi_block`) before the next is read; so the
light map is the whole-image projection to float rounding, and memory is a few bands. The
whole-image path is the same code applied to one band. Rotation about +Y is applied to the
weights (never to pixels), exposure and scale to the light map (projection is linear). What a
pass learns is kept per file (:data:`_STREAM_CACHE`): the band-folded map per grid height
(``n_phi x width x 3``, so any rotation or exposure is one small product, no re-read), the
light map per scattered basis and rotation, and, once asked for, an exact area-mean lat-long of
at most :data:`PREVIEW_SIZE`, which is the streamed environment's ``radiance`` (pictures,
look-ups, general rotations; made by a pass of its own). Bad pixels (NaN/Inf, negatives) are found by that first pass and raise the
same errors, from :func:`project` instead of :func:`load`. Angular probes and mirrored balls
need random access: they are read whole, up to :data:`MAX_PROBE_SIDE` pixels a side (larger
ones are refused with an error saying so).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import queue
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
#: Lat-long files with more pixels than this are streamed (see the module doc); smaller ones are
#: read whole, as one band.
STREAM_PIXELS = 4096 * 2048
#: Angular probes and mirrored balls are read whole; larger ones are refused.
MAX_PROBE_SIDE = 4096
#: Largest lat-long (pixels) that :func:`load` builds in memory (a ``resolution``, a probe's
#: lat-long).
MAX_WHOLE_PIXELS = 8192 * 4096
#: The exact area-mean lat-long a streamed environment keeps as its ``radiance`` (at most).
PREVIEW_SIZE = (1024, 512)
#: Values (pixels x channels) read per band when streaming.
BAND_VALUES = 1 << 22


# --- The central type ------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Environment:
    """A lighting environment: lat-long radiance plus a rotation about +Y.

    pixels:        ``float32 (h, w, 3)`` scene-linear radiance, lat-long layout (see module
                   docstring); stored read-only. None for a streamed environment (``stream``),
                   whose :attr:`radiance` is an exact area-mean preview of the file.
    color_space:   the OCIO colour space of ``radiance`` (the working space).
    source:        where it came from (a path), or None.
    rotation_deg:  rotation about +Y, right-hand rule (positive turns +Z toward +X), applied
                   analytically by :func:`project` and :meth:`radiance_at`, so any angle is
                   exact; :meth:`rotated_image` gives the resampled pixels for pictures.
    metadata:      what :func:`load` learnt (file layout, file colour space, size).
    stream:        the file a streamed environment is read from (see the module doc).
    """

    pixels: np.ndarray | None
    color_space: str = colour.LINEAR_REC709
    source: str | None = None
    rotation_deg: float = 0.0
    metadata: dict = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, repr=False)
    stream: "_Source | None" = field(default=None, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "rotation_deg", float(self.rotation_deg) % 360.0)
        if self.stream is not None:
            if self.pixels is not None:
                raise ValueError("a streamed environment holds no pixels")
            return
        r = self.pixels
        if not (isinstance(r, np.ndarray) and r.dtype == np.float32 and r.flags.c_contiguous
                and not r.flags.writeable):
            r = np.array(r, dtype=np.float32, copy=True, order="C")
            r.flags.writeable = False
        if r.ndim != 3 or r.shape[2] != 3 or r.shape[0] < 1 or r.shape[1] < 1:
            raise ValueError(f"radiance must be (h, w, 3), got {r.shape}")
        object.__setattr__(self, "pixels", r)

    def __repr__(self) -> str:
        return (f"Environment({self.width}x{self.height}, {self.color_space!r}, "
                f"rotation_deg={self.rotation_deg:g}, source={self.source!r})")

    # -- shape ---------------------------------------------------------------------------------
    @property
    def width(self) -> int:
        """Width of the lat-long that :func:`project` filters (a streamed file's own)."""
        return self.stream.width if self.stream is not None else self.pixels.shape[1]

    @property
    def height(self) -> int:
        return self.stream.height if self.stream is not None else self.pixels.shape[0]

    @property
    def radiance(self) -> np.ndarray:
        """``float32 (h, w, 3)``: the pixels; for a streamed environment the exact area-mean
        lat-long of at most :data:`PREVIEW_SIZE` (read on first use, then kept)."""
        if self.stream is None:
            return self.pixels
        preview = self._cache.get("preview")
        if preview is None:
            _read_stream(self, preview=True)
            preview = self._cache["preview"]
        if self.stream.scale != 1.0:
            preview = preview * np.float32(self.stream.scale)
            preview.flags.writeable = False
        return preview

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
        if self.stream is not None:   # applied to the light map; what the file gave is kept
            return dataclasses.replace(
                self, stream=dataclasses.replace(self.stream, scale=self.stream.scale * k))
        return dataclasses.replace(self, pixels=self.pixels * np.float32(k), _cache={})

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
        radiance = self.radiance
        shift = self.rotation_deg / 360.0 * radiance.shape[1]
        whole = int(np.floor(shift))
        frac = np.float32(shift - whole)
        img = np.roll(radiance, -whole, axis=1)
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
        radiance = self.radiance
        height, width = radiance.shape[:2]
        col = np.floor(u * width).astype(np.int64) % width
        row = np.clip(np.floor(v * height).astype(np.int64), 0, height - 1)
        return radiance[row, col].astype(np.float64)

    def integral(self) -> np.ndarray:
        """``(3,)`` integral of radiance over the sphere: ``sum L dOmega`` (rotation-invariant)."""
        radiance = self.radiance
        sa = sphere.latlong_solid_angles(radiance.shape[1], radiance.shape[0])
        return np.einsum("hwc,h->c", radiance.astype(np.float64), sa)

    def write(self, path) -> None:
        """Write the rotated lat-long as a float EXR tagged with its colour space, atomically
        (for a streamed environment: its preview, :attr:`radiance`)."""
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
        index = [names.index("R"), names.index("G"), names.index("B")]
        if index != [0, 1, 2]:
            return np.ascontiguousarray(pixels[..., index])
    return pixels if c == 3 else np.ascontiguousarray(pixels[..., :3])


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


class _ValueCheck:
    """NaN/Inf and negative radiance, checked band by band (a whole image is one band).

    Bands with bad values are counted, not used; :meth:`finish` raises as the whole-image check
    did (the count, the first pixel, the negative share of the energy) or warns of the clamped
    slightly negative values. ``solid_angle``: ``(height,)`` weight of each row's pixels.
    """

    def __init__(self, path: str, solid_angle: np.ndarray):
        self.path, self.solid_angle = path, solid_angle
        self.bad, self.first, self.kinds = 0, None, set()
        self.negative = self.positive = 0.0
        self.neg_pixels = self.neg_values = 0
        self.lowest = 0.0

    def band(self, r0: int, pixels: np.ndarray) -> np.ndarray | None:
        """``pixels`` of rows ``r0..``, negatives clamped to 0; None once a bad value is seen."""
        row_sum = pixels.sum(axis=(1, 2), dtype=np.float64)  # finite iff every value is
        if not np.isfinite(row_sum).all():
            bad_px = ~np.isfinite(pixels).all(axis=2)
            self.bad += int(bad_px.sum())
            row, col = np.argwhere(bad_px)[0]
            first = (int(row) + r0, int(col))
            self.first = first if self.first is None else min(self.first, first)
            self.kinds |= {k for k, f in (("NaN", np.isnan), ("Inf", np.isinf))
                           if f(pixels).any()}
            return None
        if self.bad:
            return None
        weight = self.solid_angle[r0:r0 + len(pixels)]
        if _any_negative(pixels):
            neg = pixels < 0
            self.negative += float(np.einsum("hwc,h->", np.where(neg, -pixels, 0.0), weight))
            self.neg_pixels += int(neg.any(axis=2).sum())
            self.neg_values += int(neg.sum())
            self.lowest = min(self.lowest, float(pixels.min()))
            pixels = np.maximum(pixels, 0.0)
            row_sum = pixels.sum(axis=(1, 2), dtype=np.float64)
        self.positive += float(row_sum @ weight)
        return pixels

    def finish(self) -> None:
        path = self.path
        if self.bad:
            kinds = "/".join(k for k in ("NaN", "Inf") if k in self.kinds)
            raise EnvironmentMapError(path, f"has {self.bad} pixel(s) with {kinds} values "
                                            f"(the first at row {self.first[0]}, column "
                                            f"{self.first[1]})")
        if self.neg_values:
            share = self.negative / max(self.positive + self.negative, 1e-300)
            if share > NEGATIVE_TOLERANCE:
                raise EnvironmentMapError(
                    path, f"has {self.neg_pixels} pixel(s) with negative radiance (down "
                          f"to {self.lowest:.4g}), {100 * share:.2g}% of the map's energy: "
                          "radiance cannot be negative (is this a data map, or in another "
                          "colour space?)")
            log.warning("%s: clamped %d slightly negative pixel value(s) (down to %.3g, %.2g%% "
                        "of the energy) to 0", path, self.neg_values, self.lowest, 100 * share)


def _any_negative(pixels: np.ndarray) -> bool:
    """Whether any value of finite ``pixels`` is below zero. For half floats on their bits
    (sign set and not -0: above 0x8000), ten times faster than numpy's half-float ``min``."""
    if pixels.dtype == np.float16:
        return bool((pixels.view(np.uint16) > 0x8000).any())
    return bool(pixels.min() < 0)


@dataclass(frozen=True, eq=False)
class _Source:
    """An image file as read band by band: where, how its rows and channels map to RGB, and
    the colour conversion. ``scale`` multiplies the radiance (exposure, applied by
    :func:`project` to the light map); ``key`` names what a pass learns in
    :data:`_STREAM_CACHE`."""

    path: str
    width: int
    height: int
    info: imageio.ImageInfo
    pfm: bool
    layout: str
    src: str
    dst: str
    config: object
    band_rows: int
    scale: float = 1.0


def _band_rows(width: int, channels: int, band_rows: int | None) -> int:
    if band_rows is not None:
        return max(1, int(band_rows))
    return max(1, BAND_VALUES // max(1, width * channels))


def _bands(source: _Source, band_rows: int | None = None):
    """``(r0, rgb (b, w, 3))``: the image's rows ``r0..r0 + b``, in file order (a PFM's rows
    flipped back), read ``band_rows`` at a time (tile rows of a tiled file). float32, or
    float16 for an all-half file (exact; OpenImageIO's own conversion is slower than numpy's
    folding of half values into float64)."""
    h = source.height
    for y0, px in imageio.read_bands(source.path, EnvironmentMapError,
                                     band_rows or source.band_rows, dtype="auto"):
        rgb = _rgb(px, source.info, source.path)
        if source.pfm:   # OIIO returns PFM rows as stored: bottom to top
            yield h - y0 - len(px), np.ascontiguousarray(rgb[::-1], dtype=px.dtype)
        else:
            yield y0, np.ascontiguousarray(rgb, dtype=px.dtype)


def _prefetched(bands, depth: int = 2):
    """The items of the generator ``bands``, decoded by a helper thread up to ``depth`` ahead
    (OpenImageIO decodes while numpy folds the previous band; memory: ``depth + 2`` bands)."""
    box: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def produce():
        try:
            for item in bands:
                while not stop.is_set():
                    try:
                        box.put(("band", item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            box.put(("end", None))
        except BaseException as e:  # handed to the reading thread, raised there
            box.put(("error", e))
        finally:
            bands.close()

    worker = threading.Thread(target=produce, name="envmap-reader", daemon=True)
    worker.start()
    try:
        while True:
            kind, item = box.get()
            if kind == "end":
                return
            if kind == "error":
                raise item
            yield item
    finally:
        stop.set()
        worker.join()


def _read(source: _Source, consumers, band_rows: int | None = None) -> None:
    """One pass over the file: every band checked (:class:`_ValueCheck`), converted to the
    working space (OCIO) and handed to each consumer's ``add(r0, band)`` (float64 to those
    with ``wants_float64``)."""
    solid_angle = (sphere.latlong_solid_angles(source.width, source.height)
                   if source.layout == "latlong" else np.ones(source.height))
    check = _ValueCheck(source.path, solid_angle)
    same = colour.colorspace(source.src, source.config) == colour.colorspace(source.dst,
                                                                             source.config)
    bands = _bands(source, band_rows)
    one = (band_rows or source.band_rows) >= source.height
    items = bands if one else _prefetched(bands)
    try:
        for r0, band in items:
            band = check.band(r0, band)
            if band is None:
                continue
            if not same:
                band = colour.convert(band.astype(np.float32, copy=False), source.src,
                                      source.dst, source.config)
            _fold_all([c for c in consumers if isinstance(c, _LatLongFold)], r0, band)
            for c in consumers:
                if not isinstance(c, _LatLongFold):
                    c.add(r0, band)
    finally:
        items.close()      # the file closed and the reading thread ended, whatever happened
    check.finish()


class _Whole:
    """Consumer keeping the bands as one image."""

    def __init__(self, height: int, width: int):
        self.image = None
        self.shape = (height, width, 3)

    def add(self, r0, band):
        band = band.astype(np.float32, copy=False)
        if self.image is None and r0 == 0 and band.shape == self.shape:
            self.image = band
            return
        if self.image is None:
            self.image = np.empty(self.shape, np.float32)
        self.image[r0:r0 + len(band)] = band

    def result(self) -> np.ndarray:
        return self.image


#: Per streamed file (path, modification time, size, layout, colour spaces, config): what its
#: passes learnt (see the module doc); the last few files.
_STREAM_CACHE: OrderedDict = OrderedDict()
_STREAM_CACHE_SIZE = 8


def _stream_cache(key) -> dict:
    with _weights_lock:
        entry = _STREAM_CACHE.get(key)
        if entry is None:
            entry = _STREAM_CACHE[key] = {}
        _STREAM_CACHE.move_to_end(key)
        while len(_STREAM_CACHE) > _STREAM_CACHE_SIZE:
            _STREAM_CACHE.popitem(last=False)
        return entry


def _read_stream(env: "Environment", *consumers, preview: bool = False) -> None:
    """A pass over a streamed environment's file for ``consumers``; with ``preview``, also
    making its preview (kept in its cache) when it has none."""
    s = env.stream
    maker = None
    if preview and "preview" not in env._cache:
        pw, ph = min(PREVIEW_SIZE[0], s.width), min(PREVIEW_SIZE[1], s.height)
        maker = _Resample(s.height, s.width, pw, ph)
    log.info("streaming environment %s (%dx%d)", s.path, s.width, s.height)
    _read(s, [*consumers, *([maker] if maker is not None else [])])
    if maker is not None:
        img = maker.result()
        img.flags.writeable = False
        env._cache["preview"] = img


def load(path, *, layout: str = "auto", colorspace: str | None = None,
         working_space: str = colour.LINEAR_REC709, config=None, resolution=None,
         supersample: int = 4, stream: bool | None = None,
         band_rows: int | None = None) -> Environment:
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
                    lat-longs keep their size unless given (resampling keeps
                    every output pixel's mean radiance exact for the piecewise-constant map).
    supersample:    sub-samples per axis and lat-long pixel when converting a probe (bilinear
                    look-ups, weighted by their exact solid angles).
    stream:         a lat-long at its own size is streamed (module doc): True, False, or None
                    for files over :data:`STREAM_PIXELS` pixels. A resampled lat-long is made
                    while streaming.
    band_rows:      rows read at a time when streaming (default: about :data:`BAND_VALUES`
                    values).

    A PFM file's rows are flipped back (PFM stores them bottom-to-top and OpenImageIO 3.2
    returns them as stored). Bad input raises :class:`EnvironmentMapError` naming the file:
    unreadable, NaN/Inf pixels, significantly negative radiance, a size that does not fit the
    layout, an unknown colour space, 2 channels, a probe over :data:`MAX_PROBE_SIDE` pixels a
    side. A streamed map's pixels are checked by its first pass (:func:`project`, or
    ``radiance``), which raises the same errors.
    """
    path = imageio.existing_file(path, EnvironmentMapError)
    cfg = colour.as_config(config)
    info = imageio.image_info(path, error=EnvironmentMapError)
    if info.channels == 2:
        _rgb(np.zeros((1, 1, 2), np.float32), info, path)   # raises: 2 channels
    width, height = info.width, info.height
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

    rows = _band_rows(width, info.channels, band_rows)
    source = _Source(path, width, height, info, _is_pfm(path), layout, src, dst, cfg, rows)
    meta = {"layout": layout, "file_colorspace": src, "file_size": (width, height),
            "channels": info.channels}
    if layout == "latlong":
        w, h = (width, height) if resolution is None else _resolution(resolution, width)
        streamed = (width * height > STREAM_PIXELS) if stream is None else bool(stream)
        if streamed and (w, h) == (width, height):
            st = os.stat(path)
            key = (os.path.realpath(path), st.st_mtime_ns, st.st_size, layout, src, dst,
                   cfg.getCacheID())
            log.info("environment %s: %dx%d lat-long, %s -> %s, streamed", path, width, height,
                     src, dst)
            return Environment(None, dst, str(Path(path)), 0.0, {**meta, "streamed": True},
                               _stream_cache(key), source)
        _check_whole(path, w, h)
        if (w, h) == (width, height):
            out = _Whole(height, width)
            _read(source, [out], band_rows=height)
        else:
            out = _Resample(height, width, w, h)
            _read(source, [out])
        latlong = out.result()
    else:
        if width > MAX_PROBE_SIDE:
            raise EnvironmentMapError(path, f"is a {width}x{height} {layout} probe: probes are "
                                            f"converted in memory, up to {MAX_PROBE_SIDE}x"
                                            f"{MAX_PROBE_SIDE} (resample it, or convert it to "
                                            "a lat-long, which streams at any size)")
        w, h = _resolution(resolution, 2 * width)
        _check_whole(path, w, h)
        whole = _Whole(height, width)
        _read(source, [whole], band_rows=height)
        latlong = probe_to_latlong(whole.result(), layout, w, h, supersample)

    log.info("read environment %s: %dx%d %s, %s -> %s%s", path, width, height, layout, src, dst,
             "" if latlong.shape[:2] == (height, width)
             else f", as a {latlong.shape[1]}x{latlong.shape[0]} lat-long")
    return Environment(latlong, dst, str(Path(path)), 0.0, meta)


def _check_whole(path: str, width: int, height: int) -> None:
    if width * height > MAX_WHOLE_PIXELS:
        raise EnvironmentMapError(path, f"a {width}x{height} lat-long would be built in memory; "
                                        f"at most {MAX_WHOLE_PIXELS} pixels are (load the "
                                        "lat-long at its own size, which streams)")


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
    return _phi_block(n_phi, height, 0, height)[1]


def _phi_block(n_phi: int, height: int, r0: int, r1: int) -> tuple[int, np.ndarray]:
    """``(k0, block)``: rows ``k0..k0 + len(block)`` of ``phi_overlaps(n_phi, height)[:, r0:r1]``,
    the grid rows that lat-long rows ``r0..r1`` can overlap (the same numbers, computed for the
    block only: what a band of a streamed map is folded with)."""
    k0 = min(n_phi - 1, (r0 * n_phi) // height)
    k1 = max(k0 + 1, min(n_phi, -(-(r1 * n_phi) // height)))
    if (r0, r1) == (0, height):
        k0, k1 = 0, n_phi
    cell = np.arange(k0, k1 + 1) * np.pi / n_phi
    row = np.arange(r0, r1 + 1) * np.pi / height
    lo = np.maximum(cell[:-1, None], row[None, :-1])
    hi = np.minimum(cell[1:, None], row[None, 1:])
    # cos(lo) - cos(hi), written so that thin bands near the poles lose no precision
    band = 2.0 * np.sin(0.5 * (hi + lo)) * np.sin(0.5 * (hi - lo))
    return k0, np.where(hi > lo, band, 0.0)


class _LatLongFold:
    """Consumer folding lat-long rows into ``n_rows`` inclination bands with the exact overlap
    factors: ``total[k, c] = sum_r phi[k, r] L[r, c]`` (:func:`_phi_block`, band by band), the
    columns optionally mixed by a sparse ``theta (m, width)`` as each band arrives (so the
    total stays ``(n_rows, m, 3)``). ``row_area[k]`` is ``sum_r phi[k, r]``."""

    def __init__(self, n_rows: int, height: int, width: int, theta=None):
        self.n, self.height, self.theta = n_rows, height, theta
        cols = width if theta is None else theta.shape[0]
        self.total = np.zeros((n_rows, cols, 3))
        self.row_area = np.zeros(n_rows)

    def add(self, r0: int, band: np.ndarray) -> None:
        _fold_all([self], r0, band)

    def block(self, r0: int, r1: int) -> tuple[int, np.ndarray]:
        return _phi_block(self.n, self.height, r0, r1)

    def add_folded(self, k0: int, block: np.ndarray, part: np.ndarray) -> None:
        """Add ``part = block @ rows`` (``(kk, w, 3)``, float64) to bands ``k0..k0 + kk``."""
        w, c = part.shape[1:]
        kk = part.shape[0]
        if self.theta is not None:
            mixed = self.theta @ part.transpose(1, 0, 2).reshape(w, kk * c)
            part = mixed.reshape(-1, kk, c).transpose(1, 0, 2)
        self.total[k0:k0 + kk] += part
        self.row_area[k0:k0 + kk] += block.sum(axis=1)


def _fold_all(folds: list, r0: int, band: np.ndarray) -> None:
    """Fold rows ``r0..`` of ``band`` into every :class:`_LatLongFold` of ``folds``: their
    :func:`_phi_block` factors stacked, one float64 product for all (one pass over the band)."""
    if not folds:
        return
    b, w, c = band.shape
    blocks = [f.block(r0, r0 + b) for f in folds]
    stacked = np.vstack([blk for _, blk in blocks]) if len(blocks) > 1 else blocks[0][1]
    product = stacked @ band.reshape(b, w * c).astype(np.float64, copy=False)
    at = 0
    for f, (k0, blk) in zip(folds, blocks):
        kk = len(blk)
        f.add_folded(k0, blk, product[at:at + kk].reshape(kk, w, c))
        at += kk


class _Resample(_LatLongFold):
    """Consumer making the ``width x height`` lat-long whose every pixel is the exact mean
    radiance of a ``src_width x src_height`` one over its footprint."""

    def __init__(self, src_height: int, src_width: int, width: int, height: int):
        # An output column c' covers theta [pi - (c' + 1) d, pi - c' d]: a "cell" starting there.
        d = TWO_PI / width
        starts = np.pi - (np.arange(width) + 1.0) * d
        src_starts = TWO_PI * (0.5 - (np.arange(src_width) + 1.0) / src_width)
        step = max(1, (1 << 21) // src_width)
        theta = scipy.sparse.vstack([
            scipy.sparse.csr_matrix(_circular_overlap(starts[i:i + step], d, src_starts,
                                                      TWO_PI / src_width))
            for i in range(0, width, step)]).tocsr()
        super().__init__(height, src_height, src_width, theta)
        self.col_area = np.asarray(theta.sum(axis=1)).reshape(-1)

    def result(self) -> np.ndarray:
        area = self.row_area[:, None, None] * self.col_area[None, :, None]
        return (self.total / area).astype(np.float32)


def resample_latlong(latlong: np.ndarray, width: int, height: int) -> np.ndarray:
    """A lat-long at ``width x height`` whose every pixel is the exact mean radiance of the
    source over its footprint (area-weighted; the integral is kept)."""
    h, w = latlong.shape[:2]
    out = _Resample(h, w, width, height)
    out.add(0, np.asarray(latlong, dtype=np.float32))
    return out.result()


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
        """``(n_phi, width, 3)``: the rows of ``radiance`` folded into the grid's bands (the
        streaming fold, :class:`_LatLongFold`, applied to one band)."""
        h, w, _ = radiance.shape
        fold = _LatLongFold(self.phi.shape[0], h, w)
        fold.add(0, radiance)
        return fold.total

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
#: Azimuth weights up to this many entries are cached per rotation.
_THETA_CACHED = 1 << 18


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
        if n_theta * width <= _THETA_CACHED:
            theta = _cached(("theta", n_theta, width, rest),
                            lambda: theta_overlaps(n_theta, width, rest))
        else:   # a large map's (8 MB at 16k): cheap to remake, costly to keep per angle
            theta = theta_overlaps(n_theta, width, rest)
        return GridWeights(phi, theta, shift)
    if supersample is None:
        supersample = _scattered_supersample(basis, width, height)
    key = ("scattered",) + _basis_key(basis) + (width, height, rotation_deg, int(supersample))
    return _cached(key, lambda: _scattered_weights(basis, width, height, rotation_deg,
                                                   int(supersample)))


def _scattered_supersample(basis: LightBasis, width: int, height: int) -> int:
    """Sub-samples per axis and pixel so that the smallest cell gets about 256 (1 to 16)."""
    pixel_equator = (TWO_PI / width) * (np.pi / height)
    smallest = max(float(np.min(basis.solid_angles)), 1e-12)
    return int(np.clip(np.ceil(np.sqrt(256.0 * pixel_equator / smallest)), 1, 16))


class _ScatterSampler:
    """The sub-pixels of a ``width x height`` lat-long rotated by ``rotation_deg``, given to
    their nearest light of a scattered basis within its cell radius, rows at a time."""

    def __init__(self, basis: LightBasis, width: int, height: int, rotation_deg: float, s: int):
        self.n, self.width, self.height, self.s = len(basis), width, height, s
        self.chord_max = 2.0 * np.sin(0.5 * basis.cell_radius())
        world_from_original = sphere.rotation_y(rotation_deg)
        self.rotated_lights = basis.directions @ world_from_original  # R^-1 l_i
        self.tree = cKDTree(self.rotated_lights)
        # Sub-sample columns (theta) are the same for every row; rows go band by band.
        sub_u = (np.arange(width * s) + 0.5) / (width * s)
        self.theta = TWO_PI * (0.5 - sub_u)
        self.sub_col_pixel = np.arange(width * s) // s
        self.dtheta = TWO_PI / (width * s)
        self.rows_per_chunk = max(1, int(2_000_000 // (width * s * s)))

    def rows(self, r0: int, r1: int):
        """``(light, pixel, weight)`` of the sub-pixels of rows ``r0..r1`` inside a cell: the
        light, the flat pixel index, the exact sub-pixel solid angle."""
        s, width, height = self.s, self.width, self.height
        sub_rows = np.arange(r0 * s, r1 * s)
        phi_lo = np.pi * sub_rows / (height * s)
        phi_hi = np.pi * (sub_rows + 1) / (height * s)
        area = self.dtheta * (np.cos(phi_lo) - np.cos(phi_hi))     # exact sub-pixel solid angle
        phi = 0.5 * (phi_lo + phi_hi)
        tt, pp = np.meshgrid(self.theta, phi)
        d = sphere.direction(tt, pp).reshape(-1, 3)
        chord, light = self.tree.query(d, workers=-1)
        inside = chord <= self.chord_max
        pixel = ((sub_rows // s)[:, None] * width + self.sub_col_pixel[None, :]).reshape(-1)
        weight = np.broadcast_to(area[:, None], tt.shape).reshape(-1)
        return light[inside], pixel[inside], weight[inside]

    def chunks(self, r0: int, r1: int):
        for a in range(r0, r1, self.rows_per_chunk):
            yield self.rows(a, min(r1, a + self.rows_per_chunk))

    def fallback(self) -> np.ndarray:
        """The flat pixel index under each light (in the original map's frame), for cells no
        sample reached."""
        u, v = sphere.latlong_coordinates(self.rotated_lights)
        return (np.clip(np.floor(v * self.height), 0, self.height - 1).astype(np.int64)
                * self.width + np.floor(u * self.width).astype(np.int64) % self.width)


def _scattered_weights(basis: LightBasis, width: int, height: int, rotation_deg: float,
                       s: int) -> ScatteredWeights:
    sampler = _ScatterSampler(basis, width, height, rotation_deg, s)
    rows, cols, vals = zip(*sampler.chunks(0, height))
    matrix = scipy.sparse.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(len(basis), width * height)).tocsr()
    matrix.sum_duplicates()
    return ScatteredWeights(matrix, sampler.fallback())


class _ScatterSum:
    """Consumer: ``Lbar`` on a scattered basis, accumulated band by band with the weights of
    :class:`ScatteredWeights` (the same sub-pixels, the same solid angles)."""

    def __init__(self, sampler: _ScatterSampler):
        self.sampler = sampler
        n = sampler.n
        self.total, self.area = np.zeros((n, 3)), np.zeros(n)
        self.fallback = sampler.fallback()
        self.fallback_values = np.zeros((n, 3))

    def add(self, r0: int, band: np.ndarray) -> None:
        b, w, _ = band.shape
        flat = band.reshape(-1, 3)
        n, start = self.sampler.n, r0 * w
        for light, pixel, weight in self.sampler.chunks(r0, r0 + b):
            values = flat[pixel - start].astype(np.float64)
            for c in range(3):
                self.total[:, c] += np.bincount(light, weight * values[:, c], minlength=n)
            self.area += np.bincount(light, weight, minlength=n)
        here = (self.fallback >= start) & (self.fallback < start + b * w)
        self.fallback_values[here] = flat[self.fallback[here] - start]

    def result(self) -> np.ndarray:
        empty = self.area <= 0
        lbar = self.total / np.where(empty, 1.0, self.area)[:, None]
        lbar[empty] = self.fallback_values[empty]
        return lbar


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
    A streamed environment (module doc) is read band by band into the same sums, the first
    time a grid height (or a scattered basis and rotation) is asked for; its exposure and
    scale multiply the light map.
    """
    if env.stream is not None:
        return _project_streamed(env, basis, supersample) * env.stream.scale
    weights = project_weights(basis, env.width, env.height, env.rotation_deg, supersample)
    if isinstance(weights, GridWeights):
        key = ("phi-reduced", basis.grid[1])
        reduced = env._cache.get(key)
        if reduced is None:
            reduced = weights.reduce_phi(env.radiance)
            env._cache[key] = reduced
        return weights.apply(env.radiance, reduced)
    return weights.apply(env.radiance)


def _project_streamed(env: Environment, basis: LightBasis, supersample: int | None
                      ) -> np.ndarray:
    cache = env._cache
    if basis.is_grid:
        weights = project_weights(basis, env.width, env.height, env.rotation_deg)
        n_phi = basis.grid[1]
        key = ("phi-reduced", n_phi)
        finer = [k[1] for k in list(cache) if k[0] == "phi-reduced" and k[1] % n_phi == 0]
        if key not in cache and finer:
            # the grid's band edges are some of a finer grid's: its bands summed, no re-read
            m = finer[0]
            cache[key] = cache[("phi-reduced", m)].reshape(n_phi, m // n_phi, env.width,
                                                          3).sum(axis=1)
        if key not in cache:
            fold = _LatLongFold(n_phi, env.height, env.width)
            _read_stream(env, fold)
            cache[key] = fold.total
        return weights.apply(None, cache[key])
    s = int(supersample or _scattered_supersample(basis, env.width, env.height))
    key = ("scattered",) + _basis_key(basis) + (env.rotation_deg, s)
    if key not in cache:
        acc = _ScatterSum(_ScatterSampler(basis, env.width, env.height, env.rotation_deg, s))
        _read_stream(env, acc)
        cache[key] = acc.result()
    return cache[key].copy()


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
