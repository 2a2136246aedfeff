"""Measurement script for the divergence guard (issue 20; figures in docs/mpc.md, "The divergence guard").

Lock-step runs with the shipped models and the paper tunings, the guard at its defaults (or the
options' overrides).

    PYTHONPATH=. python tests/guard_study.py scenarios [--seeds 1,2,3,11] [--window W] [--consecutive K]
        [--margin M] [--level L]
    PYTHONPATH=. python tests/guard_study.py unstable [--scenario scp-sensor1-bias] [--on-trip hold]

`scenarios`: every shipped scenario × every formulation × FTCS on and off × plant seeds (scenario seed
+ each); per run the largest window energy and the largest value K windows in a row all exceed, both
over the threshold, the mean of s(k)/r, and the trips; prints the worst of each. `unstable`: the model errors of the
guard's proof (the plant's gain 2.5, 3 and 4 times the model's; the plant's inputs acting 2 and 3
samples earlier than the model believes, `delay_error(+1)` repeated), guard off and on, FTCS off:
J, the output deviation's standard deviation over the last third of the run, and the trips.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from service.commands.simulate import SimulationSettings, run_metrics, setup_from_settings, simulate
from service.core.estimator import Formulation
from service.core.model_error import delay_error, gain_error

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
ERRORS = {"exact": lambda m: m, "gain x2.5": lambda m: gain_error(m, 2.5), "gain x3": lambda m: gain_error(m, 3.0),
          "gain x4": lambda m: gain_error(m, 4.0), "delay +2": lambda m: delay_error(delay_error(m, 1), 1),
          "delay +3": lambda m: delay_error(delay_error(delay_error(m, 1), 1), 1)}


def _run(job: tuple[str, str, bool, int, str, bool, dict[str, Any]]) -> dict[str, Any]:
    scenario, formulation, ftcs, seed, error, guard_on, overrides = job
    s = setup_from_settings(SimulationSettings(scenario=SCENARIOS / f"{scenario}.toml", controller=formulation))
    guard = s.mpc.guard.model_copy(update={"enabled": guard_on, **overrides})
    s = dataclasses.replace(s, model=ERRORS[error](s.model), mpc=s.mpc.model_copy(update={"guard": guard}))
    run = simulate(s, ftcs, s.base_seed + seed)
    dev = (run.y_true - run.setpoint)[2 * len(run.t_s) // 3:]
    out = {"scenario": scenario, "formulation": formulation, "ftcs": ftcs, "seed": seed, "error": error,
           "guard": guard_on, "J": run_metrics(s, run)["J"], "std_last_third": dev.std(axis=0).round(4).tolist(),
           "trips": [(e["scan"], e["formulation"], e["action"]) for e in run.events
                     if e["kind"] == "estimator_diverged"]}
    if run.guard_statistic is not None:
        w, k = guard.window_scans, guard.consecutive_windows
        windows = run.guard_statistic[w - 1::w] / run.guard_threshold
        out["worst_window"] = float(windows.max())
        out["worst_in_a_row"] = float(max(windows[j:j + k].min() for j in range(len(windows) - k + 1)))
        out["mean_score_per_output"] = float(np.nanmean(run.guard_score)) / s.model.r
    return out


def scenarios(args: argparse.Namespace, overrides: dict[str, Any]) -> None:
    names = sorted(p.stem for p in SCENARIOS.glob("*.toml"))
    jobs = [(n, f.value, ftcs, seed, "exact", True, overrides) for n, f, ftcs, seed in
            itertools.product(names, Formulation, (True, False), args.seeds)]
    with ProcessPoolExecutor(args.workers) as pool:
        runs = list(pool.map(_run, jobs))
    trips = [r for r in runs if r["trips"]]
    means = [r["mean_score_per_output"] for r in runs]
    print(f"mean s(k)/r per run: {min(means):.2f} … {max(means):.2f} (1 for white innovations with the model's Ve)")
    for key in ("worst_window", "worst_in_a_row"):
        worst = max(runs, key=lambda r: r[key])
        print(f"{key}: {worst[key]:.3f} of the threshold ({worst['scenario']}, {worst['formulation']}, "
              f"ftcs {'on' if worst['ftcs'] else 'off'}, seed +{worst['seed']})")
    print(f"{len(runs)} runs, {len(trips)} with a trip" + "".join(f"\n  {r}" for r in trips))


def unstable(args: argparse.Namespace, overrides: dict[str, Any]) -> None:
    jobs = [(args.scenario, f.value, False, 0, error, guard, overrides)
            for f, error, guard in itertools.product(Formulation, ERRORS, (False, True))]
    with ProcessPoolExecutor(args.workers) as pool:
        for r in pool.map(_run, jobs):
            print(f"{r['formulation']:8s} {r['error']:10s} guard {'on ' if r['guard'] else 'off'} J {r['J']:8.3g}  "
                  f"std(last third) {r['std_last_third']}  trips {r['trips']}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("study", choices=("scenarios", "unstable"))
    parser.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2, 3, 11])
    parser.add_argument("--scenario", default="scp-sensor1-bias")
    parser.add_argument("--workers", type=int, default=2)
    for flag, name, kind in (("--window", "window_scans", int), ("--consecutive", "consecutive_windows", int),
                             ("--margin", "margin", float), ("--level", "level", float)):
        parser.add_argument(flag, dest=name, type=kind)
    parser.add_argument("--on-trip", dest="on_trip", choices=("switch_to_cmpc", "hold"))
    args = parser.parse_args(argv)
    overrides = {k: getattr(args, k) for k in ("window_scans", "consecutive_windows", "margin", "level", "on_trip")
                 if getattr(args, k) is not None}
    (scenarios if args.study == "scenarios" else unstable)(args, overrides)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
