"""Spatially varying reflectance of the virtual subject: skin on the head, cloth on the torso.

Skin follows the paper's model (section 4.1): a Lambertian diffuse lobe of albedo ``rho_d``
whose chromaticity ramps with eqs. 6-7 (``alpha0``, ``alpha1``), plus a Torrance-Sparrow
specular lobe in the light's colour (Beckmann roughness ``m``, intensity ``rho_s``, unpolarised
Fresnel for the index ``eta``). The maps are smooth procedural functions of the surface point
(seeded Fourier noise plus facial regions: an oily T-zone, redder cheeks and lips), so they are
defined everywhere on any mesh and need no texture.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from lightstage.core import brdf, skin
from lightstage.core.sphere import normalize

#: Every point's diffuse plus specular directional albedo stays below this (energy).
ENERGY_LIMIT = 0.97


@dataclass
class SurfaceMaterial:
    """Reflectance parameters at ``P`` surface points."""

    albedo: np.ndarray          # (P, 3) diffuse albedo rho_d (linear RGB, white light)
    alpha0: np.ndarray          # (P,) eq. 7
    alpha1: np.ndarray          # (P,) eq. 7
    roughness: np.ndarray       # (P,) Beckmann m
    specular: np.ndarray        # (P,) specular intensity rho_s
    eta: float = brdf.SKIN_ETA

    def __len__(self):
        return len(self.albedo)

    @staticmethod
    def concatenate(parts: list["SurfaceMaterial"]) -> "SurfaceMaterial":
        return SurfaceMaterial(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                                 ("albedo", "alpha0", "alpha1", "roughness", "specular")),
                               eta=parts[0].eta)

    def take(self, index) -> "SurfaceMaterial":
        return SurfaceMaterial(self.albedo[index], self.alpha0[index], self.alpha1[index],
                               self.roughness[index], self.specular[index], self.eta)


class FourierNoise:
    """Smooth band-limited noise in 3D: a seeded sum of cosines, values roughly in [-1, 1]."""

    def __init__(self, rng: np.random.Generator, frequency: float, octaves: int = 24):
        self.k = rng.normal(size=(octaves, 3)) * frequency * 2 * np.pi
        self.phase = rng.uniform(0, 2 * np.pi, size=octaves)
        self.scale = np.sqrt(2.0 / octaves)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return np.clip(self.scale * np.cos(p @ self.k.T + self.phase).sum(axis=-1), -1.5, 1.5)


def _bump(p, centre, radii):
    d = (p - np.asarray(centre)) / np.asarray(radii)
    return np.exp(-0.5 * np.sum(d * d, axis=-1))


@dataclass
class SkinMaterial:
    """The default skin. Regions are placed for a head centred at the origin facing +Z (the
    stage convention); on other meshes they fall where they fall, which is harmless."""

    seed: int = 0
    base_albedo: tuple = (0.56, 0.37, 0.29)
    eta: float = brdf.SKIN_ETA
    overrides: dict = field(default_factory=dict)
    _noise: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        for name, freq in (("albedo", 18.0), ("tone", 6.0), ("rough", 14.0), ("spec", 10.0),
                           ("a0", 9.0), ("a1", 7.0), ("freckle", 60.0)):
            self._noise[name] = FourierNoise(rng, freq)

    def evaluate(self, p: np.ndarray) -> SurfaceMaterial:
        n = self._noise
        p = np.asarray(p, dtype=np.float64)
        tzone = np.maximum(_bump(p, (0, 0.055, 0.07), (0.05, 0.025, 0.04)),     # forehead
                           _bump(p, (0, 0.0, 0.1), (0.012, 0.04, 0.03)))         # nose
        cheeks = (_bump(p, (0.045, -0.02, 0.065), (0.022, 0.02, 0.03))
                  + _bump(p, (-0.045, -0.02, 0.065), (0.022, 0.02, 0.03)))
        lips = _bump(p, (0, -0.05, 0.085), (0.022, 0.008, 0.02))
        base = np.asarray(self.base_albedo)
        tone = 1.0 + 0.10 * n["tone"](p) + 0.06 * n["albedo"](p) - 0.04 * np.maximum(n["freckle"](p), 0)
        albedo = base * tone[:, None]
        redden = np.clip(0.6 * cheeks + 0.9 * lips, 0, 1)[:, None]
        albedo = albedo * (1 - redden) + redden * np.array([0.55, 0.27, 0.24]) * tone[:, None]
        roughness = np.clip(0.34 + 0.05 * n["rough"](p) - 0.09 * tzone + 0.05 * cheeks, 0.18, 0.5)
        specular = np.clip(0.55 + 0.12 * n["spec"](p) + 0.35 * tzone - 0.15 * lips, 0.2, 1.0)
        alpha0 = np.clip(0.0 + 0.04 * n["a0"](p), -0.08, 0.08)
        alpha1 = np.clip(-0.35 + 0.12 * n["a1"](p) - 0.1 * cheeks, -0.6, -0.1)
        mat = SurfaceMaterial(albedo, alpha0, alpha1, roughness, specular, self.eta)
        for key, value in self.overrides.items():
            setattr(mat, key, np.broadcast_to(np.asarray(value, dtype=np.float64),
                                              getattr(mat, key).shape).copy())
        return limit_energy(mat) if "specular" not in self.overrides else mat


@dataclass
class ClothMaterial:
    """A matte, grey-to-white or coloured cloth: Lambertian, no specular, no chroma ramp."""

    albedo: tuple = (0.35, 0.35, 0.35)

    def evaluate(self, p: np.ndarray) -> SurfaceMaterial:
        P = len(p)
        return SurfaceMaterial(np.broadcast_to(np.asarray(self.albedo, float), (P, 3)).copy(),
                               np.zeros(P), np.zeros(P), np.full(P, 0.5), np.zeros(P))


# --- energy --------------------------------------------------------------------------------

@lru_cache(maxsize=8)
def _specular_albedo_table(eta: float) -> tuple[np.ndarray, np.ndarray]:
    """Largest directional albedo of the specular lobe (``rho_s = 1``) over incidence angles,
    tabulated against Beckmann ``m`` by integrating over the hemisphere."""
    ms = np.linspace(0.05, 0.8, 31)
    nt, npsi = 120, 160
    t = (np.arange(nt) + 0.5) / nt * (np.pi / 2)
    ps = (np.arange(npsi) + 0.5) / npsi * (2 * np.pi)
    T, PS = np.meshgrid(t, ps, indexing="ij")
    L = np.stack([np.sin(T) * np.cos(PS), np.sin(T) * np.sin(PS), np.cos(T)], axis=-1)
    dA = np.sin(T) * (np.pi / 2 / nt) * (2 * np.pi / npsi)
    nrm = np.array([0.0, 0.0, 1.0])
    best = np.zeros(len(ms))
    for a in np.radians([0, 30, 50, 65, 75, 82, 86, 88, 89.5]):
        v = np.array([np.sin(a), 0.0, np.cos(a)])
        for k, m in enumerate(ms):
            alb = np.sum(brdf.specular_radiance(nrm, v, L, m, 1.0, eta) * dA)
            best[k] = max(best[k], alb)
    return ms, best * 1.02  # margin for the quadrature


def specular_albedo_bound(m: np.ndarray, eta: float) -> np.ndarray:
    ms, best = _specular_albedo_table(float(eta))
    return np.interp(m, ms, best)


def diffuse_albedo_bound(mat: SurfaceMaterial) -> np.ndarray:
    """Largest channel of the ramped diffuse albedo over all ``cos_i cos_r`` in [0, 1]."""
    norm = np.linalg.norm(mat.albedo, axis=-1)
    d0 = normalize(mat.albedo)
    worst = np.zeros(len(mat))
    for c in np.linspace(0, 1, 11):
        f = skin.ramp_f(mat.alpha0, mat.alpha1, c, 1.0)
        chroma = skin.diffuse_chromaticity(d0, f)
        worst = np.maximum(worst, (chroma * norm[:, None]).max(axis=-1))
    return worst


def limit_energy(mat: SurfaceMaterial) -> SurfaceMaterial:
    """Scale ``rho_s`` down where diffuse plus specular could reflect more than
    :data:`ENERGY_LIMIT` of the incident light."""
    room = np.maximum(ENERGY_LIMIT - diffuse_albedo_bound(mat), 0.0)
    cap = room / specular_albedo_bound(mat.roughness, mat.eta)
    mat.specular = np.minimum(mat.specular, cap)
    return mat
