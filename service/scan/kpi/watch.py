"""The model-quality watch: which input–output pairs the model no longer predicts, from the closed loop.

Every `every` samples it takes the last `window` rows of the scan record (the watched predictor's
innovations, the true inputs, the setpoints), computes each pair's innovation signature
(service.core.monitoring.mismatch) and estimates the gain errors δ̂ of three families of hypotheses: each
pair, each input's pairs together (a valve), each output's together (a transmitter). A hypothesis is
degraded when |δ̂| − z·sd > tolerance (z: Bonferroni over the hypotheses at `alpha`); `confirm`
evaluations in a row that name degraded pairs raise a `model_quality` event naming them (and the alarm of
that name); `confirm` in a row that name none, on data that informs the alarmed pairs' tests and puts each of
their estimates back within the tolerance (w·|δ̂| ≤ tolerance), a `model_quality_restored`.

Why instrumental variables. In closed loop the inputs answer the disturbances: a controller rejecting a
load moves its inputs against it, so a regression of the innovations on the inputs' signatures reads
"the plant responds less than the model" whenever a disturbance the model's noise does not describe is
rejected (tests/model_quality_confounding.py; docs/kpi.md gives what it measures on today's models).
So the instruments are the signatures of what the operator asked for, not of what the controller did:
the steady-state inputs G(1)⁺ (r − y0) that would put the outputs at their setpoints, lagged to the loop's
pace. They move only with the setpoints, which no disturbance moves, so the estimate is unbiased whatever
the disturbances; in manual the operator's outputs are their own instruments. The price is that the
watch learns only from operator moves (setpoints in auto, outputs in manual), and says so ("watching")
while there are none. Left out as well, for `settle` samples after each: a fault the FTCS
confirmed (from its onset), a compensation reset, a fallback, a guard trip, a gap in the samples.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from scipy.signal import lfilter
from scipy.special import stdtrit

from apc_common.model import InnovationsModel, spectral_radius
from service.config.sections import ModelQualitySection
from service.core.monitoring.mismatch import (
    BlockSums,
    Signatures,
    Verdict,
    family_sums,
    hypotheses,
    judge,
    pair_impulse_responses,
    pair_list,
    pair_weights,
)
from service.core.monitoring.whiteness import BOUND_99, cross_correlation, ljung_box
from service.scan.events import ModelQuality, ModelQualityRestored, PairError
from service.scan.kpi.layout import Row
from service.scan.kpi.status import GainQuality, ModelQualityStatus, PairQuality

GAP_ROWS = 3  # a gap longer than this (a fallback, a silence) is followed by `settle` samples left out


def settling_samples(model: InnovationsModel) -> int:
    """Samples for the model's slowest mode to decay to 5 %."""
    rho = spectral_radius(model.phi)
    return max(1, math.ceil(math.log(0.05) / math.log(rho))) if 0 < rho < 1 else 1


def _invalid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of invalid rows."""
    edges = np.flatnonzero(np.diff(np.concatenate([[True], valid, [True]]).astype(int)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


class ModelQualityWatch:
    def __init__(self, section: ModelQualitySection, model: InnovationsModel, phi_a: np.ndarray, k_a: np.ndarray,
                 c_a: np.ndarray, ve_a: np.ndarray, start_row: int = 0) -> None:
        self.section, self.model = section, model
        self.pairs = pair_list(model)
        self.inputs = np.array([j for _, j in self.pairs])
        self.h = pair_impulse_responses(model, phi_a, k_a, c_a)
        self.signatures = Signatures(self.h, self.inputs)
        self.weights = pair_weights(model, self.pairs)
        self.weight = np.linalg.inv(ve_a)
        settling = settling_samples(model)
        self.block = section.block_scans or settling
        self.settle = 2 * settling if section.settle_scans is None else section.settle_scans
        self.history = self.block + self.h.shape[0]  # a block and the signatures' warm-up before it
        # The instruments' input: the steady-state inputs that would put the outputs at their setpoints,
        # G(1)⁺ (r − y0), lagged to the loop's pace (a time constant of a third of the settling time).
        g_ss = model.c @ np.linalg.solve(np.eye(model.n) - model.phi, model.gamma)
        self.inverse_gain = np.linalg.pinv(g_ss)
        self.lag = math.exp(-3.0 / settling)
        # [start, end) rows not to learn from (absolute row numbers): the start's transient, then the marks.
        self.left_out: list[tuple[int, int]] = [(start_row, start_row + self.settle)]
        self.blocks: deque[dict[str, BlockSums]] = deque(maxlen=section.window_blocks)
        self.excluded: deque[int] = deque(maxlen=section.window_blocks)
        self.alarmed: tuple[int, ...] = ()
        self.streak = 0  # evaluations in a row that disagree with the alarm's state
        self.verdict: Verdict | None = None
        self.z = math.inf
        # What the last block's end found, turned into its status only when the status is asked for.
        self._last: int | None = None
        self._diagnosed: tuple[np.ndarray, np.ndarray] | None = None  # the last block's innovations and moves
        self._shown: ModelQualityStatus | None = None

    # -- what the scan tells it -----------------------------------------------------------------------

    def note(self, events: list[Any], row: int, period_s: float) -> None:
        """Events of the scan whose row is `row` (the next row to be written)."""
        for ev in events:
            kind = ev.kind
            if kind == "fault_confirmed":
                onset = row - max(0, round((ev.t_s - ev.occurred_s) / period_s))
                self.left_out.append((onset, row + self.settle))
            elif kind in ("compensation_reset", "estimator_diverged", "fallback_entered"):
                self.left_out.append((row, row + self.settle))

    def due(self, count: int) -> bool:
        """A block ends at this row count."""
        return count % self.block == 0

    # -- a block's end ---------------------------------------------------------------------------------

    def close_block(self, rows: np.ndarray, layout: Row, first: int, t_s: float, scan: int) -> list[Any]:
        """Add the block that ends with `rows` (chronological: the warm-up, then the block; the first is
        absolute row `first`) and judge the window at plant time `t_s`, scan `scan`; the events it raises."""
        n = rows.shape[0]
        valid = (rows[:, layout.index("samples")] == 1) & (rows[:, layout.index("fallback")] == 0)
        usable = valid & ~self._left_out(valid, first, n)
        usable[: max(0, n - self.block)] = False  # the warm-up only feeds the signatures
        e = rows[:, layout["e"]]
        u = rows[:, layout["ut"]] - rows[0, layout["ut"]]
        du = np.diff(u, axis=0, prepend=u[:1])
        v = (rows[:, layout["sp"]] - rows[0, layout["sp"]]) @ self.inverse_gain.T
        u_hat = lfilter([1.0 - self.lag], [1.0, -self.lag], v, axis=0)
        m, sec = self.model, self.section
        psi = self.signatures(u)
        # In auto the instruments are what the setpoints ask for; in manual the operator's outputs are
        # themselves exogenous, so they are their own instruments (a step test in manual counts).
        auto = rows[:, layout.index("auto")] > 0
        z = np.where(auto[:, None, None], self.signatures(u_hat), psi)[usable]
        if usable.sum() > 2 * sec.whiteness_lags and np.any(z != 0.0):  # something moved: something to learn
            self.blocks.append(family_sums(e[usable], psi[usable], z, self.weight, self.pairs, m.r, m.m))
            self.excluded.append(int((valid & ~usable)[-self.block:].sum()))
            self._diagnosed = (e[usable], du[usable])  # whiteness and correlations: worked out when shown
        self._last, self._shown = first + n, None
        if len(self.blocks) < sec.min_blocks:
            return []
        # Student's t with (blocks − 1) degrees of freedom: the batch-means variance is estimated from them.
        self.z = float(stdtrit(len(self.blocks) - 1, 1 - sec.alpha / (2 * hypotheses(m.r, m.m))))
        self.verdict = judge(list(self.blocks), self.pairs, sec.tolerance, self.z, self.weights)
        return self._decide(t_s, scan)

    @property
    def status_now(self) -> ModelQualityStatus:
        """The watch as the status shows it (built once per block's end)."""
        if self._shown is None:
            self._shown = self._status(*self._diagnostics(), self._last)
        return self._shown

    def _diagnostics(self) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
        """The last block's Ljung–Box p per CV and max |ρ(e, Δu)| per CV and MV ({} before a block)."""
        if self._diagnosed is None:
            return {}, {}
        e, du = self._diagnosed
        m, lags = self.model, self.section.whiteness_lags
        _, p = ljung_box(e, lags)
        xc = cross_correlation(e, du, lags)
        return ({name: float(p[i]) for i, name in enumerate(m.output_names)},
                {name: {inp: float(xc[i, j]) for j, inp in enumerate(m.input_names)}
                 for i, name in enumerate(m.output_names)})

    def _left_out(self, valid: np.ndarray, first: int, n: int) -> np.ndarray:
        """Rows not to learn from: the marks (a fault from its onset, a compensation reset, a fallback, a trip,
        each with the settling after it) and the settling after a gap in the samples."""
        self.left_out = [(a, b) for a, b in self.left_out if b > first]
        out = np.zeros(n, dtype=bool)
        for a, b in self.left_out:
            out[max(a - first, 0):max(b - first, 0)] = True
        for start, end in _invalid_runs(valid):
            if end - start > GAP_ROWS:
                out[end:end + self.settle] = True
        return out

    def _decide(self, t_s: float, scan: int) -> list[Any]:
        """The alarm's hysteresis: `confirm` evaluations in a row that disagree with it change it."""
        assert self.verdict is not None
        bad = tuple(sorted(self.verdict.named))
        # No degraded pair on data that cannot see one proves nothing: only tests informed on the alarmed
        # pairs whose estimates are back within the tolerance clear the alarm (hysteresis: raised when the
        # confidence bound is beyond it, cleared only when the estimate itself is inside it).
        disagrees = (bad and bad != self.alarmed) or (not bad and self.alarmed and self._within(self.alarmed))
        self.streak = self.streak + 1 if disagrees else 0
        if self.streak < self.section.confirm:
            return []
        self.streak = 0
        samples = self.verdict.fits["pair"].samples
        if bad:
            self.alarmed = bad
            return [ModelQuality(t_s=t_s, scan=scan, pairs=[self._pair_error(p) for p in bad],
                                 tolerance=self.section.tolerance, samples=samples)]
        self.alarmed = ()
        return [ModelQualityRestored(t_s=t_s, scan=scan, samples=samples)]

    def _informed(self, pairs: tuple[int, ...] | None = None) -> bool:
        """Whether the last evaluation could see an error of the tolerance's size: in any hypothesis, or, given
        `pairs`, in a test (its own, its input's or its output's) of each of them."""
        if self.verdict is None:
            return False
        fits, tol = self.verdict.fits, self.section.tolerance
        if pairs is None:
            return any(bool(np.any(fit.sd < tol)) for fit in fits.values())
        return all(min(fits["pair"].sd[p], fits["input"].sd[self.pairs[p][1]], fits["output"].sd[self.pairs[p][0]])
                   < tol for p in pairs)

    def _within(self, pairs: tuple[int, ...]) -> bool:
        """Whether each of `pairs` is informed (`_informed`) and every informed test of it (its own, its
        input's, its output's) puts its gain within the tolerance: w·|δ̂| ≤ tolerance."""
        assert self.verdict is not None
        fits, tol = self.verdict.fits, self.section.tolerance
        for p in pairs:
            i, j = self.pairs[p]
            for family, index, w in (("pair", p, self.weights[p]), ("input", j, 1.0), ("output", i, 1.0)):
                fit = fits[family]
                if fit.sd[index] < tol and w * abs(fit.delta[index]) > tol:
                    return False
        return self._informed(pairs)

    def _pair_error(self, p: int) -> PairError:
        """A named pair with the estimate of the test that named it."""
        i, j = self.pairs[p]
        family, index = self.verdict.named[p]
        fit = self.verdict.fits[family]
        return PairError(output=self.model.output_names[i], input=self.model.input_names[j],
                         gain_error=float(fit.delta[index]), sd=float(fit.sd[index]), test=family)

    def _status(self, white: dict[str, float], cross: dict[str, dict[str, float]],
                row: int | None = None) -> ModelQualityStatus:
        m, verdict = self.model, self.verdict

        def gains(family: str, names: tuple[str, ...]) -> list[GainQuality]:
            if verdict is None:
                return []
            fit, flags = verdict.fits[family], verdict.flags[family]
            return [GainQuality(name=n, gain_error=float(fit.delta[k]), sd=_finite(fit.sd[k]),
                                degraded=bool(flags[k])) for k, n in enumerate(names)]

        pairs = [] if verdict is None else [
            PairQuality(output=m.output_names[i], input=m.input_names[j], weight=float(self.weights[p]),
                        gain_error=float(verdict.fits["pair"].delta[p]), sd=_finite(verdict.fits["pair"].sd[p]),
                        degraded=bool(verdict.flags["pair"][p])) for p, (i, j) in enumerate(self.pairs)]
        state = "degraded" if self.alarmed else "ok" if self._informed() else "watching"
        used = sum(b["pair"].samples for b in self.blocks)
        return ModelQualityStatus(
            state=state, alarmed=[f"{m.output_names[self.pairs[p][0]]}<-{m.input_names[self.pairs[p][1]]}"
                                  for p in self.alarmed],
            evaluated_scan=row, samples=used, excluded=sum(self.excluded), blocks=len(self.blocks),
            block_scans=self.block, window_scans=self.block * self.section.window_blocks,
            tolerance=self.section.tolerance, confidence_z=_finite(self.z), pairs=pairs,
            inputs=gains("input", m.input_names), outputs=gains("output", m.output_names), whiteness_p=white,
            cross_correlation=cross, correlation_bound=BOUND_99 / math.sqrt(self.block))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
