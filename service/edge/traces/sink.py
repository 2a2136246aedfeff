"""`TraceSink`: what the daemon hands its traces to. One `SinkWorker` per configured sink (the
file parts, the live viewer), each with its own thread and bounded queue; `NullSink` when no
[rerun] table is configured."""

from __future__ import annotations

import time
import uuid
from collections.abc import Sequence

from service.config.sections import RerunSettings
from service.edge.traces.file_sink import FilePartProcess
from service.edge.traces.live_sink import live_logger
from service.edge.traces.worker import SinkWorker
from service.scan.trace import ScanTrace, TraceEvent


class TraceSink:
    """Traces and events to Rerun, off the scan path: each configured sink (file, live) has a
    thread and a bounded queue of `settings.queue_max`. `submit`/`event` never block; a full
    queue drops its oldest item. `dropped` totals the items the sinks did not log (full queue,
    or a sink that failed to start), `errors` their set-up or logging failures (the service
    keeps running without a failed sink)."""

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
        self.workers: list[SinkWorker] = []
        if settings.file is not None:
            self.workers.append(
                SinkWorker("file", lambda: FilePartProcess(settings, self.recording_id, names), settings.queue_max)
            )
        if settings.connect_grpc or settings.serve_web:
            self.workers.append(
                SinkWorker("live", lambda: live_logger(settings, self.recording_id, names), settings.queue_max)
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
