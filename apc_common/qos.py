"""The Zenoh QoS of each key the product uses: one table, applied by `apc_common.bus` to every publisher
and query by its key, so the plant's samples, the commands and the operators' replies win over
bulk traffic (and over junk sent at Zenoh's default QoS) at every hop.

Zenoh keeps one transmission queue per priority on each link and serves the highest first; a router
forwards a message with the priority, congestion control and express flag it was sent with. Through a
router, the plant's samples, the operators' queries and any junk on `plant/<id>/meas` share the one
link from the router to the service: at Zenoh's default priority (data) the samples queued behind the
junk, and when that queue was full the router dropped them with it (docs/reliability.md, the flood).

- Measurements and commands: `real_time`, express (sent at once, not held for a batch), congestion
  control `drop`: a sample or a command late by a period is worth nothing, and a put must never stall
  the scan or the plant's step.
- Status and requests: `interactive_high`, express, `block`: a request or a reply an operator waits for
  must not be dropped; its queue holds only these, so blocking waits for nothing but them. A reply goes
  with its query's priority and express flag (Zenoh 1.10 ignores a replier's own), so the query's QoS,
  which `Bus.query` takes from this table, decides both ways.
- Events and the pair's replica: `data_high` (above the bulk, below the control loop); the truth (a
  diagnostic for the operator view): `data_low`.
- Anything else: Zenoh's defaults.

Patterns are matched on the end of a key (a namespace prefix may come before it); `*` is one chunk.
This module imports no zenoh: the bus turns the names into Zenoh's enums.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

Priority = Literal["real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background"]


class Qos(NamedTuple):
    priority: Priority
    congestion_control: Literal["drop", "block"]
    express: bool


CONTROL_LOOP = Qos("real_time", "drop", True)
INTERACTIVE = Qos("interactive_high", "block", True)
RECORD = Qos("data_high", "drop", False)
DIAGNOSTIC = Qos("data_low", "drop", False)

# (the key's last chunks, `*` any one chunk) → its QoS. The first pattern that matches wins.
TABLE: tuple[tuple[tuple[str, ...], Qos], ...] = (
    (("plant", "*", "meas"), CONTROL_LOOP),
    (("plant", "*", "cmd"), CONTROL_LOOP),
    (("plant", "*", "stale"), CONTROL_LOOP),  # a pair's old primary steps down on it
    (("apc", "*", "status"), INTERACTIVE),
    (("apc", "*", "standby", "status"), INTERACTIVE),
    (("apc", "*", "standby", "sync"), INTERACTIVE),  # an accepted request waits for it
    (("plant", "*", "status"), INTERACTIVE),
    (("apc", "*", "ops"), INTERACTIVE),
    (("apc", "*", "ops", "*"), INTERACTIVE),
    (("apc-fleet", "*", "status"), INTERACTIVE),
    (("apc-fleet", "*", "ops"), INTERACTIVE),
    (("apc", "*", "events"), RECORD),
    (("apc", "*", "retained"), RECORD),
    (("plant", "*", "truth"), DIAGNOSTIC),
)


def qos_of(key: str) -> Qos | None:
    """The QoS of `key` (a concrete key, no wildcards), or None: Zenoh's defaults."""
    chunks = key.split("/")
    for pattern, qos in TABLE:
        tail = chunks[-len(pattern):]
        if len(tail) == len(pattern) and all(p in ("*", c) for p, c in zip(pattern, tail, strict=True)):
            return qos
    return None
