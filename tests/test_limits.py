"""Run-time limits and per-variable control (service.scan.limits), against independent computations: the KKT
conditions of the QP built independently (tests/test_mpc.py) with the limits in force, an MPC configured
without a CV, the limit trajectory, the CSTH emulator in closed loop."""

import json
from dataclasses import replace

import numpy as np
import pytest
from test_mpc import closed_loop_problems, independent_qp, kkt_certificate

from apc_common import model as model_io
from apc_common.wire import Measurement, encode
from plant_emulator.csth import CsthConfig, CsthPlant
from service.config import BUILTIN_CSTH, ConfigError, ServiceConfig
from service.core.estimator import augment
from service.core.mpc import Mpc, MpcProblem, MpcStatus
from service.core.synthetic import csth_like

# -- the MPC: limits and enabled outputs as vectors -------------------------------------------------


GOOD = {"level": 12.0, "temperature": 11.0, "hot_water_flow": 7.0}  # hot_water_flow: measured


def test_run_time_limits_are_the_exact_optimum_of_the_qp_with_those_limits():
    """Limits set at run time (inputs tightened, soft limits on both outputs that had none configured) give
    the optimum of the QP built independently with those limits, to 1e-6 by its KKT conditions, with the
    limits active; the move stays within the input limits in force."""
    u_low, u_high = np.array([-0.6, -0.8]), np.array([0.7, 0.5])
    y_low, y_high = np.array([-0.3, -0.35]), np.array([0.3, 0.35])
    active, runtimes = 0, {}
    for mpc, aug, prob, z, y, r, u_prev in closed_loop_problems("csth", seeds=[1, 2], scans=40):
        if id(mpc) not in runtimes:  # one MPC per plant, with both outputs limitable
            runtimes[id(mpc)] = Mpc(aug, replace(prob, limitable=np.ones(2, dtype=bool)))
            runtimes[id(mpc)].set_limits(u_low, u_high, y_low, y_high)
        runtime = runtimes[id(mpc)]
        u_prev = np.clip(u_prev, u_low, u_high)
        res = runtime.solve(z, y, r, u_prev)
        mpc.solve(z, y, r, u_prev)  # the closed loop of the helper goes on with its own MPC
        assert res.status is MpcStatus.SOLVED
        assert np.all(res.u >= u_low) and np.all(res.u <= u_high)
        limited = replace(prob, u_low=u_low, u_high=u_high, y_low=y_low, y_high=y_high)
        hess, grad0, g, h, is_limit = independent_qp(aug, limited, z, y, r, u_prev)
        bound, violation, rows = kkt_certificate(hess, grad0, g, h, runtime.last_solution)
        assert violation < 1e-7 and bound < 1e-6
        active += int(np.any(rows & is_limit))
    assert active > 20  # the run-time limits were active in most scans


def csth_mpc(**updates):
    model, cfg = csth_like(seed=2)
    cfg = cfg.model_copy(update=dict(prediction_horizon=60, u_low=[-1.0, -1.0], u_high=[1.0, 1.0],
                                     y_low=[-0.2, -0.2], y_high=[0.2, 0.2]) | updates)
    aug = augment(model, "ssmpc-a", 1e-4)
    return aug, MpcProblem.from_config(cfg, model), cfg, model


def test_a_disabled_cv_has_no_weight_and_no_limits_but_is_still_predicted():
    """With output 0 disabled the move is that of an MPC configured without it (WE 0, no limits on it), and the
    optimum of the independent QP built that way (KKT); enabled again, the move is the original MPC's."""
    aug, prob, cfg, model = csth_mpc()
    mpc = Mpc(aug, prob)
    without = Mpc(aug, MpcProblem.from_config(cfg.model_copy(update=dict(we=[0.0, cfg.we[1]], y_low=[None, -0.2],
                                                                         y_high=[None, 0.2])), model))
    reference = Mpc(aug, prob)
    rng = np.random.default_rng(5)
    z, y, r, u_prev = rng.normal(scale=0.3, size=aug.na), rng.normal(size=2), np.array([0.6, -0.1]), np.zeros(2)
    enabled = mpc.solve(z, y, r, u_prev).u
    mpc.set_outputs_enabled(np.array([False, True]))
    disabled = mpc.solve(z, y, r, u_prev)
    np.testing.assert_allclose(disabled.u, without.solve(z, y, r, u_prev).u, atol=1e-7)
    assert np.max(np.abs(disabled.u - enabled)) > 1e-2  # output 0 did weigh before
    # The independent QP without output 0: the product's solution without output 0's slack (0, its rows relaxed).
    hess, grad0, g, h, _ = independent_qp(aug, without.prob, z, y, r, u_prev)
    x = np.delete(mpc.last_solution, mpc.last_solution.size - 2)  # slacks are ordered by output
    bound, violation, _ = kkt_certificate(hess, grad0, g, h, x)
    assert violation < 1e-7 and bound < 1e-6
    assert mpc.predicted_outputs(z).shape == (prob.p, 2) and np.all(np.isfinite(mpc.predicted_outputs(z)[:, 0]))
    mpc.set_outputs_enabled(np.ones(2, dtype=bool))
    np.testing.assert_allclose(mpc.solve(z, y, r, u_prev).u, reference.solve(z, y, r, u_prev).u, atol=1e-9)


# -- the service: CSTH emulator in closed loop -------------------------------------------------------

LEVEL_LIMITS = {"variables": {"level": {"engineering_low": 6.0, "engineering_high": 18.0, "operator_low": 8.0,
                                        "operator_high": 16.0},
                              "temperature": {"engineering_low": 6.0, "engineering_high": 18.0},
                              "level_setpoint": {"operator_low": 6.0, "operator_high": 18.0, "ramp_per_scan": 0.05}}}


def make_sup(limits=None, **extra):
    from service.scan.supervisor import Supervisor

    cfg = ServiceConfig.model_validate(BUILTIN_CSTH | {"limits": LEVEL_LIMITS if limits is None else limits} | extra)
    return Supervisor(cfg, model_io.load(cfg.model))


def op(sup, role="operator", **request):
    reply, _, _ = sup.handle_op(json.dumps(request).encode(), role)
    return reply


def run(sup, plant, scans, start, ops=None):
    """Closed loop; `ops` maps a scan number to the requests sent before it. Returns the commands (scans × m)."""
    names, inputs = plant.spec.measurement_names, plant.spec.input_names
    commands = []
    for k in range(start, start + scans):
        for request in (ops or {}).get(k, []):
            assert op(sup, **request)["accepted"]
        measured, _ = plant.measure()
        values = dict(zip(names, map(float, measured), strict=True))
        out = sup.scan([encode(Measurement(plant_id="csth", seq=k, t_s=float(k), values=values))])
        u = np.array([out.command[n] for n in inputs])
        assert np.all(u >= sup.core.u_low) and np.all(u <= sup.core.u_high)
        commands.append(u)
        plant.step(u, np.zeros(1))
    return np.array(commands)


SETPOINT_STEPS = {60: [{"op": "set_setpoint", "signal": "level", "value": 13.0}],
                  140: [{"op": "set_setpoint", "signal": "temperature", "value": 11.6}],
                  220: [{"op": "set_setpoint", "signal": "level", "value": 11.5}]}


def test_an_mv_out_of_service_never_moves_and_the_mpc_plans_with_the_other():
    """steam_valve out of service at scan 30: through setpoint steps on both outputs (300 scans, noise on) its
    command is exactly the value it was taken out at, while level_setpoint moves; the same run with it in
    service moves it. Back in service it starts from its held value."""
    plant = CsthPlant(CsthConfig(noise="generated"), rng=4)
    sup = make_sup()
    ops = SETPOINT_STEPS | {30: [{"op": "set_mv", "signal": "steam_valve", "in_service": False}]}
    u = run(sup, plant, 300, 0, ops)
    held = u[29, 1]
    assert np.all(u[30:, 1] == held)
    assert np.ptp(u[30:, 0]) > 0.5
    assert sup.status()["mv_in_service"] == {"level_setpoint": True, "steam_valve": False}
    free = run(make_sup(), CsthPlant(CsthConfig(noise="generated"), rng=4), 300, 0, SETPOINT_STEPS)
    assert np.ptp(free[30:, 1]) > 0.5  # in service, the same run moves it
    # Back in service: its limits in force contain the held value and the core starts from it.
    assert op(sup, op="set_mv", signal="steam_valve", in_service=True)["accepted"]
    limits = sup.status()["limits"]["steam_valve"]
    assert limits["low"] <= held <= limits["high"]
    assert sup.core.u_prev[1] + sup.model.u0[1] == held


def test_a_limit_change_never_steps_the_command_by_more_than_the_ramp():
    """level_setpoint's high limit is cut 3 mA below its steady command (ramp 0.05 mA/scan): the limit in force
    moves by exactly the ramp per scan to its target, the command stays under it and never moves by more
    than the ramp; with a ramp of 100 the same change steps the command by 3 mA."""

    def cut(ramp):
        limits = json.loads(json.dumps(LEVEL_LIMITS))
        limits["variables"]["level_setpoint"]["ramp_per_scan"] = ramp
        sup, plant = make_sup(limits), CsthPlant(CsthConfig(noise="off"), rng=0)
        u0 = run(sup, plant, 80, 0)[-1]
        target = float(u0[0]) - 3.0
        assert op(sup, op="set_limits", variable="level_setpoint", low=6.0, high=target)["accepted"]
        highs, commands = [], []
        for k in range(80, 330):  # 20 → about 9 mA at 0.05 mA per scan: 220 scans
            commands.append(run(sup, plant, 1, k)[0])
            highs.append(sup.status()["limits"]["level_setpoint"]["high"])
        return u0, target, np.array(highs), np.array(commands)

    u0, target, highs, u = cut(0.05)
    dh = np.diff(np.concatenate([[20.0], highs]))  # from the configured 20 mA
    assert np.all(dh <= 0) and np.all(dh >= -0.05 - 1e-12) and highs[-1] == target
    assert np.all(u[:, 0] <= highs + 1e-9)
    steps = np.abs(np.diff(np.vstack([u0, u]), axis=0))
    assert steps[:, 0].max() <= 0.05 + 1e-9 and steps[:, 0].max() > 0.049  # walked in at the ramp
    _, _, _, stepped = cut(100.0)
    assert abs(stepped[0, 0] - u0[0]) > 2.9
    # The other input follows the process the limit changes, smoothly: far smaller moves than after the step.
    assert steps[:, 1].max() < 0.25 * np.abs(np.diff(np.vstack([u0, stepped]), axis=0))[:, 1].max()


def test_a_cv_limit_ramps_in_and_holds_as_a_soft_limit():
    """A tightened high limit on level below its value ramps in at the default ramp (1 % of the 12 mA
    engineering span per scan) and level settles within it (the soft limit met once it can be)."""
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    sup = make_sup()
    run(sup, plant, 60, 0)
    assert op(sup, op="set_setpoint", signal="level", value=11.0)["accepted"]
    assert op(sup, op="set_limits", variable="level", low=8.0, high=11.5)["accepted"]
    highs = []
    for k in range(60, 400):
        run(sup, plant, 1, k)
        highs.append(sup.status()["limits"]["level"]["high"])
    assert np.all(np.diff(highs) >= -0.12 - 1e-12) and highs[-1] == 11.5
    assert sup.last_measured[0] <= 11.5 + 1e-3


BAD_REQUESTS = [
    ({"op": "set_limits", "variable": "level", "low": 12.0, "high": 12.0}, "operator", "low:"),
    ({"op": "set_limits", "variable": "level", "low": 13.0, "high": 12.0}, "operator", "low:"),
    ({"op": "set_limits", "variable": "level", "low": 7.0, "high": 15.0}, "operator", "low: 7.0 below the operator"),
    ({"op": "set_limits", "variable": "level", "low": 9.0, "high": 19.0}, "engineer", "high: 19.0 above the engin"),
    ({"op": "set_limits", "variable": "level", "low": 9.0, "high": 11.0}, "operator", "setpoint of level"),
    ({"op": "set_limits", "variable": "flow", "low": 9.0, "high": 11.0}, "operator", "variable: 'flow'"),
    ({"op": "set_limits", "variable": "level", "low": "9", "high": 11.0}, "operator", "low"),
    ({"op": "set_limits", "variable": "level", "low": float("nan"), "high": 11.0}, "operator", "low"),
    ({"op": "set_limits", "variable": "level", "low": 9.0, "high": float("inf")}, "operator", "high"),
    ({"op": "set_limits", "variable": "level", "low": 9.0}, "operator", "high"),
    ({"op": "set_limits", "variable": "level", "low": 9.0, "high": 11.0, "rate": 1}, "operator", "rate"),
    ({"op": "set_cv", "signal": "pressure", "enabled": False}, "operator", "signal: 'pressure'"),
    ({"op": "set_cv", "signal": "level", "enabled": "false"}, "operator", "enabled"),
    ({"op": "set_mv", "signal": "level", "in_service": False}, "operator", "signal: 'level'"),
    ({"op": "set_mv", "signal": "steam_valve", "in_service": 0}, "operator", "in_service"),
]


@pytest.mark.parametrize(("request_", "role", "reason"), BAD_REQUESTS)
def test_bad_requests_are_refused_with_the_field_and_change_nothing(request_, role, reason):
    sup = make_sup()
    sup.scan([encode(Measurement(plant_id="csth", seq=0, t_s=0.0, values=GOOD))])
    before = (json.dumps(sup.status()), json.dumps(sup.retained_state()))
    reply = op(sup, role, **request_)
    assert not reply["accepted"] and reason in reply["reason"], reply
    assert (json.dumps(sup.status()), json.dumps(sup.retained_state())) == before


def test_limits_need_engineering_bounds_and_the_role_decides_the_bounds():
    sup = make_sup(limits={})  # the built-in CSTH: no CV limits configured, so none to set
    reply = op(sup, op="set_limits", variable="level", low=8.0, high=16.0)
    assert not reply["accepted"] and "engineering bounds" in reply["reason"]
    # An MV's engineering bounds default to its configured limits (4–20 mA).
    assert op(sup, op="set_limits", variable="steam_valve", low=5.0, high=19.0)["accepted"]
    assert not op(sup, op="set_limits", variable="steam_valve", low=3.0, high=19.0)["accepted"]
    sup = make_sup()
    assert not op(sup, op="set_limits", variable="level", low=7.0, high=16.0)["accepted"]
    assert op(sup, "engineer", op="set_limits", variable="level", low=7.0, high=16.0)["accepted"]
    assert sup.status()["limits"]["level"]["target_low"] == 7.0
    out = op(sup, op="set_mv", signal="steam_valve", in_service=False)
    assert out["accepted"]
    reply = op(sup, op="set_mode", mode="manual", outputs={"steam_valve": 12.0})
    assert not reply["accepted"] and "outputs.steam_valve: out of service" in reply["reason"]


def test_per_variable_control_and_limits_survive_a_restart_and_older_files_still_load():
    sup = make_sup()
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    run(sup, plant, 20, 0, {5: [{"op": "set_mv", "signal": "steam_valve", "in_service": False},
                                {"op": "set_cv", "signal": "temperature", "enabled": False},
                                {"op": "set_limits", "variable": "level", "low": 9.0, "high": 15.0}]})
    state = json.loads(json.dumps(sup.retained_state()))
    again = make_sup()
    again.restore(state)
    status = again.status()
    assert status["mv_in_service"]["steam_valve"] is False and status["cv_enabled"]["temperature"] is False
    assert status["limits"] == sup.status()["limits"]
    assert again.core.u_low[1] == again.core.u_high[1] == sup.last_command[1]
    assert list(again.core.mpc.outputs_enabled) == [True, False]
    from service.commands.check import in_force

    lines = in_force(again, again.config, state)
    assert "out of the controller: CV temperature, MV steam_valve (retained)" in lines
    assert any(line.startswith("limits level [") and "ramping to [9, 15] (retained)" in line for line in lines)
    older = {k: v for k, v in state.items() if k not in ("limits", "cv_enabled", "mv_in_service")}
    fresh = make_sup()
    fresh.restore(older)
    assert all(fresh.status()["mv_in_service"].values()) and all(fresh.status()["cv_enabled"].values())


def test_a_cv_back_in_has_its_limits_widened_to_where_it_is_and_ramped_back():
    """level leaves the controller, its low limit is raised above its value meanwhile; back in, the limit in
    force starts at level's value (no soft-limit kick) and ramps back to the target at the ramp."""
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    sup = make_sup()
    run(sup, plant, 30, 0, {5: [{"op": "set_cv", "signal": "level", "enabled": False},
                                {"op": "set_setpoint", "signal": "level", "value": 13.0},
                                {"op": "set_limits", "variable": "level", "low": 12.8, "high": 16.0}]})
    run(sup, plant, 60, 30)
    level = float(sup.last_measured[0])
    assert level < 12.8 and sup.status()["limits"]["level"]["low"] == 12.8  # ramped in while out
    assert op(sup, op="set_cv", signal="level", enabled=True)["accepted"]
    assert sup.status()["limits"]["level"]["low"] == level
    lows = []
    for k in range(90, 100):
        run(sup, plant, 1, k)
        lows.append(sup.status()["limits"]["level"]["low"])
    np.testing.assert_allclose(np.diff([level, *lows])[: int((12.8 - level) // 0.12)], 0.12)
    assert lows[-1] == 12.8


def test_a_compensation_beyond_its_bound_takes_the_cv_out_when_configured():
    """A forged 6 mA temperature offset (beyond its 4.35 mA bound): with auto_take_out the temperature CV
    leaves the controller with a variable_taken_out event; without it (the default) it stays in."""
    from test_supervisor import run_with_temperature_bias

    sup = make_sup(limits=LEVEL_LIMITS | {"auto_take_out": True})
    events = run_with_temperature_bias(sup, 6.0, scans=260)
    taken = [e for e in events if e.kind == "variable_taken_out"]
    assert [(e.variable, e.level) for e in taken] == [("temperature", "WARN")]
    assert "sensor:temperature" in taken[0].reason
    assert sup.status()["cv_enabled"] == {"level": True, "temperature": False}
    assert not sup.core.mpc.outputs_enabled[1]
    default = make_sup()
    events = run_with_temperature_bias(default, 6.0, scans=260)
    assert any(e.kind == "compensation_beyond_bound" for e in events)
    assert not any(e.kind == "variable_taken_out" for e in events) and all(default.status()["cv_enabled"].values())


def test_an_actuator_compensation_beyond_its_bound_takes_the_mv_out_held_at_its_command():
    from service.scan.events import EVENT

    sup = make_sup(limits=LEVEL_LIMITS | {"auto_take_out": True})
    run(sup, CsthPlant(CsthConfig(noise="off"), rng=0), 10, 0)
    beyond = EVENT.validate_python({"kind": "compensation_beyond_bound", "t_s": 9.0, "scan": 10, "step": "isolation",
                                    "location": {"type": "actuator", "signal": "steam_valve"}, "estimate": 9.0,
                                    "cumulative": 0.0, "bound": 8.0})
    taken = sup.take_out.beyond_bound(beyond, 9.0, 10)
    assert taken.kind == "variable_taken_out" and taken.variable == "steam_valve"
    assert sup.core.u_low[1] == sup.core.u_high[1] == sup.last_command[1]
    assert sup.take_out.beyond_bound(beyond, 9.0, 10) is None  # already out: no second event


def test_limits_config_errors_name_the_field():
    cases = [({"variables": {"flow": {}}}, "[limits] variables.flow: 'flow' is not"),
             ({"variables": {"level": {"engineering_low": 6.0, "engineering_high": 18.0, "operator_low": 5.0}}},
              "[limits] variables.level: operator bounds"),
             ({"variables": {"level": {"operator_low": 5.0}}}, "[limits] variables.level: engineering bounds are not"),
             ({"variables": {"steam_valve": {"engineering_low": 5.0}}}, "the configured limits [4, 20] lie outside")]
    for limits, text in cases:
        with pytest.raises(ConfigError, match=None) as err:
            make_sup(limits=limits)
        assert text in str(err.value), str(err.value)


def test_apc_simulate_with_a_service_config_starts_with_the_services_limits(tmp_path):
    """`apc simulate --config` runs the service's [limits] as the service starts with them: level, settable
    through its engineering bounds, has them in force (soft rows in the QP), as in the service."""
    from service.commands import simulate as sim

    scenario = tmp_path / "s.toml"
    scenario.write_text('[plant]\nkind = "csth"\nseed = 3\nduration_s = 5\n')
    config = tmp_path / "service.toml"
    config.write_text('plant_id = "csth"\nmodel = "shipped:csth"\n[controller]\nwe = [0.1, 1.0]\nwu = [0.5, 0.6]\n'
                      'u_low = [4, 4]\nu_high = [20, 20]\n[limits.variables.level]\nengineering_low = 6.0\n'
                      'engineering_high = 18.0\n')
    setup = sim.setup_from_settings(sim.SimulationSettings(scenario=scenario, config=config))
    run_ = sim.simulate(setup, True, 3, record=True)
    low, high = run_.traces[0].output_limits
    assert (low[0], high[0]) == (6.0, 18.0) and np.isinf(low[1]) and np.isinf(high[1])
    sup_limits = make_sup(limits={"variables": {"level": {"engineering_low": 6.0, "engineering_high": 18.0}}})
    assert sup_limits.status()["limits"]["level"] == {"low": 6.0, "high": 18.0, "target_low": 6.0,
                                                     "target_high": 18.0}


# -- review of issue 16: the findings, each against an independent computation -----------------------


def test_the_steady_target_of_a_held_input_is_its_value_and_the_free_one_the_1d_optimum():
    """With WS > 0 and input 1 held (low = high, an MV out of service) the steady-state target keeps input 1 at
    its value and input 0 is the closed-form optimum of the 1-D weighted least squares, clipped into its bounds
    (a convex 1-D quadratic); the MPC solves (lsq_linear refuses low = high, this used to raise every scan)."""
    aug, prob, _, _ = csth_mpc(ws=[0.1, 0.1])
    mpc = Mpc(aug, prob)
    held = 0.3
    mpc.set_limits(np.array([-1.0, held]), np.array([1.0, held]), prob.y_low, prob.y_high)
    rng = np.random.default_rng(3)
    for _ in range(20):
        r, d_hat = rng.normal(scale=0.3, size=2), rng.normal(scale=0.1, size=aug.nd)
        us = mpc.steady_target(r, d_hat)
        w = np.sqrt(prob.we)
        a, b = w[:, None] * mpc._g_ss, w * (r - mpc._g_d @ d_hat)
        rest = b - a[:, 1] * held
        expected = np.clip(a[:, 0] @ rest / (a[:, 0] @ a[:, 0]), -1.0, 1.0)
        assert us[1] == held
        assert us[0] == pytest.approx(expected, abs=1e-9)
    mpc.set_limits(np.array([0.2, held]), np.array([0.2, held]), prob.y_low, prob.y_high)  # all held
    assert mpc.steady_target(r, d_hat).tolist() == [0.2, held]
    res = mpc.solve(rng.normal(scale=0.1, size=aug.na), np.zeros(2), np.zeros(2), np.array([0.2, held]))
    assert res.status is MpcStatus.SOLVED and res.u.tolist() == [0.2, held]


def test_with_ws_an_mv_out_of_service_keeps_the_service_controlling():
    """`[controller] ws` set and steam_valve out of service: every scan solves (no solver fallback, no exception),
    steam_valve stays at its held value and level_setpoint still moves with a setpoint step."""
    from service.core.mpc import MpcConfig

    sup = make_sup(controller=MpcConfig.csth().model_dump() | {"ws": [0.1, 0.1]})
    plant = CsthPlant(CsthConfig(noise="generated"), rng=2)
    ops = {20: [{"op": "set_mv", "signal": "steam_valve", "in_service": False}],
           30: [{"op": "set_setpoint", "signal": "level", "value": 13.0}]}
    u = run(sup, plant, 80, 0, ops)
    assert sup.counters.solver_fallbacks == 0
    assert np.all(u[20:, 1] == u[19, 1]) and np.ptp(u[30:, 0]) > 0.3


@pytest.mark.parametrize("ramp", [None, 0.2, 0.5])
def test_an_mv_limit_never_ramps_faster_than_du_max_so_the_qp_stays_feasible(ramp):
    """du_max 0.1 mA/scan and level_setpoint's high limit cut far below its command with a ramp (the default
    0.16 mA/scan, 0.2, 0.5) above du_max: the limit in force moves by at most du_max per scan, every scan
    solves (no solver fallback) and no command moves by more than du_max; the limit reaches its target."""
    from service.core.mpc import MpcConfig

    limits = {"variables": {} if ramp is None else {"level_setpoint": {"ramp_per_scan": ramp}}}
    sup = make_sup(limits, controller=MpcConfig.csth().model_dump() | {"du_max": [0.1, 0.1]})
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    u0 = run(sup, plant, 40, 0)[-1]
    assert op(sup, op="set_limits", variable="level_setpoint", low=4.0, high=8.0)["accepted"]
    highs, commands = [20.0], [u0]
    for k in range(40, 200):
        commands.append(run(sup, plant, 1, k)[0])
        highs.append(sup.status()["limits"]["level_setpoint"]["high"])
    assert sup.counters.solver_fallbacks == 0
    assert np.abs(np.diff(highs)).max() <= 0.1 + 1e-12 and highs[-1] == 8.0
    assert np.abs(np.diff(np.array(commands), axis=0)).max() <= 0.1 + 1e-9


def test_an_mv_out_of_service_in_manual_is_shown_and_put_back_at_its_held_value():
    """Manual with steam_valve 15, then steam_valve out of service before the next scan: it is held at the command
    it had, and status shows that as its manual output; put back in service it stays there (no step to the stale
    15), and the other MV keeps the operator's value throughout."""
    sup, plant = make_sup(), CsthPlant(CsthConfig(noise="off"), rng=0)
    before = run(sup, plant, 30, 0)[-1]
    assert op(sup, op="set_mode", mode="manual", outputs={"steam_valve": 15.0})["accepted"]
    assert op(sup, op="set_mv", signal="steam_valve", in_service=False)["accepted"]
    u = run(sup, plant, 5, 30)
    assert np.all(u[:, 1] == before[1]) and sup.status()["manual_outputs"]["steam_valve"] == before[1]
    assert op(sup, op="set_mv", signal="steam_valve", in_service=True)["accepted"]
    after = run(sup, plant, 3, 35)
    assert np.all(after[:, 1] == before[1]) and np.all(after[:, 0] == before[0])


def test_manual_outputs_and_setpoints_stay_within_the_role_bounds():
    """level_setpoint's operator bounds are [6, 18] and level's [8, 16] (engineering [4, 20] and [6, 18]): an
    operator's manual output 19.9 and setpoint 17.5 are refused, naming the field, and change nothing; an
    engineer may set both (within the engineering bounds, not beyond them)."""
    sup, plant = make_sup(), CsthPlant(CsthConfig(noise="off"), rng=0)
    run(sup, plant, 5, 0)
    before = json.dumps(sup.status(), sort_keys=True)
    manual = {"op": "set_mode", "mode": "manual", "outputs": {"level_setpoint": 19.9}}
    reply = op(sup, **manual)
    assert not reply["accepted"] and reply["reason"].startswith("outputs.level_setpoint: 19.9 outside [6, 18]")
    reply = op(sup, op="set_setpoint", signal="level", value=17.5)
    assert not reply["accepted"] and reply["reason"].startswith("value: 17.5 outside [8, 16]")
    assert json.dumps(sup.status(), sort_keys=True) == before
    assert op(sup, role="engineer", op="set_setpoint", signal="level", value=17.5)["accepted"]
    assert not op(sup, role="engineer", op="set_setpoint", signal="level", value=18.5)["accepted"]
    assert op(sup, role="engineer", **manual)["accepted"]
    assert run(sup, plant, 1, 5)[0][0] == 19.9


@pytest.mark.parametrize(("kept", "reason"), [
    ([15.0, 5.0, 6.0, 14.0], "limits.steam_valve: in force low 15 above high 5"),
    ([6.0, 14.0, 14.0, 6.0], "limits.steam_valve: target low 14 not below")])
def test_retained_inverted_limits_are_refused_naming_the_field_and_change_nothing(kept, reason):
    """A retained steam_valve limits entry with low above high (in force or target) is refused with the field and
    the fix, the service unchanged (it used to load and step the command 11.8 → 5 at restart); limits beyond
    today's engineering bounds are clipped into them (a configuration may narrow them)."""
    sup, plant = make_sup(), CsthPlant(CsthConfig(noise="off"), rng=0)
    run(sup, plant, 20, 0)
    state = json.loads(json.dumps(sup.retained_state()))
    again = make_sup()
    before = json.dumps(again.status(), sort_keys=True)
    state["limits"]["steam_valve"] = kept
    with pytest.raises(ValueError, match=reason) as err:
        again.restore(state)
    assert "apc state reset" in str(err.value) and json.dumps(again.status(), sort_keys=True) == before
    state["limits"]["steam_valve"] = [2.0, 25.0, 3.0, 21.0]
    again.restore(state)
    assert again.status()["limits"]["steam_valve"] == {"low": 4.0, "high": 20.0, "target_low": 4.0,
                                                       "target_high": 20.0, "held": None}


def test_a_configured_mv_ramp_above_du_max_is_a_warning_naming_the_field():
    from service.core.mpc import MpcConfig

    sup = make_sup({"variables": {"steam_valve": {"ramp_per_scan": 0.5}}},
                   controller=MpcConfig.csth().model_dump() | {"du_max": [0.1, 0.1]})
    [warning] = [w for w in sup.config_warnings if "ramp_per_scan" in w]
    assert "[limits] variables.steam_valve.ramp_per_scan: 0.5 is above [controller] du_max 0.1" in warning
    assert sup.limits.ramp[-1] == 0.1
    assert not [w for w in make_sup({"variables": {"steam_valve": {"ramp_per_scan": 0.05}}},
                                    controller=MpcConfig.csth().model_dump() | {"du_max": [0.1, 0.1]}).config_warnings
                if "ramp_per_scan" in w]


@pytest.mark.parametrize("setpoint_filter", [None, [0.9, 0.9]])
def test_a_cv_back_in_moves_the_command_as_a_setpoint_step_of_its_accrued_error(setpoint_filter):
    """level out, its setpoint moved 12 → 14 meanwhile, level back in 55 scans later: the largest move after the
    re-enable is that of the same setpoint step made with level in (within 2 %), with and without a setpoint
    filter (which softens both). The figures in docs/mpc.md are this test's, printed with -s."""
    from service.core.mpc import MpcConfig

    ctrl = MpcConfig.csth().model_dump() | ({} if setpoint_filter is None else {"setpoint_filter": setpoint_filter})

    def largest_move(ops, after):
        sup, plant = make_sup(controller=ctrl), CsthPlant(CsthConfig(noise="off"), rng=0)
        u = run(sup, plant, 240, 0, ops)
        return np.abs(np.diff(u[after - 1:after + 3], axis=0)).max(axis=0)

    step = {"op": "set_setpoint", "signal": "level", "value": 14.0}
    back_in = largest_move({40: [{"op": "set_cv", "signal": "level", "enabled": False}], 45: [step],
                            100: [{"op": "set_cv", "signal": "level", "enabled": True}]}, 100)
    stepped = largest_move({45: [step]}, 45)
    print(f"setpoint_filter {setpoint_filter}: back in {back_in.round(3)}, setpoint step {stepped.round(3)} mA")
    np.testing.assert_allclose(back_in, stepped, rtol=0.02)
    assert stepped[0] > 0.3  # a real move: the test could fail


def test_the_status_of_an_mv_out_of_service_shows_the_value_the_mpc_holds_it_at(capsys):
    """Issue 25: after `apc ctl mv <mv> out` the status showed the run-time limits, not the held bound the
    MPC uses. Its `held` is the bound the core was given (low = high), and `apc ctl status` shows it."""
    from service import cli
    from service.commands import ctl
    from service.scan.supervisor import Supervisor

    cfg = ServiceConfig.builtin_csth()
    sup = Supervisor(cfg, model_io.load(cfg.model))
    sup.scan([encode(Measurement(plant_id="csth", seq=0, t_s=0.0, values={"level": 12.0, "temperature": 11.0}))])
    assert sup.status()["limits"]["steam_valve"]["held"] is None
    reply, _, _ = sup.handle_op(b'{"op": "set_mv", "signal": "steam_valve", "in_service": false}')
    assert reply["accepted"], reply
    entry = sup.status()["limits"]["steam_valve"]
    i = sup.inputs.index("steam_valve")
    given = (sup.core._u_low[i] + sup.model.u0[i], sup.core._u_high[i] + sup.model.u0[i])  # what the MPC has
    assert entry["held"] == pytest.approx(sup.last_command[i]) and given == pytest.approx((entry["held"],) * 2)
    assert entry["low"] < entry["held"] < entry["high"]  # the limits it returns to stay shown beside it
    link = type("Link", (), {"query": lambda self, *a, **k: [json.dumps(sup.status()).encode()],
                             "wait_for_token": lambda self, *a: True})()
    assert ctl.execute(cli.build_parser("ctl").parse_args(["ctl", "status"]), link, ctl.Keys("csth")) == 0
    [row] = [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("steam_valve ")]
    assert row[3:7] == ["held", f"{entry['held']:.4g}", "held", f"{entry['held']:.4g}"] and row[-1] == "no"
