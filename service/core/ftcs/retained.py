"""What of the FDI survives a restart (`RetainedState`, JSON-able) and its check against the FDI that
restores it: the compensation, its standard errors, the innovation offsets and the predictor's state.
Detection, a refinement under way and the innovations' running covariance restart from nothing."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.core.ftcs.bounds import CompensationBounds
from service.core.ftcs.locations import parse_location


class RetainedState(BaseModel):
    """What survives a restart (JSON-able)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    format: Literal["ftcs-state/1"] = "ftcs-state/1"
    compensation: dict[str, float]
    standard_error: dict[str, float] = Field(default_factory=dict, description="of each compensation "
                                             "in force that has an estimate (absent: none, or a file from before)")
    innovation_offset: dict[str, float]
    x: list[float]
    e: list[float]
    primed: bool
    scan: int = Field(ge=0)


def check_retained(state: dict, compensation: set[str], offsets: set[str], n: int, r: int,
                   bounds: CompensationBounds) -> RetainedState:
    """`state` validated against an FDI with these compensation and offset keys, state and output sizes
    and bounds; raises ValueError naming the field."""
    try:
        s = RetainedState.model_validate(state)
    except ValidationError as err:
        raise ValueError(f"ftcs state: {err}") from None
    if set(s.compensation) != compensation:
        raise ValueError(f"compensation: locations {sorted(s.compensation)} do not match the model's")
    if set(s.innovation_offset) != offsets:
        raise ValueError(f"innovation_offset: locations {sorted(s.innovation_offset)} do not match the model's")
    if not set(s.standard_error) <= set(s.compensation):
        raise ValueError(f"standard_error: locations {sorted(set(s.standard_error) - set(s.compensation))} "
                         "are not compensation locations")
    if len(s.x) != n or len(s.e) != r:
        raise ValueError(f"x/e: lengths {len(s.x)}/{len(s.e)}, expected {n}/{r}")
    beyond = {k: v for k, v in s.compensation.items() if bounds.exceeded(parse_location(k), v) is not None}
    if beyond:  # a compensation the service would never have applied: the file is not this service's
        raise ValueError(f"compensation: {beyond} beyond the configured bounds")
    return s
