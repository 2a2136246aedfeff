"""The performance measures of METHOD.md §5: pure functions on arrays and event lists.

ISE on the true outputs, J with the controller's own WE, WU in deviation units, PI = ISE(FTCS) /
ISE(same controller, FTCS off) on the same realisation, PST and FAI from the isolations
classified against the scenario's faults. Choices where the sources are silent:

- An isolation is *correct* when its location is an introduced fault's and it is confirmed at or
  after that fault's start; with the disturbance hypothesis on, a disturbance step is matched by an
  isolation of type "disturbance" on any innovation channel (those locations name outputs, not the
  plant's disturbances). Every other isolation is a false alarm. `fault_unisolated` confirmations
  are not isolations: they are counted, but are neither hits nor false alarms.
- The bias estimate of a trial is the sum of the magnitudes of the correct isolations of the first
  introduced fault (the cumulative compensation the FTCS holds for it at the end of the run).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_emulator.scenario import DISTURBANCE_FAULTS, ActuatorBias, LocalOverride, Scenario

# Event times are k·T in floating point: "at or after" within this tolerance.
_TIME_TOL_S = 1e-6

def ise(y_true: np.ndarray, setpoint: np.ndarray) -> np.ndarray:
    """ISE_i = Σ_k (y_true,i(k) − r_i(k))², per output."""
    return np.sum((np.asarray(y_true) - np.asarray(setpoint)) ** 2, axis=0)


def cost_j(y_true: np.ndarray, setpoint: np.ndarray, u: np.ndarray, u_before: np.ndarray,
           we: np.ndarray, wu: np.ndarray) -> float:
    """J = Σ_k [(r − y)ᵀ WE (r − y) + Δuᵀ WU Δu], WE, WU diagonal (given as vectors); Δu(0) = u(0) − u_before."""
    err = np.asarray(setpoint) - np.asarray(y_true)
    du = np.diff(np.vstack([u_before, u]), axis=0)
    return float(np.sum(err**2 @ np.asarray(we)) + np.sum(du**2 @ np.asarray(wu)))


def max_abs_dev(y_true: np.ndarray, setpoint: np.ndarray) -> np.ndarray:
    return np.max(np.abs(np.asarray(y_true) - np.asarray(setpoint)), axis=0)


def performance_index(ise_ftcs: np.ndarray, ise_conventional: np.ndarray) -> np.ndarray:
    """PI_i = ISE_i(FTCS) / ISE_i(conventional) on the same realisation."""
    return np.asarray(ise_ftcs, dtype=float) / np.asarray(ise_conventional, dtype=float)


@dataclass(frozen=True)
class IntroducedFault:
    """A fault the FTCS should find: its location (signal None = any channel) and start."""

    type: str
    signal: str | None
    at_s: float

    @property
    def key(self) -> str:
        return f"{self.type}:{self.signal or '*'}"


def introduced_faults(scenario: Scenario, disturbance_hypothesis: bool) -> list[IntroducedFault]:
    """The scenario's faults as FTCS locations. Disturbance steps and ramps count only with the
    hypothesis on (without it, nothing can isolate them correctly)."""
    out = []
    for f in scenario.faults:
        if isinstance(f, DISTURBANCE_FAULTS):
            # Steps in several disturbances at once are one event for the FDI: one disturbance
            # isolation on any innovation channel finds them all (one entry, the earliest start).
            seen = [g for g in out if g.type == "disturbance"]
            if disturbance_hypothesis and not seen:
                out.append(IntroducedFault("disturbance", None, f.at_s))
            elif seen and f.at_s < seen[0].at_s:
                out[out.index(seen[0])] = IntroducedFault("disturbance", None, f.at_s)
        elif isinstance(f, ActuatorBias):
            out.append(IntroducedFault("actuator", f.signal, f.at_s))
        elif isinstance(f, LocalOverride):  # the DCS took an input back: no fault for the FTCS to find
            continue
        else:
            out.append(IntroducedFault("sensor", f.signal, f.at_s))
    return out


def match_isolation(event: dict[str, Any], faults: list[IntroducedFault]) -> int | None:
    """Index of the introduced fault an isolation event correctly finds, or None (a false alarm)."""
    loc = event["location"]
    for i, f in enumerate(faults):
        if loc["type"] == f.type and f.signal in (None, loc["signal"]) and (
            event["confirmed_s"] >= f.at_s - _TIME_TOL_S
        ):
            return i
    return None


@dataclass(frozen=True)
class Classification:
    """The isolations of one run against its introduced faults."""

    found: tuple[bool, ...]  # per introduced fault: isolated correctly at least once
    false_alarms: int
    isolations: int
    unisolated: int
    estimates: tuple[float, ...]  # per introduced fault: Σ magnitudes of its correct isolations


def classify(events: list[dict[str, Any]], faults: list[IntroducedFault]) -> Classification:
    found = [False] * len(faults)
    estimates = [0.0] * len(faults)
    false_alarms = isolations = unisolated = 0
    for ev in events:
        if ev["kind"] == "fault_unisolated":
            unisolated += 1
        if ev["kind"] != "fault_isolated":
            continue
        isolations += 1
        i = match_isolation(ev, faults)
        if i is None:
            false_alarms += 1
        else:
            found[i] = True
            estimates[i] += ev["magnitude"]
    return Classification(tuple(found), false_alarms, isolations, unisolated, tuple(estimates))


def pst(found: list[bool]) -> float:
    """PST = % of trials in which the fault was isolated correctly at least once."""
    return 100.0 * sum(found) / len(found)


def fai(false_alarms: int, samples: int, window: int, trials: int) -> float:
    """FAI = false alarms / ((Ls / N) · NT)."""
    return false_alarms / ((samples / window) * trials)

