"""Tests of the service/ftcs package against brute-force simulation of plant + predictor and χ² closed forms.

The plant in these tests is the innovations model itself (x(k+1) = Φx + Γ uT + K(e + d),
y = Cx + e + d + sensor bias), so the fault-free predictor's innovations are exactly e
and its state error is exactly zero: anything else is the fault's doing.
Run `python tests/test_ftcs.py` for the per-scan cost benchmark.
"""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.stats import chi2

from apc_common import model as model_io
from apc_common.model import InnovationsModel, spectral_radius
from service.core.ftcs import (
    EVENT_ADAPTER,
    FaultTolerance,
    FtcsConfig,
    Location,
    StateCorrection,
    default_compensation_bounds,
    signatures,
    state_correction,
)
from service.core.ftcs.detector import Candidate

WINDOW = 40


def make_model(seed: int, n: int, m: int, r: int) -> InnovationsModel:
    """Random stable plant with its steady-state Kalman predictor gain (so K is substantial)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    phi = 0.9 * a / spectral_radius(a)
    gamma = rng.normal(size=(n, m))
    c = rng.normal(size=(r, n))
    bw = rng.normal(size=(n, n))
    q, rv = bw @ bw.T, np.diag(rng.uniform(0.05, 0.15, size=r))
    p = sla.solve_discrete_are(phi.T, c.T, q, rv)
    ve = c @ p @ c.T + rv
    k = phi @ p @ c.T @ np.linalg.inv(ve)
    return InnovationsModel.from_arrays(phi, gamma, c, k, 0.5 * (ve + ve.T))


# Seeds picked so that a sensor bias and an innovation shift are separable: the correlation of
# their window signatures is ≤ 0.87 (many random 2×2 draws give ≥ 0.98, where the predictor
# hardly absorbs a sensor bias and no test can tell the two apart).
MODELS = {"2x2": (6, 5, 2, 2), "3out": (2, 6, 2, 3)}


def simulate(ftcs, model, steps, faults=(), rng=None, when_idle=False):
    """Run plant + FTCS. faults: (kind, index, b, start); an actuator fault biases the input
    applied from scan `start` on (first visible in scan start+1). With `when_idle` a fault starts
    at the first scan ≥ start at which its first innovation meets an idle detector (not inside a
    false-alarm window; see docs/ftcs.md, limitations). Returns per-scan records."""
    n, m, r = model.n, model.m, model.r
    x = np.zeros(n)
    u_prev = np.zeros(m)
    excite = np.random.default_rng(99)
    onset = [None] * len(faults)
    out = []
    for k in range(steps):
        e = rng.multivariate_normal(np.zeros(r), model.ve) if rng is not None else np.zeros(r)
        bias = {"sensor": np.zeros(r), "actuator": np.zeros(m), "disturbance": np.zeros(r)}
        for f, (kind, i, b, start) in enumerate(faults):
            if onset[f] is None and k >= start and kind != "actuator" and not (when_idle and ftcs.watching):
                onset[f] = k
            if onset[f] is not None and kind != "actuator":
                bias[kind][i] += b
        d = bias["disturbance"]
        y = model.c @ x + e + d + bias["sensor"]
        step = ftcs.update(y, u_prev, float(k))
        out.append({"step": step, "x": x.copy(), "xhat": ftcs.state_estimate, "onset": list(onset), "y": y,
                    "refining": ftcs.refining})
        for f, (kind, i, b, start) in enumerate(faults):
            if onset[f] is None and k >= start and kind == "actuator" and not (when_idle and ftcs.watching):
                onset[f] = k
            if onset[f] is not None and kind == "actuator":
                bias[kind][i] += b
        u = excite.normal(size=m)  # any command: the model is exact, so u must not matter
        x = model.phi @ x + model.gamma @ (u + bias["actuator"]) + model.k @ (e + d)
        u_prev = u
    return out


def events_of(records, kind):
    return [ev for rec in records for ev in rec["step"].events if ev.kind == kind]


def window_energy(model, kind, i, window):
    """c of a hypothesis (window signature aligned as the FTCS does), by its own summation."""
    g, _ = signatures(model.phi, model.gamma, model.c, model.k, window + 1, kind)
    col = g[1:, :, i] if kind == "actuator" else g[: window + 1, :, i]
    vinv = np.linalg.inv(model.ve)
    return sum(float(v @ vinv @ v) for v in col), col[0]


# ------------------------------------------------------------------------------------------
# Signatures against brute-force simulation


@pytest.mark.parametrize("kind", ["sensor", "actuator", "disturbance"])
@pytest.mark.parametrize("gain", ["model", "other", "open-loop"])
def test_signature_equals_simulated_response(kind, gain):
    model = make_model(*MODELS["3out"])
    n, m, r = model.n, model.m, model.r
    k_est = {"model": model.k, "other": 0.3 * model.k[:, ::-1][:, :r], "open-loop": np.zeros((n, r))}[gain]
    if gain == "other":
        assert spectral_radius(model.phi - k_est @ model.c) < 1
    horizon, t, b, i = 30, 5, 0.7, 1
    G, J = signatures(model.phi, model.gamma, model.c, k_est, horizon, kind, disturbance_gain=model.k)
    rng = np.random.default_rng(3)
    us, es = rng.normal(size=(t + horizon + 1, m)), rng.normal(size=(t + horizon + 1, r))

    def run(faulty):
        x, xh = np.zeros(n), np.zeros(n)
        innov, err = [], []
        for kk in range(t + horizon + 1):
            on = faulty and kk >= t
            fy = b * np.eye(r)[i] if on and kind in ("sensor", "disturbance") else np.zeros(r)
            fu = b * np.eye(m)[i] if on and kind == "actuator" else np.zeros(m)
            fe = b * np.eye(r)[i] if on and kind == "disturbance" else np.zeros(r)
            y = model.c @ x + es[kk] + fy
            ek = y - model.c @ xh
            innov.append(ek)
            err.append(xh - x)
            xh = model.phi @ xh + model.gamma @ us[kk] + k_est @ ek
            x = model.phi @ x + model.gamma @ (us[kk] + fu) + model.k @ (es[kk] + fe)
        return np.array(innov[t:]), np.array(err[t:])

    e1, d1 = run(True)
    e0, d0 = run(False)
    scale = max(1.0, np.abs(e1).max())
    np.testing.assert_allclose(e1 - e0, b * G[:, :, i], atol=1e-12 * scale, rtol=0)
    np.testing.assert_allclose(d1 - d0, b * J[:, :, i], atol=1e-12 * scale, rtol=0)
    if gain == "model":  # fault-free predictor of an exact model: innovations are e, no state error
        np.testing.assert_allclose(d0, 0, atol=1e-12)
        if kind == "disturbance":  # derived: J_d ≡ 0, G_d ≡ I
            np.testing.assert_allclose(J, 0, atol=1e-13)
            np.testing.assert_allclose(G, np.broadcast_to(np.eye(r), G.shape), atol=1e-13)


# ------------------------------------------------------------------------------------------
# Isolation, estimation, accommodation


def test_state_correction_uses_each_kinds_own_j_and_refuses_any_other_kind():
    """A sensor correction uses J_y, an actuator correction J_u; a kind without a J here (a
    disturbance, which the FDI never corrects, or an unknown kind) raises instead of being
    corrected with the actuator's J."""
    model = make_model(*MODELS["3out"])
    horizon = 8
    j_sensor = signatures(model.phi, model.gamma, model.c, model.k, horizon, "sensor")[1]
    j_actuator = signatures(model.phi, model.gamma, model.c, model.k, horizon, "actuator")[1]
    sensor = StateCorrection(Location(type="sensor", signal=model.output_names[2]), 2, 1.5, 4)
    actuator = StateCorrection(Location(type="actuator", signal=model.input_names[1]), 1, -0.5, 6)
    np.testing.assert_array_equal(state_correction([sensor], j_sensor, j_actuator), -1.5 * j_sensor[4][:, 2])
    np.testing.assert_array_equal(state_correction([actuator], j_sensor, j_actuator), 0.5 * j_actuator[6][:, 1])
    others = (Location(type="disturbance", signal=model.output_names[0]),
              Location.model_construct(type="valve", signal=model.input_names[0]))
    for loc in others:
        with pytest.raises(ValueError, match=f"{loc.type}"):
            state_correction([StateCorrection(loc, 0, 1.0, 3)], j_sensor, j_actuator)


def hypotheses(model):
    return [("sensor", i) for i in range(model.r)] + [("actuator", j) for j in range(model.m)] + [
        ("disturbance", i) for i in range(model.r)
    ]


def location_key(model, kind, i):
    names = model.input_names if kind == "actuator" else model.output_names
    return f"{kind}:{names[i]}"


@pytest.mark.parametrize("name", list(MODELS))
def test_noise_free_isolation_is_exact(name):
    model = make_model(*MODELS[name])
    cfg = FtcsConfig(window=WINDOW, disturbance_hypothesis=True)
    for kind, i in hypotheses(model):
        ftcs = FaultTolerance(model, cfg)
        energy, first = window_energy(model, kind, i, WINDOW)
        vinv = np.linalg.inv(model.ve)
        # Large enough to raise the FDT on its first innovation and to pass the FCT.
        b = -2.0 * max(np.sqrt(ftcs.fdt_threshold / (first @ vinv @ first)),
                       np.sqrt(ftcs.fct_threshold / energy))
        start = 10
        recs = simulate(ftcs, model, start + 3 * WINDOW, [(kind, i, b, start)])
        iso = events_of(recs, "fault_isolated")
        assert len(iso) == 1, (kind, i, [ev.kind for r_ in recs for ev in r_["step"].events])
        ev = iso[0]
        assert ev.location.key == location_key(model, kind, i)
        assert ev.magnitude == pytest.approx(b, rel=1e-9)
        first_seen = start + 1 if kind == "actuator" else start
        assert ev.occurred_s == first_seen and ev.confirmed_s == first_seen + WINDOW
        conf = ev.scan
        err_before = recs[conf - 1]["xhat"] - recs[conf - 1]["x"]
        err_after = recs[conf]["xhat"] - recs[conf]["x"]
        after = np.array([r_["step"].innovation for r_ in recs[conf + 1 :]])
        np.testing.assert_allclose(after, 0, atol=1e-9 * abs(b))  # accommodated: innovations gone
        np.testing.assert_allclose(err_after, 0, atol=1e-9 * abs(b))  # state corrected
        if kind == "disturbance":
            assert all(v == 0 for v in ftcs.compensation.values())
            assert ftcs.innovation_offset[location_key(model, kind, i)] == pytest.approx(b, rel=1e-9)
            np.testing.assert_allclose(err_before, 0, atol=1e-12)  # J_d ≡ 0: nothing to correct
        else:
            assert np.linalg.norm(err_before) > 1e-3 * abs(b)
            assert ftcs.compensation[location_key(model, kind, i)] == pytest.approx(b, rel=1e-9)


def whiteness_statistic(model, innovations):
    """M ēᵀ Ve⁻¹ ē ~ χ²(r) for zero-mean white innovations of covariance Ve."""
    mean = innovations.mean(axis=0)
    return len(innovations) * float(mean @ np.linalg.inv(model.ve) @ mean)


def zero_mean_after(model, recs, last_scan, faults):
    """Innovations over the N+1 scans after the last accommodation are zero-mean up to what the
    estimates' own errors leave: each cumulative estimate is off by ~1/√c, which over one
    window adds ≈ χ²(1) to the statistic, so compare with χ²_{0.999}(r + number of faults)."""
    tail = np.array([r_["step"].innovation for r_ in recs[last_scan + 1 : last_scan + 2 + WINDOW]])
    assert len(tail) == WINDOW + 1
    stat = whiteness_statistic(model, tail)
    return stat, float(chi2.ppf(0.999, model.r + faults))


SNR = 25.0  # b·√c: the GLR estimate's standard deviation is 1/√c = |b|/25


@pytest.mark.parametrize("name", list(MODELS))
def test_noisy_isolation_each_hypothesis(name):
    """Fault from the first scan (as the paper's SCP runs): the first isolation names it; the
    cumulative estimate is within 5σ + 5 % (σ = 1/√c; the margin covers an FDT candidate one
    scan early or late); the correction shrinks the state error; innovations are zero-mean after."""
    model = make_model(*MODELS[name])
    cfg = FtcsConfig(window=WINDOW, disturbance_hypothesis=True)
    rng = np.random.default_rng(11)
    for kind, i in hypotheses(model):
        ftcs = FaultTolerance(model, cfg)
        energy, _ = window_energy(model, kind, i, WINDOW)
        b = SNR / np.sqrt(energy) * (1 if i % 2 else -1)
        recs = simulate(ftcs, model, 6 * WINDOW, [(kind, i, b, 0)], rng)
        iso = events_of(recs, "fault_isolated")
        key = location_key(model, kind, i)
        assert iso and iso[0].location.key == key, (key, [(e.location.key, e.magnitude) for e in iso])
        total = ftcs.innovation_offset[key] if kind == "disturbance" else ftcs.compensation[key]
        assert abs(total - b) <= 5 / np.sqrt(energy) + 0.05 * abs(b), (key, total, b)
        others = {k: v for k, v in (ftcs.compensation | ftcs.innovation_offset).items() if k != key}
        assert all(abs(v) < 0.2 * abs(b) for v in others.values()), others
        if kind != "disturbance":
            conf = iso[0].scan
            js, ja = ftcs.signature["sensor"][1], ftcs.signature["actuator"][1]
            dx = state_correction(recs[conf]["step"].corrections, js, ja)
            after = recs[conf]["xhat"] - recs[conf]["x"]
            assert np.linalg.norm(after) < 0.25 * np.linalg.norm(after - dx)
        stat, limit = zero_mean_after(model, recs, max(ev.scan for ev in iso), 1)
        assert stat < limit, (key, stat, limit)


def test_sequential_faults_and_zero_mean_after():
    model = make_model(*MODELS["2x2"])
    cfg = FtcsConfig(window=WINDOW)
    faults = []
    for kind, i, start in (("sensor", 0, 0), ("actuator", 1, 200), ("sensor", 1, 400)):
        energy, _ = window_energy(model, kind, i, WINDOW)
        faults.append((kind, i, SNR / np.sqrt(energy), start))
    ftcs = FaultTolerance(model, cfg)
    recs = simulate(ftcs, model, 900, faults, np.random.default_rng(5), when_idle=True)
    iso = events_of(recs, "fault_isolated")
    for f, (kind, i, b, _) in enumerate(faults):
        key = location_key(model, kind, i)
        first = next(ev for ev in iso if ev.occurred_s >= recs[-1]["onset"][f])
        assert first.location.key == key, (key, [(e.occurred_s, e.location.key) for e in iso])
        energy, _ = window_energy(model, kind, i, WINDOW)
        assert abs(ftcs.compensation[key] - b) <= 5 / np.sqrt(energy) + 0.05 * b
    last = max(ev.scan for ev in iso)
    stat, limit = zero_mean_after(model, recs, last, len(faults))
    assert stat < limit
    # The same run without accommodation (detection only) keeps a biased innovation: the check can fail.
    blind = FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=[]))
    brecs = simulate(blind, model, 900, faults, np.random.default_rng(5), when_idle=True)
    assert zero_mean_after(model, brecs, last, len(faults))[0] > 10 * limit


def test_disturbance_hypothesis_classifies_disturbance_not_sensor():
    # Channel y2 of the 3-output model: its window signatures correlate ≤ 0.72 with every other
    # hypothesis's (2×2 y1 correlates 0.96 with actuator u1, too close for a sharp test).
    model = make_model(*MODELS["3out"])
    energy, _ = window_energy(model, "sensor", 1, WINDOW)
    b = SNR / np.sqrt(energy)
    on = FtcsConfig(window=WINDOW, disturbance_hypothesis=True)
    off = FtcsConfig(window=WINDOW)
    runs = {}
    cases = (("d-on", on, "disturbance"), ("s-on", on, "sensor"), ("d-off", off, "disturbance"))
    for label, cfg, kind in cases:
        ftcs = FaultTolerance(model, cfg)
        recs = simulate(ftcs, model, 4 * WINDOW, [(kind, 1, b, 0)], np.random.default_rng(21))
        runs[label] = (ftcs, events_of(recs, "fault_isolated"), events_of(recs, "compensation_applied"))
    ftcs, iso, applied = runs["d-on"]
    assert iso[0].location.key == "disturbance:y2"
    assert iso[0].glr["disturbance:y2"] > iso[0].glr["sensor:y2"]
    assert all(v == 0 for v in ftcs.compensation.values())  # compensate nothing
    assert not applied
    assert runs["s-on"][1][0].location.key == "sensor:y2"
    # Without the hypothesis the same disturbance is misread as a sensor or actuator fault and
    # wrongly compensated: the hypothesis is what keeps the compensation clean.
    assert runs["d-off"][1][0].location.type != "disturbance"
    assert any(v != 0 for v in runs["d-off"][0].compensation.values())


# ------------------------------------------------------------------------------------------
# No-fault statistics


def test_fdt_alarm_rate_matches_alpha():
    """4000 fault-free scans, CSTH preset: the fraction of ε > τ is αFDT within 4 binomial σ."""
    model = make_model(*MODELS["2x2"])
    cfg = FtcsConfig.csth()
    ftcs = FaultTolerance(model, cfg)
    steps = 4000
    recs = simulate(ftcs, model, steps, (), np.random.default_rng(7))
    eps = np.array([r_["step"].epsilon for r_ in recs])
    rate = float(np.mean(eps > ftcs.fdt_threshold))
    assert abs(rate - cfg.alpha_fdt) < 4 * np.sqrt(cfg.alpha_fdt * (1 - cfg.alpha_fdt) / steps)


def test_fct_false_confirmation_rate():
    """Detection only, N = 10, αFCT = 0.05, r = 2, 20000 scans (≈ 1300 independent windows).
    A window starts at an FDT exceedance; for r = 2, ε is exponential (mean 2), so ε(t) | ε(t) > τ
    is τ + χ²(2) and the window sum is τ + χ²(2(N+1)): P(confirm) = P(χ²(2(N+1)) > δ − τ)."""
    model = make_model(*MODELS["2x2"])
    cfg = FtcsConfig(window=10, alpha_fdt=0.2, alpha_fct=0.05, enabled=[], confirmation="chi2")
    ftcs = FaultTolerance(model, cfg)
    recs = simulate(ftcs, model, 20000, (), np.random.default_rng(8))
    confirmed = len(events_of(recs, "fault_confirmed"))
    tests = confirmed + len(events_of(recs, "fct_rejected"))
    p = float(chi2.sf(ftcs.fct_threshold - ftcs.fdt_threshold, 2 * (cfg.window + 1)))
    assert 0.05 < p < 0.15  # near αFCT: the conditioning on the first exceedance raises it a little
    rate = confirmed / tests
    assert tests > 1000
    assert abs(rate - p) < 4 * np.sqrt(p * (1 - p) / tests), (rate, p, tests)
    assert len(events_of(recs, "fault_unisolated")) == confirmed  # nothing enabled: nothing compensated
    assert all(v == 0 for v in ftcs.compensation.values())


# ------------------------------------------------------------------------------------------
# Reset, retained state, events, config


def _faulty_ftcs(**config):
    model = make_model(*MODELS["2x2"])
    ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW, disturbance_hypothesis=True, **config))
    energy, _ = window_energy(model, "sensor", 1, WINDOW)
    fault = ("sensor", 1, SNR / np.sqrt(energy), 0)
    recs = simulate(ftcs, model, 3 * WINDOW, [fault], np.random.default_rng(4))
    return model, ftcs, recs


def test_reset_and_retained_state_round_trip():
    # A refinement is not retained (detection restarts idle): this one has ended (2 windows from the onset).
    model, ftcs, _ = _faulty_ftcs(refinement_max_windows=2)
    before = ftcs.compensation["sensor:y2"]
    assert before != 0
    state = json.loads(json.dumps(ftcs.retained_state()))
    twin = FaultTolerance(model, FtcsConfig(window=WINDOW, disturbance_hypothesis=True, refinement_max_windows=2))
    twin.restore(state)
    assert twin.compensation == ftcs.compensation and twin.innovation_offset == ftcs.innovation_offset
    assert list(twin.compensation_interval_95) == ["sensor:y2"]
    assert twin.compensation_interval_95 == ftcs.compensation_interval_95
    rng = np.random.default_rng(0)
    for k in range(5):
        y, u = rng.normal(size=model.r), rng.normal(size=model.m)
        a, b = ftcs.update(y, u, 1000.0 + k), twin.update(y, u, 1000.0 + k)
        np.testing.assert_array_equal(a.innovation, b.innovation)
    np.testing.assert_array_equal(ftcs.state_estimate, twin.state_estimate)
    (ev,) = ftcs.reset("sensor:y2", 2000.0)
    assert ev.kind == "compensation_reset" and ev.previous == before and ev.operator_visible
    assert ftcs.compensation["sensor:y2"] == 0 and ftcs.compensation_interval_95 == {}
    np.testing.assert_array_equal(ftcs.compensate_measurement(np.ones(2)), np.ones(2))
    with pytest.raises(ValueError, match="standard_error"):
        twin.restore({**state, "standard_error": {"sensor:nope": 1.0}})
    with pytest.raises(ValueError, match="sensor:nope"):
        ftcs.reset("sensor:nope", 0.0)
    with pytest.raises(ValueError, match="x/e"):
        twin.restore({**state, "x": [0.0]})


def test_events_serialise_and_visibility():
    _, _, recs = _faulty_ftcs()
    events = [ev for r_ in recs for ev in r_["step"].events]
    kinds = {ev.kind for ev in events}
    assert {"fdt_alarm", "fault_confirmed", "fault_isolated", "compensation_applied"} <= kinds
    for ev in events:
        data = json.loads(json.dumps(ev.model_dump(mode="json")))
        assert EVENT_ADAPTER.validate_python(data) == ev
        assert data["operator_visible"] == (ev.kind not in ("fdt_alarm", "fct_rejected"))
    iso = next(ev for ev in events if ev.kind == "fault_isolated")
    assert set(iso.glr) == {"sensor:y1", "sensor:y2", "actuator:u1", "actuator:u2",
                            "disturbance:y1", "disturbance:y2"}


def test_config_presets_and_errors():
    assert (FtcsConfig.csth().window, FtcsConfig.csth().alpha_fdt) == (100, 0.2)
    scp = FtcsConfig.scp()
    assert (scp.window, scp.alpha_fdt, scp.alpha_fct) == (50, 0.75, 0.01)
    with pytest.raises(ValueError, match="extra"):
        FtcsConfig(windw=3)
    with pytest.raises(ValueError, match="enabled"):
        FtcsConfig(enabled=["valve:u1"])
    model = make_model(*MODELS["2x2"])
    with pytest.raises(ValueError, match="disturbance_hypothesis"):
        FaultTolerance(model, FtcsConfig(window=10, enabled=["disturbance:y1"]))
    ftcs = FaultTolerance(model, FtcsConfig(window=10, enabled=["actuator:u2"]))
    assert ftcs.fdt_threshold == pytest.approx(chi2.ppf(0.8, 2))
    assert ftcs.fct_threshold == pytest.approx(chi2.ppf(0.99, 22))


def test_the_disturbance_hypothesis_with_a_list_of_instruments_tests_every_innovation_channel():
    """A config that lists its instruments and switches the hypothesis on (issue 29: it changed
    nothing, bit for bit): the hypothesis adds every innovation channel, and a disturbance step then
    ends as an innovation offset, not as the sensor compensation the list alone gives."""
    model = make_model(*MODELS["2x2"])
    listed = ["sensor:y1", "sensor:y2", "actuator:u1"]
    keys = {cfg: FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=listed, disturbance_hypothesis=cfg))
            for cfg in (False, True)}
    assert keys[False].compensation_interval_95 == {} and keys[False].innovation_offset.keys() == {
        "disturbance:y1", "disturbance:y2"}
    energy, _ = window_energy(model, "sensor", 1, WINDOW)
    b = SNR / np.sqrt(energy)
    ends = {}
    for on, ftcs in keys.items():
        simulate(ftcs, model, 4 * WINDOW, [("disturbance", 1, b, 10)], rng=np.random.default_rng(4))
        ends[on] = (ftcs.compensation["sensor:y2"], ftcs.innovation_offset["disturbance:y2"])
    assert ends[False][0] == pytest.approx(b, rel=0.5) and ends[False][1] == 0.0
    assert ends[True][0] == 0.0 and ends[True][1] == pytest.approx(b, rel=0.5)
    only = FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=["sensor:y1", "disturbance:y2"],
                                            disturbance_hypothesis=True))
    assert list(only.glr_locations) == ["sensor:y1", "disturbance:y2"]  # a list that names one: as listed
    assert list(FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=[], disturbance_hypothesis=True))
                .glr_locations) == []  # [] stays detection only


# ------------------------------------------------------------------------------------------
# Compensation bounds


def test_a_bias_beyond_its_bound_raises_one_alarm_and_is_never_compensated():
    """A persistent sensor bias of twice its location's bound: every confirmed window isolates it
    again, none is compensated, the alarm is raised once (not every window) and again only after
    the operator's reset; the FDI predictor stays, scan by scan, the plain Kalman predictor on the
    raw data (computed here on its own), as no compensation and no state correction happened."""
    model = make_model(*MODELS["2x2"])
    energy, _ = window_energy(model, "sensor", 1, WINDOW)
    b = SNR / np.sqrt(energy)
    bound = b / 2
    ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=["sensor:y2"],
                                            compensation_bounds={"sensor:y2": bound}))
    rng, excite = np.random.default_rng(4), np.random.default_rng(99)
    x, xhat, u_prev, events = np.zeros(model.n), np.zeros(model.n), np.zeros(model.m), []
    reset_at = 6 * WINDOW
    for k in range(10 * WINDOW):
        e = rng.multivariate_normal(np.zeros(model.r), model.ve)
        y = model.c @ x + e + np.array([0.0, b])
        if k == reset_at:
            events += ftcs.reset("sensor:y2", float(k))
        events += ftcs.update(y, u_prev, float(k)).events
        np.testing.assert_allclose(ftcs.state_estimate, xhat, rtol=0, atol=1e-9)
        u = excite.normal(size=model.m)
        x = model.phi @ x + model.gamma @ u + model.k @ e
        xhat = model.phi @ xhat + model.gamma @ u + model.k @ (y - model.c @ xhat)
        u_prev = u
    isolated = [ev for ev in events if ev.kind == "fault_isolated"]
    alarms = [ev for ev in events if ev.kind == "compensation_beyond_bound"]
    assert len([ev for ev in isolated if ev.t_s < reset_at]) >= 3
    assert all(abs(ev.magnitude) > bound for ev in isolated)
    assert not [ev for ev in events if ev.kind == "compensation_applied"]
    assert ftcs.compensation == {"sensor:y1": 0.0, "sensor:y2": 0.0, "actuator:u1": 0.0, "actuator:u2": 0.0}
    assert [(ev.t_s < reset_at, ev.location.key, ev.step, ev.cumulative, ev.bound) for ev in alarms] == [
        (True, "sensor:y2", "isolation", 0.0, bound), (False, "sensor:y2", "isolation", 0.0, bound)]
    first_after_reset = next(ev for ev in isolated if ev.t_s >= reset_at)
    assert [ev.estimate for ev in alarms] == [isolated[0].magnitude, first_after_reset.magnitude]
    assert alarms[0].operator_visible and EVENT_ADAPTER.validate_python(alarms[0].model_dump(mode="json")) == alarms[0]


def test_a_bias_within_its_bound_is_compensated_exactly_as_without_bounds():
    """Bounds above the estimates change nothing: the same events, compensation and state."""
    model, unbounded, recs = _faulty_ftcs()
    b = unbounded.compensation["sensor:y2"]
    bounds = {key: 2 * abs(b) for key in unbounded.compensation}
    bounded = FaultTolerance(model, FtcsConfig(window=WINDOW, disturbance_hypothesis=True,
                                               compensation_bounds=bounds))
    energy, _ = window_energy(model, "sensor", 1, WINDOW)
    again = simulate(bounded, model, 3 * WINDOW, [("sensor", 1, SNR / np.sqrt(energy), 0)], np.random.default_rng(4))
    assert len(events_of(recs, "compensation_applied")) == 2  # the isolation and its refinement
    assert [ev for r_ in again for ev in r_["step"].events] == [ev for r_ in recs for ev in r_["step"].events]
    assert bounded.compensation == unbounded.compensation
    np.testing.assert_array_equal(bounded.state_estimate, unbounded.state_estimate)


def test_a_refinement_beyond_its_bound_is_not_applied():
    """The isolation (11.03) fits under the bound, its refinement (to 11.62) would not: the isolation
    is compensated, the refinement raises the alarm with its increment and changes nothing."""
    model, _, recs = _faulty_ftcs()
    (first, second) = events_of(recs, "compensation_applied")
    assert 0 < first.cumulative < second.cumulative  # this realisation's refinement grows the estimate
    bound = (first.cumulative + second.cumulative) / 2
    bounded = FaultTolerance(model, FtcsConfig(window=WINDOW, disturbance_hypothesis=True,
                                               compensation_bounds={"sensor:y2": bound}))
    energy, _ = window_energy(model, "sensor", 1, WINDOW)
    again = simulate(bounded, model, 3 * WINDOW, [("sensor", 1, SNR / np.sqrt(energy), 0)], np.random.default_rng(4))
    assert events_of(again, "compensation_applied") == [first]
    (alarm,) = events_of(again, "compensation_beyond_bound")
    assert (alarm.scan, alarm.step, alarm.estimate, alarm.cumulative, alarm.bound) == (
        second.scan, "refinement", second.delta, first.cumulative, bound)
    assert bounded.compensation["sensor:y2"] == first.cumulative
    assert again[second.scan]["step"].corrections == []  # no state correction either


def test_compensation_bounds_config_errors():
    for bounds, match in (({"disturbance:y1": 1.0}, "only sensor and actuator"), ({"sensor:y1": 0.0}, "> 0"),
                          ({"sensor:y1": float("nan")}, "finite"), ({"sensor:y1": float("inf")}, "finite"),
                          ({"valve:u1": 1.0}, "not a location"), ({"sensor:y1": True}, "float"),
                          ({"sensor:y1": "4"}, "float")):
        with pytest.raises(ValueError, match=match):
            FtcsConfig(compensation_bounds=bounds)
    with pytest.raises(ValueError, match="compensation_bounds: 'actuator:u9'"):
        FaultTolerance(make_model(*MODELS["2x2"]), FtcsConfig(window=WINDOW, compensation_bounds={"actuator:u9": 1.0}))


def test_default_compensation_bounds_are_fractions_of_range_and_span():
    ranges = {"level": (0.0, 25.0), "temperature": (3.6, 21.0)}
    limits = {"level_setpoint": (4.0, 20.0), "steam_valve": (4.0, None)}
    assert default_compensation_bounds(ranges, limits) == {
        "sensor:level": 0.25 * 25.0, "sensor:temperature": 0.25 * (21.0 - 3.6), "actuator:level_setpoint": 0.5 * 16.0}
    assert default_compensation_bounds(ranges, limits, sensor_fraction=0.1, actuator_fraction=0.5) == {
        "sensor:level": 0.1 * 25.0, "sensor:temperature": 0.1 * (21.0 - 3.6), "actuator:level_setpoint": 0.5 * 16.0}
    with pytest.raises(ValueError, match="level"):
        default_compensation_bounds({"level": (5.0, 5.0)}, {})
    with pytest.raises(ValueError, match="sensor_fraction"):
        default_compensation_bounds(ranges, limits, sensor_fraction=0.0)
    # what a service passes: its model's transmitter ranges and input limits
    model = model_io.load(Path(__file__).resolve().parents[1] / "models" / "csth-unmeasured.json")
    bounds = default_compensation_bounds(ranges, dict.fromkeys(model.input_names, (4.0, 20.0)))
    FaultTolerance(model, FtcsConfig.csth(compensation_bounds=bounds))


# ------------------------------------------------------------------------------------------


def bench_ftcs(scans: int = 20000) -> None:
    """Per-scan cost of update() for r = 2, m = 2, n = 10, N = 100 (no fault, noisy)."""
    model = make_model(0, 10, 2, 2)
    ftcs = FaultTolerance(model, FtcsConfig.csth(disturbance_hypothesis=True))
    rng = np.random.default_rng(0)
    ys, us = rng.normal(size=(scans, 2)) * 0.1, rng.normal(size=(scans, 2))
    t = time.perf_counter()
    for k in range(scans):
        ftcs.update(ys[k], us[k], float(k))
    per = (time.perf_counter() - t) / scans
    window = np.zeros((101, 2))
    t = time.perf_counter()
    for _ in range(1000):
        ftcs._hyp.statistic(window)
    glr = (time.perf_counter() - t) / 1000
    print(f"update(): {per * 1e6:.1f} µs/scan mean over {scans} scans; GLR evaluation at confirmation "
          f"{glr * 1e6:.1f} µs")
    # While refining: a sensor bias isolated at about scan 100 and refined to 10N (median, so
    # that the isolation's onset search and the steps, once per window, do not count).
    b = SNR / np.sqrt(window_energy(model, "sensor", 1, 100)[0])
    for refine in (False, True):
        ftcs = FaultTolerance(model, FtcsConfig.csth(enabled=["sensor:y1", "sensor:y2"], refine=refine,
                                                     refinement_precision=1e-9))
        x, spent = np.zeros(model.n), []
        for k in range(1000):
            e = rng.multivariate_normal(np.zeros(model.r), model.ve)
            y = model.c @ x + e + np.array([0.0, b])
            t = time.perf_counter()
            ftcs.update(y, np.zeros(model.m), float(k))
            spent.append(time.perf_counter() - t)
            x = model.phi @ x + model.k @ e
        print(f"refine={refine}: {np.median(spent[200:]) * 1e6:.1f} µs/scan median over scans 200–999 "
              f"(compensation {ftcs.compensation['sensor:y2']:.2f}, bias {b:.2f})")


if __name__ == "__main__":
    bench_ftcs()


# ------------------------------------------------------------------------------------------
# A fault that begins inside a window opened by a false FDT alarm


SPIKE_SCAN = 10


def spike_then_sensor_bias(model, snr, onset, **config):
    """Noise-free but for one spike at scan 10 that opens a window; a y1 bias of snr·σ from
    `onset`. Returns the bias and the events of 3 windows after the onset."""
    ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW, **config))
    b = snr * np.sqrt(model.ve[0, 0])
    spike = 6.0 * np.sqrt(np.diag(model.ve))
    x = np.zeros(model.n)
    events = []
    for k in range(onset + 3 * WINDOW):
        kick = spike if k == SPIKE_SCAN else np.zeros(model.r)
        y = model.c @ x + kick + (np.array([b, 0.0]) if k >= onset else 0.0)
        events += ftcs.update(y, np.zeros(model.m), float(k)).events
        x = model.phi @ x + model.k @ kick
    return b, events


def only_isolation(model, events, b, onset):
    """The single isolation, of y1's sensor, from `onset`, exact (noise-free)."""
    isolated = [ev for ev in events if ev.kind == "fault_isolated"]
    assert len(isolated) == 1, [(e.location.key, e.magnitude, e.occurred_s) for e in isolated]
    ev = isolated[0]
    assert ev.location.key == location_key(model, "sensor", 0) and ev.occurred_s == onset
    assert ev.magnitude == pytest.approx(b, rel=1e-9)
    return ev


def test_fault_inside_a_false_alarm_window_is_reanchored_to_its_onset():
    """The bias starts at 35, inside the spike's window. The window is confirmed (spike + fault),
    the onset is moved to 35, and a full window from there isolates the bias exactly, the spike
    outside it."""
    model, onset = make_model(*MODELS["2x2"]), 35
    b, events = spike_then_sensor_bias(model, 4.0, onset)
    assert only_isolation(model, events, b, onset).confirmed_s == onset + WINDOW


def test_fault_at_the_end_of_a_false_alarm_window_is_isolated_from_its_onset():
    """The bias starts at 47, later than the first search reaches (offset 37 > N − N/10): the
    candidate moves to the nearest onset it can reach (46, so that window closes at 86), and the
    search over that window finds the true onset and isolates there, exactly."""
    model, onset = make_model(*MODELS["2x2"]), 47
    assert onset - SPIKE_SCAN > WINDOW - WINDOW // 10
    b, events = spike_then_sensor_bias(model, 4.0, onset)
    reach = SPIKE_SCAN + WINDOW - WINDOW // 10
    assert only_isolation(model, events, b, onset).confirmed_s == reach + WINDOW


def test_fault_hidden_in_a_rejected_window_is_isolated_from_its_onset():
    """A smaller bias starts at 48, so late that the spike window's test rejects. The next window
    (alarm at 51) confirms; the onset is placed back at 48, in the rejected window, and the
    isolation from there is exact, where one aligned at the alarm (the signature's start missed)
    would be biased."""
    model, onset = make_model(*MODELS["2x2"]), 48
    b, events = spike_then_sensor_bias(model, 3.0, onset, onset_confirmation=False)
    assert [ev.candidate_s for ev in events if ev.kind == "fct_rejected"][:1] == [float(SPIKE_SCAN)]
    assert only_isolation(model, events, b, onset).confirmed_s > SPIKE_SCAN + 2 * WINDOW


def test_the_onset_confirmation_keeps_a_fault_the_window_of_a_false_alarm_would_lose():
    """The same fault with the onset confirmation (the default): the spike window's own tests fail,
    but the GLR over the onsets inside it passes its Bonferroni threshold; the window is moved to the
    best onset there and, one window on, isolated exactly from the fault's onset — a window earlier than
    through the rejected window and the earlier-onset search."""
    model, onset = make_model(*MODELS["2x2"]), 48
    b, events = spike_then_sensor_bias(model, 3.0, onset)
    assert not [ev for ev in events if ev.kind == "fct_rejected" and ev.candidate_s == SPIKE_SCAN]
    assert only_isolation(model, events, b, onset).confirmed_s <= SPIKE_SCAN + 2 * WINDOW + 1


@pytest.mark.parametrize("kind", ["sensor", "actuator"])
def test_isolation_and_refinement_equal_the_ml_estimate_from_the_onset(kind):
    """Index check against brute force, N = 5 (short enough that every signature row differs). A
    window is forced open at scan c (private fields: every onset from 2N before c to N after it is
    then reachable, with and without a re-anchoring already done); the bias starts at c + o. After
    the refinement the cumulative estimate must equal the ML estimate over every innovation from the
    onset on (Σ gᵀV⁻¹e / Σ gᵀV⁻¹g, g aligned at the onset), and the predictor's state error must be
    exactly (b − b̂) J(age) — what a wrong row, length or age anywhere would break."""
    model, N, b, i = make_model(*MODELS["2x2"]), 5, 30.0, 1
    key = location_key(model, kind, i)
    G, J = signatures(model.phi, model.gamma, model.c, model.k, 4 * N + 2, kind)
    shift = 1 if kind == "actuator" else 0
    vinv = np.linalg.inv(model.ve)
    checked = 0
    for reanchored, offsets in ((False, range(-2 * N, N)), (True, range(1, N))):
        for o in offsets:
            ftcs = FaultTolerance(model, FtcsConfig(window=N, enabled=[key], refinement_precision=1e-9))
            ftcs.fdt_threshold, ftcs.fct_threshold = np.inf, -1.0  # every window confirms
            c = 3 * N + 5
            onset = c + o
            rng = np.random.default_rng(100 + o)
            x, u_prev, noise, applied = np.zeros(model.n), np.zeros(model.m), [], []
            for k in range(c + 3 * N + 5):
                if k == c:
                    ftcs._candidate, ftcs._fct_sum, ftcs._reanchored = Candidate(c, float(c)), 0.0, reanchored
                e = 0.5 * rng.multivariate_normal(np.zeros(model.r), model.ve)
                noise.append(e)
                y = model.c @ x + e + (b * np.eye(model.r)[i] if kind == "sensor" and k >= onset else 0.0)
                u = rng.normal(size=model.m)
                step = ftcs.update(y, u_prev, float(k))
                isolated = [ev for ev in step.events if ev.kind == "fault_isolated"]
                assert not isolated or isolated[0].occurred_s == onset
                applied += [ev.cumulative for ev in step.events if ev.kind == "compensation_applied"]
                if len(applied) == 2:  # the refinement: check, and stop
                    g = G[shift : shift + k - onset + 1, :, i]
                    inn = b * g + np.array(noise[onset:])
                    ml = np.einsum("ja,ab,jb->", g, vinv, inn) / np.einsum("ja,ab,jb->", g, vinv, g)
                    assert applied[1] == pytest.approx(ml, abs=1e-9)
                    expected = (b - applied[1]) * J[k - onset + shift][:, i]
                    np.testing.assert_allclose(ftcs.state_estimate - x, expected, atol=1e-9)
                    checked += 1
                    break
                bias_u = b * np.eye(model.m)[i] if kind == "actuator" and k + 1 >= onset else 0.0
                x = model.phi @ x + model.gamma @ (u + bias_u) + model.k @ e
                u_prev = u
    assert checked == 3 * N + N - 1


@pytest.mark.parametrize("second_onset", [51, 60])
def test_a_fault_beginning_in_the_refinement_window_of_another_is_sized_apart(second_onset):
    """Noise-free: a y1 bias from scan 10 is isolated at 50 and refined at 91; a y2 bias begins inside
    that refinement window. The refinement must not fold it into y1 (its tail window does not fit y1
    alone), and the window watched while the refinement changed the compensation must not be used:
    both biases end up exact."""
    model = make_model(*MODELS["2x2"])
    ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW))
    b = 4.0 * np.sqrt(np.diag(model.ve))
    x = np.zeros(model.n)
    for k in range(400):
        y = model.c @ x + (np.array([b[0], 0.0]) if k >= 10 else 0.0) + (np.array([0.0, b[1]]) if k >= second_onset
                                                                       else 0.0)
        ftcs.update(y, np.zeros(model.m), float(k))
        x = model.phi @ x
    comp = ftcs.compensation
    assert comp[location_key(model, "sensor", 0)] == pytest.approx(b[0], rel=1e-6)
    assert comp[location_key(model, "sensor", 1)] == pytest.approx(b[1], rel=1e-6)


def test_faults_starting_at_random_times_are_isolated():
    """With αFDT = 0.2 a false-alarm window is open most of the time; faults start regardless
    (not `when_idle`). The first isolation after onset names the fault in at least 9 of 10 runs."""
    model = make_model(*MODELS["3out"])
    cfg = FtcsConfig(window=WINDOW)
    hits = 0
    for seed in range(10):
        ftcs = FaultTolerance(model, cfg)
        kind, i = (("sensor", seed % model.r) if seed % 2 else ("actuator", seed % model.m))
        energy, _ = window_energy(model, kind, i, WINDOW)
        start = 97 + seed
        recs = simulate(ftcs, model, start + 4 * WINDOW, [(kind, i, SNR / np.sqrt(energy), start)],
                        np.random.default_rng(100 + seed))
        after = [ev for ev in events_of(recs, "fault_isolated") if ev.confirmed_s >= start]
        hits += bool(after) and after[0].location.key == location_key(model, kind, i)
    assert hits >= 9


def test_glr_confirmation_keeps_false_confirmations_below_twice_alpha_fct():
    """chi2_or_glr: under no fault each hypothesis's T over the window (first innovation left out,
    so independent of the alarm that opened it) is χ²(1), so P(max T > χ²₁(1 − αFCT/H)) ≤ αFCT and
    the rate of either test is ≤ 2 αFCT (plus the chi2 test's conditioning, measured above)."""
    model = make_model(*MODELS["3out"])
    rates = {}
    for rule in ("chi2", "chi2_or_glr"):
        # Isolation switched off in effect (nothing compensated), so a false compensation cannot
        # bias the innovations of the windows that follow.
        cfg = FtcsConfig(window=10, alpha_fdt=0.2, alpha_fct=0.05, alpha_isolation=1e-12, confirmation=rule)
        ftcs = FaultTolerance(model, cfg)
        recs = simulate(ftcs, model, 20000, (), np.random.default_rng(9))
        confirmed = len(events_of(recs, "fault_confirmed"))
        tests = confirmed + len(events_of(recs, "fct_rejected"))
        rates[rule] = confirmed / tests
    p_chi2 = rates["chi2"]
    extra = rates["chi2_or_glr"] - p_chi2  # confirmations only the GLR test made
    assert 0.0 <= extra <= cfg.alpha_fct + 4 * np.sqrt(cfg.alpha_fct / tests), rates


def test_glr_confirmation_finds_absorbed_actuator_biases_the_chi2_test_misses():
    """A small actuator bias (4 σ of its GLR estimate over a full window) whose innovation signature
    the predictor absorbs: the window's χ² sum often stays below δ, the matched GLR statistic does
    not. Over 10 seeds the GLR confirmation finds clearly more (measured: 3 against 8)."""
    model = make_model(*MODELS["2x2"])
    energy, _ = window_energy(model, "actuator", 0, WINDOW)
    b = 4.0 / np.sqrt(energy)
    hits = {}
    for rule in ("chi2", "chi2_or_glr"):
        hits[rule] = 0
        for seed in range(10):
            ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW, confirmation=rule, onset_confirmation=False))
            recs = simulate(ftcs, model, 300, [("actuator", 0, b, 0)], np.random.default_rng(seed))
            iso = events_of(recs, "fault_isolated")
            hits[rule] += bool(iso) and iso[0].location.key == location_key(model, "actuator", 0)
    assert hits["chi2_or_glr"] >= 7 and hits["chi2_or_glr"] >= hits["chi2"] + 4, hits


def test_refinement_combines_two_windows_into_a_better_estimate():
    """After accommodation the residual b − b̂₁ shows in the next window through the signature's
    tail; combining both (ML over 2N+2 innovations) must cut the estimate's spread. Expected ratio
    of standard deviations √(c₁ / (c₁ + c₂)), checked over 40 seeds with a 25 % allowance."""
    model = make_model(*MODELS["2x2"])
    kind, i = "sensor", 1
    energy, _ = window_energy(model, kind, i, WINDOW)
    b = SNR / np.sqrt(energy)
    errors = {True: [], False: []}
    for refine in (False, True):
        for seed in range(40):
            ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW, refine=refine))
            simulate(ftcs, model, 3 * WINDOW + 5, [(kind, i, b, 0)], np.random.default_rng(200 + seed))
            errors[refine].append(ftcs.compensation[location_key(model, kind, i)] - b)
    hyp = FaultTolerance(model, FtcsConfig(window=WINDOW))._hyp
    h = [loc.key for loc in hyp.locations].index(location_key(model, kind, i))
    c1, c12 = hyp.energy_cum[WINDOW, h], hyp.energy_cum[2 * WINDOW + 1, h]
    expected = np.sqrt(c1 / c12)
    ratio = np.std(errors[True]) / np.std(errors[False])
    print(f"refinement: std ratio {ratio:.3f}, expected {expected:.3f}")
    assert expected < 0.95  # the tail carries information, else the test would prove nothing
    assert ratio < expected * 1.25 and abs(np.mean(errors[True])) < 3 * np.std(errors[True]) / np.sqrt(40)


def test_track_follows_the_plant_without_testing():
    """FTCS off: `track` runs the same predictor as `update` (state equal to a detection-only run
    on the same data) but raises nothing and compensates nothing, even with a bias present."""
    model = make_model(*MODELS["2x2"])
    rng = np.random.default_rng(12)
    tracked = FaultTolerance(model, FtcsConfig(window=WINDOW))
    reference = FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=[]))
    x = np.zeros(model.n)
    for k in range(300):
        e = rng.multivariate_normal(np.zeros(model.r), model.ve)
        y = model.c @ x + e + (np.array([0.0, 5.0]) if k >= 100 else 0.0)
        u = rng.normal(size=model.m)
        tracked.track(y, u)
        reference.update(y, u, float(k))
        x = model.phi @ x + model.gamma @ u + model.k @ e
    np.testing.assert_allclose(tracked.state_estimate, reference.state_estimate, atol=1e-12)
    assert all(v == 0 for v in tracked.compensation.values()) and not tracked.watching


# ------------------------------------------------------------------------------------------
# Refinement over the growing window from the onset, and the reported intervals


def plain_innovations(model, records):
    """Innovations of the fault-free Kalman predictor on the raw data of a `simulate` run (no
    compensation, no correction): e⁰(k) = y − C x̂, the data an ML fit from the onset is made on."""
    xhat, out = np.zeros(model.n), []
    excite = np.random.default_rng(99)  # the commands `simulate` applied
    for rec in records:
        e = rec["y"] - model.c @ xhat
        out.append(e)
        xhat = model.phi @ xhat + model.gamma @ excite.normal(size=model.m) + model.k @ e
    return np.array(out)


@pytest.mark.parametrize("kind", ["sensor", "actuator"])
def test_every_refinement_step_equals_the_least_squares_fit_from_the_onset(kind):
    """Noisy data, a bias from the first scan, refinement to 6 windows with a precision never
    reached: at the isolation and at every step, the compensation in force equals the weighted
    least-squares fit (numpy lstsq on whitened data) of the plain predictor's innovations e⁰
    from the reported onset to that scan on the signature g aligned there, and the interval's
    half-width is 1.96 times the fit's standard error; the FDI's state error is exactly
    (b − b̂) J(age), so every step kept the predictor consistent with the compensation."""
    model, i = make_model(*MODELS["2x2"]), 1
    key = location_key(model, kind, i)
    energy, _ = window_energy(model, kind, i, WINDOW)
    b = SNR / np.sqrt(energy)
    ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=[key], refinement_precision=1e-9,
                                            refinement_max_windows=6, interval="model"))
    recs = simulate(ftcs, model, 7 * WINDOW, [(kind, i, b, 0)], np.random.default_rng(22))
    (iso,) = events_of(recs, "fault_isolated")  # and no false confirmation in this realisation
    onset, shift = int(iso.occurred_s), 1 if kind == "actuator" else 0
    e0 = plain_innovations(model, recs)
    G, J = signatures(model.phi, model.gamma, model.c, model.k, 7 * WINDOW, kind)
    white = np.linalg.cholesky(np.linalg.inv(model.ve)).T  # Wᵀ W = Ve⁻¹
    applied = events_of(recs, "compensation_applied")
    assert len(applied) == 6  # the isolation (row N) and a step every N rows, the last at row 6N − 1
    assert applied[-1].scan == onset + 6 * WINDOW - 1
    for ev in applied:
        rows = ev.scan - onset + 1
        a = (white @ G[shift : shift + rows, :, i].T).T.reshape(-1, 1)
        z = (white @ e0[onset : ev.scan + 1].T).T.reshape(-1)
        (fit,), *_ = np.linalg.lstsq(a, z, rcond=None)
        se = 1 / np.sqrt(float(a[:, 0] @ a[:, 0]))
        assert ev.cumulative == pytest.approx(fit, rel=1e-9)
        assert ev.interval_95 == pytest.approx((fit - 1.959964 * se, fit + 1.959964 * se), rel=1e-6)
        rec = recs[ev.scan]
        np.testing.assert_allclose(rec["xhat"] - rec["x"], (b - ev.cumulative) * J[rows - 1 + shift][:, i],
                                   atol=1e-9 * b)
    assert ftcs.compensation_interval_95 == {key: list(applied[-1].interval_95)} and ftcs.refining is None
    assert [rec["refining"] for rec in recs[applied[0].scan - 1 : applied[0].scan + 2]] == [None, key, key]


def test_refinement_stops_at_its_precision():
    """With refinement_precision above the isolation's relative standard error (1/25) nothing is
    refined; with one that a later step reaches first, the refinement stops at that step (its
    steps until then as without a precision)."""
    model, i = make_model(*MODELS["2x2"]), 1
    energy, _ = window_energy(model, "sensor", i, WINDOW)
    b = SNR / np.sqrt(energy)

    def steps(precision):
        ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=["sensor:y2"], refinement_precision=precision,
                                                interval="model"))
        recs = simulate(ftcs, model, 11 * WINDOW, [("sensor", i, b, 0)], np.random.default_rng(22))
        confirmed = [ev.scan for ev in events_of(recs, "fault_confirmed")] + [np.inf]
        return [(ev.cumulative, (ev.interval_95[1] - ev.interval_95[0]) / (2 * 1.959964))
                for ev in events_of(recs, "compensation_applied") if ev.scan < confirmed[1]]  # the first fault's

    assert len(steps(0.5)) == 1  # the isolation's estimate is precise enough: nothing to refine
    full = steps(1e-9)
    assert len(full) == 10  # isolation at row N, a step every N rows up to row 10N − 1
    se = [v for _, v in full]
    assert all(a > b_ for a, b_ in itertools.pairwise(se))  # more data, smaller standard error
    rel = [e / abs(v) for v, e in full]
    k = next(k for k in range(2, len(rel)) if rel[k] < min(rel[:k]))  # the first step to reach …
    np.testing.assert_allclose(steps((rel[k] + min(rel[:k])) / 2), full[: k + 1], rtol=1e-12)  # … this


def test_the_interval_covers_the_bias_95_percent_and_the_spread_is_the_cramer_rao_bound():
    """200 seeds of a sensor bias on the exact model (innovations white, covariance Ve), refined
    to 5 windows: the interval in force at the end covers the bias in 90–99 % of seeds (binomial,
    p = 0.95, n = 200: sd 1.5 %; the band is −3.3 … +2.6 sd, so a correct interval fails it with
    probability < 1e-3 and one of half or twice the right width, 68 % or 99.99 % coverage, passes it
    with probability < 1e-3) and z = (b̂ − b)/se has a standard deviation within 0.8–1.2 (the sd
    of a 200-sample sd is 5 %): the estimates spread as the Cramér–Rao bound 1/√C says."""
    model, i, n = make_model(*MODELS["2x2"]), 1, 200
    window = 20
    energy, _ = window_energy(model, "sensor", i, window)
    b = 10 / np.sqrt(energy)
    cfg = FtcsConfig(window=window, enabled=["sensor:y2"], refinement_precision=1e-9, refinement_max_windows=5)
    z, covered = [], 0
    for seed in range(n):
        ftcs = FaultTolerance(model, cfg)
        simulate(ftcs, model, 5 * window + 10, [("sensor", i, b, 0)], np.random.default_rng(1000 + seed))
        low, high = ftcs.compensation_interval_95["sensor:y2"]
        covered += low <= b <= high
        z.append((ftcs.compensation["sensor:y2"] - b) / ((high - low) / (2 * 1.959964)))
    assert 0.90 <= covered / n <= 0.99, covered
    assert 0.8 <= np.std(z, ddof=1) <= 1.2 and abs(np.mean(z)) < 4 / np.sqrt(n), (np.mean(z), np.std(z))


@pytest.mark.parametrize(("second", "second_onset"), [(1, 150), (1, 230), (0, 150)])
def test_a_fault_beginning_later_in_the_growing_window_is_not_folded_into_the_first(second, second_onset):
    """Noise-free: a y1 bias from scan 10 is isolated at 50 and refined after every window; a
    second bias (on y2, or a further step on y1) begins several windows later. The refinement
    must stop before folding it in (the window it began in does not fit y1 alone) or, if a step
    took part of it, go back to the estimate from before its onset once it is confirmed; both
    sizes end up exact (on y1: the sum)."""
    model = make_model(*MODELS["2x2"])
    ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW))
    b = 4.0 * np.sqrt(np.diag(model.ve))
    first, later = np.array([b[0], 0.0]), b[second] * np.eye(2)[second]
    x = np.zeros(model.n)
    for k in range(900):
        y = model.c @ x + (first if k >= 10 else 0.0) + (later if k >= second_onset else 0.0)
        ftcs.update(y, np.zeros(model.m), float(k))
        x = model.phi @ x
    expected = first + later
    comp = ftcs.compensation
    assert comp[location_key(model, "sensor", 0)] == pytest.approx(expected[0], rel=1e-6)
    assert comp[location_key(model, "sensor", 1)] == pytest.approx(expected[1], abs=1e-6 * b[1])


def test_a_new_fault_takes_back_the_refinement_steps_made_after_its_onset():
    """A y1 bias from scan 0 is refined every window; a y2 bias begins at 117, three scans before
    the step at 120, too little of it for that step's consistency test, so the step folds some of
    it in. At y2's confirmation the refinement ends and y1's compensation goes back to the least-
    squares fit (numpy, whitened) of the plain predictor's innovations from y1's onset to the scan
    before y2's reported onset; nothing of y1 changes after that."""
    model = make_model(*MODELS["2x2"])
    e1, _ = window_energy(model, "sensor", 0, WINDOW)
    e2, _ = window_energy(model, "sensor", 1, WINDOW)
    ftcs = FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=["sensor:y1", "sensor:y2"],
                                            refinement_precision=1e-9))
    recs = simulate(ftcs, model, 400, [("sensor", 0, SNR / np.sqrt(e1), 0), ("sensor", 1, SNR / np.sqrt(e2), 117)],
                    np.random.default_rng(0))
    first, second = events_of(recs, "fault_isolated")
    assert (first.location.signal, second.location.signal) == ("y1", "y2") and 117 <= second.occurred_s <= 118
    y1 = [ev for ev in events_of(recs, "compensation_applied") if ev.location.signal == "y1"]
    assert [ev.scan for ev in y1] == [40, 80, 120, second.scan]  # isolation, two steps, the take-back
    o1, o2 = int(first.occurred_s), int(second.occurred_s)
    G, _ = signatures(model.phi, model.gamma, model.c, model.k, o2 - o1, "sensor")
    white = np.linalg.cholesky(np.linalg.inv(model.ve)).T
    a = (white @ G[: o2 - o1, :, 0].T).T.reshape(-1, 1)
    z = (white @ plain_innovations(model, recs)[o1:o2].T).T.reshape(-1)
    (fit,), *_ = np.linalg.lstsq(a, z, rcond=None)
    assert y1[-1].cumulative == pytest.approx(fit, rel=1e-9) and y1[-1].cumulative != y1[-2].cumulative
    assert ftcs.compensation["sensor:y1"] == y1[-1].cumulative


# ------------------------------------------------------------------------------------------
# Issue 29: the sandwich interval, the onset confirmation, the withdrawal of a sensor compensation


@pytest.mark.parametrize("a", [0.0, 0.5, -0.5])
def test_the_sandwich_standard_error_is_the_closed_form_of_ar1_innovations(a):
    """Innovations e(t) = a e(t−1) + w(t), Γ(k) = a^|k| V: for a constant signature g over n rows,
    Var D = gᵀV⁻¹g · Σ_{i,l} a^|i−l| (closed form, no estimation), so se = √(Var D)/C with
    C = n gᵀV⁻¹g. The running sandwich fed 40 000 such innovations must give it within 8 % (the
    Bartlett weights' bias at 2N lags is 1.2 % here, the estimate's noise ≈ 3 %); with a < 0 the
    variance is below the bound and the standard error is the bound, 1/√C."""
    from service.core.ftcs.intervals import InnovationCovariance

    ve, n, N = np.diag([1.0, 0.5]), 200, 40
    cov = InnovationCovariance(ve, 2 * N, 1000 * N, N)
    rng = np.random.default_rng(5)
    e = np.zeros(2)
    for _ in range(40000):
        e = a * e + np.sqrt(1 - a * a) * rng.multivariate_normal(np.zeros(2), ve)
        cov.push(e)
    g = np.array([1.0, 0.5])
    q = float(g @ np.linalg.inv(ve) @ g)
    c = n * q
    pairs = n + 2 * sum((n - k) * a**k for k in range(1, n))
    exact = max(np.sqrt(q * pairs) / c, 1 / np.sqrt(c))
    weighted = np.tile(np.linalg.inv(ve) @ g, (n, 1))
    assert cov.standard_error(weighted, c) == pytest.approx(exact, rel=0.08)
    if a < 0:
        assert cov.standard_error(weighted, c) == 1 / np.sqrt(c)


def test_the_onset_confirmation_adds_at_most_alpha_fct_false_confirmations():
    """Under no fault the GLR maximised over the N − N/10 later onsets of a window and H hypotheses
    exceeds χ²₁ at αFCT/(H·onsets) with probability ≤ αFCT (Bonferroni), so the confirmations it adds
    to the other two tests stay within αFCT of them (4 binomial sd of slack)."""
    model = make_model(*MODELS["3out"])
    rates, tests = {}, 0
    for onset in (False, True):
        cfg = FtcsConfig(window=10, alpha_fdt=0.2, alpha_fct=0.05, alpha_isolation=1e-12, onset_confirmation=onset)
        recs = simulate(FaultTolerance(model, cfg), model, 20000, (), np.random.default_rng(9))
        confirmed = len(events_of(recs, "fault_confirmed"))
        tests = confirmed + len(events_of(recs, "fct_rejected"))
        rates[onset] = confirmed / tests
    assert 0.0 <= rates[True] - rates[False] <= 0.05 + 4 * np.sqrt(0.05 / tests), rates


# Model 15's first channel: a sensor bias and an innovation shift on it correlate 0.94 over a window,
# so a window often cannot tell them apart, while ten windows can (their difference in T grows with
# the rows).
RECLASSIFY_MODEL = (15, 5, 2, 2)


def test_a_load_compensated_as_a_sensor_bias_is_withdrawn_and_becomes_an_innovation_offset():
    """An innovation shift (a load the model's noise path carries) on y1, 5 σ of its one-window estimate,
    with the sensor and disturbance hypotheses of y1 and no separation (the isolation takes the argmax,
    so a window that cannot tell the two apart often picks the sensor). Over 12 seeds (measured: 6 end
    with a sensor compensation without the withdrawal, 3 with it) the withdrawal halves the seeds that
    end with one, and where it acts it undoes the compensation exactly: the predictor's state right after
    it is the one of an FDI that never compensated anything (an innovation offset changes no state). The
    same size of real sensor bias is never withdrawn."""
    model = make_model(*RECLASSIFY_MODEL)
    sigma = 1 / np.sqrt(np.linalg.inv(model.ve)[0, 0] * (WINDOW + 1))
    b, fault = 5.0 * sigma, ("disturbance", 0, 5.0 * sigma, 20)
    left = {}
    for reclassify in (False, True):
        cfg = FtcsConfig(window=WINDOW, disturbance_hypothesis=True, separation=False, refinement_precision=1e-9,
                         enabled=["sensor:y1", "disturbance:y1"], reclassify=reclassify)
        left[reclassify] = 0
        for seed in range(12):
            ftcs = FaultTolerance(model, cfg)
            recs = simulate(ftcs, model, 12 * WINDOW, [fault], rng=np.random.default_rng(seed))
            left[reclassify] += ftcs.compensation["sensor:y1"] != 0.0
            scans = [k for k, rec in enumerate(recs) if any(ev.kind == "compensation_withdrawn"
                                                            for ev in rec["step"].events)]
            if scans:
                plain = FaultTolerance(model, FtcsConfig(window=WINDOW, enabled=[]))
                ref = simulate(plain, model, scans[0] + 1, [fault], rng=np.random.default_rng(seed))
                np.testing.assert_allclose(recs[scans[0]]["xhat"], ref[-1]["xhat"], atol=1e-9)
            real = FaultTolerance(model, cfg)
            assert not events_of(simulate(real, model, 12 * WINDOW, [("sensor", 0, b, 20)],
                                          rng=np.random.default_rng(seed)), "compensation_withdrawn"), seed
    assert left[True] <= left[False] / 2 and left[False] >= 4, left


def test_a_refinement_step_that_is_no_more_precise_is_not_applied():
    """The rule on its own (Refinement with a given standard error per window length): a step whose
    standard error is not below that of the estimate in force leaves it in force (apply false, the
    estimate and its standard error the ones in force, the consistency test still against them), one
    below it is applied; the last row ends the refinement either way."""
    from service.core.ftcs.refinement import Refinement

    model, N = make_model(*MODELS["2x2"]), WINDOW
    hyp = FaultTolerance(model, FtcsConfig(window=N, enabled=["sensor:y2"]))._hyp
    rng = np.random.default_rng(1)
    history = rng.multivariate_normal(np.zeros(2), model.ve, size=N + 1) + 3.0 * hyp.signature[: N + 1, :, 0]
    d, _ = hyp.statistic(history)
    ses = {N + 1: 1.0, 2 * N + 1: 1.2, 3 * N + 1: 0.9, 4 * N: 0.95}  # rows → standard error
    ref = Refinement.start(hyp, 0, 0, N + 1, d, 4 * N, 1e-9, ses[N + 1])
    steps = []
    for scan in range(N + 1, 4 * N):
        ref.observe(hyp, scan, rng.multivariate_normal(np.zeros(2), model.ve))
        if ref.due(N, 4 * N):
            steps.append(ref.step(hyp, np.inf, 1e-9, 4 * N, lambda h, rows: ses[rows]))
    first = float(d[0] / hyp.energy_cum[N, 0])
    assert [(s.apply, s.final) for s in steps] == [(False, False), (True, False), (False, True)]
    assert (steps[0].estimate, steps[0].standard_error) == (first, 1.0)  # the isolation's stays
    assert steps[1].standard_error == 0.9 and steps[2].standard_error == 0.9
    assert ref.last_row == 3 * N  # the estimate in force is from row 3N
