"""Checks of a published asset: USD's own rules and the lightStage schema's.

:func:`validate` returns every :class:`Finding` (error or warning) for an asset:

- **USD's rules**, those ``usdchecker --useNewValidationFramework`` runs (the UsdValidation
  framework's validators, less the usdz-package ones): stage metadata (defaultPrim, upAxis,
  metersPerUnit), unresolvable asset paths, material bindings, shader input types, normal-map
  texture settings, attribute types against the schemas, composition errors. (usd-core 26.11
  ships no ``UsdUtils.ComplianceChecker``; its rules live on as these validators.)
  They run with every variant of the root prim's variant sets (the ``look`` variants)
  selected in turn (:func:`variant_findings`). One exemption: usd-core ships no MaterialX
  node definitions, so ShaderSdrCompliance cannot resolve the ``ND_*`` ids of the looks'
  MaterialX networks; its MissingShaderIdInRegistry finding is dropped for an id that *is* a node definition of MaterialX's standard libraries
  (:func:`exempt`), and :func:`mtlx_findings` checks those shaders instead (the id, each
  input's name and type against the node definition).
- **The schema's**: one LightStageReflectanceField (and, for a layered field, each
  LightStageFieldLayer its ``lightStage:layers`` lists, with the same file checks, a source
  camera from the provenance and a 1-channel coverage); a mesh with LightStageFieldBindingAPI whose
  ``lightStage:field`` targets it, with matching texel resolution and UVs under the declared
  primvar; a consistent light basis (as many solid angles as directions, grid shape, unit
  directions); every file present, readable by OpenImageIO (NumPy for bases), of the texel
  resolution and channel count it must have (``k`` for coefficient images, ``ceil(n / 32)``
  for the shadow map, 3 for normals and albedo, ...), ``k`` and ``n`` consistent between the
  attributes and the bases files; unit vectors in the normal and view-direction maps;
  provenance that parses.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightstage.asset import integrity, layout, mtlx, names, plugin_path, read
from lightstage.asset.names import Tokens
from lightstage.core import imageio
from lightstage.core.errors import AssetError

#: tolerance on the length of a unit vector (directions are stored as float32, maps as half)
UNIT_TOLERANCE = 1e-3
MAP_UNIT_TOLERANCE = 2e-2


@dataclass
class Finding:
    """One problem: ``severity`` ``error`` or ``warning``, and what is wrong, naming the
    prim, attribute or file."""

    severity: str
    problem: str

    def __str__(self) -> str:
        return f"{self.severity}: {self.problem}"


def errors_of(findings: list[Finding]) -> list[Finding]:
    return [f for f in findings if f.severity == "error"]


def validate(path, usd_rules: bool = True) -> list[Finding]:
    """Every finding for the asset at ``path`` (its root layer or folder). An asset that
    cannot be opened at all raises :class:`~lightstage.core.errors.AssetError`."""
    plugin_path.require(AssetError)
    root = layout.asset_root(path)
    stage = read.open_stage(root, check_files=False)   # data_findings reports each file
    findings = variant_findings(stage) if usd_rules else []
    findings += data_findings(stage, root)
    findings += schema_findings(stage, root)
    return findings


def data_findings(stage, root: Path) -> list[Finding]:
    """Integrity of the version folder's files: each recorded file present, of its size and
    its sha256 (:mod:`lightstage.asset.integrity`), and every image and bases file decoded
    in full."""
    c = _Collector()
    layer = stage.GetRootLayer()
    if dict(layer.customLayerData).get(layout.LAYER_DATA_KEY) is None:
        return []
    folder = layout.version_folder(root, layer)
    try:
        record = integrity.load(folder)
    except AssetError as e:
        c.error(str(e))
        record = None
    if record is None:
        if not c.findings:
            c.warning(f"{folder}: no record of the asset's files (published before it "
                      "existed): no sizes or checksums to check")
        names_ = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                        if p.is_file() and not p.name.startswith("."))
    else:
        names_ = sorted(record)
    bad = set()
    for path, problem in (integrity.problems(folder, checksums=True) if record else []):
        c.error(f"{path}: {problem}")
        bad.add(path)
    for rel in names_:
        p = folder / rel
        if p in bad or not p.is_file():
            continue
        ext = p.suffix.lower()
        try:
            if ext in (".exr", ".png", ".tif", ".tiff", ".hdr", ".jpg"):
                imageio.check_image(p, AssetError)      # band by band: any size
            elif ext == ".npz":
                with np.load(p) as z:
                    for key in z.files:
                        z[key]
            elif ext == ".npy":
                np.load(p)
        except AssetError as e:
            c.error(str(e))
        except Exception as e:
            c.error(f"{p}: cannot decode: {e}")
    return c.findings


def usd_validators():
    """The validators usdchecker (new framework, no --arkit) runs."""
    from pxr import UsdValidation
    registry = UsdValidation.ValidationRegistry()
    names = sorted(m.name for m in registry.GetAllValidatorMetadata()
                   if not m.isSuite and "UsdzValidators" not in list(m.GetKeywords())
                   and m.name != "usdUtilsValidators:RootPackageValidator")
    return registry.GetOrLoadValidatorsByName(names)


def usd_findings(stage) -> list[Finding]:
    """USD's own rules on ``stage`` (errors and warnings)."""
    from pxr import UsdValidation
    context = UsdValidation.ValidationContext(usd_validators())
    severity = {UsdValidation.ValidationErrorType.Error: "error",
                UsdValidation.ValidationErrorType.Warn: "warning"}
    out = []
    for e in context.Validate(stage):
        if e.GetType() in severity:
            prims = [s.GetPrim() for s in e.GetSites() if s.GetPrim()]
            if exempt(e.GetIdentifier(), [s.GetProperty().GetPrim() if s.IsProperty()
                                          else s.GetPrim() for s in e.GetSites()]):
                continue
            sites = ", ".join(str(p.GetPath()) for p in prims if not p.IsPseudoRoot())
            out.append(Finding(severity[e.GetType()],
                               f"[{e.GetIdentifier()}] {e.GetMessage()}"
                               + (f" (at {sites})" if sites else "")))
    return out


def variant_findings(stage) -> list[Finding]:
    """USD's rules (:func:`usd_findings`, :func:`mtlx_findings`) on the stage as opened and
    with each other variant of the root prim's variant sets selected (in the session layer,
    restored after); a finding of a variant alone names it."""
    findings = usd_findings(stage) + mtlx_findings(stage)
    root = stage.GetDefaultPrim()
    if not root:
        return findings
    seen = {f.problem for f in findings}
    from pxr import Usd
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for set_name in root.GetVariantSets().GetNames():
            vset = root.GetVariantSets().GetVariantSet(set_name)
            selected = vset.GetVariantSelection()
            for variant in vset.GetVariantNames():
                if variant == selected:
                    continue
                vset.SetVariantSelection(variant)
                for f in usd_findings(stage) + mtlx_findings(stage):
                    if f.problem not in seen:
                        findings.append(Finding(f.severity, f"{f.problem} (with {set_name} = "
                                                            f"{variant})"))
                vset.ClearVariantSelection()
    return findings


#: the one USD finding exempted, for MaterialX ids only (module doc)
EXEMPT_FINDING = f"{mtlx.EXEMPT_VALIDATOR}.MissingShaderIdInRegistry"


def exempt(identifier: str, prims) -> bool:
    """Whether a USD finding is the exempted one: ShaderSdrCompliance not finding in its
    registry a shader id that is a node definition of MaterialX's standard libraries."""
    from pxr import UsdShade
    if str(identifier) != EXEMPT_FINDING or not prims or not all(prims):
        return False
    ids = [UsdShade.Shader(p).GetIdAttr().Get() if p.IsA(UsdShade.Shader) else None
           for p in prims]
    return all(isinstance(i, str) and i.startswith("ND_") and mtlx.is_node_definition(i)
               for i in ids)


def mtlx_findings(stage) -> list[Finding]:
    """The MaterialX shaders (ids ``ND_*``) checked against MaterialX's standard libraries, as
    ShaderSdrCompliance checks the shaders it knows: the id a node definition, each input one
    of its inputs, of the type UsdMtlx gives that input's MaterialX type."""
    from pxr import UsdShade
    c = _Collector()
    for prim in stage.Traverse():
        if not prim.IsA(UsdShade.Shader):
            continue
        shader = UsdShade.Shader(prim)
        sid = shader.GetIdAttr().Get()
        if not (isinstance(sid, str) and sid.startswith("ND_")):
            continue
        if not mtlx.is_node_definition(sid):
            c.error(f"{prim.GetPath()}: info:id {sid} is not a node definition of MaterialX's "
                    "standard libraries")
            continue
        for port in shader.GetInputs():
            name = port.GetBaseName()
            try:
                want = mtlx.sdf_type(mtlx.input_type(sid, name))
            except AssetError:
                c.error(f"{prim.GetPath()}: {sid} has no input {name!r}")
                continue
            if port.GetTypeName() != want:
                c.error(f"{prim.GetPath()}: inputs:{name} is {port.GetTypeName()}, {sid} "
                        f"declares {want}")
    return c.findings


class _Collector:
    def __init__(self):
        self.findings: list[Finding] = []

    def error(self, problem: str) -> None:
        self.findings.append(Finding("error", problem))

    def warning(self, problem: str) -> None:
        self.findings.append(Finding("warning", problem))


def schema_findings(stage, root: Path) -> list[Finding]:
    """The lightStage schema's checks (see the module docstring)."""
    c = _Collector()
    fields, meshes = read.find_field(stage)
    if not stage.GetDefaultPrim():
        c.error("the stage has no defaultPrim")
    elif stage.GetDefaultPrim().GetMetadata("kind") != "component":
        c.warning(f"{stage.GetDefaultPrim().GetPath()} is not of kind 'component'")
    if len(fields) != 1:
        c.error(f"expected exactly one {names.FIELD_TYPE} prim, found {len(fields)}")
        return c.findings
    field = fields[0]
    at = field.GetPath()
    get = lambda name: field.GetAttribute(name).Get()  # noqa: E731

    version = get(Tokens.schemaVersion)
    if version is None or int(version) > names.SCHEMA_VERSION:
        c.error(f"{at}: lightStage:schemaVersion {version} is newer than this reader "
                f"({names.SCHEMA_VERSION})")
    texels = tuple(int(x) for x in get(Tokens.texelResolution))
    if min(texels) < 1:
        c.error(f"{at}: lightStage:texelResolution {texels} is not set (must be positive)")
    n = _check_basis(c, field)
    _check_binding(c, stage, field, meshes, texels)
    method = get(Tokens.compressionMethod)
    k = int(get(Tokens.compressionK))
    tile = int(get(Tokens.compressionTileSize))
    if method not in names.COMPRESSION_METHODS:
        c.error(f"{at}: lightStage:compression:method {method!r} is not one of "
                f"{', '.join(names.COMPRESSION_METHODS)}")
    if k < 1:
        c.error(f"{at}: lightStage:compression:k = {k}; it must be at least 1")
    if tile < 0:
        c.error(f"{at}: lightStage:compression:tileSize = {tile} is negative")
    if method == "none" and n and k not in (n, 3 * n):
        c.error(f"{at}: compression 'none' stores the functions themselves: k must be n = {n} "
                f"or 3 n = {3 * n}, not {k}")
    colour = np.asarray(get(Tokens.lightColor), dtype=np.float64)
    if not np.all(np.isfinite(colour)) or np.any(colour <= 0):
        c.error(f"{at}: lightStage:lightColor {tuple(colour)} must be positive")
    eta = float(get(Tokens.eta))
    if not 1.0 < eta < 3.0:
        c.warning(f"{at}: lightStage:eta = {eta} is not a plausible index of refraction")
    layers = read.layer_prims(field)
    if min(texels) >= 1 and k >= 1:
        _check_files(c, field, root, texels, n, k, tile, method, layered=bool(layers))
        _check_layers(c, field, layers, root, texels, n, k, tile, method)
    _check_provenance(c, field)
    return c.findings


def _check_layers(c: _Collector, field, layers, root: Path, texels, n: int, k: int, tile: int,
                  method: str) -> None:
    """Each layer of a layered field: its type and place, its camera, its files."""
    at = field.GetPath()
    cameras = list(field.GetAttribute(Tokens.provenanceCameras).Get() or [])
    seen = set()
    for layer in layers:
        if not layer or layer.GetTypeName() != names.LAYER_TYPE:
            c.error(f"{at}: lightStage:layers targets "
                    f"{layer.GetPath() if layer else 'a missing prim'}, which is not a "
                    f"{names.LAYER_TYPE}")
            continue
        if layer.GetPath().GetParentPath() != at:
            c.warning(f"{layer.GetPath()}: a layer should be a child of its field {at}")
        camera = layer.GetAttribute(Tokens.layerCamera).Get() or ""
        if camera not in cameras:
            c.error(f"{layer.GetPath()}: lightStage:layer:camera {camera!r} is not one of the "
                    f"field's lightStage:provenance:cameras ({', '.join(cameras) or 'none'})")
        if camera in seen:
            c.warning(f"{layer.GetPath()}: camera {camera!r} has more than one layer")
        seen.add(camera)
        _check_files(c, layer, root, texels, n, k, tile, method, roles=names.LAYER_FILES,
                     required=names.LAYER_REQUIRED, coverage_threshold=0.0)


def _check_basis(c: _Collector, field) -> int:
    """Directions vs solid angles vs grid; unit directions. Returns n (0 if unusable)."""
    at = field.GetPath()
    directions = np.asarray(field.GetAttribute(Tokens.basisDirections).Get() or [],
                            dtype=np.float64).reshape(-1, 3)
    solid = np.asarray(field.GetAttribute(Tokens.basisSolidAngles).Get() or [],
                       dtype=np.float64)
    grid = tuple(int(x) for x in field.GetAttribute(Tokens.basisGrid).Get())
    n = len(directions)
    if n == 0:
        c.error(f"{at}: lightStage:basis:directions is empty")
        return 0
    if len(solid) != n:
        c.error(f"{at}: {n} light directions but {len(solid)} solid angles")
    if grid != (0, 0) and grid[0] * grid[1] != n:
        c.error(f"{at}: lightStage:basis:grid {grid[0]}x{grid[1]} does not hold {n} lights")
    length = np.linalg.norm(directions, axis=1)
    off = np.flatnonzero(np.abs(length - 1.0) > UNIT_TOLERANCE)
    if len(off):
        c.error(f"{at}: {len(off)} light direction(s) are not unit vectors (light {off[0]} "
                f"has length {length[off[0]]:.6g})")
    if len(solid) and (np.any(~np.isfinite(solid)) or np.any(solid <= 0)):
        c.error(f"{at}: lightStage:basis:solidAngles must be positive")
    elif len(solid) and solid.sum() > 4 * math.pi * 1.001:
        c.error(f"{at}: the solid angles sum to {solid.sum():.4f} sr, more than the sphere's "
                f"4 pi")
    return n


def _check_binding(c: _Collector, stage, field, meshes, texels) -> None:
    from pxr import UsdGeom
    bound = []
    for prim in meshes:
        if not prim.IsA(UsdGeom.Mesh):
            c.error(f"{prim.GetPath()}: {names.BINDING_API} is applied to a "
                    f"{prim.GetTypeName() or 'typeless prim'}, but only meshes can carry it")
            continue
        targets = prim.GetRelationship(Tokens.field).GetTargets()
        if len(targets) != 1:
            c.error(f"{prim.GetPath()}: lightStage:field has {len(targets)} targets, expected 1")
            continue
        target = stage.GetPrimAtPath(targets[0])
        if not target or target.GetTypeName() != names.FIELD_TYPE:
            c.error(f"{prim.GetPath()}: lightStage:field targets {targets[0]}, which is not a "
                    f"{names.FIELD_TYPE}")
            continue
        if target.GetPath() != field.GetPath():
            continue
        bound.append(prim)
        binding_texels = tuple(int(x) for x in
                               prim.GetAttribute(Tokens.texelResolution).Get())
        if binding_texels != texels:
            c.error(f"{prim.GetPath()}: lightStage:texelResolution {binding_texels} differs from "
                    f"the field's {texels}")
        _check_uvs(c, prim)
    if not bound:
        c.error(f"no mesh has {names.BINDING_API} applied with lightStage:field targeting "
                f"{field.GetPath()}")


def _check_uvs(c: _Collector, prim) -> None:
    from pxr import UsdGeom
    name = prim.GetAttribute(Tokens.uvPrimvar).Get() or "st"
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    if not primvar or not primvar.HasValue():
        c.error(f"{prim.GetPath()}: no UVs under the declared primvar 'primvars:{name}'")
        return
    if primvar.GetTypeName().scalarType.type.typeName not in ("GfVec2f", "GfVec2d", "GfVec2h"):
        c.error(f"{prim.GetPath()}: primvars:{name} is {primvar.GetTypeName()}, not 2D texture "
                "coordinates")
        return
    mesh = UsdGeom.Mesh(prim)
    values = np.asarray(primvar.ComputeFlattened(), dtype=np.float64)
    expected = {UsdGeom.Tokens.vertex: len(mesh.GetPointsAttr().Get() or []),
                UsdGeom.Tokens.varying: len(mesh.GetPointsAttr().Get() or []),
                UsdGeom.Tokens.faceVarying: len(mesh.GetFaceVertexIndicesAttr().Get() or [])}
    interp = primvar.GetInterpolation()
    if interp not in expected:
        c.error(f"{prim.GetPath()}: primvars:{name} has {interp} interpolation; the field "
                "needs per-vertex or face-varying UVs")
    elif len(values) != expected[interp]:
        c.error(f"{prim.GetPath()}: primvars:{name} has {len(values)} values, its {interp} "
                f"interpolation needs {expected[interp]}")
    elif not np.all(np.isfinite(values)):
        c.error(f"{prim.GetPath()}: primvars:{name} has non-finite UVs")


def _check_files(c: _Collector, field, root: Path, texels, n: int, k: int, tile: int,
                 method: str, roles=None, required=None, layered: bool = False,
                 coverage_threshold: float = 0.5) -> None:
    """The files of the field prim (or, with ``roles=names.LAYER_FILES``, of a layer):
    present, readable, of the texel resolution and channel count they must have; bases
    consistent with k, n and the tiles. ``layered``: the field's per-camera files are in its
    layers (they must not be set on the field). Unit vectors are checked where the
    coverage exceeds ``coverage_threshold``."""
    roles = names.FILES if roles is None else roles
    required = names.REQUIRED if required is None else required
    at = field.GetPath()
    width, height = texels
    present = {}
    channels = {}
    for key, role in roles.items():
        value = field.GetAttribute(role.attribute).Get()
        if value is None or not value.path:
            if key in required and not (layered and key in names.PER_LAYER):
                c.error(f"{at}: {role.attribute} is not set (every "
                        f"{'layer' if roles is names.LAYER_FILES else 'asset'} needs it)")
            continue
        if layered and key in names.PER_LAYER:
            c.error(f"{at}: {role.attribute} is set on a layered field; each layer carries "
                    "its own")
        if not value.resolvedPath:
            c.error(f"{at}: {role.attribute}: file {value.path} not found "
                    f"(beside {root.name})")
            continue
        path = Path(value.resolvedPath)
        if role.kind == "bases":
            present[key] = path
            continue
        try:
            info = imageio.image_info(path, AssetError)
        except AssetError as e:
            c.error(f"{role.attribute}: {e}")
            continue
        present[key] = path
        channels[key] = info.channels
        rel = _relative(path, root)
        if (info.width, info.height) != (width, height):
            c.error(f"{rel}: is {info.width} x {info.height}, the texel resolution is "
                    f"{width} x {height}")
        want = names.expected_channels(key, n, k)
        if (key.endswith("_coefficients") and method in ("dct", "pca")
                and info.channels in names.bases_counts(
                    method, k, 1 if key.startswith("specular") and method == "pca" else 3)):
            pass  # dct: k frequencies per colour channel; pca: a specular rank up to k;
            # checked against the bases below
        elif info.channels != want:
            if key.endswith("_coefficients"):
                c.error(f"{rel}: has {info.channels} channel(s) but lightStage:compression:k "
                        f"is {k}")
            elif key == "shadow_maps":
                c.error(f"{rel}: has {info.channels} channel(s); {n} lights need "
                        f"{want} packed 32-bit word(s)")
            else:
                c.error(f"{rel}: has {info.channels} channel(s), expected {want}")
        if key == "shadow_maps" and "uint" not in info.format:
            c.error(f"{rel}: stores {info.format} pixels; packed bits need uint")
    for component in ("diffuse", "specular"):
        coefficients = f"{component}_coefficients" in present
        bases_key = f"{component}_bases"
        if method in ("pca", "dct") and coefficients and bases_key not in present:
            if field.GetAttribute(roles[bases_key].attribute).Get() is None:
                c.error(f"{at}: compression {method!r} needs {roles[bases_key].attribute}")
        if bases_key in present:
            if method == "none":
                c.warning(f"{at}: compression 'none' ignores {roles[bases_key].attribute}")
            else:
                count = _check_bases(c, present[bases_key], root, n, k, tile, texels, method)
                key = f"{component}_coefficients"
                if count is not None and key in present and channels[key] != count:
                    c.error(f"{_relative(present[key], root)}: has {channels[key]} channel(s) "
                            f"but {_relative(present[bases_key], root)} holds {count} bases")
    if "specular_coefficients" in present and "specular_view_directions" not in present:
        c.warning(f"{at}: the specular component has no lightStage:specular:viewDirections")
    _check_unit_maps(c, present, root, coverage_threshold)


def _check_bases(c: _Collector, path: Path, root: Path, n: int, k: int, tile: int,
                 texels, method: str = "pca") -> int | None:
    """Shapes of a bases file against k, n and the tiles; returns its basis count (None if
    it cannot be read)."""
    rel = _relative(path, root)
    ext = path.suffix.lower()
    if ext not in (".npy", ".npz"):
        c.warning(f"{rel}: bases in a {ext} file cannot be checked (expected .npy or .npz)")
        return
    try:
        bases, mean = _bases_shapes(path)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        c.error(f"{rel}: cannot read bases: {e}")
        return
    if len(bases) not in (3, 4):
        c.error(f"{rel}: bases have shape {bases}, expected (k, n, C) or (tiles, k, n, C)")
        return
    if bases[-3] not in names.bases_counts(method, k, bases[-1]):
        c.error(f"{rel}: holds {bases[-3]} bases but lightStage:compression:k is {k}"
                + (f" (dct: k or {bases[-1]} k)" if method == "dct" else ""))
    if bases[-2] != n:
        c.error(f"{rel}: bases are over {bases[-2]} lights, the light basis has {n}")
    if bases[-1] not in (1, 3):
        c.error(f"{rel}: bases have {bases[-1]} colour channels, expected 1 or 3")
    width, height = texels
    tiles = (-(-width // tile)) * (-(-height // tile)) if tile > 0 else 1
    got_tiles = bases[0] if len(bases) == 4 else 1
    if got_tiles != tiles:
        c.error(f"{rel}: bases for {got_tiles} tile(s), but {width} x {height} texels in "
                f"tiles of {tile or 'the whole texture'} make {tiles}")
    if mean is not None and (tuple(mean[-2:]) != (n, bases[-1]) or
                             (mean[0] if len(mean) == 3 else 1) != got_tiles):
        c.error(f"{rel}: mean has shape {mean}, expected ({n}, {bases[-1]}) per tile")
    return int(bases[-3])


def _bases_shapes(path: Path):
    """Shapes of the bases (and mean) without reading the arrays."""
    if path.suffix.lower() == ".npy":
        return np.load(path, mmap_mode="r").shape, None
    with zipfile.ZipFile(path) as z:
        shapes = {}
        for name in ("bases", "mean"):
            if f"{name}.npy" in z.namelist():
                with z.open(f"{name}.npy") as f:
                    fmt = np.lib.format
                    version = fmt.read_magic(f)
                    header = (fmt.read_array_header_1_0 if version == (1, 0)
                              else fmt.read_array_header_2_0)
                    shapes[name] = header(f)[0]
    if "bases" not in shapes:
        raise KeyError("the .npz has no 'bases' array")
    return shapes["bases"], shapes.get("mean")


def _check_unit_maps(c: _Collector, present: dict, root: Path,
                     coverage_threshold: float = 0.5) -> None:
    """Normals and view directions are unit vectors wherever the coverage has data (above
    ``coverage_threshold``)."""
    if "coverage" not in present:
        return
    try:
        coverage = imageio.read_image(present["coverage"], AssetError)[0][..., 0]
    except AssetError as e:
        c.error(str(e))
        return
    covered = coverage > coverage_threshold
    if not covered.any():
        c.warning(f"{_relative(present['coverage'], root)}: no texel is covered")
        return
    for key in ("normal", "specular_view_directions"):
        if key not in present:
            continue
        try:
            pixels = imageio.read_image(present[key], AssetError)[0]
        except AssetError as e:
            c.error(str(e))
            continue
        if pixels.shape[:2] != covered.shape or pixels.shape[2] < 3:
            continue  # reported above
        length = np.linalg.norm(pixels[..., :3][covered], axis=-1)
        off = np.abs(length - 1.0) > MAP_UNIT_TOLERANCE
        if off.any():
            c.error(f"{_relative(present[key], root)}: {int(off.sum())} covered texel(s) are "
                    f"not unit vectors (length {float(length[off][0]):.4g})")


def _check_provenance(c: _Collector, field) -> None:
    at = field.GetPath()
    names = list(field.GetAttribute(Tokens.provenanceCameras).Get() or [])
    models = list(field.GetAttribute(Tokens.provenanceCameraModels).Get() or [])
    if len(names) != len(models):
        c.error(f"{at}: {len(names)} provenance camera name(s) but {len(models)} camera "
                "model(s)")
    for name, model in zip(names, models):
        try:
            d = json.loads(model)
            K = np.asarray(d["K"], dtype=np.float64)
            pose = np.asarray(d["world_to_camera"], dtype=np.float64)
            size = [int(x) for x in d["size"]]
        except (ValueError, KeyError, TypeError) as e:
            c.error(f"{at}: camera model of {name!r} is not JSON with K, world_to_camera, "
                    f"size ({e})")
            continue
        if K.shape != (3, 3) or pose.shape != (4, 4) or len(size) != 2:
            c.error(f"{at}: camera model of {name!r} needs K 3x3, world_to_camera 4x4 and "
                    "size [width, height]")
    capture = field.GetAttribute(Tokens.provenanceCapture).Get()
    if capture:
        try:
            if not isinstance(json.loads(capture), dict):
                raise ValueError("not an object")
        except ValueError as e:
            c.error(f"{at}: lightStage:provenance:capture is not a JSON object ({e})")


def _relative(path: Path, root: Path) -> str:
    try:
        return os.fspath(Path(path).resolve().relative_to(root.parent.resolve()))
    except ValueError:
        return os.fspath(path)
