"""What an operator request changed, for its audit record (the `before`/`after` of op_applied and
op_rejected).

Generic over the requests: the supervisor's status before and after a request, flattened to dotted
paths (`setpoints.level`, `compensation.sensor:temperature`; a list or a scalar is one entry), and
the entries that differ. So a request added later is audited without code of its own. A rejected
request changed nothing; its record shows the entries the request names instead. Pure.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def flatten(status: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """`status` as {dotted path: value}: nested dicts are walked, anything else is one entry."""
    out: dict[str, Any] = {}
    for key, value in status.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out |= flatten(value, path + ".")
        else:
            out[path] = value
    return out


def changes(before: Mapping[str, Any], after: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The entries of two flattened views that differ: (their values before, their values after);
    an entry present on one side only is null on the other."""
    paths = [p for p in {**before, **after} if before.get(p) != after.get(p) or (p in before) != (p in after)]
    return {p: before.get(p) for p in paths}, {p: after.get(p) for p in paths}


def named(view: Mapping[str, Any], request: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of a flattened view that a request names: an entry with a path component equal to
    a name the request carries (a string value, or a key of a dict value: a signal, a location, an
    input), or under a top-level field that a request field or the request's noun names (`set_mode`
    → `mode`, `set_ftcs` → `ftcs`, `ack_alarm` → `alarms`)."""
    names: set[str] = set()
    for field, value in request.items():
        if field == "op":
            continue
        if isinstance(value, str):
            names.add(value)
        elif isinstance(value, Mapping):
            names |= {str(k) for k in value}
    op = str(request.get("op", ""))
    noun = op.partition("_")[2]
    fields = {f for f in request if f != "op"} | {noun, noun + "s"}
    return {path: value for path, value in view.items()
            if path.split(".", 1)[0] in fields or any(f".{n}." in f".{path}." for n in names)}

