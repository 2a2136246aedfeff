"""The plant's sample stream: which of the samples that arrived since the last scan are used, in order.

A sample is admitted (service.scan.intake: size, schema, plant id, usable: every critical CV and at least
one CV with a good reading; the others ride on their prediction, service.scan.health), fresh (its
`wall_time` in the scan's window) and continues the stream: its `seq` moves on by
1 … `max_seq_step` and its plant time by about that many periods (within a factor T_S_STEP_FACTOR either
way). A sample off the stream is refused but kept as a candidate; the next sample that follows it
plausibly starts a new stream (a restarted plant, lost samples), so one implausible sample (forged
seq + 10⁹, t_s 1e308) never locks the stream out, and it alone changes nothing. After a fallback's worth
of silence, and at the start, the first valid sample starts the stream. Refusals are counted by reason.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from typing import NamedTuple

from apc_common.wire import Measurement
from service.scan.intake import Freshness, admit, signal_problem

# How far a sample's plant time may be from sequence step × period (a factor either way).
T_S_STEP_FACTOR = 2.0


class Accepted(NamedTuple):
    sample: Measurement
    lost: int  # samples of this stream lost just before it


class SampleStream:
    """The stream's position (the last sample taken) and the candidate that may start a new one."""

    def __init__(self, plant_id: str, outputs: Sequence[str], ranges: Mapping[str, tuple[float, float]],
                 period_s: float, max_seq_step: int, rejected: Counter[str], critical: Sequence[str] = ()) -> None:
        self.plant_id, self.outputs, self.ranges = plant_id, tuple(outputs), ranges
        self.critical = tuple(critical)  # CVs whose bad reading makes a sample unusable
        self.period_s, self.max_seq_step = period_s, max_seq_step
        self.rejected = rejected  # reason → samples refused (the status's `rejected`)
        self.last_seq = -1
        self.last_t_s = 0.0
        self.candidate: Measurement | None = None  # a sample off the stream, kept to see whether one follows it

    def restart_at(self, seq: int, t_s: float) -> None:
        """Continue from (seq, t_s), no candidate: a standby following its primary's stream position."""
        self.last_seq, self.last_t_s, self.candidate = seq, t_s, None

    def follows(self, msg: Measurement, seq: int, t_s: float) -> bool:
        """Whether `msg` plausibly continues a stream whose last sample was (seq, t_s)."""
        step = msg.seq - seq
        if not 1 <= step <= self.max_seq_step:
            return False
        dt, expected = msg.t_s - t_s, step * self.period_s
        return expected / T_S_STEP_FACTOR <= dt <= expected * T_S_STEP_FACTOR

    def accept(self, samples: list[bytes | Measurement], window: Freshness | None, stalled: bool,
               silent: bool) -> list[Accepted]:
        """The samples to use, oldest first, each with the number of samples lost just before it (0 when
        it starts a new stream). `stalled`: no sample was taken in the last scan (only then may a
        candidate start a new stream); `silent`: a fallback's worth of scans without one (the first valid
        sample starts a new stream)."""
        new_stream = self.last_seq < 0 or silent
        accepted = []
        for sample in samples:
            msg = self._valid(sample, window)
            if msg is None or not (new_stream or self._in_sequence(msg, stalled)):
                continue
            # Samples lost just before this one: only within a stream, so at most max_seq_step − 1.
            continues = not new_stream and self.follows(msg, self.last_seq, self.last_t_s)
            accepted.append(Accepted(msg, msg.seq - self.last_seq - 1 if continues else 0))
            new_stream = False
            self.last_seq, self.last_t_s, self.candidate = msg.seq, msg.t_s, None
        return accepted

    def _valid(self, sample: bytes | Measurement, window: Freshness | None) -> Measurement | None:
        if isinstance(sample, Measurement):
            msg = sample  # admitted on arrival (size, schema, plant id)
        else:
            admitted = admit(sample, self.plant_id)
            if isinstance(admitted, str):
                self.rejected[admitted] += 1
                return None
            msg = admitted
        problem = signal_problem(msg, self.outputs, self.ranges, self.critical)
        if problem is None and window is not None and msg.wall_time is not None:
            problem = "stale" if msg.wall_time < window.not_before else \
                "future" if msg.wall_time > window.not_after else None
        if problem is not None:
            self.rejected[problem] += 1
            return None
        return msg

    def _in_sequence(self, msg: Measurement, stalled: bool) -> bool:
        if msg.seq == self.last_seq:
            self.rejected["replayed"] += 1
            return False
        if self.follows(msg, self.last_seq, self.last_t_s):
            return True
        cand, self.candidate = self.candidate, msg
        # Only a stream that has stalled gives way: while the plant's own samples keep coming, two forged
        # or replayed samples that follow each other change nothing.
        if cand is not None and stalled and self.follows(msg, cand.seq, cand.t_s):
            return True
        self.rejected["out_of_order" if msg.seq < self.last_seq else "implausible_step"] += 1
        return False
