"""Offset-free control: brute-force closed-loop simulation with a plant that differs from the model."""

import numpy as np
import pytest

from service.core.controller import ControlCore
from service.core.mpc import MpcConfig
from service.core.synthetic import random_stable_model


def closed_loop(formulation, gain_error=1.0, input_disturbance=0.0, steps=600):
    model = random_stable_model(np.random.default_rng(21), n=4, m=2, r=2, radius=0.8)
    cfg = MpcConfig(formulation=formulation, prediction_horizon=40, control_horizon=5, we=[1.0, 1.0],
                    wu=[0.05, 0.05], u_low=[-50, -50], u_high=[50, 50], eps=1e-8)
    core = ControlCore(model, cfg)
    phi, c, gamma_true = model.phi, model.c, model.gamma * gain_error
    x = np.zeros(model.n)
    r = np.array([0.7, -0.4])
    for _ in range(steps):
        y = c @ x
        u = core.scan(y, r, 0.0).u
        x = phi @ x + gamma_true @ (u + input_disturbance)
    return c @ x, r


@pytest.mark.parametrize("formulation", ["cmpc", "ssmpc-a", "ssmpc-b"])
@pytest.mark.parametrize(("gain_error", "input_disturbance"), [(1.0, 0.3), (1.3, 0.0), (0.75, -0.2)])
def test_no_steady_state_offset(formulation, gain_error, input_disturbance):
    y, r = closed_loop(formulation, gain_error, input_disturbance)
    np.testing.assert_allclose(y, r, atol=1e-4)


def test_innovation_bias_formulation_is_offset_free_without_model_error():
    # SSMPC-C is the least robust (METHOD.md §2); on this model a +30 % gain error destabilises it,
    # so only the unmeasured input disturbance is checked here.
    y, r = closed_loop("ssmpc-c", 1.0, 0.3)
    np.testing.assert_allclose(y, r, atol=1e-4)


def test_without_disturbance_model_there_is_an_offset():
    """The check above can fail: a controller without integrating disturbance (plain predictor) is offset."""
    from service.core.estimator import Predictor, innovations_predictor
    from service.core.mpc import Mpc, MpcProblem

    model = random_stable_model(np.random.default_rng(21), n=4, m=2, r=2, radius=0.8)
    cfg = MpcConfig(prediction_horizon=40, control_horizon=5, we=[1.0, 1.0], wu=[0.05, 0.05], eps=1e-8)
    aug = innovations_predictor(model)
    mpc, pred = Mpc(aug, MpcProblem.from_config(cfg, model)), Predictor(aug)
    x, u, r = np.zeros(4), np.zeros(2), np.array([0.7, -0.4])
    for _ in range(600):
        y = model.c @ x
        _, z = pred.innovate(y)
        u = mpc.solve(z, y, r, u).u
        pred.commit(z, u)
        x = model.phi @ x + model.gamma @ (u + 0.3)
    assert np.max(np.abs(model.c @ x - r)) > 1e-2
