"""The shift report's content, from the event records of a period (service.commands.report reads them):
a summary, each CV against its setpoint and limits, each MV against its limits, the KPIs over time, the
alarms, the mode and the operator's actions as a timeline, and the event list. One self-contained HTML
file (inline SVG and CSS, no script), so it opens offline in any browser.

The series come from the `kpi_snapshot` events (one per KPI bucket: mean, min and max of each CV and MV,
its setpoint and limits, the last hour's figures); the mode from `mode_changed`, `fallback_entered`,
`fallback_left` and `restarted`; the alarms from `alarm_changed`; the interventions from `op_applied`.
"""

from __future__ import annotations

import html
import math
from collections import Counter, defaultdict
from typing import Any

from service.commands.report_svg import PALETTE, Band, Chart, Lane, Series, chart_svg, timeline_svg

MODE_COLOURS = {"auto": "#7a9a7a", "manual": "#d9a440", "fallback": "#c0504d"}
STATE_COLOURS = {"active_unacknowledged": "#c0504d", "active_acknowledged": "#e08a3c",
                 "returned_unacknowledged": "#e6c84f"}
MARKS = {"op_applied": "#1f4e79", "op_rejected": "#7f7f7f", "fault_isolated": "#7f5fa8",
         "model_quality": "#8a5a44", "estimator_diverged": "#c0504d", "solver_fallback": "#d08b1c"}
MODE_KINDS = {"mode_changed", "fallback_entered", "fallback_left", "restarted"}
CSS = """body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:960px}
h1{font-size:22px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:13px}td,th{padding:3px 8px;border-bottom:1px solid #e4e4e4;text-align:left}
figure{margin:10px 0 18px}figcaption{font-weight:600;font-size:14px;margin-bottom:2px}
.tick{font-size:11px;fill:#444}.legend{font-size:12px}.key{margin-right:14px;white-space:nowrap}
.key i{display:inline-block;width:14px;height:3px;margin-right:4px;vertical-align:middle}
.WARN{color:#a15c00}.ERROR{color:#b00020}.note{color:#666;font-size:13px}"""


def _mode_intervals(records: list[dict[str, Any]], t0: float, t1: float) -> list[tuple[float, float, str]]:
    """(start, end, mode) over [t0, t1], from the mode events (the mode before the first: the first
    snapshot's, else the first mode event's `previous`, else auto)."""
    changes = [(r["t_s"], _mode_after(r)) for r in records if r["kind"] in MODE_KINDS]
    snapshots = [r for r in records if r["kind"] == "kpi_snapshot"]
    first = next((r.get("previous") for r in records if r["kind"] == "mode_changed"), None)
    mode = snapshots[0]["mode"] if snapshots and (not changes or snapshots[0]["t_s"] <= changes[0][0]) \
        else first or "auto"
    out, start = [], t0
    for t, after in changes:
        if after != mode:
            out.append((start, max(t, start), mode))
            start, mode = max(t, start), after
    out.append((start, t1, mode))
    return [(a, b, m) for a, b, m in out if b > a]


def _mode_after(rec: dict[str, Any]) -> str:
    kind = rec["kind"]
    return {"fallback_entered": "fallback", "fallback_left": "auto"}.get(kind) or str(rec.get("mode", "auto"))


def summary(records: list[dict[str, Any]], t0: float, t1: float) -> list[tuple[str, str]]:
    """The period's figures, each computed from the events themselves."""
    span = t1 - t0
    modes = Counter()
    for a, b, m in _mode_intervals(records, t0, t1):
        modes[m] += b - a
    ops = Counter(r["request"].get("op") for r in records if r["kind"] == "op_applied")
    raised = Counter(r["alarm"].split(":")[0] for r in records if r["kind"] == "alarm_changed"
                     and r["state"] == "active_unacknowledged")
    kinds = Counter(r["kind"] for r in records)
    rows = [("period (plant time)", f"{t0:.0f} s … {t1:.0f} s ({span / 3600:.2f} h)"),
            ("service factor (time in auto)", f"{100 * modes['auto'] / span:.1f} %" if span > 0 else "–"),
            ("time in manual / fallback", f"{modes['manual'] / 60:.1f} min / {modes['fallback'] / 60:.1f} min"),
            ("operator interventions", ", ".join(f"{k} {v}" for k, v in sorted(ops.items())) or "none"),
            ("interventions per hour", f"{3600 * sum(ops.values()) / span:.2f}" if span > 0 else "–"),
            ("alarms annunciated", ", ".join(f"{k} {v}" for k, v in sorted(raised.items())) or "none"),
            ("fallbacks / solver fallbacks", f"{kinds['fallback_entered']} / {kinds['solver_fallback']}"),
            ("faults isolated", str(kinds["fault_isolated"])),
            ("model-quality alarms", str(kinds["model_quality"]))]
    last = next((r for r in reversed(records) if r["kind"] == "kpi_snapshot"), None)
    if last is not None:
        hour = last["hour"]
        rows.append(("last hour at the end: service factor, innovation energy / threshold",
                     f"{_pct(hour.get('service_factor'))}, {_num(hour.get('energy_ratio'))}"))
        rows.append(("last hour: Harris index per CV", ", ".join(f"{k} {_num(v)}" for k, v in
                                                                  hour.get("harris", {}).items())))
        rows.append(("last hour: utilisation per MV", ", ".join(f"{k} {_pct(v)}" for k, v in
                                                                 hour.get("utilisation", {}).items())))
    return rows


def _pct(x: Any) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def _num(x: Any) -> str:
    return "–" if x is None else f"{x:.3g}"


def variable_charts(snapshots: list[dict[str, Any]], part: str) -> list[Chart]:
    """One chart per CV ('cv': mean, min–max band, setpoint, limits) or MV ('mv': mean, band, limits)."""
    names = list(snapshots[0][part]) if snapshots else []
    charts = []
    for name in names:
        rows = [(s["t_s"], s[part].get(name)) for s in snapshots]
        rows = [(t, v) for t, v in rows if v is not None]
        mean = Series("mean", [(t, v[0]) for t, v in rows], PALETTE[0], 2.0)
        band = Band("min … max", [(t, v[1], v[2]) for t, v in rows], PALETTE[0])
        limit = 4 if part == "cv" else 3
        series = [mean]
        if part == "cv":
            series.append(Series("setpoint", [(t, v[3]) for t, v in rows], "#000000", 1.2, step=True))
        series += [Series("low limit", [(t, v[limit]) for t, v in rows], PALETTE[1], 1.2, True, "5 3"),
                   Series("high limit", [(t, v[limit + 1]) for t, v in rows], PALETTE[1], 1.2, True, "5 3")]
        kind = "CV" if part == "cv" else "MV"
        charts.append(Chart(f"{kind} {name}", "", series, [band]))
    return charts


def kpi_charts(snapshots: list[dict[str, Any]]) -> list[Chart]:
    """The last hour's figures as they moved: service factor and MV utilisation, the Harris index and the
    innovation ratio per CV, the innovation energy against its threshold."""
    def per(key: str) -> dict[str, list[tuple[float, float | None]]]:
        out: dict[str, list[tuple[float, float | None]]] = defaultdict(list)
        for s in snapshots:
            for name, v in s["hour"].get(key, {}).items():
                out[name].append((s["t_s"], v))
        return out

    def lines(d: dict[str, list[tuple[float, float | None]]], offset: int = 0) -> list[Series]:
        return [Series(n, pts, PALETTE[(i + offset) % len(PALETTE)]) for i, (n, pts) in enumerate(d.items())]

    service = [Series("service factor", [(s["t_s"], s["hour"].get("service_factor")) for s in snapshots],
                      "#000000", 2.0)]
    energy = [Series("innovation energy / χ² threshold", [(s["t_s"], s["hour"].get("energy_ratio"))
                                                          for s in snapshots], PALETTE[0], 2.0),
              Series("threshold", [(s["t_s"], 1.0) for s in snapshots], PALETTE[1], 1.2, dash="5 3")]
    return [Chart("Service factor and MV utilisation (last hour)", "fraction", service + lines(per("utilisation"), 1),
                  y_range=(0.0, 1.0)),
            Chart("Harris index per CV (last hour; 1 = minimum variance)", "η", lines(per("harris")),
                  y_range=(0.0, 1.0)),
            Chart("Innovation standard deviation / the model's, per CV (last hour)", "ratio",
                  lines(per("innovation_ratio"))),
            Chart("Innovation energy against its χ² threshold (last hour)", "ratio", energy)]


def timeline(records: list[dict[str, Any]], t0: float, t1: float) -> list[Lane]:
    """The mode, each alarm that left normal, and the operator's and the service's notable events."""
    mode = Lane("mode", [(a, b, MODE_COLOURS.get(m, "#999"), f"{m}: {a:.0f}–{b:.0f} s")
                         for a, b, m in _mode_intervals(records, t0, t1)])
    alarms: dict[str, list[tuple[float, str]]] = defaultdict(list)
    for r in records:
        if r["kind"] == "alarm_changed":
            alarms[r["alarm"]].append((r["t_s"], r["state"]))
    lanes = [mode]
    for alarm, changes in alarms.items():
        lane = Lane(alarm)
        for (t, state), (t_next, _) in zip(changes, [*changes[1:], (t1, "")], strict=True):
            if state in STATE_COLOURS:
                lane.intervals.append((t, t_next, STATE_COLOURS[state], f"{alarm}: {state} from {t:.0f} s"))
        lanes.append(lane)
    marks = Lane("events (operator, faults, model)")
    for r in records:
        if r["kind"] in MARKS:
            marks.marks.append((r["t_s"], MARKS[r["kind"]], f"{r['t_s']:.0f} s {event_line(r)}"))
    return [*lanes, marks]


def event_line(rec: dict[str, Any]) -> str:
    """'kind: field=value, …' of a record, whatever its kind."""
    skip = {"id", "kind", "level", "t_s", "scan", "operator_visible"}
    parts = []
    for k, v in rec.items():
        if k in skip:
            continue
        if isinstance(v, float):
            v = f"{v:.4g}" if math.isfinite(v) else str(v)
        elif isinstance(v, dict) and set(v) == {"type", "signal"}:
            v = f"{v['type']}:{v['signal']}"
        parts.append(f"{k}={v}")
    return f"{rec['kind']}: " + ", ".join(parts)


def build(records: list[dict[str, Any]], t0: float, t1: float, title: str) -> str:
    """The report of the records of [t0, t1] (plant time), as one HTML document."""
    snapshots = [r for r in records if r["kind"] == "kpi_snapshot"]
    parts = [f"<h1>{html.escape(title)}</h1>",
             "<table>" + "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>"
                                 for k, v in summary(records, t0, t1)) + "</table>"]
    if not snapshots:
        parts.append('<p class="note">No kpi_snapshot events in this period (a service before them, or [kpi] '
                     "snapshots = false): no CV, MV or KPI plots.</p>")
    for heading, charts in (("Controlled variables (CV)", variable_charts(snapshots, "cv")),
                            ("Manipulated variables (MV)", variable_charts(snapshots, "mv")),
                            ("KPIs over time", kpi_charts(snapshots) if snapshots else [])):
        if charts:
            parts.append(f"<h2>{heading}</h2>" + "".join(chart_svg(c, t0, t1) for c in charts))
    parts.append("<h2>Alarms, mode and events</h2>" + timeline_svg("Timeline", timeline(records, t0, t1), t0, t1))
    shown = [r for r in records if r.get("level") != "DEBUG"]
    rows = "".join(f'<tr class="{html.escape(str(r.get("level")))}"><td>{r["t_s"]:.0f}</td>'
                   f"<td>{html.escape(str(r.get('level')))}</td><td>{html.escape(event_line(r))}</td></tr>"
                   for r in shown)
    parts.append(f"<h2>Events ({len(shown)}, diagnostics left out)</h2><table><tr><th>t (s)</th><th>level</th>"
                 f"<th>event</th></tr>{rows}</table>")
    return (f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{CSS}</style></head><body>{''.join(parts)}</body></html>")
