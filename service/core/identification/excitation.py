"""Excitation design (PRBS, generalised binary noise, multisine).

Signals are ±amplitude about the operating point, held for multiples of the switching
time. The experiment that applies one to an emulated plant is service.commands.experiment.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

# Feedback taps (1-based) of maximum-length Fibonacci LFSRs, register length → taps.
_TAPS = {3: (3, 2), 4: (4, 3), 5: (5, 3), 6: (6, 5), 7: (7, 6), 8: (8, 6, 5, 4), 9: (9, 5), 10: (10, 7),
         11: (11, 9), 12: (12, 11, 10, 4), 13: (13, 12, 11, 8), 14: (14, 13, 12, 2), 15: (15, 14),
         16: (16, 15, 13, 4), 17: (17, 14), 18: (18, 11), 19: (19, 18, 17, 14), 20: (20, 17)}


class ExcitationSpec(BaseModel):
    """An excitation experiment (pydantic: the `apc identify` options land here)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["prbs", "gbn"] = "gbn"
    samples: int = Field(gt=0, description="length of the recorded experiment, samples")
    amplitude: list[float] = Field(min_length=1, description="± amplitude per input (one value: all)")
    switch_time: int = Field(1, ge=1, description="PRBS clock period / GBN mean switching time, samples")
    warmup: int = Field(0, ge=0, description="samples run at the operating point before recording")
    seed: int = 0


def mls(register: int) -> np.ndarray:
    """One period (2^register − 1) of a maximum-length sequence of ±1."""
    taps = _TAPS[register]
    state = [1] * register
    out = np.empty(2**register - 1)
    for i in range(out.size):
        out[i] = state[-1]
        fb = 0
        for t in taps:
            fb ^= state[t - 1]
        state = [fb, *state[:-1]]
    return 2.0 * out - 1.0


def prbs(samples: int, inputs: int, switch_time: int) -> np.ndarray:
    """PRBS, (samples, inputs): one MLS clocked every `switch_time` samples, shifted by a
    fraction 1/inputs of its period per input so the inputs are uncorrelated."""
    clocks = -(-samples // switch_time)
    register = next(n for n in sorted(_TAPS) if 2**n - 1 >= clocks * inputs or n == max(_TAPS))
    seq = mls(register)
    period = seq.size
    cols = [np.repeat(np.roll(seq, -j * period // inputs), switch_time)[:samples] for j in range(inputs)]
    # A register shorter than the record repeats: tile it.
    return np.column_stack([np.resize(c, samples) for c in cols])


def gbn(samples: int, inputs: int, switch_time: int, rng: np.random.Generator, balanced: bool = False) -> np.ndarray:
    """Generalised binary noise (Tulleken): ±1, switching at each sample with probability
    1/switch_time (mean hold time `switch_time`), inputs independent.

    `balanced`: inverse repeat, the second half the first negated, so each input spends as long at +1 as
    at −1 (to one sample). A record of a few dozen mean holds is otherwise off balance by chance: means
    of ±0.09 of the amplitude with a 30-sample hold over 6000 samples, ±0.15 with 120 over 3600 (seeds
    0–2), which moves the operating point the model is identified about (issue 25: 2.815 against a nominal
    3.0). An inverse-repeat signal also cancels even-order nonlinear distortion in the estimate."""
    if balanced:
        half = gbn(-(-samples // 2), inputs, switch_time, rng)
        return np.concatenate([half, -half])[:samples]
    switches = rng.random((samples, inputs)) < 1.0 / switch_time
    start = np.where(rng.random(inputs) < 0.5, -1.0, 1.0)
    return start * np.cumprod(np.where(switches, -1.0, 1.0), axis=0)


def multisine(samples: int, inputs: int, band: tuple[float, float]) -> np.ndarray:
    """Schroeder-phased multisines, (samples, inputs), peak 1. The harmonics l/samples (cycles per
    sample) within `band` (fractions of the Nyquist frequency 0.5) are dealt out in turn to the
    inputs, so every input has its own frequencies: the inputs are uncorrelated over the record and
    each has a flat spectrum on its lines. Schroeder's phases keep the crest factor low."""
    lo, hi = band
    if not 0 < lo < hi <= 1:
        raise ValueError(f"band: need 0 < low < high ≤ 1 (fractions of Nyquist), got {band}")
    lines = np.arange(1, samples // 2 + 1)
    lines = lines[(lines / samples >= lo / 2) & (lines / samples <= hi / 2)]
    if lines.size < inputs:
        raise ValueError(f"band: {lines.size} frequencies in {band} for {inputs} inputs; widen it or "
                         "record longer")
    t = np.arange(samples)
    out = np.empty((samples, inputs))
    for j in range(inputs):
        own = lines[j::inputs]
        k = np.arange(1, own.size + 1)
        phase = -np.pi * k * (k - 1) / own.size
        x = np.cos(2 * np.pi * np.outer(t, own) / samples + phase).sum(axis=1)
        out[:, j] = x / np.max(np.abs(x))
    return out


def rate_limited(u: np.ndarray, rate: np.ndarray, start: np.ndarray) -> np.ndarray:
    """`u` (samples, inputs) followed from `start` with |Δu| ≤ rate per sample (a slew limiter)."""
    out = np.empty_like(u)
    prev = np.asarray(start, dtype=float)
    for k in range(u.shape[0]):
        prev = prev + np.clip(u[k] - prev, -rate, rate)
        out[k] = prev
    return out


def design(spec: ExcitationSpec, inputs: int) -> np.ndarray:
    """The excitation deviations (samples, inputs), ± amplitude."""
    amp = np.broadcast_to(np.asarray(spec.amplitude, dtype=float), (inputs,))
    if len(spec.amplitude) not in (1, inputs):
        raise ValueError(f"amplitude: {len(spec.amplitude)} values for {inputs} inputs (give 1 or {inputs})")
    if spec.kind == "prbs":
        base = prbs(spec.samples, inputs, spec.switch_time)
    else:
        base = gbn(spec.samples, inputs, spec.switch_time, np.random.default_rng(spec.seed))
    return base * amp


