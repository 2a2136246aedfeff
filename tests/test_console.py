"""`apc ctl` against a fake service: the request JSON of every action exactly as the shared contract
names it, the key of each role, and the exit code of each outcome (applied, rejected, not durable,
no reply with and without the service's liveliness token, usage errors). One test goes over Zenoh
on loopback to a fake queryable that records what arrived; the real service behind the secured
router is tests/test_console_hil.py."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from apc_common.bus import Bus, Reach
from apc_common.wire import Keys
from apc_common.zenoh_settings import ZenohSettings
from service import cli
from service.commands import ctl
from service.scan.requests import OpRequest, parse_op

KEYS = Keys("csth")


def _args(*argv: str):
    return cli.build_parser("ctl").parse_args(["ctl", *argv])


# The wire names of docs/messages.md and the brief's shared contract (limits, alarms branches).
EXPECTED = [
    (["set-setpoint", "level", "12.5"], {"op": "set_setpoint", "signal": "level", "value": 12.5}),
    (["mode", "auto"], {"op": "set_mode", "mode": "auto"}),
    (["mode", "manual", "--output", "steam_valve=11.5", "--output", "level_setpoint=12"],
     {"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 11.5, "level_setpoint": 12.0}}),
    (["ftcs", "on"], {"op": "set_ftcs", "enabled": True}),
    (["ftcs", "off"], {"op": "set_ftcs", "enabled": False}),
    (["reset-compensation", "sensor:temperature"], {"op": "reset_compensation", "location": "sensor:temperature"}),
    (["limits", "level", "--low", "3", "--high", "20.5"],
     {"op": "set_limits", "variable": "level", "low": 3.0, "high": 20.5}),
    (["cv", "temperature", "disable"], {"op": "set_cv", "signal": "temperature", "enabled": False}),
    (["cv", "temperature", "enable"], {"op": "set_cv", "signal": "temperature", "enabled": True}),
    (["mv", "steam_valve", "out"], {"op": "set_mv", "signal": "steam_valve", "in_service": False}),
    (["mv", "steam_valve", "in"], {"op": "set_mv", "signal": "steam_valve", "in_service": True}),
    (["alarms", "ack", "fault_isolated"], {"op": "ack_alarm", "alarm": "fault_isolated"}),
    (["alarms", "shelve", "fault_isolated", "--for", "600", "--reason", "valve in maintenance"],
     {"op": "shelve_alarm", "alarm": "fault_isolated", "duration_s": 600.0, "reason": "valve in maintenance"}),
    (["alarms", "unshelve", "fault_isolated"], {"op": "unshelve_alarm", "alarm": "fault_isolated"}),
]


@pytest.mark.parametrize(("argv", "request_json"), EXPECTED, ids=[" ".join(a) for a, _ in EXPECTED])
def test_each_action_builds_the_contract_request(argv: list[str], request_json: dict) -> None:
    request = ctl.request_of(_args(*argv))
    assert json.dumps(request) == json.dumps(request_json)  # field names, types and order
    if request_json["op"] in ("set_setpoint", "set_mode", "set_ftcs", "reset_compensation"):
        OpRequest.validate_json(json.dumps(request))  # the service's strict parser takes it


@pytest.mark.parametrize("argv", [
    ["mode", "auto", "--output", "steam_valve=11"], ["alarms", "shelve", "x", "--for", "60"],
    ["alarms", "ack"], ["alarms", "list", "x"], ["alarms", "ack", "x", "--reason", "r"],
])
def test_arguments_that_make_no_request_are_usage_errors(argv: list[str], capsys) -> None:
    assert cli.main(["ctl", *argv, "--connect", "tcp/127.0.0.1:1", "--no-multicast"]) == ctl.EXIT_USAGE
    assert "apc ctl:" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["set-setpoint", "level", "nan"], ["mode", "manual", "--output", "steam_valve"],
                                  ["ftcs", "maybe"], ["status", "--role", "viewer"],
                                  ["status", "--timeout", "0"], ["events", "--for", "-3"], ["events", "--for", "0"],
                                  ["events", "--for", "inf"]])
def test_arguments_that_do_not_parse_exit_2(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main(["ctl", *argv])
    assert exit_.value.code == ctl.EXIT_USAGE


@pytest.mark.parametrize("before, after", [
    (["--id", "p1", "--role", "engineer", "--json", "--connect", "tcp/127.0.0.1:1"], []),
    ([], ["--id", "p1", "--role", "engineer", "--json", "--connect", "tcp/127.0.0.1:1"]),
    (["--id", "p0", "--role", "operator"], ["--id", "p1", "--role", "engineer", "--json",
                                            "--connect", "tcp/127.0.0.1:1"]),  # after the action wins
])
def test_common_options_go_before_or_after_the_action(before: list[str], after: list[str]) -> None:
    args = _args(*before, "ftcs", "off", *after)
    assert (args.plant_id, args.role, args.json, args.connect, args.timeout) == (
        "p1", "engineer", True, ["tcp/127.0.0.1:1"], 3.0)
    plain = _args("ftcs", "off")
    assert (plain.plant_id, plain.role, plain.json, plain.connect) == (None, "operator", False, [])


def test_an_unreadable_config_exits_2(tmp_path: Path, capsys) -> None:
    assert cli.main(["ctl", "status", "--config", str(tmp_path / "missing.toml")]) == ctl.EXIT_USAGE
    assert "missing.toml" in capsys.readouterr().err


class FakeLink:
    """A service that answers with `replies` (none: silent) and whose token is or is not alive."""

    def __init__(self, replies: list[dict], alive: bool, reached: bool = True) -> None:
        self.replies, self.alive, self.reached = replies, alive, reached
        self.sent: list[tuple[str, bytes, bool]] = []

    def reach(self) -> Reach:
        return Reach(["1f2e"] if self.reached else [], ["tcp/127.0.0.1:7447"])

    def query(self, key: str, payload: bytes = b"", timeout: float = 2.0, *, identify: bool = False) -> list[bytes]:
        self.sent.append((key, payload, identify))
        return [json.dumps(r).encode() for r in self.replies]

    def wait_for_token(self, key: str, timeout: float) -> bool:
        assert key == KEYS.apc_alive
        return self.alive

    def on_payload(self, key: str, callback: Callable[[bytes], None]) -> None:
        assert key == KEYS.events
        for rec in self.replies:  # published as soon as the subscription is declared
            callback(json.dumps(rec).encode())


OUTCOMES = [
    ([{"accepted": True, "reason": "setpoint level = 12.5", "durable": True}], True, ctl.EXIT_APPLIED, "applied"),
    ([{"accepted": True, "reason": "setpoint level = 12.5", "durable": False}], True, ctl.EXIT_NOT_DURABLE,
     "not confirmed on disk"),
    ([{"accepted": False, "reason": "value: 99 outside [3.6, 21.0]", "durable": True}], True, ctl.EXIT_REJECTED,
     "rejected: value: 99"),
    ([], False, ctl.EXIT_ABSENT, "reached at tcp/127.0.0.1:7447, but the service is not running there"),
    ([], True, ctl.EXIT_NO_ANSWER, "may not send on apc/csth/ops/engineer"),
    # A standby answering beside the primary: applied by one is applied.
    ([{"accepted": False, "reason": "standby", "durable": True},
      {"accepted": True, "reason": "setpoint level = 12.5", "durable": True}], True, ctl.EXIT_APPLIED, "applied"),
    # A pair's primary whose standby did not acknowledge: in force, but not safe from its death.
    ([{"accepted": True, "reason": "setpoint level = 12.5", "durable": True, "replicated": False}], True,
     ctl.EXIT_NOT_DURABLE, "the standby did not acknowledge it"),
    ([{"accepted": True, "reason": "setpoint level = 12.5", "durable": True, "replicated": True}], True,
     ctl.EXIT_APPLIED, "applied"),
]


@pytest.mark.parametrize(("replies", "alive", "code", "says"), OUTCOMES,
                         ids=["applied", "not-durable", "rejected", "absent", "no-answer", "two-replies",
                              "not-replicated", "replicated"])
def test_exit_code_and_message_of_each_outcome(replies, alive, code, says, capsys) -> None:
    link = FakeLink(replies, alive)
    assert ctl.execute(_args("set-setpoint", "level", "12.5", "--role", "engineer"), link, KEYS) == code
    out = capsys.readouterr()
    assert says in out.out + out.err
    assert link.sent == [("apc/csth/ops/engineer", b'{"op": "set_setpoint", "signal": "level", "value": 12.5}',
                          True)]


def test_no_router_reached_is_its_own_exit_code_and_says_where(capsys) -> None:
    """Issue 25: against a wrong endpoint the console said the service was not running (3)."""
    link = FakeLink([], alive=False, reached=False)
    assert ctl.execute(_args("status"), link, KEYS) == ctl.EXIT_NO_ROUTER == 6
    assert "no Zenoh router or peer reachable at tcp/127.0.0.1:7447" in capsys.readouterr().err
    assert ctl.execute(_args("events", "--for", "0.1"), link, KEYS) == ctl.EXIT_NO_ROUTER
    # The codes that were there keep their numbers (docs/console.md).
    assert (ctl.EXIT_APPLIED, ctl.EXIT_REJECTED, ctl.EXIT_USAGE, ctl.EXIT_ABSENT, ctl.EXIT_NOT_DURABLE,
            ctl.EXIT_NO_ANSWER) == (0, 1, 2, 3, 4, 5)


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_over_zenoh_a_wrong_endpoint_and_a_router_without_the_service_are_told_apart(mode, free_port, capsys):
    """Real sessions on loopback: nothing listens at the endpoint (6, a peer session opens anyway, a
    client's does not), a router listens but no service is behind it (3), something that is not a Zenoh
    router listens (2: the session cannot open, as with wrong credentials)."""
    import socket

    nowhere = f"tcp/127.0.0.1:{free_port()}"
    argv = ["--mode", mode, "--no-multicast", "--timeout", "0.5"]
    assert ctl.run(_args("status", *argv, "--connect", nowhere)) == ctl.EXIT_NO_ROUTER
    assert f"no Zenoh router or peer reachable at {nowhere}" in capsys.readouterr().err
    router = f"tcp/127.0.0.1:{free_port()}"
    with Bus(ZenohSettings(mode="router", listen=[router], multicast_scouting=False)):
        assert ctl.run(_args("status", *argv, "--connect", router)) == ctl.EXIT_ABSENT
    assert f"reached at {router}, but the service is not running there" in capsys.readouterr().err
    with socket.create_server(("127.0.0.1", 0)) as plain:
        other = f"tcp/127.0.0.1:{plain.getsockname()[1]}"
        if mode == "client":
            assert ctl.run(_args("status", *argv, "--connect", other)) == ctl.EXIT_USAGE
            assert "cannot open the zenoh session" in capsys.readouterr().err


class PairLink(FakeLink):
    """A pair: the primary answers apc/<id>/status, the standby apc/<id>/standby/status."""

    def __init__(self, primary: dict, standby: dict) -> None:
        super().__init__([], alive=True)
        self.by_key = {KEYS.status: [primary], KEYS.standby_status: [standby]}

    def query(self, key: str, payload: bytes = b"", timeout: float = 2.0, *, identify: bool = False) -> list[bytes]:
        self.sent.append((key, payload, identify))
        return [json.dumps(r).encode() for r in self.by_key.get(key, [])]


def test_status_of_a_pair_shows_both_instances(capsys) -> None:
    primary = {"plant_id": "csth", "mode": "auto", "redundancy": {"role": "primary", "epoch": 3, "instance": "a"}}
    standby = {"plant_id": "csth", "mode": "auto", "redundancy": {"role": "standby", "epoch": 2, "instance": "b",
                                                                  "in_sync": False, "last_refusal": "ftcs differs"}}
    assert ctl.execute(_args("status"), PairLink(primary, standby), KEYS) == ctl.EXIT_APPLIED
    out = capsys.readouterr().out
    assert "primary (epoch 3, a)" in out and "standby b: standby (epoch 2), in sync no" in out
    assert "refuses replicas: ftcs differs" in out
    assert ctl.execute(_args("status", "--json"), PairLink(primary, standby), KEYS) == ctl.EXIT_APPLIED
    assert json.loads(capsys.readouterr().out) == primary | {"standby": [standby]}


def test_the_role_picks_the_key_and_an_underprivileged_request_is_still_sent(capsys) -> None:
    link = FakeLink([{"accepted": False, "reason": "not permitted: set_ftcs needs the engineer role",
                      "durable": True}], alive=True)
    assert ctl.execute(_args("ftcs", "off"), link, KEYS) == ctl.EXIT_REJECTED
    assert link.sent[0][0] == "apc/csth/ops/operator"
    assert "needs the engineer role (--role engineer)" in capsys.readouterr().err  # said before sending


def test_status_table_json_and_alarms(capsys) -> None:
    status = {"plant_id": "csth", "mode": "auto", "ftcs": True, "plant_time_s": 42.0, "scans": 43,
              "setpoints": {"level": 12.5}, "last_command": {"steam_valve": 11.8},
              "manual_outputs": {"steam_valve": 11.0}, "compensation": {"sensor:level": 0.4},
              "compensation_interval_95": {"sensor:level": [0.3, 0.5]},
              "limits": {"level": {"low": 3.0, "high": 20.0, "target_low": 3.0, "target_high": 20.0}},
              "cv_enabled": {"level": False}, "mv_in_service": {"steam_valve": True},
              "alarms": [{"alarm": "fault_isolated", "priority": 1, "state": "active_unacknowledged",
                          "shelved_until_s": None, "shelve_reason": None, "text": "sensor bias", "since_s": 40.0}]}
    assert ctl.execute(_args("status", "--json"), FakeLink([status], True), KEYS) == ctl.EXIT_APPLIED
    assert json.loads(capsys.readouterr().out) == status
    assert ctl.execute(_args("status"), FakeLink([status], True), KEYS) == ctl.EXIT_APPLIED
    table = capsys.readouterr().out
    assert "mode auto" in table and "1 not normal of 1" in table
    assert [line.split() for line in table.splitlines() if line.startswith("level ")] == [
        ["level", "12.5", "3", "20", "no"]]
    # Limits ramping to a target show both: in force → target.
    status["limits"] |= {"steam_valve": {"low": 4.5, "high": 20.0, "target_low": 6.0, "target_high": 20.0}}
    assert ctl.execute(_args("status"), FakeLink([status], True), KEYS) == ctl.EXIT_APPLIED
    assert [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("steam_valve ")] == [
        ["steam_valve", "11.8", "11", "4.5", "→", "6", "20", "yes"]]
    assert ctl.execute(_args("alarms", "list"), FakeLink([status], True), KEYS) == ctl.EXIT_APPLIED
    assert "active_unacknowledged" in capsys.readouterr().out
    del status["alarms"]
    assert ctl.execute(_args("alarms", "list"), FakeLink([status], True), KEYS) == ctl.EXIT_REJECTED
    assert ctl.execute(_args("status"), FakeLink([], False), KEYS) == ctl.EXIT_ABSENT


def test_an_event_line_and_an_unknown_kind() -> None:
    line = ctl.format_event({"id": 7, "kind": "mode_changed", "level": "INFO", "t_s": 12.0, "scan": 3,
                             "operator_visible": True, "previous": "auto", "mode": "manual"})
    assert line == "#7  t=12  INFO  mode_changed: previous=auto, mode=manual"
    line = ctl.format_event({"id": 8, "kind": "alarm_changed", "level": "WARN", "t_s": 13.0, "scan": 4,
                             "alarm": "a1", "state": "active_acknowledged"})
    assert line == "#8  t=13  WARN  alarm_changed: alarm=a1, state=active_acknowledged"


@pytest.mark.hil
def test_over_zenoh_a_fake_queryable_gets_the_request_and_the_requester(free_port, zenoh_loopback, capsys) -> None:
    port = free_port()
    received: list[tuple[str, bytes, str | None]] = []
    with Bus(zenoh_loopback(listen=port)) as service:
        for role in ("operator", "engineer"):
            service.queryable(KEYS.ops_for(role), lambda payload, requester, role=role: (
                received.append((role, payload, requester)) or
                b'{"accepted": true, "reason": "recorded", "durable": true}'), with_requester=True)
        service.token(KEYS.apc_alive)
        flags = ["--connect", f"tcp/127.0.0.1:{port}", "--no-multicast"]
        assert cli.main(["ctl", "limits", "level", "--low", "3", "--high", "20", *flags]) == ctl.EXIT_APPLIED
        assert cli.main(["ctl", "alarms", "ack", "a1", "--role", "engineer", *flags]) == ctl.EXIT_APPLIED
        with Bus(zenoh_loopback(connect=[port])) as console:
            assert ctl.execute(_args("mv", "steam_valve", "out"), console, KEYS) == ctl.EXIT_APPLIED
            console_zid = console.zid
        assert cli.main(["ctl", "status", "--timeout", "0.5", *flags]) == ctl.EXIT_NO_ANSWER  # no status queryable
    assert [(r, json.loads(p)) for r, p, _ in received] == [
        ("operator", {"op": "set_limits", "variable": "level", "low": 3.0, "high": 20.0}),
        ("engineer", {"op": "ack_alarm", "alarm": "a1"}),
        ("operator", {"op": "set_mv", "signal": "steam_valve", "in_service": False})]
    assert received[2][2] == console_zid and received[0][2] not in (None, console_zid)
    assert "applied: recorded" in capsys.readouterr().out


def test_events_prints_what_was_published_while_it_listened(capsys) -> None:
    records = [{"id": 7, "kind": "mode_changed", "level": "INFO", "t_s": 12.0, "scan": 3, "operator_visible": True,
                "previous": "auto", "mode": "manual"},
               {"id": 8, "kind": "fallback_left", "level": "INFO", "t_s": 13.0, "scan": 4, "operator_visible": True,
                "healthy_scans": 5}]
    assert ctl.execute(_args("events", "--for", "0.01"), FakeLink(records, alive=True), KEYS) == ctl.EXIT_APPLIED
    assert capsys.readouterr().out.splitlines() == ["#7  t=12  INFO  mode_changed: previous=auto, mode=manual",
                                                    "#8  t=13  INFO  fallback_left: healthy_scans=5"]
    assert ctl.execute(_args("events", "--for", "0.01", "--json"), FakeLink(records, alive=True), KEYS) == 0
    assert [json.loads(line) for line in capsys.readouterr().out.splitlines()] == records
    # No service: exit 3 as every other action, at once (also with --follow).
    for argv in (("events", "--for", "0.01"), ("events", "--follow")):
        assert ctl.execute(_args(*argv), FakeLink(records, alive=False), KEYS) == ctl.EXIT_ABSENT
        out = capsys.readouterr()
        assert "not running" in out.err and out.out == ""


def test_the_console_uses_the_service_endpoints_but_not_its_identity(tmp_path: Path) -> None:
    from apc_common.zenoh_settings import ZenohSettings

    service = ZenohSettings(mode="peer", listen=["tcp/0.0.0.0:7447", "tcp/[::]:7448"], connect=["tcp/10.0.0.5:7447"],
                            multicast_scouting=False, config_file=tmp_path / "zenoh-service.json5",
                            user="apc-service", password="secret")
    mine = ctl.client_zenoh_settings(service, _args("status"))
    assert mine.model_dump(exclude_unset=True) == {  # a client of the endpoints it connects to (ctl.py says why)
        "connect": ["tcp/10.0.0.5:7447", "tcp/127.0.0.1:7447", "tcp/[::1]:7448"], "multicast_scouting": False,
        "mode": "client"}
    assert ctl.client_zenoh_settings(service, _args("status", "--mode", "peer")).mode == "peer"  # asked: as asked
    profile = tmp_path / "zenoh-operator.json5"
    mine = ctl.client_zenoh_settings(service, _args("status", "--zenoh-config", str(profile), "--connect", "tcp/r:1"))
    assert (mine.config_file, mine.connect, mine.user, mine.listen) == (profile, ["tcp/r:1"], None, [])


# Text from the wire that would forge a line or drive the terminal: a newline with a fake record
# after it, ESC sequences (erase line, colour), a bidirectional override, a zero-width space.
HOSTILE = 'x\n#41  t=12  INFO  op_applied: set_ftcs\x1b[2K\x1b[31m\u202e\u200b\r'


def _one_clean_line(text: str) -> None:
    assert "\n" not in text and "\r" not in text
    assert not [c for c in text if ord(c) < 0x20 or ord(c) == 0x7f or c in "\u202e\u200b"], text


def test_text_from_the_wire_is_printed_escaped_on_one_line(capsys) -> None:
    rejected = {"id": 40, "kind": "op_rejected", "level": "WARN", "t_s": 1.0, "scan": 1, "operator_visible": True,
                "reason": "malformed request", "request": HOSTILE, "role": "operator", "requester": None}
    unknown = {"id": 41, "kind": "new_kind", "level": "INFO\n", "t_s": 2.0, "scan": 2, "note": HOSTILE}
    assert ctl.execute(_args("events", "--for", "0.01"), FakeLink([rejected, unknown], alive=True), KEYS) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and [line.split()[0] for line in lines] == ["#40", "#41"]  # no forged record
    for line in lines:
        _one_clean_line(line)
    assert "x\\n#41  t=12  INFO  op_applied: set_ftcs\\x1b[2K\\x1b[31m\\u202e\\u200b\\r" in lines[0]

    status = {"plant_id": "csth\x1b]0;owned\x07", "mode": "auto", "setpoints": {HOSTILE: 1.0},
              "last_command": {"steam_valve": 11.8}, "refining": HOSTILE,
              "alarms": [{"alarm": "a1\n", "priority": 1, "state": "active_acknowledged", "since_s": 1.0,
                          "shelved_until_s": 9.0, "shelve_reason": HOSTILE, "text": "t\x1b[2J"}]}
    assert ctl.execute(_args("status"), FakeLink([status], True), KEYS) == 0
    table = capsys.readouterr().out
    assert ctl.execute(_args("alarms", "list"), FakeLink([status], True), KEYS) == 0
    alarms = capsys.readouterr().out
    assert len(alarms.splitlines()) == 2  # the header and the one alarm
    for line in (table + alarms).splitlines():
        _one_clean_line(line)
    assert "(shelved: x\\n#41" in alarms and "a1\\n" in alarms

    for accepted, code in ((True, ctl.EXIT_APPLIED), (False, ctl.EXIT_REJECTED)):
        link = FakeLink([{"accepted": accepted, "reason": HOSTILE, "durable": True}], alive=True)
        assert ctl.execute(_args("mode", "auto"), link, KEYS) == code
        out = capsys.readouterr()
        assert len((out.out + out.err).splitlines()) == 1
        _one_clean_line((out.out + out.err).rstrip("\n"))


@pytest.mark.parametrize(("reason", "says"), [
    ("ok\n#99  t=1  INFO  alarm_changed: watchdog normal", "control character U+000A at position 2"),
    ("valve\x1b[2K", "control character U+001B"), ("a\u2028b", "U+2028"),
    ("\u200b", "must have a visible character"), ("  \u200b\u2060 ", "must have a visible character"),
])
def test_a_shelve_reason_is_one_line_of_printable_text_with_a_visible_character(reason: str, says: str) -> None:
    parsed = parse_op(json.dumps({"op": "shelve_alarm", "alarm": "a1", "duration_s": 60, "reason": reason}).encode())
    assert parsed.request is None and "shelve_alarm.reason: " in parsed.error and says in parsed.error
    ok = parse_op(json.dumps({"op": "shelve_alarm", "alarm": "a1", "duration_s": 60,
                              "reason": "Ventil in Wartung, Auftrag #4711 \u2013 ok"}).encode())
    assert ok.request is not None and ok.request.reason.endswith("\u2013 ok")


def test_the_console_knows_the_built_in_plant_id_without_loading_the_configuration() -> None:
    """`apc ctl` without --config uses the built-in configuration's plant id, which it keeps itself so as
    not to import the configuration (and with it the numeric core) on every call."""
    from service.config import ServiceConfig

    assert ServiceConfig.builtin_csth().plant_id == ctl.BUILTIN_PLANT_ID
    code = ("import sys, service.cli as c; c.build_parser('ctl'); "
            "print(sorted(m for m in sys.modules if m.startswith(('scipy', 'service.core', 'service.config'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_status_says_when_no_plant_data_has_come_since_the_start(capsys) -> None:
    """Issue 25: mode auto, plant time 0 and no alarm for 865 scans with no plant. The status of a real
    supervisor that never had a sample, shown by `apc ctl status`, says so; one that had data does not."""
    from apc_common import model as model_io
    from service.config import ServiceConfig
    from service.scan.supervisor import Supervisor

    cfg = ServiceConfig.builtin_csth()
    sup = Supervisor(cfg, model_io.load(cfg.model))
    for _ in range(cfg.fallback.after_scans):
        sup.scan([b'{"plant_id": "other"}'])
    assert ctl.execute(_args("status"), FakeLink([sup.status()], True), KEYS) == ctl.EXIT_APPLIED
    lines = capsys.readouterr().out.splitlines()
    assert "mode auto" in lines[0] and lines[1].startswith(f"NO PLANT DATA: no valid sample since the start "
                                                           f"({cfg.fallback.after_scans} scans)")
    assert any("1 not normal" in line for line in lines)  # its alarm
    sup.scan([b'{"plant_id": "csth", "seq": 0, "t_s": 0, "values": {"level": 12.0, "temperature": 11.0}}'])
    assert ctl.execute(_args("status"), FakeLink([sup.status()], True), KEYS) == ctl.EXIT_APPLIED
    assert "NO PLANT DATA" not in capsys.readouterr().out
