"""UsdLux lights as the light basis sees them: each becomes a light map ``Lbar (n, 3)``.

The reflectance field is non-local (section 2.1): light arrives from far away. So every light
is taken as seen from the subject's origin:

* **DomeLight / DomeLight_1**: ``inputs:texture:file`` (format ``automatic``, ``latlong``,
  ``angular``, ``mirroredBall``), radiance ``texture x color x intensity x 2^exposure``, the
  prim's rotation (and DomeLight_1's ``poleAxis``); a rotation about +Y stays exact, any other
  is resampled. No texture: a constant dome. The texture is projected as read and the light
  map scaled by ``color x intensity x 2^exposure`` (projection is linear), and the last
  :data:`TEXTURE_CACHE` textures read are kept (per file, modification time, layout and colour
  spaces), so turning or exposing a dome never re-reads its file. A texture over
  :data:`lightstage.relight.environment.STREAM_PIXELS` pixels is streamed: it is projected
  band by band as read and what is kept is its band-folded map and a small exact preview
  (:mod:`lightstage.relight.environment`), so any size costs bounded memory; a rotation other
  than about +Y resamples that preview instead of the full map.
* **DistantLight**: a cone of angular diameter ``inputs:angle`` around the light's +Z axis (it
  emits along -Z), radiance ``color x intensity x 2^exposure``; with ``inputs:normalize`` the
  intensity is the illuminance instead (radiance divided by the cone's solid angle).
* **SphereLight**: the cone the sphere subtends from the origin; with ``inputs:normalize`` the
  radiance is divided by the sphere's surface area (UsdLux's rule), without it the intensity is
  the radiance.

A cone's energy goes to the cells it covers: it is sampled with stratified directions and each
sample's share ``L dOmega_cone / samples`` lands in the nearest light's cell, so
``Lbar_i = (energy in cell i) / dOmega_i`` and ``sum_i Lbar_i dOmega_i`` is the cone's energy.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from lightstage.core import colour, sphere
from lightstage.core.basis import LightBasis
from lightstage.core.errors import LightstageError
from lightstage.core.frame import frame_from_z
from lightstage.core.log import get_logger
from lightstage.relight import environment
from lightstage.relight.environment import Environment

log = get_logger(__name__)

LAYOUTS = {"automatic": "auto", "latlong": "latlong", "angular": "angular",
           "mirroredBall": "mirrorball"}
CONE_SAMPLES = 4096
#: Dome textures kept in memory, read and converted (see the module doc).
TEXTURE_CACHE = 4
_textures: OrderedDict = OrderedDict()
_textures_lock = threading.Lock()


@dataclass
class DomeItem:
    path: str
    env: Environment                     # the texture's radiance, as read
    world_from_dome: np.ndarray          # 3x3 rotation, stage frame from the dome's frame
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))  # colour x intensity x 2^EV
    #: the texture's light map on the last basis asked for (the render and the viewer's
    #: light-map picture ask for the same one)
    _projected: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def light_map(self, basis: LightBasis) -> np.ndarray:
        if self._projected is None or not _same_basis(self._projected[0], basis):
            self._projected = (basis, self._texture_light_map(basis))
        return self._projected[1] * self.scale

    def _texture_light_map(self, basis: LightBasis) -> np.ndarray:
        R = self.world_from_dome
        yaw = np.degrees(np.arctan2(R[0, 2], R[2, 2]))
        if np.allclose(R, sphere.rotation_y(yaw), atol=1e-9):
            return environment.project(self.env.rotated(yaw), basis)
        # a general rotation: resample the map in the stage frame (supersampled); a streamed
        # texture's radiance is its bounded exact preview, so this stays small at any size
        h, w = self.env.radiance.shape[:2]
        W, H = max(w, 2 * h) * 2, max(w, 2 * h)
        dirs = sphere.latlong_directions(W, H)                 # stage-frame directions
        img = self.env.radiance_at(dirs @ R)                   # dome frame: R^T w
        small = environment.resample_latlong(img.astype(np.float32), w, h)
        return environment.project(environment.from_array(small, self.env.color_space), basis)


def _same_basis(a: LightBasis, b: LightBasis) -> bool:
    return a is b or (len(a) == len(b) and np.array_equal(a.directions, b.directions)
                      and np.array_equal(a.solid_angles, b.solid_angles))


@dataclass
class ConeItem:
    path: str
    direction: np.ndarray                # unit, subject toward the light (stage frame)
    half_angle: float                    # radians
    radiance: np.ndarray                 # RGB

    @property
    def solid_angle(self) -> float:
        return 2 * np.pi * (1 - np.cos(self.half_angle))

    def light_map(self, basis: LightBasis) -> np.ndarray:
        dirs = cone_directions(self.direction, max(self.half_angle, 1e-6), CONE_SAMPLES)
        idx = basis.nearest(dirs)
        energy = np.zeros((len(basis), 3))
        np.add.at(energy, idx, np.broadcast_to(self.radiance * self.solid_angle / len(dirs),
                                               (len(dirs), 3)))
        return energy / basis.solid_angles[:, None]


@dataclass
class LightRig:
    """Every light of a stage, with what changed since the last read."""

    domes: list[DomeItem] = field(default_factory=list)
    cones: list[ConeItem] = field(default_factory=list)

    def light_map(self, basis: LightBasis) -> np.ndarray:
        total = np.zeros((len(basis), 3))
        for item in [*self.domes, *self.cones]:
            total += item.light_map(basis)
        return total


def cone_directions(axis: np.ndarray, half_angle: float, n: int) -> np.ndarray:
    """``n`` directions stratified uniformly in solid angle over a cone."""
    g = int(np.ceil(np.sqrt(n)))
    u, v = np.meshgrid((np.arange(g) + 0.5) / g, (np.arange(g) + 0.5) / g)
    cos_t = 1 - u.ravel() * (1 - np.cos(half_angle))
    sin_t = np.sqrt(np.clip(1 - cos_t ** 2, 0, 1))
    psi = 2 * np.pi * v.ravel()
    t1, t2, _ = frame_from_z(axis)
    return (sin_t * np.cos(psi))[:, None] * t1 + (sin_t * np.sin(psi))[:, None] * t2 \
        + cos_t[:, None] * np.asarray(axis)


def load_texture(path: str, layout: str, colorspace: str | None, working_space: str,
                 config=None) -> Environment:
    """:func:`lightstage.relight.environment.load` of a dome's texture, cached per file (its real path,
    modification time and size), layout and colour spaces: the last :data:`TEXTURE_CACHE`."""
    st = os.stat(path) if os.path.isfile(path) else None
    key = None if st is None else (os.path.realpath(path), st.st_mtime_ns, st.st_size, layout,
                                   colorspace, working_space,
                                   colour.as_config(config).getCacheID())
    with _textures_lock:
        env = _textures.get(key) if key else None
        if env is not None:
            _textures.move_to_end(key)
            return env
    env = environment.load(path, layout=layout, colorspace=colorspace,
                           working_space=working_space, config=config)
    if key:
        with _textures_lock:
            _textures[key] = env
            while len(_textures) > TEXTURE_CACHE:
                _textures.popitem(last=False)
    return env


def _emission(light, time) -> np.ndarray:
    """``color * intensity * 2^exposure``; a value that is not a finite number (or a negative
    one) is an error naming the light and the attribute."""
    intensity = light.GetIntensityAttr().Get(time)
    exposure = light.GetExposureAttr().Get(time)
    color = np.asarray(light.GetColorAttr().Get(time), dtype=np.float64)
    for name, value in (("intensity", intensity), ("exposure", exposure), ("color", color)):
        _check_light_value(light, name, value, lo=None if name == "exposure" else 0.0)
    if light.GetEnableColorTemperatureAttr().Get(time):
        log.warning("%s: colour temperature is not supported; using inputs:color only",
                    light.GetPrim().GetPath())
    return color * float(intensity) * 2.0 ** float(exposure)


def _check_light_value(light, name: str, value, lo=None) -> None:
    value = np.asarray(value, dtype=np.float64)
    if not np.isfinite(value).all() or (lo is not None and (value < lo).any()):
        prim = light.GetPrim()
        raise LightstageError(prim.GetStage().GetRootLayer().identifier,
                              f"light {prim.GetPath()}: inputs:{name} is {value.tolist()}; it "
                              "must be finite" + ("" if lo is None else f" and at least {lo}"))


def read_lights(stage, time, stage_from_usd: np.ndarray, working_space: str,
                config=None) -> LightRig:
    """The stage's dome, distant and sphere lights in the stage frame (metres, +Y up)."""
    from pxr import UsdGeom, UsdLux
    rig = LightRig()
    cache = UsdGeom.XformCache(time)
    for prim in stage.Traverse():
        is_dome = prim.IsA(UsdLux.DomeLight) or (hasattr(UsdLux, "DomeLight_1")
                                                 and prim.IsA(UsdLux.DomeLight_1))
        if not (is_dome or prim.IsA(UsdLux.DistantLight) or prim.IsA(UsdLux.SphereLight)):
            continue
        if UsdGeom.Imageable(prim).ComputeVisibility(time) == UsdGeom.Tokens.invisible:
            continue
        world = stage_from_usd @ np.array(cache.GetLocalToWorldTransform(prim), np.float64).T
        R = world[:3, :3] / np.linalg.norm(world[:3, :3], axis=0, keepdims=True)
        if is_dome:
            light = UsdLux.DomeLight(prim) if prim.IsA(UsdLux.DomeLight) else UsdLux.DomeLight_1(prim)
            scale = _emission(light, time)
            asset = light.GetTextureFileAttr().Get(time)
            fmt = str(light.GetTextureFormatAttr().Get(time) or "automatic")
            if asset and (asset.resolvedPath or asset.path):
                path = asset.resolvedPath or asset.path
                cs = light.GetTextureFileAttr().GetColorSpace() or None
                env = load_texture(path, LAYOUTS.get(fmt, "auto"), cs, working_space, config)
            else:
                env = environment.constant(1.0, color_space=working_space)
            pole = np.eye(3)
            if prim.IsA(getattr(UsdLux, "DomeLight_1", type(None))):
                axis = str(prim.GetAttribute("poleAxis").Get(time) or "scene")
                usd_up = UsdGeom.GetStageUpAxis(stage)
                if axis == "Z" or (axis == "scene" and usd_up == UsdGeom.Tokens.z):
                    pole = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # +Y -> +Z
            rig.domes.append(DomeItem(str(prim.GetPath()), env, R @ pole, scale))
            continue
        if prim.IsA(UsdLux.DistantLight):
            light = UsdLux.DistantLight(prim)
            radiance = _emission(light, time)
            _check_light_value(light, "angle", light.GetAngleAttr().Get(time), lo=0.0)
            half = np.radians(float(light.GetAngleAttr().Get(time))) / 2
            direction = sphere.normalize(R[:, 2])           # emits along -Z: light sits at +Z
            item = ConeItem(str(prim.GetPath()), direction, half, radiance)
            if light.GetNormalizeAttr().Get(time):
                item.radiance = radiance / max(item.solid_angle, 1e-12)
            rig.cones.append(item)
        else:
            light = UsdLux.SphereLight(prim)
            radiance = _emission(light, time)
            centre = world[:3, 3]
            # the radius in metres: the prim's scale and the stage's unit are both in `world`
            _check_light_value(light, "radius", light.GetRadiusAttr().Get(time), lo=0.0)
            r = float(light.GetRadiusAttr().Get(time)) * np.cbrt(abs(np.linalg.det(world[:3, :3])))
            d = np.linalg.norm(centre)
            if d <= r:
                log.warning("%s: sphere light around the subject; ignored", prim.GetPath())
                continue
            half = np.arcsin(r / d)
            if light.GetNormalizeAttr().Get(time):
                radiance = radiance / (4 * np.pi * r * r)
            rig.cones.append(ConeItem(str(prim.GetPath()), centre / d, half, radiance))
    return rig
