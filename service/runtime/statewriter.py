"""The writer thread of retained state and events: state first, then the event log, then publish.

The scan hands over (never waiting) its state and events; the writer saves the newest state,
appends and fsyncs the events as one group commit, and only then publishes them, so what an
operator saw is on disk and a compensation the log reports is back after a restart.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from typing import Any

from service.runtime.eventlog import EventLog
from service.runtime.retain import RetainedStore
from service.scan.events import record


class StateWriter:
    """Background writer: retained state (latest wins) and events (log + fsync, then publish).

    `submit` never blocks (it runs under the scan lock): the newest state replaces any state not
    yet written, events queue up in order. A submission may ask for durability (`durable=True`:
    the state and the log are fsynced before `done` is set) or not (the per-scan state: an
    atomic rename without fsync, which a kill -9 cannot undo). Group commit: one write of the
    newest state and one fsync of the log for whatever is waiting.
    """

    # A write that failed is retried after this long, with what came meanwhile (events beyond the cap are
    # the oldest and are dropped: months of a dead disk must not fill the memory).
    RETRY_S = 1.0
    MAX_PENDING_EVENTS = 100_000

    def __init__(self, store: RetainedStore, log: EventLog, publish_event: Callable[[dict[str, Any]], None],
                 replicate: Callable[[dict[str, Any] | None, list[dict[str, Any]]], None] | None = None) -> None:
        """`replicate(state, records)` (a hot-standby primary, service.availability.standby) is called after each
        write, before a waiting request is told it is done: an accepted request is on disk and sent."""
        self.store, self.log, self.publish_event, self.replicate = store, log, publish_event, replicate
        self._mirrored: list[tuple[list[dict[str, Any]], int | None]] = []
        self._cond = threading.Condition()
        self._state: dict[str, Any] | None = None
        self._durable = False
        self._events: list[dict[str, Any]] = []
        self._done: list[threading.Event] = []
        self._closing = False
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="apc-writer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, state: dict[str, Any] | None, events: list[Any], durable: bool = False,
               done: threading.Event | None = None) -> None:
        records = [record(ev) for ev in events]
        with self._cond:
            if state is not None:
                self._state = state  # submitted in state order (under the scan lock): newer includes older
            # State first, then events: a compensation the log reports is back after a restart.
            self._durable |= durable or bool(records)
            self._events += records
            if done is not None:
                self._done.append(done)
            self._cond.notify()

    def mirror(self, records: list[dict[str, Any]], last_id: int | None = None) -> None:
        """Queue records numbered by the pair's primary for the log (`EventLog.mirror`), ahead of
        any event submitted after this call; never blocks."""
        with self._cond:
            self._mirrored.append((records, last_id))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._state is not None or self._events or self._done or self._closing
                                    or self._mirrored)
                state, durable, events, done = self._state, self._durable, self._events, self._done
                self._state, self._durable, self._events, self._done = None, False, [], []
                mirrored, self._mirrored = self._mirrored, []
                closing = self._closing
            try:
                for records, last_id in mirrored:
                    self.log.mirror(records, last_id)
                mirrored = []
                if state is not None:
                    self.store.save(state, durable=durable)
                published = self.log.append(events)
            except Exception as err:  # a full or failing disk must not kill the loop; it is reported
                self.errors += 1
                print(f"apc: state/event write failed (retrying): {err}", file=sys.stderr)
                if closing:
                    return
                with self._cond:  # kept, in order, for the next attempt: an alarm is never thrown away
                    self._mirrored[:0] = mirrored
                    self._events[:0] = events[-self.MAX_PENDING_EVENTS:]
                    self._done[:0] = done
                    self._durable |= durable
                    if self._state is None:
                        self._state = state
                    self._cond.wait(self.RETRY_S)  # no hot loop on a disk that keeps failing
                continue
            if self.replicate is not None and (state is not None or published):
                self.replicate(state, published)
            for ev in done:
                ev.set()
            for rec in published:
                self.publish_event(rec)
            if closing:
                return

    def close(self) -> None:
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout=10)
        self.log.close()
        self.store.close()


