"""Shared fixtures: small simulated captures and simple meshes, made once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("LIGHTSTAGE_PROGRESS", "0")


def make_sphere_obj(path: Path, radius: float = 0.1, subdivisions: int = 4) -> Path:
    import trimesh
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    # spherical UVs so the mesh can also serve as capture geometry
    v = s.vertices / radius
    uv = np.stack([0.5 + np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi), np.arccos(np.clip(v[:, 1], -1, 1)) / np.pi], 1)
    from lightstage.core.mesh import Mesh
    Mesh(s.vertices, s.faces, uv, s.vertices / radius, "sphere").write_obj(path)
    return path


@pytest.fixture(scope="session")
def sphere_obj(tmp_path_factory) -> Path:
    return make_sphere_obj(tmp_path_factory.mktemp("mesh") / "sphere.obj")


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory) -> Path:
    """The default head on a 16 x 8 grid at 96 x 64, two cameras, clean."""
    from lightstage.simulate.stage import SimulationOptions, simulate
    out = tmp_path_factory.mktemp("cap") / "small"
    simulate(SimulationOptions(out=out, grid=(16, 8), size=(96, 64)))
    return out
