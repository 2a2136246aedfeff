"""The QP solvers behind the MPC: set up once with H and A, then each scan new vectors and solve.

Both take the conditioned problem of `service.core.qp` (min ½ xᵀHx + fᵀx, x_low ≤ x ≤ x_high,
a_low ≤ Ax ≤ a_high) and return a `QpOutcome`; the caller maps x back and guards the move.

- `DaqpSolver` (default): DAQP, a dual active-set method for small dense QPs. It solves the
  problem exactly (to rounding) in a finite number of active-set changes, keeps its active set
  between solves (the previous scan's is the warm start), and is insensitive to the Hessian's
  conditioning beyond what a Cholesky factor of it resolves.
- `OsqpSolver`: OSQP (ADMM), the first-order method the product started with. It stops at a
  tolerance, which along the flat directions of an ill-conditioned condensed Hessian can be far
  from the optimum; warm-started with the previous plan shifted by one scan. Choose it only for
  large or sparse problems, where a dense factorisation would be too costly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple, Protocol, get_args

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

QpSolverName = Literal["daqp", "osqp"]

# OSQP treats magnitudes beyond this as infinite.
_OSQP_INF = 1e20
_OSQP_USABLE = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
# DAQP exit flags with an optimal solution: 1 optimal, 2 optimal with a soft constraint violated.
_DAQP_OPTIMAL = (1, 2)
# Constraint violation DAQP accepts (rows are unit-norm after conditioning). Its default, 1e-6, moves the
# optimum by up to 1e-4 along the flat directions of the SCP-size Hessian (condition number 1e8).
PRIMAL_TOL = 1e-9
_DAQP_EXITFLAGS = {1: "solved", 2: "solved_soft", -1: "infeasible", -2: "cycling", -3: "unbounded",
                   -4: "iteration_limit", -5: "nonconvex", -6: "initial_working_set_overdetermined"}


class QpOutcome(NamedTuple):
    x: np.ndarray | None  # None when the solver returned nothing usable
    status: str  # the solver's own word for how it ended
    iterations: int
    solve_s: float  # wall time of the bare solve (statistics, benchmarks)


class QpSolver(Protocol):
    def solve(self, f: np.ndarray, x_low: np.ndarray, x_high: np.ndarray, a_low: np.ndarray,
              a_high: np.ndarray, x_warm: np.ndarray | None) -> QpOutcome: ...


class DaqpSolver:
    """DAQP on the dense problem; bounds on x are DAQP's simple bounds, rows its general constraints."""

    def __init__(self, h: np.ndarray, a: np.ndarray, max_iter: int) -> None:
        self._n = h.shape[0]
        self._upper = np.zeros(self._n + a.shape[0])
        self._lower = np.zeros(self._n + a.shape[0])
        self._model = daqp.Model()
        self._model.setup(np.ascontiguousarray(h), np.zeros(self._n), np.ascontiguousarray(a),
                          self._upper, self._lower, np.zeros(self._upper.size, dtype=np.int32))
        # H is positive definite by construction: no proximal regularisation, so the answer is exact.
        self._model.settings = {"iter_limit": max_iter, "eps_prox": 0.0, "primal_tol": PRIMAL_TOL}

    def solve(self, f: np.ndarray, x_low: np.ndarray, x_high: np.ndarray, a_low: np.ndarray,
              a_high: np.ndarray, x_warm: np.ndarray | None) -> QpOutcome:
        n = self._n
        self._upper[:n], self._upper[n:] = x_high, a_high
        self._lower[:n], self._lower[n:] = x_low, a_low
        self._model.update(f=f, bupper=self._upper, blower=self._lower)
        t0 = time.perf_counter()
        x, _, flag, info = self._model.solve()  # warm: the workspace keeps the last active set
        solve_s = time.perf_counter() - t0
        ok = flag in _DAQP_OPTIMAL
        return QpOutcome(np.array(x) if ok else None, _DAQP_EXITFLAGS.get(flag, f"exitflag {flag}"),
                         int(info["iterations"]), solve_s)


class OsqpSolver:
    """OSQP with the bounds on x as the first identity rows of its constraint matrix."""

    def __init__(self, h: np.ndarray, a: np.ndarray, max_iter: int, eps: float) -> None:
        n = h.shape[0]
        self._n = n
        self._l = np.zeros(n + a.shape[0])
        self._u = np.zeros(n + a.shape[0])
        self._solver = osqp.OSQP()
        self._solver.setup(
            sp.triu(sp.csc_matrix(h), format="csc"), np.zeros(n), sp.vstack([sp.eye(n), sp.csc_matrix(a)], "csc"),
            self._l, self._u, verbose=False, warm_starting=True, polishing=True,
            eps_abs=eps, eps_rel=eps, max_iter=max_iter, adaptive_rho=True,
            # A fixed adaptation interval: the default derives it from the measured setup time,
            # which makes iterates (and so closed-loop results) differ from run to run.
            adaptive_rho_interval=25,
        )

    def solve(self, f: np.ndarray, x_low: np.ndarray, x_high: np.ndarray, a_low: np.ndarray,
              a_high: np.ndarray, x_warm: np.ndarray | None) -> QpOutcome:
        n = self._n
        np.clip(x_low, -_OSQP_INF, _OSQP_INF, out=self._l[:n])
        np.clip(a_low, -_OSQP_INF, _OSQP_INF, out=self._l[n:])
        np.clip(x_high, -_OSQP_INF, _OSQP_INF, out=self._u[:n])
        np.clip(a_high, -_OSQP_INF, _OSQP_INF, out=self._u[n:])
        self._solver.update(q=f, l=self._l, u=self._u)
        if x_warm is not None:
            self._solver.warm_start(x=x_warm)
        t0 = time.perf_counter()
        res = self._solver.solve(raise_error=False)
        solve_s = time.perf_counter() - t0
        ok = res.info.status_val in _OSQP_USABLE and res.x is not None
        return QpOutcome(res.x if ok else None, res.info.status, int(res.info.iter), solve_s)


@dataclass(frozen=True)
class SolverKind:
    """One QP backend: how to build it on (H, A) with the controller's settings, whether it takes the
    previous plan as a starting point (`warm_start`: DAQP keeps its active set in its own workspace, OSQP
    takes x), and what to tell an engineer when it finds no solution at the operating point."""

    build: Callable[[np.ndarray, np.ndarray, int, float], QpSolver]
    warm_start: bool
    exact: bool
    no_solution_hint: str = ""


# Every backend, by the name `[controller] solver` gives (the table qpsolvers and OSQP keep of theirs).
SOLVERS: dict[str, SolverKind] = {
    "daqp": SolverKind(lambda h, a, max_iter, _eps: DaqpSolver(h, a, max_iter), warm_start=False, exact=True),
    "osqp": SolverKind(lambda h, a, max_iter, eps: OsqpSolver(h, a, max_iter, eps), warm_start=True, exact=False,
                       no_solution_hint='OSQP does that with CV limits (y_low/y_high, [limits.variables]) on some '
                                        'plants: the default solver = "daqp" solves them (docs/mpc.md)'),
}
assert set(SOLVERS) == set(get_args(QpSolverName)), "every solver name has its record"
