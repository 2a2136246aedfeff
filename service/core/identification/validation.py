"""Model validation: prediction on data, fit figures, residual tests, step responses.

All functions work in deviation variables (data minus the model's u0, y0 is done by
`deviations`). The predictor is the model's own Kalman predictor
x̂(k+1) = Φ x̂ + Γ u + K (y − C x̂), started at x̂ = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from apc_common.model import InnovationsModel, spectral_radius
from service.core.identification.data import Dataset

# 99 % two-sided bound of a sample correlation of a white sequence: ±2.58/√N.
Z99 = 2.58


def one_step_states(phi: np.ndarray, gamma: np.ndarray, c: np.ndarray, k: np.ndarray,
                    u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Predictor states x̂(t|t−1), t = 0…N−1, rows of an (N, n) array."""
    a = phi - k @ c
    b = np.hstack([gamma, k])
    w = np.hstack([u, y]) @ b.T
    x = np.zeros((u.shape[0], phi.shape[0]))
    for t in range(u.shape[0] - 1):
        x[t + 1] = a @ x[t] + w[t]
    return x


def one_step_errors(phi: np.ndarray, gamma: np.ndarray, c: np.ndarray, k: np.ndarray,
                    u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Innovations e(t) = y(t) − C x̂(t|t−1) of the predictor run on (u, y)."""
    return y - one_step_states(phi, gamma, c, k, u, y) @ c.T


def deviations(model: InnovationsModel, data: Dataset) -> tuple[np.ndarray, np.ndarray]:
    if tuple(data.input_names) != model.input_names or tuple(data.output_names) != model.output_names:
        raise ValueError(
            f"data signals {data.input_names}->{data.output_names} do not match the model's "
            f"{model.input_names}->{model.output_names}"
        )
    return data.u - model.u0, data.y - model.y0


def k_step_prediction(model: InnovationsModel, u: np.ndarray, y: np.ndarray, steps: int) -> np.ndarray:
    """ŷ(t|t−steps): the predictor state at t−steps+1 propagated with the inputs only.

    Rows t < steps − 1 have no such prediction and repeat the deterministic start (x̂ = 0).
    `steps` ≥ N gives the pure simulation from x = 0 (no output feedback at all).
    """
    n_s = u.shape[0]
    x = one_step_states(model.phi, model.gamma, model.c, model.k, u, y)
    if steps >= n_s:
        x[:] = 0.0
        for t in range(n_s - 1):
            x[t + 1] = model.phi @ x[t] + model.gamma @ u[t]
        return x @ model.c.T
    # Row t of `xs` starts as x̂(t|t−1) and is moved forward one input at a time.
    xs = x.copy()
    for j in range(steps - 1):
        ushift = np.zeros_like(u)
        ushift[: n_s - j] = u[j:]
        xs = xs @ model.phi.T + ushift @ model.gamma.T
    out = np.zeros_like(y)
    out[steps - 1:] = xs[: n_s - steps + 1] @ model.c.T
    return out


def nrmse_fit(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """Fit % per output: 100 (1 − ‖y − ŷ‖ / ‖y − ȳ‖)."""
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    return 100.0 * (1.0 - np.linalg.norm(y - yhat, axis=0) / np.where(den > 0, den, 1.0))


def correlation(a: np.ndarray, b: np.ndarray, lags: int) -> np.ndarray:
    """Normalised cross-correlation ρ_ab(τ) = Σ a(t+τ) b(t) / (N σa σb), τ = 0…lags."""
    a = a - a.mean()
    b = b - b.mean()
    n = a.size
    den = np.sqrt(np.dot(a, a) * np.dot(b, b)) or 1.0
    return np.array([np.dot(a[tau:], b[: n - tau]) / den for tau in range(lags + 1)])


@dataclass(frozen=True)
class ResidualTests:
    """Whiteness (autocorrelation lags 1…L) and residual–input independence (lags 0…L)."""

    lags: int
    bound: float  # Z99/√N
    auto_outside: tuple[int, ...]  # per output, number of lags outside ±bound
    auto_max: tuple[float, ...]
    ljung_box_p: tuple[float, ...]  # per output
    cross_outside: tuple[tuple[int, ...], ...]  # [output][input]
    cross_max: tuple[tuple[float, ...], ...]


def residual_tests(e: np.ndarray, u: np.ndarray, lags: int = 25) -> ResidualTests:
    n_s = e.shape[0]
    bound = Z99 / np.sqrt(n_s)
    auto = [correlation(e[:, i], e[:, i], lags)[1:] for i in range(e.shape[1])]
    q = [n_s * (n_s + 2) * float(np.sum(r**2 / (n_s - np.arange(1, lags + 1)))) for r in auto]
    cross = [[correlation(e[:, i], u[:, j], lags) for j in range(u.shape[1])] for i in range(e.shape[1])]
    return ResidualTests(
        lags=lags,
        bound=float(bound),
        auto_outside=tuple(int(np.sum(np.abs(r) > bound)) for r in auto),
        auto_max=tuple(float(np.max(np.abs(r))) for r in auto),
        ljung_box_p=tuple(float(stats.chi2.sf(qi, lags)) for qi in q),
        cross_outside=tuple(tuple(int(np.sum(np.abs(r) > bound)) for r in row) for row in cross),
        cross_max=tuple(tuple(float(np.max(np.abs(r))) for r in row) for row in cross),
    )


def step_response(model: InnovationsModel, samples: int) -> np.ndarray:
    """Unit step responses, (samples, r, m): output i at time t after a unit step on input j at 0."""
    out = np.zeros((samples, model.r, model.m))
    x = np.zeros((model.n, model.m))
    for t in range(samples):
        out[t] = model.c @ x
        x = model.phi @ x + model.gamma
    return out


def dc_gain(model: InnovationsModel) -> np.ndarray:
    """Steady-state gain C (I − Φ)⁻¹ Γ, (r, m)."""
    return model.c @ np.linalg.solve(np.eye(model.n) - model.phi, model.gamma)


@dataclass(frozen=True)
class Validation:
    """Figures of a model on one data set."""

    source: str
    n_samples: int
    fit_one_step: tuple[float, ...]
    fit_multi_step: tuple[float, ...]
    multi_steps: int
    fit_simulation: tuple[float, ...]
    residual_std: tuple[float, ...]
    tests: ResidualTests
    simulation_error_std: tuple[float, ...] = ()  # of y − the simulation from the inputs alone

    def as_dict(self) -> dict:
        t = self.tests
        return {
            "data": self.source, "samples": self.n_samples,
            "fit_one_step_pct": [round(v, 3) for v in self.fit_one_step],
            f"fit_{self.multi_steps}_step_pct": [round(v, 3) for v in self.fit_multi_step],
            "fit_simulation_pct": [round(v, 3) for v in self.fit_simulation],
            "residual_std": [float(f"{v:.6g}") for v in self.residual_std],
            "whiteness": {
                "lags": t.lags, "bound": round(t.bound, 5), "lags_outside": list(t.auto_outside),
                "max_abs_autocorr": [round(v, 4) for v in t.auto_max],
                "ljung_box_p": [float(f"{v:.4g}") for v in t.ljung_box_p],
            },
            "residual_input_cross": {
                "lags_outside": [list(r) for r in t.cross_outside],
                "max_abs_crosscorr": [[round(v, 4) for v in r] for r in t.cross_max],
            },
        }


def validate(model: InnovationsModel, data: Dataset, multi_steps: int = 10, lags: int = 25) -> Validation:
    """One-step, `multi_steps`-step and simulation fit, and residual tests, of `model` on `data`."""
    u, y = deviations(model, data)
    e = one_step_errors(model.phi, model.gamma, model.c, model.k, u, y)
    skip = min(multi_steps, y.shape[0] // 10)  # transient of x̂(0) = 0 left out of every figure
    ym = k_step_prediction(model, u, y, multi_steps)
    ys = k_step_prediction(model, u, y, y.shape[0])
    return Validation(
        source=data.source,
        n_samples=data.n_samples,
        fit_one_step=tuple(nrmse_fit(y[skip:], y[skip:] - e[skip:]).tolist()),
        fit_multi_step=tuple(nrmse_fit(y[skip:], ym[skip:]).tolist()),
        multi_steps=multi_steps,
        fit_simulation=tuple(nrmse_fit(y[skip:], ys[skip:]).tolist()),
        residual_std=tuple(np.std(e[skip:], axis=0).tolist()),
        tests=residual_tests(e[skip:], u[skip:], lags),
        simulation_error_std=tuple(np.std(y[skip:] - ys[skip:], axis=0).tolist()),
    )


def summary(model: InnovationsModel, results: list[Validation]) -> str:
    """A plain-text report: model size, poles, DC gain and the figures of each data set (a model with
    measured disturbances: their gains after the inputs'; its figures are those with them as inputs)."""
    measured = f", measured disturbances {list(model.disturbance_names)}" if model.nv else ""
    out = [
        f"model: n={model.n} states, inputs {list(model.input_names)}{measured}, outputs "
        f"{list(model.output_names)}, Ts={model.sample_time_s:g} s",
        f"  spectral radius Φ {np.max(np.abs(np.linalg.eigvals(model.phi))):.4f}, "
        f"predictor Φ−KC {np.max(np.abs(np.linalg.eigvals(model.phi - model.k @ model.c))):.4f}",
        "  DC gain C(I−Φ)⁻¹Γ (rows outputs, columns inputs):",
    ]
    g = dc_gain(model.with_disturbances_as_inputs())
    out += [f"    {name:>24s}: " + "  ".join(f"{v:+.5g}" for v in g[i])
            for i, name in enumerate(model.output_names)]
    out.append("  Ve diagonal: " + "  ".join(f"{v:.4g}" for v in np.diag(model.ve)))
    for v in results:
        t = v.tests
        out += [
            f"  on {v.source} ({v.n_samples} samples):",
            "    fit % one-step " + " ".join(f"{x:6.2f}" for x in v.fit_one_step)
            + f" | {v.multi_steps}-step " + " ".join(f"{x:6.2f}" for x in v.fit_multi_step)
            + " | simulation " + " ".join(f"{x:6.2f}" for x in v.fit_simulation),
            f"    whiteness (lags 1…{t.lags}, bound ±{t.bound:.4f}): lags outside {list(t.auto_outside)}, "
            f"Ljung–Box p {[float(f'{p:.3g}') for p in t.ljung_box_p]}",
            f"    residual–input cross-correlation (lags 0…{t.lags}): lags outside "
            f"{[list(r) for r in t.cross_outside]}",
        ]
    return "\n".join(out)


@dataclass(frozen=True)
class ValidationCurves:
    """The arrays behind a Validation, for plots: time series on the data, correlations by lag,
    step responses by sample (engineering units for the series)."""

    output_names: tuple[str, ...]
    input_names: tuple[str, ...]
    sample_time_s: float
    measured: np.ndarray  # (N, r)
    one_step: np.ndarray  # (N, r)
    multi_step: np.ndarray  # (N, r)
    multi_steps: int
    simulated: np.ndarray  # (N, r)
    autocorrelation: np.ndarray  # (lags + 1, r), lag 0 first
    bound: float  # ±Z99/√N
    step: np.ndarray  # (samples, r, m)


def validation_curves(model: InnovationsModel, data: Dataset, multi_steps: int = 10, lags: int = 25,
                      step_samples: int | None = None) -> ValidationCurves:
    """The same predictions as `validate`, kept whole, plus the model's step responses."""
    u, y = deviations(model, data)
    e = one_step_errors(model.phi, model.gamma, model.c, model.k, u, y)
    n = y.shape[0]
    auto = np.stack([correlation(e[:, i], e[:, i], lags) for i in range(y.shape[1])], axis=1)
    # Five time constants of the slowest mode (Φ is stable: the model file checks it).
    settle = step_samples or int(max(50, 5 / (1 - spectral_radius(model.phi))))
    return ValidationCurves(
        output_names=model.output_names, input_names=model.input_names, sample_time_s=model.sample_time_s,
        measured=y + model.y0, one_step=y - e + model.y0,
        multi_step=k_step_prediction(model, u, y, multi_steps) + model.y0, multi_steps=multi_steps,
        simulated=k_step_prediction(model, u, y, n) + model.y0,
        autocorrelation=auto, bound=Z99 / np.sqrt(n), step=step_response(model, settle),
    )
