"""What an operator request changed, for its audit record (the `before`/`after` of op_applied and
op_rejected).

Generic over the requests: the supervisor's status before and after a request, flattened to dotted
paths (`setpoints.level`, `compensation.sensor:temperature`), and the entries that differ. A list of
records that each carry their own id (the `alarms` list, keyed by `alarm`) is flattened per record
(`alarms.<id>.state`), so acknowledging one alarm records that alarm's state, not the whole list;
any other list, and a scalar, is one entry. So a request added later is audited without code of its
own. A rejected request changed nothing; its record shows the entries the request names instead. Pure.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def record_key(name: str, value: Any) -> str | None:
    """The field that identifies each record of the list `name`, if it is a list of records keyed by
    one: every item a dict with the field named as one of the list (`alarms` → `alarm`), or `id`, or
    `name`, holding a string or an integer that no other item holds. None for any other list."""
    if not isinstance(value, list) or not value or not all(isinstance(item, Mapping) for item in value):
        return None
    for key in (name.removesuffix("s"), "id", "name"):
        ids = [item.get(key) for item in value]
        if all(isinstance(i, str | int) and not isinstance(i, bool) for i in ids) and len(set(ids)) == len(ids):
            return key
    return None


def flatten(status: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """`status` as {dotted path: value}: nested dicts are walked, a list of keyed records is walked
    per record (`alarms.<id>.<field>`, the id field itself left out), anything else is one entry."""
    out: dict[str, Any] = {}
    for key, value in status.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out |= flatten(value, path + ".")
        elif (id_field := record_key(str(key), value)) is not None:
            for item in value:
                fields = {k: v for k, v in item.items() if k != id_field}
                out |= flatten(fields, f"{path}.{item[id_field]}.") if fields else {f"{path}.{item[id_field]}": {}}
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
    → `mode`, `set_ftcs` → `ftcs`, `ack_alarm` → `alarms`). Of such a field only the entries that
    carry a name of the request, if any do (`ack_alarm a1`: `alarms.a1.*`, not every alarm)."""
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

    def names_it(path: str) -> bool:
        return any(f".{n}." in f".{path}." for n in names)

    def top(path: str) -> str:
        return path.split(".", 1)[0]

    narrowed = {top(path) for path in view if names_it(path)}
    return {path: value for path, value in view.items()
            if names_it(path) or (top(path) in fields and top(path) not in narrowed)}

