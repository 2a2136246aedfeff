"""Synthetic innovations models of the two problem sizes, for tests, benchmarks and the first demo.

Deterministic for a seed: a random stable Φ (spectral radius set), random Γ, C, a small
K scaled so that Φ − KC stays stable, and a diagonal Ve.
"""

from __future__ import annotations

import numpy as np

from apc_common.model import InnovationsModel, spectral_radius
from service.core.mpc import MpcConfig


def random_stable_model(
    rng: np.random.Generator, n: int, m: int, r: int, radius: float = 0.95, k_scale: float = 0.2,
    sample_time_s: float = 1.0,
) -> InnovationsModel:
    """A random open-loop stable model; K is shrunk until the predictor Φ − KC is stable too."""
    a = rng.normal(size=(n, n))
    phi = radius * a / spectral_radius(a)
    gamma = rng.normal(size=(n, m))
    c = rng.normal(size=(r, n))
    k = k_scale * rng.normal(size=(n, r))
    while spectral_radius(phi - k @ c) >= 0.99:
        k *= 0.5
    ve = np.diag(rng.uniform(0.5, 1.5, size=r) * 1e-2)
    return InnovationsModel.from_arrays(phi, gamma, c, k, ve, sample_time_s=sample_time_s)


def csth_like(seed: int = 0) -> tuple[InnovationsModel, MpcConfig]:
    """Stable 2×2, n = 10, with the paper's CSTH tuning (p 150, q 10), inputs limited to ±3."""
    model = random_stable_model(np.random.default_rng(seed), n=10, m=2, r=2, radius=0.97)
    return model, MpcConfig.csth(u_low=[-3.0, -3.0], u_high=[3.0, 3.0])


def scp_like(seed: int = 0) -> tuple[InnovationsModel, MpcConfig]:
    """3×3, n = 12, with the paper's Shell-problem tuning and its limits (|y1| ≤ 0.5, y3 ≥ −0.5)."""
    model = random_stable_model(np.random.default_rng(seed), n=12, m=3, r=3, radius=0.93)
    return model, MpcConfig.scp()
