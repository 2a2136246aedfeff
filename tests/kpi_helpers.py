"""A lock-step run of the service's scan against a scenario's plant that keeps, per scan, what an independent
KPI computation needs (mode, command, limits in force, CVs in, MVs in service, compensated outputs, true
inputs), every event, and optionally the event log a service would have written."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from apc_common import model as model_io
from plant_emulator.scenario import ScenarioPlant, parse_scenario
from service.commands.simulate.loop import sample_message
from service.config import ServiceConfig
from service.runtime.eventlog import EventLog
from service.scan.events import record
from service.scan.supervisor import Supervisor


@dataclass
class Trace:
    mode: list[str] = field(default_factory=list)
    command: list[np.ndarray] = field(default_factory=list)
    low: list[np.ndarray] = field(default_factory=list)
    high: list[np.ndarray] = field(default_factory=list)
    mv_on: list[np.ndarray] = field(default_factory=list)
    yc: list[np.ndarray | None] = field(default_factory=list)
    ut: list[np.ndarray | None] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)  # the measured disturbances' readings (NaN: none sent)
    events: list[Any] = field(default_factory=list)  # (scan, event model)


def run(sup: Supervisor, plant: dict[str, Any], scans: int, requests: dict[int, list[dict]] | None = None,
        drop: range | tuple = (), log: Path | None = None) -> Trace:
    """`scans` scans of `sup` against the plant of a scenario's [plant] table; `requests` applied before the
    scan of each index, samples of `drop` withheld; with `log`, every event appended to an event log there."""
    sp = ScenarioPlant(parse_scenario({"plant": plant}))
    events_log = EventLog(log) if log is not None else None
    trace = Trace()
    s = sp.sample()
    for k in range(scans):
        applied = []
        for req in (requests or {}).get(k, []):
            reply, evs, _ = sup.handle_op(json.dumps(req).encode())
            assert reply["accepted"], reply
            applied += evs
        out = sup.scan([] if k in drop else [sample_message(sup.config.plant_id, s)])
        trace.v.append(np.array([np.nan if k in drop else s.measured.get(name, np.nan)
                                 for name in sup.model.disturbance_names]))
        for ev in [*applied, *out.events]:
            trace.events.append((k, ev))
        if events_log is not None:
            events_log.append([record(ev) for ev in [*applied, *out.events]])
        r = len(sup.outputs)
        trace.mode.append(sup.mode)
        trace.command.append(sup.last_command.copy())
        trace.low.append(sup.limits.low.copy())
        trace.high.append(sup.limits.high.copy())
        trace.mv_on.append(sup.limits.mv_in_service.copy())
        trace.yc.append(None if out.result is None else out.result.y_compensated.copy())
        trace.ut.append(None if out.result is None else out.result.u_true.copy())
        assert len(trace.low[-1]) == r + len(sup.inputs)
        u = sup.last_command if out.command is None else np.array([out.command[n] for n in sup.inputs])
        s = sp.apply(u)
    if events_log is not None:
        events_log.close()
    return trace


def csth_supervisor(**kpi: Any) -> Supervisor:
    """The built-in CSTH service with `[kpi]` overrides."""
    cfg = ServiceConfig.builtin_csth()
    cfg = cfg.model_copy(update={"kpi": cfg.kpi.model_copy(update=kpi)})
    return Supervisor(cfg, model_io.load(cfg.model))
