"""What a measurement must be to be used: admission on arrival (and the inbox that holds only
admitted samples), freshness, and which of its readings are bad. (Each output's range is
`config.measurement_ranges`.) A bad reading of a CV (missing, non-finite, outside its range: a NAMUR failure
signal) makes the sample unusable only when that CV is critical or no CV has a good one; otherwise the CV
rides on its prediction (service.scan.health).

Pure functions of a sample and the configuration; `Supervisor` checks sequence and plant time on
top (it holds the stream's state), the daemon admits on Zenoh's callback thread with `admit`.
"""

from __future__ import annotations

import functools
import json
import math
import re
import threading
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from apc_common.dropqueue import DropOldestQueue
from apc_common.wire import MAX_PAYLOAD_BYTES, Measurement, WireError, decode

_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def reading_problems(values: Mapping[str, float], names: Sequence[str],
                     ranges: Mapping[str, tuple[float, float]]) -> dict[str, str]:
    """Each of `names` whose reading is bad, with why: "missing_signal", "non_finite", "out_of_range"."""
    out = {}
    for n in names:
        v = values.get(n)
        if v is None:
            out[n] = "missing_signal"
        elif not math.isfinite(v):
            out[n] = "non_finite"
        else:
            lo, hi = ranges.get(n, (-math.inf, math.inf))
            if not lo <= v <= hi:
                out[n] = "out_of_range"
    return out


def signal_problem(msg: Measurement, outputs: Sequence[str], ranges: Mapping[str, tuple[float, float]],
                   critical: Sequence[str] | None = None) -> str | None:
    """Why a sample cannot be used: a critical CV's reading is bad, or no CV has a good one (the reason of
    the first such reading); None otherwise. `critical` None: every CV is (one bad reading rejects it)."""
    problems = reading_problems(msg.values, outputs, ranges)
    if not problems:
        return None
    critical = outputs if critical is None else critical
    first = next((n for n in outputs if n in problems and n in critical), None)
    if first is None and len(problems) == len(outputs):
        first = outputs[0]
    return None if first is None else problems[first]


def decode_measurement(payload: bytes) -> Measurement:
    """`decode(Measurement, payload)`, except that a non-finite reading in `values` (NaN, ±Infinity: a
    transmitter's bad value) is kept as a bad reading of that variable instead of refusing the sample;
    anything else non-finite is refused as before (WireError "non_finite")."""
    try:
        return decode(Measurement, payload)
    except WireError as err:
        if err.reason != "non_finite":
            raise
        try:
            data = json.loads(bytes(payload))
        except ValueError:
            raise err from None
        values = data.get("values") if isinstance(data, dict) else None
        bad = {k: v for k, v in values.items() if isinstance(v, float) and not math.isfinite(v)} \
            if isinstance(values, dict) else {}
        if not bad or not all(_NAME.match(k) for k in bad):
            raise err from None
        rest = {k: v for k, v in values.items() if k not in bad}
        msg = decode(Measurement, json.dumps(data | {"values": rest}).encode())
        return msg.model_copy(update={"values": rest | bad})


@functools.cache
def _named(plant_id: str) -> bytes:
    return json.dumps(plant_id).encode()


def admit(payload: bytes, plant_id: str, outputs: Sequence[str] = (),
          ranges: Mapping[str, tuple[float, float]] | None = None,
          critical: Sequence[str] | None = None) -> Measurement | str:
    """What may enter the measurement inbox (checked on Zenoh's callback thread, before any
    queue): a payload of bounded size that is a well-formed `Measurement` of this plant, usable
    (`signal_problem` with `critical`). A sample that could never be used must not take a place a usable
    one needs. Returns the sample or the reason it was refused ("size", "not_this_plant", a `WireError`
    reason, "plant_id", "missing_signal", "non_finite" or "out_of_range").

    A sample of this plant names it: its id as a JSON string (`"csth"`) occurs in the payload (the
    name characters [A-Za-z0-9_.-] are never escaped by a JSON encoder). One substring search refuses,
    unparsed, a payload that does not ("not_this_plant"): the junk of a flood costs that, not a parse
    and a validation error (about 0.3 µs against 3–9 µs here, on the thread that also delivers the
    plant's samples)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return "size"
    if _named(plant_id) not in payload:
        return "not_this_plant"
    try:
        msg = decode_measurement(payload)
    except WireError as err:
        return err.reason
    if msg.plant_id != plant_id:
        return "plant_id"
    return signal_problem(msg, outputs, ranges or {}, critical) or msg


@dataclass(frozen=True)
class Freshness:
    """The wall-time window a sample's `wall_time` must fall in.

    A sample published since the previous scan is fresh: a periodic plant and a scan of the
    same period, at any phase, deliver every sample between two scans. `allowance_s` (the
    config's `max_sample_age_periods` periods) is added on both sides: a sample up to that
    much older than the previous scan, or that much ahead of now (clock offset), still counts.
    """

    not_before: float
    not_after: float

    @classmethod
    def since_previous_scan(cls, previous_scan_wall: float, now_wall: float, allowance_s: float) -> Freshness:
        return cls(previous_scan_wall - allowance_s, now_wall + allowance_s)


class MeasurementInbox:
    """The newest admitted samples of this plant. Zenoh's callback thread admits each payload
    (size, schema, plant id, every controlled output present and in range: `intake.admit`)
    before it may take a place, so junk, however much of it, never evicts a usable sample;
    refusals are counted by reason. (Forged samples that look usable are kept out by the secured
    profile's access control, docs/security.md.)"""

    def __init__(self, plant_id: str, maxlen: int, outputs: Sequence[str] = (),
                 ranges: Mapping[str, tuple[float, float]] | None = None,
                 critical: Sequence[str] | None = None) -> None:
        self.plant_id, self.outputs, self.ranges = plant_id, tuple(outputs), dict(ranges or {})
        self.critical = None if critical is None else tuple(critical)
        self._queue: DropOldestQueue[Measurement] = DropOldestQueue(maxlen)
        self._lock = threading.Lock()
        self._refused: Counter[str] = Counter()

    def push(self, payload: bytes) -> None:
        admitted = admit(payload, self.plant_id, self.outputs, self.ranges, self.critical)
        if isinstance(admitted, str):
            with self._lock:
                self._refused[admitted] += 1
        else:
            self._queue.push(admitted)

    def drain(self) -> list[Measurement]:
        return self._queue.drain()

    @property
    def dropped(self) -> int:
        return self._queue.dropped

    def refused(self) -> dict[str, int]:
        with self._lock:
            return dict(self._refused)
