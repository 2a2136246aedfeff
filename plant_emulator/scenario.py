"""Scenarios: the TOML schema, and fault/disturbance injection around a plant (built by plants.py).

A scenario names a plant (`[plant]`) and a list of timed faults (`[[faults]]`). `ScenarioPlant`
wraps the plant and applies the faults; the emulator process and the lock-step simulator both
drive it. One scan, in this order:

    s = sp.sample()          # sample k: what the controller reads at t_k = k·T
    u = controller(s)        # u(k), computed from sample k
    s = sp.apply(u)          # the plant advances to k+1 with u(k); returns sample k+1

Fault semantics (active for at_s ≤ t_k < at_s + duration_s; no duration_s = permanent):
- sensor_bias: adds `magnitude` to the measurement, not to the process (truth unchanged);
- sensor_freeze: the measurement holds the value it showed at the last sample before the fault
  (its current value if there is none);
- sensor_dropout: the measurement is absent from the sample;
- actuator_bias: adds `magnitude` to the true input, not to the command;
- disturbance_step: adds `magnitude` to the disturbance;
- disturbance_ramp: adds a linear change of `magnitude` over `ramp_s` seconds to the disturbance,
  then holds it: over the step from t_k the offset is magnitude · min(1, (t_k − at_s + T) / ramp_s),
  the ramp's value at the step's end (so ramp_s = T is a step; a slow load drift is a long ramp).
- local_override: the DCS takes the input back from the controller (its loop put in local or manual): its
  output block holds `value`, or the value it had when the fault began, and ignores the commands; the
  read-back (`Sample.commands`, Measurement.inputs) shows what it holds.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from apc_common.errors import describe
from apc_common.output_block import rate_limited
from plant_emulator.base import Plant, PlantSpec
from plant_emulator.plants import build_plant
from plant_emulator.user_plant import resolve_class

Finite = Annotated[float, Field(allow_inf_nan=False)]
# A sample is "at or after" an instant within this tolerance (k·T in floating point).
TIME_TOL_S = 1e-6


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the key and the problem."""


class PlantSection(BaseModel):
    """`[plant]`: which plant, its seed, the run length and plant-specific options."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["scp", "csth", "model", "python"]
    seed: int = Field(0, ge=0)
    duration_s: Finite = Field(gt=0)
    noise: Literal["generated", "replayed", "off"] = "generated"
    # scp only
    case: int | None = Field(None, ge=1, le=5)
    sample_time_min: Finite | None = Field(None, gt=0)
    # csth only: preset (the calibrated seed experiment or the published model) and, for
    # "published", its operating point
    config: Literal["seed", "published"] | None = None
    operating_point: Literal["OP1", "OP2"] | None = None
    # model only: an innovations model file as the plant (relative to the scenario file)
    model: str | None = None
    # python only: a user's plant class, "module:Class" or "file.py:Class" (plant_emulator/user_plant.py)
    plant_class: str | None = Field(None, alias="class")
    # Any plant: the rate limit of each input's output block, its largest change per plant step (in the
    # input's units); a command asking for more moves the input by this much a step (apc_common.output_block).
    rate_limits: dict[str, Annotated[float, Field(gt=0, allow_inf_nan=False)]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _kind_keys(self) -> PlantSection:
        only = {"scp": ("case", "sample_time_min"), "csth": ("config", "operating_point"), "model": ("model",),
                "python": ("plant_class",)}
        for kind, keys in only.items():
            for key in keys:
                if self.kind != kind and getattr(self, key) is not None:
                    key = "class" if key == "plant_class" else key
                    raise ValueError(f"plant.{key}: only for kind = {kind!r} plants, not {self.kind!r}")
        if self.kind == "scp" and self.noise == "replayed":
            raise ValueError("plant.noise: 'replayed' is only for csth plants (scp: 'generated' or 'off')")
        return self

    def build(self, seed: int | None = None) -> Plant:
        """The plant this section describes (seed overrides the section's, e.g. for Monte Carlo)."""
        try:
            return build_plant(
                self.kind, self.seed if seed is None else seed, noise=self.noise, case=self.case,
                sample_time_min=self.sample_time_min, preset=self.config, operating_point=self.operating_point,
                model=self.model, plant_class=self.plant_class,
            )
        except ValidationError as err:
            raise ScenarioError(f"plant ({self.kind} configuration): {describe(err)}") from None
        except ValueError as err:  # a user's model file or plant class
            raise ScenarioError(f"plant: {err}") from None


class _Fault(BaseModel):
    model_config = ConfigDict(extra="forbid")

    signal: str
    at_s: Finite = Field(ge=0)
    duration_s: Finite | None = Field(None, gt=0)

    def active(self, t_s: float) -> bool:
        end = math.inf if self.duration_s is None else self.at_s + self.duration_s
        return self.at_s - TIME_TOL_S <= t_s < end - TIME_TOL_S


class SensorBias(_Fault):
    kind: Literal["sensor_bias"]
    magnitude: Finite


class SensorFreeze(_Fault):
    kind: Literal["sensor_freeze"]


class SensorDropout(_Fault):
    kind: Literal["sensor_dropout"]


class ActuatorBias(_Fault):
    kind: Literal["actuator_bias"]
    magnitude: Finite


class DisturbanceStep(_Fault):
    kind: Literal["disturbance_step"]
    magnitude: Finite


class DisturbanceRamp(_Fault):
    """A load that drifts: the disturbance changes linearly by `magnitude` over `ramp_s` seconds
    from at_s, then holds (until duration_s, if given, from at_s)."""

    kind: Literal["disturbance_ramp"]
    magnitude: Finite
    ramp_s: Finite = Field(gt=0)

    def fraction(self, t_s: float, sample_time_s: float) -> float:
        """Share of `magnitude` in force over the step from t_s: the ramp's value at the step's end."""
        return min(1.0, (t_s - self.at_s + sample_time_s) / self.ramp_s)


class LocalOverride(_Fault):
    kind: Literal["local_override"]
    value: Finite | None = None  # None: the value the output block had when the fault began


Fault = Annotated[
    SensorBias | SensorFreeze | SensorDropout | ActuatorBias | DisturbanceStep | DisturbanceRamp | LocalOverride,
    Field(discriminator="kind"),
]
SENSOR_FAULTS = (SensorBias, SensorFreeze, SensorDropout)
DISTURBANCE_FAULTS = (DisturbanceStep, DisturbanceRamp)


class Scenario(BaseModel):
    """A whole scenario file. Validation checks each fault's signal against the plant's spec."""

    model_config = ConfigDict(extra="forbid")

    plant: PlantSection
    faults: list[Fault] = Field(default_factory=list)

    @model_validator(mode="after")
    def _signals(self) -> Scenario:
        spec = self.plant.build().spec
        check_faults(self.faults, spec, self.plant.duration_s)
        unknown = sorted(set(self.plant.rate_limits) - set(spec.input_names))
        if unknown:
            raise ValueError(f"plant.rate_limits: {unknown} are not inputs of the {spec.kind} plant "
                             f"({', '.join(spec.input_names)})")
        return self


def check_faults(faults: list[Fault], spec: PlantSpec, duration_s: float) -> None:
    """Each fault's signal has the role its kind needs in `spec`, and it starts within the run."""
    for i, f in enumerate(faults):
        if isinstance(f, SENSOR_FAULTS):
            role, names = "a measurement", spec.measurement_names
        elif isinstance(f, ActuatorBias | LocalOverride):
            role, names = "an input", spec.input_names
        else:
            role, names = "a disturbance", spec.disturbance_names
        if f.signal not in names:
            raise ValueError(
                f"faults[{i}].signal: {f.signal!r} is not {role} of the {spec.kind} plant "
                f"({f.kind} needs one of: {', '.join(names)})"
            )
        if f.at_s >= duration_s:
            raise ValueError(
                f"faults[{i}].at_s: {f.at_s} is not before the end of the run "
                f"(plant.duration_s = {duration_s})"
            )


def parse_scenario(data: Mapping[str, object], source: str = "scenario") -> Scenario:
    """Validate a scenario given as a mapping (e.g. parsed TOML); errors name the key."""
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(f"{source}: {describe(err)}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:  # a binary file: not UTF-8
        raise ScenarioError(f"{path}: {err}") from None
    # A user's model file or plant file is relative to the scenario file.
    plant = data.get("plant")
    if isinstance(plant, dict):
        if isinstance(plant.get("model"), str):
            plant["model"] = str(path.parent / plant["model"])
        if isinstance(plant.get("class"), str):
            plant["class"] = resolve_class(plant["class"], path.parent)
    return parse_scenario(data, str(path))


@dataclass(frozen=True)
class Sample:
    """One sample of a scenario run.

    `measured` holds what the sensors report at t_s (noise and sensor faults; a dropped-out
    signal is absent). `true_outputs` are the noise-free, fault-free values of all measurement
    signals at t_s. `commands` (after clipping), `inputs` (true, with actuator faults) and
    `disturbances` are those in force over the interval that ended at t_s (nominal / zero at seq 0).
    """

    seq: int
    t_s: float
    measured: dict[str, float]
    true_outputs: dict[str, float]
    commands: dict[str, float]
    inputs: dict[str, float]
    disturbances: dict[str, float]


def clip_to_ranges(spec: PlantSpec, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inputs clipped to their signal ranges, and a mask of the entries that were clipped."""
    low = np.array([s.low for s in spec.inputs])
    high = np.array([s.high for s in spec.inputs])
    clipped = np.clip(u, low, high)
    return clipped, clipped != u


class ScenarioPlant:
    """A plant with a scenario's faults and disturbance steps applied around it."""

    def __init__(self, scenario: Scenario, plant: Plant | None = None, *, seed: int | None = None) -> None:
        """Wrap `plant`, or the plant the scenario describes (with `seed` overriding its seed)."""
        self.scenario = scenario
        if plant is None:
            plant = scenario.plant.build(seed)
        else:
            try:
                check_faults(scenario.faults, plant.spec, scenario.plant.duration_s)
            except ValueError as err:
                raise ScenarioError(str(err)) from None
        self.plant = plant
        self.spec: PlantSpec = self.plant.spec
        self.seq = 0
        self.clipped = 0  # command entries clipped to a range, summed over samples
        self.rate_limited = 0  # command entries the output blocks' rate limit held back, summed over samples
        self._rate_limit = np.array([scenario.plant.rate_limits.get(n, math.inf) for n in self.spec.input_names])
        self._command = self.spec.nominal_inputs.astype(float)
        self._true_input = self._command.copy()
        self._last_measured: dict[str, float] = {}
        self._held: dict[int, float] = {}  # freeze fault index -> held value
        self._overrides: dict[int, float] = {}  # local_override fault index -> the input held
        self._sample = self._make_sample()

    @classmethod
    def from_file(cls, path: str | Path, *, seed: int | None = None) -> ScenarioPlant:
        return cls(load_scenario(path), seed=seed)

    @property
    def sample_time_s(self) -> float:
        return self.spec.sample_time_s

    @property
    def n_samples(self) -> int:
        """Samples in the run: seq 0 … n−1 at t = seq·T, all before plant.duration_s."""
        return math.ceil(self.scenario.plant.duration_s / self.sample_time_s - TIME_TOL_S)

    @property
    def t_s(self) -> float:
        return self.seq * self.sample_time_s

    def sample(self) -> Sample:
        """The current sample (repeatable: it does not advance the plant)."""
        return self._sample

    def apply(self, u: np.ndarray | Mapping[str, float]) -> Sample:
        """Apply u(k) over one sample period (a mapping may name only some inputs: the others
        keep their last command) and return sample k+1. The command is clipped to the input ranges
        and moved by at most `plant.rate_limits` from the last one applied, as output blocks do."""
        command = self._command_vector(u)
        command, mask = clip_to_ranges(self.spec, command)
        self.clipped += int(mask.sum())
        command, limited = rate_limited(command, self._command, self._rate_limit)
        self.rate_limited += int(limited.sum())
        t = self.t_s
        command = self._overridden(command, t)
        bias = self._offsets(ActuatorBias, self.spec.input_names, t)
        d_offset = self._offsets(DISTURBANCE_FAULTS, self.spec.disturbance_names, t)
        true_input, _ = clip_to_ranges(self.spec, command + bias)
        self.plant.step(true_input, d_offset)
        self._command, self._true_input = command, true_input
        self.seq += 1
        self._sample = self._make_sample()
        return self._sample

    def _command_vector(self, u: np.ndarray | Mapping[str, float]) -> np.ndarray:
        if isinstance(u, Mapping):
            vec = self._command.copy()
            names = self.spec.input_names
            for name, value in u.items():
                if name not in names:
                    raise KeyError(
                        f"{name!r} is not an input of the {self.spec.kind} plant ({', '.join(names)})"
                    )
                vec[names.index(name)] = float(value)
            return vec
        vec = np.asarray(u, dtype=float)
        if vec.shape != self._command.shape:
            raise ValueError(f"u: shape {vec.shape}, expected {self._command.shape}")
        return vec

    def _overridden(self, command: np.ndarray, t: float) -> np.ndarray:
        """`command` with the inputs the DCS holds (local_override faults active at t) at their held values."""
        for i, f in enumerate(self.scenario.faults):
            if not isinstance(f, LocalOverride):
                continue
            if not f.active(t):
                self._overrides.pop(i, None)
                continue
            j = self.spec.input_names.index(f.signal)
            held = self._overrides.setdefault(i, self._command[j] if f.value is None else f.value)
            command = command.copy()
            command[j] = held
        return command

    def _offsets(self, kind: type[_Fault] | tuple[type[_Fault], ...], names: tuple[str, ...], t: float) -> np.ndarray:
        out = np.zeros(len(names))
        for f in self.scenario.faults:
            if isinstance(f, kind) and f.active(t):
                share = f.fraction(t, self.sample_time_s) if isinstance(f, DisturbanceRamp) else 1.0
                out[names.index(f.signal)] += share * f.magnitude  # type: ignore[attr-defined]
        return out

    def _make_sample(self) -> Sample:
        t = self.t_s
        names = self.spec.measurement_names
        measured_vec, true_vec = self.plant.measure()
        measured: dict[str, float | None] = dict(zip(names, map(float, measured_vec), strict=True))
        # Faults act in file order, each on what the earlier ones left.
        for i, f in enumerate(self.scenario.faults):
            if not isinstance(f, SENSOR_FAULTS):
                continue
            if not f.active(t):
                self._held.pop(i, None)
                continue
            value = measured[f.signal]
            if isinstance(f, SensorBias):
                measured[f.signal] = None if value is None else value + f.magnitude
            elif isinstance(f, SensorFreeze):
                if i not in self._held:
                    self._held[i] = self._last_measured.get(f.signal, value)
                measured[f.signal] = self._held[i]
            else:
                measured[f.signal] = None
        present = {k: v for k, v in measured.items() if v is not None}
        # What a freeze holds: the last value the sensor showed (a dropout shows nothing new).
        self._last_measured.update(present)
        return Sample(
            seq=self.seq,
            t_s=t,
            measured=present,
            true_outputs=dict(zip(names, map(float, true_vec), strict=True)),
            commands=dict(zip(self.spec.input_names, map(float, self._command), strict=True)),
            inputs=dict(zip(self.spec.input_names, map(float, self._true_input), strict=True)),
            disturbances=dict(
                zip(self.spec.disturbance_names, map(float, self.plant.disturbances()), strict=True)
            ),
        )
