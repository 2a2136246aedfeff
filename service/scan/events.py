"""The service's events: one pydantic model per kind (the FTCS's and the supervisor's), one union.

The event log, the bus (`apc/<id>/events`) and the operator view share these types:
`record(ev)` is the JSON-able dict that is logged and published (the log adds `id`),
`parse_record(rec)` reads one back, `event_text(ev)` is the one line of text an operator
sees. Every kind has one fixed level (INFO | WARN | ERROR | DEBUG) but `alarm_changed`, whose level
follows the alarm's priority (1 ERROR, 2 WARN, 3 INFO); DEBUG events are diagnostics (traces and
counters), never operator alarms (service/alarms.py). Free text that can echo outside
input (`reason`, `request`) is clipped to `MAX_TEXT` characters before it gets here.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_validator

from service.core import ftcs
from service.core.divergence import EstimatorDiverged
from service.core.optimizer import RelaxationEnded, RelaxationStarted

Level = Literal["INFO", "WARN", "ERROR", "DEBUG"]


# The FTCS's events carry no level of their own: it follows from the kind.
FTCS_LEVELS: dict[str, Level] = {
    "fdt_alarm": "DEBUG", "fct_rejected": "DEBUG", "fault_confirmed": "WARN", "fault_isolated": "WARN",
    "fault_unisolated": "WARN", "compensation_applied": "INFO", "compensation_reset": "INFO",
    "compensation_beyond_bound": "WARN", "compensation_withdrawn": "WARN",
}


class _ServiceEvent(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    t_s: float = Field(description="plant time of the last valid sample when the event happened")
    scan: int = Field(description="the service's scan count")
    operator_visible: Literal[True] = True


class FallbackEntered(_ServiceEvent):
    kind: Literal["fallback_entered"] = "fallback_entered"
    level: Literal["ERROR"] = "ERROR"
    reason: str
    action: str


class FallbackLeft(_ServiceEvent):
    kind: Literal["fallback_left"] = "fallback_left"
    level: Literal["INFO"] = "INFO"
    healthy_scans: int


class SolverFallback(_ServiceEvent):
    kind: Literal["solver_fallback"] = "solver_fallback"
    level: Literal["WARN"] = "WARN"
    solver_status: str


class CommandRejected(_ServiceEvent):
    kind: Literal["command_rejected"] = "command_rejected"
    level: Literal["ERROR"] = "ERROR"
    reason: str


class _OpAudit(BaseModel):
    """Who sent an operator request and what it changed (the audit fields of op_applied and
    op_rejected; null in records written before they existed)."""

    role: Literal["operator", "engineer"] | None = Field(None, description="the role of the key the request "
                                                          "came on (apc/<id>/ops: operator)")
    requester: str | None = Field(None, description="the querier's Zenoh id as its query states it (the query's "
                                  "source info; `apc ctl` sends it), or null: the querier stated none")
    before: dict[str, Any] | None = Field(None, description="status entries (dotted paths, e.g. setpoints.level) "
                                          "as they were: op_applied: those it changed; op_rejected: those the "
                                          "request names, or null when it was refused before it was read")
    after: dict[str, Any] | None = Field(None, description="op_applied: the same entries after it; "
                                         "op_rejected: null (nothing changed)")


class OpApplied(_OpAudit, _ServiceEvent):
    kind: Literal["op_applied"] = "op_applied"
    level: Literal["INFO"] = "INFO"
    request: dict[str, Any]


class OpRejected(_OpAudit, _ServiceEvent):
    kind: Literal["op_rejected"] = "op_rejected"
    level: Literal["WARN"] = "WARN"
    reason: str
    request: str = Field(description="the start of the request as received")


class NoPlantData(_ServiceEvent):
    """No valid sample since the service started, for a fallback's worth of scans (the no_plant_data
    alarm): a wrong plant id or endpoint, a plant that is not running, or every sample refused. A
    controller that never published a command stays in its mode (there is nothing to fall back from)."""

    kind: Literal["no_plant_data"] = "no_plant_data"
    level: Literal["ERROR"] = "ERROR"
    scans: int = Field(description="scans since the start, none with a valid sample")
    reason: str


class PlantDataArrived(_ServiceEvent):
    """The first valid sample since the start arrived, after a no_plant_data (its alarm returns)."""

    kind: Literal["plant_data_arrived"] = "plant_data_arrived"
    level: Literal["INFO"] = "INFO"
    silent_scans: int = Field(description="scans since the start before it, none with a valid sample")


class ModeChanged(_ServiceEvent):
    kind: Literal["mode_changed"] = "mode_changed"
    level: Literal["INFO"] = "INFO"
    previous: str
    mode: str


class WatchdogStall(_ServiceEvent):
    kind: Literal["watchdog"] = "watchdog"
    level: Literal["ERROR"] = "ERROR"
    reason: str


class ScanError(_ServiceEvent):
    kind: Literal["scan_error"] = "scan_error"
    level: Literal["ERROR"] = "ERROR"
    reason: str
    command: str


class Restarted(_ServiceEvent):
    kind: Literal["restarted"] = "restarted"
    level: Literal["INFO"] = "INFO"
    mode: str
    compensation: dict[str, float]


AlarmState = Literal["active_unacknowledged", "active_acknowledged", "returned_unacknowledged", "normal"]
AlarmPriority = Literal[1, 2, 3]
# An alarm_changed event's level: its alarm's priority (1 is the highest).
PRIORITY_LEVEL: dict[int, Level] = {1: "ERROR", 2: "WARN", 3: "INFO"}


class AlarmChanged(_ServiceEvent):
    """One alarm's transition (service/alarms.py, docs/alarms.md): its ISA-18.2 state, its shelving,
    or its condition while it is not annunciated (shelved, or suppressed in manual)."""

    kind: Literal["alarm_changed"] = "alarm_changed"
    level: Literal["ERROR", "WARN", "INFO"] = Field(description="from the priority: 1 ERROR, 2 WARN, 3 INFO")
    alarm: str = Field(description="the alarm's id: '<source>' or '<source>:<location or variable>'")
    priority: AlarmPriority
    previous: AlarmState
    state: AlarmState
    reason: str = Field(description="what changed it")

    @model_validator(mode="before")
    @classmethod
    def _level_from_priority(cls, data: Any) -> Any:
        if isinstance(data, dict) and "level" not in data and data.get("priority") in PRIORITY_LEVEL:
            return data | {"level": PRIORITY_LEVEL[data["priority"]]}
        return data

    @model_validator(mode="after")
    def _level_is_the_priority_s(self) -> AlarmChanged:
        if self.level != PRIORITY_LEVEL[self.priority]:
            raise ValueError(f"level: {self.level} does not go with priority {self.priority} "
                             f"({PRIORITY_LEVEL[self.priority]})")
        return self


class VariableTakenOut(_ServiceEvent):
    """The service took a CV out of the controller or an MV out of service by itself: `[limits]
    auto_take_out` (an operator puts it back with set_cv / set_mv), or a CV without a good reading for
    more than `[bad_data] bad_scans_allowed` scans (back by itself: `variable_restored`)."""

    kind: Literal["variable_taken_out"] = "variable_taken_out"
    level: Literal["WARN"] = "WARN"
    variable: str
    reason: str


class VariableRestored(_ServiceEvent):
    """A CV taken out for bad readings is back in the controller after `[bad_data] good_scans` good ones."""

    kind: Literal["variable_restored"] = "variable_restored"
    level: Literal["INFO"] = "INFO"
    variable: str
    reason: str


class FeedforwardHeld(_ServiceEvent):
    """A measured disturbance without a good reading: its feedforward is off, the last good value held."""

    kind: Literal["feedforward_held"] = "feedforward_held"
    level: Literal["WARN"] = "WARN"
    variable: str
    held: float = Field(description="the last good reading, held in the model")
    reason: str


class FeedforwardResumed(_ServiceEvent):
    """A measured disturbance held for bad readings is read again after `[bad_data] good_scans` good ones."""

    kind: Literal["feedforward_resumed"] = "feedforward_resumed"
    level: Literal["INFO"] = "INFO"
    variable: str
    healthy_scans: int


class ReadbackMismatch(_ServiceEvent):
    """An MV whose read-back departed from the command beyond `[readback] tolerance` for `mismatch_scans`
    scans in auto (the DCS took it back): out of service, held; an operator puts it back with set_mv."""

    kind: Literal["readback_mismatch"] = "readback_mismatch"
    level: Literal["WARN"] = "WARN"
    variable: str
    command: float
    readback: float
    tolerance: float
    scans: int


class RoleChanged(_ServiceEvent):
    """An instance of a hot-standby pair took or left the primary role (service.availability.standby)."""

    kind: Literal["role_changed"] = "role_changed"
    level: Literal["WARN"] = "WARN"
    previous: str = Field(description="single | primary | standby")
    role: str = Field(description="primary | standby")
    epoch: int = Field(description="the epoch this instance commands with (as primary)")
    instance: str
    reason: str


class StandbyUnsynced(_ServiceEvent):
    """A pair's standby does not have what the primary wrote (service.availability.standby): an accepted request
    it did not acknowledge (logged by the primary), or a replica it refused (its own role log)."""

    kind: Literal["standby_unsynced"] = "standby_unsynced"
    level: Literal["WARN"] = "WARN"
    instance: str = Field(description="the instance that reports it")
    last_event_id: int = Field(description="the primary's last event id concerned")
    reason: str


class ClockSkew(_ServiceEvent):
    """A pair's standby finds the plant's samples outside its freshness window while it follows
    (service.availability.standby): its clock and the plant's disagree, and at a takeover it would refuse them."""

    kind: Literal["clock_skew"] = "clock_skew"
    level: Literal["WARN"] = "WARN"
    instance: str
    offset_s: float = Field(description="the newest sample's wall_time minus this host's clock")
    allowance_s: float = Field(description="how far ahead (or, beyond a period, behind) a sample may be")


class PairError(BaseModel):
    """One input–output pair's gain error as the model-quality watch estimates it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    output: str
    input: str
    gain_error: float = Field(description="the plant's gain relative to the model's, minus 1")
    sd: float = Field(description="its standard deviation")
    test: Literal["pair", "input", "output"] = Field("pair", description="what named it: the pair's own test, "
                                                     "its input's (all its pairs scaled together) or its output's")


class ModelQuality(_ServiceEvent):
    """The model-quality watch finds pairs the model no longer predicts (docs/kpi.md): re-identify them."""

    kind: Literal["model_quality"] = "model_quality"
    level: Literal["WARN"] = "WARN"
    pairs: list[PairError]
    tolerance: float = Field(description="a pair is degraded when its gain is off by more than this, with "
                             "confidence")
    samples: int = Field(description="samples the evaluation used")


class ModelQualityRestored(_ServiceEvent):
    """The model-quality watch finds no degraded pair any more."""

    kind: Literal["model_quality_restored"] = "model_quality_restored"
    level: Literal["INFO"] = "INFO"
    samples: int


class KpiSnapshot(_ServiceEvent):
    """One bucket of the KPIs (docs/kpi.md), logged for the shift report (`apc report`): each CV's and MV's
    mean, min and max with its setpoint and limits at the bucket's end, and the figures of the last hour."""

    kind: Literal["kpi_snapshot"] = "kpi_snapshot"
    level: Literal["DEBUG"] = "DEBUG"
    bucket_s: float
    mode: str
    cv: dict[str, list[float | None]] = Field(description="per CV: [mean, min, max, setpoint, low, high] "
                                              "(null: no limit, or no sample in the bucket)")
    mv: dict[str, list[float | None]] = Field(description="per MV: [mean, min, max, low, high]")
    hour: dict[str, Any] = Field(description="the last hour's figures: service_factor, interventions_per_hour, "
                                 "energy_ratio, and per CV harris / innovation_ratio, per MV utilisation")


FtcsEvent = get_args(ftcs.FtcsEvent)[0]  # the FTCS's own union of its event models
ServiceEvent = FallbackEntered | FallbackLeft | SolverFallback | CommandRejected | OpApplied | OpRejected \
    | NoPlantData | PlantDataArrived | ModeChanged | WatchdogStall | ScanError | Restarted | AlarmChanged \
    | VariableTakenOut | RoleChanged | StandbyUnsynced | ClockSkew | EstimatorDiverged \
    | RelaxationStarted | RelaxationEnded | ModelQuality | ModelQualityRestored | KpiSnapshot \
    | VariableRestored | FeedforwardHeld | FeedforwardResumed | ReadbackMismatch
Event = Annotated[FtcsEvent | ServiceEvent, Field(discriminator="kind")]
EVENT: TypeAdapter[Any] = TypeAdapter(Event)


def level_of(ev: BaseModel) -> Level:
    return getattr(ev, "level", None) or FTCS_LEVELS[ev.kind]  # type: ignore[attr-defined]


def record(ev: BaseModel) -> dict[str, Any]:
    """The logged and published form: the event's fields and its level."""
    return ev.model_dump(mode="json") | {"level": level_of(ev)}


def parse_record(rec: dict[str, Any]) -> Any:
    """The event a record (as logged or published) holds; raises pydantic.ValidationError."""
    fields = {k: v for k, v in rec.items() if k != "id"}
    if fields.get("kind") in FTCS_LEVELS:
        fields.pop("level", None)
    return EVENT.validate_python(fields)


def event_text(ev: BaseModel) -> str:
    """'kind: field=value, …' without the fields every event has (a location as type:signal)."""
    common = {"kind", "t_s", "scan", "level", "operator_visible"}
    parts = []
    for name, value in ev.model_dump(mode="json").items():
        if name in common:
            continue
        if name == "location":
            value = f"{value['type']}:{value['signal']}"
        elif isinstance(value, float):
            value = f"{value:.4g}"
        parts.append(f"{name}={value}")
    return f"{ev.kind}: " + ", ".join(parts)  # type: ignore[attr-defined]
