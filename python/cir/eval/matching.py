"""Greedy matching of estimates to GT instances, for many thresholds at once.

Estimates are taken in decreasing score. Each takes, among the valid GT
instances not matched yet whose error is strictly below the threshold, the
one with the smallest error (the first one on ties); each GT instance is
matched at most once. This is the BOP toolkit's rule; here it runs for every
(tau, threshold) setting in one pass over the estimates.
"""
from __future__ import annotations

import numpy as np

__all__ = ["match_counts"]


def match_counts(errors: np.ndarray, valid: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Number of valid GT instances matched, per error setting and threshold.

    Args:
        errors: ``(E, G, T)`` errors of E estimates (already in decreasing
            score order) against G GT instances, for T settings (VSD's taus;
            T = 1 for MSSD and MSPD), already normalised like the thresholds.
        valid: ``(G,)`` which GT instances are to be found.
        thresholds: ``(H,)`` thresholds of correctness.

    Returns a ``(T, H)`` integer array of true positives.
    """
    errors = np.asarray(errors, dtype=np.float64)
    thresholds = np.asarray(thresholds, dtype=np.float64)
    E, G, T = errors.shape
    H = len(thresholds)
    matched = np.zeros((G, T, H), dtype=bool)
    if E == 0 or G == 0:
        return np.zeros((T, H), dtype=np.int64)
    usable = np.asarray(valid, dtype=bool)[:, None, None]
    for e in range(E):
        err = errors[e][:, :, None]  # (G, T, 1)
        candidate = usable & ~matched & (err < thresholds)  # (G, T, H)
        masked = np.where(candidate, err, np.inf)
        best = masked.argmin(axis=0)  # first smallest, as the toolkit's strict '<' scan
        hit = candidate.any(axis=0)
        t_idx, h_idx = np.nonzero(hit)
        matched[best[t_idx, h_idx], t_idx, h_idx] = True
    return (matched & usable).sum(axis=0)
