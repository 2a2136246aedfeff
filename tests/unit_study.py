"""Measurement script for issue 28's figures (a unit's first day: bad transmitters, feedforward, the
read-back watch); lock-step runs of the service's own scan (`apc simulate`'s), printed, nothing asserted.
docs/reliability.md, docs/mpc.md and docs/ftcs.md quote its output.

    PYTHONPATH=. python tests/unit_study.py dropout [--seeds 7,8,9]
    PYTHONPATH=. python tests/unit_study.py feedforward [--trials 20]
    PYTHONPATH=. python tests/unit_study.py detection [--trials 20] [--config built-in|unmeasured] [--linear-valve]
    PYTHONPATH=. python tests/unit_study.py readback

`dropout`: the built-in configuration on scenarios/csth-temperature-dropout.toml against the same seed without
the fault: the level's ISE over the dropout (400–460 s) with and without, fallbacks, the temperature CV's
take-out and return, isolations; then with `critical = true` on the temperature. `feedforward`: the
regulatory run (hot-water setpoint +1 mA at 500 s), CMPC with the paper's tuning, FTCS off, the shipped
model (hot-water flow measured) against the paper's (unmeasured), ISE per output over seeds 7 …. `detection`:
the built-in configuration's FTCS on the regulatory run (false isolations, FAI) and on the steam valve
+1.5 mA at 600 s, +2 mA at 350 s (the shipped scenario) and the temperature sensor +0.4 mA (PST);
`--config unmeasured`: the same configuration on the paper's model; `--linear-valve`: the emulator's steam
valve table replaced by its tangent at the operating point (a diagnosis: the models identified on that
plant first, then the runs). `readback`: scenarios/csth-steam-valve-local.toml, when the steam valve goes
out of service.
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
from service.commands.simulate.setup import setup_from_config
from service.config import ServiceConfig, load_config
from service.config.paths import shipped_model_path

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
BUILTIN = ROOT / "examples" / "csth-service.toml"


def linear_valve() -> None:
    """The CSTH's steam valve table replaced by its tangent at 11.8 mA (1.41 kW/mA), in this process."""
    import plant_emulator.csth.equilibrium as equilibrium
    import plant_emulator.csth.plant as plant
    from plant_emulator.csth.tables import STEAM_TABLE

    w0 = STEAM_TABLE(11.8)
    plant.STEAM_TABLE = equilibrium.STEAM_TABLE = lambda u: max(0.0, w0 + 1.41 * (u - 11.8))


def _config(model_path: Path, **changes: Any) -> ServiceConfig:
    cfg = load_config(BUILTIN)
    return cfg.model_copy(update={"model": model_path, **changes})


def _variant(name: str, faults: list[dict[str, Any]] | None = None, **plant: Any) -> Any:
    data = load_scenario(SCENARIOS / f"{name}.toml").model_dump(exclude_none=True)
    data["plant"].update(plant)
    if faults is not None:
        data["faults"] = faults
    return parse_scenario(data, name)


def _run(job: tuple[sim.Setup, bool, int]) -> sim.ClosedLoopRun:
    setup, ftcs, seed = job
    return sim.simulate(setup, ftcs, seed)


def _runs(setup: sim.Setup, ftcs: bool, seeds: list[int], workers: int) -> list[sim.ClosedLoopRun]:
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_run, [(setup, ftcs, s) for s in seeds]))


def dropout(seeds: list[int], workers: int) -> None:
    cfg = _config(shipped_model_path("csth"))
    model = model_io.load(cfg.model)
    window = slice(400, 460)
    for label, config in (("critical = false (default)", cfg),
                          ("critical = true", cfg.model_copy(update={"bad_data": cfg.bad_data.model_validate(
                              {"cvs": {"temperature": {"critical": True}}})}))):
        faulty = setup_from_config(_variant("csth-temperature-dropout"), config, model)
        clean = setup_from_config(_variant("csth-temperature-dropout", faults=[]), config, model)
        print(f"{label}:")
        for seed, a, b in zip(seeds, _runs(faulty, True, seeds, workers), _runs(clean, True, seeds, workers),
                              strict=True):
            ise = [float(np.sum((r.y_true[window, 0] - r.setpoint[window, 0]) ** 2)) for r in (a, b)]
            kinds = [(e["kind"], e.get("variable", e.get("location")), e["t_s"]) for e in a.events
                     if e["kind"] in ("variable_taken_out", "variable_restored", "fallback_entered", "fallback_left",
                                      "fault_isolated", "fault_confirmed")]
            print(f"  seed {seed}: level ISE 400–460 s {ise[0]:.4f} with the dropout, {ise[1]:.4f} without "
                  f"({100 * (ise[0] / ise[1] - 1):+.1f} %); scans without a sample used {a.held_scans}; {kinds}")


def feedforward(trials: int, workers: int) -> None:
    scenario = load_scenario(SCENARIOS / "csth-regulatory.toml")
    seeds = [scenario.plant.seed + i for i in range(trials)]
    ise = {}
    for label, path in (("measured (models/csth.json)", shipped_model_path("csth")),
                        ("unmeasured (models/csth-unmeasured.json)", sim.default_model_path("csth"))):
        setup = sim.make_setup(scenario, model_io.load(path))
        ise[label] = np.array([sim.ise(r.y_true, r.setpoint) for r in _runs(setup, False, seeds, workers)])
    ia, ib = ise.values()
    for label, v in ise.items():
        print(f"{label}: mean ISE level {v[:, 0].mean():.3f}, temperature {v[:, 1].mean():.3f} mA² "
              f"(seeds {seeds[0]}–{seeds[-1]})")
    ratio = ia.mean(axis=0) / ib.mean(axis=0)
    per_seed = ia / ib
    print(f"ratio of the means: level {ratio[0]:.3f}, temperature {ratio[1]:.3f}; per seed level "
          f"{per_seed[:, 0].min():.2f}–{per_seed[:, 0].max():.2f}, temperature {per_seed[:, 1].min():.2f}–"
          f"{per_seed[:, 1].max():.2f}")


DETECTION = [("regulatory (hot-water setpoint +1 mA at 500 s)", "csth-regulatory", None),
             ("steam valve +1.5 mA at 600 s", "csth-steam-valve-bias",
              [{"kind": "actuator_bias", "signal": "steam_valve", "at_s": 600, "magnitude": 1.5}]),
             ("steam valve +2 mA at 350 s", "csth-steam-valve-bias", None),
             ("temperature sensor +0.4 mA at 500 s", "csth-temperature-bias", None)]


def detection(trials: int, which: str, workers: int, linear: bool) -> None:
    if linear:
        linear_valve()
    path = shipped_model_path("csth") if which == "built-in" else sim.default_model_path("csth")
    model = model_io.load(path)
    if linear:  # the models of the plant with the linear valve, identified by the shipped recipes
        from service.commands.identify import SHIPPED, identify_recipe

        model = identify_recipe(SHIPPED["csth" if which == "built-in" else "csth-unmeasured"])[0]
    cfg = _config(path)
    print(f"{which} configuration, model {path.name}{' re-identified on the linear valve' if linear else ''}")
    for label, name, faults in DETECTION:
        scenario = _variant(name, faults, duration_s=1700) if faults else load_scenario(SCENARIOS / f"{name}.toml")
        setup = replace(setup_from_config(scenario, cfg, model), base_seed=7)
        doc, _ = sim.study(setup, trials, True, workers=workers, progress=False)
        s = doc["summary"]
        print(f"  {label}: PST {s['pst']} {s['pst_by_fault']}, false isolations {s['false_alarms']}, "
              f"FAI {s['fai']:.3f} (seeds 7–{6 + trials})")


def readback() -> None:
    cfg = _config(shipped_model_path("csth"))
    setup = setup_from_config(load_scenario(SCENARIOS / "csth-steam-valve-local.toml"), cfg, model_io.load(cfg.model))
    run = sim.simulate(setup, True, 7)
    taken = [(e["variable"], e["t_s"], round(e["command"] - e["readback"], 4)) for e in run.events
             if e["kind"] == "readback_mismatch"]
    print(f"local_override of steam_valve at 400 s: readback_mismatch {taken} "
          f"(mismatch_scans {cfg.readback.mismatch_scans}, tolerance {cfg.readback.tolerance})")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["dropout", "feedforward", "detection", "readback"])
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seeds", default="7,8,9,10,11")
    p.add_argument("--config", choices=["built-in", "unmeasured"], default="built-in")
    p.add_argument("--linear-valve", action="store_true")
    p.add_argument("--workers", type=int, default=1)
    args = p.parse_args(argv)
    if args.what == "dropout":
        dropout([int(s) for s in args.seeds.split(",")], args.workers)
    elif args.what == "feedforward":
        feedforward(args.trials, args.workers)
    elif args.what == "detection":
        detection(args.trials, args.config, args.workers, args.linear_valve)
    else:
        readback()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
