"""UsdGeomCamera <-> OpenCV pinhole, exactly, pixel centres included.

USD's film back spans ``[offset - aperture / 2, offset + aperture / 2]`` across the image
(horizontally left to right, vertically bottom to top) at distance ``focalLength`` in the same
lens units, the camera looking down its -Z with +Y up. OpenCV's pixel ``(u, v)`` has its centre
at integer coordinates, looking down +Z with y down. Equating the two at pixel centres::

    fx = W f / h_ap          cx = (W - 1) / 2 - W h_off / h_ap
    fy = H f / v_ap          cy = (H - 1) / 2 + H v_off / v_ap

and ``camera_from_world (OpenCV) = diag(1, -1, -1) camera_from_world (USD)``. Only ratios of
lens units matter; written cameras use millimetre-like units (``focalLength = 50``).

When the render resolution's aspect differs from the apertures', the aperture is conformed
like UsdRender's default ``expandAperture`` policy: the smaller side grows to the image aspect.
"""

from __future__ import annotations

import numpy as np

from lightstage.core.camera import Camera
from lightstage.core.errors import LightstageError

FLIP = np.diag([1.0, -1.0, -1.0, 1.0])   # OpenCV camera axes from USD camera axes


def intrinsics(focal, h_ap, v_ap, h_off, v_off, width, height, conform=True) -> np.ndarray:
    """OpenCV ``K`` of a USD camera rendered at ``width x height``."""
    if conform and h_ap > 0 and v_ap > 0:
        image_aspect = width / height
        if h_ap / v_ap < image_aspect:
            h_ap = v_ap * image_aspect
        else:
            v_ap = h_ap / image_aspect
    fx = width * focal / h_ap
    fy = height * focal / v_ap
    cx = (width - 1) / 2.0 - width * h_off / h_ap
    cy = (height - 1) / 2.0 + height * v_off / v_ap
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def camera_from_usd(prim, time, width: int, height: int, stage_from_usd: np.ndarray,
                    name: str | None = None) -> Camera:
    """The OpenCV camera of a UsdGeomCamera prim at ``time`` for a ``width x height`` image.

    stage_from_usd: 4x4 taking the USD stage's world coordinates to ours (metres, +Y up)."""
    from pxr import UsdGeom
    cam = UsdGeom.Camera(prim)
    g = cam.GetCamera(time)
    if g.projection != g.Perspective:
        raise NotImplementedError("orthographic USD cameras are not supported")
    _check_camera(prim, g)
    K = intrinsics(g.focalLength, g.horizontalAperture, g.verticalAperture,
                   g.horizontalApertureOffset, g.verticalApertureOffset, width, height)
    world_from_camera_usd = np.array(g.transform, dtype=np.float64).T   # Gf is row-vector
    world_from_camera = stage_from_usd @ world_from_camera_usd
    # remove the unit scale of stage_from_usd from the rotation part (rigid camera)
    R = world_from_camera[:3, :3]
    scale = np.cbrt(abs(np.linalg.det(R)))
    world_from_camera[:3, :3] = R / scale
    camera_from_world = FLIP @ np.linalg.inv(world_from_camera)
    return Camera(name or prim.GetName(), width, height, K, camera_from_world)


def _check_camera(prim, g) -> None:
    """A camera whose numbers cannot make an image is an error naming the prim and the
    attribute: a non-finite transform, a focal length or aperture that is not positive, a
    clipping range that is not ``0 < near < far``."""
    where = prim.GetStage().GetRootLayer().identifier
    transform = np.array(g.transform, dtype=np.float64)
    if not np.isfinite(transform).all():
        raise LightstageError(where, f"camera {prim.GetPath()}: its transform is not finite")
    for name, value in (("focalLength", g.focalLength),
                        ("horizontalAperture", g.horizontalAperture),
                        ("verticalAperture", g.verticalAperture)):
        if not (np.isfinite(value) and value > 0):
            raise LightstageError(where, f"camera {prim.GetPath()}: {name} is {value}; it must "
                                  "be positive (focal length and aperture in tenths of a scene "
                                  "unit)")
    near, far = g.clippingRange.min, g.clippingRange.max
    if not (np.isfinite(near) and near > 0 and near < far):
        raise LightstageError(where, f"camera {prim.GetPath()}: clippingRange ({near}, {far}) "
                              "must be 0 < near < far")


def define_camera(stage, path: str, camera: Camera, usd_from_stage: np.ndarray | None = None,
                  time=None, focal: float = 50.0):
    """Author (or update) a UsdGeomCamera reproducing ``camera`` exactly (square pixels); with
    ``time`` the transform is written as a time sample."""
    from pxr import Gf, Usd, UsdGeom
    K = camera.K
    W, H = camera.width, camera.height
    h_ap = W * focal / K[0, 0]
    v_ap = H * focal / K[1, 1]
    h_off = ((W - 1) / 2.0 - K[0, 2]) * h_ap / W
    v_off = (K[1, 2] - (H - 1) / 2.0) * v_ap / H
    cam = UsdGeom.Camera.Define(stage, path)
    t = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
    cam.CreateFocalLengthAttr().Set(float(focal))
    cam.CreateHorizontalApertureAttr().Set(float(h_ap))
    cam.CreateVerticalApertureAttr().Set(float(v_ap))
    cam.CreateHorizontalApertureOffsetAttr().Set(float(h_off))
    cam.CreateVerticalApertureOffsetAttr().Set(float(v_off))
    cam.CreateClippingRangeAttr().Set(Gf.Vec2f(0.01, 1000.0))
    world_from_camera = np.linalg.inv(FLIP @ camera.camera_from_world)
    if usd_from_stage is not None:
        world_from_camera = usd_from_stage @ world_from_camera
    xf = UsdGeom.Xformable(cam)
    ops = xf.GetOrderedXformOps()
    op = ops[0] if ops else xf.AddTransformOp()
    op.Set(Gf.Matrix4d(world_from_camera.T.tolist()), t)
    return cam
