"""Ray casting with Embree (embreex): closest hits and occlusion, batched over threads.

Embree releases the GIL, so batches of rays run on all cores through a thread pool.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from lightstage.core.mesh import Mesh

#: Rays per Embree call; bounds the temporary arrays embreex allocates.
BATCH = 1 << 20


@dataclass
class Hits:
    """Closest hits of a batch of rays. ``geom`` is the mesh index (-1: miss), ``prim`` the
    triangle, ``u, v`` Embree's barycentrics, ``t`` the distance along the unit ray."""

    geom: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    t: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.geom >= 0


class Tracer:
    """An Embree scene over one or more meshes; mesh ``k`` reports ``geom == k``."""

    def __init__(self, meshes: list[Mesh], threads: int | None = None):
        self.meshes = list(meshes)
        self.threads = threads or os.cpu_count() or 1
        self._scene = rtcore_scene.EmbreeScene()
        self._geoms = []
        for m in self.meshes:
            # keep a reference: embreex's TriangleMesh must outlive the scene's commit
            self._geoms.append(TriangleMesh(self._scene, m.triangles.astype(np.float32)))

    def _batches(self, n: int):
        step = max(1, min(BATCH, -(-n // self.threads)))
        return [slice(s, min(n, s + step)) for s in range(0, n, step)]

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Closest hit of each ray ``(..., 3)``; returns arrays of shape ``origins.shape[:-1]``."""
        shape = origins.shape[:-1]
        o = np.ascontiguousarray(origins.reshape(-1, 3), dtype=np.float32)
        d = np.ascontiguousarray(directions.reshape(-1, 3), dtype=np.float32)
        n = len(o)
        geom = np.full(n, -1, np.int32)
        prim = np.zeros(n, np.int32)
        u = np.zeros(n, np.float32)
        v = np.zeros(n, np.float32)
        t = np.full(n, np.inf, np.float32)

        def run(sl):
            r = self._scene.run(o[sl], d[sl], output=1)
            geom[sl], prim[sl] = r["geomID"], r["primID"]
            u[sl], v[sl], t[sl] = r["u"], r["v"], r["tfar"]

        self._map(run, n)
        t[geom < 0] = np.inf
        return Hits(geom.reshape(shape), prim.reshape(shape), u.reshape(shape).astype(np.float64),
                    v.reshape(shape).astype(np.float64), t.reshape(shape).astype(np.float64))

    def occluded(self, origins: np.ndarray, directions: np.ndarray,
                 distances: np.ndarray | None = None) -> np.ndarray:
        """Whether anything blocks each ray within ``distances`` (default: to infinity)."""
        shape = origins.shape[:-1]
        o = np.ascontiguousarray(origins.reshape(-1, 3), dtype=np.float32)
        d = np.ascontiguousarray(directions.reshape(-1, 3), dtype=np.float32)
        dist = None if distances is None else np.ascontiguousarray(
            np.broadcast_to(distances, shape).reshape(-1), dtype=np.float32)
        n = len(o)
        out = np.zeros(n, dtype=bool)

        def run(sl):
            r = self._scene.run(o[sl], d[sl], dists=None if dist is None else dist[sl].copy(),
                                query="OCCLUDED")
            out[sl] = np.asarray(r) >= 0

        self._map(run, n)
        return out.reshape(shape)

    def _map(self, fn, n):
        batches = self._batches(n)
        if len(batches) <= 1 or self.threads <= 1:
            for sl in batches:
                fn(sl)
            return
        with ThreadPoolExecutor(self.threads) as ex:
            list(ex.map(fn, batches))
