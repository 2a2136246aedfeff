"""The operator layout in Rerun: `TraceLogger` maps traces and events onto the entity paths of
`dashboards.operator`, with the blueprint and the static styling; `write_recording` is its
lock-step form (no thread) for the simulator. Every sink goes through `TraceLogger`, the one
piece of code that knows how a trace is drawn.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import rerun as rr

from dashboards.operator import (
    ALARMS,
    EVENTS,
    HEALTH,
    INTERVAL_SIDES,
    KPI,
    MODE,
    OVERVIEW_STATUS,
    PLANT_TIMELINE,
    SCAN_TIMELINE,
    STEADY_STATE,
    VARIABLES,
    compensation_interval_path,
    compensation_path,
    glr_path,
    health_path,
    innovation_path,
    input_path,
    operator_blueprint,
    output_path,
    prediction_path,
)
from dashboards.style import PALETTE
from service.scan.trace import AlarmRow, ScanTrace, TraceEvent

_log = logging.getLogger(__name__)

Names = tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]  # outputs, inputs, hypotheses

_LEVELS = {
    "DEBUG": rr.TextLogLevel.DEBUG,
    "INFO": rr.TextLogLevel.INFO,
    "WARN": rr.TextLogLevel.WARN,
    "ERROR": rr.TextLogLevel.ERROR,
}
# role -> (drawn as, colour). Raw samples as dots, so the compensated line drawn over them
# shows the bias removed.
_OUTPUT_STYLE = {
    "measured": ("points", [150, 150, 150]),
    "compensated": ("line", [31, 119, 180]),
    "truth": ("line", [44, 160, 44]),
    "setpoint": ("line", [20, 20, 20]),
    "reference": ("line", [148, 103, 189]),
    "predicted_end": ("line", [158, 202, 225]),  # ŷ(k+p|k): where the output is heading
    "ss_target": ("line", [227, 119, 194]),  # the steady-state layer's target: where it is meant to rest
}
_LIMIT_COLOR = [214, 39, 40]
_LIMIT_ROLES = ("limit_low", "limit_high")
_INPUT_STYLE = {"command": ("line", [31, 119, 180]), "true": ("line", [255, 127, 14]),
                "ss_target": ("line", [227, 119, 194]),
                "target": ("line", [158, 202, 225])}  # where the plan settles, as predicted_end for an output
_STAT = [31, 119, 180]
_THRESHOLD = [214, 39, 40]


def _series(kind: str, color: list[int], name: str) -> rr.SeriesLines | rr.SeriesPoints:
    if kind == "points":
        return rr.SeriesPoints(colors=color, names=[name], marker_sizes=2.0)
    return rr.SeriesLines(colors=color, names=[name], widths=1.5)


class TraceLogger:
    """Maps traces and events onto one RecordingStream. `begin` (after the stream's sinks are
    set) sends the blueprint and the static styling; `scan`/`event` log at the item's time on
    both timelines. Not thread-safe: one thread per logger (Rerun's time cursor is per thread)."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        output_names: Sequence[str],
        input_names: Sequence[str],
        hypotheses: Sequence[str],
    ) -> None:
        self.rec = rec
        self.output_names = tuple(output_names)
        self.input_names = tuple(input_names)
        self.hypotheses = tuple(hypotheses)
        self._horizon: int | None = None
        self._mode: str | None = None
        self._documents: dict[str, str] = {}  # what each markdown panel shows now (logged on change)
        self._styled: set[str] = set()

    def begin(self) -> None:
        rec = self.rec
        # Sent after the sinks are set up: a served web viewer ignores a blueprint given only
        # as the stream's default.
        rec.send_blueprint(
            operator_blueprint(self.output_names, self.input_names, self.hypotheses),
            make_active=True,
            make_default=True,
        )
        for name in self.output_names:
            for role, (kind, color) in _OUTPUT_STYLE.items():
                rec.log(output_path(name, role), _series(kind, color, f"{name} {role.replace('_', ' ')}"), static=True)
            rec.log(innovation_path(name), rr.SeriesLines(names=[f"{name} innovation"]), static=True)
        for name in self.input_names:
            for role, (kind, color) in _INPUT_STYLE.items():
                rec.log(input_path(name, role), _series(kind, color, f"{name} {role}"), static=True)
        for names, path_of in ((self.output_names, output_path), (self.input_names, input_path)):
            for name in names:
                for role in _LIMIT_ROLES:
                    rec.log(path_of(name, role), _series("line", _LIMIT_COLOR, f"{name} {role.replace('_', ' ')}"),
                            static=True)
        for group, value in (("fdt", "stat"), ("fct", "sum"), ("guard", "energy")):
            rec.log(f"fdi/{group}/{value}", rr.SeriesLines(colors=_STAT, names=[value]), static=True)
            rec.log(f"fdi/{group}/threshold", rr.SeriesLines(colors=_THRESHOLD, names=["threshold"]), static=True)
        for i, loc in enumerate(self.hypotheses):
            self._style_location(loc, i)
        for i, h in enumerate(HEALTH):
            rec.log(health_path(h), rr.SeriesLines(colors=PALETTE[i], names=[h]), static=True)

    def _style_location(self, loc: str, i: int) -> None:
        # Locations not declared up front (a trace's own keys) are styled when first seen.
        if loc in self._styled:
            return
        self._styled.add(loc)
        color = PALETTE[i % len(PALETTE)]
        self.rec.log(glr_path(loc), rr.SeriesPoints(colors=color, names=[loc], marker_sizes=4.0), static=True)
        if not loc.startswith("disturbance:"):
            self.rec.log(compensation_path(loc), rr.SeriesLines(colors=color, names=[loc]), static=True)
            for side in INTERVAL_SIDES:  # thin lines either side: how far the estimate can be trusted
                self.rec.log(compensation_interval_path(loc, side),
                             rr.SeriesLines(colors=color, names=[f"{loc} {side}"], widths=0.5), static=True)

    def _style_horizon(self, p: int) -> None:
        if p == self._horizon:
            return
        self._horizon = p
        for name in self.output_names:
            # Near predictions dark, far ones light: the fan reads as "where it is heading".
            shade = np.linspace(40, 210, p).astype(int) if p > 1 else np.array([40])
            colors = np.stack([shade, shade, np.full(p, 230)], axis=1)
            names = [f"{name} ŷ(k+{j}|k)" for j in range(1, p + 1)]
            self.rec.log(prediction_path(name), rr.SeriesLines(colors=colors, names=names), static=True)

    def _at(self, scan: int, t_s: float) -> None:
        self.rec.set_time(SCAN_TIMELINE, sequence=scan)
        self.rec.set_time(PLANT_TIMELINE, duration=t_s)

    def _vector(self, names: Sequence[str], values: np.ndarray | None, path_of, role: str) -> None:
        if values is None:
            return
        values = np.asarray(values, dtype=float).reshape(-1)
        if values.size != len(names):
            raise ValueError(f"{role}: {values.size} values for {len(names)} signals")
        for name, v in zip(names, values, strict=True):
            self.rec.log(path_of(name, role), rr.Scalars(float(v)))

    def scan(self, tr: ScanTrace) -> None:
        self._at(tr.scan, tr.t_s)
        self._variables(tr)
        self._detection(tr)
        self._panels(tr)

    def _variables(self, tr: ScanTrace) -> None:
        """Each output's and input's lines: measured, targets, predictions, limits."""
        rec = self.rec
        for role, values in (
            ("measured", tr.measured),
            ("compensated", tr.compensated),
            ("truth", tr.truth),
            ("setpoint", tr.setpoint),
            ("reference", tr.reference),
        ):
            self._vector(self.output_names, values, output_path, role)
        self._vector(self.input_names, tr.command, input_path, "command")
        self._vector(self.input_names, tr.input_true, input_path, "true")
        self._vector(self.output_names, tr.ss_target(self.output_names), output_path, "ss_target")
        self._vector(self.input_names, tr.ss_target(self.input_names), input_path, "ss_target")
        self._vector(self.input_names, tr.input_target, input_path, "target")
        self._vector(self.output_names, tr.innovation, lambda name, _: innovation_path(name), "innovation")
        if tr.predicted is not None:
            pred = np.asarray(tr.predicted, dtype=float)
            if pred.ndim != 2 or pred.shape[1] != len(self.output_names):
                raise ValueError(f"predicted: shape {pred.shape} is not (p, {len(self.output_names)})")
            self._style_horizon(pred.shape[0])
            for i, name in enumerate(self.output_names):
                rec.log(prediction_path(name), rr.Scalars(pred[:, i]))
                rec.log(output_path(name, "predicted_end"), rr.Scalars(float(pred[-1, i])))
        for names, limits, path_of in ((self.output_names, tr.output_limits, output_path),
                                       (self.input_names, tr.input_limits, input_path)):
            for role, values in zip(_LIMIT_ROLES, limits or (), strict=True):
                for name, v in zip(names, np.asarray(values, dtype=float), strict=True):
                    if np.isfinite(v):  # no line where there is no limit
                        rec.log(path_of(name, role), rr.Scalars(float(v)))

    def _detection(self, tr: ScanTrace) -> None:
        """The FDI's and the guard's statistics, the GLR and compensations per location, the scan's health."""
        rec = self.rec
        for path, value in (
            ("fdi/fdt/stat", tr.fdt_stat),
            ("fdi/fdt/threshold", tr.fdt_threshold),
            ("fdi/fct/sum", tr.fct_sum),
            ("fdi/fct/threshold", tr.fct_threshold),
            ("fdi/guard/energy", tr.guard_energy),
            ("fdi/guard/threshold", tr.guard_threshold),
        ):
            if value is not None:
                rec.log(path, rr.Scalars(float(value)))
        for loc, value in (tr.glr or {}).items():
            self._style_location(loc, len(self._styled))
            rec.log(glr_path(loc), rr.Scalars(float(value)))
        for loc, value in tr.compensation.items():
            self._style_location(loc, len(self._styled))
            rec.log(compensation_path(loc), rr.Scalars(float(value)))
        for loc, interval in (tr.compensation_interval_95 or {}).items():
            self._style_location(loc, len(self._styled))
            for side, value in zip(INTERVAL_SIDES, interval, strict=True):
                rec.log(compensation_interval_path(loc, side), rr.Scalars(float(value)))
        for h, value in zip(HEALTH, (tr.scan_ms, tr.jitter_ms, tr.overruns), strict=True):
            rec.log(health_path(h), rr.Scalars(float(value)))

    def _panels(self, tr: ScanTrace) -> None:
        """The mode's log line on a change, and the text panels (each logged only when its text changed)."""
        if tr.mode != self._mode:
            self._mode = tr.mode
            self.rec.log(MODE, rr.TextLog(f"mode: {tr.mode}", level=rr.TextLogLevel.INFO))
        self._document(VARIABLES, variables_markdown(tr))
        self._document(ALARMS, alarms_markdown(tr.alarms))
        if tr.steady_state is not None:
            self._document(STEADY_STATE, steady_state_markdown(tr.steady_state))
        self._document(OVERVIEW_STATUS, overview_markdown(tr))
        self._document(KPI, kpi_markdown(tr.kpi))

    def _document(self, path: str, text: str) -> None:
        if self._documents.get(path) != text:
            self._documents[path] = text
            self.rec.log(path, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))

    def event(self, ev: TraceEvent) -> None:
        self._at(ev.scan, ev.t_s)
        self.rec.log(EVENTS, rr.TextLog(ev.text, level=_LEVELS[ev.level]))

    def close(self, timeout_s: float) -> None:
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as exc:  # a viewer that never answered: what it did not get is lost
            _log.warning("rerun flush incomplete: %s", exc)
        self.rec.disconnect()


def _limit_text(low: float, high: float) -> str:
    def num(x: float) -> str:
        return f"{x:.4g}" if np.isfinite(x) else "–"

    return f"{num(low)} … {num(high)}"


def variables_markdown(tr: ScanTrace) -> str:
    """The Variables panel: the mode, then one row per CV and MV — in the controller / in service, the
    limits in force and whether it is at one."""
    at = tr.at_limit()
    lines = [f"**Mode: {tr.mode}**", "", "| variable | kind | status | limits in force | at limit |",
             "|---|---|---|---|---|"]
    for kind, names, flags, limits, on, off in (
            ("CV", tr.output_names, tr.cv_enabled, tr.output_limits, "enabled", "**disabled**"),
            ("MV", tr.input_names, tr.mv_in_service, tr.input_limits, "in service", "**out of service (held)**")):
        for i, name in enumerate(names):
            state = on if flags is None or flags[i] else off
            lim = "–" if limits is None else _limit_text(float(limits[0][i]), float(limits[1][i]))
            lines.append(f"| {name} | {kind} | {state}{_reading_text(tr, name)} | {lim} | {at[name] or ''} |")
    for name in (tr.readings or {}):  # the measured disturbances (feedforward)
        if name not in tr.output_names:
            lines.append(f"| {name} | DV | feedforward{_reading_text(tr, name)} | – | |")
    return "\n".join(lines)


def steady_state_markdown(opt: dict) -> str:
    """The Steady state panel: the layer on or off and its objective, then one row per MV and CV: now against
    its target, its state, what is given up and the shadow prices of what binds."""
    on = "on" if opt.get("enabled") else "**off**"
    head = [f"**Steady-state layer: {on}**" + ("" if opt.get("objective_now") is None else
            f" — objective now {opt['objective_now']:.4g}, at target {opt['objective_at_target']:.4g}")]
    targets = opt.get("targets") or {}
    if not targets:
        return "\n".join([*head, "", "No target yet."])
    lines = [*head, "", "| variable | now | target | state | relaxed | shadow price |", "|---|---|---|---|---|---|"]
    now, state = opt.get("now") or {}, opt.get("state") or {}
    for name, target in targets.items():
        relaxed = ", ".join(f"{k.rpartition(':')[2]} {v:.4g}" for k, v in opt.get("relaxed", {}).items()
                            if k.startswith(f"{name}:"))
        prices = ", ".join(f"{k.rpartition(':')[2]} {v:.4g}" for k, v in opt.get("shadow_prices", {}).items()
                           if k.startswith(f"{name}:") and v)
        value = now.get(name)
        marked = f"**{state.get(name, '')}**" if state.get(name) == "relaxed" else state.get(name, "")
        lines.append(f"| {name} | {'–' if value is None else f'{value:.4g}'} | {target:.4g} | {marked} | "
                     f"{relaxed} | {prices} |")
    return "\n".join(lines)


def _reading_text(tr: ScanTrace, name: str) -> str:
    """A bad or recovering reading's health ("; reading predicted (missing_signal)"), else nothing."""
    r = (tr.readings or {}).get(name)
    if r is None or r["state"] == "good":
        return ""
    return f"; **reading {r['state']}** ({r['reason']})"


def alarms_markdown(rows: Sequence[AlarmRow]) -> str:
    """The Alarms panel: one row per alarm, highest priority first (1 is the highest)."""
    if not rows:
        return "No alarms."
    lines = ["| priority | alarm | state | shelved | text |", "|---|---|---|---|---|"]
    for row in sorted(rows, key=lambda a: (a.priority, a.alarm)):
        lines.append(f"| {row.priority} | {row.alarm} | {row.state.replace('_', ' ')} | "
                     f"{'shelved' if row.shelved else ''} | {row.text.replace('|', '/')} |")
    return "\n".join(lines)


def overview_markdown(tr: ScanTrace) -> str:
    """The overview's status: the mode, large, and only the alarms that need action (not normal, not
    shelved), highest priority first; the CVs out and MVs held."""
    act = [a for a in tr.alarms if not a.shelved and a.state != "normal"]
    lines = [f"# {tr.mode.upper()}", ""]
    out = [n for n, on in zip(tr.output_names, tr.cv_enabled or (), strict=False) if not on]
    held = [n for n, on in zip(tr.input_names, tr.mv_in_service or (), strict=False) if not on]
    if out or held:
        lines += [f"CVs out: {', '.join(out) or '–'}; MVs held: {', '.join(held) or '–'}", ""]
    if not act:
        return "\n".join([*lines, "No alarm needs action."])
    lines += ["| priority | alarm | state |", "|---|---|---|"]
    for a in sorted(act, key=lambda a: (a.priority, a.state != "active_unacknowledged", a.alarm)):
        lines.append(f"| {a.priority} | {a.alarm} | {a.state.replace('_', ' ')} |")
    return "\n".join(lines)


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.0f} %"


def _val(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def kpi_markdown(kpi: dict | None) -> str:
    """The KPI panel: the last hour's service factor, interventions, innovation energy, each CV's Harris
    index and innovation ratio, each MV's utilisation, and the model-quality watch."""
    if kpi is None:
        return "KPIs after the first bucket."
    lines = [f"**Service factor** {_pct(kpi.get('service_factor'))} · **interventions** "
             f"{_val(kpi.get('interventions_per_hour'))} /h · **innovation energy / threshold** "
             f"{_val(kpi.get('energy_ratio'))}", "", "| CV | Harris | innovation / model |", "|---|---|---|"]
    lines += [f"| {n} | {_val(h)} | {_val(kpi.get('innovation_ratio', {}).get(n))} |"
              for n, h in kpi.get("harris", {}).items()]
    lines += ["", "| MV | utilisation |", "|---|---|"]
    lines += [f"| {n} | {_pct(u)} |" for n, u in kpi.get("utilisation", {}).items()]
    quality = kpi.get("model_quality")
    if quality is not None:
        named = f": re-identify {', '.join(quality['alarmed'])}" if quality["alarmed"] else ""
        lines += ["", f"**Model quality** {quality['state']}{named}"]
    return "\n".join(lines)


def write_recording(
    path: str | Path,
    traces: Iterable[ScanTrace],
    events: Iterable[TraceEvent],
    output_names: Sequence[str],
    input_names: Sequence[str],
    hypotheses: Sequence[str] = (),
    *,
    application_id: str = "apc",
    recording_id: str | None = None,
) -> Path:
    """Lock-step form: write traces and events to one .rrd (with the operator blueprint), no
    thread. Returns the path."""
    path = Path(path)
    rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
    rec.save(path)
    logger = TraceLogger(rec, output_names, input_names, hypotheses)
    logger.begin()
    for tr in traces:
        logger.scan(tr)
    for ev in events:
        logger.event(ev)
    logger.close(timeout_s=60.0)
    return path
