"""The audit record of an operator request (op_applied / op_rejected): the role of its key, the
requester, and the status entries it changed (before → after) or, refused, the ones it names."""

from __future__ import annotations

import json

import pytest
from test_contract import daemon_without_bus

from apc_common import model as model_io
from service.config import ServiceConfig
from service.runtime.eventlog import read_all
from service.scan import audit
from service.scan.events import OpApplied, OpRejected, parse_record, record
from service.scan.supervisor import Supervisor


@pytest.fixture(scope="module")
def csth() -> tuple[ServiceConfig, model_io.InnovationsModel]:
    cfg = ServiceConfig.builtin_csth()
    return cfg, model_io.load(cfg.model)


def _op(sup: Supervisor, request: dict, role: str = "operator", requester: str | None = "7a3f") -> tuple[dict, object]:
    reply, events, _ = sup.handle_op(json.dumps(request).encode(), role, requester)  # type: ignore[arg-type]
    ev = events[0]
    assert parse_record(record(ev)) == ev  # the record round-trips through the log's form
    return reply, ev


def test_an_applied_setpoint_records_role_requester_and_the_value_before_and_after(csth) -> None:
    sup = Supervisor(*csth)
    _op(sup, {"op": "set_setpoint", "signal": "level", "value": 12.0})
    reply, ev = _op(sup, {"op": "set_setpoint", "signal": "level", "value": 12.5})
    assert reply["accepted"] and isinstance(ev, OpApplied)
    assert (ev.role, ev.requester) == ("operator", "7a3f")
    assert ev.before == {"setpoints.level": 12.0} and ev.after == {"setpoints.level": 12.5}


def test_only_what_changed_is_recorded_for_each_op(csth) -> None:
    sup = Supervisor(*csth)
    u_before = sup.status()["manual_outputs"]["steam_valve"]
    _, ev = _op(sup, {"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 11.0}})
    assert ev.before == {"mode": "auto", "manual_outputs.steam_valve": u_before}
    assert ev.after == {"mode": "manual", "manual_outputs.steam_valve": 11.0}
    _, ev = _op(sup, {"op": "set_ftcs", "enabled": False}, role="engineer", requester=None)
    assert (ev.role, ev.requester, ev.before, ev.after) == ("engineer", None, {"ftcs": True}, {"ftcs": False})
    _, ev = _op(sup, {"op": "set_setpoint", "signal": "level", "value": sup.status()["setpoints"]["level"]})
    assert ev.before == {} and ev.after == {}  # applied, but it changed nothing


def test_a_rejected_request_records_the_values_it_names_and_no_after(csth) -> None:
    sup = Supervisor(*csth)
    _op(sup, {"op": "set_setpoint", "signal": "level", "value": 12.0})
    status = sup.status()
    reply, ev = _op(sup, {"op": "set_setpoint", "signal": "level", "value": 1000.0})
    assert not reply["accepted"] and isinstance(ev, OpRejected)
    # Every entry that names the signal (its setpoint, and its limits and CV state), nothing else.
    assert ev.before["setpoints.level"] == status["setpoints"]["level"]
    assert all(".level." in f".{path}." for path in ev.before), ev.before
    assert ev.after is None
    assert sup.status() == status
    _, ev = _op(sup, {"op": "reset_compensation", "location": "sensor:bogus"}, role="engineer")
    assert ev.before == {f"compensation.{loc}": v for loc, v in status["compensation"].items()}


def test_a_request_refused_before_it_was_read_has_no_values(csth) -> None:
    sup = Supervisor(*csth)
    reply, ev = _op(sup, {"op": "set_ftcs", "enabled": False}, role="operator")  # needs the engineer role
    assert not reply["accepted"] and "engineer" in reply["reason"]
    assert (ev.role, ev.requester, ev.before, ev.after) == ("operator", "7a3f", None, None)


def test_changes_and_named_on_views_of_other_ops() -> None:
    """The generic rule on status fields other branches add (limits, cv_enabled, alarms)."""
    before = audit.flatten({"limits": {"level": {"low": 3.0, "high": 20.0}}, "cv_enabled": {"level": True},
                            "alarms": [{"alarm": "a1", "state": "active_unacknowledged"}], "mode": "auto"})
    after = audit.flatten({"limits": {"level": {"low": 4.0, "high": 20.0}}, "cv_enabled": {"level": True},
                           "alarms": [{"alarm": "a1", "state": "active_acknowledged"}], "mode": "auto"})
    assert audit.changes(before, after) == ({"limits.level.low": 3.0, "alarms.a1.state": "active_unacknowledged"},
                                            {"limits.level.low": 4.0, "alarms.a1.state": "active_acknowledged"})
    assert audit.named(before, {"op": "set_cv", "signal": "level", "enabled": False}) == {
        "limits.level.low": 3.0, "limits.level.high": 20.0, "cv_enabled.level": True}
    assert set(audit.named(before, {"op": "ack_alarm", "alarm": "a1"})) == {"alarms.a1.state"}
    assert audit.changes({"a": 1}, {"b": 2}) == ({"a": 1, "b": None}, {"a": None, "b": 2})


def test_a_request_refused_because_the_scan_holds_the_lock_is_still_audited(tmp_path) -> None:
    """The scan lock not taken in time: refused, nothing changed, and the refusal in the event log
    with its role, requester and reason (the writer needs no scan lock)."""
    d = daemon_without_bus(tmp_path)
    d.LOCK_WAIT_S = 0.01
    try:
        status = d.sup.status()
        with d.lock:  # a scan in flight that does not end
            reply = json.loads(d._on_ops(b'{"op": "set_setpoint", "signal": "level", "value": 12.5}',
                                         "engineer", "7a3f"))
        assert (reply["accepted"], reply["reason"]) == (False, "the scan is stuck; nothing changed")
        assert d.sup.status() == status
    finally:
        d.writer.close()
    [rec] = read_all(tmp_path)
    assert (rec["kind"], rec["role"], rec["requester"], rec["reason"]) == (
        "op_rejected", "engineer", "7a3f", "the scan is stuck; nothing changed")
    assert '"set_setpoint"' in rec["request"] and rec["before"] is None


def test_a_list_of_records_is_compared_record_by_record() -> None:
    two = [{"alarm": "a1", "state": "normal", "priority": 1}, {"alarm": "a2", "state": "normal", "priority": 2}]
    assert audit.flatten({"alarms": two}) == {"alarms.a1.state": "normal", "alarms.a1.priority": 1,
                                              "alarms.a2.state": "normal", "alarms.a2.priority": 2}
    # A record gone or new shows as null on the other side; `id` or `name` key a list too.
    assert audit.changes(audit.flatten({"alarms": two[:1]}), audit.flatten({"alarms": two[1:]}))[1] == {
        "alarms.a1.state": None, "alarms.a1.priority": None, "alarms.a2.state": "normal", "alarms.a2.priority": 2}
    assert audit.flatten({"tasks": [{"id": 3, "x": 1}]}) == {"tasks.3.x": 1}
    # Anything else stays one entry: scalars, records without a unique key, an empty list.
    for value in ([1.0, 2.0], [{"alarm": "a1"}, {"alarm": "a1"}], [{"state": "x"}], [{"alarm": True}], []):
        assert audit.flatten({"alarms": value}) == {"alarms": value}


def test_shelving_one_alarm_records_that_alarm_only(csth) -> None:
    sup = Supervisor(*csth)
    alarms = sup.status()["alarms"]
    assert len(alarms) > 10
    target = alarms[3]["alarm"]
    reply, ev = _op(sup, {"op": "shelve_alarm", "alarm": target, "duration_s": 60.0, "reason": "valve in maintenance"})
    assert reply["accepted"] and isinstance(ev, OpApplied)
    [after] = [a for a in sup.status()["alarms"] if a["alarm"] == target]
    changed = {k for k in after if after[k] != alarms[3][k]}
    assert changed == {"shelved_until_s", "shelve_reason"}
    assert ev.before == {f"alarms.{target}.{k}": alarms[3][k] for k in changed}
    assert ev.after == {f"alarms.{target}.{k}": after[k] for k in changed}
    reply, ev = _op(sup, {"op": "ack_alarm", "alarm": target})  # nothing to acknowledge: its entries only
    assert not reply["accepted"] and set(ev.before) == {f"alarms.{target}.{k}" for k in alarms[3] if k != "alarm"}
