"""The message contract, in one place: every message on every key expression, as pydantic models.

The models themselves live with their owners and are gathered here — `apc_common.wire`
(Measurement, Truth, Command, Proposal), `service.scan.events` (every event kind, the FTCS's and the
service's), `service.scan.requests` (the operator requests), `service.scan.status` (`StatusReply`,
apc/<id>/status) — and the request's reply is defined here: `OpReply` (apc/<id>/ops). `KEYS` says which message
travels on which key and who publishes it. `schema()` is the JSON Schema of all of them;
docs/messages.schema.json is its output (`python -m service.edge.contract --write` regenerates it,
tests/test_contract.py keeps it current) and docs/messages.md explains each key, kind and field.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from apc_common.wire import Command, Measurement, Proposal, StaleCommand, Truth
from service.scan.events import EVENT, Level
from service.scan.requests import OpRequest
from service.scan.retained import Replica
from service.scan.status import StatusReply

SCHEMA_PATH = Path(__file__).resolve().parents[2] / "docs" / "messages.schema.json"


class OpReply(BaseModel):
    """The answer to an operator request; a rejected request changed nothing."""

    model_config = ConfigDict(extra="forbid")

    accepted: bool
    reason: str = Field(description="what was done, or why it was refused")
    durable: bool = Field(description="the change (state and events) was on disk before the reply "
                          "(false: the disk did not confirm within 2 s; the change is in force)")
    replicated: bool | None = Field(None, description="a hot-standby pair: the standby acknowledged the "
                                    "change (false: a standby is present but did not within sync_wait_s, or "
                                    "refuses the primary's replicas; absent: a single service, or no standby)")


class EventRecord(BaseModel):
    """What the event log holds and apc/<id>/events carries, beyond the event's own fields."""

    id: int = Field(ge=0, description="the record's number in the event log: increasing by one, never reused "
                    "(a restart neither loses nor repeats one)")
    level: Level = Field(description="fixed per kind (alarm_changed: by its priority): INFO, WARN, ERROR, "
                         "DEBUG (diagnostics, never alarms)")


OperatorRequest: TypeAdapter[Any] = OpRequest

# key expression (under an optional namespace) → (message, publisher, how)
KEYS: dict[str, tuple[str, str, str]] = {
    "plant/<id>/meas": ("Measurement", "plant (emulator)", "put, every sample"),
    "plant/<id>/truth": ("Truth", "emulator only", "put, every sample, after the measurement"),
    "plant/<id>/cmd": ("Command", "service", "put, every scan with a command"),
    "plant/<id>/alive": ("—", "plant", "liveliness token"),
    "apc/<id>/events": ("Event (+ EventRecord)", "service", "put, once each, after the log's fsync"),
    "apc/<id>/status": ("StatusReply", "service", "queryable: empty query → reply"),
    "apc/<id>/ops": ("OperatorRequest → OpReply", "service", "queryable: request → reply"),
    "apc/<id>/ops/<role>": ("OperatorRequest → OpReply", "service", "queryable: request → reply; one key per "
                            "role (operator, engineer), the router's access control decides who may send"),
    "apc/<id>/alive": ("—", "service", "liveliness token"),
    "apc/<id>/proposed": ("Proposal", "service", "put, every scan with a sample while in commissioning (the "
                          "plant gets no command then)"),
    "apc/<id>/primary/<instance>": ("—", "a pair's primary", "liveliness token while it is primary"),
    "apc/<id>/retained": ("Replica", "a pair's primary", "put, after each write of its state or events"),
    "apc/<id>/standby/status": ("StatusReply", "a pair's standby", "queryable: empty query → reply"),
    "apc/<id>/standby/sync": ("{last_event_id} → {ok, last_event_id}", "a pair's standby",
                              "queryable: the primary waits for it before answering an accepted request"),
    "plant/<id>/stale": ("StaleCommand", "plant (emulator, OPC UA bridge)", "put, per command of an older epoch"),
    "apc/<id>/instance/<instance>": ("—", "each instance of a pair", "liveliness token: one instance per name"),
    "plant/<id>/status": ("{applied, epoch, stale_commands, steps_with_two_epochs, handover_steps, "
                          "steps_with_two_commanders, steps_by_epoch, …}", "emulator",
                          "queryable: the command counters (a pair's instances ask it the newest epoch)"),
}

MESSAGES: dict[str, TypeAdapter[Any]] = {
    "Measurement": TypeAdapter(Measurement), "Truth": TypeAdapter(Truth), "Command": TypeAdapter(Command),
    "Event": EVENT, "EventRecord": TypeAdapter(EventRecord), "OperatorRequest": OperatorRequest,
    "OpReply": TypeAdapter(OpReply), "StatusReply": TypeAdapter(StatusReply),
    "Replica": TypeAdapter(Replica), "StaleCommand": TypeAdapter(StaleCommand),
    "Proposal": TypeAdapter(Proposal),
}


def schema() -> dict[str, Any]:
    """The JSON Schema of every message, and the key table."""
    return {
        "title": "apc message contract",
        "description": "JSON messages on the Zenoh keys of docs/messages.md; unknown fields are rejected.",
        "keys": {key: {"message": m, "publisher": p, "how": h} for key, (m, p, h) in KEYS.items()},
        "messages": {name: adapter.json_schema() for name, adapter in MESSAGES.items()},
    }


def schema_text() -> str:
    return json.dumps(schema(), indent=1, sort_keys=True, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.edge.contract", description=__doc__)
    parser.add_argument("--write", action="store_true", help=f"write {SCHEMA_PATH}")
    args = parser.parse_args(argv)
    if args.write:
        SCHEMA_PATH.write_text(schema_text(), encoding="utf-8")
    else:
        print(schema_text(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
