"""The operator view: the entity layout the service logs to, and the Rerun blueprint over it.

The layout (entity paths) lives here, beside the blueprint that shows it, so that the trace
adapter (`service.edge.traces`) and the panels cannot drift apart. Signal names are escaped, so
any name the model carries is a single path part. A fault location "<type>:<signal>" becomes
the two parts "<type>/<signal>".

    outputs/<y>/{measured,compensated,truth,setpoint,reference,limit_low,limit_high,predicted_end,ss_target}
    inputs/<u>/{command,true,limit_low,limit_high,ss_target}   ss_target: the steady-state layer's target
    predictions/<y>               p scalars per scan: ŷ(k+1|k) ... ŷ(k+p|k)
    innovations/<y>
    fdi/fdt/{stat,threshold}      fdi/fct/{sum,threshold}
    fdi/guard/{energy,threshold}  the divergence guard: energy of the window being filled, a window's threshold
    fdi/glr/<type>/<signal>       GLR statistic T of each hypothesis (confirmation scans)
    fault/compensation/<type>/<signal>, and its /{low95,high95}: the estimate's 95 % interval
    events                        text log with levels
    health/{scan_ms,jitter_ms,overruns}, health/mode (text log, on change)
    status/variables              markdown: mode, each CV and MV (in / out, limits, at a limit), on change
    alarms                        markdown: the alarm list (priority, state, shelved), on change
    status/steady_state           markdown: the steady-state layer (targets against now, active and relaxed
                                  limits, shadow prices), on change; only with an [optimizer] section
    inputs/<u>/target             the command the controller's plan settles at (its steady state)
    overview/status               markdown: the mode and the alarms that need action, on change
    kpi                           markdown: the last hour's KPIs and the model-quality watch, on change

Two tabs: the overview a shift operator reads in seconds (ISA-101 style: each CV and MV against its limits,
setpoint and steady-state target on a grey background, no legends, colour only where it means something;
the mode and the alarms that need action; the KPIs), and the engineering panels. See docs/operator-view.md
for what each panel tells the operator.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.archetypes import PlotBackground

SCAN_TIMELINE = "scan"
PLANT_TIMELINE = "plant_time"

OUTPUT_ROLES = ("measured", "compensated", "truth", "setpoint", "reference", "limit_low", "limit_high",
                "predicted_end", "ss_target")
INPUT_ROLES = ("command", "true", "limit_low", "limit_high", "ss_target", "target")
EVENTS = "events"
VARIABLES = "status/variables"
STEADY_STATE = "status/steady_state"
ALARMS = "alarms"
MODE = "health/mode"
OVERVIEW_STATUS = "overview/status"
KPI = "kpi"
HEALTH = ("scan_ms", "jitter_ms", "overruns")


def _part(name: str) -> str:
    return rr.escape_entity_path_part(name)


def output_path(name: str, role: str | None = None) -> str:
    base = f"outputs/{_part(name)}"
    return base if role is None else f"{base}/{role}"


def input_path(name: str, role: str | None = None) -> str:
    base = f"inputs/{_part(name)}"
    return base if role is None else f"{base}/{role}"


def prediction_path(name: str) -> str:
    return f"predictions/{_part(name)}"


def innovation_path(name: str) -> str:
    return f"innovations/{_part(name)}"


def location_parts(location: str) -> str:
    """'sensor:temperature' -> 'sensor/temperature' (the signal name escaped)."""
    kind, sep, signal = location.partition(":")
    if not sep or not kind or not signal:
        raise ValueError(f"location: {location!r} is not '<type>:<signal name>'")
    return f"{_part(kind)}/{_part(signal)}"


def glr_path(location: str) -> str:
    return f"fdi/glr/{location_parts(location)}"


def compensation_path(location: str) -> str:
    return f"fault/compensation/{location_parts(location)}"


INTERVAL_SIDES = ("low95", "high95")


def compensation_interval_path(location: str, side: str) -> str:
    """One side ("low95" or "high95") of the 95 % interval of a compensation in force."""
    return f"{compensation_path(location)}/{side}"


def health_path(name: str) -> str:
    return f"health/{name}"


def _series_view(name: str, origin: str, contents: list[str], window_s: float,
                 **style: object) -> rrb.TimeSeriesView:
    """A plot of the recent past: the last `window_s` behind the time cursor, on both timelines.
    Months of data must not be queried on every frame, and the operator wants the recent past
    (the viewer's own default x zoom is about a minute)."""
    recent = rrb.TimeRange(
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    return rrb.TimeSeriesView(
        name=name,
        origin=origin,
        contents=contents,
        axis_x=rrb.TimeAxis(view_range=recent),
        time_ranges=[
            rrb.VisibleTimeRange(PLANT_TIMELINE, recent),
            rrb.VisibleTimeRange(
                SCAN_TIMELINE,
                start=rrb.TimeRangeBoundary.cursor_relative(seq=-round(window_s)),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            ),
        ],
        **style,  # type: ignore[arg-type]
    )


# The overview's look (ISA-101: a grey ground, the process value dark, colour kept for what needs attention).
_GROUND = [224, 224, 224]
_OVERVIEW_LINES = {"compensated": ([40, 55, 80], 2.5), "command": ([40, 55, 80], 2.5), "setpoint": ([0, 0, 0], 1.0),
                   "limit_low": ([170, 95, 30], 1.5), "limit_high": ([170, 95, 30], 1.5),
                   "predicted_end": ([120, 140, 185], 1.0), "target": ([120, 140, 185], 1.0),
                   "ss_target": ([120, 140, 185], 1.0)}
# ss_target: the economic layer's (only with an [optimizer] section; issue 31: the steady-state target).
OVERVIEW_OUTPUT_ROLES = ("compensated", "setpoint", "limit_low", "limit_high", "predicted_end", "ss_target")
OVERVIEW_INPUT_ROLES = ("command", "limit_low", "limit_high", "target", "ss_target")


def _overview_plot(title: str, path_of, name: str, roles: tuple[str, ...], window_s: float) -> rrb.TimeSeriesView:
    paths = {role: path_of(name, role) for role in roles}
    overrides = {path: rr.SeriesLines(colors=[_OVERVIEW_LINES[role][0]], widths=[_OVERVIEW_LINES[role][1]])
                 for role, path in paths.items()}
    return _series_view(title, path_of(name), list(paths.values()), window_s, overrides=overrides,
                        plot_legend=rrb.PlotLegend(visible=False), background=PlotBackground(color=_GROUND))


def overview_tab(output_names: Sequence[str], input_names: Sequence[str], window_s: float) -> rrb.Horizontal:
    """Each CV (compensated value, setpoint, limits, where the plan takes it) and each MV (command, limits, the
    command its plan settles at), the mode with the alarms that need action, and the KPIs."""
    cvs = [_overview_plot(f"CV {y}", output_path, y, OVERVIEW_OUTPUT_ROLES, window_s) for y in output_names]
    mvs = [_overview_plot(f"MV {u}", input_path, u, OVERVIEW_INPUT_ROLES, window_s) for u in input_names]
    side = [rrb.TextDocumentView(name="Mode and alarms to act on", origin=OVERVIEW_STATUS),
            rrb.TextDocumentView(name="KPIs (last hour)", origin=KPI)]
    return rrb.Horizontal(rrb.Vertical(*cvs, name="CVs"), rrb.Vertical(*mvs, name="MVs"),
                          rrb.Vertical(*side, name="Status"), column_shares=[2, 2, 1.2], name="Overview")


def operator_blueprint(
    output_names: Sequence[str],
    input_names: Sequence[str],
    hypotheses: Sequence[str],
    *,
    window_s: float = 1800.0,
) -> rrb.Blueprint:
    """Two tabs: the overview (`overview_tab`), opened first, and the engineering panels in four columns:
    outputs (one panel each, with their limits in force and the prediction at the end of the horizon),
    inputs (with their limits) and predictions, FDI statistics against their thresholds, and the alarm
    list, the variables' status, events, compensation in force and scan health. `hypotheses` are the GLR
    locations ("sensor:<y>", "actuator:<u>", ...); the GLR and compensation panels list exactly those.
    `window_s` is the visible history in plant seconds."""

    def plot(name: str, origin: str, contents: list[str], **style: object) -> rrb.TimeSeriesView:
        return _series_view(name, origin, contents, window_s, **style)

    outputs = [plot(f"Output {y}", output_path(y), [f"{output_path(y)}/**"]) for y in output_names]
    inputs = [plot(f"Input {u}", input_path(u), [f"{input_path(u)}/**"]) for u in input_names]
    # p series per output: a legend of them would hide the plot (the fan's shading says near and far).
    predictions = plot("Predicted outputs", "predictions", [prediction_path(y) for y in output_names],
                       plot_legend=rrb.PlotLegend(visible=False))
    fdi = [
        plot("FDT statistic vs threshold", "fdi/fdt", ["fdi/fdt/**"]),
        plot("FCT sum vs threshold", "fdi/fct", ["fdi/fct/**"]),
        plot("GLR statistic per hypothesis", "fdi/glr", [glr_path(h) for h in hypotheses] or ["fdi/glr/**"]),
        plot("Innovations", "innovations", [innovation_path(y) for y in output_names]),
        plot("Divergence guard: window energy vs threshold", "fdi/guard", ["fdi/guard/**"]),
    ]
    compensated = [path for h in hypotheses if not h.startswith("disturbance:")
                   for path in (compensation_path(h), *(compensation_interval_path(h, s) for s in INTERVAL_SIDES))]
    faults = [
        rrb.TextDocumentView(name="Alarms", origin=ALARMS),
        rrb.TextDocumentView(name="Variables", origin=VARIABLES),
        rrb.TextDocumentView(name="Steady state", origin=STEADY_STATE),
        rrb.TextLogView(name="Events", origin="/", contents=[EVENTS, MODE]),
        plot("Compensation in force", "fault/compensation", compensated or ["fault/compensation/**"]),
        plot("Scan health", "health", [health_path(h) for h in HEALTH]),
    ]
    engineering = rrb.Horizontal(
        rrb.Vertical(*outputs, name="Outputs"),
        rrb.Vertical(*inputs, predictions, name="Inputs"),
        rrb.Vertical(*fdi, name="Fault detection"),
        rrb.Vertical(*faults, name="Faults and health"),
        name="Engineering",
    )
    return rrb.Blueprint(
        rrb.Tabs(overview_tab(output_names, input_names, window_s), engineering, active_tab=0),
        rrb.TimePanel(timeline=PLANT_TIMELINE),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )
