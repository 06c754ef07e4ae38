"""One bounce of indirect light from the clothing onto the face (the paper's section 3.4, fig. 7).

"A person's clothing reflects indirect light back onto the face": with
``SceneDescription.cloth_bounce = K`` every head point also receives the light that the lit
cloth (the torso, Lambertian of albedo ``rho_c``) reflects toward it. The approximation, per
head point ``p`` (shading normal ``n``, diffuse albedo ``rho_d``) and light ``l`` of unit
irradiance:

    E(p) = integral over the hemisphere of L_c(w) (n . w) dw                 (irradiance)
         ~ (pi / K) sum_k L_c(w_k)          w_k cosine-distributed about n
    L_c(w_k) = rho_c / pi * max(n_c . l, 0) * V(x_c, l)                       (cloth radiance)
    indirect(p, l) = rho_d / pi * E(p)

where ``x_c`` is the cloth point that the ray from ``p`` along ``w_k`` hits first (rays that
hit the head itself, the object, or nothing add nothing), ``n_c`` the cloth normal there and
``V`` the cast-shadow visibility of the light from the cloth point (Embree).

What is left out, on purpose: the skin's diffuse chromaticity ramp (eq. 6) is taken at
``f = 0`` (the indirect light's colour is ``rho_d``, it has no single incidence angle), the
skin's specular reflection of the cloth, light from the face onto the cloth, the cloth onto
itself, and any second bounce. So the indirect part is exactly linear in the cloth albedo:
a capture in white clothing minus one in black clothing is ``(rho_white - rho_black)`` times
the indirect light per unit albedo, which is what ``lightstage clothing`` relies on. The
directions ``w_k`` are one fixed stratified set (a ``sqrt(K) x sqrt(K)`` grid in the unit
square, mapped to the cosine-weighted hemisphere) rotated into each point's normal frame, so
the estimate is deterministic and smooth from pixel to pixel (biased by the stratification,
not noisy), and identical in every capture of the same scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse

from lightstage.core.frame import frame_from_z
from lightstage.simulate.scene import HEAD, SHADOW_EPSILON, TORSO, Scene


@dataclass
class ClothView:
    """The cloth as seen from a sample's head points: one row per hemisphere ray that hits
    the cloth first.

    gather:  sparse ``(P, H)`` matrix, 1 where hit ``h`` belongs to point ``p``.
    points:  ``(H, 3)`` cloth points; normals ``(H, 3)`` their normals, facing the ray.
    albedo:  ``(H, 3)`` the cloth's diffuse albedo there.
    samples: ``K``, hemisphere rays per head point (the estimator's denominator).
    """

    gather: scipy.sparse.csr_matrix
    points: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    samples: int


def hemisphere_directions(count: int) -> np.ndarray:
    """``count`` (rounded up to a square) cosine-distributed unit vectors about +z, ``(K, 3)``,
    from a stratified grid (cell centres) in the unit square."""
    g = max(1, int(np.ceil(np.sqrt(count))))
    u1, u2 = np.meshgrid((np.arange(g) + 0.5) / g, (np.arange(g) + 0.5) / g)
    r = np.sqrt(u1.ravel())
    a = 2 * np.pi * u2.ravel()
    return np.stack([r * np.cos(a), r * np.sin(a), np.sqrt(1 - u1.ravel())], axis=-1)


def cloth_view(scene: Scene, sample) -> ClothView:
    """Trace the hemisphere rays of every head point of ``sample`` (a
    :class:`~lightstage.simulate.render.SurfaceSample`) and keep those that see cloth."""
    local = hemisphere_directions(scene.desc.cloth_bounce)
    K = len(local)
    head = np.flatnonzero(sample.part == HEAD)
    n = sample.normals[head]
    t1, t2, _ = frame_from_z(n)
    dirs = (local[None, :, 0:1] * t1[:, None] + local[None, :, 1:2] * t2[:, None]
            + local[None, :, 2:3] * n[:, None])                                  # (Ph, K, 3)
    origins = np.broadcast_to((sample.points[head] + SHADOW_EPSILON
                               * sample.geom_normals[head])[:, None], dirs.shape)
    hits = scene.tracer.intersect(origins.reshape(-1, 3), dirs.reshape(-1, 3))
    geom = hits.geom
    on_cloth = np.zeros(len(geom), bool)
    ok = geom >= 0
    on_cloth[ok] = scene.part_of_geom[geom[ok]] == TORSO
    idx = np.flatnonzero(on_cloth)
    d = dirs.reshape(-1, 3)[idx]
    x = origins.reshape(-1, 3)[idx] + d * hits.t[idx][:, None]
    torso_geom = int(np.flatnonzero(scene.part_of_geom == TORSO)[0]) if len(idx) else 0
    mesh = scene.meshes[torso_geom]
    nc = mesh.interpolate(mesh.normals, hits.prim[idx], hits.u[idx], hits.v[idx]) \
        if len(idx) else np.zeros((0, 3))
    nc = nc / np.maximum(np.linalg.norm(nc, axis=1, keepdims=True), 1e-30)
    nc[np.sum(nc * d, axis=1) > 0] *= -1                 # the side the ray arrives at
    owner = head[idx // K]
    gather = scipy.sparse.csr_matrix((np.ones(len(idx)), (owner, np.arange(len(idx)))),
                                     shape=(len(sample), len(idx)))
    albedo = scene.cloth.evaluate(x).albedo
    return ClothView(gather, x, nc, albedo, K)


def cloth_bounce(scene: Scene, sample, lights: np.ndarray, cloth_light=None) -> np.ndarray:
    """The indirect light from the cloth, ``(P, B, 3)`` float32: each point's diffuse
    radiance from the cloth lit by each light of unit irradiance (see the module docstring;
    zero off the head).

    ``cloth_light``: optionally a function of cloth points ``(H, 3)`` giving the share
    ``(H,)`` of each light that reaches them (e.g. a shaft of light that lights part of the
    cloth only, for local-light truth); default 1 everywhere."""
    if sample.cloth_view is None:
        sample.cloth_view = cloth_view(scene, sample)
    cv = sample.cloth_view
    lights = np.asarray(lights, dtype=np.float64).reshape(-1, 3)
    P, B = len(sample), len(lights)
    out = np.zeros((P, B, 3), np.float32)
    if len(cv.points) == 0:
        return out
    cos_c = cv.normals @ lights.T                                              # (H, B)
    hi, bi = np.nonzero(cos_c > 0)
    lit = np.zeros_like(cos_c)
    if len(hi):
        blocked = scene.tracer.occluded(cv.points[hi] + SHADOW_EPSILON * cv.normals[hi],
                                        lights[bi])
        lit[hi[~blocked], bi[~blocked]] = cos_c[hi[~blocked], bi[~blocked]]
    if cloth_light is not None:
        lit = lit * np.asarray(cloth_light(cv.points), dtype=np.float64).reshape(-1, 1)
    rho_d = sample.material.albedo                                             # (P, 3)
    for c in range(3):
        radiance = lit * (cv.albedo[:, c:c + 1] / np.pi)                       # L_c (H, B)
        irradiance = (np.pi / cv.samples) * (cv.gather @ radiance)             # E (P, B)
        out[..., c] = rho_d[:, c:c + 1] / np.pi * irradiance
    return out
