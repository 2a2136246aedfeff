"""MPC against independent computations: brute-force predictions with least squares, the KKT conditions
of an independently built QP with active limits, and a property test that limits are never violated."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import nnls

from service.core.estimator import Predictor, augment
from service.core.mpc import Mpc, MpcConfig, MpcProblem, MpcStatus
from service.core.synthetic import csth_like, random_stable_model, scp_like


def simulate_predictions(aug, z, moves, p):
    """ŷ(k+1..k+p|k) by stepping the augmented model, inputs held after the last move."""
    x = z + aug.gamma @ moves[0]
    ys = [aug.c @ x]
    for j in range(1, p):
        x = aug.phi @ x + aug.gamma @ moves[min(j, len(moves) - 1)]
        ys.append(aug.c @ x)
    return np.array(ys)


def least_squares_form(aug, prob, z, y, r, u_prev):
    """J(U) = ‖A U − b‖² and ŷ = base + M U, built from simulation and METHOD.md §3, independently of Mpc."""
    p, q, m = prob.p, prob.q, aug.gamma.shape[1]
    j = np.arange(1, p + 1)[:, None]
    yr = y + (1.0 - prob.alpha**j) * (r - y)
    base = simulate_predictions(aug, z, np.zeros((q, m)), p)
    cols = []
    for i in range(q * m):
        e = np.zeros(q * m)
        e[i] = 1.0
        cols.append((simulate_predictions(aug, z, e.reshape(q, m), p) - base).reshape(-1))
    m_y = np.array(cols).T
    d = np.eye(q * m) - np.eye(q * m, k=-m)
    e_prev = np.zeros(q * m)
    e_prev[:m] = u_prev
    sw_e, sw_u = np.sqrt(np.tile(prob.we, p)), np.sqrt(np.tile(prob.wu, q))
    a = np.vstack([sw_e[:, None] * m_y, sw_u[:, None] * d])
    b = np.concatenate([sw_e * (yr - base).reshape(-1), sw_u * e_prev])
    return a, b, base, m_y, d, e_prev


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_unconstrained_move_equals_least_squares_solution(solver):
    model, cfg = csth_like(seed=4)
    cfg = cfg.model_copy(update=dict(u_low=None, u_high=None, setpoint_filter=[0.5, 0.8], eps=1e-9, solver=solver))
    aug = augment(model, "ssmpc-b", 1e-4)
    prob = MpcProblem.from_config(cfg, model)
    mpc = Mpc(aug, prob)
    rng = np.random.default_rng(0)
    z, y, r, u_prev = rng.normal(size=aug.na), rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
    res = mpc.solve(z, y, r, u_prev)
    assert res.status is MpcStatus.SOLVED
    a, b, *_ = least_squares_form(aug, prob, z, y, r, u_prev)
    u_ls = np.linalg.lstsq(a, b, rcond=None)[0]
    np.testing.assert_allclose(res.u, u_ls[:2], rtol=1e-5, atol=1e-6)


def independent_qp(aug, prob, z, y, r, u_prev):
    """The scan's QP in x = [U; s], as G x ≤ h, from simulation and METHOD.md §3 alone (not from Mpc):
    cost ‖A U − b‖² + ρ1 Σ s + ρ2 Σ s², hard input and rate limits, ŷ − s ≤ yH and ŷ + s ≥ yL per limited output."""
    a, b, base, m_y, d, e_prev = least_squares_form(aug, prob, z, y, r, u_prev)
    p, q, m, n_out = prob.p, prob.q, aug.gamma.shape[1], aug.c.shape[0]
    soft = [i for i in range(n_out) if np.isfinite(prob.y_low[i]) or np.isfinite(prob.y_high[i])]
    nu, ns = q * m, len(soft)
    hess = np.zeros((nu + ns, nu + ns))
    hess[:nu, :nu] = 2 * a.T @ a
    hess[nu:, nu:] = 2 * prob.slack_quadratic * np.eye(ns)
    grad0 = np.concatenate([-2 * a.T @ b, np.full(ns, prob.slack_linear)])
    rows, rhs, is_limit = [], [], []

    def add(row_u, row_s, bound, limit=True):
        rows.append(np.concatenate([row_u, row_s]))
        rhs.append(bound)
        is_limit.append(limit)

    eye_u = np.eye(nu)
    for i in range(nu):
        add(eye_u[i], np.zeros(ns), np.tile(prob.u_high, q)[i])
        add(-eye_u[i], np.zeros(ns), -np.tile(prob.u_low, q)[i])
        add(d[i], np.zeros(ns), np.tile(prob.du_max, q)[i] + e_prev[i])
        add(-d[i], np.zeros(ns), np.tile(prob.du_max, q)[i] - e_prev[i])
    for col, i in enumerate(soft):
        unit = np.eye(ns)[col]
        add(np.zeros(nu), -unit, 0.0, limit=False)  # s ≥ 0
        for j in range(p):
            if np.isfinite(prob.y_high[i]):
                add(m_y[j * n_out + i], -unit, prob.y_high[i] - base[j, i])
            if np.isfinite(prob.y_low[i]):
                add(-m_y[j * n_out + i], -unit, base[j, i] - prob.y_low[i])
    g, h = np.array(rows), np.array(rhs)
    finite = np.isfinite(h)
    return hess, grad0, g[finite], h[finite], np.array(is_limit)[finite]


def kkt_certificate(hess, grad0, g, h, x, active_tol=1e-7):
    """Bound on ‖x − x*‖ for the strictly convex QP min ½xᵀHx + grad0ᵀx s.t. G x ≤ h, checked from the KKT
    conditions alone: multipliers λ ≥ 0 on the rows active at x (non-negative least squares), the stationarity
    residual ρ; x is then the exact optimum of the problem with cost grad0 − ρ, so ‖x − x*‖ ≤ ‖ρ‖ / λmin(H).
    Returns (that bound, largest constraint violation, the active rows)."""
    slack = g @ x - h
    active = slack > -active_tol
    _, residual = nnls(g[active].T, -(hess @ x + grad0), maxiter=50 * g.shape[1])
    return residual / np.linalg.eigvalsh(hess)[0], float(slack.max()), active


def closed_loop_problems(size, seeds, scans=60):
    """QPs met in closed loop on synthetic plants with input, rate and output limits active at times:
    yields (mpc, aug, prob, z, y, r, u_prev) just before each solve."""
    for seed in seeds:
        model, cfg = (csth_like if size == "csth" else scp_like)(seed=seed)
        if size == "csth":  # tighter limits and a shorter horizon (the independent QP is built by simulation)
            cfg = cfg.model_copy(update=dict(prediction_horizon=60, u_low=[-1.0, -1.0], u_high=[1.0, 1.0],
                                             du_max=[0.15, 0.15], y_high=[0.4, None]))
        aug = augment(model, "ssmpc-a", 1e-4)
        prob = MpcProblem.from_config(cfg, model)
        mpc, pred = Mpc(aug, prob), Predictor(aug)
        rng = np.random.default_rng(seed)
        x, u = np.zeros(model.n), np.zeros(model.m)
        r = np.zeros(model.r)
        for k in range(scans):
            if k % 20 == 0:
                r = rng.uniform(-0.8, 0.8, size=model.r)
            e = rng.normal(scale=0.05, size=model.r)
            y = model.c @ x + e
            _, z = pred.innovate(y)
            yield mpc, aug, prob, z, y, r, u
            u = mpc.last_solution[: model.m] if mpc.last_solution is not None else u
            pred.commit(z, u)
            x = model.phi @ x + model.gamma @ u + model.k @ e


@pytest.mark.parametrize("size", ["csth", "scp"])
def test_constrained_move_is_the_exact_optimum_by_its_kkt_conditions(size):
    """Every move, over closed-loop scans of several plants with input, rate and output limits active, is the
    optimum of the independently built QP to 1e-6, proven from the KKT conditions (no second solver)."""
    active_rows = []
    for mpc, aug, prob, z, y, r, u_prev in closed_loop_problems(size, seeds=[1, 2, 3]):
        res = mpc.solve(z, y, r, u_prev)
        assert res.status is MpcStatus.SOLVED
        hess, grad0, g, h, is_limit = independent_qp(aug, prob, z, y, r, u_prev)
        bound, violation, active = kkt_certificate(hess, grad0, g, h, mpc.last_solution)
        assert violation < 1e-7
        assert bound < 1e-6
        np.testing.assert_allclose(res.u, mpc.last_solution[: aug.gamma.shape[1]], atol=1e-9)
        active_rows.append(int(np.sum(active & is_limit)))
    # Limits were active in a good share of the scans, otherwise the test would not exercise them.
    assert np.mean(np.array(active_rows) > 0) > 0.25


def test_kkt_certificate_rejects_a_move_that_is_not_optimal():
    mpc, aug, prob, z, y, r, u_prev = next(iter(closed_loop_problems("scp", seeds=[1], scans=1)))
    mpc.solve(z, y, r, u_prev)
    hess, grad0, g, h, _ = independent_qp(aug, prob, z, y, r, u_prev)
    off = mpc.last_solution.copy()
    off[0] += 1e-3 * np.sign(-off[0] or 1.0)  # inside the box, away from the optimum
    assert kkt_certificate(hess, grad0, g, h, off)[0] > 1e-5


def test_soft_output_limit_is_exact_when_it_can_be_met_and_still_gives_a_move_when_not():
    model, cfg = scp_like(seed=2)
    aug = augment(model, "cmpc")
    prob = MpcProblem.from_config(cfg.model_copy(update=dict(eps=1e-8)), model)
    mpc = Mpc(aug, prob)
    # A setpoint beyond the y1 limit: the limit wins (it can be met), no slack used.
    res = mpc.solve(np.zeros(aug.na), np.zeros(3), np.array([0.8, 0.0, 0.0]), np.zeros(3))
    for _ in range(60):
        res = mpc.solve(np.zeros(aug.na), np.zeros(3), np.array([0.8, 0.0, 0.0]), np.zeros(3))
    yhat = mpc.predicted_outputs(np.zeros(aug.na))
    assert res.status is MpcStatus.SOLVED and np.all(res.slack < 1e-5)
    assert np.max(yhat[:, 0]) <= 0.5 + 1e-4
    # A state far outside the limits that no move can fix in time: a finite move all the same.
    far = np.zeros(aug.na)
    far[-3] = 5.0  # output bias state of y1: ŷ1 = 5 over the whole horizon
    res = mpc.solve(far, np.array([5.0, 0, 0]), np.zeros(3), np.zeros(3))
    assert res.status is MpcStatus.SOLVED
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= 0.05 + 1e-12)
    assert res.slack[0] > 1.0


def test_solver_failure_gives_the_previous_plans_next_move_not_nan():
    model, cfg = scp_like(seed=3)
    aug = augment(model, "ssmpc-b")
    good = Mpc(aug, MpcProblem.from_config(cfg, model))
    z, y, r = np.zeros(aug.na), np.zeros(3), np.array([0.3, -0.2, 0.0])
    first = good.solve(z, y, r, np.zeros(3))
    plan_next = good.last_solution[3:6].copy()
    starved = Mpc(aug, MpcProblem.from_config(cfg.model_copy(update=dict(max_iter=1)), model))
    res = starved.solve(z, y, r, np.zeros(3))  # no plan yet: hold
    assert res.status is MpcStatus.FALLBACK and res.solver_status != "solved"
    np.testing.assert_array_equal(res.u, np.zeros(3))
    starved._plan = good._plan.copy()  # as if the last scan had solved
    res = starved.solve(z, y, r, first.u)
    assert res.status is MpcStatus.FALLBACK
    lo, hi = np.maximum(-0.5, first.u - 0.05), np.minimum(0.5, first.u + 0.05)
    np.testing.assert_allclose(res.u, np.clip(plan_next, lo, hi))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 100_000),
    umax=st.floats(0.05, 2.0),
    dumax=st.floats(0.01, 1.0),
    scale=st.floats(0.0, 10.0),
    formulation=st.sampled_from(["cmpc", "ssmpc-a", "ssmpc-b", "ssmpc-c"]),
    solver=st.sampled_from(["daqp", "osqp"]),
)
def test_moves_never_violate_input_and_rate_limits(seed, umax, dumax, scale, formulation, solver):
    rng = np.random.default_rng(seed)
    model = random_stable_model(rng, n=int(rng.integers(2, 7)), m=2, r=2)
    cfg = MpcConfig(prediction_horizon=20, control_horizon=4, we=[1.0, 0.5], wu=[0.1, 0.1],
                    u_low=[-umax, -umax], u_high=[umax, umax], du_max=[dumax, dumax], y_high=[0.5, None],
                    solver=solver)
    aug = augment(model, formulation)
    mpc = Mpc(aug, MpcProblem.from_config(cfg, model))
    pred = Predictor(aug)
    u = np.clip(rng.normal(size=2), -umax, umax)
    for _ in range(5):
        y = scale * rng.normal(size=2)
        _, z = pred.innovate(y)
        res = mpc.solve(z, y, scale * rng.normal(size=2), u)
        assert np.all(np.isfinite(res.u))
        assert np.all(np.abs(res.u) <= umax + 1e-12)
        assert np.all(np.abs(res.u - u) <= dumax + 1e-12)
        pred.commit(z, res.u)
        u = res.u


@pytest.mark.parametrize("size", ["csth", "scp"])
def test_no_fallback_on_feasible_problems_from_the_first_scan(size):
    """The QP here is always feasible (soft output limits, u_prev within limits): a fallback would be a defect."""
    statuses = [mpc.solve(z, y, r, u_prev).status for mpc, _, _, z, y, r, u_prev
                in closed_loop_problems(size, seeds=[4, 5], scans=150)]
    assert statuses.count(MpcStatus.FALLBACK) == 0
