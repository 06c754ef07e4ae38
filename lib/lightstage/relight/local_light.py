"""Local light: different illumination on different pixels (the paper's section 3.4).

The reflectance field is a slice of a *non-local* field: every light lit the whole face, so it
"does not tell us how to render a person under dappled light or in partial shadow". What the
paper proposes instead, and this module does, is "to illuminate different pixels of the face
using different models of incident illumination". Per pixel ``p`` and lighting ``k`` with
coefficient ``m_k(p)``:

    Lhat(p) = sum_k m_k(p) sum_i R_p(i) Lbar_k,i dOmega_i          (eq. 4 per lighting)

e.g. a shaft of light: an ambient environment everywhere (``m_0 = 1``) plus a sun where the
shaft falls (``m_1`` = the shaft's footprint on the image), or dappled light: one environment
multiplied by a per-pixel modulation image (the shadow of leaves, as it would fall on the face).

**This is not physically valid**, as the paper says: "changes to the indirect illumination are
not considered". A shaft of light just below the eye lights only those pixels, but in reality
the lit skin would also throw light onto the underside of the brow and the side of the nose;
light that enters the skin in the shaft and leaves it outside (subsurface scattering) is
likewise lost, and a modulation that is not the true footprint of the light on the 3D surface
(seen from this camera) puts the light in the wrong place. Use it for looks, not for truth.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lightstage.core import imageio
from lightstage.core.errors import LightstageError
from lightstage.field.store import ReflectanceField
from lightstage.relight.weighted_sum import relight_field


def combine(images: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """``sum_k coefficients[..., k] * images[k]``: images ``(K, H, W, 3)`` relit under each
    lighting, coefficients ``(H, W, K)`` (grey) or ``(H, W, K, 3)`` (per channel). Returns
    ``(H, W, 3)`` float32."""
    images = np.asarray(images, dtype=np.float32)
    m = np.asarray(coefficients, dtype=np.float32)
    K, H, W, _ = images.shape
    if m.ndim == 3:
        m = m[..., None]
    if m.shape[:3] != (H, W, K) or m.shape[3] not in (1, 3):
        raise ValueError(f"coefficients of shape {m.shape} do not fit {K} images of {W}x{H}")
    return np.einsum("khwc,hwkc->hwc", images, np.broadcast_to(m, (H, W, K, 3)))


def relight_local(field: ReflectanceField, camera: str, weights: np.ndarray,
                  coefficients: np.ndarray) -> np.ndarray:
    """One camera of a field relit with a different mix of lightings at every pixel.

    Parameters
    ----------
    field, camera : the reflectance field and the camera (view) to render.
    weights : ``(K, n, 3)`` eq. 4 weights of ``K`` lightings (``relight.eq4_weights``).
    coefficients : ``(H, W, K)`` or ``(H, W, K, 3)``: how much of lighting ``k`` each pixel
        receives (the per-pixel light maps are ``sum_k coefficients_k * light map_k``).

    Returns the ``(H, W, 3)`` float32 image. Not physically valid (see the module docstring).
    """
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 2:
        weights = weights[None]
    return combine(relight_field(field, camera, weights), coefficients)


def modulate(images: np.ndarray, modulation: np.ndarray) -> np.ndarray:
    """Images ``(K, H, W, 3)`` multiplied per pixel by ``modulation (H, W)`` or
    ``(H, W, 3)``: every lighting modulated by the same light-map image (dappled light).
    Returns float32 ``(K, H, W, 3)``."""
    images = np.asarray(images, dtype=np.float32)
    m = np.asarray(modulation, dtype=np.float32)
    if m.ndim == 2:
        m = m[..., None]
    if m.shape[:2] != images.shape[1:3]:
        raise ValueError(f"modulation {m.shape[1]}x{m.shape[0]} does not fit images "
                         f"{images.shape[2]}x{images.shape[1]}")
    return images * m[None]


def load_modulation(path, width: int, height: int) -> np.ndarray:
    """A modulation image for a ``width x height`` view, ``(H, W, 3)`` float32.

    Any image OpenImageIO reads; its values are taken as they are (integer files as code
    values in [0, 1], not linearised: a painted mask means what it shows), a grey image is used
    for all three channels, and an image of another size is resampled to the view (area
    averaging). Negative, NaN or Inf values are errors."""
    pixels, _ = imageio.read_image(Path(path), LightstageError, channels=3)
    if not np.all(np.isfinite(pixels)) or np.any(pixels < 0):
        raise LightstageError(path, "local-light image has negative, NaN or Inf values")
    h, w = pixels.shape[:2]
    if (w, h) != (width, height):
        if abs(w / h - width / height) > 0.02 * width / height:
            raise LightstageError(path, f"local-light image is {w}x{h}, the view is "
                                  f"{width}x{height} (another aspect ratio)")
        pixels = cv2.resize(pixels, (width, height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(pixels, dtype=np.float32)
