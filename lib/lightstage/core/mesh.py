"""Triangle meshes: loading OBJ, PLY, glTF/GLB (trimesh) and USD (pxr), and writing OBJ.

A :class:`Mesh` holds per-vertex positions, UVs and normals of a triangle mesh in the stage
frame (metres, +Y up). Files with per-corner UVs are split into vertices so that every vertex
has one UV, as texture baking needs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightstage.core import writer
from lightstage.core.errors import LightstageError, tf_message
from lightstage.core.log import get_logger, native_messages
from lightstage.core.sphere import normalize

log = get_logger(__name__)


@dataclass
class Mesh:
    """A triangle mesh: ``vertices (V, 3)``, ``faces (F, 3)``, optional ``uvs (V, 2)``, and
    ``normals (V, 3)`` (computed, area-weighted, when the file has none)."""

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    normals: np.ndarray | None = None
    name: str = "mesh"

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.uvs is not None:
            self.uvs = np.asarray(self.uvs, dtype=np.float64).reshape(-1, 2)
        if self.normals is None or len(self.normals) != len(self.vertices):
            self.normals = vertex_normals(self.vertices, self.faces)
        else:
            self.normals = normalize(np.asarray(self.normals, dtype=np.float64).reshape(-1, 3))

    @property
    def triangles(self) -> np.ndarray:
        """Corner positions ``(F, 3, 3)``."""
        return self.vertices[self.faces]

    @property
    def bounds(self) -> np.ndarray:
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def face_normals(self) -> np.ndarray:
        t = self.triangles
        return normalize(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))

    def transformed(self, world_from_mesh: np.ndarray) -> "Mesh":
        """The mesh moved by a 4x4 similarity transform (normals rotated, renormalised)."""
        M = np.asarray(world_from_mesh, dtype=np.float64)
        v = self.vertices @ M[:3, :3].T + M[:3, 3]
        normal_matrix = np.linalg.inv(M[:3, :3]).T
        n = normalize(self.normals @ normal_matrix.T)
        return Mesh(v, self.faces.copy(), None if self.uvs is None else self.uvs.copy(), n,
                    self.name)

    def interpolate(self, values: np.ndarray, prim: np.ndarray, bary_u: np.ndarray,
                    bary_v: np.ndarray) -> np.ndarray:
        """Per-vertex ``values (V, ...)`` at hit points given by triangle ``prim`` and Embree's
        barycentric ``(u, v)`` (weights ``1 - u - v, u, v`` on the triangle's corners)."""
        f = self.faces[prim]
        w0 = (1.0 - bary_u - bary_v)[..., None]
        return (w0 * values[f[..., 0]] + bary_u[..., None] * values[f[..., 1]]
                + bary_v[..., None] * values[f[..., 2]])

    def write_obj(self, path) -> None:
        """Write the mesh as Wavefront OBJ (positions, UVs, normals) atomically, as a piece of
        an output the caller owns (:func:`lightstage.core.writer.replace_piece`)."""
        import trimesh  # here, not at the top: 0.7 s to import, only mesh files need it
        visual = None
        if self.uvs is not None:
            visual = trimesh.visual.TextureVisuals(uv=self.uvs)
        tm = trimesh.Trimesh(self.vertices, self.faces, vertex_normals=self.normals,
                             visual=visual, process=False)
        text = trimesh.exchange.obj.export_obj(tm, include_normals=True,
                                               include_texture=self.uvs is not None,
                                               write_texture=False, mtl_name=None, digits=12)
        with writer.replace_piece(path) as tmp:
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(text)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals."""
    t = vertices[faces]
    fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return normalize(n)


def load(path, error=LightstageError) -> Mesh:
    """Read a mesh from OBJ, PLY, glTF/GLB (all nodes flattened) or USD (every UsdGeomMesh,
    in stage metres with +Y up)."""
    path = Path(path)
    if not path.is_file():
        raise error(path, "mesh file not found")
    ext = path.suffix.lower()
    if ext in (".usd", ".usda", ".usdc", ".usdz"):
        return _load_usd(path, error)
    if ext not in (".obj", ".ply", ".glb", ".gltf", ".stl", ".off"):
        raise error(path, f"unsupported mesh format {ext!r} (OBJ, PLY, glTF/GLB or USD)")
    import trimesh  # here, not at the top: 0.7 s to import, only mesh files need it
    try:
        loaded = trimesh.load(os.fspath(path), process=False, maintain_order=True)
    except Exception as e:  # trimesh raises many types for malformed files
        raise error(path, f"cannot read mesh: {e}") from None
    if isinstance(loaded, trimesh.Scene):
        parts = loaded.dump() if hasattr(loaded, "dump") else list(loaded.geometry.values())
        parts = [p for p in parts if isinstance(p, trimesh.Trimesh)]
        if not parts:
            raise error(path, "no triangle mesh in the file")
        meshes = [_from_trimesh(p) for p in parts]
        return _concatenate(meshes, path.stem)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise error(path, "no triangle mesh in the file")
    mesh = _from_trimesh(loaded)
    mesh.name = path.stem
    return mesh


def _from_trimesh(tm) -> Mesh:
    uv = getattr(tm.visual, "uv", None)
    if uv is not None and len(uv) != len(tm.vertices):
        uv = None
    # trimesh returns the file's normals when it has them, else computes them
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces), uv, np.asarray(tm.vertex_normals))


def _concatenate(meshes: list[Mesh], name: str) -> Mesh:
    offset = 0
    faces, verts, uvs, normals = [], [], [], []
    has_uv = all(m.uvs is not None for m in meshes)
    for m in meshes:
        faces.append(m.faces + offset)
        verts.append(m.vertices)
        normals.append(m.normals)
        if has_uv:
            uvs.append(m.uvs)
        offset += len(m.vertices)
    return Mesh(np.concatenate(verts), np.concatenate(faces),
                np.concatenate(uvs) if has_uv else None, np.concatenate(normals), name)


def _load_usd(path: Path, error) -> Mesh:
    from pxr import Usd, UsdGeom  # here: USD takes 0.2 s to load, only USD meshes need it
    with native_messages(log, os.fspath(path)):
        try:
            stage = Usd.Stage.Open(os.fspath(path))
        except Exception as e:          # a layer USD cannot parse (Tf.ErrorException)
            raise error(path, f"cannot open USD stage: {tf_message(e)}") from None
    if stage is None:
        raise error(path, "cannot open USD stage")
    meters = UsdGeom.GetStageMetersPerUnit(stage)
    z_up = UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    y_from_z = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float64)
    cache = UsdGeom.XformCache()
    meshes = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        m = UsdGeom.Mesh(prim)
        points = np.asarray(m.GetPointsAttr().Get(), dtype=np.float64)
        counts = np.asarray(m.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
        indices = np.asarray(m.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
        if len(points) == 0 or len(counts) == 0:
            continue
        world = np.asarray(cache.GetLocalToWorldTransform(prim), dtype=np.float64).T
        points = points @ world[:3, :3].T + world[:3, 3]
        # triangulate polygons as fans, keeping corner indices into faceVertexIndices
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        corners = [np.stack([s + np.zeros(c - 2, np.int64), s + np.arange(1, c - 1),
                             s + np.arange(2, c)], axis=1) for s, c in zip(starts, counts) if c >= 3]
        corners = np.concatenate(corners)
        uv = None
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
        if pv and pv.HasValue():
            values = np.asarray(pv.ComputeFlattened(), dtype=np.float64)
            interp = pv.GetInterpolation()
            if interp == UsdGeom.Tokens.faceVarying and len(values) == len(indices):
                # split vertices on distinct (point, uv) pairs
                key = np.concatenate([indices[:, None].astype(np.float64), values], axis=1)
                uniq, inverse = np.unique(key, axis=0, return_inverse=True)
                points = points[uniq[:, 0].astype(np.int64)]
                uv = uniq[:, 1:3]
                faces = inverse.reshape(-1)[corners]
                meshes.append(Mesh(points, faces, uv, None, prim.GetName()))
                continue
            if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == len(points):
                uv = values
        meshes.append(Mesh(points, indices[corners], uv, None, prim.GetName()))
    if not meshes:
        raise error(path, "no UsdGeomMesh with points and faces in the stage")
    mesh = _concatenate(meshes, path.stem)
    if z_up:
        mesh.vertices = mesh.vertices @ y_from_z.T
        mesh.normals = mesh.normals @ y_from_z.T
    mesh.vertices *= meters
    return mesh
