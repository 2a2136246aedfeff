"""The ranked steady-state problem (service.core.lexicographic) against an independently written rank-by-rank
solution on random conflicting problems: gain matrices 2×2 to 5×5, limits and setpoints that conflict, random
ranks, concerns and economics.

The reference shares no code with the product: variables [u, y, s] with y − G u = c as rows, each rank's
weighted-L2 relaxation then the economic QP solved by OSQP (polished, tolerance 1e-10), a relaxed constraint
held at exactly its relaxation (its violation is unique) and an unrelaxed one held hard. Where OSQP does not
converge on the economic QP, the product's answer is certified instead by the KKT conditions of the
reference's own last stage (multipliers by bounded least squares, the stationarity residual ~ 0).

    .venv/bin/python -m pytest -m slow tests/test_optimizer_ranked.py -s    # the 200 problems, with figures
"""

from __future__ import annotations

import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from service.core.lexicographic import LexicographicSolver, RankedProblem

TOL = 1e-6


def random_problem(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, RankedProblem]:
    r, m = int(rng.integers(2, 6)), int(rng.integers(2, 6))
    g = rng.normal(size=(r, m)) * rng.uniform(0.5, 5)
    u_low, u_high = -rng.uniform(0.2, 1.0, m), rng.uniform(0.2, 1.0, m)
    offset = rng.normal(scale=1.0, size=r)  # far from what the inputs can reach: constraints conflict
    y_low = np.where(rng.random(r) < 0.7, rng.normal(scale=0.5, size=r) - rng.uniform(0.1, 0.5, r), -np.inf)
    y_high = np.where(rng.random(r) < 0.7, np.where(np.isfinite(y_low), y_low, rng.normal(scale=0.5, size=r))
                      + rng.uniform(0.05, 1.0, r), np.inf)
    lo, hi = np.where(np.isfinite(y_low), y_low, -2.0), np.where(np.isfinite(y_high), y_high, 2.0)
    setpoint = np.where(rng.random(r) < 0.5, lo + rng.random(r) * (hi - lo), np.nan)
    w = rng.uniform(1e-3, 1e-1, m)
    previous = rng.uniform(u_low, u_high)
    problem = RankedProblem(offset, u_low, u_high, y_low, y_high, setpoint, rng.integers(1, 4, size=(r, 3)),
                            rng.uniform(0.2, 2.0, r), rng.normal(size=m) - 2 * w * previous)
    return g, np.diag(2 * w), problem


def _osqp(p: np.ndarray, q: np.ndarray, a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, bool]:
    """OSQP at 1e-10, then looser if it did not get there (its polish then finds the active set and solves
    its KKT system exactly); whether it converged or polished."""
    for eps in (1e-10, 1e-9, 1e-8):
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix(p), q, sp.csc_matrix(a), np.clip(lo, -1e20, 1e20), np.clip(hi, -1e20, 1e20),
                     verbose=False, eps_abs=eps, eps_rel=eps, eps_prim_inf=1e-16, eps_dual_inf=1e-16,
                     max_iter=1_000_000, polishing=True, polish_refine_iter=10)
        res = solver.solve(raise_error=False)
        if res.info.status == "solved" or res.info.status_polish == 1:
            return res.x, True
    return res.x, False


class Reference:
    """Rank by rank over z = [u, y, s_level]."""

    def __init__(self, g: np.ndarray, hessian: np.ndarray, p: RankedProblem) -> None:
        self.g, self.h, self.p = g, hessian, p
        self.r, self.m = g.shape
        bounds = (p.y_low, p.y_high, p.setpoint)
        self.constraints = [(i, k, int(p.ranks[i, k])) for i in range(self.r) for k in range(3)
                            if (np.isfinite(bounds[k][i]) if k < 2 else not np.isnan(bounds[k][i]))]
        # (i, kind) → (relaxation, side); negative: relaxed, on a CV an earlier relaxation holds at its value
        self.fixed: dict[tuple[int, int], tuple[float, float]] = {}
        self.per_rank: dict[int, float] = {}

    def _rows(self, level: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p, m, r, n = self.p, self.m, self.r, len(level)
        rows, lo, hi = [], [], []

        def add(coeffs: dict[int, float], low: float, high: float) -> None:
            row = np.zeros(m + r + n)
            for col, v in coeffs.items():
                row[col] = v
            rows.append(row)
            lo.append(low)
            hi.append(high)

        for j in range(m):
            add({j: 1.0}, p.u_low[j], p.u_high[j])
        for i in range(r):  # y_i − G_i u = c_i
            add({m + i: 1.0, **{j: -self.g[i, j] for j in range(m)}}, p.offset[i], p.offset[i])
        for (i, k), (s, side) in self.fixed.items():
            if s < 0.0:  # relaxed, on a CV another relaxation holds already
                continue
            if s == 0.0:
                low, high = ((p.y_low[i], np.inf), (-np.inf, p.y_high[i]), (p.setpoint[i], p.setpoint[i]))[k]
            else:  # a relaxed constraint binds at its relaxation
                v = (p.y_low[i] - s, p.y_high[i] + s, p.setpoint[i] + side * s)[k]
                low, high = v, v
            add({m + i: 1.0}, low, high)
        for c, (i, k) in enumerate(level):
            col = m + r + c
            add({col: 1.0}, 0.0, np.inf)
            target = (p.y_low[i], p.y_high[i], p.setpoint[i])[k]
            if k in (1, 2):
                add({m + i: 1.0, col: -1.0}, -np.inf, target)
            if k in (0, 2):
                add({m + i: 1.0, col: 1.0}, target, np.inf)
        return np.array(rows), np.array(lo), np.array(hi)

    def solve(self) -> tuple[np.ndarray, bool]:
        p, m, r = self.p, self.m, self.r
        for rank in sorted({c[2] for c in self.constraints}):
            level = [(i, k) for i, k, rk in self.constraints if rk == rank]
            a, lo, hi = self._rows(level)
            n = len(level)
            hess = np.zeros((m + r + n, m + r + n))
            for c, (i, _) in enumerate(level):
                hess[m + r + c, m + r + c] = 2 / p.concern[i] ** 2
            x, ok = _osqp(hess, np.zeros(m + r + n), a, lo, hi)
            assert ok, f"the reference's rank-{rank} stage did not converge"
            s = np.maximum(x[m + r:], 0.0)
            self.per_rank[rank] = float(np.sum((s / p.concern[[i for i, _ in level]]) ** 2))
            for c, (i, k) in enumerate(level):
                side = float(np.sign(x[m + i] - p.setpoint[i])) if k == 2 else 0.0
                # Below 1e-7 it is the solver's tolerance, not a relaxation. A second relaxation of one CV (its
                # setpoint and a limit) binds at the same value: the first one holds it there already.
                pinned = any(j == i and v[0] > 0 for (j, _), v in self.fixed.items())
                relaxed = s[c] if s[c] > 1e-7 * p.concern[i] else 0.0
                self.fixed[(i, k)] = (relaxed, side) if not (relaxed and pinned) else (-relaxed, side)
        a, lo, hi = self._rows([])
        hess = np.zeros((m + r, m + r))
        hess[:m, :m] = self.h
        q = np.concatenate([p.linear, np.zeros(r)])
        x, ok = _osqp(hess, q, a, lo, hi)
        self.last = (hess, q, a, lo, hi)
        return x[:m], ok

    def kkt(self, u: np.ndarray) -> tuple[float, float]:
        """(largest constraint violation, stationarity residual) of u in the reference's last stage."""
        hess, q, a, lo, hi = self.last
        x = np.concatenate([u, self.g @ u + self.p.offset])
        ax = a @ x
        violation = float(np.max(np.maximum(lo - ax, 0) + np.maximum(ax - hi, 0)))
        tol = 1e-8
        active = np.flatnonzero((ax <= lo + tol) | (ax >= hi - tol))
        at_hi, at_lo = ax[active] >= hi[active] - tol, ax[active] <= lo[active] + tol
        # −∇f = Σ λ a_j: λ ≥ 0 where the upper bound binds, ≤ 0 the lower, free an equality
        bounds = (np.where(at_hi & ~at_lo, 0.0, -np.inf), np.where(at_lo & ~at_hi, 0.0, np.inf))
        res = lsq_linear(a[active].T, -(hess @ x + q), bounds=bounds)
        return violation, float(np.linalg.norm(a[active].T @ res.x + hess @ x + q))


def _check(g: np.ndarray, h: np.ndarray, p: RankedProblem) -> dict[str, float]:
    sol = LexicographicSolver(g, h).solve(p)
    assert sol.ok
    ref = Reference(g, h, p)
    u_ref, converged = ref.solve()
    # Each constraint relaxed by what the reference's rank-by-rank solution needed: in particular no rank is
    # relaxed more than it must be with every lower rank ignored (given up entirely).
    for (i, k), (s, _) in ref.fixed.items():
        assert abs(sol.relaxed[i, k] - abs(s)) <= TOL, f"constraint {(i, k)}: {sol.relaxed[i, k]} against {s}"
    for rank, least in ref.per_rank.items():
        mine = sum((sol.relaxed[i, k] / p.concern[i]) ** 2 for i, k, rk in ref.constraints if rk == rank)
        assert mine <= least + TOL, f"rank {rank} relaxed {mine} where {least} would do"
    if converged:
        assert np.max(np.abs(sol.u - u_ref)) <= TOL
        return {"error": float(np.max(np.abs(sol.u - u_ref))), "kkt": 0.0}
    violation, residual = ref.kkt(sol.u)  # OSQP stopped short: certify the product's answer instead
    assert violation <= 1e-8 and residual <= 1e-7
    return {"error": 0.0, "kkt": 1.0}


def _problems(count: int) -> list[tuple[np.ndarray, np.ndarray, RankedProblem]]:
    rng = np.random.default_rng(1)
    return [random_problem(rng) for _ in range(count)]


def test_the_ranked_target_equals_the_rank_by_rank_reference() -> None:
    for g, h, p in _problems(40):
        _check(g, h, p)


@pytest.mark.slow
def test_200_random_ranked_problems() -> None:
    figures = [_check(g, h, p) for g, h, p in _problems(200)]
    relaxed = sum(LexicographicSolver(g, h).solve(p).relaxed.any() for g, h, p in _problems(200))
    print(f"\n200 problems, {relaxed} with a constraint given up: largest |u − u_ref| "
          f"{max(f['error'] for f in figures):.1e} ({200 - sum(f['kkt'] for f in figures):.0f} against OSQP, "
          f"{sum(f['kkt'] for f in figures):.0f} by the KKT certificate)")


def test_the_check_can_fail() -> None:
    """A target moved off the optimum, or a rank relaxed more than it must be, is caught."""
    g, h, p = next((g, h, p) for g, h, p in _problems(40) if LexicographicSolver(g, h).solve(p).relaxed.any())
    ref = Reference(g, h, p)
    u_ref, _ = ref.solve()
    sol = LexicographicSolver(g, h).solve(p)
    assert np.max(np.abs(sol.u + 1e-3 - u_ref)) > TOL
    assert ref.kkt(sol.u + 1e-3)[1] > 1e-7 or ref.kkt(sol.u + 1e-3)[0] > 1e-8
    # Holding a lower rank whole (ranks swapped) gives a different relaxation: the ranks decide.
    swapped = RankedProblem(p.offset, p.u_low, p.u_high, p.y_low, p.y_high, p.setpoint, 4 - p.ranks, p.concern,
                            p.linear)
    assert not np.allclose(LexicographicSolver(g, h).solve(swapped).relaxed, sol.relaxed, atol=TOL)
