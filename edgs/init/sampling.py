"""The per-reference sampling distribution of the paper (Sec. 3.4).

For reference i and neighbour j a pixel k passes when c^ij(k) > tau_corr and the
reprojection error eps^ij_k = max(err in i, err in j) < tau_proj (each test switchable).
p^i(k) is proportional to max_j of the pass indicator ("uniform", the paper) or of
indicator * confidence ("confidence", the ablation variant). M pixels are drawn without
replacement (all of them when fewer pass).
"""
from __future__ import annotations

import numpy as np


def pass_mask(
    confidence: np.ndarray,
    error_px: np.ndarray,
    usable: np.ndarray,
    tau_corr: float,
    tau_proj_px: float,
    use_confidence_filter: bool = True,
    use_reprojection_filter: bool = True,
) -> np.ndarray:
    """Bool mask of the pixels that pass the tests that are on.

    confidence, error_px, usable: same shape. `usable` (finite point in front of both
    cameras, match inside the other image) is always required.
    """
    ok = np.asarray(usable, bool).copy()
    if use_confidence_filter:
        ok &= confidence > tau_corr
    if use_reprojection_filter:
        ok &= error_px < tau_proj_px
    return ok


def sampling_weights(passes: np.ndarray, confidence: np.ndarray, mode: str = "uniform") -> np.ndarray:
    """(K,) unnormalised p^i over pixels from (J, K) pass masks and confidences."""
    if mode == "uniform":
        return passes.any(axis=0).astype(np.float64)
    if mode == "confidence":
        return (passes * confidence).max(axis=0).astype(np.float64)
    raise ValueError(f"unknown sampling mode {mode!r}")


def sample_pixels(weights: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of `count` pixels drawn without replacement with probability ~ weights
    (Gumbel top-k, equivalent to sequential draws); all positive-weight pixels when fewer."""
    candidates = np.flatnonzero(weights > 0)
    if len(candidates) <= count:
        return candidates
    w = weights[candidates]
    if np.all(w == w[0]):
        return np.sort(rng.choice(candidates, size=count, replace=False))
    keys = np.log(w) + rng.gumbel(size=len(w))
    top = np.argpartition(-keys, count - 1)[:count]
    return np.sort(candidates[top])
