"""The published CSTH tables and the instrument characteristics, as lookups.

Every instrument and actuator of the rig is a table in the publication (shared/reference/CSTH.md,
read from the published model files); this module holds them, the `Table` lookup (linear
interpolation, clamped at the ends) and the conversions between mA and engineering units.
Scalar lookups bisect on Python floats (≈4× faster than np.interp on a scalar, for the plant's
inner loop); `Table.array` and the report conversions use np.interp.
"""

from __future__ import annotations

from bisect import bisect_right
from itertools import pairwise

import numpy as np

# Units as in CSTH.md.
VOLUME_L = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 2.75, 3.0, 4.0, 5.0, 5.25, 5.5,
            5.75, 6.0, 6.25, 6.5, 6.75, 7.0, 7.25, 7.5)
LEVEL_CM = (1.0, 1.6, 3.2, 4.8, 6.5, 8.3, 10.0, 11.8, 13.5, 15.3, 16.9, 18.5, 24.9, 31.2, 32.8, 34.3,
            35.9, 37.5, 39.1, 40.7, 42.4, 44.0, 45.6, 47.3)
# level transmitter: cm → mA (its cm points are exactly LEVEL_CM)
LEVEL_MA = (3.559, 3.883, 4.551, 5.293, 6.016, 6.77, 7.539, 8.285, 9.027, 9.797, 10.49, 11.17, 13.86,
            16.54, 17.21, 17.88, 18.54, 19.24, 19.96, 20.63, 21.36, 22.05, 22.75, 23.47)
ENTHALPY_T_C = (6, 8, 10, 12, 15, 20, 25, 30, 34, 38, 42, 46, 50, 55, 60, 65, 70, 75, 80, 85, 90, 95, 100)
ENTHALPY_KJ_KG = (25.5, 33.6, 42.0, 50.4, 62.9, 83.9, 104.8, 125.7, 142.4, 159.1, 175.8, 192.5, 209.3,
                  230.2, 251.1, 272.0, 293.0, 313.9, 334.9, 355.9, 376.9, 398.0, 419.1)
DENSITY_T_C = (0, 25, 50, 75, 100)
DENSITY_KG_M3 = (1000, 997, 988, 975, 958)
TEMPERATURE_C = (24, 30, 31, 36.5, 44.5, 48, 61, 65)
TEMPERATURE_MA = (7.785, 8.61, 8.76, 9.59, 10.80, 11.38, 13.52, 14.20)
STEAM_MA = (0, 4, 7.5, 9, 11, 14, 17, 20, 25)
STEAM_KW = (0, 0, 2.24, 2.61, 4.65, 8.89, 13.60, 15.04, 15.04)
CW_VALVE_MA = (0, 4, 5, 6, 8, 10, 12, 14, 16, 18, 20, 24)
CW_FLOW_M3_S = (0, 0, 1.9e-5, 2.8e-5, 4.0e-5, 5.6e-5, 7.7e-5, 1.05e-4, 1.38e-4, 1.75e-4, 2.08e-4, 2.08e-4)
CW_METER_IN_MA = (0, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 18, 21, 24)
CW_METER_MA = (4.34, 4.335, 4.335, 5.71, 6.32, 6.925, 7.5, 8.075, 8.87, 9.78, 11.94, 14.68, 19.53, 24.2, 24.2)
HW_VALVE_MA = (0, 4, 5, 6, 7, 8, 9, 10, 12)
HW_FLOW_M3_S = (0, 0, 3.07e-5, 7.36e-5, 11.29e-5, 14.88e-5, 17.87e-5, 20.56e-5, 23.91e-5)

# Seed's hot-water flow transmitter: linear through 7 mA ↔ 0.1111 L/s, 0.0321 L/s per mA (CSTH.md).
HW_TX_REF_MA, HW_TX_REF_L_S, HW_TX_SLOPE_L_S_PER_MA = 7.0, 0.1111, 0.0321


class Table:
    """Piecewise-linear y(x), clamped outside [x0, xN]."""

    __slots__ = ("_slope", "x", "x0", "xn", "y", "y0", "yn")

    def __init__(self, x, y):
        x = [float(v) for v in x]
        y = [float(v) for v in y]
        if len(x) != len(y) or len(x) < 2 or any(b <= a for a, b in pairwise(x)):
            raise ValueError("table abscissae must be strictly increasing, with matching ordinates")
        self.x, self.y = x, y
        self.x0, self.xn, self.y0, self.yn = x[0], x[-1], y[0], y[-1]
        self._slope = [(y[i + 1] - y[i]) / (x[i + 1] - x[i]) for i in range(len(x) - 1)]

    def __call__(self, v: float) -> float:
        if v <= self.x0:
            return self.y0
        if v >= self.xn:
            return self.yn
        i = bisect_right(self.x, v) - 1
        return self.y[i] + self._slope[i] * (v - self.x[i])

    def array(self, v) -> np.ndarray:
        return np.interp(np.asarray(v, dtype=float), self.x, self.y)

    def inverse(self) -> Table:
        """The inverse table (only for strictly increasing ordinates)."""
        return Table(self.y, self.x)


def density(t_c: float) -> float:
    return float(np.interp(t_c, DENSITY_T_C, DENSITY_KG_M3))


def specific_enthalpy(t_c: float) -> float:
    return float(np.interp(t_c, ENTHALPY_T_C, ENTHALPY_KJ_KG))


def energy_density(t_c: float) -> float:
    """e = ρ(T) h(T), kJ/m³."""
    return density(t_c) * specific_enthalpy(t_c)


def _energy_density_table() -> Table:
    """T (°C) from e = ρ(T) h(T) (kJ/m³), the implicit `h = H/(Vρ(T))` solved exactly.

    ρ and h are piecewise linear in T, so e(T) is piecewise quadratic; sampled every 0.01 °C its
    linear interpolation is exact to ~1e-9 °C.
    """
    t = np.round(np.arange(ENTHALPY_T_C[0], ENTHALPY_T_C[-1] + 0.005, 0.01), 10)
    e = np.interp(t, DENSITY_T_C, DENSITY_KG_M3) * np.interp(t, ENTHALPY_T_C, ENTHALPY_KJ_KG)
    return Table(e, t)


VOLUME_TO_CM = Table(np.array(VOLUME_L) * 1e-3, LEVEL_CM)  # m³ → cm
CM_TO_LEVEL_MA = Table(LEVEL_CM, LEVEL_MA)
VOLUME_TO_LEVEL_MA = Table(np.array(VOLUME_L) * 1e-3, LEVEL_MA)  # exact composition (same cm points)
LEVEL_MA_TO_CM = CM_TO_LEVEL_MA.inverse()
C_TO_TEMPERATURE_MA = Table(TEMPERATURE_C, TEMPERATURE_MA)
TEMPERATURE_MA_TO_C = C_TO_TEMPERATURE_MA.inverse()
ENERGY_TO_C = _energy_density_table()
STEAM_TABLE = Table(STEAM_MA, STEAM_KW)
CW_FLOW_TABLE = Table(CW_VALVE_MA, CW_FLOW_M3_S)
CW_METER_TABLE = Table(CW_METER_IN_MA, CW_METER_MA)
HW_FLOW_TABLE = Table(HW_VALVE_MA, HW_FLOW_M3_S)


# Conversions for reports (vectorised; linear interpolation through the published tables).
def level_ma_to_cm(ma):
    return LEVEL_MA_TO_CM.array(ma)


def level_cm_to_ma(cm):
    return CM_TO_LEVEL_MA.array(cm)


def temperature_ma_to_c(ma):
    return TEMPERATURE_MA_TO_C.array(ma)


def temperature_c_to_ma(c):
    return C_TO_TEMPERATURE_MA.array(c)


def hw_flow_to_ma(f_m3_s: float) -> float:
    """Seed's linear hot-water flow transmitter, m³/s → mA."""
    return HW_TX_REF_MA + (f_m3_s * 1e3 - HW_TX_REF_L_S) / HW_TX_SLOPE_L_S_PER_MA


def hw_ma_to_flow(ma: float) -> float:
    return (HW_TX_REF_L_S + (ma - HW_TX_REF_MA) * HW_TX_SLOPE_L_S_PER_MA) * 1e-3
