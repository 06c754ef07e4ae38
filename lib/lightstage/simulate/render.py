"""Rendering the virtual subject: what each camera pixel sees under each light.

``SurfaceSample`` holds, per camera pixel that hits the subject, the surface point, normals,
view direction and reflectance. :func:`shade` gives the diffuse and specular radiance of those
points under a batch of directional lights of unit irradiance (the capture's radiometric
convention), with cast shadows traced by Embree, plus (scenes with ``cloth_bounce``) one bounce
of indirect light from the cloth onto the head (:mod:`.interreflection`). Pixels that see the
glass or chrome object or the backdrop are not in a ``SurfaceSample``: :mod:`.optics` renders
them. Everything here is the simulator's own
physics; ground truth (``truth.py``) and capture frames (``capture.py``) are built from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightstage.core import brdf, skin
from lightstage.core.camera import Camera
from lightstage.core.sphere import normalize
from lightstage.simulate.interreflection import cloth_bounce
from lightstage.simulate.materials import SurfaceMaterial
from lightstage.simulate.scene import HEAD, OBJECT, SHADOW_EPSILON, Scene

@dataclass
class SurfaceSample:
    """The subject as seen through one camera's pixels (only pixels that hit it)."""

    camera: Camera
    pixel: np.ndarray          # (P,) flat pixel index into (H, W)
    part: np.ndarray           # (P,) HEAD or TORSO
    points: np.ndarray         # (P, 3) world positions
    normals: np.ndarray        # (P, 3) shading normals (interpolated vertex normals)
    geom_normals: np.ndarray   # (P, 3) triangle normals, turned toward the camera
    views: np.ndarray          # (P, 3) unit vectors toward the camera (the paper's v)
    depth: np.ndarray          # (P,) camera z
    material: SurfaceMaterial
    uv: np.ndarray | None = None  # (P, 2) head texture coordinates (zeros on the torso)
    #: the cloth seen from each head point (interreflection.ClothView), made on first use
    cloth_view: object | None = None

    def __len__(self):
        return len(self.pixel)

    @property
    def shape(self) -> tuple[int, int]:
        return self.camera.height, self.camera.width

    def to_image(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Scatter per-point ``values (P, ...)`` into an image ``(H, W, ...)``."""
        values = np.asarray(values)
        img = np.full((self.shape[0] * self.shape[1],) + values.shape[1:], fill,
                      dtype=np.float32 if values.dtype.kind == "f" else values.dtype)
        img[self.pixel] = values
        return img.reshape(self.shape + values.shape[1:])

    def subset(self, index) -> "SurfaceSample":
        return SurfaceSample(self.camera, self.pixel[index], self.part[index],
                             self.points[index], self.normals[index], self.geom_normals[index],
                             self.views[index], self.depth[index], self.material.take(index),
                             None if self.uv is None else self.uv[index])


def sample_camera(scene: Scene, camera: Camera, u=None, v=None) -> SurfaceSample:
    """Trace one ray per pixel (centres, or the given ``(u, v)`` positions of each pixel, e.g.
    distorted ones) and describe the subject's surface where they hit (pixels that see the
    object or nothing are left out)."""
    origins, dirs = camera.rays(u, v)
    hits = scene.tracer.intersect(origins, dirs)
    valid = hits.valid.ravel()
    part_all = scene.part_of_geom[np.maximum(hits.geom.ravel(), 0)]
    pixel = np.flatnonzero(valid & (part_all != OBJECT))
    geom = hits.geom.ravel()[pixel]
    prim = hits.prim.ravel()[pixel]
    bu, bv = hits.u.ravel()[pixel], hits.v.ravel()[pixel]
    o = origins.reshape(-1, 3)[pixel]
    d = dirs.reshape(-1, 3)[pixel]
    points = o + d * hits.t.ravel()[pixel][:, None]
    normals = np.zeros_like(points)
    geom_normals = np.zeros_like(points)
    uv = np.zeros((len(pixel), 2))
    part = scene.part_of_geom[geom]
    for k, mesh in enumerate(scene.meshes):
        sel = geom == k
        if not np.any(sel):
            continue
        normals[sel] = mesh.interpolate(mesh.normals, prim[sel], bu[sel], bv[sel])
        geom_normals[sel] = mesh.face_normals()[prim[sel]]
        if scene.part_of_geom[k] == HEAD and mesh.uvs is not None:
            uv[sel] = mesh.interpolate(mesh.uvs, prim[sel], bu[sel], bv[sel])
    normals = normalize(normals)
    views = camera.view_directions(points)
    flip = np.sum(geom_normals * views, axis=1) < 0
    geom_normals[flip] *= -1
    _, _, depth = camera.project(points)
    material = scene.material(part, points)
    return SurfaceSample(camera, pixel, part, points, normals, geom_normals, views, depth,
                         material, uv)


def visibility(scene: Scene, sample: SurfaceSample, lights: np.ndarray,
               needed: np.ndarray | None = None) -> np.ndarray:
    """``(P, B)`` 1 where light direction ``lights[b]`` reaches point ``p`` unblocked.

    ``needed (P, B)``: trace only these pairs (others report 0)."""
    P, B = len(sample), len(lights)
    vis = np.zeros((P, B), dtype=np.float32)
    if needed is None:
        needed = np.ones((P, B), dtype=bool)
    pi, bi = np.nonzero(needed)
    if len(pi) == 0:
        return vis
    origins = sample.points[pi] + SHADOW_EPSILON * sample.geom_normals[pi]
    blocked = scene.tracer.occluded(origins, lights[bi])
    vis[pi[~blocked], bi[~blocked]] = 1.0
    return vis


def shade(scene: Scene, sample: SurfaceSample, lights: np.ndarray, shadows: bool = True
          ) -> tuple[np.ndarray, np.ndarray]:
    """Diffuse and specular radiance ``(P, B, 3)`` toward each pixel's camera under each
    light of unit irradiance (white), with cast shadows.

    diffuse:  ``|rho_d| normalize(d0 + f (d0 - s)) max(n.l, 0) / pi``  (eqs. 6-7, Lambertian)
    specular: ``rho_s D G F / (4 n.v)``                                  (eq. 8, Torrance-Sparrow)

    With ``scene.desc.cloth_bounce`` the diffuse part of head points also holds the light the
    lit cloth reflects onto them (:func:`.interreflection.cloth_bounce`, one bounce).
    """
    lights = np.asarray(lights, dtype=np.float64).reshape(-1, 3)
    n = sample.normals[:, None, :]
    v = sample.views[:, None, :]
    l = lights[None, :, :]
    cos_i = np.sum(n * l, axis=-1)                                   # (P, B)
    cos_r = np.clip(np.sum(sample.normals * sample.views, axis=-1), 0.0, 1.0)  # (P,)
    lit = (cos_i > 0) & (cos_r[:, None] > 0)
    # a light behind the triangle itself is blocked by it, whatever the shading normal says
    lit &= (sample.geom_normals @ lights.T) > -1e-3
    vis = visibility(scene, sample, lights, lit) if shadows else lit.astype(np.float32)
    mat = sample.material
    norm = np.linalg.norm(mat.albedo, axis=-1)
    d0 = normalize(mat.albedo)
    f = skin.ramp_f(mat.alpha0[:, None], mat.alpha1[:, None], np.clip(cos_i, 0, 1), cos_r[:, None])
    chroma = skin.diffuse_chromaticity(d0[:, None, :], f)            # eq. 6
    lambert = (np.maximum(cos_i, 0.0) / np.pi * vis)[..., None]
    diffuse = (norm[:, None, None] * chroma * lambert).astype(np.float32)
    spec = brdf.specular_radiance(n, v, l, mat.roughness[:, None], mat.specular[:, None],
                                  mat.eta) * vis
    specular = np.repeat(spec[..., None].astype(np.float32), 3, axis=-1)
    if scene.desc.cloth_bounce and shadows:
        diffuse += cloth_bounce(scene, sample, lights)
    return diffuse, specular
