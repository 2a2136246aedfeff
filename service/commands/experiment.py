"""An identification experiment run on an emulated plant in lock-step (`apc identify`'s recipes and
`apc excite --scenario`): the plant (plant_emulator) driven one sample at a time with a designed input,
recorded as a Dataset for the identification (service.core.identification)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from plant_emulator.base import Plant
from service.core.identification.data import Dataset


def run_experiment(plant: Plant, excitation: np.ndarray, warmup: int = 0,
                   progress: Callable[[int, int], None] | None = None, measured: Sequence[str] = (),
                   disturbance_excitation: np.ndarray | None = None) -> Dataset:
    """Apply u0 + excitation to the plant in lock-step and record (u, y).

    u0 is the plant's nominal input; inputs are clipped to the signal ranges (refused if the
    design would clip, since a clipped test signal is not the designed one). `measured`: further
    measurements of the plant recorded as inputs after the manipulated ones, the measured disturbances
    of a feedforward model (read at the sample, like y, and in force over the step that follows it).
    `disturbance_excitation` (samples, the plant's disturbances): added to the plant's own disturbances
    (an emulator lets a test move them; a unit's record has their own moves instead).
    """
    spec = plant.spec
    u0 = spec.nominal_inputs
    lo = np.array([s.low for s in spec.inputs])
    hi = np.array([s.high for s in spec.inputs])
    u = u0 + excitation
    outside = np.flatnonzero(np.any((u < lo) | (u > hi), axis=0))
    if outside.size:
        names = [spec.input_names[j] for j in outside]
        raise ValueError(
            f"excitation: amplitude takes {names} outside their ranges {lo[outside]}…{hi[outside]}"
        )
    unknown = [n for n in measured if n not in spec.measurement_names]
    if unknown:
        raise ValueError(f"disturbances: {unknown} are not measurements of the {spec.kind} plant "
                         f"({', '.join(spec.measurement_names)})")
    r = len(spec.outputs)
    n_d = len(spec.disturbances)
    columns = [spec.measurement_names.index(n) for n in measured]
    for _ in range(warmup):
        plant.step(u0, np.zeros(n_d))
    n_s = u.shape[0]
    d_exc = np.zeros((n_s, n_d)) if disturbance_excitation is None else disturbance_excitation
    y = np.empty((n_s, r))
    v = np.empty((n_s, len(columns)))
    for t in range(n_s):
        meas = plant.measure()[0]
        y[t], v[t] = meas[:r], meas[columns]
        plant.step(u[t], d_exc[t])
        if progress is not None:
            progress(t + 1, n_s)
    return Dataset(np.hstack([u, v]) if columns else u, y, spec.sample_time_s,
                   (*spec.input_names, *measured), spec.output_names, source=f"{spec.kind} experiment")
