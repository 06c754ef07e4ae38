"""What the camera sees where it does not see the subject: the light stage itself (the
backdrop), directly or through a glass or chrome sphere (the paper's appendix).

**The backdrop.** A pixel that sees no geometry looks out into the light stage. Under light
``i`` it sees the light, and the model is that light ``i`` fills its cell of the sphere of
directions (its grid cell; for a scattered set its restricted Voronoi cell) with the constant
radiance ``1 / dOmega_i``, so that it delivers unit irradiance at normal incidence, the
capture's radiometric convention. This is what eq. 4 takes a light to stand for, so relighting
such a pixel gives exactly the environment's light map ``Lbar_i`` of the cell it looks into:
"a low-resolution version of the lighting environment in the background". The lights are far
brighter than anything they light (``1 / dOmega_i`` is 104 to 2115 on the paper's 64 x 32
grid, against 1/pi for a white patch facing the light), so only an HDR capture (several
exposure passes, ``--exposures``) records them.

**The object** (``SceneDescription.object``): an exact sphere (the icosphere in the Embree
scene only casts shadows and catches first hits), ``chrome`` (a mirror of RGB reflectance
``object_tint``) or ``glass`` (index ``object_eta``, unpolarised Fresnel reflection and
refraction at both surfaces, total internal reflection, Beer-Lambert absorption with RGB
transmittance ``object_tint`` along a diameter). Paths split at every interface, up to
:data:`MAX_DEPTH` interactions; paths whose throughput falls below :data:`MIN_WEIGHT` are
dropped. A path that leaves the scene sees the backdrop in its direction; a path that ends on
the subject adds nothing (light from the subject through the object is not modelled), nor
are caustics (the sphere casts a plain shadow on the subject).

**Pixel footprint.** Each such pixel is sampled by ``optics_samples x optics_samples``
sub-rays on a regular grid (the subject's pixels keep one ray at the centre), so a pixel sees
a small region of the backdrop, as a real pixel does.

The result of tracing is :class:`Escapes`: for every path that leaves, its pixel, direction
and RGB weight. Everything the backdrop can show is then a weighted sum over them: the
light-stage frames (:func:`light_frames`), an environment (:func:`environment_image`) or the
coded stripe patterns of environment matting (:func:`pattern_image`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightstage.capture.matte_region import MatteRegion
from lightstage.core import brdf, sphere
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.simulate.scene import OBJECT, Scene

#: Interactions with the object a path may have (each reflection or refraction counts one).
MAX_DEPTH = 8
#: Paths whose largest RGB throughput falls below this are dropped.
MIN_WEIGHT = 1e-4
#: Rays leave a surface this far (metres) along its normal.
EPSILON = 1e-6


@dataclass
class Escapes:
    """The paths by which a camera's non-subject pixels see out of the scene.

    shape:     ``(H, W)`` of the camera.
    pixels:    ``(M,)`` flat indices of the pixels handled here (not the subject's).
    pixel:     ``(Q,)`` flat pixel index of each escaping path.
    direction: ``(Q, 3)`` unit direction it leaves in (stage frame).
    weight:    ``(Q, 3)`` its RGB throughput, times ``1 / samples^2`` (a pixel's sub-rays
               average).
    """

    shape: tuple[int, int]
    pixels: np.ndarray
    pixel: np.ndarray
    direction: np.ndarray
    weight: np.ndarray

    def mask(self) -> np.ndarray:
        """``(H, W)`` bool: the pixels these paths belong to (object and background)."""
        m = np.zeros(self.shape[0] * self.shape[1], bool)
        m[self.pixels] = True
        return m.reshape(self.shape)

    def accumulate(self, values: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """``sum weight * values`` per pixel, ``(H, W, 3)`` float32; ``values`` is ``(Q,)``,
        ``(Q, 3)`` or, with ``rows`` selecting paths, of that length."""
        H, W = self.shape
        pixel = self.pixel if rows is None else self.pixel[rows]
        weight = self.weight if rows is None else self.weight[rows]
        values = np.asarray(values, dtype=np.float64)
        if values.ndim == 1:
            values = values[:, None]
        out = np.empty((H * W, 3), np.float64)
        for c in range(3):
            out[:, c] = np.bincount(pixel, weight[:, c] * values[:, min(c, values.shape[1] - 1)],
                                    minlength=H * W)
        return out.reshape(H, W, 3).astype(np.float32)


def active(scene: Scene) -> bool:
    """Whether the scene has a backdrop or an object for this module to render."""
    return bool(scene.desc.backdrop or scene.object is not None)


def cell_index(basis: LightBasis, directions: np.ndarray) -> np.ndarray:
    """The light whose cell holds each direction ``(..., 3)``: on a grid the exact
    ``theta x phi`` cell, for a scattered set the nearest light within the cells' bounding
    radius (``-1`` outside every cell)."""
    d = np.asarray(directions, dtype=np.float64)
    if basis.grid is not None:
        n_theta, n_phi = basis.grid
        theta, phi = sphere.angles(d)
        j = np.floor(theta / (sphere.TWO_PI / n_theta)).astype(np.int64) % n_theta
        k = np.clip(np.floor(phi / (np.pi / n_phi)).astype(np.int64), 0, n_phi - 1)
        return k * n_theta + j
    idx = basis.nearest(d)
    cos = np.sum(basis.directions[idx] * d, axis=-1)
    return np.where(cos >= np.cos(basis.cell_radius()), idx, -1)


# --- tracing ---------------------------------------------------------------------------------

def trace_escapes(scene: Scene, camera: Camera, u=None, v=None) -> Escapes:
    """Trace the camera's pixels that do not see the subject (``u, v``: each pixel's
    position, e.g. undistorted ones for a distorting lens; default the pixel centres)."""
    H, W = camera.height, camera.width
    if u is None:
        u, v = camera.pixel_grid()
    u = np.asarray(u, dtype=np.float64).reshape(H * W)
    v = np.asarray(v, dtype=np.float64).reshape(H * W)
    o, d = camera.rays(u, v)
    hits = scene.tracer.intersect(o, d)
    part = scene.part_of_geom[np.maximum(hits.geom, 0)]
    pixels = np.flatnonzero(~hits.valid | (part == OBJECT))
    S = max(1, int(scene.desc.optics_samples))
    offsets = (np.arange(S) + 0.5) / S - 0.5
    du, dv = np.meshgrid(offsets, offsets)
    su = (u[pixels][:, None] + du.ravel()[None]).ravel()
    sv = (v[pixels][:, None] + dv.ravel()[None]).ravel()
    origins, dirs = camera.rays(su, sv)
    owner = np.repeat(pixels, S * S)
    weight = np.full((len(owner), 3), 1.0 / (S * S))
    pixel, direction, w = _trace(scene, origins, dirs, weight, owner)
    return Escapes((H, W), pixels, pixel, direction, w)


def _sphere_t(o, d, center, radius, far: bool) -> np.ndarray:
    """Distance along unit rays to the sphere: the near root (rays from outside; inf on a
    miss or behind) or the far root (rays inside)."""
    oc = o - center
    b = np.sum(oc * d, axis=1)
    disc = b * b - (np.sum(oc * oc, axis=1) - radius * radius)
    root = np.sqrt(np.maximum(disc, 0.0))
    if far:
        return np.maximum(-b + root, 0.0)
    t = -b - root
    return np.where((disc > 0) & (t > EPSILON), t, np.inf)


def refraction(cos_i: np.ndarray, n1: float, n2: float) -> tuple[np.ndarray, np.ndarray]:
    """How light going from index ``n1`` into ``n2`` at incidence ``cos_i`` splits: the
    unpolarised Fresnel reflectance ``F`` (:func:`lightstage.core.brdf.fresnel` at the relative
    index ``n2 / n1``) and ``cos_t`` of the refracted angle (Snell's law); total internal
    reflection gives ``F = 1`` and ``cos_t = 0``."""
    eta = n1 / n2
    sin2_t = eta * eta * np.maximum(0.0, 1.0 - cos_i * cos_i)
    tir = sin2_t >= 1.0
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin2_t))
    F = np.where(tir, 1.0, brdf.fresnel(cos_i, n2 / n1))
    return F, np.where(tir, 0.0, cos_t)


def _trace(scene: Scene, o, d, w, pixel):
    """Follow rays through the object until they leave the scene; returns the escapes."""
    desc = scene.desc
    has_object = scene.object is not None
    center = np.asarray(desc.object_center, dtype=np.float64)
    radius = float(desc.object_radius)
    tint = np.asarray(desc.object_tint, dtype=np.float64)
    eta = float(desc.object_eta)
    inside = np.zeros(len(o), bool)
    out_pixel, out_dir, out_w = [], [], []
    for depth in range(MAX_DEPTH + 1):
        if len(o) == 0:
            break
        new = []  # (origins, dirs, weights, pixels, inside) of the next generation
        # rays outside the object: the subject, the sphere, or out of the scene
        out = np.flatnonzero(~inside)
        if len(out):
            oo, dd = o[out], d[out]
            t_subject = scene.subject_tracer.intersect(oo, dd).t
            t_sphere = _sphere_t(oo, dd, center, radius, far=False) if has_object \
                else np.full(len(out), np.inf)
            leave = np.isinf(t_subject) & np.isinf(t_sphere)
            out_pixel.append(pixel[out[leave]])
            out_dir.append(dd[leave])
            out_w.append(w[out[leave]])
            hit = np.isfinite(t_sphere) & (t_sphere < t_subject)
            if np.any(hit) and depth < MAX_DEPTH:
                k = out[hit]
                p = oo[hit] + dd[hit] * t_sphere[hit][:, None]
                n = (p - center) / radius
                cos_i = np.clip(-np.sum(dd[hit] * n, axis=1), 0.0, 1.0)
                reflected = dd[hit] + 2 * cos_i[:, None] * n
                if desc.object == "chrome":
                    new.append((p + EPSILON * n, reflected, w[k] * tint, pixel[k], False))
                else:
                    F, cos_t = refraction(cos_i, 1.0, eta)
                    r = 1.0 / eta
                    refracted = r * dd[hit] + (r * cos_i - cos_t)[:, None] * n
                    new.append((p + EPSILON * n, reflected, w[k] * F[:, None], pixel[k], False))
                    new.append((p - EPSILON * n, refracted, w[k] * (1 - F)[:, None], pixel[k],
                                True))
        # rays inside the (glass) sphere: to the far side, absorbed on the way, split there
        ins = np.flatnonzero(inside)
        if len(ins) and depth < MAX_DEPTH:
            oo, dd = o[ins], d[ins]
            t = _sphere_t(oo, dd, center, radius, far=True)
            p = oo + dd * t[:, None]
            n = (p - center) / radius                              # outward
            ww = w[ins] * tint[None, :] ** (t[:, None] / (2 * radius))   # Beer-Lambert
            cos_i = np.clip(np.sum(dd * n, axis=1), 0.0, 1.0)
            F, cos_t = refraction(cos_i, eta, 1.0)
            reflected = dd - 2 * cos_i[:, None] * n
            refracted = eta * dd + (cos_t - eta * cos_i)[:, None] * n
            new.append((p - EPSILON * n, reflected, ww * F[:, None], pixel[ins], True))
            escape = F < 1.0
            new.append((p[escape] + EPSILON * n[escape], refracted[escape],
                        ww[escape] * (1 - F[escape])[:, None], pixel[ins[escape]], False))
        if not new:
            break
        o = np.concatenate([g[0] for g in new])
        d = sphere.normalize(np.concatenate([g[1] for g in new]))
        w = np.concatenate([g[2] for g in new])
        pixel = np.concatenate([g[3] for g in new])
        inside = np.concatenate([np.full(len(g[0]), g[4]) for g in new])
        keep = w.max(axis=1) >= MIN_WEIGHT
        o, d, w, pixel, inside = o[keep], d[keep], w[keep], pixel[keep], inside[keep]
    if not out_pixel:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    return (np.concatenate(out_pixel).astype(np.int64), np.concatenate(out_dir),
            np.concatenate(out_w))


# --- what the backdrop shows -----------------------------------------------------------------

def light_frames(esc: Escapes, basis: LightBasis, lights: np.ndarray) -> np.ndarray:
    """The backdrop's part of the frames of ``lights`` (indices), ``(B, H, W, 3)`` float32:
    light ``i`` fills its cell with radiance ``1 / dOmega_i`` (white, unit irradiance)."""
    lights = np.asarray(lights, dtype=np.int64).reshape(-1)
    H, W = esc.shape
    out = np.zeros((len(lights), H, W, 3), np.float32)
    if len(esc.pixel) == 0:
        return out
    cells = cell_index(basis, esc.direction)
    order = np.argsort(cells, kind="stable")
    sorted_cells = cells[order]
    for b, i in enumerate(lights):
        lo, hi = np.searchsorted(sorted_cells, [i, i + 1])
        if hi > lo:
            out[b] = esc.accumulate(np.full(hi - lo, 1.0 / basis.solid_angles[i]),
                                    order[lo:hi])
    return out


def environment_image(esc: Escapes, radiance) -> np.ndarray:
    """The backdrop showing an environment: ``sum weight * radiance(direction)`` per pixel,
    ``(H, W, 3)``; ``radiance`` maps unit directions ``(Q, 3)`` to RGB ``(Q, 3)``."""
    if len(esc.pixel) == 0:
        return np.zeros(esc.shape + (3,), np.float32)
    return esc.accumulate(radiance(esc.direction))


# --- coded backdrop patterns (environment matting, Zongker et al. 1999) ----------------------

def gray_stripes(coordinate: np.ndarray, bits: int, bit: int) -> np.ndarray:
    """Stripe pattern ``bit`` (0 = the coarsest) of a ``bits``-bit reflected Gray code over a
    backdrop coordinate in ``[0, 1)``: 1 where that bit of ``gray(floor(x 2^bits))`` is set."""
    cell = np.clip(np.floor(coordinate * (1 << bits)).astype(np.int64), 0, (1 << bits) - 1)
    gray = cell ^ (cell >> 1)
    return ((gray >> (bits - 1 - bit)) & 1).astype(np.float64)


def matte_patterns(bits: tuple[int, int]) -> list[tuple[str, str, int]]:
    """The patterns of a matting capture, as ``(name, axis, bit)``: ``black`` (the backdrop
    off), ``white`` (all on), then ``x00.. `` and ``y00..``, coarsest first."""
    out = [("black", "", 0), ("white", "", 0)]
    out += [(f"x{b:02d}", "x", b) for b in range(bits[0])]
    out += [(f"y{b:02d}", "y", b) for b in range(bits[1])]
    return out


def pattern_image(esc: Escapes, region: MatteRegion, bits: tuple[int, int], axis: str,
                  bit: int, level: float = 1.0) -> np.ndarray:
    """The camera's image when the region shows one pattern (radiance ``level`` where it is
    on) and every light of the stage is off, ``(H, W, 3)``. ``axis`` is ``"x"``, ``"y"``, or
    ``""`` with ``bit`` 0 for black and 1 for white."""
    x, y, inside = region.coordinates(esc.direction)
    if axis == "x":
        value = gray_stripes(x, bits[0], bit)
    elif axis == "y":
        value = gray_stripes(y, bits[1], bit)
    else:
        value = np.full(len(x), float(bit))
    return esc.accumulate(level * value * inside)
