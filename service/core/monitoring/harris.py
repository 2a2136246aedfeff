"""The minimum-variance (Harris) benchmark of each controlled output, from the identified innovations model.

Under any controller, the first d terms of an output's response to the innovations cannot be acted on:
its inputs reach it d samples late. With the model's noise part H(q) = I + C (qI − Φ)⁻¹ K, whose Markov
parameters are H₀ = I and Hⱼ = C Φʲ⁻¹ K, the least variance a controller can leave on output i is

    σ²_mv,i = Σ_{j=0}^{dᵢ−1} (Hⱼ Ve Hⱼᵀ)ᵢᵢ

where dᵢ is output i's delay: the first sample at which any input moves it (the input Markov parameters
Gⱼ = C Φʲ⁻¹ Γ). This is the per-output (diagonal interactor) form of the multivariate bound; an output
whose delays differ from input to input is bounded by its shortest one. The Harris index of a window is
η = σ²_mv / E[(y − r)²]: 1 at minimum variance, towards 0 the further the loop is from it.

Pure numpy; everything is computed once per model.
"""

from __future__ import annotations

import numpy as np

from apc_common.model import InnovationsModel

# An input Markov parameter this fraction of the row's largest one (over the horizon) counts as the
# output's first response: an identified model has small non-zero terms inside a real dead time (the
# shipped SCP model: up to 0.16 of the peak before the top end point's 27 min dead time; the CSTH's
# temperature: 0.12 before its 8 s transmitter delay). `[kpi] delays` overrides it per output.
DELAY_THRESHOLD = 0.2
DELAY_HORIZON = 200


def input_markov(model: InnovationsModel, horizon: int = DELAY_HORIZON) -> np.ndarray:
    """Gⱼ = C Φʲ⁻¹ Γ for j = 1 … horizon, shape (horizon, r, m)."""
    out = np.empty((horizon, model.r, model.m))
    x = model.gamma.copy()
    for j in range(horizon):
        out[j] = model.c @ x
        x = model.phi @ x
    return out


def output_delays(model: InnovationsModel, threshold: float = DELAY_THRESHOLD,
                  horizon: int = DELAY_HORIZON) -> np.ndarray:
    """Each output's delay in samples (≥ 1): the first j with max over inputs |Gⱼ[i, :]| at least
    `threshold` times that row's largest over the horizon. A row no input moves gets 1."""
    g = np.abs(input_markov(model, horizon)).max(axis=2)  # (horizon, r)
    peak = g.max(axis=0)
    delays = np.ones(model.r, dtype=int)
    for i in range(model.r):
        if peak[i] > 0:
            delays[i] = int(np.argmax(g[:, i] >= threshold * peak[i])) + 1
    return delays


def minimum_variance(model: InnovationsModel, delays: np.ndarray) -> np.ndarray:
    """σ²_mv per output: the variance of the first dᵢ noise Markov terms (H₀ = I, Hⱼ = C Φʲ⁻¹ K)."""
    r = model.r
    out = np.zeros(r)
    h = np.eye(r)
    x = model.k.copy()  # Φ⁰ K
    for j in range(int(np.max(delays))):
        terms = np.einsum("ij,jk,ik->i", h, model.ve, h)  # diag(Hⱼ Ve Hⱼᵀ)
        out += np.where(j < delays, terms, 0.0)
        h = model.c @ x
        x = model.phi @ x
    return out


def harris_index(sigma2_mv: np.ndarray, mean_square_error: np.ndarray) -> np.ndarray:
    """η = σ²_mv / E[(y − r)²] per output (NaN where the error is 0 or unknown)."""
    mse = np.asarray(mean_square_error, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(mse > 0, np.asarray(sigma2_mv) / mse, np.nan)
