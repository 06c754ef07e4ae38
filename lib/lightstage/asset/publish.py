"""``lightstage publish``: a reflectance field baked into texture space, compressed and
published as a USD asset.

1. **Bake** (:class:`lightstage.texture.bake.Baker`): the field's geometry (or another mesh in the
   stage frame) rasterised into texels; each camera's functions resampled into the texels it
   sees, a layer per camera, with its blend weight; the fitted maps blended over the cameras.
2. **Compress** (:func:`lightstage.texture.compress.compress_layer`): per layer, tile by tile, the
   diffuse and specular parts as coefficient images and bases (``pca`` per 64-texel tile, or
   the paper's ``dct``); the shadow maps packed in bits.
3. **Publish** (:func:`lightstage.asset.write.write_asset`): a layered LightStageReflectanceField (one
   LightStageFieldLayer per camera) bound to the mesh, written aside, validated and swapped
   into place atomically, so a failure or a kill leaves the previous version intact.

Memory is bounded by one texel tile's functions plus the coefficient images.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightstage.texture import compress
from lightstage.asset import write
from lightstage.asset.names import MAP_KEYS
from lightstage.texture.bake import Baker
from lightstage.core.errors import LightstageError
from lightstage.field.store import ReflectanceField
from lightstage.core.log import get_logger

log = get_logger(__name__)


@dataclass
class PublishOptions:
    """Settings of :func:`publish_field`.

    mesh:         a mesh in the stage frame with UVs (default: the field's geometry)
    compression:  ``pca`` or ``dct`` (:data:`lightstage.texture.compress.METHODS`)
    k:            coefficients per texel and component (per colour channel for dct)
    resolution:   texture edge in texels (default: about one texel per camera pixel on the
                  face, :func:`lightstage.texture.space.default_resolution`)
    version:      the asset's version (assetInfo)
    """

    mesh: Path | None = None
    provenance: dict | None = None       # entries added to (None: removed from) the provenance
    compression: str = compress.DEFAULT_METHOD
    k: int = compress.DEFAULT_K
    resolution: int | None = None
    version: str = "1"


def publish_field(field_path, out, options: PublishOptions | None = None) -> Path:
    """Bake, compress and publish the field at ``field_path`` as the asset folder ``out``
    (``out`` may also name its ``.usd``); returns the root layer."""
    options = options or PublishOptions()
    t0 = time.perf_counter()
    field = ReflectanceField.open(field_path)
    log.info("read field %s: %d camera(s), %d lights", field.path, len(field.cameras),
             len(field.basis))
    if options.compression not in compress.METHODS:
        raise LightstageError(None, f"--compression {options.compression!r}: choose from "
                                    f"{', '.join(compress.METHODS)}")
    try:
        compress.make_codec(options.compression, field.basis, options.k)   # fail early
    except ValueError as e:
        raise LightstageError(field.path, str(e)) from None
    except LightstageError as e:
        raise LightstageError(field.path, e.problem) from None
    spaces = {field.color_space(c) for c in field.cameras}
    if len(spaces) != 1:
        raise LightstageError(field.path, f"the cameras are in different colour spaces "
                                          f"{sorted(spaces)}; one asset needs one")
    baker = make_baker(field, options)
    layers = []
    for camera in field.cameras:
        t = time.perf_counter()
        layer = compress.compress_layer(baker, camera, options.compression, options.k)
        log.info("camera %s: %d texels baked and compressed (%s, k=%d) in %.1f s", camera,
                 int((layer.weight > 0).sum()), options.compression, options.k,
                 time.perf_counter() - t)
        layers.append(layer)
    root = publish_layers(field, baker, layers, out, options)
    log.info("wrote %s in %.1f s (%d x %d texels, %d layer(s))", root,
             time.perf_counter() - t0, *baker.texel_resolution, len(layers))
    return root


def make_baker(field: ReflectanceField, options: PublishOptions) -> Baker:
    """The bake of ``field`` for ``options`` (texture size, mesh, the compression's tile)."""
    return Baker(field, options.mesh, options.resolution, tile=compress.PCA_TILE)


def publish_layers(field: ReflectanceField, baker: Baker, layers: list[compress.CompressedLayer],
                   out, options: PublishOptions) -> Path:
    """Publish compressed layers (with the bake's maps) as the asset whose root layer is
    ``out`` (``X.usd``, its data in ``X.data/``: :mod:`lightstage.asset.layout`); the field is
    the input it may not replace."""
    return write.write_asset(out, asset_data(field, baker, layers, baker.maps(), options),
                             inputs=[field.path])


def asset_data(field: ReflectanceField, baker: Baker, layers: list[compress.CompressedLayer],
               maps: dict[str, np.ndarray], options: PublishOptions) -> write.AssetData:
    """The :class:`lightstage.asset.write.AssetData` of a baked and compressed field."""
    layer_data = []
    for layer in layers:
        layer_data.append(write.LayerData(
            camera=field.camera(layer.camera),
            coverage=layer.weight,
            diffuse_coefficients=_half(layer.diffuse.coefficients),
            diffuse_bases=_bases(layer.diffuse),
            specular_coefficients=_half(layer.specular.coefficients),
            specular_bases=_bases(layer.specular),
            specular_view_directions=layer.view_directions,
            shadow_maps=layer.shadow_bits))
    attrs = field.attrs
    prov = attrs.get("provenance", {}) or {}
    capture = {"path": prov.get("capture"), "checksum": prov.get("manifest_sha256"),
               "subject": prov.get("subject"), "captured": prov.get("created"),
               "field": str(field.path.resolve()),
               "publish": {"compression": options.compression, "k": int(options.k),
                           "resolution": int(baker.resolution),
                           "mesh": str(options.mesh) if options.mesh else "field geometry",
                           "analysed": [c for c in field.cameras if baker.analysed[c]]}}
    for key, value in (options.provenance or {}).items():
        if value is None:
            capture.pop(key, None)
        else:
            capture[key] = value
    return write.AssetData(
        mesh=baker.mesh, texel_resolution=baker.texel_resolution, basis=field.basis,
        maps={k: v for k, v in maps.items() if k in MAP_KEYS},
        compression=options.compression, k=int(options.k),
        tile_size=int(compress.PCA_TILE if options.compression == "pca" else 0),
        light_color=tuple(float(c) for c in attrs.get("light_color_divided", (1, 1, 1))),
        color_space=field.color_space(field.cameras[0]),
        cameras=[field.camera(c) for c in field.cameras], capture=capture,
        version=str(options.version), layers=layer_data)


def _half(coefficients: np.ndarray) -> write.TextureData:
    return write.TextureData(pixels=coefficients, dtype="half")


def _bases(component: compress.Component) -> write.BasesData:
    """Bases (and mean) as half floats, as the asset stores them."""
    mean = None if component.mean is None else component.mean.astype(np.float16)
    return write.BasesData(bases=component.bases.astype(np.float16), mean=mean)
