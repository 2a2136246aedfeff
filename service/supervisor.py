"""The scan, with modes, fallback and operator requests — everything but I/O and the clock.

One `scan()` reads top to bottom as: validate input → compensate → estimate →
optimise → guard the command → events and trace. The daemon feeds it the payloads
that arrived since the last scan and publishes what it returns; the tests drive it
directly. It owns the ControlCore, the mode machine, the setpoints and the
counters; it touches no socket, file or clock (times are passed in).

Modes: "auto" (MPC), "manual" (operator outputs, published with or without a
sample; the estimator keeps tracking the applied input so the return to auto is
bumpless), "fallback" (measurements missing or invalid for `fallback.after_scans`
scans: hold the last command or, while they stay missing, ramp to safe outputs;
back to auto after `recover_after_scans` healthy scans, or when an operator asks,
as configured). A restart resumes in fallback (or manual); that fallback is
announced (`fallback_entered`) if it lasts: silence for `after_scans`, or
`recover = "operator"`.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service import audit
from service.alarms import AlarmBook, alarm_ids
from service.config import FtcsSection, ServiceConfig, check_against_model, measurement_ranges
from service.controller import ControlCore, ScanResult
from service.errors import describe
from service.events import (
    CommandRejected,
    FallbackEntered,
    FallbackLeft,
    ModeChanged,
    OpApplied,
    OpRejected,
    ScanError,
    SolverFallback,
    VariableTakenOut,
    WatchdogStall,
    clip,
)
from service.ftcs import default_compensation_bounds
from service.intake import Freshness, admit, signal_problem
from service.limits import LimitBook
from service.model import InnovationsModel
from service.mpc import MpcProblem, MpcStatus
from service.ops import (
    AckAlarm,
    ParsedOp,
    Role,
    SetCv,
    SetFtcs,
    SetLimits,
    SetMode,
    SetMv,
    SetSetpoint,
    ShelveAlarm,
    UnshelveAlarm,
    parse_op,
)
from service.wire import Measurement

Mode = Literal["auto", "manual", "fallback"]

# How far a sample's plant time may be from sequence step × period (a factor either way).
T_S_STEP_FACTOR = 2.0


def bounded_ftcs(config: ServiceConfig, model: InnovationsModel) -> FtcsSection:
    """The [ftcs] section with a compensation bound on every location (docs/ftcs.md): a quarter of
    each transmitter range, half of each input span; bounds set in the section win. Beyond its
    bound an estimate raises `compensation_beyond_bound` instead of being compensated, so forged
    or wild samples cannot drive a compensation past what the instrument could need."""
    qp = MpcProblem.from_config(config.controller, model)
    limits = dict(zip(model.input_names, zip(qp.u_low + model.u0, qp.u_high + model.u0, strict=True), strict=True))
    # An output without a finite range gets no default bound (default_compensation_bounds skips it).
    bounds = default_compensation_bounds(measurement_ranges(config, model), limits) | config.ftcs.compensation_bounds
    return config.ftcs.model_validate(config.ftcs.model_dump() | {"compensation_bounds": bounds})


Finite = Annotated[float, Field(allow_inf_nan=False)]


class RetainedSupervisor(BaseModel):
    """The supervisor's retained state (the core's own part is checked by the core)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    format: Literal["apc-retained/1"]
    plant_id: str
    mode: Mode
    setpoints: list[Annotated[float, Field(allow_inf_nan=False)]]
    manual_outputs: list[Annotated[float, Field(allow_inf_nan=False)]]
    last_command: list[Annotated[float, Field(allow_inf_nan=False)]]
    has_command: bool = False
    ftcs_enabled: bool | None = None
    fingerprint: dict[str, str] | None = None  # what the state was computed for (`fingerprint`); None: older file
    # Run-time limits ([low, high, target_low, target_high] per settable variable) and per-variable control;
    # None: an older file (the configured limits, every CV enabled, every MV in service).
    limits: dict[str, tuple[Finite, Finite, Finite, Finite]] | None = None
    cv_enabled: list[bool] | None = None
    mv_in_service: list[bool] | None = None
    core: dict[str, Any]
    alarms: dict[str, Any] | None = None  # the alarm book's (service/alarms.py); None: a file from before alarms
    # The stream position the state was computed at (a standby catches up from it; a restart ignores it).
    last_seq: int | None = None
    last_t_s: Annotated[float, Field(allow_inf_nan=False)] | None = None


def _digest(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def fingerprint(config: ServiceConfig, model: InnovationsModel) -> dict[str, str]:
    """What retained state is valid for, part by part: the model (its arrays, operating point,
    signal names and sample time), the plant id, the controller's estimator (formulation: the
    augmented state) and the FTCS's detection settings (window, hypotheses, bounds). Tuning that
    the state does not depend on (weights, limits, horizons) is not in it."""
    m = model.to_file().model_dump(exclude={"provenance", "input_units", "output_units"})
    ftcs = None if config.ftcs is None else config.ftcs.model_dump(mode="json", exclude={"active", "settle_scans"})
    return {"model": _digest(m), "plant_id": config.plant_id,
            "controller": _digest({"formulation": str(config.controller.formulation),
                                   "q_disturbance": config.controller.q_disturbance}),
            "ftcs": _digest(ftcs)}


@dataclass
class ScanOutcome:
    """What the daemon publishes after a scan."""

    command: dict[str, float] | None  # None: nothing safe to publish (never happens after the first good scan)
    events: list[Any]  # service.events models
    result: ScanResult | None  # the core's scan, None when it did not run (no valid sample)
    measurement: Measurement | None
    retain: bool  # retained state changed: write it


class Accepted(NamedTuple):
    sample: Measurement
    lost: int  # samples of this stream lost just before it


@dataclass
class Counters:
    scans: int = 0
    late_samples: int = 0  # scans without a valid sample
    valid_samples: int = 0  # samples accepted (a late one is caught up in the next scan)
    rejected: Counter = field(default_factory=Counter)
    fdt_alarms: int = 0
    fct_rejections: int = 0
    solver_fallbacks: int = 0


class Supervisor:
    def __init__(self, config: ServiceConfig, model: InnovationsModel) -> None:
        self.config = config
        self.model = model
        self.config_warnings = check_against_model(config, model)  # ConfigError naming file, section, field
        ftcs_cfg = None if config.ftcs is None else bounded_ftcs(config, model)
        self.limits = LimitBook(config.limits, config.controller, model.output_names, model.input_names)
        self.core = ControlCore(model, config.controller, ftcs_cfg, ftcs_enabled=bool(ftcs_cfg and ftcs_cfg.active),
                                ftcs_settle_scans=ftcs_cfg.settling if ftcs_cfg else 0,
                                limitable_outputs=self.limits.limitable_outputs)
        self._push_limits()
        self.fingerprint = fingerprint(config, model)
        self.outputs, self.inputs = model.output_names, model.input_names
        self.setpoints = np.array([config.setpoints.get(n, y0) for n, y0 in zip(self.outputs, model.y0, strict=True)])
        self.mode: Mode = "auto"
        self.manual_outputs = self.core.clip_command(model.u0.copy())
        self.last_command = self.core.clip_command(model.u0.copy())
        self.has_command = False  # nothing published yet: a restart with no good sample publishes nothing
        self.counters = Counters()
        self.last_seq = -1
        self.last_t_s = 0.0
        self._candidate: Measurement | None = None  # a sample off the stream, kept to see whether one follows it
        self.bad_scans = 0
        self.good_scans = 0
        self.ranges = measurement_ranges(config, model)
        ftcs = self.core.ftcs
        locations = [*ftcs.compensation, *ftcs.innovation_offset] if ftcs is not None else []
        bounded = list(ftcs.config.compensation_bounds) if ftcs is not None else []
        self.alarms = AlarmBook(config.alarms, alarm_ids(locations, bounded, [*self.outputs, *self.inputs]))
        # Watchdog events the daemon reports from its clock thread while a scan holds the lock
        # (deque: append and popleft are atomic); the alarm book takes them at the end of a scan.
        self._watchdog_reports: deque[WatchdogStall] = deque()
        self.last_measured: np.ndarray | None = None  # the last compensated outputs (a CV back in starts there)
        # The commands published, oldest first, in the scans the core waited through (no sample, not yet
        # held for): a lost sample's catch-up, or a fallback's entry, holds with what was actually applied.
        self._waited: list[np.ndarray] = []
        # Restored in fallback (a restart) and not yet announced: the fallback alarm is raised when the
        # silence after the restart reaches fallback.after_scans, or at once when only an operator ends it.
        self._restart_fallback_pending = False
        self._undelivered: list[Any] = []  # alarm_changed events of scans that raised (`scan`)

    # -- 1. validate input ------------------------------------------------------------------

    def _reject(self, reason: str) -> None:
        self.counters.rejected[reason] += 1

    def _follows(self, msg: Measurement, seq: int, t_s: float) -> bool:
        """Whether `msg` plausibly continues a stream whose last sample was (seq, t_s): the
        sequence number moves on by 1 … max_seq_step and the plant time by about that many
        periods (within a factor T_S_STEP_FACTOR either way)."""
        step = msg.seq - seq
        if not 1 <= step <= self.config.max_seq_step:
            return False
        dt, expected = msg.t_s - t_s, step * self.config.period_s
        return expected / T_S_STEP_FACTOR <= dt <= expected * T_S_STEP_FACTOR

    def _validate(self, sample: bytes | Measurement, window: Freshness | None, new_stream: bool) -> Measurement | None:
        if isinstance(sample, Measurement):
            msg = sample  # admitted on arrival (size, schema, plant id)
        else:
            admitted = admit(sample, self.config.plant_id)
            if isinstance(admitted, str):
                self._reject(admitted)
                return None
            msg = admitted
        problem = signal_problem(msg, self.outputs, self.ranges)
        if problem is not None:
            self._reject(problem)
            return None
        if window is not None and msg.wall_time is not None:
            if msg.wall_time < window.not_before:
                self._reject("stale")
                return None
            if msg.wall_time > window.not_after:
                self._reject("future")
                return None
        return msg if new_stream or self._in_sequence(msg) else None

    def _in_sequence(self, msg: Measurement) -> bool:
        """Sequence and plant-time plausibility: two-sided, bounded steps. A sample off the
        stream is refused but kept as a candidate; the next sample that follows it plausibly
        starts a new stream (a restarted plant, lost samples), so one implausible sample
        (forged seq + 10⁹, t_s 1e308) never locks the stream out, and it alone changes nothing."""
        if msg.seq == self.last_seq:
            self._reject("replayed")
            return False
        if self._follows(msg, self.last_seq, self.last_t_s):
            return True
        cand, self._candidate = self._candidate, msg
        # Only a stream that has stalled (no sample taken in the last scan) gives way: while the plant's
        # own samples keep coming, two forged or replayed samples that follow each other change nothing.
        if cand is not None and self.bad_scans > 0 and self._follows(msg, cand.seq, cand.t_s):
            return True
        self._reject("out_of_order" if msg.seq < self.last_seq else "implausible_step")
        return False

    def valid_samples(self, samples: list[bytes | Measurement], window: Freshness | None) -> list[Accepted]:
        """The acceptable samples among those that arrived since the last scan, oldest first,
        each with the number of samples lost just before it (0 when it starts a new stream)."""
        # No stream yet, or silent long enough for a fallback: the first valid sample starts a new one.
        new_stream = self.last_seq < 0 or self.bad_scans >= self.config.fallback.after_scans
        accepted = []
        for sample in samples:
            msg = self._validate(sample, window, new_stream)
            if msg is not None:
                # Samples lost just before this one: only within a stream, so at most max_seq_step − 1.
                continues = not new_stream and self._follows(msg, self.last_seq, self.last_t_s)
                lost = msg.seq - self.last_seq - 1 if continues else 0
                accepted.append(Accepted(msg, lost))
                new_stream = False
                self.last_seq, self.last_t_s = msg.seq, msg.t_s
                self._candidate = None
        return accepted

    # -- the scan -----------------------------------------------------------------------------

    def scan(self, samples: list[bytes | Measurement], window: Freshness | None = None) -> ScanOutcome:
        """One scan over the samples (raw payloads, or samples already admitted) that arrived
        since the last one; `window`: the wall-time freshness window (None: not checked).

        A scan that raises (a defect: the daemon reports a `scan_error` and holds the command) raises
        the `scan_error` alarm first, so the status shows it at once even if every scan raises; its
        `alarm_changed` events go out with the next scan that completes."""
        try:
            out = self._scan(samples, window)
        except Exception as err:
            ev = ScanError(t_s=self.last_t_s, scan=self.counters.scans, reason=clip(f"{type(err).__name__}: {err}"),
                           command="held (not republished)")
            self._undelivered += self._alarm_scan([ev], None, self.last_t_s, self.counters.scans)
            raise
        if self._undelivered:
            out.events[:0], self._undelivered = self._undelivered, []
            out.retain = True
        return out

    def _scan(self, samples: list[bytes | Measurement], window: Freshness | None) -> ScanOutcome:
        c = self.counters
        c.scans += 1
        scan_no = c.scans
        events: list[Any] = []
        retain = False
        t_before = self.last_t_s
        accepted = self.valid_samples(samples, window)
        msg = accepted[-1].sample if accepted else None
        c.valid_samples += len(accepted)
        t_s = msg.t_s if msg is not None else t_before
        if self.limits.step():  # limits ramp toward their targets once per scan, in every mode
            self._push_limits()
        if msg is None:
            c.late_samples += 1
            self.bad_scans += 1
            self.good_scans = 0
        else:
            self.bad_scans = 0
            self.good_scans += 1

        # Mode transitions driven by data health.
        fb = self.config.fallback
        self._restart_fallback_pending &= self.mode == "fallback"  # left since the restart: nothing to announce
        if self.mode == "auto" and self.has_command and self.bad_scans >= fb.after_scans:
            events.append(FallbackEntered(t_s=t_s, scan=scan_no, reason="measurements missing or invalid for "
                                          f"{self.bad_scans} scans", action=fb.action))
            self.mode = "fallback"
            retain = True
            self._catch_up()  # the silent scans the core waited through: time passed
        elif self.mode == "fallback" and self._restart_fallback_pending and (
                fb.recover == "operator" or self.bad_scans >= fb.after_scans):
            why = ("only an operator's set_mode returns it to auto (fallback.recover = operator)"
                   if fb.recover == "operator" else f"measurements missing or invalid for {self.bad_scans} scans")
            events.append(FallbackEntered(t_s=t_s, scan=scan_no, reason=f"after a restart: {why}", action=fb.action))
            self._restart_fallback_pending = False
            retain = True
        elif self.mode == "fallback" and fb.recover == "auto" and self.good_scans >= fb.recover_after_scans:
            events.append(FallbackLeft(t_s=t_s, scan=scan_no, healthy_scans=self.good_scans))
            self.mode = "auto"
            self.core.start_settling()
            retain = True

        result = None
        beyond: list[Any] = []  # compensation_beyond_bound events of this scan (`_auto_take_out`)
        if msg is not None and self.mode != "fallback":
            # 2–4. compensate → estimate → optimise (inside the core), once per sample, in order:
            # the core steps with the plant's samples, not with the scans. A sample that came late
            # is caught up (not held for), a lost one is a step with the last command held.
            manual = self.manual_outputs if self.mode == "manual" else None
            waited, self._waited = self._waited, []
            newest = len(accepted) - 1
            for i, (sample, lost) in enumerate(accepted):
                for _ in range(lost):  # each with the command published while the core waited for it
                    self.core.hold(waited.pop(0) if waited else self.last_command)
                y = np.array([sample.values[n] for n in self.outputs])
                # Only the newest sample's move is published, so only it is planned: after an older one the
                # plant held the command published while the core waited for it (or the last one), and a
                # move planned on it would be a move the plant never saw (two rate limits at once).
                in_force = None if i == newest else (waited.pop(0) if waited else self.last_command)
                result = self.core.scan(y, self.setpoints, sample.t_s, manual, applied_u=self._read_back(sample),
                                        input_in_force=in_force)
                if result.mpc is not None and result.mpc.status is MpcStatus.FALLBACK:
                    c.solver_fallbacks += 1
                    events.append(SolverFallback(t_s=sample.t_s, scan=scan_no,
                                                 solver_status=result.mpc.solver_status))
                for ev in result.events:
                    c.fdt_alarms += ev.kind == "fdt_alarm"
                    c.fct_rejections += ev.kind == "fct_rejected"
                    retain |= ev.kind in ("compensation_applied", "compensation_reset")
                    # The service's scan count (the FTCS counts its own updates).
                    events.append(ev.model_copy(update={"scan": scan_no}))
                    if ev.kind == "compensation_beyond_bound":
                        beyond.append(ev)
                    if ev.kind == "estimator_diverged" and ev.action == "hold":
                        events.append(self._guard_hold(sample.t_s, scan_no))
                        retain = True
                self.last_measured = result.y_compensated
            command = result.u
        elif self.mode == "fallback" and (self.has_command or msg is None):
            # In fallback: never compute from stale data; hold or ramp, the predictor runs open loop.
            command = self._fallback_command()
            self.core.hold(command)
        else:
            # No sample yet this scan (or none published yet): hold the command, or in manual publish the
            # operator's outputs (operator control needs no measurement). The core waits for the sample (a
            # late one is caught up next scan; a lost one is held for when the next sample shows the gap).
            manual_now = self.mode == "manual" and self.has_command
            command = self.manual_outputs.copy() if manual_now else self.last_command.copy()

        # 5. guard: never publish NaN or a value outside the limits.
        if not np.all(np.isfinite(command)):
            events.append(CommandRejected(t_s=t_s, scan=scan_no, reason="non-finite command"))
            command = self.last_command.copy()
        command = self.core.clip_command(command)
        publish = self.has_command or msg is not None
        if publish:
            self.last_command = command
            self.has_command = True
            if self.core.holding is not None:  # the guard's walk: the manual outputs are where it has got to,
                self.manual_outputs = command.copy()  # so a restart or a takeover resumes there, not at its end
            if result is None and self.mode != "fallback":  # the core did not step this scan
                if self.bad_scans >= fb.after_scans:  # silent for a fallback's worth (manual): open loop
                    self._catch_up()
                    self.core.hold(command)
                else:
                    self._waited.append(command.copy())
        cmd = dict(zip(self.inputs, map(float, command), strict=True)) if publish else None
        for ev in beyond:  # after the command: an MV taken out is held at the command just published
            taken_out = self._auto_take_out(ev, t_s, scan_no)
            if taken_out is not None:
                events.append(taken_out)
                retain = True
        alarm_events = self._alarm_scan(events, result, t_s, scan_no)
        events += alarm_events
        return ScanOutcome(cmd, events, result, msg, retain or bool(alarm_events))

    def _read_back(self, sample: Measurement) -> np.ndarray | None:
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
            self.counters.rejected["readback_out_of_range"] += 1
            return None
        return u

    def _alarm_scan(self, events: list[Any], result: ScanResult | None, t_s: float, scan: int) -> list[Any]:
        """The scan's events (and the watchdog reports since the last scan) through the alarm book."""
        reported = [self._watchdog_reports.popleft() for _ in range(len(self._watchdog_reports))]
        solved = result is not None and result.mpc is not None and result.mpc.status is not MpcStatus.FALLBACK
        changed = self.alarms.update([*reported, *events], self.mode, t_s, scan)
        return changed + self.alarms.end_scan(self.config.period_s, solved, t_s, scan)

    def _guard_hold(self, t_s: float, scan: int) -> ModeChanged:
        """The divergence guard holds (service.controller): manual, the core walking to the held command at
        the rate limit (the manual outputs follow the walk), so that only an operator's set_mode (auto
        re-arms the guard) ends it."""
        previous, self.mode = self.mode, "manual"
        return ModeChanged(t_s=t_s, scan=scan, previous=previous, mode="manual")

    def report_watchdog(self, event: WatchdogStall) -> None:
        """The daemon's watchdog saw this controller's scan stuck: for the alarm book (safe from any
        thread, never blocks; the daemon logs the event itself)."""
        self._watchdog_reports.append(event)

    # -- run-time limits and per-variable control -------------------------------------------------

    def _push_limits(self) -> None:
        """Hand the limits in force, the MVs held and the CVs enabled to the core (bound vectors only)."""
        self.core.set_limits(*self.limits.bounds())
        self.core.set_outputs_enabled(self.limits.cv_enabled)

    def _auto_take_out(self, ev: Any, t_s: float, scan: int) -> VariableTakenOut | None:
        """`[limits] auto_take_out`: a compensation beyond its bound on sensor:<cv> takes the CV out,
        on actuator:<mv> the MV (held at its last command), from the next scan on."""
        if not self.config.limits.auto_take_out or ev.kind != "compensation_beyond_bound":
            return None
        loc = ev.location
        if loc.type == "sensor" and loc.signal in self.outputs:
            changed = self.limits.set_cv(self.outputs.index(loc.signal), False, None)
        elif loc.type == "actuator" and loc.signal in self.inputs:
            changed = self._mv_service(self.inputs.index(loc.signal), False)
        else:
            changed = False
        if not changed:  # not a CV or MV, or out already
            return None
        self._push_limits()
        return VariableTakenOut(t_s=t_s, scan=scan, variable=loc.signal,
                                reason=clip(f"compensation_beyond_bound on {loc.key}: estimate {ev.estimate:.4g} "
                                            f"would take the compensation beyond its bound {ev.bound:.4g}"))

    def _set_limits(self, req: SetLimits, role: Role) -> str:
        j = self.limits.check_request(req.variable, req.low, req.high, role)
        if self.limits.kind(j) == "cv":
            sp = self.setpoints[j]
            if not req.low <= sp <= req.high:
                raise ValueError(f"{'low' if sp < req.low else 'high'}: the setpoint of {req.variable} ({sp:g}) lies "
                                 f"outside [{req.low}, {req.high}]; move the setpoint first")
        self.limits.set_target(j, req.low, req.high)
        return f"limits {req.variable} -> [{req.low}, {req.high}] (ramped)"

    def _set_cv(self, req: SetCv) -> str:
        if req.signal not in self.outputs:
            raise ValueError(f"signal: {req.signal!r} is not a controlled output {list(self.outputs)}")
        i = self.outputs.index(req.signal)
        self.limits.set_cv(i, req.enabled, None if self.last_measured is None else float(self.last_measured[i]))
        self._push_limits()
        return f"cv {req.signal} {'enabled' if req.enabled else 'disabled'}"

    def _set_mv(self, req: SetMv) -> str:
        if req.signal not in self.inputs:
            raise ValueError(f"signal: {req.signal!r} is not a manipulated input {list(self.inputs)}")
        i = self.inputs.index(req.signal)
        self._mv_service(i, req.in_service)
        self._push_limits()
        return f"mv {req.signal} {'in service' if req.in_service else f'out of service at {self.last_command[i]:g}'}"

    def _catch_up(self) -> None:
        """Hold the core for each scan it waited through, with the command published then."""
        for command in self._waited:
            self.core.hold(command)
        self._waited = []

    def _mv_service(self, i: int, in_service: bool) -> bool:
        """MV i out of service (held at its last command) or back in; whether it changed. The operator's
        manual output for it follows the held value, so back in service in manual it starts there."""
        changed = self.limits.set_mv(i, in_service, float(self.last_command[i]))
        if changed and not in_service:
            self.manual_outputs[i] = self.last_command[i]
        return changed

    def _fallback_command(self) -> np.ndarray:
        """Hold, or ramp to the safe outputs — only while measurements are missing for fallback.after_scans
        (what causes a fallback): a fallback with healthy data (recovering, or after a restart) holds."""
        fb = self.config.fallback
        if fb.action == "hold" or not fb.safe_outputs or self.bad_scans < fb.after_scans:
            return self.last_command.copy()
        target = np.array([fb.safe_outputs.get(n, u) for n, u in zip(self.inputs, self.last_command, strict=True)])
        step = np.clip(target - self.last_command, -fb.ramp_per_scan, fb.ramp_per_scan)
        return self.last_command + step

    # -- operator requests ----------------------------------------------------------------------

    def handle_op(self, payload: bytes, role: Role = "operator",
                  requester: str | None = None) -> tuple[dict[str, Any], list[Any], bool]:
        """Parse and apply one request (the daemon parses outside its lock: `parse_op`, then `apply_op`)."""
        return self.apply_op(parse_op(payload, role, requester))

    def apply_op(self, parsed: ParsedOp) -> tuple[dict[str, Any], list[Any], bool]:
        """Apply a parsed request; returns (reply, events, retain). A rejected request changes nothing.
        Its event is the audit record: the role, the requester and the status entries it changed
        (service.audit)."""
        t_s, scan = self.last_t_s, self.counters.scans
        req = parsed.request
        who = {"role": parsed.role, "requester": parsed.requester}
        if req is None:  # refused before it was read (the daemon holds no lock for it): no values to show
            return self._op_rejected(parsed.error or "malformed request", parsed.echo, t_s, scan, who)
        before = audit.flatten(self.status())
        try:
            reason, events = self._apply(req, t_s, scan, parsed.role)
        except ValueError as err:
            named = audit.named(before, req.model_dump(mode="json"))
            return self._op_rejected(clip(str(err)), parsed.echo, t_s, scan, who | {"before": named})
        changed_from, changed_to = audit.changes(before, audit.flatten(self.status()))
        events.insert(0, OpApplied(t_s=t_s, scan=scan, request=req.model_dump(mode="json"), **who,
                                   before=changed_from, after=changed_to))
        # The alarm book sees the applied request too (an operator's set_mode ends a fallback alarm).
        events += self.alarms.update(events, self.mode, t_s, scan)
        return {"accepted": True, "reason": reason}, events, True

    @staticmethod
    def _op_rejected(reason: str, echo: str, t_s: float, scan: int,
                     audit_fields: dict[str, Any]) -> tuple[dict[str, Any], list[Any], bool]:
        return {"accepted": False, "reason": reason}, [OpRejected(t_s=t_s, scan=scan, reason=reason,
                                                                  request=echo, **audit_fields)], False

    def _apply(self, req: Any, t_s: float, scan: int, role: Role = "operator") -> tuple[str, list[Any]]:
        if isinstance(req, SetSetpoint):
            if req.signal not in self.outputs:
                raise ValueError(f"signal: {req.signal!r} is not a controlled output {list(self.outputs)}")
            i = self.outputs.index(req.signal)
            # Within the measurement range, the limits it ramps to and what the role may set (its bounds).
            role_low, role_high = self.limits.role_bounds(i, role)
            lo = max(self.ranges[req.signal][0], self.limits.target_low[i], role_low)
            hi = min(self.ranges[req.signal][1], self.limits.target_high[i], role_high)
            if not lo <= req.value <= hi:
                raise ValueError(f"value: {req.value} outside [{lo:g}, {hi:g}] for {req.signal} ({role})")
            self.setpoints[i] = req.value
            return f"setpoint {req.signal} = {req.value}", []
        if isinstance(req, SetMode):
            if req.mode == "manual":
                outputs = self.last_command.copy()
                for name, value in (req.outputs or {}).items():
                    if name not in self.inputs:
                        raise ValueError(f"outputs: {name!r} is not a manipulated input {list(self.inputs)}")
                    i = self.inputs.index(name)
                    if not self.limits.mv_in_service[i]:
                        raise ValueError(f"outputs.{name}: out of service (held at {self.last_command[i]:g}); "
                                         "put it in service first")
                    # Within the limits in force and what the role may set (its bounds for this MV).
                    role_low, role_high = self.limits.role_bounds(len(self.outputs) + i, role)
                    lo, hi = max(self.core.u_low[i], role_low), min(self.core.u_high[i], role_high)
                    if not lo <= value <= hi:
                        raise ValueError(f"outputs.{name}: {value} outside [{lo:g}, {hi:g}] ({role})")
                    outputs[i] = value
                self.manual_outputs = outputs
            elif req.outputs:
                raise ValueError("outputs: only with mode 'manual'")
            elif self.bad_scans >= self.config.fallback.after_scans or (self.mode == "fallback"
                                                                         and self.bad_scans > 0):
                # In any mode (manual too): auto now would only fall back again on the next silent scan.
                raise ValueError(f"mode: measurements are not healthy yet ({self.bad_scans} scans without a valid "
                                 f"sample); staying in {self.mode}")
            previous, self.mode = self.mode, req.mode
            # An operator's mode ends the divergence guard's hold; auto also re-arms the guard.
            rearmed = req.mode == "auto" and self.core.trip is not None
            if req.mode == "auto":
                self.core.rearm_guard()
            else:
                self.core.release_hold()
            if previous == req.mode:  # the mode does not change (in manual, new outputs: the audit shows them)
                return f"mode {req.mode} ({'divergence guard re-armed' if rearmed else 'already'})", []
            if req.mode == "auto":
                self.core.start_settling()
            return f"mode {previous} -> {req.mode}", [ModeChanged(t_s=t_s, scan=scan, previous=previous,
                                                                  mode=req.mode)]
        if isinstance(req, SetLimits):
            return self._set_limits(req, role), []
        if isinstance(req, SetCv):
            return self._set_cv(req), []
        if isinstance(req, SetMv):
            return self._set_mv(req), []
        if isinstance(req, SetFtcs):
            if self.core.ftcs is None:
                raise ValueError("enabled: FTCS is not configured for this service")
            self.core.set_ftcs(req.enabled)
            return f"ftcs {'on' if req.enabled else 'off'}", []
        if isinstance(req, AckAlarm | ShelveAlarm | UnshelveAlarm):
            return self.alarms.apply(req, t_s, scan)
        events = [ev.model_copy(update={"scan": scan}) for ev in self.core.reset_compensation(req.location, t_s)]
        return f"compensation {req.location} reset", events

    # -- status and retained state -------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        c = self.counters
        ftcs = self.core.ftcs
        comp = ftcs.compensation if ftcs is not None else {}
        return {
            "plant_id": self.config.plant_id, "mode": self.mode, "ftcs": self.core.ftcs_enabled,
            "setpoints": dict(zip(self.outputs, map(float, self.setpoints), strict=True)),
            "manual_outputs": dict(zip(self.inputs, map(float, self.manual_outputs), strict=True)),
            "last_command": dict(zip(self.inputs, map(float, self.last_command), strict=True)),
            "compensation": comp,
            # 95 % interval of each compensation in force, and the one still being refined (or None).
            "compensation_interval_95": ftcs.compensation_interval_95 if ftcs is not None else {},
            "refining": ftcs.refining if ftcs is not None else None,
            "scans": c.scans, "late_samples": c.late_samples,
            "valid_samples": c.valid_samples,
            "rejected": dict(c.rejected), "fdt_alarms": c.fdt_alarms, "fct_rejections": c.fct_rejections,
            "solver_fallbacks": c.solver_fallbacks, "last_seq": self.last_seq, "plant_time_s": self.last_t_s,
            "alarms": self.alarms.status(), "alarm_clock_s": self.alarms.clock_s,
            "limits": self.limits.status(),
            "cv_enabled": dict(zip(self.outputs, map(bool, self.limits.cv_enabled), strict=True)),
            "mv_in_service": dict(zip(self.inputs, map(bool, self.limits.mv_in_service), strict=True)),
            "guard": self.core.guard_status(),
        }

    def retained_state(self) -> dict[str, Any]:
        return RetainedSupervisor(
            format="apc-retained/1", plant_id=self.config.plant_id, mode=self.mode,
            setpoints=self.setpoints.tolist(), manual_outputs=self.manual_outputs.tolist(),
            last_command=self.last_command.tolist(), has_command=self.has_command,
            ftcs_enabled=self.core.ftcs_enabled, fingerprint=self.fingerprint, core=self.core.retained_state(),
            alarms=self.alarms.retained_state(),
            limits=self.limits.retained(), cv_enabled=self.limits.cv_enabled.tolist(),
            mv_in_service=self.limits.mv_in_service.tolist(),
            last_seq=self.last_seq, last_t_s=self.last_t_s,
        ).model_dump()

    def restore(self, state: dict[str, Any], source: str = "retained state",
                state_dir: str = "DIR") -> RetainedSupervisor:
        """Restore after a restart. Raises ValueError, naming `source` (the file) and the fix, if the
        state does not fit this configuration: written for another model, plant id, estimator or
        FTCS (`fingerprint`), or of the wrong shape. Returns the state as validated."""
        fix = (f"; `apc state show --state-dir {state_dir}` shows it, `apc state reset --state-dir {state_dir}` "
               "sets it aside so the service starts fresh")
        try:
            kept = RetainedSupervisor.model_validate(state)
        except ValidationError as err:
            raise ValueError(f"{source}: {describe(err)}{fix}") from None
        if kept.plant_id != self.config.plant_id:
            raise ValueError(f"{source}: written for plant_id {kept.plant_id!r}, this service controls "
                             f"{self.config.plant_id!r}{fix}")
        if kept.fingerprint is not None and kept.fingerprint != self.fingerprint:
            changed = [k for k in self.fingerprint if kept.fingerprint.get(k) != self.fingerprint[k]]
            raise ValueError(f"{source}: written for another {', '.join(changed)} (fingerprint "
                             f"{kept.fingerprint} against {self.fingerprint}){fix}")
        r, m = len(self.outputs), len(self.inputs)
        sp, mo, lc = (np.asarray(v, dtype=float) for v in (kept.setpoints, kept.manual_outputs, kept.last_command))
        if sp.shape != (r,) or mo.shape != (m,) or lc.shape != (m,):
            raise ValueError(f"{source}: setpoints/outputs do not fit the model{fix}")
        mode: Mode = "manual" if kept.mode == "manual" else "fallback"  # no fresh data yet: auto via fallback
        for name, flags, size in (("cv_enabled", kept.cv_enabled, r), ("mv_in_service", kept.mv_in_service, m)):
            if flags is not None and len(flags) != size:
                raise ValueError(f"{source}: {name}: {len(flags)} entries, the model has {size}{fix}")
        try:  # every part checked before any is restored: a state that does not fit changes nothing
            self.limits.check_retained(kept.limits or {})
            if kept.alarms is not None:
                self.alarms.check_retained(kept.alarms)
            self.core.check_retained(kept.core)
        except (ValueError, KeyError) as err:
            raise ValueError(f"{source}: {err}{fix}") from None
        self.limits.restore(kept.limits or {})
        if kept.alarms is not None:
            self.alarms.restore(kept.alarms, mode)
        self.core.restore(kept.core)
        if kept.cv_enabled is not None:
            self.limits.cv_enabled[:] = kept.cv_enabled
        if kept.mv_in_service is not None:
            self.limits.mv_in_service[:] = kept.mv_in_service
        self.limits.mv_held[:] = lc  # an MV out of service was held at its last command
        self._push_limits()
        self.setpoints, self.manual_outputs = sp, self.core.clip_command(mo)
        self.last_command = self.core.clip_command(lc)
        out = ~self.limits.mv_in_service  # an MV out of service: its manual output is its held value
        self.manual_outputs[out] = self.last_command[out]
        self.has_command = kept.has_command
        self.core.set_ftcs(self.core.ftcs_enabled if kept.ftcs_enabled is None else kept.ftcs_enabled)
        # A restarted service has no fresh data yet: auto resumes through the fallback path.
        self.mode = mode
        self._restart_fallback_pending = mode == "fallback"
        self.core.start_settling()
        return kept

    def restore_hot(self, state: dict[str, Any], source: str = "replica") -> None:
        """Follow a primary's state (a hot standby, service.standby): checked as `restore` checks a
        restart's, but the mode in force and the stream position are kept, since the standby holds
        every sample since that state and catches the core up on them (`scan`) before it commands.
        A state of the wrong shape or fingerprint raises ValueError and changes nothing."""
        kept = self.restore(state, source)  # raises ValueError (naming the field)
        self.mode = kept.mode
        self.last_seq = -1 if kept.last_seq is None else kept.last_seq
        self.last_t_s = 0.0 if kept.last_t_s is None else kept.last_t_s
        self._candidate = None
        self.bad_scans = self.good_scans = 0
        # Not a restart: the primary's own fallback (if any) was announced by the primary; no scan waited yet.
        self._restart_fallback_pending = False
        self._waited = []
        # The FDI predictor's state is the primary's own, not a stale one: no settling (a restart's).
        self.core.settling = 0 if kept.mode == "auto" else self.core.settling
