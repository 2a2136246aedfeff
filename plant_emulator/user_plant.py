"""Your own plant in the emulator and the simulator: a small protocol and its adapter.

A user's plant is a Python class, named `module:Class` (an importable module, or a module file beside
the scenario file) or `path/to/file.py:Class` (relative to the scenario file), with

    class MyPlant:
        input_names: tuple[str, ...]       # manipulated inputs, in command order
        output_names: tuple[str, ...]      # measurements, in the order step returns them
        sample_time_s: float               # the period one step covers
        nominal_inputs: tuple[float, ...]  # the input it rests at (the first period, commands not given)
        def __init__(self, seed: int): ...           # all randomness from the seed
        def step(self, u: numpy.ndarray) -> numpy.ndarray: ...  # apply u for one period, return y at its end

and optionally `input_ranges: dict[str, tuple[float, float]]` (what an actuator accepts: commands
are clipped there, as for the shipped plants; default unlimited), `truth() -> ndarray` (the
noise-free outputs at the last step, for the truth channel; default: the measurement), and
`extra_names: tuple[str, ...]` with `extras() -> ndarray` (further measurements at the last step, after
the outputs in every sample: a measured disturbance's meter, for `apc excite --disturbances` and a
feedforward model; their truth is their reading).
The adapter (`ClassPlant`) gives it the emulators' `Plant` interface, so scenario faults
(sensor bias/freeze/dropout, actuator bias) act around it exactly as around the CSTH. The
first sample (seq 0) is the measurement after one period at the nominal inputs. A user's plant
has no disturbance signals (a `disturbance_step` fault has nothing to act on: put the
disturbance inside the class).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.base import PlantSpec, Signal


class UserPlantError(ValueError):
    """A plant class that cannot be loaded or does not follow the protocol; names what is wrong."""


def resolve_class(ref: str, base: Path) -> str:
    """The class reference a scenario file at `base` means: `file.py:Class` relative to it; `module:Class`
    as it is when the module can be imported, else the module's file beside the scenario if there is one
    (`wood_berry:WoodBerryColumn` next to `wood_berry.py`: a file a user just wrote is not on the path)."""
    module_name, sep, class_name = ref.rpartition(":")
    if not sep or not module_name:
        return ref
    if module_name.endswith(".py"):
        return f"{base / module_name}:{class_name}"
    beside = base / (module_name.replace(".", "/") + ".py")
    if beside.is_file() and not _importable(module_name):
        return f"{beside}:{class_name}"
    return ref


def _importable(module_name: str) -> bool:
    try:
        return importlib.util.find_spec(module_name) is not None
    except (ImportError, ValueError):  # a parent package that does not import
        return False


def load_class(ref: str) -> type:
    """The class `module:Class` or `file.py:Class` names."""
    module_name, sep, class_name = ref.rpartition(":")
    if not sep or not module_name or not class_name:
        raise UserPlantError(f"class: {ref!r} is not 'module:Class' or 'path/file.py:Class'")
    try:
        if module_name.endswith(".py"):
            path = Path(module_name)
            spec = importlib.util.spec_from_file_location(path.stem, path)
            if spec is None or spec.loader is None or not path.is_file():
                raise UserPlantError(f"class: {ref!r}: no file {path}")
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except UserPlantError:
        raise
    except ModuleNotFoundError as err:
        file = module_name.replace(".", "/") + ".py"
        raise UserPlantError(f"class: {ref!r}: cannot import {module_name} ({err}): name its file, class = "
                             f"\"{file}:{class_name}\" (relative to the scenario file, where {file} is looked for "
                             f"too), or put the directory that holds it on PYTHONPATH") from None
    except Exception as err:  # the user's module: any error while importing it is reported, named
        raise UserPlantError(f"class: {ref!r}: cannot import {module_name}: {type(err).__name__}: {err}") from None
    cls = getattr(module, class_name, None)
    if not isinstance(cls, type):
        raise UserPlantError(f"class: {ref!r}: {module_name} has no class {class_name}")
    return cls


class ClassPlant:
    """A user's plant class behind the emulators' `Plant` interface (plant_emulator.base)."""

    def __init__(self, ref: str, seed: int = 0) -> None:
        cls = load_class(ref)
        try:
            plant: Any = cls(seed=seed)
        except Exception as err:
            raise UserPlantError(f"class: {ref}(seed={seed}) failed: {type(err).__name__}: {err}") from None
        self.user = plant
        missing = [a for a in ("input_names", "output_names", "sample_time_s", "nominal_inputs", "step")
                   if not hasattr(plant, a)]
        if missing:
            raise UserPlantError(f"class: {ref} lacks {', '.join(missing)} "
                                 "(plant_emulator/user_plant.py: the protocol)")
        inputs, outputs = tuple(plant.input_names), tuple(plant.output_names)
        nominal = np.asarray(plant.nominal_inputs, dtype=float)
        if nominal.shape != (len(inputs),) or not np.all(np.isfinite(nominal)):
            raise UserPlantError(f"class: {ref}.nominal_inputs: need {len(inputs)} finite numbers")
        t = float(plant.sample_time_s)
        if not (math.isfinite(t) and t > 0):
            raise UserPlantError(f"class: {ref}.sample_time_s: need a positive period, got {t}")
        ranges = dict(getattr(plant, "input_ranges", {}) or {})
        unknown = set(ranges) - set(inputs)
        if unknown:
            raise UserPlantError(f"class: {ref}.input_ranges: {sorted(unknown)} are not inputs {list(inputs)}")
        self.ref = ref
        self._extra_names = tuple(getattr(plant, "extra_names", ()))
        if self._extra_names and not callable(getattr(plant, "extras", None)):
            raise UserPlantError(f"class: {ref} has extra_names but no extras() (plant_emulator/user_plant.py)")
        self._y = self._call_step(nominal)
        extras = self._extras()
        self.spec = PlantSpec(
            kind=ref, sample_time_s=t,
            inputs=tuple(Signal(n, "", *ranges.get(n, (-math.inf, math.inf)), float(u))
                         for n, u in zip(inputs, nominal, strict=True)),
            outputs=tuple(Signal(n, "", -math.inf, math.inf, float(y)) for n, y in zip(outputs, self._y, strict=True)),
            extras=tuple(Signal(n, "", -math.inf, math.inf, float(v)) for n, v in zip(self._extra_names, extras,
                                                                                    strict=True)),
            disturbances=())

    def _call_step(self, u: np.ndarray) -> np.ndarray:
        y = np.asarray(self.user.step(np.array(u, dtype=float)), dtype=float)
        n = len(tuple(self.user.output_names))
        if y.shape != (n,) or not np.all(np.isfinite(y)):
            raise UserPlantError(f"class: {self.ref}.step returned {y!r}: need {n} finite numbers")
        return y

    def _extras(self) -> np.ndarray:
        if not self._extra_names:
            return np.zeros(0)
        v = np.asarray(self.user.extras(), dtype=float)
        if v.shape != (len(self._extra_names),) or not np.all(np.isfinite(v)):
            raise UserPlantError(f"class: {self.ref}.extras returned {v!r}: need {len(self._extra_names)} "
                                 "finite numbers")
        return v

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        truth = getattr(self.user, "truth", None)
        extras = self._extras()
        true = self._y if truth is None else np.asarray(truth(), dtype=float)
        return np.concatenate([self._y, extras]), np.concatenate([true, extras])

    def step(self, u: np.ndarray, d_offset: np.ndarray) -> None:
        self._y = self._call_step(u)

    def disturbances(self) -> np.ndarray:
        return np.zeros(0)
