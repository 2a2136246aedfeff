"""The alarm sources: one record per source, the one place that says what an alarm is.

Each record gives the source's default priority (and why), what its alarms are about (one alarm, or
one per FTCS location or per variable), whether it is annunciated while the controller is in manual,
the text of what it watches, the events that raise it and the way it returns: events, a number of
clean scans, the MPC solving again, or the controller leaving a mode. The alarm book
(service.scan.alarms) runs on this table alone; a new source is a new record here (and
tests/test_alarms.py walks the table: every source complete, every event it names an event kind).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from service.config.sections import AlarmsConfig

# An event → (the alarm's subject or None, the text), or None: this event does not concern the source.
Match = Callable[[Any], tuple[str | None, str] | None]
# variable: a CV or an MV; mv: an MV; disturbance: a measured disturbance (feedforward)
Subject = Literal["location", "bounded_location", "variable", "mv", "disturbance", "constraint"]


@dataclass(frozen=True)
class AlarmSource:
    name: str
    priority: Literal[1, 2, 3]  # the default; [alarms] priority overrides it
    why: str  # why that priority
    watches: str  # what an alarm of this source watches ("{subject}" is its location or variable)
    raised_by: Mapping[str, Match]  # event kind → what it says
    returned_by: Mapping[str, Match] = field(default_factory=dict)  # event kind → what it says (None: not this)
    subject: Subject | None = None  # None: one alarm; else one per FTCS location, bounded location, variable or
    # steady-state constraint ("<cv>:<low|high|setpoint>")
    in_manual: bool = False  # annunciated in manual too (else suppressed by design there)
    # Other returns: "clean_scans" (scans without a new activation, the count an [alarms] field gives),
    # "solved" (a scan whose MPC solved), "mode_left" (the controller is no longer in `mode_left`).
    returns_after: Literal["clean_scans", "solved", "mode_left"] | None = None
    clean_scans_field: str | None = None  # with "clean_scans": the [alarms] field of the count
    clean_of: str = ""  # with "clean_scans": what a clean scan is without ("a stall")
    mode_left: str | None = None
    # The priority the raising event gives its alarm, over `priority` (an [alarms] priority still wins); None:
    # `priority` for every alarm of the source.
    event_priority: Callable[[Any], Literal[1, 2, 3]] | None = None

    def alarm_id(self, subject: str | None) -> str:
        return self.name if subject is None else f"{self.name}:{subject}"

    def clean_scans(self, config: AlarmsConfig) -> int:
        return int(getattr(config, self.clean_scans_field or ""))


def _location(ev: Any) -> str:
    return f"{ev.location.type}:{ev.location.signal}"


def _request(ev: Any, op: str, **values: Any) -> bool:
    req = ev.request
    return req.get("op") == op and all(req.get(k) == v for k, v in values.items())


def _put_back(ev: Any) -> tuple[str, str] | None:
    """An operator put a CV back in the controller or an MV back in service."""
    if (_request(ev, "set_cv", enabled=True) or _request(ev, "set_mv", in_service=True)) \
            and isinstance(ev.request.get("signal"), str):
        name = ev.request["signal"]
        return name, f"{name} put back in by an operator"
    return None


def _reset(ev: Any) -> tuple[str, str]:  # the instrument was seen to: both of its FTCS alarms return
    return _location(ev), f"compensation at {_location(ev)} reset"


SOURCES: dict[str, AlarmSource] = {s.name: s for s in (
    AlarmSource(
        "fault_isolated", 2, "compensated, the controller keeps running on it: act soon",
        "fault isolated at {subject}",
        raised_by={"fault_isolated": lambda ev: (_location(ev), f"fault isolated at {_location(ev)}: magnitude "
                                                                 f"{ev.magnitude:.4g}")},
        returned_by={"compensation_reset": _reset,
                     "compensation_withdrawn": lambda ev: (_location(ev), f"compensation at {_location(ev)} withdrawn: "
                                                                          "a disturbance explains the innovations")},
        subject="location"),
    AlarmSource(
        "compensation_beyond_bound", 1, "a failed instrument or forged data the FTCS refuses to compensate",
        "compensation at {subject} beyond its bound",
        raised_by={"compensation_beyond_bound": lambda ev: (_location(ev), f"{ev.step} estimate {ev.estimate:.4g} "
                                                            f"at {_location(ev)} beyond its bound {ev.bound:.4g}: "
                                                            "not compensated")},
        returned_by={"compensation_reset": _reset,
                     "compensation_applied": lambda ev: (_location(ev), f"compensation at {_location(ev)} applied "
                                                                        "within its bound")},
        subject="bounded_location"),
    AlarmSource(
        "fallback", 1, "the controller stopped controlling", "fallback: measurements missing or invalid",
        raised_by={"fallback_entered": lambda ev: (None, f"fallback: {ev.reason}; {ev.action}")},
        returns_after="mode_left", mode_left="fallback"),
    AlarmSource(
        "no_plant_data", 1, "the controller has had nothing to control from since it started: a wrong plant id or "
        "endpoint, or no plant", "no plant data: no valid sample since the start",
        raised_by={"no_plant_data": lambda ev: (None, f"no plant data: {ev.reason}")},
        returned_by={"plant_data_arrived": lambda ev: (None, f"first valid sample after {ev.silent_scans} scans")},
        in_manual=True),  # the operator's outputs then go to a plant that may not be listening
    AlarmSource(
        "watchdog", 1, "a stuck scan also stops the operator's outputs", "watchdog: a scan stuck",
        raised_by={"watchdog": lambda ev: (None, f"watchdog: {ev.reason}")}, in_manual=True,
        returns_after="clean_scans", clean_scans_field="watchdog_return_scans", clean_of="a stall"),
    AlarmSource(
        "scan_error", 1, "no command goes out while the mode may still say auto",
        "scan error: a scan raised, its command held",
        raised_by={"scan_error": lambda ev: (None, f"scan error: {ev.reason}; command {ev.command}")}, in_manual=True,
        returns_after="clean_scans", clean_scans_field="scan_error_return_scans", clean_of="an error"),
    AlarmSource(
        "solver_fallback", 3, "the previous plan's next move, still guarded; it clears itself (advisory)",
        "MPC solver fallback",
        raised_by={"solver_fallback": lambda ev: (None, f"MPC solver fallback ({ev.solver_status}): the previous "
                                                        "plan's next move")},
        returns_after="solved"),
    AlarmSource(
        "variable_taken_out", 2, "the controller keeps running on the other variables: act soon",
        "{subject} taken out automatically",
        raised_by={"variable_taken_out": lambda ev: (ev.variable, f"{ev.variable} taken out: {ev.reason}")},
        returned_by={"op_applied": _put_back,
                     "variable_restored": lambda ev: (ev.variable, f"{ev.variable} back in: {ev.reason}")},
        subject="variable"),
    AlarmSource(
        "feedforward_held", 2, "the controller keeps running without that disturbance's feedforward: act soon",
        "{subject}'s feedforward off (reading held)",
        raised_by={"feedforward_held": lambda ev: (ev.variable, f"{ev.variable} held at {ev.held:.4g}: {ev.reason}")},
        returned_by={"feedforward_resumed": lambda ev: (ev.variable, f"{ev.variable} read again after "
                                                                     f"{ev.healthy_scans} good readings")},
        subject="disturbance"),
    AlarmSource(
        "readback_mismatch", 2, "the plant no longer takes that MV from the controller (the DCS took it back): "
        "it is held out of service; act soon", "{subject}'s read-back departs from its command",
        raised_by={"readback_mismatch": lambda ev: (ev.variable, f"{ev.variable} read back {ev.readback:.4g} "
                                                                 f"against the command {ev.command:.4g} for "
                                                                 f"{ev.scans} scans: out of service, held")},
        returned_by={"op_applied": _put_back}, subject="mv"),
    AlarmSource(
        "estimator_diverged", 1, "the divergence guard replaced the controller or holds the command: act now",
        "divergence guard: the controller's innovations far above their covariance",
        raised_by={"estimator_diverged": lambda ev: (None, f"estimator diverged ({ev.formulation}): window energy "
                                                           f"{ev.statistic:.4g} above {ev.threshold:.4g} for "
                                                           f"{ev.windows} windows; "
                                                           + ("switched to cmpc" if ev.action == "switch_to_cmpc"
                                                              else "command held (manual)"))},
        # An operator's auto re-arms the guard (service.core.controller); its hold is the service's own
        # manual, which the operator must see, so it is annunciated in manual.
        returned_by={"op_applied": lambda ev: (None, "divergence guard re-armed by an operator (set_mode auto)")
                     if _request(ev, "set_mode", mode="auto") else None},
        in_manual=True),
    AlarmSource(
        "optimizer_relaxation", 2, "the steady-state layer gives up a ranked CV limit or setpoint; its priority "
        "follows the rank (1 → 1, 2 → 2, 3 and beyond → 3)", "steady-state target: {subject} given up",
        raised_by={"relaxation_started": lambda ev: (ev.constraint, f"{ev.constraint} (rank {ev.rank}) given up by "
                                                                   f"{ev.amount:.4g} at the steady-state target")},
        returned_by={"relaxation_ended": lambda ev: (ev.constraint, f"{ev.constraint} held again (largest "
                                                                   f"relaxation {ev.largest:.4g})")},
        subject="constraint", event_priority=lambda ev: min(ev.rank, 3)),
    AlarmSource(
        "model_quality", 3, "the controller keeps running on a model that predicts these pairs worse: schedule "
        "their re-identification (an engineer's task, no operator action now)",
        "model quality: every input–output pair predicted within tolerance",
        raised_by={"model_quality": lambda ev: (None, "model quality: " + ", ".join(
            f"{p.output} <- {p.input} gain {p.gain_error:+.0%} ± {p.sd:.0%}" for p in ev.pairs)
            + " (beyond ±" + f"{ev.tolerance:.0%}); re-identify these pairs (apc excite, apc identify)")},
        returned_by={"model_quality_restored": lambda ev: (None, "model quality: no pair degraded any more")}),
)}


def source_of(alarm: str) -> AlarmSource:
    """The source of an alarm id; raises ValueError for an id no source makes."""
    name, sep, subject = alarm.partition(":")
    source = SOURCES.get(name)
    if source is None or (source.subject is not None) != bool(sep and subject):
        raise ValueError(f"{alarm!r} is not an alarm id ('<source>' or '<source>:<location or variable>')")
    return source


def condition_changes(ev: Any) -> list[tuple[str, bool, str]]:
    """What one event (a service.scan.events model, or any object with `kind` and its fields) says of
    the alarm conditions: (alarm id, active, text)."""
    out = []
    for source in SOURCES.values():
        for active, matches in ((True, source.raised_by), (False, source.returned_by)):
            match = matches.get(ev.kind)
            said = match(ev) if match is not None else None
            if said is not None:
                out.append((source.alarm_id(said[0]), active, said[1]))
    return out


def alarm_ids(subjects: Mapping[Subject, list[str]]) -> list[str]:
    """Every alarm a controller can raise, given its FTCS locations, bounded locations and variables."""
    return [s.alarm_id(subject) for s in SOURCES.values()
            for subject in ([None] if s.subject is None else subjects.get(s.subject, []))]


def check_alarms_config(config: AlarmsConfig) -> list[tuple[str, str]]:
    """(field, error) of each [alarms] entry that names no source."""
    known = ", ".join(SOURCES)
    return [(f"{what}.{name}" if what == "priority" else what, f"{name!r} is not an alarm source ({known})")
            for what, names in (("priority", config.priority), ("suppress_in_manual", config.suppress_in_manual or []))
            for name in names if name not in SOURCES]
