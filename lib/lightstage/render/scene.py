"""The scene reader: a USD stage as render items, the way Hydra's scene delegate hands a stage
to a render delegate, with change tracking.

``SceneReader(stage)`` turns the stage into :class:`RenderItems`: cameras (evaluated per time),
the light rig (``usdlights``), meshes bound to a lightStage reflectance field (the face), other
meshes with their UsdPreviewSurface diffuse colour (drawn with a simple fallback), and render
settings (UsdRender). Everything is converted to the stage frame of the package: metres, +Y up,
whatever the stage's ``metersPerUnit`` and ``upAxis`` (referenced assets are composed into the
stage's own units by USD; their own metadata is noted when they differ).

A ``Usd.Notice.ObjectsChanged`` listener records which prims changed; :meth:`SceneReader.items`
re-reads only the categories those prims belong to, so moving the camera or turning the dome
does not re-read meshes, and nothing reloads a face asset's data (the renderer caches it by
asset).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lightstage.asset import plugin_path
from lightstage.asset.names import FIELD_TYPE, Tokens
from lightstage.core.camera import Camera
from lightstage.core.errors import LightstageError, tf_message
from lightstage.core.log import get_logger, native_messages
from lightstage.core.mesh import Mesh
from lightstage.render.usdcamera import camera_from_usd
from lightstage.render.usdlights import LightRig, read_lights

log = get_logger(__name__)


def stage_from_usd(stage) -> np.ndarray:
    """4x4 from the USD stage's world (its units, its up axis) to metres with +Y up."""
    from pxr import UsdGeom
    m = UsdGeom.GetStageMetersPerUnit(stage)
    if not (np.isfinite(m) and m > 0):
        raise LightstageError(stage.GetRootLayer().identifier,
                              f"metersPerUnit is {m}; it must be a positive number")
    M = np.eye(4) * m
    M[3, 3] = 1.0
    if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z:
        up = np.eye(4)
        up[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]    # (x, y, z) -> (x, z, -y)
        M = up @ M
    return M


@dataclass
class FaceItem:
    """A mesh bound to a LightStageReflectanceField (FieldBindingAPI)."""

    mesh_path: str
    field_path: str
    layer: str                       # identifier of the layer that holds the field prim
    world_from_asset: np.ndarray     # 4x4: stage frame (metres, +Y up) from the mesh's frame


@dataclass
class MeshItem:
    """Any other mesh, drawn with its preview surface's diffuse colour."""

    path: str
    mesh: Mesh                       # in the stage frame
    color: np.ndarray                # RGB diffuse colour


@dataclass
class RenderSettings:
    resolution: tuple[int, int] = (720, 480)
    camera: str | None = None
    pixel_aspect: float = 1.0


@dataclass
class RenderItems:
    settings: RenderSettings
    cameras: list[str]
    lights: LightRig
    faces: list[FaceItem]
    meshes: list[MeshItem]
    stage_from_usd: np.ndarray
    version: dict = field(default_factory=dict)   # category -> change counter


class SceneReader:
    """Reads render items from a stage and keeps them current as the stage changes."""

    CATEGORIES = ("cameras", "lights", "geometry", "settings")

    def __init__(self, stage_or_path, working_space: str = "Linear Rec.709 (sRGB)",
                 config=None):
        plugin_path.register()
        from pxr import Tf, Usd
        if isinstance(stage_or_path, (str, Path)):
            path = Path(stage_or_path)
            if not path.is_file():
                raise LightstageError(path, "stage not found")
            with native_messages(log, str(path)):
                try:
                    stage = Usd.Stage.Open(str(path))
                except Tf.ErrorException as e:
                    raise LightstageError(path, f"cannot open USD stage: {tf_message(e)}") \
                        from None
                if stage is None:
                    raise LightstageError(path, "cannot open USD stage")
                check_composition(stage)
        else:
            stage = stage_or_path
            check_composition(stage)
        self.stage = stage
        self.working_space = working_space
        self.config = config
        self._dirty = set(self.CATEGORIES)
        self._version = {c: 0 for c in self.CATEGORIES}
        self._cache: dict = {}
        self._lights_time = None
        self._listener = Tf.Notice.Register(Usd.Notice.ObjectsChanged, self._changed, stage)

    # -- change tracking -----------------------------------------------------------------------
    def _changed(self, notice, stage):
        from pxr import Usd, UsdGeom, UsdLux, UsdRender, UsdShade
        paths = list(notice.GetResyncedPaths()) + list(notice.GetChangedInfoOnlyPaths())
        for p in paths:
            prim = stage.GetPrimAtPath(p.GetPrimPath())
            if not prim:
                self._dirty.update(self.CATEGORIES)
                continue
            # a transform above things moves them all: the prim and its descendants
            for q in Usd.PrimRange(prim):
                if q.IsA(UsdGeom.Camera):
                    self._dirty.add("cameras")
                elif q.HasAPI(UsdLux.LightAPI):
                    self._dirty.add("lights")
                elif q.IsA(UsdGeom.Gprim):
                    self._dirty.add("geometry")
                elif q.IsA(UsdRender.Settings):
                    self._dirty.add("settings")
                elif q.IsA(UsdShade.Shader) or q.IsA(UsdShade.Material):
                    self._dirty.add("geometry")   # the fallback draws preview colours

    def set_working_space(self, space: str) -> None:
        """The scene-linear colour space lights are read into (re-reads them if it changes)."""
        if space != self.working_space:
            self.working_space = space
            self._dirty.add("lights")

    def dirty(self) -> set[str]:
        return set(self._dirty)

    # -- reading -------------------------------------------------------------------------------
    def items(self, time=None) -> RenderItems:
        """The render items at ``time`` (default: the stage's default time), re-reading only
        what changed (and time-varying lights when the time moves)."""
        from pxr import Usd
        t = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
        M = stage_from_usd(self.stage)
        if "settings" in self._dirty or "settings" not in self._cache:
            self._cache["settings"] = self._read_settings()
        if "cameras" in self._dirty or "cameras" not in self._cache:
            self._cache["cameras"] = self._read_cameras()
        if "lights" in self._dirty or "lights" not in self._cache or \
                (self._lights_time != t and self._lights_vary()):
            self._cache["lights"] = read_lights(self.stage, t, M, self.working_space, self.config)
            self._lights_time = t
        if "geometry" in self._dirty or "geometry" not in self._cache:
            self._cache["geometry"] = self._read_geometry(t, M)
        for c in self._dirty:
            self._version[c] += 1
        self._dirty.clear()
        faces, meshes = self._cache["geometry"]
        return RenderItems(self._cache["settings"], self._cache["cameras"],
                           self._cache["lights"], faces, meshes, M, dict(self._version))

    def camera(self, path: str | None, time=None, resolution=None) -> Camera:
        """The OpenCV camera of a UsdGeomCamera at ``time``; ``path`` None: the render
        settings' camera, else the stage's first camera."""
        from pxr import Usd
        items_settings = self._cache.get("settings") or self._read_settings()
        cams = self._cache.get("cameras") or self._read_cameras()
        path = path or items_settings.camera or (cams[0] if cams else None)
        if path is None:
            raise LightstageError(self.stage.GetRootLayer().identifier, "the stage has no camera")
        from pxr import UsdGeom
        prim = self.stage.GetPrimAtPath(path)
        if not prim:
            raise LightstageError(self.stage.GetRootLayer().identifier, f"no camera at {path}")
        if not prim.IsA(UsdGeom.Camera):
            raise LightstageError(self.stage.GetRootLayer().identifier,
                                  f"{path} is a {prim.GetTypeName() or 'typeless prim'}, not a "
                                  "camera")
        W, H = resolution or items_settings.resolution
        t = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
        return camera_from_usd(prim, t, W, H, stage_from_usd(self.stage), prim.GetName())

    def _read_settings(self) -> RenderSettings:
        from pxr import UsdRender
        for prim in self.stage.Traverse():
            if prim.IsA(UsdRender.Settings):
                s = UsdRender.Settings(prim)
                res = s.GetResolutionAttr().Get()
                cams = s.GetCameraRel().GetForwardedTargets()
                aspect = s.GetPixelAspectRatioAttr().Get() or 1.0
                return RenderSettings((int(res[0]), int(res[1])) if res else (720, 480),
                                      str(cams[0]) if cams else None, float(aspect))
        return RenderSettings()

    def _read_cameras(self) -> list[str]:
        from pxr import UsdGeom
        return [str(p.GetPath()) for p in self.stage.Traverse() if p.IsA(UsdGeom.Camera)]

    def _lights_vary(self) -> bool:
        from pxr import UsdLux
        for prim in self.stage.Traverse():
            if prim.HasAPI(UsdLux.LightAPI):
                for attr in prim.GetAttributes():
                    if attr.ValueMightBeTimeVarying():
                        return True
        return False

    def _read_geometry(self, t, M) -> tuple[list[FaceItem], list[MeshItem]]:
        from pxr import UsdGeom
        faces, meshes = [], []
        cache = UsdGeom.XformCache(t)
        binding = "LightStageFieldBindingAPI"
        for prim in self.stage.Traverse():
            if not prim.IsA(UsdGeom.Mesh):
                continue
            if UsdGeom.Imageable(prim).ComputeVisibility(t) == UsdGeom.Tokens.invisible:
                continue
            world = M @ _local_to_world(prim, cache, self.stage)
            if binding in prim.GetAppliedSchemas():
                targets = prim.GetRelationship(Tokens.field).GetForwardedTargets()
                if not targets:
                    log.warning("%s: FieldBindingAPI without a field; drawn as a plain mesh",
                                prim.GetPath())
                else:
                    fprim = self.stage.GetPrimAtPath(targets[0])
                    if not fprim or fprim.GetTypeName() != FIELD_TYPE:
                        raise LightstageError(
                            _defining_layer(prim), f"face {prim.GetPath()}: its field "
                            f"{targets[0]} is " + ("not on the stage" if not fprim else
                                                   f"a {fprim.GetTypeName() or 'typeless prim'}"
                                                   f", not a {FIELD_TYPE}"))
                    layer = _defining_layer(fprim)
                    _check_face_files(prim, layer)
                    faces.append(FaceItem(str(prim.GetPath()), str(targets[0]), layer, world))
                    continue
            meshes.append(MeshItem(str(prim.GetPath()), _mesh(prim, t, world),
                                   _diffuse_color(prim, t)))
        return faces, meshes


def _check_face_files(prim, layer: str) -> None:
    """The face's asset files (those its version folder records) present and of their size,
    else an error naming the prim and the file."""
    from lightstage.asset import integrity
    folder = Path(layer).parent
    if not layer or not (folder / integrity.MANIFEST).is_file():
        return
    try:
        integrity.check(folder)
    except LightstageError as e:
        raise LightstageError(e.path, f"face {prim.GetPath()}: {e.problem}") from None


def check_composition(stage) -> None:
    """USD composition errors are errors, not warnings: a referenced asset, payload or
    sublayer that does not resolve or cannot be read would leave a face out of the picture.
    Raises LightstageError naming the prim and the file."""
    errors = stage.GetCompositionErrors() if hasattr(stage, "GetCompositionErrors") else []
    if not errors:
        return
    lines = []
    for e in errors:
        site = getattr(e, "rootSite", None)
        prim = str(getattr(site, "path", "")) if site is not None else ""
        text = " ".join(str(e).split())
        lines.append(f"{prim}: {text}" if prim else text)
    raise LightstageError(stage.GetRootLayer().identifier,
                          "USD composition error(s): " + "; ".join(lines))


def _layer_frame(layer) -> tuple[float, str]:
    """A layer's own ``metersPerUnit`` and ``upAxis`` (USD's fallbacks: 0.01 and Y)."""
    root = layer.pseudoRoot
    m = root.GetInfo("metersPerUnit") if root.HasInfo("metersPerUnit") else 0.01
    up = root.GetInfo("upAxis") if root.HasInfo("upAxis") else "Y"
    return float(m), str(up)


def _local_to_world(prim, cache, stage) -> np.ndarray:
    """``prim``'s local-to-world (column vectors), corrected for a referenced asset authored in
    other units or with another up axis than the stage: USD composes the asset's numbers as
    they are, so the correction (scale ``m_asset / m_stage``, and the turn between up axes) is
    applied at the prim that brings the asset in (the reference's root)."""
    from pxr import UsdGeom
    l2w = np.array(cache.GetLocalToWorldTransform(prim), np.float64).T
    stack = prim.GetPrimStack()
    if not stack:
        return l2w
    asset_layer = stack[-1].layer                 # the weakest opinion: where it was authored
    if asset_layer in stage.GetLayerStack(includeSessionLayers=True):
        return l2w
    m_stage = UsdGeom.GetStageMetersPerUnit(stage)
    up_stage = str(UsdGeom.GetStageUpAxis(stage))
    m_asset, up_asset = _layer_frame(asset_layer)
    if abs(m_asset - m_stage) < 1e-12 and up_asset == up_stage:
        return l2w
    # the topmost ancestor whose opinions still come from the asset's layer
    top = prim
    parent = prim.GetParent()
    while parent and not parent.IsPseudoRoot() and any(s.layer == asset_layer for s in parent.GetPrimStack()):
        top, parent = parent, parent.GetParent()
    C = np.eye(4) * (m_asset / m_stage)
    C[3, 3] = 1.0
    z_to_y = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float64)
    if up_asset != up_stage:
        C[:3, :3] = (z_to_y if up_asset == "Z" else z_to_y.T) @ C[:3, :3]
    root_l2w = np.array(cache.GetLocalToWorldTransform(top), np.float64).T
    return root_l2w @ C @ np.linalg.inv(root_l2w) @ l2w


def _defining_layer(prim) -> str:
    stack = prim.GetPrimStack()
    for spec in stack:
        if spec.HasInfo("typeName") or spec.properties:
            return spec.layer.identifier
    return stack[0].layer.identifier if stack else ""


def _mesh(prim, t, world) -> Mesh:
    from pxr import UsdGeom
    m = UsdGeom.Mesh(prim)
    points = np.asarray(m.GetPointsAttr().Get(t) or [], dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(m.GetFaceVertexCountsAttr().Get(t) or [], dtype=np.int64)
    indices = np.asarray(m.GetFaceVertexIndicesAttr().Get(t) or [], dtype=np.int64)
    where = _defining_layer(prim)
    if not np.isfinite(points).all():
        raise LightstageError(where, f"mesh {prim.GetPath()}: points has "
                              f"{int((~np.isfinite(points)).any(1).sum())} non-finite point(s)")
    if counts.sum() != len(indices) or (counts < 0).any():
        raise LightstageError(where, f"mesh {prim.GetPath()}: faceVertexCounts add up to "
                              f"{int(counts.sum())} but faceVertexIndices has {len(indices)}")
    if len(indices) and (indices.min() < 0 or indices.max() >= len(points)):
        bad = int(indices[(indices < 0) | (indices >= len(points))][0])
        raise LightstageError(where, f"mesh {prim.GetPath()}: faceVertexIndices has index "
                              f"{bad}, out of range for {len(points)} points")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tris = [np.stack([np.full(c - 2, indices[s]), indices[s + 1:s + c - 1],
                      indices[s + 2:s + c]], axis=1) for s, c in zip(starts, counts) if c >= 3]
    faces = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    pts = points @ world[:3, :3].T + world[:3, 3]
    return Mesh(pts, faces, None, None, prim.GetName())


def _diffuse_color(prim, t) -> np.ndarray:
    """The bound UsdPreviewSurface's constant diffuseColor, else displayColor, else grey."""
    from pxr import UsdGeom, UsdShade
    mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if mat:
        out = mat.GetSurfaceOutput()
        src = out.GetConnectedSource() if out else None
        if src and src[0]:
            shader = UsdShade.Shader(src[0].GetPrim())
            inp = shader.GetInput("diffuseColor")
            if inp:
                if not inp.HasConnectedSource() and inp.Get(t) is not None:
                    return np.asarray(inp.Get(t), dtype=np.float64)
    dc = UsdGeom.Gprim(prim).GetDisplayColorAttr().Get(t)
    if dc:
        return np.asarray(dc[0], dtype=np.float64)
    return np.full(3, 0.18)
