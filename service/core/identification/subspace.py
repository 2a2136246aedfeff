"""Subspace identification by canonical variate analysis (CVA, Larimore's form).

With past p(t) = [y(t−1) … y(t−h); u(t−1) … u(t−h)] and future outputs
f(t) = [y(t) … y(t+h−1)], both first cleared of the future inputs by regression, the
canonical correlations of (future, past) rank the state directions; the state is the
leading canonical variates of the past, x(t) = Vₙᵀ Σpp^(−1/2) p(t). (Φ, Γ, C) follow by
least squares on the state sequence (no direct feedthrough), and (K, Ve) from the
residual covariances through the Riccati equation (METHOD.md §1):

    P = dare(Φᵀ, Cᵀ, Q, R, s=S),  K = (Φ P Cᵀ + S)(C P Cᵀ + R)⁻¹.

The order is chosen by AIC on the predictor's innovations unless fixed.
"""

from __future__ import annotations

import numpy as np
from scipy import linalg

from service.core.identification.estimate import Estimate, aic, innovation_covariance, is_stable


def min_samples(horizon: int, m: int, r: int) -> int:
    """Shortest record for horizon h: the regression on [past; future inputs] must be well
    over-determined (at least 10 columns per regressor)."""
    return 2 * horizon + 10 * horizon * (2 * m + r)


def _block_rows(z: np.ndarray, start: int, count: int, cols: int, reverse: bool) -> np.ndarray:
    """Rows z(t+start+i) for i in range(count) (or reversed), stacked; columns t = 0…cols−1."""
    idx = range(count - 1, -1, -1) if reverse else range(count)
    return np.vstack([z[start + i: start + i + cols].T for i in idx])


def _inv_chol(s: np.ndarray) -> np.ndarray:
    """L⁻¹ with L Lᵀ = s (s regularised by a relative 1e-10 ridge against rank deficiency)."""
    ridge = 1e-10 * np.trace(s) / s.shape[0]
    return linalg.solve_triangular(linalg.cholesky(s + ridge * np.eye(s.shape[0]), lower=True),
                                   np.eye(s.shape[0]), lower=True)


def _riccati_gain(phi: np.ndarray, c: np.ndarray, q: np.ndarray, s: np.ndarray,
                  r: np.ndarray) -> np.ndarray:
    p = linalg.solve_discrete_are(phi.T, c.T, q, r, s=s)
    return (phi @ p @ c.T + s) @ np.linalg.inv(c @ p @ c.T + r)


def _fit_order(x: np.ndarray, u: np.ndarray, y: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
    """(Φ, Γ, C, K) of order n from the state sequence x (rows t = 0…T), inputs and outputs."""
    x0, x1 = x[:-1, :n], x[1:, :n]
    ut, yt = u[: x0.shape[0]], y[: x0.shape[0]]
    c, *_ = np.linalg.lstsq(x0, yt, rcond=None)
    ab, *_ = np.linalg.lstsq(np.hstack([x0, ut]), x1, rcond=None)
    phi, gamma = ab[:n].T, ab[n:].T
    c = c.T
    w = x1 - x0 @ phi.T - ut @ gamma.T
    v = yt - x0 @ c.T
    cnt = x0.shape[0]
    q, s, rr = w.T @ w / cnt, w.T @ v / cnt, v.T @ v / cnt
    return phi, gamma, c, _riccati_gain(phi, c, q, s, rr)


def identify(u: np.ndarray, y: np.ndarray, horizon: int, order: int | None = None,
             max_order: int | None = None) -> Estimate:
    """CVA estimate from deviation data u (N, m), y (N, r).

    `horizon` h is the past/future window; the order is `order` if given, else the AIC
    minimiser over 1…max_order (default min(h·r, 12)) among stable, solvable candidates.
    """
    n_s, m = u.shape
    r = y.shape[1]
    cols = n_s - 2 * horizon + 1
    # Columns t ↦ time t + h; the state sequence runs one step further (t + h … N).
    past = np.vstack([_block_rows(y, 0, horizon, cols + 1, reverse=True),
                      _block_rows(u, 0, horizon, cols + 1, reverse=True)])
    fut_y = _block_rows(y, horizon, horizon, cols, reverse=False)
    fut_u = _block_rows(u, horizon, horizon, cols, reverse=False)

    def clear(z: np.ndarray) -> np.ndarray:  # residual of z regressed on the future inputs
        coef, *_ = np.linalg.lstsq(fut_u.T, z.T, rcond=None)
        return z - (fut_u.T @ coef).T

    pr, fr = clear(past[:, :cols]), clear(fut_y)
    lp_i = _inv_chol(pr @ pr.T / cols)
    lf_i = _inv_chol(fr @ fr.T / cols)
    _, sv, vt = linalg.svd(lf_i @ (fr @ pr.T / cols) @ lp_i.T)
    x = (vt @ lp_i @ past).T  # all canonical variates of the past, (cols + 1, rows)
    uo, yo = u[horizon: horizon + cols], y[horizon: horizon + cols]

    limit = min(max_order or min(horizon * r, 12), sv.size)
    candidates = [order] if order is not None else list(range(1, limit + 1))
    table = []
    best = None
    for n in candidates:
        try:
            phi, gamma, c, k = _fit_order(x, uo, yo, n)
        except (np.linalg.LinAlgError, ValueError) as err:
            table.append({"order": n, "status": f"no Riccati solution: {err}"})
            continue
        ok = is_stable(phi) and is_stable(phi - k @ c)
        ve = innovation_covariance(phi, gamma, c, k, u, y, skip=horizon)
        crit = aic(ve, n_s - horizon, n, m)
        table.append({"order": n, "aic": round(crit, 3), "stable": ok})
        if ok and (best is None or crit < best[0]):
            best = (crit, n, phi, gamma, c, k, ve)
    report = {
        "method": "subspace (CVA)",
        "horizon": horizon,
        "canonical_correlations": [round(float(s), 6) for s in sv[: max(limit, 12)]],
        "order_selection": "fixed by user" if order is not None else f"AIC over 1…{limit}",
        "orders": table,
    }
    if best is None:
        raise ValueError(f"subspace: no stable model among orders {candidates}: {table}")
    _, n, phi, gamma, c, k, ve = best
    report["order"] = n
    return Estimate(phi, gamma, c, k, ve, report)
