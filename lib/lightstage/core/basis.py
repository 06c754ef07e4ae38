"""The light basis: the directions a stage lights the subject from, and what each stands for.

A :class:`LightBasis` is either the paper's ``n_theta x n_phi`` grid (in the spec's index order
``i = k * n_theta + j``) or a scattered set (an LED dome, a photometric-stereo set). Every light
``i`` has a unit direction ``l_i`` (subject toward light, stage frame) and the solid angle
``dOmega_i`` of its cell in steradians (eq. 4's ``dA``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from lightstage.core import sphere


@dataclass(frozen=True)
class LightBasis:
    """Light directions ``(n, 3)``, solid angles ``(n,)`` and the grid shape (or None)."""

    directions: np.ndarray
    solid_angles: np.ndarray
    grid: tuple[int, int] | None = None
    _tree: cKDTree | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        d = np.asarray(self.directions, dtype=np.float64).reshape(-1, 3)
        a = np.asarray(self.solid_angles, dtype=np.float64).reshape(-1)
        if len(a) != len(d):
            raise ValueError(f"{len(d)} light directions but {len(a)} solid angles")
        if self.grid is not None:
            n_theta, n_phi = (int(g) for g in self.grid)
            if n_theta * n_phi != len(d):
                raise ValueError(f"grid {n_theta}x{n_phi} does not hold {len(d)} lights")
            object.__setattr__(self, "grid", (n_theta, n_phi))
        object.__setattr__(self, "directions", d)
        object.__setattr__(self, "solid_angles", a)
        object.__setattr__(self, "_tree", cKDTree(d))

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def from_grid(cls, n_theta: int = 64, n_phi: int = 32) -> "LightBasis":
        """The paper's grid with exact cell solid angles."""
        return cls(sphere.grid_directions(n_theta, n_phi),
                   sphere.grid_solid_angles(n_theta, n_phi), (n_theta, n_phi))

    @classmethod
    def scattered(cls, directions, solid_angles=None) -> "LightBasis":
        """A scattered set; missing solid angles get the spec's restricted Voronoi cells."""
        directions = np.asarray(directions, dtype=np.float64)
        if solid_angles is None:
            solid_angles = sphere.voronoi_solid_angles(directions)
        return cls(directions, solid_angles, None)

    @classmethod
    def from_dict(cls, d: dict) -> "LightBasis":
        grid = d.get("grid")
        return cls(np.asarray(d["directions"]), np.asarray(d["solid_angles"]),
                   tuple(grid) if grid else None)

    def to_dict(self) -> dict:
        return {"grid": list(self.grid) if self.grid else None,
                "directions": self.directions.tolist(),
                "solid_angles": self.solid_angles.tolist()}

    # -- queries -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.directions)

    @property
    def is_grid(self) -> bool:
        return self.grid is not None

    def nearest(self, w: np.ndarray) -> np.ndarray:
        """Index of the light nearest to each unit vector ``w (..., 3)``."""
        w = np.asarray(w, dtype=np.float64)
        _, idx = self._tree.query(w.reshape(-1, 3), workers=-1)
        return idx.reshape(w.shape[:-1])

    def neighbours(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest other lights of each light: ``(indices (n, k), angles (n, k))``."""
        chord, idx = self._tree.query(self.directions, k=k + 1)
        ang = 2.0 * np.arcsin(np.clip(chord[:, 1:] / 2.0, 0.0, 1.0))
        return idx[:, 1:], ang

    def merged(self, factor: int) -> tuple["LightBasis", np.ndarray]:
        """The grid with each ``factor x factor`` block of cells merged into one, and the
        merged cell of each light ``(n,)`` int32: the cells of the paper's grid are uniform in
        ``theta`` and ``phi``, so the merged cells are exactly those of the coarser grid
        (:meth:`from_grid`). A factor of 1, or a scattered set, is the basis itself."""
        if factor == 1 or not self.grid:
            return self, np.arange(len(self), dtype=np.int32)
        n_theta, n_phi = self.grid
        if factor < 1 or n_theta % factor or n_phi % factor:
            raise ValueError(f"a {n_theta}x{n_phi} grid has no {factor}x{factor} blocks")
        i = np.arange(len(self))
        k, j = i // n_theta, i % n_theta                  # phi row, theta column (i = k n_theta + j)
        cell = (k // factor) * (n_theta // factor) + j // factor
        return LightBasis.from_grid(n_theta // factor, n_phi // factor), cell.astype(np.int32)

    def cell_radius(self) -> float:
        """Angular radius bounding a scattered cell (spec); half a cell diagonal for a grid."""
        if self.grid:
            n_theta, n_phi = self.grid
            return float(np.hypot(np.pi / n_theta, 0.5 * np.pi / n_phi))
        return sphere.cell_radius(self.directions)

    # -- reflectance-function images (the paper's fig. 3 and 4 layout) -------------------------
    def as_image(self, values: np.ndarray, width: int | None = None) -> np.ndarray:
        """Lay per-light ``values (n, ...)`` out as an image: rows phi (top = light from above),
        columns theta increasing to the right. A grid maps one light to one pixel; a scattered
        set is splatted to a ``width x width/2`` lat-long by nearest light (empty sky: 0)."""
        values = np.asarray(values)
        if self.grid:
            n_theta, n_phi = self.grid
            return values.reshape((n_phi, n_theta) + values.shape[1:])
        width = width or 64
        height = width // 2
        theta = (np.arange(width) + 0.5) * sphere.TWO_PI / width
        phi = (np.arange(height) + 0.5) * np.pi / height
        tt, pp = np.meshgrid(theta, phi)
        w = sphere.direction(tt, pp)
        chord, idx = self._tree.query(w.reshape(-1, 3))
        ang = 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))
        img = values[idx].astype(np.float64)
        img[ang > self.cell_radius()] = 0.0
        return img.reshape((height, width) + values.shape[1:])


def pool_cells(values: np.ndarray, cell: np.ndarray, weight: np.ndarray, n_cells: int,
               axis: int = 0) -> np.ndarray:
    """``sum_i weight[i] values[i]`` over the lights ``i`` of each cell (light ``i`` in cell
    ``cell[i]``, e.g. of :meth:`LightBasis.merged`; every one of the ``n_cells`` cells holding
    one at least), the lights along ``axis`` of ``values``, with ``n_cells`` along it (float32,
    or float64 for float64 values). With each light's share of its cell's solid angle as its
    weight, each cell's mean."""
    cell = np.asarray(cell)
    order = np.argsort(cell, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(cell[order]) != 0])
    if len(starts) != n_cells or (len(cell) and cell[order[-1]] != n_cells - 1):
        raise ValueError(f"{n_cells} cells, but the lights fill {len(starts)}")
    values = np.asarray(values)
    dtype = np.result_type(values.dtype, np.float32)
    shape = [1] * values.ndim
    shape[axis] = len(order)
    w = np.asarray(weight, dtype)[order].reshape(shape)
    return np.add.reduceat(np.take(values, order, axis=axis) * w, starts, axis=axis,
                           dtype=dtype)
