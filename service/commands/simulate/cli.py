"""`apc simulate`: flags → `SimulationSettings` → a study → the JSON document (and a recording)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from apc_common.errors import describe
from plant_emulator.scenario import ScenarioError
from service.commands.simulate.metrics import introduced_faults, match_isolation
from service.commands.simulate.setup import Setup, SimulationSettings, model_path, setup_from_settings
from service.commands.simulate.study import study
from service.config import load_config
from service.core.estimator import Formulation


def _on_off(value: str) -> bool:
    if value not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, not {value!r}")
    return value == "on"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, type=Path, help="scenario TOML file")
    parser.add_argument("--controller", choices=[f.value for f in Formulation], default="cmpc")
    parser.add_argument("--ftcs", type=_on_off, default=True, metavar="on|off")
    parser.add_argument("--disturbance-hypothesis", type=_on_off, default=False, metavar="on|off")
    parser.add_argument("--trials", type=int, default=1, help="Monte Carlo trials (seed + i for trial i)")
    parser.add_argument("--model", type=Path, help="innovations model (default: the config's, else "
                        "models/<plant>.json)")
    parser.add_argument("--config", type=Path, help="service TOML: run its controller, FTCS and setpoints "
                        "(required for a user's plant: [plant] kind = \"model\" or \"python\")")
    parser.add_argument("--seed", type=int, help="plant seed of trial 0 (default: the scenario's)")
    parser.add_argument("--workers", type=int, default=2, help="processes for the trials")
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the results as JSON")
    parser.add_argument("--rrd", type=Path, metavar="OUT", help="write trial 0 as a Rerun recording")
    parser.add_argument("--quiet", action="store_true", help="no progress or summary on stderr")


def settings_from_args(args: argparse.Namespace) -> SimulationSettings:
    """The command line as settings; a bad value is a ValueError naming its flag."""
    try:
        return SimulationSettings(
            scenario=args.scenario, controller=args.controller, ftcs=args.ftcs,
            disturbance_hypothesis=args.disturbance_hypothesis, model=args.model, trials=args.trials,
            seed=args.seed, workers=args.workers, config=args.config,
        )
    except ValidationError as err:
        field, _, problem = describe(err).partition(": ")
        raise ValueError(f"--{field.replace('_', '-')}: {problem}") from None


def document(settings: SimulationSettings, setup: Setup) -> dict[str, Any]:
    """The header of the JSON output: what was run."""
    model = setup.model
    return {
        "scenario": str(settings.scenario), "plant": setup.scenario.plant.kind,
        "controller": settings.controller.value, "ftcs": settings.ftcs,
        # In force: the flag's, or a config's [ftcs] disturbance_hypothesis.
        "disturbance_hypothesis": setup.ftcs.disturbance_hypothesis,
        "model": str(model_path(settings, setup.scenario, None if settings.config is None
                                else load_config(settings.config))),
        "config": None if settings.config is None else str(settings.config),
        "seed": setup.base_seed, "sample_time_s": model.sample_time_s,
        "output_names": list(model.output_names), "input_names": list(model.input_names),
        "window": setup.window,
    }


def isolation_table(setup: Setup, events: list[dict[str, Any]], in_force: dict[str, float]) -> list[str]:
    """Trial 0's isolations, one line each: the onset and confirmation times, the location, the size at
    isolation with its 95 % interval, the compensation in force at the end, and whether it is one of the
    scenario's faults (else a false alarm); the JSON's events have the rest."""
    faults = introduced_faults(setup.scenario, setup.ftcs.disturbance_hypothesis)
    rows = [["onset s", "confirmed s", "location", "size", "95 % interval", "in force", "fault"]]
    for ev in (e for e in events if e["kind"] == "fault_isolated"):
        where = f"{ev['location']['type']}:{ev['location']['signal']}"
        ci = ev.get("interval_95")
        rows.append([f"{ev['occurred_s']:g}", f"{ev['confirmed_s']:g}", where, f"{ev['magnitude']:.4g}",
                     "-" if ci is None else f"[{ci[0]:.4g}, {ci[1]:.4g}]",
                     f"{in_force[where]:.4g}" if where in in_force else "-",
                     "false alarm" if match_isolation(ev, faults) is None else "yes"])
    if len(rows) == 1:
        return []
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(c.rjust(w) if i in (0, 1, 3, 5) else c.ljust(w) for i, (c, w) in
                      enumerate(zip(r, widths, strict=True))).rstrip() for r in rows]


def run(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
        setup = setup_from_settings(settings)
    except (ScenarioError, ValueError, OSError) as err:
        print(f"apc simulate: {err}", file=sys.stderr)
        return 2
    if args.json is not None and not args.json.parent.is_dir():  # found out now, not after the whole run
        print(f"apc simulate: --json: {args.json.parent} is not a directory", file=sys.stderr)
        return 2
    doc, rate = study(setup, settings.trials, settings.ftcs, settings.workers, progress=not args.quiet)
    out = document(settings, setup) | doc
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    if not args.quiet:
        m = out["metrics"]
        ise_text = ", ".join(f"{k} {v:.4g}" for k, v in m["ise"].items())
        print(f"J {m['J']:.4g}; ISE {ise_text}; isolations {out['isolations']['isolations']} "
              f"(false {out['isolations']['false_alarms']}); {rate:.0f} scans/s", file=sys.stderr)
        for line in isolation_table(setup, out["events"], out["compensation_final"]):
            print(line, file=sys.stderr)
        if "summary" in out:
            s = out["summary"]
            print(f"PST {s['pst']}, FAI {s['fai']:.4g}, PI {s['pi']}, b̂ {s['bias_estimate']}", file=sys.stderr)
    if args.rrd:
        try:
            from service.commands.simulate.recording import write_rrd  # the Rerun adapter, only when asked

            write_rrd(setup, settings.ftcs, setup.base_seed, args.rrd)
        except (ImportError, OSError, ValueError, TypeError) as err:
            print(f"apc simulate: --rrd: {err}", file=sys.stderr)
            return 1
    return 0
