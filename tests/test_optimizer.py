"""The steady-state economic layer in closed loop (service.core.optimizer, docs/optimizer.md): without an
[optimizer] section today's figures exactly; the SCP's own objective against an independent LP and against
today's controller; targets under noise alone; the CSTH zone CV and a raised limit; a compensated sensor bias;
the configuration checks, the engineer's request, the alarm whose priority follows the rank."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog, lsq_linear

from apc_common import model as model_io
from plant_emulator.scenario import ScenarioPlant, load_scenario, parse_scenario
from service.commands import simulate as sim
from service.commands.simulate.loop import sample_message, simulate
from service.commands.simulate.metrics import ise
from service.commands.simulate.setup import setup_from_config
from service.config import ConfigError, load_config
from service.config.paths import PROJECT_ROOT, SCENARIOS_DIR
from service.config.sections import AlarmsConfig
from service.core.optimizer import EconomicLayer, OptimizerConfig, RelaxationEnded, RelaxationStarted
from service.scan.alarm_sources import alarm_ids
from service.scan.alarms import AlarmBook
from service.scan.supervisor import Supervisor

EXAMPLES = PROJECT_ROOT / "examples"
SCP, CSTH = EXAMPLES / "scp-optimizer.toml", EXAMPLES / "csth-optimizer.toml"


def _report_j(controller: str, table: str) -> float:
    """Our J of `controller` in REPORT.md's `table` (the column headed "J ours" or "J (mA²)")."""
    text = (PROJECT_ROOT / "REPORT.md").read_text(encoding="utf-8")
    lines = text[text.index(table):].splitlines()
    header = [c.strip() for c in next(x for x in lines if x.startswith("| controller")).split("|")]
    row = [c.strip() for c in next(x for x in lines if x.startswith(f"| {controller} |")).split("|")]
    column = next(i for i, c in enumerate(header) if c in ("J ours", "J (mA²)"))
    return float(row[column])


def _without_layer(cfg):
    return cfg.model_copy(update={"optimizer": None, "controller": cfg.controller.model_copy(update={"ws": None})})


def test_without_an_optimizer_section_the_figures_are_report_md_s() -> None:
    """No [optimizer]: the controller runs exactly as before (REPORT.md Table 2 CMPC, Table 10 CMPC)."""
    for plant, scenario, table, digits in (("scp", "scp-case1.toml", "### Table 2", 3),
                                           ("csth", "csth-regulatory.toml", "### Table 10", 2)):
        scen = load_scenario(SCENARIOS_DIR / scenario)
        setup = sim.make_setup(scen, model_io.load(sim.default_model_path(plant)))
        assert setup.service is None or setup.service.optimizer is None
        j = sim.run_metrics(setup, simulate(setup, False, scen.plant.seed))["J"]
        assert round(j, digits) == _report_j("cmpc", table)
    # The example without its section (and WS) is the paper's tuning: the same J.
    cfg = load_config(SCP)
    run = simulate(setup_from_config(load_scenario(SCENARIOS_DIR / "scp-case1.toml"), _without_layer(cfg),
                                     model_io.load(cfg.model)), False, 1)
    assert run.ss_targets is None and run.optimizer_final is None
    assert round(sim.cost_j(run.y_true, run.setpoint, run.u, np.zeros(3), np.array([1.0, 1.0, 0.0]),
                            np.array([1.5, 0.15, 1.5])), 3) == _report_j("cmpc", "### Table 2")


def _independent_lp(cfg, model, offset: dict[str, float]) -> np.ndarray:
    """min u3 s.t. |u| ≤ 0.5, y1 and y2 at their setpoints (y0: none configured), y3 ≥ −0.5, y = y0 + G u + c;
    G from the model's arrays."""
    g = model.c @ np.linalg.solve(np.eye(model.n) - model.phi, model.gamma)
    c = np.array([offset[n] for n in model.output_names])
    res = linprog([0.0, 0.0, 1.0], A_ub=-g[2:3], b_ub=[-(-0.5 - model.y0[2] - c[2])], A_eq=g[:2],
                  b_eq=[-c[0], -c[1]], bounds=[(-0.5, 0.5)] * 3, method="highs")
    assert res.success
    return res.x


def test_scp_case1_final_target_is_the_lp_optimum_and_the_loop_settles_there() -> None:
    cfg = load_config(SCP)
    pure = cfg.model_copy(update={"optimizer": cfg.optimizer.model_copy(update={"resting": {}})})
    model = model_io.load(cfg.model)
    run = simulate(setup_from_config(load_scenario(SCENARIOS_DIR / "scp-case1.toml"), pure, model), False, 1)
    final = run.optimizer_final
    optimum = np.array([final["optimum"][n] for n in model.input_names])
    np.testing.assert_allclose(optimum, _independent_lp(pure, model, final["offset"]), atol=1e-6)
    assert final["state"]["bottoms_reflux_temp"] == "at_low"
    # Settled: the last 100 commands and true outputs about the targets (the noise and the deadband aside).
    target = run.ss_targets[-1]
    assert np.max(np.abs(run.u[-100:].mean(axis=0) - target[:3])) < 0.06
    assert np.max(np.abs(run.y_true[-100:, :2].mean(axis=0) - target[3:5])) < 0.02
    assert run.y_true[-100:, 2].mean() > -0.5 - 0.02  # y3 at its soft limit, within the noise


def test_scp_the_layer_lowers_u3_at_the_same_end_point_ise_or_better() -> None:
    cfg = load_config(SCP)
    model = model_io.load(cfg.model)
    scen = load_scenario(SCENARIOS_DIR / "scp-case1.toml")
    base = simulate(setup_from_config(scen, _without_layer(cfg), model), False, 1)
    layer = simulate(setup_from_config(scen, cfg, model), False, 1)
    assert layer.u[:, 2].mean() < base.u[:, 2].mean() - 0.05
    assert ise(layer.y_true, layer.setpoint)[:2].sum() <= ise(base.y_true, base.setpoint)[:2].sum()


def _noise_only(cfg, deadband: float) -> np.ndarray:
    """The MV targets' largest move per scan, as a fraction of the span, over 3000 scans of noise alone."""
    model = model_io.load(cfg.model)
    plant = {"kind": cfg.plant_id, "seed": 1, "duration_s": model.sample_time_s * 3000} | (
        {"case": 1} if cfg.plant_id == "scp" else {})
    variant = cfg.model_copy(update={"optimizer": cfg.optimizer.model_copy(update={"deadband": deadband})})
    run = simulate(setup_from_config(parse_scenario({"plant": plant}), variant, model), False, 1)
    span = np.array(cfg.controller.u_high) - np.array(cfg.controller.u_low)
    return (np.abs(np.diff(run.ss_targets[:, : model.m], axis=0)) / span).max(axis=1)


@pytest.mark.parametrize("path", [SCP, CSTH], ids=["scp", "csth"])
def test_noise_alone_leaves_the_targets_within_the_deadband(path: Path) -> None:
    cfg = load_config(path)
    moves = _noise_only(cfg, cfg.optimizer.deadband)
    assert np.mean(moves < cfg.optimizer.deadband) >= 0.99
    assert np.mean(moves > 0) <= 0.01  # still on 99 % of the scans
    assert int(np.sum(moves > 0.1)) == 0
    # Without the deadband the targets follow the noise on nearly every scan: the deadband is what holds them.
    assert np.mean(_noise_only(cfg, 0.0) > 0) > 0.9


def test_a_degenerate_lp_jumps_between_vertices_the_layer_does_not() -> None:
    """A cost parallel to a zone limit: every point of that face is optimal, from one end (u = (−0.5, −0.5) …)
    to the other. An LP answers with a vertex, and which one hangs on a hair (here a tilt of the cost by
    ±1e-6, its sign random each scan); the pull toward the previous target keeps the layer's where it was."""
    rng = np.random.default_rng(3)
    g = np.array([[1.0, 1.0], [1.0, -1.0]])
    y_low, y_high = np.array([0.0, -1.5]), np.array([np.inf, 1.5])
    targets, vertices = [], []
    layer = None
    for _ in range(3000):
        offset = rng.normal(scale=0.01, size=2)
        tilt = 1e-6 * rng.choice([-1.0, 1.0]) * np.array([1.0, -1.0])
        cfg = OptimizerConfig(costs={"u1": tilt[0], "u2": tilt[1], "y1": 1.0}, zone=["y1", "y2"])
        if layer is None:
            layer = EconomicLayer(cfg, ("y1", "y2"), ("u1", "u2"), g, -np.ones(2), np.ones(2), np.zeros(2),
                                  np.zeros(2))
        layer.set_costs(cfg.costs)
        u, _ = layer.step(offset, -np.ones(2), np.ones(2), y_low, y_high, np.full(2, np.nan), np.ones(2, bool),
                          np.zeros(2), np.zeros(2), np.zeros(2))
        targets.append(u.copy())
        lp = linprog(g[0] + tilt, A_ub=np.vstack([-g[0], g[1], -g[1]]),
                     b_ub=[offset[0] - y_low[0], y_high[1] - offset[1], offset[1] - y_low[1]],
                     bounds=[(-1, 1)] * 2, method="highs-ds")
        vertices.append(lp.x)

    def jumps(xs: list[np.ndarray]) -> int:  # moves beyond a tenth of the span (2)
        return int(np.sum(np.abs(np.diff(np.array(xs), axis=0)).max(axis=1) / 2.0 > 0.1))

    assert jumps(targets) == 0
    assert jumps(vertices) > 100


def _csth_supervisor() -> tuple[Supervisor, ScenarioPlant]:
    cfg = load_config(CSTH)
    model = model_io.load(cfg.model)
    return Supervisor(cfg, model), ScenarioPlant(load_scenario(SCENARIOS_DIR / "csth-regulatory.toml"), seed=7)


def test_csth_zone_cv_rests_at_its_low_limit_and_follows_a_raised_limit_within_the_ramp() -> None:
    sup, sp = _csth_supervisor()
    s = sp.sample()
    lows, targets = [], []
    for k in range(900):
        if k == 300:
            reply, _, _ = sup.handle_op(json.dumps({"op": "set_limits", "variable": "temperature", "low": 10.8,
                                                    "high": 11.5}).encode(), role="engineer")
            assert reply["accepted"], reply
        out = sup.scan([sample_message(sup.config.plant_id, s)])
        status = sup.status()["optimizer"]
        lows.append(sup.limits.low[1])
        targets.append(status["targets"]["temperature"])
        s = sp.apply(np.array([out.command[n] for n in sup.inputs]))
    lows, targets = np.array(lows), np.array(targets)
    assert status["state"]["temperature"] == "at_low" and status["state"]["level"] == "at_setpoint"
    np.testing.assert_allclose(targets[50:], lows[50:], atol=1e-6)  # the target is the limit in force
    ramp = sup.limits.ramp[1]
    assert np.max(np.diff(lows)) <= ramp + 1e-12 and lows[-1] == pytest.approx(10.8)
    assert np.argmax(lows >= 10.8 - 1e-12) - 300 == pytest.approx(0.3 / ramp, abs=1.5)


def test_a_compensated_sensor_bias_moves_the_targets_only_by_what_its_interval_allows() -> None:
    cfg = load_config(CSTH)
    model = model_io.load(cfg.model)
    faulty = load_scenario(SCENARIOS_DIR / "csth-temperature-bias.toml")
    clean = parse_scenario(faulty.model_dump(exclude_none=True) | {"faults": []})
    ref = simulate(setup_from_config(clean, cfg, model), True, 7).optimizer_final["optimum"]["steam_valve"]
    run = simulate(setup_from_config(faulty, cfg, model), True, 7, record=True)
    low, high = run.traces[-1].compensation_interval_95["sensor:temperature"]
    g = model.c @ np.linalg.solve(np.eye(model.n) - model.phi, model.gamma)
    per_offset = abs(np.linalg.inv(g)[1, 1])  # steam per mA of temperature offset (the level held at setpoint)
    moved = abs(run.optimizer_final["optimum"]["steam_valve"] - ref)
    assert moved <= per_offset * (high - low)
    uncompensated = simulate(setup_from_config(faulty, cfg, model), False, 7).optimizer_final["optimum"]
    assert abs(uncompensated["steam_valve"] - ref) > 5 * moved  # the raw measurement would move it far


def test_the_configuration_checks_name_file_section_and_field(tmp_path: Path) -> None:
    base = CSTH.read_text(encoding="utf-8")

    def errors(replace: str, by: str) -> str:
        path = tmp_path / "c.toml"
        assert replace in base
        path.write_text(base.replace(replace, by), encoding="utf-8")
        with pytest.raises(ConfigError) as err:
            cfg = load_config(path)
            Supervisor(cfg, model_io.load(cfg.model))
        return str(err.value)

    assert "[optimizer] costs.steam: 'steam' is not an output or input" in errors(
        "costs = { steam_valve = 1.0 }", "costs = { steam = 1.0 }")
    assert '[optimizer] ranks."temperature:setpoint": temperature is a zone CV' in errors(
        'zone = ["temperature"]', 'zone = ["temperature"]\nranks = { "temperature:setpoint" = 2 }')
    assert "[controller] ws: the MPC tracks the optimizer's MV targets" in errors("ws = [0.005, 0.005]", "")
    assert "[optimizer] resting.steam_valve: 30.0 outside the input limits" in errors(
        'zone = ["temperature"]', 'zone = ["temperature"]\nresting = { steam_valve = 30.0 }')
    assert "ranks" in errors('zone = ["temperature"]', 'zone = ["temperature"]\nranks = { "temperature:top" = 2 }')


def test_the_engineer_changes_costs_ranks_and_enabled_and_a_restart_keeps_them() -> None:
    sup, sp = _csth_supervisor()
    s = sp.sample()
    sup.scan([sample_message(sup.config.plant_id, s)])

    def op(request: dict, role: str = "engineer") -> dict:
        return sup.handle_op(json.dumps({"op": "set_optimizer", **request}).encode(), role=role)

    reply, _, _ = op({"costs": {"steam_valve": 2.0}}, role="operator")
    assert not reply["accepted"] and "engineer" in reply["reason"]
    reply, events, _ = op({"costs": {"steam": 2.0}})
    assert not reply["accepted"] and "costs.steam" in reply["reason"]
    reply, events, _ = op({"costs": {"steam_valve": 2.0}, "ranks": {"level:setpoint": 3}})
    assert reply["accepted"], reply
    assert events[0].kind == "op_applied" and events[0].after["optimizer.costs.steam_valve"] == 2.0
    state = sup.retained_state()
    reply, _, _ = op({"enabled": False})
    assert reply["accepted"] and sup.status()["optimizer"]["enabled"] is False
    again, _ = _csth_supervisor()
    again.restore(state)
    status = again.status()["optimizer"]
    assert status["costs"]["steam_valve"] == 2.0 and status["ranks"]["level:setpoint"] == 3 and status["enabled"]


def test_a_relaxation_is_an_event_and_an_alarm_whose_priority_follows_the_rank() -> None:
    book = AlarmBook(AlarmsConfig(), alarm_ids({"constraint": ["temperature:low", "level:setpoint"]}))
    for rank, priority in ((1, 1), (2, 2), (5, 3)):
        key = "temperature:low" if rank != 2 else "level:setpoint"
        changed = book.update([RelaxationStarted(t_s=0, scan=1, constraint=key, rank=rank, amount=0.2)], "auto", 0, 1)
        assert [(c.alarm, c.priority, c.state) for c in changed] == [
            (f"optimizer_relaxation:{key}", priority, "active_unacknowledged")]
        changed = book.update([RelaxationEnded(t_s=0, scan=2, constraint=key, rank=rank, largest=0.2)], "auto", 0, 2)
        assert [(c.alarm, c.state) for c in changed] == [(f"optimizer_relaxation:{key}", "returned_unacknowledged")]


def test_a_conflict_relaxes_the_lower_rank_and_its_end_is_announced() -> None:
    """Two CVs on one input cannot both sit at their setpoints: the rank-3 setpoint gives way, the rank-2 one
    holds; the relaxation starts once and ends RELAXATION_RETURN_SCANS scans after the conflict is gone."""
    from service.core.optimizer import RELAXATION_RETURN_SCANS

    g = np.array([[1.0], [2.0]])
    cfg = OptimizerConfig(ranks={"a:setpoint": 2, "b:setpoint": 3})
    layer = EconomicLayer(cfg, ("a", "b"), ("u",), g, -np.ones(1), np.ones(1), np.zeros(1), np.zeros(2))
    inf = np.full(2, np.inf)

    def step(setpoint: list[float], scan: int) -> list:
        layer.step(np.zeros(2), -np.ones(1), np.ones(1), -inf, inf, np.array(setpoint), np.ones(2, bool),
                   np.zeros(1), np.zeros(1), np.zeros(2))
        return layer.relaxation_events(0.0, scan)

    events = step([0.5, 0.5], 1)  # u = 0.5 holds a; b is then 1.0, 0.5 above its setpoint
    assert [(e.kind, e.constraint, e.rank, round(e.amount, 9)) for e in events] == [
        ("relaxation_started", "b:setpoint", 3, 0.5)]
    assert layer.status()["relaxed"] == {"b:setpoint": pytest.approx(0.5)}
    assert layer.status()["state"] == {"u": "free", "a": "at_setpoint", "b": "relaxed"}
    assert step([0.5, 0.5], 2) == []
    quiet = [step([0.5, 1.0], k) for k in range(3, 3 + RELAXATION_RETURN_SCANS)]
    assert all(e == [] for e in quiet[:-1]) and [e.kind for e in quiet[-1]] == ["relaxation_ended"]


def _kkt_bound(qp, x: np.ndarray, tol: float = 1e-7) -> tuple[float, float]:
    """(largest violation, bound on ‖x − x*‖) for the QP min ½xᵀHx + fᵀx within its bounds and rows, from its
    KKT conditions alone: multipliers of the active rows by bounded least squares, ‖ρ‖ / λmin(H)."""
    a = np.vstack([np.eye(x.size), qp.a])
    lo, hi = np.concatenate([qp.x_low, qp.a_low]), np.concatenate([qp.x_high, qp.a_high])
    ax = a @ x
    scale = np.maximum(1.0, np.abs(ax))
    at_hi, at_lo = ax >= hi - tol * scale, ax <= lo + tol * scale
    act = np.flatnonzero(at_hi | at_lo)
    grad = qp.h @ x + qp.f
    sign = (np.where(at_hi[act] & ~at_lo[act], 0.0, -np.inf), np.where(at_lo[act] & ~at_hi[act], 0.0, np.inf))
    rho = grad + a[act].T @ lsq_linear(-a[act].T, grad, bounds=sign).x if act.size else grad
    return float(np.max(np.maximum(lo - ax, 0) + np.maximum(ax - hi, 0))), \
        float(np.linalg.norm(rho) / np.linalg.eigvalsh(qp.h)[0])


def test_the_mpc_tracking_the_targets_still_moves_by_the_exact_optimum_of_its_qp() -> None:
    """With the layer the MPC's QP has the same form (only its setpoint and input-target vectors come from the
    layer): every move of 120 SCP case-1 scans is its exact optimum by the KKT conditions (no second solver),
    and a move 1e-3 off is not."""
    cfg = load_config(SCP)
    model = model_io.load(cfg.model)
    sup = Supervisor(cfg, model)
    sp = ScenarioPlant(load_scenario(SCENARIOS_DIR / "scp-case1.toml"), seed=1)
    s, worst = sp.sample(), (0.0, 0.0)
    for _ in range(120):
        out = sup.scan([sample_message(sup.config.plant_id, s)])
        violation, bound = _kkt_bound(sup.core.mpc.last_qp(), sup.core.mpc.last_solution)
        worst = (max(worst[0], violation), max(worst[1], bound))
        s = sp.apply(np.array([out.command[n] for n in sup.inputs]))
    assert sup.status()["optimizer"]["targets"] and worst[0] < 1e-9 and worst[1] < 1e-8
    off = sup.core.mpc.last_solution.copy()
    off[2] += 1e-3
    assert _kkt_bound(sup.core.mpc.last_qp(), off)[1] > 1e-6 or _kkt_bound(sup.core.mpc.last_qp(), off)[0] > 1e-9


def test_a_zone_cv_refuses_a_setpoint_while_the_layer_runs() -> None:
    """Hostile review: set_setpoint on the zone CV was applied and did nothing. Refused (the setpoints as they
    were) while the layer runs; with the layer off the MPC tracks setpoints again, so it is taken."""
    from service.scan.supervisor import Supervisor

    cfg = load_config(CSTH)
    sup = Supervisor(cfg, model_io.load(cfg.model))
    before = sup.setpoints.copy()
    reply, _, _ = sup.handle_op(b'{"op": "set_setpoint", "signal": "temperature", "value": 11.2}')
    assert reply["accepted"] is False and "zone CV" in reply["reason"]
    assert np.array_equal(sup.setpoints, before)
    assert sup.handle_op(b'{"op": "set_setpoint", "signal": "level", "value": 12.1}')[0]["accepted"]
    assert sup.handle_op(b'{"op": "set_optimizer", "enabled": false}', "engineer")[0]["accepted"]
    assert sup.handle_op(b'{"op": "set_setpoint", "signal": "temperature", "value": 11.2}')[0]["accepted"]
