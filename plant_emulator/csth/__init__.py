"""First-principles continuous stirred tank heater (CSTH) emulator, one module per concept.

- `tables`: the published tables and instrument characteristics as lookups, mA ↔ engineering units;
- `tank`: the rig's physical constants and the one copy of the tank's mass and energy balances;
- `config`: the constants a configuration may change, the `published` and `seed` presets, `CsthConfig`;
- `equilibrium`: the steady state with the loops at rest (the start and the nominal point);
- `noise`: the per-sample noise, generated with the published statistics or replayed;
- `plant`: `CsthPlant`, the rig's loops, delays and valve lag around the tank, one 1 s sample per step;
- `calibration`: the figures behind the `seed` calibration (`python -m plant_emulator.csth`).

See docs/csth-emulator.md. The names below are the ones other code imports from `plant_emulator.csth`.
"""

from plant_emulator.csth.calibration import calibration_figures, held_input_run
from plant_emulator.csth.config import (
    PUBLISHED_CONSTANTS,
    SEED_CHANGES,
    SEED_CONSTANTS,
    CsthConfig,
    CsthConstants,
)
from plant_emulator.csth.equilibrium import Equilibrium, equilibrium
from plant_emulator.csth.noise import load_recorded_noise
from plant_emulator.csth.plant import CsthPlant
from plant_emulator.csth.tables import (
    C_TO_TEMPERATURE_MA,
    CW_FLOW_TABLE,
    CW_METER_TABLE,
    ENERGY_TO_C,
    LEVEL_MA,
    STEAM_TABLE,
    VOLUME_TO_CM,
    VOLUME_TO_LEVEL_MA,
    energy_density,
    level_cm_to_ma,
    level_ma_to_cm,
    temperature_c_to_ma,
    temperature_ma_to_c,
)
from plant_emulator.csth.tank import V_MAX_M3, tank_rhs

__all__ = [
    "CW_FLOW_TABLE",
    "CW_METER_TABLE",
    "C_TO_TEMPERATURE_MA",
    "ENERGY_TO_C",
    "LEVEL_MA",
    "PUBLISHED_CONSTANTS",
    "SEED_CHANGES",
    "SEED_CONSTANTS",
    "STEAM_TABLE",
    "VOLUME_TO_CM",
    "VOLUME_TO_LEVEL_MA",
    "V_MAX_M3",
    "CsthConfig",
    "CsthConstants",
    "CsthPlant",
    "Equilibrium",
    "calibration_figures",
    "energy_density",
    "equilibrium",
    "held_input_run",
    "level_cm_to_ma",
    "level_ma_to_cm",
    "load_recorded_noise",
    "tank_rhs",
    "temperature_c_to_ma",
    "temperature_ma_to_c",
]
