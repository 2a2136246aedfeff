"""What one sample gives the core (`Readings.read`): the CV readings (NaN where bad: the CV rides on its
prediction), the measured disturbances' (NaN where bad: held), their forecast, the MVs' read-backs, and the
health events of the readings (service.scan.health); and the watch on the read-backs against the command
(`ReadbackWatch`, `[readback]`). No I/O.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from apc_common.model import InnovationsModel
from apc_common.wire import Measurement
from service.config import ServiceConfig
from service.config.sections import ReadbackSection
from service.scan.events import ReadbackMismatch
from service.scan.health import ReadingHealth
from service.scan.intake import reading_problems
from service.scan.limits import LimitBook


@dataclass
class SampleReading:
    """A sample as the core takes it (absolute units)."""

    y: np.ndarray  # per CV, NaN where the reading is bad
    v: np.ndarray | None  # per measured disturbance, NaN where bad; None: the model has none
    forecast: np.ndarray | None  # rows v(k+1), v(k+2), … (NaN: no value), None: none sent
    applied: np.ndarray | None  # the read-backs, when every MV's is there and within its bounds
    events: list[Any] = field(default_factory=list)


class ReadbackWatch:
    """Per MV named in `[readback] tolerance`: scans in a row whose read-back departed from the command by
    more than the tolerance, and from the command before it too (a command that reached the plant a step
    late was still applied). The predictor and the MPC start each scan from the read-back, so while the
    plant ignores an MV its command departs by the move the MPC asks for: the tolerance is a move the MPC
    makes when it needs that MV, above what the read-back's own resolution gives."""

    def __init__(self, section: ReadbackSection, inputs: tuple[str, ...]) -> None:
        self.inputs, self.scans = inputs, section.mismatch_scans
        self.tolerance = np.array([section.tolerance.get(n, math.inf) for n in inputs])
        self.count = np.zeros(len(inputs), dtype=int)
        self._before: np.ndarray | None = None  # the command before the last one

    def observe(self, applied: np.ndarray | None, command: np.ndarray, in_service: np.ndarray, t_s: float,
                scan: int) -> list[ReadbackMismatch]:
        """A sample's read-backs against the command the plant was to apply over its step: the MVs (in
        service) that reach `mismatch_scans` scans beyond their tolerance, as events (each count restarts).
        None: nothing to compare (no read-back, or a command that did not go out as the plant's)."""
        before, self._before = self._before, command.copy()
        if applied is None:
            self.count[:] = 0
            self._before = None
            return []
        off = np.abs(applied - command) > self.tolerance
        if before is not None:
            off &= np.abs(applied - before) > self.tolerance
        self.count = np.where(off & in_service, self.count + 1, 0)
        events = [ReadbackMismatch(t_s=t_s, scan=scan, variable=self.inputs[i], command=float(command[i]),
                                   readback=float(applied[i]), tolerance=float(self.tolerance[i]),
                                   scans=int(self.count[i])) for i in np.flatnonzero(self.count >= self.scans)]
        self.count[self.count >= self.scans] = 0
        return events


class Readings:
    """The readings of one controller's samples: their health, the read-backs and their watch."""

    def __init__(self, config: ServiceConfig, model: InnovationsModel, limits: LimitBook,
                 ranges: dict[str, tuple[float, float]], rejected: Counter[str]) -> None:
        self.outputs, self.inputs, self.disturbances = model.output_names, model.input_names, model.disturbance_names
        self.ranges, self.limits, self.rejected = ranges, limits, rejected
        self.health = ReadingHealth(config.bad_data, self.outputs,
                                    dict(zip(self.disturbances, map(float, model.disturbance_point), strict=True)))
        self.critical = self.health.critical
        self.watch = ReadbackWatch(config.readback, self.inputs)

    def read(self, sample: Measurement, t_s: float, scan: int) -> SampleReading:
        """One accepted sample: its readings (the bad ones NaN), the health events, the read-backs."""
        values = sample.values
        problems = reading_problems(values, self.outputs + self.disturbances, self.ranges)
        events = self.health.observe(problems, values, t_s, scan)
        y = np.array([math.nan if n in problems else values[n] for n in self.outputs])
        v = np.array([math.nan if n in problems else values[n] for n in self.disturbances]) \
            if self.disturbances else None
        return SampleReading(y, v, self._forecast(sample), self.readback(sample), events)

    def _forecast(self, sample: Measurement) -> np.ndarray | None:
        given = sample.forecast
        if not given or not self.disturbances:
            return None
        rows = max(len(values) for values in given.values())
        out = np.full((rows, len(self.disturbances)), math.nan)
        for j, name in enumerate(self.disturbances):
            out[: len(given.get(name, [])), j] = given.get(name, [])
        return out

    def readback(self, sample: Measurement) -> np.ndarray | None:
        """The inputs the plant says it applied over the step that ended at `sample` (Measurement.inputs),
        when it names every MV and each lies within the MV's engineering bounds; else None (the core
        takes the command it returned as applied). One outside its bounds is counted and not used: a
        read-back moves the estimator's state, so it is checked as a measurement is."""
        back = sample.inputs
        if not back or any(n not in back for n in self.inputs):
            return None
        u = np.array([back[n] for n in self.inputs])
        r = len(self.outputs)
        if np.any(u < self.limits.eng_low[r:]) or np.any(u > self.limits.eng_high[r:]):
            self.rejected["readback_out_of_range"] += 1
            return None
        return u
