"""Writing and reading assets (lightstage.asset.write, .read, .layout), texel tangent frames,
`lightstage validate`.

The synthetic asset is a UV sphere with analytic tangent frames, a small light grid, random
coefficient images with k channels and bases, packed shadow bits; every check compares with
what the test put in or computes on its own.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from lightstage.asset import layout, names, read, write
from lightstage.core import imageio, writer
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.core.errors import AssetError
from lightstage.core.writer import OutputRefused
from lightstage.core.mesh import Mesh
from lightstage.texture import tangents

REPO = Path(__file__).resolve().parents[2]
PLUGIN = REPO / "plugins" / "lightStage"
W, H = 48, 24
K = 4
GRID = (8, 4)


def uv_sphere(radius: float = 0.1, rings: int = 24, segments: int = 48) -> Mesh:
    """A UV sphere with u = azimuth (from +Z toward +X), v = latitude (1 at +Y); a seam column
    of duplicated vertices at u = 0 / 1 so that every triangle has proper UVs."""
    phi = np.linspace(0.0, np.pi, rings + 1)              # from +Y
    theta = np.linspace(-np.pi, np.pi, segments + 1)       # u = 0.5 + theta / 2 pi
    pp, tt = np.meshgrid(phi, theta, indexing="ij")
    n = np.stack([np.sin(pp) * np.sin(tt), np.cos(pp), np.sin(pp) * np.cos(tt)], -1).reshape(-1, 3)
    uv = np.stack([0.5 + tt / (2 * np.pi), 1.0 - pp / np.pi], -1).reshape(-1, 2)
    idx = np.arange((rings + 1) * (segments + 1)).reshape(rings + 1, segments + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    # counter-clockwise seen from outside
    faces = np.concatenate([np.stack([a, c, d], 1), np.stack([a, d, b], 1)])
    return Mesh(radius * n, faces, uv, n, "sphere")


def analytic_frames(width: int, height: int):
    """(T, B, N) of the unit sphere at each texel centre: T = d/du, B = d/dv directions."""
    uv = tangents.texel_uvs(width, height)
    theta = (uv[..., 0] - 0.5) * 2 * np.pi
    phi = (1.0 - uv[..., 1]) * np.pi
    N = np.stack([np.sin(phi) * np.sin(theta), np.cos(phi), np.sin(phi) * np.cos(theta)], -1)
    T = np.stack([np.cos(theta), np.zeros_like(theta), -np.sin(theta)], -1)
    B = np.stack([-np.cos(phi) * np.sin(theta), np.sin(phi), -np.cos(phi) * np.cos(theta)], -1)
    return T, B, N


def make_asset_data(seed: int = 0, version: str = "1") -> write.AssetData:
    rng = np.random.default_rng(seed)
    mesh = uv_sphere()
    basis = LightBasis.from_grid(*GRID)
    n = len(basis)
    _, _, N = analytic_frames(W, H)
    coverage = np.ones((H, W))
    coverage[:, :3] = 0.0
    visible = rng.random((H, W, n)) > 0.3
    camera = Camera.look_at("left", (-1.5, 0.0, 2.6), (0, 0, 0), 96, 64, 180.0)
    return write.AssetData(
        mesh=mesh, texel_resolution=(W, H), basis=basis,
        maps={"normal": N, "albedo": rng.uniform(0.2, 0.8, (H, W, 3)), "coverage": coverage,
              "roughness": rng.uniform(0.1, 0.5, (H, W)), "alpha0": rng.uniform(0, 1, (H, W)),
              "alpha1": rng.uniform(-1, 0, (H, W)), "specular_energy": rng.uniform(0, 1, (H, W))},
        diffuse_coefficients=rng.normal(size=(H, W, K)),
        diffuse_bases=write.BasesData(rng.normal(size=(K, n, 3)), mean=rng.normal(size=(n, 3))),
        specular_coefficients=rng.normal(size=(H, W, K)),
        specular_bases=rng.normal(size=(K, n, 1)),
        specular_view_directions=N,
        shadow_maps=names.pack_shadow_bits(visible),
        compression="pca", k=K, tile_size=0, light_color=(1.0, 0.9, 0.8), eta=1.4,
        cameras=[camera], capture={"path": "/captures/subject01", "checksum": "sha256:abc"},
        version=version)


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def tree_digest(folder: Path) -> dict[str, str]:
    """Every path under ``folder`` (hidden ones too) -> sha256 of a file, "dir" of a folder."""
    import hashlib
    return {str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest()
                                         if p.is_file() else "dir")
            for p in sorted(folder.rglob("*"))}


def temporaries(folder: Path) -> list[Path]:
    """What writers left: temporaries and their locks, anywhere under ``folder``."""
    return [p for p in folder.rglob("*") if writer.TMP_TAG in p.name]


def referenced_files(root: Path) -> list[Path]:
    """Every file the asset at ``root`` references (payload, field, layers, preview)."""
    from pxr import Sdf, Usd
    stage = Usd.Stage.Open(str(root))
    files = [Path(layer.realPath) for layer in stage.GetUsedLayers() if layer.realPath]
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            value = attr.Get()
            if isinstance(value, Sdf.AssetPath) and value.path:
                assert value.resolvedPath, (attr.GetPath(), value.path)
                files.append(Path(value.resolvedPath))
    return sorted(set(files))


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    data = make_asset_data()
    out = tmp_path_factory.mktemp("assets") / "head.usd"
    root = write.write_asset(out, data)
    return root, data


# -- tangent frames -----------------------------------------------------------------------------------
def test_plane_tangent_frames_follow_u_and_v_also_when_mirrored():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    up = np.tile([0, 0, 1.0], (4, 1))
    n = np.zeros((4, 8, 3))
    n[...] = (0.6, 0.0, 0.8)
    for uvs, t_axis in ((V[:, :2], (1, 0, 0)), (np.stack([1 - V[:, 0], V[:, 1]], 1), (-1, 0, 0))):
        mesh = Mesh(V, F, uvs, up)
        T, B, N, ok = tangents.tangent_frames(mesh, 8, 4)
        assert ok.all()
        np.testing.assert_allclose(T.reshape(-1, 3), np.tile(t_axis, (32, 1)), atol=1e-9)
        np.testing.assert_allclose(B.reshape(-1, 3), np.tile((0, 1, 0), (32, 1)), atol=1e-9)
        np.testing.assert_allclose(N.reshape(-1, 3), np.tile((0, 0, 1), (32, 1)), atol=1e-9)
        ts = tangents.tangent_space_normals(mesh, n)
        np.testing.assert_allclose(ts[2, 3], (0.6 * t_axis[0], 0.0, 0.8), atol=1e-9)


def test_sphere_tangent_frames_match_the_analytic_ones():
    mesh = uv_sphere()
    T, B, N, ok = tangents.tangent_frames(mesh, W, H)
    Ta, Ba, Na = analytic_frames(W, H)
    assert ok.all()
    rows = slice(2, H - 2)                      # away from the poles, where u degenerates
    assert np.min(np.sum(N * Na, -1)[rows]) > 0.995
    assert np.min(np.sum(T * Ta, -1)[rows]) > 0.995
    assert np.min(np.sum(B * Ba, -1)[rows]) > 0.99
    # a normal tilted toward +u and -v reads (0.5, -0.3, 1) in tangent space
    tilted = Na + 0.5 * Ta - 0.3 * Ba
    tilted /= np.linalg.norm(tilted, axis=-1, keepdims=True)
    ts = tangents.tangent_space_normals(mesh, tilted)
    expected = np.array([0.5, -0.3, 1.0]) / np.linalg.norm([0.5, -0.3, 1.0])
    assert np.max(np.abs(ts[rows] - expected)) < 0.03


def test_texels_outside_the_uv_layout_are_unperturbed():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    mesh = Mesh(V, [[0, 1, 2]], V[:, :2] * 0.5, np.tile([0, 0, 1.0], (3, 1)))  # lower-left
    n = np.zeros((8, 8, 3))
    n[...] = (0.0, 0.6, 0.8)
    ts = tangents.tangent_space_normals(mesh, n)
    hits = tangents.rasterize_uvs(mesh, 8, 8)
    assert hits.valid[7, 0] and not hits.valid[0, 7]       # row 7 is v near 0
    np.testing.assert_allclose(ts[0, 7], (0, 0, 1))
    np.testing.assert_allclose(ts[7, 0], (0, 0.6, 0.8), atol=1e-9)


def test_shadow_bits_round_trip():
    rng = np.random.default_rng(3)
    for n in (1, 31, 32, 33, 70):
        visible = rng.random((3, 5, n)) > 0.5
        bits = names.pack_shadow_bits(visible)
        assert bits.dtype == np.uint32 and bits.shape == (3, 5, -(-n // 32))
        np.testing.assert_array_equal(names.unpack_shadow_bits(bits, n), visible)
    one = np.zeros((1, 1, 40), bool)
    one[0, 0, 35] = True
    assert names.pack_shadow_bits(one)[0, 0].tolist() == [0, 1 << 3]


# -- publish / open ------------------------------------------------------------------------------------
def test_publish_writes_crate_layers_and_the_documented_layout(published):
    root, _ = published
    assert root.name == "head.usd" and root.is_file()
    folder = root.parent / "head.data" / "v0001"
    # the root layer at exactly --out, its data in one version folder beside it, nothing else
    assert sorted(p.name for p in root.parent.iterdir()) == ["head.data", "head.usd"]
    assert [p.name for p in (root.parent / "head.data").iterdir()] == ["v0001"]
    from pxr import Sdf
    for layer in (root, folder / "head_payload.usd"):
        assert layer.read_bytes()[:8] == b"PXR-USDC", layer
        assert Sdf.FileFormat.FindById("usdc").CanRead(str(layer))
        assert not Sdf.FileFormat.FindById("usda").CanRead(str(layer))
    marker = dict(Sdf.Layer.OpenAsAnonymous(str(root)).customLayerData)["lightstage"]
    assert marker["tool"] == "lightstage" and marker["kind"] == "asset"
    assert marker["format"] == layout.FORMAT == 2 and marker["data"] == "head.data/v0001"
    assert json.loads((folder / writer.MARKER).read_text())["kind"] == "asset-data"
    files = listing(folder)
    for rel in ("field/diffuse_coefficients.exr", "field/diffuse_bases.npz",
                "field/specular_bases.npy", "field/shadow_maps.exr",
                "field/specular_view_directions.exr", "maps/normal.exr", "maps/albedo.exr",
                "maps/coverage.exr", "preview/normal_tangent.exr", "preview/roughness.exr"):
        assert rel in files
    # the root layer references nothing outside its own version's folder
    for path in referenced_files(root):
        assert path == root or folder in path.parents, path
    assert temporaries(root.parent) == []
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(folder / "field/diffuse_coefficients.exr"))
    spec = inp.spec()
    inp.close()
    assert (spec.width, spec.height, spec.nchannels) == (W, H, K)
    assert str(spec.format) == "half" and spec.tile_width == names.DEFAULT_EXR_TILE
    assert list(spec.channelnames) == ["c000", "c001", "c002", "c003"]


FRESH_PROCESS_CHECK = """
    import json, sys, os
    from pxr import Usd, Sdf, UsdGeom, UsdShade, UsdValidation
    root = sys.argv[1]
    out = {}
    # first, before anything loads the payload
    unloaded = Usd.Stage.Open(root, Usd.Stage.LoadNone)
    head = unloaded.GetPrimAtPath("/head")
    out["unloaded"] = [bool(head), head.IsLoaded(), bool(unloaded.GetPrimAtPath("/head/field")),
                       any("head_payload" in layer.identifier
                           for layer in Sdf.Layer.GetLoadedLayers()),
                       len(list(UsdGeom.ModelAPI(head).GetExtentsHint()))]
    del unloaded, head
    stage = Usd.Stage.Open(root)
    field = stage.GetPrimAtPath("/head/field")
    mesh = stage.GetPrimAtPath("/head/Geometry/face")
    out["fieldType"] = field.GetTypeName()
    out["fieldSchemaKnown"] = field.GetPrimTypeInfo().GetSchemaType().typeName
    out["apiApplied"] = mesh.HasAPI("LightStageFieldBindingAPI")
    out["target"] = [str(t) for t in mesh.GetRelationship("lightStage:field").GetTargets()]
    out["k"] = field.GetAttribute("lightStage:compression:k").Get()
    # an attribute the publisher left unauthored reads the schema's fallback
    spec = field.GetAttribute("lightStage:maps:specularIntensity")
    out["unauthoredAsset"] = spec.HasAuthoredValue()
    out["etaFallback"] = field.GetPrimDefinition().GetAttributeFallbackValue("lightStage:eta")
    out["defaultPrim"] = stage.GetDefaultPrim().GetName()
    out["kind"] = Usd.ModelAPI(stage.GetDefaultPrim()).GetKind()
    out["upAxis"] = UsdGeom.GetStageUpAxis(stage)
    out["mpu"] = UsdGeom.GetStageMetersPerUnit(stage)
    paths = {}
    for attr in field.GetAttributes():
        v = attr.Get()
        if isinstance(v, Sdf.AssetPath):
            paths[attr.GetName()] = [v.path, v.resolvedPath]
    out["paths"] = paths
    bound = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()[0]
    out["material"] = str(bound.GetPath()) if bound else None
    surface = bound.ComputeSurfaceSource()[0]
    out["surface"] = surface.GetIdAttr().Get() if surface else None
    normal_src = surface.GetInput("normal").GetConnectedSource()[0].GetPrim()
    nt = UsdShade.Shader(normal_src)
    out["normalTexture"] = [nt.GetInput("file").Get().path, nt.GetInput("sourceColorSpace").Get(),
                            list(nt.GetInput("scale").Get()), list(nt.GetInput("bias").Get())]
    reg = UsdValidation.ValidationRegistry()
    names = sorted(m.name for m in reg.GetAllValidatorMetadata()
                   if not m.isSuite and "UsdzValidators" not in list(m.GetKeywords())
                   and m.name != "usdUtilsValidators:RootPackageValidator")
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadValidatorsByName(names))
    out["validators"] = len(names)
    errors = [e for e in ctx.Validate(stage)
              if e.GetType() == UsdValidation.ValidationErrorType.Error]
    # usd-core has no MaterialX node definitions: the looks' ND_* shader ids are unknown to
    # Sdr (README); those findings are listed apart, with the ids
    def nd_id(e):
        sites = [s.GetProperty().GetPrim() if s.IsProperty() else s.GetPrim()
                 for s in e.GetSites()]
        ids = {UsdShade.Shader(p).GetIdAttr().Get() for p in sites if p}
        return ids.pop() if e.GetIdentifier().endswith(".MissingShaderIdInRegistry") and \
            len(ids) == 1 else None
    out["ndIds"] = sorted({nd_id(e) for e in errors if nd_id(e)})
    out["usdErrors"] = [e.GetErrorAsString() for e in errors if not nd_id(e)]
    print(json.dumps(out))
"""


def _copy_asset(root: Path, folder: Path) -> Path:
    """A copy of the asset at ``root`` (its root layer and data folder) in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy2(root, folder / root.name)
    shutil.copytree(layout.data_folder(root), folder / layout.data_folder(root).name)
    return folder / root.name


def test_a_plain_usd_process_opens_the_asset(published, tmp_path):
    root, data = published
    # the asset moved elsewhere still works: every path in it is relative
    moved = _copy_asset(root, tmp_path / "elsewhere")
    version = moved.parent / "head.data" / "v0001"
    env = {"PATH": os.environ.get("PATH", ""), "PXR_PLUGINPATH_NAME": str(PLUGIN)}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(FRESH_PROCESS_CHECK),
                           str(moved)], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["fieldType"] == out["fieldSchemaKnown"] == "LightStageReflectanceField"
    assert out["apiApplied"] and out["target"] == ["/head/field"]
    assert out["k"] == K
    assert out["unauthoredAsset"] is False and out["etaFallback"] == pytest.approx(1.4)
    assert (out["defaultPrim"], out["kind"], out["upAxis"], out["mpu"]) == ("head", "component",
                                                                            "Y", 1.0)
    assert out["validators"] > 10 and out["usdErrors"] == []
    import MaterialX as mx
    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    assert "ND_open_pbr_surface_surfaceshader" in out["ndIds"]
    assert all(i.startswith("ND_") and lib.getNodeDef(i) is not None for i in out["ndIds"])
    assert out["paths"]
    for attr, (authored, resolved) in out["paths"].items():
        assert authored.startswith("./"), (attr, authored)
        assert Path(resolved) == version / authored[2:] and Path(resolved).is_file(), attr
    assert out["material"] == "/head/Materials/fitted" and out["surface"] == "UsdPreviewSurface"
    assert out["normalTexture"] == ["./preview/normal_tangent.exr", "raw", [2, 2, 2, 1],
                                    [-1, -1, -1, 0]]
    # LoadNone: the root prim and its extentsHint, no payload layer opened, no field
    assert out["unloaded"] == [True, False, False, False, 2]


def test_open_asset_returns_what_was_published(published):
    root, data = published
    view = read.open_asset_view(root)
    assert view.root == root and view.name == "head" and view.version == "1"
    assert view.format == 2 and view.directory == root.parent / "head.data" / "v0001"
    assert view.texel_resolution == (W, H) and view.k == K and view.compression == "pca"
    assert view.tile_size == 0 and view.eta == pytest.approx(1.4)
    assert view.color_space == names.DEFAULT_COLOR_SPACE
    np.testing.assert_allclose(view.light_color, (1.0, 0.9, 0.8), rtol=1e-6)
    np.testing.assert_allclose(view.basis.directions, data.basis.directions, atol=1e-6)
    np.testing.assert_allclose(view.basis.solid_angles, data.basis.solid_angles, rtol=1e-6)
    assert view.basis.grid == GRID
    assert view.capture["path"] == "/captures/subject01" and view.capture["tool"] == "lightstage"
    (camera,) = view.cameras
    np.testing.assert_allclose(camera.K, data.cameras[0].K)
    np.testing.assert_allclose(camera.camera_from_world, data.cameras[0].camera_from_world)
    assert (camera.width, camera.height) == (96, 64)
    assert view.files["specular_intensity"] is None
    np.testing.assert_allclose(view.image("albedo"), data.maps["albedo"], atol=2e-3)
    np.testing.assert_allclose(view.image("normal"), data.maps["normal"], atol=1e-6)
    np.testing.assert_allclose(view.image("diffuse_coefficients"),
                               data.diffuse_coefficients, rtol=2e-3, atol=2e-3)
    visible = names.unpack_shadow_bits(data.shadow_maps, len(data.basis))
    np.testing.assert_array_equal(names.unpack_shadow_bits(view.shadow_bits(), view.n_lights),
                                  visible)
    bases, mean = view.bases("diffuse")
    np.testing.assert_allclose(bases, data.diffuse_bases.bases, rtol=1e-6)
    np.testing.assert_allclose(mean, data.diffuse_bases.mean, rtol=1e-6)
    assert view.bases("specular")[1] is None
    mesh = view.mesh()
    np.testing.assert_allclose(mesh.vertices, data.mesh.vertices, atol=1e-7)
    np.testing.assert_array_equal(mesh.faces, data.mesh.faces)
    np.testing.assert_allclose(mesh.uvs, data.mesh.uvs, atol=1e-7)


def test_preview_textures_hold_tangent_normals_and_preview_roughness(published):
    root, data = published
    view = read.open_asset_view(root)
    encoded = imageio.read_image(view.preview["normal"])[0]
    ts = 2.0 * encoded - 1.0
    # the normal map is the geometric normal: unperturbed, (0, 0, 1), in tangent space
    rows = slice(2, H - 2)
    assert np.max(np.abs(ts[rows] - (0.0, 0.0, 1.0))) < 0.02
    rough = imageio.read_image(view.preview["roughness"])[0][..., 0]
    np.testing.assert_allclose(rough, np.sqrt(data.maps["roughness"]), atol=2e-3)


def test_head_mesh_publishes_and_validates(tmp_path):
    from lightstage.core import mesh as meshio
    from lightstage.simulate.scene import default_mesh_path, placement
    from lightstage.asset.validate import validate
    path = default_mesh_path()
    raw = meshio.load(path)
    head = raw.transformed(placement(path, raw))
    data = make_asset_data()
    data.mesh = head
    T, B, N, ok = tangents.tangent_frames(head, W, H)
    data.maps["normal"] = N
    data.maps["coverage"] = ok.astype(float)
    data.specular_view_directions = N
    root = write.write_asset(tmp_path / "LeePerrySmith.usd", data)
    assert validate(root) == []
    folder = read.open_asset_view(root).directory
    ts = 2.0 * imageio.read_image(folder / "preview/normal_tangent.exr")[0] - 1.0
    assert np.percentile(np.abs(ts[ok] - (0, 0, 1)).max(axis=1), 99) < 0.02


def test_publish_refuses_bad_data_before_writing(tmp_path):
    out = tmp_path / "head.usd"
    data = make_asset_data()
    data.diffuse_coefficients = np.zeros((H, W, K + 1))
    with pytest.raises(AssetError, match=r"diffuse_coefficients has 5 channel\(s\), expected 4"):
        write.write_asset(out, data)
    data = make_asset_data()
    data.maps["albedo"] = np.zeros((H // 2, W, 3))
    with pytest.raises(AssetError, match="albedo is 48 x 12, the texel resolution is 48 x 24"):
        write.write_asset(out, data)
    data = make_asset_data()
    del data.maps["coverage"]
    with pytest.raises(AssetError, match="needs coverage"):
        write.write_asset(out, data)
    data = make_asset_data()
    data.diffuse_bases = None
    with pytest.raises(AssetError, match="'pca' needs the diffuse bases"):
        write.write_asset(out, data)
    data = make_asset_data()
    data.shadow_maps = np.ones((H, W, len(data.basis)), bool)
    with pytest.raises(AssetError, match="expected 1 .pack the per-light visibility"):
        write.write_asset(out, data)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(OutputRefused, match="not a valid USD prim name"):
        write.write_asset(tmp_path / "my head.usd", make_asset_data())
    with pytest.raises(OutputRefused, match="names the asset's root layer NAME.usd"):
        write.write_asset(tmp_path / "head", make_asset_data())
    assert list(tmp_path.iterdir()) == []


def test_publish_takes_in_files_already_written(tmp_path):
    data = make_asset_data()
    coeffs = tmp_path / "scratch" / "coeffs.exr"
    coeffs.parent.mkdir()
    imageio.write_image(coeffs, data.diffuse_coefficients, dtype="half", tile=16)
    bases = tmp_path / "scratch" / "bases.npy"
    np.save(bases, np.ones((K, len(data.basis), 1), np.float32))
    data.diffuse_coefficients = write.TextureData(file=coeffs, move=True)
    data.diffuse_bases = bases
    root = write.write_asset(tmp_path / "head.usd", data)
    assert not coeffs.exists() and bases.exists()          # moved, copied
    view = read.open_asset_view(root)
    assert view.files["diffuse_coefficients"].name == "diffuse_coefficients.exr"
    assert view.bases("diffuse")[0].shape == (K, len(data.basis), 1)


@pytest.mark.parametrize("step", ["_write_payload", "_write_root", "validate"])
def test_a_failed_publish_keeps_the_previous_version_and_cleans_up(tmp_path, monkeypatch, step):
    out = tmp_path / "head.usd"
    write.write_asset(out, make_asset_data(version="1"))
    before = tree_digest(tmp_path)

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(write, step, broken)
    with pytest.raises(RuntimeError, match="disk full"):
        write.write_asset(out, make_asset_data(seed=1, version="2"))
    assert tree_digest(tmp_path) == before               # not a file more or less
    assert read.open_asset_view(out).version == "1"


def test_republishing_replaces_the_version_and_removes_the_old_one(published, tmp_path):
    out = _copy_asset(published[0], tmp_path)
    view = read.open_asset_view(out)                    # holds the version-1 layers
    write.write_asset(out, make_asset_data(seed=5, version="2"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["head.data", "head.usd"]
    assert [p.name for p in (tmp_path / "head.data").iterdir()] == ["v0002"]
    assert temporaries(tmp_path) == []
    from pxr import Usd
    stage = Usd.Stage.Open(str(out))                     # exactly the --out path
    assert stage.GetDefaultPrim().GetAssetInfoByKey("version") == "2"
    for path in referenced_files(out):
        assert path == out.resolve() or tmp_path / "head.data" / "v0002" in path.parents, path
    new = read.open_asset_view(out)
    assert new.version == "2" and new.directory == tmp_path / "head.data" / "v0002"
    np.testing.assert_allclose(new.image("albedo"), make_asset_data(seed=5).maps["albedo"],
                               atol=2e-3)
    # a stage this process had open follows the new root layer
    assert view.stage.GetDefaultPrim().GetAssetInfoByKey("version") == "2"


def test_publish_refuses_a_data_folder_holding_user_files(published, tmp_path):
    out = _copy_asset(published[0], tmp_path)
    (tmp_path / "head.data" / "notes.txt").write_text("precious")
    before = tree_digest(tmp_path)
    with pytest.raises(OutputRefused, match="holds notes.txt, which lightstage did not write"):
        write.write_asset(out, make_asset_data(seed=2, version="2"))
    assert tree_digest(tmp_path) == before


def _old_layout_copy(root: Path, folder: Path) -> Path:
    """The asset at ``root`` as lightstage wrote it before format 2: ``head/head.usd`` beside
    its payload and files in one folder, no marker in the root layer."""
    from pxr import Sdf
    old = folder / "head"
    shutil.copytree(root.parent / "head.data" / "v0001", old)
    (old / writer.MARKER).unlink()
    shutil.copy2(root, old / "head.usd")
    layer = Sdf.Layer.FindOrOpen(str(old / "head.usd"))
    layer.customLayerData = {}
    prim = layer.GetPrimAtPath("/head")
    prim.payloadList.explicitItems = [Sdf.Payload("./head_payload.usd")]
    layer.Save()
    return old


def test_an_asset_in_the_old_layout_still_opens(published, tmp_path):
    from lightstage.asset.validate import errors_of, validate
    root, data = published
    old = _old_layout_copy(root, tmp_path)
    for given in (old, old / "head.usd", tmp_path / "head.usd"):
        view = read.open_asset_view(given)
        assert view.root == old / "head.usd" and view.format == 1 and view.directory == old
        np.testing.assert_allclose(view.image("albedo"), data.maps["albedo"], atol=2e-3)
        assert view.preview["normal"] == old / "preview/normal_tangent.exr"
    assert errors_of(validate(old)) == []
    before = tree_digest(tmp_path)
    with pytest.raises(OutputRefused, match="old NAME/NAME.usd layout .format 1.*publish to "):
        write.write_asset(old / "head.usd", data)
    assert tree_digest(tmp_path) == before


def test_a_future_format_is_refused_naming_both_versions(published, tmp_path):
    from pxr import Sdf
    copy = _copy_asset(published[0], tmp_path)
    layer = Sdf.Layer.FindOrOpen(str(copy))
    marker = dict(layer.customLayerData)["lightstage"]
    layer.customLayerData = {"lightstage": dict(marker, format=3)}
    layer.Save()
    with pytest.raises(AssetError, match=r"format 3; this lightstage \(.*\) reads formats 1, 2"):
        read.open_asset_view(copy)


# -- a kill during publish -----------------------------------------------------------------------------
KILL_SCRIPT = """
    import sys, time
    sys.path.insert(0, {tests!r})
    from lightstage.asset import layout, write
    from lightstage.core import imageio, writer
    from test_asset_files import make_asset_data
    phase = sys.argv[2]
    def pause(where):
        print(where, flush=True)
        time.sleep(60)
    if phase == "data":                     # while the new version's files are written aside
        write_image, count = imageio.write_image, [0]
        def slow_write(*a, **k):
            write_image(*a, **k)
            count[0] += 1
            if count[0] == 3:
                pause(phase)
        imageio.write_image = slow_write
    elif phase == "data written":           # the version folder in place, the old root layer
        put = write._put_root_in_place
        write._put_root_in_place = lambda *a: (pause(phase), put(*a))
    elif phase == "root written":           # the new root layer aside, not renamed yet
        validate = write.validate
        write.validate = lambda *a: (pause(phase), validate(*a))[1]
    elif phase == "root renamed":           # the new root layer in place, the old version kept
        remove = layout.remove_superseded
        layout.remove_superseded = lambda *a, **k: (pause(phase), remove(*a, **k))
    elif phase == "cleanup":                # the old version renamed aside, not yet removed
        move_new, count = writer.move_new, [0]
        def slow_move(*a):
            move_new(*a)
            count[0] += 1
            if count[0] == 2:
                pause(phase)
        writer.move_new = slow_move
    print("start", flush=True)
    write.write_asset(sys.argv[1], make_asset_data(seed=7, version="2"))
    print("done", flush=True)
"""


def _publish_in_child(out: Path, phase: str) -> subprocess.Popen:
    script = textwrap.dedent(KILL_SCRIPT).format(tests=str(Path(__file__).parent))
    env = dict(os.environ, LIGHTSTAGE_PROGRESS="0")
    return subprocess.Popen([sys.executable, "-c", script, str(out), phase], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def _wait_for(proc: subprocess.Popen, marker: str) -> None:
    for line in proc.stdout:
        if line.strip() == marker:
            return
    raise AssertionError(f"child ended before {marker!r} (status {proc.wait()})")


def _assert_whole(out: Path, versions: dict[str, list[str]]) -> str:
    """The asset at ``out`` opens whole: one complete version (of ``versions``, version ->
    listing of its folder), every file it references inside that version's folder."""
    from lightstage.asset.validate import errors_of, validate
    view = read.open_asset_view(out)
    assert errors_of(validate(out)) == []
    assert listing(view.directory) == versions[view.version]
    for path in referenced_files(out):
        assert path == out.resolve() or view.directory in path.parents, path
    return view.version


@pytest.mark.parametrize("phase, survivor", [("data", "1"), ("data written", "1"),
                                             ("root written", "1"), ("root renamed", "2"),
                                             ("cleanup", "2")])
def test_a_kill_during_publish_leaves_a_whole_asset(published, tmp_path, phase, survivor):
    out = _copy_asset(published[0], tmp_path)
    complete = {"1": listing(tmp_path / "head.data" / "v0001"),
                "2": listing(tmp_path / "head.data" / "v0001")}   # same files, new bytes
    proc = _publish_in_child(out, phase)
    try:
        _wait_for(proc, phase)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert _assert_whole(out, complete) == survivor
    # the next publish leaves its version alone, no temporary, no superseded version
    write.write_asset(out, make_asset_data(seed=9, version="3"))
    assert _assert_whole(out, {"3": complete["1"]}) == "3"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["head.data", "head.usd"]
    assert len(list((tmp_path / "head.data").iterdir())) == 1
    assert temporaries(tmp_path) == []


@pytest.mark.slow
def test_kills_at_random_times_never_break_the_asset(published, tmp_path):
    out = _copy_asset(published[0], tmp_path)
    complete = listing(tmp_path / "head.data" / "v0001")
    rng = np.random.default_rng(11)
    # time one whole child publish to spread the kills over it
    t0 = time.monotonic()
    proc = _publish_in_child(out, "none")
    _wait_for(proc, "start")
    t_start = time.monotonic() - t0
    _wait_for(proc, "done")
    proc.wait(timeout=60)
    t_done = time.monotonic() - t0
    seen = set()
    for delay in rng.uniform(t_start, t_done, 4):
        proc = _publish_in_child(out, "none")
        time.sleep(delay)
        proc.kill()
        proc.wait(timeout=60)
        seen.add(_assert_whole(out, {"1": complete, "2": complete}))
    assert seen <= {"1", "2"}


# -- lightstage validate ------------------------------------------------------------------------------
def run_validate(path, capsys) -> tuple[int, list[str]]:
    from lightstage_tools.cli import main
    status = main(["validate", str(path)])
    lines = capsys.readouterr().out.splitlines()
    return status, lines


def test_validate_passes_on_a_good_asset(published, capsys):
    root, _ = published
    status, lines = run_validate(root, capsys)
    assert status == 0 and lines == []


def _corrupt_copy(root: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the asset to damage: its root layer and the folder of its version."""
    copy = _copy_asset(root, tmp_path)
    return copy, read.open_asset_view(copy).directory


def _edit_field(folder: Path, edit) -> None:
    from pxr import Sdf
    layer = Sdf.Layer.FindOrOpen(str(folder / "head_payload.usd"))
    edit(layer.GetPrimAtPath("/head/field"), layer)
    layer.Save()
    # a deliberate edit: record the payload's new size and checksum, so that the schema's
    # checks (not the integrity record's) are what these tests see
    from lightstage.asset import integrity
    integrity.record(folder)


def _shorter_solid_angles(prim, layer):
    attr = prim.attributes["lightStage:basis:solidAngles"]
    attr.default = list(attr.default)[:-1]


def _longer_direction(prim, layer):
    attr = prim.attributes["lightStage:basis:directions"]
    d = [tuple(x) for x in attr.default]
    d[3] = tuple(1.5 * c for c in d[3])
    attr.default = d


def _bad_grid(prim, layer):
    from pxr import Gf
    prim.attributes["lightStage:basis:grid"].default = Gf.Vec2i(8, 3)


def _k_attribute(prim, layer):
    prim.attributes["lightStage:compression:k"].default = K + 2


def _newer_version(prim, layer):
    prim.attributes["lightStage:schemaVersion"].default = names.SCHEMA_VERSION + 1


def _target_mesh(prim, layer):
    mesh = layer.GetPrimAtPath("/head/Geometry/face")
    rel = mesh.relationships["lightStage:field"]
    rel.targetPathList.explicitItems = ["/head/Materials/fitted"]


CORRUPTIONS = {
    "missing texture": (lambda c: (c / "maps/albedo.exr").unlink(),
                        "lightStage:maps:albedo: file ./maps/albedo.exr not found"),
    "wrong size": (lambda c: imageio.write_image(c / "maps/roughness.exr", np.zeros((H // 2, W))),
                   "maps/roughness.exr: is 48 x 12, the texel resolution is 48 x 24"),
    "wrong channel count": (lambda c: imageio.write_image(c / "maps/albedo.exr",
                                                          np.zeros((H, W, 1))),
                            "maps/albedo.exr: has 1 channel(s), expected 3"),
    "coefficients disagree with k": (
        lambda c: imageio.write_image(c / "field/specular_coefficients.exr",
                                      np.zeros((H, W, K - 1)), dtype="half"),
        # (a PCA specular rank may be below k: the count is checked against the bases)
        "field/specular_coefficients.exr: has 3 channel(s) but head.data/v0001/field/"
        "specular_bases.npy holds 4 bases"),
    "bases disagree with k": (
        lambda c: np.save(c / "field/specular_bases.npy", np.zeros((K + 1, 32, 1), np.float32)),
        "field/specular_bases.npy: holds 5 bases but lightStage:compression:k is 4"),
    "k attribute disagrees with the files": (
        lambda c: _edit_field(c, _k_attribute),
        "field/diffuse_coefficients.exr: has 4 channel(s) but lightStage:compression:k is 6"),
    "bases over the wrong lights": (
        lambda c: np.save(c / "field/specular_bases.npy", np.zeros((K, 31, 1), np.float32)),
        "bases are over 31 lights, the light basis has 32"),
    "shadow map words vs n": (
        lambda c: imageio.write_image(c / "field/shadow_maps.exr",
                                      np.zeros((H, W, 2), np.uint32), dtype="uint32"),
        "field/shadow_maps.exr: has 2 channel(s); 32 lights need 1 packed 32-bit word(s)"),
    "non-unit direction": (lambda c: _edit_field(c, _longer_direction),
                           "1 light direction(s) are not unit vectors (light 3 has length 1.5)"),
    "mismatched array lengths": (lambda c: _edit_field(c, _shorter_solid_angles),
                                 "32 light directions but 31 solid angles"),
    "grid does not hold the lights": (lambda c: _edit_field(c, _bad_grid),
                                      "lightStage:basis:grid 8x3 does not hold 32 lights"),
    "binding targets a material": (lambda c: _edit_field(c, _target_mesh),
                                   "lightStage:field targets /head/Materials/fitted, which is not a "
                                   "LightStageReflectanceField"),
    "newer schema version": (lambda c: _edit_field(c, _newer_version),
                             "lightStage:schemaVersion 2 is newer than this reader (1)"),
    "non-unit normals": (lambda c: imageio.write_image(c / "maps/normal.exr",
                                                       np.full((H, W, 3), 0.5)),
                         "maps/normal.exr: 1080 covered texel(s) are not unit vectors"),
}


@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
def test_validate_fails_on_a_broken_asset(published, tmp_path, capsys, corruption):
    root, _ = published
    copy, folder = _corrupt_copy(root, tmp_path)
    damage, message = CORRUPTIONS[corruption]
    damage(folder)
    status, lines = run_validate(copy, capsys)
    assert status == 2
    assert all(line.startswith(f"{copy}: ") for line in lines)
    assert any(message in line and ": error: " in line for line in lines), lines


def test_open_asset_refuses_a_newer_schema(published, tmp_path):
    root, _ = published
    copy, folder = _corrupt_copy(root, tmp_path)
    _edit_field(folder, _newer_version)
    with pytest.raises(AssetError, match="schemaVersion 2; this lightstage reads up to 1"):
        read.open_asset_view(copy)


def test_validate_reports_usd_rules_too(published, tmp_path, capsys):
    from pxr import Sdf
    root, _ = published
    copy, _ = _corrupt_copy(root, tmp_path)
    layer = Sdf.Layer.FindOrOpen(str(copy))
    layer.ClearDefaultPrim()
    layer.Save()
    status, lines = run_validate(copy, capsys)
    assert status == 2
    assert any("MissingDefaultPrim" in line for line in lines), lines


def test_validate_names_an_unreadable_asset(tmp_path, capsys):
    from lightstage_tools.cli import main
    assert main(["validate", str(tmp_path / "nothing" / "nothing.usd")]) == 2
    assert "asset not found" in capsys.readouterr().err
