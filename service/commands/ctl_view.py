"""How `apc ctl` shows what a service answers: the status as an operator reads it, the alarm list, one line
per event. Everything that came over the wire goes through `safe` before it is printed."""

from __future__ import annotations

import json
from typing import Any

from pydantic import ValidationError

from apc_common.errors import printable


def safe(value: Any) -> str:
    """`value` as one line of text that cannot drive the terminal (apc_common.errors.printable): whatever
    came over the wire goes through this before it is printed."""
    return printable(value)


def num(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return {True: "yes", False: "no", None: "-"}[value]
    if isinstance(value, float):
        return f"{value:.4g}"
    return safe(value)


def table(header: list[str], rows: list[list[Any]]) -> list[str]:
    cells = [header, *([num(c) for c in row] for row in rows)]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in cells]


def format_status(status: dict[str, Any]) -> str:
    """The status as an operator reads it: the state, the outputs (CVs), the inputs (MVs), the
    compensation, the alarms and the health counters. Fields a service does not report are left out."""
    s = status
    lines = [f"plant {num(s.get('plant_id'))}   mode {num(s.get('mode'))}   ftcs {num(s.get('ftcs'))}   "
             f"plant time {num(s.get('plant_time_s'))} s   scans {num(s.get('scans'))}"]
    if "redundancy" in s:
        r = s["redundancy"]
        lines[0] += f"   {num(r.get('role'))} (epoch {num(r.get('epoch'))}, {num(r.get('instance'))})"
    if s.get("no_plant_data"):
        lines.append(f"NO PLANT DATA: no valid sample since the start ({num(s.get('scans'))} scans); the mode "
                     "says what would run, nothing does: is the plant running, on this plant id and these Zenoh "
                     "endpoints? (health: rejected)")
    limits = s.get("limits", {})

    def limit(name: str, end: str) -> str:
        """The limit in force, `→ target` while it ramps to another one; an MV out of service: held at."""
        entry = limits.get(name, {})
        if entry.get("held") is not None:
            return f"held {num(entry['held'])}"
        in_force, target = entry.get(end), entry.get(f"target_{end}", entry.get(end))
        return num(in_force) if target == in_force else f"{num(in_force)} → {num(target)}"

    outputs = list(s.get("setpoints", {}))
    if outputs:
        lines += ["", *table(["output (CV)", "setpoint", "low", "high", "enabled"],
                              [[n, s["setpoints"][n], limit(n, "low"), limit(n, "high"),
                                s.get("cv_enabled", {}).get(n)] for n in outputs])]
    inputs = list(s.get("last_command", {}))
    if inputs:
        lines += ["", *table(["input (MV)", "command", "manual", "low", "high", "in service"],
                              [[n, s["last_command"][n], s.get("manual_outputs", {}).get(n), limit(n, "low"),
                                limit(n, "high"), s.get("mv_in_service", {}).get(n)] for n in inputs])]
    comp = s.get("compensation", {})
    if comp:
        ci = s.get("compensation_interval_95", {})
        lines += ["", *table(["compensation", "in force", "95 % interval"],
                              [[loc, v, "-" if loc not in ci else f"[{ci[loc][0]:.4g}, {ci[loc][1]:.4g}]"]
                               for loc, v in comp.items()])]
        if s.get("refining"):
            lines.append(f"refining {num(s['refining'])}")
    if s.get("optimizer"):
        from service.commands.optimizer_view import optimizer_lines  # the steady-state layer's rows

        lines += ["", *optimizer_lines(s["optimizer"], table)]
    if "alarms" in s:
        active = [a for a in s["alarms"] if a.get("state") != "normal"]
        lines += ["", f"alarms: {len(active)} not normal of {len(s['alarms'])} (apc ctl alarms list)"]
    health = ("late_samples", "rejected", "overruns", "watchdog_stalls", "scan_errors", "writer_errors",
              "solver_fallbacks", "meas_dropped", "avg_scan_ms", "max_scan_ms")
    shown = [f"{k} {json.dumps(s[k]) if isinstance(s[k], dict) else num(s[k])}" for k in health if k in s]
    if shown:
        lines += ["", "health: " + ", ".join(shown)]
    return "\n".join(lines)


def format_alarms(alarms: list[dict[str, Any]]) -> str:
    if not alarms:
        return "no alarms"
    return "\n".join(table(["alarm", "priority", "state", "since_s", "shelved until", "text"],
                            [[a.get("alarm"), a.get("priority"), a.get("state"), a.get("since_s"),
                              a.get("shelved_until_s"),
                              a.get("text", "") + (f" (shelved: {a['shelve_reason']})" if a.get("shelve_reason")
                                                   else "")] for a in alarms]))


def format_event(rec: dict[str, Any]) -> str:
    """One line per event record: its number, plant time, level and text; a kind this client does
    not know is shown with its raw fields."""
    try:
        from service.scan.events import event_text, parse_record  # the event models (loaded for events only)

        text = event_text(parse_record(rec))
    except ValidationError:
        fields = {k: v for k, v in rec.items() if k not in ("id", "kind", "level", "t_s", "scan", "operator_visible")}
        text = f"{rec.get('kind')}: " + ", ".join(f"{k}={v}" for k, v in fields.items())
    return f"#{num(rec.get('id'))}  t={num(rec.get('t_s'))}  {safe(rec.get('level', ''))}  {safe(text)}"
