"""The scan with modes, validation and operator requests, driven in-process against the CSTH emulator."""

import json
from pathlib import Path

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.wire import Measurement, encode
from plant_emulator.csth import CsthConfig, CsthPlant
from service.config import ServiceConfig
from service.core.controller import Known
from service.scan.intake import Freshness
from service.scan.supervisor import Supervisor


@pytest.fixture
def sup():
    cfg = ServiceConfig.builtin_csth()
    return Supervisor(cfg, model_io.load(cfg.model))


def meas(seq, values, t_s=None, plant_id="csth"):
    return encode(Measurement(plant_id=plant_id, seq=seq, t_s=float(seq if t_s is None else t_s), values=values))


# hot_water_flow: the built-in model's measured disturbance, at its operating point
GOOD = {"level": 12.0, "temperature": 11.0, "hot_water_flow": 7.0}
HOT_WATER = Known(disturbances=np.array([GOOD["hot_water_flow"]]))  # what the supervisor gives the core of GOOD


def critical_cvs(cfg: ServiceConfig) -> ServiceConfig:
    """`cfg` with every CV critical: a bad reading of either rejects the whole sample (as before per-CV bad data)."""
    return cfg.model_copy(update={"bad_data": cfg.bad_data.model_validate(
        {"cvs": {"level": {"critical": True}, "temperature": {"critical": True}}})})


def test_bad_samples_are_rejected_by_reason_and_never_give_nan():
    cfg = critical_cvs(ServiceConfig.builtin_csth())
    sup = Supervisor(cfg, model_io.load(cfg.model))
    out = sup.scan([meas(5, GOOD)])
    assert out.command is not None
    payloads = [b"not json", b'{"plant_id": "csth"}', b'{"plant_id":"csth","seq":9,"t_s":1,"values":{"level":NaN}}',
                meas(5, GOOD), meas(3, GOOD), meas(9, {"level": 12.0}), meas(10, {"level": 99.0, "temperature": 11}),
                meas(11, GOOD, plant_id="other")]
    out = sup.scan(payloads)
    assert dict(sup.counters.rejected) == {"not_this_plant": 2, "non_finite": 1, "schema": 1, "replayed": 1,
                                           "out_of_order": 1, "missing_signal": 1, "out_of_range": 1}
    assert out.result is None and sup.counters.late_samples == 1
    assert all(np.isfinite(v) for v in out.command.values())


def closed_loop(sup, plant, scans, start_seq=0, drop=()):
    names = plant.spec.measurement_names
    for k in range(start_seq, start_seq + scans):
        measured, _ = plant.measure()
        payload = [] if k in drop else [meas(k, dict(zip(names, map(float, measured), strict=True)))]
        out = sup.scan(payload)
        assert out.command is not None
        u = np.array([out.command[n] for n in plant.spec.input_names])
        assert np.all(np.isfinite(u)) and np.all(u >= sup.core.u_low) and np.all(u <= sup.core.u_high)
        plant.step(u, np.zeros(1))
    return out


def test_missing_data_falls_back_holds_and_recovers(sup):
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    closed_loop(sup, plant, 20)
    held = sup.last_command.copy()
    out = closed_loop(sup, plant, 3, start_seq=20, drop=range(20, 23))
    assert sup.mode == "fallback" and np.array_equal(sup.last_command, held)
    assert any(e.kind == "fallback_entered" and e.level == "ERROR" for e in out.events)
    closed_loop(sup, plant, 5, start_seq=24)
    assert sup.mode == "auto"


def test_operator_requests_are_validated_and_bad_ones_change_nothing(sup):
    before = sup.retained_state()
    for bad, why in [(b"{", "malformed"), (b'{"op": "fly"}', "malformed"),
                     (b'{"op": "set_setpoint", "signal": "pressure", "value": 1}', "not a controlled output"),
                     (b'{"op": "set_setpoint", "signal": "level", "value": 99}', "outside"),
                     (b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 30}}', "outside"),
                     (b'{"op": "reset_compensation", "location": "sensor:pressure"}', "not a location")]:
        reply, events, _ = sup.handle_op(bad, role="engineer")
        assert reply["accepted"] is False and why in reply["reason"], reply
        assert events[0].kind == "op_rejected"
    assert sup.retained_state() == before
    reply, _, _ = sup.handle_op(json.dumps({"op": "set_setpoint", "signal": "temperature", "value": 11.5}).encode())
    assert reply["accepted"] and sup.setpoints[1] == 11.5
    reply, _, _ = sup.handle_op(b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 12.0}}')
    assert reply["accepted"] and sup.mode == "manual"
    reply, _, _ = sup.handle_op(b'{"op": "set_ftcs", "enabled": false}', role="engineer")
    assert reply["accepted"] and sup.status()["ftcs"] is False


@pytest.mark.parametrize("payload", [b'{"op": "set_ftcs", "enabled": false}',
                                     b'{"op": "reset_compensation", "location": "sensor:temperature"}'])
def test_engineer_requests_on_the_operator_key_are_refused_and_change_nothing(sup, payload):
    before = sup.retained_state()
    reply, events, retain = sup.handle_op(payload)  # the operator's key (apc/<id>/ops, or ops/operator)
    assert reply["accepted"] is False and "needs the engineer role" in reply["reason"], reply
    assert events[0].kind == "op_rejected" and not retain and sup.retained_state() == before
    reply, _, _ = sup.handle_op(payload, role="engineer")
    assert reply["accepted"], reply


def test_manual_to_auto_is_bumpless(sup):
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    closed_loop(sup, plant, 30)
    sup.handle_op(b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 11.9}}')
    closed_loop(sup, plant, 60, start_seq=30)
    manual_u = sup.last_command.copy()
    sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')
    closed_loop(sup, plant, 1, start_seq=90)
    # The first automatic move starts from the manual output: no jump (WU penalises it from there).
    assert np.max(np.abs(sup.last_command - manual_u)) < 0.3


def test_restart_restores_compensation_setpoints_and_resumes_via_fallback(sup):
    sup.core.ftcs._comp.sensor[1] = 0.4  # as if a temperature bias had been accommodated
    sup.handle_op(b'{"op": "set_setpoint", "signal": "level", "value": 12.5}')
    state = json.loads(json.dumps(sup.retained_state()))
    cfg = ServiceConfig.builtin_csth()
    again = Supervisor(cfg, model_io.load(cfg.model))
    again.restore(state)
    assert again.status()["compensation"]["sensor:temperature"] == 0.4
    assert again.setpoints[0] == 12.5 and again.mode == "fallback"


CSTH_CONFIG = (Path(__file__).resolve().parents[1] / "examples" / "csth-service.toml").read_text()
HEAD = 'plant_id = "csth"\nmodel = "shipped:csth"\n'
CONTROLLER = "[controller]\nwe = [1, 1]\nwu = [1, 1]\nu_low = [4, 4]\nu_high = [20, 20]\n"


def test_config_errors_name_the_field(tmp_path):
    from service.config import ConfigError, load_config

    cases = {  # config text → the field its error names
        HEAD + 'colour = "red"\n' + CONTROLLER: "colour",
        HEAD + CONTROLLER + "prediction_horizon = 0\n": "controller.prediction_horizon",
        HEAD + CONTROLLER + "[fallback]\naction = \"panic\"\n": "fallback.action",
        HEAD + CONTROLLER + "[measurement_ranges]\nlevel = [5, 1]\n": "measurement_ranges.level",
        HEAD + "period_s = -1\n" + CONTROLLER: "period_s",
        # Non-finite numbers anywhere (review finding: NaN limits passed and froze the command).
        HEAD + "period_s = inf\n" + CONTROLLER: "period_s",
        HEAD + "[controller]\nwe = [1, 1]\nwu = [1, 1]\nu_low = [nan, 4]\nu_high = [20, 20]\n": "controller.u_low",
        HEAD + CONTROLLER + "du_max = [nan, 0.5]\n": "controller.du_max",
        HEAD + CONTROLLER + "[setpoints]\ntemperature = nan\n": "setpoints.temperature",
        HEAD + CONTROLLER + "[fallback]\nramp_per_scan = inf\n": "fallback.ramp_per_scan",
    }
    path = tmp_path / "bad.toml"
    for text, field in cases.items():
        path.write_text(text)
        with pytest.raises(ConfigError) as err:
            load_config(path, env={})
        assert field in str(err.value) and str(path) in str(err.value), str(err.value)
    path.write_text(CSTH_CONFIG)
    cfg = load_config(path, env={"APC_ZENOH_CONNECT": "tcp/10.0.0.1:7447", "APC_STATE_DIR": "/var/lib/x"})
    assert cfg.zenoh.connect == ["tcp/10.0.0.1:7447"] and str(cfg.state_dir) == "/var/lib/x"


def make_sup(**fallback):
    cfg = ServiceConfig.builtin_csth()
    cfg = cfg.model_copy(update={"fallback": cfg.fallback.model_copy(update=fallback)})
    return Supervisor(cfg, model_io.load(cfg.model))


def test_fallback_ramps_to_safe_outputs_at_the_configured_rate():
    sup = make_sup(action="ramp", safe_outputs={"steam_valve": 8.0}, ramp_per_scan=0.5)
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    closed_loop(sup, plant, 10)
    start = sup.last_command.copy()
    commands = []
    for _ in range(20):  # silence
        out = sup.scan([])
        commands.append([out.command["level_setpoint"], out.command["steam_valve"]])
    commands = np.array(commands)
    assert sup.mode == "fallback"
    steam = commands[:, 1]
    assert np.all(np.abs(np.diff(steam)) <= 0.5 + 1e-12)  # never faster than the ramp
    assert steam[-1] == pytest.approx(8.0)  # reached the safe output
    assert np.all(commands[:, 0] == start[0])  # an input without a safe value is held


def test_operator_recovery_policy_waits_for_the_operator():
    sup = make_sup(recover="operator")
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    closed_loop(sup, plant, 10)
    closed_loop(sup, plant, 3, start_seq=10, drop=range(10, 13))
    assert sup.mode == "fallback"
    closed_loop(sup, plant, 20, start_seq=13)
    assert sup.mode == "fallback"  # healthy data alone does not bring it back
    reply, events, _ = sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')
    assert reply["accepted"] and sup.mode == "auto"
    assert [e.kind for e in events] == ["op_applied", "mode_changed", "alarm_changed"]
    assert events[1].previous == "fallback"
    assert (events[2].alarm, events[2].previous, events[2].state) == ("fallback", "active_unacknowledged",
                                                                       "returned_unacknowledged")


def test_asking_for_the_mode_in_force_changes_nothing_and_says_so():
    """set_mode auto in auto used to log a mode_changed auto → auto; it is applied (nothing to refuse)
    but announces no change, and leaves the FDI's settling alone."""
    sup = make_sup()
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    closed_loop(sup, plant, 10)
    assert sup.mode == "auto"
    settling = sup.core.settling
    reply, events, _ = sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')
    assert reply["accepted"] and "already" in reply["reason"] and sup.core.settling == settling
    assert [e.kind for e in events] == ["op_applied"]
    reply, events, _ = sup.handle_op(b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 11.0}}')
    assert [e.kind for e in events] == ["op_applied", "mode_changed"]
    reply, events, _ = sup.handle_op(b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 11.5}}')
    assert [e.kind for e in events] == ["op_applied"] and sup.manual_outputs[1] == 11.5
    assert events[0].after == {"manual_outputs.steam_valve": 11.5}


# -- strict, bounded operator requests ---------------------------------------------------------

NOT_STRICT = [
    b'{"op": "set_setpoint", "signal": "level", "value": true}',
    b'{"op": "set_setpoint", "signal": "level", "value": "11.5"}',
    b'{"op": "set_setpoint", "signal": "level", "value": "1e1"}',
    b'{"op": "set_ftcs", "enabled": "no"}',
    b'{"op": "set_ftcs", "enabled": 0}',
    b'{"op": "set_ftcs", "enabled": "off"}',
    b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": "12"}}',
]


@pytest.mark.parametrize("payload", NOT_STRICT, ids=range(len(NOT_STRICT)))
def test_requests_are_strict_a_number_is_a_number_and_a_switch_a_bool(sup, payload):
    before = sup.retained_state()
    reply, _, retain = sup.handle_op(payload, role="engineer")
    assert reply["accepted"] is False and "malformed" in reply["reason"], reply
    assert not retain and sup.retained_state() == before


def test_a_json_integer_is_still_a_number(sup):
    reply, _, _ = sup.handle_op(b'{"op": "set_setpoint", "signal": "level", "value": 12}')
    assert reply["accepted"] and sup.setpoints[0] == 12.0


def test_huge_requests_are_refused_unparsed_and_echoed_text_is_clipped(sup):
    from apc_common.errors import MAX_TEXT
    from service.scan.requests import MAX_REQUEST_BYTES

    huge = json.dumps({"op": "reset_compensation", "location": "x" * 10_000_000}).encode()
    reply, events, _ = sup.handle_op(huge)
    assert reply["accepted"] is False and f"> {MAX_REQUEST_BYTES}" in reply["reason"]
    many_keys = json.dumps({"op": "set_mode", "mode": "manual",
                            "outputs": {f"k{i}": "x" for i in range(300)}}).encode()
    long_name = json.dumps({"op": "set_setpoint", "signal": "s" * 3000, "value": 1}).encode()
    unknown = json.dumps({"op": "reset_compensation", "location": "sensor:" + "p" * 190}).encode()
    for payload in (huge, many_keys, long_name, unknown):
        reply, events, _ = sup.handle_op(payload)
        assert reply["accepted"] is False
        text = json.dumps(reply) + json.dumps(events[0].model_dump())
        assert len(text) < 2 * MAX_TEXT + 600, len(text)


# -- measurement plausibility -------------------------------------------------------------------

def feed(sup, plant, seqs, forged=None):
    """One real sample per scan (seq k at t_s k); `forged[k]`: payloads injected before sample k."""
    forged = forged or {}
    names = plant.spec.measurement_names
    modes = []
    for k in seqs:
        measured, _ = plant.measure()
        real = meas(k, dict(zip(names, map(float, measured), strict=True)))
        out = sup.scan([*forged.get(k, []), real])
        u = np.array([out.command[n] for n in plant.spec.input_names])
        plant.step(u, np.zeros(1))
        modes.append(sup.mode)
    return modes


@pytest.mark.parametrize("forged", [
    meas(10**9 + 20, GOOD),  # seq + 10⁹
    meas(21, GOOD, t_s=1.7e308),  # absurd plant time
    meas(21, GOOD, t_s=5e-324),  # plant time going back
    encode(Measurement(plant_id="csth", seq=21, t_s=21.0, values=GOOD, wall_time=1e12)),  # from the future
], ids=["seq+1e9", "t_s-1.7e308", "t_s-5e-324", "future-wall-time"])
def test_one_implausible_sample_is_refused_and_never_locks_out_the_stream(sup, forged):
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    feed(sup, plant, range(20))
    before = sum(sup.counters.rejected.values())
    window = Freshness.since_previous_scan(0.0, 0.0, 1.0)  # real samples carry no wall time
    sup.scan([forged], window)
    modes = feed(sup, plant, range(20, 40))
    assert set(modes) == {"auto"} and sup.last_seq == 39 and sup.last_t_s == 39.0
    assert sum(sup.counters.rejected.values()) == before + 1


def test_lost_samples_and_a_restarted_plant_start_a_new_stream_without_fallback(sup):
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    feed(sup, plant, range(20))
    modes = feed(sup, plant, range(120, 140))  # 100 samples lost
    modes += feed(sup, plant, range(0, 20))  # the plant restarted: seq and t_s from 0
    assert set(modes) == {"auto"} and sup.last_seq == 19
    assert sup.counters.rejected == {"implausible_step": 1, "out_of_order": 1}  # one sample each


def test_a_sample_published_since_the_previous_scan_is_fresh_at_any_phase():
    """A periodic plant and a scan of the same period: with any phase and jitter, the newest
    sample is up to a period old at the scan, and at most one arrives per scan; none is stale.
    (Staleness measured from the scan itself, at 1 period, rejected about half of them.)"""
    cfg = ServiceConfig.builtin_csth()
    rng = np.random.default_rng(1)
    period = 0.05
    for phase in np.linspace(0.0, 0.99, 12):
        s = Supervisor(cfg, model_io.load(cfg.model))
        previous = 0.0
        for k in range(1, 60):
            now = k * period + rng.uniform(0, 0.3) * period  # scan start with jitter
            published = (k - 1 + phase) * period  # the sample published since the previous scan
            values = {"level": 12.0, "temperature": 11.0, "hot_water_flow": 7.0}
            payload = encode(Measurement(plant_id="csth", seq=k, t_s=float(k), values=values, wall_time=published))
            window = Freshness.since_previous_scan(previous, now, cfg.max_sample_age_periods * period)
            s.scan([payload], window)
            previous = now
        assert dict(s.counters.rejected) == {}, (phase, s.counters.rejected)
    late = Freshness.since_previous_scan(1.0, 1.0, 0.05)
    assert late.not_before == pytest.approx(0.95) and late.not_after == pytest.approx(1.05)


def test_admission_refuses_junk_and_other_plants_before_the_inbox():
    from service.scan.intake import admit

    good = meas(1, GOOD)
    assert isinstance(admit(good, "csth"), Measurement)
    assert admit(meas(1, GOOD, plant_id="other"), "csth") == "not_this_plant"
    assert admit(b"x" * 70_000, "csth") == "size"
    assert admit(b"junk", "csth") == "not_this_plant"
    assert admit(b'{"plant_id": "csth", "seq": ', "csth") == "json"
    assert admit(b'{"plant_id": "csth"}', "csth") == "schema"
    # Names this plant only in a value's name: parsed, and refused for its plant id.
    assert admit(meas(1, GOOD | {"csth": 1.0}, plant_id="other"), "csth") == "plant_id"
    assert admit(b'{"plant_id":"csth2","seq":1,"t_s":1,"values":{}}', "csth") == "not_this_plant"


def test_junk_that_does_not_name_the_plant_is_refused_unparsed(monkeypatch):
    """Issue 25's flood: each junk payload was parsed and validated (3–9 µs and a ValidationError) on the
    thread that also delivers the plant's samples; one that does not carry the plant's id is now refused
    by a substring search, without decoding."""
    from service.scan import intake

    def decode(*_a):
        raise AssertionError("parsed")

    monkeypatch.setattr(intake, "decode", decode)
    inbox = intake.MeasurementInbox("csth", maxlen=16)
    for junk in (b"x", b"{}", b'{"plant_id":"other","seq":1,"t_s":1,"values":{}}', b"\xff" * 100):
        inbox.push(junk)
    assert inbox.refused() == {"not_this_plant": 4} and inbox.drain() == []


def test_retained_state_is_validated_and_errors_name_the_field(sup):
    state = sup.retained_state()
    for bad, field in [({"format": "x"}, "format"), ({"mode": "panic"}, "mode"),
                       ({"setpoints": ["a", 1]}, "setpoints"), ({"extra": 1}, "extra"),
                       ({"plant_id": "other"}, "plant_id")]:
        with pytest.raises(ValueError, match=field):
            sup.restore(state | bad)


def test_every_event_kind_round_trips_through_its_record():
    from service.core.ftcs import Location
    from service.scan.events import EVENT, event_text, parse_record, record

    loc = Location(type="sensor", signal="temperature")
    examples = [
        {"kind": "fault_isolated", "t_s": 1.0, "scan": 2, "location": loc, "magnitude": 0.4, "glr": {"a": 1.0},
         "occurred_s": 0.5, "confirmed_s": 1.0},
        {"kind": "fdt_alarm", "t_s": 1.0, "scan": 2, "epsilon": 3.0, "threshold": 2.0},
        {"kind": "fallback_entered", "t_s": 1.0, "scan": 2, "reason": "r", "action": "hold"},
        {"kind": "op_rejected", "t_s": 1.0, "scan": 2, "reason": "r", "request": "{"},
        {"kind": "restarted", "t_s": 1.0, "scan": 0, "mode": "fallback", "compensation": {}},
    ]
    for fields in examples:
        ev = EVENT.validate_python(fields)
        rec = json.loads(json.dumps(record(ev) | {"id": 7}))
        assert parse_record(rec) == ev
    assert record(EVENT.validate_python(examples[1]))["level"] == "DEBUG"
    assert event_text(EVENT.validate_python(examples[0])).startswith("fault_isolated: location=sensor:temperature")


def rate_limited_csth(du: float = 0.05, **setpoints: float) -> ServiceConfig:
    """The built-in CSTH with a rate limit on both MVs and setpoints away from the samples' values, so
    that every move is at the rate limit."""
    cfg = ServiceConfig.builtin_csth()
    ctl = cfg.controller.model_copy(update={"du_max": [du, du]})
    return cfg.model_copy(update={"controller": ctl, "setpoints": setpoints or {"temperature": 14.0}})


def published_steps(commands: list[dict[str, float]]) -> np.ndarray:
    u = np.array([[c[n] for n in sorted(c)] for c in commands])
    return np.abs(np.diff(u, axis=0))


def test_late_samples_caught_up_together_never_move_the_command_beyond_the_rate_limit():
    """Samples that arrive together: the older ones are stepped with the command the plant held after
    them (published while the core waited), only the newest is planned, so the command published moves
    by at most du_max from the one before (it moved by 3 du_max with three samples in one scan)."""
    du = 0.05
    cfg = rate_limited_csth(du)
    samples = [meas(k, GOOD) for k in range(30)]
    # Two gaps, shorter than a fallback (after_scans 3): one, then two scans without a sample.
    batches = [[p] for p in samples[:10]] + [[], samples[10:13]] + [[p] for p in samples[13:20]] + [[], []] \
        + [samples[20:24]] + [[p] for p in samples[24:]]
    s = Supervisor(cfg, model_io.load(cfg.model))
    commands = [s.scan(batch).command for batch in batches]
    steps = published_steps(commands)
    assert steps.max() == pytest.approx(du) and np.all(steps <= du + 1e-9), steps.max()
    # The same core stepped by hand: planned on time, and with the command in force for the older samples.
    ref = Supervisor(cfg, model_io.load(cfg.model)).core
    sp = s.setpoints
    y = np.array([GOOD["level"], GOOD["temperature"]])
    u = None
    for k in range(30):
        older = 10 <= k < 12 or 20 <= k < 23
        u = ref.scan(y, sp, float(k), input_in_force=u if older else None, known=HOT_WATER).u
    assert commands[-1] == dict(zip(s.inputs, map(float, u), strict=True))
    np.testing.assert_allclose(s.core.predictor.x, ref.predictor.x, rtol=0, atol=1e-12)


def test_the_read_back_of_the_applied_input_is_what_the_move_and_the_estimator_start_from():
    """A plant that sends read-backs (Measurement.inputs) and did not apply the commands (a DCS that
    holds its output): each command is within du_max of what was applied, and the predictor is the one
    stepped with the applied inputs (a bare Predictor on the same matrices)."""
    from service.core.estimator import Predictor

    du = 0.05
    cfg = rate_limited_csth(du)
    s = Supervisor(cfg, model_io.load(cfg.model))
    applied = s.model.u0.copy()  # the DCS holds its outputs at the operating point
    held = dict(zip(s.inputs, map(float, applied), strict=True))
    ref = Predictor(s.core.aug)
    y = np.array([GOOD["level"], GOOD["temperature"]])
    for k in range(25):
        sample = Measurement(plant_id="csth", seq=k, t_s=float(k), values=GOOD, inputs=held if k else None)
        out = s.scan([encode(sample)])
        u = np.array([out.command[n] for n in s.inputs])
        assert np.all(np.abs(u - applied) <= du + 1e-9), (k, u)
        ref.set_measured(HOT_WATER.disturbances - s.model.disturbance_point)
        _, z = ref.innovate(y - s.model.y0)
        ref.commit(z.copy(), (u if k == 24 else applied) - s.model.u0)
    np.testing.assert_allclose(s.core.predictor.x, ref.x, rtol=0, atol=1e-9)
    # A read-back outside the MVs' engineering bounds is not used, and is counted.
    far = {"level_setpoint": 1e6, "steam_valve": 11.0}
    s.scan([encode(Measurement(plant_id="csth", seq=25, t_s=25.0, values=GOOD, inputs=far))])
    assert s.counters.rejected["readback_out_of_range"] == 1


def run_with_temperature_bias(sup, bias, scans=450, onset=150, seed=3):
    plant = CsthPlant(CsthConfig(noise="generated"), rng=seed)
    names = plant.spec.measurement_names
    events = []
    for k in range(scans):
        measured, _ = plant.measure()
        values = dict(zip(names, map(float, measured), strict=True))
        if k >= onset:
            values["temperature"] += bias
        out = sup.scan([meas(k, values)])
        events += out.events
        plant.step(np.array([out.command[n] for n in plant.spec.input_names]), np.zeros(1))
    return events


def test_the_service_bounds_every_compensation_by_default(sup):
    """A (forged) 6 mA temperature offset, inside the NAMUR range, is beyond the default bound (a quarter of
    the 3.6–21 mA range, 4.35 mA): an alarm, never a compensation."""
    assert sup.core.ftcs.config.compensation_bounds == {"sensor:level": 4.35, "sensor:temperature": 4.35,
                                                        "actuator:level_setpoint": 8.0, "actuator:steam_valve": 8.0}
    events = run_with_temperature_bias(sup, 6.0)
    alarms = [e for e in events if e.kind == "compensation_beyond_bound"]
    assert alarms and alarms[0].location.key == "sensor:temperature" and alarms[0].bound == 4.35
    assert all(abs(v) <= 4.35 for v in sup.status()["compensation"].values())


def test_status_shows_each_compensation_with_its_95_percent_interval(sup):
    """After a temperature-sensor bias is isolated, status carries the compensation in force, its interval
    (compensation ± 1.96 standard errors, bracketing it) and whether it is still being refined."""
    run_with_temperature_bias(sup, 0.4)
    status = json.loads(json.dumps(sup.status()))
    comp, interval = status["compensation"], status["compensation_interval_95"]
    assert set(interval) == {"sensor:temperature"}
    low, high = interval["sensor:temperature"]
    assert low < comp["sensor:temperature"] < high and 0.4 - 0.15 < comp["sensor:temperature"] < 0.4 + 0.15
    assert status["refining"] in (None, "sensor:temperature")


def test_forged_samples_that_follow_each_other_change_nothing_while_the_plant_streams(sup):
    """Review finding: two valid, fresh, in-range samples with seq 10¹² and 10¹² + 1 started a 'new stream'
    and the scan then held the command for every 'lost' sample in between (a frozen service). Two replayed
    old samples in a row likewise took over the stream. While the plant's own samples keep coming, neither
    changes anything; after the plant really goes silent and comes back with a new count, it is taken."""
    import time

    for k in range(20):
        sup.scan([meas(k, GOOD)])
    before = dict(sup.counters.rejected)
    t0 = time.perf_counter()
    sup.scan([meas(10**12, GOOD, t_s=20.0), meas(20, GOOD)])
    sup.scan([meas(10**12 + 1, GOOD, t_s=21.0), meas(21, GOOD)])
    sup.scan([meas(5, GOOD), meas(22, GOOD)])
    sup.scan([meas(6, GOOD), meas(23, GOOD)])  # replayed old samples 5, 6
    assert time.perf_counter() - t0 < 5.0  # not one hold per 'lost' sample
    assert sup.last_seq == 23 and sup.mode == "auto" and sup.counters.valid_samples == 24
    assert sum(sup.counters.rejected.values()) - sum(before.values()) == 4
    # A real restart: silence for the fallback length, then a new count from 0.
    for _ in range(sup.config.fallback.after_scans):
        sup.scan([])
    sup.scan([meas(0, GOOD, t_s=100.0)])
    assert sup.last_seq == 0


def test_the_inbox_admits_only_samples_that_could_be_used():
    """Review finding: well-formed samples without the controlled outputs filled the 16-deep inbox and
    evicted the plant's own; admission now also needs every controlled output, within its range."""
    from service.scan.intake import MeasurementInbox

    inbox = MeasurementInbox("csth", 16, ("level", "temperature"), {"level": (3.6, 21.0), "temperature": (3.6, 21.0)})
    inbox.push(meas(7, GOOD))
    for k in range(1000):
        inbox.push(meas(k, {}))
        inbox.push(meas(k, {"level": 12.0, "temperature": 0.0}))  # a broken-wire value: a failure signal
    drained = inbox.drain()
    assert [m.seq for m in drained] == [7] and inbox.dropped == 0
    assert inbox.refused() == {"missing_signal": 1000, "out_of_range": 1000}


def test_an_output_in_ma_without_a_configured_range_gets_the_namur_range():
    """Review finding: a config without [measurement_ranges] dropped the failure-signal check, and a 0 mA
    (broken-wire) temperature drove the steam valve fully open."""
    cfg = ServiceConfig.builtin_csth().model_copy(update={"measurement_ranges": {}})
    plain = Supervisor(cfg, model_io.load(cfg.model))
    assert plain.ranges == {"level": (3.6, 21.0), "temperature": (3.6, 21.0), "hot_water_flow": (3.6, 21.0)}
    plain.scan([meas(1, GOOD)])
    out = plain.scan([meas(2, {"level": 12.0, "temperature": 0.0, "hot_water_flow": 7.0})])
    # A bad reading of that CV alone (not critical): it rides on its prediction, the 0 mA never reaches the core.
    assert plain.status()["readings"]["temperature"] | {"good_scans": 0} == {
        "state": "predicted", "reason": "out_of_range", "bad_scans": 1, "good_scans": 0, "bad_readings": 1}
    assert abs(out.result.y_compensated[1] - 11.0) < 0.5
    critical = Supervisor(critical_cvs(cfg), plain.model)  # a critical CV: the whole sample is refused
    critical.scan([meas(1, GOOD)])
    critical.scan([meas(2, {"level": 12.0, "temperature": 0.0, "hot_water_flow": 7.0})])
    assert critical.counters.rejected["out_of_range"] == 1


def test_a_tampered_retained_state_is_refused(sup):
    """Review finding: a retained state whose numbers were replaced by 1e300 was restored (compensation
    1e300 at every location, a frozen command). Non-finite numbers and compensations beyond the service's
    bounds are refused with a message; a state the service wrote itself is taken."""
    state = json.loads(json.dumps(sup.retained_state()))
    fresh = Supervisor(ServiceConfig.builtin_csth(), model_io.load(ServiceConfig.builtin_csth().model))
    fresh.restore(json.loads(json.dumps(state)))
    beyond = json.loads(json.dumps(state))
    beyond["core"]["ftcs"]["compensation"]["sensor:temperature"] = 1e300
    with pytest.raises(ValueError, match="beyond the configured bounds"):
        fresh.restore(beyond)
    nan = json.loads(json.dumps(state))
    nan["core"]["ftcs"]["x"][0] = float("nan")
    with pytest.raises(ValueError):
        fresh.restore(nan)


# -- review of issue 16: manual without data, the fallback refusal, the catch-up ----------------------


def counting_holds(sup):
    """Wrap core.hold to record the commands it holds with (the reference: what was published)."""
    held = []
    original = sup.core.hold

    def hold(u):
        held.append(np.array(u, dtype=float))
        original(u)

    sup.core.hold = hold
    return held


def test_manual_outputs_are_published_without_data_and_the_catch_up_holds_with_them():
    """In auto a sample goes missing (command c0 held), the operator goes to manual with steam 6.0: the very
    next scan, still without a sample, publishes 6.0 (operator control needs no measurement); when the next
    sample shows the two lost ones, the core holds for them with c0 and then the manual outputs, as published."""
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    cfg = ServiceConfig.builtin_csth().model_copy(update={"max_seq_step": 3})  # two lost samples continue it
    sup, reference = (Supervisor(cfg, model_io.load(cfg.model)) for _ in range(2))  # fed the same: the same state
    names = plant.spec.measurement_names
    for k in range(20):
        payload = [meas(k, dict(zip(names[:2], map(float, plant.measure()[0][:2]), strict=True)))]
        out = sup.scan(payload)
        assert reference.scan(payload).command == out.command
        plant.step(np.array([out.command[n] for n in plant.spec.input_names]), np.zeros(1))
    c0 = sup.scan([]).command
    reply, _, _ = sup.handle_op(b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 6.0}}')
    assert reply["accepted"]
    out = sup.scan([])
    assert out.command == {"level_setpoint": c0["level_setpoint"], "steam_valve": 6.0}
    held = counting_holds(sup)
    y = dict(zip(plant.spec.measurement_names[:2], map(float, plant.measure()[0][:2]), strict=True))
    sup.scan([meas(22, y)])
    applied = [np.array(list(c0.values())), np.array(list(out.command.values()))]
    assert len(held) == 2 and all(np.array_equal(h, a) for h, a in zip(held, applied, strict=True))
    for u in applied:  # an independent replay of the core: held with what was applied, then the sample
        reference.core.hold(u)
    reference.core.scan(np.array(list(y.values())), reference.setpoints, 22.0, applied[-1])
    np.testing.assert_array_equal(sup.core.predictor.x, reference.core.predictor.x)


def test_auto_is_refused_while_data_is_missing_in_any_mode_and_silent_scans_are_held_once():
    """Fallback (recover = operator) with the data still missing: auto is refused from fallback and also after a
    detour through manual, with the same reason; the core is held exactly once per silent scan throughout
    (it was held 5 times for 1 scan when manual then auto re-entered fallback)."""
    sup = make_sup(recover="operator")
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    closed_loop(sup, plant, 10)
    held = counting_holds(sup)
    for _ in range(4):
        sup.scan([])
    assert sup.mode == "fallback" and len(held) == 4
    refused = b'{"op": "set_mode", "mode": "auto"}'
    assert "not healthy yet" in sup.handle_op(refused)[0]["reason"]
    assert sup.handle_op(b'{"op": "set_mode", "mode": "manual"}')[0]["accepted"]
    reply, events, _ = sup.handle_op(refused)
    assert not reply["accepted"] and "not healthy yet" in reply["reason"] and sup.mode == "manual"
    assert [e.kind for e in events] == ["op_rejected"]
    for _ in range(3):
        sup.scan([])
    assert len(held) == 7  # one hold per silent scan, in manual too (open loop with the applied outputs)


def restarted(**fallback):
    """A service run 20 scans in closed loop, and a second one restored from its retained state; with the plant."""
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    first = make_sup(**fallback)
    closed_loop(first, plant, 20)
    again = make_sup(**fallback)
    again.restore(json.loads(json.dumps(first.retained_state())))
    return again, plant


def fallback_alarm(sup):
    return next(a["state"] for a in sup.status()["alarms"] if a["alarm"] == "fallback")


def test_a_restart_in_fallback_holds_while_data_is_healthy_and_ramps_only_in_silence():
    """action = ramp, safe outputs 4 mA: restarted with healthy data the command is the retained one, bit for bit,
    until auto returns (it ramped 2 mA down in 4 scans); restarted into silence it ramps at the configured rate
    once the silence reaches after_scans, and the fallback alarm is raised then, saying it follows a restart."""
    ramp = dict(action="ramp", safe_outputs={"level_setpoint": 4.0, "steam_valve": 4.0}, ramp_per_scan=0.5)
    sup, plant = restarted(**ramp)
    held = sup.last_command.copy()
    for k in range(20, 25):  # recover_after_scans = 5: auto in the 5th
        assert sup.mode == "fallback"
        closed_loop(sup, plant, 1, start_seq=k)
        if sup.mode == "fallback":
            assert np.array_equal(sup.last_command, held)
    assert sup.mode == "auto" and fallback_alarm(sup) == "normal"
    sup, _ = restarted(**ramp)
    held = sup.last_command.copy()
    outs = [sup.scan([]) for _ in range(5)]
    commands = np.array([[o.command[n] for n in sup.inputs] for o in outs])
    assert np.array_equal(commands[:2], [held, held])  # 1, 2 silent scans: hold
    np.testing.assert_allclose(commands[2:], [held - 0.5, held - 1.0, held - 1.5])
    entered = [e for o in outs for e in o.events if e.kind == "fallback_entered"]
    assert len(entered) == 1 and entered[0].reason.startswith("after a restart: measurements missing")
    assert entered[0] in outs[2].events and fallback_alarm(sup) == "active_unacknowledged"


def test_a_restart_in_fallback_that_only_an_operator_ends_raises_the_alarm_at_once():
    """recover = operator: the first scan after the restart raises the fallback alarm (healthy data alone never
    ends that fallback, so the operator must be told); the operator's auto returns it."""
    sup, plant = restarted(recover="operator")
    assert fallback_alarm(sup) == "normal"
    out = closed_loop(sup, plant, 1, start_seq=20)
    entered = [e for e in out.events if e.kind == "fallback_entered"]
    assert len(entered) == 1 and "after a restart" in entered[0].reason and "operator" in entered[0].reason
    assert fallback_alarm(sup) == "active_unacknowledged"
    closed_loop(sup, plant, 10, start_seq=21)
    assert sup.mode == "fallback"
    assert sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')[0]["accepted"]
    assert fallback_alarm(sup) == "returned_unacknowledged"
