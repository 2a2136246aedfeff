"""Per-variable bad data, measured disturbances held, commissioning, the read-back watch and setpoint changes
(issue 28), driven through the service's scan (service.scan.supervisor.Supervisor) against the CSTH
emulator in-process, or the lock-step scenario plant; each against a reference computed apart."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.wire import Measurement, encode
from plant_emulator.csth import CsthConfig, CsthPlant
from plant_emulator.scenario import ScenarioPlant, parse_scenario
from service.commands.simulate.loop import sample_message
from service.config import ServiceConfig
from service.config.sections import BadDataSection
from service.core.estimator import Predictor
from service.scan.health import ReadingHealth
from service.scan.intake import admit, decode_measurement
from service.scan.requests import parse_op
from service.scan.supervisor import Supervisor


def builtin(**changes) -> Supervisor:
    cfg = ServiceConfig.builtin_csth().model_copy(update=changes)
    return Supervisor(cfg, model_io.load(cfg.model))


def sample(k: int, plant: CsthPlant, drop: tuple[str, ...] = (), inputs: np.ndarray | None = None) -> bytes:
    names = plant.spec.measurement_names
    values = {n: float(v) for n, v in zip(names, plant.measure()[0], strict=True) if n not in drop}
    back = None if inputs is None else dict(zip(plant.spec.input_names, map(float, inputs), strict=True))
    return encode(Measurement(plant_id="csth", seq=k, t_s=float(k), values=values, inputs=back))


def run(sup: Supervisor, plant: CsthPlant, scans: int, start: int = 0, drop_at: range = range(0),
        drop: tuple[str, ...] = ("temperature",)) -> list:
    events = []
    for k in range(start, start + scans):
        out = sup.scan([sample(k, plant, drop if k in drop_at else ())])
        events += out.events
        plant.step(np.array([out.command[n] for n in plant.spec.input_names]), np.zeros(1))
    return events


def test_reading_health_follows_its_counts():
    """The state machine against the counts written out: 2 bad readings allowed, 3 good ones to come back."""
    h = ReadingHealth(BadDataSection(bad_scans_allowed=2, good_scans=3), ("a",), {"v": 1.0})
    bad, good = {"a": "missing_signal", "v": "non_finite"}, {}
    kinds = []
    for problems in [bad, bad, bad, good, good, bad, good, good, good, good]:
        kinds.append([ev.kind for ev in h.observe(problems, {"a": 1.0, "v": 2.0}, 0.0, 0)])
    states = h.status()
    assert kinds == [["feedforward_held"], [], ["variable_taken_out"], [], [], [], [], [],
                     ["variable_restored", "feedforward_resumed"], []]
    assert states["a"]["state"] == states["v"]["state"] == "good" and states["a"]["bad_readings"] == 4


def test_a_non_finite_reading_is_a_bad_reading_of_that_variable_not_of_the_sample():
    payload = b'{"plant_id":"csth","seq":3,"t_s":3.0,"values":{"level":12.0,"temperature":NaN}}'
    msg = decode_measurement(payload)
    assert msg.values["level"] == 12.0 and math.isnan(msg.values["temperature"])
    assert admit(payload, "csth", ("level", "temperature"), {}, ()) == msg  # usable: level is good
    assert admit(payload, "csth", ("level", "temperature"), {}, ("temperature",)) == "non_finite"  # critical
    assert admit(b'{"plant_id":"csth","seq":3,"t_s":NaN,"values":{"level":12.0}}', "csth") == "non_finite"


def test_a_temperature_dropout_rides_on_the_prediction_then_takes_the_cv_out_and_back():
    """60 s without the temperature: no fallback, out after bad_scans_allowed (5) scans with its alarm, back
    after good_scans (10), and the FDI tests nothing on predicted values: no isolation."""
    sup = builtin()
    plant = CsthPlant(CsthConfig(noise="generated"), rng=4)
    events = run(sup, plant, 400, drop_at=range(150, 210))
    kinds = [(e.kind, e.t_s) for e in events if e.kind in ("variable_taken_out", "variable_restored",
                                                            "fallback_entered", "fault_isolated")]
    assert kinds == [("variable_taken_out", 155.0), ("variable_restored", 219.0)]
    assert sup.mode == "auto" and sup.status()["readings"]["temperature"]["bad_readings"] == 60
    alarm = next(a for a in sup.status()["alarms"] if a["alarm"] == "variable_taken_out:temperature")
    assert alarm["state"] == "returned_unacknowledged"


def test_a_critical_cv_without_a_reading_falls_back_as_before():
    sup = builtin(bad_data=BadDataSection.model_validate({"cvs": {"temperature": {"critical": True}}}))
    events = run(sup, CsthPlant(CsthConfig(noise="off"), rng=0), 30, drop_at=range(10, 30))
    assert [e.kind for e in events if e.kind == "fallback_entered"] == ["fallback_entered"]
    assert sup.mode == "fallback" and sup.counters.rejected["missing_signal"] == 20


def test_the_fdi_fills_a_missing_reading_with_its_own_prediction():
    """A filled entry gives the FDI a zero innovation there (it learns nothing from it), exactly."""
    sup = builtin()
    plant = CsthPlant(CsthConfig(noise="generated"), rng=1)
    run(sup, plant, 30)
    fdi = sup.core.ftcs
    u = np.concatenate([sup.core.u_prev, sup.core._v])
    y = np.array([plant.measure()[0][0], math.nan]) - sup.model.y0
    fdi.track(fdi.fill(y, u), u)
    e = np.array(fdi.retained_state()["e"])
    assert e[1] == pytest.approx(0.0, abs=1e-12) and e[0] != 0.0


def test_a_bad_disturbance_reading_holds_its_last_good_value_with_an_alarm():
    sup = builtin()
    plant = CsthPlant(CsthConfig(noise="generated"), rng=2)
    run(sup, plant, 20)
    held = plant.measure()[0][3]
    events = run(sup, plant, 10, start=20, drop_at=range(21, 30), drop=("hot_water_flow",))
    assert [e.kind for e in events if e.kind.startswith("feedforward")] == ["feedforward_held"]
    v_state = sup.core.predictor.x[sup.core.aug.measured] + sup.model.disturbance_point
    assert v_state[0] == pytest.approx(held, abs=1e-12)  # the reading of scan 20, held
    assert any(a["alarm"] == "feedforward_held:hot_water_flow" and a["state"] == "active_unacknowledged"
               for a in sup.status()["alarms"])


def test_commissioning_commands_nothing_proposes_every_scan_and_switches_to_auto_bumplessly():
    """The DCS keeps its own outputs (the level setpoint held, a PI from temperature to the steam valve): 300
    scans without a command and with a proposal each, the predictor stepped on the read-backs (its innovation
    at the switch is a bare predictor's stepped with them), then auto, whose first move from the read-backs is
    what it had been proposing: no larger than the p99 of its proposed moves over the last 100 scans (a move
    from a stale state would be a step of the DCS's whole departure from the proposals)."""
    sup = builtin(start_mode="commissioning")
    plant = CsthPlant(CsthConfig(noise="generated"), rng=6)
    u_dcs = plant.spec.nominal_inputs.copy()
    ref = Predictor(sup.core.aug)
    integral, proposed = 0.0, []
    for k in range(300):
        payload = sample(k, plant, inputs=u_dcs if k else None)
        msg = decode_measurement(payload)
        out = sup.scan([payload])
        assert out.command is None and out.proposal is not None and out.proposal.seq == k
        proposed.append(np.abs([out.proposal.values[n] - u for n, u in zip(sup.inputs, u_dcs, strict=True)]))
        y = np.array([msg.values[n] for n in sup.outputs]) - sup.model.y0
        ref.set_measured(np.array([msg.values["hot_water_flow"]]) - sup.model.disturbance_point)
        _, z = ref.innovate(y)
        error = sup.setpoints[1] - msg.values["temperature"]  # the DCS's PI (kp 1, ki 0.05 /s)
        integral += 0.05 * error
        u_dcs = np.array([u_dcs[0], plant.spec.nominal_inputs[1] + 1.0 * error + integral])
        ref.commit(z.copy(), u_dcs - sup.model.u0)
        plant.step(u_dcs, np.zeros(1))
    reply, _, _ = sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')
    assert reply["accepted"], reply
    payload = sample(300, plant, inputs=u_dcs)
    out = sup.scan([payload])
    msg = decode_measurement(payload)
    ref.set_measured(np.array([msg.values["hot_water_flow"]]) - sup.model.disturbance_point)
    e, _ = ref.innovate(np.array([msg.values[n] for n in sup.outputs]) - sup.model.y0)
    np.testing.assert_allclose(out.result.innovation, e, atol=1e-9)
    first = np.abs(np.array([out.command[n] for n in sup.inputs]) - u_dcs)
    p99 = np.percentile(proposed[200:], 99, axis=0)
    assert np.all(first <= p99), (first, p99)


def test_commissioning_needs_read_backs_and_a_restart_resumes_it():
    sup = builtin()
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    run(sup, plant, 3)
    reply, _, _ = sup.handle_op(b'{"op": "set_mode", "mode": "commissioning"}')
    assert not reply["accepted"] and "read-back" in reply["reason"]
    sup.scan([sample(3, plant, inputs=plant.spec.nominal_inputs)])
    reply, _, _ = sup.handle_op(b'{"op": "set_mode", "mode": "commissioning"}')
    assert reply["accepted"] and sup.mode == "commissioning"
    again = builtin()
    again.restore(json.loads(json.dumps(sup.retained_state())))
    assert again.mode == "commissioning"


def test_an_mv_the_plant_stops_applying_goes_out_of_service_with_its_alarm():
    """The scenario's local_override: the DCS takes the steam valve back at 400 s; out of service (held)
    within a few scans of its read-back departing, the alarm active; an operator's set_mv returns it."""
    scen = parse_scenario({"plant": {"kind": "csth", "seed": 7, "duration_s": 700},
                           "faults": [{"kind": "local_override", "signal": "steam_valve", "at_s": 400}]})
    sp = ScenarioPlant(scen)
    sup = builtin()
    s, taken = sp.sample(), None
    for _ in range(sp.n_samples):
        out = sup.scan([sample_message("csth", s)])
        taken = taken or next((e for e in out.events if e.kind == "readback_mismatch"), None)
        s = sp.apply(np.array([out.command[n] for n in sup.inputs]))
    assert taken is not None and taken.variable == "steam_valve" and 400 < taken.t_s <= 430
    assert sup.status()["mv_in_service"] == {"level_setpoint": True, "steam_valve": False}
    assert any(a["alarm"] == "readback_mismatch:steam_valve" and a["state"] == "active_unacknowledged"
               for a in sup.status()["alarms"])
    _, events, _ = sup.handle_op(b'{"op": "set_mv", "signal": "steam_valve", "in_service": true}')
    assert any(e.kind == "alarm_changed" and e.alarm == "readback_mismatch:steam_valve" for e in events)


def test_a_scheduled_ramp_is_the_setpoint_in_force_and_survives_a_restart():
    sup = builtin()
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    run(sup, plant, 5)
    start = float(sup.setpoints[1])
    refused, _, _ = sup.handle_op(b'{"op": "set_setpoint", "signal": "temperature", "value": 11.5, "at_t_s": 1.0}')
    assert not refused["accepted"] and "before the plant time" in refused["reason"]
    request = b'{"op": "set_setpoint", "signal": "temperature", "value": 11.5, "at_t_s": 10.0, "rate": 0.05}'
    assert sup.handle_op(request)[0]["accepted"]
    for k in range(5, 30):
        run(sup, plant, 1, start=k)
        want = start if k < 10 else min(11.5, start + 0.05 * (k - 10))  # closed form of the ramp
        assert sup.setpoints[1] == pytest.approx(want, abs=1e-12), k
        if k == 15:
            kept = json.loads(json.dumps(sup.retained_state()))
    again = builtin()
    again.restore(kept)
    assert again.status()["setpoint_changes"]["temperature"] == {"value": 11.5, "at_t_s": 10.0, "rate": 0.05,
                                                                  "from": start}
    assert not sup.status()["setpoint_changes"]  # ended at the value


def test_the_console_builds_the_new_requests():
    import argparse

    from service.scan.requests import CONSOLE

    p = argparse.ArgumentParser()
    CONSOLE["set-setpoint"].arguments(p)
    args = p.parse_args(["temperature", "11.2", "--at", "1200", "--rate", "0.01"])
    req = CONSOLE["set-setpoint"].build(args)
    assert req == {"op": "set_setpoint", "signal": "temperature", "value": 11.2, "at_t_s": 1200.0, "rate": 0.01}
    assert parse_op(json.dumps(req).encode()).request is not None
    p = argparse.ArgumentParser()
    CONSOLE["mode"].arguments(p)
    assert CONSOLE["mode"].build(p.parse_args(["commissioning"])) == {"op": "set_mode", "mode": "commissioning"}
