"""Per-location bounds on the cumulative compensation, and defaults derived from the instrument.

An isolation (or refinement) whose estimate would take a sensor's or an actuator's cumulative
compensation beyond that location's bound is not compensated: the FDI raises the operator alarm
`compensation_beyond_bound` instead. A bias that large is not a drift to compensate but a failed
instrument, or forged data (issue 13: forged in-range samples drove ±8–10 mA isolations on a
temperature transmitter and a cumulative −24.5 mA on a valve with a 16 mA span).

Bounds are in engineering units of the deviation (the units of y − y0 and u − u0); a location
without a bound is unbounded, which is the default (`FtcsConfig.compensation_bounds = {}`).
`default_compensation_bounds` derives a service's bounds from its transmitter ranges and input
limits. Disturbance innovation offsets are not compensations and are not bounded.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from service.core.ftcs.locations import FaultType, Location, parse_location

# A transmitter bias of a quarter of its range is far beyond calibration drift (well under 1 % of
# span a year) and 14 times the paper's 0.4 mA temperature bias (estimates ≤ 0.45 mA on a 25 mA
# range): it is a failure, not a bias. An actuator's estimates run larger against its span (the
# paper's 3 mA steam-valve bias, 19 % of the 16 mA span, is estimated up to 3.84 mA), so its bound
# is half the span: twice those estimates, and compensating more would leave the controller little
# of the input's range. Measured in docs/ftcs.md (compensation bounds).
SENSOR_RANGE_FRACTION = 0.25
ACTUATOR_SPAN_FRACTION = 0.5

BOUNDED_TYPES: tuple[FaultType, ...] = ("sensor", "actuator")


def parse_bound(key: str, bound: float) -> Location:
    """The location of one `compensation_bounds` entry; raises ValueError for a disturbance or a
    bound that is not a finite positive number."""
    loc = parse_location(key)
    if loc.type not in BOUNDED_TYPES:
        raise ValueError(f"{key!r}: only sensor and actuator compensations are bounded")
    if not (math.isfinite(bound) and bound > 0):
        raise ValueError(f"{key!r}: a bound must be finite and > 0, got {bound}")
    return loc


def default_compensation_bounds(
    output_ranges: Mapping[str, tuple[float, float]],
    input_limits: Mapping[str, tuple[float | None, float | None]],
    sensor_fraction: float = SENSOR_RANGE_FRACTION,
    actuator_fraction: float = ACTUATOR_SPAN_FRACTION,
) -> dict[str, float]:
    """`FtcsConfig.compensation_bounds` from the instrument: "sensor:<name>" = sensor_fraction ×
    (high − low) of each output's transmitter range, "actuator:<name>" = actuator_fraction ×
    (u_high − u_low) of each input, in the signals' engineering units. Pass only the model's
    outputs and inputs. A signal with a missing or infinite end gets no bound (unbounded); a range
    with low ≥ high raises."""
    for name, fraction in (("sensor_fraction", sensor_fraction), ("actuator_fraction", actuator_fraction)):
        if not (math.isfinite(fraction) and fraction > 0):
            raise ValueError(f"{name}: must be finite and > 0, got {fraction}")
    bounds: dict[str, float] = {}
    for kind, ranges, fraction in (("sensor", output_ranges, sensor_fraction),
                                   ("actuator", input_limits, actuator_fraction)):
        for name, (low, high) in ranges.items():
            if low is None or high is None or not (math.isfinite(low) and math.isfinite(high)):
                continue
            if not low < high:
                raise ValueError(f"{kind} {name}: need low < high, got [{low}, {high}]")
            bounds[f"{kind}:{name}"] = float(fraction * (high - low))
    return bounds


class CompensationBounds:
    """The bounds of one model's locations, and which locations have raised their alarm.

    The alarm of a location is raised once and then latched until that location's compensation
    changes (one applied within the bound, or an operator reset): a fault beyond the bound is
    confirmed and isolated again window after window, and would otherwise re-alarm each time."""

    def __init__(self, bounds: Mapping[str, float], names: Mapping[FaultType, Sequence[str]]) -> None:
        self._bound: dict[str, float] = {}
        for key, bound in bounds.items():
            loc = parse_bound(key, bound)
            if loc.signal not in names[loc.type]:
                raise ValueError(f"compensation_bounds: {key!r} is not a location of this model")
            self._bound[key] = float(bound)
        self._latched: set[str] = set()

    def exceeded(self, loc: Location, cumulative: float) -> float | None:
        """The bound of `loc` when `cumulative` is beyond it, else None (also when unbounded)."""
        bound = self._bound.get(loc.key)
        return bound if bound is not None and abs(cumulative) > bound else None

    def annunciate(self, loc: Location) -> bool:
        """Whether the alarm of `loc` is to be raised now: once, until `rearm(loc)`."""
        if loc.key in self._latched:
            return False
        self._latched.add(loc.key)
        return True

    def rearm(self, loc: Location | None = None) -> None:
        """`loc`'s compensation changed (None: every location's, e.g. on a restore)."""
        if loc is None:
            self._latched.clear()
        else:
            self._latched.discard(loc.key)
