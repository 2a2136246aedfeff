"""Lock-step simulator: metrics against hand computation, determinism, and closed-loop behaviour."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from apc_common import model as model_io
from plant_emulator.scenario import parse_scenario
from service.commands import simulate as sim
from service.core.estimator import Formulation

ROOT = Path(__file__).resolve().parents[1]


# -- metrics on hand-computable cases ----------------------------------------------------------


def test_ise_and_max_abs_dev_by_hand() -> None:
    y = np.array([[1.0, 2.0], [3.0, 2.5], [0.0, 1.0]])
    r = np.array([[1.0, 2.0]] * 3)
    # errors: output 0: 0, 2, −1 → 0 + 4 + 1; output 1: 0, 0.5, −1 → 0 + 0.25 + 1
    np.testing.assert_allclose(sim.ise(y, r), [5.0, 1.25])
    np.testing.assert_allclose(sim.max_abs_dev(y, r), [2.0, 1.0])


def test_cost_j_by_hand() -> None:
    y = np.array([[0.0], [1.0]])
    r = np.zeros((2, 1))
    u = np.array([[1.0, 0.0], [3.0, 1.0]])
    # (r−y)ᵀWE(r−y): 0 + 2·1; Δu from u_before = 0: (1, 0), (2, 1) → 0.5·(1 + 4) + 3·(0 + 1)
    j = sim.cost_j(y, r, u, np.zeros(2), np.array([2.0]), np.array([0.5, 3.0]))
    assert j == pytest.approx(2.0 + 2.5 + 3.0)


def test_pi_pst_fai_definitions() -> None:
    np.testing.assert_allclose(sim.performance_index([1.0, 3.0], [2.0, 3.0]), [0.5, 1.0])
    assert sim.pst([True, False, True, True]) == pytest.approx(75.0)
    # 3 false alarms in 4 trials of Ls = 500 samples, N = 50: 3 / (10 · 4)
    assert sim.fai(3, 500, 50, 4) == pytest.approx(0.075)


def _isolation(kind: str, signal: str, confirmed_s: float, magnitude: float = 0.1) -> dict:
    return {"kind": "fault_isolated", "location": {"type": kind, "signal": signal}, "magnitude": magnitude,
            "occurred_s": confirmed_s - 10.0, "confirmed_s": confirmed_s, "t_s": confirmed_s}


def test_classify_hits_and_false_alarms() -> None:
    faults = [sim.IntroducedFault("sensor", "y1", 100.0)]
    events = [
        _isolation("sensor", "y1", 50.0),  # before the fault begins: false alarm
        {"kind": "fault_unisolated", "t_s": 120.0},  # confirmed, not isolated: neither
        _isolation("actuator", "u1", 150.0),  # wrong location: false alarm
        _isolation("sensor", "y1", 200.0, 0.3),  # correct
        _isolation("sensor", "y1", 300.0, -0.05),  # correct re-isolation: adds to the estimate
        _isolation("disturbance", "y1", 400.0),  # a fault classified as disturbance: false alarm
    ]
    c = sim.classify(events, faults)
    assert c.found == (True,)
    assert (c.false_alarms, c.isolations, c.unisolated) == (3, 5, 1)
    assert c.estimates[0] == pytest.approx(0.25)
    # a run without faults: every isolation is a false alarm
    assert sim.classify(events, []).false_alarms == 5


def _scenario(text: dict) -> object:
    return parse_scenario(text)


def test_disturbance_steps_count_only_with_the_hypothesis() -> None:
    scen = _scenario({
        "plant": {"kind": "scp", "seed": 1, "duration_s": 24000, "case": 1},
        "faults": [{"kind": "disturbance_step", "signal": "upper_reflux_duty", "at_s": 240, "magnitude": 0.1},
                   {"kind": "actuator_bias", "signal": "top_draw", "at_s": 480, "magnitude": 0.03}],
    })
    assert sim.introduced_faults(scen, False) == [sim.IntroducedFault("actuator", "top_draw", 480)]
    with_h = sim.introduced_faults(scen, True)
    assert with_h[0] == sim.IntroducedFault("disturbance", None, 240)
    # with the hypothesis a disturbance isolation on any innovation channel is correct
    c = sim.classify([_isolation("disturbance", "side_end_point", 2400.0)], with_h)
    assert c.found == (True, False) and c.false_alarms == 0
    assert sim.classify([_isolation("disturbance", "side_end_point", 2400.0)],
                        sim.introduced_faults(scen, False)).false_alarms == 1


def test_simultaneous_disturbance_steps_are_one_event() -> None:
    """The paper's a·[1, 1] steps: one disturbance isolation finds them (PST 100, not 0)."""
    scen = _scenario({
        "plant": {"kind": "scp", "seed": 1, "duration_s": 24000, "case": 1},
        "faults": [{"kind": "disturbance_step", "signal": s, "at_s": 240, "magnitude": 0.1}
                   for s in ("intermediate_reflux_duty", "upper_reflux_duty")],
    })
    faults = sim.introduced_faults(scen, True)
    assert faults == [sim.IntroducedFault("disturbance", None, 240)]
    c = sim.classify([_isolation("disturbance", "bottoms_reflux_temp", 12480.0)], faults)
    assert c.found == (True,) and c.false_alarms == 0
    assert sim.pst([c.found[0]]) == 100.0


# -- closed loop ---------------------------------------------------------------------------------


def _csth_bias(duration_s: float, seed: int) -> object:
    return _scenario({
        "plant": {"kind": "csth", "seed": seed, "duration_s": duration_s},
        "faults": [{"kind": "sensor_bias", "signal": "temperature", "at_s": 500, "magnitude": 0.4}],
    })


def test_same_seed_same_json(tmp_path: Path) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text('[plant]\nkind = "csth"\nseed = 3\nduration_s = 300\n\n[[faults]]\n'
                        'kind = "sensor_bias"\nsignal = "level"\nat_s = 100\nmagnitude = 0.5\n')
    parser = argparse.ArgumentParser()
    sim.add_arguments(parser)
    outs = []
    for i, workers in enumerate((2, 2, 1)):
        out = tmp_path / f"out{i}.json"
        args = parser.parse_args(["--scenario", str(scenario), "--trials", "3", "--workers", str(workers),
                                  "--json", str(out), "--quiet"])
        assert sim.run(args) == 0
        outs.append(out.read_text())
    assert outs[0] == outs[1] == outs[2]
    doc = json.loads(outs[0])
    assert doc["trials"] == 3 and [t["seed"] for t in doc["per_trial"]] == [3, 4, 5]
    assert set(doc["summary"]["pi"]) == {"level", "temperature"}
    for ev in doc["events"]:
        assert {"kind", "t_s"} <= set(ev)
    # trials differ: the noise realisations are not the same
    assert doc["per_trial"][0]["J"] != doc["per_trial"][1]["J"]


def test_csth_temperature_sensor_bias_is_isolated() -> None:
    model = model_io.load(sim.default_model_path("csth"))  # the paper's setting: hot water unmeasured
    setup = sim.make_setup(_csth_bias(650, seed=8), model)
    result = sim.trial(setup, 0, ftcs_enabled=True, compare=False)
    isolations = [e for e in result["events"] if e["kind"] == "fault_isolated"]
    assert result["found"] == {"sensor:temperature": True}
    assert result["false_alarms"] == 0
    first = isolations[0]
    assert first["location"] == {"type": "sensor", "signal": "temperature"}
    assert first["magnitude"] == pytest.approx(0.4, abs=0.05)
    # The onset is the fault's (not an earlier false FDT alarm's) and isolation one window later.
    assert 495 <= first["occurred_s"] <= 505 and first["confirmed_s"] == pytest.approx(first["occurred_s"] + 100)


def test_scp_case1_ssmpc_b_ahead_of_cmpc_on_j() -> None:
    # case 1 shortened to 150 samples, the disturbance steps at sample 50 as in the scenario file
    scen = _scenario({
        "plant": {"kind": "scp", "seed": 1, "duration_s": 150 * 240, "case": 1},
        "faults": [{"kind": "disturbance_step", "signal": s, "at_s": 12000, "magnitude": 0.425}
                   for s in ("intermediate_reflux_duty", "upper_reflux_duty")],
    })
    model = model_io.load(ROOT / "models" / "scp.json")
    j = {}
    for f in (Formulation.CMPC, Formulation.SSMPC_B):
        setup = sim.make_setup(scen, model, f)
        j[f] = sim.run_metrics(setup, sim.simulate(setup, False, 1))["J"]
    assert j[Formulation.SSMPC_B] < j[Formulation.CMPC]


def test_recording_uses_the_service_levels_and_texts(tmp_path: Path) -> None:
    """The simulator's recording is built as the service builds its traces: event levels are the
    supervisor's (INFO | WARN | ERROR | DEBUG, not 'warning'/'info'), texts the event log's."""
    from test_traces import read_rrd

    from service.commands.simulate.recording import write_rrd
    from service.scan.events import FTCS_LEVELS

    setup = sim.make_setup(_csth_bias(650, seed=8), model_io.load(sim.default_model_path("csth")))
    temporal, _, _ = read_rrd(write_rrd(setup, True, 8, tmp_path / "run.rrd"))
    events = sim.simulate(setup, True, 8).events
    log = temporal["/events"]
    # The scan's events: the FTCS's (their level follows the kind) and the service's (alarms, with theirs).
    assert [v[0] for _, _, v in log["TextLog:level"]] == [e.get("level") or FTCS_LEVELS[e["kind"]] for e in events]
    assert {"fault_isolated", "alarm_changed"} <= {e["kind"] for e in events}
    assert {v[0] for _, _, v in log["TextLog:level"]} == {"DEBUG", "WARN", "INFO"}
    assert [v[0].split(":")[0] for _, _, v in log["TextLog:text"]] == [e["kind"] for e in events]
    # The reference and the predictions, as in the service's recording.
    assert temporal["/outputs/temperature/reference"] and temporal["/predictions/temperature"]


def test_models_dir_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The simulator and the service find the shipped models in APC_MODELS_DIR when it is set
    (an installed package has no models/ beside it); the simulator used to ignore it."""
    from service.config import ServiceConfig

    for name in ("csth.json", "csth-unmeasured.json"):
        (tmp_path / name).write_bytes((ROOT / "models" / name).read_bytes())
    scenario = tmp_path / "s.toml"
    scenario.write_text('[plant]\nkind = "csth"\nseed = 3\nduration_s = 20\n')
    monkeypatch.setenv("APC_MODELS_DIR", str(tmp_path))
    settings = sim.SimulationSettings(scenario=scenario)
    # The paper's studies run the paper's setting (hot water unmeasured); the service the shipped model.
    assert sim.document(settings, sim.setup_from_settings(settings))["model"] == str(tmp_path / "csth-unmeasured.json")
    assert ServiceConfig().model == tmp_path / "csth.json"
    monkeypatch.delenv("APC_MODELS_DIR")
    assert sim.default_model_path("scp") == ROOT / "models" / "scp.json"


def test_each_trial_reports_the_compensation_in_force_at_the_end_and_isolations_their_interval() -> None:
    setup = sim.make_setup(_csth_bias(650, seed=8), model_io.load(sim.default_model_path("csth")))
    doc, _ = sim.study(setup, 2, True, workers=1, progress=False)
    for t in doc["per_trial"]:
        final = t["compensation_final"]
        assert set(final) == {"sensor:level", "sensor:temperature", "actuator:level_setpoint", "actuator:steam_valve"}
        assert final["sensor:temperature"] > 0.2  # the 0.4 mA bias is compensated by the end
    iso = [e for e in doc["events"] if e["kind"] == "fault_isolated"]
    assert iso and all(lo < e["magnitude"] < hi for e in iso for lo, hi in [e["interval_95"]])
    off, _ = sim.study(setup, 2, False, workers=1, progress=False)
    assert all(t["compensation_final"] == {} for t in off["per_trial"])


def test_each_trial_carries_the_interval_of_the_compensation_in_force() -> None:
    """`compensation_interval_95` per trial (issue 29), beside `compensation_final`: one [low, high] per
    compensation in force that was estimated, centred on it, and the interval of the last estimate that
    changed it (read again here from the trial's events, a second derivation)."""
    setup = sim.make_setup(_csth_bias(800, seed=8), model_io.load(ROOT / "models" / "csth.json"))
    doc, _ = sim.study(setup, 2, True, workers=1, progress=False)
    for t in doc["per_trial"]:
        intervals, final = t["compensation_interval_95"], t["compensation_final"]
        assert "sensor:temperature" in intervals and set(intervals) <= set(final)
        for key, (low, high) in intervals.items():
            assert low < final[key] < high and (low + high) / 2 == pytest.approx(final[key])
    trial0 = sim.trial(setup, 0, ftcs_enabled=True, compare=False)
    last = [e for e in trial0["events"] if e["kind"] == "compensation_applied"
            and e["location"] == {"type": "sensor", "signal": "temperature"}][-1]
    assert doc["per_trial"][0]["compensation_interval_95"]["sensor:temperature"] == pytest.approx(last["interval_95"])
    off, _ = sim.study(setup, 2, False, workers=1, progress=False)
    assert all(t["compensation_interval_95"] == {} for t in off["per_trial"])


def test_a_config_with_the_disturbance_hypothesis_changes_the_detector_and_the_json_says_so(tmp_path: Path) -> None:
    """A service config that lists its instruments and sets `disturbance_hypothesis = true` (issue 29:
    bit for bit the same as without, and the JSON said false): the detector now tests the innovation
    channels too, and `apc simulate --json` reports the hypothesis in force."""
    text = (ROOT / "examples" / "csth-service.toml").read_text()
    listed = 'enabled = ["sensor:level", "sensor:temperature", "actuator:level_setpoint", "actuator:steam_valve"]\n'
    scenario = tmp_path / "s.toml"
    scenario.write_text('[plant]\nkind = "csth"\nseed = 7\nduration_s = 900\n\n[[faults]]\n'
                        'kind = "sensor_bias"\nsignal = "temperature"\nat_s = 500\nmagnitude = 0.4\n')
    parser = argparse.ArgumentParser()
    sim.add_arguments(parser)
    docs = {}
    for on in (False, True):
        config = tmp_path / f"service-{on}.toml"
        ftcs = "[ftcs]\n" + listed + f"disturbance_hypothesis = {str(on).lower()}\n"
        config.write_text(text.replace("[ftcs]\n", ftcs))
        out = tmp_path / f"out-{on}.json"
        args = parser.parse_args(["--scenario", str(scenario), "--config", str(config), "--json", str(out), "--quiet"])
        assert sim.run(args) == 0
        docs[on] = json.loads(out.read_text())
    assert docs[False]["disturbance_hypothesis"] is False and docs[True]["disturbance_hypothesis"] is True
    glr = {on: next(e["glr"] for e in d["events"] if e["kind"] == "fault_isolated") for on, d in docs.items()}
    assert set(glr[True]) - set(glr[False]) == {"disturbance:level", "disturbance:temperature"}


def test_the_summary_has_a_line_per_isolation_with_its_size_and_interval(tmp_path: Path, capsys) -> None:
    """Issue 25: `apc simulate` printed `isolations 2 (false 0)`; the times, sizes and intervals were only
    in the JSON. Now one line per isolation, the same figures as the JSON's events."""
    scenario = tmp_path / "s.toml"
    scenario.write_text('[plant]\nkind = "csth"\nseed = 3\nduration_s = 400\n\n[[faults]]\n'
                        'kind = "sensor_bias"\nsignal = "level"\nat_s = 100\nmagnitude = 0.5\n')
    parser = argparse.ArgumentParser()
    sim.add_arguments(parser)
    out = tmp_path / "out.json"
    assert sim.run(parser.parse_args(["--scenario", str(scenario), "--json", str(out)])) == 0
    doc = json.loads(out.read_text())
    [iso] = [e for e in doc["events"] if e["kind"] == "fault_isolated"]
    lines = capsys.readouterr().err.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("onset s"))
    assert lines[header].split()[:6] == ["onset", "s", "confirmed", "s", "location", "size"]
    row = lines[header + 1].split()
    low, high = iso["interval_95"]
    assert row == [f"{iso['occurred_s']:g}", f"{iso['confirmed_s']:g}", "sensor:level", f"{iso['magnitude']:.4g}",
                   f"[{low:.4g},", f"{high:.4g}]", f"{doc['compensation_final']['sensor:level']:.4g}", "yes"]
    assert len(lines) == header + 2  # no other isolation
