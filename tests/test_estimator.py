"""Kalman predictors against independent results: the model's own K, and a brute-force Riccati iteration."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apc_common.model import InnovationsModel
from service.core.estimator import AugmentationError, Formulation, Predictor, augment, kalman_gain
from service.core.synthetic import random_stable_model


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 8), r=st.integers(1, 3))
def test_riccati_of_innovations_noise_returns_model_gain(seed, n, r):
    model = random_stable_model(np.random.default_rng(seed), n=n, m=2, r=r)
    k, ve = model.k, model.ve
    k_riccati, p, ve_pred = kalman_gain(model.phi, model.c, k @ ve @ k.T, ve, k @ ve)
    np.testing.assert_allclose(k_riccati, k, atol=1e-8)
    np.testing.assert_allclose(ve_pred, ve, atol=1e-10)
    assert np.max(np.abs(p)) < 1e-8  # an exact innovations model has P = 0


def _riccati_by_iteration(phi, c, r1, r2, r12, steps=20_000):
    """Time-varying Kalman predictor gain iterated to convergence: independent of scipy's DARE."""
    p = np.eye(phi.shape[0])
    for _ in range(steps):
        s = c @ p @ c.T + r2
        k = (phi @ p @ c.T + r12) @ np.linalg.inv(s)
        p_next = phi @ p @ phi.T + r1 - k @ s @ k.T
        if np.max(np.abs(p_next - p)) < 1e-15:
            break
        p = p_next
    return k


@pytest.mark.parametrize("formulation", ["ssmpc-a", "ssmpc-b", "ssmpc-c"])
def test_augmented_gain_matches_riccati_iteration(formulation):
    model = random_stable_model(np.random.default_rng(3), n=4, m=2, r=2)
    aug = augment(model, formulation, q_disturbance=1e-3)
    nd = aug.nd
    r1 = np.zeros((aug.na, aug.na))
    r1[: model.n, : model.n] = model.k @ model.ve @ model.k.T
    r1[model.n :, model.n :] = 1e-3 * np.eye(nd)
    r12 = np.vstack([model.k @ model.ve, np.zeros((nd, model.r))])
    k_iter = _riccati_by_iteration(aug.phi, aug.c, r1, model.ve, r12)
    np.testing.assert_allclose(aug.k, k_iter, atol=1e-6)


def test_cmpc_is_open_loop_model_plus_constant_output_bias():
    model = random_stable_model(np.random.default_rng(5), n=5, m=2, r=2)
    pred = Predictor(augment(model, Formulation.CMPC))
    rng = np.random.default_rng(0)
    x_open = np.zeros(model.n)
    for _ in range(30):
        y, u = rng.normal(size=2), rng.normal(size=2)
        _, z = pred.innovate(y)
        pred.commit(z, u)
        # DMC: bias = y(k) − C x̂(k) with x̂ the deterministic model run open loop.
        np.testing.assert_allclose(pred.disturbance, y - model.c @ x_open, atol=1e-12)
        x_open = model.phi @ x_open + model.gamma @ u
        np.testing.assert_allclose(pred.x[: model.n], x_open, atol=1e-12)


def test_more_disturbance_states_than_outputs_is_rejected():
    model = random_stable_model(np.random.default_rng(1), n=4, m=3, r=2)
    with pytest.raises(AugmentationError, match="not observable"):
        augment(model, "ssmpc-b")


def test_undetectable_input_bias_is_rejected():
    # Two inputs with identical effect: their biases cannot be told apart.
    base = random_stable_model(np.random.default_rng(2), n=4, m=2, r=2)
    gamma = np.column_stack([base.gamma[:, 0], base.gamma[:, 0]])
    model = InnovationsModel.from_arrays(base.phi, gamma, base.c, base.k, base.ve)
    with pytest.raises(AugmentationError, match="not detectable"):
        augment(model, "ssmpc-b")
