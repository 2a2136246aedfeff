"""The CSTH's per-sample noise: generated with the published statistics, replayed from the recordings, or off.

Three sources, each held over a 1 s sample, in mA before the tables (CSTH.md): the level
disturbance (white, enters as a volume offset), the temperature noise (AR(1)) and the cold-water
flow disturbance (AR(1)). The recorded .mat sequences give 0.0288 / −0.03, 0.0334 / 0.589 and
0.0851 / 0.971 for std / lag-1 (docs/csth-emulator.md).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Literal

import numpy as np

LEVEL_NOISE_STD_MA = 0.029  # white
TEMPERATURE_NOISE_STD_MA, TEMPERATURE_NOISE_LAG1 = 0.033, 0.59  # AR(1)
CW_DISTURBANCE_STD_MA, CW_DISTURBANCE_LAG1 = 0.085, 0.97  # AR(1)
LEVEL_NOISE_M3_PER_MA = 0.371e-3  # level disturbance (mA) → volume
REPLAY_FILES = {
    "level": "LevelDisturbance",
    "temperature": "TemperatureNoise",
    "cold_water": "CWFlowDisturbance",
}
NoiseMode = Literal["generated", "replayed", "off"]


def find_replay_dir(explicit: str | None = None) -> Path:
    """The folder of the recorded .mat sequences: `explicit`, $APC_CSTH_DATA, or the copy shipped
    with the package (plant_emulator/data/csth-data, the published model's recordings)."""
    candidates = [Path(explicit)] if explicit else []
    if os.environ.get("APC_CSTH_DATA"):
        candidates.append(Path(os.environ["APC_CSTH_DATA"]))
    candidates.append(Path(__file__).resolve().parents[1] / "data" / "csth-data")
    for c in candidates:
        if (c / f"{REPLAY_FILES['level']}.mat").is_file():
            return c
    raise FileNotFoundError(
        "CSTH noise recordings (LevelDisturbance.mat, ...) not found; tried: "
        + ", ".join(map(str, candidates))
    )


def load_recorded_noise(replay_dir: str | None = None) -> dict[str, np.ndarray]:
    """Row 1 (value, mA) of each recorded sequence (2 × 2500; row 0 is time)."""
    from scipy.io import loadmat

    d = find_replay_dir(replay_dir)
    out = {}
    for key, name in REPLAY_FILES.items():
        a = np.asarray(loadmat(str(d / f"{name}.mat"))[name], dtype=float)
        if a.ndim != 2 or a.shape[0] != 2:
            raise ValueError(f"{name}.mat: expected a 2 × N array, got {a.shape}")
        out[key] = a[1].copy()
    return out


class Normals:
    """Standard normal draws from one Generator, fetched in blocks of 1024 (deterministic per Generator)."""

    __slots__ = ("_buf", "_i", "_rng")

    def __init__(self, rng: np.random.Generator):
        self._rng, self._buf, self._i = rng, [], 0

    def __call__(self) -> float:
        if self._i >= len(self._buf):
            self._buf, self._i = self._rng.standard_normal(1024).tolist(), 0
        self._i += 1
        return self._buf[self._i - 1]


class SampleNoise:
    """The noise held over one sample: `level`, `temperature`, `cold_water` (mA).

    Generated: one Generator per source (so one source never shifts another); the temperature
    noise starts stationary, the cold-water disturbance at 0, as recorded. Replayed: sample k is
    row `replay_start + k` of the recordings, wrapping after their 2500 samples.
    """

    __slots__ = ("_g_cw", "_g_t", "_recorded", "_replay_start", "_w_cw", "_w_lvl", "_w_t", "cold_water",
                 "level", "mode", "temperature")

    def __init__(self, mode: NoiseMode, level: np.random.Generator, temperature: np.random.Generator,
                 cold_water: np.random.Generator, replay_dir: str | None = None, replay_start: int = 0):
        self.mode = mode
        self._w_lvl, self._w_t, self._w_cw = Normals(level), Normals(temperature), Normals(cold_water)
        self._recorded = load_recorded_noise(replay_dir) if mode == "replayed" else None
        self._replay_start = replay_start
        self._g_t = TEMPERATURE_NOISE_STD_MA * math.sqrt(1 - TEMPERATURE_NOISE_LAG1**2)
        self._g_cw = CW_DISTURBANCE_STD_MA * math.sqrt(1 - CW_DISTURBANCE_LAG1**2)
        self.level = self.temperature = self.cold_water = 0.0
        if mode == "generated":
            self.temperature = TEMPERATURE_NOISE_STD_MA * self._w_t()
        self._draw(0, first=True)

    def draw(self, k: int) -> None:
        """Move on to the noise of sample k (the one after the sample in force)."""
        self._draw(k, first=False)

    def _draw(self, k: int, first: bool) -> None:
        if self.mode == "off":
            return
        if self.mode == "replayed":
            rec = self._recorded
            i = (self._replay_start + k) % len(rec["level"])
            self.level, self.temperature, self.cold_water = rec["level"][i], rec["temperature"][i], rec["cold_water"][i]
            return
        self.level = LEVEL_NOISE_STD_MA * self._w_lvl()
        if not first:
            self.temperature = TEMPERATURE_NOISE_LAG1 * self.temperature + self._g_t * self._w_t()
            self.cold_water = CW_DISTURBANCE_LAG1 * self.cold_water + self._g_cw * self._w_cw()

    def as_dict(self) -> dict[str, float]:
        return {"level": self.level, "temperature": self.temperature, "cold_water": self.cold_water}
