"""The CSTH plant: the rig's PI loops, delays and valve lag around the tank, one 1 s sample per `step`.

The published simulation of the University of Alberta rig (Thornhill, Patwardhan & Shah,
J. Process Control 18 (2008) 347–360; tables in shared/reference/CSTH.md), with the loops
the seed paper's experiment closed inside the rig. Delays are FIFO buffers at the internal
step (0.1 s by default), V and H are integrated by RK4 on the tank's balances (tank.py), the
cold-water valve lag exactly (its input is held over a step). The rig's own PI loops run at the
internal step. See docs/csth-emulator.md for every choice the sources leave open.

Signals to and from the control computer are in mA. `CsthPlant` implements the `Plant`
protocol of plant_emulator/base.py; `CsthConfig` selects the configuration.
"""

from __future__ import annotations

import math

import numpy as np

from plant_emulator.base import PlantSpec, Signal
from plant_emulator.csth.config import (
    CW_VALVE_RANGE_MA,
    HW_MANUAL_RANGE_MA,
    SETPOINT_RANGE_MA,
    VALVE_RANGE_MA,
    CsthConfig,
)
from plant_emulator.csth.equilibrium import equilibrium
from plant_emulator.csth.noise import LEVEL_NOISE_M3_PER_MA, Normals, SampleNoise
from plant_emulator.csth.tables import (
    C_TO_TEMPERATURE_MA,
    CW_FLOW_TABLE,
    CW_METER_MA,
    CW_METER_TABLE,
    ENERGY_TO_C,
    HW_FLOW_M3_S,
    HW_FLOW_TABLE,
    LEVEL_MA,
    STEAM_TABLE,
    TEMPERATURE_MA,
    VOLUME_TO_CM,
    VOLUME_TO_LEVEL_MA,
    energy_density,
    hw_flow_to_ma,
)
from plant_emulator.csth.tank import (
    CW_VALVE_DELAY_S,
    CW_VALVE_TAU_S,
    E_COLD,
    OUTLET_DELAY_S,
    T_COLD_C,
    TEMPERATURE_SENSOR_DELAY_S,
    V_MAX_M3,
    V_MIN_M3,
    tank_rhs,
)

# The cold-water supply temperature a scenario may move (a load on the cold-water side), °C.
COLD_WATER_RANGE_C = (5.0, 45.0)


class _PI:
    """Parallel PI u = kp e + i, e = sp − pv, with output clamp and conditional-integration anti-windup."""

    __slots__ = ("hi", "i", "ki_dt", "kp", "lo")

    def __init__(self, kp: float, ki: float, dt: float, lo: float, hi: float, i0: float):
        self.kp, self.ki_dt, self.lo, self.hi, self.i = kp, ki * dt, lo, hi, i0

    def __call__(self, err: float) -> float:
        u = self.kp * err + self.i
        if u > self.hi:
            if err < 0:
                self.i += self.ki_dt * err
            return self.hi
        if u < self.lo:
            if err > 0:
                self.i += self.ki_dt * err
            return self.lo
        self.i += self.ki_dt * err
        return u


def _tank_step(v: float, h: float, z: float, u_del: float, w: float, f_hw: float, ed0: float, ed1: float,
               ed_now: float, d_cw: float, lag_h: float, lag_f: float, dt: float,
               drain_scale: float, e_cold: float) -> tuple[float, float, float]:
    """One internal step of the tank: RK4 on V and H with the cold-water valve's lag exact (toward the
    command issued 1 s ago) and the outlet energy density delayed half a step (ed0 → ed1); overflow and
    the volume floor; e_cold the cold water's energy density. Returns (V, H, valve position)."""
    half, cwf_tab, rhs = 0.5 * dt, CW_FLOW_TABLE, tank_rhs
    z_h = u_del + (z - u_del) * lag_h
    z_f = u_del + (z - u_del) * lag_f
    fc0, fch, fc1 = cwf_tab(z + d_cw), cwf_tab(z_h + d_cw), cwf_tab(z_f + d_cw)
    edh = 0.5 * (ed0 + ed1)
    k1v, k1h = rhs(v, fc0, f_hw, w, ed0, drain_scale, e_cold)
    k2v, k2h = rhs(v + half * k1v, fch, f_hw, w, edh, drain_scale, e_cold)
    k3v, k3h = rhs(v + half * k2v, fch, f_hw, w, edh, drain_scale, e_cold)
    k4v, k4h = rhs(v + dt * k3v, fc1, f_hw, w, ed1, drain_scale, e_cold)
    v += dt / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    h += dt / 6.0 * (k1h + 2.0 * k2h + 2.0 * k3h + k4h)
    if v > V_MAX_M3:  # overflow: the surplus leaves at the tank's energy density
        h *= V_MAX_M3 / v
        v = V_MAX_M3
    elif v < V_MIN_M3:  # guard: keep the last energy density, floor the volume
        h, v = V_MIN_M3 * ed_now, V_MIN_M3
    return v, h, z_f


class CsthPlant:
    """The CSTH: one call of `step` advances one 1 s sample. Implements plant_emulator.base.Plant."""

    sample_time_s = 1.0

    def __init__(self, config: CsthConfig | None = None, rng: np.random.Generator | int | None = None):
        self.config = cfg = config or CsthConfig()
        self.constants = k = cfg.resolved_constants()
        self.eq = eq = equilibrium(k)
        self._n = n = cfg.substeps
        self._dt = dt = 1.0 / n
        self._n_outlet = round(OUTLET_DELAY_S * n)
        self._n_meas = round((OUTLET_DELAY_S + TEMPERATURE_SENSOR_DELAY_S) * n)
        self._n_cw = round(CW_VALVE_DELAY_S * n)
        self._lag_half = math.exp(-0.5 * dt / CW_VALVE_TAU_S)
        self._lag_full = math.exp(-dt / CW_VALVE_TAU_S)

        # States at the equilibrium, loops bumpless (integrators = outputs at zero error).
        self._v, self._h, self._z = eq.volume_m3, eq.enthalpy_kj, eq.cw_valve_ma
        e0 = eq.enthalpy_kj / eq.volume_m3
        self._eb = [e0] * (self._n_meas + 1)  # ring: e = H/V at the internal steps, newest at _p
        self._p = 0
        self._cwb = [eq.cw_valve_ma] * self._n_cw  # ring: cold-water valve commands (1 s delay)
        self._q = 0
        self._level_pi = _PI(k.level_kp, k.level_ki, dt, *SETPOINT_RANGE_MA, eq.cw_setpoint_ma)
        self._cw_pi = _PI(k.cw_kp, k.cw_ki, dt, *CW_VALVE_RANGE_MA, eq.cw_valve_ma)
        self._t_pi = _PI(k.temperature_kp, k.temperature_ki, dt, *VALVE_RANGE_MA, eq.steam_valve_ma)
        self._hw_pi = _PI(k.hw_kc, k.hw_kc / k.hw_ti_s, dt, *VALVE_RANGE_MA, eq.hw_valve_ma)
        self._steam = eq.steam_valve_ma
        self._hw_valve = eq.hw_valve_ma
        self._f_hw = eq.f_hw_m3_s
        self._cw_cmd = eq.cw_valve_ma
        self._cw_sp = eq.cw_setpoint_ma

        # Noise sources (independent child streams, so one source never shifts another).
        seed = cfg.seed if rng is None else rng
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(seed)
        g_hw, g_lvl, g_t, g_cw = gen.spawn(4)
        self._w_hw = Normals(g_hw)
        self._noise = SampleNoise(cfg.noise, g_lvl, g_t, g_cw, cfg.replay_dir, cfg.replay_start)
        self._k = 0  # sample index
        self._dist = 0.0  # stochastic hot-water disturbance (AR state)
        self._d_hw = k.hot_water_nominal_ma  # disturbance in force over the last step
        self._t_cw, self._e_cold = T_COLD_C, E_COLD  # cold-water supply temperature and energy density
        self._update_measurement()
        self.spec = self._make_spec()

    # -- spec ----------------------------------------------------------------------------------

    def _make_spec(self) -> PlantSpec:
        k, eq = self.constants, self.eq
        ma = "mA"
        if k.temperature_loop:
            u2 = Signal(
                "temperature_setpoint", ma, TEMPERATURE_MA[0], TEMPERATURE_MA[-1], k.temperature_setpoint_ma
            )
        else:
            u2 = Signal("steam_valve", ma, *VALVE_RANGE_MA, eq.steam_valve_ma)
        if k.hot_water_loop:
            d = Signal("hot_water_setpoint", ma, *SETPOINT_RANGE_MA, k.hot_water_nominal_ma)
        else:
            d = Signal("hot_water_valve", ma, *HW_MANUAL_RANGE_MA, k.hot_water_nominal_ma)
        return PlantSpec(
            kind="csth",
            sample_time_s=1.0,
            inputs=(Signal("level_setpoint", ma, *SETPOINT_RANGE_MA, k.level_setpoint_ma), u2),
            outputs=(
                Signal("level", ma, LEVEL_MA[0], LEVEL_MA[-1], eq.level_ma),
                Signal("temperature", ma, TEMPERATURE_MA[0], TEMPERATURE_MA[-1], eq.temperature_ma),
            ),
            extras=(
                Signal("cold_water_flow", ma, min(CW_METER_MA), max(CW_METER_MA), eq.cw_setpoint_ma),
                Signal(
                    "hot_water_flow", ma, hw_flow_to_ma(0.0), hw_flow_to_ma(max(HW_FLOW_M3_S)), eq.hw_flow_ma
                ),
            ),
            disturbances=(d, Signal("cold_water_temperature", "°C", *COLD_WATER_RANGE_C, T_COLD_C)),
        )

    @property
    def input_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.array([s.low for s in self.spec.inputs]), np.array([s.high for s in self.spec.inputs]))

    # -- noise ---------------------------------------------------------------------------------

    def noise(self) -> dict[str, float]:
        """The per-sample noise in force from the current sample on (mA, before the tables)."""
        return self._noise.as_dict()

    # -- Plant protocol ------------------------------------------------------------------------

    def _temperature_ma_delayed(self) -> float:
        """Noise-free temperature transmitter: the tank temperature 8 s ago."""
        e = self._eb[(self._p - self._n_meas) % len(self._eb)]
        return C_TO_TEMPERATURE_MA(ENERGY_TO_C(e))

    def _update_measurement(self) -> None:
        v = self._v
        lvl_true = VOLUME_TO_LEVEL_MA(v)
        noise = self._noise
        lvl_meas = VOLUME_TO_LEVEL_MA(v + LEVEL_NOISE_M3_PER_MA * noise.level)
        t_true = self._temperature_ma_delayed()
        cw = CW_METER_TABLE(self._z + noise.cold_water)
        hw = hw_flow_to_ma(self._f_hw)
        self._true = np.array([lvl_true, t_true, cw, hw])
        self._meas = np.array([lvl_meas, t_true + noise.temperature, cw, hw])

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        return self._meas.copy(), self._true.copy()

    def disturbances(self) -> np.ndarray:
        return np.array([self._d_hw, self._t_cw])

    def _hold_inputs(self, u, d_offset) -> tuple[float, float, float]:
        """Clip this sample's inputs to their ranges and hold them over it; advance the stochastic
        hot-water disturbance; d_offset[1], when given, moves the cold-water supply temperature (°C).
        Returns the level setpoint, the temperature setpoint (used only with the temperature loop
        closed; otherwise u[1] is the steam valve) and the hot-water disturbance."""
        k = self.constants
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"u: expected 2 finite inputs {self.spec.input_names}, got {u}")
        d_vec = np.zeros(1) if d_offset is None else np.asarray(d_offset, dtype=float).reshape(-1)
        d_off = float(d_vec[0])
        t_cw = min(max(T_COLD_C + (float(d_vec[1]) if d_vec.size > 1 else 0.0), COLD_WATER_RANGE_C[0]),
                   COLD_WATER_RANGE_C[1])
        if t_cw != self._t_cw:  # the table only when the supply moved: the nominal run stays bit for bit
            self._t_cw, self._e_cold = t_cw, energy_density(t_cw)
        sp_level = min(max(float(u[0]), SETPOINT_RANGE_MA[0]), SETPOINT_RANGE_MA[1])
        sp_temp = min(max(float(u[1]), TEMPERATURE_MA[0]), TEMPERATURE_MA[-1])
        if not k.temperature_loop:
            self._steam = min(max(float(u[1]), VALVE_RANGE_MA[0]), VALVE_RANGE_MA[1])
        if self.config.noise != "off" and k.disturbance_scale > 0:
            self._dist = k.disturbance_pole * self._dist + k.disturbance_scale * self._w_hw()
        self._d_hw = d_hw = k.hot_water_nominal_ma + self._dist + d_off
        if not k.hot_water_loop:
            self._hw_valve = min(max(d_hw, HW_MANUAL_RANGE_MA[0]), HW_MANUAL_RANGE_MA[1])
            self._f_hw = HW_FLOW_TABLE(self._hw_valve)
        return sp_level, sp_temp, d_hw

    def step(self, u, d_offset=None) -> None:
        """Advance one 1 s sample with true inputs u (clipped to their ranges) and d_offset added
        to the hot-water disturbance (setpoint, or manual valve in the published model)."""
        sp_level, sp_temp, d_hw = self._hold_inputs(u, d_offset)
        k = self.constants

        # Locals for the inner loop (it runs `substeps` times per sample: the plant's whole cost).
        dt = self._dt
        drain_scale, e_cold = k.drain_scale, self._e_cold
        dv_noise = LEVEL_NOISE_M3_PER_MA * self._noise.level
        d_cw, n_t = self._noise.cold_water, self._noise.temperature
        eb, ne, n_out, n_meas = self._eb, len(self._eb), self._n_outlet, self._n_meas
        cwb, ncw = self._cwb, self._n_cw
        lag_h, lag_f = self._lag_half, self._lag_full
        level_pi, cw_pi, t_pi, hw_pi = self._level_pi, self._cw_pi, self._t_pi, self._hw_pi
        lvl_tab, meter_tab, hwf_tab = VOLUME_TO_LEVEL_MA, CW_METER_TABLE, HW_FLOW_TABLE
        steam_tab, e2c, c2ma = STEAM_TABLE, ENERGY_TO_C, C_TO_TEMPERATURE_MA
        hw_loop, t_loop = k.hot_water_loop, k.temperature_loop
        v, h, z, p, q = self._v, self._h, self._z, self._p, self._q
        f_hw, hw_valve = self._f_hw, self._hw_valve
        steam = self._steam
        w = steam_tab(steam)

        for _ in range(self._n):
            # --- the rig's loops, executed at the internal step (inputs then held over it) ---
            cw_sp = level_pi(sp_level - lvl_tab(v + dv_noise))
            cw_cmd = cw_pi(cw_sp - meter_tab(z + d_cw))
            u_del = cwb[q]  # command issued 1 s ago
            cwb[q] = cw_cmd
            q += 1
            if q == ncw:
                q = 0
            if hw_loop:
                hw_valve = hw_pi(d_hw - hw_flow_to_ma(f_hw))
                f_hw = hwf_tab(hw_valve)
            if t_loop:
                t_meas = c2ma(e2c(eb[(p - n_meas) % ne])) + n_t
                steam = t_pi(sp_temp - t_meas)
                w = steam_tab(steam)
            v, h, z = _tank_step(v, h, z, u_del, w, f_hw, eb[(p - n_out) % ne], eb[(p - n_out + 1) % ne], eb[p], d_cw,
                                 lag_h, lag_f, dt, drain_scale, e_cold)
            p += 1
            if p == ne:
                p = 0
            eb[p] = h / v

        self._v, self._h, self._z, self._p, self._q = v, h, z, p, q
        self._f_hw, self._hw_valve = f_hw, hw_valve
        self._cw_cmd, self._cw_sp = cw_cmd, cw_sp
        self._steam = steam
        self._k += 1
        self._noise.draw(self._k)
        self._update_measurement()

    # -- diagnostics ---------------------------------------------------------------------------

    def internals(self) -> dict[str, float]:
        """Internal signals after the last step (for tests and reports)."""
        e = self._h / self._v
        return {
            "volume_m3": self._v,
            "enthalpy_kj": self._h,
            "tank_temperature_c": ENERGY_TO_C(e),
            "level_cm": VOLUME_TO_CM(self._v),
            "cw_valve_command_ma": self._cw_cmd,
            "cw_valve_position_ma": self._z,
            "cw_setpoint_ma": self._cw_sp,
            "hw_valve_ma": self._hw_valve,
            "hw_flow_m3_s": self._f_hw,
            "f_cw_m3_s": CW_FLOW_TABLE(self._z + self._noise.cold_water),
            "steam_valve_ma": self._steam,
            "sample": float(self._k),
        }
