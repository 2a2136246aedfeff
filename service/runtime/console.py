"""What `apc serve` says on its console while it runs: one line per isolation, mode change and alarm
transition (`--quiet` silences it). The event log has everything; these are the events an operator at the
console must not miss, printed by the writer thread once they are on disk (never by the scan: a slow
terminal must not delay it), each as

    apc serve csth: #12 t=500 s WARN fault isolated at sensor:temperature: 0.4139 (95 % 0.3582 … 0.4696), onset 400 s
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from apc_common.errors import printable


def _location(rec: dict[str, Any]) -> str:
    loc = rec.get("location") or {}
    return f"{loc.get('type')}:{loc.get('signal')}"


def _isolated(rec: dict[str, Any]) -> str:
    ci = rec.get("interval_95")
    within = f" (95 % {ci[0]:.4g} … {ci[1]:.4g})" if ci else ""
    return (f"fault isolated at {_location(rec)}: {rec['magnitude']:.4g}{within}, onset {rec['occurred_s']:g} s, "
            f"confirmed {rec['confirmed_s']:g} s")


LINES: dict[str, Callable[[dict[str, Any]], str]] = {
    "fault_isolated": _isolated,
    "mode_changed": lambda r: f"mode {r['previous']} → {r['mode']}",
    "fallback_entered": lambda r: f"mode → fallback: {r['reason']}; {r['action']}",
    "fallback_left": lambda r: f"mode fallback → auto after {r['healthy_scans']} healthy scans",
    "alarm_changed": lambda r: f"alarm {r['alarm']} (priority {r['priority']}) {r['previous']} → {r['state']}: "
                               f"{r['reason']}",
}


def console_line(name: str, rec: dict[str, Any]) -> str | None:
    """The console line of a logged event record of controller `name`, or None: not one of LINES."""
    line = LINES.get(rec.get("kind", ""))
    if line is None:
        return None
    return printable(f"apc serve {name}: #{rec.get('id')} t={rec.get('t_s', 0.0):g} s {rec.get('level')} {line(rec)}")
