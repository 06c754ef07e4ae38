"""``lightstage publish``'s library steps: a reflectance field baked into texture space,
compressed and published as a USD asset (the publish stage of :mod:`lightstage.plan`).

1. **Bake** (:class:`lightstage.texture.bake.Baker`, :func:`make_baker`): the field's geometry
   (or another mesh in the stage frame) rasterised into texels; each camera's functions
   resampled into the texels it sees, a layer per camera, with its blend weight; the fitted
   maps blended over the cameras.
2. **Compress** (:func:`lightstage.texture.compress.compress_layer`): per layer, tile by tile, the
   diffuse and specular parts as coefficient images and bases (``pca`` per 64-texel tile, or
   the paper's ``dct``); the shadow maps packed in bits.
3. **Publish** (:func:`publish_pieces` or :func:`publish_layers`,
   :func:`lightstage.asset.write.write_asset`): a layered LightStageReflectanceField (one
   LightStageFieldLayer per camera) bound to the mesh, written aside, validated and swapped
   into place atomically, so a failure or a kill leaves the previous version intact.

The plan's executors (``lightstage publish``, ``lightstage pipeline``) bake and compress in
texel-tile tasks that each write a :class:`lightstage.texture.compress.TileLayer` per tile
(:func:`save_pieces`); the publish assembles every layer file from them tile by tile
(:class:`LayerPieces`), so no process holds a camera's field, bake or coefficients whole.

What the earlier steps decided comes from the field, never a default here
(:func:`asset_data`): ``lightStage:eta`` is the analysis' eta, each layer's
``lightStage:layer:analysis`` holds its camera's flagged lights, separation and analysis
settings, and the colour space is the cameras'. Memory is bounded by one texel tile's
functions (plus, for :func:`publish_layers`, the whole layers it is given).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lightstage.core import brdf
from lightstage.texture import compress
from lightstage.asset import write
from lightstage.asset.names import MAP_KEYS
from lightstage.texture.bake import Baker
from lightstage.core.errors import LightstageError
from lightstage.field.store import ReflectanceField
from lightstage.core.log import get_logger

log = get_logger(__name__)


def check_field(field: ReflectanceField, compression: str, k: int) -> None:
    """Refuse, before any work, a field this compression cannot publish (the codec's
    requirements, e.g. dct's light grid) or whose cameras are in different colour spaces."""
    try:
        compress.make_codec(compression, field.basis, k)
    except ValueError as e:
        raise LightstageError(field.path, str(e)) from None
    except LightstageError as e:
        raise LightstageError(field.path, e.problem) from None
    spaces = {field.color_space(c) for c in field.cameras}
    if len(spaces) != 1:
        raise LightstageError(field.path, f"the cameras are in different colour spaces "
                                          f"{sorted(spaces)}; one asset needs one")


def make_baker(field: ReflectanceField, mesh=None, resolution: int | None = None) -> Baker:
    """The bake of ``field`` onto ``mesh`` (default: the field's geometry) at ``resolution``
    texels (default: about one per camera pixel), in the compression's texel tiles."""
    return Baker(field, mesh, resolution, tile=compress.PCA_TILE)


def publish_layers(field: ReflectanceField, baker: Baker, layers: list[compress.CompressedLayer],
                   out, *, compression: str, k: int, version: str, mesh=None,
                   executor: str, previews=()) -> Path:
    """Publish compressed layers (with the bake's maps) as the asset whose root layer is
    ``out`` (``X.usd``, its data in ``X.data/``: :mod:`lightstage.asset.layout`); the field is
    the input it may not replace. ``previews``: environment maps to bake relit preview looks
    under (:mod:`lightstage.asset.look`)."""
    layer_data = [_layer_data(field, layer) for layer in layers]
    data = asset_data(field, baker, layer_data, baker.maps(), out, compression=compression,
                      k=k, version=version, mesh=mesh, executor=executor)
    data.previews = list(previews)
    return write.write_asset(out, data, inputs=[field.path, *previews])


# -- the layers as texel-tile pieces ------------------------------------------------------------
def piece_path(folder, camera: str, ty: int, tx: int) -> Path:
    """Where the piece of ``camera``'s layer over texel tile ``(ty, tx)`` is kept."""
    return Path(folder) / camera / f"{ty}_{tx}.npz"


def save_pieces(baker: Baker, camera: str, folder, tiles, *, compression: str,
                k: int) -> list[tuple[int, int]]:
    """Bake and compress ``camera``'s layer over the texel ``tiles`` (a share of the work),
    one tile at a time, each tile's :class:`lightstage.texture.compress.TileLayer` written to
    :func:`piece_path` under ``folder``; returns the tiles the camera sees (``(ty, tx)``).
    The same tile gives the same bytes whichever share it is in."""
    done = []
    for piece in compress.compress_tiles(baker, camera, compression, k, tiles=tiles):
        piece.save(piece_path(folder, camera, piece.ty, piece.tx))
        done.append((piece.ty, piece.tx))
    return done


class LayerPieces:
    """One camera's compressed layer as :func:`save_pieces` left it, read back one tile at a
    time (a tile no piece holds is empty: zeros), as the asset's layer files
    (:meth:`layer_data`)."""

    def __init__(self, baker: Baker, camera: str, folder, tiles, *, compression: str, k: int):
        self.baker, self.camera, self.folder = baker, camera, Path(folder)
        self.tiles = {tuple(t) for t in tiles}
        self.codecs = compress.layer_codecs(compression, baker.basis, k)
        self.T = baker.tile
        W, H = baker.texel_resolution
        self.shape = (H, W)
        self.grid = (-(-H // self.T), -(-W // self.T))
        self.n = len(baker.basis)

    def _load(self, ty: int, tx: int, parts) -> compress.TileLayer:
        path = piece_path(self.folder, self.camera, ty, tx)
        if not path.is_file():
            raise LightstageError(path, "missing: a bake piece of the layer")
        return compress.TileLayer.load(path, parts=parts)

    def _read(self, ty: int, tx: int, part: str):
        return self._load(ty, tx, (part,)) if (ty, tx) in self.tiles else None

    def _block(self, ty: int, tx: int, part: str, channels: int, dtype) -> np.ndarray:
        piece = self._read(ty, tx, part)
        if piece is not None:
            value = {"views": piece.view_directions, "bits": piece.shadow_bits}.get(part)
            if value is None:
                component, what = part.split("_")
                index = ("coefficients", "bases", "mean").index(what)
                value = getattr(piece, component)[index]
            return value
        H, W = self.shape
        return np.zeros((min(self.T, H - ty * self.T), min(self.T, W - tx * self.T), channels),
                        dtype)

    def _image(self, part: str, channels: int, dtype) -> write.TextureData:
        H, W = self.shape
        tiles = write.Tiles((H, W, channels), self.T,
                            lambda ty, tx: self._block(ty, tx, part, channels, dtype))
        return write.TextureData(tiles=tiles, dtype="uint32" if part == "bits" else None)

    def _bases(self, component: str, codec, channels: int) -> write.BasesData:
        K = codec.coefficient_count(channels)
        if not codec.tile:                          # one basis (dct): the codec's, small
            return write.BasesData(bases=codec.bases(channels).astype(np.float16))
        rows, cols = self.grid
        zero = (np.zeros((K, self.n, channels), np.float16),
                np.zeros((self.n, channels), np.float16))

        def read(t):
            ty, tx = divmod(t, cols)
            if (ty, tx) not in self.tiles:
                return zero
            piece = self._load(ty, tx, (f"{component}_bases", f"{component}_mean"))
            return getattr(piece, component)[1:]
        return write.BasesData(tiles=write.BaseTiles(rows * cols, (K, self.n, channels), True,
                                                     read))

    def layer_data(self, field: ReflectanceField) -> write.LayerData:
        codec, specular_codec = self.codecs
        words = compress.shadow_channels(self.n)
        return write.LayerData(
            camera=field.camera(self.camera),
            coverage=self.baker.weight(self.camera),
            diffuse_coefficients=self._image("diffuse_coefficients",
                                             codec.coefficient_count(3), np.float16),
            diffuse_bases=self._bases("diffuse", codec, 3),
            specular_coefficients=self._image("specular_coefficients",
                                              specular_codec.coefficient_count(1), np.float16),
            specular_bases=self._bases("specular", specular_codec, 1),
            specular_view_directions=self._image("views", 3, np.float32),
            shadow_maps=self._image("bits", words, np.uint32),
            analysis=camera_decisions(field, self.camera))


def publish_pieces(field: ReflectanceField, baker: Baker, folder, tiles: dict, out, *,
                   compression: str, k: int, version: str, mesh=None, executor: str,
                   previews=()) -> Path:
    """Publish the layers :func:`save_pieces` wrote under ``folder`` (``tiles``: per camera
    the tiles it sees) as the asset ``out``, as :func:`publish_layers` does, every layer file
    written tile by tile from the pieces."""
    layer_data = [LayerPieces(baker, c, folder, tiles.get(c, ()), compression=compression,
                              k=k).layer_data(field) for c in field.cameras]
    data = asset_data(field, baker, layer_data, baker.maps(), out, compression=compression,
                      k=k, version=version, mesh=mesh, executor=executor)
    data.previews = list(previews)
    return write.write_asset(out, data, inputs=[field.path, *previews])


def field_eta(field: ReflectanceField) -> float:
    """The eta the field's cameras were analysed with (one for all); the skin's if none was
    analysed (then nothing specular depends on it)."""
    etas = {float(a["eta"]) for a in (field.camera_attrs(c).get("analysis") for c in
                                      field.cameras) if a and "eta" in a}
    if len(etas) > 1:
        raise LightstageError(field.path, f"the cameras were analysed with different eta "
                                          f"{sorted(etas)}; one asset has one")
    return etas.pop() if etas else brdf.SKIN_ETA


def camera_decisions(field: ReflectanceField, camera: str) -> dict:
    """What the steps from capture to field decided for ``camera``, as the asset's
    ``lightStage:layer:analysis`` holds it."""
    attrs = field.camera_attrs(camera)
    return {"flagged": attrs.get("flagged", {}), "colorSpace": field.color_space(camera),
            "validLights": int(field.valid(camera).sum()),
            "analysis": attrs.get("analysis", {})}


def _layer_data(field: ReflectanceField, layer: compress.CompressedLayer) -> write.LayerData:
    return write.LayerData(
        camera=field.camera(layer.camera),
        coverage=layer.weight,
        diffuse_coefficients=_half(layer.diffuse.coefficients),
        diffuse_bases=_bases(layer.diffuse),
        specular_coefficients=_half(layer.specular.coefficients),
        specular_bases=_bases(layer.specular),
        specular_view_directions=layer.view_directions,
        shadow_maps=layer.shadow_bits,
        analysis=camera_decisions(field, layer.camera))


def asset_data(field: ReflectanceField, baker: Baker, layer_data: list[write.LayerData],
               maps: dict[str, np.ndarray], out, *, compression: str, k: int, version: str,
               mesh=None, executor: str) -> write.AssetData:
    """The :class:`lightstage.asset.write.AssetData` of a baked and compressed field (its
    layers' :class:`lightstage.asset.write.LayerData`), to be published at ``out``. Its
    provenance records paths relative to ``out``'s folder (or none), so that two runs of the
    same work in different places compare equal but for ``executor``."""
    attrs = field.attrs
    prov = attrs.get("provenance", {}) or {}
    here = Path(out).resolve().parent

    def relative(path):
        return os.path.relpath(Path(path).resolve(), here) if path else None

    capture_path = prov.get("capture")
    capture = {"path": relative(field.path / capture_path) if capture_path else None,
               "checksum": prov.get("manifest_sha256"), "subject": prov.get("subject"),
               "captured": prov.get("created"), "executor": executor,
               "publish": {"compression": compression, "k": int(k),
                           "resolution": int(baker.resolution),
                           "mesh": relative(mesh) if mesh else "field geometry",
                           "analysed": [c for c in field.cameras if baker.analysed[c]]}}
    return write.AssetData(
        mesh=baker.mesh, texel_resolution=baker.texel_resolution, basis=field.basis,
        maps={key: v for key, v in maps.items() if key in MAP_KEYS},
        compression=compression, k=int(k),
        tile_size=int(compress.PCA_TILE if compression == "pca" else 0),
        light_color=tuple(float(c) for c in attrs.get("light_color_divided", (1, 1, 1))),
        color_space=field.color_space(field.cameras[0]), eta=field_eta(field),
        cameras=[field.camera(c) for c in field.cameras], capture=capture,
        version=str(version), layers=layer_data)


def _half(coefficients: np.ndarray) -> write.TextureData:
    return write.TextureData(pixels=coefficients, dtype="half")


def _bases(component: compress.Component) -> write.BasesData:
    """Bases (and mean) as half floats, as the asset stores them."""
    mean = None if component.mean is None else component.mean.astype(np.float16)
    return write.BasesData(bases=component.bases.astype(np.float16), mean=mean)
