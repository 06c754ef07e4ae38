"""Colour-space separation of specular and diffuse reflection (paper section 4.2).

Every reflectance-function value is written as a combination of the diffuse colour ``d``, the
specular colour ``s`` (the light's chromaticity: white after ingest) and an error direction
``e = d x s`` that takes up noise, interreflection and translucency::

    R = a_d d + a_s s + a_e e          solve [d s e] (a_d, a_s, a_e)^T = R
    S = max(a_s, 0) s,   D = R - S      so that D + S = R exactly
    (S is also limited to S s <= R per channel: D cannot be negative)

With unit ``d`` and ``s`` the middle row of ``[d s e]^-1`` is ``(e x d) / det`` with
``e x d = s - (d . s) d`` and ``det = 1 - (d . s)^2``, so

    a_s = (R . s - (d . s)(R . d)) / (1 - (d . s)^2)

and no 3x3 system needs solving per sample. ``d`` may be one chromaticity per function
(the first, uniform separation with ``d0``) or one per sample (the final separation with
eq. 6's chromaticity ramp).

The uniform ``d0`` is "the median of the red-green and green-blue ratios over reflectance
function values falling in a certain brightness range" (section 4.2): :func:`initial_chromaticity`.
"""

from __future__ import annotations

import numpy as np

from lightstage.core.sphere import normalize


def specular_coefficient(R: np.ndarray, d: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``a_s`` of ``R = a_d d + a_s s + a_e e`` with ``e = d x s`` (section 4.2).

    Parameters
    ----------
    R : (P, m, 3) reflectance values.
    d : (P, 3) or (P, m, 3) unit diffuse chromaticities.
    s : (3,) unit light chromaticity.

    Returns ``a_s (P, m)``, the specular coefficient along ``s`` (may be negative).
    """
    R = np.asarray(R)
    s = np.asarray(s, dtype=R.dtype)
    d = np.asarray(d, dtype=R.dtype)
    if d.ndim == 2:
        d = d[:, None, :]
    ds = d @ s                                                  # (P, 1|m)
    Rs = R @ s                                                  # (P, m)
    Rd = np.sum(R * d, axis=-1)                                 # (P, m)
    det = np.maximum(1.0 - ds * ds, 1e-12)
    return (Rs - ds * Rd) / det


def separate(R: np.ndarray, d: np.ndarray, s: np.ndarray, mask: np.ndarray | None = None,
             noise_k: float = 0.0, neighbour: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Split ``R`` into its diffuse and specular parts (section 4.2).

    Parameters
    ----------
    R : (P, m, 3) reflectance values.
    d : (P, 3) or (P, m, 3) unit diffuse chromaticities.
    s : (3,) unit light chromaticity.
    mask : optional (P, m) bool; where False the specular part is zero (shadowed lights:
        the analysis runs on the function modulated by the shadow map, section 4.4).
    noise_k, neighbour : with noisy values ``max(a_s, 0)`` would turn the noise of ``a_s`` into
        a positive specular part at every light; instead ``S = max(a_s - noise_k sigma, 0)``
        with ``sigma`` the function's noise in ``a_s`` (:func:`noise_from_scatter`,
        ``neighbour (m, 2)`` two neighbours of each light on opposite sides). Noise-free
        values have ``sigma ~ 0``: the paper's ``max(a_s, 0)``. ``noise_k = 0`` disables it.

    Returns
    -------
    D : (P, m, 3) the diffuse part, ``R - S``.
    S : (P, m) the specular part's coefficient along ``s``: ``S = max(a_s, 0)``, limited so
        that ``S s <= R`` in every channel (the diffuse part cannot be negative; this only
        bites where noise or a colour close to ``s`` make ``a_s`` unreliable). The specular RGB
        is ``S[..., None] * s`` and ``D = R - S s``.
    """
    a_s = specular_coefficient(R, d, s)
    if mask is not None:
        a_s = np.where(mask, a_s, 0.0)
    floor = 0.0
    if noise_k > 0 and neighbour is not None:
        pair = (np.ones(a_s.shape, bool) if mask is None
                else mask & mask[:, neighbour[:, 0]] & mask[:, neighbour[:, 1]])
        floor = noise_k * noise_from_scatter(a_s, neighbour, pair)[:, None]
    room = np.min(R / np.asarray(s, dtype=R.dtype), axis=-1)       # S s <= R: D stays >= 0
    S = np.maximum(np.minimum(a_s - floor, room), 0.0)
    S = S.astype(R.dtype, copy=False)
    D = R - S[..., None] * np.asarray(s, dtype=R.dtype)
    return D, S


def initial_chromaticity(R: np.ndarray, lum: np.ndarray, lit: np.ndarray,
                         low: float = 0.4, high: float = 1.6) -> np.ndarray:
    """The uniform diffuse chromaticity ``d0 (P, 3)`` of each function (section 4.2).

    The median red/green and green/blue ratios over the lit values whose luminance lies in
    ``[low, high]`` times the median lit luminance (bright enough to be well above noise and
    shadow; a specular highlight covers few lights, so the median is a diffuse level even where
    the highlight is far brighter); a function with fewer than 3 such values uses all its lit
    values. ``d0`` is then ``normalize((r/g * g/b, g/b, 1))``.

    Parameters
    ----------
    R : (P, m, 3) reflectance values; lum : (P, m) their luminance; lit : (P, m) shadow map.
    low, high : the brightness range, as fractions of the bright level.
    """
    P = R.shape[0]
    top = masked_quantile(lum, lit, 0.5)
    in_range = lit & (lum >= low * top[:, None]) & (lum <= high * top[:, None])
    few = np.count_nonzero(in_range, axis=1) < 3
    in_range[few] = lit[few]
    r, g, b = (np.maximum(R[..., c], 1e-12) for c in range(3))
    rg = masked_quantile(r / g, in_range, 0.5, empty=1.0)
    gb = masked_quantile(g / b, in_range, 0.5, empty=1.0)
    d0 = np.stack([rg * gb, gb, np.ones(P)], axis=-1)
    return normalize(d0)


def noise_from_scatter(a: np.ndarray, neighbours: np.ndarray, pair: np.ndarray) -> np.ndarray:
    """The noise ``(P,)`` of per-light values ``a (P, m)`` from their light-to-light scatter:
    ``1.4826 median |a_j + a_k - 2 a_i| / sqrt(6)`` over the lights ``i`` with neighbours
    ``(j, k) = neighbours[i]`` on opposite sides (``pair``: where all three are used). Noise is
    independent from light to light, while the values themselves (a specular lobe, a slow
    misfit of the diffuse colour) vary smoothly, so the second difference measures the noise
    alone (a robust estimate: where a lobe curves sharply the lights are few)."""
    second = np.abs(a[:, neighbours[:, 0]] + a[:, neighbours[:, 1]] - 2.0 * a)
    return 1.4826 / np.sqrt(6.0) * masked_quantile(second, pair, 0.5)


def masked_quantile(values: np.ndarray, mask: np.ndarray, q: float, empty: float = 0.0
                    ) -> np.ndarray:
    """Per-row quantile ``q`` in [0, 1] of ``values (P, m)`` over the entries where ``mask``
    is True (nearest rank; rows without entries give ``empty``). One sort, no Python loop."""
    v = np.where(mask, values, np.inf)
    v = np.sort(v, axis=1)
    count = np.count_nonzero(mask, axis=1)
    k = np.clip(np.round(q * (count - 1)).astype(np.int64), 0, max(values.shape[1] - 1, 0))
    out = np.take_along_axis(v, k[:, None], axis=1)[:, 0] if values.shape[1] else \
        np.zeros(len(values))
    return np.where(count > 0, out, empty)
