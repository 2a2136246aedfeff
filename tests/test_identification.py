"""Tests of service.core.identification: recovery of a known innovations model by both methods,
the building blocks against closed forms, data checks, and the CSTH emulator."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from scipy import linalg

from apc_common import model as model_io
from plant_emulator.csth.config import CsthConfig
from plant_emulator.csth.plant import CsthPlant
from service.commands import identify as run
from service.config.paths import models_dir
from service.core.identification import data as data_io
from service.core.identification import gobf, reduction, subspace
from service.core.identification.excitation import ExcitationSpec, design, gbn, mls, prbs
from service.core.identification.validation import correlation, dc_gain, residual_tests, step_response

# A known 2 × 2 innovations model, n = 3: a complex pair 0.9 ± 0.2j and a real pole 0.6;
# predictor poles −0.137, 0.563, 0.674.
PHI = np.array([[0.9, 0.2, 0.0], [-0.2, 0.9, 0.0], [0.0, 0.0, 0.6]])
GAMMA = np.array([[1.0, 0.0], [0.5, 1.0], [0.0, 0.8]])
C = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 1.0]])
K = np.array([[0.5, 0.1], [0.0, 0.4], [0.2, 0.3]])
VE = np.array([[0.04, 0.01], [0.01, 0.09]])
N_SYNTH = 4000


def simulate(n_samples: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    u = np.sign(rng.standard_normal((n_samples, 2)))
    e = rng.standard_normal((n_samples, 2)) @ np.linalg.cholesky(VE).T
    x = np.zeros(3)
    y = np.zeros((n_samples, 2))
    for t in range(n_samples):
        y[t] = C @ x + e[t]
        x = PHI @ x + GAMMA @ u[t] + K @ e[t]
    return u - u.mean(0), y - y.mean(0)


def markov(phi: np.ndarray, b: np.ndarray, c: np.ndarray, count: int = 30) -> np.ndarray:
    return np.array([c @ np.linalg.matrix_power(phi, i) @ b for i in range(count)])


@pytest.fixture(scope="module")
def synthetic() -> tuple[np.ndarray, np.ndarray]:
    return simulate(N_SYNTH, np.random.default_rng(1))


# Tolerances. With N = 4000, unit-power inputs and innovations of std 0.2–0.3 the standard
# error of a Markov parameter is ≈ 0.3/√4000 ≈ 0.005 and of a diagonal Ve entry ≈ √(2/N) ≈ 2 %.
# CVA has in addition a finite-horizon bias ∝ 0.674^h; the GOBF route estimates the
# deterministic and noise parts separately (not efficient) and truncates their combination
# to order 3, which costs more: its bounds are wider. The observed errors (seeds 1–3) are
# about half of each bound.
@pytest.mark.parametrize(
    ("method", "tol_markov", "tol_k", "tol_pole", "tol_ve"),
    [("subspace", 0.03, 0.05, 0.08, 0.08), ("gobf", 0.08, 0.10, 0.15, 0.25)],
)
def test_both_methods_recover_a_known_model(synthetic, method, tol_markov, tol_k, tol_pole, tol_ve):
    u, y = synthetic
    if method == "subspace":
        est = subspace.identify(u, y, horizon=10)
        assert est.report["order"] == 3  # chosen by AIC
    else:
        est = gobf.identify(u, y, poles=[[0.7, 0.8 + 0.1j]] * 2, noise_poles=[0.5, 0.3], order=3)
    assert np.abs(markov(est.phi, est.gamma, est.c) - markov(PHI, GAMMA, C)).max() < tol_markov
    assert np.abs(markov(est.phi, est.k, est.c) - markov(PHI, K, C)).max() < tol_k
    true_p = np.sort(np.abs(np.linalg.eigvals(PHI - K @ C)))
    est_p = np.sort(np.abs(np.linalg.eigvals(est.phi - est.k @ est.c)))
    assert np.abs(est_p - true_p).max() < tol_pole
    assert np.all(np.abs(np.diag(est.ve) / np.diag(VE) - 1) < tol_ve)
    assert abs(est.ve[0, 1] - VE[0, 1]) < 0.01


def test_gobf_order_by_aic_matches_the_impulse_response(synthetic):
    u, y = synthetic
    est = gobf.identify(u, y, poles=[[0.7, 0.8 + 0.1j]] * 2, noise_poles=[0.5, 0.3])
    assert est.report["order"] >= 3
    assert np.abs(markov(est.phi, est.gamma, est.c) - markov(PHI, GAMMA, C)).max() < 0.04
    # The refined deterministic poles of input 1 include the true complex pair.
    pairs = [p for p in est.report["deterministic_refinement"]["poles"][0] if "j" in p]
    assert pairs and abs(complex(pairs[0].replace("±", "+")) - (0.9 + 0.2j)) < 0.02


def test_riccati_gives_back_k_of_an_exact_innovations_model():
    # METHOD.md §1: R1 = K Ve Kᵀ, R12 = K Ve, R2 = Ve → the same K.
    k = subspace._riccati_gain(PHI, C, K @ VE @ K.T, K @ VE, VE)
    np.testing.assert_allclose(k, K, atol=1e-9)


def test_gobf_basis_is_orthonormal_and_filters_like_its_state_space():
    poles = [0.5, 0.8 + 0.3j, -0.2, 0.0]
    a, b = gobf.basis(poles)
    # Impulse responses of the states (row i: time i + 1), inner products by brute force.
    imp = np.array([np.linalg.matrix_power(a, i) @ b[:, 0] for i in range(400)])
    np.testing.assert_allclose(imp.T @ imp, np.eye(a.shape[0]), atol=1e-10)
    # First basis function in closed form: √(1−ξ²)/(z−ξ) → √(1−ξ²) ξ^(k−1), k ≥ 1.
    np.testing.assert_allclose(imp[:9, 0], np.sqrt(0.75) * 0.5 ** np.arange(9), atol=1e-12)
    w = np.random.default_rng(0).standard_normal(300)
    x = np.zeros(a.shape[0])
    ref = []
    for t in range(300):
        ref.append(x.copy())
        x = a @ x + b[:, 0] * w[t]
    np.testing.assert_allclose(gobf.filter_basis(poles, w), np.array(ref), atol=1e-12)


def test_balanced_truncation_removes_a_duplicated_mode_exactly():
    # Two copies of the same system in parallel, outputs summed: McMillan degree 3, not 6.
    phi = linalg.block_diag(PHI, PHI)
    gamma = np.vstack([GAMMA, GAMMA]) * 0.5
    c = np.hstack([C, C])
    k = np.vstack([K, K]) * 0.5
    (pr, gr, cr, kr), hsv = reduction.truncate(phi, gamma, c, k, 3)
    assert hsv.size == 3  # zero Hankel singular values are dropped
    np.testing.assert_allclose(markov(pr, gr, cr), markov(PHI, GAMMA, C), atol=1e-9)
    np.testing.assert_allclose(markov(pr, kr, cr), markov(PHI, K, C), atol=1e-9)
    # Hankel singular values = √eig(Wc Wo) of the original system.
    b = np.hstack([GAMMA, K])
    wc = linalg.solve_discrete_lyapunov(PHI, b @ b.T)
    wo = linalg.solve_discrete_lyapunov(PHI.T, C.T @ C)
    np.testing.assert_allclose(np.sort(hsv), np.sort(np.sqrt(np.linalg.eigvals(wc @ wo).real)), rtol=1e-8)


def test_prbs_is_a_maximum_length_sequence_and_gbn_holds_on_average():
    s = mls(7)
    # The periodic autocorrelation of an MLS is N at lag 0 and −1 at every other lag.
    acf = [np.dot(s, np.roll(s, k)) for k in range(s.size)]
    assert acf[0] == 127 and all(v == -1 for v in acf[1:])
    p = prbs(1000, 2, 4)
    assert set(np.unique(p)) == {-1.0, 1.0}
    assert abs(correlation(p[:, 0], p[:, 1], 0)[0]) < 0.1
    g = gbn(20000, 1, 8, np.random.default_rng(3))[:, 0]
    assert abs(g.size / (np.count_nonzero(np.diff(g)) + 1) - 8) < 0.5
    e = design(ExcitationSpec(kind="gbn", samples=50, amplitude=[0.5, 2.0], switch_time=5, seed=1), 2)
    assert set(np.abs(e[:, 0])) == {0.5} and set(np.abs(e[:, 1])) == {2.0}


def test_residual_tests_pass_white_noise_and_flag_coloured_noise():
    rng = np.random.default_rng(5)
    w = rng.standard_normal((5000, 1))
    u = rng.standard_normal((5000, 1))
    white = residual_tests(w, u)
    assert white.auto_outside[0] <= 2 and white.ljung_box_p[0] > 0.001
    coloured = np.convolve(w[:, 0], [1.0, 0.5])[:5000, None]
    assert residual_tests(coloured, u).auto_outside[0] >= 1
    leaky = w + 0.3 * np.roll(u, 2, axis=0)
    assert residual_tests(leaky, u).cross_outside[0][0] >= 1


def _dataset_csv(tmp_path, n=200, drop=None, nan_at=None):
    rng = np.random.default_rng(0)
    cols = {"time": np.arange(n) * 1.0, "u1": rng.standard_normal(n), "y1": rng.standard_normal(n)}
    if nan_at is not None:
        cols["y1"][nan_at] = np.nan
    if drop:
        del cols[drop]
    path = tmp_path / "d.csv"
    path.write_text(",".join(cols) + "\n" + "\n".join(",".join(repr(float(c[i])) for c in cols.values())
                                                      for i in range(n)) + "\n")
    return path


def test_bad_data_files_are_refused_with_a_clear_message(tmp_path):
    with pytest.raises(data_io.DataError, match=r"missing column\(s\) \['y1'\]"):
        data_io.load(_dataset_csv(tmp_path, drop="y1"), ["u1"], ["y1"])
    with pytest.raises(data_io.DataError, match=r"column 'y1' has 1 NaN/infinite value.*row 17"):
        data_io.load(_dataset_csv(tmp_path, nan_at=17), ["u1"], ["y1"])
    short = data_io.load(_dataset_csv(tmp_path, n=200), ["u1"], ["y1"])
    with pytest.raises(data_io.DataError, match="too short: subspace with horizon 20"):
        run.identify_dataset(short, run.MethodSpec(method="subspace", horizon=20))
    with pytest.raises(data_io.DataError, match=r"too short: GOBF .* at order 6"):
        run.identify_dataset(short, run.MethodSpec(method="gobf", order=6))


def test_data_round_trip_and_identify_from_a_file(tmp_path, synthetic):
    u, y = synthetic
    d = data_io.Dataset(u + 5.0, y + 2.0, 60.0, ("a", "b"), ("c", "d"), "synthetic")
    for name in ("d.csv", "d.npz"):
        data_io.save(d, tmp_path / name)
        back = data_io.load(tmp_path / name, ["a", "b"], ["c", "d"])
        np.testing.assert_array_equal(back.u, d.u)
        assert back.sample_time_s == 60.0
    model, results = run.identify_dataset(back, run.MethodSpec(method="subspace", horizon=10), u0=np.full(2, 5.0))
    model_io.save(model, tmp_path / "m.json")
    loaded = model_io.load(tmp_path / "m.json")
    assert loaded.sample_time_s == 60.0 and loaded.provenance["identification"]["order"] == 3
    # y0 is the steady output at u0: the offsets the data were built with come back (the
    # estimation part's mean input is not 5, so the model's gain has to do the correction).
    np.testing.assert_allclose(loaded.y0, 2.0, atol=0.1)
    np.testing.assert_allclose(dc_gain(loaded), markov(PHI, GAMMA, C, 400).sum(0), atol=0.1)
    np.testing.assert_allclose(step_response(loaded, 400)[-1], dc_gain(loaded), atol=1e-6)
    assert results[1].fit_one_step[0] > 80


def test_apc_identify_prints_its_verdict(tmp_path, synthetic, capsys):
    u, y = synthetic
    data_io.save(data_io.Dataset(u, y, 1.0, ("a", "b"), ("c", "d"), "synthetic"), tmp_path / "d.csv")
    from service.cli import main

    assert main(["identify", "--data", str(tmp_path / "d.csv"), "--inputs", "a,b", "--outputs", "c,d",
                 "--method", "subspace", "--horizon", "10", "--out", str(tmp_path / "m.json")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == "verdict: fit for control"  # CVA recovers this system (above)


def test_validation_recording_holds_the_held_out_data_and_the_tests(tmp_path, synthetic):
    """`apc identify --rrd`: read the recording back and compare with the arrays that went in."""
    from rerun.chunk import RrdReader

    from dashboards.identification import write_identification_recording
    from service.core.identification.validation import validation_curves

    u, y = synthetic
    exact = model_io.InnovationsModel.from_arrays(PHI, GAMMA, C, K, VE, input_names=["a", "b"],
                                                  output_names=["c", "d"])
    data = data_io.Dataset(u[:500], y[:500], 1.0, ("a", "b"), ("c", "d"), "synthetic")
    curves = validation_curves(exact, data)
    path = write_identification_recording(tmp_path / "id.rrd", curves, "summary text")
    values: dict[str, list] = {}
    reader = RrdReader(path)
    for store in reader.recordings():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            for col in (n for n in batch.schema.names if n.endswith("Scalars:scalars")):
                values.setdefault(chunk.entity_path, []).extend(v[0] for v in batch.column(col).to_pylist())
    np.testing.assert_allclose(values["/validation/c/measured"], y[:500, 0])
    # The exact model's one-step predictor leaves white residuals: lag 0 is 1, the rest inside the bound.
    auto = values["/residual_autocorrelation/d/value"]
    assert auto[0] == pytest.approx(1.0) and max(abs(a) for a in auto[1:]) < curves.bound
    # Five time constants of the slowest mode: within 1 % of the DC gain.
    assert values["/step_response/c/a"][-1] == pytest.approx(dc_gain(exact)[0, 0], rel=1e-2)


def test_the_verdict_passes_the_true_model_and_says_what_is_wrong_with_wrong_ones(synthetic):
    """Issue 25: `apc identify` gave figures but no verdict. Against the system that made the data: the
    true model is fit for control with nothing to add; one without the second input's path, or with its
    gains 30 % high, is not fit (its simulation error several times what its noise model allows), naming
    the input it misses; one with half the Kalman gain (its residuals coloured) is fit with the
    reservation that the residuals are not white."""
    from service.core.identification.validation import validate
    from service.core.identification.verdict import verdict

    u, y = synthetic
    data = data_io.Dataset(u, y, 1.0, ("a", "b"), ("c", "d"), "synthetic")

    def judged(phi, gamma, k):
        model = model_io.InnovationsModel.from_arrays(phi, gamma, C, k, VE, input_names=["a", "b"],
                                                      output_names=["c", "d"])
        return verdict(model, [validate(model, part) for part in data.split(0.7)])

    exact = judged(PHI, GAMMA, K)
    assert (exact.fit, exact.reasons, exact.headline) == (True, (), "fit for control")
    no_b = judged(PHI, GAMMA * [1.0, 0.0], K)
    assert not no_b.fit and no_b.headline == "not fit for control"
    assert [r.split(":")[0] for r in no_b.reasons[:2]] == ["c", "d"] and "times what its own noise" in no_b.reasons[0]
    assert any("correlate with b" in r for r in no_b.reasons) and not any("with a " in r for r in no_b.reasons)
    assert "--samples" in no_b.text()  # what to do
    high_gains = judged(PHI, GAMMA * 1.3, K)
    assert not high_gains.fit
    half_noise_model = judged(PHI, GAMMA, K / 2)
    assert half_noise_model.fit and half_noise_model.headline == "fit for control, with reservations"
    assert any(r.startswith("c: residuals not white") for r in half_noise_model.reasons)
    assert "apc simulate --config" in half_noise_model.text()


# ---------------------------------------------------------------------------------------------
# CSTH emulator
# ---------------------------------------------------------------------------------------------


def csth_step_gains(delta=(0.5, 1.5), settle=1500):
    """Steady-state gains of the emulator, noise off, central differences about the point."""
    def steady(du):
        p = CsthPlant(CsthConfig(noise="off"))
        for _ in range(settle):
            p.step(p.spec.nominal_inputs + du, np.zeros(1))
        return p.measure()[1][:2]

    cols = []
    for j, d in enumerate(delta):
        e = np.zeros(2)
        e[j] = d
        cols.append((steady(e) - steady(-e)) / (2 * d))
    return np.column_stack(cols)


# The shipped feedforward model (csth.json, the hot-water flow measured) and the paper's (csth-unmeasured.json).
# csth.json's held-out level residuals have 4 of 25 lags outside (docs/identification.md: open): the whiteness
# test is expected to fail on it, strictly, so that the day a better recipe ships it says so.
_OPEN_WHITENESS = pytest.mark.xfail(strict=True, reason="csth.json's level residuals: 4 of 25 lags outside "
                                    "(docs/identification.md, open)")


@pytest.fixture(scope="module", params=["csth-unmeasured", pytest.param("csth", marks=_OPEN_WHITENESS)])
def csth_model(request):
    return run.identify_recipe(run.SHIPPED[request.param])


def test_csth_model_is_stable_white_and_has_the_emulators_gains(csth_model):
    model, results = csth_model
    assert np.max(np.abs(np.linalg.eigvals(model.phi))) < 1.0
    held_out = results[1]
    assert held_out.fit_one_step[0] > 85 and held_out.fit_one_step[1] > 85
    g_model, g_plant = dc_gain(model), csth_step_gains()
    print(f"CSTH DC gain: model {g_model.round(4).tolist()}, step test {g_plant.round(4).tolist()}")
    # Every gain within 10 % of its output's largest step-test gain (cross gains near zero have
    # no relative error to speak of), and the direct gains within 10 % of themselves.
    scale = np.abs(g_plant).max(axis=1, keepdims=True)
    assert np.all(np.abs(g_model - g_plant) < 0.10 * scale)
    for i in range(2):
        assert abs(g_model[i, i] / g_plant[i, i] - 1) < 0.10
    # Whiteness on held-out data (last: the gains above hold for both models): at most 3 of the 25 lags
    # outside ±2.58/√N per output.
    assert max(held_out.tests.auto_outside) <= 3


def test_shipped_models_load_and_carry_their_provenance():
    for name in ("csth", "scp"):
        m = model_io.load(models_dir() / f"{name}.json")
        assert m.provenance["plant"] == name and m.provenance["validation"]
    scp = model_io.load(models_dir() / "scp.json")
    assert scp.sample_time_s == 240.0
    # SCP case 1: the identified DC gain against the problem's nominal gains (SCP.md), within
    # 10 % of each output's largest (measured: 3.4 % at most).
    nominal = np.array([[4.05, 1.77, 5.88], [5.39, 5.72, 6.90], [4.38, 4.42, 7.20]])
    assert np.all(np.abs(dc_gain(scp) - nominal) < 0.10 * np.abs(nominal).max(axis=1, keepdims=True))


# "Same system": a regenerated model may differ from the shipped one by floating-point rounding
# (another CPU or BLAS kernel), never by more. Measured differences from rounding: SCP 5e-5 of
# an output's largest noise Markov parameter, 3e-6 for the input ones, 2e-7 on the DC gain (this
# 2-core machine against the shipped file); CSTH 2e-13. A different plant seed (the estimate's
# own spread) moves them by 1.6 % (CSTH Ve) to 98 % (SCP noise path) (CSTH seed 13, SCP seed 23).
# 1e-3 sits 20× above rounding and 16× below the smallest seed effect (docs/identification.md).
SAME_SYSTEM_TOL = 1e-3


def same_system_differences(new: model_io.InnovationsModel, shipped: model_io.InnovationsModel) -> dict[str, float]:
    """How far `new` is from `shipped` as a system, each as a fraction of its output's scale:
    Markov parameters of the input and noise paths over the time the slowest mode takes to decay
    to 1e-3, DC gain, Ve and y0 (state coordinates and order may differ)."""
    assert (new.input_names, new.output_names, new.sample_time_s) == (
        shipped.input_names, shipped.output_names, shipped.sample_time_s)
    np.testing.assert_allclose(new.u0, shipped.u0, rtol=1e-9)
    rho = np.max(np.abs(np.linalg.eigvals(shipped.phi)))
    count = int(np.ceil(np.log(1e-3) / np.log(rho)))
    out = {}
    for label, path in (("input Markov", "gamma"), ("noise Markov", "k")):
        a = markov(shipped.phi, getattr(shipped, path), shipped.c, count)
        b = markov(new.phi, getattr(new, path), new.c, count)
        out[label] = float(np.max(np.abs(b - a).max(axis=(0, 2)) / np.abs(a).max(axis=(0, 2))))
    g_new, g_shipped = dc_gain(new), dc_gain(shipped)
    out["DC gain"] = float(np.max(np.abs(g_new - g_shipped) / np.abs(g_shipped).max(axis=1, keepdims=True)))
    sd = np.sqrt(np.diag(shipped.ve))
    out["Ve"] = float(np.max(np.abs(new.ve - shipped.ve) / np.outer(sd, sd)))
    out["y0"] = float(np.max(np.abs(new.y0 - shipped.y0) / sd))
    return out


def assert_same_system(new: model_io.InnovationsModel, shipped: model_io.InnovationsModel) -> None:
    differences = same_system_differences(new, shipped)
    assert max(differences.values()) <= SAME_SYSTEM_TOL, differences


def _readme_without_figures(text: str) -> list[str]:
    """models/README.md with the numbers of the model summaries masked (the models are compared
    as systems above); the prose and the recipe lines stay exact."""
    lines, in_summary = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            in_summary = not in_summary
        lines.append(re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", line) if in_summary else line)
    return lines


def test_same_system_check_tells_rounding_from_a_different_system():
    shipped = model_io.load(models_dir() / "scp.json")
    rounded = dataclasses.replace(shipped, k=shipped.k * (1 + 1e-6), gamma=shipped.gamma * (1 - 1e-6))
    assert_same_system(rounded, shipped)
    with pytest.raises(AssertionError):  # a 1 % gain change is a different system
        assert_same_system(dataclasses.replace(shipped, gamma=shipped.gamma * 1.01), shipped)
    # Another realisation of the same system (a similarity transform) is the same system.
    t = np.random.default_rng(0).standard_normal((shipped.n, shipped.n)) + 3 * np.eye(shipped.n)
    ti = np.linalg.inv(t)
    similar = dataclasses.replace(shipped, phi=t @ shipped.phi @ ti, gamma=t @ shipped.gamma,
                                  k=t @ shipped.k, c=shipped.c @ ti)
    assert_same_system(similar, shipped)


@pytest.mark.slow
def test_regenerate_shipped_gives_the_same_systems(tmp_path):
    assert run.regenerate_shipped(tmp_path) == 0
    shipped = models_dir()
    for name in ("csth", "scp"):
        differences = same_system_differences(model_io.load(tmp_path / f"{name}.json"),
                                              model_io.load(shipped / f"{name}.json"))
        print(f"{name}: regenerated against models/ (fraction of scale): {differences}")
        assert max(differences.values()) <= SAME_SYSTEM_TOL, (name, differences)
    new, old = (_readme_without_figures((d / "README.md").read_text(encoding="utf-8")) for d in (tmp_path, shipped))
    assert new == old
