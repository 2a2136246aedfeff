"""Trials and Monte Carlo studies: trial i of a study uses plant seed = base seed + i for every
controller, so compared controllers see identical noise realisations; trials run in worker
processes and are ordered by trial, so a study's document does not depend on the workers."""

from __future__ import annotations

import math
import sys
import time
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from contextlib import ExitStack
from typing import Any

import numpy as np

from service.commands.simulate.loop import ClosedLoopRun, simulate
from service.commands.simulate.metrics import (
    classify,
    cost_j,
    fai,
    introduced_faults,
    ise,
    max_abs_dev,
    performance_index,
    pst,
)
from service.commands.simulate.setup import Setup


def _named(names: tuple[str, ...], values: np.ndarray) -> dict[str, float]:
    return {n: float(v) for n, v in zip(names, values, strict=True)}


def run_metrics(setup: Setup, run: ClosedLoopRun) -> dict[str, Any]:
    names = setup.model.output_names
    return {
        "ise": _named(names, ise(run.y_true, run.setpoint)),
        "J": cost_j(run.y_true, run.setpoint, run.u, setup.model.u0, np.asarray(setup.mpc.we),
                    np.asarray(setup.mpc.wu)),
        "max_abs_dev": _named(names, max_abs_dev(run.y_true, run.setpoint)),
    }


def optimizer_metrics(setup: Setup, run: ClosedLoopRun) -> dict[str, Any]:
    """The steady-state layer's figures of a run (null without one): its targets at the end, by name, and the
    mean of its objective_now over the scans it ran (the economics the run achieved)."""
    model = setup.model
    obj = run.optimizer_objective
    ran = None if obj is None else obj[np.isfinite(obj)]
    return {"ss_target_final": run.ss_target_final(model.input_names, model.output_names),
            "optimizer_objective_mean": None if ran is None or ran.size == 0 else float(ran.mean())}


def trial(setup: Setup, index: int, ftcs_enabled: bool, compare: bool) -> dict[str, Any]:
    """Trial `index` (plant seed base + index): its metrics and events, and with `compare` also the
    same realisation with FTCS off (conventional) and the PI."""
    seed = setup.base_seed + index
    run = simulate(setup, ftcs_enabled, seed)
    faults = introduced_faults(setup.scenario, setup.ftcs.disturbance_hypothesis)
    c = classify(run.events, faults)
    out: dict[str, Any] = {
        "trial": index, "seed": seed, "samples": len(run.t_s), **run_metrics(setup, run),
        "isolations": c.isolations, "unisolated": c.unisolated, "false_alarms": c.false_alarms,
        "found": {f.key: hit for f, hit in zip(faults, c.found, strict=True)},
        "bias_estimate": c.estimates[0] if faults and c.found[0] else None,
        "held_scans": run.held_scans, "clipped": run.clipped, "compensation_final": run.compensation_final,
        "compensation_interval_95": run.compensation_interval_95,
        **optimizer_metrics(setup, run), "events": run.events,
    }
    if compare:
        conv = simulate(setup, False, seed)
        conv_ise = ise(conv.y_true, conv.setpoint)
        out["conventional"] = run_metrics(setup, conv)
        out["pi"] = _named(setup.model.output_names, performance_index(ise(run.y_true, run.setpoint), conv_ise))
    return out


def _trial_job(job: tuple[Setup, int, bool, bool]) -> dict[str, Any]:
    return trial(*job)


def _mean_std(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0}


def summarise(setup: Setup, per_trial: list[dict[str, Any]]) -> dict[str, Any]:
    """PST, FAI, PI, bias estimate and metric means over trials (all from the per-trial results)."""
    names = setup.model.output_names
    faults = introduced_faults(setup.scenario, setup.ftcs.disturbance_hypothesis)
    nt = len(per_trial)
    false_alarms = sum(t["false_alarms"] for t in per_trial)
    summary: dict[str, Any] = {
        "pst": pst([all(t["found"].values()) for t in per_trial]) if faults else None,
        "pst_by_fault": {f.key: pst([t["found"][f.key] for t in per_trial]) for f in faults},
        "false_alarms": false_alarms,
        "fai": fai(false_alarms, per_trial[0]["samples"], setup.window, nt),
        "unisolated": sum(t["unisolated"] for t in per_trial),
        "ise": {n: _mean_std([t["ise"][n] for t in per_trial]) for n in names},
        "J": _mean_std([t["J"] for t in per_trial]),
        "max_abs_dev": {n: _mean_std([t["max_abs_dev"][n] for t in per_trial]) for n in names},
        "pi": None, "bias_estimate": None,
    }
    if "pi" in per_trial[0]:
        summary["pi"] = {n: _mean_std([t["pi"][n] for t in per_trial]) for n in names}
        summary["conventional"] = {
            "ise": {n: _mean_std([t["conventional"]["ise"][n] for t in per_trial]) for n in names},
            "J": _mean_std([t["conventional"]["J"] for t in per_trial]),
        }
    estimates = [t["bias_estimate"] for t in per_trial if t["bias_estimate"] is not None]
    if estimates:
        summary["bias_estimate"] = _mean_std(estimates) | {"trials": len(estimates)}
    return summary


def run_trials(
    setup: Setup, trials: int, ftcs_enabled: bool, workers: int = 2, progress: bool = True, label: str = "",
    pi: bool = True, pool: Executor | None = None,
) -> tuple[list[dict[str, Any]], float]:
    """Trials 0 … trials−1 (ordered by trial), and the throughput in scans per second.

    With FTCS on, more than one trial and `pi`, each trial also runs the conventional controller (for
    PI). `pool`: the worker processes to use (a caller's, kept across studies), else `workers` new ones.
    """
    compare = ftcs_enabled and trials > 1 and pi
    jobs = [(setup, i, ftcs_enabled, compare) for i in range(trials)]
    start = time.perf_counter()
    results: list[dict[str, Any] | None] = [None] * trials
    if pool is None and (workers == 1 or trials == 1):
        for i, job in enumerate(jobs):
            results[i] = _trial_job(job)
            _progress(progress, label, i + 1, trials)
    else:
        with ExitStack() as stack:
            if pool is None:
                pool = stack.enter_context(ProcessPoolExecutor(max_workers=workers))
            futures = {pool.submit(_trial_job, job): job[1] for job in jobs}
            for done, fut in enumerate(as_completed(futures), start=1):
                results[futures[fut]] = fut.result()
                _progress(progress, label, done, trials)
    elapsed = time.perf_counter() - start
    scans = sum(t["samples"] * (2 if compare else 1) for t in results)
    return results, scans / elapsed if elapsed > 0 else math.inf


def _progress(show: bool, label: str, done: int, total: int) -> None:
    if show:
        end = "\n" if done == total else ""
        print(f"\r{label}trial {done}/{total}", end=end, file=sys.stderr, flush=True)


def study(setup: Setup, trials: int, ftcs_enabled: bool, workers: int = 2, progress: bool = True,
          label: str = "", pi: bool = True, pool: Executor | None = None) -> tuple[dict[str, Any], float]:
    """The JSON document of `apc simulate` (without its header), and the throughput (scans/s); `pi` and
    `pool` as for `run_trials`."""
    per_trial, rate = run_trials(setup, trials, ftcs_enabled, workers, progress, label, pi, pool)
    first = per_trial[0]
    doc: dict[str, Any] = {
        "events": first["events"],
        "metrics": {k: first[k] for k in ("ise", "J", "max_abs_dev", "ss_target_final", "optimizer_objective_mean")},
        "isolations": {k: first[k] for k in ("isolations", "unisolated", "false_alarms", "found",
                                             "bias_estimate")},
        "held_scans": first["held_scans"], "clipped": first["clipped"],
        "compensation_final": first["compensation_final"],
    }
    if trials > 1:
        doc["trials"] = trials
        doc["summary"] = summarise(setup, per_trial)
        doc["per_trial"] = [{k: v for k, v in t.items() if k != "events"} for t in per_trial]
    return doc, rate

