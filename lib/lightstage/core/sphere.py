"""Directions on the sphere in the stage frame, and the solid angles of light cells.

Conventions (capture spec, "Frames and units"): right-handed, +Y up, the subject faces +Z.
Inclination ``phi`` in (0, pi) is measured from +Y; azimuth ``theta`` in [0, 2 pi) about +Y,
from +Z toward +X::

    w = (sin(phi) sin(theta), cos(phi), sin(phi) cos(theta))

A lat-long image (OpenEXR / UsdLuxDomeLight convention) has +Y at the top row, its centre
looking along +Z and the column a quarter width left of the centre looking along +X; so image
column ``u`` in [0, 1) maps to ``theta = 2 pi (0.5 - u)`` and row ``v`` in [0, 1) to ``phi = pi v``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import SphericalVoronoi, cKDTree

from lightstage.core.frame import frame_from_z

TWO_PI = 2.0 * np.pi


def direction(theta, phi) -> np.ndarray:
    """Unit vectors ``(..., 3)`` for azimuth ``theta`` and inclination ``phi`` (radians)."""
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    s = np.sin(phi)
    return np.stack([s * np.sin(theta), np.cos(phi), s * np.cos(theta)], axis=-1)


def angles(w) -> tuple[np.ndarray, np.ndarray]:
    """``(theta, phi)`` of unit vectors ``w (..., 3)``; theta in [0, 2 pi), phi in [0, pi]."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.mod(np.arctan2(w[..., 0], w[..., 2]), TWO_PI)
    phi = np.arccos(np.clip(w[..., 1], -1.0, 1.0))
    return theta, phi


def normalize(v, axis: int = -1, eps: float = 1e-30) -> np.ndarray:
    """``v / |v|`` along ``axis``; zero vectors stay zero."""
    v = np.asarray(v)
    n = np.sqrt(np.sum(v * v, axis=axis, keepdims=True))
    return v / np.maximum(n, eps)


def rotation_y(degrees: float) -> np.ndarray:
    """3x3 rotation about +Y by the right-hand rule: a positive angle turns +Z toward +X."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# --- The paper's grid -------------------------------------------------------------------------

def grid_angles(n_theta: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centre ``(theta, phi)`` of every light in index order ``i = k * n_theta + j``."""
    j = np.arange(n_theta)
    k = np.arange(n_phi)
    theta = (j + 0.5) * TWO_PI / n_theta
    phi = (k + 0.5) * np.pi / n_phi
    return np.tile(theta, n_phi), np.repeat(phi, n_theta)


def grid_directions(n_theta: int, n_phi: int) -> np.ndarray:
    """Unit light directions ``(n_theta * n_phi, 3)`` of the paper's grid, in index order."""
    return direction(*grid_angles(n_theta, n_phi))


def grid_solid_angles(n_theta: int, n_phi: int) -> np.ndarray:
    """Exact solid angle of each grid cell: ``dtheta (cos(phi - dphi/2) - cos(phi + dphi/2))``.

    The paper's ``dA = sin(phi)`` (eq. 4) up to the constant ``dtheta dphi``; the cells tile the
    sphere, so the values sum to ``4 pi``.
    """
    dtheta = TWO_PI / n_theta
    edges = np.arange(n_phi + 1) * np.pi / n_phi
    band = dtheta * (np.cos(edges[:-1]) - np.cos(edges[1:]))
    return np.repeat(band, n_theta)


# --- Scattered lights (LED domes, photometric-stereo sets) -----------------------------------

def fibonacci_directions(n: int, min_phi: float = 0.0, max_phi: float = np.pi) -> np.ndarray:
    """``n`` near-uniform directions over the band ``min_phi <= phi <= max_phi`` (a dome)."""
    i = np.arange(n) + 0.5
    z_top, z_bottom = np.cos(min_phi), np.cos(max_phi)
    y = z_top - (z_top - z_bottom) * i / n
    golden = np.pi * (3.0 - np.sqrt(5.0))
    theta = np.mod(golden * i, TWO_PI)
    r = np.sqrt(np.clip(1.0 - y * y, 0.0, 1.0))
    return np.stack([r * np.sin(theta), y, r * np.cos(theta)], axis=-1)


def nearest_neighbour_angles(directions: np.ndarray) -> np.ndarray:
    """Angle (radians) from each direction to its nearest other direction."""
    tree = cKDTree(directions)
    dist, _ = tree.query(directions, k=2)
    chord = dist[:, 1]
    return 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))


def cell_radius(directions: np.ndarray) -> float:
    """Angular radius that bounds a scattered light's cell: 1.5 x the median nearest-neighbour
    angle of the set (capture spec, ``lights.solid_angles``)."""
    return 1.5 * float(np.median(nearest_neighbour_angles(directions)))


def voronoi_solid_angles(directions: np.ndarray, samples_per_cell: int = 4096) -> np.ndarray:
    """Solid angle of each scattered light's cell, as the capture spec defines it.

    The cell of light ``i`` is its spherical Voronoi cell restricted to directions within
    :func:`cell_radius` of ``l_i``, so that a one-sided set (a photometric-stereo dome) claims no
    empty sky. A cell that lies wholly inside its cap (every Voronoi vertex inside; caps are
    convex) gets the exact spherical-polygon area; a cell that the cap cuts is integrated
    numerically on a polar grid around ``l_i`` (``samples_per_cell`` points, exact area
    elements ``sin(r) dr dpsi``).
    """
    directions = np.asarray(directions, dtype=np.float64)
    n = len(directions)
    radius = cell_radius(directions)
    areas = np.zeros(n)
    cut = np.ones(n, dtype=bool)
    if n >= 4:
        try:
            sv = SphericalVoronoi(directions, radius=1.0, center=np.zeros(3))
            polygon_areas = sv.calculate_areas()
            cos_r = np.cos(radius)
            for i, region in enumerate(sv.regions):
                if np.all(sv.vertices[region] @ directions[i] >= cos_r):
                    areas[i] = polygon_areas[i]
                    cut[i] = False
        except (ValueError, RuntimeError):
            # Degenerate (e.g. coplanar) sets: fall back to numerical integration everywhere.
            cut[:] = True
    if np.any(cut):
        areas[cut] = _restricted_cell_areas(directions, np.flatnonzero(cut), radius,
                                            samples_per_cell)
    return areas


def _restricted_cell_areas(directions, which, radius, samples_per_cell):
    n_r = max(8, int(np.sqrt(samples_per_cell / 4)))
    n_psi = max(16, samples_per_cell // n_r)
    r_edges = np.linspace(0.0, radius, n_r + 1)
    r = 0.5 * (r_edges[1:] + r_edges[:-1])
    band_area = (np.cos(r_edges[:-1]) - np.cos(r_edges[1:])) * (TWO_PI / n_psi)  # exact dA
    psi = (np.arange(n_psi) + 0.5) * TWO_PI / n_psi
    tree = cKDTree(directions)
    out = np.zeros(len(which))
    for out_i, i in enumerate(which):
        axis = directions[i]
        t1, t2, _ = frame_from_z(axis)
        rr, pp = np.meshgrid(r, psi, indexing="ij")
        pts = (np.cos(rr)[..., None] * axis + np.sin(rr)[..., None]
               * (np.cos(pp)[..., None] * t1 + np.sin(pp)[..., None] * t2))
        _, owner = tree.query(pts.reshape(-1, 3))
        mine = (owner.reshape(n_r, n_psi) == i)
        out[out_i] = float(np.sum(mine * band_area[:, None]))
    return out


# --- Lat-long images -------------------------------------------------------------------------

def latlong_directions(width: int, height: int) -> np.ndarray:
    """Direction ``(height, width, 3)`` through each lat-long pixel centre."""
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    theta = TWO_PI * (0.5 - u)
    phi = np.pi * v
    tt, pp = np.meshgrid(theta, phi)
    return direction(tt, pp)


def latlong_solid_angles(width: int, height: int) -> np.ndarray:
    """Exact solid angle ``(height,)`` of one pixel in each row of a lat-long image."""
    edges = np.arange(height + 1) * np.pi / height
    return (TWO_PI / width) * (np.cos(edges[:-1]) - np.cos(edges[1:]))


def latlong_coordinates(w) -> tuple[np.ndarray, np.ndarray]:
    """Lat-long image coordinates ``(u, v)`` in [0, 1) for unit vectors ``w``."""
    theta, phi = angles(w)
    u = np.mod(0.5 - theta / TWO_PI, 1.0)
    v = phi / np.pi
    return u, v
