"""The relight tool's state: ONE in-memory USD stage, its scene reader and its renderer.

The stage is what ``lightstage render`` would read (and what "save lighting" writes out):

    /<asset>            a reference to the published asset (its root layer, absolute path)
    /cam                a UsdGeomCamera (``usdcamera.define_camera``: a capture camera's model,
                        or the free orbit's look-at camera), exact in OpenCV terms
    /env                a UsdLuxDomeLight: ``inputs:texture:file`` (latlong), ``intensity``,
                        ``exposure``, ``color`` (1, 1, 1), ``xformOp:rotateY``
    /Render/settings    UsdRenderSettings: resolution and ``camera -> /cam``

Each interaction edits those attributes (only the ones that changed) and renders the camera
through the same :class:`~lightstage.render.scene.SceneReader` and
:class:`~lightstage.render.renderer.Renderer` as ``lightstage render``, so every pixel shown
is that command's: the change tracking re-reads only the lights or the camera, the renderer
keeps the asset, the view's texel look-ups and the lighting caches, and the dome's texture is
read once (``usdlights.load_texture``). Colour goes through
:func:`lightstage.core.colour.display_8bit` with the config ``$OCIO`` or ``ocio://default``: the
8-bit codes ``lightstage render --display`` writes, to the code.

The A/B wipe's B is the captured frame of one light as published: the asset relit at the
current camera under an impulse light map, ``Lbar = 1 / dOmega_i`` at light ``i`` and 0
elsewhere (so eq. 4 returns that light's reflectance function, the frame).

Everything here is serialised by :attr:`ViewSession.lock` (USD stages and the renderer are
not thread-safe); :meth:`ViewSession.render` skips a request when a newer one from the same
client is already waiting (only the latest drag position matters).
"""

from __future__ import annotations

import dataclasses
import filecmp
import math
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from lightstage.core import colour, imageio, writer
from lightstage.relight import environment
from lightstage.asset import plugin_path
from lightstage.core.camera import Camera
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger

log = get_logger("lightstage.view")

CAMERA_PRIM = "/cam"
DOME_PRIM = "/env"
SETTINGS_PRIM = "/Render/settings"
#: What the renderer's ``output=`` can show besides the relit image.
OUTPUTS = ("beauty", "normal", "albedo", "specular_energy")
COMPONENTS = {"both": ("diffuse", "specular"), "diffuse": ("diffuse",),
              "specular": ("specular",)}
#: The orbit keeps away from the poles, where "up" is undefined.
MAX_ELEVATION = 85.0
ENV_SUFFIXES = (".hdr", ".exr", ".pfm", ".tif", ".tiff")
#: Default caps on uploaded environments: one file (a 16k x 8k float EXR fits), and all of a
#: session's together.
MAX_UPLOAD = 2 << 30
MAX_UPLOADS_TOTAL = 8 << 30
#: Longest path text accepted from the page (Linux's PATH_MAX) and file name (NAME_MAX).
MAX_PATH = 4096
MAX_NAME = 255


class UploadRefused(LightstageError):
    """An upload over the per-upload or per-session cap (the server answers 413)."""


def check_path_text(value, what: str) -> str:
    """A path as the page sends it: a string, no NUL, not longer than Linux allows (the
    whole, and each name in it). Raises :class:`LightstageError` saying which."""
    if not isinstance(value, str):
        raise LightstageError(None, f"{what} must be a string, not {type(value).__name__}")
    value = value.strip()
    if not value:
        raise LightstageError(None, f"{what} is empty")
    if "\0" in value:
        raise LightstageError(None, f"{what} contains a NUL character")
    if len(value.encode("utf-8", "surrogateescape")) > MAX_PATH:
        raise LightstageError(None, f"{what} is longer than {MAX_PATH} bytes")
    for name in value.split("/"):
        if len(name.encode("utf-8", "surrogateescape")) > MAX_NAME:
            raise LightstageError(None, f"{what}: a file or folder name is longer than "
                                        f"{MAX_NAME} bytes ({name[:40]}...)")
    return value


def _number(d: dict, key: str, default: float | None = None, what: str = "") -> float:
    """``d[key]`` as a finite float (JSON numbers only: not strings, booleans, lists)."""
    v = d.get(key, default)
    name = f"{what}{key}"
    if v is None:
        raise LightstageError(None, f"{name} is missing")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise LightstageError(None, f"{name} must be a number, not {type(v).__name__}")
    try:
        v = float(v)
    except OverflowError:
        v = math.inf
    if not math.isfinite(v):
        raise LightstageError(None, f"{name} must be a finite number")
    return v


def _text(d: dict, key: str, default: str | None = "", limit: int = 256) -> str | None:
    v = d.get(key, default)
    if v is None:
        return default
    if not isinstance(v, str) or len(v) > limit or "\0" in v:
        raise LightstageError(None, f"{key} must be a string of at most {limit} characters")
    return v


def shipped_environments() -> list[Path]:
    """The environments shipped with the package (``lightstage/data/envmaps/*.hdr``)."""
    root = Path(str(resources.files("lightstage") / "data" / "envmaps"))
    return sorted(p for p in root.iterdir() if p.suffix.lower() in ENV_SUFFIXES)


def to_8bit(display: np.ndarray) -> np.ndarray:
    """Display values in [0, 1] as OpenImageIO writes them to an 8-bit PNG (``rint(255 x)``)."""
    return np.rint(np.clip(display, 0.0, 1.0).astype(np.float32) * np.float32(255)
                   ).astype(np.uint8)


# --- cameras -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Orbit:
    """A free camera on a sphere around ``target``: ``azimuth`` about +Y from +Z toward +X,
    ``elevation`` above the horizontal plane (degrees), ``distance`` in metres, looking at the
    target with +Y up; ``focal`` in pixels of the render's height."""

    azimuth: float
    elevation: float
    distance: float
    target: tuple[float, float, float]
    focal: float

    def eye(self) -> np.ndarray:
        a, e = math.radians(self.azimuth), math.radians(self.elevation)
        return np.asarray(self.target) + self.distance * np.array(
            [math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e)])

    def camera(self, width: int, height: int) -> Camera:
        return Camera.look_at("orbit", self.eye(), self.target, width, height, self.focal)


def orbit_from_camera(camera: Camera, width: int, height: int) -> Orbit:
    """The orbit that starts at ``camera``: its target is the point of the optical axis closest
    to the stage origin (the subject's head), its focal length the one the camera has when
    rendered ``width x height`` (UsdRender's expandAperture: the side of the aperture that is
    too short for the image's aspect grows, the other keeps its focal length)."""
    c, f = camera.centre, camera.forward
    s = max(float(-c @ f), 1e-3)
    target = c + s * f
    d = (c - target) / s
    if camera.width / camera.height < width / height:
        focal = camera.K[1, 1] * height / camera.height
    else:
        focal = camera.K[0, 0] * width / camera.width
    return Orbit(math.degrees(math.atan2(d[0], d[2])),
                 math.degrees(math.asin(float(np.clip(d[1], -1, 1)))), s,
                 tuple(float(x) for x in target), float(focal))


# --- what the page asks for ------------------------------------------------------------------------

@dataclass(frozen=True)
class ViewState:
    """One look: lighting, camera, colour, what to show.

    env:         the dome's texture (a path on disk)
    rotation:    degrees about +Y (right-hand rule: positive turns +Z toward +X)
    exposure:    stops (UsdLux ``inputs:exposure``); intensity: ``inputs:intensity``
    camera:      a capture camera's name, or ``"orbit"`` with ``orbit``
    display, view, looks: the OCIO display transform (None: the defaults ``lightstage render``
                 uses)
    components:  ``both``, ``diffuse`` or ``specular``
    output:      ``beauty`` or a fitted map (:data:`OUTPUTS`)
    """

    env: str
    rotation: float = 0.0
    exposure: float = 0.0
    intensity: float = 1.0
    camera: str = ""
    orbit: Orbit | None = None
    display: str | None = None
    view: str | None = None
    looks: str = ""
    components: str = "both"
    output: str = "beauty"

    @classmethod
    def from_json(cls, d) -> "ViewState":
        """From the page's JSON (an object; numbers finite JSON numbers, texts strings); bad
        values raise :class:`LightstageError` naming them."""
        if not isinstance(d, dict):
            raise LightstageError(None, f"bad view state: state must be a JSON object, not "
                                        f"{type(d).__name__}")
        try:
            orbit = d.get("orbit")
            if orbit:
                if not isinstance(orbit, dict):
                    raise LightstageError(None, "orbit must be a JSON object")
                target = orbit.get("target")
                if not isinstance(target, list) or len(target) != 3:
                    raise LightstageError(None, "orbit.target must be a list of 3 numbers")
                target = tuple(_number({"target": x}, "target", what="orbit.") for x in target)
                distance = _number(orbit, "distance", what="orbit.")
                focal = _number(orbit, "focal", what="orbit.")
                if focal <= 0:
                    raise LightstageError(None, "orbit.focal must be > 0")
                orbit = Orbit(_number(orbit, "azimuth", what="orbit."),
                              float(np.clip(_number(orbit, "elevation", what="orbit."),
                                            -MAX_ELEVATION, MAX_ELEVATION)),
                              max(distance, 0.05), target, focal)
            else:
                orbit = None
            if "env" not in d:
                raise LightstageError(None, "env is missing")
            env = check_path_text(d["env"], "env")
            state = cls(env=env, rotation=_number(d, "rotation", 0.0),
                        exposure=_number(d, "exposure", 0.0),
                        intensity=_number(d, "intensity", 1.0),
                        camera=_text(d, "camera", ""), orbit=orbit,
                        display=_text(d, "display", None) or None,
                        view=_text(d, "view", None) or None,
                        looks=_text(d, "looks", "") or "",
                        components=_text(d, "components", "both"),
                        output=_text(d, "output", "beauty"))
        except LightstageError as e:
            raise LightstageError(None, f"bad view state: {e.problem}") from None
        if abs(state.exposure) > 100:
            raise LightstageError(None, "bad view state: exposure must be within +-100 stops")
        if state.intensity < 0:
            raise LightstageError(None, "intensity must be >= 0")
        if state.components not in COMPONENTS:
            raise LightstageError(None, f"components {state.components!r}: use one of "
                                        f"{', '.join(COMPONENTS)}")
        if state.output not in OUTPUTS:
            raise LightstageError(None, f"output {state.output!r}: use one of "
                                        f"{', '.join(OUTPUTS)}")
        if state.camera == "orbit" and state.orbit is None:
            raise LightstageError(None, "an orbit camera needs its orbit")
        return state


@dataclass
class Frame:
    """A rendered look: ``rgb`` scene-linear ``(H, W, 3)`` and ``alpha``, the display image
    ``shown`` (float in [0, 1]) and ``rgba`` (8-bit, what the page draws), the filtered light
    map through the same display (``lightmap_rgba``), and where the time went (ms)."""

    rgb: np.ndarray
    alpha: np.ndarray
    rgba: np.ndarray
    lightmap_rgba: np.ndarray
    timings: dict = field(default_factory=dict)

    @property
    def shown(self) -> np.ndarray:
        """The display image as floats in [0, 1] ``(H, W, 3)``: the 8-bit codes over 255."""
        return self.rgba[..., :3] / np.float32(255)


def _packed(rgb: np.ndarray) -> np.ndarray:
    """8-bit ``rgb (m, 3)`` as little-endian RGBA words ``(m,)`` uint32, alpha 255."""
    rgb = rgb.astype(np.uint32)
    return rgb[:, 0] | (rgb[:, 1] << 8) | (rgb[:, 2] << 16) | np.uint32(0xFF000000)


def impulse_lights(basis, index: int, world_from_asset: np.ndarray):
    """A light rig that lights only light ``index`` of the asset's basis with mean radiance
    ``1 / dOmega_i`` (so eq. 4 gives that light's frame: the captured frame as published):
    a cone of unit energy far inside that light's cell, toward the light as the asset is
    placed in the stage (the renderer turns it back into the asset's frame)."""
    from lightstage.render.usdlights import ConeItem, LightRig
    R = world_from_asset[:3, :3] / np.cbrt(abs(np.linalg.det(world_from_asset[:3, :3])))
    half = 1e-4                                                 # radians
    solid = 2 * np.pi * (1 - np.cos(half))
    return LightRig([], [ConeItem(f"impulse:{index}", R @ basis.directions[index], half,
                                  np.full(3, 1.0 / solid))])


# --- the session ----------------------------------------------------------------------------------

def _is_our_layer(path: Path) -> bool:
    """Whether a USD layer carries this tool's stamp (``customLayerData``, as
    :func:`lightstage.core.writer.json_stamp` writes it)."""
    from pxr import Sdf
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
    except Exception:              # pxr's Tf.ErrorException: not a layer at all, so not ours
        return False
    stamp = (layer.customLayerData if layer else {}).get("lightstage_output") or {}
    return stamp.get("tool") == writer.TOOL


class ViewSession:
    """The viewer's one stage, scene reader and renderer (see the module doc).

    asset:       the published asset (its root layer ``NAME/NAME.usd`` or folder)
    resolution:  ``(width, height)`` of the rendered view
    ocio:        an OCIO config (default ``$OCIO``, else ``ocio://default``)
    env:         the initial environment (default: the first shipped map)
    export_dir:  exports are written only under this folder (default: the working directory)
    max_upload, max_uploads_total: caps in bytes on one uploaded environment and on all of
                 the session's (kept in a temporary folder removed by :meth:`close`)
    cache:       the render cache's folder (:mod:`lightstage.render.cache`; None: none)
    """

    def __init__(self, asset, resolution: tuple[int, int] = (720, 480), ocio=None, env=None,
                 export_dir=None, max_upload: int = MAX_UPLOAD,
                 max_uploads_total: int = MAX_UPLOADS_TOTAL, cache=None):
        plugin_path.register()
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender
        from lightstage.asset.read import open_asset_view
        from lightstage.render.renderer import Renderer
        from lightstage.render.scene import SceneReader
        self.view = open_asset_view(asset)
        self.asset_path = Path(self.view.root).resolve()
        self.basis = self.view.basis
        self.color_space = self.view.color_space
        self.cameras = {c.name: c for c in self.view.cameras}
        if not self.cameras:
            raise LightstageError(self.asset_path, "the asset names no source camera")
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self.ocio = ocio
        self.config = colour.config(ocio) if ocio else colour.config()
        self.export_dir = Path(os.path.realpath(export_dir if export_dir is not None
                                                else os.getcwd()))
        if not self.export_dir.is_dir():
            raise LightstageError(self.export_dir, "export directory not found")
        self.max_upload, self.max_uploads_total = int(max_upload), int(max_uploads_total)
        self.uploaded = 0                          # bytes kept, all uploads together
        self._upload_lock = threading.Lock()
        self.upload_dir = Path(tempfile.mkdtemp(prefix="lightstage-view-"))
        self.lock = threading.Lock()
        self._latest: dict[str, int] = {}
        self._latest_lock = threading.Lock()

        stage = Usd.Stage.CreateInMemory("lightstage_view.usda")
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        default = self.view.stage.GetDefaultPrim()
        name = default.GetName() if default else self.view.name
        root = stage.DefinePrim(f"/{name}")
        root.GetReferences().AddReference(str(self.asset_path))
        stage.SetDefaultPrim(root)
        first = next(iter(self.cameras.values()))
        from lightstage.render.usdcamera import define_camera
        define_camera(stage, CAMERA_PRIM, first)
        dome = UsdLux.DomeLight.Define(stage, DOME_PRIM)
        dome.CreateTextureFormatAttr("latlong")
        dome.CreateIntensityAttr(1.0)
        dome.CreateExposureAttr(0.0)
        dome.CreateColorAttr(Gf.Vec3f(1.0, 1.0, 1.0))
        self._rotate = UsdGeom.Xformable(dome).AddRotateYOp(UsdGeom.XformOp.PrecisionDouble)
        self._rotate.Set(0.0)
        settings = UsdRender.Settings.Define(stage, SETTINGS_PRIM)
        settings.CreateResolutionAttr(Gf.Vec2i(*self.resolution))
        settings.CreateCameraRel().SetTargets([Sdf.Path(CAMERA_PRIM)])
        self.stage, self.dome = stage, dome
        self._authored: dict = {"camera": ("capture", first.name)}
        env = Path(env) if env else shipped_environments()[0]
        self._set_env(str(env))
        self.reader = SceneReader(stage, working_space=self.color_space, config=self.config)
        self.renderer = Renderer(cache)
        log.info("viewing %s (%d lights, cameras %s) at %dx%d", self.asset_path,
                 len(self.basis), ", ".join(self.cameras), *self.resolution)

    # -- what the page offers -----------------------------------------------------------------
    def info(self) -> dict:
        """Menus and defaults for the page."""
        cfg = self.config
        display = colour.default_display(cfg)
        views = {d: colour.views(cfg, d) for d in colour.displays(cfg)}
        grid = self.basis.grid
        W, H = self.resolution
        return {
            "asset": str(self.asset_path), "resolution": [W, H],
            "color_space": self.color_space, "lights": len(self.basis),
            "grid": list(grid) if grid is not None else None,
            "light_directions": np.round(self.basis.directions, 5).tolist(),
            "cameras": [{"name": n, "orbit": dataclasses.asdict(orbit_from_camera(c, W, H))}
                        for n, c in self.cameras.items()],
            "environments": [str(p) for p in shipped_environments()],
            "env": self._authored["env"],
            "ocio": {"config": cfg.getName() or os.environ.get("OCIO", colour.BUILTIN_CONFIG),
                     "display": display, "displays": list(views), "views": views,
                     "default_views": {d: cfg.getDefaultView(d) for d in views},
                     "looks": colour.looks(cfg)},
            "outputs": list(OUTPUTS), "components": list(COMPONENTS),
            "export_base": str(self.export_dir / f"{self.asset_path.stem}_view"),
            "export_dir": str(self.export_dir),
        }

    # -- authoring the stage ------------------------------------------------------------------
    def check_env(self, path) -> str:
        """``path`` as an absolute environment file that loads: an image OpenImageIO opens,
        named ``.hdr``, ``.exr``, ``.pfm``, ``.tif``. Raises naming it if not; the message
        never quotes the file's contents (OpenImageIO's errors may: they are not passed on)."""
        from lightstage.render.usdlights import load_texture
        text = check_path_text(path, "environment path")
        p = Path(text).expanduser()
        if p.suffix.lower() not in ENV_SUFFIXES:
            raise LightstageError(p, f"not an environment map (use {', '.join(ENV_SUFFIXES)})")
        try:
            found = p.is_file()
        except OSError as e:
            raise LightstageError(p, f"cannot be read: {e.strerror}") from None
        if not found:
            raise LightstageError(p, "environment map not found")
        p = p.resolve()
        if not os.access(p, os.R_OK):
            raise LightstageError(p, "environment map cannot be read (permission denied)")
        try:
            info = imageio.image_info(p)
        except LightstageError:
            raise LightstageError(p, "not an image OpenImageIO can read") from None
        if info.width < 2 or info.height < 1:
            raise LightstageError(p, "environment map is too small")
        layout = "latlong" if info.width == 2 * info.height else "auto"
        try:
            env = load_texture(str(p), layout, None, self.color_space, self.config)
            # validates; a streamed (large) map is read once here, projected as it is read,
            # keeping only its band-folded light map and a display-size preview
            environment.project(env, self.basis)
        except LightstageError as e:
            problem = e.problem if "0x" not in e.problem else "cannot be read as an image"
            raise LightstageError(p, problem.splitlines()[0][:300]) from None
        return str(p)

    def check_colour(self, state: ViewState) -> None:
        """The state's OCIO display, view and looks are the config's."""
        if state.display is not None:
            displays = colour.displays(self.config)
            if state.display not in displays:
                raise LightstageError(None, f"no display {state.display[:60]!r} in the OCIO "
                                            f"config")
        display = state.display or colour.default_display(self.config)
        if state.view is not None and state.view not in colour.views(self.config, display):
            raise LightstageError(None, f"no view {state.view[:60]!r} for display "
                                        f"{display!r} in the OCIO config")
        known = set(colour.looks(self.config))
        for look in filter(None, (x.strip().lstrip("+-") for x in state.looks.split(","))):
            if look not in known:
                raise LightstageError(None, f"no look {look[:60]!r} in the OCIO config")

    def _set_env(self, path: str) -> None:
        from pxr import Sdf
        if self._authored.get("env") == path:
            return
        path = self.check_env(path)
        info = imageio.image_info(path)
        fmt = "latlong" if info.width == 2 * info.height else "automatic"
        self.dome.GetTextureFileAttr().Set(Sdf.AssetPath(path))
        self.dome.GetTextureFormatAttr().Set(fmt)
        self._authored["env"] = path

    def _set(self, key, value, setter) -> None:
        if self._authored.get(key) != value:
            setter(value)
            self._authored[key] = value

    def camera_for(self, state: ViewState) -> Camera:
        """The lightstage camera that ``state`` asks for (authored as /cam)."""
        if state.camera == "orbit":
            return state.orbit.camera(*self.resolution)
        if state.camera and state.camera not in self.cameras:
            raise LightstageError(self.asset_path, f"no camera {state.camera!r} (the asset has "
                                                   f"{', '.join(self.cameras)})")
        return self.cameras[state.camera or next(iter(self.cameras))]

    def author(self, state: ViewState) -> None:
        """Write ``state``'s lighting and camera into the stage (what changed only)."""
        from lightstage.render.usdcamera import define_camera
        self._set_env(state.env)
        self._set("rotation", state.rotation, lambda v: self._rotate.Set(float(v)))
        self._set("exposure", state.exposure, lambda v: self.dome.GetExposureAttr().Set(float(v)))
        self._set("intensity", state.intensity,
                  lambda v: self.dome.GetIntensityAttr().Set(float(v)))
        key = ("orbit", state.orbit) if state.camera == "orbit" else (
            "capture", state.camera or next(iter(self.cameras)))
        self._set("camera", key, lambda _: define_camera(self.stage, CAMERA_PRIM,
                                                         self.camera_for(state)))

    # -- rendering ----------------------------------------------------------------------------
    def newer_waiting(self, client: str, seq: int) -> bool:
        """Note request ``seq`` of ``client``; True when a newer one has been seen."""
        with self._latest_lock:
            if client not in self._latest and len(self._latest) > 1000:
                self._latest.clear()              # many clients (pages reloaded): forget them
            latest = max(self._latest.get(client, -1), seq)
            self._latest[client] = latest
            return latest > seq

    def render(self, state: ViewState, impulse: int | None = None, client: str | None = None,
               seq: int | None = None) -> Frame | None:
        """Render ``state`` (or, with ``impulse``, light ``impulse``'s captured frame at its
        camera). None when a newer request of ``client`` arrived while this one waited."""
        t0 = time.perf_counter()
        self.check_colour(state)
        if impulse is not None and not 0 <= impulse < len(self.basis):
            raise LightstageError(None, f"light {impulse} out of range 0..{len(self.basis) - 1}")
        if client is not None and seq is not None:
            self.newer_waiting(client, seq)
        with self.lock:
            if client is not None and seq is not None and self.newer_waiting(client, seq):
                return None
            t1 = time.perf_counter()
            self.author(state)
            items = self.reader.items()
            if impulse is not None:
                if not 0 <= impulse < len(self.basis):
                    raise LightstageError(None, f"light {impulse} out of range 0.."
                                                f"{len(self.basis) - 1}")
                placed = items.faces[0].world_from_asset if items.faces else np.eye(4)
                items = dataclasses.replace(items, lights=impulse_lights(self.basis, impulse,
                                                                         placed))
            camera = self.reader.camera(CAMERA_PRIM, None, self.resolution)
            t2 = time.perf_counter()
            result = self.renderer.render(items, camera, COMPONENTS[state.components],
                                          state.output)
            t3 = time.perf_counter()
            rgba = self._display(result.rgb, result.alpha, state)
            lightmap = self._lightmap(items.lights, state)
            t4 = time.perf_counter()
        ms = lambda a, b: round(1e3 * (b - a), 2)  # noqa: E731
        return Frame(result.rgb, result.alpha, rgba, lightmap,
                     {"wait": ms(t0, t1), "stage": ms(t1, t2), "render": ms(t2, t3),
                      "display": ms(t3, t4), "total": ms(t1, t4)})

    def _display(self, rgb: np.ndarray, alpha: np.ndarray, state: ViewState) -> np.ndarray:
        """The display image's 8-bit RGBA ``(H, W, 4)``: OCIO's display transform of the
        chosen display, view and looks as 8-bit codes (``colour.display_8bit``, the very
        codes ``lightstage render --display`` writes); normals as data (``0.5 + 0.5 n``,
        black where no surface). The transform works per pixel, so it runs on the surface's
        pixels, and once for the empty background; the pixels are written as packed 32-bit
        words (one store a pixel)."""
        H, W = alpha.shape
        hit = np.flatnonzero(alpha.ravel() > 0)
        flat = rgb.reshape(-1, 3)
        if state.output == "normal":
            background = np.zeros(3, np.uint8)
            values = to_8bit(0.5 + 0.5 * flat[hit])
        else:
            transform = lambda px: colour.display_8bit(  # noqa: E731
                px, self.color_space, state.display, state.view, state.looks or None,
                self.config)
            background = transform(np.zeros((1, 3), np.float32))[0]
            values = transform(flat[hit])
        rgba = np.empty((H * W, 4), np.uint8)
        words = rgba.view("<u4").reshape(-1)           # byte 0 red ... byte 3 alpha
        words[:] = _packed(background[None])[0]
        words[hit] = _packed(values)
        return rgba.reshape(H, W, 4)

    def _lightmap(self, lights, state: ViewState) -> np.ndarray:
        """The filtered light map of ``lights`` on the asset's basis (rows phi from the top,
        columns theta) through the display transform, 8-bit RGBA."""
        lm = lights.light_map(self.basis)
        img = environment.light_map_image(self.basis, lm, 256)
        shown = colour.display_8bit(img, self.color_space, state.display, state.view,
                                    state.looks or None, self.config)
        out = np.empty(img.shape[:2] + (4,), np.uint8)
        out[..., :3] = shown
        out[..., 3] = 255
        return out

    # -- uploads and exports ------------------------------------------------------------------
    def upload(self, name: str, source, size: int) -> str:
        """Keep an uploaded environment file for this session; returns its path (checked).

        ``source.read(k)`` gives the ``size`` bytes of the file, streamed to disk a MiB at a
        time (never held whole in memory). Over :attr:`max_upload`, or over what is left of
        :attr:`max_uploads_total`, it is refused before anything is read
        (:class:`UploadRefused`); a file that is not an environment map is removed."""
        name = check_path_text(name, "upload name")
        base = name.replace("\\", "/").rsplit("/", 1)[-1]
        if base in ("", ".", ".."):
            raise LightstageError(None, "upload name is not a file name")
        if Path(base).suffix.lower() not in ENV_SUFFIXES:
            raise LightstageError(base, f"not an environment map (use "
                                        f"{', '.join(ENV_SUFFIXES)})")
        if size > self.max_upload:
            raise UploadRefused(base, f"upload of {size} bytes is larger than the "
                                      f"{self.max_upload}-byte limit (lightstage view --max-upload)")
        with self._upload_lock:
            if self.uploaded + size > self.max_uploads_total:
                raise UploadRefused(base, f"upload of {size} bytes would exceed the session's "
                                          f"{self.max_uploads_total}-byte total for uploads "
                                          f"({self.uploaded} used; lightstage view "
                                          f"--max-uploads-total)")
            self.uploaded += size
        folder = Path(tempfile.mkdtemp(dir=self.upload_dir))
        path = folder / base
        try:
            with open(path, "wb") as f:
                left = size
                while left:
                    chunk = source.read(min(left, 1 << 20))
                    if not chunk:
                        raise LightstageError(base, f"upload ended after {size - left} of "
                                                    f"{size} bytes")
                    f.write(chunk)
                    left -= len(chunk)
            try:
                return self.check_env(str(path))
            except LightstageError as e:
                raise LightstageError(base, e.problem) from None
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            with self._upload_lock:
                self.uploaded -= size
            raise

    def export_target(self, raw, kind: str) -> Path:
        """Where an export the page asked for goes: ``raw`` (relative to :attr:`export_dir`,
        or absolute), with the kind's suffix added if missing, resolved (symbolic links
        followed); it must lie under :attr:`export_dir` and its folder exist."""
        if raw is None:
            raise LightstageError(None, "export needs a path")
        raw = check_path_text(raw, "export path")
        suffix = {"exr": ".exr", "png": ".png", "layer": ".usda"}[kind]
        path = Path(raw).expanduser()
        if not path.is_absolute():
            path = self.export_dir / path
        if path.suffix.lower() not in ((".usda", ".usd", ".usdc") if kind == "layer"
                                       else (suffix,)):
            path = path.with_name(path.name + suffix)
        check_path_text(str(path), "export path")
        real = Path(os.path.realpath(path))
        if self.export_dir not in real.parents:
            raise LightstageError(path, f"is outside the export directory {self.export_dir} "
                                        f"(choose it with lightstage view --export-dir)")
        if not real.parent.is_dir():
            raise LightstageError(path, f"folder {real.parent} does not exist")
        return real

    def export_view(self, state: ViewState, exr: Path | None = None,
                    png: Path | None = None) -> list[Path]:
        """Write the view: ``exr`` scene-linear RGBA (the asset's colour space in the header),
        ``png`` the display image as shown. Neither may be the asset or a file this tool did
        not write (checked before rendering)."""
        from lightstage.relight.lighting import exr_attributes
        inputs = [self.asset_path]
        for path in (exr, png):
            if path is not None:
                writer.check_file_output(path, inputs=inputs)
        frame = self.render(state)
        written = []
        if exr is not None:
            rgba = np.concatenate([frame.rgb, frame.alpha[..., None]], axis=-1)
            imageio.write_image(exr, rgba, attributes=exr_attributes(self.color_space),
                                channel_names=["R", "G", "B", "A"], inputs=inputs)
            written.append(Path(exr))
        if png is not None:
            imageio.write_png(png, frame.shown, inputs=inputs)
            written.append(Path(png))
        for p in written:
            log.info("wrote %s", p)
        return written

    def export_layer(self, state: ViewState, path: Path) -> Path:
        """Write the current lighting as a USD layer (``.usda``): the DomeLight (texture,
        rotation, exposure, intensity), the camera, the render settings and the reference to
        the asset, so that ``lightstage render LAYER.usda --camera /cam --res WxH`` renders
        this view. An uploaded environment is copied beside the layer (relative path); other
        files are referenced by absolute path. The layer carries the writer's stamp in its
        ``customLayerData``; it may replace only a layer this tool wrote, the copy only an
        identical file."""
        from pxr import Sdf
        path = Path(path)
        self.check_colour(state)
        if path.suffix.lower() not in (".usda", ".usd", ".usdc"):
            raise LightstageError(path, "a lighting layer is .usda (or .usd, .usdc)")
        inputs = [self.asset_path]
        writer.check_file_output(path, inputs=inputs, ours=_is_our_layer)
        with self.lock:
            self.author(state)
            layer = Sdf.Layer.CreateAnonymous(".usda")
            layer.TransferContent(self.stage.GetRootLayer())
        env = Path(self._authored["env"])
        copied = None
        if self.upload_dir in env.parents:
            copied = path.parent / env.name
            same = lambda p: filecmp.cmp(p, env, shallow=False)  # noqa: E731
            with writer.file_output(copied, inputs=inputs, ours=same) as tmp:
                shutil.copyfile(env, tmp)
            attr = layer.GetAttributeAtPath(f"{DOME_PRIM}.inputs:texture:file")
            attr.default = Sdf.AssetPath(f"./{env.name}")
        layer.documentation = (f"Lighting from 'lightstage view' for {self.asset_path.name}: "
                               f"lightstage render {path.name} --camera {CAMERA_PRIM} --res "
                               f"{self.resolution[0]}x{self.resolution[1]}")
        layer.customLayerData = {**layer.customLayerData, **writer.json_stamp()}
        with writer.file_output(path, inputs=inputs, ours=_is_our_layer) as tmp:
            if not layer.Export(str(tmp)):
                raise LightstageError(path, "cannot write the USD layer")
        log.info("wrote lighting layer %s%s", path, f" (and {copied.name})" if copied else "")
        return path

    def render_command(self, layer: str, state: ViewState) -> str:
        """The ``lightstage render`` command line that reproduces ``state`` from ``layer``."""
        import shlex
        W, H = self.resolution
        parts = ["lightstage", "render", layer, "--camera", CAMERA_PRIM, "--res", f"{W}x{H}",
                 "--out", "view.exr", "--display", "view.png"]
        if state.display:
            parts += ["--display-name", state.display]
        if state.view:
            parts += ["--view", state.view]
        if state.looks:
            parts += ["--looks", state.looks]
        if self.ocio:
            parts += ["--ocio", str(self.ocio)]
        return " ".join(shlex.quote(p) for p in parts)

    def close(self) -> None:
        shutil.rmtree(self.upload_dir, ignore_errors=True)
