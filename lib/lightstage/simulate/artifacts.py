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
from pathlib import Path

import numpy as np
from scipy.special import expit

from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.colour import LUMINANCE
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
    draws: list = field(default_factory=list)            # FamilyDraw of each chosen family
    sensor: "Sensor" = None
    truth: "ArtifactTruth" = None                        # set by set_subject
    signal: np.ndarray | None = None                     # (n, H, W, 3) unclipped base pass
    expected: np.ndarray | None = None                   # the same without noise

    @property
    def dark_declared(self) -> bool:
        """The capture declares its dark frame (the noise family may leave it out)."""
        return self.sensor is None or self.sensor.dark_frame

    def set_subject(self, subject: np.ndarray, n: int) -> None:
        """Start the artifact truth of ``n`` lights over the ``subject`` pixels (H, W)."""
        self.truth = ArtifactTruth(n, np.asarray(subject).reshape(self.flat.shape) > 0)
        if n * self.flat.size * 3 <= TRUTH_SIGNAL_MAX_VALUES:
            self.signal = np.zeros((n,) + self.flat.shape + (3,), np.float32)
            self.expected = np.zeros_like(self.signal)

    def truth_dict(self) -> dict:
        out = {"families": [d.family for d in self.draws]}
        if self.sensor is not None:
            out["sensor"] = {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                             for k, v in self.sensor.__dict__.items()}
        if self.truth is not None:
            out.update(self.truth.to_dict())
        return out

    def write_signal(self, truth_dir) -> None:
        """``signal.npy`` and ``expected.npy`` in ``truth_dir``: the base pass's linear sensor
        values ``(n, H, W, 3)`` before clipping, with and without noise (at test sizes)."""
        if self.signal is not None:
            np.save(Path(truth_dir) / "signal.npy", self.signal)
            np.save(Path(truth_dir) / "expected.npy", self.expected)

    @property
    def flare_lights(self) -> np.ndarray:
        return np.flatnonzero(self.flare > 0.02 * FLARE_STRENGTH)


def camera_artifacts(basis: LightBasis, camera: Camera, rng: np.random.Generator,
                     gain: float, families: list[str] | None = None) -> CameraArtifacts:
    """The camera's artifacts: with ``families`` None the fixed set (a flare cluster with a
    floor, the phi bar, two dead lights); otherwise one seeded draw of each family instead."""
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
    out = CameraArtifacts(flare, bar_lights, bar_offset, flat.astype(np.float32),
                          np.maximum(dark, 0).astype(np.float32), distortion, dead)
    if families is not None:
        out.flare = np.zeros(n)
        out.bar_lights, out.bar_offset, out.dead_lights = np.zeros(0, int), np.zeros(0), []
        out.draws = [draw_family(f, basis, camera, rng) for f in families]
        for d in out.draws:
            if d.sensor is not None:
                out.sensor = d.sensor
                s = d.sensor
                out.dark = np.maximum(s.black_level + s.fixed_pattern * rng.standard_normal(
                    (H, W, 3)), 0).astype(np.float32)
    return out


def degrade(camera: Camera, i: int, frame: np.ndarray, color, intensity, arts: CameraArtifacts,
            stops, rng: np.random.Generator, record: bool = True):
    """The linear sensor values, clipped, of light ``i``'s clean frame ``(H, W, 3)`` (white,
    unit intensity) in each exposure pass, yielded as ``(stop, values)``; with ``record``,
    the artifact's energy goes to ``arts.truth`` and the unclipped pass to ``arts.signal``."""
    truth = arts.truth if record else None
    white = np.asarray(color, np.float64) * np.asarray(intensity, np.float64)
    radiance = frame * white
    reason = None
    if arts.flare[i] > 0:
        radiance = radiance + flare_image(camera, float(arts.flare[i]))
        reason = "glare"
    hit = np.flatnonzero(arts.bar_lights == i)
    if len(hit):
        radiance = radiance * bar_image(camera, float(arts.bar_offset[hit[0]]))
        reason = "occluder"
    if i in arts.dead_lights:
        radiance = radiance * 0.0
        reason = "dead"
    if truth is not None and reason is not None:
        truth.record(i, frame, radiance / white, reason)
    for d in arts.draws:
        if i in d.lights():
            if truth is not None:
                truth.record(i, radiance / white, d.apply(i, radiance, False) / white,
                             d.reason)
            radiance = d.apply(i, radiance)
    if truth is not None:
        truth.record(i, frame, frame, None)            # the light's clean level
    noise = sensor_noise if arts.sensor is None else arts.sensor.noise
    for stop in stops:
        linear = (2.0 ** stop) * arts.flat[..., None] * radiance + arts.dark
        noisy = noise(linear, rng)
        if stop == 0 and record and arts.signal is not None:
            arts.signal[i], arts.expected[i] = noisy, linear
        yield stop, np.clip(noisy, 0, 1)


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
    band = expit((0.3 - np.abs(s)) / 0.02)  # ~60% of the width, soft edges
    return (1.0 - (1.0 - BAR_TRANSMISSION) * band)[..., None].astype(np.float32)


def sensor_noise(linear: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Shot noise (full well ~ 20 000 e-) and read noise, in linear units."""
    sigma = np.sqrt(np.maximum(linear, 0) / 20000.0 + 1e-4 ** 2)
    return (linear + sigma * rng.standard_normal(linear.shape)).astype(np.float32)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding of values in [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


# --- seeded artifact families (issue 17) -----------------------------------------------------
#
# Each family is drawn from a seed with randomised shape, size, strength, placement and a
# randomised set of affected lights, and acts on light i's radiance (stage units, before the
# sensor) as   radiance_i -> (scale_i * radiance_i + add_i) * transmission_i.
# ``unusable`` is defined on the artifact's energy over the subject (see ArtifactTruth).

#: Families and the reason ingest must give for a light they make unusable (None: no light
#: becomes unusable; the family tests that nothing is flagged).
FAMILIES = {
    "flare": "flare",          # compact bright spots that follow the light
    "ghost": "flare",          # aperture ghosts mirrored through the frame centre
    "glare_floor": "glare",    # veiling glare lifting the whole frame (a floor) plus a peak
    "glare": "glare",          # veiling glare over the subject fading toward the edges, no floor
    "occluder": "occluder",    # a bar of some width in front of the lens, for a curve of lights
    "led": "dead",             # undeclared LED colour/intensity spread, some dead or dim lights
    "noise": None,             # clipped noise: black level at / above zero, with or without dark
    "exposure": None,          # exposure passes whose long passes clip
}

#: A light is unusable when its artifact's mean absolute luminance over the subject is at
#: least this share of the capture's reference level (the median over lights of the clean
#: frames' mean luminance over the subject).
UNUSABLE_SHARE = 0.02
#: Lights whose artifact energy is below this share are "clean": flagging one is a false
#: positive. Lights between the two are marginal (flagging them or not is no error).
CLEAN_SHARE = UNUSABLE_SHARE / 4
#: Peak artifact radiance (stage units) of additive families: log-uniform in this range.
ADDITIVE_PEAK = (3e-4, 0.1)
#: Occluder band widths as a share of the frame's width.
OCCLUDER_WIDTH = (0.03, 0.4)
#: Largest number of values (lights x pixels x 3) of a camera's unclipped signal kept as truth.
TRUTH_SIGNAL_MAX_VALUES = 20_000_000


@dataclass
class Sensor:
    """The sensor's black level and noise, in linear units of the base pass.

    black_level: added to every pixel before clipping at 0 (0: at zero, so the noise of dark
    pixels clips); dark_frame: the capture declares its dark frame (the black level with its
    fixed pattern) for ingest to subtract, or not; read_noise: sigma of the read noise;
    full_well: electrons at code 1 (shot noise sigma sqrt(x / full_well))."""

    black_level: float = 0.002
    dark_frame: bool = True
    read_noise: float = 1e-4
    full_well: float = 20000.0
    fixed_pattern: float = 0.0005     # per-pixel spread of the black level (a share of 1)

    def noise(self, linear: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        sigma = np.sqrt(np.maximum(linear, 0) / self.full_well + self.read_noise ** 2)
        return (linear + sigma * rng.standard_normal(linear.shape)).astype(np.float32)


def draw_sensor(rng: np.random.Generator) -> Sensor:
    """The noise family: a black level at zero, above zero, or above zero and undeclared."""
    case = rng.integers(3)
    black = 0.0 if case == 0 else float(10 ** rng.uniform(-4, -2.5))
    return Sensor(black_level=black, dark_frame=case != 2,
                  read_noise=float(10 ** rng.uniform(-4.3, -3.3)),
                  full_well=float(10 ** rng.uniform(3.7, 4.5)),
                  fixed_pattern=float(rng.uniform(0, 0.5)) * black)


@dataclass
class FamilyDraw:
    """One seeded draw of a family for one camera: what it does to each affected light."""

    family: str
    shape: tuple[int, int]                                    # (H, W)
    add: dict = field(default_factory=dict)                   # light -> (H, W, 3) radiance
    transmission: dict = field(default_factory=dict)          # light -> (H, W, 1)
    scale: dict = field(default_factory=dict)                 # light -> (3,) output factor
    #: light -> (3,) undeclared LED colour/intensity spread: a calibration error of every
    #: light, not an artifact of some (not counted in the energy that makes lights unusable)
    spread: dict = field(default_factory=dict)
    sensor: Sensor | None = None
    stops: list[float] | None = None

    @property
    def reason(self) -> str | None:
        return FAMILIES[self.family]

    def lights(self) -> set[int]:
        return set(self.add) | set(self.transmission) | set(self.scale) | set(self.spread)

    def apply(self, i: int, radiance: np.ndarray, spread: bool = True) -> np.ndarray:
        """Light ``i``'s radiance ``(H, W, 3)`` with this draw's artifact (and the LED
        spread, unless ``spread`` is False)."""
        if spread and i in self.spread:
            radiance = radiance * self.spread[i]
        if i in self.scale:
            radiance = radiance * self.scale[i]
        if i in self.add:
            radiance = radiance + self.add[i]
        if i in self.transmission:
            radiance = radiance * self.transmission[i]
        return radiance


def _grid(shape):
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    return xx / max(W - 1, 1), yy / max(H - 1, 1), W / max(H, 1)


def _cluster(basis: LightBasis, camera: Camera, rng: np.random.Generator, strength: float):
    """Lights pointing into the lens (behind the subject, around the camera's axis, jittered)
    with strengths falling off over a random angular size, plus a few scattered lights."""
    behind = -normalize(camera.centre)
    jitter = rng.normal(size=3)
    jitter -= (jitter @ behind) * behind
    centre = normalize(behind + np.tan(np.radians(rng.uniform(0, 20))) * normalize(jitter))
    sigma = np.radians(rng.uniform(2.5, 15.0))
    ang = np.arccos(np.clip(basis.directions @ centre, -1, 1))
    s = strength * np.exp(-0.5 * (ang / sigma) ** 2)
    s[ang > 3 * sigma] = 0.0
    for i in rng.choice(len(basis), size=rng.integers(0, 5), replace=False):
        s[i] = max(s[i], strength * rng.uniform(0.2, 1.0))
    lights = np.flatnonzero(s > 0)
    offsets = basis.directions[lights] - centre                  # how each light moves the spot
    return lights, s[lights], offsets


def _tint(rng):
    return np.clip(1.0 + 0.15 * rng.standard_normal(3), 0.6, 1.4)


def draw_family(family: str, basis: LightBasis, camera: Camera, rng: np.random.Generator,
                stops: list[float] | None = None) -> FamilyDraw:
    """A seeded draw of ``family`` (one of :data:`FAMILIES`) for ``camera``."""
    shape = (camera.height, camera.width)
    draw = FamilyDraw(family, shape)
    u, v, aspect = _grid(shape)
    peak = float(np.exp(rng.uniform(*np.log(ADDITIVE_PEAK))))
    if family in ("flare", "ghost", "glare", "glare_floor"):
        lights, strengths, offsets = _cluster(basis, camera, rng, peak)
        tint = _tint(rng)
        if family == "flare":
            spots = [(rng.uniform(0.05, 0.95), rng.uniform(0.05, 0.95),
                      rng.uniform(0.015, 0.08), rng.uniform(0.3, 1.0))
                     for _ in range(rng.integers(1, 4))]
            drift = rng.normal(0, 0.6, (3, 2))                   # frame shift per radian
            for i, s, off in zip(lights, strengths, offsets):
                du, dv = off @ drift
                img = sum(w * np.exp(-0.5 * (((u - x - du) * aspect) ** 2 + (v - y - dv) ** 2)
                                     / r ** 2) for x, y, r, w in spots)
                draw.add[int(i)] = (s * img)[..., None] * tint
        elif family == "ghost":
            cx, cy = rng.uniform(0.2, 0.8, 2)                    # the source's image
            ghosts = [(rng.uniform(-1.5, 1.5), rng.uniform(0.03, 0.15), rng.uniform(0.2, 1.0),
                       rng.random() < 0.4) for _ in range(rng.integers(2, 6))]
            drift = rng.normal(0, 0.4, (3, 2))
            for i, s, off in zip(lights, strengths, offsets):
                du, dv = off @ drift
                img = np.zeros(shape)
                for t, r, w, ring in ghosts:   # along the line through the centre
                    gx, gy = 0.5 + t * (cx + du - 0.5), 0.5 + t * (cy + dv - 0.5)
                    d = np.sqrt(((u - gx) * aspect) ** 2 + (v - gy) ** 2)
                    disc = expit((r - d) / (0.15 * r))
                    if ring:
                        disc = disc - expit((0.7 * r - d) / (0.15 * r))
                    img += w * disc
                draw.add[int(i)] = (s * img)[..., None] * tint
        else:
            cx, cy = 0.5 + rng.uniform(-0.15, 0.15, 2)            # over the subject
            sigma = rng.uniform(0.12, 0.5)
            r2 = (((u - cx) * aspect) ** 2 + (v - cy) ** 2) / sigma ** 2
            profile = np.exp(-0.5 * r2) if rng.random() < 0.5 else (1 + r2) ** -1.5
            if family == "glare_floor":
                floor = rng.uniform(0.15, 0.5)
                profile = floor + (1 - floor) * profile
            for i, s in zip(lights, strengths):
                draw.add[int(i)] = (s * profile)[..., None] * tint
    elif family == "occluder":
        spacing = float(np.median(basis.neighbours(1)[1]))
        lower = np.flatnonzero(basis.directions[:, 1] < 0.3)
        start = basis.directions[rng.choice(lower if len(lower) else np.arange(len(basis)))]
        t = rng.normal(size=3)
        t = normalize(t - (t @ start) * start)
        length = np.radians(rng.uniform(15, 90))
        half = spacing * rng.uniform(0.5, 1.5)
        # distance of each light from the great-circle arc start -> start rotated by length
        normal = np.cross(start, t)
        off_plane = np.arcsin(np.clip(basis.directions @ normal, -1, 1))
        along = np.arctan2(basis.directions @ t, basis.directions @ start)
        on = np.flatnonzero((np.abs(off_plane) < half) & (along >= 0) & (along <= length))
        angle = rng.uniform(0, np.pi)
        width = float(np.exp(rng.uniform(*np.log(OCCLUDER_WIDTH))))
        trans = rng.uniform(0.0, 0.15)
        soft = rng.uniform(0.005, 0.03)
        n_x, n_y = np.cos(angle), np.sin(angle)
        for i in on:
            pos = -0.6 + 1.2 * along[i] / max(length, 1e-9) + 0.3 * off_plane[i] / half
            s = (u - 0.5) * aspect * n_x + (v - 0.5) * n_y - pos * 0.5
            band = expit((width / 2 - np.abs(s)) / soft)
            draw.transmission[int(i)] = (1.0 - (1.0 - trans) * band)[..., None]
    elif family == "led":
        spread = rng.uniform(0.002, 0.01)
        for i in range(len(basis)):
            draw.spread[i] = 1.0 + spread * rng.standard_normal(3)
        for i in rng.choice(len(basis), size=rng.integers(1, 12), replace=False):
            draw.scale[int(i)] = np.full(3, rng.uniform(0.0, 0.3))
    elif family == "noise":
        draw.sensor = draw_sensor(rng)
    elif family == "exposure":
        draw.stops = [0.0] + sorted({float(-rng.integers(1, 5))}, reverse=True)
    else:
        raise ValueError(f"unknown artifact family {family!r} (choose from "
                         f"{', '.join(FAMILIES)})")
    return draw


@dataclass
class ArtifactTruth:
    """Per-light energy of the artifacts over the subject, accumulated as frames are made.

    energy_i = mean over the subject of |Y(artifact frame_i - clean frame_i)| in the field's
    units (white light, unit intensity), and the reference level = the median over lights of
    the clean frames' mean Y over the subject. Light i is unusable when energy_i >=
    UNUSABLE_SHARE * reference, clean when < CLEAN_SHARE * reference."""

    n: int
    subject: np.ndarray                              # (H, W) bool
    energy: np.ndarray = None
    level: np.ndarray = None
    reasons: dict = field(default_factory=dict)      # light -> set of reasons

    def __post_init__(self):
        self.energy = np.zeros(self.n)
        self.level = np.zeros(self.n)

    def record(self, i: int, clean: np.ndarray, degraded: np.ndarray, reason: str | None):
        """``clean``/``degraded``: light i's radiance (H, W, 3) in white units, before and
        after an artifact (``reason`` None: the light's clean frame, its level)."""
        m = self.subject
        if not m.any():
            return
        if reason is None:
            self.level[i] = float(np.mean(clean[m] @ LUMINANCE))
            return
        e = float(np.mean(np.abs((degraded[m] - clean[m]) @ LUMINANCE)))
        self.energy[i] += e
        if e > 0:
            self.reasons.setdefault(i, set()).add(reason)

    @property
    def reference(self) -> float:
        return float(np.median(self.level))

    def unusable(self) -> dict[int, str]:
        """Light -> reason for every unusable light (the strongest family's reason first)."""
        limit = UNUSABLE_SHARE * self.reference
        return {int(i): "+".join(sorted(self.reasons.get(int(i), {"artifact"})))
                for i in np.flatnonzero(self.energy >= limit)}

    def clean(self) -> np.ndarray:
        return np.flatnonzero(self.energy < CLEAN_SHARE * self.reference)

    def to_dict(self) -> dict:
        return {"unusable": {str(k): v for k, v in self.unusable().items()},
                "threshold": {"unusable_share": UNUSABLE_SHARE, "clean_share": CLEAN_SHARE,
                              "reference_level": self.reference,
                              "definition": "energy = mean over the subject of |luminance of "
                              "(artifact frame - clean frame)| in white, unit-intensity "
                              "units; unusable if energy >= unusable_share * reference_level "
                              "(the median over lights of the clean frames' mean luminance "
                              "over the subject); clean if < clean_share * reference_level"},
                "energy": self.energy.round(9).tolist(),
                "clean": self.clean().tolist()}
