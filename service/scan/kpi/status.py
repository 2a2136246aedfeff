"""`status.kpi`, typed: the figures of each window, the model-quality watch, the objective; and the one
function that turns a window's tally into its figures."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.special import chdtri

from service.core.monitoring.harris import harris_index
from service.scan.kpi.layout import INTERVENTION_KINDS, Tally

# The windows every status reports (label → seconds; None: since the service started).
WINDOWS: dict[str, float | None] = {"1h": 3600.0, "8h": 8 * 3600.0, "24h": 86400.0, "since_start": None}
ENERGY_LEVEL = 0.99  # the χ² quantile the window's innovation energy is held against

Num = float | None


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CvKpi(_Strict):
    at_low: Num = Field(description="fraction of the window at or beyond the low limit (hysteresis)")
    at_high: Num
    low_entries: int
    high_entries: int
    innovation_std: Num = Field(description="standard deviation of the watched predictor's innovation")
    model_std: float = Field(description="what the model says it should be: √Ve")
    innovation_ratio: Num = Field(description="innovation_std / model_std (1: as the model expects)")
    mean_square_error: Num = Field(description="mean of (compensated output − setpoint)² in auto")
    harris: Num = Field(description="minimum-variance (Harris) index σ²_mv / mean_square_error: 1 at minimum "
                        "variance")


class MvKpi(_Strict):
    utilisation: Num = Field(description="fraction of the window in auto, in service and at no limit: free "
                             "to move")
    in_service: Num
    at_low: Num
    at_high: Num
    low_entries: int
    high_entries: int


class WindowKpi(_Strict):
    seconds: float = Field(description="scan time the window covers (shorter than its length after a start)")
    service_factor: Num = Field(description="fraction of the window in auto")
    fallback_fraction: Num
    interventions: dict[str, int] = Field(description="applied operator requests by what they changed: "
                                          "setpoint, limits, mode, cv_mv")
    interventions_per_hour: Num
    fallbacks: int
    solver_fallbacks: int
    overruns: int
    innovation_energy: Num = Field(description="mean normalised innovation energy eᵀ Ve⁻¹ e / r per scan (1 "
                                   "expected)")
    energy_threshold: Num = Field(description=f"the χ²({ENERGY_LEVEL}) quantile of the window's energy, on the "
                                  "same scale")
    energy_ratio: Num = Field(description="innovation_energy / energy_threshold (above 1: the innovations are "
                              "larger than the model allows)")
    cv: dict[str, CvKpi]
    mv: dict[str, MvKpi]


class PairQuality(_Strict):
    output: str
    input: str
    weight: float = Field(description="its steady-state gain relative to the largest of its output's: its error "
                          "counts in that proportion")
    gain_error: float = Field(description="the plant's gain relative to the model's, minus 1 (δ̂)")
    sd: Num = Field(description="δ̂'s standard deviation (null: the data does not inform this pair)")
    degraded: bool


class GainQuality(_Strict):
    """All the pairs of one input (or one output) scaled together."""

    name: str
    gain_error: float
    sd: Num
    degraded: bool


class ModelQualityStatus(_Strict):
    state: str = Field(description="watching (not enough data yet) | ok | degraded")
    alarmed: list[str] = Field(description="the pairs the model_quality alarm names, 'output<-input'")
    evaluated_scan: int | None
    samples: int = Field(description="samples of the window's blocks the tests use")
    excluded: int = Field(description="samples of those blocks left out (faults, resets, fallbacks, gaps)")
    blocks: int
    block_scans: int
    window_scans: int
    tolerance: float
    confidence_z: Num = Field(description="weight·(|δ̂| − z·sd) > tolerance: degraded (z: Student's t over the blocks, "
                              "Bonferroni over the hypotheses; null before the tests judge)")
    pairs: list[PairQuality]
    inputs: list[GainQuality] = Field(description="each input's pairs scaled together (a valve's gain)")
    outputs: list[GainQuality] = Field(description="each output's pairs scaled together (a transmitter's span)")
    whiteness_p: dict[str, float] = Field(description="Ljung–Box p-value of each CV's innovation")
    cross_correlation: dict[str, dict[str, float]] = Field(description="max |ρ(e_cv(k), Δu_mv(k−τ))| over the "
                                                           "lags, per CV and MV")
    correlation_bound: Num = Field(description="the 99 % bound of a white-noise correlation for these samples")


class ObjectiveKpi(_Strict):
    now: float
    at_target: float
    gap: float = Field(description="now − at_target")


class KpiStatus(_Strict):
    bucket_s: float
    windows: dict[str, WindowKpi]
    delays: dict[str, int] = Field(description="each CV's delay in samples (the Harris benchmark's)")
    minimum_variance: dict[str, float] = Field(description="σ²_mv per CV")
    model_quality: ModelQualityStatus | None = None
    objective: ObjectiveKpi | None = Field(None, description="from status.optimizer when an optimizer runs")


def chi2_quantile(dof: float) -> float:
    """The χ²(dof) quantile at ENERGY_LEVEL (the inverse survival function: a ufunc, not the slower stats object)."""
    return float(chdtri(dof, 1.0 - ENERGY_LEVEL))


def _num(x: float) -> Num:
    return float(x) if math.isfinite(x) else None


def _frac(x: float, of: float) -> Num:
    return float(x / of) if of > 0 else None


def window_figures(t: np.ndarray, tally: Tally, outputs: tuple[str, ...], inputs: tuple[str, ...],
                   model_std: np.ndarray, sigma2_mv: np.ndarray) -> WindowKpi:
    """A window's figures from its tally."""
    seconds = float(t[tally["seconds"]][0])
    f = lambda name: t[tally[name]]  # noqa: E731
    en, dn = float(f("e_n")[0]), float(f("dev_n")[0])
    std = np.sqrt(np.maximum(f("e_sq") / en - (f("e_sum") / en) ** 2, 0.0)) if en > 1 else np.full(len(outputs),
                                                                                                 np.nan)
    mse = f("dev_sq") / dn if dn > 0 else np.full(len(outputs), np.nan)
    harris = harris_index(sigma2_mv, mse)
    r = len(outputs)
    dof = r * en
    energy = float(f("energy")[0]) / dof if dof > 0 else math.nan
    threshold = chi2_quantile(dof) / dof if dof > 0 else math.nan
    ops = {k: int(f(f"ops_{k}")[0]) for k in INTERVENTION_KINDS}
    cv = {n: CvKpi(at_low=_frac(f("cv_low_s")[i], seconds), at_high=_frac(f("cv_high_s")[i], seconds),
                   low_entries=int(f("cv_low_entries")[i]), high_entries=int(f("cv_high_entries")[i]),
                   innovation_std=_num(std[i]), model_std=float(model_std[i]),
                   innovation_ratio=_num(std[i] / model_std[i]), mean_square_error=_num(mse[i]),
                   harris=_num(harris[i])) for i, n in enumerate(outputs)}
    mv = {n: MvKpi(utilisation=_frac(f("mv_free_s")[j], seconds), in_service=_frac(f("mv_in_service_s")[j], seconds),
                   at_low=_frac(f("mv_low_s")[j], seconds), at_high=_frac(f("mv_high_s")[j], seconds),
                   low_entries=int(f("mv_low_entries")[j]), high_entries=int(f("mv_high_entries")[j]))
          for j, n in enumerate(inputs)}
    return WindowKpi(
        seconds=seconds, service_factor=_frac(f("auto_s")[0], seconds),
        fallback_fraction=_frac(f("fallback_s")[0], seconds), interventions=ops,
        interventions_per_hour=_frac(3600.0 * sum(ops.values()), seconds),
        fallbacks=int(f("fallback_entered")[0]), solver_fallbacks=int(f("solver_fallback")[0]),
        overruns=int(f("overruns")[0]), innovation_energy=_num(energy), energy_threshold=_num(threshold),
        energy_ratio=_num(energy / threshold) if math.isfinite(energy) and threshold > 0 else None, cv=cv, mv=mv)


def hour_summary(t: np.ndarray, tally: Tally, outputs: tuple[str, ...], inputs: tuple[str, ...],
                 model_std: np.ndarray, sigma2_mv: np.ndarray) -> dict[str, Any]:
    """The few figures a bucket's snapshot and the operator view's KPI panel show, from a window's tally: the
    same as `window_figures`, without building the whole status (this runs at every bucket's end)."""
    f = lambda name: t[tally[name]]  # noqa: E731
    seconds, en, dn = float(f("seconds")[0]), float(f("e_n")[0]), float(f("dev_n")[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        std = np.sqrt(np.maximum(f("e_sq") / en - (f("e_sum") / en) ** 2, 0.0)) if en > 1 else np.full(len(outputs),
                                                                                                     np.nan)
        harris = harris_index(sigma2_mv, f("dev_sq") / dn if dn > 0 else np.full(len(outputs), np.nan))
    dof = len(outputs) * en
    energy = float(f("energy")[0]) / chi2_quantile(dof) if dof > 0 else math.nan
    ops = sum(float(f(f"ops_{k}")[0]) for k in INTERVENTION_KINDS)
    return {"service_factor": _frac(f("auto_s")[0], seconds), "interventions_per_hour": _frac(3600.0 * ops, seconds),
            "energy_ratio": _num(energy), "harris": {n: _num(harris[i]) for i, n in enumerate(outputs)},
            "innovation_ratio": {n: _num(std[i] / model_std[i]) for i, n in enumerate(outputs)},
            "utilisation": {n: _frac(f("mv_free_s")[j], seconds) for j, n in enumerate(inputs)},
            "fallbacks": int(f("fallback_entered")[0]), "solver_fallbacks": int(f("solver_fallback")[0])}
