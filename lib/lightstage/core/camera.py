"""Cameras: OpenCV pinholes (or orthographic projection) in the stage frame.

Conventions (capture spec): ``K`` is 3x3; ``world_to_camera`` is 4x4 with camera x right,
y down, z forward; pixel ``(u, v)`` has its centre at integer coordinates, so a principal point
at ``((W - 1) / 2, (H - 1) / 2)`` is the image centre. With ``projection = "orthographic"``,
``K``'s fx and fy are pixels per metre, every ray runs along the camera's +z and the view
direction is the same for every pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from lightstage.core.sphere import normalize


@dataclass(frozen=True)
class Camera:
    """A calibrated camera: intrinsics ``K``, pose ``camera_from_world`` and image size."""

    name: str
    width: int
    height: int
    K: np.ndarray
    camera_from_world: np.ndarray
    distortion: np.ndarray | None = None
    projection: str = "pinhole"

    def __post_init__(self):
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "camera_from_world",
                           np.asarray(self.camera_from_world, dtype=np.float64).reshape(4, 4))
        if self.distortion is not None:
            d = np.asarray(self.distortion, dtype=np.float64).ravel()
            object.__setattr__(self, "distortion", d if np.any(d) else None)
        if self.projection not in ("pinhole", "orthographic"):
            raise ValueError(f"unknown projection {self.projection!r}")

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def look_at(cls, name: str, eye, target, width: int, height: int, focal_px: float,
                up=(0.0, 1.0, 0.0), projection: str = "pinhole") -> "Camera":
        """A centred camera at ``eye`` looking at ``target`` with +Y (``up``) up in the image."""
        eye = np.asarray(eye, dtype=np.float64)
        forward = normalize(np.asarray(target, dtype=np.float64) - eye)
        right = normalize(np.cross(forward, np.asarray(up, dtype=np.float64)))
        down = np.cross(forward, right)
        camera_from_world = np.eye(4)
        camera_from_world[:3, :3] = np.stack([right, down, forward])
        camera_from_world[:3, 3] = -camera_from_world[:3, :3] @ eye
        K = np.array([[focal_px, 0.0, (width - 1) / 2.0],
                      [0.0, focal_px, (height - 1) / 2.0],
                      [0.0, 0.0, 1.0]])
        return cls(name, int(width), int(height), K, camera_from_world, None, projection)

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        """From a manifest camera entry (``K``, ``world_to_camera``, ...)."""
        return cls(d["name"], int(d["width"]), int(d["height"]), np.asarray(d["K"]),
                   np.asarray(d["world_to_camera"]), d.get("distortion"),
                   d.get("projection", "pinhole"))

    def to_dict(self) -> dict:
        d = {"name": self.name, "width": self.width, "height": self.height,
             "K": self.K.tolist(), "world_to_camera": self.camera_from_world.tolist()}
        if self.distortion is not None:
            d["distortion"] = self.distortion.tolist()
        if self.projection != "pinhole":
            d["projection"] = self.projection
        return d

    # -- frames --------------------------------------------------------------------------------
    @property
    def world_from_camera(self) -> np.ndarray:
        return np.linalg.inv(self.camera_from_world)

    @property
    def centre(self) -> np.ndarray:
        """The camera's position in the stage frame (for orthographic: a point on its axis)."""
        return self.world_from_camera[:3, 3]

    @property
    def forward(self) -> np.ndarray:
        """The camera's +z axis (viewing direction) in the stage frame."""
        return self.camera_from_world[2, :3].copy()

    # -- rays and projection (undistorted pixel grid) ------------------------------------------
    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre coordinates ``(u, v)``, each ``(H, W)``."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        return u, v

    def rays(self, u=None, v=None) -> tuple[np.ndarray, np.ndarray]:
        """World-space ray origins and unit directions through pixels ``(u, v)`` (default: every
        pixel centre), shapes ``u.shape + (3,)``."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        R_wc = self.world_from_camera[:3, :3]
        turn = np.allclose(R_wc.T @ R_wc, np.eye(3), atol=1e-12)
        if u is None and self.projection != "orthographic" and turn:
            # the same in the camera's frame for every pose, and a turn keeps them unit
            directions = _pixel_directions(self.width, self.height, fx, fy, cx, cy) @ R_wc.T
            return np.broadcast_to(self.centre, directions.shape).copy(), directions
        if u is None:
            u, v = self.pixel_grid()
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        if self.projection == "orthographic":
            local = np.stack([(u - cx) / fx, (v - cy) / fy, np.zeros_like(u)], axis=-1)
            origins = local @ R_wc.T + self.centre
            directions = np.broadcast_to(self.forward, origins.shape).copy()
            return origins, directions
        local = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
        directions = normalize(local @ R_wc.T)
        origins = np.broadcast_to(self.centre, directions.shape).copy()
        return origins, directions

    def project(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates ``(u, v)`` and camera depth ``z`` of world points ``(..., 3)``."""
        p = np.asarray(points, dtype=np.float64)
        pc = p @ self.camera_from_world[:3, :3].T + self.camera_from_world[:3, 3]
        z = pc[..., 2]
        if self.projection == "orthographic":
            x, y = pc[..., 0], pc[..., 1]
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                x, y = pc[..., 0] / z, pc[..., 1] / z
        u = self.K[0, 0] * x + self.K[0, 1] * y + self.K[0, 2]
        v = self.K[1, 1] * y + self.K[1, 2]
        return u, v, z

    def view_directions(self, points) -> np.ndarray:
        """Unit vectors from world points ``(..., 3)`` toward the camera (the paper's ``v``)."""
        p = np.asarray(points, dtype=np.float64)
        if self.projection == "orthographic":
            return np.broadcast_to(-self.forward, p.shape).copy()
        return normalize(self.centre - p)


@lru_cache(maxsize=4)
def _pixel_directions(width: int, height: int, fx: float, fy: float, cx: float,
                      cy: float) -> np.ndarray:
    """Unit directions ``(H, W, 3)`` through every pixel centre of a pinhole camera, in its
    own frame (read-only): a moving camera's rays are these turned into the world (a turn
    keeps them unit), so :meth:`Camera.rays` does not remake them at every view."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    local = normalize(np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1))
    local.flags.writeable = False
    return local
