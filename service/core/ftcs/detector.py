"""The FDI, scan by scan (`FaultTolerance`): FDT/FCT, GLR isolation, cumulative compensation and
state correction on the innovations of the model's predictor (METHOD.md §4), with what a scan
returns (`FtcsStep`) and what survives a restart (`RetainedState`). Pure: no clock, no I/O.

Scan semantics (one `update` per scan, before the controller's estimator):

    step = ftcs.update(y(k), u(k−1), t_s)   # y: measurement, u: command applied over (k−1, k]
    x_a += state_correction(step.corrections, Ja_sensor, Ja_actuator)  # its own x̂a(k|k−1), own J
    yc = ftcs.compensate_measurement(y(k))  # -> controller's estimator (innovate)
    ... optimise -> u(k) ...
    uc = ftcs.compensate_input(u(k))        # -> controller's estimator time update / predictions
    publish u(k); next scan passes u(k) to update

y and u are deviation variables (y − y0, u − u0); u is the command the controller
applied (not compensated). Inside `update` the FDI predictor of the innovations
model first does its time update with uc(k−1) = u(k−1) + Σ b̃u and its own last
innovation, then computes e(k) = yc(k) − C x̂(k|k−1) with yc = y − Σ b̃y, runs
FDT/FCT and, at a confirmation, isolates, accommodates and corrects its own state.
A compensation changed by `update` or `reset` is in force from that scan on for both
y and u (the time update at the next scan uses the then-current actuator compensation).

Choices where the sources are silent:

- After an FCT rejection, watching restarts at the scan after the rejected window
  (windows do not overlap). Overlapping restarts would test ≈ αFDT·N windows per
  window length and multiply the false confirmation rate; the paper's FAI figures
  (≈ αFCT per window) imply non-overlapping windows. After a confirmation watching
  restarts at the next scan.
- Alignment of the signatures to the onset, and the disturbance hypothesis's J_d ≡ 0:
  service/ftcs/signatures.py. A disturbance isolation changes no compensation and no
  state; the FDI keeps a cumulative innovation offset that it subtracts from e(k) before
  its tests so that they see white innovations again (the state update keeps using the
  raw innovation, which is the plant's true driving term).
- An estimate beyond its location's compensation bound changes nothing but raises an
  alarm (service/ftcs/bounds.py).
- At a confirmation the onset is estimated as well (`_onset`: GLR over onsets from
  LOOKBACK_WINDOWS windows before the alarm scan to near the window's end): with a high αFDT a
  fault usually begins inside, or just before, a window opened by a false alarm.
- Detection state (a candidate being watched) is not retained across a restart;
  compensation, innovation offsets and the predictor state are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy.stats import chi2, norm

from apc_common.model import InnovationsModel
from service.core.ftcs.bounds import CompensationBounds
from service.core.ftcs.config import FtcsConfig
from service.core.ftcs.events import (
    CompensationApplied,
    CompensationBeyondBound,
    CompensationReset,
    FaultConfirmed,
    FaultIsolated,
    FaultUnisolated,
    FctRejected,
    FdtAlarm,
)
from service.core.ftcs.hypotheses import build_hypotheses, config_signature_horizon, history_length
from service.core.ftcs.locations import FAULT_TYPES, Location, parse_location
from service.core.ftcs.refinement import Refinement, RefinementStep
from service.core.ftcs.signatures import StateCorrection, signatures, state_correction

# Half-width of a 95 % interval in standard errors (the estimates are Gaussian: linear in the innovations).
Z_95 = float(norm.ppf(0.975))

# ---------------------------------------------------------------------------------------------
# Scan results and retained state


@dataclass(frozen=True)
class FtcsStep:
    """What one scan produced. fct_sum is None when no candidate is being watched; glr holds
    T of every enabled hypothesis on a confirmation scan."""

    events: list[Any]
    innovation: np.ndarray
    epsilon: float
    fdt_threshold: float
    fct_sum: float | None
    fct_threshold: float
    glr: dict[str, float] | None = None
    corrections: list[StateCorrection] = field(default_factory=list)


class RetainedState(BaseModel):
    """What survives a restart (JSON-able)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    format: Literal["ftcs-state/1"] = "ftcs-state/1"
    compensation: dict[str, float]
    standard_error: dict[str, float] = Field(default_factory=dict, description="of each compensation "
                                             "in force that has an estimate (absent: none, or a file from before)")
    innovation_offset: dict[str, float]
    x: list[float]
    e: list[float]
    primed: bool
    scan: int = Field(ge=0)


# ---------------------------------------------------------------------------------------------
# The FDI (the refinement's state is a `Refinement`, service/ftcs/refinement.py)


class Candidate(NamedTuple):
    """The window being watched: opened by the FDT alarm at `scan` (time `t_s`), or moved to a
    fault's onset found inside the window it opened."""

    scan: int
    t_s: float


class FaultTolerance:
    """GLR fault tolerance on the innovations model's predictor: set up once, one `update` per scan."""

    def __init__(
        self, model: InnovationsModel, config: FtcsConfig, sample_time_s: float | None = None,
        x0: np.ndarray | None = None,
    ) -> None:
        self.model = model
        self.config = config
        self.sample_time_s = model.sample_time_s if sample_time_s is None else sample_time_s
        n, r, N = model.n, model.r, config.window
        self._ve_inv = np.linalg.inv(model.ve)
        self.fdt_threshold = float(chi2.ppf(1 - config.alpha_fdt, r))
        self.fct_threshold = float(chi2.ppf(1 - config.alpha_fct, r * (N + 1)))
        self.isolation_threshold = float(chi2.ppf(1 - config.alpha_isolation, 1))
        # Ages up to signature_horizon: isolation windows reach back before the confirmed one, the
        # refinement follows, and the actuator hypothesis is aligned one sample late. A controller
        # computes its own J to this horizon (state corrections reach that age).
        self.signature_horizon = config_signature_horizon(config)
        self.signature = {
            kind: signatures(model.phi, model.gamma, model.c, model.k, self.signature_horizon, kind)  # type: ignore[arg-type]
            for kind in FAULT_TYPES
        }
        self._max_rows = config.refinement_max_windows * N  # longest refinement, innovations from the onset
        self._names = {"sensor": model.output_names, "actuator": model.input_names,
                       "disturbance": model.output_names}
        self._hyp = build_hypotheses(config, self._names, self.signature, self._ve_inv)
        self._bounds = CompensationBounds(config.compensation_bounds, self._names)
        self.glr_confirm_threshold = float(chi2.ppf(1 - config.alpha_fct / max(len(self._hyp.locations), 1), 1))
        self._y_comp = np.zeros(r)
        self._u_comp = np.zeros(model.m)
        self._offset = np.zeros(r)
        self._standard_error: dict[str, float] = {}  # of the compensations in force, by location key
        self._x = np.zeros(n) if x0 is None else np.array(x0, dtype=float)
        self._e = np.zeros(r)  # raw innovation of the last scan, for the time update
        self._primed = False
        self._scan = 0
        # Test innovations of the last history_length scans: the window and the ones before it,
        # where the onset of a fault confirmed late may lie.
        self._ring = np.zeros((history_length(N), r))
        self._ring_pos = 0
        self._clean_since = 0  # first scan whose innovation is consistent with the compensation in force
        self._candidate: Candidate | None = None
        self._reanchored = False  # the candidate was moved to a later onset once already
        self._refine: Refinement | None = None  # of the last isolation, while it is being refined
        self._fct_sum = 0.0

    # -- compensation ---------------------------------------------------------------------

    def compensate_measurement(self, y: np.ndarray) -> np.ndarray:
        """yc = y − Σ b̃y (deviation variables)."""
        return y - self._y_comp

    def compensate_input(self, u: np.ndarray) -> np.ndarray:
        """uc = u + Σ b̃u: the input the plant is believed to receive, for estimators and predictions."""
        return u + self._u_comp

    @property
    def compensation(self) -> dict[str, float]:
        """Cumulative sensor and actuator bias estimates by location key."""
        return self._keyed("sensor", self._y_comp) | self._keyed("actuator", self._u_comp)

    @property
    def compensation_interval_95(self) -> dict[str, list[float]]:
        """[low, high] 95 % interval of each compensation in force that was estimated (sensor and
        actuator keys as in `compensation`; absent when none is in force or it was reset). The
        interval is the last estimate's, cumulative ± 1.96 standard errors: an estimate made with an
        earlier compensation of the same location in force measures the rest of the bias, given
        the earlier one."""
        comp = self.compensation
        return {key: [comp[key] - Z_95 * se, comp[key] + Z_95 * se] for key, se in self._standard_error.items()}

    @property
    def refining(self) -> str | None:
        """Location key of the compensation being refined (its interval still narrowing), or None."""
        return None if self._refine is None else self._hyp.locations[self._refine.hypothesis].key

    @property
    def innovation_offset(self) -> dict[str, float]:
        """Cumulative disturbance (innovation mean shift) estimates the FDI removes before its tests."""
        return self._keyed("disturbance", self._offset)

    def _keyed(self, kind: str, values: np.ndarray) -> dict[str, float]:
        return {f"{kind}:{s}": float(v) for s, v in zip(self._names[kind], values, strict=True)}

    @property
    def state_estimate(self) -> np.ndarray:
        """The FDI predictor's x̂(k|k−1) of the last scan (after any correction)."""
        return self._x.copy()

    @property
    def watching(self) -> bool:
        return self._candidate is not None

    def _store(self, loc: Location) -> tuple[np.ndarray, int]:
        names = self._names[loc.type]
        if loc.signal not in names:
            raise ValueError(f"location: {loc.key!r} is not a location of this model")
        store = {"sensor": self._y_comp, "actuator": self._u_comp, "disturbance": self._offset}[loc.type]
        return store, names.index(loc.signal)

    def reset(self, location: str, t_s: float) -> list[Any]:
        """Operator reset (instrument recalibrated): that location's cumulative estimate becomes 0."""
        kind, _, name = location.partition(":")
        if kind not in FAULT_TYPES:
            raise ValueError(f"location: {location!r} is not '<{'|'.join(FAULT_TYPES)}>:<signal name>'")
        loc = Location(type=kind, signal=name)  # type: ignore[arg-type]
        store, i = self._store(loc)
        previous = float(store[i])
        store[i] = 0.0
        self._standard_error.pop(loc.key, None)
        self._bounds.rearm(loc)
        self._refine = None  # the instrument was recalibrated: nothing left to refine
        self._changed_compensation(self._scan)
        return [CompensationReset(t_s=t_s, scan=self._scan, location=loc, previous=previous)]

    # -- the scan ---------------------------------------------------------------------------

    def _predict(self, y: np.ndarray, u: np.ndarray) -> tuple[int, np.ndarray, float]:
        """The FDI predictor's step: time update with u, this scan's test innovation e and ε."""
        model = self.model
        if self._primed:
            self._x = model.phi @ self._x + model.gamma @ (u + self._u_comp) + model.k @ self._e
        self._primed = True
        scan = self._scan
        self._scan += 1
        e_raw = y - self._y_comp - model.c @ self._x
        e = e_raw - self._offset
        self._ring[self._ring_pos] = e
        self._ring_pos = (self._ring_pos + 1) % self._ring.shape[0]
        self._e = e_raw
        return scan, e, float(e @ self._ve_inv @ e)

    def _history(self, length: int) -> np.ndarray:
        """The last `length` test innovations, oldest first."""
        return np.roll(self._ring, -self._ring_pos, axis=0)[self._ring.shape[0] - length :]

    def track(self, y: np.ndarray, u: np.ndarray) -> None:
        """FTCS switched off: keep the predictor on the plant (so switching on is bumpless) but
        test nothing; a window or refinement under way is dropped."""
        self._predict(y, u)
        self._candidate, self._refine, self._reanchored = None, None, False

    def update(self, y: np.ndarray, u: np.ndarray, t_s: float) -> FtcsStep:
        """One scan: y(k) measured (deviation), u the command applied over (k−1, k] (deviation,
        uncompensated; unused on the first scan)."""
        N = self.config.window
        scan, e, eps = self._predict(y, u)
        events: list[Any] = []
        refined = self._refine_step(e, y, t_s, scan, events)
        if refined:  # this scan's innovation as the refined compensation gives it
            e = self._ring[self._ring_pos - 1].copy()
            eps = float(e @ self._ve_inv @ e)
        if self._candidate is None:
            # A window opens only on an innovation computed with the compensation in force.
            if eps > self.fdt_threshold and scan >= self._clean_since:
                self._candidate, self._fct_sum = Candidate(scan, t_s), eps
                events.append(FdtAlarm(t_s=t_s, scan=scan, epsilon=eps, threshold=self.fdt_threshold))
            return FtcsStep(events, e, eps, self.fdt_threshold,
                            self._fct_sum if self._candidate else None, self.fct_threshold, corrections=refined)
        self._fct_sum += eps
        fct_sum = self._fct_sum
        cand_scan, cand_t = self._candidate
        if scan - cand_scan < N:
            return FtcsStep(events, e, eps, self.fdt_threshold, fct_sum, self.fct_threshold, corrections=refined)
        self._candidate = None
        if fct_sum <= self.fct_threshold and not self._glr_confirms():
            self._reanchored = False
            events.append(FctRejected(t_s=t_s, scan=scan, candidate_s=cand_t, fct_sum=fct_sum,
                                      threshold=self.fct_threshold))
            return FtcsStep(events, e, eps, self.fdt_threshold, fct_sum, self.fct_threshold, corrections=refined)
        onset = self._onset(cand_scan)
        if onset > 0 and not self._reanchored:
            # The window opened on a false FDT alarm and the fault began inside it: watch a full
            # window from the fault's onset instead, so that isolation sees the whole signature.
            # (Once per candidate: the next search, over that window, isolates where it lands —
            # the first may have missed an onset too close to the window's end to be searched.)
            tail = self._history(N + 1 - onset)
            self._candidate = Candidate(cand_scan + onset, cand_t + onset * self.sample_time_s)
            self._fct_sum = float(np.einsum("ja,ab,jb->", tail, self._ve_inv, tail))
            self._reanchored = True
            return FtcsStep(events, e, eps, self.fdt_threshold, self._fct_sum, self.fct_threshold,
                            corrections=refined)
        # onset < 0: the fault began in a window before, whose test it did not pass; isolate on
        # the innovations from its onset, with the signature aligned there (likewise a later
        # onset found in a re-anchored window).
        self._reanchored = False
        onset_t = cand_t + onset * self.sample_time_s
        events.append(FaultConfirmed(t_s=t_s, scan=scan, occurred_s=onset_t, fct_sum=fct_sum,
                                     threshold=self.fct_threshold))
        if self._refine is not None:
            # A new fault: the refinement ends, back at its estimate from before the new onset if
            # a step used innovations from after it.
            refinement, self._refine = self._refine, None
            back = refinement.estimate_before(self._hyp, cand_scan + onset)
            if back is not None:
                refined = refined + self._refine_to(refinement, back, y, t_s, scan, events)
        glr, corrections = self._isolate(y, t_s, scan, onset_t, N + 1 - onset, events)
        corrections = refined + corrections
        return FtcsStep(events, e, eps, self.fdt_threshold, fct_sum, self.fct_threshold, glr, corrections)

    def _refine_step(
        self, e: np.ndarray, y: np.ndarray, t_s: float, scan: int, events: list[Any]
    ) -> list[StateCorrection]:
        """Add this scan's innovation to the refinement's window; when a step is due, compensate the
        ML estimate from the onset (service/ftcs/refinement.py)."""
        refinement = self._refine
        if refinement is None:
            return []
        refinement.observe(self._hyp, scan, e)
        if not refinement.due(self.config.window, self._max_rows):
            return []
        step = refinement.step(self._hyp, self.isolation_threshold, self.config.refinement_precision, self._max_rows)
        if step is None or step.final:
            self._refine = None
        return [] if step is None else self._refine_to(refinement, step, y, t_s, scan, events)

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
        store, _ = self._store(loc)
        bound = self._bounds.exceeded(loc, float(store[i] + delta))
        if bound is not None:
            if self._bounds.annunciate(loc):
                events.append(CompensationBeyondBound(
                    t_s=t_s, scan=scan, location=loc, step=step, estimate=delta, cumulative=float(store[i]),
                    bound=bound, interval_95=_interval(delta, standard_error)))
            return []
        store[i] += delta
        self._standard_error[loc.key] = standard_error
        self._bounds.rearm(loc)
        events.append(CompensationApplied(t_s=t_s, scan=scan, location=loc, delta=delta, cumulative=float(store[i]),
                                          interval_95=_interval(float(store[i]), standard_error)))
        corrections = [StateCorrection(loc, i, delta, age)]
        self._x += state_correction(corrections, self.signature["sensor"][1], self.signature["actuator"][1])
        # The innovation the corrected, compensated predictor would have had this scan (for its time update).
        self._e = y - self._y_comp - self.model.c @ self._x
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

    def _changed_compensation(self, clean_since: int) -> None:
        """Innovations before `clean_since` were computed with another compensation: no window may
        use them, so a window being watched (opened by a refinement's window, say) is dropped."""
        self._clean_since = clean_since
        self._candidate, self._reanchored = None, False

    def _glr_confirms(self) -> bool:
        """The GLR confirmation (config.confirmation = "chi2_or_glr"). The window's first innovation
        is left out: it exceeded the FDT threshold by selection and would bias T upward."""
        if self.config.confirmation != "chi2_or_glr" or not self._hyp.locations:
            return False
        return self._hyp.max_statistic_after_alarm(self._history(self.config.window)) > self.glr_confirm_threshold

    def _onset(self, cand_scan: int) -> int:
        """Offset (scans from the FDT alarm) of the fault's onset, when another onset explains the
        innovations up to now significantly better than the alarm scan does; 0 otherwise.

        Later onsets leave at least a tenth of the window to carry the signature; earlier ones reach back at most
        LOOKBACK_WINDOWS · N scans, and never before the last change of compensation (older
        innovations were computed with another one; no window opens before it either). Another
        onset wins only if its statistic exceeds the alarm scan's by the isolation threshold.
        """
        hyp, N = self._hyp, self.config.window
        if not hyp.locations:
            return 0
        back = history_length(N) - (N + 1)  # the alarm scan's innovation in the history
        first = -min(back, max(cand_scan - self._clean_since, 0))
        last = N - max(N // 10, 1)
        return hyp.best_onset(self._history(history_length(N)), back, first, last, self.isolation_threshold)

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
        b, standard_error = float(d[h] / energy[h]), float(1 / np.sqrt(energy[h]))
        events.append(FaultIsolated(t_s=t_s, scan=scan, location=loc, magnitude=b, glr=glr,
                                    occurred_s=onset_t, confirmed_s=t_s, interval_95=_interval(b, standard_error)))
        if loc.type == "disturbance":
            # J_d ≡ 0: the predictor's state is right; only the tests' offset changes.
            store, _ = self._store(loc)
            store[i] += b
            self._changed_compensation(scan + 1)
            return glr, []
        corrections = self._accommodate(h, b, length - 1 + int(hyp.shift[h]), y, t_s, scan, events, "isolation",
                                        standard_error)
        if self.config.refine and corrections:  # nothing to refine when the estimate was beyond its bound
            self._refine = Refinement.start(hyp, h, scan + 1 - length, length, float(d[h]), b, self._max_rows,
                                            self.config.refinement_precision)
        return glr, corrections

    # -- restart survival -------------------------------------------------------------------

    def retained_state(self) -> dict[str, Any]:
        return RetainedState(
            compensation=self.compensation, standard_error=dict(self._standard_error),
            innovation_offset=self.innovation_offset,
            x=self._x.tolist(), e=self._e.tolist(), primed=self._primed, scan=self._scan,
        ).model_dump(mode="json")

    def check_retained(self, state: dict[str, Any]) -> RetainedState:
        """`state` validated against this FDI (model, locations, bounds); raises ValueError naming
        the field. Changes nothing."""
        try:
            s = RetainedState.model_validate(state)
        except ValidationError as err:
            raise ValueError(f"ftcs state: {err}") from None
        if set(s.compensation) != set(self.compensation):
            raise ValueError(f"compensation: locations {sorted(s.compensation)} do not match the model's")
        if set(s.innovation_offset) != set(self.innovation_offset):
            raise ValueError(f"innovation_offset: locations {sorted(s.innovation_offset)} "
                             "do not match the model's")
        if not set(s.standard_error) <= set(s.compensation):
            raise ValueError(f"standard_error: locations {sorted(set(s.standard_error) - set(s.compensation))} "
                             "are not compensation locations")
        if len(s.x) != self.model.n or len(s.e) != self.model.r:
            raise ValueError(f"x/e: lengths {len(s.x)}/{len(s.e)}, expected {self.model.n}/{self.model.r}")
        beyond = {k: v for k, v in s.compensation.items()
                  if self._bounds.exceeded(parse_location(k), v) is not None}
        if beyond:  # a compensation the service would never have applied: the file is not this service's
            raise ValueError(f"compensation: {beyond} beyond the configured bounds")
        return s

    def restore(self, state: dict[str, Any]) -> None:
        """Restore from `retained_state()`; detection restarts idle. Raises ValueError naming the
        field, changing nothing."""
        s = self.check_retained(state)
        self._y_comp[:] = [s.compensation[f"sensor:{n}"] for n in self._names["sensor"]]
        self._u_comp[:] = [s.compensation[f"actuator:{n}"] for n in self._names["actuator"]]
        self._offset[:] = [s.innovation_offset[f"disturbance:{n}"] for n in self._names["disturbance"]]
        self._standard_error = dict(s.standard_error)
        self._x = np.array(s.x)
        self._e = np.array(s.e)
        self._primed, self._scan = s.primed, s.scan
        self._changed_compensation(s.scan)
        self._bounds.rearm()
        self._refine = None


def _interval(estimate: float, standard_error: float) -> tuple[float, float]:
    """The 95 % interval estimate ± 1.96 standard errors."""
    return (estimate - Z_95 * standard_error, estimate + Z_95 * standard_error)
