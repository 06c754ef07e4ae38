"""Camera response curves from exposure series (Debevec and Malik 1997, the paper's [9]).

OpenCV's ``CalibrateDebevec`` recovers the inverse response ``g`` (code -> relative radiance)
from 8-bit images of a static scene at known exposure times. The curve is written in the
capture format's response CSV (``code, r, g, b``), normalised so that the top code maps to 1 in
every channel (like the ``linear`` and ``srgb`` encodings: code 1.0 -> 1.0; the absolute scale
belongs to the flat field), and made non-decreasing.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lightstage.core import imageio, writer
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger

log = get_logger(__name__)


def calibrate(images: list[np.ndarray], exposures: list[float], samples: int = 200,
              smoothness: float = 10.0) -> np.ndarray:
    """The inverse response ``(256, 3)`` from 8-bit RGB images ``(H, W, 3) uint8`` taken at
    ``exposures`` (seconds, or any proportional unit)."""
    cal = cv2.createCalibrateDebevec(samples=samples, lambda_=smoothness, random=False)
    times = np.asarray(exposures, dtype=np.float32)
    # OpenCV works in BGR; the curve's channels follow the images' channel order either way
    curve = cal.process([np.ascontiguousarray(im) for im in images], times)
    curve = curve.reshape(256, 3).astype(np.float64)
    curve = np.maximum.accumulate(np.maximum(curve, 0.0), axis=0)
    top = curve[-1]
    if np.any(top <= 0):
        raise LightstageError(None, "response recovery failed (flat curve): do the images "
                              "differ in exposure?")
    return curve / top


def write_csv(path, curve: np.ndarray, inputs=()) -> None:
    """Write ``code, r, g, b`` rows (codes 0..255) atomically, after the writer's stamp line
    (never over one of ``inputs`` or a file this tool did not write)."""
    lines = ["code,r,g,b"] + [f"{c},{r:.8g},{g:.8g},{b:.8g}" for c, (r, g, b) in enumerate(curve)]
    with writer.file_output(path, inputs=inputs) as tmp:
        Path(tmp).write_text(writer.csv_stamp() + "\n".join(lines) + "\n")


def read_images(paths) -> list[np.ndarray]:
    """8-bit RGB images for calibration (OpenCV's method needs 8-bit codes)."""
    out = []
    shape = None
    for p in paths:
        info = imageio.image_info(p)
        if not info.format.startswith("uint8"):
            raise LightstageError(p, f"is {info.format}; response calibration needs 8-bit images")
        pixels, _ = imageio.read_image(p, channels=3)
        if shape is not None and pixels.shape != shape:
            raise LightstageError(p, f"is {pixels.shape[1]}x{pixels.shape[0]}, the first image "
                                  f"is {shape[1]}x{shape[0]}")
        shape = pixels.shape
        out.append(np.round(pixels * 255).astype(np.uint8))
    return out
