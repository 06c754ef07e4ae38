"""The renderer: render items (:mod:`lightstage.render.scene`) to an image, as a Hydra render
delegate would.

Rays from the camera are cast with Embree against every mesh. Where a ray hits a face (a mesh
bound to a lightStage field) the hit's UV finds its texels; each source camera's layer of the
asset resynthesises those texels' reflectance functions for the new view and relights them
(:mod:`lightstage.render.shading`: eq. 9 for the specular part, the chroma shift for the
diffuse part), and the layers are blended (section 4.5) with weights that favour the camera
whose view is closest to the new one: ``w_c = coverage_c / (1 - v0_c . vn + eps)``, so at a
capture camera its own layer is reproduced. Other meshes are drawn with their preview diffuse
colour under the lights' irradiance (a simple fallback, no shadows). Relit texels are blended
bilinearly at each hit.

Caches (what "moving the camera does not reload the asset" means): the asset's data and texel
geometry per asset; per layer and lighting, the relit diffuse base (straight from the
compressed coefficients) and the chroma-shift slope of every texel computed so far. A camera
move then costs the rays, the specular resynthesis of the visible texels and the slopes of
newly visible ones; turning the dome costs the lighting caches.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from .. import sphere
from ..basis import LightBasis
from ..camera import Camera
from ..log import get_logger
from ..mesh import Mesh
from ..raytrace import Tracer
from .scene import FaceItem, RenderItems
from .shading import diffuse_terms, light_lookup, shift_factor, specular_splat
from .usdlights import LightRig

log = get_logger(__name__)

#: Keeps the view-dependent blend finite at a capture camera's own view.
BLEND_EPSILON = 1e-6
#: Lighting of the fallback-drawn meshes is evaluated on this grid.
FALLBACK_GRID = (32, 16)


@dataclass
class RenderResult:
    """A frame: scene-linear ``rgb (H, W, 3)``, ``alpha (H, W)`` (1 where a surface is hit),
    ``face (H, W)`` bool (pixels showing a face)."""

    rgb: np.ndarray
    alpha: np.ndarray
    face: np.ndarray
    stats: dict = field(default_factory=dict)


class FaceAsset:
    """A face asset as the renderer keeps it: the texel field, its texel geometry, and the
    per-layer lighting caches."""

    def __init__(self, path):
        from ..texrelight import open_asset
        self.asset = open_asset(path)
        self.basis: LightBasis = self.asset.basis
        self.geometry = self.asset.geometry()
        self.mesh: Mesh = self.asset.mesh()
        W, H = self.asset.texel_resolution
        self.shape = (H, W)
        self.normals = self.asset.image("normal")[..., :3].astype(np.float64)
        n = np.linalg.norm(self.normals, axis=-1, keepdims=True)
        self.normals = np.where(n > 0, self.normals / np.maximum(n, 1e-12), self.geometry.normals)
        self.alpha0 = self.asset.image("alpha0")[..., 0].astype(np.float64)
        self.alpha1 = self.asset.image("alpha1")[..., 0].astype(np.float64)
        self.eta = float(getattr(self.asset.view, "eta", 1.4) or 1.4)
        self.lut = light_lookup(self.basis)
        self._lighting_key = None
        self._base: dict[int, np.ndarray] = {}
        self._slope: dict[int, np.ndarray] = {}
        self._slope_done: dict[int, np.ndarray] = {}

    def set_lighting(self, key, light_map: np.ndarray) -> None:
        """Invalidate the lighting caches when the light map changes."""
        if key == self._lighting_key:
            return
        self._lighting_key = key
        self.light_map = np.asarray(light_map, np.float64)
        self.weights = self.light_map * self.basis.solid_angles[:, None]
        self._base.clear()
        self._slope.clear()
        self._slope_done.clear()

    def base(self, c: int) -> np.ndarray:
        """Layer ``c``'s diffuse part relit at its own view, every texel: ``(H, W, 3)``."""
        if c not in self._base:
            comp = self.asset.layers[c].component("diffuse")
            self._base[c] = comp.relight(self.weights[None])[0].astype(np.float64)
        return self._base[c]

    def slope(self, c: int, rows: np.ndarray, cols: np.ndarray, D: np.ndarray) -> np.ndarray:
        """The chroma-shift slopes of layer ``c`` at texels (computed once per lighting)."""
        if c not in self._slope:
            self._slope[c] = np.zeros(self.shape + (3,))
            self._slope_done[c] = np.zeros(self.shape, bool)
        todo = ~self._slope_done[c][rows, cols]
        if np.any(todo):
            r, q = rows[todo], cols[todo]
            base = np.zeros((1, len(r), 3))
            slope = np.zeros((1, len(r), 3))
            layer_v0 = self.asset.layers[c].view_directions[r, q].astype(np.float64)
            diffuse_terms(np.ascontiguousarray(D[todo], np.float32), self.normals[r, q],
                          layer_v0, self.alpha0[r, q], self.alpha1[r, q],
                          self.basis.directions, self.weights[None], _white(), base, slope)
            self._slope[c][r, q] = slope[0]
            self._slope_done[c][r, q] = True
        return self._slope[c][rows, cols]


def _white():
    from ..skin import WHITE
    return np.asarray(WHITE, np.float64)


class Renderer:
    """Items to images. One renderer keeps its caches across frames."""

    def __init__(self):
        self._faces: dict[str, FaceAsset] = {}
        self._tracer = None
        self._tracer_key = None

    # -- caches --------------------------------------------------------------------------------
    def face(self, item: FaceItem) -> FaceAsset:
        key = item.layer
        if key not in self._faces:
            log.info("loading face asset %s", key)
            self._faces[key] = FaceAsset(key)
        return self._faces[key]

    def _scene(self, items: RenderItems):
        key = items.version.get("geometry")
        if self._tracer is None or key != self._tracer_key:
            meshes, kinds = [], []
            for k, f in enumerate(items.faces):
                fa = self.face(f)
                meshes.append(fa.mesh.transformed(f.world_from_asset))
                kinds.append(("face", k))
            for k, m in enumerate(items.meshes):
                if len(m.mesh.faces):
                    meshes.append(m.mesh)
                    kinds.append(("mesh", k))
            self._tracer = Tracer(meshes) if meshes else None
            self._kinds = kinds
            self._meshes = meshes
            self._tracer_key = key
        return self._tracer

    # -- rendering -----------------------------------------------------------------------------
    def render(self, items: RenderItems, camera: Camera) -> RenderResult:
        H, W = camera.height, camera.width
        rgb = np.zeros((H * W, 3), np.float32)
        alpha = np.zeros(H * W, np.float32)
        face_px = np.zeros(H * W, bool)
        tracer = self._scene(items)
        stats = {"texels": 0}
        if tracer is None:
            return RenderResult(rgb.reshape(H, W, 3), alpha.reshape(H, W), face_px.reshape(H, W), stats)
        origins, dirs = camera.rays()
        hits = tracer.intersect(origins, dirs)
        geom = hits.geom.ravel()
        alpha[geom >= 0] = 1.0
        for g, (kind, k) in enumerate(self._kinds):
            sel = np.flatnonzero(geom == g)
            if not len(sel):
                continue
            prim = hits.prim.ravel()[sel]
            bu, bv = hits.u.ravel()[sel], hits.v.ravel()[sel]
            if kind == "face":
                item = items.faces[k]
                rgb[sel] = self._shade_face(item, items.lights, camera, prim, bu, bv, stats)
                face_px[sel] = True
            else:
                mesh = self._meshes[g]
                n = sphere.normalize(mesh.interpolate(mesh.normals, prim, bu, bv))
                n = np.where((np.sum(n * dirs.reshape(-1, 3)[sel], -1) > 0)[:, None], -n, n)
                rgb[sel] = _fallback(items.meshes[k].color, n, items.lights)
        return RenderResult(rgb.reshape(H, W, 3), alpha.reshape(H, W), face_px.reshape(H, W), stats)

    def _shade_face(self, item: FaceItem, rig: LightRig, camera: Camera, prim, bu, bv, stats):
        fa = self.face(item)
        M = item.world_from_asset
        R = M[:3, :3] / np.cbrt(abs(np.linalg.det(M[:3, :3])))
        # the lighting in the asset's frame: the asset's basis turned into the world
        light_map = _asset_light_map(rig, fa.basis, R)
        fa.set_lighting(_key(light_map), light_map)
        # hit -> uv -> bilinear texel footprint
        uv = fa.mesh.interpolate(fa.mesh.uvs, prim, bu, bv)
        Ht, Wt = fa.shape
        x = uv[:, 0] * Wt - 0.5
        y = (1.0 - uv[:, 1]) * Ht - 0.5
        x0 = np.floor(x).astype(np.int64)
        y0 = np.floor(y).astype(np.int64)
        fx, fy = x - x0, y - y0
        taps_r = np.stack([y0, y0, y0 + 1, y0 + 1], 1).clip(0, Ht - 1)
        taps_c = np.stack([x0, x0 + 1, x0, x0 + 1], 1).clip(0, Wt - 1)
        taps_w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
        flat = taps_r * Wt + taps_c
        need, inverse = np.unique(flat.ravel(), return_inverse=True)
        rows, cols = np.divmod(need, Wt)
        relit, weight = self._texels(fa, M, camera, rows, cols)
        stats["texels"] += len(need)
        tw = taps_w * weight[inverse].reshape(flat.shape)
        total = tw.sum(1, keepdims=True)
        value = np.einsum("pk,pkc->pc", tw, relit[inverse].reshape(flat.shape + (3,)))
        return np.where(total > 0, value / np.maximum(total, 1e-30), 0.0).astype(np.float32)

    def _texels(self, fa: FaceAsset, M, camera: Camera, rows, cols):
        """Relit values ``(m, 3)`` of texels seen from ``camera`` and their total layer
        weight ``(m,)`` (0: no layer has the texel)."""
        R = M[:3, :3] / np.cbrt(abs(np.linalg.det(M[:3, :3])))
        points = fa.geometry.points[rows, cols] @ M[:3, :3].T + M[:3, 3]
        vn = camera.view_directions(points) @ R          # into the asset's frame
        normal = fa.normals[rows, cols]
        total = np.zeros((len(rows), 3))
        wsum = np.zeros(len(rows))
        for c, layer in enumerate(fa.asset.layers):
            cov = layer.weight[rows, cols].astype(np.float64)
            has = cov > 0
            if not np.any(has):
                continue
            r, q = rows[has], cols[has]
            lt = layer.decode(r, q)
            v0 = lt.view_directions.astype(np.float64)
            vnh = vn[has]
            spec = np.zeros((1, len(r), 3))
            specular_splat(np.ascontiguousarray(lt.specular, np.float32),
                           np.ascontiguousarray(lt.shadow, np.bool_), normal[has], v0, vnh,
                           fa.basis.directions, fa.light_map[None], fa.basis.solid_angles,
                           fa.lut, fa.eta, _white(), spec)
            slope = fa.slope(c, r, q, lt.diffuse)
            value = fa.base(c)[r, q] + shift_factor(normal[has], v0, vnh, fa.alpha0[r, q],
                                                     fa.alpha1[r, q])[:, None] * slope + spec[0]
            w = cov[has] / (1.0 - np.sum(v0 * vnh, -1) + BLEND_EPSILON)
            total[has] += w[:, None] * value
            wsum[has] += w
        relit = np.where(wsum[:, None] > 0, total / np.maximum(wsum, 1e-30)[:, None], 0.0)
        return relit, (wsum > 0).astype(np.float64)


def _key(light_map: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(light_map).tobytes()).hexdigest()


def _asset_light_map(rig: LightRig, basis: LightBasis, R: np.ndarray) -> np.ndarray:
    """The rig's light map on ``basis`` whose directions are in a frame turned by ``R``
    relative to the stage (the face asset's placement)."""
    if np.allclose(R, np.eye(3), atol=1e-12):
        return rig.light_map(basis)
    from dataclasses import replace
    turned = LightRig([replace(d, world_from_dome=R.T @ d.world_from_dome) for d in rig.domes],
                      [replace(c, direction=R.T @ c.direction) for c in rig.cones])
    return turned.light_map(basis)


_FALLBACK_BASIS = None


def _fallback(color, normals, rig: LightRig) -> np.ndarray:
    """Lambertian ``color / pi x irradiance(n)`` under the rig (no shadows)."""
    global _FALLBACK_BASIS
    if _FALLBACK_BASIS is None:
        _FALLBACK_BASIS = LightBasis.from_grid(*FALLBACK_GRID)
    b = _FALLBACK_BASIS
    w = rig.light_map(b) * b.solid_angles[:, None]
    irradiance = np.maximum(normals @ b.directions.T, 0.0) @ w
    return (np.asarray(color)[None] / np.pi * irradiance).astype(np.float32)
