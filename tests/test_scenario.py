"""Scenario schema and fault semantics, on a tiny fake plant and on the SCP plant."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import TypeAdapter

from plant_emulator.base import PlantSpec, Signal
from plant_emulator.csth.config import CsthConfig
from plant_emulator.csth.plant import CsthPlant
from plant_emulator.plants import build_plant
from plant_emulator.scenario import (
    Fault,
    PlantSection,
    Sample,
    Scenario,
    ScenarioError,
    ScenarioPlant,
    load_scenario,
    parse_scenario,
)
from plant_emulator.scp import CASE_DISTURBANCE_SIGN, CASE_EPSILON, ScpConfig, ScpPlant

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


class FakePlant:
    """y(k+1) = u(k) + d(k), extra x = 10 + y, measured = true + 0.5 (a visible 'noise')."""

    def __init__(self) -> None:
        self.spec = PlantSpec(
            kind="fake",
            sample_time_s=2.0,
            inputs=(Signal("u", "", 0.0, 10.0, 1.0),),
            outputs=(Signal("y", "", -100.0, 100.0, 0.0),),
            extras=(Signal("x", "", -100.0, 100.0, 10.0),),
            disturbances=(Signal("d", "", -5.0, 5.0, 0.0),),
        )
        self.y = 0.0
        self.d = 0.0
        self.steps: list[tuple[float, float]] = []

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        true = np.array([self.y, 10.0 + self.y])
        return true + 0.5, true

    def step(self, u: np.ndarray, d_offset: np.ndarray) -> None:
        self.steps.append((float(u[0]), float(d_offset[0])))
        self.d = float(d_offset[0])
        self.y = float(u[0]) + self.d

    def disturbances(self) -> np.ndarray:
        return np.array([self.d])


FAULTS = TypeAdapter(list[Fault])


def fake_scenario(faults: list[dict], duration_s: float = 100.0) -> Scenario:
    # Unvalidated construction: the faults name the fake plant's signals, which ScenarioPlant checks.
    return Scenario.model_construct(
        plant=PlantSection(kind="scp", duration_s=duration_s), faults=FAULTS.validate_python(faults)
    )


def fake_run(faults: list[dict], commands: list[float]) -> tuple[FakePlant, list[Sample]]:
    plant = FakePlant()
    sp = ScenarioPlant(fake_scenario(faults), plant)
    samples = [sp.sample()]
    samples += [sp.apply({"u": u}) for u in commands]
    return plant, samples


def test_sensor_bias_changes_measurement_not_truth() -> None:
    _, s = fake_run(
        [{"kind": "sensor_bias", "signal": "y", "at_s": 4, "duration_s": 4, "magnitude": 3.0}], [2.0] * 5
    )
    # t = 0, 2: none; t = 4, 6: biased; t = 8: over (duration 4 s).
    assert [x.measured["y"] - x.true_outputs["y"] for x in s] == [0.5, 0.5, 3.5, 3.5, 0.5, 0.5]
    assert [x.true_outputs["y"] for x in s] == [0.0, 2.0, 2.0, 2.0, 2.0, 2.0]
    assert all(x.measured["x"] == x.true_outputs["x"] + 0.5 for x in s)


def test_actuator_bias_changes_true_input_not_command() -> None:
    plant, s = fake_run(
        [{"kind": "actuator_bias", "signal": "u", "at_s": 2, "magnitude": 1.5}], [2.0, 2.0, 9.5]
    )
    assert [u for u, _ in plant.steps] == [2.0, 3.5, 10.0]  # last: 11 clipped to the valve's 10
    assert [x.commands["u"] for x in s[1:]] == [2.0, 2.0, 9.5]
    assert [x.inputs["u"] for x in s[1:]] == [2.0, 3.5, 10.0]
    assert [x.true_outputs["y"] for x in s[1:]] == [2.0, 3.5, 10.0]


def test_disturbance_step_adds_to_disturbance() -> None:
    plant, s = fake_run(
        [{"kind": "disturbance_step", "signal": "d", "at_s": 4, "magnitude": -0.7}], [1.0] * 4
    )
    assert [d for _, d in plant.steps] == [0.0, 0.0, -0.7, -0.7]
    assert [x.disturbances["d"] for x in s[1:]] == [0.0, 0.0, -0.7, -0.7]
    assert s[3].true_outputs["y"] == pytest.approx(0.3)


def test_disturbance_ramp_changes_linearly_then_holds() -> None:
    """T = 2 s, a ramp of 3 over 6 s from 4 s: over the steps from t = 4, 6, 8 the value at the step's end
    (1, 2, 3), then held; over the steps before 4 s nothing."""
    plant, s = fake_run(
        [{"kind": "disturbance_ramp", "signal": "d", "at_s": 4, "ramp_s": 6, "magnitude": 3.0}], [1.0] * 6
    )
    assert [d for _, d in plant.steps] == pytest.approx([0.0, 0.0, 1.0, 2.0, 3.0, 3.0])
    assert [x.disturbances["d"] for x in s[1:]] == pytest.approx([0.0, 0.0, 1.0, 2.0, 3.0, 3.0])


def test_a_ramp_over_one_sample_is_a_step() -> None:
    ramp, _ = fake_run(
        [{"kind": "disturbance_ramp", "signal": "d", "at_s": 4, "ramp_s": 2, "magnitude": -0.7}], [1.0] * 4)
    step, _ = fake_run([{"kind": "disturbance_step", "signal": "d", "at_s": 4, "magnitude": -0.7}], [1.0] * 4)
    assert ramp.steps == step.steps


def test_a_ramp_needs_a_disturbance_and_a_positive_ramp_time() -> None:
    base = {"plant": {"kind": "csth", "duration_s": 100}}
    ok = parse_scenario(base | {"faults": [{"kind": "disturbance_ramp", "signal": "cold_water_temperature",
                                            "at_s": 10, "ramp_s": 50, "magnitude": 2.0}]})
    assert ok.faults[0].ramp_s == 50
    with pytest.raises(ScenarioError, match="ramp_s"):
        parse_scenario(base | {"faults": [{"kind": "disturbance_ramp", "signal": "hot_water_setpoint",
                                           "at_s": 10, "ramp_s": 0, "magnitude": 1.0}]})
    with pytest.raises(ScenarioError, match="is not a disturbance"):
        parse_scenario(base | {"faults": [{"kind": "disturbance_ramp", "signal": "level", "at_s": 10,
                                           "ramp_s": 5, "magnitude": 1.0}]})


def test_sensor_freeze_holds_last_value_before_the_fault() -> None:
    _, s = fake_run(
        [{"kind": "sensor_freeze", "signal": "y", "at_s": 4, "duration_s": 4}], [1.0, 2.0, 3.0, 4.0, 5.0]
    )
    assert [x.measured["y"] for x in s] == [0.5, 1.5, 1.5, 1.5, 4.5, 5.5]
    assert [x.true_outputs["y"] for x in s] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


def test_sensor_dropout_removes_measurement() -> None:
    _, s = fake_run([{"kind": "sensor_dropout", "signal": "x", "at_s": 2, "duration_s": 2}], [1.0, 2.0, 3.0])
    assert ["x" in x.measured for x in s] == [True, False, True, True]
    assert all("y" in x.measured and "x" in x.true_outputs for x in s)


def test_commands_clipped_and_counted_zoh_for_missing_inputs() -> None:
    plant = FakePlant()
    sp = ScenarioPlant(fake_scenario([]), plant)
    assert sp.sample().commands == {"u": 1.0}  # nominal before any command
    sp.apply({"u": -3.0})
    sp.apply({})
    sp.apply(np.array([12.0]))
    assert [u for u, _ in plant.steps] == [0.0, 0.0, 10.0]
    assert sp.clipped == 2
    with pytest.raises(KeyError, match="not an input"):
        sp.apply({"v": 1.0})


def test_the_output_blocks_rate_limit_holds_whatever_is_asked_and_the_read_back_is_what_was_applied() -> None:
    """Commands that jump (two bunched moves of a controller, an operator's step): the input applied
    moves by at most the scenario's rate limit per step, each limited step is counted, and the next
    sample's `commands` (the read-back) is the value applied."""
    scenario = parse_scenario({"plant": {"kind": "csth", "duration_s": 100, "noise": "off",
                                         "rate_limits": {"steam_valve": 0.05}}})
    sp = ScenarioPlant(scenario)
    start = sp.sample().commands
    asked = [start["steam_valve"] + d for d in (0.04, 0.15, 0.15, -1.0, -1.0, -1.0)]
    applied = [sp.apply({"steam_valve": a}).commands["steam_valve"] for a in asked]
    steps = np.abs(np.diff([start["steam_valve"], *applied]))
    np.testing.assert_allclose(steps, [0.04, 0.05, 0.05, 0.05, 0.05, 0.05], atol=1e-12)
    assert sp.rate_limited == 5
    assert sp.sample().commands["level_setpoint"] == start["level_setpoint"]  # no limit configured: untouched
    with pytest.raises(ScenarioError, match=r"plant.rate_limits: \['steam'\] are not inputs"):
        parse_scenario({"plant": {"kind": "csth", "duration_s": 100, "rate_limits": {"steam": 0.05}}})
    with pytest.raises(ScenarioError, match="rate_limits"):
        parse_scenario({"plant": {"kind": "csth", "duration_s": 100, "rate_limits": {"steam_valve": 0}}})


def test_scp_sensor_bias_and_disturbance_step_on_the_real_plant() -> None:
    scenario = parse_scenario(
        {
            "plant": {"kind": "scp", "duration_s": 4000, "seed": 4, "noise": "off"},
            "faults": [
                {"kind": "sensor_bias", "signal": "side_end_point", "at_s": 480, "magnitude": 0.042},
                {"kind": "disturbance_step", "signal": "upper_reflux_duty", "at_s": 0, "magnitude": 0.1},
            ],
        }
    )
    sp = ScenarioPlant(scenario)
    reference = ScpPlant(ScpConfig(noise="off"), seed=4)
    for k in range(1, 12):
        s = sp.apply(np.zeros(3))
        reference.step(np.zeros(3), np.array([0.0, 0.1]))
        truth = reference.measure()[1]
        assert s.true_outputs["side_end_point"] == pytest.approx(truth[1], abs=1e-15)
        bias = 0.042 if k >= 2 else 0.0
        assert s.measured["side_end_point"] == pytest.approx(truth[1] + bias, abs=1e-15)
    assert sp.n_samples == 17  # 4000 s / 240 s → samples at 0 … 3840 s


def test_injected_plant_checks_fault_signals() -> None:
    with pytest.raises(
        ScenarioError, match=r"faults\[0\]\.signal: 'temperature' is not a measurement of the fake"
    ):
        ScenarioPlant(
            fake_scenario([{"kind": "sensor_freeze", "signal": "temperature", "at_s": 0}]), FakePlant()
        )


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"plant": {"kind": "scp", "duration_s": 10, "colour": 1}}, r"plant\.colour: Extra inputs"),
        ({"plant": {"kind": "foo", "duration_s": 10}}, r"plant\.kind"),
        ({"plant": {"kind": "scp", "duration_s": -1}}, r"plant\.duration_s"),
        ({"plant": {"kind": "csth", "duration_s": 10, "case": 2}}, r"plant\.case: only for kind = 'scp'"),
        (
            {"plant": {"kind": "scp", "duration_s": 10, "config": "seed"}},
            r"plant\.config: only for kind = 'csth'",
        ),
        ({"plant": {"kind": "scp", "duration_s": 10, "case": 6}}, r"plant\.case"),
        (
            {"plant": {"kind": "csth", "duration_s": 10, "config": "seed", "operating_point": "OP2"}},
            r"plant \(csth configuration\): .*operating_point applies to the published preset only",
        ),
        (
            {
                "plant": {"kind": "scp", "duration_s": 10},
                "faults": [{"kind": "melt", "signal": "top_draw", "at_s": 1}],
            },
            r"faults\[0\]: Input tag 'melt'",
        ),
        (
            {
                "plant": {"kind": "scp", "duration_s": 10},
                "faults": [{"kind": "sensor_bias", "signal": "top_draw", "at_s": 1, "magnitude": 1}],
            },
            r"faults\[0\]\.signal: 'top_draw' is not a measurement",
        ),
        (
            {
                "plant": {"kind": "scp", "duration_s": 10},
                "faults": [{"kind": "actuator_bias", "signal": "nope", "at_s": 1, "magnitude": 1}],
            },
            r"faults\[0\]\.signal: 'nope' is not an input",
        ),
        (
            {
                "plant": {"kind": "scp", "duration_s": 10},
                "faults": [{"kind": "sensor_freeze", "signal": "top_end_point", "at_s": -1}],
            },
            r"faults\[0\]\.sensor_freeze\.at_s",
        ),
        (
            {
                "plant": {"kind": "scp", "duration_s": 10},
                "faults": [{"kind": "sensor_freeze", "signal": "top_end_point", "at_s": 1, "magnitude": 2}],
            },
            r"faults\[0\]\.sensor_freeze\.magnitude: Extra inputs",
        ),
        (
            {
                "plant": {"kind": "scp", "duration_s": 10},
                "faults": [
                    {"kind": "disturbance_step", "signal": "upper_reflux_duty", "at_s": 10, "magnitude": 1}
                ],
            },
            r"faults\[0\]\.at_s: 10.* not before the end",
        ),
    ],
)
def test_validation_errors_name_the_key(data: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(data)


def test_plant_factory_builds_the_configured_plant_and_refuses_foreign_options() -> None:
    # The identification experiments' plants: csth in its seed preset, scp case 1, noise on.
    csth, direct = build_plant("csth", 5), CsthPlant(CsthConfig(), 5)
    u = csth.spec.nominal_inputs + np.array([0.5, -0.5])
    for _ in range(50):
        csth.step(u, np.zeros(1))
        direct.step(u, np.zeros(1))
    np.testing.assert_array_equal(csth.measure()[0], direct.measure()[0])
    published = build_plant("csth", 0, preset="published", operating_point="OP2", noise="off")
    assert published.config == CsthConfig(preset="published", operating_point="OP2", noise="off")
    scp = build_plant("scp", 3, case=2, sample_time_min=2.0)
    assert scp.config == ScpConfig(case=2, sample_time_min=2.0)
    np.testing.assert_array_equal(scp.gain, ScpPlant(ScpConfig(case=2), 3).gain)
    with pytest.raises(ValueError, match="unknown kind 'foo'"):
        build_plant("foo", 0)
    with pytest.raises(ValueError, match="case not an option of the csth plant"):
        build_plant("csth", 0, case=2)


def test_toml_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nkind = 'scp'\nduration_s = 10\nspeed = 3\n")
    with pytest.raises(ScenarioError, match=r"bad\.toml: plant\.speed"):
        load_scenario(bad)
    bad.write_text("[plant\n")
    with pytest.raises(ScenarioError, match=r"bad\.toml"):
        load_scenario(bad)


@pytest.mark.parametrize("case", [1, 2, 3, 4, 5])
def test_shipped_scp_case_files_follow_the_case_table(case: int) -> None:
    scenario = load_scenario(SCENARIOS / f"scp-case{case}.toml")
    assert scenario.plant.case == case
    sp = ScenarioPlant(scenario)
    assert np.array_equal(sp.plant.gain, ScpPlant(ScpConfig(case=case)).gain)
    assert CASE_EPSILON[case]  # the case exists in the table
    steps = {f.signal: f.magnitude for f in scenario.faults}
    assert steps == {
        "intermediate_reflux_duty": 0.425 * CASE_DISTURBANCE_SIGN[case][0],
        "upper_reflux_duty": 0.425 * CASE_DISTURBANCE_SIGN[case][1],
    }
    assert all(f.kind == "disturbance_step" and f.at_s == 50 * sp.sample_time_s for f in scenario.faults)
    assert sp.n_samples == 500


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_scenarios_load(path: Path) -> None:
    scenario = load_scenario(path)
    assert scenario.faults


def test_csth_temperature_bias_changes_measurement_not_truth() -> None:
    scenario = load_scenario(SCENARIOS / "csth-temperature-bias.toml")
    sp = ScenarioPlant(scenario)
    reference = CsthPlant(CsthConfig(), scenario.plant.seed)
    u = reference.spec.nominal_inputs
    for _ in range(520):
        s = sp.apply(u)
        reference.step(u, np.zeros(1))
    measured, true = reference.measure()
    assert s.t_s == 520.0
    assert s.true_outputs["temperature"] == true[1]
    assert s.measured["temperature"] == pytest.approx(measured[1] + 0.4, abs=1e-12)
    assert s.measured["level"] == measured[0]
