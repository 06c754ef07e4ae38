"""The virtual subject: a head mesh with skin, a torso with cloth, and an Embree scene.

Optionally (the paper's section 3.4 and appendix): one bounce of indirect light from the cloth
onto the face (``cloth_bounce``, :mod:`.interreflection`), a backdrop that shows the light
stage's lights where the camera sees no geometry (``backdrop``), and a glass or chrome sphere
(``object``) whose reflections and refractions are traced to the backdrop (:mod:`.optics`).

The head is any mesh in the stage frame (the shipped Lee Perry-Smith scan by default); the
torso and shoulders are an elliptic cylinder with a closed top placed below it, so that low
lights are blocked as in the paper's fig. 4(b). A :class:`SceneDescription` (saved as
``truth/scene.json``) rebuilds the same scene later, e.g. to render ground truth from a camera
that is not in the capture.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from lightstage.core import mesh as meshio
from lightstage.core.log import get_logger
from lightstage.core.mesh import Mesh
from lightstage.core.raytrace import Tracer
from lightstage.simulate.materials import ClothMaterial, SkinMaterial, SurfaceMaterial

log = get_logger(__name__)

HEAD, TORSO, OBJECT = 0, 1, 2

#: Shadow rays start this far (metres) off the surface, along the geometric normal.
SHADOW_EPSILON = 2e-4


def default_mesh_path() -> Path:
    return Path(str(resources.files("lightstage") / "data" / "meshes" / "LeePerrySmith.glb"))


@dataclass
class SceneDescription:
    """Everything needed to rebuild a virtual subject (JSON-serialisable)."""

    mesh: str = "default"                       # path, or "default" for the shipped head
    world_from_mesh: list | None = None         # 4x4; None: the mesh's sidecar or auto-fit
    seed: int = 0
    skin_albedo: tuple = (0.56, 0.37, 0.29)
    cloth_albedo: tuple = (0.35, 0.35, 0.35)
    torso: bool = True
    eta: float = 1.4
    #: constant overrides of skin maps, e.g. {"specular": 0, "alpha1": 0} for a Lambertian
    #: subject; keys: albedo (RGB), alpha0, alpha1, roughness, specular
    skin_overrides: dict = field(default_factory=dict)
    #: one bounce of indirect light from the cloth onto the head: hemisphere directions traced
    #: per head point (0: no interreflection, the default; see .interreflection)
    cloth_bounce: int = 0
    #: pixels that see no subject see the light stage: light i fills its cell (see .optics)
    backdrop: bool = False
    #: a "glass" or "chrome" sphere seen against the backdrop (None: no object)
    object: str | None = None
    object_center: tuple = (0.24, 0.0, 0.12)
    object_radius: float = 0.05
    #: glass: index of refraction and RGB transmittance along one diameter; chrome: reflectance
    object_eta: float = 1.5
    object_tint: tuple = (0.9, 0.96, 0.92)
    #: sub-rays per pixel side for the backdrop and the object (the pixel footprint)
    optics_samples: int = 2

    def to_json(self, path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=1))

    @classmethod
    def from_json(cls, path) -> "SceneDescription":
        d = json.loads(Path(path).read_text())
        for k in ("skin_albedo", "cloth_albedo", "object_center", "object_tint"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


class Scene:
    """The subject as the simulator sees it: meshes, materials and a ray tracer."""

    def __init__(self, desc: SceneDescription, base_dir: Path | None = None):
        self.desc = desc
        path = default_mesh_path() if desc.mesh == "default" else Path(desc.mesh)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        raw = meshio.load(path)
        if desc.world_from_mesh is None:
            desc.world_from_mesh = placement(path, raw).tolist()
        self.head = raw.transformed(np.asarray(desc.world_from_mesh))
        self.head.name = "head"
        self.skin = SkinMaterial(desc.seed, tuple(desc.skin_albedo), desc.eta,
                                 dict(desc.skin_overrides))
        self.cloth = ClothMaterial(tuple(desc.cloth_albedo))
        meshes = [self.head]
        if desc.torso:
            self.torso = torso_mesh(self.head)
            meshes.append(self.torso)
        else:
            self.torso = None
        #: the subject alone (head, torso): what paths from the object can end on
        self.subject_tracer = None
        self.object = None
        if desc.object is not None:
            if desc.object not in ("glass", "chrome"):
                raise ValueError(f"object {desc.object!r} is neither 'glass' nor 'chrome'")
            self.object = sphere_mesh(desc.object_center, desc.object_radius)
            self.subject_tracer = Tracer(list(meshes))
            meshes.append(self.object)
        #: the part (HEAD, TORSO, OBJECT) of each Embree geometry id
        self.part_of_geom = np.array([HEAD] + [TORSO] * (self.torso is not None)
                                     + [OBJECT] * (self.object is not None))
        self.tracer = Tracer(meshes)
        if self.subject_tracer is None:
            self.subject_tracer = self.tracer
        lo, hi = self.head.bounds
        log.info("subject: %s, %d triangles, %.3f x %.3f x %.3f m%s", path.name,
                 len(self.head.faces), *(hi - lo), ", with torso" if self.torso else "")

    @property
    def meshes(self) -> list[Mesh]:
        return self.tracer.meshes

    def material(self, part: np.ndarray, points: np.ndarray) -> SurfaceMaterial:
        """Reflectance at ``points`` on mesh ``part`` (HEAD or TORSO)."""
        out = []
        order = []
        for k, model in ((HEAD, self.skin), (TORSO, self.cloth)):
            sel = np.flatnonzero(part == k)
            if len(sel):
                out.append(model.evaluate(points[sel]))
                order.append(sel)
        if not out:
            return self.skin.evaluate(points[:0])
        mat = SurfaceMaterial.concatenate(out)
        inverse = np.empty(len(points), dtype=np.int64)
        inverse[np.concatenate(order)] = np.arange(len(points))
        return mat.take(inverse)


def placement(path: Path, mesh: Mesh) -> np.ndarray:
    """``world_from_mesh`` for a mesh file: its ``<name>.stage.json`` sidecar (scale and
    origin) when there is one, else an auto-fit that assumes +Y up and a face toward +Z,
    scales the mesh to a head-sized height (0.3 m) unless it is already 0.1 to 1 m tall, and
    centres it at the origin."""
    sidecar = path.with_suffix(".stage.json")
    M = np.eye(4)
    if sidecar.is_file():
        d = json.loads(sidecar.read_text())
        s = float(d["scale"])
        M[:3, :3] *= s
        M[:3, 3] = -s * np.asarray(d["origin"], dtype=np.float64)
        return M
    lo, hi = mesh.bounds
    height = hi[1] - lo[1]
    s = 1.0 if 0.1 <= height <= 1.0 else 0.3 / max(height, 1e-12)
    if s != 1.0:
        log.warning("%s: mesh is %.3g units tall; scaled by %.4g to a 0.3 m head (no %s)",
                    path, height, s, sidecar.name)
    M[:3, :3] *= s
    M[:3, 3] = -s * 0.5 * (lo + hi)
    return M


def sphere_mesh(center, radius: float, subdivisions: int = 5) -> Mesh:
    """An icosphere (for shadows and first hits; :mod:`.optics` intersects the exact sphere)."""
    import trimesh  # here, not at the top: 0.7 s to import, only this mesh needs it
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(s.vertices, dtype=np.float64)
    return Mesh(v * radius + np.asarray(center, dtype=np.float64), np.asarray(s.faces), None,
                v, "object")


def torso_mesh(head: Mesh, depth: float = 0.55, segments: int = 64) -> Mesh:
    """Shoulders and torso: an elliptic cylinder with a closed top, just below ``head``."""
    lo, hi = head.bounds
    bottom = head.vertices[head.vertices[:, 1] < lo[1] + 0.1 * (hi[1] - lo[1])]
    x0, x1 = bottom[:, 0].min(), bottom[:, 0].max()
    z0, z1 = bottom[:, 2].min(), bottom[:, 2].max()
    # a chest a little deeper than the scan's cut, reaching 2 cm further forward
    cx, cz = 0.5 * (x0 + x1), 0.5 * (z0 + z1) + 0.02
    rx, rz = max(0.19, 0.5 * (x1 - x0)), max(0.13, 0.5 * (z1 - z0) + 0.02)
    y_top = lo[1] + 0.004
    a = np.arange(segments) * 2 * np.pi / segments
    ring = np.stack([cx + rx * np.sin(a), np.zeros(segments), cz + rz * np.cos(a)], axis=1)
    side_normals = np.stack([np.sin(a) / rx, np.zeros(segments), np.cos(a) / rz], axis=1)
    # vertices: side top ring, side bottom ring, cap ring (own normals, flat +Y), cap centre
    verts = np.concatenate([ring + [0, y_top, 0], ring + [0, y_top - depth, 0],
                            ring + [0, y_top, 0], [[cx, y_top, cz]]])
    normals = np.concatenate([side_normals, side_normals,
                              np.tile([0.0, 1.0, 0.0], (segments + 1, 1))])
    i = np.arange(segments)
    j = (i + 1) % segments
    s, cap, c = segments, 2 * segments, 3 * segments
    faces = np.concatenate([np.stack([i, j, s + i], 1), np.stack([j, s + j, s + i], 1),
                            np.stack([np.full(segments, c), cap + j, cap + i], 1)])
    return Mesh(verts, faces, None, normals, "torso")
