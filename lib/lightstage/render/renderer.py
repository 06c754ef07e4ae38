"""The renderer: render items (:mod:`lightstage.render.scene`) to an image, as a Hydra render
delegate would.

Rays from the camera are cast with Embree against every mesh. Where a ray hits a face (a mesh
bound to a lightStage field) the hit's UV finds its texels; each source camera's layer of the
asset resynthesises those texels' reflectance functions for the new view and relights them
(:mod:`lightstage.render.shading`: eq. 9 for the specular part, the chroma shift for the
diffuse part), and the layers are blended (section 4.5) with weights that favour the camera
whose view is closest to the new one: ``w_c = coverage_c / (1 - v0_c . vn + eps)``, each
share then lowered by :data:`BLEND_FLOOR` of the texel's largest (a far layer is not
resynthesised for a few percent of the blend), so at a capture camera its own layer is
reproduced. Other meshes are drawn with their preview diffuse
colour under the lights' irradiance (a simple fallback, no shadows). Relit texels are blended
bilinearly at each hit.

Caches (what "moving the camera does not reload the asset" means): the asset's data and texel
geometry per asset; per layer and lighting, the lighting projected onto the compressed
bases and the chroma-shift slopes of the texels computed so far; per layer and tile, the
slope operator of its texels (it depends on neither the view nor the lighting), made once
and kept reduced (:func:`.shading.reduce_operator`: per group of texels a few light
directions, per texel a few coefficients), and the specular lobes of its texels
(:func:`.shading.lobe_samples`: neither view- nor lighting-dependent either; within
:data:`LOBE_BYTES`); per camera view (the last :data:`VIEW_CACHE`
views, within :data:`VIEW_BYTES`), the rays' hits, each hit's texel footprint, the layers'
blend shares and the specular operator on the lighting of the texels a layer fills in from
another camera's view (:func:`.shading.moved_lobes`: the lights each moved lobe lands on,
4 bytes an entry). A camera move then costs the rays and the specular operator of the
visible texels (their kept lobes moved to the view); a dome turn at an unchanged view
costs the relighting alone: ``k`` multiply-adds per texel from the coefficients, a pass
over the specular entries, each slope group's light directions lit once and a few
multiply-adds per texel. An exposure, intensity
or colour change of the whole lighting (a light map that is the last one times a colour)
costs a scale of the view's kept relit texels: relighting is linear in the light map,
channel by channel.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse

from lightstage.asset.texel_field import open_texel_asset
from lightstage.core import sphere
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger, progress
from lightstage.core.mesh import Mesh
from lightstage.core.raytrace import Tracer
from lightstage.core.skin import WHITE
from lightstage.asset.relight_kernel import CodedComponent
from lightstage.render.cache import RenderCache, asset_key
from lightstage.render.scene import FaceItem, RenderItems
from lightstage.render.shading import (
    CHUNK_BYTES, LOBE_CELL_DEGREES, SLOPE_CELL_DEGREES, SLOPE_RANK, LightCells, SlopeBank,
    blend_resynthesized, blend_source, build_slope, entry_sums, light_lookup, reduce_operator,
    lobe_samples, moved_lobes, shift_factor, Lobes, ReducedOperator,
)
from lightstage.render.usdlights import LightRig
from lightstage.texture.space import TexelGeometry, texel_taps

#: The arrays of a :class:`TexelGeometry` the render cache keeps.
GEOMETRY_ARRAYS = ("prim", "bary", "points", "normals", "face_normals")

log = get_logger(__name__)

_WHITE = np.asarray(WHITE, np.float64)
#: Keeps the view-dependent blend finite at a capture camera's own view.
BLEND_EPSILON = 1e-6
#: A layer's share of a texel's blend is lowered by this fraction of the texel's largest
#: share (and left out where that leaves none), the rest renormalised: the weights stay
#: continuous over the surface (no seam), and a layer seen from far off, whose resynthesis
#: costs as much as the near one's for a few percent of the blend, is not resynthesised
#: there. At a capture camera the other layers' shares are ~1e-6; at an orbit view near one
#: camera the far layer's median share was 0.08.
BLEND_FLOOR = 0.15
#: Texels seen within this angle of a layer's own camera (cosine) are relit straight from the
#: compressed coefficients: resynthesis for the source view is the identity.
SAME_VIEW_COS = np.cos(1e-3)
#: Lighting of the fallback-drawn meshes is evaluated on this grid.
FALLBACK_GRID = (32, 16)
#: Camera views whose lighting-independent work the renderer keeps (see the module doc), and
#: the most bytes their specular operators may hold together (older views are dropped first;
#: the current one is always kept).
VIEW_CACHE = 2
VIEW_BYTES = 1 << 30
#: The most bytes a face asset's specular lobes (:meth:`FaceAsset.lobes`, 4 bytes a sample)
#: may hold: both layers of a paper-size asset (some 270,000 texels, 330 samples each) fit.
LOBE_BYTES = 512 << 20
#: The chroma-shift slope operator of a layer's tile (:mod:`.shading`: ``3 x texels x
#: lights`` float32 when built) is built in chunks (memory bounded by a chunk), reduced as it
#: is made (:func:`.shading.reduce_operator`: per group of texels of one compression tile a
#: few light directions, per texel a few coefficients) and kept in that form for every view
#: and lighting.
#: Texels per edge of a group where the asset has no compression tiles (one basis, or raw).
GROUP_TILE = 64


@dataclass
class RenderResult:
    """A frame: scene-linear ``rgb (H, W, 3)``, ``alpha (H, W)`` (1 where a surface is hit),
    ``face (H, W)`` bool (pixels showing a face)."""

    rgb: np.ndarray
    alpha: np.ndarray
    face: np.ndarray
    stats: dict = field(default_factory=dict)


@dataclass
class SlopeChunks:
    """A layer's chroma-shift slope operators as the renderer keeps them: one
    :class:`.shading.SlopeBank` per batch of tiles added, in order.

    position:  ``(H, W)`` int32 each texel's row over the chunks in order (-1: not in it)
    chunks:    the banks
    tiles:     the ``(layer, tile)`` keys in it
    """

    position: np.ndarray
    chunks: list
    tiles: set

    @property
    def version(self) -> int:
        """The tiles in it (what the renderer compares a kept lookup against)."""
        return len(self.tiles)


class FaceAsset:
    """A face asset as the renderer keeps it: the texel field, its texel geometry, and the
    per-layer lighting caches."""

    def __init__(self, path, cache_root=None):
        self.asset = open_texel_asset(path)
        self.basis: LightBasis = self.asset.basis
        if cache_root is not None and _inside(cache_root, self.asset.view.directory):
            raise LightstageError(cache_root, "the render cache may not be inside the asset it "
                                              f"caches ({self.asset.view.directory})")
        #: the render cache of this asset (:mod:`.cache`; None: none)
        self.cache = (None if cache_root is None else
                      RenderCache(cache_root, asset_key(self.asset.source_files(),
                                                        cache_parameters()),
                                  self.asset.view.directory))
        self.mesh: Mesh = self.asset.mesh()
        self.geometry = self._texel_geometry()
        W, H = self.asset.texel_resolution
        self.shape = (H, W)
        self.normals = self.asset.image("normal")[..., :3].astype(np.float64)
        n = np.linalg.norm(self.normals, axis=-1, keepdims=True)
        self.normals = np.where(n > 0, self.normals / np.maximum(n, 1e-12), self.geometry.normals)
        self.alpha0 = self.asset.image("alpha0")[..., 0].astype(np.float64)
        self.alpha1 = self.asset.image("alpha1")[..., 0].astype(np.float64)
        self.eta = float(self.asset.view.eta)       # lightStage:eta, as the analysis chose it
        self._coded: dict = {}
        self._bits: dict = {}
        kept = self._cached("light_table")
        if kept is not None:           # a cached asset: its files read only where needed
            self.lut = kept[0]["lut"]
        else:
            self.lut = _read_layers(self.asset.layers, lambda: light_lookup(self.basis))
            self._keep("light_table", {"lut": self.lut})
        #: the cells the views' specular operators and the slope operators are kept on
        self.lobe_cells = LightCells.of(self.basis, LOBE_CELL_DEGREES)
        self.slope_cells = LightCells.of(self.basis, SLOPE_CELL_DEGREES)
        #: the compression tile edge of the layers' diffuse parts (0: one basis, or raw)
        self.tile = max([self._tile_of_diffuse(c) for c in range(len(self.asset.layers))]
                        + [0])
        self._lighting_key = None
        self._projected: dict = {}
        self._slopes: dict[int, tuple[int, np.ndarray, list]] = {}   # version, slopes, chunks
        self._slope_ops: dict = {}
        self._slope_banks: dict[int, SlopeChunks] = {}
        self._pooled: dict[int, object] = {}
        self._lobes: OrderedDict = OrderedDict()
        self._lobe_bytes = 0

    # -- the render cache (:mod:`.cache`) ---------------------------------------------------
    def _cached(self, name: str):
        """Entry ``name`` of the render cache, ``(arrays, meta)``, or None."""
        return None if self.cache is None else self.cache.load(name)

    def _keep(self, name: str, arrays: dict, meta: dict | None = None) -> None:
        if self.cache is not None:
            self.cache.save(name, arrays, meta)

    def _texel_geometry(self) -> TexelGeometry:
        """The asset's texel geometry (:meth:`.TexelAsset.geometry`), from the render cache
        when it holds it."""
        kept = self._cached("texel_geometry")
        if kept is not None:
            arrays, meta = kept
            return TexelGeometry(int(meta["width"]), int(meta["height"]),
                                 **{k: arrays[k] for k in GEOMETRY_ARRAYS})
        geometry = self.asset.geometry()
        self._keep("texel_geometry", {k: getattr(geometry, k) for k in GEOMETRY_ARRAYS},
                   {"width": geometry.width, "height": geometry.height})
        return geometry

    def coded(self, c: int, which: str):
        """Layer ``c``'s component ``which`` as the relight kernels read it
        (:meth:`lightstage.asset.texel_field.TexelLayer.coded`; None: absent, or stored
        uncompressed), from the render cache when it holds it."""
        key = (c, which)
        if key not in self._coded:
            layer = self.asset.layers[c]
            if not layer.has_component(which) or self.asset.compression == "none":
                self._coded[key] = None
            else:
                kept = self._cached(f"layer{c}/coded_{which}")
                if kept is not None:
                    self._coded[key] = CodedComponent.from_arrays(*kept)
                else:
                    coded = layer.coded(which)
                    if coded is not None:
                        self._keep(f"layer{c}/coded_{which}", *coded.arrays())
                    self._coded[key] = coded
        return self._coded[key]

    def shadow_bits(self, c: int):
        """Layer ``c``'s packed shadow maps (:attr:`.TexelLayer.shadow_bits`; None: not
        stored), from the render cache when it holds them."""
        if c not in self._bits:
            layer = self.asset.layers[c]
            kept = self._cached(f"layer{c}/shadow_bits") if layer.has_shadow_bits() else None
            if kept is not None:
                self._bits[c] = kept[0]["bits"]
            else:
                bits = layer.shadow_bits
                if bits is not None:
                    self._keep(f"layer{c}/shadow_bits", {"bits": bits})
                self._bits[c] = bits
        return self._bits[c]

    def _tile_of_diffuse(self, c: int) -> int:
        """The compression tile edge of layer ``c``'s diffuse part (0: one basis, or raw)."""
        coded = self.coded(c, "diffuse")
        if coded is not None:
            return int(coded.tile)
        return int(getattr(self.asset.layers[c].component("diffuse"), "tile", 0) or 0)

    def set_lighting(self, key, light_map: np.ndarray) -> None:
        """Invalidate the lighting caches when the light map changes."""
        if key == self._lighting_key:
            return
        self._lighting_key = key
        self.light_map = np.asarray(light_map, np.float64)
        self.weights = self.light_map * self.basis.solid_angles[:, None]
        self.lobe_light_map = self.lobe_cells.light_map(self.light_map)
        self.slope_light_map = self.slope_cells.light_map(self.light_map)
        self._projected: dict = {}
        self._slopes.clear()

    def slopes(self, c: int) -> np.ndarray:
        """Layer ``c``'s chroma-shift slopes under this lighting (:mod:`.shading`: they do
        not depend on the view, so a camera move reuses them) at the texels of its
        :meth:`slope_bank`, in the bank's order: ``(T, 3)``; each of its chunks relit once
        per lighting (a chunk added since, alone)."""
        bank = self.slope_bank(c)
        known = self._slopes.get(c)
        if known is None or known[0] != bank.version:
            parts = [] if known is None else known[2]
            parts = parts + [chunk.relight(self.slope_light_map)
                             for chunk in bank.chunks[len(parts):]]
            joined = np.concatenate(parts) if parts else np.zeros((0, 3))
            known = (bank.version, joined, parts)
            self._slopes[c] = known
        return known[1]

    def tile_order(self) -> tuple[np.ndarray, np.ndarray]:
        """``(rank, texel_of_rank)``, both ``(H W,)`` int64: each texel's (row-major flat
        index's) rank when texels are ordered by compression tile (:meth:`tile_window`'s
        numbering) and row-major within a tile, and its inverse; made once."""
        if getattr(self, "_tile_order", None) is None:
            H, W = self.shape
            flat = np.arange(H * W, dtype=np.int64)
            r, c = np.divmod(flat, W)
            edge = self.tile or GROUP_TILE
            texel_of_rank = np.lexsort((flat, (r // edge) * (-(-W // edge)) + c // edge))
            rank = np.empty(H * W, np.int64)
            rank[texel_of_rank] = flat
            self._tile_order = (rank, texel_of_rank.astype(np.int64))
        return self._tile_order

    def tile_window(self, tile: int) -> tuple[int, int, int]:
        """``(row, column, edge)`` of ``tile``'s first texel and its edge: the compression
        tile (or :data:`GROUP_TILE` block), row-major over the texture (:func:`_tile_of`)."""
        edge = self.tile or GROUP_TILE
        per_row = -(-self.shape[1] // edge)
        return (tile // per_row) * edge, (tile % per_row) * edge, edge

    def slope_operator(self, c: int, tile: int):
        """Layer ``c``'s chroma-shift slope operator (:func:`.shading.chroma_slope_operator`:
        independent of the view and the lighting) on the texels it has in ``tile`` (the
        compression tile, or :data:`GROUP_TILE` block), on the cells of :attr:`slope_cells`
        from the diffuse samples pooled onto them (:meth:`pooled_diffuse`), made once in
        chunks and kept reduced (:func:`.shading.reduce_operator`, at most
        :data:`.shading.SLOPE_RANK` directions a group):
        ``(rows, cols, [(slice, ReducedOperator)])``."""
        key = (c, tile)
        kept = None if key in self._slope_ops else self._cached(f"slopes/{c}_{tile}")
        if kept is not None:
            arrays, meta = kept
            ops = [(slice(a, b), ReducedOperator.from_arrays(
                {k: arrays[f"{k}{i}"] for k in ("U", "groups", "V")}, {"error": e}))
                for i, (a, b, e) in enumerate(meta["chunks"])]
            self._slope_ops[key] = (arrays["rows"], arrays["cols"], ops)
        if key not in self._slope_ops:
            layer = self.asset.layers[c]
            r0, c0, edge = self.tile_window(tile)
            rr, cc = np.nonzero(layer.weight[r0:r0 + edge, c0:c0 + edge] > 0)
            rows, cols = rr + r0, cc + c0
            v0 = layer.view_directions[rows, cols].astype(np.float64)
            pooled = self.pooled_diffuse(c)
            step = max(1, CHUNK_BYTES // (24 * len(self.slope_cells)))
            ops = []
            for sl, groups in _grouped_chunks(np.zeros(len(rows), np.int64), step):
                r, q = rows[sl], cols[sl]
                D = np.asarray(pooled.decode(r, q), np.float32)
                G = build_slope(D, self.normals[r, q], v0[sl], self.alpha0[r, q],
                                self.alpha1[r, q], self.slope_cells.basis, WHITE)
                ops.append((sl, reduce_operator(G, groups, SLOPE_RANK)))
            self._slope_ops[key] = (rows, cols, ops)
            arrays, chunks = {"rows": rows, "cols": cols}, []
            for i, (sl, op) in enumerate(ops):
                a, m = op.arrays()
                arrays.update({f"{k}{i}": v for k, v in a.items()})
                chunks.append((sl.start, sl.stop, m["error"]))
            self._keep(f"slopes/{c}_{tile}", arrays, {"chunks": chunks})
        return self._slope_ops[key]

    def pooled_diffuse(self, c: int):
        """Layer ``c``'s diffuse component pooled onto :attr:`slope_cells` (each cell's mean
        over its lights: :meth:`.compress.Component.pooled`), made once."""
        if c not in self._pooled:
            cells = self.slope_cells
            self._pooled[c] = self.asset.layers[c].component("diffuse").pooled(
                cells.cell, cells.weight, len(cells))
        return self._pooled[c]

    def slope_bank(self, c: int) -> "SlopeChunks":
        """Every slope operator of layer ``c`` made so far, in :class:`SlopeChunks`: the
        tiles' operators gathered into a :class:`.shading.SlopeBank` per batch of tiles
        added (each relit in one pass per lighting), so adding tiles copies only theirs;
        its ``version`` counts the tiles."""
        keys = sorted(k for k in self._slope_ops if k[0] == c)
        bank = self._slope_banks.get(c)
        if bank is None:
            bank = SlopeChunks(np.full(self.shape, -1, np.int32), [], set())
        if bank.version != len(keys):
            new = [k for k in keys if k not in bank.tiles]
            parts = []
            for key in new:
                rows, cols, ops = self._slope_ops[key]
                parts.extend((rows[sl], cols[sl], op) for sl, op in ops)
            chunk = SlopeBank.of(parts, None)
            position = bank.position.copy()
            offset = sum(len(b.rows) for b in bank.chunks)
            position[chunk.rows, chunk.cols] = offset + np.arange(len(chunk.rows),
                                                                  dtype=np.int32)
            bank = SlopeChunks(position, bank.chunks + [chunk], bank.tiles | set(new))
            self._slope_banks[c] = bank
        return bank

    def lobes(self, c: int, tile: int, rows, cols) -> tuple:
        """The specular lobes (:func:`.shading.lobe_samples`, folded: each sample over its
        own view's terms of eq. 9; they depend on neither the new view nor the lighting) of
        layer ``c``'s texels ``(rows, cols)`` in ``tile`` (:meth:`tile_window`):
        ``(samples, rows into them)``. A
        tile's are made once, from all its texels the layer has (decoded in one product),
        and kept while the asset's lobes stay within :data:`LOBE_BYTES` (the tiles used
        least recently dropped first)."""
        key = (c, tile)
        kept = self._lobes.get(key)
        if kept is None:
            cached = self._cached(f"lobes/{c}_{tile}")
            if cached is not None:
                arrays, meta = cached
                kept = (int(meta["r0"]), int(meta["c0"]), arrays["place"],
                        Lobes.from_arrays(arrays, meta))
                self._hold_lobes(key, kept)
        if kept is None:
            layer = self.asset.layers[c]
            r0, c0, edge = self.tile_window(tile)
            held = layer.weight[r0:r0 + edge, c0:c0 + edge] > 0
            rr, cc = np.nonzero(held)
            place = np.full(held.shape, -1, np.int64)
            place[rr, cc] = np.arange(len(rr))
            held_rows, held_cols = rr + r0, cc + c0
            S, _ = layer.decode_specular(held_rows, held_cols, packed=True)
            kept = (r0, c0, place, lobe_samples(
                S, self.basis.solid_angles, normal=self.normals[held_rows, held_cols],
                v0=layer.view_directions[held_rows, held_cols],
                directions=self.basis.directions, eta=self.eta))
            arrays, meta = kept[3].arrays()
            self._keep(f"lobes/{c}_{tile}", {**arrays, "place": place},
                       {**meta, "r0": int(r0), "c0": int(c0)})
            self._hold_lobes(key, kept)
        self._lobes.move_to_end(key)
        r0, c0, place, samples = kept
        at = place[np.asarray(rows) - r0, np.asarray(cols) - c0]
        if np.any(at < 0):
            raise LightstageError(f"texels asked of layer {c}'s lobes that it does not hold")
        return samples, at

    def fill_cache(self, desc: str = "render cache") -> dict:
        """Make every entry of the render cache the renderer may ask of this asset (each
        layer's codes and shadow maps, and every tile it holds texels in: its lobes and slope
        operator), so that no later view makes any: what a pipeline runs once after publishing,
        before a farm's processes (each would otherwise fill the tiles its view sees). Returns
        ``{"entries": made, "kept": already there}``."""
        if self.cache is None:
            raise LightstageError(self.asset.path, "no render cache to fill")
        hits, misses = self.cache.hits, self.cache.misses
        edge = self.tile or GROUP_TILE
        H, W = self.shape
        jobs = []
        for c, layer in enumerate(self.asset.layers):
            for which in ("diffuse", "specular"):
                self.coded(c, which)
            self.shadow_bits(c)
            if self.cache.failed:               # before the tiles' work, not after it
                raise LightstageError(self.cache.root, "the render cache cannot be written "
                                                       "there (see the warning above)")
            for tile in range(-(-H // edge) * -(-W // edge)):
                r0, c0, e = self.tile_window(tile)
                if np.any(layer.weight[r0:r0 + e, c0:c0 + e] > 0):
                    jobs.append((c, tile))
        for c, tile in progress(jobs, desc=desc, unit="tile"):
            r0, c0, e = self.tile_window(tile)
            rr, cc = np.nonzero(self.asset.layers[c].weight[r0:r0 + e, c0:c0 + e] > 0)
            self.lobes(c, tile, rr + r0, cc + c0)
            kept = self._lobes.pop((c, tile), None)  # written; not kept in this process
            self._lobe_bytes -= 0 if kept is None else _lobe_bytes(kept)
            self.slope_operator(c, tile)
            self._slope_ops.pop((c, tile), None)
        return {"entries": self.cache.misses - misses, "kept": self.cache.hits - hits}

    def _hold_lobes(self, key, kept) -> None:
        """Keep a tile's lobes, within :data:`LOBE_BYTES` (the least recently used dropped)."""
        self._lobes[key] = kept
        self._lobe_bytes += _lobe_bytes(kept)
        while self._lobe_bytes > LOBE_BYTES and len(self._lobes) > 1:
            _, old = self._lobes.popitem(last=False)
            self._lobe_bytes -= _lobe_bytes(old)

    def relit_source(self, c: int, which: str, rows, cols) -> np.ndarray:
        """Component ``which`` of layer ``c`` relit at its own view (eq. 4 straight from the
        coefficients: the weights lit onto each tile's bases once per lighting, then ``k``
        multiply-adds a texel and channel from its 8-bit codes, both cores:
        :mod:`lightstage.asset.relight_kernel`): ``(m, 3)`` float32."""
        layer = self.asset.layers[c]
        if not layer.has_component(which):
            return np.zeros((len(rows), 3), np.float32)
        key = (c, which)
        coded = self.coded(c, which)
        if key not in self._projected:
            self._projected[key] = (None if coded is None
                                    else coded.lit(self.weights[None].astype(np.float32)))
        lit = self._projected[key]
        if lit is None:                             # stored uncompressed
            comp = layer.component(which)
            return np.ascontiguousarray(comp.relight(self.weights[None])[0][rows, cols],
                                        np.float32)
        return coded.relight(lit, rows, cols)[0]


@contextmanager
def _naming_face(item: FaceItem):
    """An error reading a face's asset names the face's prim as well as the file."""
    try:
        yield
    except LightstageError as e:
        if item.mesh_path in str(e.problem):
            raise
        raise LightstageError(e.path, f"face {item.mesh_path}: {e.problem}") from None


class Renderer:
    """Items to images. One renderer keeps its caches across frames.

    cache:  the render cache's folder (:mod:`.cache`: what the faces' assets give that
            depends on neither the view nor the lighting, kept between processes;
            :func:`.cache.default_root` is where the command-line tools keep it); None:
            none, everything made in this process
    """

    def __init__(self, cache=None):
        self.cache_root = None if cache is None else Path(cache)
        self._faces: dict[str, FaceAsset] = {}
        self._tracer = None
        self._tracer_key = None
        self._views: OrderedDict = OrderedDict()

    # -- caches --------------------------------------------------------------------------------
    def face(self, item: FaceItem) -> FaceAsset:
        key = item.layer
        if key not in self._faces:
            log.info("loading face asset %s", key)
            with _naming_face(item):
                self._faces[key] = FaceAsset(key, self.cache_root)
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
        self._views.move_to_end(key)
        while len(self._views) > 1 and (len(self._views) > VIEW_CACHE
                                        or sum(map(_kept_bytes, self._views.values())) > VIEW_BYTES):
            self._views.popitem(last=False)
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
                with _naming_face(item):
                    if output == "beauty":
                        rgb[sel] = self._shade_face(item, items.lights, camera, prim, bu, bv,
                                                    stats, tuple(components), cache)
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
            taps = texel_taps(uv, None, Wt, Ht)
            taps_r, taps_c, taps_w = taps.rows, taps.cols, taps.weights
            # the texels the taps reach, each once, grouped by compression tile (for the
            # decoding and the operators' groups) and row-major within a tile: marked at
            # their rank in that order (no sort of the taps)
            rank, texel_of_rank = fa.tile_order()
            key = rank[taps_r * Wt + taps_c]
            marked = np.zeros(Ht * Wt, bool)
            marked[key.ravel()] = True
            need = np.flatnonzero(marked)
            place = np.empty(Ht * Wt, np.int64)
            place[need] = np.arange(len(need))
            rows, cols = np.divmod(texel_of_rank[need], Wt)
            cache["footprint"] = (taps_w, place[key], rows, cols)
        taps_w, inverse, rows, cols = cache["footprint"]
        relit, weight = self._relit(fa, M, camera, rows, cols, components, cache, light_map)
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
        share = np.maximum(share - BLEND_FLOOR * share.max(0), 0.0)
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
                entry["shift"] = shift_factor(no, v0o, vno, fa.alpha0[ro, qo],
                                              fa.alpha1[ro, qo])[:, None]
            plan.append(entry)
        return plan, (wsum > 0).astype(np.float64)

    def _relit(self, fa: FaceAsset, M, camera: Camera, rows, cols, components, cache: dict,
               light_map: np.ndarray):
        """:meth:`_texels` under ``light_map``, kept in ``cache`` with the light map they were
        relit under: relighting is linear in the light map channel by channel, so under a
        light map that is that one times a colour (an exposure, intensity or colour change of
        the whole lighting) the kept values are scaled (:func:`_channel_scale`)."""
        kept = cache.get("relit")
        if kept is not None and kept[0] == components:
            scale = _channel_scale(kept[1], light_map)
            if scale is not None:
                return kept[2] * scale, kept[3]
        relit, weight = self._texels(fa, M, camera, rows, cols, components, cache)
        cache["relit"] = (components, light_map, relit, weight)
        return relit, weight

    def _texels(self, fa: FaceAsset, M, camera: Camera, rows, cols, components,
                cache: dict | None = None):
        """Relit values ``(m, 3)`` of texels seen from ``camera`` and whether any layer has
        them ``(m,)``."""
        cache = {} if cache is None else cache
        if "texels" not in cache:
            cache["texels"] = self._texel_view(fa, M, camera, rows, cols)
        plan, has_any = cache["texels"]
        total = np.zeros((len(rows), 3))
        use_d, use_s = "diffuse" in components, "specular" in components
        for entry in plan if use_d or use_s else ():
            c, same, has, share = entry["c"], entry["same"], entry["has"], entry["share"][:, 0]
            if "own" not in entry:                   # each kind's place in the entry's texels
                entry["own"] = (has[same], share[same]) if len(entry["rs"]) else None
                entry["moved"] = (has[~same], share[~same]) if entry["other"] is not None else None
            if entry["own"] is not None:             # seen from its own camera: eq. 4
                d = fa.relit_source(c, "diffuse", entry["rs"], entry["qs"]) if use_d else None
                sp = fa.relit_source(c, "specular", entry["rs"], entry["qs"]) if use_s else None
                blend_source(total, *entry["own"], sp if d is None else d,
                             d if sp is None else sp, use_d, use_s)
            if entry["moved"] is not None:           # from another view: resynthesised
                ro, qo = entry["other"][:2]
                sp = self._specular(fa, entry) if use_s else None
                base = fa.relit_source(c, "diffuse", ro, qo) if use_d else sp
                slopes, at = self._slope(fa, entry) if use_d else (np.zeros((1, 3)), None)
                blend_resynthesized(total, *entry["moved"], base, base if sp is None else sp,
                                    _WHITE, entry["shift"][:, 0], slopes,
                                    np.zeros(len(ro), np.int32) if at is None else at,
                                    use_d, use_s)
        return total, has_any

    def _specular(self, fa: FaceAsset, entry: dict) -> np.ndarray:
        """The specular part by the view's operator (:func:`.shading.moved_lobes`: the
        texels' lobes, kept per tile by :meth:`FaceAsset.lobes`, moved to the view, their
        entries on the merged cells of :class:`.shading.LightCells`, relit by the cells'
        mean radiance), made per compression tile and kept in ``entry`` for the next
        lighting (a dome turn then costs one pass over the entries)."""
        if "specular_op" not in entry:
            ro, qo, v0o, vno, no = entry["other"]
            c = entry["c"]
            bits = fa.shadow_bits(c)
            ops = []
            for sl, tile in _tile_runs(_tile_of(fa, ro, qo)):
                samples, rows = fa.lobes(c, tile, ro[sl], qo[sl])
                ops.append((sl, moved_lobes(samples, rows,
                                            None if bits is None else bits[ro[sl], qo[sl]],
                                            no[sl], v0o[sl], vno[sl], fa.basis, fa.eta,
                                            fa.lut, fa.lobe_cells)))
            entry["specular_op"] = ops
        out = np.empty((len(entry["other"][0]), 3), np.float32)
        for sl, op in entry["specular_op"]:
            entry_sums(op, fa.lobe_light_map, out[sl])
        return out

    def _slope(self, fa: FaceAsset, entry: dict) -> tuple[np.ndarray, np.ndarray]:
        """The chroma-shift slopes of the layer's bank under the asset's lighting, relit once
        per lighting (:meth:`FaceAsset.slopes`: they do not depend on the view), and the
        places of the entry's texels in it ``(m,)``; the slope operators of tiles not in the
        bank yet are made first (once: :meth:`FaceAsset.slope_operator`). The places are
        kept in ``entry`` while the bank stands."""
        c, (ro, qo) = entry["c"], entry["other"][:2]
        bank = fa.slope_bank(c)
        if entry.get("slope_at", (None,))[0] != bank.version:
            at = bank.position[ro, qo]
            missing = at < 0
            if np.any(missing):
                for tile in np.unique(_tile_of(fa, ro[missing], qo[missing])):
                    fa.slope_operator(c, int(tile))
                bank = fa.slope_bank(c)
                at = bank.position[ro, qo]
            entry["slope_at"] = (bank.version, np.ascontiguousarray(at, np.int32))
        return fa.slopes(c), entry["slope_at"][1]


#: The modules whose code makes what the render cache keeps (:func:`cache_parameters`).
CACHED_BY = ("lightstage.render.renderer", "lightstage.render.shading",
             "lightstage.asset.relight_kernel", "lightstage.asset.texel_field",
             "lightstage.texture.compress", "lightstage.texture.space", "lightstage.core.brdf_jit",
             "lightstage.core.basis", "lightstage.core.mesh")


def cache_parameters() -> dict:
    """What the render cache's entries depend on besides the asset's files
    (:func:`.cache.asset_key`): the sha256 of the code of :data:`CACHED_BY` (any change to
    it, constants included, gives new entries) and numpy's version (its products)."""
    import importlib
    import inspect
    h = hashlib.sha256()
    for name in CACHED_BY:
        h.update(inspect.getsource(importlib.import_module(name)).encode())
    return {"code": h.hexdigest(), "numpy": np.__version__}


#: Threads that read an asset's layer files at once (OpenImageIO's decoding and zlib let
#: go of the GIL: two threads halve the reading of a paper-size asset's coefficients).
READ_THREADS = 4


def _read_layers(layers, also):
    """Read what the renderer needs of every layer (its components, shadow maps, view
    directions and weights, each kept by the layer) on :data:`READ_THREADS` threads, while
    ``also()`` runs on this one; returns what ``also`` returns. A file's error is raised
    as it would be read alone."""
    from concurrent.futures import ThreadPoolExecutor
    jobs = [(layer, what) for layer in layers
            for what in ("diffuse", "specular", "shadow_bits", "view_directions", "weight")]

    def read(job):
        layer, what = job
        return layer.component(what) if what in ("diffuse", "specular") else getattr(layer, what)

    with ThreadPoolExecutor(min(READ_THREADS, max(1, len(jobs)))) as pool:
        pending = [pool.submit(read, job) for job in jobs]
        out = also()
        for f in pending:
            f.result()
    return out


def _inside(path, folder) -> bool:
    """Whether ``path`` is ``folder`` or lies under it (paths resolved)."""
    p, f = Path(path).resolve(), Path(folder).resolve()
    return p == f or f in p.parents


def _kept_bytes(view: dict) -> int:
    """The bytes a kept view's specular operators hold."""
    return sum(op.nbytes for cache in view["items"].values()
               for entry in cache.get("texels", ([],))[0]
               for _, op in entry.get("specular_op", ()))


def _tile_of(fa: FaceAsset, rows, cols) -> np.ndarray:
    """The group (compression tile, or :data:`GROUP_TILE` block) of each texel."""
    tile = fa.tile or GROUP_TILE
    return (rows // tile) * (-(-fa.shape[1] // tile)) + cols // tile


def _lobe_bytes(kept: tuple) -> int:
    """The bytes of a tile's kept lobes (:meth:`FaceAsset.lobes`): the samples and the map."""
    return kept[3].nbytes + kept[2].nbytes


def _tile_runs(tiles: np.ndarray):
    """``(slice, tile)`` of each run of equal ``tiles`` (texels grouped by tile, in order)."""
    if not len(tiles):
        return
    cuts = np.flatnonzero(np.diff(tiles)) + 1
    bounds = np.concatenate([[0], cuts, [len(tiles)]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        yield slice(int(a), int(b)), int(tiles[a])


def _grouped_chunks(tiles: np.ndarray, step: int):
    """Chunks ``(slice, groups)`` of ``range(len(tiles))``: consecutive runs of one tile (a
    run longer than ``step`` split into pieces of at most ``step``), gathered while a chunk
    holds at most ``step`` items; ``groups``: the runs as ``(start, stop)`` in the chunk."""
    runs = []
    for sl, _ in _tile_runs(np.asarray(tiles)):
        runs.extend((x, min(x + step, sl.stop)) for x in range(sl.start, sl.stop, step))
    chunks, current = [], []
    for a, b in runs:
        if current and b - current[0][0] > step:
            chunks.append(current)
            current = []
        current.append((a, b))
    if current:
        chunks.append(current)
    return [(slice(c[0][0], c[-1][1]), [(a - c[0][0], b - c[0][0]) for a, b in c])
            for c in chunks]


#: How far (relative to a channel's largest value) a light map may be from a multiple of
#: another for :func:`_channel_scale` to call it one: the rounding of a float64 light map.
SCALE_TOLERANCE = 1e-9


def _channel_scale(base: np.ndarray, light_map: np.ndarray) -> np.ndarray | None:
    """``k (3,)`` such that ``light_map = base * k`` channel by channel (within
    :data:`SCALE_TOLERANCE`), or None if it is not such a multiple (or ``base`` has a
    channel that is 0 where ``light_map``'s is not)."""
    base = np.asarray(base, np.float64)
    lm = np.asarray(light_map, np.float64)
    if base.shape != lm.shape:
        return None
    norm = np.einsum("lc,lc->c", base, base)
    k = np.einsum("lc,lc->c", base, lm) / np.where(norm > 0, norm, 1.0)
    top = np.abs(lm).max(0)
    if np.any(np.abs(lm - base * k).max(0) > SCALE_TOLERANCE * np.maximum(top, 1e-300)):
        return None
    return k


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
