"""The CSTH steady state with all loops at rest: where a `CsthPlant` starts and what its spec calls nominal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_emulator.csth.config import VALVE_RANGE_MA, CsthConstants
from plant_emulator.csth.tables import (
    C_TO_TEMPERATURE_MA,
    CW_FLOW_M3_S,
    CW_FLOW_TABLE,
    CW_METER_TABLE,
    CW_VALVE_MA,
    ENERGY_TO_C,
    HW_FLOW_M3_S,
    HW_FLOW_TABLE,
    HW_VALVE_MA,
    STEAM_TABLE,
    TEMPERATURE_MA_TO_C,
    VOLUME_TO_LEVEL_MA,
    Table,
    energy_density,
    hw_flow_to_ma,
    hw_ma_to_flow,
)
from plant_emulator.csth.tank import drain_flow, tank_rhs


@dataclass(frozen=True)
class Equilibrium:
    """A steady state with all loops at rest (mA unless stated)."""

    volume_m3: float
    enthalpy_kj: float
    temperature_c: float
    level_ma: float
    temperature_ma: float
    steam_valve_ma: float
    cw_valve_ma: float  # command = lagged position
    cw_setpoint_ma: float  # level PI output = cold-water meter reading
    hw_valve_ma: float
    hw_flow_ma: float  # seed's linear transmitter
    f_cw_m3_s: float
    f_hw_m3_s: float
    f_out_m3_s: float
    max_residual: float


def solve_equilibrium(k: CsthConstants) -> Equilibrium:
    """The steady state of the model with the loops at rest, by scipy.optimize.root on the RHS.

    Unknowns: V, H, cold-water valve, steam valve (and hot-water valve when its loop is closed).
    Equations: dV/dt = 0, dH/dt = 0 (outlet at the tank's own energy density), level transmitter
    = level setpoint, temperature transmitter = setpoint (loop closed) or target (loop open), and
    the hot-water transmitter = its setpoint (loop closed).
    """
    from scipy.optimize import root

    t_target_ma = k.temperature_setpoint_ma if k.temperature_loop else k.temperature_target_ma

    def unpack(x):
        v, h, zc, s = x[0] * 1e-3, x[1], x[2], x[3]
        uh = x[4] if k.hot_water_loop else k.hot_water_nominal_ma
        return v, h, zc, s, uh

    def residual(x):
        v, h, zc, s, uh = unpack(x)
        f_cw, f_hw = CW_FLOW_TABLE(zc), HW_FLOW_TABLE(uh)
        dv, dh = tank_rhs(v, f_cw, f_hw, STEAM_TABLE(s), h / v, k.drain_scale)
        r = [
            VOLUME_TO_LEVEL_MA(v) - k.level_setpoint_ma,
            C_TO_TEMPERATURE_MA(ENERGY_TO_C(h / v)) - t_target_ma,
            dv * 1e4,  # 0.1 L/s → 1
            dh,  # kW
        ]
        if k.hot_water_loop:
            r.append(hw_flow_to_ma(f_hw) - k.hot_water_nominal_ma)
        return r

    # Starting guess from the inverse tables.
    v0 = VOLUME_TO_LEVEL_MA.inverse()(k.level_setpoint_ma)
    t0 = TEMPERATURE_MA_TO_C(t_target_ma)
    uh0 = 0.0
    if k.hot_water_loop:
        uh0 = Table(HW_VALVE_MA[1:], HW_FLOW_M3_S[1:]).inverse()(hw_ma_to_flow(k.hot_water_nominal_ma))
    f_hw0 = HW_FLOW_TABLE(uh0 if k.hot_water_loop else k.hot_water_nominal_ma)
    f_cw0 = max(drain_flow(v0, k.drain_scale) - f_hw0, 1e-6)
    zc0 = Table(CW_VALVE_MA[1:-1], CW_FLOW_M3_S[1:-1]).inverse()(f_cw0)
    x0 = [v0 * 1e3, v0 * energy_density(t0), zc0, 10.0] + ([uh0] if k.hot_water_loop else [])
    sol = root(residual, x0, method="hybr", options={"xtol": 1e-13})
    res = float(np.max(np.abs(residual(sol.x))))
    if not sol.success and res > 1e-9:
        raise RuntimeError(f"CSTH equilibrium not found: {sol.message} (residual {res:.3g})")
    v, h, zc, s, uh = (float(a) for a in unpack(sol.x))
    if not (VALVE_RANGE_MA[0] < s < VALVE_RANGE_MA[1]) or not (4.0 < zc < 20.0):
        raise RuntimeError(
            f"CSTH equilibrium outside the valve ranges: steam {s:.3f} mA, cold water {zc:.3f} mA"
        )
    f_hw = HW_FLOW_TABLE(uh)
    return Equilibrium(
        volume_m3=v, enthalpy_kj=h, temperature_c=ENERGY_TO_C(h / v),
        level_ma=VOLUME_TO_LEVEL_MA(v), temperature_ma=C_TO_TEMPERATURE_MA(ENERGY_TO_C(h / v)),
        steam_valve_ma=float(s), cw_valve_ma=float(zc), cw_setpoint_ma=CW_METER_TABLE(zc),
        hw_valve_ma=float(uh), hw_flow_ma=hw_flow_to_ma(f_hw), f_cw_m3_s=CW_FLOW_TABLE(zc),
        f_hw_m3_s=f_hw, f_out_m3_s=drain_flow(v, k.drain_scale), max_residual=res,
    )


_EQ_CACHE: dict[str, Equilibrium] = {}


def equilibrium(k: CsthConstants) -> Equilibrium:
    """`solve_equilibrium(k)`, solved once per distinct set of constants."""
    key = k.model_dump_json()
    if key not in _EQ_CACHE:
        _EQ_CACHE[key] = solve_equilibrium(k)
    return _EQ_CACHE[key]
