"""What the MPC knows of the future beyond its model (`Preview`): a setpoint trajectory (a change scheduled
or ramped, service.scan.setpoints) and a forecast of the measured disturbances. Pure numerics, deviation
variables; `Mpc.solve(preview=...)` adds it to the scan's QP vectors.

The QP's cost is Σ_j ‖ŷ(k+j) − yr(k+j)‖²_WE + moves, with ŷ = Ψ z + Θ U and the reference trajectory of a
constant setpoint r, yr(j) = α^j y + (1 − α^j) r (the setpoint filter). With a trajectory r(k+j) the filter
runs on it, yr(j) = α yr(j−1) + (1 − α) r(k+j), so yr moves by Δyr(j) = α Δyr(j−1) + (1 − α)(r(k+j) − r);
a forecast moves the free response by Δŷ = Θv ΔV (ΔV the forecast less the disturbances held at their
reading). Both change only the linear cost, f ← f − 2 Θᵀ WE (Δyr − Δŷ), and the forecast also the output
rows' bounds (the predictions they hold move by Δŷ).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apc_common.model import InnovationsModel


@dataclass(frozen=True)
class Preview:
    """The known future over the horizon, (p × r) each, deviations: `shift` = Δyr − Δŷ (the cost's), and
    Δŷ alone (`free`, None without a forecast) for the output rows."""

    shift: np.ndarray
    free: np.ndarray | None = None

    def move_rows(self, high: np.ndarray, low: np.ndarray, high_outputs: np.ndarray,
                  low_outputs: np.ndarray) -> None:
        """Move the output rows' bounds (a_high of the high rows, a_low of the low rows, in place) by the
        forecast's Δŷ: rows are ordered by step j, then by output (service.core.qp.condense)."""
        if self.free is None:
            return
        for bounds, outputs in ((high, high_outputs), (low, low_outputs)):
            if outputs.size:
                per_step = outputs.size // self.free.shape[0]
                bounds -= self.free[np.arange(outputs.size) // per_step, outputs]


def reference_shift(trajectory: np.ndarray, r: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Δyr (p × r): how the filtered reference of the setpoint trajectory r(k+1 … k+p) departs from that
    of the constant setpoint r."""
    out = np.empty_like(trajectory, dtype=float)
    prev = np.zeros(r.shape)
    for j, target in enumerate(trajectory):
        prev = alpha * prev + (1.0 - alpha) * (target - r)
        out[j] = prev
    return out


class ForecastMap:
    """Δŷ (p × r) of a forecast of the measured disturbances: the outputs' response to the forecast's
    departures from the reading held, ΔV(i) = v(k+i) − v(k), i = 1 … p−1 (v(k) itself is in the state):
    Δŷ(j) = Σ_{i<j} C Φ^{j−i−1} Γd ΔV(i). Built once per model and horizon."""

    def __init__(self, model: InnovationsModel, p: int) -> None:
        self.p, self.r, self.nv = p, model.r, model.nv
        markov = np.zeros((p, model.r, model.nv))  # C Φ^(l−1) Γd, l = 1 … p
        x = model.disturbance_gain
        for lag in range(p):
            markov[lag] = model.c @ x
            x = model.phi @ x
        self._markov = markov

    def response(self, forecast: np.ndarray, held: np.ndarray) -> np.ndarray:
        """Δŷ (p × r) of `forecast` (p × nv: v(k+1) … v(k+p), deviations) against the readings `held`."""
        delta = forecast[: self.p - 1] - held  # ΔV(1) … ΔV(p−1)
        out = np.zeros((self.p, self.r))
        for j in range(1, self.p):
            # y(k+1+j) sees ΔV(i) for i ≤ j through C Φ^(j−i) Γd
            out[j] = np.einsum("lrv,lv->r", self._markov[j - 1 :: -1][:j], delta[:j])
        return out
