"""Changing the colour of the clothing after the capture (the paper's section 3.4, fig. 7).

"A person's clothing reflects indirect light back onto the face [...] we can record the
subject twice, once wearing white clothing and once with black clothing. Subtracting the
second image from the first yields an image of the indirect illumination from the clothing,
which can then be tinted to any desired color and added back in to the image taken with the
black clothing."

Light reflected once by a Lambertian cloth of albedo ``rho`` is ``rho`` times the light it
would reflect at albedo 1, so per pixel, light and channel

    R(rho) = R_black + (rho - rho_black) * I,     I = (R_white - R_black) / (rho_white - rho_black)

where ``I`` is the indirect light (and the cloth's own appearance) per unit of cloth albedo.
:func:`make_clothing_field` stores ``R_black`` as the field's reflectance and ``I`` as the map
``clothing_indirect``, in a field whose attribute ``kind`` is ``"clothing"``;
:class:`ClothingRelightable` relights both with eq. 4 and adds the tinted indirect light back:
``lightstage relight FIELD --env ENV --clothing-color R,G,B``. This is exact for one bounce off
the cloth (and for the cloth itself, seen by the camera); light that bounces between the
cloth and the face more than once is not linear in ``rho`` and is left in ``I`` at the
white cloth's albedo.

The colours are diffuse albedos in the camera's (scene-linear) colour space. The defaults,
:data:`WHITE_ALBEDO` and :data:`BLACK_ALBEDO`, are those of typical white and black cotton,
and what ``lightstage simulate --clothing white|black`` dresses the subject in; give the
measured albedos of the real garments with ``--white-albedo`` and ``--black-albedo``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lightstage.core.errors import FieldError, LightstageError
from lightstage.field.store import ReflectanceField
from lightstage.core.log import get_logger, progress
from lightstage.relight.weighted_sum import channel_matrix, relight_field
from lightstage.relight.lighting import Relightable

log = get_logger(__name__)

KIND = "clothing"
#: core.writer's marker kind of a clothing field (not a plain field's: neither replaces the other)
OUTPUT_KIND = "clothing-field"
#: The map holding the indirect light per unit of cloth albedo.
MAP_INDIRECT = "clothing_indirect"
WHITE_ALBEDO = (0.85, 0.85, 0.85)
BLACK_ALBEDO = (0.03, 0.03, 0.03)


def _rgb(value, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.size == 1:
        v = np.repeat(v, 3)
    if v.size != 3 or not np.all(np.isfinite(v)):
        raise LightstageError(None, f"{what} {tuple(np.ravel(value))} is not an RGB colour")
    return v


def make_clothing_field(white_path, black_path, out_path, white_albedo=WHITE_ALBEDO,
                        black_albedo=BLACK_ALBEDO) -> Path:
    """Write a clothing field at ``out_path`` from two fields of the same subject, cameras and
    lights, captured in white and in black clothing (``lightstage clothing``).

    Parameters
    ----------
    white_path, black_path : the two reflectance fields (``lightstage ingest``).
    out_path : the clothing field to write (aside, then swapped in; it may replace only a
        clothing field this tool wrote, never one of the two inputs).
    white_albedo, black_albedo : RGB (or grey) diffuse albedo of the two garments; white must
        exceed black in every channel.
    """
    a_w, a_b = _rgb(white_albedo, "white albedo"), _rgb(black_albedo, "black albedo")
    if np.any(a_w - a_b <= 1e-6):
        raise LightstageError(None, f"white albedo {tuple(a_w)} must exceed black albedo "
                              f"{tuple(a_b)} in every channel")
    white, black = ReflectanceField.open(white_path), ReflectanceField.open(black_path)
    _check_same(white, black)
    per_unit = (1.0 / (a_w - a_b)).astype(np.float32)
    out = ReflectanceField.create(out_path, black.basis, tile=black.tile,
                                  inputs=(white_path, black_path), kind=OUTPUT_KIND,
                                  light_color=black.attrs.get("light_color_divided", [1, 1, 1]),
                                  provenance={"white": str(Path(white_path).resolve()),
                                              "black": str(Path(black_path).resolve()),
                                              "white_provenance": white.attrs.get("provenance"),
                                              "black_provenance": black.attrs.get("provenance")})
    try:
        n = len(black.basis)
        for name in black.cameras:
            a = black.camera_attrs(name)
            declared = sorted(set(a.get("declared_invalid", []))
                              | set(white.camera_attrs(name).get("declared_invalid", [])))
            out.add_camera(black.camera(name), color_space=a["color_space"],
                           declared_invalid=declared, source=a.get("source", {}))
            out.set_valid(name, black.valid(name) & white.valid(name))
            out.set_camera_attrs(name, flagged={"black": a.get("flagged", {}),
                                                "white": white.camera_attrs(name).get("flagged", {})})
            out.create_map(name, MAP_INDIRECT, channels=(n, 3), compress=False)
            mask = black.mask(name) | white.mask(name)
            for tile in progress(out.tiles(name), desc=f"clothing {name}", unit="tile"):
                R_black = black.read_tile(name, tile)
                R_white = white.read_tile(name, tile)
                out.write_tile(name, tile, R_black)
                out.write_map(name, MAP_INDIRECT, tile, (R_white - R_black) * per_unit)
                out.write_mask(name, tile, mask[tile.slices])
                out.mark_done(name, tile)
        if black.geometry_path is not None:
            out.set_geometry(black.geometry_path)
        out.set_attrs(kind=KIND, clothing={"white_albedo": a_w.tolist(),
                                           "black_albedo": a_b.tolist()})
        final = out.commit()
    except BaseException:
        out.discard()
        raise
    log.info("wrote clothing field %s (black %s + indirect per unit albedo from white %s)",
             final, black_path, white_path)
    return final


def _check_same(white: ReflectanceField, black: ReflectanceField) -> None:
    if len(white.basis) != len(black.basis) or not np.allclose(
            white.basis.directions, black.basis.directions, atol=1e-9):
        raise FieldError(white.path, f"lights differ from {black.path}'s; the white and black "
                         "captures must use the same light basis")
    if white.cameras != black.cameras:
        raise FieldError(white.path, f"cameras {white.cameras} differ from {black.path}'s "
                         f"{black.cameras}")
    for name in black.cameras:
        cw, cb = white.camera(name), black.camera(name)
        if (cw.width, cw.height) != (cb.width, cb.height) or not np.allclose(
                cw.camera_from_world, cb.camera_from_world, atol=1e-6) or not np.allclose(
                cw.K, cb.K, atol=1e-6):
            raise FieldError(white.path, f"camera {name!r} differs from {black.path}'s "
                             "(size, pose or intrinsics)")
        if white.color_space(name) != black.color_space(name):
            raise FieldError(white.path, f"camera {name!r} colour space differs from "
                             f"{black.path}'s")


class ClothingRelightable(Relightable):
    """A clothing field, relit with the clothing in any colour (eq. 4 on both parts):
    ``relight(R_black) + (clothing_color - rho_black) * relight(I)`` per channel.

    Parameters
    ----------
    path : a field made by :func:`make_clothing_field`.
    camera : only this camera (default: every camera of the field).
    clothing_color : RGB (or grey) diffuse albedo of the clothing to render; None renders
        the black clothing as captured.
    """

    def __init__(self, path, camera: str | None = None, clothing_color=None):
        self.field = ReflectanceField.open(path)
        attrs = self.field.attrs
        if attrs.get("kind") != KIND:
            raise FieldError(path, "not a clothing field (make one with 'lightstage clothing')")
        self.basis = self.field.basis
        self.views = [camera] if camera else self.field.cameras
        for v in self.views:
            self.field.camera(v)
            if not self.field.has_map(v, MAP_INDIRECT):
                raise FieldError(path, f"camera {v!r} has no {MAP_INDIRECT!r} map")
        spaces = {self.field.color_space(v) for v in self.views}
        if len(spaces) > 1:
            raise LightstageError(path, f"cameras are in different colour spaces "
                                  f"{sorted(spaces)}; relight one --camera at a time")
        self.color_space = spaces.pop()
        self.black_albedo = np.asarray(attrs["clothing"]["black_albedo"], dtype=np.float64)
        self.white_albedo = np.asarray(attrs["clothing"]["white_albedo"], dtype=np.float64)
        self.clothing_color = self.black_albedo if clothing_color is None else \
            _rgb(clothing_color, "--clothing-color")
        if np.any(self.clothing_color < 0):
            raise LightstageError(path, f"--clothing-color {tuple(self.clothing_color)} "
                                  "must not be negative")
        log.info("clothing colour %s (captured in white %s and black %s)",
                 tuple(np.round(self.clothing_color, 4)), tuple(self.white_albedo),
                 tuple(self.black_albedo))

    def relight(self, view: str, weights: np.ndarray) -> np.ndarray:
        """``(K, H, W, 3)`` images of ``view`` for eq. 4 ``weights (K, n, 3)``."""
        weights = np.asarray(weights, dtype=np.float64)
        if weights.ndim == 2:
            weights = weights[None]
        base = relight_field(self.field, view, weights)
        indirect = relight_map(self.field, view, MAP_INDIRECT, weights)
        tint = (self.clothing_color - self.black_albedo).astype(np.float32)
        return base + indirect * tint


def relight_map(field: ReflectanceField, camera: str, key: str, weights: np.ndarray
                ) -> np.ndarray:
    """Eq. 4 applied to a per-light map ``(H, W, n, 3)`` of a field (like its reflectance):
    ``(K, H, W, 3)`` float32 for weights ``(K, n, 3)``."""
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 2:
        weights = weights[None]
    cam = field.camera(camera)
    K = len(weights)
    out = np.zeros((K, cam.height, cam.width, 3), np.float32)
    W = channel_matrix(weights)
    for tile in progress(field.tiles(camera), desc=f"relight {key} {camera}", unit="tile"):
        R = field.read_map(camera, key, tile)
        h, w = tile.shape
        out[:, tile.y0:tile.y1, tile.x0:tile.x1] = np.moveaxis(
            (R.reshape(h * w, -1) @ W).reshape(h, w, K, 3), 2, 0)
    return out
