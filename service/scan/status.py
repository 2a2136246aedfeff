"""The status reply (apc/<id>/status), typed, in the parts that fill it: the scan's own (`ScanStatus`,
`Supervisor.status`), the host's runtime figures (`RuntimeStatus`, service.runtime.host) and the pair's
(`RedundancyStatus`, service.runtime.pairing). `StatusReply` is all of them, the one model every status
field comes from (service.edge.contract puts it in the schema)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from apc_common.wire import Name
from service.core.divergence import GuardStatus
from service.core.optimizer import OptimizerStatus
from service.scan.alarms import AlarmStatus
from service.scan.kpi.status import KpiStatus


class RedundancyStatus(BaseModel):
    """This instance's place in a hot-standby pair (docs/availability.md); a single service: role single."""

    model_config = ConfigDict(extra="allow")  # a pair's instance adds its counters (takeovers, step_downs, …)

    role: Literal["single", "primary", "standby"]
    epoch: int = Field(ge=0, description="the epoch its commands carry (0: a single service, commands without one)")
    instance: str


class ReadingStatus(BaseModel):
    """The health of one CV's or measured disturbance's readings (service.scan.health)."""

    model_config = ConfigDict(extra="forbid")

    state: Literal["good", "predicted", "held", "out", "returning"] = Field(
        description="good; predicted: a CV on its prediction (bad readings, still in the controller); held: a "
        "disturbance at its last good reading (feedforward off); out: a CV taken out; returning: good readings "
        "counting toward [bad_data] good_scans")
    reason: str | None = Field(description="why the last bad reading was bad (missing_signal, non_finite, "
                               "out_of_range), or null")
    bad_scans: int = Field(description="bad readings in a row")
    good_scans: int = Field(description="good readings in a row")
    bad_readings: int = Field(description="bad readings since the start")


class ScanStatus(BaseModel):
    """What the scan knows: mode, setpoints, commands, compensation, counters, alarms, limits."""

    model_config = ConfigDict(extra="forbid")

    plant_id: Name
    mode: Literal["auto", "manual", "fallback", "commissioning"]
    no_plant_data: bool = Field(False, description="no valid sample since the start for a fallback's worth of "
                                "scans (the no_plant_data alarm): the mode says what would run, not that it runs")
    ftcs: bool = Field(description="FTCS switched on")
    setpoints: dict[str, float] = Field(description="per controlled output, in force")
    manual_outputs: dict[str, float] = Field(description="per input: what manual mode applies")
    last_command: dict[str, float] = Field(description="per input: the last command published (commissioning: "
                                           "the plant's read-back)")
    compensation: dict[str, float] = Field(description="cumulative compensation per location "
                                           "(\"sensor:<output>\", \"actuator:<input>\")")
    compensation_interval_95: dict[str, tuple[float, float]] = Field(
        description="[low, high] 95 % interval of each estimated compensation in force")
    refining: str | None = Field(description="location of the compensation still being refined, or null")
    scans: int = Field(description="scans since start (the clock's count)")
    late_samples: int = Field(description="scans without a valid sample")
    valid_samples: int
    rejected: dict[str, int] = Field(description="samples refused, by reason (size, not_this_plant, json, "
                                     "non_finite, schema, plant_id, missing_signal, out_of_range, stale, future, "
                                     "replayed, out_of_order, implausible_step), and read-backs not used "
                                     "(readback_out_of_range)")
    fdt_alarms: int
    fct_rejections: int
    solver_fallbacks: int
    last_seq: int
    plant_time_s: float
    alarms: list[AlarmStatus] = Field(description="every alarm the service can raise, with its ISA-18.2 state "
                                      "(docs/alarms.md)")
    alarm_clock_s: float = Field(description="the alarm book's clock: the sum of the scan periods, retained; "
                                 "`shelved_until_s` and `since_s` are on it")
    limits: dict[str, dict[str, float | None]] = Field(
        description="per CV and MV: low/high in force and target_low/target_high (the last set_limits, ramped "
        "toward); null: no limit on that side. Per MV also `held`: out of service, the value the MPC holds it "
        "at (its bounds low = high = held; low/high are what it returns to), else null")
    cv_enabled: dict[str, bool] = Field(description="per controlled output: in the controller's cost and limits")
    mv_in_service: dict[str, bool] = Field(description="per manipulated input: in service (false: held)")
    guard: GuardStatus | None = Field(None, description="the divergence guard (docs/mpc.md); null: off (absent "
                                      "from older services)")
    optimizer: OptimizerStatus | None = Field(None, description="the steady-state economic layer "
                                              "(docs/optimizer.md); null: none configured (absent from older services)")
    kpi: KpiStatus | None = Field(None, description="performance KPIs per window and the model-quality watch "
                                  "(docs/kpi.md); null: [kpi] enabled = false (absent from older services)")
    readings: dict[str, ReadingStatus] = Field(default_factory=dict, description="per CV and measured disturbance: "
                                               "the health of its readings ([bad_data]; absent from older services)")
    setpoint_changes: dict[str, dict[str, float | None]] = Field(
        default_factory=dict, description="per CV, a scheduled or ramped setpoint change under way: value, "
        "at_t_s, rate (per second; null: a step), from (absent from older services)")


class RuntimeStatus(BaseModel):
    """What the host of a controller measures: its clock, its queues, its writer."""

    model_config = ConfigDict(extra="forbid")

    overruns: int
    skipped_deadlines: int
    last_scan_ms: float
    min_scan_ms: float
    avg_scan_ms: float
    max_scan_ms: float
    last_jitter_ms: float
    avg_jitter_ms: float
    max_jitter_ms: float
    watchdog_stalls: int
    restored: bool = Field(description="started from retained state")
    meas_dropped: int = Field(description="samples dropped from the full inbox")
    trace_dropped: int
    writer_errors: int
    scan_errors: int
    period_s: float
    time_scale: float


class StatusReply(ScanStatus, RuntimeStatus):
    """The service's status (a query on apc/<id>/status, empty payload)."""

    model_config = ConfigDict(extra="forbid")

    redundancy: RedundancyStatus | None = Field(None, description="the pair role (absent from older services)")
