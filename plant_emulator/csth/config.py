"""The CSTH configuration: the constants a configuration may change, the two presets, the signal ranges.

`PUBLISHED_CONSTANTS` are the published model; `SEED_CHANGES` is the one place where the `seed`
calibration departs from it, each change with its reason. `CsthConfig` selects preset, noise
and integration step of a `CsthPlant`.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

# Signal ranges (mA) chosen where the sources are silent; see docs/csth-emulator.md.
VALVE_RANGE_MA = (4.0, 20.0)  # steam and hot-water valves: 0–100 % (seed: 11.8 mA = 48.75 %)
CW_VALVE_RANGE_MA = (0.0, 25.0)  # published command saturation of the cold-water valve
SETPOINT_RANGE_MA = (4.0, 20.0)  # level setpoint and cold-water flow setpoint (level PI output)
HW_MANUAL_RANGE_MA = (0.0, 20.0)  # hot-water valve in manual (published OP1 has it at 0 mA: shut)


class CsthConstants(BaseModel):
    """Every constant that a configuration may change (mA, s, dimensionless)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    drain_scale: float = Field(1.0, gt=0, description="multiplies the published drain law")
    level_setpoint_ma: float = Field(12.0, description="level loop setpoint at the operating point")
    level_kp: float = Field(2.0, ge=0, description="level PI, mA/mA (output: cold-water flow setpoint)")
    level_ki: float = Field(0.1, ge=0, description="level PI, 1/s")
    cw_kp: float = Field(0.5, ge=0, description="cold-water flow PI, mA/mA (output: cold-water valve)")
    cw_ki: float = Field(0.2, ge=0, description="cold-water flow PI, 1/s")
    temperature_loop: bool = Field(True, description="temperature PI closed on the steam valve")
    temperature_setpoint_ma: float = Field(10.5, description="temperature PI setpoint (loop closed)")
    temperature_kp: float = Field(3.0, ge=0)
    temperature_ki: float = Field(0.1, ge=0)
    temperature_target_ma: float = Field(10.5, description="temperature at the operating point (loop open)")
    hot_water_loop: bool = Field(False, description="hot-water flow PI closed (else the valve is manual)")
    hot_water_nominal_ma: float = Field(0.0, description="hot-water valve (manual) or flow setpoint (loop)")
    hw_kc: float = Field(0.1, ge=0, description="hot-water flow PI gain, Kc (1 + 1/(Ti s))")
    hw_ti_s: float = Field(7.5, gt=0)
    disturbance_scale: float = Field(0.0, ge=0, description="b in d(k) = b/(1 − a z⁻¹) v(k), σv = 1, mA")
    disturbance_pole: float = Field(0.95, ge=0, lt=1, description="a in the same filter")
    regulatory_step_ma: float = Field(0.0, description="hot-water step for regulatory runs (scenarios)")


PUBLISHED_CONSTANTS = CsthConstants()
PUBLISHED_OPERATING_POINTS = {"OP1": 0.0, "OP2": 5.5}  # hot-water valve, mA (manual)

# THE calibration of the `seed` configuration: every departure from the published constants.
SEED_CHANGES: dict[str, float | bool] = {
    # The seed's point passes 0.111 L/s of hot water plus ≈0.087 L/s of cold water at 12 mA
    # level; the published drain passes only 0.090 L/s there. 2.19 closes the mass and energy
    # balances at level 12 mA, T 11 mA, hot water 0.1111 L/s with the steam valve at the seed's
    # October position 11.8 mA (the equilibrium solve gives 11.80 mA). CSTH.md: "≈ 2.2".
    "drain_scale": 2.19,
    # Seed, eq. (6.1): the level loop closed a priori by gc1 = 3 + 0.1/s.
    "level_kp": 3.0,
    "level_ki": 0.1,
    # Seed: the MPC drives the steam valve directly; the published temperature PI is open.
    "temperature_loop": False,
    # Seed's operating point: temperature 11 mA (≈45.7 °C through the published table).
    "temperature_target_ma": 11.0,
    # Seed, eq. (6.2): hot-water flow loop PI 0.1 (1 + 1/(7.5 s)) on CV-3, setpoint 7 mA
    # (0.1111 L/s) through the linear transmitter.
    "hot_water_loop": True,
    "hot_water_nominal_ma": 7.0,
    # Seed, eq. (6.3) has 0.3/(1 − 0.95 z⁻¹); through this model's hot-water loop that moves the
    # outputs ≈ 1.4× more than the seed's Fig. 5 (1.4 cm, 4.8 °C against ±1 cm, ±3 °C with the
    # MPC inputs held); 0.2 gives 0.99 cm and 3.3 °C (docs/csth-emulator.md,
    # `python -m plant_emulator.csth calibrate`).
    "disturbance_scale": 0.2,
    "disturbance_pole": 0.95,
    # The seed's +3 mA (0.0963 L/s) step would shut the cold-water valve of this model (the
    # cold-water flow is only 0.087 L/s); +1 mA is absorbed by the cold-water loop.
    "regulatory_step_ma": 1.0,
}
SEED_CONSTANTS = CsthConstants(**{**PUBLISHED_CONSTANTS.model_dump(), **SEED_CHANGES})


class CsthConfig(BaseModel):
    """Configuration of a `CsthPlant`.

    preset: "seed" (default; the calibrated seed experiment) or "published" (the published model
    and its operating point OP1 or OP2). noise: "generated" (seeded Generator with the published
    statistics), "replayed" (the recorded .mat sequences, wrapping after 2500 samples) or "off"
    (no noise and no stochastic disturbance). `constants` replaces the preset's constants.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: Literal["seed", "published"] = "seed"
    operating_point: Literal["OP1", "OP2"] = "OP1"  # published preset only
    noise: Literal["generated", "replayed", "off"] = "generated"
    seed: int = 0  # used when no Generator is passed to the plant
    replay_start: int = Field(0, ge=0, description="first replayed sample (index into the .mat rows)")
    replay_dir: str | None = None  # where the .mat files are; default: see noise.find_replay_dir()
    substeps: int = Field(10, ge=2, le=1000, description="internal steps per 1 s sample (even)")
    constants: CsthConstants | None = None

    @field_validator("substeps")
    @classmethod
    def _even(cls, v: int) -> int:
        if v % 2:
            raise ValueError("substeps must be even, so that the internal step divides 0.5 s, 1 s and 7.5 s")
        return v

    @model_validator(mode="after")
    def _op(self) -> CsthConfig:
        if self.preset == "seed" and self.operating_point != "OP1":
            raise ValueError("operating_point applies to the published preset only")
        return self

    def resolved_constants(self) -> CsthConstants:
        if self.constants is not None:
            return self.constants
        if self.preset == "seed":
            return SEED_CONSTANTS
        return PUBLISHED_CONSTANTS.model_copy(
            update={"hot_water_nominal_ma": PUBLISHED_OPERATING_POINTS[self.operating_point]}
        )
