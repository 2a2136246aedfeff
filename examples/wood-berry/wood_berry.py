"""The Wood–Berry binary distillation column (methanol–water; Wood & Berry, Chem. Eng. Sci. 1973)
as a user's plant class for `apc emulate` / `apc simulate` / `apc excite`
(protocol: plant_emulator/user_plant.py).

Transfer functions, time in minutes, deviation variables:

    XD [mol %] = 12.8 e^-s /(16.7 s + 1) R − 18.9 e^-3s /(21.0 s + 1) S + 3.8 e^-8.1s/(14.9 s + 1) F
    XB [mol %] = 6.6 e^-7s /(10.9 s + 1) R − 19.4 e^-3s /(14.4 s + 1) S + 4.9 e^-3.4s/(13.2 s + 1) F

XD is the top (distillate) composition, XB the bottoms composition.

R reflux and S steam [lb/min] are manipulated; F, the feed flow [lb/min], is a disturbance, which a
flow meter reads (`feed_flow`, an extra measurement: a model may take it as a measured disturbance,
docs/your-plant.md). Nominal point R 1.95, S 1.71, F 2.45 lb/min, XD 96.25, XB 0.50 mol %. Sampled at 1 min:
each element is its first-order lag under a zero-order hold, exact at the samples for the whole
dead times of R and S; the feed's dead times (8.1, 3.4 min) are rounded to 8 and 3 samples.
Our choices (not the paper's): the feed wanders as a first-order autoregression (time constant
30 min, stationary std 0.05 lb/min), each analyser adds white noise of std 0.02 mol % and the feed
meter white noise of std 0.005 lb/min (from a generator of its own, so the compositions are those of
the column without the meter, draw for draw).
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

SAMPLE_TIME_S = 60.0
# (gain, time constant min, dead time samples) per output row, columns R, S, F
ELEMENTS = (((12.8, 16.7, 1), (-18.9, 21.0, 3), (3.8, 14.9, 8)),
            ((6.6, 10.9, 7), (-19.4, 14.4, 3), (4.9, 13.2, 3)))
NOMINAL_INPUTS = (1.95, 1.71)
NOMINAL_OUTPUTS = (96.25, 0.50)
FEED_STD, FEED_TAU_MIN, NOISE_STD = 0.05, 30.0, 0.02
NOMINAL_FEED, METER_STD = 2.45, 0.005


class WoodBerryColumn:
    input_names = ("reflux", "steam")
    output_names = ("top_composition", "bottoms_composition")
    sample_time_s = SAMPLE_TIME_S
    nominal_inputs = NOMINAL_INPUTS
    input_ranges: ClassVar[dict[str, tuple[float, float]]] = {"reflux": (0.0, 4.0), "steam": (0.0, 4.0)}
    extra_names = ("feed_flow",)

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)
        t = SAMPLE_TIME_S / 60.0
        self._a = np.array([[math.exp(-t / tau) for _, tau, _ in row] for row in ELEMENTS])
        self._b = np.array([[k * (1 - math.exp(-t / tau)) for k, tau, _ in row] for row in ELEMENTS])
        self._delay = np.array([[d for _, _, d in row] for row in ELEMENTS])
        self._x = np.zeros((2, 3))  # lag state per element
        self._past = np.zeros((int(self._delay.max()) + 1, 3))  # [R, S, F] deviations, newest first
        self._phi = math.exp(-t / FEED_TAU_MIN)
        self._feed = 0.0
        self._meter_rng = np.random.default_rng([seed, 1])
        self._meter = NOMINAL_FEED
        self._y = self.truth()

    def truth(self) -> np.ndarray:
        """Noise-free compositions at the last sample."""
        return np.asarray(NOMINAL_OUTPUTS) + self._x.sum(axis=1)

    def extras(self) -> np.ndarray:
        """The feed meter at the last sample: the feed in force over the next minute."""
        return np.array([self._meter])

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply [R, S] for one minute; return the analysers' [XD, XB] at its end.
        x(k+1) = a x(k) + b v(k − d) per element (zero-order hold, d whole samples)."""
        du = np.asarray(u, dtype=float) - np.asarray(NOMINAL_INPUTS)
        self._past = np.roll(self._past, 1, axis=0)
        self._past[0] = (du[0], du[1], self._feed)  # v(k), newest first: past[d] = v(k − d)
        delayed = self._past[self._delay, np.arange(3)]  # (2, 3): element (i, j) gets v_j(k − d_ij)
        self._x = self._a * self._x + self._b * delayed
        self._feed = self._phi * self._feed + FEED_STD * math.sqrt(1 - self._phi ** 2) * self._rng.standard_normal()
        self._meter = NOMINAL_FEED + self._feed + METER_STD * self._meter_rng.standard_normal()
        return self.truth() + NOISE_STD * self._rng.standard_normal(2)
