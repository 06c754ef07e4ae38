"""MaterialX networks of the asset's looks, written twice from one description: as a MaterialX
document (``NAME_look.mtlx`` in the version folder) and as UsdShade prims in the ``mtlx`` render
context of the asset's materials (:mod:`lightstage.asset.look`).

A :class:`Network` is a material: its nodes (:class:`Node`, each a node definition of MaterialX's
standard libraries, ``ND_*``), the surface node, and its inputs (values, connections to another
node's ``out``, or texture files with their colour space). :func:`node_definition` looks each
``ND_*`` id up in the standard libraries the ``materialx`` package ships (usd-core ships none:
USD's Sdr registry cannot resolve these ids, see :data:`EXEMPT_VALIDATOR`).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

from lightstage.core.errors import AssetError

#: the UsdShade render context of the MaterialX networks (``outputs:mtlx:surface``)
RENDER_CONTEXT = "mtlx"
#: USD's validator that cannot resolve ``ND_*`` shader ids (no MaterialX node definitions in
#: usd-core's Sdr registry); its findings on those ids alone are exempted (README)
EXEMPT_VALIDATOR = "usdShadeValidators:ShaderSdrCompliance"

#: MaterialX type -> Sdf value type name (as UsdMtlx converts them)
_SDF_TYPES = {"float": "Float", "color3": "Color3f", "color4": "Color4f", "vector2": "Float2",
              "vector3": "Float3", "vector4": "Float4", "integer": "Int", "boolean": "Bool",
              "string": "String", "filename": "Asset", "surfaceshader": "Token"}


@dataclass(frozen=True)
class Connect:
    """An input fed by node ``node``'s output ``out``."""

    node: str


@dataclass(frozen=True)
class File:
    """A texture file: ``path`` relative to the version folder, its colour space (a MaterialX
    name, and the USD ``colorSpace`` name of the asset attribute)."""

    path: str
    mtlx_colorspace: str
    usd_colorspace: str


Value = Union[float, int, bool, str, tuple, Connect, File]


@dataclass
class Node:
    name: str
    nodedef: str
    inputs: dict[str, Value] = field(default_factory=dict)


@dataclass
class Network:
    """One material: ``nodes`` in order, ``surface`` the name of its surface-shader node."""

    name: str
    nodes: list[Node]
    surface: str
    doc: str = ""

    def node(self, name: str) -> Node:
        return next(n for n in self.nodes if n.name == name)


@functools.lru_cache(maxsize=1)
def standard_libraries():
    """MaterialX's standard libraries (``stdlib``, ``pbrlib``, ``bxdf``, ...) as one document."""
    import MaterialX as mx
    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def node_definition(nodedef: str):
    """The standard libraries' node definition ``nodedef`` (AssetError if there is none)."""
    nd = standard_libraries().getNodeDef(nodedef)
    if nd is None:
        raise AssetError(None, f"{nodedef} is not a node definition of MaterialX's standard "
                               "libraries")
    return nd


def is_node_definition(nodedef: str) -> bool:
    return standard_libraries().getNodeDef(nodedef) is not None


def input_type(nodedef: str, name: str) -> str:
    """The MaterialX type of input ``name`` of ``nodedef``."""
    port = node_definition(nodedef).getActiveInput(name)
    if port is None:
        raise AssetError(None, f"{nodedef} has no input {name!r}")
    return port.getType()


def output_type(nodedef: str) -> str:
    return node_definition(nodedef).getType()


def sdf_type(mtlx_type: str):
    from pxr import Sdf
    return getattr(Sdf.ValueTypeNames, _SDF_TYPES[mtlx_type])


# --- the MaterialX document ------------------------------------------------------------------

def write_document(path: Path, networks: list[Network], comment: str = "",
                   colorspace: str = "") -> Path:
    """``networks`` as a MaterialX document at ``path`` (file paths relative to its folder), one
    ``surfacematerial`` per network named as the network (its nodes :func:`doc_name`), in the
    working ``colorspace``; checked with MaterialX's own
    validator against the standard libraries before it is written."""
    import MaterialX as mx
    doc = mx.createDocument()
    doc.setFilePrefix("./")
    if colorspace:
        doc.setColorSpace(colorspace)                   # the working space
    if comment:
        doc.addChildOfCategory("comment").setDocString(comment)
    for net in networks:
        for node in net.nodes:
            nd = node_definition(node.nodedef)
            m = doc.addNode(nd.getNodeString(), doc_name(net, node.name), nd.getType())
            m.setNodeDefString(node.nodedef)
            for name, value in node.inputs.items():
                port = m.addInput(name, input_type(node.nodedef, name))
                if isinstance(value, Connect):
                    port.setNodeName(doc_name(net, value.node))
                elif isinstance(value, File):
                    port.setValueString(value.path)
                    if value.mtlx_colorspace:           # colour; data textures stay raw
                        port.setColorSpace(value.mtlx_colorspace)
                else:
                    port.setValueString(_mtlx_value(value))
        material = doc.addMaterialNode(net.name)
        if net.doc:
            material.setDocString(net.doc)
        material.addInput("surfaceshader", "surfaceshader").setNodeName(
            doc_name(net, net.surface))
    problems = validate_document(doc)
    if problems:
        raise AssetError(path, "the MaterialX document does not validate: " + problems)
    path.parent.mkdir(parents=True, exist_ok=True)
    mx.writeToXmlFile(doc, os.fspath(path))
    return path


def doc_name(network: Network, node: str) -> str:
    """A node's name in the document (one namespace for every material): ``<material>_<node>``
    (in USD it is ``<node>`` under the material's prim)."""
    return f"{network.name}_{node}"


def validate_document(doc) -> str:
    """MaterialX's own validator on ``doc`` with the standard libraries imported ('' when it
    passes, else its messages)."""
    import MaterialX as mx
    check = mx.createDocument()
    check.copyContentFrom(doc)
    check.setDataLibrary(standard_libraries())
    ok, message = check.validate()
    return "" if ok else message.strip()


def read_document(path: Path):
    import MaterialX as mx
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, os.fspath(path))
    return doc


def _mtlx_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return ", ".join(_mtlx_value(v) for v in value)
    if isinstance(value, float):
        return repr(float(value))
    return str(value)


# --- the UsdShade prims ----------------------------------------------------------------------

def author_network(stage, material, network: Network) -> None:
    """``network`` as Shader prims under the UsdShade ``material``, its surface connected to
    the material's ``outputs:mtlx:surface``."""
    from pxr import Sdf, UsdShade
    shaders = {}
    for node in network.nodes:
        shader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(node.name))
        shader.CreateIdAttr(node.nodedef)
        shader.CreateOutput("out", sdf_type(output_type(node.nodedef)))
        shaders[node.name] = shader
    for node in network.nodes:
        shader = shaders[node.name]
        for name, value in node.inputs.items():
            port = shader.CreateInput(name, sdf_type(input_type(node.nodedef, name)))
            if isinstance(value, Connect):
                port.ConnectToSource(shaders[value.node].GetOutput("out"))
            elif isinstance(value, File):
                port.Set(Sdf.AssetPath(f"./{value.path}"))
                port.GetAttr().SetColorSpace(value.usd_colorspace)
            else:
                port.Set(value)
    material.CreateSurfaceOutput(RENDER_CONTEXT).ConnectToSource(
        shaders[network.surface].GetOutput("out"))
