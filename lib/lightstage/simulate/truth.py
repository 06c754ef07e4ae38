"""Ground truth from the simulator, for any camera: maps, light-basis renders and renders that
integrate an environment image directly.

:func:`render_environment` is independent of any light basis and of the relighting code: it
draws many directions from the environment image itself (importance sampled by radiance times
pixel solid angle, with a uniform share so dark regions are still sampled), weights each by
radiance over probability, and shades them with visibility. Diffuse and specular parts are
returned separately.

:func:`render_frames` gives the ideal (noise-free, unclipped, white-light) frames of any
lights, backdrop and object included; :func:`render_optics` the backdrop and the object under
an environment (or any radiance function of direction), traced at the object's full detail.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightstage.core import brdf, colour, sphere
from lightstage.core.camera import Camera
from lightstage.core.frame import frame_from_z
from lightstage.core.log import progress
from lightstage.simulate import optics
from lightstage.simulate.render import SurfaceSample, sample_camera, shade, visibility
from lightstage.simulate.scene import HEAD, Scene

#: Lights (or environment samples) shaded at once; bounds memory at (pixels, batch, 3).
BATCH = 64


@dataclass
class Render:
    """A render split into its diffuse and specular parts, each ``(H, W, 3)`` float32."""

    diffuse: np.ndarray
    specular: np.ndarray

    @property
    def total(self) -> np.ndarray:
        return self.diffuse + self.specular


def render_weighted(scene: Scene, sample: SurfaceSample, directions: np.ndarray,
                    weights: np.ndarray, desc: str = "render") -> Render:
    """``sum_k shade(directions_k) * weights_k`` per channel: directions ``(K, 3)``, RGB
    weights ``(K, 3)`` (radiance times solid angle)."""
    directions = np.asarray(directions, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64).reshape(len(directions), -1)
    if weights.shape[1] == 1:
        weights = np.repeat(weights, 3, axis=1)
    diffuse = np.zeros((len(sample), 3))
    specular = np.zeros((len(sample), 3))
    keep = np.flatnonzero(np.any(weights != 0, axis=1))
    for start in progress(range(0, len(keep), BATCH), desc=desc, unit="batch"):
        idx = keep[start:start + BATCH]
        d, s = shade(scene, sample, directions[idx])
        diffuse += np.einsum("pbc,bc->pc", d, weights[idx])
        specular += np.einsum("pbc,bc->pc", s, weights[idx])
    return Render(sample.to_image(diffuse), sample.to_image(specular))


def render_frames(scene: Scene, camera: Camera, basis, lights) -> np.ndarray:
    """The ideal frames ``(B, H, W, 3)`` float32 of ``lights`` (indices into ``basis``): the
    subject under each light of unit irradiance, white, plus what the backdrop and the object
    show (:mod:`.optics`): what a capture's frames hold before any sensor clips them."""
    lights = np.asarray(lights, dtype=np.int64).reshape(-1)
    sample = sample_camera(scene, camera)
    out = np.zeros((len(lights), camera.height, camera.width, 3), np.float32)
    esc = optics.trace_escapes(scene, camera) if optics.active(scene) else None
    for start in range(0, len(lights), BATCH):
        idx = lights[start:start + BATCH]
        d, s = shade(scene, sample, basis.directions[idx])
        for b in range(len(idx)):
            out[start + b] = sample.to_image(d[:, b] + s[:, b])
        if esc is not None:
            out[start:start + len(idx)] += optics.light_frames(esc, basis, idx)
    return out


def render_optics(scene: Scene, camera: Camera, radiance) -> np.ndarray:
    """The pixels that do not see the subject, ``(H, W, 3)``, when the backdrop shows
    ``radiance``: a function from unit directions ``(Q, 3)`` to RGB ``(Q, 3)`` (e.g. a
    lat-long lookup); zero on the subject's pixels."""
    return optics.environment_image(optics.trace_escapes(scene, camera), radiance)


def render_basis(scene: Scene, sample: SurfaceSample, basis, light_map: np.ndarray) -> Render:
    """Light-basis truth: the noise-free, artifact-free frames of ``basis`` summed with eq. 4's
    weights ``light_map (n, 3) * dOmega`` (light_map is each cell's mean radiance)."""
    w = np.asarray(light_map, dtype=np.float64).reshape(len(basis), -1) * basis.solid_angles[:, None]
    return render_weighted(scene, sample, basis.directions, w, "basis truth")


def environment_samples(env: np.ndarray, n: int, seed: int = 0, uniform_share: float = 0.2
                        ) -> tuple[np.ndarray, np.ndarray]:
    """``n`` directions drawn from a lat-long radiance image ``(h, w, 3)`` and their RGB
    weights ``L / (n pdf)``, so that ``sum_k f(w_k) weight_k`` estimates ``int f L dw``.

    The image is treated as constant over each pixel. Pixels are chosen by stratified
    (systematic) sampling of ``(1 - uniform_share) * lum * dOmega / sum + uniform_share *
    dOmega / 4pi``; the direction is uniform in solid angle within the pixel."""
    env = np.asarray(env, dtype=np.float64)
    h, w = env.shape[:2]
    pixel_sa = np.repeat(sphere.latlong_solid_angles(w, h)[:, None], w, axis=1)
    lum = np.maximum(env @ colour.LUMINANCE, 0.0)
    p_imp = lum * pixel_sa
    total = p_imp.sum()
    p = uniform_share * pixel_sa / pixel_sa.sum()
    p = p + (1 - uniform_share) * (p_imp / total if total > 0 else pixel_sa / pixel_sa.sum())
    cdf = np.cumsum(p.ravel())
    cdf /= cdf[-1]
    rng = np.random.default_rng(seed)
    u = (np.arange(n) + rng.uniform(size=n)) / n
    flat = np.minimum(np.searchsorted(cdf, u, side="right"), h * w - 1)
    row, col = np.divmod(flat, w)
    # uniform within the pixel in (theta, cos phi)
    j1, j2 = rng.uniform(size=n), rng.uniform(size=n)
    uu = (col + j1) / w
    cos_top, cos_bottom = np.cos(np.pi * row / h), np.cos(np.pi * (row + 1) / h)
    cos_phi = cos_top + (cos_bottom - cos_top) * j2
    theta = 2 * np.pi * (0.5 - uu)
    sin_phi = np.sqrt(np.clip(1 - cos_phi ** 2, 0, 1))
    dirs = np.stack([sin_phi * np.sin(theta), cos_phi, sin_phi * np.cos(theta)], axis=-1)
    weights = env[row, col] * pixel_sa[row, col][:, None] / (n * p.ravel()[flat][:, None])
    return dirs, weights


def render_environment(scene: Scene, camera: Camera | SurfaceSample, env: np.ndarray,
                       samples: int = 16384, seed: int = 0) -> Render:
    """Direct integration of a lat-long radiance image ``env (h, w, 3)`` (stage-frame
    orientation, already rotated and exposed as wanted) from any camera."""
    sample = camera if isinstance(camera, SurfaceSample) else sample_camera(scene, camera)
    dirs, weights = environment_samples(env, samples, seed)
    return render_weighted(scene, sample, dirs, weights, "environment truth")


def specular_energy(scene: Scene, sample: SurfaceSample, samples: int = 256) -> np.ndarray:
    """Specular part of each point's radiance under a uniform environment of radiance 1:
    ``int rho_s D G F / (4 n.v) V dw_i``, importance sampled from the Beckmann lobe
    (``h ~ D (n.h)``, ``l = reflect(v, h)``), with visibility."""
    mat = sample.material
    P = len(sample)
    out = np.zeros(P)
    g = int(np.sqrt(samples))
    u1, u2 = np.meshgrid((np.arange(g) + 0.5) / g, (np.arange(g) + 0.5) / g)
    u1, u2 = u1.ravel(), u2.ravel()
    n = sample.normals
    v = sample.views
    t1, t2, _ = frame_from_z(n)
    m = np.maximum(mat.roughness, 1e-3)
    for k in range(len(u1)):
        tan2 = -(m ** 2) * np.log(1.0 - u1[k])          # Beckmann: tan^2 theta_h
        cos_h = 1.0 / np.sqrt(1.0 + tan2)
        sin_h = np.sqrt(1.0 - cos_h ** 2)
        psi = 2 * np.pi * u2[k]
        h = (sin_h * np.cos(psi))[:, None] * t1 + (sin_h * np.sin(psi))[:, None] * t2 + cos_h[:, None] * n
        v_dot_h = np.sum(v * h, axis=1)
        l = 2 * v_dot_h[:, None] * h - v
        n_dot_l = np.sum(n * l, axis=1)
        n_dot_v = np.clip(np.sum(n * v, axis=1), 1e-4, 1)
        ok = (v_dot_h > 0) & (n_dot_l > 0) & (np.sum(sample.geom_normals * l, axis=1) > -1e-3)
        G = brdf.vgroove_g(cos_h, n_dot_v, n_dot_l, v_dot_h)
        F = brdf.fresnel(v_dot_h, mat.eta)
        # f cos / pdf with pdf(l) = D (n.h) / (4 v.h)
        value = mat.specular * G * F * v_dot_h / (n_dot_v * cos_h)
        if np.any(ok):
            idx = np.flatnonzero(ok)
            blocked = scene.tracer.occluded(sample.points[idx] + 2e-4 * sample.geom_normals[idx],
                                            l[idx])
            value_ok = np.zeros(P)
            value_ok[idx[~blocked]] = value[idx[~blocked]]
            out += value_ok
    return out / len(u1)


def truth_maps(scene: Scene, sample: SurfaceSample) -> dict[str, np.ndarray]:
    """The maps the simulator writes to ``truth/<camera>/``, each ``(H, W[, C])``."""
    mat = sample.material
    head = (sample.part == HEAD).astype(np.float32)
    return {
        "normal": sample.to_image(sample.normals),
        "albedo": sample.to_image(mat.albedo),
        "specular": sample.to_image(mat.specular),
        "roughness": sample.to_image(mat.roughness),
        "alpha0": sample.to_image(mat.alpha0),
        "alpha1": sample.to_image(mat.alpha1),
        "specular_energy": sample.to_image(specular_energy(scene, sample)),
        "mask": sample.to_image(head),
        "subject_mask": sample.to_image(np.ones(len(sample), np.float32)),
        "depth": sample.to_image(sample.depth),
    }


__all__ = ["Render", "render_weighted", "render_basis", "render_environment", "render_frames",
           "render_optics",
           "environment_samples", "specular_energy", "truth_maps", "visibility"]
