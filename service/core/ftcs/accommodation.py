"""Accommodation: what the FDI does with a fault it has isolated (`Accommodation`, a part of
`FaultTolerance`): the compensation and the state correction, the growing-window refinement and its
steps, and the withdrawal of a sensor compensation a disturbance explains better (docs/ftcs.md).

It works on the detector's state, named below; service/ftcs/detector.py owns and sets it up.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from apc_common.model import InnovationsModel
from service.core.ftcs.bounds import CompensationBounds
from service.core.ftcs.compensation import Compensation
from service.core.ftcs.config import FtcsConfig
from service.core.ftcs.events import (
    CompensationApplied,
    CompensationBeyondBound,
    CompensationWithdrawn,
    FaultIsolated,
    FaultUnisolated,
)
from service.core.ftcs.hypotheses import Hypotheses
from service.core.ftcs.intervals import interval
from service.core.ftcs.refinement import Refinement, RefinementStep
from service.core.ftcs.signatures import StateCorrection, state_correction
from service.core.ftcs.step import Candidate


class Accommodation:
    """Isolation, compensation, refinement and withdrawal on the FDI's state (mixed into FaultTolerance,
    which also gives `_history`, `_changed_compensation` and `standard_error`)."""

    model: InnovationsModel
    config: FtcsConfig
    sample_time_s: float
    isolation_threshold: float
    signature: dict[str, tuple[np.ndarray, np.ndarray]]
    _hyp: Hypotheses
    _comp: Compensation
    _bounds: CompensationBounds
    _ve_inv: np.ndarray
    _x: np.ndarray
    _e: np.ndarray
    _ring: np.ndarray
    _ring_pos: int
    _candidate: Candidate | None
    _fct_sum: float
    _refine: Refinement | None
    _max_rows: int

    def _isolate(
        self, y: np.ndarray, t_s: float, scan: int, onset_t: float, length: int, events: list[Any]
    ) -> tuple[dict[str, float], list[StateCorrection]]:
        """GLR over the last `length` innovations (the first is the onset's); accommodate the
        winner if significant."""
        hyp = self._hyp
        d, energy = hyp.statistic(self._history(length))
        t_stat = d * d / energy
        glr = {loc.key: float(v) for loc, v in zip(hyp.locations, t_stat, strict=True)}
        ranked = np.sort(t_stat)[::-1]
        # Isolate only when the best hypothesis is significant against "no fault" and, when there
        # is a runner-up, against it too: T is 2 log LR against no fault, so T₁ − T₂ is 2 log LR
        # of the best against the second; when the data cannot tell two locations apart, report
        # and compensate nothing rather than compensate the wrong instrument.
        ambiguous = self.config.separation and ranked.size > 1 and ranked[0] - ranked[1] < self.isolation_threshold
        if not glr or ranked[0] < self.isolation_threshold or ambiguous:
            events.append(FaultUnisolated(t_s=t_s, scan=scan, glr=glr, threshold=self.isolation_threshold,
                                          occurred_s=onset_t, confirmed_s=t_s))
            return glr, []
        h = int(np.argmax(t_stat))
        loc, i = hyp.locations[h], int(hyp.index[h])
        b, standard_error = float(d[h] / energy[h]), self.standard_error(h, length)
        events.append(FaultIsolated(t_s=t_s, scan=scan, location=loc, magnitude=b, glr=glr,
                                    occurred_s=onset_t, confirmed_s=t_s, interval_95=interval(b, standard_error)))
        if loc.type == "disturbance":
            # J_d ≡ 0: the predictor's state is right; only the tests' offset changes.
            self._comp.offset[i] += b
            self._changed_compensation(scan + 1)
            return glr, []
        prior_se = self._comp.standard_error.get(loc.key)
        corrections = self._accommodate(h, b, length - 1 + int(hyp.shift[h]), y, t_s, scan, events, "isolation",
                                        standard_error)
        if self.config.refine and corrections:  # nothing to refine when the estimate was beyond its bound
            alternative = (hyp.find("disturbance", i) if loc.type == "sensor" and self.config.reclassify else None)
            self._refine = Refinement.start(hyp, h, scan + 1 - length, length, d, self._max_rows,
                                            self.config.refinement_precision, standard_error, alternative, prior_se)
        return glr, corrections


    def _refine_step(
        self, e: np.ndarray, y: np.ndarray, t_s: float, scan: int, events: list[Any]
    ) -> list[StateCorrection]:
        """Add this scan's innovation to the refinement's window; when a step is due, compensate the
        ML estimate from the onset (service/ftcs/refinement.py), or withdraw a sensor compensation that
        a disturbance explains better."""
        refinement = self._refine
        if refinement is None:
            return []
        refinement.observe(self._hyp, scan, e)
        if not refinement.due(self.config.window, self._max_rows):
            return []
        better = refinement.disturbance_explains(self._hyp, self.isolation_threshold)
        if better is not None:
            self._refine = None
            return self._withdraw(refinement, better, y, t_s, scan, events)
        step = refinement.step(self._hyp, self.isolation_threshold, self.config.refinement_precision, self._max_rows,
                               self.standard_error)
        if step is None or step.final:
            self._refine = None
        return [] if step is None or not step.apply else self._refine_to(refinement, step, y, t_s, scan, events)

    def _refine_to(self, refinement: Refinement, step: RefinementStep, y: np.ndarray, t_s: float, scan: int,
                   events: list[Any]) -> list[StateCorrection]:
        """Make the refined fault's compensation step.estimate, as if in force since its onset: the
        state correction, and the innovations still held corrected likewise, so that a window being
        watched stays consistent with the compensation (a refinement step does not end it)."""
        delta = step.estimate - refinement.applied
        corrections = self._accommodate(refinement.hypothesis, delta, step.age, y, t_s, scan, events, "refinement",
                                        step.standard_error, refinement.onset)
        if corrections:
            refinement.applied = step.estimate
        else:  # beyond its bound: nothing changed, nothing more to refine
            self._refine = None
        return corrections

    def _withdraw(self, refinement: Refinement, glr: dict[int, float], y: np.ndarray, t_s: float, scan: int,
                  events: list[Any]) -> list[StateCorrection]:
        """Take the refined sensor compensation back (as if never in force: state and held innovations
        corrected from the onset) and make the disturbance's innovation offset instead; detection
        restarts on the innovations that follow."""
        hyp, h, a = self._hyp, refinement.hypothesis, refinement.alternative
        assert a is not None
        loc, i = hyp.locations[h], int(hyp.index[h])
        delta, age = -refinement.applied, refinement.row + int(hyp.shift[h])
        store, _ = self._comp.store(loc)
        store[i] += delta
        if refinement.prior_se is None:
            self._comp.standard_error.pop(loc.key, None)
        else:
            self._comp.standard_error[loc.key] = refinement.prior_se
        self._bounds.rearm(loc)
        keyed = {hyp.locations[k].key: t for k, t in glr.items()}
        onset_t = t_s - refinement.row * self.sample_time_s
        events.append(CompensationWithdrawn(t_s=t_s, scan=scan, location=loc, delta=delta, cumulative=float(store[i]),
                                            occurred_s=onset_t, glr=keyed))
        corrections = [StateCorrection(loc, i, delta, age)]
        self._x += state_correction(corrections, self.signature["sensor"][1], self.signature["actuator"][1])
        b = refinement.alternative_estimate(hyp)
        self._comp.offset[int(hyp.index[a])] += b
        events.append(FaultIsolated(t_s=t_s, scan=scan, location=hyp.locations[a], magnitude=b, glr=keyed,
                                    occurred_s=onset_t, confirmed_s=t_s,
                                    interval_95=interval(b, self.standard_error(a, refinement.row + 1))))
        self._e = y - self._comp.sensor - self.model.c @ self._x
        self._changed_compensation(scan + 1)
        return corrections

    def _accommodate(self, h: int, delta: float, age: int, y: np.ndarray, t_s: float, scan: int,
                     events: list[Any], step: Literal["isolation", "refinement"], standard_error: float,
                     onset: int | None = None) -> list[StateCorrection]:
        """Add `delta` to hypothesis h's cumulative compensation and correct the predictor's state
        for a bias that has acted for `age` samples; returns the correction for the controller.
        `standard_error`: of the estimate that made the compensation. With `onset` (a refinement
        step) the held innovations from that scan on are corrected as well and detection goes on;
        without, detection restarts on innovations computed with the new compensation.

        Beyond the location's bound nothing changes (no compensation, no state correction: the
        predictor stays the one of the compensation in force, as after an unisolated fault) and
        the alarm is raised, once until that location's compensation changes; returns []."""
        hyp = self._hyp
        loc, i = hyp.locations[h], int(hyp.index[h])
        store, _ = self._comp.store(loc)
        bound = self._bounds.exceeded(loc, float(store[i] + delta))
        if bound is not None:
            if self._bounds.annunciate(loc):
                events.append(CompensationBeyondBound(
                    t_s=t_s, scan=scan, location=loc, step=step, estimate=delta, cumulative=float(store[i]),
                    bound=bound, interval_95=interval(delta, standard_error)))
            return []
        store[i] += delta
        self._comp.standard_error[loc.key] = standard_error
        self._bounds.rearm(loc)
        events.append(CompensationApplied(t_s=t_s, scan=scan, location=loc, delta=delta, cumulative=float(store[i]),
                                          interval_95=interval(float(store[i]), standard_error)))
        corrections = [StateCorrection(loc, i, delta, age)]
        self._x += state_correction(corrections, self.signature["sensor"][1], self.signature["actuator"][1])
        # The innovation the corrected, compensated predictor would have had this scan (for its time update).
        self._e = y - self._comp.sensor - self.model.c @ self._x
        if onset is None:
            self._changed_compensation(scan + 1)
        else:
            self._correct_history(h, onset, delta, scan)
        return corrections

    def _correct_history(self, h: int, onset: int, delta: float, scan: int) -> None:
        """The held test innovations as they would have been with hypothesis h's compensation
        `delta` larger since `onset` (e −= δ g_h(row)), and the watched window's FCT sum over its
        scans before this one (the caller adds this scan's ε)."""
        size = self._ring.shape[0]
        rows = (scan - onset) - (self._ring_pos - 1 - np.arange(size)) % size
        held = rows >= 0
        self._ring[held] -= delta * self._hyp.signature[rows[held], :, h]
        if self._candidate is not None:
            window = self._history(scan - self._candidate.scan + 1)[:-1]
            self._fct_sum = float(np.einsum("ja,ab,jb->", window, self._ve_inv, window))
