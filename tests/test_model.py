"""Model file schema: exact round trip and specific errors."""

import json

import numpy as np
import pytest

from apc_common.model import InnovationsModel, ModelFileError, load, save
from service.core.synthetic import random_stable_model


def _data(model: InnovationsModel) -> dict:
    return model.to_file().model_dump()


@pytest.fixture
def model():
    return random_stable_model(np.random.default_rng(0), n=4, m=2, r=2)


def test_save_load_round_trips_exactly(model, tmp_path):
    path = tmp_path / "m.json"
    save(model, path)
    back = load(path)
    for name in ("phi", "gamma", "c", "k", "ve", "u0", "y0"):
        assert np.array_equal(getattr(back, name), getattr(model, name)), name
    save(back, tmp_path / "m2.json")
    assert (tmp_path / "m2.json").read_text() == path.read_text()


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(phi=[[1.01, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 0.5, 0], [0, 0, 0, 0.5]]),
         "phi: spectral radius 1.01 >= 1; the method assumes an open-loop stable model"),
        (lambda d: d["ve"][0].__setitem__(1, 0.5), "ve: innovation covariance must be symmetric"),
        (lambda d: d.update(ve=[[1.0, 0.0], [0.0, -1.0]]), "ve: innovation covariance must be positive definite"),
        (lambda d: d["gamma"].pop(), "gamma: shape (3, 2), expected (4, 2)"),
        (lambda d: d["c"][0].__setitem__(0, float("nan")), "c: contains NaN"),
        (lambda d: d.update(u0=[0.0]), "u0: must be 2 finite numbers"),
        (lambda d: d.update(output_names=["a", "a"]), "names must be unique"),
        (lambda d: d.update(k=[[10.0, 0], [0, 10.0], [0, 0], [0, 0]]), "k: predictor Φ − KC has spectral radius"),
        (lambda d: d.update(colour="red"), "colour: Extra inputs are not permitted"),
        (lambda d: d.update(sample_time_s=0), "sample_time_s"),
    ],
)
def test_bad_model_files_are_refused_naming_the_field(model, tmp_path, mutate, message):
    data = _data(model)
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFileError) as err:
        load(path)
    assert message in str(err.value)
    assert str(path) in str(err.value)


def test_unreadable_file_is_refused(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{not json")
    with pytest.raises(ModelFileError, match="cannot read model file"):
        load(path)


def test_model_errors_shift_or_scale_the_markov_parameters():
    from service.core.model_error import delay_error, gain_error

    model = random_stable_model(np.random.default_rng(3), n=4, m=2, r=2)

    def markov(mod, count=6):
        return [mod.c @ np.linalg.matrix_power(mod.phi, i) @ mod.gamma for i in range(count)]

    h = markov(model, 7)
    np.testing.assert_allclose(markov(gain_error(model, 1.3)), [x / 1.3 for x in h[:6]], atol=1e-12)
    np.testing.assert_allclose(markov(delay_error(model, 1)), h[1:7], atol=1e-12)  # responds one sample early
    late = markov(delay_error(model, -1))
    np.testing.assert_allclose(late[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(late[1:], h[:5], atol=1e-12)  # one sample of delay more
    with pytest.raises(ValueError, match="samples"):
        delay_error(model, 2)
