"""The controllers a core steps and the divergence guard's actions on them (service.core.divergence is the
guard's test): the configured controller in control, with the guard on the CMPC that replaces an SSMPC when
the guard switches (on_trip = switch_to_cmpc) and the monitor that watches a CMPC, all stepped every scan
so a switch is bumpless; a hold walks to the last healthy window's mean command at the rate limit.
`ControlCore` (service.core.controller) is built on `Guarding`."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from service.core.divergence import DivergenceGuard, EstimatorDiverged, GuardStatus
from service.core.estimator import (
    DEFAULT_Q_DISTURBANCE,
    AugmentationError,
    AugmentedModel,
    Formulation,
    Predictor,
    augment,
    innovations_predictor,
)
from service.core.ftcs import FaultTolerance, StateCorrection, signatures, state_correction
from service.core.mpc import Mpc

if TYPE_CHECKING:
    from apc_common.model import InnovationsModel
    from service.core.mpc import MpcConfig, MpcProblem


class _SignatureAtAge:
    """J of `signatures` for one kind, one age at a time, computed when asked: a state correction reads one
    age of it after an isolation, so the (horizon + 1, n, dim) array of every age is not kept (issue 30: it
    was 0.96 MB of a CSTH controller's 2.6 MB, for the two predictors it steps). The recursion is causal, so
    J(age) from a run to `age` is the same number as from a run to the horizon."""

    def __init__(self, aug: AugmentedModel, horizon: int, kind: str) -> None:
        self.aug, self.kind = aug, kind
        self.shape = (horizon + 1, aug.phi.shape[0], aug.c.shape[0] if kind == "sensor" else aug.gamma.shape[1])

    def __getitem__(self, age: int) -> np.ndarray:
        if not 0 <= age < self.shape[0]:
            raise IndexError(f"age {age} beyond the signature horizon {self.shape[0] - 1}")
        aug = self.aug
        return signatures(aug.phi, aug.gamma, aug.c, aug.k, age, self.kind)[1][age]  # type: ignore[arg-type]


class _Tracked:
    """A predictor the core steps every scan, with its FTCS state-correction signatures (J, by age)."""

    def __init__(self, aug: AugmentedModel, ftcs: FaultTolerance | None) -> None:
        self.aug = aug
        self.predictor = Predictor(aug)
        if ftcs is not None:
            horizon = ftcs.signature_horizon
            self.j_sensor = _SignatureAtAge(aug, horizon, "sensor")
            self.j_actuator = _SignatureAtAge(aug, horizon, "actuator")

    def correct(self, corrections: list[StateCorrection]) -> None:
        self.predictor.correct(state_correction(corrections, self.j_sensor, self.j_actuator))


def _monitor(model: InnovationsModel) -> AugmentedModel:
    """What watches a CMPC controller (service.core.divergence): the model with an output bias (the SSMPC-A
    form, Qη the default), whose innovation is white with a known Ve and absorbs a bias; a model whose
    output bias cannot be told from its states (an integrator) gets its own predictor."""
    try:
        return augment(model, Formulation.SSMPC_A, DEFAULT_Q_DISTURBANCE)
    except AugmentationError:
        return innovations_predictor(model)



class Guarding:
    """The controllers of a core and the guard. A mixin of ControlCore: it works on the core's model, problem,
    FTCS, last command and `clip_command`."""

    model: InnovationsModel
    mpc_config: MpcConfig
    problem: MpcProblem
    ftcs: FaultTolerance | None
    u_prev: np.ndarray
    scans: int

    def _set_up_controllers(self) -> None:
        model, mpc_config = self.model, self.mpc_config
        # The configured controller, and with the guard on: the CMPC that replaces an SSMPC when the guard
        # switches (on_trip), and the monitor that watches a CMPC (`_monitor`): set up once, stepped every scan.
        configured = _Tracked(augment(model, mpc_config.formulation, mpc_config.q_disturbance), self.ftcs)
        self._controllers: list[tuple[_Tracked, Mpc]] = [(configured, Mpc(configured.aug, self.problem))]
        guard = mpc_config.guard
        self._active = 0  # index into _controllers: the one in control
        self.guard: DivergenceGuard | None = None
        self._monitor: _Tracked | None = None
        self._guarded_outputs = np.ones(model.r, dtype=bool)  # the CVs in the controller (set_outputs_enabled)
        self._all_guarded = True  # every CV in (asked every scan: kept where the mask is set)
        if guard.enabled:
            if mpc_config.formulation is not Formulation.CMPC and guard.on_trip == "switch_to_cmpc":
                cmpc = _Tracked(augment(model, Formulation.CMPC), self.ftcs)
                self._controllers.append((cmpc, Mpc(cmpc.aug, self.problem)))
            if len(self._controllers) > 1 or mpc_config.formulation is Formulation.CMPC:
                self._monitor = _Tracked(_monitor(model), self.ftcs)
            self.guard = DivergenceGuard(guard, self._watched().aug.ve, model.m)
        self._stepped = self._stepping_order()
        self.holding: np.ndarray | None = None  # the command held after a trip (deviation), until rearm_guard
        self.trip: EstimatorDiverged | None = None  # the last trip since the last rearm_guard

    # -- the controller in force and the divergence guard -------------------------------------

    @property
    def predictor(self) -> Predictor:
        """The predictor of the controller in force."""
        return self._controllers[self._active][0].predictor

    @property
    def aug(self) -> AugmentedModel:
        return self._controllers[self._active][0].aug

    @property
    def mpc(self) -> Mpc:
        return self._controllers[self._active][1]

    @mpc.setter
    def mpc(self, mpc: Mpc) -> None:
        """Replace the MPC in control (on the same predictor), e.g. another solver for a test."""
        self._controllers[self._active] = (self._controllers[self._active][0], mpc)

    @property
    def formulation(self) -> Formulation:
        """The formulation in control: the configured one, or CMPC after the guard switched."""
        return Formulation.CMPC if self.aug.formulation is None else self.aug.formulation

    def _watched(self) -> _Tracked | None:
        """The predictor the guard watches: the controller's own when it has a Kalman Ve, else the monitor."""
        active = self._controllers[self._active][0]
        return active if active.aug.ve is not None else self._monitor

    def watched(self) -> tuple[AugmentedModel, Predictor] | None:
        """The predictor the guard watches (the controller's own with a Kalman Ve, else the monitor) and its
        augmented model, or None when there is none (a CMPC without the guard: `ensure_monitor`)."""
        tracked = self._watched()
        return None if tracked is None else (tracked.aug, tracked.predictor)

    def ensure_monitor(self) -> None:
        """Step a monitor (a predictor with a Kalman Ve, corrected by the FTCS as the others) when the
        controller in control has none and nothing else built one: the model-quality watch reads it."""
        if self._watched() is None:
            self._monitor = _Tracked(_monitor(self.model), self.ftcs)
            self._stepped = self._stepping_order()

    @property
    def held_command(self) -> np.ndarray | None:
        """The command held since the guard tripped (absolute, within the limits in force), or None."""
        return None if self.holding is None else self.clip_command(self.holding + self.model.u0)

    def release_hold(self) -> None:
        """An operator's outputs take over from the guard's hold (manual); the guard stays tripped."""
        self.holding = None

    def rearm_guard(self) -> None:
        """An operator's return to auto: the hold ends and the guard watches again from a fresh window.
        The controller in force stays (CMPC after a switch: the configured one returns with a restart)."""
        self.holding, self.trip = None, None
        if self.guard is not None:
            self.guard.restart()

    def switch_to_cmpc(self) -> bool:
        """The guard's first action with on_trip = switch_to_cmpc: the CMPC controller (tracking since the
        start) takes over from the next scan and the guard watches it (through the monitor); False if
        there is none to switch to (CMPC in control already, or on_trip = hold)."""
        if self._active + 1 >= len(self._controllers):
            return False
        self._activate(self._active + 1)
        return True

    def _reset_guard(self) -> None:
        """The configured controller in control, no hold, no trip, fresh windows (a restore)."""
        self.holding, self.trip = None, None
        self._activate(0)

    def _activate(self, index: int) -> None:
        """Controller `index` in control from now on: the predictors in stepping order, and the guard on
        what then watches it, from a fresh window."""
        self._active = index
        self._stepped = self._stepping_order()
        self._watch()

    def _watch(self) -> None:
        """The guard on the watched predictor and the CVs in the controller, from a fresh window."""
        if self.guard is not None:
            self.guard.watch(self._watched().aug.ve, self._guarded_outputs)

    def measured_for(self, tracked: _Tracked, yc: np.ndarray) -> np.ndarray:
        """What predictor `tracked` innovates on this scan: the measurement, except that the monitor rides on
        its prediction for the CVs out of the controller. Their reading is often why they are out (a failed
        transmitter); through the monitor's Kalman gain its noise moved the other CVs' innovations (±1.5 mA
        on the temperature gave the level's ±3.4 σ with the feedforward model) and tripped the guard, which
        judges the controller on the CVs in it. The controllers' own predictors keep the reading."""
        if tracked is not self._monitor or self._all_guarded:
            return yc
        return np.where(self._guarded_outputs, yc, np.nan)

    def _hold_move(self) -> np.ndarray:
        """This scan's command while holding (absolute): toward the held command by at most du_max (a hold
        is no reason to break the rate limit the MPC keeps), within the limits in force."""
        step = np.clip(self.holding - self.u_prev, -self.problem.du_max, self.problem.du_max)
        return self.clip_command(self.u_prev + step + self.model.u0)

    def guard_status(self) -> dict[str, Any] | None:
        """The guard for the service's status (service.core.divergence.GuardStatus); None: the guard is off."""
        g = self.guard
        if g is None:
            return None
        def finite(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return GuardStatus(tripped=self.trip is not None, holding=self.holding is not None,
                           formulation=self.formulation.value,
                           configured_formulation=self.mpc_config.formulation.value, statistic=finite(g.statistic),
                           threshold=finite(g.threshold), windows_above=g.above, window_energy=finite(g.energy),
                           scans_in_window=g.scans_in_window).model_dump()

    def _guard(self, t_s: float) -> tuple[float, EstimatorDiverged | None]:
        """The guard's scan, after the command: this scan's s(k), and the event when it trips (its action
        takes effect from the next scan)."""
        guard = self.guard
        trip = guard.update(self._watched().predictor.last_innovation, self.u_prev)
        score = guard.last_score
        if trip is None:
            return score, None
        diverged = self.formulation
        if self.switch_to_cmpc():
            action = "switch_to_cmpc"
        else:
            healthy = guard.healthy_command
            self.holding = np.zeros(self.model.m) if healthy is None else healthy.copy()
            action = "hold"
        self.trip = EstimatorDiverged(t_s=t_s, scan=self.scans, formulation=diverged.value, statistic=trip.statistic,
                                      threshold=trip.threshold, windows=trip.windows, action=action)
        return score, self.trip


    def _stepping_order(self) -> list[_Tracked]:
        """Every predictor the core steps, the one in control first (kept in `_stepped`: it changes only
        when another controller takes control)."""
        active = self._controllers[self._active][0]
        others = [t for t, _ in self._controllers if t is not active]
        return [active, *others, *([self._monitor] if self._monitor is not None else [])]
