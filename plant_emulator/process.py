"""The emulator process: a scenario plant on the Zenoh bus, paced by the runtime's ScanClock.

Per sample it publishes the measurement on `plant/<id>/meas` and the ground truth on
`plant/<id>/truth`; it holds the latest command from `plant/<id>/cmd` (zero-order hold) and
applies it at the next sample. Bad commands are counted and ignored, never fatal. A liveliness
token `plant/<id>/alive` is held while it runs. SIGINT/SIGTERM stop it cleanly (exit 0).

    apc emulate --scenario FILE [--time-scale S] [--zenoh-config FILE] [--id NAME] ...
    python -m plant_emulator.process --scenario FILE ...
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from plant_emulator.opcua_server import add_opcua_arguments, run_opcua
from plant_emulator.scenario import Sample, ScenarioError, ScenarioPlant, clip_to_ranges, load_scenario
from service.bus import Bus, BusError, Inbox, Publisher, add_zenoh_arguments, zenoh_settings_from_args
from service.runtime.clock import ScanClock
from service.wire import Command, Keys, Measurement, Truth, WireError, decode, encode


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, type=Path, help="scenario TOML file")
    parser.add_argument("--time-scale", type=float, default=1.0, help="run S times faster than real time")
    parser.add_argument(
        "--id", dest="plant_id", default=None, help="plant id on the bus (default: plant kind)"
    )
    parser.add_argument("--prefix", default="", help="key-expression namespace prefix (default none)")
    parser.add_argument("--duration-s", type=float, default=None, help="override the scenario's duration_s")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    add_zenoh_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no start-up line (the exit summary remains)")
    add_opcua_arguments(parser)


@dataclass
class CommandHold:
    """The latest valid command (zero-order hold) and the counts of what arrived."""

    keys: Keys
    plant: ScenarioPlant
    values: dict[str, float] = field(default_factory=dict)
    applied: int = 0
    clipped: int = 0
    other_plant: int = 0
    rejected: Counter[str] = field(default_factory=Counter)

    def take(self, payload: bytes) -> None:
        try:
            cmd = decode(Command, payload)
        except WireError as err:
            self.rejected[err.reason] += 1
            return
        if cmd.plant_id != self.keys.plant_id:
            self.other_plant += 1
            return
        spec = self.plant.spec
        unknown = set(cmd.values) - set(spec.input_names)
        if unknown:
            self.rejected["unknown_input"] += 1
            return
        merged = {**self._current(), **cmd.values}
        vec, mask = clip_to_ranges(spec, [merged[n] for n in spec.input_names])
        self.clipped += int(mask.any())
        self.applied += 1
        self.values = dict(zip(spec.input_names, map(float, vec), strict=True))

    def _current(self) -> dict[str, float]:
        return self.values or self.plant.sample().commands


def _publish(meas_pub: Publisher, truth_pub: Publisher, keys: Keys, s: Sample) -> None:
    meas_pub.put(
        encode(
            Measurement(
                plant_id=keys.plant_id, seq=s.seq, t_s=s.t_s, values=s.measured, wall_time=time.time()
            )
        )
    )
    truth_pub.put(
        encode(
            Truth(
                plant_id=keys.plant_id,
                seq=s.seq,
                t_s=s.t_s,
                outputs=s.true_outputs,
                inputs=s.inputs,
                disturbances=s.disturbances,
            )
        )
    )


def run(args: argparse.Namespace) -> int:
    """Run the emulator until the scenario ends or a signal arrives; 0 on a clean stop."""
    if args.time_scale <= 0:
        print("--time-scale: must be > 0", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario)
        if args.duration_s is not None:
            if args.duration_s <= 0:
                raise ScenarioError("--duration-s: must be > 0")
            plant_section = scenario.plant.model_copy(update={"duration_s": args.duration_s})
            scenario = scenario.model_copy(update={"plant": plant_section})
        plant = ScenarioPlant(scenario, seed=args.seed)
        keys = Keys(args.plant_id or scenario.plant.kind, args.prefix)
    except (ScenarioError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.opcua:  # the same plant behind an OPC UA server instead of the bus (docs/opcua.md)
        return run_opcua(args, plant, keys.plant_id)

    try:
        bus = Bus(zenoh_settings_from_args(args))
    except BusError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    hold = CommandHold(keys, plant)
    published = 0
    try:
        meas_pub, truth_pub = bus.publisher(keys.meas), bus.publisher(keys.truth)
        inbox: Inbox = bus.subscribe(keys.cmd, maxlen=256)
        bus.token(keys.plant_alive)
        if not args.quiet:
            print(
                f"emulating {scenario.plant.kind} as {keys.plant_id!r}: {plant.n_samples} samples, "
                f"T = {plant.sample_time_s} s, time scale {args.time_scale}",
                flush=True,
            )
        clock = ScanClock(plant.sample_time_s / args.time_scale, sleep=stop.wait)  # a signal ends the wait
        clock.wait_next()  # starts the clock: sample 0 is due now
        sample = plant.sample()
        while True:
            _publish(meas_pub, truth_pub, keys, sample)
            published += 1
            if sample.seq + 1 >= plant.n_samples:
                break
            # Sample k is due at the clock's k-th deadline: a late sample does not shift the next
            # ones, and none is skipped (a plant catches up), hence no scan_done, which skips.
            clock.k = sample.seq + 1
            clock.wait_next()
            if stop.is_set():
                break
            for payload in inbox.drain():
                hold.take(payload)
            sample = plant.apply(hold.values)
    finally:
        bus.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    rejected = sum(hold.rejected.values())
    detail = ", ".join(f"{k}={v}" for k, v in sorted(hold.rejected.items()))
    print(
        f"samples={published} commands applied={hold.applied} clipped={hold.clipped} rejected={rejected}"
        f"{f' ({detail})' if detail else ''} other_plant={hold.other_plant} dropped={inbox.dropped}",
        flush=True,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m plant_emulator.process", description=__doc__.splitlines()[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
