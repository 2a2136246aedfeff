"""Operator and engineer requests: the strict request models, one record per request (`REQUESTS`: its
model, the least role, the operation that applies it, the console action that sends it), and parsing.

Pure and stateless: the daemon parses on Zenoh's thread, outside the scan lock, and hands the
`ParsedOp` to `Supervisor.apply_op`. A number is a JSON number, a switch is true or false, every
name is a wire name; a payload over `MAX_REQUEST_BYTES` is refused before it is parsed.

Roles: each role's requests arrive on its own key (`Keys.ops_for(role)`: `apc/<id>/ops/operator`,
`apc/<id>/ops/engineer`; `apc/<id>/ops` stays the operator's key), so the router's access control
decides who may send on which key and the service decides what each key may do (`REQUIRED_ROLE`).
An engineer may do everything an operator may. A viewer sends no requests (status and events only).
"""

from __future__ import annotations

import argparse
import unicodedata
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, get_args

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from apc_common.argtypes import finite_float
from apc_common.errors import clip, describe
from apc_common.wire import Name

# An operator request is a few hundred bytes; a larger one is refused before it is parsed.
MAX_REQUEST_BYTES = 4096


class _Op(BaseModel):
    # Strict: a number is a JSON number (not a bool or a string), a switch is true or false.
    model_config = ConfigDict(extra="forbid", strict=True)


StrictFinite = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class SetSetpoint(_Op):
    """A CV's setpoint: at once, or from plant time `at_t_s` on, stepped or ramped at `rate` (units per
    second) from the setpoint in force; the MPC sees a scheduled or ramped change over its horizon."""

    op: Literal["set_setpoint"]
    signal: Name
    value: StrictFinite
    at_t_s: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)] | None = None
    rate: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)] | None = None


class SetMode(_Op):
    op: Literal["set_mode"]
    mode: Literal["auto", "manual", "commissioning"]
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
    """Low and high limit of a CV (output) or an MV (input), ramped in (`service.scan.limits`)."""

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


RankKey = Annotated[str, Field(max_length=80, pattern=r"^[A-Za-z0-9_.-]+:(low|high|setpoint)$")]
Rank = Annotated[int, Field(strict=True, ge=1, le=99)]


class SetOptimizer(_Op):
    """The steady-state layer (engineer): on or off, costs (per MV or CV), ranks ("<cv>:<low|high|setpoint>");
    what the request does not name stays as it is."""

    op: Literal["set_optimizer"]
    enabled: bool | None = None
    # |cost| ≤ service.core.optimizer.MAX_COST (not imported: the console does not load the core)
    costs: Annotated[dict[Name, Annotated[StrictFinite, Field(ge=-1e6, le=1e6)]], Field(max_length=64)] | None = None
    ranks: Annotated[dict[RankKey, Rank], Field(max_length=64)] | None = None


Role = Literal["operator", "engineer"]
ROLE_RANK: dict[str, int] = {"operator": 1, "engineer": 2}

class UsageError(ValueError):
    """Console arguments that parse but make no request."""


@dataclass(frozen=True)
class Console:
    """An `apc ctl` action: its help, its arguments, and the request it builds (None: no request, e.g.
    `alarms list`); `build` raises UsageError for arguments that make no request."""

    action: str
    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    build: Callable[[argparse.Namespace], dict[str, Any] | None]


@dataclass(frozen=True)
class RequestKind:
    """One operator request: its model, the least role that may send it, the operation that applies it
    (a method of service.scan.operations.Operations) and the console action that sends it."""

    model: type[_Op]
    role: Role
    handler: str
    console: Console


def name_value(text: str) -> tuple[str, float]:
    """An argparse type: NAME=VALUE with a finite number."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE, e.g. steam_valve=11.5")
    return name, finite_float(value)


def _mode_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target_mode", choices=("auto", "manual", "commissioning"), metavar="auto|manual|commissioning")
    p.add_argument("--output", action="append", type=name_value, default=[], metavar="NAME=VALUE",
                   help="manual output of an input (repeatable; with manual only)")


def _mode_request(args: argparse.Namespace) -> dict[str, Any]:
    if args.output and args.target_mode != "manual":
        raise UsageError("--output: only with manual")
    return {"op": "set_mode", "mode": args.target_mode} | ({"outputs": dict(args.output)} if args.output else {})


def _limits_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name")
    p.add_argument("--low", type=finite_float, required=True)
    p.add_argument("--high", type=finite_float, required=True)


def _named(state: str, choices: tuple[str, str]) -> Callable[[argparse.ArgumentParser], None]:
    def arguments(p: argparse.ArgumentParser) -> None:
        p.add_argument("name")
        p.add_argument(state, choices=choices)
    return arguments


def _alarm_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("verb", choices=("list", "ack", "shelve", "unshelve"))
    p.add_argument("alarm", nargs="?", help="the alarm's id (apc ctl alarms list shows them)")
    p.add_argument("--for", dest="duration_s", type=finite_float, help="shelve: seconds")
    p.add_argument("--reason", help="shelve: why")


def _alarm_request(args: argparse.Namespace) -> dict[str, Any] | None:
    shelving = args.duration_s is not None or args.reason is not None
    if args.verb == "list":
        if args.alarm is not None or shelving:
            raise UsageError("alarms list takes no alarm id, --for or --reason")
        return None
    if args.alarm is None:
        raise UsageError(f"alarms {args.verb}: the alarm's id is required")
    if args.verb == "shelve":
        if args.duration_s is None or args.reason is None:
            raise UsageError("alarms shelve: --for SECONDS and --reason TEXT are required")
        return {"op": "shelve_alarm", "alarm": args.alarm, "duration_s": args.duration_s, "reason": args.reason}
    if shelving:
        raise UsageError(f"alarms {args.verb}: --for and --reason are for shelve only")
    return {"op": f"{args.verb}_alarm", "alarm": args.alarm}


def _setpoint_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name")
    p.add_argument("value", type=finite_float)
    p.add_argument("--at", dest="at_t_s", type=finite_float, help="plant time (s) the change begins at")
    p.add_argument("--rate", type=finite_float, help="ramp at this many units per second (default: a step)")


def _setpoint_request(args: argparse.Namespace) -> dict[str, Any]:
    timing = {k: v for k, v in (("at_t_s", args.at_t_s), ("rate", args.rate)) if v is not None}
    return {"op": "set_setpoint", "signal": args.name, "value": args.value} | timing


def _optimizer_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("state", nargs="?", choices=("on", "off"), help="switch the layer on or off")
    p.add_argument("--cost", action="append", type=name_value, default=[], metavar="NAME=VALUE",
                   help="linear cost of an MV or CV per engineering unit (repeatable; negative maximises)")
    p.add_argument("--rank", action="append", type=name_value, default=[], metavar="CV:SIDE=RANK",
                   help="rank of a CV's low, high or setpoint (repeatable; 1 = given up last)")


def _optimizer_request(args: argparse.Namespace) -> dict[str, Any]:
    request: dict[str, Any] = {"op": "set_optimizer"}
    if args.state is not None:
        request["enabled"] = args.state == "on"
    if args.cost:
        request["costs"] = dict(args.cost)
    for key, rank in args.rank:
        if rank != int(rank):
            raise UsageError(f"--rank {key}={rank:g}: a rank is a whole number")
        request.setdefault("ranks", {})[key] = int(rank)
    if len(request) == 1:
        raise UsageError("optimizer: give on|off, --cost NAME=VALUE or --rank CV:SIDE=RANK")
    return request


_ALARMS = Console("alarms", "alarms: list, ack ID, shelve ID --for S --reason TEXT, unshelve ID", _alarm_arguments,
                  _alarm_request)

# Every request, one record each. An operator sets limits within the operator bounds, an engineer
# within the engineering bounds (the role is checked again by the operation).
REQUESTS: dict[str, RequestKind] = {
    "set_setpoint": RequestKind(SetSetpoint, "operator", "set_setpoint", Console(
        "set-setpoint", "set_setpoint: the setpoint of a controlled output, at once or scheduled (--at) or "
        "ramped (--rate)", _setpoint_arguments, _setpoint_request)),
    "set_mode": RequestKind(SetMode, "operator", "set_mode", Console(
        "mode", "set_mode: auto, manual (optionally with the outputs per input), or commissioning (propose only)",
        _mode_arguments, _mode_request)),
    "set_ftcs": RequestKind(SetFtcs, "engineer", "set_ftcs", Console(
        "ftcs", "set_ftcs: FTCS on or off (engineer)", lambda p: p.add_argument("state", choices=("on", "off")),
        lambda a: {"op": "set_ftcs", "enabled": a.state == "on"})),
    "reset_compensation": RequestKind(ResetCompensation, "engineer", "reset_compensation", Console(
        "reset-compensation", "reset_compensation of one location (engineer)",
        lambda p: p.add_argument("location", help='"sensor:<output>" or "actuator:<input>"'),
        lambda a: {"op": "reset_compensation", "location": a.location})),
    "set_limits": RequestKind(SetLimits, "operator", "set_limits", Console(
        "limits", "set_limits: low and high limit of a controlled output (CV) or an input (MV)", _limits_arguments,
        lambda a: {"op": "set_limits", "variable": a.name, "low": a.low, "high": a.high})),
    "set_cv": RequestKind(SetCv, "operator", "set_cv", Console(
        "cv", "set_cv: a controlled output in or out of the controller", _named("state", ("enable", "disable")),
        lambda a: {"op": "set_cv", "signal": a.name, "enabled": a.state == "enable"})),
    "set_mv": RequestKind(SetMv, "operator", "set_mv", Console(
        "mv", "set_mv: an input in or out of service", _named("state", ("in", "out")),
        lambda a: {"op": "set_mv", "signal": a.name, "in_service": a.state == "in"})),
    "set_optimizer": RequestKind(SetOptimizer, "engineer", "set_optimizer", Console(
        "optimizer", "set_optimizer: the steady-state layer on or off, its costs and ranks (engineer)",
        _optimizer_arguments, _optimizer_request)),
    "ack_alarm": RequestKind(AckAlarm, "operator", "alarm", _ALARMS),
    "shelve_alarm": RequestKind(ShelveAlarm, "operator", "alarm", _ALARMS),
    "unshelve_alarm": RequestKind(UnshelveAlarm, "operator", "alarm", _ALARMS),
}
# The least role that may send each request.
REQUIRED_ROLE: dict[str, Role] = {op: kind.role for op, kind in REQUESTS.items()}
CONSOLE: dict[str, Console] = {kind.console.action: kind.console for kind in REQUESTS.values()}

Request = SetSetpoint | SetMode | SetFtcs | ResetCompensation | SetLimits | SetCv | SetMv | SetOptimizer | AlarmOp
OpRequest = TypeAdapter(Annotated[Request, Field(discriminator="op")])
assert set(get_args(Request)) == {kind.model for kind in REQUESTS.values()}, "every request model has its record"


@dataclass(frozen=True)
class ParsedOp:
    """A request after parsing (outside the scan lock): the request, or why it is refused, and the
    role of the key it came on."""

    request: Request | None
    error: str | None
    echo: str  # the start of the payload, for the event of a refused request
    role: Role = "operator"
    # The querier's Zenoh id as its query states it (apc_common.bus: the query's source info), or None.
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
