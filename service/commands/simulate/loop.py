"""The lock-step closed loop: a scenario's plant (plant_emulator.scenario) and the very scan the service
runs (service.scan.supervisor.Supervisor: intake, modes, the core, guard, alarms), stepped together with
no bus and no clock, so a run is a pure function of its setup and seed and the studies run the daemon's
scan without its I/O.

- The configuration is the setup's (`service_config`): the service TOML's with `--config`, else the
  shipped plant's paper tuning with the service's defaults around it; setpoints are the config's or the
  model's operating point y0, for the whole run; Δu(0) is taken from u0 (the plant starts at its
  nominal inputs, as the core's u_prev does).
- Each sample goes in as the emulator sends it: the measured values (a dropped-out sensor absent) and
  the read-backs of the inputs applied over the step that ended at it. A scan without a valid sample
  is the service's (hold, and after `[fallback] after_scans` such scans, fallback); such scans are counted.
- The divergence guard acts as in the service: a switch to CMPC, or a hold of the last healthy window's
  mean command (manual), which lasts to the end of the run (no operator re-arms it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from apc_common.wire import Measurement
from plant_emulator.scenario import Sample, ScenarioPlant
from service.commands.simulate.setup import Setup, check_fit, service_config
from service.scan.supervisor import Supervisor
from service.scan.trace import ScanTrace, TraceEvent, scan_trace, trace_event


@dataclass
class ClosedLoopRun:
    """What one closed-loop run produced: arrays per scan k = 0 … K−1 (absolute engineering
    units), the events, and, when recorded, the operator traces of each computed scan."""

    t_s: np.ndarray  # (K,)
    y_true: np.ndarray  # (K, r) noise- and fault-free controlled outputs
    setpoint: np.ndarray  # (K, r)
    u: np.ndarray  # (K, m) commands
    events: list[dict[str, Any]]
    held_scans: int = 0
    clipped: int = 0
    compensation_final: dict[str, float] = field(default_factory=dict)  # in force at the end (FTCS on)
    compensation_interval_95: dict[str, list[float]] = field(default_factory=dict)  # of those estimated
    traces: list[ScanTrace] = field(default_factory=list)
    trace_events: list[TraceEvent] = field(default_factory=list)
    # The divergence guard (service.core.divergence), per scan: s(k) (NaN: it did not look) and the energy of
    # the last completed window; its threshold; the formulation in control at the end.
    guard_score: np.ndarray | None = None
    guard_statistic: np.ndarray | None = None
    guard_threshold: float | None = None
    formulation_final: str | None = None
    # The steady-state layer (service.core.optimizer), per scan: its targets (K × (m + r): the MVs' commands,
    # then the CVs; NaN where it did not run) and objective_now; None: no [optimizer] section.
    ss_targets: np.ndarray | None = None
    optimizer_objective: np.ndarray | None = None
    optimizer_final: dict[str, Any] | None = None  # its status at the end (service.core.optimizer.OptimizerStatus)

    def ss_target_final(self, input_names: tuple[str, ...], output_names: tuple[str, ...]) -> dict[str, float] | None:
        """The layer's targets at the last scan it ran, by name (None: no layer, or it never ran)."""
        if self.ss_targets is None:
            return None
        ran = np.flatnonzero(np.isfinite(self.ss_targets[:, 0]))
        if ran.size == 0:
            return None
        return dict(zip((*input_names, *output_names), map(float, self.ss_targets[ran[-1]]), strict=True))
    kpi_final: dict[str, Any] | None = None  # status.kpi at the end of the run (docs/kpi.md)


def sample_message(plant_id: str, s: Sample) -> Measurement:
    """A lock-step sample as the emulator publishes it (its values are the plant's own: not re-validated)."""
    return Measurement.model_construct(plant_id=plant_id, seq=s.seq, t_s=s.t_s, values=s.measured, wall_time=None,
                                       inputs=s.commands)


def simulate(setup: Setup, ftcs_enabled: bool, seed: int, record: bool = False,
             requests: dict[int, list[dict[str, Any]]] | None = None) -> ClosedLoopRun:
    """Run the scenario once in closed loop with plant seed `seed`. `record` also keeps the
    operator traces and event lines of the computed scans (for recordings). `requests`: operator
    requests (as sent on the ops key) applied before the scan of each index, as an operator would between
    two scans; their events (op_applied / op_rejected) are among the run's."""
    model = setup.model
    sp = ScenarioPlant(setup.scenario, seed=seed)
    check_fit(model, sp)
    config = service_config(setup, ftcs_enabled)
    sup = Supervisor(config, model)
    core = sup.core
    names = model.output_names
    n = sp.n_samples
    run = ClosedLoopRun(np.zeros(n), np.zeros((n, model.r)), np.tile(sup.setpoints, (n, 1)), np.zeros((n, model.m)),
                        [])
    guard = core.guard
    if guard is not None:
        run.guard_score, run.guard_statistic = np.full(n, np.nan), np.zeros(n)
        run.guard_threshold = guard.threshold
    econ = core.economics
    if econ is not None:
        run.ss_targets, run.optimizer_objective = np.full((n, model.m + model.r), np.nan), np.full(n, np.nan)
    s = sp.sample()
    for k in range(n):
        for request in (requests or {}).get(k, []):
            _, applied, _ = sup.handle_op(json.dumps(request).encode())
            run.events.extend(e.model_dump(mode="json") for e in applied)
        out = sup.scan([sample_message(config.plant_id, s)])
        u = sup.last_command if out.command is None else np.array([out.command[i] for i in sup.inputs])
        res = out.result
        run.events.extend(e.model_dump(mode="json") for e in out.events)
        if res is None:
            run.held_scans += 1
        elif guard is not None and res.guard_score is not None:
            run.guard_score[k] = res.guard_score
        if record and res is not None:
            _record(run, sup, s, k, u, out)
        if guard is not None:
            run.guard_statistic[k] = guard.statistic
        if econ is not None and res is not None and res.mpc is not None and (now := econ.targets()) is not None:
            run.ss_targets[k] = np.concatenate(now[:2])
            run.optimizer_objective[k] = np.nan if now[2] is None else now[2]
        run.t_s[k] = s.t_s
        run.setpoint[k] = sup.setpoints
        run.y_true[k] = [s.true_outputs[name] for name in names]
        run.u[k] = u
        if k < n - 1:
            s = sp.apply(u)
    run.clipped = sp.clipped
    run.compensation_final = dict(core.ftcs.compensation) if core.ftcs_enabled else {}
    run.compensation_interval_95 = dict(core.ftcs.compensation_interval_95) if core.ftcs_enabled else {}
    run.formulation_final = core.formulation.value
    run.optimizer_final = core.optimizer_status()
    run.kpi_final = sup.kpi.status()
    return run


def _record(run: ClosedLoopRun, sup: Supervisor, s: Sample, k: int, u: np.ndarray, out: Any) -> None:
    """The operator trace and the event lines of scan k (sample `s`, command `u`, the scan's outcome `out`)."""
    names = sup.core.model.output_names
    y = np.array([s.measured.get(name, np.nan) for name in names])  # a dropped-out CV: NaN
    truth = np.array([s.true_outputs[name] for name in names])
    run.traces.append(scan_trace(sup.core, out.result, scan=k, t_s=s.t_s, measured=y, truth=truth,
                                 setpoint=sup.setpoints, command=u, mode=sup.mode, limits=sup.limits,
                                 alarms=tuple(sup.alarms.rows()), kpi=sup.kpi.summary(),
                                 readings=sup.readings.health.status()))
    run.trace_events.extend(trace_event(e, k, s.t_s) for e in out.events)
