"""Colour management through OpenColorIO: configs, colour-space conversion, display transforms.

Everything colour in lightstage goes through an OCIO config, so that a studio's own config
(``$OCIO``) decides what "ACEScg" or "sRGB - Display" means:

- :func:`config` loads the config: an explicit path, else ``$OCIO``, else OCIO's built-in
  ``ocio://default`` (the ASWF CG config). Loaded configs are cached per path.
- :func:`convert` moves scene-linear (or encoded) pixels between colour spaces.
- :func:`display` renders pixels for a screen with a DisplayViewTransform (display, view,
  optional looks), giving values in [0, 1]; :func:`display_8bit` the same as 8-bit codes,
  fast (a guarded table, :mod:`lightstage.core.display_fast`), for every 8-bit image.
- :func:`file_colorspace` says which colour space an image file declares: a colour-space
  attribute (``oiio:ColorSpace``, ``colorInteropID``, ...) or OpenEXR ``chromaticities``.
  Untagged files give ``None``; the capture spec then reads them as :data:`LINEAR_REC709`.

Colour-space names go through the config, so aliases and roles work (``lin_rec709_scene``,
``lin_ap1``, ``scene_linear``). Every function takes ``config``: ``None`` (the default config as
above), a path / ``ocio://`` URI, or a ``PyOpenColorIO.Config``. Bad names raise
:class:`~lightstage.core.errors.LightstageError` listing valid ones.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable

import numba
import numpy as np
import PyOpenColorIO as ocio

from lightstage.core import display_fast
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger

log = get_logger(__name__)

#: The spec's colour space for untagged environment files and the default working space.
LINEAR_REC709 = "Linear Rec.709 (sRGB)"
#: Rec. 709 luminance weights of linear RGB (``Y`` of the Rec. 709 primaries): the one set the
#: package weighs colours by (shadow maps, unusable lights, mattes, light calibration).
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
#: OCIO's built-in config (the ASWF CG config of this OCIO release).
BUILTIN_CONFIG = "ocio://default"
#: The display used when none is asked for, if the config has it.
PREFERRED_DISPLAY = "sRGB - Display"

_lock = threading.Lock()
_configs: dict[str, ocio.Config] = {}
_processors: dict[tuple, ocio.CPUProcessor] = {}


def luminance(rgb) -> np.ndarray:
    """Rec. 709 luminance ``(...)`` of linear RGB values ``(..., 3)``, in their float dtype."""
    rgb = np.asarray(rgb)
    return rgb @ LUMINANCE.astype(rgb.dtype if rgb.dtype.kind == "f" else np.float64)


# --- Configs ---------------------------------------------------------------------------------

def config(path: str | os.PathLike | None = None) -> ocio.Config:
    """The OCIO config at ``path``; else ``$OCIO`` if set; else the built-in ``ocio://default``.

    path: a config file (``.ocio``), an ``.ocioz`` archive or an ``ocio://`` URI.
    Configs are cached per path, so repeated calls are free. A config that cannot be loaded
    raises :class:`LightstageError` naming it (and saying when it came from ``$OCIO``).
    """
    source = "path"
    if path is None:
        env = os.environ.get("OCIO")
        if env:
            path, source = env, "$OCIO"
        else:
            path = BUILTIN_CONFIG
    key = os.fspath(path)
    with _lock:
        cfg = _configs.get(key)
    if cfg is not None:
        return cfg
    try:
        cfg = ocio.Config.CreateFromFile(key)
    except Exception as e:  # OCIO raises its own Exception subclasses
        where = " (from $OCIO)" if source == "$OCIO" else ""
        raise LightstageError(key, f"cannot load OpenColorIO config{where}: {e}") from None
    log.debug("OCIO config %s: %s", key, cfg.getName() or "(unnamed)")
    with _lock:
        _configs[key] = cfg
    return cfg


def as_config(cfg) -> ocio.Config:
    """A ``config`` argument as a Config: None (the default config, see :func:`config`), a
    path or ``ocio://`` URI, or a ``PyOpenColorIO.Config`` (returned as it is)."""
    if isinstance(cfg, ocio.Config):
        return cfg
    return config(cfg)


def colorspace_names(config=None) -> list[str]:
    """Names of the config's active colour spaces: scene-referred first, then display ones."""
    cfg = as_config(config)
    spaces = list(cfg.getColorSpaces())
    scene = ocio.REFERENCE_SPACE_SCENE
    return ([cs.getName() for cs in spaces if cs.getReferenceSpaceType() == scene]
            + [cs.getName() for cs in spaces if cs.getReferenceSpaceType() != scene])


def _few(names: Iterable[str], n: int = 8) -> str:
    names = list(names)
    more = f", ... ({len(names)} in all)" if len(names) > n else ""
    return ", ".join(repr(x) for x in names[:n]) + more


#: Other names of the standard spaces, tried when a (studio) config lacks the built-in config's
#: name: Color Interop Forum IDs and the older ACES-config names.
_STANDARD_ALIASES = {
    LINEAR_REC709: ("lin_rec709_scene", "lin_rec709", "lin_srgb", "Utility - Linear - sRGB"),
    "ACEScg": ("lin_ap1_scene", "lin_ap1", "ACES - ACEScg"),
    "ACES2065-1": ("lin_ap0_scene", "lin_ap0", "ACES - ACES2065-1"),
    "Linear P3-D65": ("lin_p3d65_scene", "lin_p3d65", "Utility - Linear - P3-D65"),
    "Linear Rec.2020": ("lin_rec2020_scene", "lin_rec2020", "Utility - Linear - Rec.2020"),
    "sRGB Encoded Rec.709 (sRGB)": ("srgb_rec709_scene", "srgb_tx", "Utility - sRGB - Texture"),
}


def colorspace(name: str, config=None) -> str:
    """The canonical name of colour space ``name`` (an alias or a role resolves to its space;
    the standard spaces' names also resolve through their interop IDs, for studio configs).

    Unknown names raise :class:`LightstageError` listing some of the config's colour spaces.
    """
    cfg = as_config(config)
    cs = cfg.getColorSpace(str(name))
    for alias in _STANDARD_ALIASES.get(str(name), ()) if cs is None else ():
        cs = cfg.getColorSpace(alias)
        if cs is not None:
            break
    if cs is None:
        raise LightstageError(None, f"unknown colour space {name!r}; the OCIO config "
                                    f"{cfg.getName() or ''} has {_few(colorspace_names(cfg))}")
    return cs.getName()


def is_scene_linear(name: str, config=None) -> bool:
    """True when the config marks colour space ``name`` as scene-linear (or says nothing)."""
    cfg = as_config(config)
    cs = cfg.getColorSpace(colorspace(name, cfg))
    encoding = cs.getEncoding()
    return encoding in ("", "scene-linear")


# --- Conversion ------------------------------------------------------------------------------

def _cpu(cfg: ocio.Config, key: tuple, build, exact: bool) -> ocio.CPUProcessor:
    """A cached CPU processor. ``exact`` keeps OCIO from its fast approximations of pow,
    log and exp (errors up to ~3e-5 relative), which radiometric conversions should not have,
    and which would move the display transforms' codes off OCIO's exact ones."""
    full = (cfg.getCacheID(), exact) + key
    with _lock:
        proc = _processors.get(full)
    if proc is None:
        processor = build()
        if exact:
            proc = processor.getOptimizedCPUProcessor(ocio.BIT_DEPTH_F32, ocio.BIT_DEPTH_F32,
                                                      ocio.OPTIMIZATION_LOSSLESS)
        else:
            proc = processor.getDefaultCPUProcessor()
        with _lock:
            _processors[full] = proc
    return proc


def _apply(proc: ocio.CPUProcessor, pixels) -> np.ndarray:
    pixels = np.asarray(pixels, dtype=np.float32)
    if pixels.shape[-1:] != (3,):
        raise ValueError(f"pixels must have 3 channels in the last axis, got {pixels.shape}")
    flat = np.ascontiguousarray(pixels.reshape(-1, 3)).copy()
    parts = min(_thread_count(), len(flat) // _MIN_PIXELS_PER_THREAD)
    if parts > 1:      # OCIO releases the GIL: row blocks on threads, the same bits
        list(_pool().map(proc.applyRGB, np.array_split(flat, parts)))
    elif flat.size:
        proc.applyRGB(flat)  # in place
    return flat.reshape(pixels.shape)


#: Below this many pixels a thread is not worth starting (:func:`_apply`).
_MIN_PIXELS_PER_THREAD = 16384
_threads = None


def _thread_count() -> int:
    """Threads a transform may use: numba's thread count, the package's one setting for its
    own parallel work (a pipeline task sets it to 1)."""
    return max(1, min(numba.get_num_threads(), os.cpu_count() or 1))


def _pool():
    global _threads
    with _lock:
        if _threads is None:
            from concurrent.futures import ThreadPoolExecutor
            _threads = ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="ocio")
        return _threads


def convert(pixels, src: str, dst: str, config=None) -> np.ndarray:
    """``pixels (..., 3)`` converted from colour space ``src`` to ``dst``: float32, new array.

    Uses the config's ColorSpaceTransform (processors are cached; OCIO's fast approximate
    pow/log/exp are off, so encodings are decoded to float precision). ``src == dst`` is the
    identity (a copy). Unknown names raise :class:`LightstageError` listing known ones.
    """
    cfg = as_config(config)
    src_name, dst_name = colorspace(src, cfg), colorspace(dst, cfg)
    if src_name == dst_name:
        return np.array(pixels, dtype=np.float32, copy=True)
    proc = _cpu(cfg, ("convert", src_name, dst_name),
                lambda: cfg.getProcessor(src_name, dst_name), exact=True)
    return _apply(proc, pixels)


def matrix(src: str, dst: str, config=None) -> np.ndarray:
    """The 3x3 matrix ``M`` with ``dst_rgb = M @ src_rgb``, measured through :func:`convert`
    (exact for the matrix-only conversions between linear spaces)."""
    return convert(np.eye(3, dtype=np.float32), src, dst, config).T.astype(np.float64)


# --- Display ---------------------------------------------------------------------------------

def displays(config=None) -> list[str]:
    """The config's displays, for a UI's menu."""
    return list(as_config(config).getDisplays())


def views(config=None, display: str | None = None) -> list[str]:
    """The views of ``display`` (default: :func:`default_display`), for a UI's menu."""
    cfg = as_config(config)
    display = display or default_display(cfg)
    _check_display(cfg, display)
    return list(cfg.getViews(display))


def looks(config=None) -> list[str]:
    """The config's looks, for a UI's menu."""
    return list(as_config(config).getLookNames())


def default_display(config=None) -> str:
    """``"sRGB - Display"`` if the config has it, else the config's default display."""
    cfg = as_config(config)
    return PREFERRED_DISPLAY if PREFERRED_DISPLAY in cfg.getDisplays() else cfg.getDefaultDisplay()


def _check_display(cfg, display):
    if display not in cfg.getDisplays():
        raise LightstageError(None, f"unknown display {display!r}; the OCIO config has "
                                    f"{_few(cfg.getDisplays(), 20)}")


def _display_processor(cfg, src: str, display: str | None, view: str | None,
                       looks: str | None) -> ocio.CPUProcessor:
    """OCIO's exact CPU processor of the DisplayViewTransform (cached; names checked, see
    :func:`display`)."""
    src_name = colorspace(src, cfg)
    display = display or default_display(cfg)
    _check_display(cfg, display)
    view = view or cfg.getDefaultView(display)
    valid_views = list(cfg.getViews(display))
    if view not in valid_views:
        raise LightstageError(None, f"unknown view {view!r} for display {display!r}; "
                                    f"it has {_few(valid_views, 20)}")
    looks = (looks or "").strip()
    if looks:
        known = list(cfg.getLookNames())
        for name in looks.split(","):
            name = name.strip().lstrip("+-").strip()
            if name not in known:
                raise LightstageError(None, f"unknown look {name!r}; the OCIO config has "
                                            f"{_few(known, 20) if known else 'no looks'}")

    def build():
        transform = ocio.DisplayViewTransform(src=src_name, display=display, view=view)
        if not looks:
            return cfg.getProcessor(transform)
        pipeline = ocio.LegacyViewingPipeline()
        pipeline.setDisplayViewTransform(transform)
        pipeline.setLooksOverrideEnabled(True)
        pipeline.setLooksOverride(looks)
        return pipeline.getProcessor(cfg)

    return _cpu(cfg, ("display", src_name, display, view, looks), build, exact=True)


def display(pixels, src: str, display: str | None = None, view: str | None = None,
            looks: str | None = None, config=None) -> np.ndarray:
    """``pixels (..., 3)`` in colour space ``src`` rendered for a screen: float32 in [0, 1].

    OCIO's exact DisplayViewTransform (processors are cached; OCIO's fast approximate
    pow/log/exp off):

    src:      the pixels' colour space (e.g. the working space of a relit image).
    display:  an OCIO display; default ``"sRGB - Display"`` if the config has it, else the
              config's default display.
    view:     a view of that display; default the config's default view for it (in the
              built-in config an ACES 2.0 tone map).
    looks:    optional OCIO looks to apply first, comma-separated (``"+look1, -look2"``).

    Values are clipped to [0, 1] (views such as "Un-tone-mapped" pass highlights above 1).
    Unknown displays, views and looks raise :class:`LightstageError` naming the valid ones.
    For 8-bit images use :func:`display_8bit`: the same transform, many times faster.
    """
    proc = _display_processor(as_config(config), src, display, view, looks)
    return np.clip(_apply(proc, pixels), 0.0, 1.0)


def display_8bit(pixels, src: str, display: str | None = None, view: str | None = None,
                 looks: str | None = None, config=None, counts: dict | None = None
                 ) -> np.ndarray:
    """:func:`display` as 8-bit codes ``(..., 3)`` uint8, within one code of
    ``floor(255 display(...) + 1/2)``, through a guarded table of the transform
    (:mod:`lightstage.core.display_fast`: built once per transform from about 30 million
    exact pixels, seconds on an idle machine, and kept on disk under the user's cache
    folder); pixels the table does not cover, and transforms with dynamic properties, go
    through the exact processor. The display images of ``lightstage render --display`` and
    ``lightstage relight --display`` and the viewer's page come from here, so they agree to
    the code. ``counts``, if given, gets ``"exact"``: how many pixels the exact processor
    did."""
    cfg = as_config(config)
    proc = _display_processor(cfg, src, display, view, looks)
    exact = lambda px: _apply(proc, px)  # noqa: E731
    if proc.isDynamic():                               # its values may change: no table
        values = exact(pixels)
        if counts is not None:
            counts["exact"] = int(np.prod(values.shape[:-1]))
        return display_fast.exact_codes(values)
    key = display_fast.table_key(proc.getCacheID(), ocio.__version__)
    return display_fast.codes(display_fast.table(key, exact), pixels, exact, counts)


# --- What a file declares --------------------------------------------------------------------

#: Standard primaries and white ``(rx, ry, gx, gy, bx, by, wx, wy)`` of the linear spaces a file's
#: OpenEXR ``chromaticities`` are matched against, with the names (Color Interop Forum IDs first,
#: then the built-in config's names) to look up in the config.
STANDARD_CHROMATICITIES: dict[tuple[str, ...], tuple[float, ...]] = {
    ("lin_rec709_scene", LINEAR_REC709):
        (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290),
    ("lin_ap1_scene", "ACEScg"):
        (0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767),
    ("lin_ap0_scene", "ACES2065-1"):
        (0.7347, 0.2653, 0.0, 1.0, 0.0001, -0.0770, 0.32168, 0.33767),
    ("lin_p3d65_scene", "Linear P3-D65"):
        (0.680, 0.320, 0.265, 0.690, 0.150, 0.060, 0.3127, 0.3290),
    ("lin_rec2020_scene", "Linear Rec.2020"):
        (0.708, 0.292, 0.170, 0.797, 0.131, 0.046, 0.3127, 0.3290),
    ("lin_adobergb_scene", "Linear AdobeRGB"):
        (0.64, 0.33, 0.21, 0.71, 0.15, 0.06, 0.3127, 0.3290),
}
#: Largest difference in x or y for chromaticities to count as a standard space's.
CHROMATICITY_TOLERANCE = 0.002

#: OpenImageIO's own generic colour-space names (set by its readers, e.g. "Rec709" for every
#: PNM file, "Linear", "sRGB" in older files) that OCIO configs need not know, mapped to
#: Color Interop Forum IDs. "Rec709" on float data (PFM) carries no transfer curve: linear.
OIIO_NAMES = {
    "linear": "lin_rec709_scene",
    "srgb": "srgb_rec709_scene",
    "rec709": "g24_rec709_scene",        # integer data: a Rec.709 video encoding
    "gamma2.2": "g22_rec709_scene",
    "gammacorrected2.2": "g22_rec709_scene",
    "gamma1.8": "g18_rec709_scene",
    "aces": "lin_ap0_scene",
    "adobergb": "g22_adobergb_scene",
}
_FLOAT_LINEAR = {"rec709"}

#: Header attributes that name a colour space, in order of trust.
COLORSPACE_ATTRIBUTES = ("oiio:ColorSpace", "colorInteropID", "colorSpace", "ColorSpace",
                         "colorspace", "exr:colorSpace", "ocio:colorspace")


def _lookup(cfg, *names) -> str | None:
    for name in names:
        cs = cfg.getColorSpace(name)
        if cs is not None:
            return cs.getName()
    return None


def file_colorspace(info, config=None) -> str | None:
    """The colour space an image file declares, as a name in the config; None if untagged.

    info:    the file's :class:`lightstage.core.imageio.ImageInfo` (header attributes).

    In order: a colour-space attribute (``oiio:ColorSpace``, ``colorInteropID``,
    ``colorSpace``, ...) that the config resolves (names, aliases, roles), OpenImageIO's own
    generic names mapped to the config's spaces (e.g. "lin_rec709_scene" that OIIO sets on every
    .hdr, "Rec709" on every PFM, which for float data is linear Rec.709), then OpenEXR
    ``chromaticities`` matched against :data:`STANDARD_CHROMATICITIES` within
    :data:`CHROMATICITY_TOLERANCE`. A colour-space attribute the config does not know, or
    chromaticities that match no standard space, raise :class:`LightstageError` (the caller
    names the file): guessing would silently shift every colour.
    """
    cfg = as_config(config)
    attrs = dict(getattr(info, "attributes", {}) or {})
    is_float = str(getattr(info, "format", "")).lower() in ("float", "half", "double")
    for key in COLORSPACE_ATTRIBUTES:
        value = attrs.get(key)
        if not isinstance(value, str) or not value.strip():
            continue
        value = value.strip()
        found = _lookup(cfg, value)
        if found:
            return found
        generic = value.lower().replace(" ", "")
        if generic in _FLOAT_LINEAR and is_float:
            found = _lookup(cfg, "lin_rec709_scene", LINEAR_REC709)
        elif generic in OIIO_NAMES:
            found = _lookup(cfg, OIIO_NAMES[generic])
        if found:
            return found
        raise LightstageError(None, f"declares colour space {value!r} ({key}), which the OCIO "
                                    f"config {cfg.getName() or ''} does not know; it has "
                                    f"{_few(colorspace_names(cfg))}")
    chroma = attrs.get("chromaticities")
    if chroma is not None:
        chroma = np.asarray(chroma, dtype=np.float64).reshape(-1)
        if chroma.size != 8:
            raise LightstageError(None, f"has malformed chromaticities {chroma.tolist()}")
        for names, standard in STANDARD_CHROMATICITIES.items():
            if np.max(np.abs(chroma - np.asarray(standard))) <= CHROMATICITY_TOLERANCE:
                found = _lookup(cfg, *names)
                if found:
                    return found
                raise LightstageError(None, f"has the chromaticities of {names[-1]}, which the "
                                            f"OCIO config does not have")
        raise LightstageError(None, "has chromaticities "
                                    f"{np.round(chroma, 4).tolist()} that match none of "
                                    f"{', '.join(n[-1] for n in STANDARD_CHROMATICITIES)}; "
                                    "name its colour space explicitly")
    return None
