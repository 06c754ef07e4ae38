"""The bake: each source camera's reflectance functions resampled into the mesh's texels.

The paper renders a novel view by relighting each original viewpoint with its (resynthesised)
reflectance functions, projecting the result onto the face geometry and blending the cameras
"over the narrow region of overlap" (section 4.5). Texture space keeps that structure: a
**layer per source camera**, never one merged texture, because a texel seen by both cameras
has two different observations (the specular part depends on the view), and rendering from a
source view must reproduce that view's own observation.

A layer holds, for the texels its camera sees (``weight > 0``, :func:`lightstage.texture.space.
texel_view`):

- ``weight``: the camera's blend weight (visibility x foreshortening x feather);
- ``diffuse`` ``D (m, n, 3)`` and ``specular`` ``S (m, n)``, with ``R = D + S s`` the observed
  function (``s = (1, 1, 1) / sqrt(3)``, the white light's unit chromaticity; ``S`` is the
  analysis' coefficient along ``s``). Before ``lightstage analyze`` has run on the field,
  ``D = R`` and ``S = 0``;
- ``view_directions`` ``v0 (m, 3)``: surface toward the camera, the view ``S`` was seen from;
- ``shadow (m, n)`` bool: light reaches the texel (all lit before analysis).

Per-pixel arrays are resampled by a sparse operator over the pixels a tile needs, gathered
straight from the field's memory-mapped chunks: the mask-aware bilinear taps of
:func:`lightstage.texture.space.bilinear_taps` (the four pixels around the texel's projection),
or with ``backproject=True`` the back-projected bake of :mod:`lightstage.texture.backproject`
(the texel values whose rendering at the camera reproduces its image; a few dozen pixels a
texel). Everything runs per texel tile
(:data:`lightstage.texture.space.DEFAULT_TILE` texels square), so memory is bounded by a tile's
functions, not by the texture.

The fitted maps (normal, albedo, specular energy, roughness, alpha0, alpha1, specular
intensity) are blended over the cameras by weight (:meth:`Baker.maps`). Without analysis the
normal is the mesh's and the albedo the function's response to a uniform white environment of
radiance 1 (``sum_i R_i dOmega_i``, the albedo of an unshadowed Lambertian surface).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse

from lightstage.core import mesh as meshio
from lightstage.core.basis import LightBasis
from lightstage.core.errors import FieldError
from lightstage.field.store import ReflectanceField, Tile
from lightstage.core.log import get_logger, progress
from lightstage.core.mesh import Mesh
from lightstage.core.raytrace import Tracer
from lightstage.core.skin import WHITE
from lightstage.relight.weighted_sum import relight_field
from lightstage.core.sphere import normalize
from lightstage.texture.backproject import BackProjection, texel_footprint
from lightstage.texture.space import (
    DEFAULT_TILE, TexelGeometry, TexelView, bake_mesh, default_resolution, texel_geometry,
    texel_view,
)

log = get_logger(__name__)

#: the white light's unit chromaticity s (the analysis' convention: specular RGB = S s)
#: the fitted maps a layer may carry (field map name -> channels)
FITTED_MAPS = {"normal": 3, "albedo": 3, "specular_energy": 1, "roughness": 1, "alpha0": 1,
               "alpha1": 1, "specular_intensity": 1}
#: empty texels within this many texels of covered ones get the nearest covered map value
#: (a gutter, so that filtered texture lookups at UV-island borders do not pull in black)
GUTTER = 4


@dataclass
class LayerTile:
    """One camera's baked functions over the texels it sees in one texel tile.

    camera:           the source camera's name
    tile:             the texel tile (rows ``y0:y1``, columns ``x0:x1``)
    rows, cols:       ``(m,)`` absolute texel coordinates of the texels held
    weight:           ``(m,)`` the camera's blend weight
    diffuse:          ``(m, n, 3)`` ``D``
    specular:         ``(m, n)`` ``S`` (coefficient along the light's unit chromaticity)
    view_directions:  ``(m, 3)`` ``v0``, surface toward the camera
    shadow:           ``(m, n)`` bool, True where the light reaches the texel
    """

    camera: str
    tile: Tile
    rows: np.ndarray
    cols: np.ndarray
    weight: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    view_directions: np.ndarray
    shadow: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def local(self) -> tuple[np.ndarray, np.ndarray]:
        """Texel coordinates within the tile."""
        return self.rows - self.tile.y0, self.cols - self.tile.x0

    def reflectance(self) -> np.ndarray:
        """``R = D + S s (m, n, 3)``: the function as the camera observed it."""
        return self.diffuse + self.specular[..., None] * WHITE.astype(np.float32)


class PixelGather:
    """Reads the reflectance functions (and per-light maps) of arbitrary pixels of one camera,
    grouped by the field's pixel tiles (memory-mapped where the chunks are raw)."""

    def __init__(self, field: ReflectanceField, camera: str):
        self.field, self.camera = field, camera
        cam = field.camera(camera)
        self.width, self.height = cam.width, cam.height
        self.T = field.tile
        self.tiles = {(t.ty, t.tx): t for t in field.tiles(camera)}

    def _groups(self, rows: np.ndarray, cols: np.ndarray):
        key_y, key_x = rows // self.T, cols // self.T
        keys = key_y * (self.width // self.T + 2) + key_x
        order = np.argsort(keys, kind="stable")
        uniq, starts = np.unique(keys[order], return_index=True)
        ends = np.append(starts[1:], len(order))
        for s, e in zip(starts, ends):
            sel = order[s:e]
            yield self.tiles[(int(key_y[sel[0]]), int(key_x[sel[0]]))], sel

    def reflectance(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """``float32 (m, n, 3)`` functions of pixels ``(rows, cols)``."""
        out = np.empty((len(rows), len(self.field.basis), 3), np.float32)
        for tile, sel in self._groups(rows, cols):
            view = self.field.tile_view(self.camera, tile)
            out[sel] = view[rows[sel] - tile.y0, cols[sel] - tile.x0]
        return out

    def map(self, key: str, rows: np.ndarray, cols: np.ndarray, dtype=np.float32) -> np.ndarray:
        """Values ``(m, ...)`` of the per-pixel map ``key`` at pixels ``(rows, cols)``."""
        out = None
        for tile, sel in self._groups(rows, cols):
            block = self.field.read_map(self.camera, key, tile)
            values = block[rows[sel] - tile.y0, cols[sel] - tile.x0]
            if out is None:
                out = np.empty((len(rows),) + values.shape[1:], dtype)
            out[sel] = values
        return out


class Baker:
    """Bakes a reflectance field into texture space, layer by layer and tile by tile.

    field:       the reflectance field (``ReflectanceField`` or its path)
    mesh:        the surface, in the stage frame, with UVs (default: the field's geometry,
                 the capture's mesh)
    resolution:  the texture's edge in texels (default :func:`lightstage.texture.space.
                 default_resolution`: about one texel per camera pixel on the face)
    tile:        texel tile edge (the unit of baking and of per-tile compression)
    feather_px:  see :func:`lightstage.texture.space.texel_view`
    backproject: bake by iterative back-projection (:mod:`lightstage.texture.backproject`)
                 rather than by the plain bilinear taps: sharper at the capture cameras, but
                 the compressed asset then loses about 2 dB against it under a sharp sun, so
                 it is not the default (README, "Limits")
    """

    def __init__(self, field, mesh: Mesh | str | Path | None = None,
                 resolution: int | None = None, tile: int = DEFAULT_TILE,
                 feather_px: float | None = None, backproject: bool = False):
        self.field = field if isinstance(field, ReflectanceField) else ReflectanceField.open(field)
        if mesh is None:
            path = self.field.geometry_path
            if path is None or not path.is_file():
                raise FieldError(self.field.path, "the field has no geometry (the capture "
                                 "named none); give a mesh with --mesh")
            mesh = path
        if not isinstance(mesh, Mesh):
            mesh = meshio.load(mesh)
            log.info("read mesh %s: %d vertices, %d triangles", mesh.name, len(mesh.vertices),
                     len(mesh.faces))
        if mesh.uvs is None:
            raise FieldError(self.field.path, f"mesh {mesh.name!r} has no UVs; the texture "
                             "space needs them")
        self.mesh = bake_mesh(mesh)
        self.basis: LightBasis = self.field.basis
        self.cameras = self.field.cameras
        self.tile = int(tile)
        self.masks = {c: self.field.mask(c) for c in self.cameras}
        if resolution is None:
            resolution = default_resolution(self.mesh, [self.field.camera(c) for c in self.cameras],
                                            [self.masks[c] for c in self.cameras])
        self.resolution = int(resolution)
        self.geometry: TexelGeometry = texel_geometry(self.mesh, self.resolution, self.resolution)
        tracer = Tracer([self.mesh])
        self.views: dict[str, TexelView] = {
            c: texel_view(self.geometry, self.field.camera(c), self.masks[c], tracer, feather_px)
            for c in self.cameras}
        for c in self.cameras:
            log.info("camera %s sees %d of %d texels", c, int((self.views[c].weight > 0).sum()),
                     int(self.geometry.valid.sum()))
        self.analysed = {c: self.field.has_map(c, "specular") and self.field.has_map(c, "shadow")
                         for c in self.cameras}
        for c in self.cameras:
            if not self.analysed[c]:
                log.info("camera %s has no analysis maps: D = R, S = 0, every light lit", c)
        self._gather = {c: PixelGather(self.field, c) for c in self.cameras}
        self.backproject = backproject
        self._bp: dict[str, BackProjection] = {}
        self._tracer = tracer

    # -- texels ---------------------------------------------------------------------------------
    @property
    def texel_resolution(self) -> tuple[int, int]:
        return self.resolution, self.resolution

    def tiles(self) -> list[Tile]:
        return self.geometry.tiles(self.tile)

    def weight(self, camera: str) -> np.ndarray:
        """``(H, W)`` the camera's blend weight per texel (its layer's coverage)."""
        return self.views[camera].weight

    def coverage(self) -> np.ndarray:
        """``(H, W)`` 1 where some camera's layer holds the texel."""
        return (sum(self.weight(c) for c in self.cameras) > 0).astype(np.float32)

    # -- layers ---------------------------------------------------------------------------------
    def _resampler(self, camera: str, rows: np.ndarray, cols: np.ndarray):
        """The texels' mask-aware bilinear taps as a sparse ``(m, U)`` matrix over the ``U``
        distinct pixels they touch; returns ``(matrix, pixel rows, pixel cols)``."""
        view = self.views[camera]
        taps = view.taps(rows, cols, self.masks[camera])
        W = view.camera.width
        ids = taps.rows * W + taps.cols
        used = taps.weights > 0
        uniq, inverse = np.unique(ids[used], return_inverse=True)
        m = len(rows)
        matrix = scipy.sparse.csr_matrix(
            (taps.weights[used], (np.nonzero(used)[0], inverse)), shape=(m, len(uniq)))
        if self.backproject:
            # the bake as the inverse of the renderer's lookup (texture/backproject.py)
            full = self._backprojection(camera).operator(rows * self.resolution + cols)
            used = np.flatnonzero(np.diff(full.tocsc().indptr) > 0)
            return full[:, used].tocsr(), used // W, used % W
        return matrix, uniq // W, uniq % W

    def _backprojection(self, camera: str) -> BackProjection:
        bp = self._bp.get(camera)
        if bp is None:
            view = self.views[camera]
            held = view.weight > 0
            rows, cols = np.nonzero(held)
            taps = view.taps(rows, cols, self.masks[camera])
            W, H = view.camera.width, view.camera.height
            texels = np.repeat(rows * self.resolution + cols, 4)
            A = scipy.sparse.csr_matrix(
                (taps.weights.ravel(), (texels, (taps.rows * W + taps.cols).ravel())),
                shape=(self.resolution ** 2, W * H))
            footprint = texel_footprint(self.mesh, view.camera, self.geometry.shape,
                                        self._tracer, self.masks[camera])
            bp = self._bp[camera] = BackProjection.build(A, footprint, held.ravel())
        return bp

    def layer_tile(self, camera: str, tile: Tile) -> LayerTile | None:
        """The camera's layer over one texel tile (None when it sees none of its texels)."""
        view = self.views[camera]
        w = view.weight[tile.y0:tile.y1, tile.x0:tile.x1]
        lr, lc = np.nonzero(w > 0)
        if len(lr) == 0:
            return None
        rows, cols = lr + tile.y0, lc + tile.x0
        A, prow, pcol = self._resampler(camera, rows, cols)
        gather = self._gather[camera]
        n = len(self.basis)
        R = (A @ gather.reflectance(prow, pcol).reshape(len(prow), n * 3)).reshape(-1, n, 3)
        if self.analysed[camera]:
            S = A @ gather.map("specular", prow, pcol).reshape(len(prow), n)
            lit = A @ gather.map("shadow", prow, pcol, np.float32).reshape(len(prow), n)
            shadow = lit >= 0.5
        else:
            S = np.zeros((len(rows), n))
            shadow = np.ones((len(rows), n), bool)
        S = S.astype(np.float32)
        D = (R - S[..., None] * WHITE.astype(np.float32)).astype(np.float32)
        return LayerTile(camera, tile, rows, cols, w[lr, lc].astype(np.float32), D, S,
                         view.view_directions[rows, cols].astype(np.float32), shadow)

    def layer_tiles(self, camera: str, desc: str | None = None, tiles=None):
        """Every non-empty :class:`LayerTile` of a camera's layer, in row-major tile order
        (or of the texel ``tiles`` given: a share of the work, as the pipeline splits it)."""
        for tile in progress(self.tiles() if tiles is None else tiles,
                             desc=desc or f"bake {camera}", unit="tile"):
            lt = self.layer_tile(camera, tile)
            if lt is not None:
                yield lt

    # -- fitted maps ----------------------------------------------------------------------------
    def _camera_maps(self, camera: str) -> dict[str, np.ndarray]:
        """The camera's per-pixel fitted maps, ``(H, W, C)`` images (what exists)."""
        out = {}
        for key, channels in FITTED_MAPS.items():
            if self.field.has_map(camera, key):
                img = self.field.read_map(camera, key).astype(np.float64)
                out[key] = img.reshape(img.shape[:2] + (channels,))
        if "albedo" not in out:
            # the response to a uniform white environment of radiance 1: sum_i R_i dOmega_i
            weights = np.repeat(self.basis.solid_angles[None, :, None], 3, axis=2)
            out["albedo"] = relight_field(self.field, camera, weights,
                                          desc=f"albedo {camera}")[0].astype(np.float64)
        return out

    def maps(self) -> dict[str, np.ndarray]:
        """The fitted maps blended over the cameras by weight, ``(H, W[, C])`` each, plus
        ``coverage``; normals renormalised (the mesh's where no camera has fitted ones)."""
        H, W = self.geometry.shape
        total = np.zeros((H, W))
        sums: dict[str, np.ndarray] = {}
        for camera in self.cameras:
            view = self.views[camera]
            rows, cols = np.nonzero(view.weight > 0)
            if len(rows) == 0:
                continue
            taps = view.taps(rows, cols, self.masks[camera])
            w = view.weight[rows, cols].astype(np.float64)
            total[rows, cols] += w
            for key, img in self._camera_maps(camera).items():
                acc = sums.setdefault(key, np.zeros((H, W, img.shape[2])))
                acc[rows, cols] += w[:, None] * taps.sample(img)
        covered = total > 0
        out = {}
        for key, acc in sums.items():
            value = np.where(covered[..., None], acc / np.maximum(total, 1e-30)[..., None], 0.0)
            out[key] = value
        if "normal" in out:
            n = normalize(out["normal"])
            bad = covered & (np.linalg.norm(n, axis=-1) < 0.5)
            n[bad] = self.geometry.normals[bad]
            out["normal"] = n
        else:
            out["normal"] = np.where(covered[..., None], self.geometry.normals, 0.0)
        out = {k: fill_gutter(v, covered, GUTTER) for k, v in out.items()}
        out = {k: (v[..., 0] if v.shape[-1] == 1 else v).astype(np.float32)
               for k, v in out.items()}
        out["coverage"] = covered.astype(np.float32)
        return out


def fill_gutter(image: np.ndarray, covered: np.ndarray, width: int) -> np.ndarray:
    """``image (H, W, C)`` with each empty texel within ``width`` texels of a covered one set
    to its nearest covered texel's value."""
    from scipy.ndimage import distance_transform_edt
    if covered.all() or not covered.any() or width <= 0:
        return image
    distance, (ri, ci) = distance_transform_edt(~covered, return_indices=True)
    fill = (~covered) & (distance <= width)
    out = image.copy()
    out[fill] = image[ri[fill], ci[fill]]
    return out
