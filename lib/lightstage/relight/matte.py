"""Environment matting (Zongker et al. 1999) with the light stage (the paper's appendix).

Relighting a scene with refractive or mirror-like objects from an HDR light-stage capture
shows "a low-resolution version of the lighting environment in the background" (each light
stands for a whole cell of directions). To show a high-resolution background instead, the
appendix captures an *environment matte* of the scene, "computed the contribution of the
reflected, refracted, and transmitted light from the background", "summed all but the
contribution from the background lighting directions" and "added in the light from the
environment matte". This module does both steps.

**The backdrop.** The background is a rectangle of directions, the *matte region*, azimuth
``theta`` in ``[theta0, theta1]`` and inclination ``phi`` in ``[phi0, phi1]`` (degrees): the part
of the light stage's sphere behind the subject, which can show images (a display, or the
stage's own lights). Backdrop coordinates are ``x = (theta1 - theta) / (theta1 - theta0)``
(to the right, as a camera looking into it sees it, like a lat-long image's columns) and
``y = (phi - phi0) / (phi1 - phi0)`` (down), both in [0, 1]: a *background image* covering the
region is a crop of a lat-long environment, at any resolution. The region should fall on the
light basis' cell boundaries, so that "the background lighting directions" are whole lights.

**The capture** (manifest extension ``"x-environment-matte"``, written by
``lightstage simulate --matte``)::

    {"frames": "matte/{camera}/{pattern}.exr", "code": "gray", "bits": [bx, by],
     "region": {"theta": [t0, t1], "phi": [p0, p1]}, "patterns": [...], "level": 1.0}

with every light of the stage off and the region showing, at radiance ``level`` where lit:
``black`` (nothing), ``white`` (all of it), and the reflected Gray-code stripes of ``x`` and
``y``, coarsest first (``x00`` is the top bit of ``gray(floor(x 2^bx))``, ...).

**The matte** (Zongker et al.'s model without the foreground terms, which the light-stage
capture holds): each pixel sees the background image ``B`` averaged over an axis-aligned
rectangle ``[x0, x1] x [y0, y1]``, scaled by an RGB coefficient ``rho``::

    C = rho * mean(B over [x0, x1] x [y0, y1])

``rho = (white - black) / level``. For each stripe pattern the observed fraction
``f_b = (I_b - I_black) / (I_white - I_black)`` (luminance) is the share of the rectangle the
stripes cover; x and y are separable (vertical stripes depend on ``x`` only), and each
interval is found by Zongker et al.'s search for the interval whose stripe coverage best fits
the fractions, coarse to fine (:func:`fit_intervals`): all intervals of 64 blocks with the 6
coarsest patterns, then both ends refined to single cells with every pattern.

**The composite** (:func:`composite`): ``relight(field, lights outside the region) +`` the
matte applied to the background image, at pixels the matte covers; pixels it does not cover
(where the backdrop reaches the subject only as diffuse light, which the matting passes here do
not record) keep the field's own relighting by the region's lights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightstage.capture import manifest as capmod
from lightstage.capture.matte_region import MatteRegion
from lightstage.relight import environment
from lightstage.core import colour, imageio
from lightstage.relight.environment import Environment
from lightstage.core.errors import CaptureError, LightstageError
from lightstage.field.decode import FrameDecoder
from lightstage.field.store import ReflectanceField
from lightstage.core.log import get_logger
from lightstage.relight.weighted_sum import eq4_weights, relight_field

log = get_logger(__name__)

EXTENSION = "x-environment-matte"
#: A pixel is covered by the matte where its white-minus-black luminance exceeds this share
#: of the backdrop's radiance.
COVERAGE_THRESHOLD = 1e-4
#: Coarse search: intervals of 2^COARSE_BITS blocks.
COARSE_BITS = 6
CHANNELS = ["x0", "x1", "y0", "y1", "rho.R", "rho.G", "rho.B"]


@dataclass
class EnvironmentMatte:
    """Per pixel of one camera: the backdrop rectangle ``[x0, x1] x [y0, y1]`` (backdrop
    coordinates in [0, 1]) and the RGB coefficient ``rho`` (``(H, W, 3)``); ``rho = 0`` where
    the pixel does not see the backdrop."""

    camera: str
    x0: np.ndarray
    x1: np.ndarray
    y0: np.ndarray
    y1: np.ndarray
    rho: np.ndarray
    region: MatteRegion
    bits: tuple[int, int]

    @property
    def covered(self) -> np.ndarray:
        """``(H, W)`` bool: the pixels that see the backdrop."""
        return self.rho @ colour.LUMINANCE > COVERAGE_THRESHOLD

    def write(self, path, inputs=()) -> None:
        """An EXR with channels ``x0 x1 y0 y1 rho.R rho.G rho.B`` and the region, bits and
        camera in the header (``lightstage:matte:*``), written atomically (never over one of
        ``inputs``, e.g. the capture, or a file this tool did not write)."""
        img = np.dstack([self.x0, self.x1, self.y0, self.y1, self.rho]).astype(np.float32)
        imageio.write_image(path, img, channel_names=CHANNELS, inputs=inputs, attributes={
            "lightstage:matte:camera": self.camera,
            "lightstage:matte:region": "%r,%r,%r,%r" % (self.region.theta0, self.region.theta1,
                                                         self.region.phi0, self.region.phi1),
            "lightstage:matte:bits": "%d,%d" % self.bits})
        log.info("wrote environment matte %s (camera %s, %d pixels covered)", path,
                 self.camera, int(self.covered.sum()))

    @classmethod
    def read(cls, path) -> "EnvironmentMatte":
        pixels, info = imageio.read_image(Path(path), LightstageError)
        attrs = info.attributes
        try:
            region = MatteRegion(*(float(v) for v in
                                   str(attrs["lightstage:matte:region"]).split(",")))
            bits = tuple(int(v) for v in str(attrs["lightstage:matte:bits"]).split(","))
            camera = str(attrs["lightstage:matte:camera"])
        except (KeyError, ValueError, TypeError):
            raise LightstageError(path, "not an environment matte (no lightstage:matte "
                                  "attributes; make one with 'lightstage matte')") from None
        if pixels.shape[2] != len(CHANNELS):
            raise LightstageError(path, f"has {pixels.shape[2]} channels, an environment "
                                  f"matte has {len(CHANNELS)}")
        c = [pixels[..., k] for k in range(4)]
        return cls(camera, *c, pixels[..., 4:7], region, bits)


# --- the Gray-code stripes and the interval search ----------------------------------------

def gray_table(bits: int) -> np.ndarray:
    """``(bits, 2^bits)``: whether stripe pattern ``b`` (0 = coarsest) is lit over cell ``c``."""
    cell = np.arange(1 << bits)
    gray = cell ^ (cell >> 1)
    return ((gray[None, :] >> (bits - 1 - np.arange(bits))[:, None]) & 1).astype(np.float64)


def _coverage(prefix: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Share of cells ``[lo, hi)`` each pattern lights, from its prefix sums ``(bits, N + 1)``:
    ``(..., bits)``."""
    length = np.maximum(hi - lo, 1)[..., None]
    return (np.moveaxis(prefix[:, hi], 0, -1) - np.moveaxis(prefix[:, lo], 0, -1)) / length


def fit_intervals(fractions: np.ndarray, bits: int, chunk: int = 2048
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The cell interval ``[lo, hi)`` (integers in ``0..2^bits``) whose stripe coverage best
    fits each row of observed ``fractions (P, bits)`` in least squares (Zongker et al.'s
    rectangle search, one axis).

    Coarse to fine: every interval of ``2^6`` blocks (2080 of them) against the 6 coarsest
    patterns (constant over a block), as one matrix product; then each end moved to single
    cells within a block of where the coarse search put it, against every pattern."""
    f = np.asarray(fractions, dtype=np.float64)
    P = len(f)
    N = 1 << bits
    table = gray_table(bits)
    prefix = np.concatenate([np.zeros((bits, 1)), np.cumsum(table, axis=1)], axis=1)
    nb = min(bits, COARSE_BITS)
    NB = 1 << nb
    block = N // NB
    a, b = np.triu_indices(NB + 1, k=1)                        # 0 <= a < b <= NB
    coarse_prefix = prefix[:nb, ::block] / block               # (nb, NB + 1), in blocks
    M = _coverage(coarse_prefix, a, b)                         # (C, nb)
    M2 = np.sum(M * M, axis=1)
    lo = np.zeros(P, np.int64)
    hi = np.ones(P, np.int64)
    offsets = np.arange(-block, block + 1)
    for s in range(0, P, chunk):
        fc = f[s:s + chunk, :nb]
        best = np.argmin(M2[None, :] - 2 * fc @ M.T, axis=1)
        lo_c, hi_c = a[best] * block, b[best] * block
        if block == 1:
            lo[s:s + chunk], hi[s:s + chunk] = lo_c, hi_c
            continue
        L = np.clip(lo_c[:, None, None] + offsets[None, :, None], 0, N)   # (p, m, 1)
        R = np.clip(hi_c[:, None, None] + offsets[None, None, :], 0, N)   # (p, 1, m)
        L, R = np.broadcast_arrays(L, R)
        model = _coverage(prefix, L, R)                                   # (p, m, m, bits)
        err = np.sum((model - f[s:s + chunk, None, None, :]) ** 2, axis=-1)
        err = np.where(R > L, err, np.inf)
        k = np.argmin(err.reshape(len(fc), -1), axis=1)
        lo[s:s + chunk] = L.reshape(len(fc), -1)[np.arange(len(fc)), k]
        hi[s:s + chunk] = R.reshape(len(fc), -1)[np.arange(len(fc)), k]
    return lo, hi


# --- extraction -----------------------------------------------------------------------------

def matte_spec(cap: capmod.Capture) -> dict:
    """The capture's ``x-environment-matte`` entry, checked."""
    spec = cap.manifest.get(EXTENSION)
    where = cap.manifest_path
    if spec is None:
        raise CaptureError(where, f"has no {EXTENSION!r} entry (no coded backdrop passes; "
                           "simulate with --matte)")
    try:
        bits = tuple(int(b) for b in spec["bits"])
        region = MatteRegion.from_dict(spec["region"])
        frames = str(spec["frames"])
        level = float(spec.get("level", 1.0))
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise CaptureError(where, f"{EXTENSION!r} is malformed ({e})") from None
    if spec.get("code", "gray") != "gray" or len(bits) != 2 or min(bits) < 1 or max(bits) > 16:
        raise CaptureError(where, f"{EXTENSION!r}: only Gray codes of 1 to 16 bits per axis")
    if not (region.theta0 < region.theta1 and region.phi0 < region.phi1) or level <= 0:
        raise CaptureError(where, f"{EXTENSION!r}: empty region or non-positive level")
    if "{pattern}" not in frames:
        raise CaptureError(where, f"{EXTENSION!r} frames {frames!r} has no {{pattern}} field")
    return {"bits": bits, "region": region, "frames": frames, "level": level}


def extract(capture_path, camera: str | None = None) -> EnvironmentMatte:
    """The environment matte of one camera (default the first) of a capture with coded
    backdrop passes (see the module docstring)."""
    cap = capmod.load(capture_path)
    spec = matte_spec(cap)
    cam_spec = cap.camera(camera) if camera else cap.cameras[0]
    decoder = FrameDecoder(cap, cam_spec)
    bits, region, level = spec["bits"], spec["region"], spec["level"]

    def read(pattern: str) -> np.ndarray:
        rel = spec["frames"].format(camera=cam_spec.name, pattern=pattern)
        path = capmod.resolve_inside(cap.root, rel, cap.manifest_path, "matte frame")
        codes, _ = cap.read_camera_image(cam_spec.name, path, "matte frame")
        return decoder.undistort(decoder.linear(codes)).astype(np.float64) / level

    black, white = read("black"), read("white")
    rho = np.maximum(white - black, 0.0)
    lum = rho @ colour.LUMINANCE
    covered = lum > COVERAGE_THRESHOLD
    H, W = lum.shape
    coords = {}
    for axis, n_bits in (("x", bits[0]), ("y", bits[1])):
        f = np.stack([(read(f"{axis}{b:02d}") - black) @ colour.LUMINANCE
                      for b in range(n_bits)], axis=-1)
        f = np.clip(f[covered] / lum[covered][:, None], 0.0, 1.0)
        lo, hi = fit_intervals(f, n_bits)
        c0, c1 = np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
        c0[covered], c1[covered] = lo / (1 << n_bits), hi / (1 << n_bits)
        coords[axis] = (c0, c1)
    rho[~covered] = 0.0
    log.info("camera %s: environment matte of %d pixels (%d x %d bits)", cam_spec.name,
             int(covered.sum()), *bits)
    return EnvironmentMatte(cam_spec.name, *coords["x"], *coords["y"],
                            rho.astype(np.float32), region, bits)


# --- compositing -----------------------------------------------------------------------------

def box_mean(image: np.ndarray, x0, x1, y0, y1) -> np.ndarray:
    """Mean of ``image (h, w, C)`` (constant over each pixel) over rectangles given in unit
    coordinates ``[x0, x1] x [y0, y1]`` (arrays of one shape ``S``): ``(*S, C)``, exact for
    fractional edges (bilinear lookups of the summed-area table)."""
    img = np.asarray(image, dtype=np.float64)
    h, w, C = img.shape
    sat = np.zeros((h + 1, w + 1, C))
    sat[1:, 1:] = np.cumsum(np.cumsum(img, axis=0), axis=1)

    def at(x, y):  # integral over [0, x] x [0, y] in pixel units
        x = np.clip(x * w, 0, w)
        y = np.clip(y * h, 0, h)
        c0 = np.minimum(np.floor(x).astype(np.int64), w - 1)
        r0 = np.minimum(np.floor(y).astype(np.int64), h - 1)
        fx, fy = (x - c0)[..., None], (y - r0)[..., None]
        return ((1 - fx) * (1 - fy) * sat[r0, c0] + fx * (1 - fy) * sat[r0, c0 + 1]
                + (1 - fx) * fy * sat[r0 + 1, c0] + fx * fy * sat[r0 + 1, c0 + 1])

    x0, x1, y0, y1 = (np.asarray(v, dtype=np.float64) for v in (x0, x1, y0, y1))
    area = (np.maximum(x1 - x0, 1e-12) * w * np.maximum(y1 - y0, 1e-12) * h)[..., None]
    total = at(x1, y1) - at(x0, y1) - at(x1, y0) + at(x0, y0)
    return total / area


def background_from_environment(env: Environment, region: MatteRegion,
                                size: tuple[int, int] | None = None) -> np.ndarray:
    """The background image of the region cut from an environment (its rotation applied),
    ``(h, w, 3)``, by default at the environment's own resolution."""
    if size is None:
        size = (max(1, round(env.width * (region.theta1 - region.theta0) / 360.0)),
                max(1, round(env.height * (region.phi1 - region.phi0) / 180.0)))
    w, h = size
    x, y = np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)
    return env.radiance_at(region.directions(x, y)).astype(np.float32)


@dataclass
class Composite:
    """The parts of :func:`composite`, each ``(H, W, 3)`` float32."""

    image: np.ndarray        # the composite
    foreground: np.ndarray   # relit by the lights outside the region (appendix (g, h))
    matte: np.ndarray        # the background through the matte (appendix (e, f))
    region_lights: np.ndarray  # relit by the region's lights (kept where the matte is empty)


def composite(matte: EnvironmentMatte, field: ReflectanceField, env: Environment,
              background: np.ndarray | None = None, path=None) -> Composite:
    """The scene relit by ``env`` with the high-resolution background seen through the matte.

    Parameters
    ----------
    matte : the camera's environment matte (:func:`extract`); the field must have its camera.
    field : the light-stage reflectance field of the same scene (HDR, so the lights seen
        directly and through the object are recorded).
    env : the lighting environment (rotation, exposure applied).
    background : the background image over the matte region ``(h, w, 3)`` scene-linear, any
        resolution; default: cut from ``env`` at its resolution
        (:func:`background_from_environment`).
    path : the matte's file, for error messages.
    """
    cam = field.camera(matte.camera)
    if matte.rho.shape[:2] != (cam.height, cam.width):
        raise LightstageError(path, f"matte is {matte.rho.shape[1]}x{matte.rho.shape[0]}, "
                              f"field camera {matte.camera!r} is {cam.width}x{cam.height}")
    basis = field.basis
    in_region = matte.region.lights(basis, path)
    weights = eq4_weights(basis, environment.project(env, basis))
    outside = np.where(in_region[:, None], 0.0, weights)
    inside = np.where(in_region[:, None], weights, 0.0)
    foreground, region_lights = relight_field(field, matte.camera, np.stack([outside, inside]))
    if background is None:
        background = background_from_environment(env, matte.region)
    seen = (matte.rho * box_mean(background, matte.x0, matte.x1, matte.y0, matte.y1)
            ).astype(np.float32)
    seen[~matte.covered] = 0.0
    image = foreground + np.where(matte.covered[..., None], seen, region_lights)
    return Composite(image.astype(np.float32), foreground, seen, region_lights)
