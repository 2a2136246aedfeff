"""The hypotheses the FDI tests, with their signatures aligned to a fault's onset, and the window
geometry they are precomputed for (how far back an isolation window may reach).

`Hypotheses.statistic` gives the GLR numerator d and energy c of every hypothesis over a window
of innovations whose first is the onset's (METHOD.md §4.3): T = d²/c, b̂ = d/c.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from service.core.ftcs.config import FtcsConfig
from service.core.ftcs.locations import FaultType, Location
from service.core.ftcs.signatures import FIRST_VISIBLE_AGE

# How many windows before the confirmed one the onset of a fault may be placed in: a fault that
# starts inside a window opened by a false alarm often fails that window's test and the next.
LOOKBACK_WINDOWS = 2

# A hypothesis whose signature has less energy than this over the window cannot be estimated.
MIN_SIGNATURE_ENERGY = 1e-12


def history_length(window: int) -> int:
    """Innovations the FDI keeps: the confirmed window (N+1) and LOOKBACK_WINDOWS windows before it."""
    return (LOOKBACK_WINDOWS + 1) * window + 1


def signature_horizon(window: int, refinement_max_windows: int = 0) -> int:
    """Largest age k − t a signature is needed for: the longest isolation window (history_length)
    and a window (N+1) after it, or the longest refinement (refinement_max_windows · N innovations
    from the onset) if longer, and one sample for the actuator alignment."""
    return max(history_length(window) + window, refinement_max_windows * window) + 1


def config_signature_horizon(config: FtcsConfig) -> int:
    """signature_horizon for `config` (its window and, with refinement on, its longest refinement)."""
    return signature_horizon(config.window, config.refinement_max_windows if config.refine else 0)


@dataclass(frozen=True)
class Hypotheses:
    """Enabled hypotheses, with signatures aligned to the first innovation that shows the fault:
    row j is the signature of the j-th innovation from the onset (G(j), actuator G(j+1))."""

    locations: tuple[Location, ...]
    index: np.ndarray  # component of e_f
    shift: np.ndarray  # 1 for actuators (G_u(0) = 0), else 0: age of row j is j + shift
    signature: np.ndarray  # (signature_horizon, r, H): g_h(j + shift)
    weighted: np.ndarray  # (signature_horizon, r, H): Ve⁻¹ g_h(j + shift)
    energy_cum: np.ndarray  # (signature_horizon, H): c_h = Σ g_hᵀ Ve⁻¹ g_h over rows 0…j

    def statistic(self, window: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """d_h = Σ_j g_hᵀ Ve⁻¹ e(j) and c_h for a window whose first innovation is the onset's."""
        n = window.shape[0]
        return np.einsum("jah,ja->h", self.weighted[:n], window), self.energy_cum[n - 1]

    def max_statistic_after_alarm(self, window: np.ndarray) -> float:
        """max_h T_h over the N innovations after an alarm's (rows 1…N): the alarm's own innovation
        exceeded the FDT threshold by selection and would bias T upward."""
        n = window.shape[0]
        d = np.einsum("jah,ja->h", self.weighted[1 : n + 1], window)
        energy = np.maximum(self.energy_cum[n] - self.energy_cum[0], MIN_SIGNATURE_ENERGY)
        return float(np.max(d * d / energy))

    def onset_scores(self, history: np.ndarray, alarm: int, first: int, last: int) -> np.ndarray:
        """max_h T_h of the window history[alarm + o:] for each onset offset o = first … last from the
        alarm's innovation history[alarm] (all at once: the windows are one sliding view)."""
        start = alarm + first
        length = history.shape[0] - start  # the window of the first onset; later ones are shorter
        padded = np.zeros((length + last - first, history.shape[1]))
        padded[:length] = history[start:]
        view = sliding_window_view(padded, length, axis=0)  # (onsets, r, length): zeros past the end
        d = np.einsum("oaj,jah->oh", view, self.weighted[:length])
        rows = length - np.arange(last - first + 1)
        return np.max(d * d / self.energy_cum[rows - 1], axis=1)

    def best_onset(self, history: np.ndarray, alarm: int, first: int, last: int, margin: float) -> int:
        """The onset offset o ∈ [first, last] from the alarm's innovation history[alarm] whose window
        history[alarm + o:] has the largest max_h T_h, when it beats the alarm's (o = 0) by `margin`;
        0 otherwise (GLR maximised over the onset as well as the hypothesis, Willsky–Jones)."""
        best = self.onset_scores(history, alarm, first, last)
        o = int(np.argmax(best)) + first
        return o if best[o - first] - best[-first] > margin else 0

    def find(self, kind: FaultType, index: int) -> int | None:
        """The hypothesis of `kind` at component `index`, if enabled."""
        for h, loc in enumerate(self.locations):
            if loc.type == kind and self.index[h] == index:
                return h
        return None


def build_hypotheses(
    config: FtcsConfig, names: Mapping[FaultType, Sequence[str]],
    signature: Mapping[FaultType, tuple[np.ndarray, np.ndarray]], ve_inv: np.ndarray,
) -> Hypotheses:
    """The hypotheses `config` enables on a model whose locations are `names` (per kind), from the
    model predictor's `signature` (G, J per kind, horizon ≥ config_signature_horizon + 1) and Ve⁻¹."""
    N = config.window
    all_locs = [Location(type=t, signal=s) for t in ("sensor", "actuator") for s in names[t]]
    if config.disturbance_hypothesis:
        all_locs += [Location(type="disturbance", signal=s) for s in names["disturbance"]]
    by_key = {loc.key: loc for loc in all_locs}
    if config.enabled is None:
        locs = all_locs
    else:
        for key in config.enabled:
            if key not in by_key:
                hint = " (set disturbance_hypothesis)" if key.startswith("disturbance:") else ""
                raise ValueError(f"enabled: {key!r} is not a location of this model{hint}")
        locs = [by_key[key] for key in config.enabled]
        if config.disturbance_hypothesis and locs and not any(loc.type == "disturbance" for loc in locs):
            # A list of instruments with the hypothesis switched on: the hypothesis means every
            # innovation channel (a list that names none would have left it without effect).
            locs += [loc for loc in all_locs if loc.type == "disturbance"]
    rows = config_signature_horizon(config)  # ages shift … shift + rows − 1
    cols, index, shift = [], [], []
    for loc in locs:
        i = names[loc.type].index(loc.signal)
        s = FIRST_VISIBLE_AGE[loc.type]
        cols.append(signature[loc.type][0][s : s + rows, :, i])
        index.append(i)
        shift.append(s)
    r = ve_inv.shape[0]
    g = np.stack(cols, axis=2) if cols else np.zeros((rows, r, 0))
    weighted = np.einsum("ab,jbh->jah", ve_inv, g)
    energy_cum = np.cumsum(np.einsum("jah,jah->jh", g, weighted), axis=0)
    for loc, c in zip(locs, energy_cum[N], strict=True):
        if c < MIN_SIGNATURE_ENERGY:
            raise ValueError(f"enabled: {loc.key} has no signature over the window (c = {c:.3g}); "
                             "disable it")
    return Hypotheses(tuple(locs), np.array(index, dtype=int), np.array(shift, dtype=int),
                      g, weighted, energy_cum)
