"""The control service around one controller (`apc serve` with one `--config`): `Controller` and
`Daemon`.

A `Controller` is one plant's controller on a Zenoh session it may share (service.availability.fleet hosts
many): its supervisor, keys, state directory, event log, writer thread and trace sink; the
scheduler (service.runtime.scheduler) owns the clock and calls its `scan` at its deadlines.
`Daemon` is `apc serve` for one controller: its own session and a scheduler with that one task.

A scan only computes: it drains the measurement inbox (Zenoh's callback
thread admits each payload first: size, schema, plant id), runs `Supervisor.scan`,
puts the command (Zenoh put with congestion control "drop" never blocks), hands
events and the retained state to the writer thread (a hand-over that never blocks)
and, with a [rerun] table, traces to the trace sink's bounded queues. The writer writes the
retained state (every scan; fsynced when it changed) and appends events to the log and
fsyncs before it publishes them; the trace sink has its own thread. Operator requests are
size-capped and parsed on Zenoh's threads, applied under a lock shared with the
scan (so between scans, never in the middle of one), and answered once the change
is on disk.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from apc_common import model as model_io
from apc_common.bus import Bus, BusError, Inbox, Scope
from apc_common.clock import ScanClock
from apc_common.errors import clip
from apc_common.model import InnovationsModel
from apc_common.wire import Command, Keys, Truth, WireError, decode, encode
from service.config import ConfigError, ServiceConfig
from service.core.mpc import MpcStatus
from service.core.qpsolvers import SOLVERS
from service.edge.traces import make_sink
from service.runtime.console import console_line
from service.runtime.eventlog import EventLog
from service.runtime.pairing import Pairing, Unpaired
from service.runtime.retain import RetainedStore
from service.runtime.scheduler import Scheduler
from service.runtime.statewriter import StateWriter
from service.scan.events import Restarted, ScanError, WatchdogStall
from service.scan.intake import Freshness, MeasurementInbox
from service.scan.requests import ROLE_RANK, Role, parse_op
from service.scan.status import RuntimeStatus, StatusReply
from service.scan.supervisor import ScanOutcome, Supervisor
from service.scan.trace import ScanTrace, scan_trace, trace_event


def check_first_move(cfg: ServiceConfig, model: InnovationsModel) -> None:
    """One scan at the operating point, on a supervisor of its own (a scan moves the estimator):
    ConfigError when the solver finds no solution there or the move is not finite. `apc serve`
    runs it before it starts a controller, `--check` with the rest: a configuration whose solver
    would fall back on every scan (docs/mpc.md: OSQP with CV limits) does not start."""
    sup = Supervisor(cfg, model)
    result = sup.core.scan(model.y0.copy(), sup.setpoints, 0.0)
    if result.mpc is not None and result.mpc.status is MpcStatus.FALLBACK:
        hint = SOLVERS[cfg.controller.solver].no_solution_hint
        raise ConfigError(f"{cfg.source} [controller]: the solver found no solution at the operating point "
                          f"({result.mpc.solver_status}), so every scan would fall back{f'; {hint}' if hint else ''}")
    if not np.all(np.isfinite(result.u)):
        raise ConfigError(f"{cfg.source} [controller]: the first move is not finite")


class WouldStart(NamedTuple):
    model: InnovationsModel
    sup: Supervisor  # with the retained state restored into it, if there is one
    retained: dict[str, Any] | None
    path: Path  # where the retained state is (or would be)


def would_start(cfg: ServiceConfig) -> WouldStart:
    """What `apc serve` builds for `cfg` before it opens anything (`Controller` starts from it)
    — the model, the first move, the supervisor, the retained state restored into it — with nothing
    opened or written. Raises
    ConfigError or ValueError (a ModelFileError is one) with the reason it would not start."""
    model = model_io.load(cfg.model)
    check_first_move(cfg, model)
    sup = Supervisor(cfg, model)
    path = Path(cfg.state_dir) / "retained.json"
    retained = RetainedStore.read(path)
    if retained is not None:
        sup.restore(retained, str(path), str(cfg.state_dir))
    return WouldStart(model, sup, retained, path)



class Controller:
    """One controller (a `ScanTask` of the scheduler): `attach` declares its keys on a session,
    `scan` runs one scan, `close` retains its state and undeclares what it declared."""

    # How long an operator request waits for its change to be on disk before the reply says it is not.
    DURABLE_WAIT_S = 2.0
    # How long a query waits for the scan lock: a stuck scan must not hold Zenoh's callback threads,
    # which every controller of a fleet shares.
    LOCK_WAIT_S = 1.0

    def __init__(self, config: ServiceConfig, time_scale: float = 1.0, quiet: bool = False,
                 pairing: Callable[[Controller], Pairing] | None = None) -> None:
        """`pairing`: what makes this controller one of a hot-standby pair (service.availability.standby.Pair);
        None: a single controller (`Unpaired`)."""
        self.config = config
        self.name = config.plant_id
        self.time_scale = time_scale
        self.quiet = quiet
        # What --check builds (the model, the first move at the operating point, the supervisor with the
        # retained state restored), before anything is made: a controller that would not start makes nothing.
        self.model, self.sup, retained, _ = would_start(config)
        self.restored = retained is not None
        self.keys = Keys(config.plant_id, config.namespace)
        self.period_wall = config.period_s / time_scale
        self.age_allowance_s = config.max_sample_age_periods * self.period_wall
        self.watchdog_s = config.watchdog_periods * self.period_wall
        self.store = RetainedStore(config.state_dir)
        self.log = EventLog(config.state_dir, config.eventlog.max_bytes, config.eventlog.keep)
        self.lock = threading.Lock()
        self.clock = ScanClock(self.period_wall)
        self.truth: Truth | None = None
        self.scan_errors = 0
        self.watchdog_stalls = 0
        self.max_scans: int | None = None
        self.previous_scan_wall: float | None = None
        self._scan_status = self.sup.status()  # the scan's part of the status, as last built (`_on_status`)
        self.pairing: Pairing = Unpaired(self, config.redundancy.instance) if pairing is None else pairing(self)

    # -- edges ------------------------------------------------------------------------------

    def attach(self, bus: Scope) -> None:
        """Declare this controller's keys on `bus` and start its writer and trace sink."""
        self.bus = bus
        self.meas_inbox = MeasurementInbox(self.config.plant_id, 16, self.sup.outputs, self.sup.ranges,
                                           self.sup.readings.critical)
        self.bus.on_payload(self.keys.meas, self.meas_inbox.push)
        # The ground truth and the trace are for the operator view: none without a trace sink.
        self.traced = self.config.rerun is not None
        self.truth_inbox = self.bus.subscribe(self.keys.truth, maxlen=64) if self.traced else Inbox(1)
        self.cmd_pub = self.bus.publisher(self.keys.cmd)
        self.proposed_pub = self.bus.publisher(self.keys.proposed)  # commissioning: instead of commands
        self.events_pub = self.bus.publisher(self.keys.events)
        self.writer = StateWriter(self.store, self.log, self._publish_event, replicate=self.pairing.replicate)
        self.writer.start()
        # The sink before the queryables: a status or a request may come as soon as they are declared.
        hypotheses = tuple(self.sup.core.ftcs.compensation) if self.sup.core.ftcs is not None else ()
        self.sink = make_sink(self.config.rerun, self.model.output_names, self.model.input_names, hypotheses)
        self.sink.start()
        try:
            self.pairing.attach(bus)
        except BaseException:  # refused (another instance of this name): the writer must not keep it alive
            self.sink.close()
            self.writer.close()
            self.pairing.close()
            self.bus.close()
            raise
        self.bus.token(self.keys.apc_alive)
        if self.restored:
            ev = Restarted(t_s=self.sup.last_t_s, scan=0, mode=self.sup.mode,
                           compensation=self.sup.status()["compensation"])
            self._report(ev)

    def _publish_event(self, rec: dict[str, Any]) -> None:
        """An event on disk (the writer thread): on apc/<id>/events and, unless quiet, its console line."""
        self.events_pub.put(json.dumps(rec).encode())
        line = None if self.quiet else console_line(self.name, rec)
        if line is not None:
            print(line, flush=True)

    def declare_service_keys(self, scope: Scope) -> None:
        """The status and ops queryables (of a pair: the primary's, declared while it is primary)."""
        scope.queryable(self.keys.status, self._on_status)
        # apc/<id>/ops is the operator's key; each role has its own (the router decides who may send on which).
        for key, role in ((self.keys.ops, "operator"), *((self.keys.ops_for(r), r) for r in ROLE_RANK)):
            scope.queryable(key, lambda payload, requester, role=role: self._on_ops(payload, role, requester),
                            with_requester=True)

    def _report(self, ev: Any) -> None:
        """An event of this controller: the numbered log, or (a pair's standby) its own role log."""
        if not self.pairing.numbered:
            self.pairing.role_event(ev)
        else:
            self.writer.submit(None, [ev])

    def on_stall(self, stuck_s: float) -> None:
        """The scheduler's watchdog: this controller's scan has been stuck for `stuck_s`."""
        self.watchdog_stalls += 1
        ev = WatchdogStall(t_s=self.sup.last_t_s, scan=self.sup.counters.scans,
                           reason=f"scan stuck for {stuck_s:.3f} s")
        self.sup.report_watchdog(ev)  # the alarm book takes it at the end of a scan (this must not block)
        self._report(ev)

    def _on_status(self, _payload: bytes) -> bytes:
        """The status reply, served off the scan path: the scan's part, this host's runtime figures and the
        pairing's, one `StatusReply` (service.scan.status), validated, so no field reaches the wire that the
        model lacks. It never waits for the scan (it waited up to LOCK_WAIT_S for the lock on one of Zenoh's
        callback threads, under a flood behind a scan slowed down by it): the scan's part is rebuilt when the
        lock is free, else the last one is served (a scan old at most; a stuck scan changes nothing meanwhile,
        and `watchdog_stalls` tells); an accepted request rebuilds it, so a status read after its reply shows
        the change."""
        if self.lock.acquire(blocking=False):
            try:
                self._scan_status = self.sup.status()
            finally:
                self.lock.release()
        scan = dict(self._scan_status)
        clock = self.clock.stats.as_dict()
        runtime = RuntimeStatus(
            **{k: v for k, v in clock.items() if k != "scans"}, watchdog_stalls=self.watchdog_stalls,
            restored=self.restored, meas_dropped=self.meas_inbox.dropped, trace_dropped=self.sink.dropped,
            writer_errors=self.writer.errors, scan_errors=self.scan_errors, period_s=self.config.period_s,
            time_scale=self.time_scale)
        # Refused on arrival and refused at the scan: one count per reason; scans: the clock's count.
        refused = Counter(scan["rejected"]) + Counter(self.meas_inbox.refused())
        scan |= {"scans": clock["scans"], "rejected": dict(refused)}
        return StatusReply(**scan, **runtime.model_dump(), redundancy=self.pairing.status()).model_dump_json().encode()

    def _on_ops(self, payload: bytes, role: Role = "operator", requester: str | None = None) -> bytes:
        # Size cap, parsing and the role check outside the scan lock.
        parsed = parse_op(payload, role, requester)
        if parsed.request is not None and not self.lock.acquire(timeout=self.LOCK_WAIT_S):
            # Refused unread, like a malformed request: its op_rejected record needs no lock (the writer's).
            parsed = dataclasses.replace(parsed, request=None, error="the scan is stuck; nothing changed")
        if parsed.request is None:  # refused before it could change anything: the scan lock is not needed
            reply, events, _ = self.sup.apply_op(parsed)
            state = None
        else:
            try:
                reply, events, retain = self.sup.apply_op(parsed)
                state = self.sup.retained_state() if retain else None
                self._scan_status = self.sup.status()  # what a status read after the reply shows
            finally:
                self.lock.release()
        # "accepted" means on disk: wait for the fsync of the state and the events (group commit).
        done = threading.Event()
        self.writer.submit(state, events, durable=True, done=done)
        reply["durable"] = done.wait(self.DURABLE_WAIT_S)
        if reply["accepted"]:  # a pair's standby has it before the operator hears "accepted" (or the reply says not)
            reply |= self.pairing.after_accepted()
        for ev in events:
            self.sink.event(trace_event(ev, self.sup.counters.scans, self.sup.last_t_s))
        return json.dumps(reply).encode()

    # -- the loop ----------------------------------------------------------------------------

    def finished(self) -> bool:
        return self.max_scans is not None and self.sup.counters.scans >= self.max_scans

    def scan(self, jitter_ms: float) -> None:
        """One scan. A defect inside it must not stop the runtime: it is reported, the command held."""
        try:
            self._scan(jitter_ms)
        except Exception as err:
            self.scan_errors += 1
            ev = ScanError(t_s=self.sup.last_t_s, scan=self.sup.counters.scans,
                           reason=clip(f"{type(err).__name__}: {err}"), command="held (not republished)")
            self._report(ev)

    def _freshness(self, now_wall: float) -> Freshness:
        previous = self.previous_scan_wall if self.previous_scan_wall is not None else now_wall - self.period_wall
        self.previous_scan_wall = now_wall
        return Freshness.since_previous_scan(previous, now_wall, self.age_allowance_s)

    def _scan(self, jitter_ms: float) -> None:
        samples = self.meas_inbox.drain()
        with self.lock:
            paired = self.pairing.before_scan(samples)  # None: a standby's scan, nothing sent
            if paired is None:
                return
            out = self.sup.scan(paired.samples, self._freshness(time.time()), answered=paired.answered)
            self.sup.kpi.note_overruns(self.clock.stats.overruns)  # scan overruns per KPI window
            if out.command is not None and self.pairing.may_command():
                # answers the sample it was computed from, or the last one
                seq, t_s = (out.measurement.seq, out.measurement.t_s) if out.measurement is not None \
                    else (max(self.sup.last_seq, 0), self.sup.last_t_s)
                self.cmd_pub.put(encode(Command(plant_id=self.config.plant_id, seq=seq, t_s=t_s,
                                                values=out.command, source="apc",
                                                epoch=self.pairing.epoch, instance=self.pairing.instance)))
            if out.proposal is not None and self.pairing.may_command():
                self.proposed_pub.put(encode(out.proposal))
            # The state goes out every scan (so a restart resumes from this scan's command, no
            # bump); fsynced when it changed or every `retain_every_scans`.
            durable = out.retain or self.sup.counters.scans % self.config.retain_every_scans == 0
            self.writer.submit(self.sup.retained_state(), out.events, durable=durable)
            if not self.traced:
                return
            trace = self._trace(out, self.truth_inbox.drain(), jitter_ms)
        self.sink.submit(trace)
        for ev in out.events:
            self.sink.event(trace_event(ev, trace.scan, trace.t_s))

    def _trace(self, out: ScanOutcome, truths: list[bytes], jitter_ms: float) -> ScanTrace:
        for payload in truths:
            try:
                self.truth = decode(Truth, payload)
            except WireError:
                continue
        names = self.model.output_names
        truth = None
        if self.truth is not None and all(n in self.truth.outputs for n in names):
            truth = np.array([self.truth.outputs[n] for n in names])
        measured = None if out.measurement is None else np.array([out.measurement.values.get(n, np.nan) for n in names])
        sup = self.sup
        return scan_trace(sup.core, out.result, scan=sup.counters.scans, t_s=sup.last_t_s, measured=measured,
                          truth=truth, setpoint=sup.setpoints, command=sup.last_command, mode=sup.mode,
                          scan_ms=self.clock.stats.last_scan_ms, jitter_ms=jitter_ms,
                          overruns=self.clock.stats.overruns, limits=sup.limits,
                          alarms=tuple(sup.alarms.rows()), kpi=sup.kpi.summary(),
                          readings=sup.readings.health.status())

    def close(self) -> None:
        with self.lock:
            state = self.sup.retained_state()
        if hasattr(self, "writer"):
            self.writer.submit(state, [])
            self.sink.close()
            self.writer.close()
            self.pairing.close()
            self.bus.close()
        if not self.quiet:
            s = self.clock.stats.as_dict() | {k: v for k, v in self.sup.status().items()
                                                if k in ("late_samples", "rejected", "mode")}
            print("apc serve: " + " ".join(f"{k}={v}" for k, v in s.items()), flush=True)


class Daemon(Controller):
    """`apc serve` with one controller: its own Zenoh session, the scheduler with this one task."""

    def __init__(self, config: ServiceConfig, time_scale: float = 1.0, quiet: bool = False,
                 pairing: Callable[[Controller], Pairing] | None = None) -> None:
        super().__init__(config, time_scale, quiet, pairing)
        self.stop_event = threading.Event()

    def _open(self) -> None:
        self.attach(Bus(self.config.zenoh))

    def run(self, max_scans: int | None = None) -> int:
        self.max_scans = max_scans
        self._open()
        try:
            scheduler = Scheduler(workers=1, replace_after_s=self.period_wall)
            scheduler.add(self)
            scheduler.run(self.stop_event)
        finally:
            self.close()
        return 0


# -- CLI ---------------------------------------------------------------------------------------


def serve_until_stopped(runner: Any, max_scans: int | None) -> int:
    """Run `runner` (a Daemon, or a fleet: `stop_event`, `run(max_scans)`) until SIGINT or SIGTERM
    (a clean stop: state retained, log closed) or `max_scans`; a bus that cannot open exits 2."""

    def stop(_sig: int, _frame: Any) -> None:
        runner.stop_event.set()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        return runner.run(max_scans)
    except BusError as err:
        print(f"apc serve: {err}", file=sys.stderr)
        return 2
