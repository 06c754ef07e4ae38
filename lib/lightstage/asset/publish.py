"""``lightstage publish``'s library steps: a reflectance field baked into texture space,
compressed and published as a USD asset (the publish stage of :mod:`lightstage.plan`).

1. **Bake** (:class:`lightstage.texture.bake.Baker`, :func:`make_baker`): the field's geometry
   (or another mesh in the stage frame) rasterised into texels; each camera's functions
   resampled into the texels it sees, a layer per camera, with its blend weight; the fitted
   maps blended over the cameras.
2. **Compress** (:func:`lightstage.texture.compress.compress_layer`): per layer, tile by tile, the
   diffuse and specular parts as coefficient images and bases (``pca`` per 64-texel tile, or
   the paper's ``dct``); the shadow maps packed in bits.
3. **Publish** (:func:`publish_layers`, :func:`lightstage.asset.write.write_asset`): a layered
   LightStageReflectanceField (one LightStageFieldLayer per camera) bound to the mesh, written
   aside, validated and swapped into place atomically, so a failure or a kill leaves the
   previous version intact.

What the earlier steps decided comes from the field, never a default here
(:func:`asset_data`): ``lightStage:eta`` is the analysis' eta, each layer's
``lightStage:layer:analysis`` holds its camera's flagged lights, separation and analysis
settings, and the colour space is the cameras'. Memory is bounded by one texel tile's
functions plus the coefficient images.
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
    data = asset_data(field, baker, layers, baker.maps(), out, compression=compression, k=k,
                      version=version, mesh=mesh, executor=executor)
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


def asset_data(field: ReflectanceField, baker: Baker, layers: list[compress.CompressedLayer],
               maps: dict[str, np.ndarray], out, *, compression: str, k: int, version: str,
               mesh=None, executor: str) -> write.AssetData:
    """The :class:`lightstage.asset.write.AssetData` of a baked and compressed field, to be
    published at ``out``. Its provenance records paths relative to ``out``'s folder (or
    none), so that two runs of the same work in different places compare equal but for
    ``executor``."""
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
            shadow_maps=layer.shadow_bits,
            analysis=camera_decisions(field, layer.camera)))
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
