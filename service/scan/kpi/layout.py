"""The two flat records the KPIs are built from, so that a scan costs one row write and a window one
subtraction: `Row` (what one scan recorded) and `Tally` (what a bucket of scans adds up to).

A row holds the scan's clock, plant time, mode flags, the compensated outputs, setpoints, commands, true
inputs, the watched predictor's innovation, the limits in force and which CVs and MVs are in. A tally holds
sums: seconds in each state, at each limit, entries into each limit, innovation and control-error sums and
squares, event counts. Windows are differences of running tallies (service.scan.kpi.recorder).
"""

from __future__ import annotations

import numpy as np

from service.core.monitoring.hysteresis import at_limits, entries


class _Fields:
    """Named slices of a flat float vector."""

    def __init__(self, parts: list[tuple[str, int]]) -> None:
        self.slices: dict[str, slice] = {}
        at = 0
        for name, size in parts:
            self.slices[name] = slice(at, at + size)
            at += size
        self.width = at

    def __getitem__(self, name: str) -> slice:
        return self.slices[name]

    def index(self, name: str) -> int:
        """The column of a one-wide field."""
        return self.slices[name].start


class Row(_Fields):
    """One scan: [clock_s, t_s, period_s, auto, fallback, samples, yc (r), sp (r), u (m), ut (m), e (r),
    low (r+m), high (r+m), cv_on (r), mv_on (m)]. `samples`: how many samples the core stepped on; a scan
    without one keeps the last compensated outputs known (its limit flags stay as they were) and its
    innovation is not used."""

    def __init__(self, r: int, m: int) -> None:
        super().__init__([("clock_s", 1), ("t_s", 1), ("period_s", 1), ("auto", 1), ("fallback", 1),
                          ("samples", 1), ("yc", r), ("sp", r), ("u", m), ("ut", m), ("e", r), ("low", r + m),
                          ("high", r + m), ("cv_on", r), ("mv_on", m)])
        self.r, self.m = r, m


# Operator interventions, by what they changed (the op of op_applied).
INTERVENTIONS: dict[str, str] = {"set_setpoint": "setpoint", "set_limits": "limits", "set_mode": "mode",
                                 "set_cv": "cv_mv", "set_mv": "cv_mv"}
INTERVENTION_KINDS = ("setpoint", "limits", "mode", "cv_mv")
COUNTED_EVENTS = ("fallback_entered", "solver_fallback")


class Tally(_Fields):
    """What a bucket adds up to (every field a sum, so windows are differences)."""

    def __init__(self, r: int, m: int) -> None:
        super().__init__([
            ("seconds", 1), ("auto_s", 1), ("fallback_s", 1),
            ("cv_low_s", r), ("cv_high_s", r), ("cv_low_entries", r), ("cv_high_entries", r),
            ("mv_low_s", m), ("mv_high_s", m), ("mv_low_entries", m), ("mv_high_entries", m),
            ("mv_free_s", m), ("mv_in_service_s", m),
            ("e_n", 1), ("e_sum", r), ("e_sq", r), ("energy", 1),
            ("dev_n", 1), ("dev_sum", r), ("dev_sq", r),
            *((f"ops_{k}", 1) for k in INTERVENTION_KINDS),
            *((k, 1) for k in COUNTED_EVENTS), ("overruns", 1)])
        self.r, self.m = r, m


def summarise(rows: np.ndarray, row: Row, tally: Tally, weight: np.ndarray, on: float, off: float,
              state: np.ndarray) -> np.ndarray:
    """The tally of a block of rows (chronological, N × row.width) and, in `state` (2 (r+m),
    updated), the at-low / at-high flags carried to the next block. `weight`: Ve⁻¹ of the innovation."""
    r, m = row.r, row.m
    out = np.zeros(tally.width)
    dt = rows[:, row.index("period_s")]
    auto = rows[:, row.index("auto")] > 0
    values = np.hstack([rows[:, row["yc"]], rows[:, row["u"]]])
    n = r + m
    prev_low, prev_high = state[:n].astype(bool), state[n:].astype(bool)
    low, high = at_limits(values, rows[:, row["low"]], rows[:, row["high"]], on, off, prev_low, prev_high)
    stepped = rows[:, row.index("samples")] > 0
    state[:n], state[n:] = low[-1], high[-1]
    mv_on = rows[:, row["mv_on"]] > 0
    out[tally["seconds"]] = dt.sum()
    out[tally["auto_s"]] = dt[auto].sum()
    out[tally["fallback_s"]] = dt[rows[:, row.index("fallback")] > 0].sum()
    for side, flags, prev in (("low", low, prev_low), ("high", high, prev_high)):
        out[tally[f"cv_{side}_s"]] = dt @ flags[:, :r]
        out[tally[f"mv_{side}_s"]] = dt @ flags[:, r:]
        out[tally[f"cv_{side}_entries"]] = entries(flags[:, :r], prev[:r])
        out[tally[f"mv_{side}_entries"]] = entries(flags[:, r:], prev[r:])
    free = auto[:, None] & mv_on & ~low[:, r:] & ~high[:, r:]
    out[tally["mv_free_s"]] = dt @ free
    out[tally["mv_in_service_s"]] = dt @ mv_on
    e = rows[stepped][:, row["e"]]
    out[tally["e_n"]] = e.shape[0]
    out[tally["e_sum"]], out[tally["e_sq"]] = e.sum(axis=0), (e**2).sum(axis=0)
    out[tally["energy"]] = np.einsum("ki,ij,kj->", e, weight, e)
    control = stepped & auto
    dev = rows[control][:, row["yc"]] - rows[control][:, row["sp"]]
    out[tally["dev_n"]] = dev.shape[0]
    out[tally["dev_sum"]], out[tally["dev_sq"]] = dev.sum(axis=0), (dev**2).sum(axis=0)
    return out

