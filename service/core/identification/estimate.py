"""What an identification method returns, and the order criterion both methods share."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.core.identification.validation import one_step_errors


@dataclass(frozen=True)
class Estimate:
    """Innovations-form matrices in deviation variables, with how they were chosen."""

    phi: np.ndarray
    gamma: np.ndarray
    c: np.ndarray
    k: np.ndarray
    ve: np.ndarray
    report: dict[str, Any] = field(default_factory=dict)  # method, order table, settings


def innovation_covariance(phi: np.ndarray, gamma: np.ndarray, c: np.ndarray, k: np.ndarray,
                          u: np.ndarray, y: np.ndarray, skip: int) -> np.ndarray:
    """Sample covariance of the predictor's innovations, the first `skip` (start-up) left out."""
    e = one_step_errors(phi, gamma, c, k, u, y)[skip:]
    return e.T @ e / e.shape[0]


def aic(ve: np.ndarray, n_samples: int, n: int, m: int) -> float:
    """Akaike criterion N log det Ve + 2 d, d = n(2r + m) free parameters of (Φ, Γ, C, K) up to
    similarity, plus r(r+1)/2 of Ve."""
    r = ve.shape[0]
    sign, logdet = np.linalg.slogdet(ve)
    if sign <= 0:
        return float("inf")
    return float(n_samples * logdet + 2 * (n * (2 * r + m) + r * (r + 1) // 2))


def is_stable(a: np.ndarray) -> bool:
    return a.size == 0 or float(np.max(np.abs(np.linalg.eigvals(a)))) < 1.0 - 1e-9
