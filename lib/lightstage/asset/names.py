"""The asset's vocabulary: the lightStage schema's names, the files of the field and how
values are encoded in them; one table, as usdLux's ``UsdLuxTokens``.

- :class:`Tokens`: every property name ``schemas/schema.usda`` declares (tests/asset/test_schema.py
  holds the two equal), so no other module spells a ``lightStage:`` name in a literal.
- :data:`FILES`, :data:`LAYER_FILES`, :data:`PREVIEW_FILES`: every file of the field (and of a
  layer), the attribute naming it and where it goes inside the asset's data folder
  (:mod:`lightstage.asset.layout` says where that folder is).
- Encodings shared by the writer and the reader: the packed shadow bits, the camera models of
  the provenance.

Importing this module registers the lightStage schema plugin (:mod:`lightstage.asset.plugin_path`)
before ``pxr`` builds its schema registry; every module of the package that uses ``pxr``
imports it first.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from lightstage.asset import plugin_path

plugin_path.register()  # before the first ``from pxr import Usd`` of this process, if any

from lightstage.core.camera import Camera  # noqa: E402
# the shadow map's bit layout, defined with the texture that packs it
from lightstage.texture.compress import (  # noqa: E402,F401
    pack_shadow_bits, shadow_channels, unpack_shadow_bits,
)


class Tokens:
    """Every property the lightStage schema declares, by a Python name: the part after
    ``lightStage:``, its namespaces joined in camel case (``lightStage:basis:directions`` ->
    ``basisDirections``)."""

    schemaVersion = "lightStage:schemaVersion"
    basisDirections = "lightStage:basis:directions"
    basisSolidAngles = "lightStage:basis:solidAngles"
    basisGrid = "lightStage:basis:grid"
    lightColor = "lightStage:lightColor"
    colorSpace = "lightStage:colorSpace"
    eta = "lightStage:eta"
    texelResolution = "lightStage:texelResolution"
    compressionMethod = "lightStage:compression:method"
    compressionK = "lightStage:compression:k"
    compressionTileSize = "lightStage:compression:tileSize"
    diffuseCoefficients = "lightStage:diffuse:coefficients"
    diffuseBases = "lightStage:diffuse:bases"
    specularCoefficients = "lightStage:specular:coefficients"
    specularBases = "lightStage:specular:bases"
    specularViewDirections = "lightStage:specular:viewDirections"
    shadowMaps = "lightStage:shadowMaps"
    mapsNormal = "lightStage:maps:normal"
    mapsAlbedo = "lightStage:maps:albedo"
    mapsSpecularIntensity = "lightStage:maps:specularIntensity"
    mapsSpecularEnergy = "lightStage:maps:specularEnergy"
    mapsRoughness = "lightStage:maps:roughness"
    mapsAlpha0 = "lightStage:maps:alpha0"
    mapsAlpha1 = "lightStage:maps:alpha1"
    mapsCoverage = "lightStage:maps:coverage"
    layers = "lightStage:layers"
    provenanceCameras = "lightStage:provenance:cameras"
    provenanceCameraModels = "lightStage:provenance:cameraModels"
    provenanceCapture = "lightStage:provenance:capture"
    layerCamera = "lightStage:layer:camera"
    layerCoverage = "lightStage:layer:coverage"
    field = "lightStage:field"
    layerAnalysis = "lightStage:layer:analysis"
    uvPrimvar = "lightStage:uvPrimvar"

    @classmethod
    def all(cls) -> dict[str, str]:
        """Python name -> property name, for every token."""
        return {k: v for k, v in vars(cls).items() if isinstance(v, str)
                and v.startswith("lightStage:")}


#: the schema's names, as registered by the plugin
FIELD_TYPE = "LightStageReflectanceField"
LAYER_TYPE = "LightStageFieldLayer"
BINDING_API = "LightStageFieldBindingAPI"
#: the version of the schema the asset's prims follow (lightStage:schemaVersion)
SCHEMA_VERSION = 1
COMPRESSION_METHODS = ("none", "pca", "dct")
DEFAULT_COLOR_SPACE = "Linear Rec.709 (sRGB)"
#: tile edge of the coefficient EXRs when the compression has no tiles of its own
DEFAULT_EXR_TILE = 64


@dataclass(frozen=True)
class FileRole:
    """One file of the asset: the field attribute naming it, where it goes in the folder
    (without extension), its default pixel type and whether it is an image or bases."""

    attribute: str
    stem: str
    dtype: str = "half"
    kind: str = "image"            # "image" (an EXR) or "bases" (.npy / .npz)
    tiled: bool = False


#: every file of the reflectance field, by the key AssetData and AssetView use for it
FILES: dict[str, FileRole] = {
    "diffuse_coefficients": FileRole(Tokens.diffuseCoefficients,
                                     "field/diffuse_coefficients", "half", tiled=True),
    "diffuse_bases": FileRole(Tokens.diffuseBases, "field/diffuse_bases", kind="bases"),
    "specular_coefficients": FileRole(Tokens.specularCoefficients,
                                      "field/specular_coefficients", "half", tiled=True),
    "specular_bases": FileRole(Tokens.specularBases, "field/specular_bases",
                               kind="bases"),
    "specular_view_directions": FileRole(Tokens.specularViewDirections,
                                         "field/specular_view_directions", "float"),
    "shadow_maps": FileRole(Tokens.shadowMaps, "field/shadow_maps", "uint32"),
    "normal": FileRole(Tokens.mapsNormal, "maps/normal", "float"),
    "albedo": FileRole(Tokens.mapsAlbedo, "maps/albedo", "half"),
    "specular_intensity": FileRole(Tokens.mapsSpecularIntensity,
                                   "maps/specular_intensity", "half"),
    "specular_energy": FileRole(Tokens.mapsSpecularEnergy, "maps/specular_energy", "half"),
    "roughness": FileRole(Tokens.mapsRoughness, "maps/roughness", "half"),
    "alpha0": FileRole(Tokens.mapsAlpha0, "maps/alpha0", "half"),
    "alpha1": FileRole(Tokens.mapsAlpha1, "maps/alpha1", "half"),
    "coverage": FileRole(Tokens.mapsCoverage, "maps/coverage", "half"),
}
#: the fitted maps (AssetData.maps keys)
MAP_KEYS = ("normal", "albedo", "specular_intensity", "specular_energy", "roughness", "alpha0",
            "alpha1", "coverage")
#: what every asset must have
REQUIRED = ("diffuse_coefficients", "normal", "albedo", "coverage")
#: the files of a layer (a LightStageFieldLayer prim), by the key LayerData and LayerView use;
#: stems relative to the layer's folder ``field/<layer>/``
LAYER_FILES: dict[str, FileRole] = {
    "coverage": FileRole(Tokens.layerCoverage, "coverage", "half"),
    "diffuse_coefficients": FileRole(Tokens.diffuseCoefficients, "diffuse_coefficients",
                                     "half", tiled=True),
    "diffuse_bases": FileRole(Tokens.diffuseBases, "diffuse_bases", kind="bases"),
    "specular_coefficients": FileRole(Tokens.specularCoefficients,
                                      "specular_coefficients", "half", tiled=True),
    "specular_bases": FileRole(Tokens.specularBases, "specular_bases", kind="bases"),
    "specular_view_directions": FileRole(Tokens.specularViewDirections,
                                         "specular_view_directions", "float"),
    "shadow_maps": FileRole(Tokens.shadowMaps, "shadow_maps", "uint32"),
}
#: what every layer must have
LAYER_REQUIRED = ("coverage", "diffuse_coefficients")
#: the field prim's files that a layered field keeps in its layers instead (a layered asset
#: needs no field-level diffuse coefficients)
PER_LAYER = ("diffuse_coefficients", "diffuse_bases", "specular_coefficients", "specular_bases",
             "specular_view_directions", "shadow_maps")
PREVIEW_FILES = {"normal": "preview/normal_tangent.exr", "roughness": "preview/roughness.exr"}


def expected_channels(key: str, n_lights: int, k: int, bases: int | None = None
                      ) -> int | None:
    """Channel count the file ``key`` (of the field or of a layer) must have (None: not an
    image); a coefficient image has one channel per basis (``bases``, when known), else k."""
    role = FILES.get(key) or LAYER_FILES[key]
    if role.kind != "image":
        return None
    if key.endswith("_coefficients"):
        return k if bases is None else int(bases)
    if key == "shadow_maps":
        return shadow_channels(n_lights)
    return 3 if key in ("normal", "albedo", "specular_view_directions") else 1


def bases_counts(method: str, k: int, channels: int) -> tuple[int, ...]:
    """How many bases a bases file of ``channels`` colour channels may hold: k, or for
    ``dct`` also C k (k frequencies per colour channel); for ``pca`` and one channel (the
    specular component, whose rank may be lower than the diffuse k) 1 to k."""
    if method == "pca" and channels == 1:
        return tuple(range(1, int(k) + 1))
    return (k, channels * k) if method == "dct" else (k,)


def layer_prim_name(camera_name: str) -> str:
    """A valid USD prim name for a camera's layer: the camera's name with every character
    that is not a letter, digit or underscore replaced by ``_`` (``_`` first if it starts
    with a digit)."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", camera_name) or "camera"
    return f"_{name}" if name[0].isdigit() else name


def camera_model(camera: Camera) -> dict:
    """A source camera as lightStage:provenance:cameraModels stores it (JSON)."""
    d = {"K": camera.K.tolist(), "world_to_camera": camera.camera_from_world.tolist(),
         "size": [camera.width, camera.height], "projection": camera.projection}
    if camera.distortion is not None:
        d["distortion"] = camera.distortion.tolist()
    return d


def camera_from_model(name: str, model: dict) -> Camera:
    """The inverse of :func:`camera_model`; raises KeyError, TypeError or ValueError on a
    model that does not parse."""
    return Camera(name, int(model["size"][0]), int(model["size"][1]), model["K"],
                  model["world_to_camera"], model.get("distortion"),
                  model.get("projection", "pinhole"))
