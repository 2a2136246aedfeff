"""What one scan shows the operator (`ScanTrace`, `TraceEvent`), and the one way to build them.

Plain numbers and arrays, no Rerun: the daemon and the lock-step simulator both build their
traces with `scan_trace` and their event lines with `trace_event`, and hand them to an adapter
(`service.edge.traces`) that maps them onto the operator view.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, get_args

import numpy as np
from pydantic import BaseModel

from service.scan.alarms import AlarmRow
from service.scan.events import Level, event_text, level_of

if TYPE_CHECKING:
    from service.core.controller import ControlCore, ScanResult
    from service.scan.limits import LimitBook

TRACE_LEVELS: tuple[str, ...] = get_args(Level)


@dataclass(frozen=True)
class ScanTrace:
    """What one scan shows the operator; plain numbers and arrays in absolute engineering units.
    Arrays are ordered as `output_names` / `input_names`; None means "not available this scan"
    (nothing is logged, so the plot has no point there)."""

    scan: int
    t_s: float
    output_names: tuple[str, ...]
    input_names: tuple[str, ...]
    measured: np.ndarray | None
    compensated: np.ndarray | None
    truth: np.ndarray | None
    setpoint: np.ndarray
    reference: np.ndarray | None
    command: np.ndarray
    input_true: np.ndarray
    predicted: np.ndarray | None  # (p, r): ŷ(k+j|k), j = 1..p
    innovation: np.ndarray | None
    fdt_stat: float | None
    fdt_threshold: float | None
    fct_sum: float | None
    fct_threshold: float | None
    glr: dict[str, float] | None
    compensation: dict[str, float]
    scan_ms: float
    jitter_ms: float
    overruns: int
    mode: str
    # Limits in force per output / input (low, high; ±inf: none), None: not known to the builder.
    output_limits: tuple[np.ndarray, np.ndarray] | None = None
    input_limits: tuple[np.ndarray, np.ndarray] | None = None
    cv_enabled: tuple[bool, ...] | None = None  # per output: in the controller (None: all)
    mv_in_service: tuple[bool, ...] | None = None  # per input: in service (None: all)
    alarms: tuple[AlarmRow, ...] = ()
    # [low, high] 95 % interval of each estimated compensation in force (FaultTolerance.compensation_interval_95).
    compensation_interval_95: dict[str, list[float]] | None = None
    # The divergence guard (service.core.divergence): energy of the window being filled and the threshold a
    # completed window must exceed; None: the guard is off.
    guard_energy: float | None = None
    guard_threshold: float | None = None
    # Per input: the command the controller's plan settles at (None: no plan this scan).
    input_target: np.ndarray | None = None
    # The last hour's KPIs and the model-quality watch (service.scan.kpi: `Performance.summary`); None: none.
    kpi: dict | None = None
    # The steady-state layer (service.core.optimizer.OptimizerStatus as a dict): targets against now, states,
    # relaxations, shadow prices; None: no [optimizer] section.
    steady_state: dict[str, Any] | None = None

    def ss_target(self, names: tuple[str, ...]) -> np.ndarray | None:
        """The layer's targets of `names` (an MV's as a command), None without a layer or a target yet."""
        targets = (self.steady_state or {}).get("targets") or {}
        return np.array([targets[n] for n in names]) if targets else None
    # Per CV and measured disturbance, the health of its readings (service.scan.health: state, reason, …);
    # None: not known to the builder.
    readings: dict[str, dict] | None = None

    def at_limit(self) -> dict[str, str | None]:
        """Per variable, "low" or "high" when it is at (or beyond) a limit in force, else None: an output's
        compensated value (its measurement when no compensated one), an input's command."""
        out = self.compensated if self.compensated is not None else self.measured
        flags: dict[str, str | None] = {}
        for names, values, limits in ((self.output_names, out, self.output_limits),
                                      (self.input_names, self.command, self.input_limits)):
            for i, name in enumerate(names):
                flags[name] = None
                if values is None or limits is None:
                    continue
                v, lo, hi = float(values[i]), float(limits[0][i]), float(limits[1][i])
                tol = 1e-9 * max(1.0, abs(v))  # a command clipped to a limit equals it to rounding
                flags[name] = "high" if v >= hi - tol else "low" if v <= lo + tol else None
        return flags


@dataclass(frozen=True)
class TraceEvent:
    """One line of the operator/diagnostic text log."""

    scan: int
    t_s: float
    level: Level
    text: str

    def __post_init__(self) -> None:
        if self.level not in TRACE_LEVELS:
            raise ValueError(f"level: {self.level!r} is not one of {', '.join(TRACE_LEVELS)}")


def scan_trace(
    core: ControlCore,
    result: ScanResult | None,
    *,
    scan: int,
    t_s: float,
    measured: np.ndarray | None,
    truth: np.ndarray | None,
    setpoint: np.ndarray,
    command: np.ndarray,
    mode: str,
    scan_ms: float = 0.0,
    jitter_ms: float = 0.0,
    overruns: int = 0,
    limits: LimitBook | None = None,
    alarms: tuple[AlarmRow, ...] = (),
    kpi: dict | None = None,
    readings: dict[str, dict] | None = None,
) -> ScanTrace:
    """The trace of the scan `core` has just run; `result` is None when it held the command
    (no usable measurement, fallback). Call it before the next scan: the predictions are
    those of the core's current plan. `limits`: the service's run-time limits (in force, CVs in,
    MVs in service); without it, the core's limits in force and every MV in service. `kpi`: the KPI summary
    to show (`Performance.summary()`)."""
    model = core.model
    step = result.ftcs if result is not None else None
    yc = None if result is None else result.y_compensated
    alpha = core.problem.alpha  # first point of the filtered reference: y + (1 − α)(r − y)
    return ScanTrace(
        scan=scan, t_s=t_s, output_names=model.output_names, input_names=model.input_names,
        measured=measured, compensated=yc, truth=truth, setpoint=np.array(setpoint, dtype=float),
        reference=None if yc is None else yc + (1 - alpha) * (setpoint - yc),
        command=np.array(command, dtype=float),
        input_true=np.array(command, dtype=float) if result is None else result.u_true,
        predicted=core.predicted_outputs() if result is not None and result.mpc is not None else None,
        innovation=None if result is None else result.innovation,
        fdt_stat=None if step is None else step.epsilon, fdt_threshold=None if step is None else step.fdt_threshold,
        fct_sum=None if step is None else step.fct_sum, fct_threshold=None if step is None else step.fct_threshold,
        glr=None if step is None else step.glr,
        compensation=core.ftcs.compensation if core.ftcs is not None else {},
        scan_ms=scan_ms, jitter_ms=jitter_ms, overruns=overruns, mode=mode,
        output_limits=limits.output_limits() if limits is not None else core.output_limits(),
        input_limits=limits.input_limits() if limits is not None else (core.u_low, core.u_high),
        cv_enabled=tuple(map(bool, core.mpc.outputs_enabled)),
        mv_in_service=None if limits is None else tuple(map(bool, limits.mv_in_service)), alarms=tuple(alarms),
        compensation_interval_95=core.ftcs.compensation_interval_95 if core.ftcs is not None else None,
        guard_energy=None if core.guard is None else core.guard.energy,
        guard_threshold=None if core.guard is None else core.guard.threshold,
        input_target=core.planned_input() if result is not None and result.mpc is not None else None, kpi=kpi,
        steady_state=core.optimizer_status(), readings=readings,
    )


def trace_event(event: BaseModel, scan: int, t_s: float) -> TraceEvent:
    """The text-log line of a typed event (service.scan.events) at scan `scan`: its level and its one text."""
    return TraceEvent(scan, t_s, level_of(event), event_text(event))
