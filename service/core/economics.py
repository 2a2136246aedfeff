"""The steady-state economic layer's part of the control core (service.core.optimizer is the layer): set up
from the controller's steady-state gains, stepped before the MPC each auto scan on the same offset-free
prediction (the disturbance states after this scan's measurement, compensated biases), its run-time
changes and status. `ControlCore` (service.core.controller) is built on `SteadyStateTargets`."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from service.core.estimator import steady_state_gains
from service.core.optimizer import EconomicLayer, OptimizerConfig

if TYPE_CHECKING:
    from apc_common.model import InnovationsModel
    from service.core.estimator import AugmentedModel
    from service.core.mpc import Mpc, MpcProblem


class SteadyStateTargets:
    """The layer's (u_ss, y_ss) for the MPC to track; None everywhere without an [optimizer] section."""

    model: InnovationsModel
    problem: MpcProblem
    aug: AugmentedModel
    mpc: Mpc
    scans: int
    u_prev: np.ndarray
    _controllers: list[Any]
    _active: int
    _bu: np.ndarray
    _u_low: np.ndarray
    _u_high: np.ndarray

    def _set_up_economics(self, config: OptimizerConfig | None) -> None:
        """The layer, when configured; the steady-state offset map Gd of each controller (by formulation)."""
        self.economics: EconomicLayer | None = None
        self.last_optimizer_s = 0.0  # wall time of the layer's last step (statistics, benchmarks)
        if config is None:
            return
        g, _ = steady_state_gains(self.aug)
        model = self.model
        self.economics = EconomicLayer(config, model.output_names, model.input_names, g, self.problem.u_low,
                                       self.problem.u_high, model.u0, model.y0)
        self._offset_maps = {id(t): steady_state_gains(t.aug)[1] for t, _ in self._controllers}

    def _economic_target(self, z: np.ndarray, yc: np.ndarray, r_dev: np.ndarray, t_s: float,
                         events: list[Any]) -> tuple[np.ndarray, np.ndarray] | None:
        """The layer's (u_ss, y_ss) for this scan (true inputs, deviations), its relaxation events into
        `events`; None without the layer or with it switched off. The offset is the disturbance estimate after
        this scan's measurement (z's disturbance states), as the MPC's own prediction has it."""
        econ = self.economics
        if econ is None or not econ.enabled:
            return None
        t0 = time.perf_counter()
        tracked = self._controllers[self._active][0]
        offset = self._offset_maps[id(tracked)] @ z[self.aug.n:]
        mpc = self.mpc
        y_low, y_high = mpc.output_limits()
        bu = self._bu
        target = econ.step(offset, self._u_low + bu, self._u_high + bu, y_low, y_high, r_dev, mpc.outputs_enabled,
                           bu, self.u_prev, yc)
        events += econ.relaxation_events(t_s, self.scans)
        self.last_optimizer_s = time.perf_counter() - t0
        return target

    def set_optimizer(self, enabled: bool | None = None, costs: dict[str, float] | None = None,
                      ranks: dict[str, int] | None = None, t_s: float = 0.0) -> list[Any]:
        """Run-time changes of the layer (checked by the caller); the events of the relaxations a switch-off
        ends."""
        econ = self.economics
        if econ is None:
            raise ValueError("optimizer: no [optimizer] section is configured for this service")
        events: list[Any] = []
        if costs:
            econ.set_costs(costs)
        if ranks:
            econ.set_ranks(ranks)
        if enabled is not None and enabled != econ.enabled:
            econ.enabled = enabled
            econ.reset()
            if not enabled:
                events = econ.relaxation_events(t_s, self.scans, end_all=True)
        return events

    def ranked_constraints(self) -> list[str]:
        """The layer's CV constraints ("<cv>:<low|high|setpoint>": its alarms' subjects); none without it."""
        if self.economics is None:
            return []
        low, high = self.mpc.output_limits()
        exists = {"low": np.isfinite(low), "high": np.isfinite(high), "setpoint": ~self.economics.zone_mask}
        return [key for key in self.economics.ranks
                if exists[key.rpartition(":")[2]][self.model.output_names.index(key.rpartition(":")[0])]]

    def optimizer_status(self) -> dict[str, Any] | None:
        """The layer for the service's status (service.core.optimizer.OptimizerStatus); None: none configured."""
        return None if self.economics is None else self.economics.status()
