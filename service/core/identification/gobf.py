"""The paper's route (Part I): generalised orthonormal basis filters, noise model, reduction.

Basis (Takenaka–Malmquist): for poles ξ₁…ξₙ (complex ones in conjugate pairs) the
functions √(1−|ξⱼ|²)/(z−ξⱼ) ∏_{i<j} (1−ξ̄ᵢ z)/(z−ξᵢ) are orthonormal. They are realised
as a cascade of all-pass sections — one first-order section per real pole, one
second-order section per complex pair — each in balanced (orthogonal) form, so that the
cascade's states are the orthonormal basis signals and its system matrix is orthogonal.

Model, one basis per input (deterministic part, output-error) and one per output
residual (noise part, a GOBF autoregression):

    y = Θ_d x_d + v,             x_d(k+1) = A_d x_d + B_d u
    v = Θ_n x_n + e,             x_n(k+1) = A_n x_n + B_n v = (A_n + B_n Θ_n) x_n + B_n e

For given poles Θ is linear least squares; the poles are refined by nonlinear least
squares on the residual with Θ eliminated (variable projection). The combined
innovations form, Φ = blkdiag(A_d, A_n + B_n Θ_n), Γ = [B_d; 0], C = [Θ_d Θ_n],
K = [0; B_n], has the stable predictor Φ − KC (block triangular with A_d, A_n), and is
reduced to minimal order by balanced truncation (`reduction.truncate`; order by AIC
among reductions whose Φ and predictor are both stable).
"""

from __future__ import annotations

import numpy as np
from scipy import linalg, optimize, signal

from service.core.identification.estimate import Estimate, aic, innovation_covariance, is_stable
from service.core.identification.reduction import truncate

Section = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _section(pole: complex) -> Section:
    """Orthogonal realisation (A, B, C, D) of the real all-pass section of one pole (pair)."""
    if abs(pole.imag) == 0.0:
        a = pole.real
        s = np.sqrt(1.0 - a * a)
        return np.array([[a]]), np.array([[s]]), np.array([[s]]), np.array([[-a]])
    d1, d2 = -2.0 * pole.real, abs(pole) ** 2
    a, b, c, d = signal.tf2ss([d2, d1, 1.0], [1.0, d1, d2])
    # For an all-pass the observability Gramian is the inverse of the controllability one,
    # so T = L⁻¹ with L Lᵀ = Wc balances it (both Gramians become I).
    lc = linalg.cholesky(linalg.solve_discrete_lyapunov(a, b @ b.T), lower=True)
    ti = linalg.inv(lc)
    return ti @ a @ lc, ti @ b, c @ lc, d


def basis(poles: list[complex]) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the cascade: the states of x(k+1) = A x + B w are the basis signals of w."""
    a = np.zeros((0, 0))
    b = np.zeros((0, 1))
    c = np.zeros((1, 0))
    d = np.ones((1, 1))
    for p in poles:
        a2, b2, c2, d2 = _section(p)
        n1, n2 = a.shape[0], a2.shape[0]
        a = np.block([[a, np.zeros((n1, n2))], [b2 @ c, a2]])
        b = np.vstack([b, b2 @ d])
        c = np.hstack([d2 @ c, c2])
        d = d2 @ d
    return a, b


def filter_basis(poles: list[complex], w: np.ndarray) -> np.ndarray:
    """Basis signals of the scalar sequence w (N,), columns in the order of `basis` states.

    Same recursion as `basis`, section by section with lfilter (the inner loop of the pole
    search): a section's states from its input, its all-pass output C x + D w feeds the next.
    """
    cols = []
    for p in poles:
        a, b, c, d = _section(p)
        if a.shape[0] == 1:
            xs = [signal.lfilter([0.0, b[0, 0]], [1.0, -a[0, 0]], w)]
        else:
            # (zI − A)⁻¹ B through the adjugate of the 2 × 2 matrix zI − A.
            den = [1.0, -np.trace(a), np.linalg.det(a)]
            xs = [signal.lfilter([0.0, b[0, 0], a[0, 1] * b[1, 0] - a[1, 1] * b[0, 0]], den, w),
                  signal.lfilter([0.0, b[1, 0], a[1, 0] * b[0, 0] - a[0, 0] * b[1, 0]], den, w)]
        cols += xs
        w = c[0] @ np.vstack(xs) + d[0, 0] * w
    return np.column_stack(cols)


# Poles are searched in unconstrained coordinates that keep them inside the unit disc:
# real ξ = tanh(a); complex ξ = ρ e^{iω}, ρ = logistic(b), ω = π logistic(c).
def _logistic(z: float) -> float:
    return 1.0 / (1.0 + np.exp(-z))


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


def _to_params(poles: list[complex]) -> list[float]:
    out: list[float] = []
    for p in poles:
        if p.imag == 0:
            out.append(float(np.arctanh(np.clip(p.real, -0.999999, 0.999999))))
        else:
            out += [_logit(min(abs(p), 0.999999)), _logit(np.angle(p) / np.pi)]
    return out


def _from_params(kinds: list[bool], theta: np.ndarray) -> list[complex]:
    poles, i = [], 0
    for is_complex in kinds:
        if is_complex:
            poles.append(complex(_logistic(theta[i]) * np.exp(1j * np.pi * _logistic(theta[i + 1]))))
            i += 2
        else:
            poles.append(complex(np.tanh(theta[i])))
            i += 1
    return poles


def _regressors(pole_sets: list[list[complex]], signals: np.ndarray) -> np.ndarray:
    return np.hstack([filter_basis(p, signals[:, j]) for j, p in enumerate(pole_sets)])


def _project(reg: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    theta, *_ = np.linalg.lstsq(reg, target, rcond=None)
    return theta, target - reg @ theta


def refine(pole_sets: list[list[complex]], signals: np.ndarray, target: np.ndarray,
           max_evaluations: int = 400) -> tuple[list[list[complex]], np.ndarray, np.ndarray, dict]:
    """Nonlinear least squares over the poles (Θ eliminated); a pole's kind (real or pair)
    is kept. Returns (poles, Θ, residual, report)."""
    kinds = [[p.imag != 0 for p in ps] for ps in pole_sets]
    sizes = [sum(2 if k else 1 for k in ks) for ks in kinds]
    split = np.cumsum(sizes)[:-1]

    def unpack(theta: np.ndarray) -> list[list[complex]]:
        return [_from_params(k, t) for k, t in zip(kinds, np.split(theta, split), strict=True)]

    def residual(theta: np.ndarray) -> np.ndarray:
        return _project(_regressors(unpack(theta), signals), target)[1].ravel()

    start = np.array([v for ps in pole_sets for v in _to_params(ps)])
    cost0 = 0.5 * float(np.sum(residual(start) ** 2))
    sol = optimize.least_squares(residual, start, method="trf", max_nfev=max_evaluations,
                                 x_scale="jac", diff_step=1e-6)
    poles = unpack(sol.x)
    theta, res = _project(_regressors(poles, signals), target)
    return poles, theta, res, {
        "initial_cost": cost0, "final_cost": float(sol.cost), "evaluations": int(sol.nfev),
        "poles": [[_fmt(p) for p in ps] for ps in poles],
    }


def _fmt(p: complex) -> str:
    return f"{p.real:.6g}" if p.imag == 0 else f"{p.real:.6g}±{abs(p.imag):.6g}j"


def min_samples(pole_sets: list[list[complex]], noise_poles: list[complex], r: int) -> int:
    """At least 20 samples per least-squares parameter of the larger of the two regressions."""
    n_det = sum(2 if p.imag else 1 for ps in pole_sets for p in ps)
    n_noise = r * sum(2 if p.imag else 1 for p in noise_poles)
    return 20 * max(n_det, n_noise)


def identify(u: np.ndarray, y: np.ndarray, poles: list[list[complex]], noise_poles: list[complex],
             order: int | None = None, refine_poles: bool = True) -> Estimate:
    """GOBF estimate from deviation data u (N, m), y (N, r).

    `poles[j]` are the initial poles of input j's basis (a complex entry stands for its
    conjugate pair), `noise_poles` those of each output residual's basis. The reduced
    order is `order` if given, else the AIC minimiser among stable reductions.
    """
    m, r = u.shape[1], y.shape[1]
    if len(poles) != m:
        raise ValueError(f"gobf: {len(poles)} pole sets for {m} inputs")
    report: dict = {"method": "GOBF (output error + GOBF-AR noise model, balanced truncation)"}
    if refine_poles:
        poles, theta_d, v, report["deterministic_refinement"] = refine(poles, u, y)
    else:
        theta_d, v = _project(_regressors(poles, u), y)
    noise_sets = [noise_poles] * r
    if refine_poles:
        noise_sets, theta_n, _, report["noise_refinement"] = refine(noise_sets, v, v)
    else:
        theta_n, _ = _project(_regressors(noise_sets, v), v)

    det = [basis(p) for p in poles]
    noi = [basis(p) for p in noise_sets]
    a_d = linalg.block_diag(*[a for a, _ in det])
    b_d = linalg.block_diag(*[b for _, b in det])
    a_n = linalg.block_diag(*[a for a, _ in noi])
    b_n = linalg.block_diag(*[b for _, b in noi])
    phi_n = a_n + b_n @ theta_n.T
    nd, nn = a_d.shape[0], a_n.shape[0]
    phi = linalg.block_diag(a_d, phi_n)
    gamma = np.vstack([b_d, np.zeros((nn, m))])
    c = np.hstack([theta_d.T, theta_n.T])
    k = np.vstack([np.zeros((nd, r)), b_n])
    report["full_order"] = nd + nn
    if not is_stable(phi_n):
        raise ValueError(
            f"gobf: the noise model A_n + B_n Θ_n is unstable (spectral radius "
            f"{np.max(np.abs(np.linalg.eigvals(phi_n))):.4g}); use fewer or different noise poles"
        )

    best = _reduce(phi, gamma, c, k, u, y, order, report)
    n, pr, gr, cr, kr, ve = best
    report["order"] = n
    return Estimate(pr, gr, cr, kr, ve, report)


def _reduce(phi: np.ndarray, gamma: np.ndarray, c: np.ndarray, k: np.ndarray, u: np.ndarray, y: np.ndarray,
            order: int | None, report: dict) -> tuple:
    """Balanced truncation to `order`, else to the AIC minimiser among the reductions whose Φ and Φ − KC
    are stable; (n, Φ, Γ, C, K, Ve). The Hankel singular values and the table go in `report`."""
    m = u.shape[1]
    (_, _, _, _), hsv = truncate(phi, gamma, c, k)
    report["hankel_singular_values"] = [float(f"{s:.6g}") for s in hsv[:30]]
    candidates = [order] if order is not None else list(range(1, hsv.size + 1))
    skip = min(100, u.shape[0] // 10)
    table, best = [], None
    for n in candidates:
        (pr, gr, cr, kr), _ = truncate(phi, gamma, c, k, n)
        ok = is_stable(pr) and is_stable(pr - kr @ cr)
        ve = innovation_covariance(pr, gr, cr, kr, u, y, skip)
        crit = aic(ve, u.shape[0] - skip, n, m)
        table.append({"order": n, "aic": round(crit, 3), "stable": ok})
        if ok and (best is None or crit < best[0]):
            best = (crit, n, pr, gr, cr, kr, ve)
    report["order_selection"] = "fixed by user" if order is not None else f"AIC over 1…{hsv.size}"
    report["orders"] = table
    if best is None:
        raise ValueError(f"gobf: no reduction with a stable Φ among orders {candidates}")
    return best[1:]
