"""The asset's looks, as studios consume it: the fitted material (UsdPreviewSurface, and OpenPBR
and standard_surface MaterialX networks), relit previews, and the ``look`` variant set.

The prims (the payload; the variant set is in the root layer)::

    /NAME                              Xform, kind component; variantSet "look" = fitted |
                                       relit_<env>... (each variant binds face's material)
      Geometry/face                    Mesh, LightStageFieldBindingAPI, material:binding
      field                            LightStageReflectanceField (the same in every variant)
      Materials/fitted                 outputs:surface      UsdPreviewSurface (every viewer)
                                       outputs:mtlx:surface ND_open_pbr_surface_surfaceshader
      Materials/fitted_standard_surface outputs:mtlx:surface ND_standard_surface_surfaceshader
      Materials/relit_<env>            UsdPreviewSurface with the relit texture as emission
                                       (black diffuse and specular) and ND_surface_unlit

and the files (the version folder, beside ``maps/`` and ``preview/``)::

    NAME_look.mtlx                     the MaterialX document: materials fitted,
                                       fitted_standard_surface, relit_<env>
    look/specular_weight.exr           OpenPBR specular_weight (raw)
    look/relit_<env>.exr               what ``lightstage relight ASSET.usd --env ENV`` writes
                                       (half float, the asset's colour space)

**From the fitted Torrance-Sparrow lobe to OpenPBR** (:func:`openpbr_roughness`,
:func:`specular_weight`). The analysis fits ``rho_s D_m G F_eta / (4 n.v)`` (eq. 8, Beckmann
``D`` of slope ``m``) and measures the specular energy ``E``: the specular radiance under a
uniform environment of radiance 1. OpenPBR's dielectric specular is a microfacet lobe
``D_alpha G F_eta / (4 n.v n.l)`` of GGX ``alpha = r^2`` (``r``: specular_roughness, IOR
``eta``: specular_ior) with its Fresnel scaled by ``w`` (specular_weight). *Roughness*: both
distributions are normalised (``int D n.h dw = 1``); equal peak height ``D(theta_h = 0) =
1 / (pi m^2) = 1 / (pi alpha^2)`` gives ``alpha = m``, so ``r = sqrt(m)`` (GGX has longer
tails; the preview's UsdPreviewSurface roughness is the same ``sqrt(m)``). *Weight*: with the
distributions matched, both lobes reflect ``w E_1(m, eta)`` under that uniform environment,
``E_1`` the energy of the unit lobe (``rho_s = 1``), so ``w = E / E_1(m, eta)`` (``E_1``
integrated numerically at normal view, :func:`lobe_energy`; about ``F_eta(0) = 0.028`` for
skin's 1.4 at small ``m``); without an energy map ``w = rho_s`` (the same identity); neither: 1.
The weight is kept in ``[0, 1 / E_1]`` (reflectance <= 1).
"""

from __future__ import annotations

import re
import time
from importlib import resources
from pathlib import Path

import numpy as np

from lightstage.analysis.specular import DEFAULT_ROUGHNESS as _DEFAULT_M
from lightstage.asset import layout, mtlx
from lightstage.asset.mtlx import Connect, File, Network, Node
from lightstage.core import brdf, colour, imageio
from lightstage.core.errors import AssetError
from lightstage.core.log import get_logger

log = get_logger(__name__)

VARIANT_SET = "look"
FITTED = "fitted"
STANDARD_SURFACE = "fitted_standard_surface"
RELIT_PREFIX = "relit_"
GEOMETRY = "Geometry"
MATERIALS = "Materials"
MESH = "face"
SPECULAR_WEIGHT_FILE = "look/specular_weight.exr"
#: the asset's texture colour spaces: OCIO name -> (MaterialX name, USD colorSpace name); a
#: space MaterialX does not name keeps its OCIO name in the document (resolved through OCIO)
COLOR_SPACES = {
    colour.LINEAR_REC709: ("lin_rec709", "lin_rec709_scene"),
    "ACEScg": ("acescg", "lin_ap1_scene"),
    "Linear P3-D65": ("lin_displayp3", "lin_p3d65_scene"),
    "Linear AdobeRGB": ("lin_adobergb", "lin_adobergb_scene"),
    "ACES2065-1": ("ACES2065-1", "lin_ap0_scene"),
    "Linear Rec.2020": ("Linear Rec.2020", "lin_rec2020_scene"),
}
#: USD's colorSpace of data textures (normals, roughness, weights, masks)
RAW = "raw"


def mesh_path(root_path):
    return root_path.AppendPath(f"{GEOMETRY}/{MESH}")


def material_path(root_path, look: str):
    return root_path.AppendPath(f"{MATERIALS}/{look}")


def mtlx_file(name: str) -> str:
    """The MaterialX document's path in the version folder."""
    return f"{name}_look.mtlx"


def relit_file(variant: str) -> str:
    return f"look/{variant}.exr"


def texture_colorspaces(color_space: str) -> tuple[str, str]:
    """(MaterialX, USD) names of the asset's scene-linear colour space for colour textures."""
    return COLOR_SPACES.get(color_space, (color_space, color_space))


def default_preview_envs() -> list[Path]:
    """The environments previews are baked under by default: the shipped maps."""
    folder = Path(str(resources.files("lightstage") / "data" / "envmaps"))
    return sorted(folder.glob("*.hdr"))


def preview_variants(envs) -> dict[str, Path]:
    """``relit_<stem>`` -> environment file, for the environments ``envs``; a missing file or
    two environments of one name are an AssetError naming the file."""
    out = {}
    for env in envs or ():
        path = Path(env)
        if not path.is_file():
            raise AssetError(path, "preview environment not found" if not path.exists()
                             else "preview environment is not a file")
        variant = RELIT_PREFIX + (re.sub(r"\W", "_", path.stem, flags=re.ASCII) or "env")
        if variant in out:
            raise AssetError(path, f"a second preview environment named {variant!r} (the first: "
                                   f"{out[variant]}); rename one")
        out[variant] = path
    return out


def variants(asset) -> list[str]:
    """The ``look`` variants of an :class:`~lightstage.asset.write.AssetData`."""
    return [FITTED, *preview_variants(asset.previews)]


# --- the fitted lobe as OpenPBR parameters ---------------------------------------------------

def openpbr_roughness(m) -> np.ndarray:
    """OpenPBR (and standard_surface) specular_roughness of Beckmann slope ``m``: ``sqrt(m)``
    (GGX ``alpha = r^2 = m``, module doc)."""
    return np.sqrt(np.clip(np.nan_to_num(np.asarray(m, dtype=np.float64)), 0.0, 1.0))


def lobe_energy(m, eta: float, samples: int = 4096) -> np.ndarray:
    """``E_1(m, eta)``: radiance the unit Torrance-Sparrow lobe (:func:`brdf.specular_radiance`
    with ``rho_s = 1``) reflects toward the normal under a uniform environment of radiance 1,
    ``2 pi int f(theta) sin theta d theta`` by the midpoint rule (the lobe is symmetric about
    the normal at normal view)."""
    m = np.atleast_1d(np.asarray(m, dtype=np.float64))
    theta = (np.arange(samples) + 0.5) * (0.5 * np.pi / samples)
    l = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], -1)
    z = np.array([0.0, 0.0, 1.0])
    f = brdf.specular_radiance(z, z, l[None], m[:, None], 1.0, eta)      # (M, samples)
    return 2.0 * np.pi * np.sum(f * np.sin(theta), axis=-1) * (0.5 * np.pi / samples)


def specular_weight(eta: float, m, energy=None, rho_s=None) -> np.ndarray:
    """OpenPBR specular_weight per texel from the fitted maps (module doc): ``E / E_1(m, eta)``
    from the energy, else ``rho_s``; within ``[0, 1 / E_1]``."""
    m = np.clip(np.nan_to_num(np.asarray(m, dtype=np.float64)), 0.01, 1.0)
    table_m = np.geomspace(0.01, 1.0, 128)
    e1 = np.interp(np.log(m), np.log(table_m), lobe_energy(table_m, eta))
    if energy is not None:
        w = np.nan_to_num(np.asarray(energy, dtype=np.float64)) / e1
    elif rho_s is not None:
        w = np.nan_to_num(np.asarray(rho_s, dtype=np.float64)) * np.ones_like(m)
    else:
        w = np.ones_like(m)
    return np.clip(w, 0.0, 1.0 / e1)


# --- the networks ----------------------------------------------------------------------------

def _st(uv_primvar: str) -> Node:
    return Node("st", "ND_geompropvalue_vector2", {"geomprop": uv_primvar})


def _image(name: str, nodedef: str, file: File) -> Node:
    return Node(name, nodedef, {"file": file, "texcoord": Connect("st")})


def fitted_networks(asset, written: dict[str, str]) -> list[Network]:
    """The fitted look as OpenPBR and as standard_surface (``written``: key -> file)."""
    cs, usd_cs = texture_colorspaces(asset.color_space)
    textures = [_st(asset.uv_primvar),
                _image("albedo", "ND_image_color3", File(written["albedo"], cs, usd_cs)),
                _image("normal_texture", "ND_image_vector3",
                       File(written["preview_normal"], "", RAW)),
                Node("normal", "ND_normalmap_float", {"in": Connect("normal_texture")})]
    if "preview_roughness" in written:
        textures.append(_image("roughness", "ND_image_float",
                               File(written["preview_roughness"], "", RAW)))
    if "specular_weight" in written:
        textures.append(_image("specular_weight", "ND_image_float",
                               File(written["specular_weight"], "", RAW)))
    have = {n.name for n in textures}

    def maybe(name, value):
        return Connect(name) if name in have else value

    eta = float(asset.eta)
    openpbr = Node("open_pbr_surface", "ND_open_pbr_surface_surfaceshader", {
        "base_weight": 1.0, "base_color": Connect("albedo"), "base_metalness": 0.0,
        "specular_weight": maybe("specular_weight", 1.0), "specular_color": (1.0, 1.0, 1.0),
        "specular_roughness": maybe("roughness", float(openpbr_roughness(_DEFAULT_M))),
        "specular_ior": eta, "geometry_normal": Connect("normal")})
    standard = Node("standard_surface", "ND_standard_surface_surfaceshader", {
        "base": 1.0, "base_color": Connect("albedo"), "metalness": 0.0,
        "specular": maybe("specular_weight", 1.0), "specular_color": (1.0, 1.0, 1.0),
        "specular_roughness": maybe("roughness", float(openpbr_roughness(_DEFAULT_M))),
        "specular_IOR": eta, "normal": Connect("normal")})
    copy = lambda: [Node(n.name, n.nodedef, dict(n.inputs)) for n in textures]  # noqa: E731
    return [Network(FITTED, copy() + [openpbr], "open_pbr_surface",
                    "the fitted maps as OpenPBR Surface (lightstage.asset.look)"),
            Network(STANDARD_SURFACE, copy() + [standard], "standard_surface",
                    "the fitted maps as Autodesk Standard Surface, for renderers without "
                    "OpenPBR")]


def relit_network(variant: str, asset) -> Network:
    """A relit preview: its texture as the emission of an unlit surface."""
    cs, usd_cs = texture_colorspaces(asset.color_space)
    return Network(variant, [
        _st(asset.uv_primvar),
        _image("relit", "ND_image_color3", File(relit_file(variant), cs, usd_cs)),
        Node("unlit_surface", "ND_surface_unlit",
             {"emission": 1.0, "emission_color": Connect("relit")}),
    ], "unlit_surface", f"the face relit by {variant[len(RELIT_PREFIX):]} (lightstage relight), "
                  "unlit")




# --- writing: called by lightstage.asset.write -----------------------------------------------

def write_looks(stage, folder: Path, root_path, fitted, asset, written: dict[str, str]) -> None:
    """In the payload being written (``stage``, version folder ``folder``): the specular weight
    texture, the MaterialX networks of the fitted material ``fitted`` (which already holds the
    UsdPreviewSurface), the standard_surface material, one relit material per preview
    environment, and the MaterialX document of them all."""
    from pxr import UsdShade
    written["specular_weight"] = _write_specular_weight(folder, asset, written)
    fitted_net, standard_net = fitted_networks(asset, written)
    mtlx.author_network(stage, fitted, fitted_net)
    standard = UsdShade.Material.Define(stage, material_path(root_path, STANDARD_SURFACE))
    mtlx.author_network(stage, standard, standard_net)
    networks = [fitted_net, standard_net]
    for variant in preview_variants(asset.previews):
        net = relit_network(variant, asset)
        material = _relit_preview_material(stage, material_path(root_path, variant), asset,
                                           relit_file(variant))
        mtlx.author_network(stage, material, net)
        networks.append(net)
    mtlx.write_document(folder / mtlx_file(root_path.name), networks,
                        comment=f"lightstage asset {root_path.name}: its looks "
                                "(lightstage.asset.look)",
                        colorspace=texture_colorspaces(asset.color_space)[0])
    written["mtlx"] = mtlx_file(root_path.name)


def _write_specular_weight(folder: Path, asset, written: dict[str, str]) -> str:
    def read(key):
        if key not in written:
            return None
        return imageio.read_image(folder / written[key], AssetError, channels=1)[0][..., 0]

    m = read("roughness")
    energy, rho_s = read("specular_energy"), read("specular_intensity")
    width, height = (int(x) for x in asset.texel_resolution)
    if m is None:
        m = np.full((height, width), _DEFAULT_M)
    w = specular_weight(float(asset.eta), m, energy, None if energy is not None else rho_s)
    imageio.write_image(folder / SPECULAR_WEIGHT_FILE, w.astype(np.float32), dtype="half",
                        channel_names=["Y"])
    return SPECULAR_WEIGHT_FILE


def _relit_preview_material(stage, path, asset, file: str):
    """UsdPreviewSurface showing ``file`` as emission only (black diffuse and specular)."""
    material, surface, reader = preview_material(stage, path, asset.uv_primvar, "preview_")
    tex = usd_shader(stage, path.AppendChild("preview_relitTexture"), "UsdUVTexture")
    tag_texture(usd_input(tex, "file"), file, asset.color_space, colour=True)
    usd_input(tex, "sourceColorSpace").Set("auto")
    usd_input(tex, "st").ConnectToSource(reader.ConnectableAPI(), "result")
    out = tex.CreateOutput("rgb", sdr_type("UsdUVTexture", "rgb", output=True))
    usd_input(surface, "emissiveColor").ConnectToSource(out)
    usd_input(surface, "diffuseColor").Set((0.0, 0.0, 0.0))
    usd_input(surface, "useSpecularWorkflow").Set(1)
    usd_input(surface, "specularColor").Set((0.0, 0.0, 0.0))
    return material


def preview_material(stage, path, uv_primvar: str, prefix: str = ""):
    """``(material, surface, uv_reader)``: a Material at ``path`` with a UsdPreviewSurface
    (``<prefix>surface``) as its surface and a reader of the UV primvar (``<prefix>uvReader``)
    for its textures."""
    from pxr import Sdf, UsdShade
    material = UsdShade.Material.Define(stage, path)
    st_name = material.CreateInput("frame:stPrimvarName", Sdf.ValueTypeNames.String)
    st_name.Set(uv_primvar)
    surface = usd_shader(stage, path.AppendChild(prefix + "surface"), "UsdPreviewSurface")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    reader = usd_shader(stage, path.AppendChild(prefix + "uvReader"), "UsdPrimvarReader_float2")
    usd_input(reader, "varname").ConnectToSource(st_name)
    return material, surface, reader


def usd_shader(stage, path, shader_id: str):
    """A Shader prim of id ``shader_id`` (one Sdr knows: UsdPreviewSurface and its nodes)."""
    from pxr import UsdShade
    shader = UsdShade.Shader.Define(stage, path)
    shader.CreateIdAttr(shader_id)
    return shader


def sdr_type(shader_id: str, name: str, output: bool = False):
    """The Sdf value type Sdr declares for a shader's input or output."""
    from pxr import Sdf, Sdr
    node = Sdr.Registry().GetShaderNodeByIdentifier(shader_id)
    prop = node.GetShaderOutput(name) if output else node.GetShaderInput(name)
    return Sdf.ValueTypeNames.Find(str(prop.GetTypeAsSdfType().GetSdfType()))


def usd_input(shader, name: str):
    """The shader's input ``name``, created with the type its Sdr definition declares."""
    shader_id = shader.GetIdAttr().Get()
    return shader.CreateInput(name, sdr_type(shader_id, name))


def tag_texture(file_input, file: str, color_space: str, colour: bool) -> None:
    """A texture's ``inputs:file``: the asset path and its ``colorSpace`` (the asset's colour
    space for colour textures, ``raw`` for data)."""
    from pxr import Sdf
    file_input.Set(Sdf.AssetPath(f"./{file}"))
    file_input.GetAttr().SetColorSpace(texture_colorspaces(color_space)[1] if colour else RAW)


def bake_previews(folder: Path, name: str, asset) -> dict[str, str]:
    """The relit textures of the preview environments, computed as ``lightstage relight
    ASSET.usd`` computes them (:meth:`TexelAsset.relight` of the compressed data, under the
    environment's eq. 4 weights), from the version folder being written (its payload is
    complete); returns variant -> file."""
    envs = preview_variants(asset.previews)
    if not envs:
        return {}
    from lightstage.asset.texel_field import open_texel_asset
    from lightstage.relight.lighting import Lighting, exr_attributes
    from lightstage.relight.weighted_sum import eq4_weights
    t0 = time.perf_counter()
    texel = open_texel_asset(folder / layout.payload_name(name))
    lightings = [Lighting.load(p, texel.color_space) for p in envs.values()]
    maps = np.stack([l.light_map(texel.basis) for l in lightings])
    images = texel.relight(eq4_weights(texel.basis, maps), keep=False)   # a layer at a time
    out = {}
    for (variant, env), image in zip(envs.items(), images):
        rel = relit_file(variant)
        imageio.write_image(folder / rel, image, dtype="half",
                            attributes=exr_attributes(texel.color_space))
        out[variant] = rel
    log.info("baked %d preview look(s) (%s) in %.1f s", len(out), ", ".join(out),
             time.perf_counter() - t0)
    return out


def author_variants(stage, root_path, asset) -> None:
    """The root layer's ``look`` variant set on the asset's root prim: each variant binds its
    material to the face (``fitted`` selected)."""
    from pxr import UsdShade
    root = stage.GetPrimAtPath(root_path)
    vset = root.GetVariantSets().AddVariantSet(VARIANT_SET)
    for variant in variants(asset):
        vset.AddVariant(variant)
        vset.SetVariantSelection(variant)
        with vset.GetVariantEditContext():
            face = stage.OverridePrim(mesh_path(root_path))
            UsdShade.MaterialBindingAPI.Apply(face)
            face.CreateRelationship(UsdShade.Tokens.materialBinding, custom=False).SetTargets(
                [material_path(root_path, variant)])
    vset.SetVariantSelection(FITTED)
