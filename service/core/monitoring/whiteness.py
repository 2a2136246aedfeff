"""Whiteness of the innovations and their correlation with the inputs' moves, over a window.

A model that fits leaves innovations that are white (Ljung–Box) and uncorrelated with every past input
move (a white innovation is independent of the past, feedback or not). Both are diagnostics: an
identified model's innovations are rarely exactly white (the shipped SCP model fails Ljung–Box on its own
identification data, models/README.md), so they are reported beside the per-pair mismatch test that the
alarm rests on, not alarmed on.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

# The two-sided 99 % bound of a sample correlation of white noise, times √N.
BOUND_99 = 2.576


def _normalised(x: np.ndarray) -> np.ndarray:
    x = x - x.mean(axis=0)
    sd = x.std(axis=0)
    return x / np.where(sd > 0, sd, 1.0)


def ljung_box(e: np.ndarray, lags: int) -> tuple[np.ndarray, np.ndarray]:
    """Q = N(N+2) Σ_{τ=1}^{L} ρ(τ)²/(N−τ) per column of e (N, r), and its χ²(L) p-value."""
    n = e.shape[0]
    z = _normalised(e)
    q = np.zeros(e.shape[1])
    for tau in range(1, lags + 1):
        rho = (z[tau:] * z[:-tau]).sum(axis=0) / n
        q += rho**2 / (n - tau)
    q *= n * (n + 2)
    return q, chi2.sf(q, lags)


def cross_correlation(e: np.ndarray, du: np.ndarray, lags: int) -> np.ndarray:
    """max over τ = 1 … L of |ρ(eᵢ(k), Δuⱼ(k − τ))|, shape (r, m); compare with `BOUND_99 / √N`. An input
    that did not move gives 0."""
    n = e.shape[0]
    ze, zu = _normalised(e), _normalised(du)
    moved = du.std(axis=0) > 0
    best = np.zeros((e.shape[1], du.shape[1]))
    for tau in range(1, lags + 1):
        rho = ze[tau:].T @ zu[:-tau] / n
        best = np.maximum(best, np.abs(rho))
    return np.where(moved[None, :], best, 0.0)
