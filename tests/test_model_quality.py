"""The model-quality watch's numerics (service.core.monitoring) against independent computations, and the
watch end to end through the scan: a plant whose input gain moved raises `model_quality` naming that
input's pairs, the plant that matches its model does not."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.model import InnovationsModel
from plant_emulator.scenario import parse_scenario
from service.commands.simulate import simulate
from service.commands.simulate.setup import Setup
from service.config import ServiceConfig
from service.config.sections import KpiSection, ModelQualitySection
from service.core.estimator import Formulation, Predictor, augment
from service.core.ftcs import FtcsConfig
from service.core.monitoring.hysteresis import at_limits, entries
from service.core.monitoring.mismatch import (
    MismatchFit,
    Verdict,
    block_sums,
    family_signatures,
    pair_impulse_responses,
    pair_list,
    pooled_fit,
    signatures,
)
from service.core.monitoring.whiteness import cross_correlation, ljung_box
from service.core.mpc import MpcConfig
from service.core.synthetic import random_stable_model
from service.scan.kpi.watch import ModelQualityWatch


def small_model(seed: int = 4) -> InnovationsModel:
    return random_stable_model(np.random.default_rng(seed), n=4, m=2, r=2, radius=0.8, k_scale=0.3)


def plant_outputs(model: InnovationsModel, u: np.ndarray, scale: dict[tuple[int, int], float],
                  e: np.ndarray) -> np.ndarray:
    """The outputs of a plant whose response of output i to input j is (1 + δ) times the model's, for
    {(i, j): δ}, driven by u and the innovations e (deviations; one state per input for the changed pairs)."""
    n = model.n
    x = np.zeros(n)
    xj = np.zeros((n, model.m))
    y = np.zeros((u.shape[0], model.r))
    for k in range(u.shape[0]):
        y[k] = model.c @ x + e[k]
        for (i, j), delta in scale.items():
            y[k, i] += delta * model.c[i] @ xj[:, j]
        x = model.phi @ x + model.gamma @ u[k] + model.k @ e[k]
        xj = model.phi @ xj + model.gamma * u[k]
    return y


def innovations(aug, y: np.ndarray, u: np.ndarray) -> np.ndarray:
    p = Predictor(aug)
    out = []
    for yk, uk in zip(y, u, strict=True):
        e, z = p.innovate(yk)
        out.append(e.copy())
        p.commit(z, uk)
    return np.array(out)


def test_signatures_are_the_predictors_response_to_a_pair_gain_change() -> None:
    """(innovation on a plant with one pair's gain × 1.5 − innovation on the exact plant) / 0.5, noise-free,
    through the product's Predictor, equals the FFT signature of that pair. (With the impulse response's
    sign flipped or the taps shifted by one this fails by the signature's own size.)"""
    model = small_model()
    aug = augment(model, Formulation.SSMPC_A, 1e-4)
    rng = np.random.default_rng(0)
    u = np.repeat(rng.normal(size=(40, model.m)), 10, axis=0)
    zero = np.zeros((u.shape[0], model.r))
    h = pair_impulse_responses(model, aug.phi, aug.k, aug.c)
    psi = signatures(h, u, np.array([j for _, j in pair_list(model)]))
    base = innovations(aug, plant_outputs(model, u, {}, zero), u)
    for p, pair in enumerate(pair_list(model)):
        moved = innovations(aug, plant_outputs(model, u, {pair: 0.5}, zero), u)
        # Equal to the impulse responses' cut (1e-6 of their peak), summed over the input's moves.
        assert np.allclose((moved - base) / 0.5, psi[:, :, p], rtol=0, atol=1e-5 * np.abs(psi[:, :, p]).max())


def open_loop_fit(delta: float, seed: int, blocks: int = 20, block: int = 150):
    """The pooled fit of every family on an open-loop experiment (the inputs are their own instruments)
    with output 0's response to input 1 scaled by (1 + delta)."""
    model = small_model()
    aug = augment(model, Formulation.SSMPC_A, 1e-4)
    rng = np.random.default_rng(seed)
    n = blocks * block
    u = np.repeat(rng.choice([-1.0, 1.0], size=(n // 5, model.m)), 5, axis=0)
    e = rng.normal(size=(n, model.r)) @ np.linalg.cholesky(model.ve).T
    eps = innovations(aug, plant_outputs(model, u, {(0, 1): delta}, e), u)
    pairs = pair_list(model)
    psi = signatures(pair_impulse_responses(model, aug.phi, aug.k, aug.c), u, np.array([j for _, j in pairs]))
    weight = np.linalg.inv(aug.ve)
    fam = family_signatures(psi, pairs, model.r, model.m)["pair"]
    sums = [block_sums(eps[b * block:(b + 1) * block], fam[b * block:(b + 1) * block],
                       fam[b * block:(b + 1) * block], weight) for b in range(blocks)]
    return pooled_fit(sums)


def test_the_fit_finds_a_moved_gain_and_its_spread_is_what_it_says() -> None:
    """Over 30 seeds of an open-loop experiment with the pair (y1, u2) 30 % up: the estimate's mean is 0.3
    within 4 standard errors, and the z-scores (δ̂ − δ)/sd of every pair have a spread near 1 (the
    batch-means sd is neither optimistic nor far too cautious)."""
    fits = [open_loop_fit(0.3, seed) for seed in range(30)]
    delta = np.array([f.delta for f in fits])
    sd = np.array([f.sd for f in fits])
    truth = np.array([0.0, 0.3, 0.0, 0.0])
    assert abs(delta[:, 1].mean() - 0.3) < 4 * delta[:, 1].std() / np.sqrt(30)
    z = (delta - truth) / sd
    assert 0.7 < z.std() < 1.4, z.std()
    assert all(f.degraded(0.1, 4.0)[1] for f in fits[:5]) and not any(f.degraded(0.1, 4.0)[[0, 2, 3]].any()
                                                                        for f in fits)


def test_ljung_box_and_cross_correlation_against_the_formulas() -> None:
    rng = np.random.default_rng(2)
    e = rng.normal(size=(500, 2))
    e[:, 1] += 0.6 * np.roll(e[:, 1], 1)  # not white
    du = rng.normal(size=(500, 1))
    e[:, 0] += 0.5 * np.roll(du[:, 0], 3)  # follows the input's move three samples later
    q, p = ljung_box(e, 10)
    for i in range(2):
        x = e[:, i] - e[:, i].mean()
        rho = [np.sum(x[t:] * x[:-t]) / np.sum(x * x) for t in range(1, 11)]
        assert q[i] == pytest.approx(500 * 502 * sum(r**2 / (500 - t) for t, r in enumerate(rho, 1)))
    assert p[0] > 0.01 and p[1] < 1e-6
    xc = cross_correlation(e, du, 5)
    brute = max(abs(np.corrcoef(e[t:, 0], du[:-t, 0])[0, 1]) for t in range(1, 6))
    assert xc[0, 0] == pytest.approx(brute, rel=0.02) and xc[0, 0] > 0.3


def test_hysteresis_against_a_scan_by_scan_loop() -> None:
    from test_kpi import reference_flags

    rng = np.random.default_rng(5)
    # Through both limits and back, dithering about them (a clipped command sits exactly on one).
    v = np.clip(0.33 * np.sin(np.arange(400)[:, None] / 30 + np.arange(3)) + rng.normal(scale=0.003, size=(400, 3)),
                -0.3, 0.3 + 0.1 * np.arange(3))
    low, high = np.full_like(v, -0.3), np.full_like(v, 0.3)
    high[:, 2] = np.inf  # no high limit
    lo, hi = at_limits(v, low, high, 0.001, 0.01, np.zeros(3, bool), np.zeros(3, bool))
    ref_lo, ref_hi = reference_flags(v, low, high, 0.001, 0.01)
    assert np.array_equal(lo, ref_lo) and np.array_equal(hi, ref_hi) and hi.any() and lo.any()
    assert list(entries(hi, np.zeros(3, bool))) == [int(np.sum(ref_hi[1:, j] & ~ref_hi[:-1, j]) + ref_hi[0, j])
                                                     for j in range(3)]


# -- end to end ----------------------------------------------------------------------------------------

def run_watch(tmp_path: Path, ratio: float, seed: int) -> dict:
    """A plant (the model, innovations noise) whose gains from input u2 are `ratio` times the model's, in
    closed loop with the service's scan, setpoints moved every 25 samples; the run's events and KPIs."""
    model = small_model()
    plant = dataclasses.replace(model, gamma=model.gamma * np.array([1.0, ratio]))
    model_io.save(plant, tmp_path / "plant.json")
    scenario = parse_scenario({"plant": {"kind": "model", "model": str(tmp_path / "plant.json"), "seed": seed,
                                         "duration_s": 3000}})
    mpc = MpcConfig(prediction_horizon=30, control_horizon=5, we=[1.0, 1.0], wu=[3.0, 3.0], u_low=[-5.0, -5.0],
                    u_high=[5.0, 5.0])
    quality = ModelQualitySection(block_scans=60)
    service = ServiceConfig(plant_id="model", kpi=KpiSection(bucket_s=60.0, model_quality=quality))
    setup = Setup(scenario, model, mpc, FtcsConfig(), seed, service=service)
    rng = np.random.default_rng(seed)
    requests = {k: [{"op": "set_setpoint", "signal": model.output_names[(k // 25) % 2],
                     "value": float(rng.choice([-0.5, 0.5]))}] for k in range(25, 3000, 25)}
    run = simulate(setup, False, seed, requests=requests)
    return {"events": run.events, "kpi": run.kpi_final}


@pytest.mark.parametrize("ratio, alarm", [(1.0, False), (1.3, True)])
def test_the_watch_in_the_scan(tmp_path: Path, ratio: float, alarm: bool) -> None:
    out = run_watch(tmp_path, ratio, seed=3)
    raised = [e for e in out["events"] if e["kind"] == "model_quality"]
    quality = out["kpi"]["model_quality"]
    assert quality["blocks"] == 32 and quality["state"] == ("degraded" if alarm else "ok"), json.dumps(quality)
    assert bool(raised) is alarm
    if alarm:
        named = {(p["output"], p["input"]) for p in raised[0]["pairs"]}
        assert {i for _, i in named} == {"u2"}, named  # the moved input's pairs, and only those
        changed = [e for e in out["events"] if e["kind"] == "alarm_changed" and e["alarm"] == "model_quality"]
        assert changed and changed[0]["state"] == "active_unacknowledged" and changed[0]["priority"] == 3
        u2 = next(g for g in quality["inputs"] if g["name"] == "u2")
        assert u2["degraded"] and abs(u2["gain_error"] - 0.3) < 4 * u2["sd"]


def test_the_alarm_clears_only_when_the_estimates_are_back_within_the_tolerance() -> None:
    """An alarm on input u2's pairs; then evaluations whose u2 estimate is 27 % ± 3.6 % (z 3.5: its bound
    0.144 is no longer beyond the 15 % tolerance, as in csth-steam30's seed 20, docs/kpi.md) keep it, and
    one at 5 % ± 3.6 % clears it."""
    model = small_model()
    aug = augment(model, Formulation.SSMPC_A, 1e-4)
    watch = ModelQualityWatch(ModelQualitySection(confirm=1), model, aug.phi, aug.k, aug.c, aug.ve)
    u2 = tuple(p for p, (_, j) in enumerate(watch.pairs) if j == 1)
    watch.alarmed = u2

    def evaluate(u2_error: float) -> list:
        n = len(watch.pairs)
        fits = {"pair": MismatchFit(np.zeros(n), np.full(n, np.inf), 1000, 8),
                "input": MismatchFit(np.array([0.0, u2_error]), np.array([0.03, 0.036]), 1000, 8),
                "output": MismatchFit(np.zeros(model.r), np.full(model.r, np.inf), 1000, 8)}
        flags = {name: fit.degraded(0.15, 3.5) for name, fit in fits.items()}
        watch.verdict = Verdict(fits, flags, {})
        return watch._decide(100.0, 100)

    assert evaluate(0.27) == [] and watch.alarmed == u2
    cleared = evaluate(0.05)
    assert [e.kind for e in cleared] == ["model_quality_restored"] and watch.alarmed == ()
