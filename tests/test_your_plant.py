"""A plant the product does not ship: the user-plant protocol, a model file as the plant,
`apc excite`, and `apc simulate --config` with the service's own controller and FTCS, on the
Wood–Berry column of examples/wood-berry (docs/your-plant.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from apc_common import model as model_io
from plant_emulator.scenario import ScenarioError, ScenarioPlant, load_scenario, parse_scenario
from plant_emulator.user_plant import ClassPlant, UserPlantError, resolve_class
from service.cli import main
from service.commands.excite import ExperimentDesign, build_design
from service.commands.simulate import simulate
from service.commands.simulate.setup import SimulationSettings, setup_from_settings
from service.config import load_config
from service.core.identification.excitation import multisine

REPO = Path(__file__).resolve().parents[1]
WB = REPO / "examples" / "wood-berry"
PLANT = f"{WB / 'wood_berry.py'}:WoodBerryColumn"


def test_the_column_class_gives_the_transfer_functions_gains_and_dead_times(monkeypatch):
    import importlib.util

    spec = importlib.util.spec_from_file_location("wood_berry", WB / "wood_berry.py")
    wb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(wb)
    monkeypatch.setattr(wb, "NOISE_STD", 0.0)
    monkeypatch.setattr(wb, "FEED_STD", 0.0)
    for j, gains, delays in ((0, (12.8, 6.6), (1, 7)), (1, (-18.9, -19.4), (3, 3))):
        plant = wb.WoodBerryColumn(seed=0)
        u = np.array(wb.NOMINAL_INPUTS)
        u[j] += 0.1
        y = np.array([plant.step(u) for _ in range(400)]) - wb.NOMINAL_OUTPUTS
        for i in range(2):
            # the first sample that moves is 1 + dead time after the step (zero-order hold)
            assert np.flatnonzero(np.abs(y[:, i]) > 1e-12)[0] == delays[i], (i, j)
            assert y[-1, i] == pytest.approx(0.1 * gains[i], rel=1e-6)  # K after 400 min ≫ τ


def test_a_plant_class_that_breaks_the_protocol_is_named():
    with pytest.raises(UserPlantError, match="not 'module:Class'"):
        ClassPlant("wood_berry")
    with pytest.raises(UserPlantError, match="has no class Nope"):
        ClassPlant(f"{WB / 'wood_berry.py'}:Nope")
    with pytest.raises(ScenarioError, match="plant: class"):
        parse_scenario({"plant": {"kind": "python", "class": "no_such_module_xyz:P", "duration_s": 10}})
    with pytest.raises(ScenarioError, match=r"faults.0..signal: 'reflux' is not a measurement"):
        parse_scenario({"plant": {"kind": "python", "class": PLANT, "duration_s": 600},
                        "faults": [{"kind": "sensor_bias", "signal": "reflux", "at_s": 0, "magnitude": 1}]})


def test_a_plant_class_carries_its_extra_measurements_after_the_outputs(tmp_path):
    """The column's feed meter (extra_names, extras()): a measurement of every sample after the compositions,
    the class's own feed plus the meter's noise (std 0.005: within 5 σ), the compositions first, as the class's
    step returns them; a class with extra_names and no extras() is named."""
    plant = ClassPlant(PLANT, seed=3)
    assert plant.spec.measurement_names == ("top_composition", "bottoms_composition", "feed_flow")
    for _ in range(50):
        measured, truth = plant.measure()
        assert measured[2] == truth[2] == plant.user.extras()[0]
        assert measured[2] == pytest.approx(2.45 + plant.user._feed, abs=5 * 0.005)
        plant.step(np.array([2.0, 1.7]), np.zeros(0))
    bare = ClassPlant(PLANT, seed=3).user
    again = ClassPlant(PLANT, seed=3)
    for _ in range(20):
        y = bare.step(np.array([2.0, 1.7]))
        again.step(np.array([2.0, 1.7]), np.zeros(0))
        np.testing.assert_array_equal(again.measure()[0][:2], y)
    (tmp_path / "p.py").write_text("class P:\n    input_names = ('u',)\n    output_names = ('y',)\n"
                                   "    sample_time_s = 1.0\n    nominal_inputs = (0.0,)\n"
                                   "    extra_names = ('v',)\n    def __init__(self, seed): pass\n"
                                   "    def step(self, u): return u\n")
    with pytest.raises(UserPlantError, match="has extra_names but no extras"):
        ClassPlant(f"{tmp_path / 'p.py'}:P")


def test_scenario_faults_act_around_a_user_plant_as_around_the_shipped_ones():
    scenario = parse_scenario({"plant": {"kind": "python", "class": PLANT, "duration_s": 600, "seed": 4},
                               "faults": [{"kind": "sensor_bias", "signal": "top_composition", "at_s": 120,
                                           "magnitude": 0.3}]})
    clean = ScenarioPlant(parse_scenario({"plant": scenario.plant.model_dump(by_alias=True)}))
    faulty = ScenarioPlant(scenario)
    u = {"reflux": 2.0, "steam": 1.7}
    for k in range(6):
        a, b = clean.sample(), faulty.sample()
        bias = b.measured["top_composition"] - a.measured["top_composition"]
        assert bias == pytest.approx(0.3 if k * 60 >= 120 else 0.0, abs=1e-12)
        assert a.true_outputs == b.true_outputs
        clean.apply(u), faulty.apply(u)


def test_excitation_designs_keep_amplitudes_rate_and_input_limits():
    d = ExperimentDesign(input_names=["a", "b", "c"], nominal=[1.0, 2.0, 3.0], sample_time_s=1.0, samples=2000,
                         signal=["gbn", "prbs", "multisine"], amplitude=[0.5, 0.2, 0.1], hold=[10, 5, 1],
                         rate_limit=[0.05, 1.0, 1.0], seed=3)
    u = build_design(d)
    dev = u - [1.0, 2.0, 3.0]
    assert np.max(np.abs(np.diff(u[:, 0]))) <= 0.05 + 1e-12  # GBN through its rate limit: ramps
    assert np.max(np.abs(dev[:, 0])) == pytest.approx(0.5)
    assert set(np.round(dev[:, 1], 12)) == {-0.2, 0.2}  # PRBS: two levels
    assert np.max(np.abs(dev[:, 2])) == pytest.approx(0.1)
    with pytest.raises(ValueError, match=r"takes a above its high limit 1\.2"):
        build_design(d.model_copy(update={"high": [1.2, 9.0, 9.0]}))


def test_the_gbn_of_a_design_is_balanced_about_the_nominal_input_whatever_the_hold():
    """Issue 25: with a 120-sample mean hold an input's mean was 2.815 against a nominal 3.0 (GBN's own
    balance over a few dozen holds), which moved the operating point the model was identified about.
    Over seeds and holds the mean is now the nominal to one sample, and the signal is still a GBN: two
    levels, holds of the asked mean (independent count of the switches)."""
    for seed, hold, samples in ((0, 120, 3600), (1, 120, 3601), (2, 30, 6000), (3, 300, 2000), (4, 120, 60000)):
        d = ExperimentDesign(input_names=["pump1", "pump2"], nominal=[3.0, 3.0], sample_time_s=1.0,
                             samples=samples, amplitude=[0.5], hold=[hold], seed=seed)
        dev = build_design(d) - 3.0
        assert np.all(np.abs(dev.mean(axis=0)) <= 0.5 / samples + 1e-12), (seed, hold, dev.mean(axis=0))
        assert set(np.round(dev.ravel(), 12)) == {-0.5, 0.5}
    # 500 holds per input: their mean within 20 % of the asked one (its standard error is 4.5 %).
    switches = np.count_nonzero(np.diff(dev, axis=0), axis=0)
    assert np.all(np.abs(samples / (switches + 1) - hold) < 0.2 * hold), switches


def test_multisine_inputs_have_disjoint_lines_in_the_band():
    x = multisine(1000, 2, (0.02, 0.2))
    spectra = np.abs(np.fft.rfft(x, axis=0))
    lines = [set(np.flatnonzero(s > 1e-6 * s.max())) for s in spectra.T]
    assert lines[0] and lines[1] and not lines[0] & lines[1]
    f = np.fft.rfftfreq(1000)
    for own in lines:
        assert all(0.01 <= f[k] <= 0.1 for k in own)  # within 0.02…0.2 of Nyquist (0.5)
    assert abs(np.corrcoef(x.T)[0, 1]) < 1e-9


def test_a_shipped_scenario_with_another_model_is_a_clear_error(capsys):
    code = main(["simulate", "--scenario", str(REPO / "scenarios" / "csth-temperature-bias.toml"),
                 "--model", str(REPO / "models" / "scp.json"), "--quiet"])
    assert code == 2
    assert "model inputs ['top_draw', 'side_draw', 'bottoms_reflux_duty'] are not the csth plant's" in \
        capsys.readouterr().err
    code = main(["simulate", "--scenario", str(WB / "plant.toml"), "--quiet"])
    assert code == 2 and "give --config" in capsys.readouterr().err


@pytest.fixture(scope="module")
def identified(tmp_path_factory) -> Path:
    """The tutorial's experiment and identification, into a directory with its service config."""
    work = tmp_path_factory.mktemp("wb")
    (work / "service.toml").write_text((WB / "service.toml").read_text())
    assert main(["excite", "--scenario", str(WB / "plant.toml"), "--signal", "gbn", "--amplitude", "0.1",
                 "--hold", "30", "--samples", "6000", "--out", str(work / "id.csv")]) == 0
    assert main(["identify", "--data", str(work / "id.csv"), "--inputs", "reflux,steam", "--outputs",
                 "top_composition,bottoms_composition", "--method", "subspace",
                 "--out", str(work / "wood-berry.json")]) == 0
    return work


def test_identified_column_has_the_true_dc_gains(identified):
    model = model_io.load(identified / "wood-berry.json")
    gain = model.c @ np.linalg.solve(np.eye(model.n) - model.phi, model.gamma)
    true = np.array([[12.8, -18.9], [6.6, -19.4]])
    # docs/your-plant.md: the tutorial's balanced GBN gives gains within 0.2–11 % over design seeds 1–3
    # (10.8 % worst here, on the 6.6 of bottoms ← reflux); a model off by more is not the tutorial's.
    assert np.max(np.abs(gain - true) / np.abs(true)) < 0.12


def test_the_service_config_runs_on_the_column_and_isolates_both_faults(identified):
    settings = SimulationSettings(scenario=WB / "faults.toml", config=identified / "service.toml")
    setup = setup_from_settings(settings)
    cfg = load_config(identified / "service.toml")
    assert setup.mpc == cfg.controller and setup.settle_scans == cfg.ftcs.window
    run = simulate(setup, ftcs_enabled=True, seed=setup.base_seed)
    isolated = [(e["location"]["type"] + ":" + e["location"]["signal"], e["magnitude"], e["t_s"])
                for e in run.events if e["kind"] == "fault_isolated"]
    assert [loc for loc, *_ in isolated] == ["sensor:top_composition", "actuator:steam"]
    (_, sensor, t1), (_, actuator, t2) = isolated
    assert 18000 < t1 < 18000 + 3 * 6000 and 42000 < t2 < 42000 + 3 * 6000
    assert sensor == pytest.approx(0.3, rel=0.15) and actuator == pytest.approx(-0.05, rel=0.15)
    assert not [e for e in run.events if e["kind"] in ("fault_unisolated", "compensation_beyond_bound")]
    # offset-free: the true compositions at their setpoints over the last 100 min, the faults compensated
    assert np.abs(run.y_true[-100:].mean(axis=0) - run.setpoint[-1]).max() < 0.05
    limits = np.array(cfg.controller.u_low), np.array(cfg.controller.u_high)
    assert np.all(run.u >= limits[0]) and np.all(run.u <= limits[1])


def test_a_model_file_as_the_plant(identified):
    scenario = {"plant": {"kind": "model", "model": str(identified / "wood-berry.json"), "duration_s": 30000,
                          "seed": 5}}
    path = identified / "model-plant.toml"
    path.write_text("[plant]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in scenario["plant"].items()))
    assert load_scenario(path).plant.kind == "model"
    run = simulate(setup_from_settings(SimulationSettings(scenario=path, config=identified / "service.toml")),
                   ftcs_enabled=True, seed=5)
    # its own model as the plant: no fault found (nothing to settle either: it starts at y0)
    assert not [e for e in run.events if e["kind"] in ("fault_confirmed", "fault_isolated")]
    assert np.abs(run.y_true[-100:].mean(axis=0) - run.setpoint[-1]).max() < 0.05


def test_live_excitation_over_zenoh_records_what_lock_step_records(tmp_path, free_port):
    """`apc excite --live` against the emulator running the column: every sample answered in time,
    the record is the lock-step experiment's (same design, same plant seed, the samples it missed
    before it connected run at the nominal inputs), number for number."""
    import subprocess
    import sys

    from service.commands.experiment import run_experiment
    from service.core.identification.data import load

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--no-multicast"]
    emulator = subprocess.Popen([sys.executable, "-m", "service.cli", "emulate", "--scenario", str(WB / "plant.toml"),
                                 "--id", "wb", "--time-scale", "240", "--listen", endpoint, *common, "--quiet"])
    try:
        flags = ["--inputs", "reflux,steam", "--nominal", "1.95,1.71", "--sample-time", "60", "--low", "1,1",
                 "--high", "3,3", "--amplitude", "0.1", "--hold", "5", "--samples", "40", "--seed", "7"]
        done = subprocess.run([sys.executable, "-m", "service.cli", "excite", "--live", "--id", "wb", *flags,
                               "--outputs", "top_composition,bottoms_composition", "--connect", endpoint, *common,
                               "--time-scale", "240", "--out", str(tmp_path / "live.csv")],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    finally:
        emulator.terminate()
        emulator.wait(timeout=30)
    names = ["top_composition", "bottoms_composition"]
    live = load(tmp_path / "live.csv", ["reflux", "steam"], names)
    first_seq = int(done.stderr.split("first sample seq ")[1].split()[0])
    design = ExperimentDesign(input_names=["reflux", "steam"], nominal=[1.95, 1.71], sample_time_s=60, samples=40,
                              amplitude=[0.1], hold=[5], low=[1, 1], high=[3, 3], seed=7)
    u = build_design(design)
    plant = load_scenario(WB / "plant.toml").plant.build()
    reference = run_experiment(plant, u - plant.spec.nominal_inputs, warmup=first_seq)
    assert np.array_equal(live.u, reference.u)
    assert np.array_equal(live.y, reference.y)


def test_live_excitation_started_before_the_plant_waits_for_its_first_sample(tmp_path, free_port):
    """Issue 25: `apc excite --live` started before the plant stopped after 5 periods (1.25 s at ×240):
    the silence rule counted before the first sample. It now waits (`--wait-for-plant`), then records the
    whole design; with no plant at all it says to start the plant first."""
    import subprocess
    import sys
    import time

    from service.core.identification.data import load

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    flags = ["--live", "--id", "wb", "--inputs", "reflux,steam", "--nominal", "1.95,1.71", "--sample-time", "60",
             "--low", "1,1", "--high", "3,3", "--amplitude", "0.1", "--hold", "5", "--samples", "20",
             "--outputs", "top_composition,bottoms_composition", "--no-multicast", "--time-scale", "240"]
    excite = subprocess.Popen([sys.executable, "-m", "service.cli", "excite", *flags, "--listen", endpoint,
                               "--out", str(tmp_path / "live.csv")], stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)  # more than 5 periods of the plant before it starts
    emulator = subprocess.Popen([sys.executable, "-m", "service.cli", "emulate", "--scenario", str(WB / "plant.toml"),
                                 "--id", "wb", "--time-scale", "240", "--connect", endpoint, "--no-multicast",
                                 "--quiet"])
    try:
        _, err = excite.communicate(timeout=120)
        assert excite.returncode == 0, err
    finally:
        emulator.terminate()
        emulator.wait(timeout=30)
    assert "waiting up to 60 s for the plant's first sample" in err
    assert load(tmp_path / "live.csv", ["reflux", "steam"], ["top_composition", "bottoms_composition"]).u.shape == (
        20, 2)
    nobody = subprocess.run([sys.executable, "-m", "service.cli", "excite", *flags, "--wait-for-plant", "1",
                             "--connect", f"tcp/127.0.0.1:{free_port()}", "--out", str(tmp_path / "none.csv")],
                            capture_output=True, text=True, timeout=60)
    assert nobody.returncode == 1 and "within 1.25 s: start the plant first" in nobody.stderr
    assert not (tmp_path / "none.csv").exists()


def test_a_module_beside_the_scenario_file_is_found_and_a_missing_one_says_how(tmp_path):
    """Issue 25: `class = "module:Class"` did not find a module next to the scenario file
    (ModuleNotFoundError), and the message suggested neither PYTHONPATH nor the `file.py:Class` form."""
    import shutil

    shutil.copy(WB / "wood_berry.py", tmp_path / "my_column.py")
    (tmp_path / "plant.toml").write_text('[plant]\nkind = "python"\nclass = "my_column:WoodBerryColumn"\n'
                                         'seed = 1\nduration_s = 600\n')
    plant = load_scenario(tmp_path / "plant.toml").plant.build()
    assert plant.spec.input_names == ("reflux", "steam")
    (tmp_path / "other.toml").write_text('[plant]\nkind = "python"\nclass = "no_column_here:WoodBerryColumn"\n'
                                         'seed = 1\nduration_s = 600\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(tmp_path / "other.toml").plant.build()
    assert 'class = "no_column_here.py:WoodBerryColumn"' in str(err.value) and "PYTHONPATH" in str(err.value)
    # An importable module is imported, whatever lies beside the scenario; the file form stays relative to it.
    (tmp_path / "json.py").write_text("raise AssertionError('the file beside was loaded')\n")
    assert resolve_class("json:JSONDecoder", tmp_path) == "json:JSONDecoder"
    assert resolve_class("my_column.py:C", tmp_path) == f"{tmp_path / 'my_column.py'}:C"
