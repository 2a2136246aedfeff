"""The mode arbiter: the one writer of a controller's mode, and what each mode commands without a plan.

Modes: "auto" (the MPC), "manual" (the operator's outputs, published with or without a sample; the
estimator keeps tracking the applied input so that the return to auto is bumpless), "fallback"
(measurements missing or invalid for `[fallback] after_scans` scans: hold the last command or, while
they stay missing, ramp to the safe outputs) and "commissioning" (the controller estimates, optimises and
publishes its proposal on apc/<id>/proposed every scan, and nothing on plant/<id>/cmd: the DCS keeps its
own outputs, which the predictor runs on through their read-backs, so the switch to auto is bumpless from
them). Every change goes through one request, with its preconditions:

- data health, each scan: auto → fallback once a command was published and `after_scans` scans had no
  valid sample (fallback_entered); fallback → auto with `recover = "auto"` after `recover_after_scans`
  good scans (fallback_left, or mode_changed if that fallback was never announced);
- an operator: → manual at any time; → auto only while the data are healthy (no fallback's worth of
  bad scans, none since a fallback) (mode_changed); → commissioning only while the plant sends every MV's
  read-back (Measurement.inputs: without them the predictor would take its proposals as applied)
  (mode_changed);
- data health in commissioning: no transition (nothing is commanded, so there is nothing to fall back
  from); the counts go on, so auto is refused while the data are not healthy;
- the divergence guard: → manual, its hold (mode_changed);
- a start without retained state: `start_mode` (auto, or commissioning: a new controller proposes first);
- a restart: → manual, commissioning (what it was) or fallback, no event now (`restarted` says it); the
  fallback is announced if it lasts: silence for `after_scans`, or `recover = "operator"` (fallback_entered);
- a standby's cold takeover: auto → fallback, as a restart: no command from a state this old
  (fallback_entered);
- a standby following its primary: the primary's mode, no event (the primary's log has them).

A fallback_left therefore always follows its fallback_entered: a fallback that was never announced
(a restart's) ends with mode_changed.

Data health also says when no valid sample has arrived since the start for `after_scans` scans
(no_plant_data, in any mode: a controller that never published stays in auto without a fallback, so
nothing else would tell), and when the first one then arrives (plant_data_arrived).
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple

import numpy as np

from service.config.sections import FallbackPolicy
from service.scan.events import FallbackEntered, FallbackLeft, ModeChanged, NoPlantData, PlantDataArrived

Mode = Literal["auto", "manual", "fallback", "commissioning"]


class Transition(NamedTuple):
    """What a scan's data health did to the mode: its events, and whether the controller just entered a
    fallback (the caller holds the core for the scans it waited through) or left one (it settles)."""

    events: list[Any]
    entered: bool = False
    left: bool = False


class ModeArbiter:
    """The mode and the counts of bad and good scans in a row it decides on (no I/O, times passed in)."""

    def __init__(self, policy: FallbackPolicy, start: Mode = "auto") -> None:
        self.policy = policy
        self._mode: Mode = start
        self.bad_scans = 0  # scans in a row without a valid sample
        self.good_scans = 0  # scans in a row with one
        self._announced = False  # the fallback in force was announced (fallback_entered)
        # Restored in fallback (a restart) and not yet announced: announced when the silence after the restart
        # reaches after_scans, or at once when only an operator ends it.
        self._restart_pending = False
        self.sampled = False  # a valid sample arrived since the start
        self.no_plant_data = False  # none had for a fallback's worth of scans since the start (announced)

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def silent(self) -> bool:
        """No valid sample for a fallback's worth of scans."""
        return self.bad_scans >= self.policy.after_scans

    # -- data health, each scan --------------------------------------------------------------------

    def observe(self, sample: bool, has_command: bool, t_s: float, scan: int) -> Transition:
        """A scan had a valid sample or not: the transitions data health makes."""
        silent_before = self.bad_scans
        if sample:
            self.bad_scans, self.good_scans = 0, self.good_scans + 1
        else:
            self.bad_scans, self.good_scans = self.bad_scans + 1, 0
        first = self._first_data(sample, silent_before, t_s, scan)
        out = self._mode_transition(has_command, t_s, scan)
        return out._replace(events=[*first, *out.events])

    def _first_data(self, sample: bool, silent_before: int, t_s: float, scan: int) -> list[Any]:
        """no_plant_data once the scans since the start without a valid sample reach after_scans (until
        the first sample bad_scans counts them all), plant_data_arrived with the first sample after it."""
        if sample and not self.sampled:
            self.sampled = True
            if self.no_plant_data:
                self.no_plant_data = False
                return [PlantDataArrived(t_s=t_s, scan=scan, silent_scans=silent_before)]
        elif not self.sampled and not self.no_plant_data and self.silent:
            self.no_plant_data = True
            return [NoPlantData(t_s=t_s, scan=scan, scans=self.bad_scans,
                                reason=f"no valid sample in the {self.bad_scans} scans since the start: is the plant "
                                       "running, on this plant id and these Zenoh endpoints? (the status's "
                                       "`rejected` counts what was refused)")]
        return []

    def _mode_transition(self, has_command: bool, t_s: float, scan: int) -> Transition:
        fb = self.policy
        self._restart_pending &= self._mode == "fallback"  # left since the restart: nothing to announce
        if self._mode == "commissioning":  # nothing commanded: nothing to fall back from
            return Transition([])
        if self._mode == "auto" and has_command and self.silent:
            return Transition([self._enter(f"measurements missing or invalid for {self.bad_scans} scans", t_s, scan)],
                              entered=True)
        if self._mode == "fallback" and self._restart_pending and (fb.recover == "operator" or self.silent):
            why = ("only an operator's set_mode returns it to auto (fallback.recover = operator)"
                   if fb.recover == "operator" else f"measurements missing or invalid for {self.bad_scans} scans")
            self._restart_pending = False
            return Transition([self._enter(f"after a restart: {why}", t_s, scan)])
        if self._mode == "fallback" and fb.recover == "auto" and self.good_scans >= fb.recover_after_scans:
            ev: Any = (FallbackLeft(t_s=t_s, scan=scan, healthy_scans=self.good_scans) if self._announced
                       else ModeChanged(t_s=t_s, scan=scan, previous="fallback", mode="auto"))
            self._mode, self._announced = "auto", False
            return Transition([ev], left=True)
        return Transition([])

    def _enter(self, reason: str, t_s: float, scan: int) -> FallbackEntered:
        self._mode, self._announced = "fallback", True
        return FallbackEntered(t_s=t_s, scan=scan, reason=reason, action=self.policy.action)

    # -- requests ----------------------------------------------------------------------------------

    def operator(self, target: Mode, t_s: float, scan: int, readbacks: bool = True) -> list[ModeChanged]:
        """An operator's set_mode (auto, manual or commissioning). Auto is refused (ValueError, nothing
        changed) while the data are not healthy, in any mode (it would only fall back again on the next
        silent scan); commissioning without the plant's read-backs (`readbacks`: the last sample had every
        MV's); manual, operator control, needs no measurement."""
        if target == "auto" and (self.silent or (self._mode == "fallback" and self.bad_scans > 0)):
            raise ValueError(f"mode: measurements are not healthy yet ({self.bad_scans} scans without a valid "
                             f"sample); staying in {self._mode}")
        if target == "commissioning" and not readbacks:
            raise ValueError("mode: commissioning needs the plant's read-back of every MV (Measurement.inputs) "
                             f"in its samples, which the last one lacks; staying in {self._mode}")
        previous, self._mode = self._mode, target
        self._restart_pending = self._announced = False
        return [] if previous == target else [ModeChanged(t_s=t_s, scan=scan, previous=previous, mode=target)]

    def guard_hold(self, t_s: float, scan: int) -> ModeChanged:
        """The divergence guard holds the command: manual, until an operator's set_mode ends it."""
        previous, self._mode = self._mode, "manual"
        return ModeChanged(t_s=t_s, scan=scan, previous=previous, mode="manual")

    def restored(self, mode: Mode) -> None:
        """A restart: manual stays manual, commissioning commissioning (it commands nothing); anything else
        resumes in fallback (no fresh data yet)."""
        self._mode = mode if mode in ("manual", "commissioning") else "fallback"
        self._restart_pending, self._announced = self._mode == "fallback", False

    def followed(self, mode: Mode) -> None:
        """A standby took its primary's state: the primary's mode, counts afresh (its own events were the
        primary's to log)."""
        self._mode, self._restart_pending, self._announced = mode, False, mode == "fallback"
        self.bad_scans = self.good_scans = 0

    def take_over_cold(self, reason: str, t_s: float, scan: int) -> list[FallbackEntered]:
        """A standby takes over from a state too old to command from: auto resumes through fallback, as
        after a restart, and says so (the fallback alarm)."""
        return [self._enter(reason, t_s, scan)] if self._mode == "auto" else []

    # -- what fallback commands --------------------------------------------------------------------

    def fallback_command(self, last_command: np.ndarray, inputs: tuple[str, ...]) -> np.ndarray:
        """Hold, or ramp to the safe outputs, only while measurements are missing for after_scans (what
        causes a fallback): a fallback with healthy data (recovering, or after a restart) holds."""
        fb = self.policy
        if fb.action == "hold" or not fb.safe_outputs or not self.silent:
            return last_command.copy()
        target = np.array([fb.safe_outputs.get(n, u) for n, u in zip(inputs, last_command, strict=True)])
        return last_command + np.clip(target - last_command, -fb.ramp_per_scan, fb.ramp_per_scan)
