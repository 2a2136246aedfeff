"""Measurement script for issue 29: fault sizes against the Cramér–Rao bound, the 95 % intervals'
coverage, and load drifts that must not end as sensor compensations (figures in docs/ftcs.md).

Lock-step runs, CMPC with FTCS, the shipped CSTH model, plant seeds base … base + trials − 1.

    PYTHONPATH=. python tests/ftcs_bound_study.py sizes [--trials 20] [--base 7] [--cases a,b] [--warmup S]
    PYTHONPATH=. python tests/ftcs_bound_study.py drifts [--trials 20] [--base 7]

Options for either: --workers W, and FtcsConfig overrides (--disturbance-hypothesis on|off,
--set key=value ...).

`sizes`: each case's bias in a lengthened shipped scenario (11 windows after the onset). σ is the bound
1/√C(L) of the fault's own hypothesis at L = 1000 innovations from the onset (computed here from the
model's signatures, apart from the detector). Reported: isolated (the right location, at least once),
false isolations, then at 10N after the onset over the isolated seeds the mean error and the spread
(sd) in σ, the worst |error| in σ, the interval's coverage (over all seeds: a miss is not covered) and
its mean width against the bound's (2 · 1.96 σ). `--warmup S` starts the fault S seconds later (the FDI
has then seen S more seconds of fault-free innovations: what the sandwich's autocovariances learn from).

`drifts`: load ramps on the CSTH's hot-water and cold-water sides, each sized to move the temperature
(inputs held, steady state) as much as a 0.3 mA sensor bias does (measured on the plant: +0.43 mA of
hot-water setpoint, +4.1 °C of cold-water supply → +0.30 mA). Reported: the seeds with a sensor
compensation in force at the end, the isolations by kind, and each output's offset at the end (mean of
y_true − setpoint over the last END_WINDOWS · N scans) in σ of that output's sensor bound; the same with
FTCS off beside it (what the controller alone leaves under the hot-water disturbance), and the part the
FTCS adds (the same mean of y_true(FTCS on) − y_true(FTCS off), same realisation).
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from apc_common import model as model_io
from apc_common.model import InnovationsModel
from plant_emulator.scenario import parse_scenario
from service.commands import simulate as sim
from service.core.ftcs import FtcsConfig, signatures

ROOT = Path(__file__).resolve().parent.parent
CHECK_WINDOWS = 10
BOUND_ROWS = 1000

# name → (kind, signal, magnitude, at_s)
SIZE_CASES: dict[str, tuple[str, str, float, float]] = {
    "T+0.3": ("sensor_bias", "temperature", 0.3, 500.0),
    "T-0.3": ("sensor_bias", "temperature", -0.3, 600.0),
    "T+0.4": ("sensor_bias", "temperature", 0.4, 500.0),
    "T-0.4": ("sensor_bias", "temperature", -0.4, 600.0),
    "V+1.5": ("actuator_bias", "steam_valve", 1.5, 600.0),
    "V+2": ("actuator_bias", "steam_valve", 2.0, 350.0),
    "V+2.5": ("actuator_bias", "steam_valve", 2.5, 450.0),
    # 3 σ of one window (L = 101): the smallest bias the issue asks to isolate in 19 of 20
    "T+3s": ("sensor_bias", "temperature", 0.0852, 500.0),
    "T-3s": ("sensor_bias", "temperature", -0.0852, 600.0),
    "L+3s": ("sensor_bias", "level", 0.0, 500.0),  # magnitude filled in from the level's bound
    "V+3s": ("actuator_bias", "steam_valve", 1.128, 450.0),
    "V-3s": ("actuator_bias", "steam_valve", -1.128, 600.0),
    # 6 σ of one window: what the onset search's threshold (17.6) isolates in 19 of 20 (5.84 σ, closed form)
    "T+6s": ("sensor_bias", "temperature", 0.1704, 500.0),
    "T-6s": ("sensor_bias", "temperature", -0.1704, 600.0),
}
DRIFT_CASES: dict[str, tuple[str, float, float, float]] = {  # name → (signal, magnitude, at_s, ramp_s)
    "hot+0.43/200s": ("hot_water_setpoint", 0.43, 500.0, 200.0),
    "hot-0.43/200s": ("hot_water_setpoint", -0.43, 500.0, 200.0),
    "hot+0.43/600s": ("hot_water_setpoint", 0.43, 500.0, 600.0),
    "cold+4.1/200s": ("cold_water_temperature", 4.1, 500.0, 200.0),
    "cold-4.1/400s": ("cold_water_temperature", -4.1, 500.0, 400.0),
}
DRIFT_DURATION_S = 2500.0
END_WINDOWS = 5  # the end: the last 5 N scans (the ramps are over by 1100 s)


def bound(model: InnovationsModel, kind: str, signal: str, rows: int) -> float:
    """σ = 1/√C: C = Σ g(j)ᵀ Ve⁻¹ g(j) over `rows` innovations from the onset (actuator: G(1…rows))."""
    sig_kind = "actuator" if kind == "actuator_bias" else "sensor"
    names = model.input_names if sig_kind == "actuator" else model.output_names
    g, _ = signatures(model.phi, model.gamma, model.c, model.k, rows + 1, sig_kind)  # type: ignore[arg-type]
    col = g[:, :, names.index(signal)]
    col = col[1 : rows + 1] if sig_kind == "actuator" else col[:rows]
    return float(1 / np.sqrt(np.einsum("ja,ab,jb->", col, np.linalg.inv(model.ve), col)))


def csth_setup(faults: list[dict[str, Any]], duration_s: float, ftcs: FtcsConfig) -> sim.Setup:
    scenario = parse_scenario({"plant": {"kind": "csth", "seed": 7, "duration_s": duration_s}, "faults": faults})
    setup = sim.make_setup(scenario, model_io.load(sim.default_model_path("csth")))
    return replace(setup, ftcs=ftcs)


def in_force(events: list[dict[str, Any]], key: str, until_s: float) -> tuple[float, list[float] | None]:
    """The compensation of `key` in force at `until_s` and its interval, replayed from the events
    (every event that sets a compensation carries its `cumulative`; a reset sets 0)."""
    value, interval = 0.0, None
    for e in events:
        if e["t_s"] > until_s or "location" not in e:
            continue
        if f"{e['location']['type']}:{e['location']['signal']}" != key:
            continue
        if e["kind"] == "compensation_reset":
            value, interval = 0.0, None
        elif e["kind"] != "compensation_beyond_bound" and "cumulative" in e:
            value, interval = e["cumulative"], e.get("interval_95")
    return value, interval


def _size_trial(job: tuple[sim.Setup, dict[str, Any], int]) -> dict[str, Any]:
    setup, fault, seed = job
    run = sim.simulate(setup, True, seed)
    faults = sim.introduced_faults(setup.scenario, setup.ftcs.disturbance_hypothesis)
    c = sim.classify(run.events, faults)
    key = f"{'actuator' if fault['kind'] == 'actuator_bias' else 'sensor'}:{fault['signal']}"
    value, interval = in_force(run.events, key, fault["at_s"] + CHECK_WINDOWS * setup.window)
    return {"seed": seed, "found": c.found[0], "false": c.false_alarms, "value": value, "interval": interval}


def size_case(name: str, trials: int, base: int, ftcs: FtcsConfig, workers: int, warmup: float = 0.0) -> dict[str, Any]:
    kind, signal, b, at_s = SIZE_CASES[name]
    at_s += warmup
    model = model_io.load(sim.default_model_path("csth"))
    if b == 0.0:  # the level's 3 σ of one window
        b = 3 * bound(model, kind, signal, ftcs.window + 1)
    fault = {"kind": kind, "signal": signal, "at_s": at_s, "magnitude": b}
    setup = csth_setup([fault], at_s + (CHECK_WINDOWS + 1) * ftcs.window, ftcs)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        rows = list(pool.map(_size_trial, [(setup, fault, base + i) for i in range(trials)]))
    sigma = bound(model, kind, signal, BOUND_ROWS)
    found = [r for r in rows if r["found"]]
    err = np.array([r["value"] - b for r in found]) / sigma
    covered = sum(r["interval"] is not None and r["interval"][0] <= b <= r["interval"][1] for r in rows)
    widths = [(r["interval"][1] - r["interval"][0]) / (2 * 1.959964 * sigma) for r in rows if r["interval"]]
    out = {"case": name, "b": b, "sigma": sigma, "isolated": len(found), "trials": trials,
           "false": sum(r["false"] for r in rows), "covered": covered,
           "mean": float(err.mean()) if err.size else np.nan,
           "sd": float(err.std(ddof=1)) if err.size > 1 else np.nan,
           "worst": float(np.max(np.abs(err))) if err.size else np.nan,
           "width": float(np.mean(widths)) if widths else np.nan,
           "values": [r["value"] for r in rows]}
    print(f"{name:7s} b {b:+.4f} σ {sigma:.4f}: isolated {len(found)}/{trials}, false {out['false']}; 10N: "
          f"mean {out['mean']:+.2f} σ, sd {out['sd']:.2f} σ, worst {out['worst']:.2f} σ, covers "
          f"{covered}/{trials}, width {out['width']:.2f}× the bound's", flush=True)
    return out


def _drift_trial(job: tuple[sim.Setup, int, bool]) -> dict[str, Any]:
    setup, seed, ftcs_on = job
    run = sim.simulate(setup, ftcs_on, seed)
    tail = slice(len(run.t_s) - END_WINDOWS * setup.window, None)
    kinds: dict[str, int] = {}
    for e in run.events:
        if e["kind"] == "fault_isolated":
            kinds[e["location"]["type"]] = kinds.get(e["location"]["type"], 0) + 1
        elif e["kind"] not in ("fdt_alarm", "fct_rejected", "fault_confirmed", "fault_isolated",
                               "compensation_applied"):
            kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
    sensor = {k: v for k, v in run.compensation_final.items() if k.startswith("sensor:") and v != 0.0}
    offset = (run.y_true[tail] - run.setpoint[tail]).mean(axis=0)
    return {"seed": seed, "kinds": kinds, "sensor": sensor, "offset": offset.tolist()}


def drift_case(name: str, trials: int, base: int, ftcs: FtcsConfig, workers: int) -> dict[str, Any]:
    signal, magnitude, at_s, ramp_s = DRIFT_CASES[name]
    fault = {"kind": "disturbance_ramp", "signal": signal, "at_s": at_s, "ramp_s": ramp_s, "magnitude": magnitude}
    setup = csth_setup([fault], DRIFT_DURATION_S, ftcs)
    model = setup.model
    sigma = np.array([bound(model, "sensor_bias", n, BOUND_ROWS) for n in model.output_names])
    with ProcessPoolExecutor(max_workers=workers) as pool:
        on = list(pool.map(_drift_trial, [(setup, base + i, True) for i in range(trials)]))
        off = list(pool.map(_drift_trial, [(setup, base + i, False) for i in range(trials)]))
    kept = [r for r in on if r["sensor"]]
    z_on = np.abs(np.array([r["offset"] for r in on])) / sigma
    z_off = np.abs(np.array([r["offset"] for r in off])) / sigma
    z_ftcs = np.abs(np.array([a["offset"] for a in on]) - np.array([b["offset"] for b in off])) / sigma
    kinds: dict[str, int] = {}
    for r in on:
        for k, v in r["kinds"].items():
            kinds[k] = kinds.get(k, 0) + v
    within = int(np.sum(np.all(z_on <= 2, axis=1)))
    print(f"{name}: sensor compensation in force at the end {len(kept)}/{trials} "
          f"{[(r['seed'], r['sensor']) for r in kept]}; events {kinds}; |offset| at the end (σ of "
          f"{model.output_names}): FTCS on max {z_on.max(axis=0).round(2).tolist()}, median "
          f"{np.median(z_on, axis=0).round(2).tolist()}, within 2 σ {within}/{trials}; FTCS off max "
          f"{z_off.max(axis=0).round(2).tolist()}, within 2 σ {int(np.sum(np.all(z_off <= 2, axis=1)))}/{trials}; "
          f"the FTCS's part max {z_ftcs.max(axis=0).round(2).tolist()}, within 2 σ "
          f"{int(np.sum(np.all(z_ftcs <= 2, axis=1)))}/{trials}", flush=True)
    return {"case": name, "kept": len(kept), "within": within, "kinds": kinds}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["sizes", "drifts"])
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--base", type=int, default=7, help="plant seed of the first trial")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    p.add_argument("--warmup", type=float, default=0.0, help="sizes: start the fault this many seconds later")
    p.add_argument("--disturbance-hypothesis", choices=["on", "off"], default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an FtcsConfig field (JSON value)")
    args = p.parse_args(argv)
    import json

    overrides: dict[str, Any] = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    if args.disturbance_hypothesis is not None:
        overrides["disturbance_hypothesis"] = args.disturbance_hypothesis == "on"
    ftcs = FtcsConfig.csth(**overrides)
    print(f"FTCS overrides {overrides}; seeds {args.base}–{args.base + args.trials - 1}", flush=True)
    table = SIZE_CASES if args.what == "sizes" else DRIFT_CASES
    names = list(table) if args.cases is None else args.cases.split(",")
    for name in names:
        if args.what == "sizes":
            size_case(name, args.trials, args.base, ftcs, args.workers, args.warmup)
        else:
            drift_case(name, args.trials, args.base, ftcs, args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
