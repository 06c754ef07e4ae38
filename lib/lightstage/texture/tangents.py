"""Texel frames of a UV-mapped mesh: which triangle covers each texel, and its tangent frame.

A texture-space map is a ``W x H`` image over the mesh's UV layout. Texel ``(row, column)``
has its centre at::

    uv = ((column + 0.5) / W, 1 - (row + 0.5) / H)      # texel_from_uv's inverse

so row 0 is the top of the image, as UsdUVTexture (and every OpenImageIO reader) sees it.

The tangent frame of a texel is ``(T, B, N)``: ``N`` the mesh's interpolated vertex normal,
``T`` the direction of increasing ``u`` on the surface and ``B`` that of increasing ``v``
(Lengyel's per-triangle ``dP/du``, ``dP/dv``, accumulated at vertices and made orthogonal to
``N``), which is what Hydra's UsdPreviewSurface assumes of a tangent-space normal map: a
normal ``n`` has tangent-space coordinates ``(n . T, n . B, n . N)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightstage.core.frame import frame_from_z
from lightstage.core.mesh import Mesh
from lightstage.core.raytrace import Tracer
from lightstage.core.sphere import normalize


@dataclass
class TexelHits:
    """Which triangle covers each texel's centre in UV space: ``prim (H, W)`` (-1: none) and
    the barycentric weights ``(1 - u - v, u, v)`` of its corners."""

    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.prim >= 0


def texel_uvs(width: int, height: int) -> np.ndarray:
    """UV of every texel centre, ``(H, W, 2)`` (see the module's convention)."""
    u = (np.arange(width) + 0.5) / width
    v = 1.0 - (np.arange(height) + 0.5) / height
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def rasterize_uvs(mesh: Mesh, width: int, height: int) -> TexelHits:
    """The triangle under each texel centre: Embree rays cast down onto the mesh laid out
    flat in UV space (where UV islands overlap, one of them wins)."""
    if mesh.uvs is None:
        raise ValueError(f"mesh {mesh.name!r} has no UVs")
    flat = Mesh(np.concatenate([mesh.uvs, np.zeros((len(mesh.uvs), 1))], axis=1), mesh.faces,
                None, np.tile([0.0, 0.0, 1.0], (len(mesh.uvs), 1)), "uv")
    uv = texel_uvs(width, height)
    origins = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=-1)
    directions = np.broadcast_to(np.array([0.0, 0.0, -1.0]), origins.shape)
    hits = Tracer([flat]).intersect(origins, np.ascontiguousarray(directions))
    prim = np.where(hits.valid, hits.prim, -1)
    return TexelHits(prim, hits.u, hits.v)


def vertex_tangents(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex unit tangents ``T (V, 3)`` (along +u, orthogonal to the vertex normal) and
    each triangle's handedness ``(F,)``: +1 where ``(T, B, N)`` is right-handed in UV, -1 on
    mirrored UV islands."""
    p = mesh.triangles
    t = mesh.uvs[mesh.faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    du1, dv1 = t[:, 1, 0] - t[:, 0, 0], t[:, 1, 1] - t[:, 0, 1]
    du2, dv2 = t[:, 2, 0] - t[:, 0, 0], t[:, 2, 1] - t[:, 0, 1]
    det = du1 * dv2 - du2 * dv1
    handedness = np.where(det < 0, -1.0, 1.0)
    # dP/du scaled by det's magnitude (|det| = twice the UV area): larger UV triangles weigh more
    dp_du = (e1 * dv2[:, None] - e2 * dv1[:, None]) * handedness[:, None]
    tangents = np.zeros_like(mesh.vertices)
    for k in range(3):
        np.add.at(tangents, mesh.faces[:, k], dp_du)
    n = mesh.normals
    tangents -= n * np.sum(tangents * n, axis=1, keepdims=True)      # Gram-Schmidt
    return _unit_or_any_perpendicular(tangents, n), handedness


def tangent_frames(mesh: Mesh, width: int, height: int, hits: TexelHits | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(T, B, N, valid)`` per texel, ``(H, W, 3)`` each and ``valid (H, W)``; outside the
    UV layout the frame is the identity and ``valid`` is False."""
    hits = hits if hits is not None else rasterize_uvs(mesh, width, height)
    tangents, handedness = vertex_tangents(mesh)
    ok = hits.valid
    prim = np.where(ok, hits.prim, 0)
    N = normalize(mesh.interpolate(mesh.normals, prim, hits.u, hits.v))
    T = mesh.interpolate(tangents, prim, hits.u, hits.v)
    T = _unit_or_any_perpendicular(T - N * np.sum(T * N, axis=-1, keepdims=True), N)
    B = handedness[prim][..., None] * np.cross(N, T)
    identity = np.eye(3)
    for frame, axis in ((T, 0), (B, 1), (N, 2)):
        frame[~ok] = identity[axis]
    return T, B, N, ok


def tangent_space_normals(mesh: Mesh, normals: np.ndarray, hits: TexelHits | None = None
                          ) -> np.ndarray:
    """Unit normals ``(H, W, 3)`` given in the mesh's frame (the stage frame), turned into
    tangent space; texels outside the UV layout, or with no normal (zero, NaN), get the
    unperturbed ``(0, 0, 1)``."""
    normals = np.asarray(normals, dtype=np.float64)
    height, width = normals.shape[:2]
    T, B, N, ok = tangent_frames(mesh, width, height, hits)
    length = np.linalg.norm(np.nan_to_num(normals), axis=-1)
    ok = ok & (length > 1e-6)
    n = np.where(ok[..., None], np.nan_to_num(normals) / np.maximum(length, 1e-12)[..., None], 0)
    out = np.stack([np.sum(n * T, -1), np.sum(n * B, -1), np.sum(n * N, -1)], axis=-1)
    out[~ok] = (0.0, 0.0, 1.0)
    return out


def _unit_or_any_perpendicular(t: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``t`` normalised; where it vanishes (no UV gradient), some unit vector orthogonal to
    ``n`` instead, so that every frame stays orthonormal."""
    length = np.linalg.norm(t, axis=-1, keepdims=True)
    bad = length[..., 0] < 1e-12
    if np.any(bad):
        t = t.copy()
        t[bad] = frame_from_z(n[bad])[0]
        length = length.copy()
        length[bad] = 1.0
    return t / length
