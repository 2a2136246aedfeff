"""One scan of the numeric core: compensate → estimate → optimise (pure, no I/O).

`ControlCore` composes the FTCS layer (service.core.ftcs), the controller's predictor
(service.core.estimator) and the MPC (service.core.mpc). It takes absolute engineering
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
 Measured disturbances (a model with Γd) are set on every predictor before 3 (`Known.disturbances`; a bad
 reading holds the last good one) and are inputs of the FDI's model (service.core.fdi). A CV without a
 good reading (NaN in y) rides on its prediction: it gives no innovation, and the MPC sees the
 prediction; on such scans, and on those with a disturbance held, the FDI only tracks, and once every
 reading is back it tracks until the innovations it holds (its window and the onset search's reach) are
 measured ones. `Known.setpoints` / `Known.forecast`: a setpoint trajectory and a
 disturbance forecast the MPC sees over its horizon (service.core.preview).
 6. guard (auto only, `MpcConfig.guard`, service.core.divergence): the watched innovation's windowed
    energy. When it trips, the core walks to the mean command of the last healthy window, within the
    limits and at most du_max a scan, and holds it until `release_hold` or `rearm_guard` (the
    supervisor: manual; an operator's set_mode ends the hold, auto re-arms). With on_trip =
    switch_to_cmpc an SSMPC controller is first replaced by a CMPC one on the same model (its
    predictor has tracked every scan, so the switch is bumpless), which holds if it diverges too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from apc_common.model import InnovationsModel
from service.core.economics import SteadyStateTargets
from service.core.estimator import has_nan
from service.core.fdi import Fdi
from service.core.feedforward import Known, KnownInputs
from service.core.ftcs import FtcsConfig, FtcsStep, history_length
from service.core.guarding import Guarding
from service.core.mpc import MpcConfig, MpcProblem, MpcResult, MpcStatus
from service.core.optimizer import OptimizerConfig
from service.core.preview import ForecastMap, Preview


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
    guard_score: float | None = None  # the guard's s(k) = eᵀ Ve⁻¹ e this scan (None: the guard did not look)


class ControlCore(Guarding, SteadyStateTargets, KnownInputs):
    """Set up once from a model and tunings; `scan` once per period."""

    def __init__(
        self, model: InnovationsModel, mpc_config: MpcConfig, ftcs_config: FtcsConfig | None = None,
        ftcs_enabled: bool = True, ftcs_settle_scans: int = 0, limitable_outputs: np.ndarray | None = None,
        optimizer: OptimizerConfig | None = None,
    ) -> None:
        self.model = model
        self.mpc_config = mpc_config
        self.problem = MpcProblem.from_config(mpc_config, model, limitable_outputs)
        self.ftcs = Fdi(model, ftcs_config) if ftcs_config is not None else None
        self.ftcs_enabled = ftcs_enabled and self.ftcs is not None
        self._set_up_controllers()
        self.scans = 0  # the core's own count (events carry it; the supervisor puts its scan count instead)
        self.u_prev = np.zeros(model.m)  # last applied command, deviation
        # The input bounds in force (deviation): the configured limits until `set_limits`.
        self._u_low, self._u_high = self.problem.u_low.copy(), self.problem.u_high.copy()
        self._bu = np.zeros(model.m)  # actuator compensation in force in the MPC
        self._bu_any = False  # whether any of it is non-zero (asked every scan; set where _bu is)
        self.ftcs_settle_scans = ftcs_settle_scans
        self.settling = ftcs_settle_scans  # scans left in which the FDI predictor only tracks
        self._set_up_economics(optimizer)
        self._v = np.zeros(model.nv)  # measured disturbances in force (deviation): the last good readings
        self._unmeasured = False  # the last scan lacked a reading (the FDI settles once all are back)
        self._forecasts: ForecastMap | None = None  # built on the first forecast

    def start_settling(self) -> None:
        """From now on the FDI predictor tracks the plant for `ftcs_settle_scans` scans before it
        tests anything (a start, a restart, a return to auto): its initial state, or the one the
        manual or fallback period left, settles without raising an alarm. The guard starts fresh
        windows too (a manual or fallback period is no evidence either way)."""
        self.settling = self.ftcs_settle_scans
        if self.guard is not None and not self.guard.tripped:
            self.guard.restart()
        if self.economics is not None:
            self.economics.reset()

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
        for _, mpc in self._controllers:
            mpc.set_limits(np.asarray(u_low) - model.u0, np.asarray(u_high) - model.u0,
                           np.asarray(y_low) - model.y0, np.asarray(y_high) - model.y0)
        self._u_low, self._u_high = np.asarray(u_low) - model.u0, np.asarray(u_high) - model.u0

    def output_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The output limits in force (absolute; ±inf: none)."""
        low, high = self.mpc.output_limits()
        return low + self.model.y0, high + self.model.y0

    def set_outputs_enabled(self, enabled: np.ndarray) -> None:
        """Outputs in the controller's cost and limits (True) or left out (False; still predicted). The
        guard watches the enabled ones only (fresh windows when that changes)."""
        for _, mpc in self._controllers:
            mpc.set_outputs_enabled(enabled)
        enabled = np.asarray(enabled, dtype=bool)
        if not np.array_equal(enabled, self._guarded_outputs):
            self._guarded_outputs = enabled.copy()
            self._all_guarded = bool(enabled.all())
            self._watch()

    @property
    def actuator_offset(self) -> np.ndarray:
        """The actuator compensation in force in the MPC (deviation; true input = command + it)."""
        return self._bu.copy()

    def _actuator_compensation(self) -> np.ndarray:
        if not self.ftcs_enabled:
            return np.zeros(self.model.m)
        return self.ftcs.compensate_input(np.zeros(self.model.m))

    def _sync_input_offset(self) -> None:
        bu = self._actuator_compensation()
        if not np.array_equal(bu, self._bu):
            self._bu, self._bu_any = bu, bool(bu.any())
            for _, mpc in self._controllers:
                mpc.set_input_offset(bu)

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
        self, y: np.ndarray, setpoint: np.ndarray, t_s: float, manual_u: np.ndarray | None = None, *,
        applied_u: np.ndarray | None = None, input_in_force: np.ndarray | None = None, known: Known | None = None,
        propose: bool = False,
    ) -> ScanResult:
        """One period: y measured outputs, setpoint, manual_u the operator's outputs (manual mode).

        `applied_u`: the plant's read-back of the input it applied over the step that ended at y
        (absolute; None: the command last returned is taken as applied). The predictors were committed
        with that command; where the plant applied something else (a command that reached it late, its
        own rate limit or range clip, a DCS output the operator holds) they are corrected to what it
        applied, and this scan's rate limit starts from it.
        `input_in_force`: a sample caught up behind a newer one in the same scan: the plant held this
        input after it (the command published while the core waited), so the core steps with it, plans
        nothing and does not guard; only the newest sample's move is published.
        `known`: measured disturbances, setpoint trajectory, forecast. `propose`: the move is only proposed
        (commissioning), so the guard does not judge it."""
        model = self.model
        self.scans += 1
        if applied_u is not None:
            self._take_applied(np.asarray(applied_u, dtype=float) - model.u0)
        y = np.asarray(y, dtype=float)
        y_dev, events, known = y - model.y0, [], known or Known()
        good_v, missing_y = self._good_readings(known.disturbances), has_nan(y)
        held_v = good_v.size > 0 and not good_v.all()  # a measured disturbance without a good reading
        step, yc = self._compensate(y_dev, t_s, events, missing_y or held_v)  # 1–2.
        tracked = self._stepped
        if good_v.size and good_v.any():
            self._read(np.asarray(known.disturbances, dtype=float), good_v)
        zs = [t.predictor.innovate(self.measured_for(t, yc))[1] for t in tracked]  # 3. estimate
        e = self.predictor.last_innovation
        if missing_y:  # a CV without a good reading: the MPC sees its prediction
            yc = np.where(np.isnan(yc), self.aug.c @ self.predictor.x, yc)
        # The MPC and the predictor work with true inputs (command + actuator compensation);
        # without compensation in force the two are the same array and no adds are spent.
        bu = self._bu if self._bu_any else None
        # The guard judges the controller, in auto only, on the scans whose move goes out.
        guarded = manual_u is None and self.holding is None and input_in_force is None and not propose
        if input_in_force is not None:
            manual_u = input_in_force
        elif self.holding is not None:
            manual_u = self._hold_move()
        r_dev = np.asarray(setpoint, dtype=float) - model.y0
        target = self._economic_target(zs[0], yc, r_dev, t_s, events) if manual_u is None else None
        res, u_dev, u_true_dev = self._move(zs[0], yc, r_dev, manual_u, bu, target, self._preview(known, r_dev))
        for t, z_t in zip(tracked, zs, strict=True):  # 5. commit the input the plant receives
            t.predictor.commit(z_t, u_true_dev)
        self.u_prev = u_dev
        score = None
        if guarded and self.guard is not None:  # 6. guard
            score, diverged = self._guard(t_s)
            events += [diverged] if diverged is not None else []
        u = u_dev + model.u0
        return ScanResult(
            u=u, u_true=u if bu is None else u_true_dev + model.u0,
            y_compensated=y if yc is y_dev else yc + model.y0,
            innovation=e.copy(), mpc=res, ftcs=step, events=events, guard_score=score,
        )

    def _compensate(self, y_dev: np.ndarray, t_s: float, events: list[Any],
                    unmeasured: bool) -> tuple[FtcsStep | None, np.ndarray]:
        """The FDI step on y(k) with u(k−1) (and the disturbances over it): tracking only while settling or
        without every reading (`unmeasured`, the missing ones filled with its own prediction; a window of
        settling once they are all back); its state corrections to every predictor, and the compensated
        measurement (FTCS off: the raw one, the FDI predictor still tracking)."""
        if self.ftcs is None:
            return None, y_dev
        u = np.concatenate([self.u_prev, self._v]) if self.model.nv else self.u_prev
        if not unmeasured and self._unmeasured:  # every reading back: not tested before it has settled and
            # the innovations it keeps (the window and the onset search's reach) are all measured ones
            self.settling = max(self.settling, history_length(self.ftcs.config.window))
        self._unmeasured = unmeasured
        if self.ftcs_enabled and self.settling == 0 and not unmeasured:
            step = self.ftcs.update(y_dev, u, t_s)
            events.extend(step.events)
            if step.corrections:
                for t in self._stepped:
                    t.correct(step.corrections)
            self._sync_input_offset()
            return step, self.ftcs.compensate_measurement(y_dev)
        if self.ftcs_enabled and self.settling > 0 and not unmeasured:
            self.settling -= 1
        self.ftcs.track(self.ftcs.fill(y_dev, u), u)
        return None, self.ftcs.compensate_measurement(y_dev) if self.ftcs_enabled else y_dev

    def _move(self, z: np.ndarray, yc: np.ndarray, r_dev: np.ndarray, manual_u: np.ndarray | None,
              bu: np.ndarray | None, target: tuple[np.ndarray, np.ndarray] | None = None,
              preview: Preview | None = None) -> tuple[MpcResult | None, np.ndarray, np.ndarray]:
        """4. optimise: the MPC's move (auto), or the given input (manual, a hold, an input in force), within
        the limits in force; (the MPC's result or None, command, true input), deviations. `target`: the
        steady-state layer's (u_ss, y_ss), which the MPC tracks instead of the setpoint and its own target."""
        if manual_u is None:
            u_prev_true = self.u_prev if bu is None else self.u_prev + bu
            r, us = (r_dev, None) if target is None else (target[1], target[0])
            res = self.mpc.solve(z, yc, r, u_prev_true, self.predictor.disturbance, us, preview)
            return res, (res.u if bu is None else res.u - bu), res.u
        u_dev = self.clip_command(np.asarray(manual_u, dtype=float)) - self.model.u0
        self.mpc.reset_plan()
        return None, u_dev, (u_dev if bu is None else u_dev + bu)

    def _take_applied(self, u_dev: np.ndarray) -> None:
        """The input the plant applied over the last step (deviation) in place of the command the
        predictors were committed with: x̂a(k|k−1) moves by Γa (u_applied − u_committed); a vector update,
        and none at all when the two agree (the usual case)."""
        delta = u_dev - self.u_prev
        if not delta.any():
            return
        for t in self._stepped:
            t.predictor.correct(t.aug.gamma @ delta)
        self.u_prev = u_dev

    def hold(self, u: np.ndarray) -> None:
        """A scan without a usable measurement: the command u was applied; the predictors run open loop."""
        u_dev = np.asarray(u, dtype=float) - self.model.u0
        for t in self._stepped:
            p = t.predictor
            z = t.aug.phi @ p.x
            p.commit(z, u_dev + self._bu)
        self.u_prev = u_dev
        for _, mpc in self._controllers:
            mpc.reset_plan()

    def predicted_outputs(self) -> np.ndarray:
        """ŷ(k+j|k) of the last plan, absolute (p × r); for traces."""
        return self.mpc.predicted_outputs(self.predictor.x - self.aug.gamma @ (self.u_prev + self._bu)) + self.model.y0

    def planned_input(self) -> np.ndarray | None:
        """The command the last plan settles at (its last move, held to the horizon's end), absolute and
        within the limits in force; None without a plan (manual, a hold). For traces."""
        end = self.mpc.plan_end()
        return None if end is None else self.clip_command(end - self._bu + self.model.u0)

    # -- restart survival -----------------------------------------------------------------

    def retained_state(self) -> dict[str, Any]:
        # The configured controller's predictor: a restart resumes with the configured formulation.
        configured = self._controllers[0][0].predictor
        state: dict[str, Any] = {"x": configured.x.tolist(), "u_prev": self.u_prev.tolist()}
        if self.ftcs is not None:
            state["ftcs"] = self.ftcs.retained_state()
        return state

    def check_retained(self, state: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(x, u_prev) of `state`, with its FTCS part checked too; raises ValueError (or KeyError for
        a missing part) naming what does not fit. Changes nothing."""
        x = np.asarray(state["x"], dtype=float)
        u_prev = np.asarray(state["u_prev"], dtype=float)
        configured = self._controllers[0][0].predictor
        if x.shape != configured.x.shape or u_prev.shape != self.u_prev.shape or not (
            np.all(np.isfinite(x)) and np.all(np.isfinite(u_prev))
        ):
            raise ValueError("retained state does not fit this model (x / u_prev shape or values)")
        if self.ftcs is not None and "ftcs" in state:
            self.ftcs.check_retained(state["ftcs"])
        return x, u_prev

    def restore(self, state: dict[str, Any]) -> None:
        """Restore from `retained_state()`; raises as `check_retained` does, changing nothing."""
        x, u_prev = self.check_retained(state)
        self._reset_guard()  # the state is the configured controller's; a hold or a trip of before is not
        first = self._controllers[0][0]
        configured = first.predictor
        configured.x[:] = x
        self._v = x[first.aug.measured].copy()
        # The other predictors share the model's states and measured disturbances (their artificial
        # disturbance states start at 0).
        for t in self._stepped:
            if t.predictor is not configured:
                t.predictor.x[:] = 0.0
                t.predictor.x[: self.model.n] = x[: self.model.n]
                t.predictor.x[t.aug.measured] = self._v
        self.u_prev = u_prev
        if self.ftcs is not None and "ftcs" in state:
            self.ftcs.restore(state["ftcs"])
        self._sync_input_offset()


__all__ = ["ControlCore", "Known", "MpcStatus", "ScanResult"]
