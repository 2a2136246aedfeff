"""Measured disturbances, forecasts and setpoint previews (issue 28, items 3 and 4), against independent
computations: the MPC with the disturbance as an input pinned at its reading, least squares on simulated
predictions, the model file's round trip and the identification of a known system."""

import dataclasses
import json
import re

import numpy as np
import pytest
from test_mpc import simulate_predictions

from apc_common.model import InnovationsModel, ModelFileError, load, save, validate
from service.commands.identify import SHIPPED, MethodSpec, disturbance_design, identify_dataset, split_disturbances
from service.core.controller import ControlCore, Known
from service.core.estimator import augment
from service.core.identification.data import Dataset
from service.core.identification.excitation import design
from service.core.identification.validation import validate as validate_model
from service.core.identification.verdict import verdict
from service.core.mpc import Mpc, MpcConfig, MpcProblem
from service.core.optimizer import OptimizerConfig
from service.core.preview import Preview, reference_shift
from service.core.synthetic import random_stable_model


def dv_model(seed: int = 3) -> InnovationsModel:
    """A stable 2 × 2 model with a third input made a measured disturbance (d0 = 0.5)."""
    full = random_stable_model(np.random.default_rng(seed), n=6, m=3, r=2, radius=0.9)
    full = dataclasses.replace(full, u0=np.array([0.0, 0.0, 0.5]), input_names=("u1", "u2", "v"))
    return split_disturbances(full, 1)


def test_a_model_file_with_measured_disturbances_round_trips_and_is_checked(tmp_path):
    model = dv_model()
    save(model, tmp_path / "m.json")
    back = load(tmp_path / "m.json")
    assert back.disturbance_names == ("v",) and np.array_equal(back.gamma_d, model.gamma_d)
    assert np.array_equal(back.d0, [0.5]) and back.with_disturbances_as_inputs().input_names == ("u1", "u2", "v")
    data = json.loads((tmp_path / "m.json").read_text())
    for mutate, message in ((lambda d: d.pop("d0"), "d0: required with gamma_d, disturbance_names"),
                            (lambda d: d.update(disturbance_names=["u1"]), "must be unique and differ"),
                            (lambda d: d["gamma_d"].pop(), "gamma_d: shape (5, 1), expected (6, 1)")):
        bad = json.loads(json.dumps(data))
        mutate(bad)
        with pytest.raises(ModelFileError, match=re.escape(message)):
            validate(bad)
    # A file without them is written exactly as before they existed: no new keys.
    plain = random_stable_model(np.random.default_rng(0), n=3, m=1, r=1)
    save(plain, tmp_path / "p.json")
    assert "gamma_d" not in json.loads((tmp_path / "p.json").read_text())


def known_system() -> tuple[InnovationsModel, Dataset]:
    """A known system whose third input is the measured disturbance v, and 6000 samples of it."""
    true = random_stable_model(np.random.default_rng(1), n=3, m=3, r=2, radius=0.8, k_scale=0.1)
    rng = np.random.default_rng(2)
    n_s = 6000
    u = rng.choice([-1.0, 1.0], size=(n_s, 3))
    x, y = np.zeros(3), np.empty((n_s, 2))
    e = rng.multivariate_normal(np.zeros(2), true.ve, size=n_s)
    for t in range(n_s):
        y[t] = true.c @ x + e[t]
        x = true.phi @ x + true.gamma @ u[t] + true.k @ e[t]
    return true, Dataset(u, y, 1.0, ("a", "b", "v"), ("y1", "y2"), "synthetic")


def test_identification_splits_a_known_systems_disturbance_gain():
    """CVA on data of a known system whose third input is the measured disturbance: Γd's Markov parameters
    come back (within 0.05 of the largest) and the model's inputs are the two others."""
    true, data = known_system()
    model, _ = identify_dataset(data, MethodSpec(method="subspace", horizon=10, validation_fraction=0.2),
                                u0=np.zeros(3), disturbances=1)
    assert model.input_names == ("a", "b") and model.disturbance_names == ("v",)

    def markov(phi, g, c):
        return np.array([c @ np.linalg.matrix_power(phi, i) @ g for i in range(15)])

    want, got = markov(true.phi, true.gamma[:, 2:], true.c), markov(model.phi, model.gamma_d, model.c)
    assert np.max(np.abs(got - want)) < 0.05 * np.max(np.abs(want))


def test_a_recipe_moves_only_the_disturbances_it_gives_amplitudes_for():
    """The CSTH recipe moves the hot water (±0.5 mA) and not the plant's cold-water temperature, with the
    one-signal design the shipped models/csth.json was identified on (broadcast to both disturbances, the
    design changed and moved the cold water ±0.5 °C; the slow test_regenerate_shipped_gives_the_same_systems
    compares the regenerated model with the shipped one)."""
    spec = SHIPPED["csth"].disturbance_excitation
    d = disturbance_design(spec, 2)
    assert d.shape == (spec.samples, 2) and not d[:, 1].any()
    np.testing.assert_array_equal(d[:, 0], design(spec, 1)[:, 0])
    assert set(np.abs(d[:, 0])) == {0.5}
    with pytest.raises(ValueError, match="3 amplitudes for 2 disturbances"):
        disturbance_design(spec.model_copy(update={"amplitude": [0.5, 0.1, 0.1]}), 2)


def test_the_verdict_names_a_measured_disturbance_the_model_misses():
    """The verdict reads the residual tests' columns as the inputs then the measured disturbances: the
    known system's model with its Γd zeroed leaves residuals that correlate with v, which the verdict names
    (it indexed the inputs alone, so any model with a measured disturbance raised IndexError)."""
    true, data = known_system()
    exact = dataclasses.replace(true, input_names=("a", "b", "v"))
    blind = dataclasses.replace(exact, gamma=exact.gamma * [1.0, 1.0, 0.0])
    # As identify_dataset does: validated with v as an input, judged as the model with v measured.
    judged = {name: verdict(split_disturbances(m, 1), [validate_model(m, part) for part in data.split(0.7)])
              for name, m in (("exact", exact), ("blind", blind))}
    assert judged["exact"].fit and not any("correlate with" in r for r in judged["exact"].reasons)
    assert not judged["blind"].fit
    assert any("correlate with v " in r for r in judged["blind"].reasons), judged["blind"].reasons
    assert not any("correlate with a " in r or "correlate with b " in r for r in judged["blind"].reasons)


def test_a_measured_disturbance_moves_the_mpc_as_a_pinned_input_does():
    """The held disturbance in the predictors' state gives exactly the move of an MPC whose model has it as an
    input pinned at its reading by its bounds (held over the horizon), scan after scan in closed loop."""
    model = dv_model()
    full = model.with_disturbances_as_inputs()
    cfg = MpcConfig(we=[1.0, 0.5], wu=[0.3, 0.3], u_low=[-2.0, -2.0], u_high=[2.0, 2.0], prediction_horizon=30,
                    control_horizon=5)
    pinned_cfg = cfg.model_copy(update={"wu": [0.3, 0.3, 0.0], "u_low": [-2.0, -2.0, -10.0],
                                        "u_high": [2.0, 2.0, 10.0]})
    core = ControlCore(model, cfg)
    pinned = ControlCore(full, pinned_cfg)
    rng = np.random.default_rng(5)
    for k in range(40):
        y, v = rng.normal(scale=0.3, size=2), 0.5 + rng.normal(scale=0.5)
        _scan_both(core, pinned, y, v, k)


def _scan_both(core: ControlCore, pinned: ControlCore, y: np.ndarray, v: float, k: int) -> None:
    """One scan of the core reading v and of the model with v as an input pinned at v by its bounds: the same
    moves."""
    pinned.set_limits(np.array([-2.0, -2.0, v]), np.array([2.0, 2.0, v]), np.full(2, -np.inf), np.full(2, np.inf))
    a = core.scan(y, np.zeros(2), float(k), known=Known(disturbances=np.array([v]))).u
    b = pinned.scan(y, np.zeros(2), float(k)).u[:2]
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_the_economic_layer_on_a_measured_disturbance_is_the_layer_on_a_pinned_input():
    """With the steady-state layer on (a cost on u1, the setpoints ranked after the limits), its MV and CV
    targets and the moves are those of the layer on the model with v as an input pinned at its reading by
    its bounds: the layer's offset c carries the held disturbance's steady state (Gd of the augmented model,
    v's column included), as the pinned model's G carries it as an input."""
    model = dv_model()
    cfg = MpcConfig(we=[1.0, 0.5], wu=[0.3, 0.3], u_low=[-2.0, -2.0], u_high=[2.0, 2.0], prediction_horizon=30,
                    control_horizon=5)
    pinned_cfg = cfg.model_copy(update={"wu": [0.3, 0.3, 0.0], "u_low": [-2.0, -2.0, -10.0],
                                        "u_high": [2.0, 2.0, 10.0]})
    layer = OptimizerConfig(costs={"u1": 1.0})
    core = ControlCore(model, cfg, optimizer=layer)
    pinned = ControlCore(model.with_disturbances_as_inputs(), pinned_cfg, optimizer=layer)
    rng = np.random.default_rng(5)
    bound_hit = False
    for k in range(30):
        y, v = rng.normal(scale=0.3, size=2), 0.5 + rng.normal(scale=0.5)
        _scan_both(core, pinned, y, v, k)
        ta, tb = core.optimizer_status()["targets"], pinned.optimizer_status()["targets"]
        assert tb["v"] == pytest.approx(v, abs=1e-9)
        for name in ("u1", "u2", "y1", "y2"):
            assert ta[name] == pytest.approx(tb[name], abs=1e-8), (k, name)
        bound_hit |= abs(ta["u2"]) == pytest.approx(2.0)
    assert bound_hit  # the layer's MV limits were active in some scans, not only its unconstrained optimum


def least_squares_move(aug, prob, z, y, trajectory, free, u_prev):
    """The unconstrained first move minimising Σ‖ŷ + free − yr‖²_WE + Σ‖Δu‖²_WU, yr the filtered reference of
    the setpoint trajectory, ŷ from simulated predictions (independent of the QP's matrices)."""
    p, q, m = prob.p, prob.q, aug.gamma.shape[1]
    yr, prev = np.empty((p, len(y))), y.copy()
    for j in range(p):
        prev = prob.alpha * prev + (1 - prob.alpha) * trajectory[j]
        yr[j] = prev
    base = simulate_predictions(aug, z, np.zeros((q, m)), p) + free
    cols = []
    for i in range(q * m):
        e = np.zeros(q * m)
        e[i] = 1.0
        cols.append((simulate_predictions(aug, z, e.reshape(q, m), p) + free - base).reshape(-1))
    d = np.eye(q * m) - np.eye(q * m, k=-m)
    e_prev = np.zeros(q * m)
    e_prev[:m] = u_prev
    sw_e, sw_u = np.sqrt(np.tile(prob.we, p)), np.sqrt(np.tile(prob.wu, q))
    a = np.vstack([sw_e[:, None] * np.array(cols).T, sw_u[:, None] * d])
    b = np.concatenate([sw_e * (yr - base).reshape(-1), sw_u * e_prev])
    return np.linalg.lstsq(a, b, rcond=None)[0][:m]


def test_a_setpoint_trajectory_and_a_forecast_are_the_least_squares_optimum_over_the_horizon():
    model = dv_model()
    cfg = MpcConfig(we=[1.0, 0.5], wu=[0.3, 0.3], prediction_horizon=25, control_horizon=4,
                    setpoint_filter=[0.5, 0.0])
    aug = augment(model, "cmpc")
    prob = MpcProblem.from_config(cfg, model)
    mpc = Mpc(aug, prob)
    rng = np.random.default_rng(7)
    z, y, u_prev = rng.normal(size=aug.na), rng.normal(size=2), rng.normal(size=2)
    r = np.array([0.2, -0.1])
    trajectory = np.tile(r, (prob.p, 1))
    trajectory[8:, 0] += np.linspace(0.0, 0.6, prob.p - 8)  # a ramp of CV 1 from step 8
    free = np.zeros((prob.p, 2))
    free[5:, 1] = 0.3  # a disturbance the forecast says will push CV 2
    shift = reference_shift(trajectory, r, prob.alpha) - free
    res = mpc.solve(z, y, r, u_prev, preview=Preview(shift, free))
    np.testing.assert_allclose(res.u, least_squares_move(aug, prob, z, y, trajectory, free, u_prev), atol=1e-6)
    # Without a preview the constant setpoint's move, which differs.
    assert np.max(np.abs(mpc.solve(z, y, r, u_prev).u - res.u)) > 1e-3


def test_a_forecast_moves_the_free_response_as_simulating_it_does():
    """ForecastMap's Δŷ equals the difference of two simulations of the model: the forecast against the
    disturbance held at its reading; a forecast equal to the reading changes nothing."""
    from service.core.preview import ForecastMap

    model = dv_model()
    p = 20
    held = np.array([0.3])
    forecast = held + np.r_[np.zeros(3), np.linspace(0, 1, p - 3)][:, None]

    def simulate(v_rows):
        x, out = np.zeros(model.n), []
        v = np.vstack([held, v_rows])  # v(k), v(k+1), …
        for j in range(p):
            x = model.phi @ x + model.disturbance_gain @ v[j]
            out.append(model.c @ x)
        return np.array(out)

    want = simulate(forecast) - simulate(np.tile(held, (p, 1)))
    fm = ForecastMap(model, p)
    np.testing.assert_allclose(fm.response(forecast, held), want, atol=1e-12)
    assert not fm.response(np.tile(held, (p, 1)), held).any()
