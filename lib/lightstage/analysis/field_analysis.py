"""The analysis of a whole reflectance field, as the steps of :mod:`lightstage.plan` run it
(``lightstage analyze FIELD`` and ``lightstage pipeline``): per camera, every pixel tile, the
results written back into the field as per-pixel maps.

Per camera, three steps:

1. :func:`prepare_camera`: the maps of :data:`.tile.MAPS` created under
   ``FIELD/<camera>/maps/`` (``normal``, ``albedo``, ``specular_energy``, ``roughness``,
   ``alpha0``, ``alpha1``, ``confidence``, ``specular_normal``, ``specular_intensity``,
   ``method``, and per light ``shadow`` (bool) and ``specular`` (float32, the coefficient
   along the light's unit chromaticity ``s``; ``D = R - specular s``)), and what the analysis
   decides recorded in the camera's ``analysis`` attributes: ``eta``, the separation (the
   polarised passes' when the field has them, else the colour-space separation of section
   4.2) and the options.
2. :func:`analyze_field_tile`, per pixel tile: the subject-mask pixels analysed
   (:func:`.tile.analyze_tile`) with the view direction of every pixel taken from the camera
   (a pinhole's pixel ray reversed; an orthographic camera's constant ``-forward``). Pixels
   outside the mask are 0; a tile without subject pixels is left at 0. A tile is one chunk of
   every map, so tiles analysed by different processes never share a file.
3. :func:`record_camera`: the methods used (counts over the camera's pixels) and the median
   confidence added to the camera's ``analysis`` attributes.
"""

from __future__ import annotations

import weakref
from dataclasses import asdict

import numpy as np

from lightstage.core.camera import Camera
from lightstage.core.errors import FieldError
from lightstage.field.store import ReflectanceField, Tile
from lightstage.core.log import get_logger
from lightstage.analysis.functions import METHOD_NAMES, AnalysisOptions
from lightstage.field import polarized
from lightstage.analysis.tile import MAPS, analyze_polarized_tile, analyze_tile

log = get_logger(__name__)

#: The step name of the field's done-markers for analysed tiles.
STEP = "analyze"

#: How the specular and diffuse parts are separated: ``auto`` (the polarised passes where the
#: field has them, else colour space), ``polarized`` (required), ``color`` (section 4.2's
#: colour-space separation even where passes exist).
SEPARATIONS = ("auto", "polarized", "color")


def tile_views(camera: Camera, tile: Tile) -> np.ndarray:
    """Unit vectors ``(h, w, 3)`` from the surface seen by each pixel of ``tile`` toward the
    camera: the pixel ray reversed (for an orthographic camera the same for every pixel)."""
    v, u = np.mgrid[tile.y0:tile.y1, tile.x0:tile.x1].astype(np.float64)
    _, directions = camera.rays(u, v)
    return -directions


def separation_of(field: ReflectanceField, camera: str, requested: str = "auto") -> str:
    """The separation the analysis of ``camera`` uses: ``polarized`` or ``color``."""
    if requested not in SEPARATIONS:
        raise FieldError(field.path, f"separation {requested!r}: choose from "
                                     f"{', '.join(SEPARATIONS)}")
    has = polarized.has_polarized(field, camera)
    if requested == "polarized" and not has:
        raise FieldError(field.path, f"camera {camera!r} has no polarised passes "
                                     "(a capture with 'polarized' in its manifest)")
    return "polarized" if has and requested != "color" else "color"


def prepare_camera(field: ReflectanceField, camera: str, eta: float,
                   options: AnalysisOptions, separation: str = "auto") -> None:
    """Create the camera's analysis maps (replacing earlier ones) and record what this analysis
    decides (``eta``, separation, options) in the camera's ``analysis`` attributes. The
    camera's input chunks are checked present and whole first: damaged input is refused
    before the earlier maps are replaced."""
    field.check_sizes(camera, skip=("maps",))
    n = len(field.basis)
    for key, (channels, dtype) in MAPS.items():
        field.create_map(camera, key, (n,) if channels is None else channels, dtype=dtype,
                         compress=True)
    field.set_camera_attrs(camera, analysis={
        "eta": float(eta), "separation": separation_of(field, camera, separation),
        "options": {k: (list(v) if isinstance(v, tuple) else v)
                    for k, v in asdict(options).items()}})
    _CAMERA.pop(field, None)                            # a new run: the mask may be new


def record_camera(field: ReflectanceField, camera: str, counts: np.ndarray,
                  median_confidence: float) -> dict:
    """Add the methods used (``counts`` per :data:`.functions.METHOD_NAMES`) and the median
    confidence to the camera's ``analysis`` attributes; returns them."""
    analysis = dict(field.camera_attrs(camera).get("analysis") or {})
    analysis["methods"] = {METHOD_NAMES[k]: int(v) for k, v in enumerate(counts) if v}
    analysis["median_confidence"] = round(float(median_confidence), 6)
    field.set_camera_attrs(camera, analysis=analysis)
    log.info("camera %s: methods %s, median confidence %.3f", camera, analysis["methods"],
             median_confidence)
    return analysis


#: per field object the camera, mask, valid lights and decisions of each camera (read once,
#: not once per tile)
_CAMERA: "weakref.WeakKeyDictionary[ReflectanceField, dict]" = weakref.WeakKeyDictionary()


def analyze_field_tile(field: ReflectanceField, camera: str, tile: Tile,
                       options: AnalysisOptions | None = None):
    """Analyse one tile of a camera of an open field (``r+``) with the ``eta`` and separation
    :func:`prepare_camera` recorded, write its maps, then its done-marker.

    Returns ``(method counts (3,), confidences of the tile's mask pixels)``."""
    opts = options or AnalysisOptions()
    per_field = _CAMERA.setdefault(field, {})
    if camera not in per_field:
        analysis = field.camera_attrs(camera).get("analysis") or {}
        if "eta" not in analysis:
            raise FieldError(field.path, f"camera {camera!r}: the analysis was not prepared")
        per_field[camera] = (field.camera(camera), field.mask(camera), field.valid(camera),
                             float(analysis["eta"]), analysis["separation"])
    cam, full_mask, valid, eta, separation = per_field[camera]
    mask = full_mask[tile.y0:tile.y1, tile.x0:tile.x1]
    if not mask.any():
        field.mark_done(camera, tile, STEP)
        return np.zeros(len(METHOD_NAMES), np.int64), np.zeros(0, np.float32)
    if separation == "polarized":
        D, S = polarized.separation(field, camera, tile)
        maps = analyze_polarized_tile(D, S, mask, tile_views(cam, tile), field.basis, valid, eta,
                                      opts)
    else:
        data = field.tile_view(camera, tile)
        maps = analyze_tile(data, mask, tile_views(cam, tile), field.basis, valid, eta, None,
                            opts)
    for key, value in maps.items():
        field.write_map(camera, key, tile, value)
    field.mark_done(camera, tile, STEP)
    counts = np.bincount(maps["method"][mask], minlength=len(METHOD_NAMES))
    return counts, maps["confidence"][mask]
