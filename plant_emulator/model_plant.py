"""An innovations model file as the plant (`[plant] kind = "model"`): the identified model, or a
"true" one, simulated with its own noise.

    x(k+1) = Φ x(k) + Γ (u(k) − u0) + K e(k),   y(k) = C x(k) + y0 + e(k),   e ~ N(0, Ve)

from x(0) = 0 (the operating point). The truth channel is C x + y0 (the measurement without this
sample's e). e is drawn from the seed every sample whatever the inputs (`noise = "off"`: e = 0),
so the same seed gives the same realisation for every controller. Inputs are unlimited (the
model file has no ranges; the controller's limits apply); no disturbance signals.
"""

from __future__ import annotations

import math

import numpy as np

from apc_common.model import InnovationsModel
from plant_emulator.base import PlantSpec, Signal


class ModelPlant:
    def __init__(self, model: InnovationsModel, seed: int = 0, noise: bool = True, kind: str = "model") -> None:
        self.model = model
        self._rng = np.random.default_rng(seed)
        self._noise = noise
        self._chol = np.linalg.cholesky(model.ve)
        self._x = np.zeros(model.n)
        self._e = self._draw()
        self.spec = PlantSpec(
            kind=kind, sample_time_s=model.sample_time_s,
            inputs=tuple(Signal(n, "", -math.inf, math.inf, float(u)) for n, u in zip(model.input_names, model.u0,
                                                                                     strict=True)),
            outputs=tuple(Signal(n, "", -math.inf, math.inf, float(y)) for n, y in zip(model.output_names, model.y0,
                                                                                      strict=True)),
            extras=(), disturbances=())

    def _draw(self) -> np.ndarray:
        w = self._rng.standard_normal(self.model.r)  # drawn even when off: one stream per seed
        return self._chol @ w if self._noise else np.zeros(self.model.r)

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        truth = self.model.c @ self._x + self.model.y0
        return truth + self._e, truth

    def step(self, u: np.ndarray, d_offset: np.ndarray) -> None:
        m = self.model
        self._x = m.phi @ self._x + m.gamma @ (np.asarray(u, dtype=float) - m.u0) + m.k @ self._e
        self._e = self._draw()

    def disturbances(self) -> np.ndarray:
        return np.zeros(0)
