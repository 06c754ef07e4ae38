"""A published asset's texel field: reading it, decoding it, relighting it in texture space.

:func:`open_texel_asset` reads a published asset (:func:`lightstage.asset.read.open_asset_view`)
into a :class:`TexelAsset`: the light basis, the fitted maps, the mesh and its texel geometry
(recomputed from the published mesh with :func:`lightstage.texture.space.texel_geometry`, which is
deterministic: the bake used the same float32 mesh), and one :class:`TexelLayer` per source
camera (or one for a field published without layers). A layer decodes its texels
(:meth:`TexelLayer.decode_tile`: ``D``, ``S``, ``v0``, shadows and weight, as a
:class:`lightstage.texture.bake.LayerTile`, what view synthesis works on) and relights straight from
its coefficients (:meth:`TexelLayer.relight`, see :mod:`lightstage.texture.compress`).

:meth:`TexelAsset.relight` is the lookdev texture of ``lightstage relight ASSET.usd``: every
layer relit by eq. 4 and the layers blended by their coverage weights,
``L = sum_c w_c L_c / sum_c w_c`` (section 4.5). :func:`relight_baked` does the same from the
uncompressed bake of a field, the reference the compressed asset is measured against.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lightstage.asset import read
from lightstage.asset.relight_kernel import CodedComponent, relight_layer
from lightstage.texture.bake import WHITE, Baker, LayerTile
from lightstage.texture.compress import Blend, Component, blend, unpack_shadow_bits
from lightstage.core.basis import pool_cells
from lightstage.core.errors import AssetError, LightstageError
from lightstage.field.store import Tile, tile_grid
from lightstage.relight.weighted_sum import relight_functions
from lightstage.relight.lighting import Relightable
from lightstage.texture.space import TexelGeometry, texel_geometry

#: the view name of the relit texture (``lightstage relight ASSET.usd`` writes OUT.exr)
TEXTURE_VIEW = "texture"


class RawComponent:
    """A component stored uncompressed (method ``none``): the coefficient image holds the
    functions, light ``i``'s channels ``C i .. C i + C - 1``."""

    def __init__(self, coefficients: np.ndarray, n: int, colour=None):
        H, W, K = coefficients.shape
        if K % n:
            raise ValueError(f"{K} channels do not hold functions over {n} lights")
        self.functions = coefficients.reshape(H, W, n, K // n)
        self.colour = colour

    def decode(self, rows, cols, out=None) -> np.ndarray:
        """The stored functions of texels ``(rows, cols)`` (``out`` is not needed: they are
        read, not reconstructed)."""
        return self.functions[rows, cols]

    def pooled(self, cell: np.ndarray, weight: np.ndarray, n_cells: int) -> "RawComponent":
        """The functions summed over cells of the lights with weights (as
        :meth:`lightstage.texture.compress.Component.pooled`)."""
        H, W, n, C = self.functions.shape
        out = pool_cells(self.functions, cell, weight, n_cells, axis=2)
        return RawComponent(out.reshape(H, W, n_cells * C), n_cells, self.colour)

    def relight(self, weights: np.ndarray) -> np.ndarray:
        f = self.functions
        if f.shape[-1] == 1:
            f = f * (np.ones(3) if self.colour is None else self.colour).astype(np.float32)
        return relight_functions(f, weights)


class TexelLayer:
    """One source camera's layer of a published asset (read lazily, then kept).

    name:         the layer prim's name (``field`` for an asset published without layers)
    camera_name:  the source camera's name; ``camera`` its model (None if unknown)
    """

    def __init__(self, asset: "TexelAsset", view: read.LayerView | None):
        self.asset = asset
        self._view = view
        if view is None:                                  # a field published without layers
            self.name = "field"
            names = [c.name for c in asset.view.cameras]
            self.camera_name = names[0] if len(names) == 1 else ""
            self.camera = asset.view.cameras[0] if len(names) == 1 else None
        else:
            self.name, self.camera_name, self.camera = view.name, view.camera_name, view.camera
        self._cache: dict = {}

    # -- files --------------------------------------------------------------------------------------
    def _source(self):
        return self.asset.view if self._view is None else self._view

    def _has(self, key: str) -> bool:
        """Whether the layer authors file ``key`` (one authored but missing is an error when
        read, never taken for absent)."""
        source = self._source()
        return source.files.get(key) is not None or key in source.asset_paths

    def has_component(self, which: str) -> bool:
        """Whether the layer has the ``diffuse`` or ``specular`` component (without reading
        it)."""
        return self._has(f"{which}_coefficients")

    def has_shadow_bits(self) -> bool:
        """Whether the layer stores shadow maps (without reading them)."""
        return self._has("shadow_maps")

    def files(self) -> list:
        """The paths of the layer's files (those found)."""
        return [p for p in self._source().files.values() if p is not None]

    def _image(self, key: str) -> np.ndarray:
        if key not in self._cache:
            self._cache[key] = self._source().image(key)
        return self._cache[key]

    @property
    def weight(self) -> np.ndarray:
        """``(H, W)`` the layer's blend weight (0: no data)."""
        return self._image("coverage")[..., 0]

    @property
    def view_directions(self) -> np.ndarray | None:
        """``(H, W, 3)`` ``v0``, surface toward the camera (None when not stored)."""
        return self._image("specular_view_directions") if self._has(
            "specular_view_directions") else None

    @property
    def shadow_bits(self) -> np.ndarray | None:
        """``uint32 (H, W, ceil(n / 32))`` packed shadow maps (None when not stored)."""
        if not self._has("shadow_maps"):
            return None
        if "shadow" not in self._cache:
            self._cache["shadow"] = self._source().shadow_bits()
        return self._cache["shadow"]

    def component(self, which: str):
        """The ``diffuse`` or ``specular`` component (a :class:`lightstage.texture.compress.Component`,
        or a :class:`RawComponent` for method ``none``); None if absent."""
        if which in self._cache:
            return self._cache[which]
        if not self._has(f"{which}_coefficients"):
            self._cache[which] = None
            return None
        coefficients = self._image(f"{which}_coefficients")
        a = self.asset
        colour = WHITE if which == "specular" else None
        if a.compression == "none":
            comp = RawComponent(coefficients, len(a.basis), colour)
        else:
            bases, mean = self._source().bases(which)
            bases = np.asarray(bases, np.float32)
            if bases.ndim == 3:
                bases = bases[None]
                mean = None if mean is None else np.asarray(mean)[None]
            if bases.shape[1] != coefficients.shape[2]:
                raise AssetError(a.path, f"layer {self.name}: {which} coefficients have "
                                 f"{coefficients.shape[2]} channels for {bases.shape[1]} bases")
            comp = Component(coefficients, bases,
                             None if mean is None else np.asarray(mean, np.float32),
                             a.tile_size if len(bases) > 1 else 0,
                             None if bases.shape[-1] == 3 else colour)
        self._cache[which] = comp
        return comp

    def release(self) -> None:
        """Drop what was read and made from the layer's files (read again when next used)."""
        self._cache.clear()

    # -- decoding and relighting --------------------------------------------------------------------
    def decode_diffuse(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """The diffuse functions ``D (m, n, 3)`` float32 at texels ``(rows, cols)``."""
        return self.component("diffuse").decode(np.asarray(rows), np.asarray(cols)).astype(
            np.float32, copy=False)

    def decode_specular(self, rows: np.ndarray, cols: np.ndarray, packed: bool = False,
                        out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """The specular functions ``S (m, n)`` float32 and shadow maps ``(m, n)`` bool at
        texels ``(rows, cols)`` (no specular: zeros; no shadow maps: all lit). ``packed``:
        the shadow maps as stored, ``uint32 (m, ceil(n / 32))`` (None when all lit);
        ``out``: a float32 buffer for ``S`` (:meth:`.compress.Component.decode`)."""
        rows, cols = np.asarray(rows), np.asarray(cols)
        n = len(self.asset.basis)
        spec = self.component("specular")
        S = (np.zeros((len(rows), n), np.float32) if spec is None
             else spec.decode(rows, cols, out)[..., 0].astype(np.float32, copy=False))
        bits = self.shadow_bits
        if packed:
            return S, None if bits is None else bits[rows, cols]
        shadow = np.ones((len(rows), n), bool) if bits is None else unpack_shadow_bits(
            bits[rows, cols], n)
        return S, shadow

    def decode(self, rows: np.ndarray, cols: np.ndarray, tile: Tile | None = None) -> LayerTile:
        """The layer's functions at texels ``(rows, cols)`` (where its weight is positive)
        as a :class:`lightstage.texture.bake.LayerTile`: ``D``, ``S``, ``v0``, shadows, weight."""
        rows, cols = np.asarray(rows), np.asarray(cols)
        D = self.decode_diffuse(rows, cols)
        S, shadow = self.decode_specular(rows, cols)
        views = self.view_directions
        v0 = np.zeros((len(rows), 3), np.float32) if views is None else views[rows, cols]
        if tile is None:
            tile = Tile(0, 0, 0, self.asset.texel_resolution[1], 0,
                        self.asset.texel_resolution[0])
        return LayerTile(self.camera_name, tile, rows, cols,
                         self.weight[rows, cols].astype(np.float32), D, S,
                         v0.astype(np.float32), shadow)

    def decode_tile(self, tile: Tile) -> LayerTile | None:
        """The layer over one texel tile (:meth:`TexelAsset.tiles`); None where it has no
        texel there."""
        w = self.weight[tile.y0:tile.y1, tile.x0:tile.x1]
        lr, lc = np.nonzero(w > 0)
        if len(lr) == 0:
            return None
        return self.decode(lr + tile.y0, lc + tile.x0, tile)

    def coded(self, which: str) -> CodedComponent | None:
        """The ``diffuse`` or ``specular`` component in the form the relight kernels read
        (:class:`lightstage.asset.relight_kernel.CodedComponent`: its 8-bit codes), made once;
        None if absent or stored uncompressed."""
        key = f"coded {which}"
        if key not in self._cache:
            comp = self.component(which)
            self._cache[key] = (None if comp is None or isinstance(comp, RawComponent)
                                else CodedComponent(comp))
        return self._cache[key]

    def texels(self) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, cols)`` of the layer's texels (weight positive), row-major."""
        if "texels" not in self._cache:
            self._cache["texels"] = np.nonzero(self.weight > 0)
        return self._cache["texels"]

    def relight(self, weights: np.ndarray) -> np.ndarray:
        """``float32 (L, H, W, 3)``: the layer relit by eq. 4 weights ``(L, n, 3)`` straight
        from its coefficients (0 where it has no texel): per component the weights lit onto
        each tile's bases, then ``K`` multiply-adds a texel and channel from its 8-bit codes
        (:mod:`lightstage.asset.relight_kernel`)."""
        weights = np.asarray(weights)
        if weights.ndim == 2:
            weights = weights[None]
        rows, cols = self.texels()
        diffuse = self.component("diffuse")
        if isinstance(diffuse, RawComponent):
            out = diffuse.relight(weights)
            spec = self.component("specular")
            if spec is not None:
                out = out + spec.relight(weights)
            mask = np.zeros(self.weight.shape, bool)
            mask[rows, cols] = True
            out[:, ~mask] = 0.0
            return out.astype(np.float32)
        H, W = self.weight.shape
        out = np.zeros((len(weights), H * W, 3), np.float32)
        index = rows * W + cols
        parts = [self.coded(which) for which in ("diffuse", "specular")]
        relight_layer(parts, [None if p is None else p.lit(weights) for p in parts], rows, cols,
                      out, index)
        return out.reshape(len(weights), H, W, 3)


class TexelAsset:
    """A published asset's texel field (see the module doc).

    view:               the :class:`lightstage.asset.read.AssetView` it was read from
    basis, color_space, texel_resolution, compression, k, tile_size: the field's
    layers:             one :class:`TexelLayer` per source camera
    """

    def __init__(self, view: read.AssetView):
        self.view = view
        self.path = view.root
        if view.basis is None:
            raise AssetError(view.root, "the field has no usable light basis")
        self.basis = view.basis
        self.color_space = view.color_space
        self.texel_resolution = tuple(view.texel_resolution)
        self.compression, self.k, self.tile_size = view.compression, view.k, view.tile_size
        self.layers = ([TexelLayer(self, lv) for lv in view.layers] if view.layers
                       else [TexelLayer(self, None)])
        self._geometry = None

    def source_files(self) -> list:
        """Every file of the asset's version: those of its version folder (the payload with
        the mesh, the field's files, their record) and whatever the asset and its layers
        resolve elsewhere (what a cache of anything made from it depends on). The same
        whether the asset was opened by its root layer or its payload."""
        folder = Path(self.view.directory)
        files = sorted(p for p in folder.rglob("*") if p.is_file())
        files += [p for p in self.view.files.values() if p is not None]
        for layer in self.layers:
            files.extend(layer.files())
        return files

    def layer(self, camera: str) -> TexelLayer:
        for layer in self.layers:
            if camera in (layer.camera_name, layer.name):
                return layer
        raise LightstageError(self.path, f"no layer for camera {camera!r} (layers: "
                              f"{', '.join(l.camera_name or l.name for l in self.layers)})")

    def tiles(self, tile: int | None = None) -> list[Tile]:
        """Row-major texel tiles (default: the compression's tile, else 64)."""
        W, H = self.texel_resolution
        return tile_grid(H, W, int(tile or self.tile_size or 64))

    def image(self, key: str) -> np.ndarray:
        """A fitted map (``normal``, ``albedo``, ``coverage``, ...): ``float32 (H, W, C)``."""
        return self.view.image(key)

    def mesh(self):
        return self.view.mesh()

    def geometry(self) -> TexelGeometry:
        """Texel -> surface point, normal, triangle (recomputed from the published mesh)."""
        if self._geometry is None:
            W, H = self.texel_resolution
            self._geometry = texel_geometry(self.mesh(), W, H)
        return self._geometry

    def relight(self, weights: np.ndarray, keep: bool = True) -> np.ndarray:
        """The lookdev texture ``float32 (L, H, W, 3)``: every layer relit by eq. 4 weights
        ``(L, n, 3)`` and the layers blended by their weights (0 where none has data).
        ``keep=False`` drops each layer's data once it is relit (one layer's coefficients
        and bases in memory at a time, for a single relight such as the publish's
        previews)."""
        weights = np.asarray(weights)
        if weights.ndim == 2:
            weights = weights[None]
        if weights.shape[1] != len(self.basis):
            raise ValueError(f"weights for {weights.shape[1]} lights, the asset has "
                             f"{len(self.basis)}")
        acc = Blend()
        for layer in self.layers:
            acc.add(layer.relight(weights), layer.weight)
            if not keep:
                layer.release()
        return acc.result()


def open_texel_asset(path) -> TexelAsset:
    """Read a published asset (its folder or root layer) as a :class:`TexelAsset`."""
    return TexelAsset(read.open_asset_view(path))


def relight_baked(baker: Baker, weights: np.ndarray) -> np.ndarray:
    """The same blended texture as :meth:`TexelAsset.relight`, from the uncompressed bake of
    a field (streamed tile by tile, never stored): ``float32 (L, H, W, 3)``."""
    weights = np.asarray(weights)
    if weights.ndim == 2:
        weights = weights[None]
    H, W = baker.geometry.shape
    relit = []
    for camera in baker.cameras:
        out = np.zeros((len(weights), H, W, 3), np.float32)
        for lt in baker.layer_tiles(camera, desc=f"relight bake {camera}"):
            out[:, lt.rows, lt.cols] = relight_functions(lt.reflectance(), weights)
        relit.append(out)
    return blend(relit, [baker.weight(c) for c in baker.cameras])


class AssetRelightable(Relightable):
    """What ``lightstage relight ASSET.usd`` relights: the asset's texture (one view,
    ``texture``), from the compressed data."""

    def __init__(self, path, clothing_color=None):
        if clothing_color is not None:
            raise LightstageError(path, "--clothing-color needs a field made by "
                                        "'lightstage clothing', not a published asset")
        self.asset = open_texel_asset(path)
        self.basis = self.asset.basis
        self.color_space = self.asset.color_space
        self.views = [TEXTURE_VIEW]

    def relight(self, view: str, weights: np.ndarray) -> np.ndarray:
        if view != TEXTURE_VIEW:
            raise LightstageError(self.asset.path, f"an asset has one view, {TEXTURE_VIEW!r}")
        return self.asset.relight(weights)
