"""The scan — everything a controller does each period but I/O and the clock.

One `scan()` reads top to bottom as: validate input (service.scan.stream) → mode transitions of data
health (service.scan.modes, the mode's one writer) → compensate → estimate → optimise (the core, once per
sample) → guard the command (never NaN, never outside the limits in force) → events and alarms. The host
(service.runtime.host) feeds it the payloads that arrived since the last scan and publishes what it
returns; `apc simulate` drives it in lock-step; the tests drive it directly. It owns the ControlCore,
the setpoints, the commands and the counters; operator requests are service.scan.operations, the
run-time limits service.scan.limits, the alarms service.scan.alarms, the retained state's schema
service.scan.retained. It touches no socket, file or clock (times are passed in).
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from apc_common.errors import clip
from apc_common.model import InnovationsModel
from apc_common.wire import Measurement, Proposal
from service.config import ServiceConfig, measurement_ranges
from service.core.controller import Known, ScanResult
from service.core.mpc import MpcStatus
from service.scan.alarm_sources import alarm_ids
from service.scan.alarms import AlarmBook
from service.scan.build import build_core
from service.scan.checks import check_against_model
from service.scan.events import CommandRejected, ScanError, SolverFallback, WatchdogStall
from service.scan.intake import Freshness
from service.scan.kpi import NoPerformance, Performance
from service.scan.limits import LimitBook
from service.scan.modes import Mode, ModeArbiter
from service.scan.operations import Operations, Reply
from service.scan.proposal import proposal
from service.scan.readings import Readings
from service.scan.requests import Role, parse_op
from service.scan.retained import RetainedSupervisor, fingerprint, restore, retained_state
from service.scan.setpoints import SetpointSchedule
from service.scan.status import ScanStatus
from service.scan.stream import Accepted, SampleStream
from service.scan.takeout import TakeOut


@dataclass
class ScanOutcome:
    """What the host publishes after a scan."""

    command: dict[str, float] | None  # None: nothing safe to publish (never happens after the first good scan)
    events: list[Any]  # service.scan.events models
    result: ScanResult | None  # the core's scan, None when it did not run (no valid sample)
    measurement: Measurement | None
    retain: bool  # retained state changed: write it
    proposal: Proposal | None = None  # commissioning: what it would command (command is then None)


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
        self.outputs, self.inputs = model.output_names, model.input_names
        self.limits = LimitBook(config.limits, config.controller, self.outputs, self.inputs)
        self.core = build_core(config, model, self.limits)
        self.counters = Counters()
        self.ranges = measurement_ranges(config, model)
        self.readings = Readings(config, model, self.limits, self.ranges, self.counters.rejected)
        self.push_limits()
        self.fingerprint = fingerprint(config, model)
        self.setpoints = np.array([config.setpoints.get(n, y0) for n, y0 in zip(self.outputs, model.y0, strict=True)])
        self.modes = ModeArbiter(config.fallback, config.start_mode)
        self.manual_outputs = self.core.clip_command(model.u0.copy())
        self.last_command = self.core.clip_command(model.u0.copy())
        self.has_command = False  # nothing published yet: a restart with no good sample publishes nothing
        self.stream = SampleStream(config.plant_id, self.outputs, self.ranges, config.period_s, config.max_seq_step,
                                   self.counters.rejected, self.readings.critical)
        self.schedule = SetpointSchedule(self.outputs, config.period_s, config.controller.prediction_horizon)
        ftcs = self.core.ftcs
        locations = [*ftcs.compensation, *ftcs.innovation_offset] if ftcs is not None else []
        bounded = list(ftcs.config.compensation_bounds) if ftcs is not None else []
        self.alarms = AlarmBook(config.alarms, alarm_ids({"location": locations, "bounded_location": bounded,
                                                           "variable": [*self.outputs, *self.inputs],
                                                           "mv": list(self.inputs),
                                                           "disturbance": list(model.disturbance_names),
                                                           "constraint": self.core.ranked_constraints()}))
        # Watchdog events the host reports from its clock thread while a scan holds the lock
        # (deque: append and popleft are atomic); the alarm book takes them at the end of a scan.
        self._watchdog_reports: deque[WatchdogStall] = deque()
        self.last_measured: np.ndarray | None = None  # the last compensated outputs (a CV back in starts there)
        # The commands published, oldest first, in the scans the core waited through (no sample, not yet
        # held for): a lost sample's catch-up, or a fallback's entry, holds with what was actually applied.
        self._waited: list[np.ndarray] = []
        self._undelivered: list[Any] = []  # events made between scans (a raising scan's alarms, a takeover's)
        self.last_readback: np.ndarray | None = None  # the newest sample's read-backs (None: none usable)
        self.operations = Operations(self)
        self.kpi = Performance(config.kpi, model, self.core, config.period_s) if config.kpi.enabled \
            else NoPerformance()
        self.take_out = TakeOut(self)

    @property
    def mode(self) -> Mode:
        return self.modes.mode

    @property
    def last_seq(self) -> int:
        return self.stream.last_seq

    @property
    def last_t_s(self) -> float:
        return self.stream.last_t_s

    # -- the scan -----------------------------------------------------------------------------

    def scan(self, samples: list[bytes | Measurement], window: Freshness | None = None,
             answered: int = 0) -> ScanOutcome:
        """One scan over the samples (raw payloads, or samples already admitted) that arrived since the
        last one; `window`: the wall-time freshness window (None: not checked); `answered`: how many of
        the first samples another commander already answered (a standby's takeover: each is planned as
        its primary did).

        A scan that raises (a defect: the host reports a `scan_error` and holds the command) raises
        the `scan_error` alarm first, so the status shows it at once even if every scan raises; its
        `alarm_changed` events go out with the next scan that completes."""
        try:
            out = self._scan(samples, window, answered)
        except Exception as err:
            ev = ScanError(t_s=self.last_t_s, scan=self.counters.scans, reason=clip(f"{type(err).__name__}: {err}"),
                           command="held (not republished)")
            self._undelivered += self._alarm_scan([ev], None, self.last_t_s, self.counters.scans)
            raise
        if self._undelivered:
            out.events[:0], self._undelivered = self._undelivered, []
            out.retain = True
        return out

    def _scan(self, samples: list[bytes | Measurement], window: Freshness | None, answered: int) -> ScanOutcome:
        c = self.counters
        c.scans += 1
        scan_no = c.scans
        # 1. validate input
        accepted = self.stream.accept(samples, window, stalled=self.modes.bad_scans > 0, silent=self.modes.silent)
        msg = accepted[-1].sample if accepted else None
        c.valid_samples += len(accepted)
        c.late_samples += msg is None
        t_s = self.last_t_s
        if self.limits.step():  # limits ramp toward their targets once per scan, in every mode
            self.push_limits()
        # 2. the mode transitions of data health
        transition = self.modes.observe(msg is not None, self.has_command, t_s, scan_no)
        events = list(transition.events)
        if transition.entered:
            self._catch_up()  # the silent scans the core waited through: time passed
        if transition.left:
            self.core.start_settling()
        # 3–5. compensate → estimate → optimise, once per sample; or hold, ramp, or the operator's outputs
        result, beyond = None, []
        if msg is not None and self.mode != "fallback":
            result, stepped, beyond = self._step(accepted, answered, scan_no)
            events += stepped
            command = result.u
        elif self.mode == "fallback" and (self.has_command or msg is None):
            # In fallback: never compute from stale data; hold or ramp, the predictor runs open loop.
            command = self.modes.fallback_command(self.last_command, self.inputs)
            self.core.hold(command)
        else:
            # No sample this scan (or none published yet): hold the command, or in manual publish the
            # operator's outputs (operator control needs no measurement). The core waits for the sample (a
            # late one is caught up next scan; a lost one is held for when the next sample shows the gap).
            command = self.manual_outputs.copy() if self.mode == "manual" and self.has_command \
                else self.last_command.copy()
        # 6. guard: never publish NaN or a value outside the limits
        if not np.all(np.isfinite(command)):
            events.append(CommandRejected(t_s=t_s, scan=scan_no, reason="non-finite command"))
            command = self.last_command.copy()
        proposed = None
        if self.mode == "commissioning":  # nothing to the plant: the proposal; the plant's inputs (read-backs)
            # stand for the last command (a lost sample holds them, auto and manual start from them)
            back = self.last_readback
            proposed = None if result is None else proposal(self.core, result, msg, back, self.setpoints)
            if result is not None and back is not None:
                self.last_command, self.manual_outputs = back.copy(), back.copy()
            cmd = None
        else:
            cmd = self._publish(self.core.clip_command(command), msg is not None, result is not None)
        events += [e for e in (self.take_out.beyond_bound(ev, t_s, scan_no) for ev in beyond) if e is not None]
        events += self.kpi.scan(result, len(accepted), self.mode, self.setpoints, self.last_command, self.limits,
                                t_s, scan_no)  # KPIs and the model-quality watch (docs/kpi.md)
        self.kpi.note(events)
        alarm_events = self._alarm_scan(events, result, t_s, scan_no)
        retain = bool(alarm_events) or any(e.kind in RETAINED_KINDS for e in events)
        return ScanOutcome(cmd, events + alarm_events, result, msg, retain, proposed)

    def _step(self, accepted: list[Accepted], answered: int, scan: int) -> tuple[ScanResult, list[Any], list[Any]]:
        """The core once per sample, in order: the core steps with the plant's samples, not with the scans.
        Only the newest sample's move is published, so only it is planned: after an older one the plant held
        its read-back, else the command published while the core waited for it (or the last one); a move
        planned on it would be a move the plant never saw (two rate limits at once). The first `answered`
        samples were answered by another commander: each is planned as it was. A lost sample is a step with
        the command held."""
        manual = self.manual_outputs if self.mode == "manual" else None
        waited, self._waited = self._waited, []
        events: list[Any] = []
        beyond: list[Any] = []  # compensation_beyond_bound events (`take_out.beyond_bound`, after the command)
        newest = len(accepted) - 1
        result = None
        proposing = self.mode == "commissioning"
        for i, (sample, lost) in enumerate(accepted):
            for _ in range(lost):  # each with the command published while the core waited for it
                self.core.hold(waited.pop(0) if waited else self.last_command)
            reading = self.readings.read(sample, sample.t_s, scan)
            events += reading.events
            if i == newest:
                events += self.take_out.readback(reading.applied, sample.t_s, scan)
            if self.readings.health.changed_controller:
                self.push_limits()
            in_force = None
            if i < newest:
                guess = waited.pop(0) if waited else self.last_command
                after = self.readings.readback(accepted[i + 1].sample) if accepted[i + 1].lost == 0 else None
                in_force = after if after is not None else None if i < answered else guess
            # Commissioning: the plant keeps its own inputs; without a read-back, the last one it sent.
            applied = self.last_command if proposing and reading.applied is None else reading.applied
            known = Known(reading.v, self.schedule.apply(self.setpoints, sample.t_s), reading.forecast)
            result = self.core.scan(reading.y, self.setpoints, sample.t_s, manual, applied_u=applied,
                                    input_in_force=in_force, known=known, propose=proposing)
            self.last_readback = reading.applied
            events += self._core_events(result, sample.t_s, scan, beyond)
            self.last_measured = result.y_compensated
        assert result is not None
        return result, events, beyond

    def _core_events(self, result: ScanResult, t_s: float, scan: int, beyond: list[Any]) -> list[Any]:
        """The events of one core step, with the service's scan count (the FTCS counts its own updates)."""
        c = self.counters
        events: list[Any] = []
        if result.mpc is not None and result.mpc.status is MpcStatus.FALLBACK:
            c.solver_fallbacks += 1
            events.append(SolverFallback(t_s=t_s, scan=scan, solver_status=result.mpc.solver_status))
        for ev in result.events:
            c.fdt_alarms += ev.kind == "fdt_alarm"
            c.fct_rejections += ev.kind == "fct_rejected"
            events.append(ev.model_copy(update={"scan": scan}))
            if ev.kind == "compensation_beyond_bound":
                beyond.append(ev)
            if ev.kind == "estimator_diverged" and ev.action == "hold":
                # The guard holds (service.core.controller): manual, the core walking to the held command at
                # the rate limit, so that only an operator's set_mode (auto re-arms the guard) ends it.
                events.append(self.modes.guard_hold(t_s, scan))
        return events

    def _publish(self, command: np.ndarray, sampled: bool, stepped: bool) -> dict[str, float] | None:
        """The command that goes out (None: nothing published yet and no sample to answer)."""
        if not (self.has_command or sampled):
            return None
        self.last_command = command
        self.has_command = True
        if self.core.holding is not None:  # the guard's walk: the manual outputs are where it has got to,
            self.manual_outputs = command.copy()  # so a restart or a takeover resumes there, not at its end
        if not stepped and self.mode != "fallback":  # the core did not step this scan
            if self.modes.silent:  # silent for a fallback's worth (manual): open loop
                self._catch_up()
                self.core.hold(command)
            else:
                self._waited.append(command.copy())
        return dict(zip(self.inputs, map(float, command), strict=True))

    def _alarm_scan(self, events: list[Any], result: ScanResult | None, t_s: float, scan: int) -> list[Any]:
        """The scan's events (and the watchdog reports since the last scan) through the alarm book."""
        reported = [self._watchdog_reports.popleft() for _ in range(len(self._watchdog_reports))]
        solved = result is not None and result.mpc is not None and result.mpc.status is not MpcStatus.FALLBACK
        changed = self.alarms.update([*reported, *events], self.mode, t_s, scan)
        return changed + self.alarms.end_scan(self.config.period_s, solved, t_s, scan)

    def report_watchdog(self, event: WatchdogStall) -> None:
        """The host's watchdog saw this controller's scan stuck: for the alarm book (safe from any
        thread, never blocks; the host logs the event itself)."""
        self._watchdog_reports.append(event)

    def _catch_up(self) -> None:
        """Hold the core for each scan it waited through, with the command published then."""
        for command in self._waited:
            self.core.hold(command)
        self._waited = []

    # -- run-time limits and per-variable control -------------------------------------------------

    def push_limits(self) -> None:
        """Hand the limits in force, the MVs held and the CVs enabled to the core (bound vectors only)."""
        self.core.set_limits(*self.limits.bounds())
        # A CV in the controller: an operator's (set_cv) and its readings' (taken out after bad ones).
        self.core.set_outputs_enabled(self.limits.cv_enabled & np.array(self.readings.health.in_controller))

    def mv_service(self, i: int, in_service: bool) -> bool:
        """MV i out of service (held at its last command) or back in; whether it changed. The operator's
        manual output for it follows the held value, so back in service in manual it starts there."""
        changed = self.limits.set_mv(i, in_service, float(self.last_command[i]))
        if changed and not in_service:
            self.manual_outputs[i] = self.last_command[i]
        return changed

    # -- operator requests ----------------------------------------------------------------------

    def handle_op(self, payload: bytes, role: Role = "operator", requester: str | None = None) -> Reply:
        """Parse and apply one request (the host parses outside its lock: `parse_op`, then `apply_op`)."""
        return self.apply_op(parse_op(payload, role, requester))

    def apply_op(self, parsed: Any) -> Reply:
        """Apply a parsed request (service.scan.operations); (reply, events, retain)."""
        reply = self.operations.apply(parsed)
        self.kpi.note(reply[1])  # an intervention, and an operator move the model-quality watch learns from
        return reply

    # -- a standby's takeover ------------------------------------------------------------------------

    def take_over_cold(self, held: np.ndarray | None, reason: str) -> None:
        """A standby takes over from a state too old to command from (service.availability.standby): as a
        restart, auto resumes through fallback (announced: its event and alarm go out with the scan);
        `held`: the plant's inputs now, when no state was ever followed."""
        if held is not None and not self.has_command:
            self.last_command, self.has_command = self.core.clip_command(held), True
        if self.has_command:
            entered = self.modes.take_over_cold(reason, self.last_t_s, self.counters.scans)
            if entered:
                self.core.start_settling()
                self._undelivered += entered + self.alarms.update(entered, self.mode, self.last_t_s,
                                                                   self.counters.scans)

    # -- status and retained state -------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The scan's part of the status reply (service.scan.status.ScanStatus)."""
        c = self.counters
        ftcs = self.core.ftcs

        def per(names: tuple[str, ...], values: Any, kind: type = float) -> dict[str, Any]:
            return dict(zip(names, map(kind, values), strict=True))

        out = ScanStatus(
            plant_id=self.config.plant_id, mode=self.mode, no_plant_data=self.modes.no_plant_data,
            setpoints=per(self.outputs, self.setpoints), manual_outputs=per(self.inputs, self.manual_outputs),
            last_command=per(self.inputs, self.last_command), ftcs=self.core.ftcs_enabled,
            compensation=ftcs.compensation if ftcs is not None else {},
            # 95 % interval of each compensation in force, and the one still being refined (or None).
            compensation_interval_95=ftcs.compensation_interval_95 if ftcs is not None else {},
            refining=ftcs.refining if ftcs is not None else None,
            scans=c.scans, late_samples=c.late_samples, valid_samples=c.valid_samples, rejected=dict(c.rejected),
            fdt_alarms=c.fdt_alarms, fct_rejections=c.fct_rejections, solver_fallbacks=c.solver_fallbacks,
            last_seq=self.last_seq, plant_time_s=self.last_t_s, alarms=self.alarms.status(),
            alarm_clock_s=self.alarms.clock_s, limits=self.limits.status(),
            cv_enabled=per(self.outputs, self.limits.cv_enabled, bool),
            mv_in_service=per(self.inputs, self.limits.mv_in_service, bool), guard=self.core.guard_status(),
            optimizer=self.core.optimizer_status(),
            readings=self.readings.health.status(), setpoint_changes=self.schedule.status(),
        ).model_dump()
        out["kpi"] = self.kpi.status(out.get("optimizer"))  # the optimizer's objective, once it has one
        return out

    def retained_state(self) -> dict[str, Any]:
        return retained_state(self)

    def restore(self, state: dict[str, Any], source: str = "retained state",
                state_dir: str = "DIR") -> RetainedSupervisor:
        """Restore after a restart (service.scan.retained.restore); raises ValueError naming `source` (the file)
        and the fix, changing nothing, if the state does not fit this configuration."""
        return restore(self, state, source, state_dir)

    def restore_hot(self, state: dict[str, Any], source: str = "replica") -> None:
        """Follow a primary's state (a hot standby): checked as `restore` checks a restart's, but the mode in
        force and the stream position are kept, since the standby holds every sample since that state and
        catches the core up on them (`scan`) before it commands. Raises ValueError, changing nothing."""
        kept = self.restore(state, source)  # raises ValueError (naming the field)
        self.modes.followed(kept.mode)
        self.stream.restart_at(-1 if kept.last_seq is None else kept.last_seq,
                               0.0 if kept.last_t_s is None else kept.last_t_s)
        self._waited = []
        # The FDI predictor's state is the primary's own, not a stale one: no settling (a restart's).
        self.core.settling = 0 if kept.mode == "auto" else self.core.settling


# Events that change what is retained: the state is written durably in their scan.
RETAINED_KINDS = frozenset({"compensation_applied", "compensation_reset", "compensation_withdrawn", "fallback_entered",
                            "fallback_left", "mode_changed", "variable_taken_out"})
