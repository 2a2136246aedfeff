"""The model-quality watch over seeds (docs/kpi.md, "Measured"): how often `model_quality` is raised, and
which pairs it names, on a plant that matches its model and on ones whose gains moved.

    PYTHONPATH=. python tests/model_quality_study.py [--cases csth,scp,scp-case2,csth-steam30]
        [--seeds 20] [--first-seed S] [--moves] [--ftcs on|off] [--workers 1]

Cases: `csth` (the CSTH of csth-regulatory at its operating point, no disturbance step: the true plant),
`csth-hot-water` (csth-regulatory as shipped: its hot-water step takes the steam valve to about 8.5 mA, where
the plant's steam-to-temperature gain is a third of the model's, docs/kpi.md), `scp` (scp-case1, the true
plant), `scp-case2` (the case-2 gains: the plant's u1 gains are 29–48 % of the model's), `csth-steam30` (the
CSTH at its operating point with a model whose steam-valve gains are 1/1.3 of the shipped one: the plant's
steam-valve gain is 30 % above the model's). `--moves`: an operator moves the setpoints (`MOVES`); without
it the only excitation is the noise and the scenario's disturbance step. Seed i of a case is the
scenario's seed + first-seed + i.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from apc_common import model as model_io
from plant_emulator.scenario import load_scenario
from service.commands.simulate import make_setup, simulate
from service.config import ServiceConfig
from service.config.paths import shipped_model_path
from service.config.sections import KpiSection, ModelQualitySection

ROOT = Path(__file__).resolve().parents[1]
# case → (scenario file, keep its faults, model error (input, ratio) or None)
CASES = {
    "csth": ("csth-regulatory.toml", False, None),
    "csth-hot-water": ("csth-regulatory.toml", True, None),
    "scp": ("scp-case1.toml", True, None),
    "scp-case2": ("scp-case2.toml", True, None),
    "csth-steam30": ("csth-regulatory.toml", False, ("steam_valve", 1.3)),
}
# The operator's setpoint moves with --moves: every `every` samples one CV (in turn) to y0 ± amplitude (the
# sign from the seed), the CVs the controller weighs; none within `quiet` samples after a scenario's
# disturbance step (CSTH 500 s, SCP sample 50), which the controller is rejecting then.
MOVES = {"csth": {"every": 150, "amplitude": {"level": 0.5, "temperature": 0.3}},
         "scp": {"every": 30, "amplitude": {"top_end_point": 0.1, "side_end_point": 0.1}}}


def input_gain_error(model: model_io.InnovationsModel, name: str, ratio: float) -> model_io.InnovationsModel:
    """The controller's model of a plant whose gains from input `name` are `ratio` times the model's."""
    gamma = model.gamma.copy()
    gamma[:, model.input_names.index(name)] /= ratio
    return dataclasses.replace(model, gamma=gamma)


# With --bumps (CSTH): a bump test in manual, as an engineer checks a valve: from 600 s, the steam valve
# stepped ±1 mA about its operating point every 150 s, 24 times (an hour), the level setpoint where it is, then
# auto.
BUMPS = {"start": 600, "every": 150, "count": 24, "input": "steam_valve", "step": 1.0}


def bump_requests(model: model_io.InnovationsModel) -> dict[int, list[dict]]:
    b = BUMPS
    out = {}
    for n in range(b["count"]):
        outputs = {name: float(u0) for name, u0 in zip(model.input_names, model.u0, strict=True)}
        outputs[b["input"]] += b["step"] * (1 if n % 2 == 0 else -1)
        out[b["start"] + n * b["every"]] = [{"op": "set_mode", "mode": "manual", "outputs": outputs}]
    out[b["start"] + b["count"] * b["every"]] = [{"op": "set_mode", "mode": "auto"}]
    return out


def requests(kind: str, model: model_io.InnovationsModel, samples: int, seed: int) -> dict[int, list[dict]]:
    """The setpoint moves of a run: scan → requests."""
    program = MOVES[kind]
    names = list(program["amplitude"])
    rng = np.random.default_rng(seed)
    out = {}
    for n, k in enumerate(range(program["every"], samples, program["every"])):
        name = names[n % len(names)]
        value = model.y0[model.output_names.index(name)] + rng.choice([-1.0, 1.0]) * program["amplitude"][name]
        out[k] = [{"op": "set_setpoint", "signal": name, "value": float(value)}]
    return out


def one(job: tuple[str, int, bool, bool, float | None, tuple[int, int | None] | None, bool]) -> dict:
    case, seed_offset, moves, ftcs, duration, blocks, bumps = job
    file, faults, error = CASES[case]
    scenario = load_scenario(ROOT / "scenarios" / file)
    plant = scenario.plant if duration is None else scenario.plant.model_copy(update={"duration_s": duration})
    scenario = scenario.model_copy(update={"plant": plant, "faults": scenario.faults if faults else []})
    model = model_io.load(shipped_model_path(scenario.plant.kind))
    if error is not None:
        model = input_gain_error(model, *error)
    setup = make_setup(scenario, model)
    if blocks is not None:  # the service's defaults around the paper tuning, with this watch window
        quality = ModelQualitySection(window_blocks=blocks[0], block_scans=blocks[1])
        setup = dataclasses.replace(setup, service=ServiceConfig(plant_id=plant.kind,
                                                                 kpi=KpiSection(model_quality=quality)))
    seed = scenario.plant.seed + seed_offset
    samples = round(plant.duration_s / model.sample_time_s)
    program = requests(plant.kind, model, samples, seed) if moves else {}
    if bumps:  # the moves stop while the bump test runs
        test = bump_requests(model)
        program = {k: v for k, v in program.items() if not min(test) <= k <= max(test)} | test
    run = simulate(setup, ftcs, seed, requests=program)
    raised = [e for e in run.events if e["kind"] == "model_quality"]
    quality = (run.kpi_final or {}).get("model_quality") or {}
    final = {g["name"]: [round(g["gain_error"], 3), g["sd"] and round(g["sd"], 3)] for g in quality.get("inputs", [])}
    return {"case": case, "final_inputs": final, "state": quality.get("state"), "seed": seed, "alarmed": bool(raised),
            "first_s": raised[0]["t_s"] if raised else None,
            "pairs": sorted({f"{p['output']}<-{p['input']}" for e in raised for p in e["pairs"]}),
            "estimates": [{f"{p['output']}<-{p['input']}": [round(p["gain_error"], 3), round(p["sd"], 3), p["test"]]
                           for p in e["pairs"]} for e in raised[:1]]}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--moves", action="store_true")
    p.add_argument("--ftcs", choices=("on", "off"), default="on")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--duration-s", type=float, help="run this long instead of the scenario's duration")
    p.add_argument("--window-blocks", type=int, help="[kpi.model_quality] window_blocks (default: the service's)")
    p.add_argument("--block-scans", type=int, help="[kpi.model_quality] block_scans (default: the service's)")
    p.add_argument("--bumps", action="store_true", help="CSTH: a bump test of the steam valve in manual (BUMPS)")
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    window = None if a.window_blocks is None and a.block_scans is None else (a.window_blocks or 16, a.block_scans)
    jobs = [(c, a.first_seed + i, a.moves, a.ftcs == "on", a.duration_s, window, a.bumps)
            for c in a.cases.split(",") for i in range(a.seeds)]
    if a.workers > 1:
        with ProcessPoolExecutor(a.workers) as pool:
            results = list(pool.map(one, jobs))
    else:
        results = [one(j) for j in jobs]
    for case in a.cases.split(","):
        rows = [r for r in results if r["case"] == case]
        named: dict[str, int] = {}
        for r in rows:
            for pair in r["pairs"]:
                named[pair] = named.get(pair, 0) + 1
        flags = f"moves={'on' if a.moves else 'off'} bumps={'on' if a.bumps else 'off'} ftcs={a.ftcs}"
        print(f"{case:14s} {flags}: alarm in {sum(r['alarmed'] for r in rows)} of {len(rows)} seeds; pairs named "
              f"(seeds): {json.dumps(named)}")
        for r in rows:
            head = f"    seed {r['seed']}: {r['state']} at the end, inputs' gain errors {r['final_inputs']}"
            print(head + (f"; alarm first at {r['first_s']:.0f} s, {r['estimates']}" if r["alarmed"] else ""))
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
