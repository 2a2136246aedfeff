"""The scan scheduler: one clock for many scan tasks, each at its own phase of its period, run on a
small pool of worker threads, with a watchdog per task.

The clock thread (the caller of `run`) owns time: it sleeps to the earliest deadline of any task,
hands that task's scan to a worker and goes back to sleep. A task has at most one scan in flight;
its next deadline is set when its scan is done (`ScanClock.scan_done`: an overrun skips the
deadlines it missed), so a slow or stuck task only ever delays itself. The clock thread also
watches the scans in flight: past the task's `watchdog_s` it reports the stall once
(`task.on_stall`), and a worker held by one scan longer than `replace_after_s` is replaced by a
new one (the held worker ends when its scan returns), so the pool keeps `workers` free threads
whatever a task does. What a stuck scan holds besides its thread (the GIL, in a C extension that
does not release it) is beyond an in-process scheduler: docs/fleet.md.
"""

from __future__ import annotations

import heapq
import itertools
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from apc_common.clock import ScanClock

# Scan-start jitters kept per task for the percentiles in its figures.
RECENT_SCANS = 1000


class ScanTask(Protocol):
    """What the scheduler runs: a named task with a clock (deadlines, statistics) and a scan."""

    name: str
    clock: ScanClock
    watchdog_s: float

    def scan(self, jitter_ms: float) -> None:
        """One scan; the task reports its own failures (an exception escaping it is counted)."""

    def on_stall(self, stuck_s: float) -> None:
        """Called once per stall, on the clock thread, while the scan is still stuck."""

    def finished(self) -> bool:
        """Whether the task wants no more scans (checked after each one)."""


@dataclass(eq=False)
class _Slot:
    task: ScanTask
    recent_jitter_ms: deque[float] = field(default_factory=lambda: deque(maxlen=RECENT_SCANS))
    running_since: float | None = None
    queued: bool = False
    removed: bool = False
    stall_reported: bool = False
    worker_replaced: bool = False
    stalls: int = 0
    escaped_errors: int = 0


class Scheduler:
    def __init__(self, workers: int = 2, replace_after_s: float = 0.1, now: Callable[[], float] = time.monotonic,
                 poll_s: float = 0.1) -> None:
        if workers < 1:
            raise ValueError("workers: need at least 1")
        self.workers, self.replace_after_s, self.now, self.poll_s = workers, replace_after_s, now, poll_s
        self.origin = now()
        self.replaced_workers = 0
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, _Slot]] = []
        self._order = itertools.count()
        self._slots: dict[str, _Slot] = {}
        self._jobs: queue.SimpleQueue[_Slot | None] = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []
        self._running: set[_Slot] = set()
        self._wake_at = -math.inf  # when the clock thread plans to wake next
        self._stopping = False

    # -- tasks ---------------------------------------------------------------------------------

    def add(self, task: ScanTask, phase_s: float = 0.0) -> None:
        """Schedule `task` at deadlines origin + phase + k·period, from the next one on."""
        with self._cond:
            if task.name in self._slots:
                raise ValueError(f"{task.name}: already scheduled")
            slot = _Slot(task)
            self._slots[task.name] = slot
            task.clock.start_at(self.origin, phase_s)
            if not task.finished():
                self._push(slot)
            self._cond.notify()

    def remove(self, name: str, timeout_s: float) -> bool:
        """Stop scheduling the task; whether its scan in flight (if any) ended within `timeout_s`.
        A stuck scan keeps its (replaced) worker until it returns; the task is gone either way."""
        with self._cond:
            slot = self._slots.pop(name)
            slot.removed = True
            self._cond.notify_all()
            return self._cond.wait_for(lambda: slot.running_since is None and not slot.queued, timeout_s)

    def names(self) -> list[str]:
        with self._cond:
            return list(self._slots)

    def figures(self, name: str) -> dict[str, float | int]:
        """The task's scan-start jitter p50/p99 over its last RECENT_SCANS scans, and its stalls."""
        with self._cond:
            slot = self._slots[name]
            jitter = np.abs(np.array(slot.recent_jitter_ms))
            stalls, escaped = slot.stalls, slot.escaped_errors
        p50, p99 = np.percentile(jitter, [50, 99]) if jitter.size else (0.0, 0.0)
        return {"jitter_p50_ms": round(float(p50), 4), "jitter_p99_ms": round(float(p99), 4),
                "watchdog_stalls": stalls, "escaped_errors": escaped}

    # -- the clock -------------------------------------------------------------------------------

    def run(self, stop: threading.Event, until_idle: bool = True) -> None:
        """The clock loop on the calling thread, until `stop` is set (or, with `until_idle`, until no
        task wants another scan); then waits (bounded) for the scans in flight."""
        with self._cond:
            for _ in range(self.workers):
                self._spawn()
            while not stop.is_set():
                due = self._next_due()
                if until_idle and due is None and self._idle():
                    break
                now = self.now()
                next_watch = self._watch(now)
                if due is None or due[0] > now:
                    # Wake for the next deadline, the next watchdog point, or to look at `stop`.
                    self._wake_at = min(due[0] if due is not None else math.inf, next_watch, now + self.poll_s)
                    self._cond.wait(max(0.0, self._wake_at - now))
                    continue
                heapq.heappop(self._heap)
                due[1].queued = True
                self._jobs.put(due[1])
            self._stopping = True
            self._cond.wait_for(self._idle, timeout=5.0)
        for _ in self._threads:
            self._jobs.put(None)

    def _idle(self) -> bool:
        return all(s.running_since is None and not s.queued for s in self._slots.values())

    def _next_due(self) -> tuple[float, _Slot] | None:
        while self._heap:
            deadline, _, slot = self._heap[0]
            if not slot.removed:
                return deadline, slot
            heapq.heappop(self._heap)
        return None

    def _push(self, slot: _Slot) -> None:
        heapq.heappush(self._heap, (slot.task.clock.deadline(), next(self._order), slot))

    def _watch(self, now: float) -> float:
        """Per-task watchdog and worker replacement, for the scans in flight (under the lock;
        `on_stall` must not block); returns when to look again."""
        next_watch = math.inf
        for slot in self._running:
            stuck = now - slot.running_since  # type: ignore[operator]
            if not slot.worker_replaced:
                if stuck > self.replace_after_s:
                    slot.worker_replaced = True
                    self.replaced_workers += 1
                    self._spawn()
                else:
                    next_watch = min(next_watch, now + self.replace_after_s - stuck)
            if not slot.stall_reported:
                if stuck > slot.task.watchdog_s:
                    slot.stall_reported = True
                    slot.stalls += 1
                    slot.task.on_stall(stuck)
                else:
                    next_watch = min(next_watch, now + slot.task.watchdog_s - stuck)
        return next_watch

    # -- the workers -------------------------------------------------------------------------------

    def _spawn(self) -> None:
        thread = threading.Thread(target=self._work, name=f"apc-scan-{len(self._threads)}", daemon=True)
        self._threads.append(thread)
        thread.start()

    def _work(self) -> None:
        while (slot := self._jobs.get()) is not None:
            task, clock = slot.task, slot.task.clock
            with self._cond:
                slot.queued = False
                if slot.removed or self._stopping:
                    self._cond.notify_all()  # someone may wait for this task to be idle
                    continue
                started = clock.now()
                slot.running_since = started
                self._running.add(slot)
                if started + min(self.replace_after_s, task.watchdog_s) < self._wake_at:
                    self._cond.notify()  # the clock thread must watch this scan before it planned to wake
            jitter_ms = (started - clock.deadline()) * 1e3
            try:
                task.scan(jitter_ms)
            except Exception:  # the task's own handling failed: count it, the worker goes on
                slot.escaped_errors += 1
            clock.scan_done(started, jitter_ms)
            with self._cond:
                slot.recent_jitter_ms.append(jitter_ms)
                slot.running_since = None
                self._running.discard(slot)
                slot.stall_reported = False
                retire, slot.worker_replaced = slot.worker_replaced, False
                if not slot.removed and not self._stopping and not task.finished():
                    self._push(slot)
                    if task.clock.deadline() < self._wake_at:
                        self._cond.notify_all()  # due before the clock thread planned to wake
                else:
                    self._cond.notify_all()  # someone may wait for this task to be idle
            if retire:
                return
