"""Tests of the CSTH plant emulator (the plant_emulator/csth package).

Steady states, step responses against independent checks (mass/energy balances at the new
steady state, an independently integrated energy balance, a scipy linearisation of the tank
right-hand side), noise statistics, replay, saturation, determinism and the seed calibration.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.optimize import approx_fprime, brentq

from plant_emulator.csth import calibration, config, noise, tables, tank
from plant_emulator.csth.config import SEED_CONSTANTS, CsthConfig, CsthConstants
from plant_emulator.csth.equilibrium import equilibrium
from plant_emulator.csth.plant import CsthPlant
from plant_emulator.csth.tables import level_cm_to_ma, level_ma_to_cm, temperature_c_to_ma, temperature_ma_to_c

ZERO = np.zeros(1)


def run(p: CsthPlant, n: int, u=None, d=0.0, true: bool = True, cold=None) -> np.ndarray:
    u = p.spec.nominal_inputs if u is None else np.asarray(u, dtype=float)
    out = np.empty((n, 4))
    for i in range(n):
        p.step(u, np.array([d] if cold is None else [d, cold]))
        out[i] = p.measure()[1 if true else 0]
    return out


def inv(f, y, lo, hi):
    """x with f(x) = y on [lo, hi] (an independent inversion of a table)."""
    return brentq(lambda x: f(x) - y, lo, hi, xtol=1e-14)


# --------------------------------------------------------------------------------------------
# Configuration and signals
# --------------------------------------------------------------------------------------------


def test_config_forbids_extras_and_checks_substeps():
    with pytest.raises(ValidationError):
        CsthConfig(noise="generated", colour="blue")
    with pytest.raises(ValidationError):
        CsthConfig(substeps=5)  # 0.2 s does not divide 0.5 s
    with pytest.raises(ValidationError):
        CsthConfig(operating_point="OP2")  # published preset only
    with pytest.raises(ValidationError):
        CsthConstants(drain_factor=2.0)


def test_seed_constants_differ_from_published_only_where_documented():
    pub = config.PUBLISHED_CONSTANTS.model_dump()
    seed = SEED_CONSTANTS.model_dump()
    changed = {k for k in pub if pub[k] != seed[k]}
    assert changed <= set(config.SEED_CHANGES)
    assert seed["drain_scale"] == pytest.approx(2.19)
    assert seed["level_kp"] == 3.0 and seed["level_ki"] == 0.1  # seed eq. (6.1)
    assert seed["hw_kc"] == 0.1 and seed["hw_ti_s"] == 7.5  # seed eq. (6.2)


def test_spec_seed():
    p = CsthPlant(CsthConfig(noise="off"))
    s = p.spec
    assert s.kind == "csth" and s.sample_time_s == 1.0
    assert s.input_names == ("level_setpoint", "steam_valve")
    assert s.output_names == ("level", "temperature")
    assert s.measurement_names == ("level", "temperature", "cold_water_flow", "hot_water_flow")
    assert s.disturbance_names == ("hot_water_setpoint", "cold_water_temperature")
    assert all(sig.unit == "mA" for sig in s.inputs + s.outputs + s.extras + s.disturbances[:1])
    assert s.disturbances[1].unit == "°C" and s.disturbances[1].nominal == 24.0
    for sig in s.inputs + s.outputs + s.extras + s.disturbances:
        assert sig.low <= sig.nominal <= sig.high, sig
    np.testing.assert_allclose(s.nominal_outputs, [12.0, 11.0], atol=1e-9)
    meas, true = p.measure()
    assert meas.shape == true.shape == (4,)
    np.testing.assert_allclose(true, [12.0, 11.0, s.extras[0].nominal, 7.0], atol=1e-9)
    np.testing.assert_allclose(p.disturbances(), [7.0, 24.0])


def test_spec_published():
    p = CsthPlant(CsthConfig(preset="published", noise="off"))
    assert p.spec.input_names == ("level_setpoint", "temperature_setpoint")
    assert p.spec.disturbance_names == ("hot_water_valve", "cold_water_temperature")
    np.testing.assert_allclose(p.spec.nominal_inputs, [12.0, 10.5])


# --------------------------------------------------------------------------------------------
# Tables and conversions
# --------------------------------------------------------------------------------------------


def test_conversions():
    assert float(level_ma_to_cm(12.0)) == pytest.approx(20.4747, abs=1e-3)  # CSTH.md: 20.48 cm
    assert float(temperature_ma_to_c(10.5)) == pytest.approx(42.517, abs=1e-3)  # CSTH.md: 42.517 °C
    assert float(temperature_ma_to_c(11.0)) == pytest.approx(45.707, abs=1e-3)
    x = np.linspace(4, 20, 33)
    np.testing.assert_allclose(level_cm_to_ma(level_ma_to_cm(x)), x, atol=1e-12)
    t = np.linspace(25, 64, 40)
    np.testing.assert_allclose(temperature_ma_to_c(temperature_c_to_ma(t)), t, atol=1e-12)
    # clamped at the ends
    assert float(level_ma_to_cm(30.0)) == 47.3 and float(temperature_ma_to_c(5.0)) == 24.0


def test_scalar_tables_match_np_interp():
    rng = np.random.default_rng(0)
    lookups = (tables.VOLUME_TO_CM, tables.CW_METER_TABLE, tables.CW_FLOW_TABLE, tables.STEAM_TABLE, tables.ENERGY_TO_C)
    for tab in lookups:
        x = rng.uniform(tab.x0 - 1.0 * (tab.xn - tab.x0) * 0.1, tab.xn * 1.1, 500)
        np.testing.assert_allclose([tab(v) for v in x], np.interp(x, tab.x, tab.y), rtol=1e-12, atol=1e-15)


def test_temperature_from_energy_density_solves_the_implicit_equation():
    # h = H/(V ρ(T)) with T from the enthalpy table: e = ρ(T) h(T) inverted exactly
    for t in (24.0, 31.7, 42.517, 45.7, 50.0, 63.2):
        e = tables.energy_density(t)
        assert tables.ENERGY_TO_C(e) == pytest.approx(t, abs=1e-6)


# --------------------------------------------------------------------------------------------
# Steady states
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("op", "cw_sp", "cw_valve", "steam"),
    [("OP1", 11.892, 12.955, 12.568), ("OP2", 7.330, 7.704, 6.053)],
)
def test_published_operating_points_solved(op, cw_sp, cw_valve, steam):
    eq = equilibrium(CsthConfig(preset="published", operating_point=op).resolved_constants())
    assert eq.max_residual < 1e-10
    assert eq.cw_setpoint_ma == pytest.approx(cw_sp, abs=1e-3)
    assert eq.cw_valve_ma == pytest.approx(cw_valve, abs=1e-3)
    assert eq.steam_valve_ma == pytest.approx(steam, abs=1e-3)
    assert eq.volume_m3 == pytest.approx(3.30855e-3, abs=1e-8)
    assert eq.enthalpy_kj == pytest.approx(583.30, abs=0.01)
    assert eq.temperature_c == pytest.approx(42.517, abs=1e-3)


def test_published_time_constants_by_linearisation():
    """CSTH.md: residence time ≈ 37 s, open-loop level time constant ≈ 270 s (published OP)."""
    eq = equilibrium(config.PUBLISHED_CONSTANTS)
    e = eq.enthalpy_kj / eq.volume_m3

    def dvdt(x):
        return tank.tank_rhs(x[0] * 1e-3, eq.f_cw_m3_s, eq.f_hw_m3_s, 0.0, e, 1.0)[0] * 1e3

    jac = approx_fprime(np.array([eq.volume_m3 * 1e3]), dvdt, 1e-6)[0]
    assert -1.0 / jac == pytest.approx(270.0, rel=0.03)
    assert eq.volume_m3 / eq.f_out_m3_s == pytest.approx(37.0, rel=0.03)


def test_seed_equilibrium():
    eq = equilibrium(SEED_CONSTANTS)
    assert eq.max_residual < 1e-10
    assert eq.level_ma == pytest.approx(12.0, abs=1e-9)
    assert eq.temperature_ma == pytest.approx(11.0, abs=1e-9)
    assert eq.hw_flow_ma == pytest.approx(7.0, abs=1e-9)
    assert eq.f_hw_m3_s == pytest.approx(0.1111e-3, rel=1e-9)
    assert eq.steam_valve_ma == pytest.approx(11.8, abs=0.02)  # seed, October: 11.8 mA (48.75 %)
    assert 12.0 < eq.cw_valve_ma < 13.0  # CSTH.md: ≈ 12.6 mA
    # independent energy balance at that point
    w = tables.STEAM_TABLE(eq.steam_valve_ma)
    e_in = w + eq.f_cw_m3_s * tables.energy_density(24.0) + eq.f_hw_m3_s * tables.energy_density(50.0)
    assert e_in == pytest.approx(eq.f_out_m3_s * tables.energy_density(eq.temperature_c), rel=1e-9)


@pytest.mark.parametrize(
    "cfg",
    [
        CsthConfig(preset="published", operating_point="OP1", noise="off"),
        CsthConfig(preset="published", operating_point="OP2", noise="off"),
        CsthConfig(noise="off"),
    ],
    ids=["OP1", "OP2", "seed"],
)
def test_steady_state_holds_2000_s(cfg):
    p = CsthPlant(cfg)
    y0 = p.measure()[1]
    y = run(p, 2000)
    assert np.max(np.abs(y - y0)) < 0.01
    assert np.max(np.abs(y - y0)) < 1e-9  # in fact exact: bumpless start at the solved equilibrium


# --------------------------------------------------------------------------------------------
# Step responses against independent checks
# --------------------------------------------------------------------------------------------


def test_steam_step_matches_independent_energy_balance():
    """A steam step leaves V and all flows unchanged, so the tank obeys the linear delay equation
    V de/dt = ΔW − f_out (e(t − 0.5) − e0); integrated here independently at 1 ms."""
    p = CsthPlant(CsthConfig(noise="off"))
    eq = p.eq
    du = 0.4
    u = p.spec.nominal_inputs + np.array([0.0, du])
    n = 120
    y = run(p, n, u)
    dw = tables.STEAM_TABLE(eq.steam_valve_ma + du) - tables.STEAM_TABLE(eq.steam_valve_ma)
    h = 1e-3
    steps = int(n / h)
    lag = int(0.5 / h)
    de = np.zeros(steps + 1)
    for i in range(steps):
        de_del = de[i - lag] if i >= lag else 0.0
        de[i + 1] = de[i] + h * (dw - eq.f_out_m3_s * de_del) / eq.volume_m3
    e0 = eq.enthalpy_kj / eq.volume_m3
    t = np.arange(1, n + 1)
    e_at = np.where(t - 8 >= 0, de[np.clip((t - 8) * 1000, 0, steps)], 0.0) + e0
    t_ma = np.array([tables.C_TO_TEMPERATURE_MA(tables.ENERGY_TO_C(x)) for x in e_at])
    np.testing.assert_allclose(y[:, 1], t_ma, atol=2e-4)
    np.testing.assert_allclose(y[:, 0], 12.0, atol=1e-12)  # level untouched
    # final value: ΔT from ΔW / (f_out de/dT)
    assert y[-1, 1] - 11.0 == pytest.approx(t_ma[-1] - 11.0, rel=1e-3)


def test_level_setpoint_step_new_steady_state():
    p = CsthPlant(CsthConfig(noise="off"))
    eq = p.eq
    sp = 12.6
    y = run(p, 1500, [sp, eq.steam_valve_ma])
    # independent mass and energy balance at the new steady state
    v = inv(lambda x: tables.VOLUME_TO_LEVEL_MA(x), sp, 1e-3, 7e-3)
    f_out = 2.19e-4 * (0.1013 * math.sqrt(55.0 + tables.VOLUME_TO_CM(v)) + 0.0237)
    f_hw = 0.1111e-3
    f_cw = f_out - f_hw
    w = tables.STEAM_TABLE(eq.steam_valve_ma)
    e = (w + f_cw * tables.energy_density(24) + f_hw * tables.energy_density(50)) / f_out
    t_c = inv(tables.energy_density, e, 20, 80)
    valve = inv(tables.CW_FLOW_TABLE, f_cw, 4.0, 20.0)
    np.testing.assert_allclose(
        y[-1], [sp, float(temperature_c_to_ma(t_c)), tables.CW_METER_TABLE(valve), 7.0], atol=1e-4
    )
    assert np.ptp(y[-100:], axis=0).max() < 1e-5  # settled


def test_hot_water_setpoint_step_new_steady_state():
    p = CsthPlant(CsthConfig(noise="off"))
    eq = p.eq
    y = run(p, 2000, d=1.0)  # the calibrated regulatory step
    f_hw = (0.1111 + 0.0321) * 1e-3
    f_cw = eq.f_out_m3_s - f_hw  # level back at its setpoint: same drain
    w = tables.STEAM_TABLE(eq.steam_valve_ma)
    e = (w + f_cw * tables.energy_density(24) + f_hw * tables.energy_density(50)) / eq.f_out_m3_s
    t_c = inv(tables.energy_density, e, 20, 80)
    valve = inv(tables.CW_FLOW_TABLE, f_cw, 4.0, 20.0)
    np.testing.assert_allclose(
        y[-1], [12.0, float(temperature_c_to_ma(t_c)), tables.CW_METER_TABLE(valve), 8.0], atol=1e-4
    )
    assert t_c - eq.temperature_c == pytest.approx(4.2, abs=0.1)
    np.testing.assert_allclose(p.disturbances(), [8.0, 24.0])


def test_cold_water_supply_temperature_new_steady_state():
    """The cold-water side's load: the supply 5 °C warmer, steam held. The volumes do not see it, so the
    flows stay; the energy balance alone (CSTH.md, solved here apart from the plant) gives the tank's new
    temperature."""
    p = CsthPlant(CsthConfig(noise="off"))
    eq = p.eq
    y = run(p, 2000, cold=5.0)
    f_hw = 0.1111e-3
    f_cw = eq.f_out_m3_s - f_hw
    w = tables.STEAM_TABLE(eq.steam_valve_ma)
    e = (w + f_cw * tables.energy_density(29) + f_hw * tables.energy_density(50)) / eq.f_out_m3_s
    t_c = inv(tables.energy_density, e, 20, 80)
    np.testing.assert_allclose(y[-1, :2], [12.0, float(temperature_c_to_ma(t_c))], atol=1e-4)
    assert t_c - eq.temperature_c == pytest.approx(5.0 * f_cw / eq.f_out_m3_s, abs=0.1)
    np.testing.assert_allclose(p.disturbances(), [7.0, 29.0])


def test_published_temperature_loop_tracks_setpoint():
    p = CsthPlant(CsthConfig(preset="published", operating_point="OP2", noise="off"))
    y = run(p, 1500, [12.0, 10.8])
    np.testing.assert_allclose(y[-1, :2], [12.0, 10.8], atol=1e-4)
    # the steam valve went to the energy-balance value at 10.8 mA
    eq = p.eq
    t_c = float(temperature_ma_to_c(10.8))
    w = eq.f_out_m3_s * tables.energy_density(t_c) - eq.f_cw_m3_s * tables.energy_density(24) - eq.f_hw_m3_s * (
        tables.energy_density(50)
    )
    assert p.internals()["steam_valve_ma"] == pytest.approx(inv(tables.STEAM_TABLE, w, 4.0, 20.0), abs=1e-3)


def test_internal_step_convergence():
    """10 substeps (0.1 s) against 50 (0.02 s): outputs agree to a few thousandths of a mA."""
    ys = []
    for n in (10, 50):
        p = CsthPlant(CsthConfig(noise="off", substeps=n))
        ys.append(run(p, 300, p.spec.nominal_inputs + np.array([0.5, 0.3])))
    assert np.max(np.abs(ys[0][:, :2] - ys[1][:, :2])) < 5e-3


# --------------------------------------------------------------------------------------------
# Saturation
# --------------------------------------------------------------------------------------------


def test_inputs_are_clipped_to_their_ranges():
    a, b = CsthPlant(CsthConfig(noise="off")), CsthPlant(CsthConfig(noise="off"))
    ya = run(a, 60, [30.0, 40.0])
    yb = run(b, 60, [20.0, 20.0])
    np.testing.assert_array_equal(ya, yb)
    a, b = CsthPlant(CsthConfig(noise="off")), CsthPlant(CsthConfig(noise="off"))
    np.testing.assert_array_equal(run(a, 60, [-5.0, 0.0]), run(b, 60, [4.0, 4.0]))
    with pytest.raises(ValueError):
        a.step(np.array([12.0]), ZERO)
    with pytest.raises(ValueError):
        a.step(np.array([12.0, np.nan]), ZERO)


def test_cold_water_valve_saturates_and_recovers():
    """The seed's +3 mA hot-water step shuts the cold-water valve (the level rises ≈ 8 cm, as
    CSTH.md found); the valve command stays clamped at 0 mA and anti-windup lets it reopen promptly."""
    p = CsthPlant(CsthConfig(noise="off"))
    run(p, 1500, d=3.0)
    it = p.internals()
    assert it["cw_valve_command_ma"] == 0.0
    assert it["level_cm"] - float(level_ma_to_cm(12.0)) == pytest.approx(7.6, abs=0.3)
    assert p._cw_pi.i >= -1.0  # integrator not wound far below the clamp
    y = run(p, 400, d=0.0)
    cmd = p.internals()["cw_valve_command_ma"]
    assert 4.0 < cmd < 25.0
    assert abs(y[-1, 0] - 12.0) < 0.02


def test_overflow_caps_the_volume():
    p = CsthPlant(CsthConfig(preset="published", noise="off"))
    y = run(p, 1500, [20.0, 10.5], d=12.0)  # hot-water valve wide open, level setpoint 20 mA
    it = p.internals()
    assert it["volume_m3"] == pytest.approx(tank.V_MAX_M3)
    assert y[-1, 0] == pytest.approx(tables.LEVEL_MA[-1])
    assert np.all(y[:, 0] <= tables.LEVEL_MA[-1] + 1e-12)


# --------------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------------


def lag1(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(np.dot(x[1:], x[:-1]) / np.dot(x, x))


def collect_noise(p: CsthPlant, n: int) -> dict[str, np.ndarray]:
    u0 = p.spec.nominal_inputs
    out = {k: np.empty(n) for k in ("level", "temperature", "cold_water", "hw")}
    for i in range(n):
        p.step(u0, ZERO)
        for k, v in p.noise().items():
            out[k][i] = v
        out["hw"][i] = p.disturbances()[0] - 7.0
    return out


def assert_published_noise_statistics(s: dict[str, np.ndarray], std_rel: float, lag_abs: float,
                                      level_lag_bound: float) -> None:
    """The seed's noise figures (CSTH.md): level white, std 0.029; temperature std 0.033, lag-1
    0.59; cold-water flow std 0.085, lag-1 0.97."""
    assert np.std(s["level"]) == pytest.approx(0.029, rel=std_rel)
    assert abs(lag1(s["level"])) < level_lag_bound
    assert np.std(s["temperature"]) == pytest.approx(0.033, rel=std_rel)
    assert lag1(s["temperature"]) == pytest.approx(0.59, abs=lag_abs)
    assert np.std(s["cold_water"]) == pytest.approx(0.085, rel=std_rel)
    assert lag1(s["cold_water"]) == pytest.approx(0.97, abs=lag_abs)


def test_generated_noise_statistics():
    p = CsthPlant(CsthConfig(seed=1234))
    s = collect_noise(p, 20000)
    # std within 10 %, lag-1 within 0.03 (fixed seed; 20 000 samples)
    assert_published_noise_statistics(s, std_rel=0.1, lag_abs=0.03, level_lag_bound=0.03)
    # hot-water setpoint: 0.2 / (1 − 0.95 z⁻¹) v, σv = 1 → std 0.2 / sqrt(1 − 0.95²) = 0.641
    assert np.std(s["hw"]) == pytest.approx(0.2 / math.sqrt(1 - 0.95**2), rel=0.1)
    assert lag1(s["hw"]) == pytest.approx(0.95, abs=0.03)


def test_noise_enters_the_measurements_as_documented():
    p = CsthPlant(CsthConfig(seed=3))
    for _ in range(50):
        p.step(p.spec.nominal_inputs, ZERO)
        meas, true = p.measure()
        nz = p.noise()
        assert meas[1] - true[1] == pytest.approx(nz["temperature"], abs=1e-12)
        v = p.internals()["volume_m3"]
        assert meas[0] == pytest.approx(tables.VOLUME_TO_LEVEL_MA(v + 0.371e-3 * nz["level"]), abs=1e-12)
        assert meas[2] == true[2] and meas[3] == true[3]  # flows: no measurement noise


def test_recorded_sequences_have_the_stated_statistics():
    rec = noise.load_recorded_noise()
    assert all(len(v) == 2500 for v in rec.values())
    assert_published_noise_statistics(rec, std_rel=0.03, lag_abs=0.01, level_lag_bound=0.05)


def test_replay_reproduces_the_recordings_and_wraps():
    rec = noise.load_recorded_noise()
    start = 2300
    p = CsthPlant(CsthConfig(noise="replayed", replay_start=start, seed=0))
    s = collect_noise(p, 400)  # samples 1..400 after the start: wraps past 2500
    idx = (start + np.arange(1, 401)) % 2500
    for k in ("level", "temperature", "cold_water"):
        np.testing.assert_array_equal(s[k], rec[k][idx])
    # and the temperature measurement carries the recorded noise exactly
    meas, true = p.measure()
    assert meas[1] - true[1] == pytest.approx(rec["temperature"][(start + 400) % 2500], abs=1e-12)


def test_noise_off_is_silent():
    p = CsthPlant(CsthConfig(noise="off"))
    s = collect_noise(p, 20)
    assert all(np.all(v == 0.0) for v in s.values())


# --------------------------------------------------------------------------------------------
# Determinism
# --------------------------------------------------------------------------------------------


def test_determinism_for_a_seed():
    ys = [run(CsthPlant(CsthConfig(seed=7)), 300, true=False) for _ in range(2)]
    np.testing.assert_array_equal(ys[0], ys[1])
    yg = run(CsthPlant(CsthConfig(seed=99), rng=np.random.default_rng(7)), 300, true=False)
    np.testing.assert_array_equal(ys[0], yg)  # a Generator passed in overrides config.seed
    yi = run(CsthPlant(CsthConfig(), rng=7), 300, true=False)
    np.testing.assert_array_equal(ys[0], yi)
    yo = run(CsthPlant(CsthConfig(seed=8)), 300, true=False)
    assert np.max(np.abs(yo - ys[0])) > 1e-3


# --------------------------------------------------------------------------------------------
# Calibration of the seed configuration
# --------------------------------------------------------------------------------------------


def test_seed_disturbance_moves_level_1cm_and_temperature_3C():
    """Seed Fig. 5: with the MPC inputs held, level ±1 cm and temperature ±3 °C."""
    f = calibration.calibration_figures(SEED_CONSTANTS.disturbance_scale, seeds=range(4), n=2000)
    assert 0.7 < f["max_abs_level_cm"] < 1.4
    assert 2.2 < f["max_abs_temperature_c"] < 4.2


def test_regulatory_step_is_absorbed_by_the_cold_water_loop():
    step = SEED_CONSTANTS.regulatory_step_ma
    assert step == 1.0
    for seed in range(3):
        r = calibration.held_input_run(CsthConfig(seed=seed), 2000, step, 500)
        cmd = r["cw_valve"][:, 0]
        assert cmd.min() > 4.0 and cmd.max() < 20.0  # never shut, never wide open
        assert abs(r["level_cm"][-300:].mean()) < 0.2  # level back at its setpoint
