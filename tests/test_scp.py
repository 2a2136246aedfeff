"""The SCP plant against the continuous-time problem: step responses, gains per case, noise std."""

from __future__ import annotations

import numpy as np
import pytest

from plant_emulator.scp import (
    DEAD_TIME_MIN,
    NOMINAL_GAIN,
    OPEN_LOOP_OUTPUT_STD,
    TIME_CONSTANT_MIN,
    ScpConfig,
    ScpPlant,
    disturbance_output_std,
)


def fopdt_step(k: float, theta: float, tau: float, t: np.ndarray) -> np.ndarray:
    return np.where(t > theta, k * (1.0 - np.exp(-(t - theta) / tau)), 0.0)


def unit_step_response(plant: ScpPlant, column: int, n: int) -> np.ndarray:
    """Noise-free outputs y(0 … n−1) for a unit step at t = 0 in input/disturbance `column`."""
    u, d = np.zeros(3), np.zeros(2)
    if column < 3:
        u[column] = 1.0
    else:
        d[column - 3] = 1.0
    ys = []
    for _ in range(n):
        ys.append(plant.measure()[1][:3])  # the outputs (d1, measured, follows)
        plant.step(u, d)
    return np.array(ys)


# 4 min (fractional dead times 27/4, 18/4, 14/4, 15/4, 22/4), 2.5 min (all but 20 fractional)
# and 1 min (whole samples only).
@pytest.mark.parametrize("sample_time_min", [4.0, 2.5, 1.0])
def test_step_response_matches_continuous_fopdt(sample_time_min: float) -> None:
    n = int(300 / sample_time_min)
    t = np.arange(n) * sample_time_min
    for col in range(5):
        plant = ScpPlant(ScpConfig(sample_time_min=sample_time_min, noise="off"))
        y = unit_step_response(plant, col, n)
        for row in range(3):
            expected = fopdt_step(
                NOMINAL_GAIN[row, col], DEAD_TIME_MIN[row, col], TIME_CONSTANT_MIN[row, col], t
            )
            np.testing.assert_allclose(y[:, row], expected, atol=1e-12, err_msg=f"y{row + 1}/col{col + 1}")


def test_superposition_of_input_and_disturbance_columns() -> None:
    # A step in every column at once is the sum of the single-column responses (linear plant).
    n = 80
    t = np.arange(n) * 4.0
    plant = ScpPlant(ScpConfig(noise="off"))
    ys = []
    for _ in range(n):
        ys.append(plant.measure()[1][:3])  # the outputs (d1, measured, follows)
        plant.step(np.full(3, 0.1), np.full(2, -0.2))
    scale = np.array([0.1, 0.1, 0.1, -0.2, -0.2])
    expected = sum(
        scale[c]
        * fopdt_step(
            NOMINAL_GAIN[:, c, None], DEAD_TIME_MIN[:, c, None], TIME_CONSTANT_MIN[:, c, None], t[None, :]
        )
        for c in range(5)
    )
    np.testing.assert_allclose(np.array(ys), expected.T, atol=1e-12)


# Gains of SCP.md's Table with the case's ε typed out by hand: (y1/u1, y2/u2, y3/u3, y1/d1, y3/d2).
@pytest.mark.parametrize(
    ("case", "expected"),
    [
        (1, (4.05, 5.72, 7.20, 1.20, 1.26)),
        (2, (4.05 - 2.11, 5.72 - 0.57, 7.20 - 1.33, 1.20 + 0.12, 1.26 + 0.18)),
        (3, (4.05 + 2.11, 5.72 - 0.57, 7.20 + 1.33, 1.20 + 0.12, 1.26 + 0.18)),
        (4, (4.05 + 2.11, 5.72 + 0.57, 7.20 + 1.33, 1.20 + 0.12, 1.26 + 0.18)),
        (5, (4.05 - 2.11, 5.72 + 0.57, 7.20, 1.20, 1.26)),
    ],
)
def test_case_gain_uncertainty_in_steady_state(case: int, expected: tuple[float, ...]) -> None:
    pairs = [(0, 0), (1, 1), (2, 2), (0, 3), (2, 4)]
    n = 400  # 1600 min: > 25 time constants after the longest dead time
    for (row, col), k in zip(pairs, expected, strict=True):
        plant = ScpPlant(ScpConfig(case=case, noise="off"))
        y = unit_step_response(plant, col, n)
        assert y[-1, row] == pytest.approx(k, rel=1e-9), (case, row, col)


@pytest.fixture(scope="module")
def open_loop() -> tuple[np.ndarray, np.ndarray]:
    """(measured, true) outputs of one open-loop run, inputs at 0: 40 000 samples (about 1300
    correlation times of the slowest part), the first 200 dropped."""
    plant = ScpPlant(ScpConfig(), seed=11)
    n, burn = 40_000, 200
    measured, true = np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        (measured[k], true[k]) = (v[:3] for v in plant.measure())
        plant.step(np.zeros(3), np.zeros(2))
    return measured[burn:], true[burn:]


def test_open_loop_std_near_targets(open_loop) -> None:
    np.testing.assert_allclose(open_loop[0].std(axis=0), OPEN_LOOP_OUTPUT_STD, rtol=0.08)


def test_disturbance_share_of_std_by_simulation(open_loop) -> None:
    # The Lyapunov calculation of the disturbance-only std against a long simulation without
    # measurement noise: the true outputs carry only the disturbance part.
    np.testing.assert_allclose(open_loop[1].std(axis=0), disturbance_output_std(4.0), rtol=0.1)


def test_same_seed_same_realisation_and_noise_off_is_deterministic() -> None:
    a, b, c = ScpPlant(seed=5), ScpPlant(seed=5), ScpPlant(seed=6)
    for _ in range(30):
        for p in (a, b, c):
            p.step(np.array([0.1, 0.0, -0.1]), np.zeros(2))
    assert np.array_equal(a.measure()[0], b.measure()[0])
    assert not np.array_equal(a.measure()[0], c.measure()[0])
    quiet = ScpPlant(ScpConfig(noise="off"), seed=5)
    quiet.step(np.zeros(3), np.zeros(2))
    assert np.array_equal(quiet.measure()[0], np.zeros(4))
    assert np.array_equal(quiet.disturbances(), np.zeros(2))
