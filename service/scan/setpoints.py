"""Setpoint changes that are scheduled or ramped (`set_setpoint` with `at_t_s` and/or `rate`): what each CV's
setpoint is at a plant time, and its trajectory over the MPC's horizon (the MPC sees it ahead:
service.core.preview). Pure state, no I/O; plant times are passed in.

One change per CV at a time; a new `set_setpoint` of that CV replaces it (one without `at_t_s` and `rate`
takes effect at once and cancels it). A change begins at `at_t_s` (default: now) from the setpoint in force
when it was asked for, `start`, and steps to `value`, or with `rate` (units per second) ramps to it; it ends
there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SetpointChange:
    value: float
    at_t_s: float
    rate: float | None  # units per second; None: a step at at_t_s
    start: float  # the setpoint in force when the change was asked for

    def at(self, t_s: float) -> float:
        """The setpoint this change gives at plant time t_s."""
        if t_s < self.at_t_s:
            return self.start
        if self.rate is None:
            return self.value
        step = self.rate * (t_s - self.at_t_s)
        return self.value if step >= abs(self.value - self.start) else self.start + math.copysign(step, self.value
                                                                                                 - self.start)

    @property
    def end_t_s(self) -> float:
        return self.at_t_s + (0.0 if self.rate is None else abs(self.value - self.start) / self.rate)

    def as_list(self) -> list[float | None]:
        return [self.value, self.at_t_s, self.rate, self.start]


class SetpointSchedule:
    """The changes under way, by CV index; `apply` once per sample."""

    def __init__(self, outputs: tuple[str, ...], period_s: float, horizon: int) -> None:
        self.outputs, self.period_s, self.horizon = outputs, period_s, horizon
        self.changes: dict[int, SetpointChange] = {}

    def apply(self, setpoints: np.ndarray, t_s: float) -> np.ndarray | None:
        """Set `setpoints` (in place) to those in force at t_s, dropping the changes that have ended; the
        trajectory r(t_s + j T), j = 1 … horizon (horizon × r), or None when no change is under way."""
        if not self.changes:
            return None
        for i, change in list(self.changes.items()):
            setpoints[i] = change.at(t_s)
            if t_s >= change.end_t_s:
                del self.changes[i]
        if not self.changes:
            return None
        times = t_s + self.period_s * np.arange(1, self.horizon + 1)
        out = np.tile(setpoints, (self.horizon, 1))
        for i, change in self.changes.items():
            out[:, i] = [change.at(t) for t in times]
        return out

    def status(self) -> dict[str, dict[str, float | None]]:
        return {self.outputs[i]: {"value": c.value, "at_t_s": c.at_t_s, "rate": c.rate, "from": c.start}
                for i, c in self.changes.items()}

    def retained(self) -> dict[str, list[float | None]]:
        return {self.outputs[i]: c.as_list() for i, c in self.changes.items()}

    def restore(self, kept: dict[str, list[float | None]]) -> None:
        """Changes from a retained state (names this controller has; their values were checked when asked)."""
        self.changes = {self.outputs.index(name): SetpointChange(value, at_t_s, rate, start)  # type: ignore[arg-type]
                        for name, (value, at_t_s, rate, start) in kept.items() if name in self.outputs}
