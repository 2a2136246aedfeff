"""The FDI, scan by scan (`FaultTolerance`): FDT/FCT, GLR isolation, cumulative compensation and
state correction on the innovations of the model's predictor (METHOD.md §4), with what a scan
returns (`FtcsStep`, step.py) and what survives a restart (`RetainedState`, retained.py). Pure: no
clock, no I/O.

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
  fault usually begins inside, or just before, a window opened by a false alarm. A window whose
  tests fail is also confirmed when the GLR maximised over the onsets inside it is significant
  at αFCT after Bonferroni over hypotheses and onsets (`onset_confirmation`): it is then watched
  from that onset and isolated at the end of that window (a sensor bias the predictor absorbs at
  once is a single large innovation, which a window aligned at an earlier false alarm misses).
- Detection state (a candidate being watched) is not retained across a restart;
  compensation, innovation offsets and the predictor state are.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import chi2

from apc_common.model import InnovationsModel
from service.core.ftcs.accommodation import Accommodation
from service.core.ftcs.bounds import CompensationBounds
from service.core.ftcs.compensation import Compensation
from service.core.ftcs.config import FtcsConfig
from service.core.ftcs.events import (
    CompensationReset,
    FaultConfirmed,
    FctRejected,
    FdtAlarm,
)
from service.core.ftcs.hypotheses import build_hypotheses, config_signature_horizon, history_length
from service.core.ftcs.intervals import InnovationCovariance
from service.core.ftcs.locations import FAULT_TYPES, Location
from service.core.ftcs.refinement import Refinement
from service.core.ftcs.retained import RetainedState, check_retained
from service.core.ftcs.signatures import StateCorrection, signatures
from service.core.ftcs.step import Candidate, FtcsStep

__all__ = ["Candidate", "FaultTolerance", "FtcsStep", "RetainedState"]


class FaultTolerance(Accommodation):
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
        names = {"sensor": model.output_names, "actuator": model.input_names, "disturbance": model.output_names}
        self._hyp = build_hypotheses(config, names, self.signature, self._ve_inv)
        self._bounds = CompensationBounds(config.compensation_bounds, names)
        hyps = max(len(self._hyp.locations), 1)
        self.glr_confirm_threshold = float(chi2.ppf(1 - config.alpha_fct / hyps, 1))
        self._later_onsets = N - max(N // 10, 1)  # onsets 1 … this after the alarm (see _onset)
        # Bonferroni over the hypotheses and the onsets 0 … _later_onsets searched (0: a moved window's own)
        self.onset_confirm_threshold = float(chi2.ppf(1 - config.alpha_fct / (hyps * (self._later_onsets + 1)), 1))
        self._comp = Compensation(names)
        # Lags up to the longest window an estimate uses (intervals.py: the valve's excess is that slow).
        self._cov = InnovationCovariance(model.ve, max(self._max_rows, history_length(N)),
                                         config.interval_memory_windows * N, N)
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
        self._preconfirmed = False  # … by the onset confirmation: its window is isolated without a test
        self._refine: Refinement | None = None  # of the last isolation, while it is being refined
        self._fct_sum = 0.0

    # -- compensation ---------------------------------------------------------------------

    def compensate_measurement(self, y: np.ndarray) -> np.ndarray:
        """yc = y − Σ b̃y (deviation variables)."""
        return y - self._comp.sensor

    def compensate_input(self, u: np.ndarray) -> np.ndarray:
        """uc = u + Σ b̃u: the input the plant is believed to receive, for estimators and predictions."""
        return u + self._comp.actuator

    @property
    def compensation(self) -> dict[str, float]:
        """Cumulative sensor and actuator bias estimates by location key."""
        return self._comp.in_force

    @property
    def compensation_interval_95(self) -> dict[str, list[float]]:
        """[low, high] 95 % interval of each compensation in force that was estimated (sensor and
        actuator keys as in `compensation`; absent when none is in force or it was reset). The
        interval is the last estimate's, cumulative ± 1.96 standard errors: an estimate made with an
        earlier compensation of the same location in force measures the rest of the bias, given
        the earlier one."""
        return self._comp.interval_95()

    @property
    def glr_locations(self) -> tuple[str, ...]:
        """Keys of the hypotheses tested, in the order of the GLR statistics."""
        return tuple(loc.key for loc in self._hyp.locations)

    @property
    def refining(self) -> str | None:
        """Location key of the compensation being refined (its interval still narrowing), or None."""
        return None if self._refine is None else self._hyp.locations[self._refine.hypothesis].key

    @property
    def innovation_offset(self) -> dict[str, float]:
        """Cumulative disturbance (innovation mean shift) estimates the FDI removes before its tests."""
        return self._comp.keyed("disturbance")

    @property
    def state_estimate(self) -> np.ndarray:
        """The FDI predictor's x̂(k|k−1) of the last scan (after any correction)."""
        return self._x.copy()

    @property
    def watching(self) -> bool:
        return self._candidate is not None

    def standard_error(self, h: int, rows: int) -> float:
        """Standard error of hypothesis h's estimate over `rows` innovations from its onset: the model's
        bound 1/√C, or with `interval = "sandwich"` the larger of that and the sandwich (intervals.py)."""
        energy = float(self._hyp.energy_cum[rows - 1, h])
        if self.config.interval == "model":
            return 1.0 / np.sqrt(energy)
        return self._cov.standard_error(self._hyp.weighted[:rows, :, h], energy)

    def reset(self, location: str, t_s: float) -> list[Any]:
        """Operator reset (instrument recalibrated): that location's cumulative estimate becomes 0."""
        kind, _, name = location.partition(":")
        if kind not in FAULT_TYPES:
            raise ValueError(f"location: {location!r} is not '<{'|'.join(FAULT_TYPES)}>:<signal name>'")
        loc = Location(type=kind, signal=name)  # type: ignore[arg-type]
        store, i = self._comp.store(loc)
        previous = float(store[i])
        store[i] = 0.0
        self._comp.standard_error.pop(loc.key, None)
        self._bounds.rearm(loc)
        self._refine = None  # the instrument was recalibrated: nothing left to refine
        self._changed_compensation(self._scan)
        return [CompensationReset(t_s=t_s, scan=self._scan, location=loc, previous=previous)]

    # -- the scan ---------------------------------------------------------------------------

    def _predict(self, y: np.ndarray, u: np.ndarray) -> tuple[int, np.ndarray, float]:
        """The FDI predictor's step: time update with u, this scan's test innovation e and ε."""
        model = self.model
        if self._primed:
            self._x = model.phi @ self._x + model.gamma @ (u + self._comp.actuator) + model.k @ self._e
        self._primed = True
        scan = self._scan
        self._scan += 1
        e_raw = y - self._comp.sensor - model.c @ self._x
        e = e_raw - self._comp.offset
        self._ring[self._ring_pos] = e
        self._ring_pos = (self._ring_pos + 1) % self._ring.shape[0]
        self._e = e_raw
        self._cov.push(e)
        return scan, e, float(e @ self._ve_inv @ e)

    def _history(self, length: int) -> np.ndarray:
        """The last `length` test innovations, oldest first."""
        return np.roll(self._ring, -self._ring_pos, axis=0)[self._ring.shape[0] - length :]

    def track(self, y: np.ndarray, u: np.ndarray) -> None:
        """FTCS switched off: keep the predictor on the plant (so switching on is bumpless) but
        test nothing; a window or refinement under way is dropped."""
        self._predict(y, u)
        self._candidate, self._refine, self._reanchored, self._preconfirmed = None, None, False, False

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
        if scan - self._candidate.scan < N:
            return FtcsStep(events, e, eps, self.fdt_threshold, self._fct_sum, self.fct_threshold,
                            corrections=refined)
        return self._window_end(y, t_s, scan, e, eps, refined, events)

    def _window_end(self, y: np.ndarray, t_s: float, scan: int, e: np.ndarray, eps: float,
                    refined: list[StateCorrection], events: list[Any]) -> FtcsStep:
        """The watched window is complete: reject it, move it to the fault's onset, or isolate."""
        N, fct_sum = self.config.window, self._fct_sum
        assert self._candidate is not None
        cand_scan, cand_t = self._candidate
        self._candidate = None
        preconfirmed, self._preconfirmed = self._preconfirmed, False
        if preconfirmed or fct_sum > self.fct_threshold or self._glr_confirms():
            onset = self._onset(cand_scan)
        else:
            # A window moved to an onset is tested again, its own first innovation included (it was
            # found by the search, not picked by the FDT): against the search's Bonferroni threshold.
            found = self._onset_confirms(0 if self._reanchored else 1)
            if found is None:
                self._reanchored = False
                events.append(FctRejected(t_s=t_s, scan=scan, candidate_s=cand_t, fct_sum=fct_sum,
                                          threshold=self.fct_threshold))
                return FtcsStep(events, e, eps, self.fdt_threshold, fct_sum, self.fct_threshold, corrections=refined)
            onset, preconfirmed = found, True
        if onset > 0 and not self._reanchored:
            # The window opened on a false FDT alarm and the fault began inside it: watch a full
            # window from the fault's onset instead, so that isolation sees the whole signature.
            # (Once per candidate: the next search, over that window, isolates where it lands —
            # the first may have missed an onset too close to the window's end to be searched.)
            tail = self._history(N + 1 - onset)
            self._candidate = Candidate(cand_scan + onset, cand_t + onset * self.sample_time_s)
            self._fct_sum = float(np.einsum("ja,ab,jb->", tail, self._ve_inv, tail))
            self._reanchored, self._preconfirmed = True, preconfirmed
            return FtcsStep(events, e, eps, self.fdt_threshold, self._fct_sum, self.fct_threshold,
                            corrections=refined)
        # onset < 0: the fault began in a window before, whose test it did not pass; isolate on
        # the innovations from its onset, with the signature aligned there (likewise a later
        # onset found in a re-anchored window).
        self._reanchored = False
        self._cov.taint()
        onset_t = cand_t + onset * self.sample_time_s
        events.append(FaultConfirmed(t_s=t_s, scan=scan, occurred_s=onset_t, fct_sum=fct_sum,
                                     threshold=self.fct_threshold))
        if self._refine is not None:
            # A new fault: the refinement ends, back at its estimate from before the new onset if
            # a step used innovations from after it.
            refinement, self._refine = self._refine, None
            back = refinement.estimate_before(self._hyp, cand_scan + onset, self.standard_error)
            if back is not None:
                refined = refined + self._refine_to(refinement, back, y, t_s, scan, events)
        glr, corrections = self._isolate(y, t_s, scan, onset_t, N + 1 - onset, events)
        return FtcsStep(events, e, eps, self.fdt_threshold, fct_sum, self.fct_threshold, glr, refined + corrections)

    def _changed_compensation(self, clean_since: int) -> None:
        """Innovations before `clean_since` were computed with another compensation: no window may
        use them, so a window being watched (opened by a refinement's window, say) is dropped."""
        self._clean_since = clean_since
        self._candidate, self._reanchored, self._preconfirmed = None, False, False

    def _glr_confirms(self) -> bool:
        """The GLR confirmation (config.confirmation = "chi2_or_glr"). The window's first innovation
        is left out: it exceeded the FDT threshold by selection and would bias T upward."""
        if self.config.confirmation != "chi2_or_glr" or not self._hyp.locations:
            return False
        return self._hyp.max_statistic_after_alarm(self._history(self.config.window)) > self.glr_confirm_threshold

    def _onset_confirms(self, first: int) -> int | None:
        """The onset (scans after the window's first innovation, `first` … N − N/10) of the window just
        completed whose GLR, maximised over those onsets and the hypotheses, exceeds χ²₁ at
        αFCT/(H · onsets); None when none does (or `onset_confirmation` is off). Bonferroni bounds the false
        confirmations it adds by αFCT per window; the fault's own first innovation counts here, unlike in
        the alarm-aligned test (a sensor bias the predictor absorbs at once is little else)."""
        if not self.config.onset_confirmation or not self._hyp.locations:
            return None
        scores = self._hyp.onset_scores(self._history(self.config.window + 1), 0, first, self._later_onsets)
        o = int(np.argmax(scores))
        return o + first if scores[o] > self.onset_confirm_threshold else None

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
        return hyp.best_onset(self._history(history_length(N)), back, first, self._later_onsets,
                              self.isolation_threshold)

    # -- restart survival -------------------------------------------------------------------

    def retained_state(self) -> dict[str, Any]:
        return RetainedState(
            compensation=self.compensation, standard_error=dict(self._comp.standard_error),
            innovation_offset=self.innovation_offset,
            x=self._x.tolist(), e=self._e.tolist(), primed=self._primed, scan=self._scan,
        ).model_dump(mode="json")

    def check_retained(self, state: dict[str, Any]) -> RetainedState:
        """`state` validated against this FDI (model, locations, bounds); raises ValueError naming
        the field. Changes nothing."""
        return check_retained(state, set(self.compensation), set(self.innovation_offset), self.model.n,
                              self.model.r, self._bounds)

    def restore(self, state: dict[str, Any]) -> None:
        """Restore from `retained_state()`; detection restarts idle. Raises ValueError naming the
        field, changing nothing."""
        s = self.check_retained(state)
        names = self._comp.names
        self._comp.sensor[:] = [s.compensation[f"sensor:{n}"] for n in names["sensor"]]
        self._comp.actuator[:] = [s.compensation[f"actuator:{n}"] for n in names["actuator"]]
        self._comp.offset[:] = [s.innovation_offset[f"disturbance:{n}"] for n in names["disturbance"]]
        self._comp.standard_error = dict(s.standard_error)
        self._x = np.array(s.x)
        self._e = np.array(s.e)
        self._primed, self._scan = s.primed, s.scan
        self._changed_compensation(s.scan)
        self._bounds.rearm()
        self._refine = None
