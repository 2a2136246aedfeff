"""The plant half of the wire contract, for every plant-side driver (the emulator, the OPC UA bridge, and
the next one: docs/gateway.md).

A driver owns its transport to the plant (a simulated plant, an OPC UA server, a Modbus slave …) and hands
the contract to a `PlantGateway`:

- `admit(payload)`: a command on plant/<id>/cmd, or None. Refused and counted by reason: undecodable
  (`size`, `json`, `non_finite`, `schema`), an input the plant does not have (`unknown_input`), an
  answer to a sample too old (`stale`, `unknown_sample`: only with a `SampleGate`); another plant's is
  counted apart (`other_plant`), and one of an older epoch than the newest applied by the fence
  (`stale_commands`: a hot-standby pair's old primary; published on plant/<id>/stale so that it steps
  down). An admitted command's values are moved by at most each input's rate limit from the value in
  force this step (`rate_limited`).
- `applied(names, cmd)`: the driver applied (wrote) these inputs of an admitted command;
- `step_done(sample, held)`: a plant step ended with `sample` (published by the driver): the fence closes
  the step, the values in force for the next step's rate limit are the sample's read-backs (else what
  the driver holds), and the gate remembers the sample;
- `counters()`: what plant/<id>/status answers.

Pure and I/O-free but for the `on_stale` callback the driver gives; thread-safe (a lock around its
state: a status query and a command may arrive on different threads).
"""

from __future__ import annotations

import math
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from apc_common.fence import EpochFence, command_epoch
from apc_common.output_block import rate_limited
from apc_common.wire import Command, Measurement, StaleCommand, WireError, decode


@dataclass
class SampleGate:
    """Remembers when each recent sample was published and superseded (wall time): a command may answer
    the newest sample, or one superseded less than a period ago, of the current session."""

    period_wall_s: float
    keep: int = 64
    _published: OrderedDict[int, float | None] = field(default_factory=OrderedDict)  # seq → superseded at
    _newest: int | None = None

    def published(self, seq: int, wall: float) -> None:
        if self._newest is not None:
            self._published[self._newest] = wall
        self._published[seq] = None
        self._newest = seq
        while len(self._published) > self.keep:
            self._published.popitem(last=False)

    def new_session(self) -> None:
        """A (re)opened session to the plant: no command computed from earlier samples is written."""
        self._published.clear()
        self._newest = None

    def refusal(self, cmd: Command, now_wall: float) -> str | None:
        """None when `cmd` may be applied, else the reason it may not."""
        if cmd.seq not in self._published:
            return "unknown_sample"
        superseded = self._published[cmd.seq]
        if superseded is not None and now_wall - superseded > self.period_wall_s:
            return "stale"
        return None


class PlantGateway:
    """The contract's plant half for one plant id (see the module docstring)."""

    def __init__(self, plant_id: str, inputs: Iterable[str], rate_limits: Mapping[str, float] | None = None,
                 gate: SampleGate | None = None, on_stale: Callable[[StaleCommand], None] | None = None) -> None:
        self.plant_id, self.inputs = plant_id, tuple(inputs)
        self.rate_limits = dict(rate_limits or {})
        self.gate, self.on_stale = gate, on_stale
        self.fence = EpochFence()
        self.refused: Counter[str] = Counter()
        self.other_plant = 0  # commands for another plant id (not a fault: a shared key space)
        self.admitted = 0
        self.rate_limited = 0  # input values moved by their rate limit
        self._epoch_of: dict[str, int] = {}  # input → epoch of the command that last set it
        self._in_force: dict[str, float] = {}  # the values in force this step (the rate limit's base)
        self._lock = threading.Lock()

    def admit(self, payload: bytes, now_wall: float | None = None) -> Command | None:
        """The command to apply (its values rate-limited), or None: refused and counted."""
        try:
            cmd = decode(Command, payload)
        except WireError as err:
            return self._refuse(err.reason)
        if cmd.plant_id != self.plant_id:
            with self._lock:
                self.other_plant += 1
            return None
        if set(cmd.values) - set(self.inputs):
            return self._refuse("unknown_input")
        with self._lock:
            refusal = None if self.gate is None or now_wall is None else self.gate.refusal(cmd, now_wall)
            if refusal is not None:  # computed from data too old: never applied
                self.refused[refusal] += 1
                return None
            if not self.fence.admit(cmd.epoch, cmd.instance):  # an older commander of a pair: never applied
                notice = StaleCommand(plant_id=cmd.plant_id, seq=cmd.seq, epoch=cmd.epoch or 0,
                                      newest_epoch=self.fence.newest)
            else:
                notice = None
                self.admitted += 1
                values = self._limited(cmd.values)
        if notice is not None:
            if self.on_stale is not None:
                self.on_stale(notice)
            return None
        return cmd if values == cmd.values else cmd.model_copy(update={"values": values})

    def _limited(self, values: Mapping[str, float]) -> dict[str, float]:
        out = dict(values)
        for name, value in values.items():
            limit, base = self.rate_limits.get(name, math.inf), self._in_force.get(name)
            if base is None or math.isinf(limit):
                continue
            moved, limited = rate_limited(np.float64(value), np.float64(base), np.float64(limit))
            if limited:
                out[name] = float(moved)
                self.rate_limited += 1
        return out

    def _refuse(self, reason: str) -> None:
        with self._lock:
            self.refused[reason] += 1

    def applied(self, names: Iterable[str], cmd: Command) -> None:
        """These inputs of `cmd` were applied (written): they run on its epoch from now on."""
        with self._lock:
            self._epoch_of |= dict.fromkeys(names, command_epoch(cmd.epoch))

    def hold(self, values: Mapping[str, float]) -> None:
        """The values in force now, as the driver reads them (a new session to the plant): the base of the
        rate limit until the first sample."""
        with self._lock:
            self._in_force = dict(values)

    def step_done(self, sample: Measurement | None, held: Mapping[str, float], wall: float | None = None) -> None:
        """A plant step ended (with `sample` published, if any): the fence closes it on the epochs in force,
        the values in force are the sample's read-backs (else `held`), and the gate remembers the sample."""
        with self._lock:
            self.fence.end_step(self._epoch_of.values())
            self._in_force = dict(sample.inputs) if sample is not None and sample.inputs else dict(held)
            if sample is not None and self.gate is not None and wall is not None:
                self.gate.published(sample.seq, wall)

    def new_session(self) -> None:
        with self._lock:
            if self.gate is not None:
                self.gate.new_session()

    def counters(self) -> dict[str, Any]:
        """What plant/<id>/status answers: commands admitted, refusals by reason, the rate limit's count and
        the epoch fence's counters."""
        with self._lock:
            return {"plant_id": self.plant_id, "applied": self.admitted, "rejected": dict(self.refused),
                    "other_plant": self.other_plant, "rate_limited": self.rate_limited} | self.fence.as_dict()
