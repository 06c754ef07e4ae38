"""Pictures a person would rather look at than read: contact sheets of frames with their
impulse light maps (paper fig. 5), mosaics of reflectance functions (fig. 3), maps (fig. 14).

These are previews: linear values are scaled and sRGB-encoded (IEC 61966-2-1) for PNG. The
colour-managed display path for relit images is ``lightstage.core.colour``.
"""

from __future__ import annotations

import cv2
import numpy as np

from lightstage.core import imageio
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.sphere import TWO_PI, angles, normalize


def srgb(linear: np.ndarray) -> np.ndarray:
    """sRGB-encoded display values in [0, 1] of linear values (clipped)."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def auto_scale(images, percentile: float = 99.5, target: float = 0.9) -> float:
    """A scale that brings the ``percentile`` of the non-zero values of ``images`` to
    ``target``."""
    vals = np.concatenate([np.asarray(i, dtype=np.float64).ravel() for i in images])
    vals = vals[vals > 0]
    if len(vals) == 0:
        return 1.0
    return target / max(np.percentile(vals, percentile), 1e-12)


def label(img: np.ndarray, text: str) -> np.ndarray:
    """Write ``text`` in the top-left corner of a display image (values in [0, 1])."""
    out = np.ascontiguousarray(np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    scale = max(0.3, out.shape[0] / 500)
    cv2.putText(out, text, (4, int(14 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale,
                (255, 255, 255), 1, cv2.LINE_AA)
    return out.astype(np.float32) / 255.0


def tile(images: list[np.ndarray], columns: int, gap: int = 2, background: float = 0.0) -> np.ndarray:
    """Arrange equally sized images ``(h, w, 3)`` on a grid."""
    h, w = images[0].shape[:2]
    rows = -(-len(images) // columns)
    sheet = np.full((rows * (h + gap) + gap, columns * (w + gap) + gap, 3), background, np.float32)
    for k, img in enumerate(images):
        r, c = divmod(k, columns)
        y, x = gap + r * (h + gap), gap + c * (w + gap)
        sheet[y:y + h, x:x + w] = img[..., :3]
    return sheet


def centre_on_camera(img: np.ndarray, camera: Camera | None) -> np.ndarray:
    """Roll a reflectance-function image (columns = theta) so that the camera's azimuth is in
    the middle column, as in the paper's figs. 3 and 4."""
    if camera is None:
        return img
    theta_c, _ = angles(normalize(camera.centre))
    width = img.shape[1]
    shift = int(round(width / 2 - theta_c / TWO_PI * width - 0.5))
    return np.roll(img, shift, axis=1)


def impulse_light_map(basis: LightBasis, light: int, camera: Camera | None = None) -> np.ndarray:
    """The light map that lights only ``light`` (paper fig. 5, under each frame)."""
    values = np.zeros((len(basis), 3), np.float32)
    values[light] = 1.0
    img = basis.as_image(values)
    img = np.where(img > 0, 1.0, 0.12).astype(np.float32)
    return centre_on_camera(img, camera)


def contact_sheet_lights(basis: LightBasis, camera: Camera) -> list[int]:
    """Five telling lights, as in fig. 5: from the camera, above, either side, and below."""
    c = normalize(camera.centre)
    side = normalize(np.cross([0.0, 1.0, 0.0], c))
    wanted = [c, normalize(c + 2.5 * np.array([0, 1.0, 0])), side, -side,
              normalize(c - 1.2 * np.array([0, 1.0, 0]))]
    out = []
    for w in wanted:
        i = int(basis.nearest(np.asarray(w)))
        if i not in out:
            out.append(i)
    return out


def write_contact_sheet(path, sheets: list[dict], basis: LightBasis, width: int = 240) -> None:
    """One row per camera: each chosen frame with its impulse light map below it."""
    rows = []
    scale = auto_scale([f for s in sheets for f in s["frames"].values()])
    for s in sheets:
        cells = []
        for light, frame in sorted(s["frames"].items()):
            h = int(round(frame.shape[0] * width / frame.shape[1]))
            img = cv2.resize(srgb(frame * scale).astype(np.float32), (width, h),
                             interpolation=cv2.INTER_AREA)
            lm = impulse_light_map(basis, light)
            lm = cv2.resize(lm, (width, width // 2), interpolation=cv2.INTER_NEAREST)
            cell = np.concatenate([label(img, f"{s['camera']} light {light}"),
                                   np.zeros((2, width, 3), np.float32), lm], axis=0)
            cells.append(cell)
        rows.append(tile(cells, len(cells)))
    width_max = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width_max - r.shape[1]), (0, 0))) for r in rows]
    imageio.write_png(path, np.concatenate(rows, axis=0))


def reflectance_mosaic(functions: np.ndarray, lattice: tuple[int, int], basis: LightBasis,
                       camera: Camera | None = None, gap: int = 1) -> np.ndarray:
    """Fig. 3: the reflectance functions ``(rows * cols, n, 3)`` of a lattice of pixels, each
    drawn as its ``n_phi x n_theta`` image (camera direction in the middle), tiled in the
    pixels' own arrangement and brightened to show the dim ones."""
    rows, cols = lattice
    images = [centre_on_camera(basis.as_image(f), camera) for f in functions]
    scale = auto_scale(images, 99.0, 1.0)
    images = [srgb(i * scale).astype(np.float32) for i in images]
    return tile(images, cols, gap)
