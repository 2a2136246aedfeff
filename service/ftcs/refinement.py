"""The refinement of an isolation (`FtcsConfig.refine`): one more window of the isolated
hypothesis, combined with the isolation's window into the ML estimate over both.

After accommodation with b̂₁ the innovations carry the residual b − b̂₁, which has acted since the
onset: over the next window its signature is the tail g(L+j), L the isolation window's length.
The ML estimate over both windows is b̂₁ + c₂ r̂ / (c₁ + c₂), r̂ = d₂ / c₂ the tail window's
estimate of the residual, so the increment is d₂ / (c₁ + c₂).

The refinement is skipped when the tail window does not fit the isolated fault alone: under it
d₂ ~ N(c₂ r, c₂) with r ~ N(0, 1/c₁), so d₂² / (c₂ (1 + c₂/c₁)) is χ²₁; beyond the isolation
threshold another fault has most likely begun in the window, and folding it into this estimate
would mis-size both (the FDI finds the new one from its own onset).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from service.ftcs.hypotheses import MIN_SIGNATURE_ENERGY, Hypotheses


class Refinement(NamedTuple):
    """The window watched after an isolation: hypothesis `hypothesis` (its index in the enabled
    hypotheses), whose window began at scan `start` with signature row `first_row` (the isolation
    window's length L), and d = Σ g(L + j)ᵀ Ve⁻¹ e(j) over the window so far."""

    hypothesis: int
    start: int
    first_row: int
    d: float

    def observe(self, hyp: Hypotheses, scan: int, e: np.ndarray) -> Refinement:
        """With the test innovation e of `scan` added to d."""
        row = self.first_row + scan - self.start
        return self._replace(d=self.d + float(np.einsum("a,a->", hyp.weighted[row, :, self.hypothesis], e)))

    def increment(self, hyp: Hypotheses, window: int, threshold: float) -> float | None:
        """d₂ / (c₁ + c₂) at the end of the window (N+1 innovations), or None when the window
        does not fit the isolated fault alone (beyond `threshold`) or carries no signature."""
        h, first = self.hypothesis, self.first_row
        c1 = float(hyp.energy_cum[first - 1, h])
        c2 = float(hyp.energy_cum[first + window, h]) - c1
        if c2 < MIN_SIGNATURE_ENERGY or self.d * self.d / (c2 * (1 + c2 / c1)) > threshold:
            return None
        return self.d / (c1 + c2)  # = c₂ r̂ / (c₁ + c₂)

    def age(self, hyp: Hypotheses, window: int) -> int:
        """Age of the state correction at the end of the window (+1 for an actuator)."""
        return self.first_row + window + int(hyp.shift[self.hypothesis])
