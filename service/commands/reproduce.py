"""`apc reproduce`: the paper's studies (REPORT.md lists them) run through the lock-step simulator, and REPORT.md.

Shell control problem: Tables 2–3 (controller comparison, FTCS off, one realisation), Tables 5–9
(FTCS on CMPC, Monte Carlo: sensor-1 bias, sequential actuator-1 / sensor-2 faults, unmeasured
disturbance steps — the last also with the disturbance hypothesis). CSTH: Table 10 (regulatory run,
CMPC vs SSMPC-B, FTCS off) and the three fault runs (events). Each row shows our figure beside the
paper's. `--quick` runs fewer trials; the JSON of every study and recordings of the CSTH fault runs
go to `--out`.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from apc_common import model as model_io
from apc_common.model import InnovationsModel
from plant_emulator.csth import level_ma_to_cm, temperature_ma_to_c
from plant_emulator.scenario import Scenario, load_scenario, parse_scenario
from service.commands import economics
from service.commands import simulate as sim
from service.config.paths import PROJECT_ROOT, SCENARIOS_DIR
from service.core.estimator import Formulation
from service.core.model_error import ERRORS
from service.core.mpc import CSTH_Q_DISTURBANCE

QUICK_TRIALS = 4
FULL_TRIALS = 30

# The paper's figures (METHOD.md §6).
PAPER_TABLE2 = {"cmpc": (11.111, 0.43), "ssmpc-a": (8.665, 0.36), "ssmpc-b": (3.151, 0.21), "ssmpc-c": (0.961, 0.13)}
PAPER_TABLE3 = {2: (22.451, 10.591), 3: (None, 9.149), 4: (1.104, 1.356), 5: (11.871, 3.825)}
PAPER_SENSOR = {0.029: (0.026, 0.002, 100, 0.002, (0.358, 1.000, 0.979)),
                0.087: (0.078, 0.005, 100, 0.008, (0.148, 1.004, 0.917))}
PAPER_SEQUENTIAL = {0.0174: (51, 98, 0.03), 0.029: (99, 100, 0.03)}
PAPER_DISTURBANCE = {0.05: 0.306, 0.10: 0.543, 0.15: 0.660}
PAPER_TABLE10 = {"cmpc": (0.621, 1.841, 12.48, 114.9, 10.24), "ssmpc-b": (0.365, 1.522, 9.46, 110.2, 10.72)}
PAPER_CSTH_RUNS = {
    "csth-temperature-bias": "FDT within 1 tick; confirmed and isolated (sensor: temperature) at 601 s, b̂ 0.406 mA",
    "csth-steam-valve-bias": "detected within 5 ticks; isolated (actuator: steam valve) at 455 s, b̂ 1.947 mA; "
                             "one small false temperature-sensor isolation",
    "csth-sequential": "T sensor isolated at 501 s (b̂ 0.401), a small re-isolation, steam valve detected "
                       "1030 s, isolated 1130 s (b̂ 2.23 mA)",
}


def _variant(path: Path, faults: list[dict[str, Any]] | None = None, **fault_changes: Any) -> Scenario:
    """A scenario file with its faults replaced, or with fields of every fault changed."""
    data = load_scenario(path).model_dump(exclude_none=True)
    if faults is not None:
        data["faults"] = faults
    for f in data["faults"]:
        f.update(fault_changes)
    return parse_scenario(data, str(path))


class Studies:
    """Runs the studies on one pool of worker processes (kept for the whole run); keeps every JSON
    document for --out and the throughput seen."""

    def __init__(self, trials: int, workers: int, out: Path, progress: bool) -> None:
        self.trials, self.workers, self.out, self.progress = trials, workers, out, progress
        self.models = {k: model_io.load(sim.default_model_path(k)) for k in ("scp", "csth")}
        self.docs: dict[str, Any] = {}
        self.scans_per_s: list[float] = []
        self.pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 else None

    def setup(self, scenario: Scenario, controller: Formulation, hypothesis: bool = False,
              model: InnovationsModel | None = None, q_disturbance: float | None = None) -> sim.Setup:
        """`model` replaces the plant's shipped model (model error), `q_disturbance` the preset's."""
        setup = sim.make_setup(scenario, model or self.models[scenario.plant.kind], controller, hypothesis)
        if q_disturbance is not None:
            setup = dataclasses.replace(setup, mpc=setup.mpc.model_copy(update={"q_disturbance": q_disturbance}))
        return setup

    def run(self, name: str, scenario: Scenario, controller: Formulation, ftcs: bool, trials: int,
            hypothesis: bool = False, model: InnovationsModel | None = None,
            q_disturbance: float | None = None, pi: bool = True) -> dict[str, Any]:
        """One study (`pi`: also the conventional runs of the PI)."""
        setup = self.setup(scenario, controller, hypothesis, model, q_disturbance)
        doc, rate = sim.study(setup, trials, ftcs, self.workers, self.progress, label=f"{name}: ", pi=pi,
                              pool=self.pool)
        self.scans_per_s.append(rate)
        self.docs[name] = doc
        return doc

    def run_singles(self, runs: dict[str, tuple[sim.Setup, bool]]) -> dict[str, dict[str, Any]]:
        """One-trial studies {name: (setup, ftcs)} side by side on the pool (each alone uses one process)."""
        jobs = {name: (setup, 1, ftcs, 1, False) for name, (setup, ftcs) in runs.items()}
        if self.pool is None:
            done = {name: sim.study(*job)[0] for name, job in jobs.items()}
        else:
            futures = {name: self.pool.submit(sim.study, *job) for name, job in jobs.items()}
            done = {name: fut.result()[0] for name, fut in futures.items()}
        self.docs.update(done)
        return done

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()

    def save(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        for name, doc in self.docs.items():
            (self.out / f"{name}.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


def _f(x: float | None, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def _ms(d: dict[str, float] | None, digits: int = 3) -> str:
    return "—" if d is None else f"{d['mean']:.{digits}f} ({d['std']:.{digits}f})"


def scp_controllers(st: Studies) -> list[str]:
    lines = ["### Table 2 — case 1, controller comparison (FTCS off, one realisation, seed 1)", "",
             "| controller | J ours | J paper | max abs y1 ours | paper |", "|---|---|---|---|---|"]
    scen = load_scenario(SCENARIOS_DIR / "scp-case1.toml")
    cases = {case: load_scenario(SCENARIOS_DIR / f"scp-case{case}.toml") for case in (2, 3, 4, 5)}
    runs = st.run_singles({f"scp-case1-{f.value}": (st.setup(scen, f), False) for f in Formulation}
                          | {f"scp-case{case}-{f.value}": (st.setup(sc, f), False) for case, sc in cases.items()
                             for f in (Formulation.CMPC, Formulation.SSMPC_B)})
    for f in Formulation:
        m = runs[f"scp-case1-{f.value}"]["metrics"]
        pj, py = PAPER_TABLE2[f.value]
        lines.append(f"| {f.value} | {m['J']:.3f} | {pj} | {m['max_abs_dev']['top_end_point']:.3f} | {py} |")
    # SCP.md's second calibration figure: closed-loop input std under the stochastic part only.
    quiet = parse_scenario({"plant": {"kind": "scp", "seed": 1, "duration_s": 240.0 * 2000, "case": 1}})
    u = sim.simulate(sim.make_setup(quiet, st.models["scp"]), False, 1).u[100:]
    lines += ["", "Closed-loop input standard deviation, CMPC, case 1, stochastic disturbances only "
              "(2,000 samples): ours " + ", ".join(f"{v:.4f}" for v in u.std(axis=0)) +
              "; paper 0.0058, 0.026, 0.012 (see *Noise* below)."]
    lines += ["", "### Table 3 — cases 2–5, CMPC vs SSMPC-B (FTCS off)", "",
              "| case | J CMPC ours | paper | J SSMPC-B ours | paper | input clips CMPC / SSMPC-B |",
              "|---|---|---|---|---|---|"]
    for case in (2, 3, 4, 5):
        docs = [runs[f"scp-case{case}-{f.value}"] for f in (Formulation.CMPC, Formulation.SSMPC_B)]
        pc, pb = PAPER_TABLE3[case]
        lines.append(f"| {case} | {docs[0]['metrics']['J']:.3f} | {'infeasible' if pc is None else pc} | "
                     f"{docs[1]['metrics']['J']:.3f} | {pb} | {docs[0]['clipped']} / {docs[1]['clipped']} |")
    return lines


def scp_ftcs(st: Studies) -> list[str]:
    nt = st.trials
    lines = [f"### Tables 5–6 — sensor-1 bias from the first sample (CMPC, NT = {nt}, Ls = 500, N = 50)", "",
             "| b1 | b̂ (σ) ours | paper | PST ours | paper | FAI ours | paper | PI y1, y2, y3 ours | paper |",
             "|---|---|---|---|---|---|---|---|---|"]
    for b, (pb, ps, ppst, pfai, ppi) in PAPER_SENSOR.items():
        scen = _variant(SCENARIOS_DIR / "scp-sensor1-bias.toml", magnitude=b)
        s = st.run(f"scp-sensor1-bias-{b}", scen, Formulation.CMPC, True, nt)["summary"]
        pi = ", ".join(_f(v["mean"]) for v in s["pi"].values())
        lines.append(f"| {b} | {_ms(s['bias_estimate'])} | {pb} ({ps}) | {s['pst']:.0f} | {ppst} | "
                     f"{s['fai']:.3f} | {pfai} | {pi} | {', '.join(map(str, ppi))} |")
    lines += ["", f"### Table 7 — sequential: actuator-1 bias at sample 1, sensor-2 bias 0.042 at 250 (NT = {nt})",
              "", "| b_u | PST actuator ours | paper | PST sensor ours | paper | FAI ours | paper |",
              "|---|---|---|---|---|---|---|"]
    base = load_scenario(SCENARIOS_DIR / "scp-sequential.toml").model_dump(exclude_none=True)["faults"]
    for bu, (pa, psn, pfai) in PAPER_SEQUENTIAL.items():
        faults = [base[0] | {"magnitude": bu}, base[1]]
        scen = _variant(SCENARIOS_DIR / "scp-sequential.toml", faults=faults)
        s = st.run(f"scp-sequential-{bu}", scen, Formulation.CMPC, True, nt)["summary"]
        by = s["pst_by_fault"]
        lines.append(f"| {bu} | {by['actuator:top_draw']:.0f} | {pa} | {by['sensor:side_end_point']:.0f} | "
                     f"{psn} | {s['fai']:.3f} | ≈{pfai} |")
    lines += ["", f"### Tables 8–9 and the disturbance hypothesis — steps a·[1, 1] in d at k = 1 (NT = {nt})", "",
              "| a | FAI ours | paper | FAI with disturbance hypothesis | PST (classified as disturbance) | "
              "PI y1, y2, y3 ours (paper ≈ 1) |", "|---|---|---|---|---|---|"]
    for a, pfai in PAPER_DISTURBANCE.items():
        scen = _variant(SCENARIOS_DIR / "scp-case1.toml", at_s=240.0, magnitude=a)
        s = st.run(f"scp-disturbance-{a}", scen, Formulation.CMPC, True, nt)["summary"]
        h = st.run(f"scp-disturbance-{a}-hypothesis", scen, Formulation.CMPC, True, nt, hypothesis=True)["summary"]
        pi = ", ".join(_f(v["mean"]) for v in s["pi"].values())
        lines.append(f"| {a} | {s['fai']:.3f} | {pfai} | {h['fai']:.3f} | {h['pst']:.0f} | {pi} |")
    return lines


def csth(st: Studies) -> list[str]:
    lines = ["### Table 10 — regulatory run (hot-water setpoint +1 mA at 500 s, FTCS off)", "",
             "| controller | max abs level | paper (cm) | max abs T | paper (°C) | ISE level | paper | ISE T | paper "
             "| J (mA²) | paper |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    scen = load_scenario(SCENARIOS_DIR / "csth-regulatory.toml")
    y0 = dict(zip(st.models["csth"].output_names, st.models["csth"].y0, strict=True))
    # The paper reports level in cm and temperature in °C: our mA figures through the transmitter
    # tables' local slope at the operating point (both tables are close to linear there).
    slope = {"level": _slope(level_ma_to_cm, y0["level"]), "temperature": _slope(temperature_ma_to_c,
                                                                                y0["temperature"])}
    faults = {name: load_scenario(SCENARIOS_DIR / f"{name}.toml") for name in PAPER_CSTH_RUNS}
    runs = st.run_singles({f"csth-regulatory-{f.value}": (st.setup(scen, f), False)
                           for f in (Formulation.CMPC, Formulation.SSMPC_B)}
                          | {name: (st.setup(fs, Formulation.CMPC), True) for name, fs in faults.items()})
    for f in (Formulation.CMPC, Formulation.SSMPC_B):
        m = runs[f"csth-regulatory-{f.value}"]["metrics"]
        p = PAPER_TABLE10[f.value]
        mx, ise = m["max_abs_dev"], m["ise"]
        lines.append(f"| {f.value} | {mx['level'] * slope['level']:.3f} cm | {p[0]} | "
                     f"{mx['temperature'] * slope['temperature']:.3f} °C | {p[1]} | "
                     f"{ise['level'] * slope['level'] ** 2:.2f} cm² | {p[2]} | "
                     f"{ise['temperature'] * slope['temperature'] ** 2:.1f} °C² | {p[3]} | {m['J']:.2f} | {p[4]} |")
    lines += ["", "### CSTH fault runs (CMPC with FTCS, scenario seed 7)", ""]
    for name, paper in PAPER_CSTH_RUNS.items():
        doc = runs[name]
        found = [f"{e['location']['type']}:{e['location']['signal']} b̂ {e['magnitude']:.3f} (from "
                 f"{e['occurred_s']:.0f} s, confirmed {e['confirmed_s']:.0f} s)"
                 for e in doc["events"] if e["kind"] == "fault_isolated"]
        unisolated = [f"{e['confirmed_s']:.0f} s" for e in doc["events"] if e["kind"] == "fault_unisolated"]
        lines.append(f"- **{name}** — ours: {'; '.join(found) or 'no isolation'}"
                     f"{'; unisolated confirmations at ' + ', '.join(unisolated) if unisolated else ''}. "
                     f"Paper: {paper}.")
        try:
            from service.commands.simulate.recording import write_rrd  # the Rerun adapter, only here

            write_rrd(st.setup(faults[name], Formulation.CMPC), True, 7, st.out / f"{name}.rrd")
        except (ImportError, OSError, ValueError, TypeError) as err:
            lines.append(f"  (recording not written: {err})")
    return lines


def ssmpc_tuning(st: Studies) -> list[str]:
    """Qβ / Qη of each SSMPC formulation on the CSTH regulatory run, against CMPC over the same seeds."""
    nt = st.trials
    scen = load_scenario(SCENARIOS_DIR / "csth-regulatory.toml")
    lines = [f"### SSMPC tuning on the CSTH — regulatory run, FTCS off, NT = {nt} (seeds 7 …)", "",
             "Qβ (SSMPC-A, -B) or Qη (SSMPC-C) × I, in decades; the shipped value is marked. \"better on both\" "
             "counts the seeds whose ISE of level and of temperature are both at most CMPC's.", "",
             "| controller | Qβ / Qη | ISE level (mA²) | ISE T (mA²) | J | better than CMPC on both |",
             "|---|---|---|---|---|---|"]

    def ise(doc: dict[str, Any]) -> list[tuple[float, float]]:
        return [(t["ise"]["level"], t["ise"]["temperature"]) for t in doc["per_trial"]]

    base = st.run("csth-tuning-cmpc", scen, Formulation.CMPC, False, nt)
    s = base["summary"]
    lines.append(f"| cmpc | — | {s['ise']['level']['mean']:.2f} | {s['ise']['temperature']['mean']:.2f} | "
                 f"{s['J']['mean']:.2f} | — |")
    for f in (Formulation.SSMPC_A, Formulation.SSMPC_B, Formulation.SSMPC_C):
        for q in (1e-6, 1e-5, 1e-4, 1e-3, 1e-2):
            doc = st.run(f"csth-tuning-{f.value}-{q:g}", scen, f, False, nt, q_disturbance=q)
            s = doc["summary"]
            wins = sum(a[0] <= b[0] and a[1] <= b[1] for a, b in zip(ise(doc), ise(base), strict=True))
            mark = " (shipped)" if q == CSTH_Q_DISTURBANCE[f] else ""
            lines.append(f"| {f.value} | {q:g}{mark} | {s['ise']['level']['mean']:.2f} | "
                         f"{s['ise']['temperature']['mean']:.2f} | {s['J']['mean']:.2f} | {wins} of {nt} |")
    return lines


def model_error(st: Studies) -> list[str]:
    """Each formulation with a wrong model: J without FTCS, PST and FAI of a sensor bias with it."""
    nt = max(st.trials // 3, 2)
    cases = {"scp": ("scp-case1.toml", "scp-sensor1-bias.toml", "sensor-1 bias 0.087 from the first sample"),
             "csth": ("csth-regulatory.toml", "csth-temperature-bias.toml", "temperature bias 0.4 mA at 500 s")}
    lines = ["### Model error — each formulation with a wrong model (the plant unchanged)", "",
             "Each cell: J of the controller comparison run (FTCS off, one realisation: SCP case 1, CSTH "
             f"regulatory) · PST · FAI of a sensor bias with FTCS (NT = {nt}). Model errors from "
             "`service.core.model_error`: the plant's gains 30 % above or below the model's; the plant's inputs acting "
             "one sample later (+1) or earlier (−1) than the model's."]
    for plant, (regular, fault, fault_text) in cases.items():
        fault_scen = load_scenario(SCENARIOS_DIR / fault)
        if plant == "scp":
            fault_scen = _variant(SCENARIOS_DIR / fault, magnitude=0.087)
        lines += ["", f"**{plant.upper()}** ({fault_text}):", "",
                  "| model | " + " | ".join(f.value for f in Formulation) + " |", "|---" * 5 + "|"]
        models = {label: None if wrong is None else wrong(st.models[plant])
                  for label, wrong in {"exact (shipped)": None, **ERRORS}.items()}
        keys = {(label, f): f"model-error-{plant}-{label.split(' (')[0].replace(' ', '-')}-{f.value}"
                for label in models for f in Formulation}
        regular_scen = load_scenario(SCENARIOS_DIR / regular)
        js = st.run_singles({key: (st.setup(regular_scen, f, model=models[label]), False)
                             for (label, f), key in keys.items()})
        for label, model in models.items():
            cells = []
            for f in Formulation:
                key = keys[label, f]
                # PST and FAI only: no conventional runs (the PI is not reported here)
                s = st.run(f"{key}-ftcs", fault_scen, f, True, nt, model=model, pi=False)["summary"]
                cells.append(f"{js[key]['metrics']['J']:.3g} · {s['pst']:.0f} · {s['fai']:.3f}")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def _slope(table, at: float, half_width: float = 0.5) -> float:
    """d(table)/d(mA) at `at`, by a central difference over ±half_width mA."""
    return (table(at + half_width) - table(at - half_width)) / (2 * half_width)


NOTES = """## Differences that matter

- **Models.** The controllers and the FTCS run on our identified models (`models/scp.json`, {scp_n} states,
  GOBF; `models/csth.json`, {csth_n} states, subspace), not the paper's. J, ISE and every FTCS figure depend on
  the model's Ve and K: the GLR signatures, the FDT/FCT thresholds and the bias estimates all come from it.
- **Noise.** Part I's SCP disturbance and measurement noise models are unpublished; the plant emulator's
  are our design (plant_emulator/scp.py), so absolute J and ISE are not comparable, only rankings and ratios.
  They meet the open-loop output standard deviations of SCP.md (0.029, 0.042, 0.028) with a split
  dominated by the slow disturbances (docs/emulator.md); the closed-loop input standard deviations
  (above) come out larger than the paper's, most for u1 (about 5×). No split into independent
  sources of the usual kinds meets both SCP.md figures with this controller: in the linear regime
  each input's closed-loop variance is then a sum over the sources, and each such source (white
  noise on an output, d1 or d2, a disturbance on an output or at an input, first-order with time
  constants 10–160 min) moves u3 at most 0.76 times as much (in variance) as u1, while the paper's
  0.012 against 0.0058 needs 4.3 (1.54 at the 25 % tolerance):
  `PYTHONPATH=.:tests python tests/scp_noise_study.py --tau 40` (docs/emulator.md). Noise correlated
  between outputs is not covered by that sum (one white noise on y1 and y2 in the ratio 1 : 0.7 gave
  1.13 in a review); we did not search that space. With
  disturbances that dominate, the identified predictor tracks fast and absorbs a bias within a few
  samples, which lowers the power of the χ² FCT (see the FTCS rules below). The PI above 1 in the
  disturbance-step rows comes from the false isolations of the runs without the hypothesis:
  compensating a bias that is not there costs ISE.
- **Sampling.** SCP at T = 4 min (Ls = 500 samples), CSTH at 1 s, as in the paper.
- **CSTH units.** The CSTH runs in transmitter mA (the model's units); Table 10 converts maxima and ISE to
  cm and °C through the transmitter tables' local slope at the operating point (≈ 2.4 cm/mA, 6.4 °C/mA);
  J stays in mA² as in the paper.
- **Isolation timing.** With αFDT = 0.2 (CSTH) or 0.75 (SCP) a false FDT window is usually open when a
  fault starts. At confirmation the FTCS therefore maximises the GLR over the onset too, from 2N scans
  before the alarm to near the window's end (docs/ftcs.md). When a later onset explains the window clearly
  better, it watches a full window from there before isolating; that gives the paper's timing on the CSTH
  (onset 500 s, isolated at 600 s). When an earlier one does (the fault failed a window's test before), it
  isolates at once from there: in csth-sequential the steam-valve bias failed the test of the window
  opened at 910 s, was confirmed at 1111 s and placed at 1002 s. Against onsets searched inside the
  window only, the earlier onsets raised Table 7's actuator PST from 93 and 97 to 97 and 100, and also
  the false alarms after the disturbance steps with the hypothesis (from 0.033, 0.087, 0.107 to 0.070,
  0.107, 0.130): longer windows carry more of the model mismatch that follows a large step.
- **FTCS rules beyond METHOD.md** (defaults, docs/ftcs.md). Confirmation also by the GLR statistic
  (false confirmations stay ≤ 2 αFCT), separation from the runner-up before compensating, and a
  refinement window after each isolation. With the FCT alone (`confirmation = "chi2"`), our models
  absorb small biases within the window: the CSTH's 2 mA steam-valve bias was not confirmed (window
  sum 230 against δ = 251.7 at seed 7) and Table 7's PST was 0–10 %. The rules are there to
  reach the paper's detection with identified models like ours, not to copy its numbers.
- **Disturbance hypothesis.** Steps in both disturbances at once are one event for the FDI; with the
  hypothesis on, the first confirmation after the step is classified as a disturbance (PST column), the
  compensation stays untouched, and the false alarm index falls (FAI columns). What remains are later
  isolations while the controller's disturbance estimate is still settling.
- **Exact moves.** Every move is the QP's exact optimum (DAQP, `controller.solver = "daqp"`, docs/mpc.md).
  The runs before 2026-12-15 used OSQP at eps 1e-5, which stopped up to 0.1 from the optimum on SCP-size
  QPs and fell back in 129 of 2000 scans; its early stops damped the moves. Against those runs the SCP
  CMPC input standard deviations rose (u1 0.0240 → 0.0301, u3 0.0148 → 0.0188), case 2 and 5 J fell
  (10.106 → 10.052, 9.402 → 9.211), the disturbance-step FAI moved by at most 0.013, and the rankings
  and every CSTH figure stayed as they were. The figures no longer depend on where a first-order
  method happens to stop (which differed between machines), and the whole run is about ten times
  faster (567 s → 40–60 s on this machine).
- **Soft output limits.** Our MPC's output limits are soft (exact penalty), so it always has a move: case 3,
  infeasible for the paper's CMPC, gives a J here.
- **Trials.** NT is given in each table; the paper used NT = 100.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_TRIALS} trials per Monte Carlo study")
    parser.add_argument("--trials", type=int, help=f"trials per Monte Carlo study (default {FULL_TRIALS})")
    parser.add_argument("--out", type=Path, default=PROJECT_ROOT / "reproduce-out", help="JSON and recordings")
    parser.add_argument("--report", type=Path, default=PROJECT_ROOT / "REPORT.md")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    trials = args.trials if args.trials is not None else (QUICK_TRIALS if args.quick else FULL_TRIALS)
    if trials < 2:
        print("apc reproduce: --trials must be at least 2", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    st = Studies(trials, args.workers, args.out, not args.quiet)
    start = time.perf_counter()
    try:
        body = ["## Shell control problem", "", *scp_controllers(st), "", *scp_ftcs(st), "", "## CSTH", "",
                *csth(st), "", "## Beyond the paper", "", *ssmpc_tuning(st), "", *model_error(st), "",
                *economics.section()]
    finally:
        st.close()
    elapsed = time.perf_counter() - start
    st.save()
    command = "apc reproduce" + (" --quick" if args.quick else "") + (f" --trials {args.trials}" if args.trials
                                                                      else "")
    header = [
        "# Reproduction of the paper's results", "",
        f"Produced by `{command}` on {dt.date.today().isoformat()} ({elapsed:.0f} s on {args.workers} workers, "
        f"{min(st.scans_per_s):.0f}–{max(st.scans_per_s):.0f} scans/s). Per-study JSON and recordings: "
        f"`{args.out.name}/`.", "",
    ]
    notes = NOTES.format(scp_n=st.models["scp"].n, csth_n=st.models["csth"].n)
    args.report.write_text("\n".join([*header, *body, "", notes]), encoding="utf-8")
    if not args.quiet:
        print(f"wrote {args.report} in {elapsed:.0f} s", file=sys.stderr)
    return 0
