"""What a real rig adds to ideal frames (``lightstage simulate --artifacts``).

Each artifact is declared in the manifest the way a rig's exporter would (encoding, flat
field, dark frame, per-light intensity, lens distortion, known-dead lights), except the lens
flare and the phi bar, which a rig does not know about: ingest must find them (the paper:
"these regions appear in the same places across images"). Their true light indices go to
``truth/artifacts.json``.

Camera model per pass at stop ``s`` (2^s times the base exposure)::

    linear = 2^s * flat * (intensity_i * color * clean_i + flare_i) * bar_i + dark + noise
    code   = encode(clip(linear, 0, 1))      quantised to 16 bits
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.sphere import angles, normalize

FLARE_SIGMA_DEG = 4.0      # angular size of the flare's light-space spot
FLARE_STRENGTH = 0.25      # veiling glare at the spot's centre, linear units
BAR_TRANSMISSION = 0.03    # what the phi bar lets through


@dataclass
class CameraArtifacts:
    """The artifacts of one camera: per-light flare and bar, and the sensor's images."""

    flare: np.ndarray                  # (n,) flare strength per light (0 for most)
    bar_lights: np.ndarray             # indices of lights whose frames the bar crosses
    bar_offset: np.ndarray             # (len(bar_lights),) band position in [-1, 1]
    flat: np.ndarray                   # (H, W) gain * vignetting, what ingest divides by
    dark: np.ndarray                   # (H, W, 3) black level, linear
    distortion: np.ndarray             # OpenCV k1, k2, p1, p2, k3
    dead_lights: list[int] = field(default_factory=list)

    @property
    def flare_lights(self) -> np.ndarray:
        return np.flatnonzero(self.flare > 0.02 * FLARE_STRENGTH)


def camera_artifacts(basis: LightBasis, camera: Camera, rng: np.random.Generator,
                     gain: float) -> CameraArtifacts:
    n = len(basis)
    towards_camera = normalize(camera.centre)
    # a light points into the lens when it sits opposite the camera, behind the subject
    cos_to_flare = basis.directions @ (-towards_camera)
    ang = np.degrees(np.arccos(np.clip(cos_to_flare, -1, 1)))
    flare = FLARE_STRENGTH * np.exp(-0.5 * (ang / FLARE_SIGMA_DEG) ** 2)
    flare[ang > 3 * FLARE_SIGMA_DEG] = 0.0
    # the phi bar: a thin curve across part of the lower half of the reflectance functions
    theta, phi = angles(basis.directions)
    theta_cam, _ = angles(towards_camera)
    lower = (phi > np.radians(105)) & (phi < np.radians(165))
    curve = theta_cam + np.pi * 0.35 + 0.8 * (phi - np.radians(105))
    dtheta = np.angle(np.exp(1j * (theta - curve)))
    half_width = np.radians(4.0) if basis.grid is None else 1.01 * np.pi / basis.grid[0]
    on_bar = lower & (np.abs(dtheta) < 2.5 * half_width)
    bar_lights = np.flatnonzero(on_bar)
    bar_offset = np.clip(dtheta[on_bar] / (2.5 * half_width), -1, 1)
    H, W = camera.height, camera.width
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - (W - 1) / 2) ** 2 + (yy - (H - 1) / 2) ** 2) / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
    flat = gain * (1.0 - 0.3 * r2) * (1.0 + 0.01 * rng.standard_normal((H, W)))
    dark = 0.002 + 0.0005 * rng.standard_normal((H, W, 3))
    distortion = np.array([-0.04, 0.01, 0.0, 0.0, 0.0])
    dead = sorted(int(i) for i in rng.choice(n, size=min(2, n // 8), replace=False))
    return CameraArtifacts(flare, bar_lights, bar_offset, flat.astype(np.float32),
                           np.maximum(dark, 0).astype(np.float32), distortion, dead)


def light_intensity(n: int, rng: np.random.Generator) -> np.ndarray:
    """Per-light RGB output of LEDs or a lamp that varies a few percent."""
    return np.clip(1.0 + 0.05 * rng.standard_normal((n, 1)) + 0.01 * rng.standard_normal((n, 3)),
                   0.8, 1.2)


def flare_image(camera: Camera, strength: float) -> np.ndarray:
    """Veiling glare over the whole frame plus a soft ghost near its centre, ``(H, W, 1)``."""
    H, W = camera.height, camera.width
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - 0.55 * W) ** 2 + (yy - 0.45 * H) ** 2) / (0.2 * max(W, H)) ** 2
    return (strength * (0.35 + 0.65 * np.exp(-0.5 * r2)))[..., None].astype(np.float32)


def bar_image(camera: Camera, offset: float) -> np.ndarray:
    """Transmission ``(H, W, 1)`` of the phi bar passing in front of the lens: a dark slanted
    band whose position follows ``offset`` in [-1, 1] as the light moves along the bar."""
    H, W = camera.height, camera.width
    yy, xx = np.mgrid[0:H, 0:W]
    s = (xx - W / 2) / W + 0.3 * (yy - H / 2) / H - 0.6 * offset
    band = 1.0 / (1.0 + np.exp((np.abs(s) - 0.3) / 0.02))  # ~60% of the width, soft edges
    return (1.0 - (1.0 - BAR_TRANSMISSION) * band)[..., None].astype(np.float32)


def sensor_noise(linear: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Shot noise (full well ~ 20 000 e-) and read noise, in linear units."""
    sigma = np.sqrt(np.maximum(linear, 0) / 20000.0 + 1e-4 ** 2)
    return (linear + sigma * rng.standard_normal(linear.shape)).astype(np.float32)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding of values in [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
