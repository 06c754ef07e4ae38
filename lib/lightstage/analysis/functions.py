"""The analysis of reflectance functions (paper sections 4.2 and 4.4), batched.

:func:`analyze_functions` takes ``P`` reflectance functions over the lights of a basis and
returns, per function, the surface normal, diffuse albedo, chromaticity ramp, specular
energy, specular normal, an approximate roughness, the shadow map and the specular part of
every light (:class:`AnalysisResult`). The steps, as in the paper:

1. **Shadow map** (4.4, :mod:`.shadow`): brightness thresholding of each function; the rest of
   the analysis runs on the function modulated by it (shadowed and invalid lights carry no
   weight and get no specular part).
2. **Uniform separation** (4.2, :mod:`.separation`): ``d0`` from the median red/green and
   green/blue ratios of mid-bright values; ``R = a_d d0 + a_s s + a_e e``, ``S = max(a_s, 0) s``,
   ``D = R - S``.
3. **Lambertian lobe** (:mod:`.lobe`): coarse-to-fine direct search over normals on ``|D|``
   (eq. 6's ramp changes the colour of ``D``, not its length) with the albedo in closed form
   for each candidate, finished by closed-form Gauss-Newton steps: the normal.
4. **Chromaticity ramp** (:mod:`.ramp`): ``alpha0, alpha1`` of eq. 7 fitted to the observed
   chromaticities of the unseparated function, the values near the mirror direction (known
   from the view and the normal) down-weighted through a Torrance-Sparrow lobe fitted to the
   current specular part. The separation is redone with eq. 6's ramp as ``d`` per value, which
   gives a better ``D``, normal and lobe, hence a better ramp: :attr:`AnalysisOptions.
   ramp_passes` passes on a subset of the lights, then ``alpha0``'s stage (see :mod:`.ramp`:
   the data fix it only weakly), then the final separation on every light and the normal
   recomputed from the final ``D``.
5. **Specular** (:mod:`.specular`): energy, peak direction and specular normal, roughness.

Where the diffuse colour is within :attr:`AnalysisOptions.grey_angle` of the light's colour,
colour-space separation cannot tell the parts apart: a robust brightness-based Lambertian fit
(:func:`.lobe.robust_fit`) gives the normal and albedo, the specular part is what exceeds the
fitted lobe, and ``alpha0 = alpha1 = 0`` (method :data:`METHOD_GREY`, logged once per call).

The per-sample loops have two implementations (``AnalysisOptions.backend``): compiled
(:mod:`.kernels`, the default) and numpy (the reference).

Radiometry follows the capture convention: values are radiance under unit irradiance from
each light, white light (``s = (1, 1, 1) / sqrt(3)``) unless ``light_color`` says otherwise;
a white Lambertian patch facing a light reads ``1 / pi``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lightstage.core import brdf, skin
from lightstage.core.basis import LightBasis
from lightstage.core.colour import LUMINANCE, luminance
from lightstage.core.log import get_logger
from lightstage.core.sphere import normalize
from lightstage.analysis import kernels, lobe, ramp, separation, shadow, specular

log = get_logger(__name__)

#: ``method`` codes.
METHOD_COLOUR = 0   #: colour-space separation with the fitted chromaticity ramp
METHOD_GREY = 1     #: grey fallback: robust brightness-based fit (diffuse colour ~ light colour)
METHOD_UNLIT = 2    #: fewer than ``min_lit`` lit lights: normal and albedo are guesses
METHOD_POLARIZED = 3  #: separated by polarised passes (cross / parallel), not by colour
#: The normal standard error (degrees) at which the confidence is 1/e.
CONFIDENCE_SCALE_DEG = 1.0
METHOD_NAMES = {METHOD_COLOUR: "colour", METHOD_GREY: "grey", METHOD_UNLIT: "unlit",
                METHOD_POLARIZED: "polarized"}


@dataclass
class AnalysisOptions:
    """Settings of :func:`analyze_functions`; the defaults suit skin on 10 to 2048+ lights."""

    #: shadow map (4.4, :mod:`.shadow`): a light is lit where the function's luminance exceeds
    #: ``shadow_tau`` times the ``shadow_percentile`` of its values above ``shadow_epsilon``
    #: times its largest (and above 4 noise standard deviations)
    shadow_tau: float = 0.1
    shadow_percentile: float = 75.0
    shadow_epsilon: float = 1e-3
    #: colour-space separation needs ``d0`` at least this far (degrees) from the light's colour;
    #: closer functions get the grey fallback, with this many extra passes of (robust fit,
    #: fitted specular lobe taken off)
    grey_angle: float = 2.0
    grey_passes: int = 1
    #: functions with fewer lit lights get METHOD_UNLIT (normal: the best guess, confidence 0)
    min_lit: int = 3
    #: Lambertian direct search (:mod:`.lobe`): coarse candidate normals, lights used at the
    #: coarse level, refinement steps (degrees, 8 neighbours each), closed-form steps
    candidates: int = 256
    search_lights: int = 512
    steps_deg: tuple = (6.0, 3.0, 1.5)
    polish_iterations: int = 3
    #: chromaticity ramp (:mod:`.ramp`): lights it is fitted on (a fixed random subset of the
    #: valid lights), passes of (ramp, separation, normal, lobe) on them (each pass improves
    #: the next; 2 passes are ~1.25 times faster, alpha0 then no better than 0), the
    #: specular-to-value ratio at which a value's weight halves
    ramp_lights: int = 512
    ramp_passes: int = 4
    ramp_specular_ratio: float = 1e-4
    ramp_min_values: int = 40
    #: alpha0's stage (:func:`.ramp.fit_gauge`): on, the values used (fitted lobe, widened by
    #: the margin, below this ratio of the value), the prior's width, the effective samples
    #: needed
    gauge: bool = True
    gauge_specular_ratio: float = 1e-7
    gauge_roughness_margin: float = 1.25
    alpha0_prior: float = 0.05
    gauge_min_samples: float = 10.0
    #: the weak prior (mean, sigma) on alpha1, on the chi-square scale of the fit (it matters
    #: only where noise leaves the ramp's slope undetermined; :func:`.ramp.fit_slope`)
    alpha1_prior: tuple = (-0.25, 0.35)
    #: the final specular part is max(a_s - k sigma, 0) with sigma the function's noise in a_s
    #: from its light-to-light scatter (~0 for noise-free data: the paper's max(a_s, 0);
    #: :func:`.separation.separate`)
    specular_noise_k: float = 2.0
    #: passes of Tukey-reweighted refits of the final Lambertian lobe (0: none): lights the lobe
    #: cannot explain (an undetected occluder, a glare in front of the surface) drop out
    robust_passes: int = 2
    #: add the fitted lobe's specular energy at invalid lights (a dead light under the peak)
    fill_invalid_energy: bool = True
    #: functions per call of analyze_functions in analyze_tile
    batch: int = 1024
    #: seed of the fixed light subsets
    seed: int = 0
    #: "numba" (compiled loops, :mod:`.kernels`) or "numpy" (the reference implementation)
    backend: str = "numba"


@dataclass
class AnalysisResult:
    """Per-function results of :func:`analyze_functions` (``P`` functions, ``n`` lights).

    Attributes
    ----------
    normal : (P, 3) unit surface normal (stage frame), from the Lambertian lobe of ``D``.
    albedo : (P, 3) diffuse albedo ``rho_d``: the diffuse part is about
        ``albedo / pi * max(n . l, 0)``, its colour ramped by eq. 6 (``albedo`` is the colour at
        ``f = 0``, i.e. ``|rho_d| d0``).
    alpha0, alpha1 : (P,) the chromaticity ramp of eq. 7.
    d0 : (P, 3) the ramp's base chromaticity (unit RGB).
    specular_energy : (P,) the specular part of the pixel under a uniform environment of
        radiance 1 (fig. 14(d)): the luminance of ``sum_i S_i s dOmega_i`` over the lights
        (``S_i`` the ``specular`` coefficients; invalid lights filled from the fitted lobe). For
        white light that is ``sum_i S_i dOmega_i / sqrt(3)``, the value of each channel.
    specular_normal : (P, 3) ``normalize(l_peak + v)`` (fig. 12(c)); the normal where there is
        no specular peak.
    roughness : (P,) approximate Beckmann ``m`` of the specular lobe.
    specular_intensity : (P,) the fitted lobe's ``rho_s`` (Torrance-Sparrow scale of
        :func:`lightstage.core.brdf.specular_radiance`, per channel like ``specular_energy``).
    shadow : (P, n) bool, the shadow map: True where the light is valid and lit.
    specular : (P, n) float32 >= 0, ``S``: the specular part's coefficient along the unit light
        chromaticity ``s``, so the specular RGB is ``specular[..., None] * s`` and the diffuse
        part is ``D = R - specular[..., None] * s`` (0 at shadowed and invalid lights).
    confidence : (P,) in [0, 1]: ``exp(-sigma / 1 degree)`` with ``sigma`` the normal's
        uncertainty from its lobe fit: the standard error from the residual and the fit's
        geometry (:func:`.lobe.normal_uncertainty`) and, in quadrature, the shift an error
        common to all its lights would cause, as large as the function shows it
        (:func:`.lobe.offset_shift`); see :func:`confidence`. 0 for METHOD_UNLIT.
    method : (P,) uint8, :data:`METHOD_COLOUR`, :data:`METHOD_GREY` or :data:`METHOD_UNLIT`.
    light_chromaticity : (3,) the unit ``s`` used.
    """

    normal: np.ndarray
    albedo: np.ndarray
    alpha0: np.ndarray
    alpha1: np.ndarray
    d0: np.ndarray
    specular_energy: np.ndarray
    specular_normal: np.ndarray
    roughness: np.ndarray
    specular_intensity: np.ndarray
    shadow: np.ndarray
    specular: np.ndarray
    confidence: np.ndarray
    method: np.ndarray
    light_chromaticity: np.ndarray = field(default_factory=lambda: skin.WHITE.copy())

    def __len__(self) -> int:
        return len(self.normal)

    def specular_rgb(self) -> np.ndarray:
        """The specular part ``S (P, n, 3)`` float32: ``specular[..., None] * s``."""
        return self.specular[..., None] * self.light_chromaticity.astype(np.float32)

    def diffuse(self, reflectance: np.ndarray) -> np.ndarray:
        """The diffuse part ``D = R - S`` (P, n, 3), in float64 so that ``D + S == R``
        exactly (the difference of two float32 values is exact in float64)."""
        return np.asarray(reflectance, dtype=np.float64) - self.specular_rgb().astype(np.float64)


def light_chromaticity(light_color=None) -> np.ndarray:
    """The unit chromaticity ``s`` of the light: white unless ``light_color`` (RGB) is given."""
    if light_color is None:
        return skin.WHITE.copy()
    c = np.asarray(light_color, dtype=np.float64).reshape(3)
    if np.any(c <= 0):
        raise ValueError(f"light_color {tuple(c)} must be positive")
    return normalize(c)


def analyze_functions(R, basis: LightBasis, views, valid=None, eta: float = brdf.SKIN_ETA,
                      light_color=None, options: AnalysisOptions | None = None
                      ) -> AnalysisResult:
    """Analyse reflectance functions (paper sections 4.2 and 4.4; see the module docstring).

    Parameters
    ----------
    R : (P, n, 3) float reflectance functions over the ``n`` lights of ``basis``, in the
        capture's radiometric convention (radiance under unit irradiance), as if lit by white
        light (or by ``light_color``).
    basis : the light basis (directions, subject toward light; solid angles in sr).
    views : (P, 3) or (3,) unit vectors from each surface point toward the camera (``v0``).
    valid : (n,) bool, lights usable for analysis (False: flare, bar, dead lights; ignored
        entirely); None = all.
    eta : index of refraction of the specular Fresnel term (roughness fit and down-weighting).
    light_color : RGB of the light the values are relative to; None = white.
    options : :class:`AnalysisOptions`.

    Returns an :class:`AnalysisResult`.
    """
    opts = options or AnalysisOptions()
    R = np.asarray(R)
    if R.ndim != 3 or R.shape[2] != 3 or R.shape[1] != len(basis):
        raise ValueError(f"reflectance functions have shape {R.shape}, expected "
                         f"(P, {len(basis)}, 3)")
    P, n = R.shape[:2]
    views = np.broadcast_to(np.asarray(views, dtype=np.float64), (P, 3))
    views = normalize(views)
    valid = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).reshape(n)
    s = light_chromaticity(light_color)
    vi = np.flatnonzero(valid)
    out = _empty_result(P, n, s, views)
    if P == 0:
        return out
    if len(vi) < opts.min_lit:
        out.method[:] = METHOD_UNLIT
        return out

    Rv = R if len(vi) == n else R[:, vi]
    Rv = np.ascontiguousarray(Rv, dtype=np.float32)                          # (P, m, 3)
    L = basis.directions[vi]
    dOmega = basis.solid_angles[vi]
    w_light = (dOmega / np.mean(dOmega)).astype(np.float32)

    steps = _Steps(opts.backend, opts, eta, s)
    # 1. shadow map (section 4.4)
    lum, lit = steps.shadow_map(Rv)
    n_lit = np.count_nonzero(lit, axis=1)
    w = lit * w_light                                                       # (P, m) float32

    # the lights the chromaticity ramp is fitted on (and d0 estimated from): a fixed random
    # subset when there are many (plenty for a smooth curve; the final separation and the
    # normal use every light)
    m = len(vi)
    sub = (np.sort(np.random.default_rng(opts.seed + 1).choice(m, opts.ramp_lights,
                                                                 replace=False))
           if m > opts.ramp_lights else None)
    sub_light = (lambda a: a) if sub is None else (lambda a: np.ascontiguousarray(a[:, sub]))

    # 2. uniform separation with d0 (section 4.2)
    d0 = steps.initial_chromaticity(sub_light(Rv), sub_light(lum), sub_light(lit))
    grey = np.degrees(np.arccos(np.clip(d0 @ s, -1.0, 1.0))) < opts.grey_angle
    unlit = n_lit < opts.min_lit
    method = np.where(unlit, METHOD_UNLIT, np.where(grey, METHOD_GREY, METHOD_COLOUR))
    method = method.astype(np.uint8)
    if np.any(grey & ~unlit):
        log.info("%d of %d functions are too close to the light's colour for colour-space "
                 "separation: grey fallback (robust brightness-based fit)",
                 int(np.count_nonzero(grey & ~unlit)), P)

    colour = np.flatnonzero(method == METHOD_COLOUR)
    other = np.flatnonzero(method != METHOD_COLOUR)
    S = np.zeros((P, len(vi)), dtype=np.float32)
    normal = views.copy()
    k = np.zeros(P)
    E = np.zeros(P)
    T = np.zeros(P)
    shift = np.zeros(P)
    alpha0, alpha1 = np.zeros(P), np.zeros(P)
    m_rough = np.full(P, specular.DEFAULT_ROUGHNESS)
    rho_s = np.zeros(P)
    if len(colour):
        c = _analyze_colour(Rv[colour], lit[colour], w[colour], d0[colour], L, dOmega,
                            views[colour], s, opts, steps, sub, lum[colour])
        (normal[colour], k[colour], alpha0[colour], alpha1[colour], d0[colour], S[colour],
         m_rough[colour], rho_s[colour], E[colour], T[colour], lit[colour], w_fit,
         shift[colour]) = c
        w[colour] = w_fit
    if len(other):
        c = _analyze_grey(Rv[other], w[other], d0[other], L, dOmega, views[other], s, eta,
                          opts, steps)
        (normal[other], k[other], S[other], m_rough[other], rho_s[other], E[other], T[other],
         shift[other]) = c

    n_lit = np.count_nonzero(lit, axis=1)               # attached shadows now taken out
    # too few lit lights to fit a lobe: the best guess is a surface facing the camera
    normal[unlit] = views[unlit]
    k[unlit] = 0.0

    # 5. specular quantities; energies as the luminance of the specular RGB (S s)
    s_lum = float(LUMINANCE @ s)
    energy = specular.specular_energy(S, dOmega)
    if opts.fill_invalid_energy and len(vi) < n:
        inv = np.flatnonzero(~valid)
        pred = steps.lobe_prediction(basis.directions[inv], normal, views, m_rough, rho_s)
        energy = energy + specular.specular_energy(pred, basis.solid_angles[inv])
    l_peak, has_peak = steps.peak_direction(S, L, dOmega)
    n_spec = np.where(has_peak[:, None], specular.specular_normal(l_peak, views), normal)

    out.normal = normal
    out.albedo = (np.pi * k)[:, None] * d0
    out.alpha0, out.alpha1, out.d0 = alpha0, alpha1, d0
    out.specular_energy = s_lum * energy
    out.specular_normal = n_spec
    out.roughness = m_rough
    out.specular_intensity = s_lum * rho_s
    if len(vi) == n:
        out.shadow, out.specular = lit, S
    else:
        out.shadow[:, vi] = lit
        out.specular[:, vi] = S
    out.method = method
    out.confidence = confidence(np.hypot(lobe.normal_uncertainty(E, k, w, L, normal), shift),
                                method)
    return out


def confidence(sigma: np.ndarray, method: np.ndarray) -> np.ndarray:
    """Per-function confidence in [0, 1] of the normal: ``exp(-sigma / CONFIDENCE_SCALE)``
    with ``sigma`` the normal's uncertainty in radians (the standard error of
    :func:`.lobe.normal_uncertainty` and the :func:`.lobe.offset_shift` in quadrature);
    0 for :data:`METHOD_UNLIT`. So a confidence ``c`` means an uncertainty of ``-ln(c)``
    times :data:`CONFIDENCE_SCALE_DEG` degrees."""
    c = np.exp(-np.degrees(sigma) / CONFIDENCE_SCALE_DEG)
    return np.where(method == METHOD_UNLIT, 0.0, c)


def opposite_neighbours(L: np.ndarray) -> np.ndarray:
    """For each light of ``L (m, 3)`` two near neighbours on opposite sides, ``(m, 2)``: its
    nearest other light ``j`` and the nearest ``k`` among its 8 nearest with ``(l_k - l_i) .
    (l_j - l_i) < 0`` (``k = j`` where there is none), so that ``a_j + a_k - 2 a_i`` cancels a
    smooth variation of per-light values."""
    from scipy.spatial import cKDTree
    m = len(L)
    if m < 3:
        return np.zeros((m, 2), dtype=np.int64)
    _, idx = cKDTree(L).query(L, k=min(9, m))
    j = idx[:, 1]
    cand = idx[:, 2:]
    side = np.einsum("mkc,mc->mk", L[cand] - L[:, None, :], L[j] - L)
    opposite = side < 0
    first = np.argmax(opposite, axis=1)
    k = np.where(opposite.any(axis=1), cand[np.arange(m), first], j)
    return np.ascontiguousarray(np.stack([j, k], axis=1), dtype=np.int64)


def _empty_result(P: int, n: int, s: np.ndarray, views: np.ndarray) -> AnalysisResult:
    z3 = np.zeros((P, 3))
    return AnalysisResult(
        normal=views.copy(), albedo=z3.copy(), alpha0=np.zeros(P), alpha1=np.zeros(P),
        d0=np.broadcast_to(s, (P, 3)).copy(), specular_energy=np.zeros(P),
        specular_normal=views.copy(), roughness=np.full(P, specular.DEFAULT_ROUGHNESS),
        specular_intensity=np.zeros(P), shadow=np.zeros((P, n), dtype=bool),
        specular=np.zeros((P, n), dtype=np.float32), confidence=np.zeros(P),
        method=np.zeros(P, dtype=np.uint8), light_chromaticity=s.copy())


# --- the steps, each with a numpy and a compiled (numba) implementation -----------------------

class _Steps:
    """The per-sample steps of the analysis for one backend ("numba" or "numpy")."""

    def __init__(self, backend: str, opts: AnalysisOptions, eta: float, s: np.ndarray):
        if backend not in ("numba", "numpy"):
            raise ValueError(f"unknown analysis backend {backend!r} (numba or numpy)")
        self.fast = backend == "numba"
        self.opts = opts
        self.eta = float(eta)
        self.s = s

    def shadow_map(self, Rv):
        """``(lum, lit)``: luminance and the shadow map over the valid lights."""
        o = self.opts
        if self.fast:
            return kernels.shadow_map(Rv, o.shadow_tau, o.shadow_percentile, o.shadow_epsilon,
                                     4.0)
        lum = luminance(Rv)
        lit, _ = shadow.shadow_map(lum, tau=o.shadow_tau, percentile=o.shadow_percentile,
                                   epsilon=o.shadow_epsilon)
        return lum, lit

    def initial_chromaticity(self, Rv, lum, lit):
        if self.fast:
            return kernels.initial_chromaticity(Rv, lum, lit, 0.4, 1.6)
        return separation.initial_chromaticity(Rv, lum, lit)

    def separate_uniform(self, Rv, d0, lit):
        """``(S, |D|)`` of the separation with one ``d0`` per function."""
        if self.fast:
            return kernels.separate_uniform(Rv, d0, self.s, lit)
        D, S = separation.separate(Rv, d0, self.s, lit)
        return S, np.linalg.norm(D, axis=-1)

    def separate_ramp(self, Rv, lit, L, normal, views, base, alpha0, alpha1):
        """The separation with eq. 6's ramp as each value's diffuse colour: ``(S, y)``.

        ``S`` is the specular part (with the noise floor ``specular_noise_k``); ``y = |R -
        a_s s|`` is the diffuse magnitude the Lambertian lobe is fitted to: without the clamp
        and the floor (which only matter where there is no specular reflection) it is an
        unbiased estimate of the diffuse part's magnitude under noise, and equal to ``|D|``
        wherever ``a_s >= 0`` in noise-free data."""
        nn = opposite_neighbours(L)
        if self.fast:
            return kernels.separate_ramp(Rv, lit, L, normal, views, self.s, base, alpha0, alpha1,
                                        self.opts.specular_noise_k, nn)
        cos_r = np.clip(np.sum(normal * views, axis=1), 0.0, 1.0)
        c = np.clip(normal @ L.T, 0.0, 1.0) * cos_r[:, None]
        f = skin.ramp_f(alpha0[:, None], alpha1[:, None], c, 1.0)              # eq. 7
        d = skin.diffuse_chromaticity(base[:, None, :], f, self.s)              # eq. 6
        d = d.astype(np.float32)
        _, S = separation.separate(Rv, d, self.s, lit, self.opts.specular_noise_k, nn)
        a_s = np.where(lit, separation.specular_coefficient(Rv, d, self.s), 0.0)
        y = np.linalg.norm(Rv - a_s[..., None] * self.s.astype(np.float32), axis=-1)
        return S, y

    def lobe(self, y, w, L, normal, steps_deg, iterations):
        """Refinement levels and closed-form steps from ``normal``: ``(normal, k, E, total)``
        with ``E`` the lobe's residual and ``total = sum w y^2``."""
        if self.fast:
            return kernels.lobe_fit(y, w, L, normal, np.radians(np.asarray(steps_deg, float)),
                                   iterations)
        if len(steps_deg):
            normal, _ = lobe.refine(y, w, L, normal, steps_deg)
        normal, k = lobe.polish(y, w, L, normal, iterations)
        E, _ = lobe.lobe_objective(y, w, L, normal)
        return normal, k, E, np.sum(w * y * y, axis=1, dtype=np.float64)

    def peak_direction(self, S, L, dOmega):
        if self.fast:
            return kernels.peak_direction(S, L, dOmega, specular.PEAK_FRACTION,
                                         np.cos(np.radians(30.0)))
        return specular.peak_direction(S, L, dOmega)

    def lobe_prediction(self, L, normal, views, m_rough, rho_s):
        if self.fast:
            return kernels.lobe_prediction(L, normal, views, m_rough, rho_s, self.eta)
        return specular.lobe_prediction(L, normal, views, m_rough, rho_s, self.eta)

    def fit_lobe(self, S, L, dOmega, normal, views, fraction=specular.LOBE_FRACTION):
        """``(m, rho_s, fitted)`` of the Torrance-Sparrow lobe fitted to ``S``."""
        if self.fast:
            lo, hi = specular.ROUGHNESS_RANGE
            return kernels.fit_lobe(S, L, dOmega, normal, views, self.eta, fraction,
                                   np.radians(60.0), 3, specular.DEFAULT_ROUGHNESS, lo, hi)
        return specular.fit_lobe(S, L, dOmega, normal, views, self.eta, fraction=fraction)

    def weighting_lobe(self, S, L, dOmega, normal, views, fraction=specular.LOBE_FRACTION):
        """The lobe that down-weights the ramp fit's values near the mirror direction: the
        fitted one, or where the fit fails (a first separation can leave no clean lobe) a
        wide one (``m = 0.5``) scaled to the largest ``S`` at its light."""
        m, rho, fitted = self.fit_lobe(S, L, dOmega, normal, views, fraction)
        bad = np.flatnonzero(~fitted & (np.max(S, axis=1, initial=0.0) > 0))
        if len(bad):
            top = np.argmax(S[bad], axis=1)
            unit = self.lobe_prediction(L, normal[bad], views[bad], np.full(len(bad), 0.5),
                                        np.ones(len(bad)))[np.arange(len(bad)), top]
            m = m.copy()
            rho = rho.copy()
            m[bad] = 0.5
            rho[bad] = np.where(unit > 0, S[bad, top] / np.maximum(unit, 1e-30), 0.0)
        return m, rho

    def ramp_moments(self, Rs, w_sub, Ls, normal, views, m_rough, rho_s, u=None,
                     hard: bool = False):
        """Moments of the ramp fit over the light subset: the values the fitted specular
        lobe reaches down-weighted by ``1 / (1 + (S_pred / (ratio |R|))^2)`` and, with
        ``hard``, also the strict set (``S_pred < gauge ratio * |R|`` with the lobe widened
        by ``gauge_roughness_margin``). Returns ``(u, soft, strict or None)``."""
        o = self.opts
        m_hard = m_rough * o.gauge_roughness_margin
        if self.fast:
            u_in = np.zeros((len(Rs), 3)) if u is None else u
            u, mu, nu, tau, ref, W, neff, span = kernels.ramp_moments(
                Rs, w_sub, Ls, normal, views, self.s, m_rough, m_hard, rho_s, self.eta,
                o.ramp_specular_ratio, o.gauge_specular_ratio, u_in, u is not None, hard,
                ramp.DEGREE, o.ramp_min_values)
            sets = [ramp.RampMoments.from_raw(mu[q], nu[q], tau[q], ref[q], W[q], neff[q],
                                              span[q]) for q in range(2 if hard else 1)]
            return u, sets[0], (sets[1] if hard else None)
        mag = np.linalg.norm(Rs, axis=-1).astype(np.float64)
        cos_r = np.clip(np.sum(normal * views, axis=1), 0.0, 1.0)
        c = np.clip(normal @ Ls.T, 0.0, 1.0) * cos_r[:, None]                  # eq. 7's product
        base = w_sub * mag
        pred = specular.lobe_prediction(Ls, normal, views, m_rough, rho_s, self.eta)
        rel = np.where(base > 0, pred / np.maximum(mag, 1e-30), np.inf)
        # the ratio raised where fewer than min(ramp_min_values, max(8, 20% of the lit
        # values)) lie below it (frontal views: the lobe's tails reach every value)
        count = np.count_nonzero(base > 0, axis=1)
        need = np.minimum(np.maximum((0.2 * count).astype(int), 8), o.ramp_min_values)
        srt = np.sort(rel, axis=1)
        kth = np.take_along_axis(srt, np.clip(need - 1, 0, rel.shape[1] - 1)[:, None], 1)[:, 0]
        finite_max = np.max(np.where(np.isfinite(rel), rel, 0.0), axis=1)
        ratio = np.maximum(o.ramp_specular_ratio, np.where(count > need, kth, finite_max))
        omega = np.where(base > 0, base / (1.0 + (rel / ratio[:, None]) ** 8), 0.0)
        if u is None:
            u = ramp.hue_axis(Rs, omega, self.s)
        t, cos4 = ramp.arc_coordinates(Rs, u, self.s)
        soft = ramp.RampMoments.of(t, c, omega * cos4)
        strict = None
        if hard:
            pred = specular.lobe_prediction(Ls, normal, views, m_hard, rho_s, self.eta)
            omega = np.where(pred < o.gauge_specular_ratio * np.maximum(mag, 1e-30), base, 0.0)
            strict = ramp.RampMoments.of(t, c, omega * cos4)
        return u, soft, strict


def attached_shadow(lit: np.ndarray, w: np.ndarray, normal: np.ndarray, L: np.ndarray):
    """The shadow map with the attached shadows of ``normal`` added (section 4.4): a light
    behind the surface (``n . l <= 0``) cannot light it directly, so what a function shows
    there (veiling glare from a light pointing into the lens, translucency, interreflection)
    is no diffuse value of the Lambertian lobe and must not colour the diffuse estimates
    (``d0``, the ramp) or be taken for specular reflection. Returns ``(lit, w, changed)``."""
    front = (normal @ L.T) > 0.0
    behind = lit & ~front
    if not behind.any():
        return lit, w, False
    return lit & front, np.where(front, w, 0).astype(w.dtype), True


def _analyze_colour(Rv, lit, w, d0, L, dOmega, views, s, opts, steps: _Steps, sub, lum):
    """Steps 2-4 for the functions whose diffuse colour differs from the light's; ``sub`` the
    light subset of the ramp fit (None: all lights).

    Returns ``(normal, k, alpha0, alpha1, d0, S, m, rho_s, E, total, lit, w, shift)``
    (``shift``: :func:`.lobe.offset_shift` of the final lobe)."""
    P, m = lit.shape
    kern = kernels if steps.fast else None
    # the first separation with the uniform d0, the first normal: coarse direct search over
    # candidate normals, refined (8 neighbours at halving steps), closed-form steps
    S, y = steps.separate_uniform(Rv, d0, lit)
    normal, _ = lobe.direct_search(y, w, L, views, candidates=opts.candidates,
                                   search_lights=opts.search_lights, steps_deg=(),
                                   rng_seed=opts.seed)
    normal, k, E, T = steps.lobe(y, w, L, normal, opts.steps_deg, opts.polish_iterations)
    # the attached shadows of that normal out of the shadow map; d0 again without them
    lit, w, changed = attached_shadow(lit, w, normal, L)
    if changed:
        pick = (lambda a: a) if sub is None else (lambda a: np.ascontiguousarray(a[:, sub]))
        d0 = steps.initial_chromaticity(pick(Rv), pick(lum), pick(lit))
        S, y = steps.separate_uniform(Rv, d0, lit)
        normal, k, E, T = steps.lobe(y, w, L, normal, opts.steps_deg[-1:],
                                     opts.polish_iterations)
    if sub is None:
        Rs, lit_s, w_s, Ls, dO_s = Rv, lit, w, L, dOmega
    else:
        Rs, lit_s, w_s = (np.ascontiguousarray(a[:, sub]) for a in (Rv, lit, w))
        Ls, dO_s = L[sub], dOmega[sub]
    m_rough, rho_s = steps.weighting_lobe(S if sub is None else S[:, sub], Ls, dO_s, normal,
                                          views, fraction=0.2)
    # stage 1 of the ramp (alpha0 held at 0, values near the mirror direction down-weighted by
    # the fitted specular lobe); each pass separates again with the ramp, which gives a better
    # D, hence a better normal and lobe, hence a better ramp
    alpha0 = np.zeros(P)
    alpha1 = theta = u = None
    passes = max(1, opts.ramp_passes)
    for p in range(passes):
        last = p == passes - 1
        u, mom, strict = steps.ramp_moments(Rs, w_s, Ls, normal, views, m_rough, rho_s, u,
                                            hard=last and opts.gauge)
        if theta is None:
            theta = np.arctan2(np.sum(d0 * u, axis=1), d0 @ s)
        alpha1, theta, _ = ramp.fit_slope(mom, alpha0, theta, alpha1, kernels=kern,
                                          prior_mean=opts.alpha1_prior[0],
                                          prior_sigma=opts.alpha1_prior[1])
        if last:
            break
        base = ramp.base_chromaticity(theta, u, s)
        S_s, y_s = steps.separate_ramp(Rs, lit_s, Ls, normal, views, base, alpha0, alpha1)
        normal, k, E, T = steps.lobe(y_s, w_s, Ls, normal, (1.0,), opts.polish_iterations)
        m_rough, rho_s = steps.weighting_lobe(S_s, Ls, dO_s, normal, views)
    # stage 2: alpha0 from the values free of specular reflection, then alpha1 again
    if opts.gauge:
        alpha0, _, _ = ramp.fit_gauge(strict, alpha1, theta, prior_sigma=opts.alpha0_prior,
                                      min_samples=opts.gauge_min_samples, kernels=kern)
        alpha1, theta, _ = ramp.fit_slope(mom, alpha0, theta, ramp.valley(alpha1, 0.0, alpha0),
                                          kernels=kern, prior_mean=opts.alpha1_prior[0],
                                          prior_sigma=opts.alpha1_prior[1])
    # the final separation (section 4.2) on every light, and the normal recomputed from it
    base = ramp.base_chromaticity(theta, u, s)
    S, y = steps.separate_ramp(Rv, lit, L, normal, views, base, alpha0, alpha1)
    normal, k, E, T = steps.lobe(y, w, L, normal, (), opts.polish_iterations)
    # what the lobe cannot explain at a few lights (an undetected occluder's notch, a glare
    # in front of the surface) is down-weighted: Tukey's biweight on the residuals
    if opts.robust_passes:
        def refit(y, w, L, normal):
            n, k, _, _ = steps.lobe(y, w, L, normal, (), opts.polish_iterations)
            return n, k

        normal, k, w = lobe.robust_fit(y, w, L, views, normal, iterations=opts.robust_passes,
                                       step=refit, kernels=kernels if steps.fast else None)
        E, k = lobe.lobe_objective(y, w, L, normal)
    m_rough, rho_s, _ = steps.fit_lobe(S, L, dOmega, normal, views)
    shift = lobe.offset_shift(y, w, L, normal, k)
    return normal, k, alpha0, alpha1, base, S, m_rough, rho_s, E, T, lit, w, shift


def _analyze_grey(Rv, w, d0, L, dOmega, views, s, eta, opts, steps: _Steps):
    """The grey fallback: a robust brightness-based fit where colour cannot separate the parts.

    A Lambertian lobe is fitted to the whole function's magnitude by iteratively reweighted
    least squares (:func:`.lobe.robust_fit`: the specular highlight's bright values and stray
    shadow drop out); what the function has along ``s`` beyond that lobe is its specular part,
    to which a Torrance-Sparrow lobe is fitted (:func:`.specular.fit_lobe`); the lobe's
    prediction is taken off the function and the robust fit repeated (the highlight's tails,
    too faint to be outliers, no longer pull the normal), ``passes`` times.

    Returns ``(normal, k, S, m, rho_s, E, total, shift)`` (``E`` and the
    :func:`.lobe.offset_shift` of the lobe on ``|D|``)."""
    s32 = s.astype(np.float32)
    y = np.linalg.norm(Rv, axis=-1)
    normal, _ = lobe.direct_search(y, w, L, views, candidates=opts.candidates,
                                   search_lights=opts.search_lights, steps_deg=(),
                                   rng_seed=opts.seed)
    normal, k, _, _ = steps.lobe(y, w, L, normal, opts.steps_deg, 1)

    def refit(y, w, L, normal):
        n, k, _, _ = steps.lobe(y, w, L, normal, (2.0, 1.0), 1)
        return n, k

    along_s = (Rv @ s32).astype(np.float64)
    room = np.maximum(np.min(Rv / s32, axis=-1), 0.0)                       # keeps D >= 0
    for _ in range(1 + opts.grey_passes):
        normal, k, _ = lobe.robust_fit(y, w, L, views, normal, step=refit,
                                       kernels=kernels if steps.fast else None)
        # the specular part: what the function has along s beyond the fitted diffuse lobe
        diffuse_s = (k[:, None] * np.maximum(normal @ L.T, 0.0)) * (d0 @ s)[:, None]
        S = np.where(w > 0, np.clip(along_s - diffuse_s, 0.0, room), 0.0).astype(np.float32)
        m_rough, rho_s, _ = steps.fit_lobe(S, L, dOmega, normal, views)
        pred = steps.lobe_prediction(L, normal, views, m_rough, rho_s)
        y = np.linalg.norm(Rv - (np.minimum(pred, room)[..., None] * s32).astype(np.float32),
                           axis=-1)
    Dmag = np.linalg.norm(Rv - S[..., None] * s32, axis=-1)
    E, k = lobe.lobe_objective(Dmag, w, L, normal)
    return (normal, k, S, m_rough, rho_s, E, np.sum(w * Dmag * Dmag, axis=1, dtype=np.float64),
            lobe.offset_shift(Dmag, w, L, normal, k))
