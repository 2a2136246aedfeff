"""Constrained MPC on an augmented predictor (METHOD.md §3): set up once, then `solve` each scan.

The condensed QP (`service.core.qp`: decision x = [U; s], soft output limits with one slack per
limited output, an exact L1 plus a small quadratic penalty on the slacks; hard input and rate
limits) is built and conditioned once. Each scan only vectors change: the linear cost, the first
rate row and the output rows, all affine in v = [z; y; r; u_prev; us]. The solver
(`controller.solver`: "daqp", the default, exact; or "osqp") is set up once as well
(`service.core.qpsolvers`).

Everything here is in deviation variables; `MpcConfig` (absolute engineering units, as an
operator sets them, service.core.mpc_config) is converted with the model's operating point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np
from scipy.optimize import lsq_linear

from service.core.estimator import AugmentedModel, steady_state_gains
from service.core.mpc_config import CSTH_Q_DISTURBANCE, MpcConfig, MpcProblem
from service.core.preview import Preview
from service.core.qp import CondensedQp, QpInstance, Scaling, condense, condition
from service.core.qpsolvers import SOLVERS, QpSolver


class MpcStatus(StrEnum):
    SOLVED = "solved"
    FALLBACK = "fallback"  # solver did not return a usable solution: previous plan's next move


@dataclass
class MpcResult:
    u: np.ndarray  # first move, deviation variables, always finite and within limits
    status: MpcStatus
    solver_status: str
    iterations: int
    slack: np.ndarray  # output-limit violation per constrained output (0 when limits are met)


@dataclass(frozen=True)
class _Variant:
    qp: CondensedQp
    scale: Scaling
    solver: QpSolver


class Mpc:
    """Set up once from (augmented model, problem); then `solve` each scan."""

    def __init__(self, aug: AugmentedModel, prob: MpcProblem) -> None:
        self.aug, self.prob = aug, prob
        r, m, na = aug.c.shape[0], aug.gamma.shape[1], aug.na
        self.m, self.r, self.q = m, r, prob.q
        # One QP per set of outputs in the cost (`set_outputs_enabled`): WE is in H, so each set has its
        # own H, scaling and solver, built the first time it is used and kept (A and the bounds are shared).
        self._variants: dict[tuple[bool, ...], _Variant] = {}
        self._enabled = np.ones(r, dtype=bool)
        self._we = prob.we
        self._use_variant()
        qp = self._qp
        self._v = np.zeros(na + 2 * r + 2 * m)
        self._iz, self._iy, self._ir = slice(0, na), slice(na, na + r), slice(na + r, na + 2 * r)
        self._iu, self._ius = slice(na + 2 * r, na + 2 * r + m), slice(na + 2 * r + m, na + 2 * r + 2 * m)
        nm = qp.n_moves
        self._f = np.zeros(nm + qp.soft.size)
        self._f[nm:] = qp.slack_cost
        # This scan's bounds (the QP's, moved by the actuator offset and this scan's vectors).
        self._x_low, self._x_high = qp.x_low.copy(), qp.x_high.copy()
        self._a_low, self._a_high = qp.a_low.copy(), qp.a_high.copy()
        self._high_rows = slice(qp.n_rate, qp.n_rate + qp.n_high)
        self._low_rows = slice(qp.n_rate + qp.n_high, qp.n_rate + qp.n_high + qp.n_low)
        self._rate_limited = qp.n_rate > 0
        self._no_slack = np.zeros(0)
        self._offset = np.zeros(m)
        # Limits in force (`set_limits`; the configured ones until then), deviation variables.
        self._limit_u_low, self._limit_u_high = prob.u_low.copy(), prob.u_high.copy()
        self._limit_y_low, self._limit_y_high = prob.y_low.copy(), prob.y_high.copy()
        self._u_low, self._u_high = prob.u_low.copy(), prob.u_high.copy()
        self._y_high_rows, self._y_low_rows = qp.y_high_rows.copy(), qp.y_low_rows.copy()
        self._plan: np.ndarray | None = None  # previous solution's moves, deviation variables (q × m)
        self._warm = np.zeros(nm + qp.soft.size)  # the previous solution shifted one scan (OSQP's start)
        self._scaled_x_bounds: tuple[np.ndarray, np.ndarray] | None = None  # (x_low, x_high) / the scale
        self._scaled = (np.empty_like(self._f), np.empty_like(self._a_low), np.empty_like(self._a_high))
        # Steady-state target data (only used when WS ≠ 0).
        self._use_target = bool(np.any(prob.ws > 0))
        if self._use_target:
            self._g_ss, self._g_d = steady_state_gains(aug)
        self.last_solution: np.ndarray | None = None
        self.last_solve_s = 0.0  # wall time of the last bare solve (statistics, benchmarks)

    def _use_variant(self) -> None:
        """Make the QP of the outputs enabled now the one solved (built on first use, then cached)."""
        key = tuple(bool(e) for e in self._enabled)
        if key not in self._variants:
            prob = self.prob if all(key) else replace(self.prob, we=self.prob.we * self._enabled)
            qp = condense(self.aug, prob)
            scale, h, a = condition(qp)
            solver = SOLVERS[prob.solver].build(h, a, prob.max_iter, prob.eps)
            self._variants[key] = _Variant(qp, scale, solver)
        variant = self._variants[key]
        self._qp, self._scale, self._solver = variant.qp, variant.scale, variant.solver
        self._warm_start = SOLVERS[self.prob.solver].warm_start
        self._scaled_x_bounds = None  # the variable bounds as the solver takes them: this variant's scale

    @property
    def outputs_enabled(self) -> np.ndarray:
        return self._enabled.copy()

    def set_outputs_enabled(self, enabled: np.ndarray) -> None:
        """Outputs in the controller (True) or left out (False): an output left out has no weight in
        the cost and its limit rows are relaxed; it is still predicted (`predicted_outputs`)."""
        enabled = np.asarray(enabled, dtype=bool)
        if enabled.shape != (self.r,):
            raise ValueError(f"enabled: {enabled.size} entries, the model has {self.r} outputs")
        if np.array_equal(enabled, self._enabled):
            return
        self._enabled = enabled.copy()
        self._we = self.prob.we * self._enabled
        self._use_variant()
        self._apply_output_limits()

    def set_limits(self, u_low: np.ndarray, u_high: np.ndarray, y_low: np.ndarray, y_high: np.ndarray) -> None:
        """The limits in force this scan (deviation variables; ±inf: none). Only bound vectors change:
        an output limit needs a row (a limit configured on that side, or `QpProblem.limitable`)."""
        y_low, y_high = np.asarray(y_low, dtype=float), np.asarray(y_high, dtype=float)
        qp = self._qp
        for name, limit, outputs in (("y_high", y_high, qp.high_outputs), ("y_low", y_low, qp.low_outputs)):
            rowless = np.isfinite(limit) & ~np.isin(np.arange(self.r), outputs)
            if rowless.any():
                raise ValueError(f"{name}: output {int(np.flatnonzero(rowless)[0])} has no limit rows in this QP")
        self._limit_u_low, self._limit_u_high = np.array(u_low, dtype=float), np.array(u_high, dtype=float)
        self._limit_y_low, self._limit_y_high = y_low.copy(), y_high.copy()
        self._apply_input_bounds()
        self._apply_output_limits()

    def output_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The output limits in force (deviation; ±inf: none), whether or not the output is enabled."""
        return self._limit_y_low.copy(), self._limit_y_high.copy()

    def _apply_input_bounds(self) -> None:
        self._u_low = self._limit_u_low + self._offset
        self._u_high = self._limit_u_high + self._offset
        nm = self._qp.n_moves
        self._x_low[:nm] = np.tile(self._u_low, self.q)
        self._x_high[:nm] = np.tile(self._u_high, self.q)
        self._scaled_x_bounds = None  # scaled again at the next solve (they change with limits only)

    def _apply_output_limits(self) -> None:
        qp = self._qp
        high = np.where(self._enabled, self._limit_y_high, np.inf)
        low = np.where(self._enabled, self._limit_y_low, -np.inf)
        self._y_high_rows, self._y_low_rows = high[qp.high_outputs], low[qp.low_outputs]

    def steady_target(self, r: np.ndarray, d_hat: np.ndarray) -> np.ndarray:
        """us,k: inputs within limits whose steady state best meets the setpoint (weights WE).

        An input whose bounds are one value (an MV out of service, held: low = high) is that value;
        it is substituted out and only the free inputs are fitted (lsq_linear needs low < high)."""
        w = np.sqrt(np.maximum(self._we, 1e-12))
        a, b = w[:, None] * self._g_ss, w * (r - self._g_d @ d_hat)
        held = self._u_low >= self._u_high
        if not held.any():
            return lsq_linear(a, b, bounds=(self._u_low, self._u_high), method="bvls").x
        us = self._u_low.copy()
        free = ~held
        if free.any():
            us[free] = lsq_linear(a[:, free], b - a[:, held] @ us[held],
                                  bounds=(self._u_low[free], self._u_high[free]), method="bvls").x
        return us

    def set_input_offset(self, offset: np.ndarray) -> None:
        """Work in true-input space u_true = u_command + offset (actuator bias compensation).

        The limits stay on the command, so the input bounds move by the offset; the
        caller passes and receives true inputs. Only bound vectors change.
        """
        self._offset = np.asarray(offset, dtype=float).copy()
        self._apply_input_bounds()

    def move_box(self, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval allowed for this scan's (true-input) move given the last applied input."""
        if not self._rate_limited:
            return self._u_low, self._u_high
        lo = np.maximum(self._u_low, u_prev - self.prob.du_max)
        hi = np.minimum(self._u_high, u_prev + self.prob.du_max)
        # A previous input outside the limits (the limits or the offset just changed) may make
        # the box empty; the hard input limits win over the rate limit.
        bad = lo > hi
        if bad.any():  # seldom: the boolean indexing costs more than the rest of the box
            lo[bad] = np.clip(u_prev[bad], self._u_low[bad], self._u_high[bad])
            hi[bad] = lo[bad]
        return lo, hi

    def fallback(self, u_prev: np.ndarray) -> np.ndarray:
        """The previous plan's next move, or hold, clipped into this scan's move box."""
        nxt = u_prev if self._plan is None else self._plan[min(1, self.q - 1)]
        lo, hi = self.move_box(u_prev)
        return np.clip(np.nan_to_num(nxt, nan=0.0), lo, hi)

    def solve(
        self, z: np.ndarray, y: np.ndarray, r: np.ndarray, u_prev: np.ndarray, d_hat: np.ndarray | None = None,
        us: np.ndarray | None = None, preview: Preview | None = None,
    ) -> MpcResult:
        """One scan: z from the predictor, measured y, setpoint r, last applied input (deviations). `us`: the
        input target WS pulls toward, given (the steady-state optimizer's, service.core.optimizer) instead of
        this MPC's own `steady_target` (used only when WS ≠ 0); `preview`: a setpoint trajectory or a
        disturbance forecast over the horizon (service.core.preview)."""
        qp, m, q = self._qp, self.m, self.q
        nm = qp.n_moves
        v = self._v
        v[self._iz] = z
        v[self._iy] = y
        v[self._ir] = r
        v[self._iu] = u_prev
        if self._use_target:
            v[self._ius] = us if us is not None else self.steady_target(
                r, np.zeros(self._g_d.shape[1]) if d_hat is None else d_hat)
        np.dot(qp.cost_map, v, out=self._f[:nm])
        if preview is not None:  # f − 2 Θᵀ WE (Δyr − Δŷ)
            self._f[:nm] -= 2.0 * qp.theta.T @ (self._we * preview.shift).reshape(-1)
        if self._rate_limited:  # the first move's rate row holds u_prev
            self._a_low[:m] = u_prev - self.prob.du_max
            self._a_high[:m] = u_prev + self.prob.du_max
        if qp.n_high:
            self._a_high[self._high_rows] = self._y_high_rows - qp.psi_high @ z
        if qp.n_low:
            self._a_low[self._low_rows] = self._y_low_rows - qp.psi_low @ z
        if preview is not None:
            preview.move_rows(self._a_high[self._high_rows], self._a_low[self._low_rows], qp.high_outputs,
                              qp.low_outputs)
        var, row = self._scale.var, self._scale.row
        warm = None
        if self._plan is not None and self._warm_start:
            warm = self._warm / var
        if self._scaled_x_bounds is None:
            self._scaled_x_bounds = (self._x_low / var, self._x_high / var)
        f_s, a_low_s, a_high_s = self._scaled  # this scan's scaled vectors, into buffers kept across scans
        np.multiply(self._f, var, out=f_s)
        np.multiply(self._a_low, row, out=a_low_s)
        np.multiply(self._a_high, row, out=a_high_s)
        out = self._solver.solve(f_s, *self._scaled_x_bounds, a_low_s, a_high_s, warm)
        self.last_solve_s = out.solve_s
        if out.x is not None:
            x = out.x * var
            plan = x[:nm].reshape(q, m)
            lo, hi = self.move_box(u_prev)
            u = np.minimum(np.maximum(plan[0], lo), hi)  # removes solver-tolerance overshoot only
            if all(map(math.isfinite, u)):  # the move is what goes out; the rest of x is the plan
                self._plan = plan
                self.last_solution = x
                self._warm[: nm - m] = x[m:nm]
                self._warm[nm - m :] = x[nm - m :]  # last move held; slacks as they were
                slack = np.maximum(x[nm:], 0.0) if qp.soft.size else self._no_slack
                return MpcResult(u, MpcStatus.SOLVED, out.status, out.iterations, slack)
        u = self.fallback(u_prev)
        if self._plan is not None:  # the plan moves on one step
            self._plan = np.vstack([self._plan[1:], self._plan[-1:]])
        return MpcResult(u, MpcStatus.FALLBACK, out.status, out.iterations, np.zeros(qp.soft.size))

    def last_qp(self) -> QpInstance:
        """The QP of the last `solve`, unscaled (H, f, A, bounds), for an independent solve beside it."""
        qp = self._qp
        return QpInstance(qp.h, self._f.copy(), qp.a, self._x_low.copy(), self._x_high.copy(), self._a_low.copy(),
                          self._a_high.copy())

    def predicted_outputs(self, z: np.ndarray) -> np.ndarray:
        """ŷ(k+j|k), j = 1..p (p × r, deviations) of the last plan; for traces, not for the scan."""
        qp = self._qp
        if self._plan is None:
            return (qp.psi @ z).reshape(self.prob.p, self.r)
        return (qp.psi @ z + qp.theta @ self._plan.reshape(-1)).reshape(self.prob.p, self.r)

    def plan_end(self) -> np.ndarray | None:
        """The last move of the last plan (held to the horizon's end: where the plan settles), deviation
        and true-input space; None without a plan."""
        return None if self._plan is None else self._plan[-1].copy()

    @property
    def plan(self) -> np.ndarray | None:
        """The last solution's moves (q × m, true inputs, deviations), or None."""
        return None if self._plan is None else self._plan.copy()

    def reset_plan(self) -> None:
        """Forget the previous plan (after manual mode: the operator's moves replaced it)."""
        self._plan = None


__all__ = ["CSTH_Q_DISTURBANCE", "Mpc", "MpcConfig", "MpcProblem", "MpcResult", "MpcStatus"]
