"""Operator requests on `apc/<id>/ops`: the strict request models and their parsing.

Pure and stateless: the daemon parses on Zenoh's thread, outside the scan lock, and hands the
`ParsedOp` to `Supervisor.apply_op`. A number is a JSON number, a switch is true or false, every
name is a wire name; a payload over `MAX_REQUEST_BYTES` is refused before it is parsed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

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


OpRequest = TypeAdapter(Annotated[SetSetpoint | SetMode | SetFtcs | ResetCompensation, Field(discriminator="op")])


@dataclass(frozen=True)
class ParsedOp:
    """An operator request after parsing (outside the scan lock): the request, or why it is refused."""

    request: SetSetpoint | SetMode | SetFtcs | ResetCompensation | None
    error: str | None
    echo: str  # the start of the payload, for the event of a refused request


def parse_op(payload: bytes) -> ParsedOp:
    """Size cap, then strict parsing. Pure: safe on any thread, needs no lock."""
    echo = payload[:200].decode(errors="replace")
    if len(payload) > MAX_REQUEST_BYTES:
        return ParsedOp(None, f"request too large: {len(payload)} bytes > {MAX_REQUEST_BYTES}", echo)
    try:
        return ParsedOp(OpRequest.validate_json(payload), None, echo)
    except ValidationError as err:
        return ParsedOp(None, clip(f"malformed request: {describe(err)}"), echo)
