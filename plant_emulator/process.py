"""The emulator process: scenario plants on the Zenoh bus, one sample per plant period (scaled by --time-scale).

One plant, or many in one process (`--id` several times, or `--count N`: ids <id>-0 … <id>-N-1,
plant i with seed + i) on one session and one clock: all publish at the same deadlines. Per
plant and sample it publishes the measurement on `plant/<id>/meas` and the ground truth on
`plant/<id>/truth`; it holds the latest command from `plant/<id>/cmd` (zero-order hold) and
applies it at the next sample. Bad commands are counted and ignored, never fatal. A liveliness
token `plant/<id>/alive` is held while it runs.

Commands of a hot-standby pair carry an epoch: a command of an older epoch than the newest applied
is refused (the plant's epoch fence: docs/gateway.md), counted, and reported on `plant/<id>/stale` (the
commander that sent it steps down). `plant/<id>/status` answers the counters (JSON): commands
applied, the fence's `epoch`, `stale_commands`, `steps_with_two_epochs` (steps run on inputs of two
commanders), `handover_steps` (steps in which two commanders' commands were taken),
`steps_with_two_commanders` (steps in which a command of an epoch came from another instance than the
one that first commanded with it), `applied_by_epoch`, and `steps_by_epoch` ({epoch: [first, last]}:
the plant steps at which that epoch's first and last command were applied).
SIGINT/SIGTERM stop it cleanly (exit 0).

    apc emulate --scenario FILE [--time-scale S] [--zenoh-config FILE] [--id NAME] [--count N] ...
    python -m plant_emulator.process --scenario FILE ...

`--command-log FILE` writes, at exit, when each plant received each command (monotonic clock,
the same on every process of the machine): `{plant_id: [[seq, received_s], ...]}`, for
`apc bench fleet`'s command latency.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from apc_common.argtypes import positive_float
from apc_common.bus import Bus, BusError, Publisher, add_zenoh_arguments, zenoh_settings_from_args
from apc_common.clock import ScanClock
from apc_common.dropqueue import DropOldestQueue
from apc_common.gateway import PlantGateway
from apc_common.wire import Command, Keys, Measurement, Truth, encode
from plant_emulator.opcua_server import add_opcua_arguments, run_opcua
from plant_emulator.scenario import Sample, Scenario, ScenarioError, ScenarioPlant, clip_to_ranges, load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, type=Path, help="scenario TOML file")
    parser.add_argument("--time-scale", type=positive_float, default=1.0, help="run S times faster than real time")
    parser.add_argument(
        "--id", dest="plant_ids", action="append", default=[], metavar="NAME",
        help="plant id on the bus (default: plant kind); several: one plant each",
    )
    parser.add_argument("--count", type=int, default=None, help="emulate N plants: ids <id>-0 … <id>-N-1")
    parser.add_argument("--command-log", type=Path, default=None, help="write command receipt times here at exit")
    parser.add_argument("--prefix", default="", help="key-expression namespace prefix (default none)")
    parser.add_argument("--duration-s", type=float, default=None, help="override the scenario's duration_s")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    add_zenoh_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no start-up line (the exit summary remains)")
    add_opcua_arguments(parser)


@dataclass
class CommandHold:
    """The plant half of the contract (apc_common.gateway) and the latest valid command (zero-order hold)."""

    keys: Keys
    plant: ScenarioPlant
    gateway: PlantGateway
    values: dict[str, float] = field(default_factory=dict)
    clipped: int = 0

    def take(self, payload: bytes) -> Command | None:
        """Hold the command if the gateway admits it; returns it (None: counted and ignored)."""
        cmd = self.gateway.admit(payload)
        if cmd is None:
            return None
        spec = self.plant.spec
        merged = {**self._current(), **cmd.values}
        vec, mask = clip_to_ranges(spec, [merged[n] for n in spec.input_names])
        self.clipped += int(mask.any())
        self.gateway.applied(cmd.values, cmd)
        self.values = dict(zip(spec.input_names, map(float, vec), strict=True))
        return cmd

    def _current(self) -> dict[str, float]:
        return self.values or self.plant.sample().commands

    def counters(self) -> dict[str, object]:
        # The emulated plant's own output blocks keep the scenario's rate limits (ScenarioPlant.apply).
        return self.gateway.counters() | {"clipped": self.clipped, "rate_limited": self.plant.rate_limited}


@dataclass
class PlantOnBus:
    """One emulated plant and its publishers, command inbox (receipt time, payload) and hold."""

    keys: Keys
    plant: ScenarioPlant
    hold: CommandHold
    meas_pub: Publisher
    truth_pub: Publisher
    inbox: DropOldestQueue[tuple[float, bytes]]
    receipts: list[tuple[int, float]] = field(default_factory=list)

    def publish(self, s: Sample) -> None:
        k = self.keys
        # The read-backs: what the output blocks held over the step just ended.
        self.meas_pub.put(encode(Measurement(plant_id=k.plant_id, seq=s.seq, t_s=s.t_s, values=s.measured,
                                             wall_time=time.time(), inputs=s.commands)))
        self.truth_pub.put(encode(Truth(plant_id=k.plant_id, seq=s.seq, t_s=s.t_s, outputs=s.true_outputs,
                                        inputs=s.inputs, disturbances=s.disturbances)))

    def take_commands(self, log: bool) -> None:
        for received_s, payload in self.inbox.drain():
            cmd = self.hold.take(payload)
            if log and cmd is not None:
                self.receipts.append((cmd.seq, received_s))
        # What is held now is applied at this step: the step closes on it.
        self.hold.gateway.step_done(None, self.hold.values)


def plant_ids(args: argparse.Namespace, kind: str) -> list[str]:
    """The ids the flags ask for; raises ValueError naming the flag."""
    if args.count is None:
        return args.plant_ids or [kind]
    if args.count < 1:
        raise ValueError("--count: must be ≥ 1")
    if len(args.plant_ids) > 1:
        raise ValueError("--count: with at most one --id (the ids' stem)")
    stem = args.plant_ids[0] if args.plant_ids else kind
    return [f"{stem}-{i}" for i in range(args.count)]


def _plants(args: argparse.Namespace) -> tuple[Scenario, list[ScenarioPlant], list[Keys]]:
    """The scenario and its plants with their keys; raises ScenarioError or ValueError naming the flag."""
    scenario = load_scenario(args.scenario)
    if args.duration_s is not None:
        if args.duration_s <= 0:
            raise ScenarioError("--duration-s: must be > 0")
        scenario = scenario.model_copy(update={"plant": scenario.plant.model_copy(
            update={"duration_s": args.duration_s})})
    ids = plant_ids(args, scenario.plant.kind)
    base_seed = scenario.plant.seed if args.seed is None else args.seed
    plants = [ScenarioPlant(scenario, seed=base_seed + i if len(ids) > 1 else args.seed) for i in range(len(ids))]
    return scenario, plants, [Keys(plant_id, args.prefix) for plant_id in ids]


def _on_bus(bus: Bus, keys: list[Keys], plants: list[ScenarioPlant]) -> list[PlantOnBus]:
    """Each plant's publishers, command inbox, gateway, status queryable and liveliness token."""
    on_bus = []
    for k, plant in zip(keys, plants, strict=True):
        inbox: DropOldestQueue[tuple[float, bytes]] = DropOldestQueue(256)
        bus.on_payload(k.cmd, lambda payload, inbox=inbox: inbox.push((time.monotonic(), payload)))
        stale_pub = bus.publisher(k.stale)
        gateway = PlantGateway(k.plant_id, plant.spec.input_names,
                               on_stale=lambda notice, pub=stale_pub: pub.put(encode(notice)))
        hold = CommandHold(k, plant, gateway)
        on_bus.append(PlantOnBus(k, plant, hold, bus.publisher(k.meas), bus.publisher(k.truth), inbox))
        bus.queryable(k.plant_status, lambda _payload, hold=hold: json.dumps(hold.counters()).encode())
        bus.token(k.plant_alive)
    return on_bus


def _pace(on_bus: list[PlantOnBus], clock: ScanClock, stop: threading.Event, log: bool) -> int:
    """Publish every plant's samples at the clock's deadlines, applying the commands held, until the
    scenario ends or `stop`; the number of samples published per plant."""
    n_samples = on_bus[0].plant.n_samples
    clock.wait_next()  # starts the clock: sample 0 is due now
    samples = [p.plant.sample() for p in on_bus]
    published = 0
    while True:
        for p, sample in zip(on_bus, samples, strict=True):
            p.publish(sample)
        published += 1
        if samples[0].seq + 1 >= n_samples:
            return published
        # Sample k is due at the clock's k-th deadline: a late sample does not shift the next
        # ones, and none is skipped (a plant catches up), hence no scan_done, which skips.
        clock.k = samples[0].seq + 1
        clock.wait_next()
        if stop.is_set():
            return published
        for p in on_bus:
            p.take_commands(log)
        samples = [p.plant.apply(p.hold.values) for p in on_bus]


def _summary(on_bus: list[PlantOnBus], published: int) -> str:
    """The exit line: what was published, applied, clipped, limited, refused and fenced."""
    counts = [p.hold.counters() for p in on_bus]
    rejected_by = sum((Counter(c["rejected"]) for c in counts), Counter())
    detail = ", ".join(f"{k}={v}" for k, v in sorted(rejected_by.items()))

    def total(key: str) -> int:
        return sum(int(c[key]) for c in counts)

    plants_part = f"plants={len(on_bus)} " if len(on_bus) > 1 else ""
    return (f"{plants_part}samples={published} commands applied={total('applied')} clipped={total('clipped')} "
            f"rate_limited={total('rate_limited')} rejected={sum(rejected_by.values())}"
            f"{f' ({detail})' if detail else ''} other_plant={total('other_plant')} "
            f"dropped={sum(p.inbox.dropped for p in on_bus)} stale_epoch={total('stale_commands')} "
            f"steps_with_two_epochs={total('steps_with_two_epochs')} "
            f"steps_with_two_commanders={total('steps_with_two_commanders')}")


def run(args: argparse.Namespace) -> int:
    """Run the emulator until the scenario ends or a signal arrives; 0 on a clean stop."""
    if args.time_scale <= 0:
        print("--time-scale: must be > 0", file=sys.stderr)
        return 2
    try:
        scenario, plants, keys = _plants(args)
    except (ScenarioError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.opcua:  # the same plant behind an OPC UA server instead of the bus (docs/opcua.md)
        if len(plants) > 1:
            print("--opcua: one plant only (no --count, one --id)", file=sys.stderr)
            return 2
        return run_opcua(args, plants[0], keys[0].plant_id)
    try:
        bus = Bus(zenoh_settings_from_args(args))
    except BusError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    on_bus: list[PlantOnBus] = []
    published = 0
    log = args.command_log is not None
    try:
        on_bus = _on_bus(bus, keys, plants)
        first = plants[0]
        if not args.quiet:
            names = repr(keys[0].plant_id) if len(keys) == 1 else \
                f"{len(keys)} plants {keys[0].plant_id!r} … {keys[-1].plant_id!r}"
            print(f"emulating {scenario.plant.kind} as {names}: {first.n_samples} samples, "
                  f"T = {first.sample_time_s} s, time scale {args.time_scale}", flush=True)
        published = _pace(on_bus, ScanClock(first.sample_time_s / args.time_scale, sleep=stop.wait), stop, log)
    finally:
        bus.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    for p in on_bus:  # what arrived after the last sample still counts as received
        p.take_commands(log)
    if log:
        args.command_log.write_text(json.dumps({p.keys.plant_id: p.receipts for p in on_bus}))
    print(_summary(on_bus, published), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m plant_emulator.process", description=__doc__.splitlines()[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
