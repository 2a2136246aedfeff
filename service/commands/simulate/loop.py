"""The lock-step closed loop: a scenario's plant (plant_emulator.scenario) and the very same
`ControlCore` the service runs, stepped together (no bus, no clock), so a run is a pure
function of its setup and seed.

- Setpoints are the config's (`Setup.setpoint`) or else the model's operating point y0, for the
  whole run; Δu(0) is taken from u0 (the
  plant starts at its nominal inputs, as the core's u_prev does).
- A scan in which a controlled output is absent (sensor dropout) holds the last command
  (`ControlCore.hold`); such scans are counted.
- The divergence guard acts as in the service (`ControlCore`): a switch to CMPC, or a hold of the
  last healthy window's mean command, which lasts to the end of the run (no operator re-arms it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plant_emulator.scenario import ScenarioPlant
from service.commands.simulate.setup import Setup, check_fit
from service.core.controller import ControlCore
from service.scan.limits import LimitBook
from service.scan.trace import ScanTrace, TraceEvent, scan_trace, trace_event


@dataclass
class ClosedLoopRun:
    """What one closed-loop run produced: arrays per scan k = 0 … K−1 (absolute engineering
    units), the FTCS events, and, when recorded, the operator traces of each computed scan."""

    t_s: np.ndarray  # (K,)
    y_true: np.ndarray  # (K, r) noise- and fault-free controlled outputs
    setpoint: np.ndarray  # (K, r)
    u: np.ndarray  # (K, m) commands
    events: list[dict[str, Any]]
    held_scans: int = 0
    clipped: int = 0
    compensation_final: dict[str, float] = field(default_factory=dict)  # in force at the end (FTCS on)
    traces: list[ScanTrace] = field(default_factory=list)
    trace_events: list[TraceEvent] = field(default_factory=list)
    # The divergence guard (service.core.divergence), per scan: s(k) (NaN: it did not look) and the energy of
    # the last completed window; its threshold; the formulation in control at the end.
    guard_score: np.ndarray | None = None
    guard_statistic: np.ndarray | None = None
    guard_threshold: float | None = None
    formulation_final: str | None = None


def simulate(setup: Setup, ftcs_enabled: bool, seed: int, record: bool = False) -> ClosedLoopRun:
    """Run the scenario once in closed loop with plant seed `seed`. `record` also keeps the
    operator traces and event lines of the computed scans (for recordings)."""
    model = setup.model
    sp = ScenarioPlant(setup.scenario, seed=seed)
    check_fit(model, sp)
    # With a service config: its [limits] as the service starts with them (CVs with settable limits get
    # their QP rows and their engineering bounds where no limit is configured).
    book = None if setup.limits is None else LimitBook(setup.limits, setup.mpc, model.output_names,
                                                        model.input_names)
    core = ControlCore(model, setup.mpc, setup.ftcs, ftcs_enabled, ftcs_settle_scans=setup.settle_scans,
                       limitable_outputs=None if book is None else book.limitable_outputs)
    if book is not None:
        core.set_limits(*book.bounds())
    names = model.output_names
    n = sp.n_samples
    setpoint = model.y0 if setup.setpoint is None else setup.setpoint
    run = ClosedLoopRun(np.zeros(n), np.zeros((n, model.r)), np.tile(setpoint, (n, 1)), np.zeros((n, model.m)), [])
    guard = core.guard
    if guard is not None:
        run.guard_score, run.guard_statistic = np.full(n, np.nan), np.zeros(n)
        run.guard_threshold = guard.threshold
    u = model.u0.copy()
    s = sp.sample()
    for k in range(n):
        y = np.array([s.measured.get(name, np.nan) for name in names])
        if np.all(np.isfinite(y)):
            res = core.scan(y, setpoint, s.t_s)
            u = res.u
            if guard is not None and res.guard_score is not None:
                run.guard_score[k] = res.guard_score
            run.events.extend(e.model_dump(mode="json") for e in res.events)
            if record:
                truth = np.array([s.true_outputs[name] for name in names])
                run.traces.append(scan_trace(core, res, scan=k, t_s=s.t_s, measured=y, truth=truth,
                                             setpoint=setpoint, command=u, mode="auto"))
                run.trace_events.extend(trace_event(e, k, s.t_s) for e in res.events)
        else:
            core.hold(u)
            run.held_scans += 1
        if guard is not None:
            run.guard_statistic[k] = guard.statistic
        run.t_s[k] = s.t_s
        run.y_true[k] = [s.true_outputs[name] for name in names]
        run.u[k] = u
        if k < n - 1:
            s = sp.apply(u)
    run.clipped = sp.clipped
    run.compensation_final = dict(core.ftcs.compensation) if core.ftcs_enabled else {}
    run.formulation_final = core.formulation.value
    return run
