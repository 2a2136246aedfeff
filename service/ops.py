"""Operator and engineer requests: the strict request models, who may send each, and their parsing.

Pure and stateless: the daemon parses on Zenoh's thread, outside the scan lock, and hands the
`ParsedOp` to `Supervisor.apply_op`. A number is a JSON number, a switch is true or false, every
name is a wire name; a payload over `MAX_REQUEST_BYTES` is refused before it is parsed.

Roles: each role's requests arrive on its own key (`Keys.ops_for(role)`: `apc/<id>/ops/operator`,
`apc/<id>/ops/engineer`; `apc/<id>/ops` stays the operator's key), so the router's access control
decides who may send on which key and the service decides what each key may do (`REQUIRED_ROLE`).
An engineer may do everything an operator may. A viewer sends no requests (status and events only).
"""

from __future__ import annotations

import unicodedata
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from service.errors import describe
from service.events import clip
from service.wire import Name

# An operator request is a few hundred bytes; a larger one is refused before it is parsed.
MAX_REQUEST_BYTES = 4096


class _Op(BaseModel):
    # Strict: a number is a JSON number (not a bool or a string), a switch is true or false.
    model_config = ConfigDict(extra="forbid", strict=True)


StrictFinite = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class SetSetpoint(_Op):
    op: Literal["set_setpoint"]
    signal: Name
    value: StrictFinite


class SetMode(_Op):
    op: Literal["set_mode"]
    mode: Literal["auto", "manual"]
    outputs: Annotated[dict[Name, StrictFinite], Field(max_length=64)] | None = None


class SetFtcs(_Op):
    op: Literal["set_ftcs"]
    enabled: bool


class ResetCompensation(_Op):
    op: Literal["reset_compensation"]
    location: Annotated[str, Field(max_length=200)]


AlarmId = Annotated[str, Field(min_length=1, max_length=200)]

# Characters that break a line or drive a terminal (control characters, line and paragraph
# separators, surrogates): never in a reason that is logged and shown to operators.
_FORBIDDEN_CATEGORIES = frozenset({"Cc", "Zl", "Zp", "Cs"})
# What a person sees: letters, digits, punctuation, symbols (not spaces, marks alone or format
# characters such as U+200B ZERO WIDTH SPACE).
_VISIBLE_CATEGORIES = frozenset("LNPS")


def printable_reason(text: str) -> str:
    """A pydantic check: one line of printable text with at least one visible character."""
    for i, ch in enumerate(text):
        if unicodedata.category(ch) in _FORBIDDEN_CATEGORIES:
            raise ValueError(f"must be one line of printable text: control character U+{ord(ch):04X} at "
                             f"position {i}")
    if not any(unicodedata.category(ch)[0] in _VISIBLE_CATEGORIES for ch in text):
        raise ValueError("must have a visible character (not only spaces or invisible characters)")
    return text


class AckAlarm(_Op):
    op: Literal["ack_alarm"]
    alarm: AlarmId


class ShelveAlarm(_Op):
    """Shelve one alarm for `duration_s` (at most `[alarms] max_shelve_s`, checked by the alarm book)."""

    op: Literal["shelve_alarm"]
    alarm: AlarmId
    duration_s: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
    reason: Annotated[str, Field(min_length=1, max_length=200, description="one line of printable text with a "
                                 "visible character: no control characters (newline, ESC, …), not only "
                                 "spaces or invisible characters such as U+200B"),
                      AfterValidator(printable_reason)]


class UnshelveAlarm(_Op):
    op: Literal["unshelve_alarm"]
    alarm: AlarmId


AlarmOp = AckAlarm | ShelveAlarm | UnshelveAlarm

class SetLimits(_Op):
    """Low and high limit of a CV (output) or an MV (input), ramped in (`service.limits`)."""

    op: Literal["set_limits"]
    variable: Name
    low: StrictFinite
    high: StrictFinite


class SetCv(_Op):
    """A controlled output in the controller (enabled) or left out of its cost and limits."""

    op: Literal["set_cv"]
    signal: Name
    enabled: bool


class SetMv(_Op):
    """A manipulated input in service, or out of service (held at its last value)."""

    op: Literal["set_mv"]
    signal: Name
    in_service: bool


Role = Literal["operator", "engineer"]
ROLE_RANK: dict[str, int] = {"operator": 1, "engineer": 2}

# The least role that may send each request.
REQUIRED_ROLE: dict[str, Role] = {
    "set_setpoint": "operator", "set_mode": "operator", "set_ftcs": "engineer", "reset_compensation": "engineer",
    "ack_alarm": "operator", "shelve_alarm": "operator", "unshelve_alarm": "operator",
    # An operator sets limits within the operator bounds, an engineer within the engineering bounds.
    "set_limits": "operator", "set_cv": "operator", "set_mv": "operator",
}

Request = SetSetpoint | SetMode | SetFtcs | ResetCompensation | SetLimits | SetCv | SetMv | AlarmOp
OpRequest = TypeAdapter(Annotated[Request, Field(discriminator="op")])


@dataclass(frozen=True)
class ParsedOp:
    """A request after parsing (outside the scan lock): the request, or why it is refused, and the
    role of the key it came on."""

    request: Request | None
    error: str | None
    echo: str  # the start of the payload, for the event of a refused request
    role: Role = "operator"
    # The querier's Zenoh id as its query states it (service.bus: the query's source info), or None.
    requester: str | None = None


def parse_op(payload: bytes, role: Role = "operator", requester: str | None = None) -> ParsedOp:
    """Size cap, strict parsing, then the role check (`REQUIRED_ROLE`). Pure: safe on any thread,
    needs no lock."""
    echo = payload[:200].decode(errors="replace")
    if len(payload) > MAX_REQUEST_BYTES:
        return ParsedOp(None, f"request too large: {len(payload)} bytes > {MAX_REQUEST_BYTES}", echo, role,
                        requester)
    try:
        request = OpRequest.validate_json(payload)
    except ValidationError as err:
        return ParsedOp(None, clip(f"malformed request: {describe(err)}"), echo, role, requester)
    needed = REQUIRED_ROLE[request.op]
    if ROLE_RANK[role] < ROLE_RANK[needed]:
        return ParsedOp(None, f"not permitted: {request.op} needs the {needed} role; this request came on the "
                        f"{role} key", echo, role, requester)
    return ParsedOp(request, None, echo, role, requester)
