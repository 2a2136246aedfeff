"""The tank's physics: the published mass and energy balances, the drain law, the rig's constants.

    dV/dt = f_cw + f_hw − f_out
    dH/dt = W_st + f_cw e(T_cw) + f_hw e(T_hw) − f_out e_out,   e = ρ(T) h(T) [kJ/m³]

with f_out the drain law of the bottom pipe and, at the overflow volume, the surplus inflow.
`tank_rhs` is the one copy of these balances: the plant integrates it (RK4, plant.py) and the
equilibrium solves it for rest (equilibrium.py).
"""

from __future__ import annotations

from math import sqrt

from plant_emulator.csth.tables import VOLUME_TO_CM, energy_density

T_COLD_C = 24.0  # cold-water supply temperature
T_HOT_C = 50.0  # hot-water supply temperature
V_MAX_M3 = 7.5e-3  # overflow volume
V_MIN_M3 = 1e-5  # floor (0.01 L): the emulator's tank never runs completely dry (a guard, not physics)
DRAIN_A, DRAIN_B, DRAIN_C = 0.1013, 55.0, 0.0237  # f_out = 1e-4 (A sqrt(B + level_cm) + C) m³/s
CW_VALVE_TAU_S = 3.8  # cold-water valve first-order lag
CW_VALVE_DELAY_S = 1.0  # cold-water valve transport delay
OUTLET_DELAY_S = 0.5  # tank → outlet enthalpy
TEMPERATURE_SENSOR_DELAY_S = 7.5  # outlet → temperature transmitter (8 s in all)

E_COLD = energy_density(T_COLD_C)
E_HOT = energy_density(T_HOT_C)


def drain_flow(v_m3: float, drain_scale: float) -> float:
    """Outflow through the bottom pipe, m³/s (before overflow)."""
    return drain_scale * 1e-4 * (DRAIN_A * sqrt(DRAIN_B + VOLUME_TO_CM(v_m3)) + DRAIN_C)


def tank_rhs(v: float, f_cw: float, f_hw: float, w_kw: float, e_out: float, drain_scale: float,
             e_cold: float = E_COLD):
    """(dV/dt, dH/dt) of the tank: the published balances, e_out the (delayed) outlet energy density,
    e_cold the cold water's (the supply at T_COLD_C unless a scenario moves it).

    Overflow: at V ≥ V_MAX the surplus inflow leaves as extra outflow (at the outlet's energy density).
    """
    f_in = f_cw + f_hw
    f_out = drain_flow(v, drain_scale)
    if v >= V_MAX_M3 and f_in > f_out:
        f_out = f_in
    return f_in - f_out, w_kw + f_cw * e_cold + f_hw * E_HOT - f_out * e_out
