"""Fixed-period scan clock on the monotonic clock, with absolute deadlines, and PLC-style statistics.

Deadlines are start + k·period (no drift from accumulated sleep error). A scan that
finishes after its next deadline is an overrun; the clock then skips the deadlines it
missed instead of running scans back to back to catch up.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class ScanStats:
    """Scan time min/avg/max, start jitter, overruns (constant memory)."""

    scans: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    last_scan_ms: float = 0.0
    min_scan_ms: float = float("inf")
    max_scan_ms: float = 0.0
    sum_scan_ms: float = 0.0
    last_jitter_ms: float = 0.0
    max_jitter_ms: float = 0.0
    sum_jitter_ms: float = 0.0

    def record(self, scan_ms: float, jitter_ms: float) -> None:
        self.scans += 1
        self.last_scan_ms = scan_ms
        self.min_scan_ms = min(self.min_scan_ms, scan_ms)
        self.max_scan_ms = max(self.max_scan_ms, scan_ms)
        self.sum_scan_ms += scan_ms
        self.last_jitter_ms = jitter_ms
        self.max_jitter_ms = max(self.max_jitter_ms, abs(jitter_ms))
        self.sum_jitter_ms += abs(jitter_ms)

    def as_dict(self) -> dict[str, float | int]:
        n = max(self.scans, 1)
        return {
            "scans": self.scans, "overruns": self.overruns, "skipped_deadlines": self.skipped_deadlines,
            "last_scan_ms": round(self.last_scan_ms, 4),
            "min_scan_ms": round(self.min_scan_ms, 4) if self.scans else 0.0,
            "avg_scan_ms": round(self.sum_scan_ms / n, 4), "max_scan_ms": round(self.max_scan_ms, 4),
            "last_jitter_ms": round(self.last_jitter_ms, 4), "avg_jitter_ms": round(self.sum_jitter_ms / n, 4),
            "max_jitter_ms": round(self.max_jitter_ms, 4),
        }


@dataclass
class ScanClock:
    """Waits for the k-th deadline start + k·period; `period_s` is wall time (period / time scale)."""

    period_s: float
    now: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    stats: ScanStats = field(default_factory=ScanStats)
    start: float | None = None
    k: int = 0

    def deadline(self) -> float:
        """The next deadline start + k·period (the clock must have started)."""
        assert self.start is not None, "the clock has not started"
        return self.start + self.k * self.period_s

    def start_at(self, origin: float, phase_s: float) -> None:
        """Deadlines origin + phase + k·period, from the first one not yet past."""
        self.start = origin + phase_s
        self.k = max(0, math.ceil((self.now() - self.start) / self.period_s))

    def wait_next(self) -> float:
        """Sleep until the next deadline; returns the start jitter in ms (actual − deadline)."""
        if self.start is None:
            self.start = self.now()
        deadline = self.deadline()
        remaining = deadline - self.now()
        if remaining > 0:
            self.sleep(remaining)
        return (self.now() - deadline) * 1e3

    def scan_done(self, scan_started: float, jitter_ms: float) -> None:
        """Record a finished scan and move to the next deadline (skipping missed ones)."""
        end = self.now()
        self.stats.record((end - scan_started) * 1e3, jitter_ms)
        self.k += 1
        next_deadline = self.deadline()
        if end > next_deadline:
            self.stats.overruns += 1
            missed = int((end - next_deadline) // self.period_s) + 1
            self.stats.skipped_deadlines += missed
            self.k += missed
