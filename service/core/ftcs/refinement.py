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
b̂(row) if its standard error is below that of the estimate in force (with the model's bound it always
is; with the sandwich more rows can mean less precision, and the better estimate stays). The
refinement ends after a step whose standard error is at most refinement_precision of |b̂|, or at that
last row.

Consistency: the rows since the last step must fit the isolated fault alone. Their own estimate
b_w = (D − D_last)/(C − C_last) and the estimate at the last step, D_last/C_last, are independent
under that hypothesis, so (b_w − b_last)² / (1/(C − C_last) + 1/C_last) is χ²₁; beyond the isolation
threshold another fault has most likely begun among them: no step, the refinement ends, and the FDI
finds the new fault from its own onset. (With b̃ = b_last this is d₂² / (c₂ (1 + c₂/c₁)).) When the
FDI confirms another fault while refining, the refinement ends and its compensation returns to
the estimate from the innovations before that fault's onset (`estimate_before`), so that none of the
new fault is folded into this one.

Reclassification (a sensor bias that is a load): with the disturbance hypothesis on, the refinement of a
sensor bias also keeps the GLR numerator of the disturbance (innovation shift) on the same channel over
the same rows, D_a(j) = Σ g_a(i)ᵀVe⁻¹e⁰(i), from the innovations it sees as D is:
D_a(j) = D_a(j−1) + g_a(j)ᵀVe⁻¹e(j) + b̃(j) g_a(j)ᵀVe⁻¹g(j). When a step is due and
T_a − T = D_a²/C_a − D²/C exceeds the isolation threshold (2 log LR of the disturbance against the
sensor bias, over every innovation since the onset: a constant sensor bias no longer explains them),
`disturbance_explains` says so and the detector withdraws the compensation.

Standard errors: `se_of(rows)`, the detector's (the model's bound or the sandwich, intervals.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from service.core.ftcs.hypotheses import Hypotheses


class RefinementStep(NamedTuple):
    """A compensation the refinement asks for: `estimate` (the fault's whole size, not the increment)
    with its standard error, the state correction's age, and whether the refinement ends with it;
    `apply` false: the estimate in force stays (the new one is no more precise)."""

    estimate: float
    standard_error: float
    age: int
    final: bool
    apply: bool = True


SeOf = Callable[[int, int], float]  # (hypothesis, rows from the onset) -> standard error


@dataclass
class Refinement:
    """The growing window of hypothesis `hypothesis` since its onset scan `onset`: D(j) for the rows
    from the isolation's last (`first_row`) to the last observed (`row`), the fault's compensation
    in force (`applied`, its standard error `applied_se`, the row it is from `last_row`), the row of the
    last step, applied or not (`checked`); with an `alternative` (the
    disturbance on a sensor's channel) its D_a likewise, and the standard error of the location's
    compensation before the isolation (`prior_se`: what a withdrawal restores)."""

    hypothesis: int
    onset: int
    first_row: int
    row: int
    last_row: int
    applied: float
    d: np.ndarray  # D(first_row + i) at index i, preallocated to the longest refinement
    alternative: int | None = None
    d_alt: float = 0.0
    prior_se: float | None = None
    checked: int = 0  # row of the last step, applied or not
    applied_se: float = np.inf  # standard error of the estimate in force

    @classmethod
    def start(cls, hyp: Hypotheses, h: int, onset: int, length: int, d: np.ndarray, max_rows: int,
              precision: float, standard_error: float, alternative: int | None = None,
              prior_se: float | None = None) -> Refinement | None:
        """After an isolation of h over `length` innovations from `onset` with GLR numerators `d` (every
        hypothesis's) and standard error `standard_error`; None when that window is already the longest
        refinement, or its estimate already precise enough."""
        applied = float(d[h] / hyp.energy_cum[length - 1, h])
        if length >= max_rows or standard_error <= precision * abs(applied):
            return None
        buf = np.empty(max_rows - length + 1)
        buf[0] = d[h]
        d_alt = 0.0 if alternative is None else float(d[alternative])
        return cls(h, onset, length - 1, length - 1, length - 1, applied, buf, alternative, d_alt, prior_se,
                   length - 1, standard_error)

    def observe(self, hyp: Hypotheses, scan: int, e: np.ndarray) -> None:
        """Add the test innovation e of `scan` (the next row) to D (and D_a)."""
        h, row = self.hypothesis, scan - self.onset
        w = hyp.energy_cum[row, h] - hyp.energy_cum[row - 1, h]
        i = row - self.first_row
        self.d[i] = self.d[i - 1] + float(hyp.weighted[row, :, h] @ e) + self.applied * w
        a = self.alternative
        if a is not None:
            wa = hyp.weighted[row, :, a]
            self.d_alt += float(wa @ e) + self.applied * float(wa @ hyp.signature[row, :, h])
        self.row = row

    def disturbance_explains(self, hyp: Hypotheses, threshold: float) -> dict[int, float] | None:
        """{hypothesis: T, alternative: T} over rows 0 … row when the alternative beats the refined
        sensor bias by `threshold`; None otherwise (or without an alternative)."""
        a = self.alternative
        if a is None:
            return None
        d_now = self.d[self.row - self.first_row]
        t_h = d_now * d_now / hyp.energy_cum[self.row, self.hypothesis]
        t_a = self.d_alt * self.d_alt / hyp.energy_cum[self.row, a]
        return {self.hypothesis: float(t_h), a: float(t_a)} if t_a - t_h > threshold else None

    def alternative_estimate(self, hyp: Hypotheses) -> float:
        """The alternative's ML estimate over rows 0 … row (the disturbance's size)."""
        assert self.alternative is not None
        return self.d_alt / float(hyp.energy_cum[self.row, self.alternative])

    def due(self, window: int, max_rows: int) -> bool:
        return self.row - self.checked >= window or self.row >= max_rows - 1

    def step(self, hyp: Hypotheses, threshold: float, precision: float, max_rows: int,
             se_of: SeOf) -> RefinementStep | None:
        """The ML estimate over rows 0 … row, or None when the rows since the last step do not fit
        the isolated fault alone (the refinement then ends). Not applied when its standard error is
        not below that of the estimate in force: against the real plant more rows need not mean more
        precision (the CSTH temperature sensor's tail rows carry the innovations' slow excess,
        docs/ftcs.md), and the better estimate stays."""
        h, c = self.hypothesis, hyp.energy_cum[:, self.hypothesis]
        d_now, d_last = self.d[self.row - self.first_row], self.d[self.last_row - self.first_row]
        c_now, c_last = float(c[self.row]), float(c[self.last_row])
        c_block = c_now - c_last
        if c_block > 0:
            gap = (d_now - d_last) / c_block - d_last / c_last
            if gap * gap / (1 / c_block + 1 / c_last) > threshold:
                return None
        estimate, se = float(d_now / c_now), se_of(h, self.row + 1)
        self.checked = self.row
        final = bool(se <= precision * abs(estimate) or self.row >= max_rows - 1)
        age = self.row + int(hyp.shift[h])
        if se >= self.applied_se:
            return RefinementStep(self.applied, self.applied_se, age, final, apply=False)
        self.last_row, self.applied_se = self.row, se
        return RefinementStep(estimate, se, age, final)

    def estimate_before(self, hyp: Hypotheses, scan: int, se_of: SeOf) -> RefinementStep | None:
        """The estimate from the innovations before `scan` (another fault's onset; no earlier than
        the isolation's window), with the state correction's age at the last observed row; None
        when the compensation in force is from rows before `scan` only (nothing to take back)."""
        h = self.hypothesis
        row = min(max(scan - self.onset - 1, self.first_row), self.row)
        if row >= self.last_row:
            return None
        c = float(hyp.energy_cum[row, h])
        return RefinementStep(float(self.d[row - self.first_row]) / c, se_of(h, row + 1),
                              self.row + int(hyp.shift[h]), True)
