"""Reading a lightstage asset: :func:`open_asset_view` gives an :class:`AssetView`, the
field's metadata and the resolved paths of its files, as the relight and render tools read it
(:func:`lightstage.asset.texel_field.open_texel_asset` builds the decoded texel field on it).

Assets in every layout :mod:`lightstage.asset.layout` knows open, given their root layer (or,
for the old ``NAME/NAME.usd`` layout, their folder).
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lightstage.asset import integrity, layout, plugin_path
from lightstage.asset.names import (BINDING_API, FIELD_TYPE, FILES, LAYER_FILES, LAYER_TYPE,
                                    PREVIEW_FILES, SCHEMA_VERSION, FileRole, Tokens,
                                    camera_from_model)
from lightstage.core import imageio
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.errors import AssetError, tf_message
from lightstage.core.log import get_logger, native_messages
from lightstage.core.mesh import Mesh

log = get_logger(__name__)


@dataclass
class AssetView:
    """A published asset as the relight and render tools read it.

    root:          the root layer (``NAME.usd``, or ``NAME/NAME.usd`` in the old layout)
    directory:     the folder of the version read (``NAME.data/vNNNN``; the old layout's
                   ``NAME/``), where the payload and every file of the asset lie
    format:        the asset's layout format (:data:`lightstage.asset.layout.FORMAT`)
    name, version: from assetInfo
    field_path, mesh_path: the prims (the mesh bound to the field)
    files:         every :data:`FILES` key -> the resolved absolute path (None: not in the
                   asset, or not found; ``asset_paths`` has what the layer says)
    preview:       the preview material's textures (``normal``, ``roughness``) -> path
    cameras:       the source cameras; ``capture`` the provenance dict
    stage:         the open ``Usd.Stage`` (payload loaded)
    layers:        the per-camera layers of a layered field (:class:`LayerView`, in the
                   order of the field's ``lightStage:layers``); empty otherwise
    """

    root: Path
    directory: Path
    format: int
    name: str
    version: str
    field_path: str
    mesh_path: str | None
    uv_primvar: str
    schema_version: int
    texel_resolution: tuple[int, int]
    basis: LightBasis | None
    light_color: np.ndarray
    color_space: str
    eta: float
    compression: str
    k: int
    tile_size: int
    files: dict[str, Path | None]
    asset_paths: dict[str, str]
    preview: dict[str, Path]
    cameras: list[Camera]
    capture: dict
    stage: object = field(repr=False, default=None)
    layers: list["LayerView"] = field(default_factory=list)

    @property
    def n_lights(self) -> int:
        return 0 if self.basis is None else len(self.basis)

    def image(self, key: str) -> np.ndarray:
        """Pixels ``float32 (H, W, C)`` of the image ``key`` (e.g. ``albedo``), of the texel
        resolution (else AssetError naming the file)."""
        return read_texel_image(self._file(key), self.texel_resolution)

    def shadow_bits(self) -> np.ndarray:
        """The packed shadow map, ``uint32 (H, W, ceil(n / 32))`` (see
        :func:`unpack_shadow_bits`)."""
        return read_texel_image(self._file("shadow_maps"), self.texel_resolution, "uint32")

    def bases(self, component: str) -> tuple[np.ndarray, np.ndarray | None]:
        """``(bases, mean or None)`` of the ``diffuse`` or ``specular`` component."""
        return read_bases(self._file(f"{component}_bases"))

    def mesh(self) -> Mesh:
        """The bound mesh, as written (stage frame, per-vertex UVs and normals)."""
        from pxr import UsdGeom
        if self.mesh_path is None:
            raise AssetError(self.root, "no mesh is bound to the field")
        m = UsdGeom.Mesh(self.stage.GetPrimAtPath(self.mesh_path))
        counts = np.asarray(m.GetFaceVertexCountsAttr().Get())
        if np.any(counts != 3):
            raise AssetError(self.root, f"{self.mesh_path} is not a triangle mesh")
        st = UsdGeom.PrimvarsAPI(m).GetPrimvar(self.uv_primvar)
        return Mesh(np.asarray(m.GetPointsAttr().Get()),
                    np.asarray(m.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3),
                    np.asarray(st.ComputeFlattened()) if st else None,
                    np.asarray(m.GetNormalsAttr().Get()), m.GetPrim().GetName())

    def _file(self, key: str) -> Path:
        p = self.files.get(key)
        if p is None:
            raise AssetError(self.root, f"the asset has no {FILES[key].attribute} file"
                             + (f" ({self.asset_paths[key]} not found)"
                                if key in self.asset_paths else ""))
        return p


@dataclass
class LayerView:
    """One layer (a LightStageFieldLayer prim) of a published layered field.

    name, prim_path:  the prim's name and path
    camera_name:      ``lightStage:layer:camera``; ``camera`` its model from the field's
                      provenance (None if the field has none of that name)
    files:            every :data:`LAYER_FILES` key -> the resolved absolute path (None: not
                      set or not found; ``asset_paths`` has what the layer says)
    analysis:         ``lightStage:layer:analysis``: what the steps decided for the camera
                      (flagged lights, eta, separation, ...; empty if not recorded)
    """

    root: Path
    name: str
    prim_path: str
    camera_name: str
    camera: Camera | None
    files: dict[str, Path | None]
    asset_paths: dict[str, str]
    analysis: dict
    texel_resolution: tuple[int, int] | None = None      # the field's (width, height)

    def image(self, key: str) -> np.ndarray:
        """Pixels ``float32 (H, W, C)`` of the layer's image ``key`` (e.g. ``coverage``), of the
        texel resolution (else AssetError naming the file)."""
        return read_texel_image(self._file(key), self.texel_resolution)

    def shadow_bits(self) -> np.ndarray:
        """The layer's packed shadow map, ``uint32 (H, W, ceil(n / 32))``."""
        return read_texel_image(self._file("shadow_maps"), self.texel_resolution, "uint32")

    def bases(self, component: str) -> tuple[np.ndarray, np.ndarray | None]:
        """``(bases, mean or None)`` of the layer's ``diffuse`` or ``specular`` component."""
        return read_bases(self._file(f"{component}_bases"))

    def _file(self, key: str) -> Path:
        p = self.files.get(key)
        if p is None:
            raise AssetError(self.root, f"layer {self.prim_path} has no "
                             f"{LAYER_FILES[key].attribute} file"
                             + (f" ({self.asset_paths[key]} not found)"
                                if key in self.asset_paths else ""))
        return p


def read_texel_image(path: Path, texel_resolution, dtype: str = "float") -> np.ndarray:
    """Pixels of a per-texel image of the asset, which must be ``texel_resolution`` (width,
    height) in size: an image of another size is an AssetError naming the file."""
    pixels = imageio.read_image(path, AssetError, dtype=dtype)[0]
    if texel_resolution is not None:
        W, H = texel_resolution
        if pixels.shape[:2] != (H, W):
            raise AssetError(path, f"is {pixels.shape[1]}x{pixels.shape[0]}; the field's texel "
                             f"resolution is {W}x{H}")
    return pixels


def _asset_files(prim, roles: dict[str, FileRole]) -> tuple[dict, dict]:
    """``(key -> resolved path or None, key -> authored asset path)`` of a prim's files."""
    files, asset_paths = {}, {}
    for key, role in roles.items():
        value = prim.GetAttribute(role.attribute).Get()
        if value is None or not value.path:
            files[key] = None
            continue
        asset_paths[key] = value.path
        files[key] = Path(value.resolvedPath) if value.resolvedPath else None
    return files, asset_paths


def layer_prims(field_prim) -> list:
    """The field's layer prims, in the order of its ``lightStage:layers`` targets."""
    rel = field_prim.GetRelationship(Tokens.layers)
    if not rel:
        return []
    stage = field_prim.GetStage()
    return [stage.GetPrimAtPath(t) for t in rel.GetTargets()]


#: numpy parses an ``.npy`` header with ``ast.literal_eval``, and CPython 3.11's AST
#: constructor is not safe on several threads at once (python/cpython#106905: "AST
#: constructor recursion depth mismatch"); the renderer reads a face's layer files on
#: several threads, so bases files are read one at a time (the images beside them are not).
_NPY_LOCK = threading.Lock()


def read_bases(path) -> tuple[np.ndarray, np.ndarray | None]:
    """``(bases, mean or None)`` from a ``.npy`` or ``.npz`` bases file."""
    path = Path(path)
    try:
        with _NPY_LOCK:
            if path.suffix.lower() == ".npz":
                with np.load(path) as z:
                    if "bases" not in z:
                        raise AssetError(path, "the .npz has no 'bases' array")
                    return z["bases"], (z["mean"] if "mean" in z else None)
            return np.load(path), None
    except AssetError:
        raise
    except Exception as e:     # OSError, ValueError, BadZipFile, EOFError, zlib.error, ...
        raise AssetError(path, f"cannot read bases: {e}") from None


def find_field(stage):
    """The asset's LightStageReflectanceField prim and the mesh bound to it (or None)."""
    fields = [p for p in stage.Traverse() if p.GetTypeName() == FIELD_TYPE]
    meshes = [p for p in stage.Traverse() if p.HasAPI(BINDING_API)]
    return fields, meshes


def open_stage(root: Path, load_payloads: bool = True, check_files: bool = True):
    """The asset's ``Usd.Stage``, re-reading layers this process had open from earlier
    versions of the files (USD keeps one copy of each layer per process).

    ``check_files``: every file the version folder records present and of its size, else
    AssetError naming it (:mod:`lightstage.asset.integrity`; validate reports them itself).
    A payload that does not load, and any USD composition error, is an AssetError."""
    from pxr import Usd
    root = Path(root)
    if not root.is_file():
        raise AssetError(root, "asset not found")
    reload_cached_layers(root, force=False)
    with native_messages(log, os.fspath(root)):
        try:
            stage = Usd.Stage.Open(os.fspath(root), Usd.Stage.LoadNone)
        except Exception as e:      # a root layer USD cannot parse
            raise AssetError(root, f"cannot open the USD stage: {tf_message(e)}") from None
        if stage is None:
            raise AssetError(root, "cannot open the USD stage")
        layer = stage.GetRootLayer()
        layout.check_format(root, layer)
        if check_files and dict(layer.customLayerData).get(layout.LAYER_DATA_KEY) is not None:
            # every recorded file present and of its size, before USD or a reader opens one
            integrity.check(layout.version_folder(root, layer))
        if load_payloads:
            try:
                stage.Load()
            except Exception as e:
                raise AssetError(root, f"cannot load the payload: {tf_message(e)}") from None
            errors = composition_errors(stage)
            if errors:
                raise AssetError(root, "USD composition errors: " + "; ".join(errors))
    return stage


def composition_errors(stage) -> list[str]:
    """The stage's composition errors (unresolved payloads and references, bad layers), each
    naming the prim and the layer or file, as the user should see them."""
    get = getattr(stage, "GetCompositionErrors", None)
    if get is None:
        return []
    return [tf_message(e.GetErrorMessage() if hasattr(e, "GetErrorMessage") else e)
            for e in get()]


def open_asset_view(path) -> AssetView:
    """Open a published asset (its root layer; an old-layout asset also by its folder) and
    read the field's metadata and files; raises :class:`~lightstage.core.errors.AssetError`
    when it cannot (also for a layout format this lightstage does not read)."""
    plugin_path.require(AssetError)
    from pxr import Usd
    root = layout.asset_root(path)
    stage = open_stage(root)
    fields, meshes = find_field(stage)
    if len(fields) != 1:
        raise AssetError(root, f"expected one {FIELD_TYPE} prim, found {len(fields)}")
    prim = fields[0]
    version = int(prim.GetAttribute(Tokens.schemaVersion).Get() or 0)
    if version > SCHEMA_VERSION:
        raise AssetError(root, f"written with lightStage:schemaVersion {version}; this "
                               f"lightstage reads up to {SCHEMA_VERSION}")
    bound = [m for m in meshes
             if prim.GetPath() in m.GetRelationship(Tokens.field).GetTargets()]
    mesh = bound[0] if bound else None
    get = lambda name: prim.GetAttribute(name).Get()  # noqa: E731
    files, asset_paths = _asset_files(prim, FILES)
    texel_resolution = tuple(int(x) for x in get(Tokens.texelResolution) or ())
    if len(texel_resolution) != 2 or min(texel_resolution) < 1:
        raise AssetError(root, f"{Tokens.texelResolution} is {texel_resolution}, not a width "
                         "and a height")
    directory = layout.version_folder(root, stage.GetRootLayer())
    preview = {}
    for name, rel in PREVIEW_FILES.items():
        p = directory / rel
        if p.is_file():
            preview[name] = p
    basis = None
    directions = get(Tokens.basisDirections)
    solid_angles = get(Tokens.basisSolidAngles)
    grid = tuple(get(Tokens.basisGrid) or (0, 0))
    n = len(directions) if directions is not None else 0
    if n and solid_angles is not None and len(solid_angles) == n \
            and (grid == (0, 0) or grid[0] * grid[1] == n):
        basis = LightBasis(np.asarray(directions, dtype=np.float64),
                           np.asarray(solid_angles, dtype=np.float64),
                           None if grid == (0, 0) else grid)
    names = list(get(Tokens.provenanceCameras) or [])
    models = list(get(Tokens.provenanceCameraModels) or [])
    cameras = []
    for cam_name, model in zip(names, models):
        with contextlib.suppress(ValueError, KeyError, TypeError):
            cameras.append(camera_from_model(cam_name, json.loads(model)))
    try:
        capture = json.loads(get(Tokens.provenanceCapture) or "{}")
    except ValueError:
        capture = {}
    by_name = {c.name: c for c in cameras}
    layers = []
    for layer in layer_prims(prim):
        if not layer or layer.GetTypeName() != LAYER_TYPE:
            raise AssetError(root, f"{prim.GetPath()}: lightStage:layers targets "
                             f"{layer.GetPath() if layer else 'a missing prim'}, which is not "
                             f"a {LAYER_TYPE}")
        camera_name = layer.GetAttribute(Tokens.layerCamera).Get() or ""
        layer_files, layer_paths = _asset_files(layer, LAYER_FILES)
        try:
            analysis = json.loads(layer.GetAttribute(Tokens.layerAnalysis).Get() or "{}")
        except ValueError:
            raise AssetError(root, f"{layer.GetPath()}: {Tokens.layerAnalysis} is not "
                                   "JSON") from None
        layers.append(LayerView(root, layer.GetName(), str(layer.GetPath()), camera_name,
                                by_name.get(camera_name), layer_files, layer_paths, analysis,
                                texel_resolution))
    # every file the field and its layers author must be there (for an asset without file
    # records this is the only check before a reader needs the file)
    for where, roles, found, authored in [(str(prim.GetPath()), FILES, files, asset_paths)] + [
            (lay.prim_path, LAYER_FILES, lay.files, lay.asset_paths) for lay in layers]:
        for key, path in authored.items():
            if found.get(key) is None:
                raise AssetError(directory / path, f"{where} {roles[key].attribute}: file not "
                                 "found")
    info = Usd.ModelAPI(stage.GetDefaultPrim()) if stage.GetDefaultPrim() else None
    return AssetView(
        root=root, directory=directory, format=layout.check_format(root, stage.GetRootLayer()),
        name=(info.GetAssetName() if info else None) or root.stem,
        version=(info.GetAssetVersion() if info else None) or "",
        field_path=str(prim.GetPath()), mesh_path=str(mesh.GetPath()) if mesh else None,
        uv_primvar=(mesh.GetAttribute(Tokens.uvPrimvar).Get() if mesh else None) or "st",
        schema_version=version,
        texel_resolution=texel_resolution,
        basis=basis, light_color=np.asarray(get(Tokens.lightColor), dtype=np.float64),
        color_space=get(Tokens.colorSpace), eta=float(get(Tokens.eta)),
        compression=str(get(Tokens.compressionMethod)),
        k=int(get(Tokens.compressionK)),
        tile_size=int(get(Tokens.compressionTileSize)),
        files=files, asset_paths=asset_paths, preview=preview, cameras=cameras, capture=capture,
        stage=stage, layers=layers)


def reload_cached_layers(root: Path, force: bool = True) -> None:
    """The asset's root layer and its current payload, if this process has them open, re-read
    from disk (after a publish, or when another process published since: USD keeps one copy
    of each layer per process); layers with unsaved edits are left alone unless ``force``, and
    without ``force`` a layer unchanged on disk is not re-read (USD's own check of its
    modification time: a reload resyncs every open stage that composes the layer, so a
    renderer opening the asset would see its scene's geometry change)."""
    from pxr import Sdf
    root = Path(root)
    layer = Sdf.Layer.Find(os.fspath(root))
    if layer is not None and (force or not layer.dirty):
        with contextlib.suppress(Exception):
            layer.Reload(force=force)
    folder = layout.version_folder(root, layer) if layer is not None else root.parent
    payload = Sdf.Layer.Find(os.fspath(folder / layout.payload_name(root.stem)))
    if payload is not None and (force or not payload.dirty):
        with contextlib.suppress(Exception):
            payload.Reload(force=force)
