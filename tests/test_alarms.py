"""Alarms (service/alarms.py): the ISA-18.2 lifecycle against a reference model written another way,
and the supervisor's path end to end with the CSTH (isolation, fallback, manual, restart, ops)."""

from __future__ import annotations

import itertools
import json
import random
from types import SimpleNamespace

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.wire import Measurement, encode
from plant_emulator.csth import CsthConfig, CsthPlant
from service.config import ServiceConfig
from service.config.sections import AlarmsConfig
from service.core.ftcs import Location
from service.core.ftcs.events import CompensationReset, FaultIsolated, FctRejected, FdtAlarm
from service.scan.alarm_sources import alarm_ids, condition_changes
from service.scan.alarms import AlarmBook, AlarmRow
from service.scan.events import SolverFallback, WatchdogStall, parse_record, record
from service.scan.requests import AckAlarm, ShelveAlarm, UnshelveAlarm
from service.scan.supervisor import Supervisor

TEMPERATURE = Location(type="sensor", signal="temperature")
FAULT = "fault_isolated:sensor:temperature"


# -- the state machine against a reference ------------------------------------------------------

# ISA-18.2's four states written as its two bits: (in alarm, acknowledged).
BITS_STATE = {(False, True): "normal", (True, False): "active_unacknowledged",
              (True, True): "active_acknowledged", (False, False): "returned_unacknowledged"}


class Reference:
    """One alarm as ISA-18.2 describes it, in bits: the alarm bit follows the process condition while
    the alarm is annunciated (a rising alarm bit clears the acknowledged bit), falls with the
    condition always, and rises late (unacknowledged) when annunciation resumes on a condition still
    present; an ack sets the acknowledged bit. Shelving: until the clock reaches its expiry."""

    def __init__(self, max_shelve_s: float) -> None:
        self.max_shelve_s = max_shelve_s
        self.condition = self.in_alarm = False
        self.acked = True
        self.until: float | None = None
        self.manual = False
        self.clock = 0.0

    @property
    def state(self) -> str:
        return BITS_STATE[(self.in_alarm, self.acked)]

    def _catch_up(self) -> None:
        if self.until is None and not self.manual and self.condition and not self.in_alarm:
            self.in_alarm, self.acked = True, False

    def condition_to(self, on: bool) -> None:
        self.condition = on
        if not on:
            self.in_alarm = False
        self._catch_up()

    def ack(self) -> bool:
        if self.acked:
            return False
        self.acked = True
        return True

    def shelve(self, duration: float) -> bool:
        if self.until is not None or duration > self.max_shelve_s:
            return False
        self.until = self.clock + duration
        return True

    def unshelve(self) -> bool:
        if self.until is None:
            return False
        self.until = None
        self._catch_up()
        return True

    def scan(self, period: float) -> None:
        self.clock += period
        if self.until is not None and self.until <= self.clock:
            self.unshelve()

    def mode(self, manual: bool) -> None:
        self.manual = manual
        self._catch_up()


def isolated(scan: int) -> FaultIsolated:
    return FaultIsolated(t_s=float(scan), scan=scan, location=TEMPERATURE, magnitude=0.4, glr={}, occurred_s=0.0,
                         confirmed_s=float(scan))


def reset(scan: int) -> CompensationReset:
    return CompensationReset(t_s=float(scan), scan=scan, location=TEMPERATURE, previous=0.4)


def test_the_four_state_machine_is_isa_18_2s_table():
    """The transitions as ISA-18.2 tabulates them (annunciated alarm; ack of a normal or an
    acknowledged active alarm is refused)."""
    book = AlarmBook(AlarmsConfig(), [FAULT])
    table = [  # (action, state before, state after)
        ("active", "normal", "active_unacknowledged"), ("ack", "active_unacknowledged", "active_acknowledged"),
        ("return", "active_acknowledged", "normal"), ("active", "normal", "active_unacknowledged"),
        ("return", "active_unacknowledged", "returned_unacknowledged"),
        ("active", "returned_unacknowledged", "active_unacknowledged"),
        ("return", "active_unacknowledged", "returned_unacknowledged"),
        ("ack", "returned_unacknowledged", "normal"),
    ]
    for k, (action, before, after) in enumerate(table):
        assert book.status()[0]["state"] == before
        if action == "ack":
            _, events = book.apply(AckAlarm(op="ack_alarm", alarm=FAULT), 0.0, k)
        else:
            events = book.update([isolated(k) if action == "active" else reset(k)], "auto", 0.0, k)
        assert [(e.previous, e.state) for e in events] == [(before, after)], action
    for state in ("normal", "active_acknowledged"):
        if state == "active_acknowledged":
            book.update([isolated(9)], "auto", 0.0, 9)
            book.apply(AckAlarm(op="ack_alarm", alarm=FAULT), 0.0, 9)
        with pytest.raises(ValueError, match="nothing to acknowledge"):
            book.apply(AckAlarm(op="ack_alarm", alarm=FAULT), 0.0, 9)


def test_random_sequences_follow_the_reference_model():
    """Random condition changes, acks, shelves (with expiry), unshelves, scans and mode changes on two
    alarms: states, shelving and refusals match the reference; every change is an event whose
    `previous` is the state before; the other alarm never moves."""
    rng = random.Random(7)
    max_shelve = 5.0
    for _ in range(300):
        book = AlarmBook(AlarmsConfig(max_shelve_s=max_shelve), [FAULT, "watchdog"])
        ref = Reference(max_shelve)
        for k in range(40):
            before = book.status()
            state_before = before[0]["state"]
            action = rng.choice(["on", "off", "ack", "shelve", "unshelve", "scan", "manual", "auto"])
            refused = False
            if action in ("on", "off"):
                events = book.update([isolated(k) if action == "on" else reset(k)], "manual" if ref.manual else "auto",
                                     0.0, k)
                ref.condition_to(action == "on")
            elif action in ("manual", "auto"):
                events = book.update([], action, 0.0, k)
                ref.mode(action == "manual")
            elif action == "scan":
                events = book.end_scan(1.0, False, 0.0, k)
                ref.scan(1.0)
            else:
                duration = rng.choice([0.5, 2.0, 4.5, 7.0])
                req = {"ack": AckAlarm(op="ack_alarm", alarm=FAULT),
                       "shelve": ShelveAlarm(op="shelve_alarm", alarm=FAULT, duration_s=duration, reason="test"),
                       "unshelve": UnshelveAlarm(op="unshelve_alarm", alarm=FAULT)}[action]
                allowed = ref.shelve(duration) if action == "shelve" else getattr(ref, action)()
                try:
                    _, events = book.apply(req, 0.0, k)
                except ValueError:
                    refused, events = True, []
                assert refused != allowed, (action, before)
            after = book.status()
            assert after[0]["state"] == ref.state, (action, k)
            assert (after[0]["shelved_until_s"] is not None) == (ref.until is not None)
            assert after[1] == before[1]  # the watchdog alarm saw none of it
            if refused:
                assert after == before
            if after[0]["state"] != state_before:
                assert events and events[0].previous == state_before and events[-1].state == after[0]["state"]
            for first, second in itertools.pairwise(events):
                assert first.state == second.previous


def test_a_shelve_expires_on_the_alarm_clock_and_annunciates_a_condition_still_active():
    book = AlarmBook(AlarmsConfig(), [FAULT])
    _, events = book.apply(ShelveAlarm(op="shelve_alarm", alarm=FAULT, duration_s=3.0, reason="transmitter work"),
                           0.0, 0)
    assert events[0].reason == "shelved for 3 s: transmitter work"
    assert book.status()[0]["shelved_until_s"] == 3.0 and book.status()[0]["shelve_reason"] == "transmitter work"
    events = book.update([isolated(1)], "auto", 0.0, 1)
    assert (events[0].previous, events[0].state) == ("normal", "normal") and "shelved" in events[0].reason
    assert book.rows() == [AlarmRow(FAULT, 2, "normal", True, "fault isolated at sensor:temperature: magnitude 0.4")]
    assert book.end_scan(1.0, False, 0.0, 1) == [] and book.end_scan(1.0, False, 0.0, 2) == []
    events = book.end_scan(1.0, False, 0.0, 3)
    assert [(e.previous, e.state) for e in events] == [("normal", "active_unacknowledged")]
    assert events[0].reason.startswith("shelve expired") and book.status()[0]["shelved_until_s"] is None


def test_watchdog_and_solver_fallback_return_after_good_scans():
    book = AlarmBook(AlarmsConfig(watchdog_return_scans=2), alarm_ids({}))
    stall = WatchdogStall(t_s=0.0, scan=1, reason="scan stuck for 3 s")
    fell_back = SolverFallback(t_s=0.0, scan=1, solver_status="max_iter")
    book.update([stall, fell_back], "auto", 0.0, 1)
    assert book.end_scan(1.0, True, 0.0, 1) == []  # the scan that fell back does not count as solved
    states = {s["alarm"]: s["state"] for s in book.status()}
    assert states["watchdog"] == states["solver_fallback"] == "active_unacknowledged"
    assert book.end_scan(1.0, False, 0.0, 2) == []  # one scan without a stall; no good solve yet
    events = book.end_scan(1.0, True, 0.0, 3)
    assert {(e.alarm, e.state) for e in events} == {("watchdog", "returned_unacknowledged"),
                                                    ("solver_fallback", "returned_unacknowledged")}


def test_diagnostics_are_never_alarms_and_a_variable_taken_out_is():
    diagnostics = [FdtAlarm(t_s=0.0, scan=1, epsilon=30.0, threshold=9.0),
                   FctRejected(t_s=0.0, scan=1, candidate_s=0.0, fct_sum=1.0, threshold=2.0)]
    assert [condition_changes(ev) for ev in diagnostics] == [[], []]
    book = AlarmBook(AlarmsConfig(priority={"variable_taken_out": 1}), alarm_ids({"variable": ["level"]}))
    # The limits branch's event, matched by its kind only.
    out = SimpleNamespace(kind="variable_taken_out", variable="level", reason="sensor fault isolated")
    events = book.update([*diagnostics, out], "auto", 5.0, 3)
    assert [(e.alarm, e.state, e.priority, e.level) for e in events] == [
        ("variable_taken_out:level", "active_unacknowledged", 1, "ERROR")]
    back = SimpleNamespace(kind="op_applied", request={"op": "set_cv", "signal": "level", "enabled": True})
    assert [e.state for e in book.update([back], "auto", 5.0, 4)] == ["returned_unacknowledged"]
    rec = json.loads(json.dumps(record(events[0]) | {"id": 1}))
    assert parse_record(rec) == events[0]
    with pytest.raises(ValueError, match="level"):
        parse_record(rec | {"level": "INFO"})  # a record whose level is not its priority's


# -- the supervisor, end to end ------------------------------------------------------------------

def make_sup(**alarms) -> Supervisor:
    cfg = ServiceConfig.builtin_csth()
    if alarms:
        cfg = cfg.model_copy(update={"alarms": AlarmsConfig(**alarms)})
    return Supervisor(cfg, model_io.load(cfg.model))


def run(sup: Supervisor, plant: CsthPlant, seqs: range, bias: float = 0.0, silent: bool = False) -> list:
    names = plant.spec.measurement_names
    events = []
    for k in seqs:
        measured, _ = plant.measure()
        values = dict(zip(names, map(float, measured), strict=True))
        values["temperature"] += bias
        out = sup.scan([] if silent else [encode(Measurement(plant_id="csth", seq=k, t_s=float(k), values=values))])
        events += out.events
        plant.step(np.array([out.command[n] for n in plant.spec.input_names]), np.zeros(1))
    return events


def op(sup: Supervisor, request: dict, role: str = "operator") -> tuple[dict, list]:
    reply, events, _ = sup.handle_op(json.dumps(request).encode(), role=role)
    return reply, events


def alarm(sup: Supervisor, alarm_id: str) -> dict:
    return next(a for a in sup.status()["alarms"] if a["alarm"] == alarm_id)


def test_an_isolated_sensor_bias_is_an_alarm_until_its_compensation_is_reset():
    sup = make_sup()
    plant = CsthPlant(CsthConfig(noise="generated"), rng=3)
    run(sup, plant, range(100))
    events = run(sup, plant, range(100, 300), bias=0.4)  # a forged 0.4 mA temperature offset
    changed = [e for e in events if e.kind == "alarm_changed"]
    assert [(e.alarm, e.previous, e.state, e.level) for e in changed] == [
        (FAULT, "normal", "active_unacknowledged", "WARN")]
    assert sup.alarms.rows() == [AlarmRow(FAULT, 2, "active_unacknowledged", False, changed[0].reason)]
    reply, events = op(sup, {"op": "ack_alarm", "alarm": FAULT})
    assert reply["accepted"] and [e.kind for e in events] == ["op_applied", "alarm_changed"]
    assert alarm(sup, FAULT)["state"] == "active_acknowledged"
    reply, events = op(sup, {"op": "reset_compensation", "location": "sensor:temperature"}, role="engineer")
    assert reply["accepted"] and [e.kind for e in events] == ["op_applied", "compensation_reset", "alarm_changed"]
    assert (events[2].previous, events[2].state) == ("active_acknowledged", "normal")
    assert alarm(sup, FAULT)["state"] == "normal" and sup.alarms.rows() == []


def test_a_bias_beyond_its_bound_is_a_priority_1_alarm():
    sup = make_sup()
    plant = CsthPlant(CsthConfig(noise="generated"), rng=3)
    run(sup, plant, range(100))
    run(sup, plant, range(100, 300), bias=6.0)  # beyond the default bound, 4.35 mA
    rows = {r.alarm: r for r in sup.alarms.rows()}
    beyond = rows["compensation_beyond_bound:sensor:temperature"]
    assert (beyond.priority, beyond.state) == (1, "active_unacknowledged") and "not compensated" in beyond.text
    assert rows[FAULT].state == "active_unacknowledged"
    assert sup.alarms.rows()[0] == beyond  # highest priority first


def test_fallback_by_silence_is_an_alarm_that_returns_with_the_data():
    sup = make_sup()
    plant = CsthPlant(CsthConfig(noise="off"), rng=0)
    run(sup, plant, range(10))
    events = run(sup, plant, range(10, 13), silent=True)
    assert sup.mode == "fallback"
    [changed] = [e for e in events if e.kind == "alarm_changed"]
    assert (changed.alarm, changed.state, changed.priority, changed.level) == (
        "fallback", "active_unacknowledged", 1, "ERROR")
    events = run(sup, plant, range(13, 18))
    assert sup.mode == "auto"
    assert [(e.alarm, e.state) for e in events if e.kind == "alarm_changed"] == [
        ("fallback", "returned_unacknowledged")]
    reply, _ = op(sup, {"op": "ack_alarm", "alarm": "fallback"})
    assert reply["accepted"] and alarm(sup, "fallback")["state"] == "normal"


def test_a_controller_with_no_plant_data_says_so_and_the_first_sample_ends_it():
    """Issue 25: with no plant (a wrong plant id or endpoint) the controller sat in auto, plant time 0,
    no alarm and no event. Nothing was ever published, so there is no fallback; after a fallback's worth
    of scans since the start without a valid sample there is a no_plant_data event, its priority-1 alarm
    and a status that says so; the first valid sample ends it."""
    sup = make_sup()
    after = sup.config.fallback.after_scans
    kinds = [[e.kind for e in sup.scan([b"x", meas_of(0, plant_id="other")]).events] for _ in range(after + 5)]
    assert kinds[after - 1] == ["no_plant_data", "alarm_changed"] and not any(kinds[:after - 1] + kinds[after:])
    status = sup.status()
    assert status["mode"] == "auto" and status["no_plant_data"] is True and status["plant_time_s"] == 0.0
    assert (alarm(sup, "no_plant_data")["state"], alarm(sup, "no_plant_data")["priority"]) == (
        "active_unacknowledged", 1)
    out = sup.scan([meas_of(0)])
    arrived = [e for e in out.events if e.kind == "plant_data_arrived"]
    assert arrived and arrived[0].silent_scans == after + 5 and out.command is not None
    assert sup.status()["no_plant_data"] is False and alarm(sup, "no_plant_data")["state"] == "returned_unacknowledged"
    for _ in range(2 * after):  # a later silence is a fallback, not a controller that never had data
        assert "no_plant_data" not in [e.kind for e in sup.scan([]).events]
    assert sup.mode == "fallback"


def test_a_plant_that_comes_in_time_raises_no_plant_data_alarm():
    sup = make_sup()
    for _ in range(sup.config.fallback.after_scans - 1):
        assert sup.scan([]).events == []
    out = sup.scan([meas_of(0)])
    assert "plant_data_arrived" not in [e.kind for e in out.events] and alarm(sup, "no_plant_data")["state"] == "normal"


def meas_of(seq: int, plant_id: str = "csth") -> bytes:
    return encode(Measurement(plant_id=plant_id, seq=seq, t_s=float(seq), values={"level": 12.0, "temperature": 11.0}))


def test_an_alarm_arising_in_manual_is_suppressed_then_annunciated_on_return_to_auto():
    sup = make_sup()
    plant = CsthPlant(CsthConfig(noise="generated"), rng=3)
    run(sup, plant, range(100))
    assert op(sup, {"op": "set_mode", "mode": "manual"})[0]["accepted"]
    events = run(sup, plant, range(100, 300), bias=0.4)
    [changed] = [e for e in events if e.kind == "alarm_changed"]
    assert (changed.alarm, changed.previous, changed.state) == (FAULT, "normal", "normal")
    assert "suppressed by design (manual)" in changed.reason
    assert alarm(sup, FAULT)["state"] == "normal" and alarm(sup, FAULT)["text"].endswith("[suppressed in manual]")
    reply, events = op(sup, {"op": "ack_alarm", "alarm": FAULT})
    assert not reply["accepted"] and "nothing to acknowledge" in reply["reason"]
    reply, events = op(sup, {"op": "set_mode", "mode": "auto"})
    assert [e.kind for e in events] == ["op_applied", "mode_changed", "alarm_changed"]
    assert (events[2].state, events[2].reason.split(";")[0]) == ("active_unacknowledged", "out of manual (auto)")


def test_the_watchdog_reaches_the_alarm_book_through_the_daemon(tmp_path):
    from test_contract import daemon_without_bus, operating_point

    d = daemon_without_bus(tmp_path)
    try:
        y0 = operating_point(d.model)
        d.on_stall(3.2)  # the scheduler's clock thread, while a scan holds the lock
        out = d.sup.scan([encode(Measurement(plant_id="csth", seq=0, t_s=0.0, values=y0))])
        assert [(e.alarm, e.state) for e in out.events if e.kind == "alarm_changed"] == [
            ("watchdog", "active_unacknowledged")] and out.retain
        returned = [d.sup.scan([encode(Measurement(plant_id="csth", seq=k, t_s=float(k), values=y0))]).events
                    for k in (1, 2, 3)]
        assert [len(e) for e in returned] == [0, 0, 1] and returned[2][0].state == "returned_unacknowledged"
    finally:
        d.writer.close()



def test_a_scan_that_raises_is_an_alarm_in_manual_too_and_returns_after_clean_scans(tmp_path):
    """A defect makes every scan raise (the daemon counts a scan error and holds the command): the status shows
    the scan_error alarm (priority 1) active at once, in manual too (a failing scan stops the operator's outputs);
    its alarm_changed goes out with the next scan that completes, and it returns after scan_error_return_scans
    (3) scans without an error."""
    from test_contract import daemon_without_bus, operating_point

    d = daemon_without_bus(tmp_path)
    try:
        y0 = operating_point(d.model)
        sample = lambda k: encode(Measurement(plant_id="csth", seq=k, t_s=float(k), values=y0))  # noqa: E731
        d.sup.scan([sample(0)])
        assert json.loads(d._on_ops(b'{"op": "set_mode", "mode": "manual"}'))["accepted"]
        good_scan = d.sup.core.scan

        def broken(*args, **kwargs):
            raise ValueError("Each lower bound must be strictly less than each upper bound.")

        d.sup.core.scan = broken
        for k in (1, 2):
            d.meas_inbox.push(sample(k))
            d.scan(0.0)
        assert d.scan_errors == 2
        state = alarm(d.sup, "scan_error")
        assert state["state"] == "active_unacknowledged" and state["priority"] == 1
        assert "ValueError: Each lower bound" in state["text"]
        d.sup.core.scan = good_scan
        events = [[(e.alarm, e.state) for e in d.sup.scan([sample(k)]).events if e.kind == "alarm_changed"]
                  for k in (3, 4, 5)]
        assert events == [[("scan_error", "active_unacknowledged")], [], [("scan_error", "returned_unacknowledged")]]
    finally:
        d.writer.close()

def test_a_solver_fallback_is_an_alarm_until_the_mpc_solves_again():
    from service.core.mpc import Mpc, MpcProblem

    sup = make_sup()
    from test_contract import operating_point

    y0 = operating_point(sup.model)

    def scan(k: int) -> list:
        out = sup.scan([encode(Measurement(plant_id="csth", seq=k, t_s=float(k), values=y0))])
        return [(e.kind, getattr(e, "state", None)) for e in out.events]

    for k in range(3):
        scan(k)
    solver = sup.core.mpc
    # A QP solver allowed one iteration cannot reach a setpoint step's optimum: it falls back.
    starved = sup.config.controller.model_copy(update={"max_iter": 1})
    sup.core.mpc = Mpc(sup.core.aug, MpcProblem.from_config(starved, sup.model))
    assert op(sup, {"op": "set_setpoint", "signal": "level", "value": 13.0})[0]["accepted"]
    assert scan(3) == [("solver_fallback", None), ("alarm_changed", "active_unacknowledged")]
    assert scan(4) == [("solver_fallback", None)]
    sup.core.mpc = solver
    assert scan(5) == [("alarm_changed", "returned_unacknowledged")]
    assert alarm(sup, "solver_fallback")["priority"] == 3


def test_alarm_state_is_retained_across_a_restart_and_older_state_files_still_load(tmp_path, capsys):
    from service.cli import main
    from service.runtime.retain import RetainedStore

    sup = make_sup()
    plant = CsthPlant(CsthConfig(noise="generated"), rng=3)
    run(sup, plant, range(300), bias=0.4)
    op(sup, {"op": "ack_alarm", "alarm": FAULT})
    op(sup, {"op": "shelve_alarm", "alarm": "solver_fallback", "duration_s": 600, "reason": "QP under test"})
    state = json.loads(json.dumps(sup.retained_state()))
    again = make_sup()
    again.restore(state)
    assert again.status()["alarms"] == sup.status()["alarms"]
    assert again.status()["alarm_clock_s"] == sup.status()["alarm_clock_s"] == 300.0
    assert alarm(again, "solver_fallback")["shelved_until_s"] == 900.0
    RetainedStore(tmp_path).save(state)
    assert main(["state", "show", "--state-dir", str(tmp_path)]) == 0
    assert (f"alarms not normal or shelved: {FAULT} active_acknowledged, solver_fallback normal (shelved)"
            in capsys.readouterr().out)
    older = {k: v for k, v in state.items() if k != "alarms"}
    fresh = make_sup()
    fresh.restore(older)
    assert all(a["state"] == "normal" for a in fresh.status()["alarms"])
    for bad in ({"clock_s": -1, "alarms": []}, {"clock_s": 0, "alarms": [{"alarm": "fire"}]},
                state["alarms"] | {"alarms": [state["alarms"]["alarms"][0] | {"alarm": "fire", "state": "normal"}]}):
        with pytest.raises(ValueError, match="alarms"):
            make_sup().restore(state | {"alarms": bad})


BAD_OPS = [  # request → what the refusal says
    ({"op": "ack_alarm", "alarm": "fire"}, "not an alarm of this service"),
    ({"op": "ack_alarm", "alarm": "fallback"}, "nothing to acknowledge (it is normal)"),
    ({"op": "ack_alarm", "alarm": FAULT}, "nothing to acknowledge (it is active_acknowledged)"),
    ({"op": "ack_alarm"}, "alarm"),
    ({"op": "ack_alarm", "alarm": 3}, "alarm"),
    ({"op": "ack_alarm", "alarm": FAULT, "extra": 1}, "extra"),
    ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": 30000, "reason": "r"}, "max_shelve_s"),
    ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": 0, "reason": "r"}, "duration_s"),
    ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": -5, "reason": "r"}, "duration_s"),
    ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": "60", "reason": "r"}, "duration_s"),
    ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": True, "reason": "r"}, "duration_s"),
    ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": 60}, "reason"),
    ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": 60, "reason": "  "}, "reason"),
    ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": 60, "reason": "x" * 201}, "reason"),
    ({"op": "shelve_alarm", "alarm": "solver_fallback", "duration_s": 60, "reason": "again"}, "already shelved"),
    ({"op": "shelve_alarm", "alarm": "fire", "duration_s": 60, "reason": "r"}, "not an alarm of this service"),
    ({"op": "unshelve_alarm", "alarm": "watchdog"}, "is not shelved"),
    ({"op": "unshelve_alarm", "alarm": "fire"}, "not an alarm of this service"),
]


def test_every_bad_alarm_request_is_refused_and_changes_nothing():
    sup = make_sup()
    plant = CsthPlant(CsthConfig(noise="generated"), rng=3)
    run(sup, plant, range(300), bias=0.4)
    assert op(sup, {"op": "ack_alarm", "alarm": FAULT})[0]["accepted"]
    assert op(sup, {"op": "shelve_alarm", "alarm": "solver_fallback", "duration_s": 60, "reason": "r"})[0]["accepted"]
    before = sup.retained_state(), sup.status()
    for request, why in BAD_OPS:
        reply, events = op(sup, request)
        assert not reply["accepted"] and why in reply["reason"], (request, reply)
        assert [e.kind for e in events] == ["op_rejected"]
        assert (sup.retained_state(), sup.status()) == before, request
    reply, events = op(sup, {"op": "unshelve_alarm", "alarm": "solver_fallback"})
    assert reply["accepted"] and [e.reason for e in events if e.kind == "alarm_changed"] == ["unshelved by an operator"]


def test_the_alarms_section_sets_priorities_and_its_errors_name_the_field(tmp_path):
    from service.config import ConfigError, load_config

    head = ('plant_id = "csth"\nmodel = "shipped:csth"\n'
            "[controller]\nwe = [1, 1]\nwu = [1, 1]\nu_low = [4, 4]\nu_high = [20, 20]\n[alarms]\n")
    path = tmp_path / "service.toml"
    path.write_text(head + "priority = { solver_fallback = 1 }\nmax_shelve_s = 60\n")
    cfg = load_config(path, env={})
    sup = Supervisor(cfg, model_io.load(cfg.model))
    assert alarm(sup, "solver_fallback")["priority"] == 1 and alarm(sup, "fallback")["priority"] == 1
    assert alarm(sup, FAULT)["priority"] == 2
    reply, _ = op(sup, {"op": "shelve_alarm", "alarm": "watchdog", "duration_s": 61, "reason": "r"})
    assert "max_shelve_s = 60 s" in reply["reason"]
    # The schema's errors at load; a source the alarm table does not have when the controller is built
    # (`apc serve` and `--check` build it before anything starts), naming the valid sources.
    for text, field in [("priority = { fallback = 4 }", "alarms.priority.fallback"),
                        ("max_shelve_s = 0", "alarms.max_shelve_s")]:
        path.write_text(head + text + "\n")
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            load_config(path, env={})
    for text, field in [("priority = { fire = 1 }", r"\[alarms\] priority\.fire: 'fire' is not an alarm source"),
                        ('suppress_in_manual = ["fire"]', r"\[alarms\] suppress_in_manual: 'fire' is not")]:
        path.write_text(head + text + "\n")
        cfg = load_config(path, env={})
        with pytest.raises(ConfigError, match=field) as err:
            Supervisor(cfg, model_io.load(cfg.model))
        assert "fault_isolated, compensation_beyond_bound, fallback" in str(err.value)
