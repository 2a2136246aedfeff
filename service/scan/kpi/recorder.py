"""Rows per scan, tallies per bucket, windows as differences of running tallies.

A scan writes one row into a ring (the model-quality watch reads the same ring). Every `bucket_scans`
rows the open bucket is summarised into a tally (service.scan.kpi.layout.summarise) and added to the
running total, whose value at each bucket's end is kept for 24 h of buckets: the tally of the last k
buckets is one subtraction, and a window also counts the open bucket's rows (summarised on demand), so
a window's end is the last scan. Events are counted as they happen (operator interventions, fallbacks,
solver fallbacks) and the host's overruns as they grow.
"""

from __future__ import annotations

import math

import numpy as np

from service.scan.kpi.layout import COUNTED_EVENTS, INTERVENTIONS, Row, Tally, summarise

DAY_S = 86400.0


class Recorder:
    def __init__(self, r: int, m: int, period_s: float, bucket_s: float, history_rows: int,
                 weight: np.ndarray, on: float, off: float) -> None:
        self.row, self.tally = Row(r, m), Tally(r, m)
        self.period_s = period_s
        self.bucket_scans = max(1, round(bucket_s / period_s))
        self.bucket_s = self.bucket_scans * period_s
        self.size = max(self.bucket_scans, history_rows, 1)
        self.rows = np.zeros((self.size, self.row.width))
        self.count = 0  # rows ever written
        self.open_rows = 0
        self.weight, self.on, self.off = weight, on, off
        self.state = np.zeros(2 * (r + m))  # at-low, at-high flags carried over bucket ends
        self.max_buckets = math.ceil(DAY_S / self.bucket_s)
        self.cum = np.zeros((self.max_buckets + 1, self.tally.width))  # running total at each bucket's end
        self.closed = 0
        self.total = np.zeros(self.tally.width)  # through the last closed bucket
        self.open_events = np.zeros(self.tally.width)
        self.overruns_seen: int | None = None
        self.noted = 0  # what `note` and `note_overruns` have counted (the status changes with it)
        self.clock_s = 0.0

    def write(self, values: np.ndarray) -> np.ndarray | None:
        """Add one scan's row; the tally of the bucket it closed, or None."""
        self.rows[self.count % self.size] = values
        self.count += 1
        self.open_rows += 1
        if self.open_rows < self.bucket_scans:
            return None
        return self._close()

    def _close(self) -> np.ndarray:
        t = summarise(self.last(self.open_rows), self.row, self.tally, self.weight, self.on, self.off,
                      self.state) + self.open_events
        self.total += t
        self.cum[self.closed % len(self.cum)] = self.total
        self.closed += 1
        self.open_rows = 0
        self.open_events[:] = 0.0
        return t

    def last(self, n: int) -> np.ndarray:
        """The last n rows (n ≤ rows kept), oldest first."""
        n = min(n, self.count, self.size)
        end = self.count % self.size
        if n <= end:
            return self.rows[end - n:end]
        return np.vstack([self.rows[self.size - (n - end):], self.rows[:end]])

    def window(self, seconds: float | None) -> np.ndarray:
        """The tally of the last `seconds` (whole buckets, the open one included), or since start (None)."""
        open_tally = self.open_events.copy()
        if self.open_rows:
            open_tally += summarise(self.last(self.open_rows), self.row, self.tally, self.weight, self.on,
                                    self.off, self.state.copy())
        if seconds is None:
            return self.total + open_tally
        k = min(max(math.ceil(seconds / self.bucket_s) - (1 if self.open_rows else 0), 0), self.closed,
                self.max_buckets)
        before = self.closed - 1 - k
        base = self.cum[before % len(self.cum)] if before >= 0 else 0.0
        return self.total - base + open_tally

    # -- what is counted as it happens ------------------------------------------------------------

    def note(self, events: list) -> None:
        """Count the interventions (applied operator requests) and the fallbacks among events."""
        t = self.tally
        for ev in events:
            kind = ev.kind
            if kind == "op_applied":
                what = INTERVENTIONS.get(ev.request.get("op"))
                if what is not None:
                    self.open_events[t.index(f"ops_{what}")] += 1
                    self.noted += 1
            elif kind in COUNTED_EVENTS:
                self.open_events[t.index(kind)] += 1
                self.noted += 1

    def note_overruns(self, total: int) -> None:
        """The host's overrun counter (cumulative): what it grew by goes to the open bucket."""
        if self.overruns_seen is not None and total > self.overruns_seen:
            self.open_events[self.tally.index("overruns")] += total - self.overruns_seen
            self.noted += 1
        self.overruns_seen = total
