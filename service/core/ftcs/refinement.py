"""The refinement of an isolation (`FtcsConfig.refine`): the ML estimate of the isolated bias over
the growing window of all innovations since its onset, applied after each further window until it
is precise enough.

Hypothesis h, onset scan s₀, row j = scan − s₀ (the j-th innovation that shows the fault), g(j) its
signature row, w(j) = g(j)ᵀVe⁻¹g(j), C(j) = Σ_{i≤j} w(i). Had nothing of this fault been
compensated, its innovations e⁰ would give the ML estimate over rows 0 … j

    b̂(j) = D(j) / C(j),   D(j) = Σ_{i≤j} g(i)ᵀVe⁻¹e⁰(i),   standard error 1/√C(j)

(innovations white with covariance Ve; 1/√C is then the Cramér–Rao bound, attained). Each of the
fault's compensations is applied as if in force since the onset (state correction with J at the
row's age), so the innovations the FDI sees are e(j) = e⁰(j) − b̃(j) g(j), b̃(j) the fault's
compensation in force at row j, and D is accumulated from them:

    D(j) = D(j−1) + g(j)ᵀVe⁻¹e(j) + b̃(j) w(j)          (O(r) per scan; g, w, C precomputed)

A step is due N rows after the last one (the isolation's is row L−1, L its window's length) and at
the longest refinement's last row (refinement_max_windows · N rows): the compensation becomes
b̂(row). The refinement ends after a step whose standard error is at most refinement_precision of
|b̂|, or at that last row.

Consistency: the rows since the last step must fit the isolated fault alone. Their own estimate
b_w = (D − D_last)/(C − C_last) and the estimate at the last step, D_last/C_last, are independent
under that hypothesis, so (b_w − b_last)² / (1/(C − C_last) + 1/C_last) is χ²₁; beyond the isolation
threshold another fault has most likely begun among them: no step, the refinement ends, and the FDI
finds the new fault from its own onset. (With b̃ = b_last this is d₂² / (c₂ (1 + c₂/c₁)).) When the
FDI confirms another fault while refining, the refinement ends and its compensation returns to
the estimate from the innovations before that fault's onset (`estimate_before`), so that none of the
new fault is folded into this one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from service.core.ftcs.hypotheses import Hypotheses


class RefinementStep(NamedTuple):
    """A compensation the refinement asks for: `estimate` (the fault's whole size, not the increment)
    with its standard error, the state correction's age, and whether the refinement ends with it."""

    estimate: float
    standard_error: float
    age: int
    final: bool


@dataclass
class Refinement:
    """The growing window of hypothesis `hypothesis` since its onset scan `onset`: D(j) for the rows
    from the isolation's last (`first_row`) to the last observed (`row`), the fault's compensation
    in force (`applied`), and the row of the last step (`last_row`)."""

    hypothesis: int
    onset: int
    first_row: int
    row: int
    last_row: int
    applied: float
    d: np.ndarray  # D(first_row + i) at index i, preallocated to the longest refinement

    @classmethod
    def start(cls, hyp: Hypotheses, h: int, onset: int, length: int, d: float, applied: float,
              max_rows: int, precision: float) -> Refinement | None:
        """After an isolation over `length` innovations from `onset` with GLR numerator `d` and the
        compensation `applied`; None when that window is already the longest refinement, or its
        estimate already precise enough."""
        if length >= max_rows or 1 / math.sqrt(hyp.energy_cum[length - 1, h]) <= precision * abs(applied):
            return None
        buf = np.empty(max_rows - length + 1)
        buf[0] = d
        return cls(h, onset, length - 1, length - 1, length - 1, applied, buf)

    def observe(self, hyp: Hypotheses, scan: int, e: np.ndarray) -> None:
        """Add the test innovation e of `scan` (the next row) to D."""
        h, row = self.hypothesis, scan - self.onset
        w = hyp.energy_cum[row, h] - hyp.energy_cum[row - 1, h]
        i = row - self.first_row
        self.d[i] = self.d[i - 1] + float(hyp.weighted[row, :, h] @ e) + self.applied * w
        self.row = row

    def due(self, window: int, max_rows: int) -> bool:
        return self.row - self.last_row >= window or self.row >= max_rows - 1

    def step(self, hyp: Hypotheses, threshold: float, precision: float, max_rows: int) -> RefinementStep | None:
        """The ML estimate over rows 0 … row, or None when the rows since the last step do not fit
        the isolated fault alone (the refinement then ends)."""
        h, c = self.hypothesis, hyp.energy_cum[:, self.hypothesis]
        d_now, d_last = self.d[self.row - self.first_row], self.d[self.last_row - self.first_row]
        c_now, c_last = float(c[self.row]), float(c[self.last_row])
        c_block = c_now - c_last
        if c_block > 0:
            gap = (d_now - d_last) / c_block - d_last / c_last
            if gap * gap / (1 / c_block + 1 / c_last) > threshold:
                return None
        estimate, se = float(d_now / c_now), 1 / math.sqrt(c_now)
        self.last_row = self.row
        final = bool(se <= precision * abs(estimate) or self.row >= max_rows - 1)
        return RefinementStep(estimate, se, self.row + int(hyp.shift[h]), final)

    def estimate_before(self, hyp: Hypotheses, scan: int) -> RefinementStep | None:
        """The estimate from the innovations before `scan` (another fault's onset; no earlier than
        the isolation's window), with the state correction's age at the last observed row; None
        when the compensation in force is from rows before `scan` only (nothing to take back)."""
        h = self.hypothesis
        row = min(max(scan - self.onset - 1, self.first_row), self.row)
        if row >= self.last_row:
            return None
        c = float(hyp.energy_cum[row, h])
        return RefinementStep(float(self.d[row - self.first_row]) / c, 1 / math.sqrt(c),
                              self.row + int(hyp.shift[h]), True)
