"""The health of each reading a controller uses: per CV and per measured disturbance, good or not, and
what follows (`ReadingHealth`, `[bad_data]`). Pure state, no I/O; times are passed in.

A CV without a good reading (missing, non-finite, outside its range, a NAMUR failure signal) rides on its
prediction ("predicted": still in the controller) for `bad_scans_allowed` scans, then is taken out of the
controller ("out": a `variable_taken_out` event naming the reason, the alarm of that name) until
`good_scans` good readings in a row ("returning" while they count) bring it back (`variable_restored`,
the alarm returns). A critical CV (`[bad_data.cvs.<name>] critical`) never gets here: its bad reading makes
the whole sample invalid (service.scan.intake), as before per-variable bad data. A measured disturbance
without a good reading is held at its last good one at once ("held": its feedforward is off,
`feedforward_held` and its alarm) until `good_scans` good readings (`feedforward_resumed`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from apc_common.errors import clip
from service.config.sections import BadDataSection
from service.scan.events import FeedforwardHeld, FeedforwardResumed, VariableRestored, VariableTakenOut

State = Literal["good", "predicted", "held", "out", "returning"]


@dataclass
class _Reading:
    name: str
    disturbance: bool
    allowed: int  # bad scans before it is taken out (a disturbance: 0, held at once)
    needed: int  # good scans before it is back
    state: State = "good"
    bad_scans: int = 0  # in a row
    good_scans: int = 0  # in a row, since the last bad one
    bad_readings: int = 0  # since the start
    reason: str | None = None  # of the last bad reading
    last_good: float | None = None

    def status(self) -> dict[str, Any]:
        return {"state": self.state, "reason": self.reason, "bad_scans": self.bad_scans,
                "good_scans": self.good_scans, "bad_readings": self.bad_readings}


class ReadingHealth:
    """Every CV's and measured disturbance's health; `observe` once per sample."""

    def __init__(self, section: BadDataSection, outputs: tuple[str, ...], disturbances: dict[str, float]) -> None:
        """`disturbances`: each measured disturbance's operating point (held until a first good reading)."""
        self.outputs, self.disturbances = tuple(outputs), tuple(disturbances)
        self._cv = [_Reading(n, False, *section.policy(n)[1:]) for n in outputs]
        self._dv = [_Reading(n, True, 0, section.good_scans, last_good=v0) for n, v0 in disturbances.items()]
        self.critical = tuple(n for n in outputs if section.policy(n)[0])
        self.changed_controller = False  # the last `observe` took a CV out or brought one back

    @property
    def in_controller(self) -> list[bool]:
        """Per CV: not taken out for bad readings (an operator's set_cv is the limit book's)."""
        return [c.state not in ("out", "returning") for c in self._cv]

    @property
    def riding(self) -> list[bool]:
        """Per CV: in the controller on its prediction this scan."""
        return [c.state == "predicted" for c in self._cv]

    def observe(self, problems: dict[str, str], values: dict[str, float], t_s: float, scan: int) -> list[Any]:
        """One sample: `problems` names each reading that is bad (name → why), `values` the readings. The
        events of what changed; `changed_controller` tells whether a CV went out or came back."""
        events = [ev for reading in (*self._cv, *self._dv)
                  if (ev := self._step(reading, problems.get(reading.name), values, t_s, scan)) is not None]
        self.changed_controller = any(isinstance(ev, VariableTakenOut | VariableRestored) for ev in events)
        return events

    def _step(self, c: _Reading, problem: str | None, values: dict[str, float], t_s: float, scan: int) -> Any:
        if problem is None:
            c.bad_scans, c.good_scans = 0, c.good_scans + 1
            c.last_good = values[c.name]
            if c.state == "predicted":
                c.state = "good"
            elif c.state in ("out", "held", "returning"):
                c.state = "returning" if c.good_scans < c.needed else "good"
                if c.state == "good":
                    return self._back(c, t_s, scan)
            return None
        c.bad_scans, c.good_scans, c.bad_readings, c.reason = c.bad_scans + 1, 0, c.bad_readings + 1, problem
        if c.state in ("good", "predicted"):
            if c.bad_scans <= c.allowed:
                c.state = "predicted"
                return None
            c.state = "held" if c.disturbance else "out"
            return self._out(c, problem, t_s, scan)
        if c.state == "returning":  # a bad reading while returning: out again, the count starts over
            c.state = "held" if c.disturbance else "out"
        return None

    @staticmethod
    def _out(c: _Reading, problem: str, t_s: float, scan: int) -> Any:
        if c.disturbance:
            return FeedforwardHeld(t_s=t_s, scan=scan, variable=c.name, held=c.last_good or 0.0,
                                   reason=clip(f"bad reading ({problem}): feedforward off, the last good "
                                               "reading held"))
        return VariableTakenOut(t_s=t_s, scan=scan, variable=c.name,
                                reason=clip(f"bad reading ({problem}) for {c.bad_scans} scans: rode on its "
                                            f"prediction for {c.allowed}"))

    @staticmethod
    def _back(c: _Reading, t_s: float, scan: int) -> Any:
        if c.disturbance:
            return FeedforwardResumed(t_s=t_s, scan=scan, variable=c.name, healthy_scans=c.good_scans)
        return VariableRestored(t_s=t_s, scan=scan, variable=c.name,
                                reason=f"{c.good_scans} good readings in a row")

    def status(self) -> dict[str, dict[str, Any]]:
        """Per CV and measured disturbance: state, reason of the last bad reading, counts."""
        return {c.name: c.status() for c in (*self._cv, *self._dv)}
