"""The Shell control problem (heavy oil fractionator, 3 × 3 subset) as a sampled plant.

Owns the continuous-time tables of the problem (gains, dead times, time constants,
gain uncertainty and the five prototype cases, time in minutes), their exact
zero-order-hold discretisation with fractional dead times, the stochastic
disturbance and measurement-noise design, and `ScpPlant`, which implements the
`Plant` protocol of `plant_emulator.base`. All values are deviation variables
(nominal 0). Deterministic: randomness comes only from the seed handed in.

Discretisation of g = K e^(−θs)/(τs + 1) with the input held over each sample
period T and θ = (d + f) T, d whole, 0 ≤ f < 1 (a = e^(−T/τ)):

    x(k+1) = a x(k) + b1 u(k − d) + b2 u(k − d − 1)
    b1 = K (1 − e^(−(1−f)T/τ)),  b2 = K (e^(−(1−f)T/τ) − a)

which is exact at the sample instants (b2 = 0 when the dead time is a whole number
of samples). The delayed inputs are kept in a shift register per input channel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.linalg import solve_discrete_lyapunov

from plant_emulator.base import PlantSpec, Signal

INPUT_NAMES = ("top_draw", "side_draw", "bottoms_reflux_duty")
OUTPUT_NAMES = ("top_end_point", "side_end_point", "bottoms_reflux_temp")
DISTURBANCE_NAMES = ("intermediate_reflux_duty", "upper_reflux_duty")
MEASURED_DISTURBANCE = DISTURBANCE_NAMES[0]  # d1, published as a measurement too

# Columns: u1 u2 u3 d1 d2; rows y1 y2 y3 (SCP.md). Minutes.
NOMINAL_GAIN = np.array(
    [
        [4.05, 1.77, 5.88, 1.20, 1.44],
        [5.39, 5.72, 6.90, 1.52, 1.83],
        [4.38, 4.42, 7.20, 1.14, 1.26],
    ]
)
DEAD_TIME_MIN = np.array(
    [
        [27.0, 28.0, 27.0, 27.0, 27.0],
        [18.0, 14.0, 15.0, 15.0, 15.0],
        [20.0, 22.0, 0.0, 0.0, 0.0],
    ]
)
TIME_CONSTANT_MIN = np.array(
    [
        [50.0, 60.0, 50.0, 45.0, 40.0],
        [50.0, 60.0, 40.0, 25.0, 20.0],
        [33.0, 44.0, 19.0, 27.0, 32.0],
    ]
)
# K_true = K + δ ε_j, one ε per column.
GAIN_UNCERTAINTY = np.array(
    [
        [2.11, 0.39, 0.59, 0.12, 0.16],
        [3.29, 0.57, 0.89, 0.13, 0.13],
        [3.11, 0.73, 1.33, 0.18, 0.18],
    ]
)
CASE_EPSILON: dict[int, tuple[float, ...]] = {
    1: (0, 0, 0, 0, 0),
    2: (-1, -1, -1, 1, 1),
    3: (1, -1, 1, 1, 1),
    4: (1, 1, 1, 1, 1),
    5: (-1, 1, 0, 0, 0),
}
# Signs of the d1, d2 steps of each case; the seed scales the steps to 0.425 (see scenarios/).
CASE_DISTURBANCE_SIGN: dict[int, tuple[int, int]] = {
    1: (1, 1),
    2: (-1, -1),
    3: (-1, -1),
    4: (1, -1),
    5: (-1, -1),
}

DEFAULT_SAMPLE_TIME_MIN = 4.0

# Stochastic part of d1, d2: a sampled Ornstein-Uhlenbeck process (first-order AR), stationary
# std 0.02 and time constant 40 min: 3.75 σ fits in the 0.075 left between the 0.425 steps and
# |d| ≤ 0.5. White measurement noise makes up the rest of the open-loop output std targets.
DISTURBANCE_STD = 0.02
DISTURBANCE_TIME_CONSTANT_MIN = 40.0
OPEN_LOOP_OUTPUT_STD = np.array([0.029, 0.042, 0.028])


@dataclass(frozen=True)
class DiscreteFopdt:
    """Elementwise ZOH discretisation: x(k+1) = a x + b1 u(k − delay) + b2 u(k − delay − 1)."""

    a: np.ndarray
    b1: np.ndarray
    b2: np.ndarray
    delay: np.ndarray  # whole samples (int)


def discretise_fopdt(
    gain: np.ndarray, dead_time: np.ndarray, time_constant: np.ndarray, sample_time: float
) -> DiscreteFopdt:
    """Exact ZOH discretisation of first-order-plus-dead-time elements (same time unit throughout)."""
    gain, dead_time, time_constant = (np.asarray(v, dtype=float) for v in (gain, dead_time, time_constant))
    if sample_time <= 0 or np.any(time_constant <= 0) or np.any(dead_time < 0):
        raise ValueError("need sample_time > 0, time constants > 0 and dead times ≥ 0")
    ratio = dead_time / sample_time
    # The tolerance keeps 27/4.5 = 6 a whole number of samples despite rounding.
    delay = np.floor(ratio + 1e-9)
    frac = np.clip(ratio - delay, 0.0, None)
    a = np.exp(-sample_time / time_constant)
    e = np.exp(-(1.0 - frac) * sample_time / time_constant)
    return DiscreteFopdt(a=a, b1=gain * (1.0 - e), b2=gain * (e - a), delay=delay.astype(int))


class FopdtBank:
    """A matrix of discretised FOPDT elements as a state-space: one lag state per element
    plus a shift register of past inputs per input channel. y(k) is the sum over the row."""

    def __init__(self, disc: DiscreteFopdt) -> None:
        self._disc = disc
        rows, cols = disc.a.shape
        self._x = np.zeros((rows, cols))
        # hist[j, m] = u_j(k − m) once u(k) is pushed; two more than the longest delay.
        self._hist = np.zeros((cols, int(disc.delay.max()) + 2))
        self._cols = np.arange(cols)[None, :]

    def output(self) -> np.ndarray:
        return self._x.sum(axis=1)

    def step(self, v: np.ndarray) -> None:
        self._hist[:, 1:] = self._hist[:, :-1]
        self._hist[:, 0] = v
        d = self._disc
        self._x = (
            d.a * self._x
            + d.b1 * self._hist[self._cols, d.delay]
            + d.b2 * self._hist[self._cols, d.delay + 1]
        )


def true_gain(case: int) -> np.ndarray:
    """K + δ ε of a prototype case (3 × 5, columns u1 u2 u3 d1 d2)."""
    return NOMINAL_GAIN + GAIN_UNCERTAINTY * np.array(CASE_EPSILON[case], dtype=float)


def disturbance_output_std(sample_time_min: float) -> np.ndarray:
    """Stationary open-loop std of each output due to the stochastic d1, d2 alone (nominal gains).

    Per element, the state [d(k), d(k−1), x(k)] of the AR(1) disturbance feeding the discretised
    lag (dead time does not change a stationary variance) gives a discrete Lyapunov equation.
    """
    disc = discretise_fopdt(NOMINAL_GAIN, DEAD_TIME_MIN, TIME_CONSTANT_MIN, sample_time_min)
    phi = np.exp(-sample_time_min / DISTURBANCE_TIME_CONSTANT_MIN)
    drive = DISTURBANCE_STD * np.sqrt(1.0 - phi**2)
    var = np.zeros(len(OUTPUT_NAMES))
    for i in range(len(OUTPUT_NAMES)):
        for j in range(len(INPUT_NAMES), NOMINAL_GAIN.shape[1]):
            a_mat = np.array([[phi, 0.0, 0.0], [1.0, 0.0, 0.0], [disc.b1[i, j], disc.b2[i, j], disc.a[i, j]]])
            q = np.diag([drive**2, 0.0, 0.0])
            var[i] += solve_discrete_lyapunov(a_mat, q)[2, 2]
    return np.sqrt(var)


def measurement_noise_std(sample_time_min: float) -> np.ndarray:
    """White measurement-noise std that brings the open-loop output std to OPEN_LOOP_OUTPUT_STD."""
    rest = OPEN_LOOP_OUTPUT_STD**2 - disturbance_output_std(sample_time_min) ** 2
    if np.any(rest < 0):
        raise ValueError(
            f"sample_time_min={sample_time_min}: the disturbance alone exceeds the output std targets"
        )
    return np.sqrt(rest)


def scp_spec(sample_time_min: float = DEFAULT_SAMPLE_TIME_MIN) -> PlantSpec:
    """Signals of the SCP. Inputs ±0.5 (the problem's constraints); output and disturbance
    ranges are nominal spans of the scaled variables (the problem defines no transmitters). The
    intermediate reflux duty d1 is also a measurement (the problem statement treats it as measured):
    a feedforward model can use it, the others ignore it."""

    def sig(name: str, span: float) -> Signal:
        return Signal(name=name, unit="", low=-span, high=span, nominal=0.0)

    return PlantSpec(
        kind="scp",
        sample_time_s=60.0 * sample_time_min,
        inputs=tuple(sig(n, 0.5) for n in INPUT_NAMES),
        outputs=tuple(sig(n, 1.0) for n in OUTPUT_NAMES),
        extras=(sig(MEASURED_DISTURBANCE, 0.5),),
        disturbances=tuple(sig(n, 0.5) for n in DISTURBANCE_NAMES),
    )


class ScpConfig(BaseModel):
    """Options of the SCP plant (the scenario's `[plant]` keys of the same names)."""

    model_config = ConfigDict(extra="forbid")

    case: int = Field(1, ge=1, le=5)
    sample_time_min: float = Field(DEFAULT_SAMPLE_TIME_MIN, gt=0)
    noise: Literal["generated", "off"] = "generated"


class ScpPlant:
    """The SCP plant: FOPDT matrix with the case's true gains, stochastic d1, d2 and white
    measurement noise; starts at the nominal steady state (all deviations 0)."""

    def __init__(self, config: ScpConfig | None = None, seed: int = 0) -> None:
        self.config = config or ScpConfig()
        t = self.config.sample_time_min
        self.spec = scp_spec(t)
        self.gain = true_gain(self.config.case)
        self._bank = FopdtBank(discretise_fopdt(self.gain, DEAD_TIME_MIN, TIME_CONSTANT_MIN, t))
        # Separate streams: the disturbance and noise realisations do not depend on the inputs.
        dist_seq, noise_seq = np.random.SeedSequence(seed).spawn(2)
        self._dist_rng = np.random.default_rng(dist_seq)
        self._noise_rng = np.random.default_rng(noise_seq)
        self._phi = np.exp(-t / DISTURBANCE_TIME_CONSTANT_MIN)
        on = self.config.noise == "generated"
        self._drive = DISTURBANCE_STD * np.sqrt(1.0 - self._phi**2) if on else 0.0
        self._noise_std = measurement_noise_std(t) if on else np.zeros(len(OUTPUT_NAMES))
        n_d = len(DISTURBANCE_NAMES)
        self._d_stoch = np.zeros(n_d)
        self._d_last = np.zeros(n_d)
        self._d_offset = np.zeros(n_d)  # a scenario's offset of the last step (its steps: d_offset)
        self._noise = self._draw_noise()

    def _draw_noise(self) -> np.ndarray:
        return self._noise_std * self._noise_rng.standard_normal(len(OUTPUT_NAMES))

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (with noise), then d1 as measured now: its stochastic part for the coming step and the
        scenario's offset of the last one (a step in d1 shows one sample after it began to act)."""
        y = self._bank.output()
        d1 = self._d_stoch[0] + self._d_offset[0]
        return np.append(y + self._noise, d1), np.append(y, d1)

    def step(self, u: np.ndarray, d_offset: np.ndarray) -> None:
        self._d_offset = np.asarray(d_offset, dtype=float)
        d = self._d_stoch + self._d_offset
        self._bank.step(np.concatenate([np.asarray(u, dtype=float), d]))
        self._d_last = d
        self._d_stoch = self._phi * self._d_stoch + self._drive * self._dist_rng.standard_normal(len(d))
        self._noise = self._draw_noise()

    def disturbances(self) -> np.ndarray:
        return self._d_last.copy()
