"""The FTCS's FDI as the control core runs it (`Fdi`): `service.core.ftcs.FaultTolerance` on the model with
its measured disturbances as further, known inputs, and the one-step prediction a scan with a bad reading
tracks on.

- **Measured disturbances.** The FDI's predictor must know them as it knows the commands: its model is
  `InnovationsModel.with_disturbances_as_inputs()`, its input u(k−1) is [command; disturbance], and no
  actuator hypothesis is put on a disturbance (`enabled` without them). Its compensation, retained state
  and `compensate_input` speak of the manipulated inputs only, so a status, an alarm list or a state file
  never shows a disturbance as an actuator.
- **A scan without every reading** (a CV riding on its prediction, a measured disturbance held): the core
  only tracks (`track`, no test), with the missing entries filled by `predicted_measurement`, the FDI's own
  prediction of them, so that they give no innovation: the FDI never treats a predicted value as a
  measurement. Once every reading is back the core lets it track on until the innovations it keeps (its
  window and the onset search's reach, `history_length`) are all measured ones, before it tests again.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from apc_common.model import InnovationsModel
from service.core.ftcs import FaultTolerance, FtcsConfig, FtcsStep, RetainedState


def default_locations(model: InnovationsModel, config: FtcsConfig) -> list[str]:
    """What `enabled = None` means on a model with measured disturbances: every sensor, every manipulated
    input, and with `disturbance_hypothesis` every innovation channel (never a measured disturbance)."""
    kinds = [("sensor", model.output_names), ("actuator", model.input_names)]
    if config.disturbance_hypothesis:
        kinds.append(("disturbance", model.output_names))
    return [f"{kind}:{name}" for kind, names in kinds for name in names]


class Fdi(FaultTolerance):
    """FaultTolerance on the model's manipulated and measured inputs; the same interface, on the manipulated
    inputs only (`update` and `track` take [u; v], `compensate_input` takes u)."""

    def __init__(self, model: InnovationsModel, config: FtcsConfig) -> None:
        if model.nv and config.enabled is None:
            config = config.model_copy(update={"enabled": default_locations(model, config)})
        super().__init__(model.with_disturbances_as_inputs(), config, sample_time_s=model.sample_time_s)
        self.inputs = model.m
        self._hidden = frozenset(f"actuator:{n}" for n in model.disturbance_names)
        self._last_y: np.ndarray | None = None  # the measurement (deviation) of the last update or track

    # -- the manipulated inputs only ------------------------------------------------------------------

    def compensate_input(self, u: np.ndarray) -> np.ndarray:
        """uc = u + Σ b̃u of the manipulated inputs (a disturbance has no compensation)."""
        full = np.zeros(self.model.m)
        full[: self.inputs] = u
        return super().compensate_input(full)[: self.inputs]

    @property
    def compensation(self) -> dict[str, float]:
        return {k: v for k, v in super().compensation.items() if k not in self._hidden}

    def check_retained(self, state: dict[str, Any]) -> RetainedState:
        """As FaultTolerance's, on the locations it shows; the returned state names the hidden ones too (0)."""
        shown = {**state, "compensation": {k: v for k, v in state.get("compensation", {}).items()
                                           if k not in self._hidden}} if isinstance(state, dict) else state
        s = super().check_retained(shown)
        return s.model_copy(update={"compensation": s.compensation | dict.fromkeys(self._hidden, 0.0)})

    # -- the scan -----------------------------------------------------------------------------------

    def update(self, y: np.ndarray, u: np.ndarray, t_s: float) -> FtcsStep:
        self._last_y = np.array(y, dtype=float)
        return super().update(y, u, t_s)

    def track(self, y: np.ndarray, u: np.ndarray) -> None:
        self._last_y = np.array(y, dtype=float)
        super().track(y, u)

    def predicted_measurement(self, u: np.ndarray) -> np.ndarray:
        """The FDI's prediction of this scan's measurement (deviation, before its sensor compensation),
        with u = [u; v](k−1): C x̂(k|k−1) + b̃y, x̂(k|k−1) from the last scan's state and innovation
        (an entry filled with it gives a zero innovation)."""
        model = self.model
        x = self.state_estimate
        comp = -self.compensate_measurement(np.zeros(model.r))  # b̃y
        if self._last_y is not None:
            e = self.compensate_measurement(self._last_y) - model.c @ x
            x = model.phi @ x + model.gamma @ super().compensate_input(u) + model.k @ e
        return model.c @ x + comp

    def fill(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """`y` with its missing (NaN) entries replaced by `predicted_measurement`."""
        missing = np.isnan(y)
        if not missing.any():
            return y
        return np.where(missing, self.predicted_measurement(u), y)
