"""At or beyond a limit, with hysteresis, over a block of scans at once (no loop over the scans).

A variable enters "at the high limit" when v ≥ high − on·span and leaves it only when v < high − off·span
(off > on), so a value dithering about the limit counts one excursion, not one per scan. The state at each
scan is the later of the last entry and the last exit; `previous` carries the state into the block.
"""

from __future__ import annotations

import numpy as np


def _latest(mask: np.ndarray) -> np.ndarray:
    """Per column, the index of the last True at or before each row (−1: none yet)."""
    idx = np.where(mask, np.arange(mask.shape[0])[:, None], -1)
    return np.maximum.accumulate(idx, axis=0)


def held(enter: np.ndarray, leave: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """The state per row and column (N, v): on after an entry, off after an exit (an entry wins a tie),
    `previous` (v,) before the first of either."""
    on, off = _latest(enter), _latest(leave)
    return np.where((on < 0) & (off < 0), previous[None, :], on >= off)


def at_limits(values: np.ndarray, low: np.ndarray, high: np.ndarray, on: float, off: float,
              previous_low: np.ndarray, previous_high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(at low, at high) per row and column for values (N, v) against the limits in force (N, v) (±inf:
    none); `on`, `off`: the hysteresis as fractions of the span high − low (of the limit itself where the
    other side has none: |limit|, at least 1)."""
    span = np.where(np.isfinite(high - low), high - low, np.maximum(np.abs(np.where(np.isfinite(high), high,
                                                                                       low)), 1.0))
    with np.errstate(invalid="ignore"):
        hi = held(values >= high - on * span, values < high - off * span, previous_high)
        lo = held(values <= low + on * span, values > low + off * span, previous_low)
    return lo & np.isfinite(low), hi & np.isfinite(high)


def entries(state: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """Per column, how many times the state switched on in the block."""
    before = np.vstack([previous[None, :], state[:-1]])
    return (state & ~before).sum(axis=0)
