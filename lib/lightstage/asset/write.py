"""Writing a lightstage asset: a USD component with its reflectance field.

:func:`write_asset` writes an :class:`AssetData` (what the engineers upstream hand over:
arrays, or files already written) as the asset whose root layer is ``out`` (``NAME.usd``);
:mod:`lightstage.asset.read` reads it back. What is written (where each part goes on disk and
in which order: :mod:`lightstage.asset.layout`)::

    NAME.usd                       root layer (crate): /NAME, kind component, assetInfo,
                                   extentsHint, the lightstage marker in customLayerData, and
                                   a payload ./NAME.data/vNNNN/NAME_payload.usd; the
                                   ``look`` variant set (:mod:`lightstage.asset.look`)
    NAME.data/vNNNN/               the version's folder, holding:
    NAME_payload.usd               payload layer (crate):
                                     /NAME/Geometry/face  Mesh, LightStageFieldBindingAPI,
                                                          the fitted material bound
                                     /NAME/field          LightStageReflectanceField
                                     /NAME/Materials/...  fitted (UsdPreviewSurface and
                                                          MaterialX OpenPBR), ... (look)
    NAME_look.mtlx, look/...       the MaterialX document, its textures, relit previews
    field/diffuse_coefficients.exr k-channel tiled half EXR (and specular_coefficients.exr)
    field/diffuse_bases.npy        the bases (.npy, or .npz with a mean; and specular_...)
    field/specular_view_directions.exr, field/shadow_maps.exr
    field/<layer>/...              or, for a layered field (one LightStageFieldLayer prim per
                                   source camera, /NAME/field/<layer>), the same files per
                                   layer plus coverage.exr (the camera's blend weight)
    maps/normal.exr, albedo.exr, roughness.exr, specular_energy.exr, alpha0.exr, ...
    preview/normal_tangent.exr     what the preview material reads: tangent-space normals,
    preview/roughness.exr          UsdPreviewSurface roughness (sqrt of the Beckmann slope)

Every file is referenced by a relative asset path (``./maps/albedo.exr``, from the payload).
Images follow the texel convention of :mod:`lightstage.texture.tangents` (row 0 is the top, at
``v`` near 1), as UsdUVTexture reads them. Every schema attribute is authored through
:func:`_set`, which refuses a name the schema does not declare.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Union

import numpy as np

from lightstage import __version__
from lightstage.asset import integrity, layout, look, plugin_path
from lightstage.asset.look import (sdr_type as _sdr_type, usd_input as _input,
                                   usd_shader as _shader)
from lightstage.asset.names import (BINDING_API, COMPRESSION_METHODS, DEFAULT_COLOR_SPACE,
                                    DEFAULT_EXR_TILE, FIELD_TYPE, FILES, LAYER_FILES, LAYER_REQUIRED,
                                    LAYER_TYPE, MAP_KEYS, PER_LAYER, PREVIEW_FILES, REQUIRED,
                                    SCHEMA_VERSION, FileRole, Tokens, bases_counts, camera_model,
                                    expected_channels, layer_prim_name)
from lightstage.asset.read import reload_cached_layers
from lightstage.asset.validate import errors_of, validate
from lightstage.core import imageio, writer
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.errors import AssetError
from lightstage.core.log import get_logger
from lightstage.core.mesh import Mesh
from lightstage.core.provenance import source_date
from lightstage.texture.tangents import rasterize_uvs, tangent_space_normals

log = get_logger(__name__)


@dataclass
class Tiles:
    """An image given tile by tile, so that neither its maker nor its writer holds it whole:
    ``shape (H, W, C)``, square tiles of ``tile`` texels in row-major order, ``read(ty, tx)``
    the block of tile ``(ty, tx)`` (rows ``ty tile ..``, columns ``tx tile ..``, cut at the
    image's edge)."""

    shape: tuple[int, int, int]
    tile: int
    read: Callable[[int, int], np.ndarray]

    @property
    def grid(self) -> tuple[int, int]:
        """Tiles per column and per row."""
        H, W, _ = self.shape
        return -(-H // self.tile), -(-W // self.tile)


@dataclass
class BaseTiles:
    """Per-tile bases given tile by tile: ``count`` tiles of ``shape (k, n, C)`` bases (and a
    ``(n, C)`` mean when ``mean``); ``read(t)`` gives tile ``t``'s ``(bases, mean)`` (mean
    None without one), as written (half floats)."""

    count: int
    shape: tuple[int, int, int]
    mean: bool
    read: Callable[[int], tuple]


@dataclass
class TextureData:
    """One image of the asset: ``pixels (H, W[, C])`` to write, ``tiles`` (:class:`Tiles`) to
    write tile by tile, or a ``file`` already written (any OpenImageIO-readable image; moved
    in when ``move``, else copied).

    dtype: pixel type written for ``pixels`` or ``tiles``: ``half``, ``float`` or ``uint32``
           (None: the role's default, see :data:`FILES`).
    """

    pixels: np.ndarray | None = None
    file: Path | None = None
    dtype: str | None = None
    move: bool = False
    tiles: Tiles | None = None

    def __post_init__(self):
        if sum(x is not None for x in (self.pixels, self.file, self.tiles)) != 1:
            raise ValueError("TextureData needs exactly one of pixels, tiles and file")
        if self.pixels is not None:
            p = np.asarray(self.pixels)
            self.pixels = p[..., None] if p.ndim == 2 else p
        if self.file is not None:
            self.file = Path(self.file)
        if self.dtype not in (None, "half", "float", "uint32"):
            raise ValueError(f"unknown pixel type {self.dtype!r} (half, float or uint32)")


@dataclass
class BasesData:
    """A component's bases: ``bases (k, n, C)`` or ``(T, k, n, C)`` and an optional PCA
    ``mean (n, C)`` or ``(T, n, C)`` (written as ``.npy``, or ``.npz`` with a mean); ``tiles``
    (:class:`BaseTiles`: half floats written tile by tile into the ``.npz``); or a ``file``
    (``.npy`` / ``.npz``) already written, moved in when ``move``."""

    bases: np.ndarray | None = None
    mean: np.ndarray | None = None
    file: Path | None = None
    move: bool = False
    tiles: BaseTiles | None = None

    @property
    def shape(self) -> tuple | None:
        """The bases' shape (None for a file)."""
        if self.tiles is not None:
            return (self.tiles.count,) + tuple(self.tiles.shape)
        return None if self.bases is None else np.shape(self.bases)

    def __post_init__(self):
        if sum(x is not None for x in (self.bases, self.file, self.tiles)) != 1:
            raise ValueError("BasesData needs exactly one of bases, tiles and file")
        if self.file is not None:
            self.file = Path(self.file)


TextureLike = Union[TextureData, np.ndarray, str, os.PathLike]
BasesLike = Union[BasesData, np.ndarray, str, os.PathLike]


def _texture(value) -> TextureData | None:
    if value is None or isinstance(value, TextureData):
        return value
    if isinstance(value, (str, os.PathLike)):
        return TextureData(file=Path(value))
    return TextureData(pixels=np.asarray(value))


def _bases(value) -> BasesData | None:
    if value is None or isinstance(value, BasesData):
        return value
    if isinstance(value, (str, os.PathLike)):
        return BasesData(file=Path(value))
    return BasesData(bases=np.asarray(value))


@dataclass
class LayerData:
    """One source camera's layer of a layered field (a LightStageFieldLayer prim).

    camera:       the source camera (also listed in AssetData.cameras)
    coverage:     ``(H, W)`` the camera's blend weight in 0..1 (0: no data)
    diffuse_coefficients, diffuse_bases, specular_coefficients, specular_bases,
    specular_view_directions, shadow_maps:
                  as AssetData's, for this camera alone
    name:         the prim's name (default :func:`layer_prim_name` of the camera's)
    analysis:     what the steps decided for this camera (``lightStage:layer:analysis``)
    """

    camera: Camera
    coverage: "TextureLike"
    diffuse_coefficients: "TextureLike"
    diffuse_bases: "BasesLike | None" = None
    specular_coefficients: "TextureLike | None" = None
    specular_bases: "BasesLike | None" = None
    specular_view_directions: "TextureLike | None" = None
    shadow_maps: "TextureLike | None" = None
    name: str | None = None
    analysis: dict = field(default_factory=dict)

    @property
    def prim_name(self) -> str:
        return self.name or layer_prim_name(self.camera.name)

    def files(self) -> dict[str, TextureData | BasesData]:
        """Every file to write, by :data:`LAYER_FILES` key (absent ones left out)."""
        out = {}
        for key, role in LAYER_FILES.items():
            value = getattr(self, key)
            value = _bases(value) if role.kind == "bases" else _texture(value)
            if value is not None:
                out[key] = value
        return out


@dataclass
class AssetData:
    """Everything an asset holds, in memory or as files already written.

    mesh:               the face, triangles in the stage frame (metres, +Y up, facing +Z),
                        with per-vertex ``uvs`` (the field's texture space) and normals
    texel_resolution:   ``(width, height)`` of every per-texel image
    basis:              the light basis of the field (directions, solid angles, grid)
    maps:               fitted maps by name (:data:`MAP_KEYS`): ``normal`` (unit vectors,
                        stage frame, 3 ch), ``albedo`` (3), ``specular_intensity``,
                        ``specular_energy``, ``roughness`` (Beckmann m), ``alpha0``,
                        ``alpha1``, ``coverage`` (1 each); arrays ``(H, W[, C])``, paths or
                        :class:`TextureData`. ``normal``, ``albedo``, ``coverage`` required.
    diffuse_coefficients, specular_coefficients:
                        ``(H, W, k)`` coefficient images (diffuse required)
    diffuse_bases, specular_bases:
                        the bases (``(k, n, C)`` / ``(T, k, n, C)`` arrays, paths or
                        :class:`BasesData`); required for ``pca`` and ``dct``, absent for
                        ``none``
    specular_view_directions: ``(H, W, 3)`` unit vectors, surface toward the camera
    shadow_maps:        ``uint32 (H, W, ceil(n / 32))`` packed bits
                        (:func:`pack_shadow_bits`)
    compression:        ``none``, ``pca`` or ``dct``; ``k`` coefficients per texel;
                        ``tile_size`` texels per compression tile edge (0: one basis)
    light_color:        the capture's light colour (already divided out of the field)
    color_space:        scene-linear colour space of the colour images (OCIO name)
    eta:                the skin's index of refraction
    cameras:            the source cameras (:class:`lightstage.core.camera.Camera`)
    capture:            provenance of the capture: ``path``, ``checksum``, ``date``, ... (any
                        JSON-serialisable dict; publish adds ``tool`` and ``version``)
    version:            the asset's version, for assetInfo
    uv_primvar:         name of the UV primvar written on the mesh
    layers:             per-camera :class:`LayerData` (a layered field); the field-level
                        coefficient, bases, view-direction and shadow-map files are then
                        left unset (:data:`PER_LAYER`)
    previews:           environment files to bake relit preview looks under (the ``look``
                        variants ``relit_<stem>``, :mod:`lightstage.asset.look`)
    """

    mesh: Mesh
    texel_resolution: tuple[int, int]
    basis: LightBasis
    maps: dict[str, TextureLike] = field(default_factory=dict)
    diffuse_coefficients: TextureLike | None = None
    diffuse_bases: BasesLike | None = None
    specular_coefficients: TextureLike | None = None
    specular_bases: BasesLike | None = None
    specular_view_directions: TextureLike | None = None
    shadow_maps: TextureLike | None = None
    compression: str = "none"
    k: int = 0
    tile_size: int = 0
    light_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    color_space: str = DEFAULT_COLOR_SPACE
    eta: float = 1.4
    cameras: list[Camera] = field(default_factory=list)
    capture: dict = field(default_factory=dict)
    version: str = "1"
    uv_primvar: str = "st"
    layers: list[LayerData] = field(default_factory=list)
    previews: list = field(default_factory=list)

    def files(self) -> dict[str, TextureData | BasesData]:
        """Every file to write, by :data:`FILES` key (absent ones left out)."""
        out = {}
        for key in FILES:
            value = self.maps.get(key) if key in MAP_KEYS else getattr(self, key)
            value = _bases(value) if FILES[key].kind == "bases" else _texture(value)
            if value is not None:
                out[key] = value
        return out


def write_asset(out, asset: AssetData, *, inputs: Iterable = ()) -> Path:
    """Write ``asset`` as the asset whose root layer is ``out`` (``X.usd``; its name ``X`` is the
    asset's name) and its data in a new version folder ``X.data/vNNNN/``; return the root layer.

    The steps of :mod:`lightstage.asset.layout`: the data written aside and renamed into
    ``X.data/``, the root layer written aside, checked with
    :func:`lightstage.asset.validate.validate` and renamed over ``X.usd``, the superseded
    versions removed. A failure removes what this call wrote; a kill at any point leaves an
    asset that opens whole (the old version or the new) and the next write removes what it
    left. ``out`` is refused before anything is written when it is not ours to replace, or is
    (or lies in, or holds) one of ``inputs`` (:func:`lightstage.asset.layout.check_asset_output`).
    """
    plugin_path.require(AssetError)
    inputs = list(inputs)
    root = layout.check_asset_output(out, inputs)
    name = root.stem
    files = asset.files()
    _check_asset_data(root, asset, files)
    data = layout.data_folder(root)
    version = layout.next_version(data)
    with writer.folder_output(data / version, inputs=inputs, kind=layout.DATA_KIND,
                              format_version=layout.FORMAT) as tmp:
        written = _write_files(tmp, asset, files)
        layer_files = _write_layer_files(tmp, asset)
        _write_payload(tmp, name, asset, written, layer_files)
        look.bake_previews(tmp, name, asset)   # relit by the payload just written
        integrity.record(tmp)           # every file's size and sha256 (files.json)
    try:
        _put_root_in_place(root, name, asset, f"{data.name}/{version}", inputs)
    except BaseException:
        writer.remove_aside(data / version)
        raise
    layout.remove_superseded(data, keep=version)
    reload_cached_layers(root)
    log.info("published %s (data in %s/%s): %d x %d texels, %d lights, %s k=%d, %d file(s)%s",
             root, data.name, version, *asset.texel_resolution, len(asset.basis),
             asset.compression, asset.k, len(written) + sum(map(len, layer_files.values())),
             f" in {len(layer_files)} layer(s)" if layer_files else "")
    return root


def _put_root_in_place(root: Path, name: str, asset: AssetData, data_version: str,
                       inputs: list) -> None:
    """The root layer of the version ``data_version`` (``X.data/vNNNN``, already in place):
    written aside, validated as the whole asset, renamed over ``root``."""
    with writer.file_output(root, inputs=inputs, ours=layout.is_our_root_layer) as tmp:
        _write_root(tmp, name, asset, data_version)
        errors = errors_of(validate(tmp))
        if errors:
            raise AssetError(root, "refusing to publish an invalid asset:\n  "
                             + "\n  ".join(f.problem for f in errors))


def _check_asset_data(out: Path, asset: AssetData, files: dict) -> None:
    """Cheap checks of the in-memory data before anything is written (validate checks the
    written files again)."""
    def bad(problem):
        raise AssetError(out, problem)

    mesh = asset.mesh
    if not isinstance(mesh, Mesh) or len(mesh.faces) == 0:
        bad("AssetData.mesh must be a lightstage.core.mesh.Mesh with triangles")
    if mesh.uvs is None or len(mesh.uvs) != len(mesh.vertices):
        bad("the mesh needs per-vertex UVs (the field's texture space)")
    try:
        width, height = (int(x) for x in asset.texel_resolution)
    except (TypeError, ValueError):
        bad(f"texel_resolution {asset.texel_resolution!r} is not (width, height)")
    if width < 1 or height < 1:
        bad(f"texel_resolution {asset.texel_resolution!r} must be positive")
    if not isinstance(asset.basis, LightBasis):
        bad("AssetData.basis must be a lightstage.core.basis.LightBasis")
    n = len(asset.basis)
    length = np.linalg.norm(asset.basis.directions, axis=1)
    if np.any(np.abs(length - 1.0) > 1e-4):
        i = int(np.argmax(np.abs(length - 1.0)))
        bad(f"light direction {i} has length {length[i]:.6g}, not 1")
    if asset.compression not in COMPRESSION_METHODS:
        bad(f"compression {asset.compression!r} is not one of {', '.join(COMPRESSION_METHODS)}")
    if int(asset.k) < 1:
        bad(f"k = {asset.k} coefficients per texel; it must be at least 1")
    if int(asset.tile_size) < 0:
        bad(f"tile_size {asset.tile_size} must be 0 (one basis) or positive")
    unknown = set(asset.maps) - set(MAP_KEYS)
    if unknown:
        bad(f"unknown map(s) {sorted(unknown)}; known: {', '.join(MAP_KEYS)}")
    for key in REQUIRED:
        if key not in files and not (asset.layers and key in PER_LAYER):
            bad(f"the asset needs {key.replace('_', ' ')} ({FILES[key].attribute})")
    if asset.layers:
        from pxr import Sdf
        mixed = sorted(set(files) & set(PER_LAYER))
        if mixed:
            bad(f"a layered asset keeps {', '.join(mixed)} in its layers, not on the field")
        if not all(isinstance(l, LayerData) and isinstance(l.camera, Camera)
                   for l in asset.layers):
            bad("AssetData.layers must hold LayerData with a lightstage.core.camera.Camera")
        names = [layer.prim_name for layer in asset.layers]
        if len(set(names)) != len(names):
            bad(f"layer names {names} are not unique")
        cameras = {c.name for c in asset.cameras if isinstance(c, Camera)}
        for layer in asset.layers:
            if not Sdf.Path.IsValidIdentifier(layer.prim_name):
                bad(f"layer name {layer.prim_name!r} is not a valid USD prim name")
            if layer.camera.name not in cameras:
                bad(f"layer {layer.prim_name}: camera {layer.camera.name!r} is not among "
                    f"AssetData.cameras ({', '.join(sorted(cameras))})")
            layer_files = layer.files()
            for key in LAYER_REQUIRED:
                if key not in layer_files:
                    bad(f"layer {layer.prim_name} needs {key.replace('_', ' ')} "
                        f"({LAYER_FILES[key].attribute})")
            _check_file_data(bad, layer_files, asset, width, height, n,
                             f"layer {layer.prim_name}: ")
    _check_file_data(bad, files, asset, width, height, n, "")
    if len(np.ravel(asset.light_color)) != 3 or not np.all(np.isfinite(asset.light_color)):
        bad(f"light_color {asset.light_color!r} is not three finite numbers")
    if not all(isinstance(c, Camera) for c in asset.cameras):
        bad("AssetData.cameras must hold lightstage.core.camera.Camera objects")


def _check_file_data(bad, files: dict, asset: AssetData, width: int, height: int, n: int,
                     where: str) -> None:
    """In-memory images and bases of the field or a layer (``where`` names which): sizes,
    channel counts (a coefficient image has one channel per basis), bases as the compression
    needs them, files present."""
    method = asset.compression
    for component in ("diffuse", "specular"):
        has_bases = f"{component}_bases" in files
        if f"{component}_coefficients" in files:
            if method == "none" and has_bases:
                bad(f"{where}compression 'none' has no bases, but {component} bases were given")
            if method != "none" and not has_bases:
                bad(f"{where}compression {method!r} needs the {component} bases")
    bases_count = {}
    for key, data in files.items():
        if isinstance(data, BasesData) and data.shape is not None:
            shape = data.shape
            allowed = bases_counts(method, int(asset.k), shape[-1] if shape else 0)
            if len(shape) not in (3, 4) or shape[-3] not in allowed or shape[-2] != n:
                bad(f"{where}{key} has shape {shape}, expected (k={asset.k}, n={n}, C) or "
                    f"(tiles, {asset.k}, {n}, C)"
                    + (" (or C k bases for dct)" if method == "dct" else ""))
            bases_count[key.replace("_bases", "_coefficients")] = shape[-3]
    for key, data in files.items():
        if isinstance(data, TextureData) and data.file is None:
            h, w, c = data.pixels.shape if data.tiles is None else data.tiles.shape
            if (w, h) != (width, height):
                bad(f"{where}{key} is {w} x {h}, the texel resolution is {width} x {height}")
            want = expected_channels(key, n, int(asset.k), bases_count.get(key))
            if c != want:
                hint = (" (pack the per-light visibility with pack_shadow_bits)"
                        if key == "shadow_maps" and c == n else "")
                bad(f"{where}{key} has {c} channel(s), expected {want}{hint}")
        elif data.file is not None and not data.file.is_file():
            bad(f"{where}{key}: file {data.file} not found")


def _write_files(tmp: Path, asset: AssetData, files: dict) -> dict[str, str]:
    """Write or take in every file; returns key -> path relative to the asset folder."""
    written = {}
    for key, data in files.items():
        role = FILES[key]
        if role.kind == "bases":
            rel = _write_bases(tmp, role, data)
        elif data.file is None:
            rel = role.stem + ".exr"
            tile = (int(asset.tile_size) or DEFAULT_EXR_TILE) if role.tiled else None
            _write_texture(tmp / rel, key, data, data.dtype or role.dtype, tile)
        else:
            rel = role.stem + data.file.suffix.lower()
            _take_in(data.file, tmp / rel, data.move)
        written[key] = rel
        log.debug("wrote %s", rel)
    written.update(_write_preview(tmp, asset, files))
    return written


def _write_layer_files(tmp: Path, asset: AssetData) -> dict[str, dict[str, str]]:
    """Each layer's files under ``field/<layer>/``; returns layer name -> key -> path."""
    out = {}
    for layer in asset.layers:
        folder = f"field/{layer.prim_name}"
        written = {}
        for key, data in layer.files().items():
            base = LAYER_FILES[key]
            role = FileRole(base.attribute, f"{folder}/{base.stem}", base.dtype, base.kind,
                            base.tiled)
            if role.kind == "bases":
                rel = _write_bases(tmp, role, data)
            elif data.file is None:
                rel = role.stem + ".exr"
                tile = (int(asset.tile_size) or DEFAULT_EXR_TILE) if role.tiled else None
                _write_texture(tmp / rel, key, data, data.dtype or role.dtype, tile)
            else:
                rel = role.stem + data.file.suffix.lower()
                _take_in(data.file, tmp / rel, data.move)
            written[key] = rel
            log.debug("wrote %s", rel)
        out[layer.prim_name] = written
    return out


def _channel_names(key: str, channels: int) -> list[str] | None:
    """EXR channel names: RGB for colour and vector maps, ordered ``c000, c001, ...``
    otherwise (EXR sorts channels by name, so zero-padded names keep the order)."""
    if key != "shadow_maps" and channels == 3:
        return ["R", "G", "B"]
    if key != "shadow_maps" and channels == 1:
        return ["Y"]
    digits = max(3, len(str(channels - 1)))
    prefix = "bits" if key == "shadow_maps" else "c"
    return [f"{prefix}{i:0{digits}d}" for i in range(channels)]


def _write_texture(path: Path, key: str, data: TextureData, dtype: str,
                   tile: int | None) -> None:
    """An image of the asset, from its pixels or tile by tile (:func:`_write_tiles`)."""
    shape = data.pixels.shape if data.tiles is None else data.tiles.shape
    names = _channel_names(key, shape[2])
    if data.tiles is None:
        imageio.write_image(path, data.pixels, dtype=dtype, tile=tile, channel_names=names)
    else:
        _write_tiles(path, data.tiles, dtype, tile, names)


def _write_tiles(path: Path, source: Tiles, dtype: str, tile: int | None,
                 channel_names: list[str] | None) -> None:
    """An EXR written from :class:`Tiles` without holding it whole: tile by tile when the
    file is tiled with the source's tiles, else by bands of ``source.tile`` rows (scanlines);
    the header is :func:`lightstage.core.imageio.image_spec`'s, as for a whole image."""
    import OpenImageIO as oiio
    H, W, C = source.shape
    T = source.tile
    if tile and tile != T:
        raise ValueError(f"an image of {T}-texel tiles written in {tile}-texel tiles")
    spec = imageio.image_spec(path, (H, W, C), dtype=dtype, tile=tile,
                              channel_names=channel_names)
    kind = np.uint32 if dtype == "uint32" else np.float32
    rows, cols = source.grid

    def block(ty, tx):
        b = np.asarray(source.read(ty, tx))
        b = b.reshape(b.shape[:2] + (-1,))
        want = (min(T, H - ty * T), min(T, W - tx * T), C)
        if b.shape != want:
            raise AssetError(path, f"tile ({ty}, {tx}) is {b.shape}, expected {want}")
        return b.astype(kind)

    path.parent.mkdir(parents=True, exist_ok=True)
    with writer.file_output(path) as tmp:
        tmp = os.fspath(tmp)
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, spec):
            raise AssetError(path, f"cannot write image: {oiio.geterror()}")
        try:
            for ty in range(rows):
                if tile:
                    for tx in range(cols):
                        full = np.zeros((T, T, C), kind)      # edge tiles padded to a tile
                        b = block(ty, tx)
                        full[:b.shape[0], :b.shape[1]] = b
                        ok = out.write_tile(tx * T, ty * T, 0, full)
                        if not ok:
                            break
                else:
                    band = np.concatenate([block(ty, tx) for tx in range(cols)], axis=1)
                    ok = out.write_scanlines(ty * T, ty * T + len(band), 0,
                                             np.ascontiguousarray(band))
                if not ok:
                    raise AssetError(path, f"cannot write pixels: {out.geterror()}")
        finally:
            out.close()


def _zip_time() -> tuple:
    """The date of a written ``.npz``'s members: ``$SOURCE_DATE_EPOCH`` (reproducible
    files), else now."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    t = time.gmtime(max(int(epoch), 315532800)) if epoch else time.localtime()
    return tuple(t[:6])


def _write_bases_tiles(path: Path, source: BaseTiles) -> None:
    """The deflated ``.npz`` of per-tile bases (``bases (T, k, n, C)``, ``mean (T, n, C)``)
    written tile by tile: each member's ``.npy`` header, then its tiles in order (what
    ``np.load`` reads as one array); one tile's bases in memory at a time."""
    T = source.count
    members = [("bases", (T,) + tuple(source.shape), 0)]
    if source.mean:
        members.append(("mean", (T,) + tuple(source.shape[1:]), 1))
    date = _zip_time()
    with writer.file_output(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for name, shape, part in members:
            info = zipfile.ZipInfo(f"{name}.npy", date_time=date)
            info.compress_type = zipfile.ZIP_DEFLATED
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array_header_1_0(
                    f, {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float16)),
                        "fortran_order": False, "shape": shape})
                for t in range(T):
                    value = np.asarray(source.read(t)[part], np.float16)
                    if value.shape != shape[1:]:
                        raise AssetError(path, f"{name} of tile {t} is {value.shape}, "
                                               f"expected {shape[1:]}")
                    f.write(np.ascontiguousarray(value).tobytes())


def _write_bases(tmp: Path, role: FileRole, data: BasesData) -> str:
    if data.file is not None:
        rel = role.stem + data.file.suffix.lower()
        _take_in(data.file, tmp / rel, data.move)
        return rel
    (tmp / role.stem).parent.mkdir(parents=True, exist_ok=True)
    if data.tiles is not None:
        rel = role.stem + ".npz"
        _write_bases_tiles(tmp / rel, data.tiles)
        return rel
    # half floats stay half (compressed bases are stored so); anything else as float32
    half = np.asarray(data.bases).dtype == np.float16
    dtype = np.float16 if half else np.float32
    bases = np.asarray(data.bases, dtype=dtype)
    if data.mean is None and not half:
        rel = role.stem + ".npy"
        np.save(tmp / rel, bases)
    else:
        # deflated .npz (compressed bases): tiles a layer does not reach hold zeros
        rel = role.stem + ".npz"
        arrays = {"bases": bases}
        if data.mean is not None:
            arrays["mean"] = np.asarray(data.mean, dtype=dtype)
        np.savez_compressed(tmp / rel, **arrays)
    return rel


def _take_in(src: Path, dst: Path, move: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if move:
        shutil.move(os.fspath(src), os.fspath(dst))
    else:
        shutil.copyfile(src, dst)


def _write_preview(tmp: Path, asset: AssetData, files: dict) -> dict[str, str]:
    """The preview material's textures: tangent-space normals (what UsdPreviewSurface's
    ``normal`` input expects) and UsdPreviewSurface roughness."""
    out = {}
    width, height = (int(x) for x in asset.texel_resolution)
    normal = _pixels(files["normal"], 3)
    hits = rasterize_uvs(asset.mesh, width, height)
    tangent = tangent_space_normals(asset.mesh, normal, hits)
    # stored as 0..1 (the usual normal-map encoding); the shader's scale 2, bias -1 undoes it
    imageio.write_image(tmp / PREVIEW_FILES["normal"], 0.5 * tangent + 0.5, dtype="half")
    out["preview_normal"] = PREVIEW_FILES["normal"]
    if "roughness" in files:
        m = _pixels(files["roughness"], 1)
        # UsdPreviewSurface squares its roughness into the lobe's alpha; Beckmann m ~ alpha
        imageio.write_image(tmp / PREVIEW_FILES["roughness"],
                            np.sqrt(np.clip(np.nan_to_num(m), 0.0, 1.0)), dtype="half")
        out["preview_roughness"] = PREVIEW_FILES["roughness"]
    return out


def _pixels(data: TextureData, channels: int) -> np.ndarray:
    if data.pixels is not None:
        return np.asarray(data.pixels, dtype=np.float64)[..., :channels]
    return imageio.read_image(data.file, AssetError, channels=channels)[0].astype(np.float64)


def _write_payload(folder: Path, name: str, asset: AssetData, written: dict[str, str],
                   layer_files: dict[str, dict[str, str]] | None = None) -> None:
    """The payload layer ``NAME_payload.usd`` of a version folder: mesh, field, material."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade
    root_path = Sdf.Path(f"/{name}")
    layer = _new_crate_layer(folder / layout.payload_name(name))
    stage = Usd.Stage.Open(layer)
    _stage_metadata(stage, root_path)
    UsdGeom.Xform.Define(stage, root_path)
    mesh_prim = _write_mesh(stage, look.mesh_path(root_path), asset)
    field_prim = _write_field(stage, root_path.AppendChild("field"), asset, written,
                              layer_files)
    material = _write_preview_material(stage, look.material_path(root_path, look.FITTED),
                                       asset, written)
    look.write_looks(stage, folder, root_path, material, asset, written)
    mesh_prim.ApplyAPI(BINDING_API)
    binding = mesh_prim.CreateRelationship(Tokens.field, custom=False)
    binding.SetTargets([field_prim.GetPath()])
    _set(mesh_prim, Tokens.texelResolution, Gf.Vec2i(*map(int, asset.texel_resolution)))
    _set(mesh_prim, Tokens.uvPrimvar, asset.uv_primvar)
    UsdShade.MaterialBindingAPI.Apply(mesh_prim).Bind(material)
    layer.Save()


def _write_root(path: Path, name: str, asset: AssetData, data_version: str) -> None:
    """The root layer at ``path``: /NAME (kind component, assetInfo, extentsHint) with the
    payload ``./<data_version>/NAME_payload.usd``, and the lightstage marker in its
    customLayerData (:func:`lightstage.asset.layout.root_marker`)."""
    from pxr import Gf, Kind, Sdf, Usd, UsdGeom, Vt
    root_path = Sdf.Path(f"/{name}")
    layer = _new_crate_layer(path)
    layer.customLayerData = {layout.LAYER_DATA_KEY: layout.root_marker(data_version)}
    stage = Usd.Stage.Open(layer, Usd.Stage.LoadNone)
    _stage_metadata(stage, root_path)
    root = UsdGeom.Xform.Define(stage, root_path).GetPrim()
    stage.SetDefaultPrim(root)
    model = Usd.ModelAPI(root)
    model.SetKind(Kind.Tokens.component)
    model.SetAssetName(name)
    model.SetAssetIdentifier(Sdf.AssetPath(f"./{name}{layout.ROOT_SUFFIX}"))
    model.SetAssetVersion(str(asset.version))
    root.SetAssetInfoByKey("lightstage", {"version": __version__,
                                          "schemaVersion": SCHEMA_VERSION})
    lo, hi = asset.mesh.bounds
    UsdGeom.ModelAPI.Apply(root).SetExtentsHint(Vt.Vec3fArray([Gf.Vec3f(*lo), Gf.Vec3f(*hi)]))
    root.GetPayloads().AddPayload(Sdf.Payload(f"./{data_version}/{layout.payload_name(name)}"))
    look.author_variants(stage, root_path, asset)
    layer.documentation = (f"lightstage asset {name}: a face's reflectance field "
                           "(Debevec et al. 2000) with a preview material")
    layer.Save()


def _new_crate_layer(path: Path):
    """A new ``.usd`` layer in the binary crate format (whatever USD_DEFAULT_FILE_FORMAT
    says)."""
    from pxr import Sdf
    layer = Sdf.Layer.CreateNew(os.fspath(path), args={"format": "usdc"})
    if layer is None:
        raise AssetError(path, "cannot create USD layer")
    return layer


def _stage_metadata(stage, root_path) -> None:
    from pxr import UsdGeom
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    stage.GetRootLayer().defaultPrim = root_path.name


def _set(prim, name: str, value) -> None:
    """Author a schema attribute with the type and variability the schema declares."""
    definition = prim.GetPrimDefinition().GetAttributeDefinition(name)
    if not definition:
        raise AssetError(None, f"{prim.GetTypeName() or prim.GetAppliedSchemas()} declares no "
                               f"attribute {name!r}")
    from pxr import Sdf
    attr = prim.CreateAttribute(name, Sdf.ValueTypeNames.Find(str(definition.GetTypeName())),
                                custom=False, variability=definition.GetVariability())
    attr.Set(value)


def _write_mesh(stage, path, asset: AssetData):
    from pxr import Sdf, UsdGeom, Vt
    m = asset.mesh
    UsdGeom.Scope.Define(stage, path.GetParentPath())
    mesh = UsdGeom.Mesh.Define(stage, path)
    points = m.vertices.astype(np.float32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(m.faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(m.faces.astype(np.int32).ravel()))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(m.normals.astype(np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(asset.uv_primvar,
                                                 Sdf.ValueTypeNames.TexCoord2fArray,
                                                 UsdGeom.Tokens.vertex)
    st.Set(Vt.Vec2fArray.FromNumpy(m.uvs.astype(np.float32)))
    return mesh.GetPrim()


def _write_field(stage, path, asset: AssetData, written: dict[str, str],
                 layer_files: dict[str, dict[str, str]] | None = None):
    from pxr import Gf, Sdf, Vt
    prim = stage.DefinePrim(path, FIELD_TYPE)
    basis = asset.basis
    _set(prim, Tokens.schemaVersion, SCHEMA_VERSION)
    _set(prim, Tokens.basisDirections,
         Vt.Vec3fArray.FromNumpy(basis.directions.astype(np.float32)))
    _set(prim, Tokens.basisSolidAngles,
         Vt.FloatArray.FromNumpy(basis.solid_angles.astype(np.float32)))
    _set(prim, Tokens.basisGrid, Gf.Vec2i(*(basis.grid or (0, 0))))
    _set(prim, Tokens.lightColor, Gf.Vec3f(*map(float, np.ravel(asset.light_color))))
    _set(prim, Tokens.colorSpace, asset.color_space)
    _set(prim, Tokens.eta, float(asset.eta))
    _set(prim, Tokens.texelResolution, Gf.Vec2i(*map(int, asset.texel_resolution)))
    _set(prim, Tokens.compressionMethod, asset.compression)
    _set(prim, Tokens.compressionK, int(asset.k))
    _set(prim, Tokens.compressionTileSize, int(asset.tile_size))
    for key, role in FILES.items():
        if key in written:
            _set(prim, role.attribute, Sdf.AssetPath(f"./{written[key]}"))
    _set(prim, Tokens.provenanceCameras, [c.name for c in asset.cameras])
    _set(prim, Tokens.provenanceCameraModels,
         [json.dumps(camera_model(c)) for c in asset.cameras])
    capture = {"tool": "lightstage", "version": __version__,
               "date": source_date(),
               **asset.capture}
    _set(prim, Tokens.provenanceCapture, json.dumps(capture, sort_keys=True))
    targets = []
    for layer in asset.layers:
        layer_prim = stage.DefinePrim(path.AppendChild(layer.prim_name), LAYER_TYPE)
        _set(layer_prim, Tokens.layerCamera, layer.camera.name)
        if layer.analysis:
            _set(layer_prim, Tokens.layerAnalysis, json.dumps(layer.analysis, sort_keys=True))
        for key, rel in (layer_files or {}).get(layer.prim_name, {}).items():
            _set(layer_prim, LAYER_FILES[key].attribute, Sdf.AssetPath(f"./{rel}"))
        targets.append(layer_prim.GetPath())
    if targets:
        prim.CreateRelationship(Tokens.layers, custom=False).SetTargets(targets)
    return prim


def _write_preview_material(stage, path, asset: AssetData, written: dict[str, str]):
    """A UsdPreviewSurface: albedo -> diffuseColor, tangent-space normals -> normal,
    roughness -> roughness, the skin's eta -> ior, through one primvar reader of the UVs."""
    from pxr import UsdGeom
    UsdGeom.Scope.Define(stage, path.GetParentPath())
    material, surface, reader = look.preview_material(stage, path, asset.uv_primvar)

    def texture(name: str, file: str, output: str, colour: bool = False, **inputs):
        tex = _shader(stage, path.AppendChild(name), "UsdUVTexture")
        look.tag_texture(_input(tex, "file"), file, asset.color_space, colour)
        _input(tex, "st").ConnectToSource(reader.ConnectableAPI(), "result")
        # linear EXRs: colour in the asset's space ("auto": float data has no transfer
        # function; "raw" would read as non-colour data, e.g. in Blender), data "raw"
        _input(tex, "sourceColorSpace").Set("auto" if colour else "raw")
        for key, value in inputs.items():
            _input(tex, key).Set(value)
        return tex, output

    def connect(input_name: str, source):
        tex, output = source
        out = tex.CreateOutput(output, _sdr_type("UsdUVTexture", output, output=True))
        _input(surface, input_name).ConnectToSource(out)

    connect("diffuseColor", texture("albedoTexture", written["albedo"], "rgb", colour=True))
    connect("normal", texture("normalTexture", written["preview_normal"], "rgb",
                              scale=(2.0, 2.0, 2.0, 1.0), bias=(-1.0, -1.0, -1.0, 0.0)))
    if "preview_roughness" in written:
        connect("roughness", texture("roughnessTexture", written["preview_roughness"], "r"))
    _input(surface, "ior").Set(float(asset.eta))
    _input(surface, "metallic").Set(0.0)
    return material

