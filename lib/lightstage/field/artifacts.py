"""Unusable lights: finding what spoils a light's frames, and filling unusable lights.

The paper (fig. 4): each reflectance function "exhibits a thin black curve in its lower half
where the phi axis bar occasionally obscures the view of the face, and a bright spot due to
lens flare where the light points into the camera. These regions appear in the same places
across images and are ignored in the lighting analysis." A light is judged over the whole
image at once, on thumbnails of the frames, against what its neighbours on the sphere predict:

* the **energy** of a light's artifact over the subject, ``e_i = m_i - median over opposite
  neighbour pairs of (m_a + m_c) / 2`` where ``m`` is a frame's mean luminance over the subject
  (a second difference: the clean ``m`` is smooth over the sphere). Positive: light added
  (**flare**: a compact spot or ghost; **glare**: a veiling glare over much of the frame);
  negative: light taken away (**occluder** in front of the lens, or a **dead** light, which
  keeps under a third of what its neighbours predict);
* the **background** near the subject, which every clean light leaves at the same dark level:
  a light whose ring around the subject stands above the per-pixel median of all lights has
  glare (this finds glare clusters, whose neighbours carry the glare too);
* light from **behind the surface**: a surface point receives no light from directions well
  behind its tangent plane (subsurface scattering wraps a little past the terminator), so a
  subject pixel reading above the noise under a light more than :data:`BEHIND_COS` behind it
  carries added light. A pixel's normal is the mean of the usable lights' directions
  weighted by what it reads under them (the first moment of a clamped cosine lobe is its
  normal); a pixel lit from both sides (a translucent ear, a rim) has a normal between
  them, so neither side is behind it. This finds the spots and ghosts of a cluster of lights
  pointing into the lens, whose neighbours carry them too;
* the phi bar's **notch**: much darker (< 1/2) than two usable lights on opposite sides of it
  over a large share of the subject, for a curve of lights;
* the **persistent deficit** of an occluder too thin or too faint for a notch: per pixel, the
  upper quartile over a light's usable opposite pairs of ``max(0, min(V_a, V_c) - V_i)``,
  averaged over the subject's pixels where it is deep (:data:`PERSISTENT_DEPTH`). A shadow's
  terminator falls between the two lights of most pairs, so that quartile is near zero; a
  band in front of the lens darkens the light against every pair its arc does not run
  along.

A light is flagged when its energy is at least :data:`DETECT_SHARE` of the median light's
subject level and stands out from all lights' by :data:`DETECT_SIGMAS` robust sigmas. Rounds
leave lights found in one round out of the references of the next, so a cluster or a wide
occluder is found from its edges in. Unusable lights are then filled, for relighting, from
usable lights only (:func:`fill_matrix`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from lightstage.core.basis import LightBasis
from lightstage.core.colour import LUMINANCE
from lightstage.core.frame import frame_from_z
from lightstage.core.log import get_logger

log = get_logger(__name__)

#: Reasons a light is unusable, in the order they are reported.
REASONS = ("declared", "dead", "flare", "glare", "occluder")
#: A light is flagged when its artifact's energy over the subject is at least this share of
#: the median light's mean luminance over the subject ...
DETECT_SHARE = 0.01
#: ... and stands out by this many robust sigmas from the energies of all usable lights.
DETECT_SIGMAS = 6.0
#: A dead light keeps less than this share of what its neighbours predict, ...
DEAD_SHARE = 1 / 3
#: ... and is dark (a notch) over at least this share of the subject pixels they light.
DEAD_COVER = 0.9
#: An added light covering less than this share of the frame is a flare (spot, ghost), more
#: is glare.
FLARE_AREA = 0.15
#: The background ring around the subject is this share of the thumbnail's size wide.
RING_SHARE = 0.12
#: A light darker than its neighbours predict is an occluder or dead only where at least this
#: share of the subject reads under half of both lights of an opposite pair (a notch).
MIN_NOTCH_SHARE = 0.05
#: ... or, for a light that lights a small part of the subject (from the side or behind),
#: where at least :data:`RIM_PAIRS_ALONE` of its pairs (balanced over orientations,
#: :data:`PAIR_ORIENTATIONS`) see it in a notch over :data:`DIM_COVER` of the pixels they
#: light, the best pair's over :data:`DIM_SHARE` of the subject (a dim LED) or
#: :data:`DEAD_COVER` of what it lights (a dead rim light that lights a few bright pixels),
#: and that notch loses at least :data:`DETECT_SHARE` of the median light's level (the sum of
#: ``min(V_a, V_c) - V_i`` over it, over the subject's pixels). A dim LED is in a notch
#: against nearly all of its pairs; a grazing light's shadow against the few that straddle
#: its terminator. Next to a light already taken, :data:`RIM_PAIRS` are enough: an
#: occluder darkens a run of lights, each in a notch only against the pairs that cross the
#: run. On development seeds 8000-8029 at 64 x 48 under 2048 lights, with 12 balanced pairs:
#: clean lights at most 3 (two grazing lights below the head), dead and dim LEDs 8 to 12,
#: occluded lights in a run 3 to 12.
DIM_COVER, DIM_SHARE, RIM_PAIRS, RIM_PAIRS_ALONE = 0.4, 0.01, 3, 6
#: ... or where its persistent deficit (the module doc) is at least this share of the median
#: light's subject level (clean lights' reach 0.33% at most, occluded ones' 0.8% to 30%, on
#: development seeds 0-7 at 64 x 48 pixels under 2048 lights).
PERSISTENT_SHARE = 0.008
#: ... counting only pixels whose deficit is at least this share of what the pairs predict
#: (a band in front of the lens takes most of the light; an LED a few percent dimmer than its
#: neighbours, or brighter ones around it, takes a few percent everywhere).
PERSISTENT_DEPTH = 0.25
#: Opposite pairs over which the persistent deficit takes its quantile (the nearest usable
#: ones; fewer than :data:`MIN_PERSISTENT_PAIRS` give none).
PERSISTENT_PAIRS, MIN_PERSISTENT_PAIRS = 24, 4
#: ... at this quantile over the pairs, not their median: the pairs along a band's own arc of
#: lights share its shadow and show no deficit, so a band that covers half of the pairs hid
#: from the median (occluder recall 0.89 / 0 median / worst 5% on development seeds 0-11,
#: 1.0 / 0.17 at 0.8, no clean light flagged either way); a terminator still falls between
#: the lights of most pairs.
PERSISTENT_QUANTILE = 0.75
#: ... and a band is more than a stray pixel: at least this many lit subject pixels deep (a
#: clean light's sharp shadow edge can leave one, at 48 x 32 pixels).
MIN_PERSISTENT_PIXELS = 3
#: Above this median light spacing (degrees) a light's frame is not predicted from its
#: neighbours (the clean function changes too much between them).
MAX_PREDICT_SPACING_DEG = 10.0
#: A light brighter than its neighbours predict has added light only where it reads over
#: twice both lights of its opposite pairs over at least this share of the frame (a bump).
MIN_BUMP_SHARE = 0.01
#: A bar light darkens at least this share of the subject below half its neighbours.
MIN_BAR_SHARE = 0.05
#: Above this median light spacing (degrees) a thin bar and the thin shadows that fall between
#: two lights look alike, so the bar is not looked for.
MAX_BAR_SPACING_DEG = 10.0
#: A light is behind a subject pixel when the cosine between them is under minus this
#: (30 degrees past the tangent plane, well beyond skin's subsurface wrap). On development
#: seeds 0-11 at 64 x 48 under 2048 lights, the truly unusable ghost lights' excess from
#: behind was 1.8% to 24% of the median light's level, the clean lights' under 0.5%.
BEHIND_COS = 0.5
#: ... and a light is flagged when its excess from behind is at least this share of the
#: median light's subject level (the truth's bound for a clean light's whole artifact energy:
#: a clean frame reads nothing from behind) and stands out by :data:`DETECT_SIGMAS`.
BEHIND_SHARE = 0.005
#: Neighbours over which a light's energy is compared with the clean lights' nearby.
LOCAL_LIGHTS = 24
#: Opposite pairs used for each light's prediction (the nearest usable ones).
PREDICT_PAIRS = 4
#: The wider pairs that judge a light darker than its neighbours (occluders, dead lights) are
#: balanced over this many orientations of the pair's axis (:func:`opposite_pairs`).
PAIR_ORIENTATIONS = 6


def _robust_sigma(x: np.ndarray) -> float:
    med = np.median(x)
    return float(1.4826 * np.median(np.abs(x - med)))


def detect(thumbs: np.ndarray, basis: LightBasis, declared: np.ndarray,
           mask: np.ndarray | None = None, rounds: int = 16) -> dict[str, np.ndarray]:
    """Unusable lights and why, from frame thumbnails ``(n, h, w, 3)``.

    ``declared``: lights already known to be unusable (never used as references).
    ``mask``: the subject in thumbnail pixels, or None to derive it from the frames.
    Returns ``{"dead": indices, "flare": ..., "glare": ..., "occluder": ...}`` (disjoint, none
    of them declared). See the module docstring for the tests.
    """
    n = len(basis)
    lum = np.tensordot(thumbs, LUMINANCE.astype(np.float32), axes=1)
    Y = lum.reshape(n, -1).astype(np.float64)                                   # (n, Q)
    bad = declared.copy()
    if mask is None:
        mask = frames_subject(thumbs, bad)
    subject = mask.reshape(-1)
    out = {k: np.zeros(n, bool) for k in REASONS[1:]}
    if not subject.any() or bad.all():
        return {k: np.flatnonzero(v) for k, v in out.items()}
    m = Y[:, subject].mean(axis=1)                                              # (n,)
    level = float(np.median(m[~bad]))
    floor = DETECT_SHARE * level
    pairs = _pair_table(basis)
    # wider pairs, balanced over orientations, for lights darker than their neighbours
    wide = _pair_table(basis, k=60, max_pairs=24, orientations=PAIR_ORIENTATIONS)
    nbr = basis.neighbours(min(LOCAL_LIGHTS, n - 1))[0]
    # background ring around the subject: clean lights leave it at the per-pixel median
    h, w = mask.shape
    radius = max(1, int(round(RING_SHARE * max(h, w))))
    ring = (_dilate(mask, radius) & ~_dilate(mask, 1)).reshape(-1)
    bg = np.zeros(n)
    if ring.sum() >= 8:
        R = Y[:, ring]
        bg = (R - np.median(R[~bad], axis=0)).mean(axis=1)
    # the noise of a dark pixel: the spread of the ring's pixels over the lights
    some = np.flatnonzero(~bad)[::7]                 # a sample of lights is enough here
    eps = 3 * (_robust_sigma((R[some] - np.median(R[~bad], axis=0)).ravel())
               if ring.sum() >= 8 else 0.0) + 1e-6 * float(np.percentile(Y[some], 99))
    Vs = Y[:, subject].astype(np.float32)
    behind = _behind_excess(Vs, basis.directions, ~bad, eps)
    added = np.zeros(n, bool)
    taken = np.zeros(n, bool)
    spacing = float(np.degrees(np.median(basis.neighbours(1)[1])))
    coarse = spacing > MAX_PREDICT_SPACING_DEG
    if coarse:
        log.info("light spacing %.1f deg: too coarse to predict a light from its neighbours; "
                 "only glare over the background is looked for", spacing)
    for _ in range(rounds):
        usable = ~(bad | added | taken)
        pred = _predict(m, pairs, usable)
        e = m - pred                                                            # (n,)
        ok = np.isfinite(e)
        # the prediction's error grows with the light's level (the curvature of m): each
        # light's energy is judged on the spread of e / max(level, m, pred) over all lights
        scale = np.maximum(level, np.maximum(m, np.where(ok, pred, 0)))
        r = np.where(ok, e / scale, 0.0)
        ref = r[usable & ok]
        sig = max(_robust_sigma(ref), 1e-12) if len(ref) > 8 else 0.0
        med = float(np.median(ref)) if len(ref) else 0.0
        # where the clean lights' own e spread (a rim of lights grazing the head), more so
        sig = np.maximum(sig, _local_sigma(r, nbr, usable & ok))
        new_add = ok & (e > floor) & (r - med > DETECT_SIGMAS * sig) & (not coarse)
        # darker than predicted from the nearest usable lights further out (a wide
        # occluder darkens a band of neighbouring lights), then held to a notch below
        others = usable & ~new_add          # glare lights would make their neighbours dark
        wide_e = m - _predict(m, wide, others, np.nanmax)
        new_take = np.isfinite(wide_e) & (-wide_e > floor) & (not coarse)
        bref = bg[usable]
        bsig = max(_robust_sigma(bref), 1e-12)
        evident = bg - np.median(bref) > max(floor, 2 * DETECT_SIGMAS * bsig)
        href = behind[usable]
        evident |= (behind - np.median(href) > max(
            BEHIND_SHARE * level, DETECT_SIGMAS * _robust_sigma(href))) & (not coarse)
        new_add |= evident
        new_add &= ~bad
        new_take &= ~bad & ~new_add
        # a shadow's terminator also makes a light darker than its neighbours' mean; an
        # occluder or a dead light makes a notch, darker than both lights of a pair
        cand = np.flatnonzero(new_take & ~taken)
        if len(cand):
            share, cover, lost, agree = _notch_share(Vs, wide, others, cand)
            # a light that lights little of the subject (from the side or behind): in a
            # notch against most of its pairs, losing energy that counts (a dim or dead LED),
            # or against a few next to a light already taken (an occluder's run of lights)
            runs = _near(basis, taken, cand, spacing)
            rim = (lost >= floor) & (agree >= np.where(runs, RIM_PAIRS, RIM_PAIRS_ALONE)) & (
                (share >= DIM_SHARE) | (cover >= DEAD_COVER))
            weak = (share < MIN_NOTCH_SHARE) & ~rim
            if weak.any():      # no notch: a thin or faint band still leaves a deficit
                deficit = _persistent_deficit(Vs, wide, others, cand[weak])
                weak[np.flatnonzero(weak)[deficit >= PERSISTENT_SHARE * level]] = False
            new_take[cand[weak]] = False
        # a light grazing the head's rim is also brighter than its neighbours' mean; added
        # light makes a bump, brighter than both lights of a pair over part of the frame
        cand = np.flatnonzero(new_add & ~added & ~evident)
        if len(cand):
            share = _bump_share(Y, pairs, usable, cand, eps)
            new_add[cand[share < MIN_BUMP_SHARE]] = False
        # a dark light lifts its neighbours above their prediction: lights taken away are
        # settled first, lights added once no more are taken
        if np.any(new_take & ~taken):
            taken |= new_take
            continue
        if not np.any(new_add & ~added):
            break
        added |= new_add
    pred = _predict(m, wide, ~(bad | added | taken))
    pred = np.where(np.isfinite(pred), pred, m)
    dead = taken & (m < DEAD_SHARE * pred)
    if dead.any():   # dark over nearly all it should light: dead; over a band: an occluder
        _, cover, _, _ = _notch_share(Vs, wide, ~(bad | added | taken), np.flatnonzero(dead))
        dead[np.flatnonzero(dead)[cover < DEAD_COVER]] = False
    out["dead"] = dead
    out["occluder"] = taken & ~dead
    if added.any():
        compact = _compact(Y, added, ~(bad | added | taken), basis, thumbs.shape[1:3])
        out["flare"] = added & compact
        out["glare"] = added & ~compact
    return {k: np.flatnonzero(v) for k, v in out.items()}


def frames_subject(thumbs: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """The subject of thumbnails ``(n, h, w, 3)`` without a mask: pixels whose median
    luminance over the lights not ``bad`` is over 5% of its 99th percentile."""
    lum = np.tensordot(thumbs[~bad], LUMINANCE.astype(np.float32), axes=1)
    mean = np.median(lum.reshape(len(lum), -1), axis=0)
    return (mean > 0.05 * np.percentile(mean, 99)).reshape(thumbs.shape[1:3])


def _behind_excess(V: np.ndarray, directions: np.ndarray, usable: np.ndarray,
                   eps: float) -> np.ndarray:
    """Each light's mean, over the subject pixels ``V (n, S)``, of what a pixel reads above
    ``eps`` under it where the light is more than :data:`BEHIND_COS` behind the pixel's
    normal (the first moment of the pixel's reading over the ``usable`` lights'
    ``directions (n, 3)``); 0 elsewhere."""
    normal = first_moment_normals(V, directions, usable)
    out = np.zeros(len(V))
    for lo in range(0, len(V), 256):                 # (S, 256) cosines at a time
        cos = normal @ directions[lo:lo + 256].T.astype(np.float32)
        above = np.maximum(V[lo:lo + 256] - eps, 0.0)
        out[lo:lo + 256] = np.where(cos.T < -BEHIND_COS, above, 0.0).mean(axis=1)
    return out


def first_moment_normals(V: np.ndarray, directions: np.ndarray, usable: np.ndarray
                         ) -> np.ndarray:
    """``(S, 3)`` unit normals of pixels ``V (n, S)`` (luminance under each light): the mean
    of the ``usable`` lights' ``directions (n, 3)`` weighted by what the pixel reads (the
    first moment of a clamped cosine lobe is its normal)."""
    normal = V[usable].T @ directions[usable].astype(np.float32)
    return normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)


def _local_sigma(r: np.ndarray, nbr: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Robust spread of ``r`` over each light's usable neighbours ``nbr (n, k)``."""
    vals = np.where(usable[nbr], r[nbr], np.nan)
    enough = np.count_nonzero(usable[nbr], axis=1) >= 6
    out = np.zeros(len(r))
    v = vals[enough]
    med = np.nanmedian(v, axis=1, keepdims=True)
    out[enough] = 1.4826 * np.nanmedian(np.abs(v - med), axis=1)
    return out


_PAIR_TABLES: dict = {}


def _pair_table(basis: LightBasis, k: int = 24, max_pairs: int = 12,
                orientations: int = 0) -> np.ndarray:
    """``(n, P, 2)`` opposite neighbour pairs of each light (:func:`opposite_pairs`), -1 for
    none; kept for the last few light sets (every camera of a capture shares one)."""
    key = (hashlib.sha1(np.ascontiguousarray(basis.directions).tobytes()).hexdigest(), k,
           max_pairs, orientations)
    if key not in _PAIR_TABLES:
        if len(_PAIR_TABLES) > 8:
            _PAIR_TABLES.clear()
        _PAIR_TABLES[key] = _build_pair_table(basis, k, max_pairs, orientations)
    return _PAIR_TABLES[key]


def _build_pair_table(basis: LightBasis, k: int, max_pairs: int,
                      orientations: int) -> np.ndarray:
    table = opposite_pairs(basis, k=k, max_pairs=max_pairs, orientations=orientations)
    P = max(1, max(len(t) for t in table))
    out = np.full((len(table), P, 2), -1, int)
    for i, t in enumerate(table):
        if t:
            out[i, :len(t)] = t
    return out


def _predict(m: np.ndarray, pairs: np.ndarray, usable: np.ndarray, how=np.nanmedian
             ) -> np.ndarray:
    """Each light's ``m`` as the median (or ``how``) of its nearest :data:`PREDICT_PAIRS`
    usable opposite pairs' means (NaN where it has none)."""
    a, c = pairs[..., 0], pairs[..., 1]
    valid = (a >= 0) & usable[np.maximum(a, 0)] & usable[np.maximum(c, 0)]
    take = valid & (np.cumsum(valid, axis=1) <= PREDICT_PAIRS)
    means = np.where(take, 0.5 * (m[np.maximum(a, 0)] + m[np.maximum(c, 0)]), np.nan)
    out = np.full(len(m), np.nan)
    has = take.any(axis=1)
    out[has] = how(means[has], axis=1)
    return out


def _notch_share(V: np.ndarray, pairs: np.ndarray, usable: np.ndarray, lights,
                 max_pairs: int = 12) -> tuple[np.ndarray, ...]:
    """For each of ``lights``: the largest share, over its nearest usable opposite pairs
    (a, c), of the lit subject pixels ``V (n, S)`` where the light reads under half of
    min(V_a, V_c); for that pair, the share of its lit pixels that are in the notch and the
    notch's deficit, the sum of ``min(V_a, V_c) - V_i`` over it divided by ``S``; and how many
    pairs have at least :data:`DIM_COVER` of their lit pixels in the notch."""
    strong = _lit_level(V, usable)
    out = np.zeros(len(lights))
    cover = np.zeros(len(lights))
    deficit = np.zeros(len(lights))
    agree = np.zeros(len(lights), int)
    for k, i in enumerate(lights):
        a, c = _usable_pairs(pairs, usable, i, max_pairs)
        if len(a) == 0:
            continue
        ref = np.minimum(V[a], V[c])                                   # (p, S)
        lit = ref > strong
        notch = lit & (V[i] < 0.5 * ref)
        counts = notch.sum(axis=1)
        best = int(np.argmax(counts))
        out[k] = float(counts[best] / max(V.shape[1], 1))
        cover[k] = float(counts[best] / max(lit[best].sum(), 1))
        deficit[k] = float(np.where(notch[best], ref[best] - V[i], 0.0).sum()
                           / max(V.shape[1], 1))
        agree[k] = int(np.count_nonzero(counts >= DIM_COVER * np.maximum(lit.sum(axis=1), 1)))
    return out, cover, deficit, agree


def _near(basis: LightBasis, lights: np.ndarray, which, spacing_deg: float,
          spacings: float = 1.6) -> np.ndarray:
    """Whether each of ``which`` is within ``spacings`` light spacings (``spacing_deg``, the
    median) of one of ``lights`` (a mask)."""
    if not lights.any() or len(which) == 0:
        return np.zeros(len(which), bool)
    cos = basis.directions[which] @ basis.directions[lights].T
    return cos.max(axis=1) > np.cos(np.radians(spacings * spacing_deg))


def _lit_level(V: np.ndarray, usable: np.ndarray) -> float:
    """The level above which a subject pixel of ``V (n, S)`` counts as lit by a pair: 5% of
    the 99th percentile over a sample of the usable lights."""
    return 0.05 * float(np.percentile(V[np.flatnonzero(usable)[::7]], 99))


def _persistent_deficit(V: np.ndarray, pairs: np.ndarray, usable: np.ndarray,
                        lights) -> np.ndarray:
    """For each of ``lights``: the mean over the subject pixels ``V (n, S)`` of the
    :data:`PERSISTENT_QUANTILE`, over its nearest :data:`PERSISTENT_PAIRS` usable opposite
    pairs (a, c), of
    ``max(0, min(V_a, V_c) - V_i)``, where that is at least :data:`PERSISTENT_DEPTH` of the
    pairs' median ``min(V_a, V_c)`` and that is lit (as in :func:`_notch_share`); 0 with
    fewer than :data:`MIN_PERSISTENT_PAIRS` pairs or :data:`MIN_PERSISTENT_PIXELS` such
    pixels."""
    strong = _lit_level(V, usable)
    out = np.zeros(len(lights))
    for k, i in enumerate(lights):
        a, c = _usable_pairs(pairs, usable, i, PERSISTENT_PAIRS)
        if len(a) < MIN_PERSISTENT_PAIRS:
            continue
        ref = np.minimum(V[a], V[c])                                        # (p, S)
        below = np.quantile(np.maximum(ref - V[i], 0.0), PERSISTENT_QUANTILE, axis=0)  # (S,)
        lit = np.median(ref, axis=0)
        deep = (below >= PERSISTENT_DEPTH * lit) & (lit > strong)
        if deep.sum() >= MIN_PERSISTENT_PIXELS:
            out[k] = float(np.where(deep, below, 0.0).mean())
    return out


def _usable_pairs(pairs: np.ndarray, usable: np.ndarray, i: int,
                  max_pairs: int) -> tuple[np.ndarray, np.ndarray]:
    """Light ``i``'s nearest opposite pairs ``(a, c)`` (rows of ``pairs (n, P, 2)``, -1 for
    none) whose two lights are both usable, at most ``max_pairs``."""
    a, c = pairs[i, :, 0], pairs[i, :, 1]
    ok = (a >= 0) & usable[np.maximum(a, 0)] & usable[np.maximum(c, 0)]
    return a[ok][:max_pairs], c[ok][:max_pairs]


def _bump_share(Y: np.ndarray, pairs: np.ndarray, usable: np.ndarray, lights, eps: float,
                max_pairs: int = 4) -> np.ndarray:
    """For each of ``lights``: the share of the frame's pixels ``Y (n, Q)`` where the light
    reads over twice max(Y_a, Y_c) + ``eps`` for every one of its nearest usable opposite
    pairs (a, c)."""
    out = np.zeros(len(lights))
    for k, i in enumerate(lights):
        a, c = _usable_pairs(pairs, usable, i, max_pairs)
        if len(a) == 0:
            continue
        top = np.maximum(Y[a], Y[c]).max(axis=0)
        out[k] = float(np.mean(Y[i] > 2 * top + eps))
    return out


def _compact(Y: np.ndarray, added: np.ndarray, usable: np.ndarray, basis: LightBasis,
             shape) -> np.ndarray:
    """Whether each added light's excess over its nearest usable lights covers less than
    :data:`FLARE_AREA` of the frame (a spot or a ghost) rather than much of it (glare)."""
    out = np.zeros(len(Y), bool)
    idx = np.flatnonzero(usable)
    if len(idx) == 0:
        return out
    cos = basis.directions[added] @ basis.directions[idx].T
    near = idx[np.argsort(-cos, axis=1)[:, :4]]
    for i, nb in zip(np.flatnonzero(added), near):
        excess = Y[i] - np.median(Y[nb], axis=0)
        top = np.percentile(excess, 99.5)
        if top <= 0:
            continue
        out[i] = np.mean(excess > 0.25 * top) < FLARE_AREA
    return out


def _bar_notches(V: np.ndarray, basis: LightBasis, bad: np.ndarray, rounds: int = 3) -> np.ndarray:
    """The phi bar: lights in a *notch*, much darker (< 1/2) than two usable lights on
    opposite sides of it (nearby on the sphere) over a large share of the subject ``V (n, S)``.
    A cast shadow darkens a pixel on one side of its edge only, so it does not make notches
    over the face; an occluder in front of the lens does, for a thin curve of lights."""
    n = len(basis)
    bar = np.zeros(n, bool)
    spacing = float(np.degrees(np.median(basis.neighbours(1)[1])))
    if spacing > MAX_BAR_SPACING_DEG:
        log.info("light spacing %.1f deg: too coarse to tell a thin bar from thin shadows; "
                 "phi-bar detection skipped", spacing)
        return bar
    pairs = opposite_pairs(basis)
    strong_level = 0.05 * np.percentile(V, 99)
    for _ in range(rounds):
        usable = ~(bad | bar)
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
        new = _curves(basis, share, level) & ~bad
        if not np.any(new & ~bar):
            break
        bar |= new
    return bar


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


def opposite_pairs(basis: LightBasis, k: int = 24, max_pairs: int = 12,
                   orientations: int = 0) -> list[list[tuple[int, int]]]:
    """For each light, pairs of nearby lights on opposite sides of it (the tangent-plane
    offsets point more than 150 degrees apart) among its ``k`` nearest, nearest pairs first.

    ``orientations`` > 0 balances the pairs over that many bins of the pair's axis in the
    tangent plane (modulo 180 degrees): the nearest pair of each bin first, then the second
    nearest of each, and so on. Where the lights are much denser along one way (a latitude
    row near the pole of a latitude-longitude grid), the nearest pairs all run along it, and
    so along a band of lights that share one shadow."""
    d = basis.directions
    k = min(k, len(d) - 1)
    nbr, ang = basis.neighbours(k)
    s_axis, t_axis, _ = frame_from_z(d)
    out = []
    for i in range(len(d)):
        t = d[nbr[i]] - d[i]
        t -= np.outer(t @ d[i], d[i])
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        cos = t @ t.T
        a, c = np.nonzero(np.triu(cos < np.cos(np.radians(150)), 1))
        order = np.argsort(np.maximum(ang[i][a], ang[i][c]))
        if orientations > 0 and len(order):
            axis = t[a[order]] - t[c[order]]
            theta = np.arctan2(axis @ t_axis[i], axis @ s_axis[i]) % np.pi
            bins = np.minimum((theta / np.pi * orientations).astype(int), orientations - 1)
            rank = np.zeros(len(order), int)            # how many nearer pairs share the bin
            for b in range(orientations):
                rank[bins == b] = np.arange(np.count_nonzero(bins == b))
            order = order[np.lexsort((np.arange(len(order)), rank))]
        order = order[:max_pairs]
        out.append([(int(nbr[i][a[o]]), int(nbr[i][c[o]])) for o in order])
    return out


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k) > 0


# --- filling ---------------------------------------------------------------------------------

#: Sectors around an unusable light, each giving its nearest usable lights to the fill, so
#: that a large unusable region is filled from its whole rim, not its nearest side.
FILL_SECTORS = 6
FILL_PER_SECTOR = 2
#: Usable lights considered for each fill (the nearest by angle).
FILL_CANDIDATES = 48
#: An unusable light with a usable one within this many light spacings is filled by the
#: inverse-distance blend of its NEAREST_K nearest usable lights; further inside an unusable
#: region, by the spline over the sectors.
NEAR_SPACINGS = 1.5
NEAREST_K = 4


def fill_matrix(basis: LightBasis, valid: np.ndarray, k: int | None = None,
                spline: bool = True):
    """How to fill each unusable light from usable lights only: ``(targets (m,), sources
    (m, K), weights (m, K))``.

    An unusable light next to a usable one (within :data:`NEAR_SPACINGS` light spacings) is
    the inverse-angular-distance blend of its :data:`NEAREST_K` nearest usable lights. Inside a
    larger unusable region: sources are the :data:`FILL_PER_SECTOR` nearest usable lights in each of
    :data:`FILL_SECTORS` sectors around the light (its tangent plane), so a large unusable
    region is interpolated from its whole rim. Weights: interpolation on the sphere by a
    polyharmonic spline (``phi(r) = r^3`` of the chord) with a linear term in the light's
    direction, which reproduces a reflectance function that varies linearly with it; where that is ill-posed or overshoots (weights outside [-0.5, 1.5]),
    the inverse-angular-distance blend of the same sources (``spline`` False: always). ``k`` (the nearest-neighbour
    blend of earlier versions) gives :func:`nearest_fill_matrix`'s ``k`` nearest instead."""
    if k is not None:
        return nearest_fill_matrix(basis, valid, k)
    targets = np.flatnonzero(~valid)
    K = FILL_SECTORS * FILL_PER_SECTOR
    if len(targets) == 0 or not valid.any():
        return targets, np.zeros((0, K), int), np.zeros((0, K))
    usable = np.flatnonzero(valid)
    d = basis.directions
    cos = d[targets] @ d[usable].T                                         # (m, u)
    c = min(FILL_CANDIDATES, len(usable))
    order = np.argsort(-cos, axis=1)[:, :c]
    sources = np.zeros((len(targets), K), int)
    weights = np.zeros((len(targets), K))
    spacing = float(np.median(basis.neighbours(1)[1]))
    near_t, near_s, near_w = nearest_fill_matrix(basis, valid, NEAREST_K)
    for row, t in enumerate(targets):
        cand = usable[order[row]]
        if np.arccos(np.clip(cos[row, order[row, 0]], -1, 1)) < NEAR_SPACINGS * spacing:
            # a usable neighbour next to it: the blend of the nearest usable lights
            sources[row, :near_s.shape[1]] = near_s[row]
            sources[row, near_s.shape[1]:] = near_s[row, 0]
            weights[row, :near_s.shape[1]] = near_w[row]
            continue
        e1, e2 = _tangent(d[t])
        off = d[cand] - d[t]
        sector = (np.floor((np.arctan2(off @ e2, off @ e1) + np.pi) / (2 * np.pi)
                           * FILL_SECTORS).astype(int)) % FILL_SECTORS
        picked = []
        for s_ in range(FILL_SECTORS):
            picked.extend(cand[sector == s_][:FILL_PER_SECTOR])   # cand is nearest first
        picked = np.array(picked[:K] if picked else cand[:1], int)
        w = _spline_weights(d[t], d[picked], e1, e2, spline)
        sources[row, :len(picked)] = picked
        sources[row, len(picked):] = picked[0]
        weights[row, :len(picked)] = w
    return targets, sources, weights


def _tangent(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def _spline_weights(t: np.ndarray, src: np.ndarray, e1, e2, spline: bool = True) -> np.ndarray:
    """Weights of ``src (K, 3)`` that interpolate at ``t``: polyharmonic ``r^3`` plus a linear
    term in the direction (t's tangent plane and its normal); the inverse-distance blend where that fails or overshoots."""
    ang = np.arccos(np.clip(src @ t, -1, 1))
    idw = 1.0 / np.maximum(ang, 1e-6)
    idw /= idw.sum()
    K = len(src)
    if K < 6 or not spline:
        return idw
    r = np.linalg.norm(src[:, None] - src[None], axis=-1) ** 3
    P = np.stack([np.ones(K), (src - t) @ e1, (src - t) @ e2, (src - t) @ t], axis=1)
    A = np.zeros((K + 4, K + 4))
    A[:K, :K], A[:K, K:], A[K:, :K] = r, P, P.T
    b = np.concatenate([np.linalg.norm(src - t, axis=1) ** 3, [1.0, 0.0, 0.0, 0.0]])
    try:
        w = np.linalg.solve(A, b)[:K]
    except np.linalg.LinAlgError:
        return idw
    if not np.all(np.isfinite(w)) or w.min() < -0.5 or w.max() > 1.5:
        return idw
    return w


def nearest_fill_matrix(basis: LightBasis, valid: np.ndarray, k: int = 4):
    """The inverse-angular-distance blend of the ``k`` nearest usable lights (the fill of
    earlier versions, kept as the benchmark's reference)."""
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


# --- removing added light ------------------------------------------------------------------

#: The added light of a flare or glare is smooth over the frame: it is estimated from the
#: pixels whose clean frame is known (the background, at its level under the usable lights;
#: subject pixels the light is behind, at zero) by a normalised Gaussian blur of this width,
#: a share of the frame's larger side, and taken off the light's own frame everywhere: such
#: lights are behind the subject (the camera sees them), so the pixels they light, where the
#: estimate is extrapolated, are a rim next to known ones, and a fill from usable lights
#: 20 degrees away cannot give that rim back (blending to the fill where under 30% of the
#: blur was known cost up to 3.2 dB relit against the clean frames on development draws, and
#: gained at most 0.055 dB in any; docs/artifacts.md).
ADDED_SIGMA_SHARE = 0.03


def added_lights(flagged: dict) -> np.ndarray:
    """The lights whose frames carry added light (those flagged ``flare`` or ``glare``; the
    detection never flags the operator's or declared lights): they keep their own frames less
    it (:func:`remove_added`) and are not filled."""
    return np.array(sorted(set(flagged.get("flare", [])) | set(flagged.get("glare", []))), int)


def fill_except(fill, lights) -> tuple:
    """``fill`` (:func:`fill_matrix`) without its entries for ``lights`` (those that keep
    their own frames less the added light, :func:`added_lights`)."""
    targets, sources, weights = fill
    kept = ~np.isin(targets, np.asarray(lights, int))
    return targets[kept], sources[kept], weights[kept]


@dataclass
class AddedLight:
    """The estimated added light of some lights (flare, glare) at thumbnail resolution.

    ``lights (k,)``; ``image (k, th, tw, 3)`` the added light (the frame minus its clean
    value) in the field's units; ``factor`` frame pixels per thumbnail pixel (thumbnails are
    block means)."""

    lights: np.ndarray
    image: np.ndarray
    factor: int

    @classmethod
    def none(cls, factor: int = 1) -> "AddedLight":
        return cls(np.zeros(0, int), np.zeros((0, 1, 1, 3), np.float32), factor)

    def at(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """The added light ``(k, h, w, 3)`` at the frame pixels ``[y0, y1) x [x0, x1)``,
        bilinear between thumbnail pixel centres (held at the edges)."""
        th, tw = self.image.shape[1:3]
        (ya, yb, fy), (xa, xb, fx) = (_bilinear_taps(lo, hi, self.factor, size)
                                      for lo, hi, size in ((y0, y1, th), (x0, x1, tw)))
        rows = self.image[:, ya] * (1 - fy)[:, None, None] + self.image[:, yb] * fy[:, None, None]
        return rows[:, :, xa] * (1 - fx)[:, None] + rows[:, :, xb] * fx[:, None]


def _bilinear_taps(lo: int, hi: int, factor: int, size: int):
    """Thumbnail taps and weights for frame pixels ``[lo, hi)`` of a block-mean thumbnail
    ``size`` long."""
    t = np.clip((np.arange(lo, hi) + 0.5) / factor - 0.5, 0, size - 1)
    a = np.floor(t).astype(int)
    b = np.minimum(a + 1, size - 1)
    return a, b, (t - a).astype(np.float32)


def estimate_added(thumbs: np.ndarray, basis: LightBasis, lights, valid: np.ndarray,
                   mask: np.ndarray | None, factor: int = 1) -> AddedLight:
    """The added light of ``lights`` (flagged flare or glare) from thumbnails ``(n, th, tw,
    3)``: each light's frame minus its known clean value where that is known (outside the
    subject ``mask``, the background's median over the ``valid`` lights; on the subject, zero
    where the light is more than :data:`BEHIND_COS` behind the pixel's first-moment normal),
    spread over the frame by a normalised Gaussian blur (:data:`ADDED_SIGMA_SHARE`).
    ``mask``: the subject in thumbnail pixels, or None to derive it as :func:`detect` does."""
    lights = np.asarray(lights, int)
    if len(lights) == 0:
        return AddedLight.none(factor)
    n, th, tw, _ = thumbs.shape
    mask = frames_subject(thumbs, ~valid) if mask is None else mask
    lum = np.tensordot(thumbs, LUMINANCE.astype(np.float32), axes=1).reshape(n, -1)
    normal = first_moment_normals(lum[:, mask.reshape(-1)], basis.directions, valid)
    background = np.median(thumbs[valid], axis=0)                              # (th, tw, 3)
    sigma = max(ADDED_SIGMA_SHARE * max(th, tw), 0.5)

    def blur(a):
        return cv2.GaussianBlur(a, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)

    image = np.zeros((len(lights), th, tw, 3), np.float32)
    for k, i in enumerate(lights):
        known = ~mask
        known[mask] = normal @ basis.directions[i] < -BEHIND_COS
        clean = np.where(mask[..., None], 0.0, background)
        excess = np.maximum(thumbs[i] - clean, 0.0).astype(np.float32) * known[..., None]
        w = blur(known.astype(np.float32))
        est = blur(excess) / np.maximum(w, 1e-6)[..., None]
        image[k] = np.where(known[..., None], excess, est)
    return AddedLight(lights, image, factor)


def fill_tile(block: np.ndarray, fill, added: AddedLight | None = None, y0: int = 0,
              x0: int = 0) -> np.ndarray:
    """A tile's functions ``(h, w, n, 3)`` as ingest keeps them, in place: the unusable lights
    filled from usable ones (``fill`` from :func:`fill_matrix`, :func:`apply_fill`), but the
    ``added`` ones (flare, glare), which keep their own frames less the added light
    (:func:`remove_added`); ``(y0, x0)`` the tile's corner in frame pixels."""
    if added is not None:
        fill = fill_except(fill, added.lights)
    apply_fill(block, fill)
    if added is not None:
        remove_added(block, added, y0, x0)
    return block


def remove_added(block: np.ndarray, added: AddedLight, y0: int, x0: int) -> np.ndarray:
    """Take the estimated added light off the frames of ``added.lights`` in a tile, in place
    (never below zero): ``block (h, w, n, 3)`` the tile's functions, ``(y0, x0)`` its corner
    in frame pixels."""
    if len(added.lights) == 0:
        return block
    h, w = block.shape[:2]
    image = added.at(y0, y0 + h, x0, x0 + w).transpose(1, 2, 0, 3)
    block[:, :, added.lights] = np.maximum(block[:, :, added.lights] - image, 0.0)
    return block
