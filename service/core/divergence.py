"""A guard for a diverging estimator or closed loop (issue 20): pure, set up once, vectors per scan.

What it watches is a predictor's innovation e(k) normalised by that predictor's steady-state
innovation covariance Ve: s(k) = e(k)ᵀ Ve⁻¹ e(k), χ²(r) while the predictor's model fits the plant
and the loop behaves. Over a window of W scans the energy E = Σ s(k) is then χ²(r·W); the threshold of
one window is `margin` times its (1 − level) quantile. A bias fault or a large disturbance step
puts a burst into the innovations that the predictor absorbs within about one window (its
disturbance states are integrators); a loop that is unstable or limit-cycles keeps the innovations
large window after window. So the guard trips only when `consecutive_windows` windows in a row are
above the threshold.

Which predictor (service.core.controller decides): an SSMPC-A/B/C controller's own augmented predictor,
with the Ve its Riccati equation predicts (`AugmentedModel.ve`); CMPC's DMC predictor (K = [0; I])
has no such Ve and its innovation is not white, so a CMPC controller is watched through a monitor:
the innovations model augmented with an output bias (the SSMPC-A form) run on the same compensated
outputs and true inputs, whose innovation is white and offset-free (a bias is absorbed, not
reported forever).

Windows are consecutive and disjoint; the guard also keeps the mean command of each window, so
that the command of the last window below the threshold can be held when the guard trips
(`healthy_command`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.stats import chi2


class GuardConfig(BaseModel):
    """`[controller.guard]`: the divergence guard (docs/mpc.md, "The divergence guard")."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    window_scans: int = Field(50, ge=2, le=100_000, description="scans in one window W")
    consecutive_windows: int = Field(3, ge=1, le=1000, description="windows in a row above the threshold to trip")
    level: float = Field(1e-6, gt=0, lt=0.5, description="χ²(r·W) tail probability of one window's quantile")
    margin: float = Field(3.0, ge=1, le=1e6, description="the threshold: margin × the χ²(r·W) quantile "
                          "(room for the model error an identified model always has)")
    on_trip: Literal["hold", "switch_to_cmpc"] = Field(
        "hold", description="what a trip of an SSMPC does: hold the last healthy window's mean command, or "
        "switch to a CMPC that tracked the plant (and hold if that diverges too); a CMPC always holds. "
        "The switch did better with disturbance steps, the hold without them and by far in the worst "
        "cases (docs/mpc.md)")


class GuardStatus(BaseModel):
    """The guard in the service's status (`guard`; null: the guard is off)."""

    model_config = ConfigDict(extra="forbid")

    tripped: bool = Field(description="it tripped since the last re-arm (an operator's set_mode auto)")
    holding: bool = Field(description="it holds the last healthy window's mean command (the service: manual)")
    formulation: str = Field(description="the formulation in control (cmpc after a switch)")
    configured_formulation: str
    # null where the value is infinite (JSON has no infinity): a non-finite innovation's energy, or the
    # threshold while every CV is out of the controller (nothing watched, nothing can trip).
    statistic: float | None = Field(description="energy Σ eᵀ Ve⁻¹ e of the last completed window")
    threshold: float | None = Field(description="what a window's energy must exceed")
    windows_above: int = Field(description="completed windows in a row above the threshold")
    window_energy: float | None = Field(description="energy of the window being filled")
    scans_in_window: int


def window_threshold(r: int, config: GuardConfig) -> float:
    """The energy one window of r outputs must exceed to count as above: margin × χ²(r·W) quantile at `level`."""
    return config.margin * float(chi2.isf(config.level, r * config.window_scans))


@dataclass(frozen=True)
class GuardTrip:
    """A window that made the guard trip: its energy, the threshold, how many windows in a row."""

    statistic: float
    threshold: float
    windows: int


class DivergenceGuard:
    """Windowed normalised innovation energy of one watched predictor; `update` once per scan in auto."""

    def __init__(self, config: GuardConfig, ve: np.ndarray, m: int, outputs: np.ndarray | None = None) -> None:
        self.config = config
        self.n_outputs = ve.shape[0]
        self._u_sum = np.zeros(m)
        self.healthy_command: np.ndarray | None = None  # mean command of the last window below the threshold
        self.last_score = 0.0  # s(k) of the last update
        self.watch(ve, outputs)

    def watch(self, ve: np.ndarray, outputs: np.ndarray | None = None) -> None:
        """Watch a predictor with innovation covariance `ve` from now on, on the outputs flagged in
        `outputs` (None: all; the CVs an operator took out of the controller are left out, so that a
        failed transmitter there does not trip it); fresh windows, trip cleared."""
        ve = np.asarray(ve, dtype=float)
        n = self.n_outputs
        watched = np.ones(n, dtype=bool) if outputs is None else np.asarray(outputs, dtype=bool)
        if ve.shape != (n, n) or watched.shape != (n,):
            raise ValueError(f"ve {ve.shape}, outputs {watched.shape}: the guard watches {n} outputs")
        picked = np.flatnonzero(watched)
        self.r = picked.size  # the χ² degrees of freedom per scan
        self.threshold = window_threshold(self.r, self.config) if self.r else math.inf
        # s = |L⁻¹ P e|², P picking the watched outputs and L Lᵀ their covariance: built once.
        whiten = np.linalg.inv(np.linalg.cholesky(ve[np.ix_(picked, picked)])) if self.r else np.zeros((0, 0))
        self._whiten = whiten @ np.eye(n)[picked]
        self._w = np.zeros(self.r)
        self.restart()

    def restart(self) -> None:
        """Fresh windows and no trip (a return to auto, an operator's re-arm); the last healthy command stays."""
        self.scans_in_window = 0
        self.energy = 0.0  # of the window being filled
        self.statistic = 0.0  # energy of the last completed window
        self.above = 0  # completed windows in a row above the threshold
        self.tripped = False
        self._u_sum[:] = 0.0

    def score(self, e: np.ndarray) -> float:
        """s(k) = eᵀ Ve⁻¹ e."""
        np.dot(self._whiten, e, out=self._w)
        return float(self._w @ self._w)

    def update(self, e: np.ndarray, u: np.ndarray) -> GuardTrip | None:
        """One scan: the watched innovation e(k) and the command u(k); the trip, once, when it trips.
        A non-finite innovation counts as above the threshold (it is no evidence of health)."""
        if self.tripped:
            return None
        s = self.last_score = self.score(e)
        self.energy += s if math.isfinite(s) else math.inf  # a Python float: math's test, not numpy's
        self._u_sum += u
        self.scans_in_window += 1
        if self.scans_in_window < self.config.window_scans:
            return None
        self.statistic = self.energy
        if self.energy > self.threshold:
            self.above += 1
        else:
            self.above = 0
            self.healthy_command = self._u_sum / self.scans_in_window
        self.scans_in_window, self.energy = 0, 0.0
        self._u_sum[:] = 0.0
        if self.above >= self.config.consecutive_windows:
            self.tripped = True
            return GuardTrip(self.statistic, self.threshold, self.above)
        return None


class EstimatorDiverged(BaseModel):
    """The divergence guard (service.core.divergence, docs/mpc.md) tripped: `windows` windows in a row of the
    watched innovation's energy above the threshold. The action takes effect from the next scan."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    t_s: float = Field(description="plant time of the last valid sample when the event happened")
    scan: int = Field(description="the service's scan count")
    operator_visible: Literal[True] = True
    kind: Literal["estimator_diverged"] = "estimator_diverged"
    level: Literal["ERROR"] = "ERROR"
    formulation: str = Field(description="the formulation in control that diverged (cmpc, ssmpc-a, -b, -c)")
    statistic: float = Field(description="the energy Σ eᵀ Ve⁻¹ e of the last window")
    threshold: float = Field(description="what a window's energy must exceed: margin × the χ²(r·W) quantile")
    windows: int = Field(description="windows in a row above the threshold")
    action: Literal["switch_to_cmpc", "hold"] = Field(
        description="switch_to_cmpc: a CMPC controller on the same model takes over; hold: the mean command of "
        "the last healthy window is held (the service: manual with that command, until an operator's auto)")

