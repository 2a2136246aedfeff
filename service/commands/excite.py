"""`apc excite`: design an identification experiment for any plant, and run it.

The design gives each input a signal (GBN, balanced so that its mean is the nominal input; PRBS; or
a multisine), an amplitude about its nominal value, a hold time (GBN mean hold, PRBS clock) or a
band (multisine), an optional rate limit (|Δu| per sample) and the input limits the test must stay
within (a design that would leave them is refused, naming the input: a clipped test signal is not
the designed one).

    apc excite --inputs reflux,steam --nominal 1.95,1.71 --sample-time 60 --signal gbn \\
               --amplitude 0.05 --hold 10 --samples 3000 --out design.csv
    apc excite --scenario plant.toml --signal gbn --amplitude 0.05 --hold 10 --samples 3000 --out id.csv

    apc excite --live --id wood-berry --inputs reflux,steam --nominal 1.95,1.71 --sample-time 60 \\
               --low 1,1 --high 3,3 --amplitude 0.1 --hold 30 --samples 6000 --connect tcp/host:7447 --out id.csv

Without `--scenario` it writes the design (columns `time` and one per input). With it, the
names, nominal inputs, limits and sample time are the scenario's plant's (any kind: the shipped
ones, a model file, a user's class), the experiment runs in lock-step on that plant (its faults
are not applied: an identification test is run on a healthy plant) and the file holds `time`,
the inputs, the measured disturbances named by `--disturbances` (their own variation: a test cannot
move them) and the outputs, ready for `apc identify --data … --disturbances …`. Progress goes to stderr.

`--live` runs the design against a plant over Zenoh: each measurement on
`plant/<id>/meas` is answered with the design's next input on `plant/<id>/cmd` (source
`apc-excite`), and the measurement and that input are recorded, so y(k) is measured before u(k)
is applied, as in lock-step. `--low/--high` are required (every command within them). It waits up
to `--wait-for-plant` seconds (default 60) for the first sample, so it may be started before the
plant. It stops with an error — and the inputs back at nominal — when a sample is lost (the record
must be uniform), when no sample comes for 5 periods after the first, or on Ctrl-C; the samples
recorded so far are written. Nothing else may command the plant meanwhile: stop `apc serve` for it (or put it in
manual mode and keep its outputs at the nominal inputs).
"""

from __future__ import annotations

import argparse
import csv
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from apc_common.argtypes import finite_float, positive_float
from apc_common.bus import Bus, Inbox, add_zenoh_arguments, zenoh_settings_from_args
from apc_common.errors import describe
from apc_common.wire import Command, Keys, Measurement, WireError, decode, encode
from plant_emulator.scenario import ScenarioError, load_scenario
from service.commands.experiment import run_experiment
from service.core.identification import data as data_io
from service.core.identification.excitation import gbn, multisine, prbs, rate_limited

# A live test stops when no sample arrives for this many periods.
LIVE_SILENCE_PERIODS = 5.0

Signal = Literal["gbn", "prbs", "multisine"]


class ExperimentDesign(BaseModel):
    """An identification experiment: per-input vectors have one entry (all inputs) or one per input."""

    model_config = ConfigDict(extra="forbid")

    input_names: list[str] = Field(min_length=1)
    nominal: list[float] = Field(description="the operating point the test moves about, per input")
    sample_time_s: float = Field(gt=0)
    samples: int = Field(gt=0)
    signal: list[Signal] = Field(["gbn"], min_length=1)
    amplitude: list[float] = Field(min_length=1, description="± amplitude (multisine: peak) per input")
    hold: list[int] = Field([10], min_length=1, description="GBN mean hold / PRBS clock, samples, per input")
    band: tuple[float, float] = Field((0.01, 0.3), description="multisine band, fractions of Nyquist")
    rate_limit: list[float] | None = Field(None, description="|Δu| per sample, per input")
    low: list[float] | None = Field(None, description="lowest input the test may command, per input")
    high: list[float] | None = Field(None, description="highest input the test may command, per input")
    warmup: int = Field(0, ge=0, description="samples at the nominal inputs before recording")
    seed: int = 0

    @model_validator(mode="after")
    def _sizes(self) -> ExperimentDesign:
        m = len(self.input_names)
        for name in ("nominal", "signal", "amplitude", "hold", "rate_limit", "low", "high"):
            v = getattr(self, name)
            if v is not None and len(v) not in (1, m):
                raise ValueError(f"{name}: {len(v)} values for {m} inputs ({', '.join(self.input_names)}): "
                                 f"give 1 or {m}")
        if any(a <= 0 for a in self.amplitude) or any(h < 1 for h in self.hold):
            raise ValueError("amplitude and hold: must be positive")
        if self.rate_limit is not None and any(r <= 0 for r in self.rate_limit):
            raise ValueError("rate_limit: must be positive")
        return self

    def per_input(self, name: str) -> list:
        v = getattr(self, name)
        return list(v) * len(self.input_names) if len(v) == 1 else list(v)


def build_design(d: ExperimentDesign) -> np.ndarray:
    """The absolute inputs (samples, inputs). Raises ValueError naming an input the test would
    take outside its limits."""
    m = len(d.input_names)
    rng = np.random.default_rng(d.seed)
    signals, holds, amp = d.per_input("signal"), d.per_input("hold"), np.array(d.per_input("amplitude"))
    nominal = np.array(d.per_input("nominal"), dtype=float)
    base = np.empty((d.samples, m))
    sines = multisine(d.samples, m, d.band) if "multisine" in signals else None
    for j, (kind, hold) in enumerate(zip(signals, holds, strict=True)):
        if kind == "gbn":
            base[:, j] = gbn(d.samples, 1, hold, rng, balanced=True)[:, 0]  # the mean is the nominal input
        elif kind == "prbs":
            # shifted per input as prbs() does, so PRBS inputs stay uncorrelated
            base[:, j] = prbs(d.samples, m, hold)[:, j]
        else:
            base[:, j] = sines[:, j]
    u = nominal + base * amp
    if d.rate_limit is not None:
        u = rate_limited(u, np.array(d.per_input("rate_limit"), dtype=float), nominal)
    for bound, side, beyond in (("low", "below", np.less), ("high", "above", np.greater)):
        if getattr(d, bound) is None:
            continue
        limit = np.array(d.per_input(bound), dtype=float)
        bad = np.flatnonzero(np.any(beyond(u, limit), axis=0))
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"amplitude: the test takes {d.input_names[j]} {side} its {bound} limit "
                             f"{limit[j]} (nominal {nominal[j]} ± {amp[j]}); lower the amplitude")
    return u


def write_design(path: Path, d: ExperimentDesign, u: np.ndarray) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time", *d.input_names])
        w.writerows([repr(k * d.sample_time_s), *map(repr, map(float, row))] for k, row in enumerate(u))


class LiveError(RuntimeError):
    """A live experiment that cannot go on; says why (the record so far is still written)."""


class LiveExperiment:
    """The live test without the bus: `answer(measurement)` records the sample and returns the
    command to publish (None once the design is played out). Outputs are `outputs`, or every
    value of the first sample (sorted by name)."""

    def __init__(self, design: ExperimentDesign, u: np.ndarray, plant_id: str,
                 outputs: list[str] | None = None) -> None:
        self.design, self.u, self.plant_id = design, u, plant_id
        self.outputs = outputs
        self.rows: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._last_seq: int | None = None

    @property
    def done(self) -> bool:
        return len(self.rows) >= self.u.shape[0]

    def nominal_command(self, msg: Measurement | None = None) -> Command:
        values = dict(zip(self.design.input_names, map(float, self.design.per_input("nominal")), strict=True))
        seq, t_s = (msg.seq, msg.t_s) if msg is not None else (max(self._last_seq or 0, 0), 0.0)
        return Command(plant_id=self.plant_id, seq=seq, t_s=t_s, values=values, source="apc-excite")

    def answer(self, msg: Measurement) -> Command | None:
        if self.done:
            return None
        if self._last_seq is not None and msg.seq != self._last_seq + 1:
            raise LiveError(f"sample {msg.seq} after {self._last_seq}: "
                            f"{'lost samples' if msg.seq > self._last_seq else 'out of order'}; the record "
                            "must be uniform (check the network, or the plant was restarted)")
        if self.outputs is None:
            self.outputs = sorted(msg.values)
        missing = [n for n in self.outputs if n not in msg.values]
        if missing:
            raise LiveError(f"sample {msg.seq}: no value for {missing}")
        k = len(self.rows)
        self._last_seq = msg.seq
        self.rows.append((msg.t_s, self.u[k], np.array([msg.values[n] for n in self.outputs])))
        values = dict(zip(self.design.input_names, map(float, self.u[k]), strict=True))
        return Command(plant_id=self.plant_id, seq=msg.seq, t_s=msg.t_s, values=values, source="apc-excite")

    def dataset(self) -> data_io.Dataset:
        u = np.array([r[1] for r in self.rows]).reshape(len(self.rows), len(self.design.input_names))
        y = np.array([r[2] for r in self.rows]).reshape(len(self.rows), len(self.outputs or []))
        return data_io.Dataset(u, y, self.design.sample_time_s, tuple(self.design.input_names),
                               tuple(self.outputs or ()), source=f"live experiment on {self.plant_id}")


def run_live(args: argparse.Namespace, design: ExperimentDesign, u: np.ndarray) -> int:
    """The Zenoh edge of `LiveExperiment` (the only part of apc excite that opens a session)."""
    keys = Keys(args.plant_id, args.prefix)
    live = LiveExperiment(design, u, args.plant_id, args.outputs)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    error = None
    with Bus(zenoh_settings_from_args(args)) as bus:
        inbox = bus.subscribe(keys.meas, maxlen=1024)
        cmd = bus.publisher(keys.cmd)
        print(f"apc excite: live on {keys.meas} → {keys.cmd}: {design.samples} samples; waiting up to "
              f"{args.wait_for_plant:g} s for the plant's first sample (start the plant if it is not running)",
              file=sys.stderr)
        last: Measurement | None = None
        try:
            while not live.done and not stop.is_set():
                msg = _next_sample(inbox, keys, args, design, first=last is None)
                if last is None:
                    print(f"apc excite: first sample seq {msg.seq} (t {msg.t_s} s)", file=sys.stderr)
                command = live.answer(msg)
                last = msg
                if command is not None:
                    cmd.put(encode(command))
                done = len(live.rows)
                if done % max(1, design.samples // 10) == 0 or live.done:
                    print(f"apc excite: {done}/{design.samples} samples ({100 * done // design.samples} %)",
                          file=sys.stderr)
        except LiveError as err:
            error = err
        cmd.put(encode(live.nominal_command(last)))  # back to the operating point
    if live.rows:
        data_io.save(live.dataset(), args.out)
        print(f"apc excite: wrote {args.out}: {len(live.rows)} samples", file=sys.stderr)
    if error is not None or stop.is_set():
        print(f"apc excite: stopped: {error or 'interrupted'}; inputs returned to nominal", file=sys.stderr)
        return 1
    return 0


def _next_sample(inbox: Inbox, keys: Keys, args: argparse.Namespace, design: ExperimentDesign,
                 first: bool) -> Measurement:
    """The plant's next sample. The first may take `--wait-for-plant` s (the plant may start after this:
    the silence rule counted from the start, so a test started first stopped after 5 periods); after it,
    a silence of LIVE_SILENCE_PERIODS periods stops the test. Payloads of another plant or that do not
    decode are skipped, within the same deadline."""
    silence_s = LIVE_SILENCE_PERIODS * design.sample_time_s / args.time_scale
    wait_s = max(args.wait_for_plant, silence_s) if first else silence_s
    deadline = time.monotonic() + wait_s
    while (left := deadline - time.monotonic()) > 0:
        payload = inbox.get(timeout=left)
        if payload is None:
            break
        try:
            msg = decode(Measurement, payload)
        except WireError:
            continue
        if msg.plant_id == args.plant_id:
            return msg
    if first:
        raise LiveError(f"no sample on {keys.meas} within {wait_s:g} s: start the plant first (apc emulate, the "
                        "OPC UA bridge), and check --id and the Zenoh endpoints (--connect, --listen)")
    raise LiveError(f"no sample on {keys.meas} for {LIVE_SILENCE_PERIODS:g} periods")


# -- command line --------------------------------------------------------------------------------

def _list(cast: Callable[[str], Any]) -> object:
    """A comma-separated list of `cast` (argparse reports the item it refuses, e.g. a NaN nominal value)."""
    return lambda text: [cast(v) for v in text.split(",")]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    plant = parser.add_argument_group("the plant (one of)")
    plant.add_argument("--scenario", type=Path, help="run the test in lock-step on this scenario's plant "
                       "(names, nominal inputs, limits and sample time from it) and record the outputs")
    plant.add_argument("--inputs", type=_list(str), help="input names, comma separated (design only)")
    plant.add_argument("--nominal", type=_list(finite_float), help="nominal input values (design only)")
    plant.add_argument("--sample-time", type=float, help="seconds per sample (design only)")
    plant.add_argument("--disturbances", type=_list(str), default=[],
                       help="with --scenario: measurements recorded as measured disturbances (columns after the "
                       "inputs, for apc identify --disturbances; a live test records every measurement)")
    sig = parser.add_argument_group("the test (per-input lists: one value for all, or one per input)")
    sig.add_argument("--signal", type=_list(str), default=["gbn"], help="gbn, prbs or multisine per input")
    sig.add_argument("--amplitude", type=_list(finite_float), required=True, help="± amplitude per input")
    sig.add_argument("--hold", type=_list(int), default=[10], help="GBN mean hold / PRBS clock, samples")
    sig.add_argument("--band", type=_list(finite_float), default=[0.01, 0.3], help="multisine band low,high "
                     "(fractions of Nyquist)")
    sig.add_argument("--rate-limit", type=_list(finite_float), help="largest |Δu| per sample, per input")
    sig.add_argument("--low", type=_list(finite_float), help="lowest input the test may command (default: the "
                     "plant's range with --scenario)")
    sig.add_argument("--high", type=_list(finite_float), help="highest input the test may command")
    sig.add_argument("--samples", type=int, required=True)
    sig.add_argument("--warmup", type=int, default=0, help="samples at the nominal inputs first (--scenario)")
    sig.add_argument("--seed", type=int, default=0, help="GBN seed")
    parser.add_argument("--plant-seed", type=int, help="seed of the plant's noise (default: the scenario's)")
    live = parser.add_argument_group("live over Zenoh (--live)")
    live.add_argument("--live", action="store_true", help="play the design into a plant over Zenoh and record "
                      "its measurements (needs --inputs, --nominal, --sample-time, --low, --high, --id)")
    live.add_argument("--id", dest="plant_id", help="plant id: keys plant/<id>/meas and plant/<id>/cmd")
    live.add_argument("--outputs", type=_list(str), help="outputs to record (default: every measured value)")
    live.add_argument("--prefix", default="", help="key namespace")
    live.add_argument("--time-scale", type=positive_float, default=1.0, help="the plant's time scale (for the silence "
                      "timeout)")
    live.add_argument("--wait-for-plant", type=positive_float, default=60.0, metavar="S",
                      help="seconds to wait for the plant's first sample (default 60; at least the 5 periods of "
                           "silence that stop a test once it runs), so the test may be started before the plant")
    add_zenoh_arguments(live)
    parser.add_argument("--out", type=Path, required=True, help="CSV to write")


def run(args: argparse.Namespace) -> int:
    try:
        if args.live and (args.scenario is not None or args.plant_id is None or args.low is None
                          or args.high is None):
            raise ValueError("--live needs --id, --inputs, --nominal, --sample-time, --low and --high "
                             "(not --scenario)")
        if (args.scenario is None) == (args.inputs is None):
            raise ValueError("give --scenario (run on a plant) or --inputs with --nominal and --sample-time "
                             "(design only)")
        plant = None
        if args.scenario is not None:
            scenario = load_scenario(args.scenario)
            plant = scenario.plant.build(args.plant_seed)
            spec = plant.spec
            names, nominal, t_s = list(spec.input_names), list(spec.nominal_inputs), spec.sample_time_s
            low = args.low or [s.low for s in spec.inputs]
            high = args.high or [s.high for s in spec.inputs]
        else:
            if args.nominal is None or args.sample_time is None:
                raise ValueError("--inputs needs --nominal and --sample-time")
            names, nominal, t_s, low, high = args.inputs, args.nominal, args.sample_time, args.low, args.high
        design = ExperimentDesign(
            input_names=names, nominal=nominal, sample_time_s=t_s, samples=args.samples, signal=args.signal,
            amplitude=args.amplitude, hold=args.hold, band=tuple(args.band), rate_limit=args.rate_limit,
            low=low, high=high, warmup=args.warmup, seed=args.seed)
        u = build_design(design)
    except ValidationError as err:
        print(f"apc excite: {describe(err)}", file=sys.stderr)
        return 2
    except (ScenarioError, ValueError, OSError) as err:
        print(f"apc excite: {err}", file=sys.stderr)
        return 2
    if args.live:
        return run_live(args, design, u)
    if plant is None:
        write_design(args.out, design, u)
        print(f"apc excite: wrote {args.out}: {design.samples} samples of {', '.join(names)}", file=sys.stderr)
        return 0
    step = max(1, design.samples // 10)

    def progress(done: int, total: int) -> None:
        if done % step == 0 or done == total:
            print(f"apc excite: {done}/{total} samples ({100 * done // total} %)", file=sys.stderr)

    data = run_experiment(plant, u - plant.spec.nominal_inputs, design.warmup, progress, args.disturbances)
    data_io.save(data, args.out)
    print(f"apc excite: wrote {args.out}: {design.samples} samples, inputs {', '.join(data.input_names)}, "
          f"outputs {', '.join(data.output_names)}", file=sys.stderr)
    return 0
