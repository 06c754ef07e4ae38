"""Image files through OpenImageIO: read as float arrays, write EXR and PNG, atomically.

Every reader returns ``float32 (H, W, C)`` arrays with the file's own values (no colour
conversion: that is OCIO's job, in ``lightstage.core.colour``). Integer files are normalised to
[0, 1] by OpenImageIO. Failures raise :class:`~lightstage.core.errors.LightstageError` naming the file.

Every image written here goes through :func:`lightstage.core.writer.file_output` (written aside,
renamed in; never over an input or over an image this tool did not write) and carries the
writer's stamp, ``Software = "lightstage <version>"``, which is how a later run knows it may
replace it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from lightstage.core import writer
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger, native_messages

log = get_logger(__name__)

# OpenImageIO would print errors nobody retrieved when the process exits, after our own message
oiio.attribute("oiio:print_uncaught_errors", 0)


def one_line(text: str) -> str:
    """An OpenImageIO error (often several lines, repeating) as one line for our message."""
    lines = list(dict.fromkeys(line.strip() for line in (text or "").splitlines() if line.strip()))
    return "; ".join(lines)[:500]


@dataclass
class ImageInfo:
    """What a file says about itself: size, channels, pixel format and header attributes."""

    width: int
    height: int
    channels: int
    format: str
    channel_names: list[str]
    attributes: dict = field(default_factory=dict)


def existing_file(path, error=LightstageError) -> str:
    """``path`` as a string when it names an existing file; else ``error`` saying why (a NUL
    in the path, a folder, nothing there)."""
    path = os.fspath(path)
    if "\x00" in path:
        raise error(path.replace("\x00", "\\0"), "the path has a NUL character")
    if os.path.isdir(path):
        raise error(path, "is a folder, not an image file")
    if not os.path.isfile(path):
        raise error(path, "file not found")
    return path


def image_info(path, error=LightstageError) -> ImageInfo:
    """Header of an image file without reading its pixels."""
    with native_messages(log, os.fspath(path)):
        return _image_info(path, error)


def _image_info(path, error) -> ImageInfo:
    inp = oiio.ImageInput.open(os.fspath(path))
    if inp is None:
        raise error(path, f"cannot open image: {one_line(oiio.geterror()) or 'unreadable'}")
    try:
        spec = inp.spec()
        attrs = {a.name: a.value for a in spec.extra_attribs}
        return ImageInfo(spec.width, spec.height, spec.nchannels, str(spec.format),
                         list(spec.channelnames), attrs)
    finally:
        inp.close()


#: Pixel types :func:`read_image` returns: OpenImageIO's type and numpy's.
_READ_TYPES = {"float": (oiio.FLOAT, np.float32), "uint32": (oiio.UINT32, np.uint32)}


def read_image(path, error=LightstageError, channels: int | None = None, *,
               dtype: str = "float") -> tuple[np.ndarray, ImageInfo]:
    """Pixels ``(H, W, C)`` and header of an image file.

    ``channels``: keep only the first ``channels`` channels (e.g. 3 for RGB of an RGBA file);
    a file with fewer channels is an error. ``dtype``: ``float`` (float32) or ``uint32``
    (integers as stored, so packed bits survive).
    """
    oiio_type, np_type = _READ_TYPES[dtype]
    path = existing_file(path, error)
    with native_messages(log, path):
        inp = oiio.ImageInput.open(path)
        if inp is None:
            raise error(path, f"cannot read image: {one_line(oiio.geterror()) or 'unreadable'}")
        try:
            spec = inp.spec()
            pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio_type)
            if pixels is None:
                problem = inp.geterror() or oiio.geterror() or "truncated file"
                oiio.geterror()   # nothing left pending, which OpenImageIO would print at exit
                raise error(path, f"cannot read pixels: {one_line(problem)}")
            attrs = {a.name: a.value for a in spec.extra_attribs}
            info = ImageInfo(spec.width, spec.height, spec.nchannels, str(spec.format),
                             list(spec.channelnames), attrs)
        finally:
            inp.close()
    pixels = np.asarray(pixels, dtype=np_type).reshape(spec.height, spec.width, spec.nchannels)
    if channels is not None:
        if spec.nchannels < channels and not (spec.nchannels == 1 and channels == 3):
            raise error(path, f"has {spec.nchannels} channel(s), expected {channels}")
        if spec.nchannels == 1 and channels == 3:
            pixels = np.repeat(pixels, 3, axis=2)
        pixels = pixels[..., :channels]
    return pixels, info


#: Values a band of :func:`read_bands` holds at most by default (16 MiB of float32).
BAND_VALUES = 1 << 22


def read_bands(path, error=LightstageError, band_rows: int | None = None, *,
               dtype: str = "float"):
    """``(y0, pixels (b, W, C))``: the image's rows ``y0..y0 + b`` in file order, read
    ``band_rows`` at a time (default: about :data:`BAND_VALUES` values; whole tile rows of a
    tiled file), so that an image of any size is decoded without holding it whole.

    ``dtype``: ``float`` (float32), ``uint32`` (integers as stored) or ``auto`` (float16 for
    an all-half file, exact and half the memory; float32 otherwise). A band that cannot be
    decoded is an ``error`` naming the file and its rows.
    """
    path = existing_file(path, error)
    with native_messages(log, path):   # libpng and OpenEXR print on stderr
        inp = oiio.ImageInput.open(path)
        if inp is None:
            raise error(path, f"cannot read image: {one_line(oiio.geterror()) or 'unreadable'}")
        try:
            spec = inp.spec()
            half = spec.format == oiio.HALF and not list(spec.channelformats)
            kind, np_type = (oiio.HALF, np.float16) if dtype == "auto" and half else \
                _READ_TYPES["float" if dtype == "auto" else dtype]
            w, h, nch = spec.width, spec.height, spec.nchannels
            step = max(1, int(band_rows or BAND_VALUES // max(1, w * nch)))
            tile = spec.tile_height if spec.tile_width else 0
            if tile:
                step = max(tile, step // tile * tile)
            for y0 in range(0, h, step):
                y1 = min(h, y0 + step)
                if tile:
                    px = inp.read_tiles(0, 0, spec.x, spec.x + w, spec.y + y0, spec.y + y1,
                                        spec.z, spec.z + max(1, spec.depth), 0, nch, kind)
                else:
                    px = inp.read_scanlines(0, 0, spec.y + y0, spec.y + y1, spec.z, 0, nch,
                                            kind)
                if px is None:
                    problem = inp.geterror() or oiio.geterror() or "truncated file"
                    oiio.geterror()   # nothing left pending (OpenImageIO prints it at exit)
                    raise error(path, f"cannot read pixels (rows {y0} to {y1}): "
                                      f"{one_line(problem)}")
                yield y0, np.asarray(px, dtype=np_type).reshape(y1 - y0, w, nch)
        finally:
            inp.close()


def check_image(path, error=LightstageError, band_rows: int | None = None) -> ImageInfo:
    """Decode every pixel of the image at ``path`` band by band (:func:`read_bands`; memory:
    one band), for a validator: an ``error`` naming the file where it cannot. Returns its
    header."""
    info = image_info(existing_file(path, error), error)
    for _ in read_bands(path, error, band_rows):
        pass
    return info


def write_image(path, pixels: np.ndarray, *, dtype: str = "float",
                attributes: dict | None = None, compression: str | None = None,
                tile: int | None = None, channel_names: list[str] | None = None,
                inputs=()) -> None:
    """Write ``pixels (H, W[, C])`` to ``path`` atomically; the format follows the extension.

    ``path`` may replace an image this tool wrote, never one of ``inputs`` (the command's
    inputs: files or folders) nor a file of the user's (:class:`~lightstage.core.writer.OutputRefused`).

    dtype:        pixel type in the file: ``float``, ``half``, ``uint16`` or ``uint8``. Integer
                  types take values in [0, 1] (clipped and rounded by OpenImageIO).
                  ``uint32`` (EXR's UINT) stores integer pixels as they are, e.g. packed bits.
    attributes:   extra header attributes, e.g. ``{"oiio:ColorSpace": "..."}``. OpenImageIO
                  stamps ``DateTime`` with the current time unless it is given here or
                  ``$SOURCE_DATE_EPOCH`` is set (then that time, for bit-identical files).
    compression:  e.g. ``zip``, ``zips``, ``zstd``, ``piz`` for EXR (default zip for EXR).
    tile:         write a tiled file with square tiles of this size (EXR).
    """
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    h, w, c = pixels.shape
    spec = image_spec(path, (h, w, c), dtype=dtype, attributes=attributes,
                      compression=compression, tile=tile, channel_names=channel_names)
    src = pixels.astype(np.uint32) if dtype == "uint32" else pixels.astype(np.float32)
    with writer.file_output(path, inputs=inputs) as tmp:
        tmp = os.fspath(tmp)
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, spec):
            raise LightstageError(path, f"cannot write image: {oiio.geterror()}")
        try:
            if not out.write_image(np.ascontiguousarray(src)):
                raise LightstageError(path, f"cannot write pixels: {out.geterror()}")
        finally:
            out.close()


def image_spec(path, shape: tuple[int, int, int], *, dtype: str = "float",
               attributes: dict | None = None, compression: str | None = None,
               tile: int | None = None, channel_names: list[str] | None = None):
    """The OpenImageIO spec :func:`write_image` writes an ``(H, W, C)`` image to ``path``
    with (the same arguments; also for writers that write a file tile by tile)."""
    h, w, c = shape
    type_desc = {"float": oiio.FLOAT, "half": oiio.HALF, "uint16": oiio.UINT16,
                 "uint8": oiio.UINT8, "uint32": oiio.UINT32}[dtype]
    spec = oiio.ImageSpec(w, h, c, type_desc)
    if channel_names:
        spec.channelnames = tuple(channel_names)
    ext = Path(path).suffix.lower()
    if ext == ".exr":
        spec.attribute("compression", compression or "zip")
    elif compression:
        spec.attribute("compression", compression)
    if tile:
        spec.tile_width = spec.tile_height = int(tile)
    attributes = {**writer.image_stamp(), **(attributes or {})}
    if "DateTime" not in attributes and os.environ.get("SOURCE_DATE_EPOCH"):
        # reproducible files (the reproducible-builds convention): OpenImageIO would stamp now
        stamp = time.gmtime(int(os.environ["SOURCE_DATE_EPOCH"]))
        attributes["DateTime"] = time.strftime("%Y:%m:%d %H:%M:%S", stamp)
    for key, value in attributes.items():
        spec.attribute(key, value)
    return spec


def write_png(path, pixels: np.ndarray, bits: int = 8, inputs=()) -> None:
    """Write a display-referred image with values in [0, 1] as an 8- or 16-bit PNG."""
    write_image(path, np.clip(pixels, 0.0, 1.0), dtype="uint8" if bits == 8 else "uint16",
                inputs=inputs)
