"""Unusable lights: finding lens flare and the phi bar, and filling unusable lights.

The paper (fig. 4): each reflectance function "exhibits a thin black curve in its lower half
where the phi axis bar occasionally obscures the view of the face, and a bright spot due to
lens flare where the light points into the camera. These regions appear in the same places
across images and are ignored in the lighting analysis." So a light is judged over the whole
image at once, on thumbnails of the frames:

* **flare**: veiling glare lifts the background, which every other light leaves dark;
* **bar**: a large share of the subject is much darker than the neighbouring lights predict,
  while a cast shadow darkens only the pixels along its edge.

Scores are compared with the robust spread over all lights. Unusable lights are then filled,
for relighting, with an inverse-distance blend of their nearest usable neighbours.
"""

from __future__ import annotations

import cv2
import numpy as np

from lightstage.core.basis import LightBasis
from lightstage.core.colour import LUMINANCE
from lightstage.core.log import get_logger

log = get_logger(__name__)

#: A bar light darkens at least this share of the subject below half its neighbours.
MIN_BAR_SHARE = 0.05
#: Above this median light spacing (degrees) a thin bar and the thin shadows that fall between
#: two lights look alike, so the bar is not looked for.
MAX_BAR_SPACING_DEG = 10.0


def _robust_sigma(x: np.ndarray) -> float:
    med = np.median(x)
    return float(1.4826 * np.median(np.abs(x - med)))


def detect(thumbs: np.ndarray, basis: LightBasis, declared: np.ndarray,
           mask: np.ndarray | None = None, rounds: int = 3) -> dict[str, np.ndarray]:
    """Lights with lens flare or the phi bar, from frame thumbnails ``(n, h, w, 3)``.

    ``declared``: lights already known to be unusable (never used as references).
    ``mask``: the subject in thumbnail pixels, or None to derive it from the frames.
    Returns ``{"flare": indices, "bar": indices}``.

    flare: the background's median brightness, which ordinary lights leave at the dark level,
    stands out from all lights' by 8 robust sigmas.
    bar: a *notch*: the light is much darker (< 1/2) than two usable lights on opposite sides
    of it (nearby on the sphere), over a large share of the subject. A cast shadow darkens a
    pixel on one side of its edge only, so it does not make notches over the face; an occluder
    in front of the lens does, for a thin curve of lights. Lights found in one round are left
    out of the references in the next, so a bar several lights wide is found from its edges in.
    """
    n = len(basis)
    lum = np.tensordot(thumbs, LUMINANCE.astype(np.float32), axes=1)
    Y = lum.reshape(n, -1).astype(np.float64)                                   # (n, Q)
    bad = declared.copy()
    if mask is None:
        mean = np.median(Y[~bad], axis=0)
        mask = (mean > 0.05 * np.percentile(mean, 99)).reshape(thumbs.shape[1:3])
    subject = mask.reshape(-1)
    background = ~_dilate(mask, 2).reshape(-1)
    pairs = opposite_pairs(basis)
    flare = np.zeros(n, bool)
    bar = np.zeros(n, bool)
    if background.any():
        b = np.median(Y[:, background], axis=1)
        ref = b[~bad]
        level = np.median(ref) + 8 * max(_robust_sigma(ref), 1e-7)
        bright = np.percentile(Y[:, subject], 90, axis=1) if subject.any() else b
        flare = (b > level) & (b > 2e-3 * np.median(bright[~bad])) & ~bad
    spacing = float(np.degrees(np.median(basis.neighbours(1)[1])))
    if spacing > MAX_BAR_SPACING_DEG:
        log.info("light spacing %.1f deg: too coarse to tell a thin bar from thin shadows; "
                 "phi-bar detection skipped", spacing)
    elif subject.any():
        V = Y[:, subject]
        strong_level = 0.05 * np.percentile(V, 99)
        for _ in range(rounds):
            usable = ~(bad | flare | bar)
            share = np.zeros(n)   # share of the subject in a notch at light i
            for i in range(n):
                if not usable[i] and not bar[i]:
                    continue
                for a, c in pairs[i]:
                    if not (usable[a] and usable[c]):
                        continue
                    ref = np.minimum(V[a], V[c])
                    notch = (ref > strong_level) & (V[i] < 0.5 * ref)
                    share[i] = max(share[i], np.count_nonzero(notch) / len(ref))
            scored = share[usable]
            level = max(MIN_BAR_SHARE, np.median(scored) + 8 * _robust_sigma(scored))
            new = _curves(basis, share, level) & ~bad & ~flare
            if not np.any(new & ~bar):
                break
            bar |= new
    return {"flare": np.flatnonzero(flare), "bar": np.flatnonzero(bar)}


def _curves(basis: LightBasis, share: np.ndarray, level: float, min_lights: int = 3) -> np.ndarray:
    """Lights above ``level`` that belong to a connected run of at least ``min_lights`` lights
    above ``level / 2``: the bar is a curve across the light sphere, while a thin occluder's
    shadow falling between two lights of a coarse set makes isolated notches."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    weak = np.flatnonzero(share > 0.5 * level)
    out = np.zeros(len(share), bool)
    if len(weak) == 0:
        return out
    spacing = float(np.median(basis.neighbours(1)[1]))
    cos = basis.directions[weak] @ basis.directions[weak].T
    adj = cos > np.cos(1.6 * spacing)
    i, j = np.nonzero(adj)
    graph = coo_matrix((np.ones(len(i)), (i, j)), shape=(len(weak), len(weak)))
    _, labels = connected_components(graph, directed=False)
    for lab in np.unique(labels):
        members = weak[labels == lab]
        if len(members) >= min_lights and np.any(share[members] > level):
            out[members[share[members] > level]] = True
    return out


def opposite_pairs(basis: LightBasis, k: int = 24, max_pairs: int = 12) -> list[list[tuple[int, int]]]:
    """For each light, pairs of nearby lights on opposite sides of it (the tangent-plane
    offsets point more than 150 degrees apart), nearest pairs first."""
    d = basis.directions
    k = min(k, len(d) - 1)
    nbr, ang = basis.neighbours(k)
    out = []
    for i in range(len(d)):
        t = d[nbr[i]] - d[i]
        t -= np.outer(t @ d[i], d[i])
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        cos = t @ t.T
        a, c = np.nonzero(np.triu(cos < np.cos(np.radians(150)), 1))
        order = np.argsort(np.maximum(ang[i][a], ang[i][c]))[:max_pairs]
        out.append([(int(nbr[i][a[o]]), int(nbr[i][c[o]])) for o in order])
    return out


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k) > 0


# --- filling ---------------------------------------------------------------------------------

def fill_matrix(basis: LightBasis, valid: np.ndarray, k: int = 4):
    """How to fill each unusable light: ``(targets (m,), sources (m, k), weights (m, k))``,
    an inverse-angular-distance blend of the ``k`` nearest usable lights."""
    targets = np.flatnonzero(~valid)
    if len(targets) == 0 or not valid.any():
        return targets, np.zeros((0, k), int), np.zeros((0, k))
    usable = np.flatnonzero(valid)
    cos = basis.directions[targets] @ basis.directions[usable].T          # (m, u)
    k = min(k, len(usable))
    order = np.argsort(-cos, axis=1)[:, :k]
    ang = np.arccos(np.clip(np.take_along_axis(cos, order, axis=1), -1, 1))
    w = 1.0 / np.maximum(ang, 1e-6)
    w /= w.sum(axis=1, keepdims=True)
    return targets, usable[order], w


def apply_fill(functions: np.ndarray, fill) -> np.ndarray:
    """Replace unusable lights of ``functions (..., n, 3)`` in place and return them."""
    targets, sources, weights = fill
    if len(targets):
        functions[..., targets, :] = np.einsum("...mkc,mk->...mc", functions[..., sources, :],
                                               weights.astype(functions.dtype))
    return functions
