"""Error measures used by the tests, benchmarks and reports."""

from __future__ import annotations

import numpy as np


def psnr(test: np.ndarray, reference: np.ndarray, mask: np.ndarray | None = None,
         peak: float | None = None) -> float:
    """Peak signal-to-noise ratio in dB over ``mask`` (all pixels when None); the peak is the
    reference's maximum over the mask unless given."""
    test = np.asarray(test, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if mask is not None:
        test, reference = test[mask], reference[mask]
    peak = float(reference.max()) if peak is None else peak
    mse = float(np.mean((test - reference) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)


def angular_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit vectors ``a`` and ``b`` along the last axis."""
    cos = np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1)
    norms = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(cos / np.maximum(norms, 1e-30), -1.0, 1.0)))
