"""The alarm book: which of the service's events are alarms, and each alarm's ISA-18.2 / IEC 62682 lifecycle.

Pure and I/O-free: the supervisor feeds it every event it produces (`update`, with the mode), ends
each scan with `end_scan` (the scan's period and whether the MPC solved), and applies the
operator's `ack_alarm`, `shelve_alarm` and `unshelve_alarm` (`apply`); each returns the
`alarm_changed` events of the transitions it made. Times are passed in: the book's clock
(`clock_s`) is the sum of the scan periods it has been given, retained with its state, so a
shelve expires after that many scans whatever the plant's time does (a restarted plant may
start its time again at 0) and also while no sample arrives.

An alarm is one source at one place (`<source>` or `<source>:<location|variable>`); its condition
comes and goes with the events (`condition_changes`, docs/alarms.md lists the return of each), and
its state follows the ISA-18.2 machine:

    normal --active--> active_unacknowledged --ack--> active_acknowledged --return--> normal
    active_unacknowledged --return--> returned_unacknowledged --ack--> normal
    returned_unacknowledged --active--> active_unacknowledged

An alarm is not annunciated while shelved (until it is unshelved or its shelve expires) or while
the controller is in manual (suppressed by design, for the sources `[alarms] suppress_in_manual`
lists): its condition is still tracked and logged, a return still moves its state, but a new
activation leaves the state as it is. When annunciation resumes (unshelved, expired, out of
manual), an alarm whose condition is still active is annunciated then (active_unacknowledged); one
whose condition came and went meanwhile stays as it was, its log records say what happened.
Diagnostics (`fdt_alarm`, `fct_rejected`) are never alarms.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from apc_common.errors import clip, describe
from service.config.sections import AlarmsConfig
from service.scan.alarm_sources import SOURCES, AlarmSource, condition_changes, source_of
from service.scan.events import AlarmChanged, AlarmPriority, AlarmState
from service.scan.requests import AckAlarm, AlarmOp, ShelveAlarm

ACTIVE = ("active_unacknowledged", "active_acknowledged")


class AlarmStatus(BaseModel):
    """One alarm in the status reply (`alarms`)."""

    model_config = ConfigDict(extra="forbid")

    alarm: str
    priority: AlarmPriority
    state: AlarmState
    shelved_until_s: float | None = Field(description="alarm clock (`alarm_clock_s`) time the shelve expires; "
                                          "null: not shelved")
    shelve_reason: str | None
    text: str = Field(description="what the alarm is about: its last activation, or what it watches")
    since_s: float = Field(description="alarm clock time it entered its state")


class AlarmRow(NamedTuple):
    """One line of the operator view's alarm panel."""

    alarm: str
    priority: int
    state: str
    shelved: bool
    text: str


class RetainedAlarm(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    alarm: str
    condition: bool
    state: AlarmState
    since_s: float
    shelved_until_s: float | None = None
    shelve_reason: str | None = None
    text: str
    clean_scans: Annotated[int, Field(ge=0)] = 0
    priority: Literal[1, 2, 3] | None = None  # what its raising event gave it; None: the source's (older files)


class RetainedAlarms(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    clock_s: Annotated[float, Field(ge=0)]
    alarms: list[RetainedAlarm]


# The ISA-18.2 transitions (docs/alarms.md): the state after a condition change, and after an ack.
def after_condition(state: AlarmState, active: bool, annunciated: bool) -> AlarmState:
    """`annunciated`: neither shelved nor suppressed (a held-back activation leaves the state)."""
    if active:
        return "active_unacknowledged" if annunciated and state in ("normal", "returned_unacknowledged") else state
    if state == "active_unacknowledged":
        return "returned_unacknowledged"
    return "normal" if state == "active_acknowledged" else state


def after_ack(state: AlarmState) -> AlarmState:
    """Raises ValueError when there is nothing to acknowledge."""
    if state == "active_unacknowledged":
        return "active_acknowledged"
    if state == "returned_unacknowledged":
        return "normal"
    raise ValueError(f"alarm: nothing to acknowledge (it is {state})")


@dataclass
class _Alarm:
    alarm: str
    source: AlarmSource
    text: str
    condition: bool = False
    state: AlarmState = "normal"
    since_s: float = 0.0
    shelved_until_s: float | None = None
    shelve_reason: str | None = None
    clean_scans: int = 0  # scans done without a new stall or error (the watchdog and scan error return)
    priority: int | None = None  # what the raising event gave it (AlarmSource.event_priority), else None


class AlarmBook:
    """Every alarm of one service and its state. `update`, `end_scan` and `apply` return the
    `alarm_changed` events of their transitions; `apply` raises ValueError, changing nothing,
    for an unknown alarm or a transition the state does not allow."""

    def __init__(self, config: AlarmsConfig, alarms: Iterable[str] = ()) -> None:
        """`config` checked (`alarm_sources.check_alarms_config`: the supervisor's checks name the field);
        `alarms`: the ids of the alarms the controller can raise (`alarm_sources.alarm_ids`)."""
        self.config = config
        suppressed = config.suppress_in_manual
        self._suppress_in_manual = frozenset(  # source names
            [s.name for s in SOURCES.values() if not s.in_manual] if suppressed is None else suppressed)
        self.mode = "auto"  # the controller's, as of the last update
        self.clock_s = 0.0
        self._alarms: dict[str, _Alarm] = {}
        self._triggered: set[str] = set()  # alarms (re)activated since the last end_scan
        for alarm in alarms:
            self._add(alarm)

    def priority_of(self, a: _Alarm) -> int:
        """An [alarms] priority of its source, else what its raising event gave it, else the source's."""
        return self.config.priority.get(a.source.name, a.priority or a.source.priority)

    def _add(self, alarm: str) -> _Alarm:
        source = source_of(alarm)
        entry = _Alarm(alarm, source, source.watches.format(subject=alarm.partition(":")[2]), since_s=self.clock_s)
        self._alarms[alarm] = entry
        return entry

    # -- annunciation -----------------------------------------------------------------------------

    def _suppressed(self, a: _Alarm) -> bool:
        return self.mode == "manual" and a.source.name in self._suppress_in_manual

    def _annunciated(self, a: _Alarm) -> bool:
        return a.shelved_until_s is None and not self._suppressed(a)

    def _event(self, a: _Alarm, previous: AlarmState, reason: str, t_s: float, scan: int) -> AlarmChanged:
        if a.state != previous:
            a.since_s = self.clock_s
        return AlarmChanged(t_s=t_s, scan=scan, alarm=a.alarm, priority=self.priority_of(a),
                            previous=previous, state=a.state, reason=clip(reason))

    def _condition(self, a: _Alarm, active: bool, text: str, t_s: float, scan: int) -> list[AlarmChanged]:
        if active:
            self._triggered.add(a.alarm)
            a.clean_scans = 0
            a.text = clip(text)
        if active == a.condition:
            return []
        a.condition = active
        previous, annunciated = a.state, self._annunciated(a)
        a.state = after_condition(previous, active, annunciated)
        if active and not annunciated:
            why = "shelved" if a.shelved_until_s is not None else "suppressed by design (manual)"
            return [self._event(a, previous, f"condition active, not annunciated: {why}: {text}", t_s, scan)]
        return [self._event(a, previous, text if active else f"returned: {text}", t_s, scan)]

    def _annunciate_if_held(self, a: _Alarm, why: str, t_s: float, scan: int) -> list[AlarmChanged]:
        """An alarm whose condition became active while it was held back (shelved, or suppressed in
        manual) and is no longer held back is annunciated now."""
        if a.condition and a.state in ("normal", "returned_unacknowledged") and self._annunciated(a):
            previous, a.state = a.state, "active_unacknowledged"
            return [self._event(a, previous, f"{why}; still active: {a.text}", t_s, scan)]
        return []

    # -- what the supervisor feeds -----------------------------------------------------------------

    def update(self, events: Iterable[Any], mode: str, t_s: float, scan: int) -> list[AlarmChanged]:
        """The events the service produced (a scan's or an operator request's) and the mode after them."""
        out: list[AlarmChanged] = []
        previous_mode, self.mode = self.mode, mode
        for ev in events:
            for alarm, active, text in condition_changes(ev):
                a = self._alarms.get(alarm)
                if a is None and not active:
                    continue  # a return of an alarm never raised
                a = a or self._add(alarm)
                if active and a.source.event_priority is not None:
                    a.priority = a.source.event_priority(ev)
                out += self._condition(a, active, text, t_s, scan)
        for a in self._alarms.values():  # a source that returns when the controller leaves a mode
            if a.source.returns_after == "mode_left" and a.condition and mode != a.source.mode_left:
                out += self._condition(a, False, f"controller left {a.source.mode_left} ({mode})", t_s, scan)
        why = f"out of manual ({mode})" if previous_mode == "manual" else "no longer suppressed"
        for a in self._alarms.values():
            out += self._annunciate_if_held(a, why, t_s, scan)
        return out

    def end_scan(self, period_s: float, solved: bool, t_s: float, scan: int) -> list[AlarmChanged]:
        """A scan is done: the clock moves on by `period_s`; shelves expire; the watchdog counts the
        scan, and so do scan errors; `solved`: the MPC ran and solved this scan (the solver fallback's return)."""
        self.clock_s += period_s
        out: list[AlarmChanged] = []
        for a in self._alarms.values():
            if a.shelved_until_s is not None and a.shelved_until_s <= self.clock_s:
                out += self._unshelve(a, "shelve expired", t_s, scan)
        for a in self._alarms.values():
            rule = a.source.returns_after
            if not a.condition or a.alarm in self._triggered or rule not in ("clean_scans", "solved"):
                continue
            if rule == "solved":
                if solved:
                    out += self._condition(a, False, "the MPC solved", t_s, scan)
                continue
            a.clean_scans += 1
            if a.clean_scans >= a.source.clean_scans(self.config):
                out += self._condition(a, False, f"{a.clean_scans} scans done without {a.source.clean_of}", t_s, scan)
        self._triggered.clear()
        return out

    # -- operator requests -------------------------------------------------------------------------

    def apply(self, req: AlarmOp, t_s: float, scan: int) -> tuple[str, list[AlarmChanged]]:
        """An `ack_alarm`, `shelve_alarm` or `unshelve_alarm` request; (what was done, events).
        Raises ValueError, changing nothing, for an unknown alarm or a transition not allowed."""
        a = self._alarms.get(req.alarm)
        if a is None:
            raise ValueError(clip(f"alarm: {req.alarm!r} is not an alarm of this service (the status field "
                                  "`alarms` lists them)"))
        if isinstance(req, AckAlarm):
            previous, state = a.state, after_ack(a.state)
            a.state = state
            return f"alarm {a.alarm} acknowledged ({previous} -> {state})", [
                self._event(a, previous, "acknowledged", t_s, scan)]
        if isinstance(req, ShelveAlarm):
            if a.shelved_until_s is not None:
                raise ValueError(f"alarm: {a.alarm} is already shelved (until {a.shelved_until_s:g} s on the "
                                 "alarm clock); unshelve it first")
            if req.duration_s > self.config.max_shelve_s:
                raise ValueError(f"duration_s: {req.duration_s:g} s is longer than the longest shelve, "
                                 f"[alarms] max_shelve_s = {self.config.max_shelve_s:g} s")
            a.shelved_until_s, a.shelve_reason = self.clock_s + req.duration_s, req.reason
            return f"alarm {a.alarm} shelved for {req.duration_s:g} s", [
                self._event(a, a.state, f"shelved for {req.duration_s:g} s: {req.reason}", t_s, scan)]
        if a.shelved_until_s is None:
            raise ValueError(f"alarm: {a.alarm} is not shelved")
        return f"alarm {a.alarm} unshelved", self._unshelve(a, "unshelved by an operator", t_s, scan)

    def _unshelve(self, a: _Alarm, why: str, t_s: float, scan: int) -> list[AlarmChanged]:
        a.shelved_until_s, a.shelve_reason = None, None
        return self._annunciate_if_held(a, why, t_s, scan) or [self._event(a, a.state, why, t_s, scan)]

    # -- what the service shows and retains ---------------------------------------------------------

    def _text(self, a: _Alarm) -> str:
        if a.condition and self._suppressed(a) and a.state not in ACTIVE:
            return f"{a.text} [suppressed in manual]"
        return a.text

    def status(self) -> list[dict[str, Any]]:
        """Every alarm (status field `alarms`), in a fixed order."""
        return [AlarmStatus(alarm=a.alarm, priority=self.priority_of(a), state=a.state,
                            shelved_until_s=a.shelved_until_s, shelve_reason=a.shelve_reason, text=self._text(a),
                            since_s=a.since_s).model_dump() for a in self._alarms.values()]

    def rows(self) -> list[AlarmRow]:
        """The operator view's alarm list: the alarms not normal, shelved, or active but suppressed;
        highest priority first, then unacknowledged before acknowledged, then the oldest first."""
        rank = {"active_unacknowledged": 0, "returned_unacknowledged": 1, "active_acknowledged": 2, "normal": 3}
        shown = [a for a in self._alarms.values()
                 if a.state != "normal" or a.shelved_until_s is not None or a.condition]
        shown.sort(key=lambda a: (self.priority_of(a), rank[a.state], a.since_s, a.alarm))
        return [AlarmRow(a.alarm, self.priority_of(a), a.state, a.shelved_until_s is not None,
                         self._text(a)) for a in shown]

    def retained_state(self) -> dict[str, Any]:
        """`RetainedAlarms` as a dict, built directly: it is written every scan, and a restore validates it
        (`check_retained`); tests/test_alarms.py checks it is what the model dumps."""
        return {"clock_s": self.clock_s, "alarms": [
            {"alarm": a.alarm, "condition": a.condition, "state": a.state, "since_s": a.since_s,
             "shelved_until_s": a.shelved_until_s, "shelve_reason": a.shelve_reason, "text": a.text,
             "clean_scans": a.clean_scans,
             "priority": a.priority} for a in self._alarms.values()]}

    @staticmethod
    def check_retained(state: dict[str, Any]) -> RetainedAlarms:
        """`state` validated; raises ValueError for the wrong shape or an alarm id no source makes."""
        try:
            kept = RetainedAlarms.model_validate(state)
        except ValidationError as err:
            raise ValueError(f"alarms: {describe(err)}") from None
        for r in kept.alarms:
            try:
                source_of(r.alarm)
            except ValueError as err:
                raise ValueError(f"alarms: {err}") from None
        return kept

    def restore(self, state: dict[str, Any], mode: str) -> None:
        """The retained alarms (priorities come from the configuration in force); raises ValueError,
        changing nothing, for a state of the wrong shape or an alarm id no source makes."""
        kept = self.check_retained(state)
        self.clock_s, self.mode = kept.clock_s, mode
        for r in kept.alarms:
            a = self._alarms.get(r.alarm) or self._add(r.alarm)
            a.condition, a.state, a.since_s, a.text, a.clean_scans = r.condition, r.state, r.since_s, r.text, \
                r.clean_scans
            a.shelved_until_s, a.shelve_reason, a.priority = r.shelved_until_s, r.shelve_reason, r.priority
