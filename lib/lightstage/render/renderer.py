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
geometry per asset; per layer and lighting, the lighting projected onto the compressed bases;
per camera view (the last :data:`VIEW_CACHE` views), the rays' hits, each hit's texel
footprint, the layers' blend shares and the resynthesis operator of the texels a layer
fills in from another camera's view (:mod:`lightstage.render.shading`, kept up to
:data:`OPERATOR_BYTES`). A camera move then costs the rays and one build of the operator of
the visible texels; turning the dome or changing the exposure at an unchanged view costs the
relighting alone: ``k`` multiply-adds per texel from the coefficients and one pass over the
operator.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse

from .. import sphere
from ..basis import LightBasis
from ..camera import Camera
from ..log import get_logger
from ..mesh import Mesh
from ..raytrace import Tracer
from .scene import FaceItem, RenderItems
from .shading import (CHUNK_BYTES, build_operator, light_lookup, relight_operator,
                      relight_resynthesized)
from .usdlights import LightRig

log = get_logger(__name__)

#: Keeps the view-dependent blend finite at a capture camera's own view.
BLEND_EPSILON = 1e-6
#: A layer whose share of a texel's blend is below this is left out there (the others'
#: shares renormalised): at a capture camera the other layers' shares are ~1e-6, and
#: resynthesising them would cost most of a relight for no visible change.
MIN_SHARE = 1e-4
#: Texels seen within this angle of a layer's own camera (cosine) are relit straight from the
#: compressed coefficients: resynthesis for the source view is the identity.
SAME_VIEW_COS = np.cos(1e-3)
#: Lighting of the fallback-drawn meshes is evaluated on this grid.
FALLBACK_GRID = (32, 16)
#: Camera views whose lighting-independent work the renderer keeps (see the module doc).
VIEW_CACHE = 2
#: A layer's resynthesis operator for a view (``3 x texels x lights`` float32, see
#: :mod:`.shading`) is kept for the next lighting when it is at most this size; a larger one
#: is built and applied in chunks each time (the same bits).
OPERATOR_BYTES = 512 << 20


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
        self._projected: dict = {}

    def set_lighting(self, key, light_map: np.ndarray) -> None:
        """Invalidate the lighting caches when the light map changes."""
        if key == self._lighting_key:
            return
        self._lighting_key = key
        self.light_map = np.asarray(light_map, np.float64)
        self.weights = self.light_map * self.basis.solid_angles[:, None]
        self._projected: dict = {}

    def relit_source(self, c: int, which: str, rows, cols) -> np.ndarray:
        """Component ``which`` of layer ``c`` relit at its own view (eq. 4 straight from the
        coefficients: the weights are projected onto each tile's bases once per lighting, then
        ``k`` multiply-adds a texel and channel): ``(m, 3)``."""
        comp = self.asset.layers[c].component(which)
        if comp is None:
            return np.zeros((len(rows), 3))
        key = (c, which)
        if key not in self._projected:
            if hasattr(comp, "project"):
                self._projected[key] = comp.project(self.weights[None].astype(np.float32))
            else:                                   # stored uncompressed
                self._projected[key] = None
        proj = self._projected[key]
        if proj is None:
            return comp.relight(self.weights[None])[0][rows, cols].astype(np.float64)
        P, M = proj
        t = comp.tile_index(rows, cols)
        a = comp.coefficients[rows, cols].astype(np.float64)               # (m, K)
        out = np.empty((len(a), 3))
        for tile in np.unique(t):                  # one (s, K) x (K, 3) product per tile
            sel = t == tile
            out[sel] = a[sel] @ P[tile, :, 0, :].astype(np.float64) + M[tile, 0, :]
        return out


def _white():
    from ..skin import WHITE
    return np.asarray(WHITE, np.float64)


class Renderer:
    """Items to images. One renderer keeps its caches across frames."""

    def __init__(self):
        self._faces: dict[str, FaceAsset] = {}
        self._tracer = None
        self._tracer_key = None
        self._views: OrderedDict = OrderedDict()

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
            self._views.clear()
        return self._tracer

    def _view(self, camera: Camera, tracer) -> dict:
        """The lighting-independent work for ``camera`` (cached): its rays' hits, and per
        render item whatever :meth:`_shade_face` keeps."""
        key = (camera.width, camera.height, camera.projection, camera.K.tobytes(),
               camera.camera_from_world.tobytes(),
               None if camera.distortion is None else camera.distortion.tobytes())
        view = self._views.get(key)
        if view is None:
            origins, dirs = camera.rays()
            view = {"hits": tracer.intersect(origins, dirs), "dirs": dirs, "items": {}}
            self._views[key] = view
            while len(self._views) > VIEW_CACHE:
                self._views.popitem(last=False)
        self._views.move_to_end(key)
        return view

    # -- rendering -----------------------------------------------------------------------------
    def render(self, items: RenderItems, camera: Camera,
               components=("diffuse", "specular"), output: str = "beauty") -> RenderResult:
        """Render ``camera``'s view. ``components``: which parts of the faces' reflectance
        (diffuse, specular); ``output``: ``beauty``, or a fitted map of the faces seen through
        the camera (``normal``, ``albedo``, ``specular_energy``, ``roughness``, ...)."""
        H, W = camera.height, camera.width
        rgb = np.zeros((H * W, 3), np.float32)
        alpha = np.zeros(H * W, np.float32)
        face_px = np.zeros(H * W, bool)
        tracer = self._scene(items)
        stats = {"texels": 0}
        if tracer is None:
            return RenderResult(rgb.reshape(H, W, 3), alpha.reshape(H, W), face_px.reshape(H, W), stats)
        view = self._view(camera, tracer)
        hits, dirs = view["hits"], view["dirs"]
        geom = hits.geom.ravel()
        alpha[geom >= 0] = 1.0
        for g, (kind, k) in enumerate(self._kinds):
            cache = view["items"].setdefault(g, {})
            if "sel" not in cache:
                sel = np.flatnonzero(geom == g)
                cache["sel"] = (sel, hits.prim.ravel()[sel], hits.u.ravel()[sel],
                                hits.v.ravel()[sel])
            sel, prim, bu, bv = cache["sel"]
            if not len(sel):
                continue
            if kind == "face":
                item = items.faces[k]
                if output == "beauty":
                    rgb[sel] = self._shade_face(item, items.lights, camera, prim, bu, bv, stats,
                                                tuple(components), cache)
                else:
                    rgb[sel] = self._map(item, output, prim, bu, bv)
                face_px[sel] = True
            else:
                mesh = self._meshes[g]
                n = sphere.normalize(mesh.interpolate(mesh.normals, prim, bu, bv))
                n = np.where((np.sum(n * dirs.reshape(-1, 3)[sel], -1) > 0)[:, None], -n, n)
                rgb[sel] = _fallback(items.meshes[k].color, n, items.lights)
        return RenderResult(rgb.reshape(H, W, 3), alpha.reshape(H, W), face_px.reshape(H, W), stats)

    def _shade_face(self, item: FaceItem, rig: LightRig, camera: Camera, prim, bu, bv, stats,
                    components=("diffuse", "specular"), cache: dict | None = None):
        cache = {} if cache is None else cache
        fa = self.face(item)
        M = item.world_from_asset
        R = M[:3, :3] / np.cbrt(abs(np.linalg.det(M[:3, :3])))
        # the lighting in the asset's frame: the asset's basis turned into the world
        light_map = _asset_light_map(rig, fa.basis, R)
        fa.set_lighting(_key(light_map), light_map)
        if "footprint" not in cache:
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
            cache["footprint"] = (taps_w, inverse.reshape(flat.shape), rows, cols)
        taps_w, inverse, rows, cols = cache["footprint"]
        relit, weight = self._texels(fa, M, camera, rows, cols, components, cache)
        stats["texels"] += len(rows)
        if "splat" not in cache:
            # hits <- texels: the taps' weights over the texels that have data, normalised
            tw = taps_w * weight[inverse]
            total = tw.sum(1, keepdims=True)
            tw = np.where(total > 0, tw / np.maximum(total, 1e-30), 0.0)
            cache["splat"] = scipy.sparse.csr_matrix(
                (tw.ravel(), (np.repeat(np.arange(len(tw)), 4), inverse.ravel())),
                shape=(len(tw), len(rows)))
        return (cache["splat"] @ relit).astype(np.float32)

    def _map(self, item: FaceItem, key: str, prim, bu, bv) -> np.ndarray:
        """A fitted map of the face at the hits (nearest texel), as RGB."""
        fa = self.face(item)
        uv = fa.mesh.interpolate(fa.mesh.uvs, prim, bu, bv)
        Ht, Wt = fa.shape
        c = np.clip((uv[:, 0] * Wt).astype(np.int64), 0, Wt - 1)
        r = np.clip(((1.0 - uv[:, 1]) * Ht).astype(np.int64), 0, Ht - 1)
        img = fa.asset.image(key)
        values = img[r, c].astype(np.float32)
        if values.shape[1] == 1:
            values = np.repeat(values, 3, axis=1)
        return values[:, :3]

    def _texel_view(self, fa: FaceAsset, M, camera: Camera, rows, cols) -> tuple[list, np.ndarray]:
        """What relighting texels ``(rows, cols)`` seen from ``camera`` needs that does not
        depend on the lighting: per contributing layer its texels, blend shares, which of them
        it sees from its own camera, and the decoded functions of the others; and the total
        blend weight ``(m,)``."""
        R = M[:3, :3] / np.cbrt(abs(np.linalg.det(M[:3, :3])))
        points = fa.geometry.points[rows, cols] @ M[:3, :3].T + M[:3, 3]
        vn = camera.view_directions(points) @ R          # into the asset's frame
        normal = fa.normals[rows, cols]
        layers = fa.asset.layers
        # blend weights of every layer first: those that contribute nothing are skipped
        weights = np.zeros((len(layers), len(rows)))
        views = []
        for c, layer in enumerate(layers):
            cov = layer.weight[rows, cols].astype(np.float64)
            v0 = layer.view_directions[rows, cols].astype(np.float64)
            weights[c] = np.where(cov > 0, cov / (1.0 - np.sum(v0 * vn, -1) + BLEND_EPSILON), 0)
            views.append(v0)
        wsum = weights.sum(0)
        share = weights / np.maximum(wsum, 1e-30)
        share = np.where(share > MIN_SHARE, share, 0.0)
        share /= np.maximum(share.sum(0), 1e-30)
        plan = []
        for c, layer in enumerate(layers):
            has = np.flatnonzero(share[c] > 0)
            if not len(has):
                continue
            r, q = rows[has], cols[has]
            v0, vnh = views[c][has], vn[has]
            same = np.sum(v0 * vnh, -1) > SAME_VIEW_COS      # the layer's own camera
            entry = {"c": c, "has": has, "share": share[c][has, None], "same": same,
                     "rs": r[same], "qs": q[same], "other": None}
            other = ~same
            if np.any(other):
                ro, qo = r[other], q[other]
                v0o, vno, no = v0[other], vnh[other], normal[has][other]
                entry["other"] = (ro, qo, v0o, vno, no)
            plan.append(entry)
        return plan, (wsum > 0).astype(np.float64)

    def _texels(self, fa: FaceAsset, M, camera: Camera, rows, cols, components,
                cache: dict | None = None):
        """Relit values ``(m, 3)`` of texels seen from ``camera`` and whether any layer has
        them ``(m,)``."""
        cache = {} if cache is None else cache
        if "texels" not in cache:
            cache["texels"] = self._texel_view(fa, M, camera, rows, cols)
        plan, has_any = cache["texels"]
        total = np.zeros((len(rows), 3))
        for entry in plan:
            c, same = entry["c"], entry["same"]
            value = np.zeros((len(same), 3))
            if np.any(same):
                for which in components:
                    value[same] += fa.relit_source(c, which, entry["rs"], entry["qs"])
            if entry["other"] is not None:
                ro, qo = entry["other"][:2]
                other = ~same
                value[other] += self._resynthesized(fa, entry, components)
                if "diffuse" in components:          # the base, from the coefficients
                    value[other] += fa.relit_source(c, "diffuse", ro, qo)
            total[entry["has"]] += entry["share"] * value
        return total, has_any


    def _resynthesized(self, fa: FaceAsset, entry: dict, components) -> np.ndarray:
        """A layer's texels seen from a view other than its camera's, relit under the
        asset's lighting without the diffuse base (which comes from the coefficients): the
        chroma shift (eqs. 6-7) and the moved specular lobe (eq. 9), by the view's operator
        (:mod:`.shading`). When the operator fits :data:`OPERATOR_BYTES` it is kept in
        ``entry`` for the next lighting, so that turning the dome or changing the exposure at
        a fixed view costs one pass over it; otherwise the texels are decoded, resynthesised
        and relit in chunks of :data:`~.shading.CHUNK_BYTES` each time (memory bounded).
        ``(m, 3)`` float64."""
        ro, qo, v0o, vno, no = entry["other"]
        layer, n, key = fa.asset.layers[entry["c"]], len(fa.basis), tuple(components)

        def inputs(sl):
            lt = layer.decode(ro[sl], qo[sl])
            return dict(D=lt.diffuse, S=lt.specular, lit=lt.shadow, normal=no[sl], v0=v0o[sl],
                        vn=vno[sl], alpha0=fa.alpha0[ro[sl], qo[sl]],
                        alpha1=fa.alpha1[ro[sl], qo[sl]], basis=fa.basis, eta=fa.eta,
                        lut=fa.lut, s_rgb=_white(), with_base=False, components=components)

        kept = entry.get("operator")
        if (kept is None or kept[0] != key) and 12 * len(ro) * n <= OPERATOR_BYTES:
            kept = entry["operator"] = (key, build_operator(**inputs(slice(None))))
        if kept is not None and kept[0] == key:
            return relight_operator(kept[1], fa.light_map[None])[0]
        out = np.empty((len(ro), 3))
        step = max(1, CHUNK_BYTES // (32 * n))      # decoded functions and their operator
        for a in range(0, len(ro), step):
            sl = slice(a, a + step)
            out[sl] = relight_resynthesized(light_maps=fa.light_map[None], **inputs(sl))[0]
        return out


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
