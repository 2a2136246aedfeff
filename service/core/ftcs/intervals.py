"""The 95 % intervals of the FTCS's estimates, from the innovations the FDI has seen (a sandwich).

An estimate b̂ = D/C, D = Σ_j w(j)ᵀ e(j), w(j) = Ve⁻¹ g(j), C = Σ_j w(j)ᵀ g(j), has the variance 1/C (the
Cramér–Rao bound) only when the innovations are white with covariance Ve. Against a plant that the
identified linear model does not describe exactly they are not: on the CSTH their low-frequency power
exceeds Ve's, and a steam-valve estimate over 10 windows spreads 1.3–2 times its bound (docs/ftcs.md).
With Γ(k) = E[e(t+k) e(t)ᵀ] the variance is

    Var D = Σ_{i,l} w(i)ᵀ Γ(i − l) w(l) = Σ_{|k| ≤ M} κ(k) tr(Γ(k) B_k),   B_k = Σ_i w(i) w(i+k)ᵀ

(Newey–West: Bartlett weights κ(k) = 1 − |k|/(M+1) keep it positive). `InnovationCovariance` keeps
the running Γ(k), k = 0…M, of the FDI's test innovations (after compensation: the residuals of what it
has isolated), updated once per window from the FDI's history, the plain average while it has seen
fewer than `memory` scans, then exponentially forgetting with that memory; it starts at the model's
(Γ(0) = Ve, no correlation) with the weight of one window. The standard error reported is
max(1/√C, √(Var D)/C): never below the model's bound (a sample covariance below Ve is more likely
noise than information the model does not have).

The lags reach the longest window an estimate uses (the refinement's, 10 N): the steam valve's excess
lies at periods of hundreds of samples (measured on the CSTH: the sandwich over 2N lags gives 1.27 of
the 1.57 times its bound the estimate spreads over 1000 rows, over 1000 lags 1.55). Cost: (M+1)·r²
products per scan (a batch per window: ≈ 0.5 ms per window for M = 1000); a sandwich at each estimate by
FFT, O(rows log rows · r²).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import norm

# Half-width of a 95 % interval in standard errors (the estimates are Gaussian: linear in the innovations).
Z_95 = float(norm.ppf(0.975))


def interval(estimate: float, standard_error: float) -> tuple[float, float]:
    """The 95 % interval estimate ± 1.96 standard errors."""
    return (estimate - Z_95 * standard_error, estimate + Z_95 * standard_error)


class InnovationCovariance:
    """Running autocovariances Γ(k), k = 0…lags, of the FDI's test innovations, fed one at a time
    (`push`). A block of `block` innovations joins them `block` scans after its end unless `taint` was
    called since the block began (a fault confirmed: its innovations carry the fault's signature)."""

    def __init__(self, ve: np.ndarray, lags: int, memory: int, block: int) -> None:
        r = ve.shape[0]
        self.lags, self.block = lags, block
        self.gamma = np.zeros((lags + 1, r, r))
        self.gamma[0] = ve  # the model's white innovations, with the weight of one block
        self._memory = memory
        self._weight = float(block)  # scans the current estimate stands for
        self._kappa = 1.0 - np.arange(lags + 1) / (lags + 1)
        self._kappa[1:] *= 2.0  # Γ(−k) = Γ(k)ᵀ: the negative lags counted with the positive ones
        self._ring = np.zeros((lags + 2 * block, r))  # a block, the lags before it, the block after it
        self._count = 0
        self._tainted = -1  # count at the last taint

    def push(self, e: np.ndarray) -> None:
        self._ring[self._count % self._ring.shape[0]] = e
        self._count += 1
        size, b = self._ring.shape[0], self.block
        first = self._count - 2 * b  # the count of the block's first innovation
        if self._count % b == 0 and first >= self.lags and self._tainted < first:
            hist = np.roll(self._ring, -(self._count % size), axis=0)[: self.lags + b]  # oldest first
            self._add(hist, b)

    def taint(self) -> None:
        """A fault was confirmed now: the blocks not yet added are left out."""
        self._tainted = self._count

    def _add(self, history: np.ndarray, rows: int) -> None:
        """Add the lag products of the last `rows` innovations of `history` (it holds `rows + lags`)."""
        size = 1 << (history.shape[0] + rows).bit_length()
        spectrum = np.fft.rfft(np.ascontiguousarray(history.T), size)  # (r, frequencies)
        spectrum_new = np.fft.rfft(np.ascontiguousarray(history[-rows:].T), size)
        # x[a, b, m] = Σ_t new_a(t) history_b(t + m); e(t) = history[lags + t], so Σ_t e(t) e(t−k)ᵀ = x[:, :, lags − k]
        x = np.fft.irfft(np.conj(spectrum_new)[:, None, :] * spectrum[None, :, :], size)
        products = x[:, :, self.lags :: -1].transpose(2, 0, 1)
        share = rows / min(self._weight + rows, self._memory)
        self.gamma += share * (products / rows - self.gamma)
        self._weight = min(self._weight + rows, self._memory)

    def standard_error(self, weighted: np.ndarray, energy: float) -> float:
        """max(1/√C, √(Var D)/C) of an estimate whose rows have the weights Ve⁻¹ g(j) (`weighted`, rows × r)
        and C = `energy`. B_k for every lag at once: the weights' cross-correlations, by FFT."""
        n = weighted.shape[0]
        lags = min(self.lags, n - 1)
        size = 1 << (2 * n - 1).bit_length()
        spectrum = np.fft.rfft(np.ascontiguousarray(weighted.T), size)  # (r, frequencies)
        # cross[a, b, k] = Σ_i w_a(i) w_b(i+k): the (a, b) entry of B_k
        cross = np.fft.irfft(np.conj(spectrum)[:, None, :] * spectrum[None, :, :], size)[:, :, : lags + 1]
        var = float(np.einsum("k,kab,bak->", self._kappa[: lags + 1], self.gamma[: lags + 1], cross))
        return max(1.0 / np.sqrt(energy), np.sqrt(max(var, 0.0)) / energy)
