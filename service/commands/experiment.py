"""An identification experiment run on an emulated plant in lock-step (`apc identify`'s recipes and
`apc excite --scenario`): the plant (plant_emulator) driven one sample at a time with a designed input,
recorded as a Dataset for the identification (service.core.identification)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from plant_emulator.base import Plant
from service.core.identification.data import Dataset


def run_experiment(plant: Plant, excitation: np.ndarray, warmup: int = 0,
                   progress: Callable[[int, int], None] | None = None) -> Dataset:
    """Apply u0 + excitation to the plant in lock-step and record (u, y).

    u0 is the plant's nominal input; inputs are clipped to the signal ranges (refused if the
    design would clip, since a clipped test signal is not the designed one).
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
    r = len(spec.outputs)
    n_d = len(spec.disturbances)
    for _ in range(warmup):
        plant.step(u0, np.zeros(n_d))
    n_s = u.shape[0]
    y = np.empty((n_s, r))
    for t in range(n_s):
        y[t] = plant.measure()[0][:r]
        plant.step(u[t], np.zeros(n_d))
        if progress is not None:
            progress(t + 1, n_s)
    return Dataset(u, y, spec.sample_time_s, spec.input_names, spec.output_names,
                   source=f"{spec.kind} experiment")

