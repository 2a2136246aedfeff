"""The figures behind the `seed` calibration: runs with the MPC inputs held (`python -m plant_emulator.csth`)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from plant_emulator.csth.config import SEED_CONSTANTS, CsthConfig
from plant_emulator.csth.plant import CsthPlant
from plant_emulator.csth.tables import level_ma_to_cm, temperature_ma_to_c


def held_input_run(
    config: CsthConfig, n: int, step_ma: float = 0.0, step_at: int | None = None
) -> dict[str, np.ndarray]:
    """Run with the manipulated inputs held at their nominal values; optional disturbance step.

    Returns measured outputs and extras (mA), level and temperature deviations (cm, °C, through
    the tables), and the cold-water valve command and position (mA), one row per sample.
    """
    p = CsthPlant(config)
    u0, y0 = p.spec.nominal_inputs, p.spec.nominal_outputs
    meas = np.empty((n, 4))
    cw = np.empty((n, 2))
    for i in range(n):
        d = step_ma if step_at is not None and i >= step_at else 0.0
        p.step(u0, np.array([d]))
        meas[i] = p.measure()[0]
        internals = p.internals()
        cw[i] = internals["cw_valve_command_ma"], internals["cw_valve_position_ma"]
    return {
        "measured": meas,
        "level_cm": level_ma_to_cm(meas[:, 0]) - level_ma_to_cm(y0[0]),
        "temperature_c": temperature_ma_to_c(meas[:, 1]) - temperature_ma_to_c(y0[1]),
        "cw_valve": cw,
    }


def calibration_figures(scale: float, seeds: Iterable[int] = range(8), n: int = 2000) -> dict[str, float]:
    """Mean over seeds of max |Δlevel| (cm), max |ΔT| (°C) and their ranges, MPC inputs held."""
    k = SEED_CONSTANTS.model_copy(update={"disturbance_scale": scale})
    rows = []
    for s in seeds:
        r = held_input_run(CsthConfig(seed=s, constants=k), n)
        lc, tc = r["level_cm"], r["temperature_c"]
        rows.append((np.abs(lc).max(), np.abs(tc).max(), lc.min(), lc.max(), tc.min(), tc.max(),
                     lc.std(), tc.std(), r["measured"][:, 3].std()))
    m = np.mean(rows, axis=0)
    keys = ("max_abs_level_cm", "max_abs_temperature_c", "level_min_cm", "level_max_cm",
            "temperature_min_c", "temperature_max_c", "level_std_cm", "temperature_std_c", "hw_flow_std_ma")
    return dict(zip(keys, (float(x) for x in m), strict=True))
