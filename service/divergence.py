"""A guard for a diverging estimator or closed loop (issue 20): pure, set up once, vectors per scan.

What it watches is a predictor's innovation e(k) normalised by that predictor's steady-state
innovation covariance Ve: s(k) = e(k)ᵀ Ve⁻¹ e(k), χ²(r) while the predictor's model fits the plant
and the loop behaves. Over a window of W scans the energy E = Σ s(k) is then χ²(r·W); the threshold of
one window is `margin` times its (1 − level) quantile. A bias fault or a large disturbance step
puts a burst into the innovations that the predictor absorbs within about one window (its
disturbance states are integrators); a loop that is unstable or limit-cycles keeps the innovations
large window after window. So the guard trips only when `consecutive_windows` windows in a row are
above the threshold.

Which predictor (service.controller decides): an SSMPC-A/B/C controller's own augmented predictor,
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
    on_trip: Literal["switch_to_cmpc", "hold"] = Field(
        "switch_to_cmpc", description="what a trip of an SSMPC does first: switch to the CMPC that tracked "
        "the plant (hold if that diverges too), or hold at once; a CMPC always holds. A loop that "
        "oscillates but stays bounded under SSMPC can do worse under CMPC on the same wrong model "
        "(docs/mpc.md)")


class GuardStatus(BaseModel):
    """The guard in the service's status (`guard`; null: the guard is off)."""

    model_config = ConfigDict(extra="forbid")

    tripped: bool = Field(description="it tripped since the last re-arm (an operator's set_mode auto)")
    holding: bool = Field(description="it holds the last healthy window's mean command (the service: manual)")
    formulation: str = Field(description="the formulation in control (cmpc after a switch)")
    configured_formulation: str
    statistic: float = Field(description="energy Σ eᵀ Ve⁻¹ e of the last completed window")
    threshold: float = Field(description="what a window's energy must exceed")
    windows_above: int = Field(description="completed windows in a row above the threshold")
    window_energy: float = Field(description="energy of the window being filled")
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

    def __init__(self, config: GuardConfig, ve: np.ndarray, m: int) -> None:
        self.config = config
        self.r = ve.shape[0]
        self.threshold = window_threshold(self.r, config)
        self._u_sum = np.zeros(m)
        self._w = np.zeros(self.r)
        self.healthy_command: np.ndarray | None = None  # mean command of the last window below the threshold
        self.last_score = 0.0  # s(k) of the last update
        self.watch(ve)

    def watch(self, ve: np.ndarray) -> None:
        """Watch a predictor with innovation covariance `ve` from now on (fresh windows, trip cleared)."""
        ve = np.asarray(ve, dtype=float)
        if ve.shape != (self.r, self.r):
            raise ValueError(f"ve: shape {ve.shape}, the guard watches {self.r} outputs")
        # s = |L⁻¹ e|² with Ve = L Lᵀ: the whitening matrix is built once.
        self._whiten = np.linalg.inv(np.linalg.cholesky(ve))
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
        self.energy += s if np.isfinite(s) else np.inf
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
