"""Pure mapping between OPC UA values and the wire messages (no asyncua, no clock, no I/O).

- `classify(status_code)`: the OPC UA status class (bits 31–30: good 00, uncertain 01, bad 10/11).
- `SampleAssembler`: data changes of the mapped outputs → `Measurement` samples. A sample is
  complete when every output has reported since the previous one (a DCS stamps each scan of its
  I/O). An incomplete sample goes out with the silent outputs missing (which the service counts
  invalid) when an output reports a second time, or one period after its first report. Bad
  values, Uncertain ones (unless the output says `uncertain = "valid"`), non-numbers and values
  outside the output's range are left out.
  An input with a `readback` node reports with the outputs; the sample carries the read-backs as
  its `inputs` when every one is good.
- `raw_writes`: a command's engineering values → raw node values. (Which commands may be written, and
  each input's rate limit, are the gateway's: apc_common.gateway.)
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Literal

from apc_common.wire import Command, Measurement
from service.edge.opcua.config import BridgeConfig, InputMap, OutputMap

# A read-back's key among a sample's reports (no signal name contains ':').
READBACK = "readback:"

StatusClass = Literal["good", "uncertain", "bad"]


def classify(status_code: int) -> StatusClass:
    severity = (status_code >> 30) & 0b11
    return "good" if severity == 0 else "uncertain" if severity == 1 else "bad"


@dataclass
class SampleAssembler:
    """Collects one report per output into a sample; `seq` counts the samples published."""

    config: BridgeConfig
    seq: int = 0
    invalid: Counter[str] = field(default_factory=Counter)  # reason → values left out
    _values: dict[str, float | None] = field(default_factory=dict)
    _t_s: float = 0.0
    _first_wall: float | None = None

    def __post_init__(self) -> None:
        # Outputs by name, and the inputs' read-backs (READBACK + name): both complete a sample.
        self._maps: dict[str, OutputMap | InputMap] = {m.name: m for m in self.config.outputs}
        self._maps |= {READBACK + m.name: m for m in self.config.inputs if m.readback is not None}

    def report(self, name: str, value: object, status_code: int, source_unix: float | None,
               received_wall: float) -> Measurement | None:
        """One data change of output `name`; the sample when this report completes it."""
        # An output reporting again starts the next sample: the pending one goes out as it is,
        # the outputs that stayed silent missing.
        previous = self._emit_partial() if name in self._values else None
        self._values[name] = self._engineering(name, value, status_code)
        # The sample's time is its newest source timestamp (the receipt time when a server gives none).
        t_s = (received_wall if source_unix is None else source_unix) - self.config.time_origin_unix
        if self._first_wall is None:
            self._t_s, self._first_wall = t_s, received_wall
        else:
            self._t_s = max(self._t_s, t_s)
        if len(self._values) == len(self._maps):
            return self._emit()
        return previous

    def expire(self, now_wall: float) -> Measurement | None:
        """The incomplete sample, once one period has passed since its first report."""
        if self._first_wall is not None and now_wall - self._first_wall > self.config.period_wall_s:
            return self._emit_partial()
        return None

    def _emit_partial(self) -> Measurement:
        self.invalid["silent"] += len(self._maps.keys() - self._values.keys())
        return self._emit()

    def reset(self) -> None:
        """Forget a partial sample (the session it came from is gone)."""
        self._values.clear()
        self._first_wall = None

    def _engineering(self, name: str, value: object, status_code: int) -> float | None:
        m = self._maps[name]
        if isinstance(m, InputMap):  # a read-back: used when good, never a range check (the DCS applied it)
            good = classify(status_code) == "good" and isinstance(value, int | float) and not isinstance(value, bool)
            return float(value) * m.scale + m.offset if good and math.isfinite(value) else None
        cls = classify(status_code)
        if cls == "bad" or (cls == "uncertain" and m.uncertain == "invalid"):
            self.invalid[cls] += 1
            return None
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            self.invalid["not_a_number"] += 1
            return None
        eng = float(value) * m.scale + m.offset
        if m.range is not None and not m.range[0] <= eng <= m.range[1]:
            self.invalid["out_of_range"] += 1
            return None
        return eng

    def _emit(self) -> Measurement:
        values = {k: v for k, v in self._values.items() if v is not None and not k.startswith(READBACK)}
        backs = {k.removeprefix(READBACK): v for k, v in self._values.items() if k.startswith(READBACK)}
        # Read-backs only when every mapped one is good: a controller corrects its estimator from all or none.
        n_backs = sum(isinstance(m, InputMap) for m in self._maps.values())
        inputs = backs if n_backs and len(backs) == n_backs and None not in backs.values() else None
        assert self._first_wall is not None
        msg = Measurement(plant_id=self.config.plant_id, seq=self.seq, t_s=max(self._t_s, 0.0), values=values,
                          wall_time=self._first_wall, inputs=inputs)
        self.seq += 1
        self.reset()
        return msg


def raw_writes(cmd: Command, inputs: list[InputMap]) -> tuple[dict[str, tuple[InputMap, float]], list[str]]:
    """Per input named by the command: (its map, the raw value to write); and unknown input names."""
    maps = {m.name: m for m in inputs}
    unknown = sorted(set(cmd.values) - maps.keys())
    writes = {n: (maps[n], (v - maps[n].offset) / maps[n].scale) for n, v in cmd.values.items() if n in maps}
    return writes, unknown
