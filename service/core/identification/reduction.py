"""Balanced truncation of a stable discrete-time system, and of an innovations model.

An innovations model is reduced as the system (Φ, [Γ K], C) from (u, e) to y. (Truncating
the predictor (Φ − KC, [Γ K], C) instead was tried: where the GOBF model holds the same
mode twice, once in its deterministic and once in its noise part, the predictor shows the
two copies as distinct modes and the truncation keeps both; the model form merges them.)
The reduced predictor must be checked for stability by the caller.
"""

from __future__ import annotations

import numpy as np
from scipy import linalg


def _gramian_factor(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A factor L with L Lᵀ = W, W = a W aᵀ + b bᵀ (eigen-decomposition: W may be singular)."""
    w = linalg.solve_discrete_lyapunov(a, b @ b.T)
    vals, vecs = linalg.eigh(0.5 * (w + w.T))
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


def balance(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, ...]:
    """Balanced realisation (square-root method) and Hankel singular values, largest first.

    Directions with a zero Hankel singular value are left out (they are not minimal).
    """
    lc = _gramian_factor(a, b)
    lo = _gramian_factor(a.T, c.T)
    uu, s, vt = linalg.svd(lo.T @ lc)
    keep = s > s[0] * 1e-12 if s.size and s[0] > 0 else np.zeros(s.shape, bool)
    s = s[keep]
    si = 1.0 / np.sqrt(s)
    t = lc @ vt[keep].T * si  # x = T z
    ti = (si[:, None] * uu[:, keep].T) @ lo.T  # z = Ti x, Ti T = I
    return ti @ a @ t, ti @ b, c @ t, s


def truncate(
    phi: np.ndarray, gamma: np.ndarray, c: np.ndarray, k: np.ndarray, order: int | None = None
) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Balanced truncation of a stable innovations model to `order` states (all minimal ones
    if None). Returns ((Φ_r, Γ_r, C_r, K_r), Hankel singular values of (Φ, [Γ K], C))."""
    m = gamma.shape[1]
    ab, bb, cb, hsv = balance(phi, np.hstack([gamma, k]), c)
    n = hsv.size if order is None else min(order, hsv.size)
    return (ab[:n, :n], bb[:n, :m], cb[:, :n], bb[:n, m:]), hsv
