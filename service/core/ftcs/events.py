"""The FTCS's typed events: one pydantic model per kind, and their discriminated union.

Every event carries `kind`, `t_s`, `scan` and `operator_visible`; `model_dump(mode="json")` is the
record the service logs and publishes, and `EVENT_ADAPTER` parses one back (discriminated on
`kind`). The table of kinds and fields is in docs/ftcs.md.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from service.core.ftcs.locations import Location

Interval95 = tuple[float, float]
_INTERVAL = ("95 % interval [low, high] of the estimate: ± 1.96 standard errors, the larger of 1/√c of the window it "
             "is from and the sandwich from the innovations seen (service/ftcs/intervals.py)")


class _Event(BaseModel):
    model_config = ConfigDict(extra="forbid")

    t_s: float = Field(description="time of the scan that produced the event")
    scan: int = Field(description="index of that scan (number of updates before it)")


class FdtAlarm(_Event):
    kind: Literal["fdt_alarm"] = "fdt_alarm"
    operator_visible: Literal[False] = False
    epsilon: float
    threshold: float


class FctRejected(_Event):
    """The FCT did not confirm the candidate: a false FDT alarm (frequent by design)."""

    kind: Literal["fct_rejected"] = "fct_rejected"
    operator_visible: Literal[False] = False
    candidate_s: float
    fct_sum: float
    threshold: float


class FaultConfirmed(_Event):
    kind: Literal["fault_confirmed"] = "fault_confirmed"
    operator_visible: Literal[True] = True
    occurred_s: float
    fct_sum: float
    threshold: float


class FaultIsolated(_Event):
    """occurred_s: the scan whose innovation first showed the fault (for an actuator the
    biased command is the one applied over the sample before it). interval_95 is None only in
    records from before it was added (every FTCS event carries it)."""

    kind: Literal["fault_isolated"] = "fault_isolated"
    operator_visible: Literal[True] = True
    location: Location
    magnitude: float
    glr: dict[str, float]
    occurred_s: float
    confirmed_s: float
    interval_95: Interval95 | None = Field(None, description=f"of magnitude; {_INTERVAL}")


class FaultUnisolated(_Event):
    kind: Literal["fault_unisolated"] = "fault_unisolated"
    operator_visible: Literal[True] = True
    glr: dict[str, float]
    threshold: float
    occurred_s: float
    confirmed_s: float


class CompensationApplied(_Event):
    kind: Literal["compensation_applied"] = "compensation_applied"
    operator_visible: Literal[True] = True
    location: Location
    delta: float
    cumulative: float
    interval_95: Interval95 | None = Field(None, description=f"of cumulative, given the location's earlier "
                                           f"compensations; {_INTERVAL}")


class CompensationReset(_Event):
    kind: Literal["compensation_reset"] = "compensation_reset"
    operator_visible: Literal[True] = True
    location: Location
    previous: float


class CompensationBeyondBound(_Event):
    """An estimate would take the location's cumulative compensation beyond its bound
    (FtcsConfig.compensation_bounds): it is not compensated; the compensation in force,
    `cumulative`, is unchanged. `step`: the isolation's estimate, or a refinement's increment.
    Raised once per location until that location's compensation changes (service/ftcs/bounds.py)."""

    kind: Literal["compensation_beyond_bound"] = "compensation_beyond_bound"
    operator_visible: Literal[True] = True
    location: Location
    step: Literal["isolation", "refinement"]
    estimate: float
    cumulative: float
    bound: float
    interval_95: Interval95 | None = Field(None, description=f"of estimate; {_INTERVAL}")


class CompensationWithdrawn(_Event):
    """A sensor compensation taken back: over the innovations since its fault's onset a disturbance
    (an innovation shift, a load the model's noise path carries) explains them better than the
    constant sensor bias did, by the isolation threshold (`glr`: T of both). `delta` is minus the
    isolation's share of the compensation, `cumulative` what stays in force; a `fault_isolated` of the
    disturbance follows (its innovation offset)."""

    kind: Literal["compensation_withdrawn"] = "compensation_withdrawn"
    operator_visible: Literal[True] = True
    location: Location
    delta: float
    cumulative: float
    occurred_s: float = Field(description="onset of the fault whose compensation is withdrawn")
    glr: dict[str, float]


FtcsEvent = Annotated[
    FdtAlarm | FctRejected | FaultConfirmed | FaultIsolated | FaultUnisolated | CompensationApplied
    | CompensationReset | CompensationBeyondBound | CompensationWithdrawn,
    Field(discriminator="kind"),
]
EVENT_ADAPTER: TypeAdapter[Any] = TypeAdapter(FtcsEvent)
