"""The "Economics" section of REPORT.md (`apc reproduce`): the steady-state layer (docs/optimizer.md) with the
example configurations, against today's controller (the same configuration without [optimizer] and WS) on the
same noise realisations; its final target against an independent LP; its targets under noise alone."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linprog

from apc_common import model as model_io
from apc_common.model import InnovationsModel
from plant_emulator.scenario import Scenario, load_scenario, parse_scenario
from service.commands.simulate.loop import ClosedLoopRun, simulate
from service.commands.simulate.metrics import ise
from service.commands.simulate.setup import setup_from_config
from service.config import ServiceConfig, load_config
from service.config.paths import PROJECT_ROOT, SCENARIOS_DIR
from service.scan.limits import LimitBook

EXAMPLES = PROJECT_ROOT / "examples"
SEEDS = (1, 2, 3, 4, 5)
NOISE_SCANS = 3000


def without_layer(cfg: ServiceConfig) -> ServiceConfig:
    """Today's controller: the configuration without its [optimizer] section and without WS."""
    return cfg.model_copy(update={"optimizer": None, "controller": cfg.controller.model_copy(update={"ws": None})})


def run(cfg: ServiceConfig, model: InnovationsModel, scenario: Scenario, seed: int) -> ClosedLoopRun:
    return simulate(setup_from_config(scenario, cfg, model), False, seed)


def lp_target(cfg: ServiceConfig, model: InnovationsModel, offset: dict[str, float]) -> np.ndarray:
    """The steady-state LP solved independently (scipy's HiGHS, the gains from the model's arrays): min Σ cost ×
    value over the inputs within their limits, the CVs with a setpoint at it, the zone CVs within their limits,
    y = y0 + G (u − u0) + offset. The layer's optimum equals it when its pulls leave no freedom (a vertex)."""
    opt = cfg.optimizer
    assert opt is not None
    g = model.c @ np.linalg.solve(np.eye(model.n) - model.phi, model.gamma)
    c = np.array([offset[n] for n in model.output_names])
    book = LimitBook(cfg.limits, cfg.controller, model.output_names, model.input_names)
    r = model.r
    cost = np.array([opt.costs.get(n, 0.0) for n in model.input_names]) + g.T @ np.array(
        [opt.costs.get(n, 0.0) for n in model.output_names])
    setpoints = [cfg.setpoints.get(n, y0) for n, y0 in zip(model.output_names, model.y0, strict=True)]
    fixed = [i for i, n in enumerate(model.output_names) if n not in opt.zone]
    a_ub, b_ub = [], []
    for i in range(r):
        if np.isfinite(book.high[i]):
            a_ub.append(g[i])
            b_ub.append(book.high[i] - model.y0[i] - c[i])
        if np.isfinite(book.low[i]):
            a_ub.append(-g[i])
            b_ub.append(-(book.low[i] - model.y0[i] - c[i]))
    res = linprog(cost, A_ub=np.array(a_ub), b_ub=np.array(b_ub), A_eq=g[fixed],
                  b_eq=np.array([setpoints[i] - model.y0[i] - c[i] for i in fixed]),
                  bounds=list(zip(book.low[r:] - model.u0, book.high[r:] - model.u0, strict=True)), method="highs")
    if not res.success:
        raise RuntimeError(f"the reference LP failed: {res.message}")
    return res.x + model.u0


def _scp_row(label: str, r: ClosedLoopRun) -> tuple[str, np.ndarray]:
    e = ise(r.y_true, r.setpoint)
    return (f"| {label} | {r.u[:, 2].mean():.4f} | {e[0]:.3f} | {e[1]:.3f} | {e[0] + e[1]:.3f} | "
            f"{r.y_true[:, 2].min():.3f} |"), e


def scp(path: Path = EXAMPLES / "scp-optimizer.toml") -> list[str]:
    """SCP case 1, CMPC, FTCS off: mean u3 and end-point ISE of today's controller, of the layer as a pure LP
    (the example without its resting value) and of the example; the final optimum against an independent LP."""
    cfg = load_config(path)
    assert cfg.optimizer is not None
    pure = cfg.model_copy(update={"optimizer": cfg.optimizer.model_copy(update={"resting": {}})})
    model = model_io.load(cfg.model)
    scenario = load_scenario(SCENARIOS_DIR / "scp-case1.toml")
    lines = ["| seed | controller | mean u3 | ISE y1 | ISE y2 | ISE y1 + y2 | min y3 |",
             "|---|---|---|---|---|---|---|"]
    lp_error, db_gap, change = 0.0, 0.0, {"pure": [], "example": []}
    for seed in SEEDS:
        base = run(without_layer(cfg), model, scenario, seed)
        row, e_base = _scp_row("today's", base)
        lines.append(f"| {seed} {row[1:]}")
        for key, label, variant in (("pure", "layer, pure LP", pure), ("example", "layer, resting top draw", cfg)):
            layer = run(variant, model, scenario, seed)
            row, e = _scp_row(label, layer)
            lines.append(f"| {seed} {row[1:]}")
            change[key].append((layer.u[:, 2].mean() - base.u[:, 2].mean(), e[0] + e[1] - e_base[0] - e_base[1]))
            final: dict[str, Any] = layer.optimizer_final or {}
            optimum = np.array([final["optimum"][n] for n in model.input_names])
            target = np.array([final["targets"][n] for n in model.input_names])
            db_gap = max(db_gap, float(np.max(np.abs(target - optimum))))
            if key == "pure":
                lp_error = max(lp_error, float(np.max(np.abs(optimum - lp_target(pure, model, final["offset"])))))
    text = []
    for key, label in (("pure", "As a pure LP"), ("example", "With the resting top draw (the example)")):
        a = np.array(change[key])
        text.append(f"{label}: mean u3 lower by {-a[:, 0].mean():.3f} on average (by at least {-a[:, 0].max():.3f} "
                    f"in every seed), end-point ISE (y1 + y2) {a[:, 1].mean():+.3f} on average, {a[:, 1].max():+.3f} "
                    "at worst.")
    return [*lines, "", *text, "", f"The pure LP's optimum at the last scan against an independent LP (scipy HiGHS, "
            f"the gains from the model's arrays, the estimator's offset then): largest difference {lp_error:.1e} "
            f"over the {len(SEEDS)} seeds. The MV targets the MPC tracked stayed within {db_gap:.3f} of the optimum "
            f"(the deadband: {cfg.optimizer.deadband:g} of the span)."]


def stability(path: Path, deadbands: tuple[float, ...]) -> list[str]:
    """Noise alone (the scenario plant without faults or steps), NOISE_SCANS scans: how often the MV targets
    moved, by how much at most, and how many jumps beyond a tenth of an MV's span."""
    cfg = load_config(path)
    model = model_io.load(cfg.model)
    kind = cfg.plant_id
    plant = {"kind": kind, "seed": 1, "duration_s": model.sample_time_s * NOISE_SCANS} | (
        {"case": 1} if kind == "scp" else {})
    scenario = parse_scenario({"plant": plant})
    book = LimitBook(cfg.limits, cfg.controller, model.output_names, model.input_names)
    span = book.high[model.r:] - book.low[model.r:]
    lines = []
    for deadband in deadbands:
        assert cfg.optimizer is not None
        variant = cfg.model_copy(update={"optimizer": cfg.optimizer.model_copy(update={"deadband": deadband})})
        r = run(variant, model, scenario, 1)
        moves = (np.abs(np.diff(r.ss_targets[:, : model.m], axis=0)) / span).max(axis=1)
        still = float(np.mean(moves < max(deadband, 1e-12))) * 100
        lines.append(f"| {kind} | {deadband:g} | {still:.1f} % | {moves.max():.4f} | {int(np.sum(moves > 0.1))} |")
    return lines


def csth(path: Path = EXAMPLES / "csth-optimizer.toml") -> list[str]:
    cfg = load_config(path)
    model = model_io.load(cfg.model)
    scenario = load_scenario(SCENARIOS_DIR / "csth-regulatory.toml")
    base, layer = run(without_layer(cfg), model, scenario, 7), run(cfg, model, scenario, 7)
    final = layer.optimizer_final or {}
    return [f"csth-regulatory (seed 7): mean steam valve {base.u[:, 1].mean():.3f} mA today, "
            f"{layer.u[:, 1].mean():.3f} mA with the layer; the temperature target at the end "
            f"{final['targets']['temperature']:.4f} mA (its low limit 10.5, state {final['state']['temperature']}); "
            f"level ISE {ise(base.y_true, base.setpoint)[0]:.2f} today, "
            f"{ise(layer.y_true, layer.setpoint)[0]:.2f} mA² with the layer."]


def section() -> list[str]:
    """The REPORT.md section."""
    return ["## Economics", "",
            "The steady-state layer (docs/optimizer.md) with `examples/scp-optimizer.toml` (minimise the bottoms "
            "reflux duty u3, y1 and y2 at their setpoints, y3 ≥ −0.5) and `examples/csth-optimizer.toml` "
            "(temperature a zone CV, a cost on steam), FTCS off, against today's controller: the same file "
            "without [optimizer] and WS, on the same noise.", "",
            "### SCP case 1 — the problem's own objective (CMPC)", "", *scp(), "",
            "### Targets under noise alone (no steps, 3000 scans)", "",
            "| plant | deadband (of span) | scans the MV targets stayed | largest move (of span) | jumps > 0.1 |",
            "|---|---|---|---|---|",
            *stability(EXAMPLES / "scp-optimizer.toml", (0.0, 0.05)),
            *stability(EXAMPLES / "csth-optimizer.toml", (0.0, 0.06)), "",
            "### CSTH — temperature as a zone CV, a cost on steam", "", *csth()]
