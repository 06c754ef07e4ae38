"""The clipped-noise floor of integer frames, estimated and removed in the linear domain.

An integer frame cannot hold a negative value: a pixel's code is
``clip(round(encode(mu + n)), 0, max)`` with ``mu = signal + black`` (the sensor's black level)
and ``n ~ N(0, sigma^2)`` the read noise. Where ``mu`` is within a few ``sigma`` of zero (the
background, shadowed lights, the darkest skin) the clip at zero lifts the expected value above
``mu``; summed over thousands of lights (eq. 4) that lift is a visible bias. For
``x = max(0, mu + n)`` the expectation has a closed form::

    g(mu) = E[max(0, mu + n)] = mu Phi(mu / sigma) + sigma phi(mu / sigma)

increasing and convex in ``mu``, so it inverts uniquely. Per value the bias ``g(mu) - mu`` is
``sigma B(g(mu) / sigma)`` with ``B(t) = t - g^-1(t)`` in units of ``sigma``, one tabulated
function of ``t``. :meth:`NoiseFloor.remove` estimates ``g(mu)`` at each pixel by the mean of
the values in a small window around it (:data:`WINDOW`; ``mu`` varies slowly across pixels where
it is near zero), and returns

    signal = x - black - sigma B(mean / sigma)

whose expectation is the signal (to first order in the window's noise), and which leaves every
value more than ~5 ``sigma`` above zero unchanged: real signal is not biased.

``sigma`` and the black level are estimated (:func:`estimate`) from pixels and lights known to
be dark: the pixels outside the subject (or the darkest pixels of a sample of frames), in the
sampled lights whose dark pixels are darkest on average (a flare or glare light, a light seen
directly or lighting a backdrop, is not dark). On those,
``x_q = black + sigma z_q`` for the quantiles ``q`` of the values above the clipped share
(a least-squares line in the normal scores ``z_q``: the clip does not touch them). Where the
values are not read noise on that line (:func:`is_dark`: the "dark" pixels are lit) no floor is
estimated (None): fitted to light, it would take the light for noise and its black level. With a dark
frame the black level is per pixel: ``g^-1(D)`` where it is the mean of dark exposures (itself
lifted by the clip: ``D = g(black)``; 0 where ``D`` is 0), ``D`` where it is the black level
itself (a noise-free
dark frame); the dark pixels' mean tells which (``D`` or ``g(D)``). Without, one level per
channel. Shot noise is not modelled: near zero the read noise dominates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtr, ndtri

#: Side (pixels) of the window whose mean estimates ``g(mu)`` at a pixel.
WINDOW = 5
#: ``u = mu / sigma`` over which ``g`` is tabulated; beyond the top the bias is < 1e-8 sigma.
U_RANGE = (-6.0, 6.0)
#: Normal-score quantiles the noise line is fitted over (those above the clipped share).
QUANTILES = np.linspace(0.5, 0.97, 12)
#: Lights sampled to estimate the floor (spread over the light set).
SAMPLE_LIGHTS = 64
#: Most share of the dark set's values allowed above ``black + 6 sigma`` (a Gaussian puts
#: ~1e-9 there): more, and the set is not dark (a backdrop lit, a light seen directly) and the
#: noise line fitted to it is not the noise's: no floor is estimated.
NOT_DARK_SHARE = 0.01
#: Most distance (in sigma, beyond a code step) of a dark set's fitted quantiles from its noise
#: line: read noise's stay within ~0.05 (~0.4 with codes 1.5 sigma apart, the step allowed
#: for), a set with 5% or more of its values lit departs by 0.75 or more.
LINE_TOLERANCE = 0.2


def clipped_mean(mu, sigma):
    """``g(mu) = E[max(0, mu + n)]``, ``n ~ N(0, sigma^2)``: ``mu Phi(mu/sigma) +
    sigma phi(mu/sigma)`` (``max(mu, 0)`` where ``sigma = 0``)."""
    mu = np.asarray(mu, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    safe = np.where(sigma > 0, sigma, 1.0)
    u = mu / safe
    g = mu * ndtr(u) + safe * np.exp(-0.5 * u * u) / np.sqrt(2.0 * np.pi)
    return np.where(sigma > 0, g, np.maximum(mu, 0.0))


_U = np.linspace(*U_RANGE, 4801)
_T = clipped_mean(_U, 1.0)                   # g in units of sigma: increasing in u


def clipped_mean_inverse(m, sigma):
    """``mu`` with ``g(mu) = m`` (:func:`clipped_mean` inverted; ``m`` where ``sigma = 0``;
    held to ``U_RANGE`` in units of sigma)."""
    m = np.asarray(m, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    safe = np.where(sigma > 0, sigma, 1.0)
    t = m / safe
    u = np.where(t > _T[-1], t, np.interp(t, _T, _U))
    return np.where(sigma > 0, u * safe, m)


def _window_bias_table() -> np.ndarray:
    """``B`` at the table's ``t``, less its second-order bias when ``t`` is a window's mean of
    ``K = WINDOW^2`` values: ``E[B(mean)] ~ B(t) + B''(t) var(x) / (2 K)`` (``B`` is convex), so
    ``B - B'' var / (2 K)`` is what to subtract from a value for an unbiased signal. The
    expansion holds where the mean's noise is small beside ``t``: it is tapered off below
    ``u = -1`` (a black level below zero, where the clip takes most values)."""
    B = _T - _U
    d2 = np.gradient(np.gradient(B, _T), _T)
    phi = np.exp(-0.5 * _U * _U) / np.sqrt(2.0 * np.pi)
    var = (_U * _U + 1.0) * ndtr(_U) + _U * phi - _T ** 2      # var(max(0, u + n)), sigma = 1
    taper = np.clip(_U + 2.0, 0.0, 1.0)
    return B - taper * 0.5 * d2 * np.maximum(var, 0.0) / WINDOW ** 2


_B = _window_bias_table()


def bias_units(t):
    """What to take off a value whose window's mean is ``t`` sigma (units of sigma): ``B(t) =
    t - g^-1(t)``, the clip's lift, with the window's second-order bias removed; 0 above the
    table."""
    t = np.asarray(t, dtype=np.float64)
    return np.where(t > _T[-1], 0.0, np.interp(t, _T, _B))


@dataclass(frozen=True)
class NoiseFloor:
    """The read noise ``sigma (3,)`` and black level ``black`` (``(3,)`` or ``(H, W, 3)``) of a
    camera, in linear sensor units (before the flat field), and where they came from."""

    sigma: np.ndarray
    black: np.ndarray
    source: str                       # "dark frame" or "dark pixels"
    #: (H, W) pixels dark in every light (the background), or None: the window's mean is taken
    #: over pixels of the same side only, so a silhouette's bright edge does not lift it
    dark_region: np.ndarray | None = None

    def remove(self, x: np.ndarray) -> np.ndarray:
        """The signal ``(H, W, 3)`` of linear sensor values ``x`` of one frame (or a tile with
        its border): the black level and the clip's bias removed (module docstring)."""
        x = np.asarray(x, dtype=np.float32)
        sigma = self.sigma.astype(np.float32)
        out = x - self.black.astype(np.float32)
        if not np.any(sigma > 0):
            return out
        mean = local_mean(x, self.dark_region)
        safe = np.where(sigma > 0, sigma, 1.0)
        near = mean < float(_T[-1]) * safe         # only values near zero are touched
        if near.any():
            t = (mean / safe)[near]
            b = bias_units(t) * np.broadcast_to(safe, x.shape)[near]
            b[~np.broadcast_to(sigma > 0, x.shape)[near]] = 0.0
            out[near] -= b.astype(np.float32)
        return out

    def summary(self) -> dict:
        """What a report shows: sigma and the black level per channel (median over pixels)."""
        black = self.black.reshape(-1, 3)
        return {"source": self.source, "sigma": [float(v) for v in self.sigma],
                "black": [float(v) for v in np.median(black, axis=0)],
                "black_over_sigma": [float(b / s) if s > 0 else None
                                     for b, s in zip(np.median(black, axis=0), self.sigma)]}


def local_mean(x: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """The mean of ``x (H, W, 3)`` over the :data:`WINDOW` around each pixel; with ``region
    (H, W)``, over the window's pixels on the same side of it (normalised convolution)."""
    def blur(a):
        return cv2.blur(a, (WINDOW, WINDOW), borderType=cv2.BORDER_REFLECT).reshape(a.shape)

    if region is None or region.shape != x.shape[:2]:
        return blur(x)
    out = np.empty_like(x)
    for side in (region, ~region):
        w = side.astype(np.float32)
        num = blur(x * w[..., None])
        den = blur(w)[..., None]
        out[side] = (num / np.maximum(den, 1e-6))[side]
    return out


def fitted_quantiles(v: np.ndarray, clipped: float | None = None) -> np.ndarray:
    """The quantiles of values ``v`` the noise line is fitted over: the :data:`QUANTILES` above
    the share ``clipped`` of clipped values (default: the share at zero)."""
    if clipped is None:
        clipped = float(np.mean(v <= 0.0))
    q = QUANTILES[QUANTILES > clipped + 0.03]
    if len(q) < 3:                              # nearly all clipped: the top of the range
        q = np.linspace(min(clipped + 0.01, 0.98), 0.995, 5)
    return q


def noise_line(values: np.ndarray, clipped: float | None = None) -> tuple[float, float]:
    """``(offset, sigma)`` of values ``max(0, offset + n)``: the line ``x_q = offset + sigma z_q``
    fitted over the :data:`QUANTILES` above the share ``clipped`` of clipped values (default:
    the share of values at zero)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if len(v) < 32:
        return (float(np.median(v)) if len(v) else 0.0), 0.0
    q = fitted_quantiles(v, clipped)
    x = np.quantile(v, q)
    z = ndtri(q)
    A = np.stack([np.ones_like(z), z], axis=1)
    (offset, sigma), *_ = np.linalg.lstsq(A, x, rcond=None)
    return float(offset), float(max(sigma, 0.0))


def dark_pixels(frames: np.ndarray, outside: np.ndarray | None) -> np.ndarray:
    """Pixels ``(H, W)`` known to be dark in ``frames (k, H, W, 3)``: ``outside`` the subject
    where given, else those whose 75th percentile over the frames' luminance is among the
    lowest 10%."""
    if outside is not None and outside.sum() >= 64:
        return outside
    level = np.percentile(frames.mean(axis=-1), 75, axis=0)
    return level <= np.percentile(level, 10)


def is_dark(values: np.ndarray, black: np.ndarray, sigma: np.ndarray,
            clipped: np.ndarray | None = None) -> bool:
    """Whether ``values (..., 3)`` are read noise about ``black (3,)`` of ``sigma (3,)`` (their
    noise line, :func:`noise_line`, with ``clipped (3,)`` shares or None): in every channel
    at most :data:`NOT_DARK_SHARE` of them above ``black + 6 sigma``, and the fitted quantiles
    on the line to :data:`LINE_TOLERANCE` sigma and a code step (the median gap between
    distinct values: integer codes are steps); noise-free (``sigma = 0``), at most that share
    away from ``max(0, black)``. Light in the set (a backdrop, a light seen
    directly) puts a step in the quantiles a line does not follow, or values far above it."""
    v = np.asarray(values, dtype=np.float64).reshape(-1, 3)
    for c in range(3):
        b, s = float(black[c]), float(sigma[c])
        if np.mean(v[:, c] > b + 6.0 * s + 1e-12) > NOT_DARK_SHARE:
            return False
        levels = np.unique(v[:, c])
        step = float(np.median(np.diff(levels))) if len(levels) > 2 else 0.0
        if s <= 0:                  # noise-free: every value at max(0, black)
            if np.mean(np.abs(v[:, c] - max(b, 0.0)) > step + 1e-12) > NOT_DARK_SHARE:
                return False
            continue
        q = fitted_quantiles(v[:, c], None if clipped is None else float(clipped[c]))
        off = np.abs(np.quantile(v[:, c], q) - (b + s * ndtri(q))).max()
        if off > LINE_TOLERANCE * s + step:
            return False
    return True


def estimate(frames: np.ndarray, dark: np.ndarray | None = None,
             outside: np.ndarray | None = None) -> NoiseFloor | None:
    """The noise floor of a camera from linear sensor values ``frames (k, H, W, 3)`` of a
    sample of its lights, its dark frame (linear, or None) and the pixels ``outside`` its
    subject (or None): see the module docstring. None where the pixels taken as dark are not
    (:func:`is_dark`): a floor fitted to lit pixels would take their light for noise."""
    frames = np.asarray(frames, dtype=np.float32)
    pix = dark_pixels(frames, outside)
    # lights known to be dark at those pixels: the darker three quarters (a flare or glare
    # lifts the others; judged on the mean, which any lit share of the pixels lifts: a
    # median misses a light that lights under half of them, a backdrop or a light seen directly)
    level = np.array([np.mean(f[pix]) for f in frames])
    lights = level <= np.percentile(level, 75)
    values = frames[lights][:, pix]                                       # (k', p, 3)
    sigma = np.zeros(3)
    if dark is None:
        black = np.zeros(3)
        for c in range(3):
            black[c], sigma[c] = noise_line(values[..., c])
        if not is_dark(values, black, sigma):
            return None
        return NoiseFloor(sigma, black, "dark pixels", pix)
    dark = np.asarray(dark, dtype=np.float64)
    offset = np.zeros(3)
    clipped = np.array([np.mean(values[..., c] <= 0.0) for c in range(3)])
    for c in range(3):
        offset[c], sigma[c] = noise_line(values[..., c] - dark[pix][:, c], float(clipped[c]))
    if not is_dark(values - dark[pix], offset, sigma, clipped):
        return None
    # which dark frame: the mean of clipped dark exposures (D = g(black): the dark pixels'
    # mean equals D) or the black level itself (D = black: their mean is g(D)); they differ
    # only where the black level is within ~2 sigma of zero, and the frames tell them apart
    # (judged on the dark pixels where the two differ: g(D) - D above 2% of sigma)
    observed = values.mean(axis=0)                                          # (p, 3)
    d = dark[pix]
    lifted = clipped_mean(d, sigma)
    level = np.zeros(3, bool)
    for c in range(3):
        differ = lifted[:, c] - d[:, c] > 0.02 * sigma[c]
        if differ.sum() >= 16:
            o = observed[differ, c].mean()
            level[c] = abs(o - lifted[differ, c].mean()) < abs(o - d[differ, c].mean())
    # (a dark-frame pixel at code 0 is a black level at zero, not one far below it)
    black = np.where(level | (dark <= 0.0), dark, clipped_mean_inverse(dark, sigma))
    source = "dark frame" if not level.any() else "dark frame (the black level)"
    return NoiseFloor(sigma, black.astype(np.float32), source, pix)
