"""One scan of the numeric core: compensate → estimate → optimise (pure, no I/O).

`ControlCore` composes the FTCS layer (service.ftcs), the controller's predictor
(service.estimator) and the MPC (service.mpc). It takes absolute engineering
values, works in deviation variables inside, and returns the absolute command.
The daemon, the lock-step simulator and the tests all drive this same object.

Order inside `scan` (k is this scan, u(k−1) the command applied last scan):

 1. FDI: `ftcs.update(y(k), u(k−1))` — may confirm and isolate a fault, change the
    cumulative compensation and ask for state corrections; the controller's
    predictor is corrected with its own signatures J (Φa, Γa, Ca, Ka).
 2. compensate: yc = y − b̃y;  the MPC plans in true-input space u + b̃u.
 3. estimate: e(k) = yc − Ca x̂a(k|k−1), z = Φa x̂a + Ka e.
 4. optimise: MPC (auto) or the operator's outputs (manual), always within limits.
 5. commit: x̂a(k+1|k) = z + Γa (u(k) + b̃u), so the estimator tracks the input
    actually applied in either mode (bumpless return to auto).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.estimator import Predictor, augment
from service.ftcs import FaultTolerance, FtcsConfig, FtcsStep, signatures, state_correction
from service.model import InnovationsModel
from service.mpc import Mpc, MpcConfig, MpcProblem, MpcResult, MpcStatus


@dataclass
class ScanResult:
    """What one scan decided; absolute engineering units unless named *_dev."""

    u: np.ndarray  # command to publish
    u_true: np.ndarray  # input the plant is believed to receive (command + actuator compensation)
    y_compensated: np.ndarray
    innovation: np.ndarray  # controller predictor's e(k)
    mpc: MpcResult | None  # None in manual mode
    ftcs: FtcsStep | None  # None when FTCS is off
    events: list[Any] = field(default_factory=list)


class ControlCore:
    """Set up once from a model and tunings; `scan` once per period."""

    def __init__(
        self, model: InnovationsModel, mpc_config: MpcConfig, ftcs_config: FtcsConfig | None = None,
        ftcs_enabled: bool = True, ftcs_settle_scans: int = 0, limitable_outputs: np.ndarray | None = None,
    ) -> None:
        self.model = model
        self.mpc_config = mpc_config
        self.aug = augment(model, mpc_config.formulation, mpc_config.q_disturbance)
        self.problem = MpcProblem.from_config(mpc_config, model, limitable_outputs)
        self.predictor = Predictor(self.aug)
        self.mpc = Mpc(self.aug, self.problem)
        self.ftcs = FaultTolerance(model, ftcs_config) if ftcs_config is not None else None
        self.ftcs_enabled = ftcs_enabled and self.ftcs is not None
        if self.ftcs is not None:
            horizon = self.ftcs.signature_horizon
            a = self.aug
            self._j_sensor = signatures(a.phi, a.gamma, a.c, a.k, horizon, "sensor")[1]
            self._j_actuator = signatures(a.phi, a.gamma, a.c, a.k, horizon, "actuator")[1]
        self.u_prev = np.zeros(model.m)  # last applied command, deviation
        # The input bounds in force (deviation): the configured limits until `set_limits`.
        self._u_low, self._u_high = self.problem.u_low.copy(), self.problem.u_high.copy()
        self._bu = np.zeros(model.m)  # actuator compensation in force in the MPC
        self.ftcs_settle_scans = ftcs_settle_scans
        self.settling = ftcs_settle_scans  # scans left in which the FDI predictor only tracks

    def start_settling(self) -> None:
        """From now on the FDI predictor tracks the plant for `ftcs_settle_scans` scans before it
        tests anything (a start, a restart, a return to auto): its initial state, or the one the
        manual or fallback period left, settles without raising an alarm."""
        self.settling = self.ftcs_settle_scans

    # -- limits and compensation --------------------------------------------------------

    @property
    def u_low(self) -> np.ndarray:
        """The input bounds in force (absolute): the configured limits, or those of `set_limits`."""
        return self._u_low + self.model.u0

    @property
    def u_high(self) -> np.ndarray:
        return self._u_high + self.model.u0

    def clip_command(self, u: np.ndarray) -> np.ndarray:
        """Absolute command clipped to the hard input limits in force."""
        return np.clip(u, self.u_low, self.u_high)

    def set_limits(self, u_low: np.ndarray, u_high: np.ndarray, y_low: np.ndarray, y_high: np.ndarray) -> None:
        """The limits in force from this scan on (absolute; ±inf: none); an input with low = high is held."""
        model = self.model
        self.mpc.set_limits(np.asarray(u_low) - model.u0, np.asarray(u_high) - model.u0,
                            np.asarray(y_low) - model.y0, np.asarray(y_high) - model.y0)
        self._u_low, self._u_high = np.asarray(u_low) - model.u0, np.asarray(u_high) - model.u0

    def output_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The output limits in force (absolute; ±inf: none)."""
        low, high = self.mpc.output_limits()
        return low + self.model.y0, high + self.model.y0

    def set_outputs_enabled(self, enabled: np.ndarray) -> None:
        """Outputs in the controller's cost and limits (True) or left out (False; still predicted)."""
        self.mpc.set_outputs_enabled(enabled)

    def _actuator_compensation(self) -> np.ndarray:
        if not self.ftcs_enabled:
            return np.zeros(self.model.m)
        return self.ftcs.compensate_input(np.zeros(self.model.m))

    def _sync_input_offset(self) -> None:
        bu = self._actuator_compensation()
        if not np.array_equal(bu, self._bu):
            self._bu = bu
            self.mpc.set_input_offset(bu)

    def set_ftcs(self, enabled: bool) -> None:
        """Switch FTCS on or off. Off: raw measurements and commands are used (no compensation in
        force, none forgotten); the FDI predictor keeps tracking so that switching on is bumpless."""
        if enabled and self.ftcs is None:
            raise ValueError("ftcs: not configured")
        self.ftcs_enabled = enabled
        self._sync_input_offset()

    def reset_compensation(self, location: str, t_s: float) -> list[Any]:
        """Operator reset of one location's cumulative compensation (raises ValueError if unknown)."""
        if self.ftcs is None:
            raise ValueError("ftcs: not configured")
        events = self.ftcs.reset(location, t_s)
        self._sync_input_offset()
        return events

    # -- the scan -------------------------------------------------------------------------

    def scan(
        self, y: np.ndarray, setpoint: np.ndarray, t_s: float, manual_u: np.ndarray | None = None
    ) -> ScanResult:
        """One period: y measured outputs, setpoint, manual_u the operator's outputs (manual mode)."""
        model = self.model
        y = np.asarray(y, dtype=float)
        y_dev = y - model.y0
        r_dev = np.asarray(setpoint, dtype=float) - model.y0
        events: list[Any] = []
        step = None
        if self.ftcs_enabled and self.settling > 0:
            self.settling -= 1
            self.ftcs.track(y_dev, self.u_prev)
            yc = self.ftcs.compensate_measurement(y_dev)
        elif self.ftcs_enabled:
            step = self.ftcs.update(y_dev, self.u_prev, t_s)
            events.extend(step.events)
            if step.corrections:
                self.predictor.correct(state_correction(step.corrections, self._j_sensor, self._j_actuator))
            self._sync_input_offset()
            yc = self.ftcs.compensate_measurement(y_dev)
        else:
            if self.ftcs is not None:
                self.ftcs.track(y_dev, self.u_prev)
            yc = y_dev
        e, z = self.predictor.innovate(yc)
        # The MPC and the predictor work with true inputs (command + actuator compensation);
        # without compensation in force the two are the same array and no adds are spent.
        bu = self._bu if self._bu.any() else None
        if manual_u is None:
            u_prev_true = self.u_prev if bu is None else self.u_prev + bu
            res = self.mpc.solve(z, yc, r_dev, u_prev_true, self.predictor.disturbance)
            u_true_dev = res.u
            u_dev = u_true_dev if bu is None else u_true_dev - bu
        else:
            res = None
            u_dev = self.clip_command(np.asarray(manual_u, dtype=float)) - model.u0
            u_true_dev = u_dev if bu is None else u_dev + bu
            self.mpc.reset_plan()
        self.predictor.commit(z, u_true_dev)
        self.u_prev = u_dev
        u = u_dev + model.u0
        return ScanResult(
            u=u, u_true=u if bu is None else u_true_dev + model.u0,
            y_compensated=y if yc is y_dev else yc + model.y0,
            innovation=e.copy(), mpc=res, ftcs=step, events=events,
        )

    def hold(self, u: np.ndarray) -> None:
        """A scan without a usable measurement: the command u was applied; the predictor runs open loop."""
        u_dev = np.asarray(u, dtype=float) - self.model.u0
        z = self.aug.phi @ self.predictor.x
        self.predictor.commit(z, u_dev + self._bu)
        self.u_prev = u_dev
        self.mpc.reset_plan()

    def predicted_outputs(self) -> np.ndarray:
        """ŷ(k+j|k) of the last plan, absolute (p × r); for traces."""
        return self.mpc.predicted_outputs(self.predictor.x - self.aug.gamma @ (self.u_prev + self._bu)) + self.model.y0

    # -- restart survival -----------------------------------------------------------------

    def retained_state(self) -> dict[str, Any]:
        state: dict[str, Any] = {"x": self.predictor.x.tolist(), "u_prev": self.u_prev.tolist()}
        if self.ftcs is not None:
            state["ftcs"] = self.ftcs.retained_state()
        return state

    def check_retained(self, state: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(x, u_prev) of `state`, with its FTCS part checked too; raises ValueError (or KeyError for
        a missing part) naming what does not fit. Changes nothing."""
        x = np.asarray(state["x"], dtype=float)
        u_prev = np.asarray(state["u_prev"], dtype=float)
        if x.shape != self.predictor.x.shape or u_prev.shape != self.u_prev.shape or not (
            np.all(np.isfinite(x)) and np.all(np.isfinite(u_prev))
        ):
            raise ValueError("retained state does not fit this model (x / u_prev shape or values)")
        if self.ftcs is not None and "ftcs" in state:
            self.ftcs.check_retained(state["ftcs"])
        return x, u_prev

    def restore(self, state: dict[str, Any]) -> None:
        """Restore from `retained_state()`; raises as `check_retained` does, changing nothing."""
        x, u_prev = self.check_retained(state)
        self.predictor.x[:] = x
        self.u_prev = u_prev
        if self.ftcs is not None and "ftcs" in state:
            self.ftcs.restore(state["ftcs"])
        self._sync_input_offset()


__all__ = ["ControlCore", "MpcStatus", "ScanResult"]
