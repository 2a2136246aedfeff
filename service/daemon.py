"""The control service: the 1 s scan loop over Zenoh (`apc serve`).

The scan thread only computes: it drains the measurement inbox (filled by Zenoh's
callback thread), runs `Supervisor.scan`, puts the command (Zenoh put with
congestion control "drop" never blocks) and hands events, retained state and
traces to bounded queues. A writer thread appends events to the log and fsyncs
before it publishes them, and writes the retained state; the trace sink has its
own thread. Operator queries are answered on Zenoh's threads under a lock shared
with the scan, so a request is applied between scans, never in the middle of one.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from service import model as model_io
from service.bus import Bus, BusError, add_zenoh_arguments, zenoh_settings_from_args
from service.config import ConfigError, ServiceConfig, load_config
from service.runtime.clock import ScanClock
from service.runtime.eventlog import EventLog
from service.runtime.retain import RetainedStore
from service.runtime.watchdog import Watchdog
from service.scan_trace import ScanTrace, scan_trace, trace_event
from service.settings import RerunSettings
from service.supervisor import ScanOutcome, Supervisor
from service.traces import make_sink
from service.wire import Command, Keys, Truth, WireError, decode, encode


class StateWriter:
    """Background writer: retained state (latest wins) and events (log + fsync, then publish)."""

    def __init__(self, store: RetainedStore, log: EventLog, publish_event, maxsize: int = 10_000) -> None:
        self.store, self.log, self.publish_event = store, log, publish_event
        # Unbounded, so that no put ever waits (it runs under the scan lock); `maxsize` bounds
        # what state snapshots may queue. Events always go in: while the disk stalls they grow
        # by the few records of each scan, and `errors` reports the failing writes.
        self._queue: queue.Queue = queue.Queue()
        self._maxsize = maxsize
        self.dropped_states = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="apc-writer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, state: dict[str, Any] | None, events: list[dict[str, Any]]) -> None:
        """Never blocks: with `maxsize` items waiting the state snapshot is dropped (a later one
        follows), never events."""
        if self._queue.qsize() >= self._maxsize:
            self.dropped_states += 1
            if not events:
                return
            state = None
        self._queue.put_nowait((state, events))

    def _run(self) -> None:
        stopping = False
        while not stopping:
            batch = [self._queue.get()]
            while len(batch) < 1000:  # group commit: one fsync for everything that is waiting
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            stopping = None in batch
            items = [item for item in batch if item is not None]
            states = [state for state, _ in items if state is not None]
            events = [ev for _, evs in items for ev in evs]
            try:
                # State first: a compensation the log reports is then always back after a restart.
                if states:
                    self.store.save(states[-1])
                for rec in self.log.append(events):
                    self.publish_event(rec)
            except Exception as err:  # a full disk must not kill the loop; it is reported
                self.errors += 1
                print(f"apc: state/event write failed: {err}", file=sys.stderr)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=10)
        self.log.close()


class Daemon:
    def __init__(self, config: ServiceConfig, time_scale: float = 1.0, quiet: bool = False) -> None:
        self.config = config
        self.time_scale = time_scale
        self.quiet = quiet
        self.model = model_io.load(config.model)
        self.sup = Supervisor(config, self.model)
        self.keys = Keys(config.plant_id, config.namespace)
        self.period_wall = config.period_s / time_scale
        self.max_age_s = config.max_sample_age_periods * self.period_wall
        self.store = RetainedStore(config.state_dir)
        retained = self.store.load()
        self.restored = retained is not None
        if retained is not None:
            self.sup.restore(retained)
        self.log = EventLog(config.state_dir, config.eventlog.max_bytes, config.eventlog.keep)
        self.lock = threading.Lock()
        self.clock = ScanClock(self.period_wall)
        self.stop_event = threading.Event()
        self.truth: Truth | None = None
        self.scan_errors = 0

    # -- edges ------------------------------------------------------------------------------

    def _open(self) -> None:
        self.bus = Bus(self.config.zenoh)
        self.meas_inbox = self.bus.subscribe(self.keys.meas, maxlen=64)
        self.truth_inbox = self.bus.subscribe(self.keys.truth, maxlen=64)
        self.cmd_pub = self.bus.publisher(self.keys.cmd)
        self.events_pub = self.bus.publisher(self.keys.events)
        self.writer = StateWriter(self.store, self.log, lambda rec: self.events_pub.put(json.dumps(rec).encode()))
        self.writer.start()
        self.bus.queryable(self.keys.status, self._on_status)
        self.bus.queryable(self.keys.ops, self._on_ops)
        self.bus.token(self.keys.apc_alive)
        hypotheses = tuple(self.sup.core.ftcs.compensation) if self.sup.core.ftcs is not None else ()
        self.sink = make_sink(self.config.rerun, self.model.output_names, self.model.input_names, hypotheses)
        self.sink.start()
        self.watchdog = Watchdog(self.config.watchdog_periods * self.period_wall, self._on_stall)
        self.watchdog.start()

    def _on_stall(self, stuck_s: float) -> None:
        ev = self.sup.event("watchdog", self.sup.last_t_s, self.sup.counters.scans, "ERROR",
                             reason=f"scan stuck for {stuck_s:.3f} s")
        self.writer.submit(None, [ev])

    def _on_status(self, _payload: bytes) -> bytes:
        with self.lock:
            status = self.sup.status()
            status |= self.clock.stats.as_dict()
            status |= {"watchdog_stalls": self.watchdog.stalls, "restored": self.restored,
                       "meas_dropped": self.meas_inbox.dropped, "trace_dropped": self.sink.dropped,
                       "writer_errors": self.writer.errors, "scan_errors": self.scan_errors,
                       "period_s": self.config.period_s, "time_scale": self.time_scale}
        return json.dumps(status).encode()

    def _on_ops(self, payload: bytes) -> bytes:
        with self.lock:
            reply, events, retain = self.sup.handle_op(payload)
            self.writer.submit(self.sup.retained_state() if retain else None, events)
        for ev in events:
            self.sink.event(trace_event(ev, self.sup.counters.scans, self.sup.last_t_s))
        return json.dumps(reply).encode()

    # -- the loop ----------------------------------------------------------------------------

    def run(self, max_scans: int | None = None) -> int:
        self._open()
        try:
            if self.restored:
                ev = self.sup.event("restarted", self.sup.last_t_s, 0, "INFO", mode=self.sup.mode,
                                     compensation=self.sup.status()["compensation"])
                self.writer.submit(None, [ev])
            while not self.stop_event.is_set() and (max_scans is None or self.sup.counters.scans < max_scans):
                jitter_ms = self.clock.wait_next()
                started = time.monotonic()
                try:
                    self._scan(jitter_ms)
                except Exception as err:  # a defect must not stop the runtime: report, hold, go on
                    self.scan_errors += 1
                    ev = self.sup.event("scan_error", self.sup.last_t_s, self.sup.counters.scans, "ERROR",
                                        reason=f"{type(err).__name__}: {err}", command="held (not republished)")
                    self.writer.submit(None, [ev])
                self.watchdog.kick()
                self.clock.scan_done(started, jitter_ms)
        finally:
            self.close()
        return 0

    def _scan(self, jitter_ms: float) -> None:
        payloads = self.meas_inbox.drain()
        truths = self.truth_inbox.drain()
        with self.lock:
            out = self.sup.scan(payloads, time.time(), self.max_age_s)
            if out.command is not None:  # answers the sample it was computed from, or the last one
                seq, t_s = (out.measurement.seq, out.measurement.t_s) if out.measurement is not None \
                    else (max(self.sup.last_seq, 0), self.sup.last_t_s)
                self.cmd_pub.put(encode(Command(plant_id=self.config.plant_id, seq=seq, t_s=t_s,
                                                values=out.command, source="apc")))
            periodic = self.sup.counters.scans % self.config.retain_every_scans == 0
            state = self.sup.retained_state() if (out.retain or periodic) else None
            if state is not None or out.events:
                self.writer.submit(state, out.events)
            trace = self._trace(out, truths, jitter_ms)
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
        measured = None if out.measurement is None else np.array([out.measurement.values[n] for n in names])
        sup = self.sup
        return scan_trace(sup.core, out.result, scan=sup.counters.scans, t_s=sup.last_t_s, measured=measured,
                          truth=truth, setpoint=sup.setpoints, command=sup.last_command, mode=sup.mode,
                          scan_ms=self.clock.stats.last_scan_ms, jitter_ms=jitter_ms,
                          overruns=self.clock.stats.overruns)

    def close(self) -> None:
        with self.lock:
            state = self.sup.retained_state()
        if hasattr(self, "writer"):
            self.writer.submit(state, [])
            self.watchdog.stop()
            self.sink.close()
            self.writer.close()
            self.bus.close()
        if not self.quiet:
            s = self.clock.stats.as_dict() | {k: v for k, v in self.sup.status().items()
                                                if k in ("late_samples", "rejected", "mode")}
            print("apc serve: " + " ".join(f"{k}={v}" for k, v in s.items()), flush=True)


# -- CLI ---------------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="service TOML config (default: built-in CSTH with the "
                        "shipped model)")
    parser.add_argument("--time-scale", type=float, default=1.0, help="run S times faster than real time (tests)")
    parser.add_argument("--state-dir", type=Path, help="retained state and event log directory "
                        "(also APC_STATE_DIR)")
    parser.add_argument("--id", dest="plant_id", help="plant id: keys plant/<id>/..., apc/<id>/...")
    add_zenoh_arguments(parser)
    parser.add_argument("--rrd", type=Path, help="also write the operator traces to this Rerun file")
    parser.add_argument("--max-scans", type=int, help="stop after this many scans (tests, demos)")
    parser.add_argument("--quiet", action="store_true", help="no summary line on exit")
    parser.add_argument("--check", action="store_true", help="validate config and model, print them, exit")


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    cfg = load_config(args.config)
    updates: dict[str, Any] = {}
    if args.state_dir is not None:
        updates["state_dir"] = args.state_dir
    if args.plant_id is not None:
        updates["plant_id"] = args.plant_id
    updates["zenoh"] = zenoh_settings_from_args(args, cfg.zenoh)
    if args.rrd is not None:
        updates["rerun"] = (cfg.rerun or RerunSettings()).with_file(args.rrd)  # "also": other sinks stay
    Keys(updates.get("plant_id", cfg.plant_id))  # raises ValueError naming plant_id if unusable
    return cfg.model_copy(update=updates)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
        if args.check:
            model_io.load(cfg.model)
            shown = json.loads(cfg.model_dump_json(exclude={"zenoh"})) | {"zenoh": cfg.zenoh.effective()}
            print(json.dumps(shown, indent=1))
            return 0
        daemon = Daemon(cfg, args.time_scale, args.quiet)
    except (ConfigError, model_io.ModelFileError, ValueError) as err:
        print(f"apc serve: {err}", file=sys.stderr)
        return 2

    def stop(_sig: int, _frame: Any) -> None:
        daemon.stop_event.set()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        return daemon.run(args.max_scans)
    except BusError as err:
        print(f"apc serve: {err}", file=sys.stderr)
        return 2
