"""Texture space: the mesh's UV layout as a grid of texels, the surface point under each texel,
and how each source camera sees it (the paper's section 4.5, "project this image onto a
geometric model of the face").

Texel convention (:mod:`lightstage.texture.tangents`, the asset's): texel ``(row, column)`` of a
``W x H`` texture has its centre at ``uv = ((column + 0.5) / W, 1 - (row + 0.5) / H)``; row 0
is the top of the image.

- :func:`texel_geometry` rasterises the mesh's UV triangles into the texel grid (Embree rays
  cast onto the mesh laid flat in UV, :func:`lightstage.texture.tangents.rasterize_uvs`) and turns each
  covered texel centre into a surface point and an interpolated normal through its
  barycentrics. Texels no triangle covers are empty. It is deterministic: a reader recomputes
  the same table from the published mesh (whose points are float32, as the bake uses them).
- :func:`texel_view` says, for one camera, where each texel lands in the image
  (``camera.project``), whether the camera sees it (in frame, inside the subject mask, not
  occluded: an Embree occlusion ray from the point, offset along the normal, toward the camera
  centre; facing the camera) and how much its observation is worth when cameras are blended
  over their overlap: ``weight = visibility x foreshortening (n . v) x feather``, the feather
  falling to 0 toward the mask's edge and toward grazing view.
- :func:`bilinear_taps` gives the mask-aware bilinear footprint of image positions, which the
  bake (:mod:`lightstage.texture.bake`) uses to resample per-pixel arrays into texels.
- :func:`default_resolution` picks the texture size from the capture: about one texel per
  camera pixel on the face (the median, over the face's pixels, of the texel density that the
  triangle under the pixel needs), rounded up to a multiple of 32 texels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lightstage.core.camera import Camera
from lightstage.field.store import Tile, tile_grid
from lightstage.core.log import get_logger
from lightstage.core.mesh import Mesh
from lightstage.core.raytrace import Tracer
from lightstage.core.sphere import normalize
from lightstage.texture.tangents import rasterize_uvs

log = get_logger(__name__)

#: texels per tile edge: the unit of baking and of per-tile compression
DEFAULT_TILE = 64
#: the mask feather's width as a fraction of the camera image's larger side
FEATHER_FRACTION = 0.02
#: n . v below the first value gets no weight, above the second the full foreshortening
GRAZING_COS = (0.05, 0.25)
#: offset (metres) of a visibility ray's origin along the surface normal
VISIBILITY_EPSILON = 2e-4
#: a texel is in a camera's view where at least this much of its bilinear footprint lies on
#: the subject mask (the mask-aware taps are renormalised over that part)
MIN_FOOTPRINT = 0.5
#: every texel a camera sees keeps at least this blend weight times its foreshortening
#: ``n . v`` (> 0 where it is seen), however grazing or near the mask's edge: the camera's
#: own view then renders from its own observation up to the silhouette, while at other views
#: it is negligible beside a camera that sees the texel well, and fills what no other sees
MIN_WEIGHT = 1e-3
#: and never less than this: the asset stores weights as half floats, whose smallest
#: subnormal is 2^-24, so every held texel stays held when read back
SMALLEST_WEIGHT = 2.0 ** -23
#: smallest and largest texture edge :func:`default_resolution` picks, and its rounding
MIN_RESOLUTION, MAX_RESOLUTION = 64, 8192
#: :func:`default_resolution` gives at least one texel per camera pixel on this fraction of
#: the face each camera sees (texel density varies over the UV layout: 0.5 is the median)
DENSITY_QUANTILE = 0.5
RESOLUTION_STEP = 32


@dataclass
class TexelGeometry:
    """What each texel of a ``width x height`` texture is on the mesh.

    prim:          ``(H, W)`` triangle under the texel centre, -1 where none (empty texel)
    bary:          ``(H, W, 2)`` Embree barycentrics ``(u, v)`` (corner weights ``1 - u - v,
                   u, v``)
    points:        ``(H, W, 3)`` the surface point, stage frame (0 at empty texels)
    normals:       ``(H, W, 3)`` the interpolated unit vertex normal (+Z at empty texels)
    face_normals:  ``(H, W, 3)`` the unit normal of the triangle's plane (offsets rays)
    """

    width: int
    height: int
    prim: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    face_normals: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """``(H, W)`` texels some triangle covers."""
        return self.prim >= 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def tiles(self, tile: int = DEFAULT_TILE) -> list[Tile]:
        """Row-major texel tiles (``Tile.y0:y1`` rows, ``x0:x1`` columns)."""
        return tile_grid(self.height, self.width, tile)


def bake_mesh(mesh: Mesh) -> Mesh:
    """The mesh as the asset stores it (float32 points, UVs and normals): bake with this one so
    that a reader's :func:`texel_geometry` of the published mesh matches the bake's."""
    if mesh.uvs is None:
        raise ValueError(f"mesh {mesh.name!r} has no UVs")
    return Mesh(mesh.vertices.astype(np.float32), mesh.faces, mesh.uvs.astype(np.float32),
                mesh.normals.astype(np.float32), mesh.name)


def texel_geometry(mesh: Mesh, width: int, height: int) -> TexelGeometry:
    """Rasterise ``mesh``'s UV layout into ``width x height`` texels (see the module doc)."""
    hits = rasterize_uvs(mesh, int(width), int(height))
    valid = hits.valid
    prim = np.where(valid, hits.prim, 0)
    points = mesh.interpolate(mesh.vertices, prim, hits.u, hits.v)
    normals = normalize(mesh.interpolate(mesh.normals, prim, hits.u, hits.v))
    face_normals = mesh.face_normals()[prim]
    points[~valid] = 0.0
    normals[~valid] = (0.0, 0.0, 1.0)
    face_normals[~valid] = (0.0, 0.0, 1.0)
    return TexelGeometry(int(width), int(height), np.where(valid, hits.prim, -1).astype(np.int64),
                         np.stack([hits.u, hits.v], axis=-1), points, normals, face_normals)


# -- how a camera sees the texels ------------------------------------------------------------------
@dataclass
class Taps:
    """Mask-aware bilinear footprints of ``m`` image positions: pixel ``rows``, ``cols`` and
    ``weights``, each ``(m, 4)`` (weights summing to 1 over the taps on the mask, 0 elsewhere),
    and ``coverage (m,)``, the fraction of the plain bilinear weight that fell on the mask."""

    rows: np.ndarray
    cols: np.ndarray
    weights: np.ndarray
    coverage: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)

    def take(self, index) -> "Taps":
        return Taps(self.rows[index], self.cols[index], self.weights[index],
                    self.coverage[index])

    def sample(self, image: np.ndarray) -> np.ndarray:
        """Resample a small per-pixel ``image (H, W, ...)`` at the positions: ``(m, ...)``."""
        values = image[self.rows, self.cols]                        # (m, 4, ...)
        w = self.weights.reshape(self.weights.shape + (1,) * (values.ndim - 2))
        return np.sum(values * w, axis=1)


def bilinear_taps(u: np.ndarray, v: np.ndarray, mask: np.ndarray | None,
                  shape: tuple[int, int]) -> Taps:
    """The bilinear footprint of pixel positions ``(u, v)`` (``(m,)`` each, pixel centres at
    integers) in an image of ``shape (H, W)``; taps outside the image or off ``mask (H, W)``
    get no weight and the rest are renormalised (so values from the background never bleed
    into the subject)."""
    H, W = shape
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    x0, y0 = np.floor(u), np.floor(v)
    fx, fy = u - x0, v - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    cols = np.stack([x0, x0 + 1, x0, x0 + 1], axis=1)
    rows = np.stack([y0, y0, y0 + 1, y0 + 1], axis=1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    inside = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
    cols = np.clip(cols, 0, W - 1)
    rows = np.clip(rows, 0, H - 1)
    if mask is not None:
        inside &= np.asarray(mask, dtype=bool)[rows, cols]
    w = np.where(inside, w, 0.0)
    total = w.sum(axis=1)
    weights = w / np.maximum(total, 1e-12)[:, None]
    return Taps(rows, cols, weights.astype(np.float64), total)


def texel_from_uv(uv: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous texel coordinates ``(column, row)`` of ``uv (..., 2)`` (texel centres at
    integers): the inverse of ``uv = ((column + 0.5) / W, 1 - (row + 0.5) / H)``."""
    uv = np.asarray(uv, dtype=np.float64)
    return uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5


def texel_taps(uv: np.ndarray, covered: np.ndarray | None, width: int, height: int) -> Taps:
    """Bilinear lookup of a ``width x height`` texture at ``uv (m, 2)``, over the ``covered``
    texels only (as UsdUVTexture would filter it, minus the empty texels; None: all). The
    renderer's lookup of a hit's texels, and the back-projected bake's model of it."""
    column, row = texel_from_uv(uv, width, height)
    return bilinear_taps(column, row, covered, (height, width))


@dataclass
class TexelView:
    """One camera's view of the texels (``(H, W)`` texel arrays).

    camera:           the source camera
    u, v:             where each texel centre projects (pixel coordinates; 0 where unseen)
    visible:          in frame, on the subject mask, unoccluded and facing the camera
    cos:              ``n . v`` with the texel's interpolated normal (foreshortening)
    weight:           blend weight in [0, 1]: visibility x foreshortening x feather (0 unseen)
    view_directions:  ``(H, W, 3)`` unit vectors from the surface toward the camera
    """

    camera: Camera
    u: np.ndarray
    v: np.ndarray
    visible: np.ndarray
    cos: np.ndarray
    weight: np.ndarray
    view_directions: np.ndarray

    def taps(self, rows: np.ndarray, cols: np.ndarray, mask: np.ndarray | None) -> Taps:
        """The mask-aware bilinear taps of texels ``(rows, cols)`` in the camera's image."""
        return bilinear_taps(self.u[rows, cols], self.v[rows, cols], mask,
                             (self.camera.height, self.camera.width))


def feather_distance(mask: np.ndarray) -> np.ndarray:
    """Per pixel, the distance in pixels to the nearest pixel off the mask (0 off it)."""
    m = np.asarray(mask, dtype=np.uint8)
    padded = np.pad(m, 1)                        # the image border counts as off the mask
    d = cv2.distanceTransform(padded, cv2.DIST_L2, 5)
    return d[1:-1, 1:-1].astype(np.float64)


def smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((np.asarray(x, dtype=np.float64) - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def texel_view(geometry: TexelGeometry, camera: Camera, mask: np.ndarray | None,
               tracer: Tracer, feather_px: float | None = None) -> TexelView:
    """How ``camera`` sees the texels of ``geometry`` (see :class:`TexelView`).

    mask:        ``(H, W)`` subject mask of the camera (None: every pixel)
    tracer:      an Embree scene of the occluders (the mesh itself)
    feather_px:  width in pixels of the weight's fall-off toward the mask's edge (default
                 :data:`FEATHER_FRACTION` of the image's larger side, at least 1)
    """
    shape = geometry.shape
    out_u = np.zeros(shape)
    out_v = np.zeros(shape)
    visible = np.zeros(shape, bool)
    cos = np.zeros(shape)
    weight = np.zeros(shape, np.float32)
    views = np.zeros(shape + (3,))
    rows, cols = np.nonzero(geometry.valid)
    if len(rows) == 0:
        return TexelView(camera, out_u, out_v, visible, cos, weight, views)
    p = geometry.points[rows, cols]
    n = geometry.normals[rows, cols]
    nf = geometry.face_normals[rows, cols]
    u, v, z = camera.project(p)
    d = camera.view_directions(p)
    c = np.sum(n * d, axis=1)                                             # n . v
    H, W = camera.height, camera.width
    ok = (z > 0) & np.isfinite(u) & np.isfinite(v) & (u > -1) & (u < W) & (v > -1) & (v < H)
    ok &= (c > 0) & (np.sum(nf * d, axis=1) > 0)
    u = np.where(ok, u, 0.0)
    v = np.where(ok, v, 0.0)
    taps = bilinear_taps(u, v, mask, (H, W))
    ok &= taps.coverage >= MIN_FOOTPRINT
    # occlusion: from the point (offset along its facing normal) toward the camera's centre
    idx = np.flatnonzero(ok)
    if len(idx):
        origin = p[idx] + VISIBILITY_EPSILON * nf[idx]
        if camera.projection == "orthographic":
            distance = None
        else:
            distance = np.linalg.norm(camera.centre - origin, axis=1) - VISIBILITY_EPSILON
        blocked = tracer.occluded(origin, d[idx], distance)
        ok[idx[blocked]] = False
    if feather_px is None:
        feather_px = max(1.0, FEATHER_FRACTION * max(H, W))
    dist = np.ones((H, W)) * feather_px if mask is None else feather_distance(mask)
    feather = np.clip(bilinear_taps(u, v, None, (H, W)).sample(dist) / feather_px, 0.0, 1.0)
    foreshortening = np.clip(c, 0.0, 1.0)
    w = foreshortening * smoothstep(*GRAZING_COS, c) * feather
    floor = np.maximum(MIN_WEIGHT * foreshortening, SMALLEST_WEIGHT)
    w = np.where(ok, np.maximum(w, floor), 0.0)
    out_u[rows, cols] = u
    out_v[rows, cols] = v
    visible[rows, cols] = ok
    cos[rows, cols] = c
    weight[rows, cols] = w
    views[rows, cols] = d
    return TexelView(camera, out_u, out_v, visible, cos, weight, views)


# -- how many texels -------------------------------------------------------------------------------
def texel_density(mesh: Mesh, camera: Camera, mask: np.ndarray | None = None,
                  tracer: Tracer | None = None, quantile: float | None = None) -> float:
    """Texels per unit of UV that give at least one texel per pixel of ``camera`` on the
    ``quantile`` (default :data:`DENSITY_QUANTILE`) of the surface it sees: over the pixels
    (on ``mask``) whose ray hits the mesh, that quantile of ``sqrt(projected area in pixels /
    UV area)`` of the triangle hit (0 if none is seen)."""
    quantile = DENSITY_QUANTILE if quantile is None else float(quantile)
    tracer = tracer or Tracer([mesh])
    origins, directions = camera.rays()
    hits = tracer.intersect(origins, directions)
    seen = hits.valid if mask is None else hits.valid & np.asarray(mask, bool)
    if not seen.any():
        return 0.0
    prims, counts = np.unique(hits.prim[seen], return_counts=True)
    corners = mesh.vertices[mesh.faces[prims]]                              # (t, 3, 3)
    u, v, _ = camera.project(corners)
    pixel_area = 0.5 * np.abs((u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0])
                              - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0]))
    uv = mesh.uvs[mesh.faces[prims]]
    uv_area = 0.5 * np.abs((uv[:, 1, 0] - uv[:, 0, 0]) * (uv[:, 2, 1] - uv[:, 0, 1])
                           - (uv[:, 2, 0] - uv[:, 0, 0]) * (uv[:, 1, 1] - uv[:, 0, 1]))
    good = uv_area > 1e-14
    if not good.any():
        return 0.0
    density = np.sqrt(pixel_area[good] / uv_area[good])
    # the quantile over pixels: each triangle counts as often as the camera sees it
    order = np.argsort(density)
    cumulative = np.cumsum(counts[good][order])
    return float(density[order][np.searchsorted(cumulative, quantile * cumulative[-1])])


def default_resolution(mesh: Mesh, cameras: list[Camera], masks: list[np.ndarray | None],
                       step: int = RESOLUTION_STEP) -> int:
    """The square texture edge for one texel per camera pixel on the face: the largest
    :func:`texel_density` over the cameras, rounded up to a multiple of ``step`` (between
    :data:`MIN_RESOLUTION` and :data:`MAX_RESOLUTION`)."""
    tracer = Tracer([mesh])
    density = max((texel_density(mesh, c, m, tracer) for c, m in zip(cameras, masks)),
                  default=0.0)
    edge = int(np.ceil(max(density, 1.0) / step)) * step
    edge = int(np.clip(edge, MIN_RESOLUTION, MAX_RESOLUTION))
    log.info("texture resolution %d x %d: %.0f texels per UV unit give one texel per camera "
             "pixel on the face", edge, edge, density)
    return edge
