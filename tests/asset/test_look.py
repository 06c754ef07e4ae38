"""The asset as studios consume it (issue 15, items 3-5): the MaterialX look (OpenPBR and
standard_surface) validated by MaterialX's own validator, node definitions of its standard
libraries, texture colour spaces, the ``look`` variant set with relit previews equal to what
``lightstage relight ASSET.usd`` writes, the component structure, USD's validators on every
variant with only the MaterialX-id exemption.

The published asset is the session's default one (tests/asset/test_publish.py's, same
settings); expectations are computed here: MaterialX's libraries loaded here, the relight
command run, the lobe energy integrated on a grid of its own.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import MaterialX as mx
import numpy as np
import pytest
from conftest import run_cli, shared_asset

from lightstage.asset import integrity, layout, look, validate, write
from lightstage.core import brdf, imageio

ENVMAPS = sorted(Path(str(resources.files("lightstage") / "data" / "envmaps")).glob("*.hdr"))
RELIT = [f"relit_{p.stem}" for p in ENVMAPS]


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    """The default asset (the same as test_publish's: one publish per session)."""
    return shared_asset(tmp_path_factory, "publish-e2e", grid=(64, 32), size=(160, 120), seed=3,
                        workers=2)


@pytest.fixture(scope="module")
def libraries():
    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def _stage(asset, variant=None):
    from pxr import Usd
    stage = Usd.Stage.Open(str(asset))
    if variant:
        stage.GetDefaultPrim().GetVariantSets().GetVariantSet("look").SetVariantSelection(variant)
    return stage


def _version(asset) -> Path:
    from pxr import Sdf
    return layout.version_folder(asset, Sdf.Layer.FindOrOpen(str(asset)))


def _bound(stage):
    from pxr import UsdShade
    face = stage.GetPrimAtPath("/head/Geometry/face")
    return UsdShade.MaterialBindingAPI(face).ComputeBoundMaterial()[0]


def test_materialx_ships_the_node_definitions_the_look_uses(libraries):
    for nd in ("ND_open_pbr_surface_surfaceshader", "ND_standard_surface_surfaceshader",
               "ND_image_color3", "ND_normalmap_float", "ND_surface_unlit"):
        assert libraries.getNodeDef(nd) is not None, nd
    assert mx.getVersionString() == "1.39.5"


def test_the_mtlx_document_validates_with_materialx(published, libraries):
    _, asset = published
    path = _version(asset) / "head_look.mtlx"
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(path))
    doc.setDataLibrary(libraries)
    ok, message = doc.validate()
    assert ok, message
    materials = {m.getName(): m for m in doc.getMaterialNodes()}
    assert set(materials) == {"fitted", "fitted_standard_surface", *RELIT}
    shader = lambda name: mx.getShaderNodes(materials[name])[0]  # noqa: E731
    assert shader("fitted").getCategory() == "open_pbr_surface"
    assert shader("fitted_standard_surface").getCategory() == "standard_surface"
    assert {shader(r).getCategory() for r in RELIT} == {"surface_unlit"}
    # every node is a node definition of the standard libraries; every file is beside it
    for node in doc.getNodes():
        assert node.getNodeDef() is not None, node.getName()
        if node.getCategory() != "surfacematerial":
            assert libraries.getNodeDef(node.getNodeDefString()) is not None, node.getName()
        for port in node.getInputs():
            if port.getType() == "filename":
                assert (path.parent / port.getValueString()).is_file(), port.getValueString()
    # the colour textures in the asset's (linear) space, the data textures raw
    albedo = doc.getNode("fitted_albedo").getInput("file")
    assert albedo.getColorSpace() == "lin_rec709" and albedo.getValueString() == "maps/albedo.exr"
    for name in ("fitted_normal_texture", "fitted_roughness", "fitted_specular_weight"):
        assert doc.getNode(name).getInput("file").getColorSpace() == "", name
    assert doc.getColorSpace() == "lin_rec709"


def test_every_nd_id_in_the_asset_is_a_standard_node_definition(published, libraries):
    from pxr import Sdf, UsdShade
    _, asset = published
    ids = set()
    for variant in ["fitted", *RELIT]:
        stage = _stage(asset, variant)
        for prim in stage.Traverse():
            if prim.IsA(UsdShade.Shader):
                sid = UsdShade.Shader(prim).GetIdAttr().Get()
                if sid.startswith("ND_"):
                    ids.add(sid)
                    nd = libraries.getNodeDef(sid)
                    assert nd is not None, sid
                    for port in UsdShade.Shader(prim).GetInputs():
                        assert nd.getActiveInput(port.GetBaseName()) is not None, \
                            (prim.GetPath(), port.GetBaseName())
                else:
                    assert sid.startswith("Usd"), sid
    assert {"ND_open_pbr_surface_surfaceshader", "ND_standard_surface_surfaceshader",
            "ND_surface_unlit"} <= ids


def test_every_texture_path_resolves_and_is_recorded(published):
    from pxr import Sdf
    _, asset = published
    folder = _version(asset)
    record = integrity.load(folder)
    seen = set()
    for variant in ["fitted", *RELIT]:
        stage = _stage(asset, variant)
        for prim in stage.Traverse():
            for attr in prim.GetAttributes():
                value = attr.Get()
                if isinstance(value, Sdf.AssetPath) and value.path:
                    assert value.path.startswith("./"), (attr.GetPath(), value.path)
                    assert value.resolvedPath and Path(value.resolvedPath).is_file(), \
                        attr.GetPath()
                    seen.add(Path(value.resolvedPath).relative_to(folder).as_posix())
    assert {"look/specular_weight.exr", "preview/roughness.exr", "preview/normal_tangent.exr",
            "maps/albedo.exr", *(f"look/{r}.exr" for r in RELIT)} <= seen
    # files.json records every file of the version: the new ones too
    on_disk = {p.relative_to(folder).as_posix() for p in folder.rglob("*")
               if p.is_file() and not p.name.startswith(".") and p.name != "files.json"}
    assert on_disk <= set(record) and "head_look.mtlx" in record
    assert not integrity.problems(folder, checksums=True)


def test_colour_spaces_right_on_every_texture(published):
    """Colour (albedo, relit) in the asset's linear space, data raw; UsdUVTexture's
    sourceColorSpace 'auto' for the linear colour EXRs (not 'raw', which Blender reads as
    Non-Color), 'raw' for data."""
    from pxr import UsdShade
    _, asset = published
    colour_files = {"./maps/albedo.exr", *(f"./look/{r}.exr" for r in RELIT)}
    checked = 0
    for variant in ["fitted", *RELIT]:
        stage = _stage(asset, variant)
        for prim in stage.Traverse():
            if not prim.IsA(UsdShade.Shader):
                continue
            shader = UsdShade.Shader(prim)
            file = shader.GetInput("file")
            if not file:
                continue
            path = file.Get().path
            colour = path in colour_files
            assert file.GetAttr().GetColorSpace() == ("lin_rec709_scene" if colour else "raw"), \
                (prim.GetPath(), path)
            if shader.GetIdAttr().Get() == "UsdUVTexture":
                assert shader.GetInput("sourceColorSpace").Get() == ("auto" if colour else
                                                                     "raw"), prim.GetPath()
                # the file's own header: linear half/float data
                assert imageio.image_info(Path(file.Get().resolvedPath)).format in ("half",
                                                                                    "float")
            checked += 1
    assert checked >= 10


def test_the_look_variant_set(published):
    from pxr import Sdf, UsdShade
    _, asset = published
    stage = _stage(asset)
    vset = stage.GetDefaultPrim().GetVariantSets().GetVariantSet("look")
    assert vset.GetVariantNames() == sorted(["fitted", *RELIT])
    assert vset.GetVariantSelection() == "fitted"
    # authored in the root layer (the asset's interface), selectable before the payload loads
    root_layer = Sdf.Layer.FindOrOpen(str(asset))
    assert root_layer.GetPrimAtPath("/head").variantSets["look"]
    fitted = _bound(stage)
    assert str(fitted.GetPath()) == "/head/Materials/fitted"
    preview = fitted.ComputeSurfaceSource()[0]
    openpbr = fitted.ComputeSurfaceSource("mtlx")[0]
    assert preview.GetIdAttr().Get() == "UsdPreviewSurface"
    assert openpbr.GetIdAttr().Get() == "ND_open_pbr_surface_surfaceshader"
    assert openpbr.GetInput("specular_ior").Get() == pytest.approx(1.4)
    field = {a.GetName(): a.Get() for a in stage.GetPrimAtPath("/head/field").GetAttributes()}
    for relit in RELIT:
        stage = _stage(asset, relit)
        material = _bound(stage)
        assert str(material.GetPath()) == f"/head/Materials/{relit}"
        surface = material.ComputeSurfaceSource()[0]
        emission = surface.GetInput("emissiveColor").GetConnectedSource()[0]
        assert UsdShade.Shader(emission.GetPrim()).GetInput("file").Get().path == \
            f"./look/{relit}.exr"
        assert tuple(surface.GetInput("diffuseColor").Get()) == (0, 0, 0)
        unlit = material.ComputeSurfaceSource("mtlx")[0]
        assert unlit.GetIdAttr().Get() == "ND_surface_unlit"
        image = unlit.GetInput("emission_color").GetConnectedSource()[0].GetPrim()
        assert UsdShade.Shader(image).GetInput("file").Get().path == f"./look/{relit}.exr"
        # the reflectance field does not change with the variant
        assert {a.GetName(): a.Get()
                for a in stage.GetPrimAtPath("/head/field").GetAttributes()} == field


@pytest.mark.slow
def test_each_relit_variant_is_what_lightstage_relight_writes(published, tmp_path, capfd):
    _, asset = published
    folder = _version(asset)
    for env, relit in zip(ENVMAPS, RELIT):
        out = tmp_path / f"{relit}.exr"
        code, text = run_cli(["relight", asset, "--env", env, "--out", out], capfd)
        assert code == 0, text
        expected = imageio.read_image(out)[0]
        baked, info = imageio.read_image(folder / "look" / f"{relit}.exr")
        assert info.format == "half"
        assert baked.shape == expected.shape and expected.max() > 0
        # half floats: 11 significant bits; within one unit in the last place of a half
        assert np.allclose(baked, expected, rtol=2.0 ** -10, atol=6e-8)


def test_every_variant_passes_usds_validators_with_only_the_mtlx_exemption(published):
    from pxr import UsdShade, UsdValidation
    _, asset = published
    for variant in ["fitted", *RELIT]:
        stage = _stage(asset, variant)
        assert validate.usd_findings(stage) == [] and validate.mtlx_findings(stage) == []
        # what the raw validators say: the exempted finding only, on MaterialX ids only
        ctx = UsdValidation.ValidationContext(validate.usd_validators())
        for e in ctx.Validate(stage):
            if e.GetType() not in (UsdValidation.ValidationErrorType.Error,
                                   UsdValidation.ValidationErrorType.Warn):
                continue
            assert e.GetIdentifier() == ("usdShadeValidators:ShaderSdrCompliance."
                                         "MissingShaderIdInRegistry"), e.GetErrorAsString()
            (site,) = e.GetSites()
            assert UsdShade.Shader(site.GetProperty().GetPrim()).GetIdAttr().Get().startswith(
                "ND_")
    assert not validate.errors_of(validate.validate(asset))


def test_the_component_structure(published):
    from pxr import Kind, Sdf, Usd, UsdGeom, UsdShade
    _, asset = published
    stage = _stage(asset)
    root = stage.GetDefaultPrim()
    assert Usd.ModelAPI(root).GetKind() == Kind.Tokens.component
    children = {c.GetName(): c for c in root.GetChildren()}
    assert set(children) == {"Geometry", "Materials", "field"}
    assert children["Geometry"].IsA(UsdGeom.Scope) and children["Materials"].IsA(UsdGeom.Scope)
    assert [c.GetName() for c in children["Geometry"].GetChildren()] == ["face"]
    assert all(UsdShade.Material(m) for m in children["Materials"].GetChildren())
    assert {m.GetName() for m in children["Materials"].GetChildren()} == {
        "fitted", "fitted_standard_surface", *RELIT}
    # heavy data behind the payload: the root layer holds no mesh, field or material
    layer = Sdf.Layer.FindOrOpen(str(asset))
    specs = []
    layer.Traverse("/", lambda p: specs.append(p))
    typed = [p for p in specs if p.IsPrimPath() and layer.GetPrimAtPath(p).typeName]
    assert [str(p) for p in typed] == ["/head"]
    assert len(root.GetPayloads().GetPrim().GetPrimStack()) >= 2
    unloaded = Usd.Stage.Open(str(asset), Usd.Stage.LoadNone)
    assert not unloaded.GetPrimAtPath("/head/field")
    assert unloaded.GetDefaultPrim().GetVariantSets().HasVariantSet("look")


def test_the_specular_mapping_against_a_grid_integral():
    """E_1 against a (theta, phi) grid integral of the lobe over the hemisphere; the Fresnel
    limit at small m; the weight inverting E = w E_1."""
    eta = 1.4
    for m in (0.05, 0.2, 0.5):
        t = (np.arange(600) + 0.5) * (np.pi / 2 / 600)
        p = (np.arange(64) + 0.5) * (2 * np.pi / 64)
        tt, pp = np.meshgrid(t, p, indexing="ij")
        l = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1)
        z = np.array([0.0, 0.0, 1.0])
        f = brdf.specular_radiance(z, z, l, m, 1.0, eta)
        grid = float(np.sum(f * np.sin(tt)) * (np.pi / 2 / 600) * (2 * np.pi / 64))
        assert look.lobe_energy(m, eta)[0] == pytest.approx(grid, rel=2e-3), m
    f0 = ((eta - 1) / (eta + 1)) ** 2
    assert look.lobe_energy(0.02, eta)[0] == pytest.approx(f0, rel=0.03)
    m = np.array([0.1, 0.3, 0.6])
    e1 = look.lobe_energy(m, eta)
    assert look.specular_weight(eta, m, energy=0.7 * e1) == pytest.approx(0.7, rel=2e-3)
    assert look.specular_weight(eta, m, rho_s=np.array([0.2, 0.5, 0.9])) == \
        pytest.approx([0.2, 0.5, 0.9])
    assert look.openpbr_roughness([0.04, 0.25]) == pytest.approx([0.2, 0.5])


def test_the_published_weight_and_roughness_follow_the_maps(published):
    _, asset = published
    folder = _version(asset)
    read = lambda rel: imageio.read_image(folder / rel)[0][..., 0]  # noqa: E731
    m, energy = read("maps/roughness.exr"), read("maps/specular_energy.exr")
    weight, rough = read("look/specular_weight.exr"), read("preview/roughness.exr")
    covered = read("maps/coverage.exr") > 0.5
    e1 = look.lobe_energy(np.clip(m[covered], 0.01, 1.0), 1.4)
    expected = np.clip(energy[covered] / e1, 0.0, 1.0 / e1)
    assert np.allclose(weight[covered], expected, rtol=2e-3, atol=1e-3)
    assert np.allclose(rough[covered], np.sqrt(np.clip(m[covered], 0, 1)), rtol=2e-3)


def test_no_previews_and_a_bad_preview_env(tmp_path, capfd, published):
    import sys
    sys.path.insert(0, str(Path(__file__).parent))
    from test_asset_files import make_asset_data
    (tmp_path / "plain").mkdir()
    root = write.write_asset(tmp_path / "plain" / "head.usd", make_asset_data())
    stage = _stage(root)
    vset = stage.GetDefaultPrim().GetVariantSets().GetVariantSet("look")
    assert vset.GetVariantNames() == ["fitted"]
    assert not validate.errors_of(validate.validate(root))
    field, _ = published
    bad = tmp_path / "missing.hdr"
    code, text = run_cli(["publish", field, "--out", tmp_path / "x.usd", "--preview-env", bad],
                         capfd)
    assert code == 2 and str(bad) in text and "not found" in text
    garbage = tmp_path / "garbage.hdr"
    garbage.write_text("not an image")
    code, text = run_cli(["pipeline", field, "--out", tmp_path / "x.usd", "--preview-env",
                          garbage], capfd)
    assert code == 2 and str(garbage) in text, text
    assert not (tmp_path / "x.usd").exists()


def test_validate_checks_every_variant_and_exempts_only_materialx_ids(tmp_path):
    """A problem in one variant alone is an error naming the variant; an ND_ id that is not a
    MaterialX node definition is not exempted."""
    import sys
    from pxr import Sdf, Usd, UsdShade
    sys.path.insert(0, str(Path(__file__).parent))
    from test_asset_files import make_asset_data
    data = make_asset_data()
    data.previews = [ENVMAPS[0]]
    (tmp_path / "a").mkdir()
    root = write.write_asset(tmp_path / "a" / "head.usd", data)
    assert not validate.errors_of(validate.validate(root))
    layer = Sdf.Layer.FindOrOpen(str(root))
    stage = Usd.Stage.Open(layer, Usd.Stage.LoadNone)
    vset = stage.GetDefaultPrim().GetVariantSets().GetVariantSet("look")
    vset.SetVariantSelection(RELIT[0])
    with vset.GetVariantEditContext():
        bad = UsdShade.Shader.Define(stage, f"/head/Materials/{RELIT[0]}/bogus")
        bad.CreateIdAttr("ND_not_a_node_definition")
    vset.SetVariantSelection("fitted")
    layer.Save()
    problems = [f.problem for f in validate.errors_of(validate.validate(root))]
    assert any("ND_not_a_node_definition" in p and f"look = {RELIT[0]}" in p
               and "MissingShaderIdInRegistry" in p for p in problems), problems
    assert any("is not a node definition of MaterialX" in p for p in problems), problems
