"""The MPC's condensed QP (METHOD.md §3), assembled once from the augmented model and the problem.

Decision vector x = [U; s]: the q free moves U = [u(k|k); …; u(k+q−1|k)] (held after q) and
one slack per output that has a limit. The problem each scan is

    min ½ xᵀ H x + fᵀ x   s.t.   x_low ≤ x ≤ x_high   (input limits on U, s ≥ 0)
                                 a_low ≤ A x ≤ a_high (rate rows, output-high rows, output-low rows)

H and A never change. f[:qm] = G v with v = [z; y; r; u_prev; us] (z = Φa x̂a + Ka e, the
prediction without this scan's input); f[qm:] is the exact (L1) penalty on the slacks. Of the
bounds only the first rate row (it holds u_prev) and the output rows (they hold Ψ z) change; run-time
limits (`QpProblem.limitable`, `service.scan.limits`) change the input bounds and the output rows' limits.

`condition` rescales the problem for the solver: each variable by 1/√H_ii (unit Hessian
diagonal) and each constraint row to unit norm, so that one absolute feasibility tolerance
means the same on every row. The rescaled problem has the same solution (mapped back by the
variable scale) and the same active set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from service.core.estimator import AugmentedModel
from service.core.qpsolvers import QpSolverName


@dataclass(frozen=True)
class QpProblem:
    """What the QP is built and solved with: deviation-variable weights and limits, solver settings.
    (`service.core.mpc.MpcProblem` makes one from a configuration and a model.)"""

    p: int
    q: int
    we: np.ndarray
    wu: np.ndarray
    ws: np.ndarray
    alpha: np.ndarray
    u_low: np.ndarray
    u_high: np.ndarray
    du_max: np.ndarray
    y_low: np.ndarray
    y_high: np.ndarray
    slack_linear: float
    slack_quadratic: float
    solver: QpSolverName
    max_iter: int
    eps: float
    # Outputs whose limits may be set at run time (`service.scan.limits`): they get a slack and rows on both
    # sides from the start, whatever their limits now, so a new limit changes only bound vectors.
    limitable: np.ndarray | None = None


def prediction_matrices(aug: AugmentedModel, p: int, q: int) -> tuple[np.ndarray, np.ndarray]:
    """Ψ (p r × na) and Θ (p r × q m) with Y = Ψ z + Θ U, z = x̂a(k+1|k) − Γa u(k|k).

    Rows are ordered j = 1..p, outputs within; inputs are held after move q.
    """
    r, m = aug.c.shape[0], aug.gamma.shape[1]
    psi = np.zeros((p * r, aug.na))
    markov = np.zeros((p, r, m))  # H_i = Ca Φa^(i−1) Γa, i = 1..p
    power = np.eye(aug.na)
    for j in range(p):
        psi[j * r : (j + 1) * r] = aug.c @ power
        markov[j] = aug.c @ power @ aug.gamma
        power = aug.phi @ power
    step = np.cumsum(markov, axis=0)  # S_i = H_1 + … + H_i
    theta = np.zeros((p * r, q * m))
    for j in range(1, p + 1):
        rows = slice((j - 1) * r, j * r)
        for move in range(min(j, q)):
            if move < q - 1:
                theta[rows, move * m : (move + 1) * m] = markov[j - move - 1]
            else:  # the last move is held to the end of the horizon
                theta[rows, move * m : (move + 1) * m] = step[j - move - 1]
    return psi, theta


@dataclass(frozen=True)
class CondensedQp:
    """The QP's fixed data, and what maps this scan's vectors to its cost and bounds."""

    h: np.ndarray  # (nx × nx), positive definite
    a: np.ndarray  # (nc × nx): rate rows, then output-high rows, then output-low rows
    x_low: np.ndarray  # input limits on U (tiled, without an actuator offset), 0 on s
    x_high: np.ndarray
    a_low: np.ndarray  # static row bounds: ±du_max on rate rows, −∞/+∞ on the output sides
    a_high: np.ndarray
    cost_map: np.ndarray  # G: f[:qm] = G v
    slack_cost: np.ndarray  # f[qm:]
    psi: np.ndarray  # for predicted outputs
    theta: np.ndarray
    soft: np.ndarray  # outputs with a slack
    n_moves: int  # q m
    n_rate: int  # rate rows (0 when no input has a rate limit)
    psi_high: np.ndarray  # Ψ rows of the output-high constraints
    psi_low: np.ndarray
    y_high_rows: np.ndarray  # yH of each output-high row
    y_low_rows: np.ndarray
    high_outputs: np.ndarray  # the output of each output-high row
    low_outputs: np.ndarray

    @property
    def n_high(self) -> int:
        return self.psi_high.shape[0]

    @property
    def n_low(self) -> int:
        return self.psi_low.shape[0]


def _cost_map(prob: QpProblem, psi: np.ndarray, theta: np.ndarray, we: np.ndarray, wu: np.ndarray, d: np.ndarray,
              e_first: np.ndarray, r: int) -> np.ndarray:
    """The linear cost's map from the scan's vectors (z, y, r, u_prev, us) to f. The reference trajectory is
    Yr = A_y y + A_r r (a first-order filter per output)."""
    p, q = prob.p, prob.q
    j = np.arange(1, p + 1)[:, None]
    phi_r = (1.0 - prob.alpha[None, :] ** j).reshape(-1)
    a_r = np.tile(np.eye(r), (p, 1)) * phi_r[:, None]
    a_y = np.tile(np.eye(r), (p, 1)) - a_r
    g_r = -2.0 * theta.T * we[None, :]
    return np.hstack([
        -g_r @ psi,  # z
        g_r @ a_y,  # y
        g_r @ a_r,  # r
        -2.0 * (d.T @ (wu[:, None] * e_first)),  # u_prev
        -2.0 * np.tile(np.diag(prob.ws), (q, 1)),  # us
    ])


def condense(aug: AugmentedModel, prob: QpProblem) -> CondensedQp:
    """Assemble the QP of `prob` on `aug`."""
    p, q = prob.p, prob.q
    r, m = aug.c.shape[0], aug.gamma.shape[1]
    qm = q * m
    psi, theta = prediction_matrices(aug, p, q)
    we = np.tile(prob.we, p)
    wu = np.tile(prob.wu, q)
    d = np.eye(qm) - np.eye(qm, k=-m)  # ΔU = D U − E u_prev
    e_first = np.zeros((qm, m))
    e_first[:m] = np.eye(m)
    h_u = 2.0 * (theta.T @ (we[:, None] * theta) + d.T @ (wu[:, None] * d) + np.diag(np.tile(prob.ws, q)))
    cost_map = _cost_map(prob, psi, theta, we, wu, d, e_first, r)

    # Soft output limits: one slack per output that has any finite limit.
    limitable = np.zeros(r, dtype=bool) if prob.limitable is None else np.asarray(prob.limitable, dtype=bool)
    has_high, has_low = np.isfinite(prob.y_high) | limitable, np.isfinite(prob.y_low) | limitable
    soft = np.flatnonzero(has_low | has_high)
    ns = soft.size
    slack_of = {int(i): col for col, i in enumerate(soft)}
    rows_hi = np.array([j * r + i for j in range(p) for i in soft if has_high[i]], dtype=int)
    rows_lo = np.array([j * r + i for j in range(p) for i in soft if has_low[i]], dtype=int)

    def output_rows(rows: np.ndarray, slack_sign: float) -> np.ndarray:
        block = np.zeros((rows.size, qm + ns))
        block[:, :qm] = theta[rows]
        for row, y_row in enumerate(rows):
            block[row, qm + slack_of[int(y_row % r)]] = slack_sign
        return block

    rate_limited = bool(np.any(np.isfinite(prob.du_max)))
    rate = np.hstack([d, np.zeros((qm, ns))]) if rate_limited else np.zeros((0, qm + ns))
    du = np.tile(prob.du_max, q) if rate_limited else np.zeros(0)
    a = np.vstack([rate, output_rows(rows_hi, -1.0), output_rows(rows_lo, 1.0)])  # ŷ − s ≤ yH, ŷ + s ≥ yL
    h = np.zeros((qm + ns, qm + ns))
    h[:qm, :qm] = h_u
    h[qm:, qm:] = 2.0 * prob.slack_quadratic * np.eye(ns)
    return CondensedQp(
        h=h, a=a,
        x_low=np.concatenate([np.tile(prob.u_low, q), np.zeros(ns)]),
        x_high=np.concatenate([np.tile(prob.u_high, q), np.full(ns, np.inf)]),
        a_low=np.concatenate([-du, np.full(rows_hi.size, -np.inf), np.zeros(rows_lo.size)]),
        a_high=np.concatenate([du, np.zeros(rows_hi.size), np.full(rows_lo.size, np.inf)]),
        cost_map=cost_map, slack_cost=np.full(ns, prob.slack_linear), psi=psi, theta=theta, soft=soft,
        n_moves=qm, n_rate=rate.shape[0], psi_high=psi[rows_hi], psi_low=psi[rows_lo],
        y_high_rows=prob.y_high[rows_hi % r], y_low_rows=prob.y_low[rows_lo % r],
        high_outputs=rows_hi % r, low_outputs=rows_lo % r,
    )


class QpInstance(NamedTuple):
    """One scan's QP: min ½ xᵀ h x + fᵀ x, x_low ≤ x ≤ x_high, a_low ≤ a x ≤ a_high."""

    h: np.ndarray
    f: np.ndarray
    a: np.ndarray
    x_low: np.ndarray
    x_high: np.ndarray
    a_low: np.ndarray
    a_high: np.ndarray


@dataclass(frozen=True)
class Scaling:
    """x = var · x̃ and row i of A multiplied by row[i]: H̃ = V H V, Ã = R A V, f̃ = V f."""

    var: np.ndarray
    row: np.ndarray


def condition(qp: CondensedQp) -> tuple[Scaling, np.ndarray, np.ndarray]:
    """The scaling, H̃ and Ã (see the module docstring)."""
    var = 1.0 / np.sqrt(np.diag(qp.h))
    a_var = qp.a * var[None, :]
    norms = np.linalg.norm(a_var, axis=1)
    row = np.divide(1.0, norms, out=np.ones_like(norms), where=norms > 0)
    return Scaling(var, row), qp.h * var[:, None] * var[None, :], a_var * row[:, None]
