"""The steady-state layer's ranked problem and its exact lexicographic solution (pure, no I/O).

The steady state of the model is y = G u + c (G the steady-state gains, c the offset the estimator's
disturbance states carry). Over the inputs u within hard bounds, each CV i may have a low limit, a high
limit and a setpoint (an equality), each with a rank (1 = given up last). The problem is solved rank by
rank:

  stage k (ranks ascending): minimise Σ (s_j / concern_i)² over the rank-k constraints j, each relaxed by
      s_j ≥ 0 (weighted L2 within a rank: the relaxation is shared among the CVs of one rank in proportion
      to their concern and is unique), subject to the hard bounds and every higher-ranked constraint held
      relaxed by exactly what its own stage needed; constraints of lower ranks play no part;
  last: the economic QP ½ uᵀ H u + fᵀ u (H positive definite: the pulls to the resting values and to the
      previous target) subject to the hard bounds and every constraint relaxed by what its stage needed.

That is the lexicographic optimum: a lower rank is given up before a higher one, each by the least
amount, and the economics decide only among what the ranks leave. When every constraint can be held
(the usual scan) the first economic solve with all of them hard is feasible and it is the answer (one
QP); otherwise each rank costs a QP that tries to hold it whole and, if that is infeasible, its relaxation
QP. A relaxed constraint binds at every optimum of its stage (the least relaxation is unique), so the later
stages keep its CV at that value, as an equality, rather than as a relaxed inequality: a thin sliver of
feasible points would be at the mercy of rounding. The relaxation QPs are only positive semidefinite
(nothing in them prefers one u to another); DAQP solves them with proximal iterations, the economic QP
exactly. Tested against an independently written rank-by-rank solution (tests/test_optimizer_ranked.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np

# Constraint kinds, in the order of `RankedProblem.ranks` and `RankedSolution.relaxed` columns.
KINDS = ("low", "high", "setpoint")
_LOW, _HIGH, _SETPOINT = 0, 1, 2
PRIMAL_TOL = 1e-10
# A relaxation smaller than this (× the CV's concern) is rounding: the constraint is held.
RELAX_TOL = 1e-9
_OPTIMAL = (1, 2)
_SETTINGS = {"primal_tol": PRIMAL_TOL, "iter_limit": 2000, "eps_prox": 1.0, "eta_prox": 1e-10}


@dataclass(slots=True)  # built every scan: a frozen dataclass's __init__ costs twice as much
class RankedProblem:
    """One scan's vectors. r rows (CVs) and m inputs; ±inf: no limit; nan setpoint: none (a zone CV, or a CV
    out of the controller); `ranks[i, kind]` is read only where that constraint exists."""

    offset: np.ndarray  # (r,) c in y = G u + c
    u_low: np.ndarray  # (m,) hard
    u_high: np.ndarray
    y_low: np.ndarray  # (r,)
    y_high: np.ndarray
    setpoint: np.ndarray  # (r,)
    ranks: np.ndarray  # (r, 3) int
    concern: np.ndarray  # (r,) > 0: the relaxation of CV i is measured in units of concern[i]
    linear: np.ndarray  # (m,) f of the economic QP

    def exists(self) -> np.ndarray:
        """(r, 3) bool: which constraints there are."""
        return np.stack([np.isfinite(self.y_low), np.isfinite(self.y_high), ~np.isnan(self.setpoint)], axis=1)

    def constraints(self) -> list[tuple[int, int, int]]:
        """(CV row, kind, rank) of every constraint that exists."""
        return [(int(i), int(kind), int(self.ranks[i, kind])) for i, kind in zip(*np.nonzero(self.exists()),
                                                                                   strict=True)]


@dataclass(frozen=True)
class RankedSolution:
    u: np.ndarray  # (m,)
    y: np.ndarray  # (r,) G u + c
    relaxed: np.ndarray  # (r, 3) ≥ 0: how far each constraint is given up (0: held, or none)
    row_dual: np.ndarray  # (r,) multiplier of each CV's row in the economic QP (> 0: its upper side binds)
    bound_dual: np.ndarray  # (m,) multiplier of each input's bounds (> 0: the high bound binds)
    qps: int  # QPs solved this time
    ok: bool  # False: a QP failed (a defect: the problem is always feasible); u is then not to be used


class LexicographicSolver:
    """Set up once for the gains G (r × m) and the economic Hessian H (m × m, positive definite)."""

    def __init__(self, g: np.ndarray, hessian: np.ndarray) -> None:
        self.g = np.ascontiguousarray(g, dtype=float)
        r, m = self.g.shape
        self.r, self.m = r, m
        self._upper = np.zeros(m + r)
        self._lower = np.zeros(m + r)
        self._hessian = np.ascontiguousarray(hessian, dtype=float)
        self._set_up_economic()
        self._none_relaxed = np.zeros((r, 3))
        self._none_relaxed.flags.writeable = False  # shared by every solution that relaxed nothing

    def _set_up_economic(self) -> None:
        """The economic QP's DAQP workspace, cold. H is positive definite: no proximal iterations, the answer
        is exact."""
        m = self.m
        self._econ = daqp.Model()
        free = np.full(m + self.r, np.inf)  # set up unconstrained: each solve brings its bounds
        self._econ.setup(self._hessian, np.zeros(m), self.g, free, -free, np.zeros(m + self.r, dtype=np.int32))
        self._econ.settings = _SETTINGS | {"eps_prox": 0.0}

    def solve(self, p: RankedProblem) -> RankedSolution:
        """The lexicographic optimum of `p` (see the module docstring)."""
        # Every constraint held (the usual scan): a setpoint (nan: none) narrows its CV's limits to itself.
        out = self._economic_within(p, np.fmax(p.y_low, p.setpoint) - p.offset,
                                    np.fmin(p.y_high, p.setpoint) - p.offset)
        if out is not None:
            return self._solution(p, self._none_relaxed, out, 1)
        by_rank: dict[int, list[tuple[int, int]]] = {}
        for i, kind, rank in p.constraints():
            by_rank.setdefault(rank, []).append((i, kind))
        st = _Stages(self.g, p)
        for rank in sorted(by_rank):
            level = by_rank[rank]
            trial = st.held.copy()
            trial[tuple(np.array(level).T)] = True
            st.qps += 1
            if st.holds(level) and self._economic(p, trial, st.pinned) is not None:  # this rank can be held whole
                for i, kind in level:
                    st.settle(i, kind, 0.0, None)
                continue
            stage = self._relaxation(p, st.held, st.pinned, level)
            st.qps += 1
            if stage is None:
                return st.failed()
            amounts, u = stage
            for (i, kind), amount in zip(level, amounts, strict=True):
                st.settle(i, kind, amount, u)
        out = self._economic(p, st.held, st.pinned)
        st.qps += 1
        return st.failed() if out is None else self._solution(p, st.relaxed, out, st.qps)

    @staticmethod
    def _row_bounds(p: RankedProblem, held: np.ndarray, pinned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each CV row's bounds on G u: the value a relaxation pinned it to, else the constraints in `held`
        ((r, 3) bool) intersected: its limits and its setpoint."""
        low = np.maximum(np.where(held[:, _LOW], p.y_low, -np.inf), np.where(held[:, _SETPOINT], p.setpoint, -np.inf))
        high = np.minimum(np.where(held[:, _HIGH], p.y_high, np.inf), np.where(held[:, _SETPOINT], p.setpoint, np.inf))
        at = ~np.isnan(pinned)
        if at.any():
            low, high = np.where(at, pinned, low), np.where(at, pinned, high)
        return low - p.offset, high - p.offset

    def _economic(self, p: RankedProblem, held: np.ndarray,
                  pinned: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The economic QP within what the ranks leave: (u, λ), or None if infeasible."""
        return self._economic_within(p, *self._row_bounds(p, held, pinned))

    def _economic_within(self, p: RankedProblem, low: np.ndarray,
                         high: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The economic QP with the CV rows low ≤ G u ≤ high: (u, λ), or None if infeasible."""
        m = self.m
        self._upper[:m], self._upper[m:] = p.u_high, high
        self._lower[:m], self._lower[m:] = p.u_low, low
        self._econ.update(f=p.linear, bupper=self._upper, blower=self._lower)
        x, _, flag, info = self._econ.solve()
        if flag not in _OPTIMAL:
            # The workspace keeps the active set it ended with, and a solve warm-started from an infeasible
            # one answered "optimal" with NaN: start the next one cold.
            self._set_up_economic()
            return None
        return np.array(x), np.array(info["lam"])

    def _relaxation(self, p: RankedProblem, held: np.ndarray, pinned: np.ndarray,
                    level: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray] | None:
        """One rank's stage: the least weighted-L2 relaxation of `level`'s constraints within what the higher
        ranks leave (`held`, `pinned`); (the relaxation of each of `level`, u), or None if the QP failed.
        Variables [u; σ], σ_j = s_j / concern: min Σ σ², G_i u − concern σ ≤ high, G_i u + concern σ ≥ low
        (a setpoint both, with one σ)."""
        m, n = self.m, len(level)
        f_low, f_high = self._row_bounds(p, held, pinned)
        bounded = np.flatnonzero(np.isfinite(f_low) | np.isfinite(f_high))
        cv, kind = np.array(level).T
        cols = np.arange(n)
        targets = np.stack([p.y_low, p.y_high, p.setpoint], axis=1)[cv, kind] - p.offset[cv]
        upper_side, lower_side = kind != _LOW, kind != _HIGH  # ŷ − s ≤ high; ŷ + s ≥ low; a setpoint both
        nb, nu = bounded.size, int(upper_side.sum())
        a = np.zeros((nb + nu + int(lower_side.sum()), m + n))
        a[:nb, :m] = self.g[bounded]
        a[nb:, :m] = self.g[np.concatenate([cv[upper_side], cv[lower_side]])]
        a[nb + np.arange(nu), m + cols[upper_side]] = -p.concern[cv[upper_side]]
        a[nb + nu + np.arange(a.shape[0] - nb - nu), m + cols[lower_side]] = p.concern[cv[lower_side]]
        inf_u, inf_l = np.full(nu, np.inf), np.full(a.shape[0] - nb - nu, np.inf)
        upper = np.concatenate([p.u_high, np.full(n, np.inf), f_high[bounded], targets[upper_side], inf_l])
        lower = np.concatenate([p.u_low, np.zeros(n), f_low[bounded], -inf_u, targets[lower_side]])
        h = np.zeros((m + n, m + n))
        h[m:, m:] = 2.0 * np.eye(n)
        x, _, flag, _ = daqp.solve(h, np.zeros(m + n), a, upper, lower, **_SETTINGS)
        if flag not in _OPTIMAL:
            return None
        x = np.asarray(x)
        return np.maximum(x[m:], 0.0) * p.concern[cv], x[:m]

    def _solution(self, p: RankedProblem, relaxed: np.ndarray, out: tuple[np.ndarray, np.ndarray],
                  qps: int) -> RankedSolution:
        x, lam = out
        u = np.minimum(np.maximum(x, p.u_low), p.u_high)  # removes the solver's tolerance only (np.clip: 3× slower)
        return RankedSolution(u, self.g @ u + p.offset, relaxed, lam[self.m:], lam[: self.m], qps, True)


class _Stages:
    """What the ranks decided so far: the constraints held as they are, the relaxations, and the CVs a
    relaxation pins. The equalities among them (pinned CVs, held setpoints, inputs held at one value) are
    kept linearly independent: one whose gains lie in the span of the others' is implied by them (their
    common solution gives it the value it has at the stage's optimum), and as a row it would only make the
    active set singular."""

    def __init__(self, g: np.ndarray, p: RankedProblem) -> None:
        self.g, self.p = g, p
        r, m = g.shape
        self.qps = 1
        self.relaxed = np.zeros((r, 3))
        self.held = np.zeros((r, 3), dtype=bool)
        self.pinned = np.full(r, np.nan)
        self._basis = np.zeros((0, m))  # orthonormal rows spanning the equalities' gains
        for j in np.flatnonzero(p.u_low >= p.u_high):
            self._independent(np.eye(m)[j])

    def _independent(self, row: np.ndarray) -> bool:
        """Whether `row` is independent of the equalities so far (and, if so, now one of them)."""
        rest = row - self._basis.T @ (self._basis @ row)
        norm = float(np.linalg.norm(rest))
        if norm <= 1e-9 * float(np.linalg.norm(row)):
            return False
        self._basis = np.vstack([self._basis, rest / norm])
        return True

    def holds(self, level: list[tuple[int, int]]) -> bool:
        """Whether the CVs pinned already meet `level`'s constraints on them (a pinned CV's row is its pinned
        value, so the economic QP alone would not see one it breaks)."""
        p = self.p
        for i, kind in level:
            v = self.pinned[i]
            bound = (p.y_low[i], p.y_high[i], p.setpoint[i])[kind]
            tol = RELAX_TOL * p.concern[i]
            if not np.isnan(v) and ((kind != _HIGH and v < bound - tol) or (kind != _LOW and v > bound + tol)):
                return False
        return True

    def settle(self, i: int, kind: int, amount: float, u: np.ndarray | None) -> None:
        """Constraint (i, kind) after its stage, which relaxed it by `amount` at the optimum `u`."""
        p = self.p
        if amount > RELAX_TOL * p.concern[i]:
            # Relaxed: the least relaxation is unique, so the constraint binds at it and every optimum of the
            # stage gives CV i this one value; the later stages keep it there.
            self.relaxed[i, kind] = amount
            if np.isnan(self.pinned[i]) and self._independent(self.g[i]):
                self.pinned[i] = self.g[i] @ u + p.offset[i]
        elif kind != _SETPOINT or self._independent(self.g[i]):
            self.held[i, kind] = True

    def failed(self) -> RankedSolution:
        r, m = self.g.shape
        return RankedSolution(np.zeros(m), self.p.offset.copy(), self.relaxed, np.zeros(r), np.zeros(m), self.qps,
                              False)
