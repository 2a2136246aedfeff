"""The Rerun adapter: the only service module that imports rerun (dashboards/ aside).

The scan loop hands one `ScanTrace` per scan, and `TraceEvent`s, to a `TraceSink`; `submit`
and `event` only append to a bounded queue (drop-oldest, counted) and return. A background
thread owns every Rerun call: it sets up the sinks (an .rrd file rolled over by size, a gRPC
connection to a running viewer, a served web viewer), sends the operator blueprint, logs the
static styling once, then drains the queue. A viewer that is not there therefore never
reaches the scan. `write_recording` is the lock-step form (no thread) for the simulator; both
go through `_Logger`, the one piece of code that maps traces onto the entity layout of
`dashboards.operator`.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import re
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr

from dashboards.operator import (
    EVENTS,
    HEALTH,
    MODE,
    PLANT_TIMELINE,
    SCAN_TIMELINE,
    compensation_path,
    glr_path,
    health_path,
    innovation_path,
    input_path,
    operator_blueprint,
    output_path,
    prediction_path,
)
from service.identification.validation import ValidationCurves
from service.settings import RerunSettings

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScanTrace:
    """What one scan shows the operator; plain numbers and arrays in absolute engineering units.
    Arrays are ordered as `output_names` / `input_names`; None means "not available this scan"
    (nothing is logged, so the plot has no point there)."""

    scan: int
    t_s: float
    output_names: tuple[str, ...]
    input_names: tuple[str, ...]
    measured: np.ndarray | None
    compensated: np.ndarray | None
    truth: np.ndarray | None
    setpoint: np.ndarray
    reference: np.ndarray | None
    command: np.ndarray
    input_true: np.ndarray
    predicted: np.ndarray | None  # (p, r): ŷ(k+j|k), j = 1..p
    innovation: np.ndarray | None
    fdt_stat: float | None
    fdt_threshold: float | None
    fct_sum: float | None
    fct_threshold: float | None
    glr: dict[str, float] | None
    compensation: dict[str, float]
    scan_ms: float
    jitter_ms: float
    overruns: int
    mode: str


@dataclass(frozen=True)
class TraceEvent:
    """One line of the operator/diagnostic text log. level: INFO | WARN | ERROR | DEBUG."""

    scan: int
    t_s: float
    level: str
    text: str


def served_grpc_url(settings: RerunSettings, host: str = "127.0.0.1") -> str:
    """The gRPC proxy URL of the server `serve_web` starts."""
    return f"rerun+http://{host}:{settings.grpc_port}/proxy"


def web_viewer_url(settings: RerunSettings, host: str = "127.0.0.1") -> str:
    """The page an operator opens: the served web viewer, pointed at the served gRPC proxy."""
    return f"http://{host}:{settings.web_port}/?url={quote(served_grpc_url(settings, host), safe='')}"


_LEVELS = {
    "DEBUG": rr.TextLogLevel.DEBUG,
    "INFO": rr.TextLogLevel.INFO,
    "WARN": rr.TextLogLevel.WARN,
    "ERROR": rr.TextLogLevel.ERROR,
}
# role -> (drawn as, colour). Raw samples as dots, so the compensated line drawn over them
# shows the bias removed.
_OUTPUT_STYLE = {
    "measured": ("points", [150, 150, 150]),
    "compensated": ("line", [31, 119, 180]),
    "truth": ("line", [44, 160, 44]),
    "setpoint": ("line", [20, 20, 20]),
    "reference": ("line", [148, 103, 189]),
}
_INPUT_STYLE = {"command": ("line", [31, 119, 180]), "true": ("line", [255, 127, 14])}
_FILE_FLUSH_BACKSTOP_S = 600.0
_STAT = [31, 119, 180]
_THRESHOLD = [214, 39, 40]
_PALETTE = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75]]


def _series(kind: str, color: list[int], name: str) -> rr.SeriesLines | rr.SeriesPoints:
    if kind == "points":
        return rr.SeriesPoints(colors=color, names=[name], marker_sizes=2.0)
    return rr.SeriesLines(colors=color, names=[name], widths=1.5)


class _Logger:
    """Maps traces and events onto one RecordingStream. `begin` (after the stream's sinks are
    set) sends the blueprint and the static styling; `scan`/`event` log at the item's time on
    both timelines. Not thread-safe: one thread per logger (Rerun's time cursor is per thread)."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        output_names: Sequence[str],
        input_names: Sequence[str],
        hypotheses: Sequence[str],
    ) -> None:
        self.rec = rec
        self.output_names = tuple(output_names)
        self.input_names = tuple(input_names)
        self.hypotheses = tuple(hypotheses)
        self._horizon: int | None = None
        self._mode: str | None = None
        self._styled: set[str] = set()

    def begin(self) -> None:
        rec = self.rec
        # Sent after the sinks are set up: a served web viewer ignores a blueprint given only
        # as the stream's default.
        rec.send_blueprint(
            operator_blueprint(self.output_names, self.input_names, self.hypotheses),
            make_active=True,
            make_default=True,
        )
        for name in self.output_names:
            for role, (kind, color) in _OUTPUT_STYLE.items():
                rec.log(output_path(name, role), _series(kind, color, f"{name} {role}"), static=True)
            rec.log(innovation_path(name), rr.SeriesLines(names=[f"{name} innovation"]), static=True)
        for name in self.input_names:
            for role, (kind, color) in _INPUT_STYLE.items():
                rec.log(input_path(name, role), _series(kind, color, f"{name} {role}"), static=True)
        for group, value in (("fdt", "stat"), ("fct", "sum")):
            rec.log(f"fdi/{group}/{value}", rr.SeriesLines(colors=_STAT, names=[value]), static=True)
            rec.log(f"fdi/{group}/threshold", rr.SeriesLines(colors=_THRESHOLD, names=["threshold"]), static=True)
        for i, loc in enumerate(self.hypotheses):
            self._style_location(loc, i)
        for i, h in enumerate(HEALTH):
            rec.log(health_path(h), rr.SeriesLines(colors=_PALETTE[i], names=[h]), static=True)

    def _style_location(self, loc: str, i: int) -> None:
        # Locations not declared up front (a trace's own keys) are styled when first seen.
        if loc in self._styled:
            return
        self._styled.add(loc)
        color = _PALETTE[i % len(_PALETTE)]
        self.rec.log(glr_path(loc), rr.SeriesPoints(colors=color, names=[loc], marker_sizes=4.0), static=True)
        if not loc.startswith("disturbance:"):
            self.rec.log(compensation_path(loc), rr.SeriesLines(colors=color, names=[loc]), static=True)

    def _style_horizon(self, p: int) -> None:
        if p == self._horizon:
            return
        self._horizon = p
        for name in self.output_names:
            # Near predictions dark, far ones light: the fan reads as "where it is heading".
            shade = np.linspace(40, 210, p).astype(int) if p > 1 else np.array([40])
            colors = np.stack([shade, shade, np.full(p, 230)], axis=1)
            names = [f"{name} ŷ(k+{j}|k)" for j in range(1, p + 1)]
            self.rec.log(prediction_path(name), rr.SeriesLines(colors=colors, names=names), static=True)

    def _at(self, scan: int, t_s: float) -> None:
        self.rec.set_time(SCAN_TIMELINE, sequence=scan)
        self.rec.set_time(PLANT_TIMELINE, duration=t_s)

    def _vector(self, names: Sequence[str], values: np.ndarray | None, path_of, role: str) -> None:
        if values is None:
            return
        values = np.asarray(values, dtype=float).reshape(-1)
        if values.size != len(names):
            raise ValueError(f"{role}: {values.size} values for {len(names)} signals")
        for name, v in zip(names, values, strict=True):
            self.rec.log(path_of(name, role), rr.Scalars(float(v)))

    def scan(self, tr: ScanTrace) -> None:
        rec = self.rec
        self._at(tr.scan, tr.t_s)
        for role, values in (
            ("measured", tr.measured),
            ("compensated", tr.compensated),
            ("truth", tr.truth),
            ("setpoint", tr.setpoint),
            ("reference", tr.reference),
        ):
            self._vector(self.output_names, values, output_path, role)
        self._vector(self.input_names, tr.command, input_path, "command")
        self._vector(self.input_names, tr.input_true, input_path, "true")
        self._vector(self.output_names, tr.innovation, lambda name, _: innovation_path(name), "innovation")
        if tr.predicted is not None:
            pred = np.asarray(tr.predicted, dtype=float)
            if pred.ndim != 2 or pred.shape[1] != len(self.output_names):
                raise ValueError(f"predicted: shape {pred.shape} is not (p, {len(self.output_names)})")
            self._style_horizon(pred.shape[0])
            for i, name in enumerate(self.output_names):
                rec.log(prediction_path(name), rr.Scalars(pred[:, i]))
        for path, value in (
            ("fdi/fdt/stat", tr.fdt_stat),
            ("fdi/fdt/threshold", tr.fdt_threshold),
            ("fdi/fct/sum", tr.fct_sum),
            ("fdi/fct/threshold", tr.fct_threshold),
        ):
            if value is not None:
                rec.log(path, rr.Scalars(float(value)))
        for loc, value in (tr.glr or {}).items():
            self._style_location(loc, len(self._styled))
            rec.log(glr_path(loc), rr.Scalars(float(value)))
        for loc, value in tr.compensation.items():
            self._style_location(loc, len(self._styled))
            rec.log(compensation_path(loc), rr.Scalars(float(value)))
        for h, value in zip(HEALTH, (tr.scan_ms, tr.jitter_ms, tr.overruns), strict=True):
            rec.log(health_path(h), rr.Scalars(float(value)))
        if tr.mode != self._mode:
            self._mode = tr.mode
            rec.log(MODE, rr.TextLog(f"mode: {tr.mode}", level=rr.TextLogLevel.INFO))

    def event(self, ev: TraceEvent) -> None:
        self._at(ev.scan, ev.t_s)
        self.rec.log(EVENTS, rr.TextLog(ev.text, level=_LEVELS.get(ev.level.upper(), ev.level)))

    def close(self, timeout_s: float) -> None:
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as exc:  # a viewer that never answered: what it did not get is lost
            _log.warning("rerun flush incomplete: %s", exc)
        self.rec.disconnect()


def write_recording(
    path: str | Path,
    traces: Iterable[ScanTrace],
    events: Iterable[TraceEvent],
    output_names: Sequence[str],
    input_names: Sequence[str],
    hypotheses: Sequence[str] = (),
    *,
    application_id: str = "apc",
    recording_id: str | None = None,
) -> Path:
    """Lock-step form: write traces and events to one .rrd (with the operator blueprint), no
    thread. Returns the path."""
    path = Path(path)
    rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
    rec.save(path)
    logger = _Logger(rec, output_names, input_names, hypotheses)
    logger.begin()
    for tr in traces:
        logger.scan(tr)
    for ev in events:
        logger.event(ev)
    logger.close(timeout_s=60.0)
    return path


class _RollingFile:
    """The file sink: numbered parts beside `settings.file`, a new part (with its own blueprint
    and styling, so each part opens on its own) once the current one reaches file_max_bytes."""

    def __init__(self, settings: RerunSettings, recording_id: str, names: tuple, single_part: bool = False) -> None:
        assert settings.file is not None
        self.single_part = single_part
        self._s = settings
        self._rid = recording_id
        self._names = names
        self._logger: _Logger | None = None
        self.path: Path = settings.file
        self._open(self._next_index() if settings.file_max_bytes else None)

    def _parts(self) -> list[tuple[int, Path]]:
        base = self._s.file
        pattern = re.compile(rf"^{re.escape(base.stem)}\.(\d+){re.escape(base.suffix)}$")
        found = [(int(m.group(1)), p) for p in base.parent.glob("*") if (m := pattern.match(p.name))]
        return sorted(found)

    def _next_index(self) -> int:
        parts = self._parts()
        return parts[-1][0] + 1 if parts else 1

    def _open(self, index: int | None) -> None:
        base = self._s.file
        base.parent.mkdir(parents=True, exist_ok=True)
        self.path = base if index is None else base.with_name(f"{base.stem}.{index:06d}{base.suffix}")
        # Flushed by scan count (below), not by Rerun's clock: the tick is only a backstop.
        rec = rr.RecordingStream(
            self._s.application_id,
            recording_id=self._rid,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=_FILE_FLUSH_BACKSTOP_S),
        )
        rec.save(self.path)
        self._logger = _Logger(rec, *self._names)
        self._logger.begin()
        self._unflushed = 0
        for _, old in self._parts()[: -self._s.keep_files]:
            old.unlink(missing_ok=True)

    @property
    def full(self) -> bool:
        """The current part has reached file_max_bytes (checked after each flush)."""
        limit = self._s.file_max_bytes
        return limit is not None and self._unflushed == 0 and self.path.stat().st_size >= limit

    def scan(self, tr: ScanTrace) -> None:
        self._logger.scan(tr)
        self._unflushed += 1
        if self._unflushed < self._s.file_flush_scans:
            return
        self._logger.rec.flush(timeout_sec=10.0)
        self._unflushed = 0
        # Checked after a flush, so the size is what the file holds: a part ends at most one
        # flush past the limit, wherever the scheduler ran the sink thread.
        if self.single_part:
            return  # the owning process ends with the part (see _FilePartProcess)
        if self.full:
            self._logger.close(timeout_s=10.0)
            self._open(self._next_index())

    def event(self, ev: TraceEvent) -> None:
        self._logger.event(ev)

    def close(self, timeout_s: float) -> None:
        self._logger.close(timeout_s)


def _file_part_main(conn: Connection, settings: RerunSettings, recording_id: str, names: tuple) -> None:
    """Child process: log what arrives on `conn` into one file part; say "full" once it reaches
    file_max_bytes, and end when the parent sends None."""
    part = _RollingFile(settings, recording_id, names, single_part=True)
    told = False
    while (item := conn.recv()) is not None:
        part.scan(item) if isinstance(item, ScanTrace) else part.event(item)
        if not told and part.full:
            conn.send("full")
            told = True
    part.close(10.0)


class _FilePartProcess:
    """The file sink, one child process per file part. Rerun 0.41's SDK keeps native memory for
    every chunk it has written (measured: ≈ 120–280 B per scan of this layout, never returned,
    not even when the stream is dropped); a service that runs for months must not carry that,
    so the memory goes back to the OS with each part's process. Same calls as _RollingFile."""

    def __init__(self, settings: RerunSettings, recording_id: str, names: tuple) -> None:
        self._args = (settings, recording_id, names)
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._start()

    def _start(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process that runs Zenoh threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_file_part_main, args=(child, *self._args), name="rerun-file-part",
                                 daemon=True)
        self._proc.start()
        child.close()

    def _end_part(self, timeout_s: float) -> None:
        with contextlib.suppress(OSError):  # the child may already be gone
            self._conn.send(None)
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()

    def _send(self, item: ScanTrace | TraceEvent) -> None:
        if self._conn.poll() and self._conn.recv() == "full":
            self._end_part(10.0)
            self._start()
        if not self._proc.is_alive():  # died (disk error, killed): a new part, not a dead sink
            self._end_part(0.0)
            self._start()
            raise RuntimeError("file part process had ended; started a new part")
        self._conn.send(item)

    def scan(self, tr: ScanTrace) -> None:
        self._send(tr)

    def event(self, ev: TraceEvent) -> None:
        self._send(ev)

    def close(self, timeout_s: float) -> None:
        self._end_part(timeout_s)


def _live_logger(settings: RerunSettings, recording_id: str, names: tuple) -> _Logger:
    """One stream to the live sinks: a running viewer (connect_grpc) and/or a served gRPC proxy
    with the web viewer in front of it (serve_web)."""
    rec = rr.RecordingStream(settings.application_id, recording_id=recording_id)
    sinks: list = []
    if settings.connect_grpc:
        sinks.append(rr.GrpcSink(settings.connect_grpc))
    if settings.serve_web:
        sinks.append(rr.GrpcServerSink(port=settings.grpc_port, server_memory_limit=settings.server_memory_limit))
    rec.set_sinks(*sinks)
    if settings.serve_web:
        rr.serve_web_viewer(web_port=settings.web_port, open_browser=False, connect_to=served_grpc_url(settings))
    logger = _Logger(rec, *names)
    logger.begin()
    return logger


class _Worker:
    """One sink on its own thread with its own bounded queue, so that a slow or absent one
    (Rerun's set_sinks waits 5 s for a viewer that is not there) holds up no other."""

    def __init__(self, name: str, make: Callable[[], _Logger | _FilePartProcess], queue_max: int) -> None:
        self.name = name
        self._make = make
        self._queue: deque[ScanTrace | TraceEvent] = deque()
        self._max = queue_max
        self._cond = threading.Condition()
        self._stop = False
        self._close_timeout = 5.0
        self._thread = threading.Thread(target=self._run, name=f"rerun-{name}", daemon=True)
        self.ready = threading.Event()
        self.dropped = 0
        self.logged = 0
        self.errors: deque[str] = deque(maxlen=50)  # the latest failures; bounded over months

    def put(self, item: ScanTrace | TraceEvent) -> None:
        with self._cond:
            if len(self._queue) >= self._max:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(item)
            self._cond.notify()

    def pending(self) -> int:
        with self._cond:
            return len(self._queue)

    def _run(self) -> None:
        try:
            target = self._make()
        except Exception as exc:  # a sink that cannot start must not take the service down
            self.errors.append(f"{self.name}: {exc}")
            _log.exception("rerun %s sink failed to start", self.name)
            target = None
        self.ready.set()
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait()
                if not self._queue:
                    break
                batch = list(self._queue)
                self._queue.clear()
            if target is None:
                continue
            for item in batch:
                try:
                    target.scan(item) if isinstance(item, ScanTrace) else target.event(item)
                    self.logged += 1
                except Exception as exc:  # one bad trace must not stop tracing
                    self.errors.append(f"{self.name}: scan {item.scan}: {exc}")
                    _log.exception("rerun %s logging failed at scan %s", self.name, item.scan)
        if target is not None:
            target.close(self._close_timeout)

    def start(self) -> None:
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout_s: float) -> None:
        """Ask the thread to log what is queued, flush and end; `join` waits for that."""
        self._close_timeout = timeout_s
        with self._cond:
            self._stop = True
            self._cond.notify()

    def join(self, timeout_s: float) -> None:
        if self._thread.ident is not None:  # never started: nothing to wait for
            self._thread.join(timeout_s)


class TraceSink:
    """Traces and events to Rerun, off the scan path: each configured sink (file, live) has a
    thread and a bounded queue of `settings.queue_max`. `submit`/`event` never block; a full
    queue drops its oldest item. `dropped` totals the drops over the sinks, `errors` their
    set-up or logging failures (the service keeps running without a failed sink)."""

    def __init__(
        self,
        settings: RerunSettings,
        output_names: Sequence[str],
        input_names: Sequence[str],
        hypotheses: Sequence[str] = (),
    ) -> None:
        self.settings = settings
        self.recording_id = settings.recording_id or str(uuid.uuid4())
        names = (tuple(output_names), tuple(input_names), tuple(hypotheses))
        self.workers: list[_Worker] = []
        if settings.file is not None:
            self.workers.append(
                _Worker("file", lambda: _FilePartProcess(settings, self.recording_id, names), settings.queue_max)
            )
        if settings.connect_grpc or settings.serve_web:
            self.workers.append(
                _Worker("live", lambda: _live_logger(settings, self.recording_id, names), settings.queue_max)
            )

    def start(self) -> None:
        for w in self.workers:
            w.start()

    def submit(self, trace: ScanTrace) -> None:
        for w in self.workers:
            w.put(trace)

    def event(self, ev: TraceEvent) -> None:
        for w in self.workers:
            w.put(ev)

    @property
    def dropped(self) -> int:
        return sum(w.dropped for w in self.workers)

    @property
    def errors(self) -> list[str]:
        return [e for w in self.workers for e in w.errors]

    @property
    def running(self) -> bool:
        return any(w.alive for w in self.workers)

    def pending(self) -> int:
        """The longest queue."""
        return max((w.pending() for w in self.workers), default=0)

    def wait_ready(self, timeout_s: float) -> bool:
        """Until every sink is set up (or failed, see `errors`)."""
        return all(w.ready.wait(timeout_s) for w in self.workers)

    def close(self, timeout_s: float = 5.0) -> None:
        """Log what is queued, flush and stop; returns within `timeout_s`. A sink still busy
        then (a viewer never reached costs Rerun 5 s to set up and 5 s to give up on) ends on
        its own thread; `running` tells."""
        deadline = time.monotonic() + timeout_s
        for w in self.workers:
            w.stop(timeout_s)
        for w in self.workers:
            w.join(max(0.0, deadline - time.monotonic()))


class NullSink:
    """No [rerun] configured: the same calls, nothing done."""

    dropped = 0

    def start(self) -> None:
        pass

    def submit(self, trace: ScanTrace) -> None:
        pass

    def event(self, ev: TraceEvent) -> None:
        pass

    def close(self, timeout_s: float = 5.0) -> None:
        pass


def make_sink(
    settings: RerunSettings | None,
    output_names: Sequence[str],
    input_names: Sequence[str],
    hypotheses: Sequence[str] = (),
) -> TraceSink | NullSink:
    return NullSink() if settings is None else TraceSink(settings, output_names, input_names, hypotheses)


def write_identification_recording(path: str | Path, curves: ValidationCurves, summary_text: str,
                                   application_id: str = "apc-identify") -> Path:
    """An identified model's validation as a recording: per output the held-out data against the
    one-step, multi-step and simulated predictions (timeline "sample"), the residual
    autocorrelation with its ±bound (timeline "lag"), the step responses (timeline "step"), and
    the text summary."""
    path = Path(path)
    rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()))
    rec.save(path)

    def column(entity: str, timeline: str, values: np.ndarray) -> None:
        index = rr.TimeColumn(timeline, sequence=np.arange(len(values)))
        rec.send_columns(entity, indexes=[index], columns=rr.Scalars.columns(scalars=values))

    rec.log("summary", rr.TextDocument(summary_text), static=True)
    series = {"measured": curves.measured, "one_step": curves.one_step,
              f"{curves.multi_steps}_step": curves.multi_step, "simulated": curves.simulated}
    for i, name in enumerate(curves.output_names):
        y = rr.escape_entity_path_part(name)
        for (label, values), color in zip(series.items(), _PALETTE, strict=False):
            rec.log(f"validation/{y}/{label}", rr.SeriesLines(colors=color, names=[f"{name} {label}"]), static=True)
            column(f"validation/{y}/{label}", "sample", values[:, i])
        n_lags = curves.autocorrelation.shape[0]
        column(f"residual_autocorrelation/{y}/value", "lag", curves.autocorrelation[:, i])
        column(f"residual_autocorrelation/{y}/upper_bound", "lag", np.full(n_lags, curves.bound))
        column(f"residual_autocorrelation/{y}/lower_bound", "lag", np.full(n_lags, -curves.bound))
        for j, u_name in enumerate(curves.input_names):
            column(f"step_response/{y}/{rr.escape_entity_path_part(u_name)}", "step", curves.step[:, i, j])
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
    return path
