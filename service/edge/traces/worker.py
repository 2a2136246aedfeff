"""One trace sink on its own thread behind its own bounded drop-oldest queue, so that a slow or
absent sink (Rerun's set_sinks waits 5 s for a viewer that is not there) holds up neither the
scan nor any other sink."""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Protocol

from apc_common.dropqueue import DropOldestQueue
from service.scan.trace import ScanTrace, TraceEvent

_log = logging.getLogger(__name__)
TraceItem = ScanTrace | TraceEvent


class Target(Protocol):
    """What a worker drives: a TraceLogger or a FilePartProcess."""

    def scan(self, tr: ScanTrace) -> None: ...
    def event(self, ev: TraceEvent) -> None: ...
    def close(self, timeout_s: float) -> None: ...


class SinkWorker:
    """`put` never blocks (a full queue drops its oldest item). The thread builds the target with
    `make` (a failure is reported in `errors`, and the service goes on without this sink), then
    logs what arrives. Every item put is, in the end, exactly one of: `logged`, `dropped` (the
    queue was full, or the sink never started) or `failed` (logging it raised, see `errors`)."""

    def __init__(self, name: str, make: Callable[[], Target], queue_max: int) -> None:
        self.name = name
        self._make = make
        self._queue: DropOldestQueue[TraceItem] = DropOldestQueue(queue_max)
        self._close_timeout = 5.0
        self._thread = threading.Thread(target=self._run, name=f"rerun-{name}", daemon=True)
        self.ready = threading.Event()
        self.logged = 0
        self.failed = 0
        self._not_started = 0  # items that arrived for a sink that failed to start
        self.errors: deque[str] = deque(maxlen=50)  # the latest failures; bounded over months

    def put(self, item: TraceItem) -> None:
        self._queue.push(item)

    def pending(self) -> int:
        return len(self._queue)

    @property
    def dropped(self) -> int:
        return self._queue.dropped + self._not_started

    def _run(self) -> None:
        try:
            target: Target | None = self._make()
        except Exception as exc:  # a sink that cannot start must not take the service down
            self.errors.append(f"{self.name}: {exc}")
            _log.exception("rerun %s sink failed to start", self.name)
            target = None
        self.ready.set()
        while (batch := self._queue.wait_batch()) is not None:
            if target is None:
                self._not_started += len(batch)
                continue
            for item in batch:
                try:
                    target.scan(item) if isinstance(item, ScanTrace) else target.event(item)
                    self.logged += 1
                except Exception as exc:  # one bad trace must not stop tracing
                    self.failed += 1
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
        self._queue.close()

    def join(self, timeout_s: float) -> None:
        if self._thread.ident is not None:  # never started: nothing to wait for
            self._thread.join(timeout_s)
