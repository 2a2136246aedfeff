"""Measurement script for the FTCS bias sizes on the CSTH (issue 20; figures in docs/ftcs.md).

Lock-step runs, CMPC with FTCS, the shipped CSTH model, plant seeds base … base + trials − 1. Per case:
PST (the introduced fault isolated correctly at least once), false isolations, the first
estimate, the compensation in force 10N after the onset with its 95 % interval (within 5 % of a
sensor bias, 10 % of an actuator bias? does the interval cover the introduced bias?), and the
spread of the estimate at each refinement step against its Cramér–Rao bound 1/√C (the standard
error the FTCS reports; z = (b̂ − b)/se should have a standard deviation of 1).

    PYTHONPATH=. python tests/ftcs_study.py sizes [--trials 20] [--precision P] [--max-windows W]
    PYTHONPATH=. python tests/ftcs_study.py detection [--trials 8] [--disturbance-hypothesis on|off]
        [--enabled sensor:level,...]
    PYTHONPATH=. python tests/ftcs_study.py final --scenario scp-sequential [--trials 30]

`sizes` runs the shipped temperature-sensor and steam-valve scenarios, lengthened to 11 windows
after the onset, and two variants (a negative temperature-sensor bias, a steam-valve bias at
another size and time). `detection` runs every shipped CSTH scenario (PST, FAI). Both use the
built-in FtcsConfig.csth(), with the options' overrides (--disturbance-hypothesis, --enabled,
--alpha-isolation, --precision, --max-windows).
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
from plant_emulator.scenario import load_scenario, parse_scenario
from service.commands import simulate as sim
from service.core.ftcs import FtcsConfig

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"

# (name, shipped scenario, overrides of its fault: None = as shipped)
SIZE_CASES: list[tuple[str, str, dict[str, float] | None]] = [
    ("temperature +0.4 mA at 500 s", "csth-temperature-bias", None),
    ("temperature -0.4 mA at 600 s", "csth-temperature-bias", {"magnitude": -0.4, "at_s": 600}),
    ("steam valve +2 mA at 350 s", "csth-steam-valve-bias", None),
    ("steam valve +1.5 mA at 600 s", "csth-steam-valve-bias", {"magnitude": 1.5, "at_s": 600}),
]
DETECTION_CASES = ["csth-temperature-bias", "csth-steam-valve-bias", "csth-steam-valve-bias-3ma",
                   "csth-sequential", "csth-regulatory"]
CHECK_WINDOWS = 10  # the compensation in force this many windows after the onset is checked


def sized_setup(name: str, fault: dict[str, float] | None, ftcs: FtcsConfig) -> tuple[sim.Setup, dict[str, Any]]:
    """The shipped scenario `name` with its single fault changed by `fault`, run long enough to
    check the compensation CHECK_WINDOWS windows after the onset."""
    base = load_scenario(SCENARIOS / f"{name}.toml").model_dump(exclude_none=True)
    (f,) = base["faults"]
    f.update(fault or {})
    base["plant"]["duration_s"] = f["at_s"] + (CHECK_WINDOWS + 1) * ftcs.window
    scenario = parse_scenario(base, name)
    model = model_io.load(sim.default_model_path("csth"))
    setup = sim.make_setup(scenario, model)
    return replace(setup, ftcs=ftcs), f


def _sizes_trial(job: tuple[sim.Setup, dict[str, Any], int]) -> dict[str, Any]:
    setup, fault, seed = job
    run = sim.simulate(setup, True, seed)
    kind = "actuator" if fault["kind"] == "actuator_bias" else "sensor"
    key = f"{kind}:{fault['signal']}"
    faults = sim.introduced_faults(setup.scenario, setup.ftcs.disturbance_hypothesis)
    c = sim.classify(run.events, faults)
    isolated = [e for e in run.events if e["kind"] == "fault_isolated" and sim.match_isolation(e, faults) == 0]
    applied = [e for e in run.events if e["kind"] == "compensation_applied" and
               f"{e['location']['type']}:{e['location']['signal']}" == key]
    check_t = fault["at_s"] + CHECK_WINDOWS * setup.window
    in_force = [e for e in applied if e["t_s"] <= check_t]
    return {
        "seed": seed, "found": c.found[0], "false_alarms": c.false_alarms,
        "first": isolated[0]["magnitude"] if isolated else None,
        "first_interval": isolated[0]["interval_95"] if isolated else None,
        "at_check": in_force[-1]["cumulative"] if in_force else 0.0,
        "interval_at_check": in_force[-1]["interval_95"] if in_force else None,
        "steps": [(e["t_s"] - fault["at_s"], e["cumulative"], e["interval_95"]) for e in applied],
    }


def sizes(trials: int, ftcs: FtcsConfig, workers: int) -> None:
    print(f"FTCS: {ftcs.model_dump(exclude={'enabled', 'compensation_bounds'})}")
    for label, name, change in SIZE_CASES:
        setup, fault = sized_setup(name, change, ftcs)
        jobs = [(setup, fault, setup.base_seed + i) for i in range(trials)]
        with ProcessPoolExecutor(max_workers=workers) as pool:
            rows = list(pool.map(_sizes_trial, jobs))
        report_sizes(label, fault, setup, rows)


def report_sizes(label: str, fault: dict[str, Any], setup: sim.Setup, rows: list[dict[str, Any]]) -> None:
    b = fault["magnitude"]
    tolerance = 0.10 if fault["kind"] == "actuator_bias" else 0.05
    found = [r for r in rows if r["found"]]
    first = np.array([r["first"] for r in found]) / b - 1
    final = np.array([r["at_check"] for r in rows]) / b - 1  # a seed that never isolated it: −100 %
    final_found = np.array([r["at_check"] for r in found]) / b - 1
    covered = [r["interval_at_check"] is not None and r["interval_at_check"][0] <= b <= r["interval_at_check"][1]
               for r in rows]
    first_cov = [r["first_interval"][0] <= b <= r["first_interval"][1] for r in found]
    n = len(rows)
    print(f"\n{label} (seeds {rows[0]['seed']}–{rows[-1]['seed']}): PST {100 * len(found) / n:.0f}, "
          f"false isolations {sum(r['false_alarms'] for r in rows)}")
    print(f"  first estimate: mean error {100 * first.mean():+.1f} %, sd {100 * first.std(ddof=1):.1f} %, "
          f"interval covers {sum(first_cov)}/{len(found)}")
    print(f"  in force {CHECK_WINDOWS}N after the onset: within {100 * tolerance:.0f} %: "
          f"{int(np.sum(np.abs(final) <= tolerance))}/{n}, interval covers {sum(covered)}/{n}; over the "
          f"{len(found)} isolated: mean error {100 * final_found.mean():+.2f} %, "
          f"sd {100 * final_found.std(ddof=1):.2f} %")
    # The spread at each refinement step (k windows after the isolation) against the reported
    # standard error (the Cramér–Rao bound of the window from the onset).
    by_step: dict[int, list[tuple[float, float]]] = {}
    for r in rows:
        for k, (_, value, (low, high)) in enumerate(r["steps"]):
            by_step.setdefault(k, []).append((value, (high - low) / (2 * 1.959964)))
    for k, pairs in sorted(by_step.items()):
        if len(pairs) < max(5, n // 2):
            break
        v, se = np.array(pairs).T
        z = (v - b) / se
        print(f"  step {k}: {len(v)} seeds, sd {v.std(ddof=1):.4f}, mean se (CRB) {se.mean():.4f}, "
              f"ratio {v.std(ddof=1) / se.mean():.2f}, sd of z {z.std(ddof=1):.2f}, mean {v.mean():.4f}")


def detection(trials: int, ftcs: FtcsConfig, workers: int) -> None:
    print(f"FTCS: {ftcs.model_dump(exclude={'compensation_bounds'})}")
    model = model_io.load(sim.default_model_path("csth"))
    for name in DETECTION_CASES:
        setup = replace(sim.make_setup(load_scenario(SCENARIOS / f"{name}.toml"), model), ftcs=ftcs)
        doc, _ = sim.study(setup, trials, True, workers=workers, progress=False)
        s = doc["summary"]
        est = s["bias_estimate"]
        first = "-" if est is None else f"{est['mean']:.3f} ± {est['std']:.3f}"
        print(f"{name}: PST {s['pst']} {s['pst_by_fault']}, false isolations {s['false_alarms']}, "
              f"FAI {s['fai']:.3f}, unisolated {s['unisolated']}, first estimate {first}")


def _final_trial(job: tuple[sim.Setup, int]) -> tuple[bool, float, float]:
    setup, seed = job
    run = sim.simulate(setup, True, seed)
    first = sim.introduced_faults(setup.scenario, setup.ftcs.disturbance_hypothesis)[0]
    c = sim.classify(run.events, [first])
    applied = [e["cumulative"] for e in run.events if e["kind"] == "compensation_applied"
               and (e["location"]["type"], e["location"]["signal"]) == (first.type, first.signal)]
    return c.found[0], c.estimates[0], applied[-1] if applied else 0.0


def final(name: str, trials: int, workers: int) -> None:
    """Any shipped scenario with its plant's preset: the first fault's isolated size (the sum of its
    correct isolations, as `apc simulate` reports it) and the compensation in force at the end."""
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    setup = sim.make_setup(scenario, model_io.load(sim.default_model_path(scenario.plant.kind)))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        rows = list(pool.map(_final_trial, [(setup, setup.base_seed + i) for i in range(trials)]))
    found = np.array([(b, f) for hit, b, f in rows if hit])
    print(f"{name}: first fault found {len(found)}/{trials}; isolated size {found[:, 0].mean():.4f} "
          f"({found[:, 0].std(ddof=1):.4f}), compensation at the end {found[:, 1].mean():.4f} "
          f"({found[:, 1].std(ddof=1):.4f})")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["sizes", "detection", "final"])
    p.add_argument("--scenario", default="scp-sequential", help="final: a shipped scenario's name")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--precision", type=float, default=None, help="refinement_precision (default: the preset's)")
    p.add_argument("--max-windows", type=int, default=None, help="refinement_max_windows (default: the preset's)")
    p.add_argument("--disturbance-hypothesis", choices=["on", "off"], default=None)
    p.add_argument("--alpha-isolation", type=float, default=None)
    p.add_argument("--enabled", default=None, help="comma-separated hypotheses (default: the preset's)")
    args = p.parse_args(argv)
    dh = None if args.disturbance_hypothesis is None else args.disturbance_hypothesis == "on"
    overrides: dict[str, Any] = {}
    if args.precision is not None:
        overrides["refinement_precision"] = args.precision
    if args.max_windows is not None:
        overrides["refinement_max_windows"] = args.max_windows
    if dh is not None:
        overrides["disturbance_hypothesis"] = dh
    if args.alpha_isolation is not None:
        overrides["alpha_isolation"] = args.alpha_isolation
    if args.enabled is not None:
        overrides["enabled"] = args.enabled.split(",")
    if args.what == "final":
        final(args.scenario, args.trials, args.workers)
    else:
        (sizes if args.what == "sizes" else detection)(args.trials, FtcsConfig.csth(**overrides), args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
