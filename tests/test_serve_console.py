"""`apc serve`'s console while it runs (issue 25: it printed nothing, not even an isolation): one line per
isolation, mode change and alarm transition, from the event log's records; `--quiet` silences it."""

from __future__ import annotations

import json

import pytest

from apc_common.zenoh_settings import ZenohSettings
from service.config import ServiceConfig
from service.core.ftcs import Location
from service.core.ftcs.events import FaultIsolated, FdtAlarm
from service.runtime.console import console_line
from service.runtime.host import Daemon
from service.scan.events import AlarmChanged, FallbackEntered, ModeChanged, OpApplied, record


def test_a_line_for_each_kind_an_operator_must_not_miss_and_none_for_the_rest() -> None:
    isolated = FaultIsolated(t_s=500.0, scan=500, location=Location(type="sensor", signal="temperature"),
                             magnitude=0.41389, glr={"sensor:temperature": 99.0}, occurred_s=400.0,
                             confirmed_s=500.0, interval_95=(0.3582, 0.4696))
    alarm = AlarmChanged(t_s=500.0, scan=500, alarm="fallback", priority=1, previous="normal",
                         state="active_unacknowledged", reason="fallback: measurements missing\x1b[2J")
    lines = {ev.kind: console_line("csth", record(ev) | {"id": 7}) for ev in (
        isolated, alarm, ModeChanged(t_s=1.0, scan=1, previous="auto", mode="manual"),
        FallbackEntered(t_s=2.0, scan=3, reason="measurements missing or invalid for 3 scans", action="hold"),
        FdtAlarm(t_s=3.0, scan=3, epsilon=9.0, threshold=5.0), OpApplied(t_s=3.0, scan=3, request={"op": "x"}))}
    assert lines == {
        "fault_isolated": "apc serve csth: #7 t=500 s WARN fault isolated at sensor:temperature: 0.4139 "
                          "(95 % 0.3582 … 0.4696), onset 400 s, confirmed 500 s",
        "alarm_changed": "apc serve csth: #7 t=500 s ERROR alarm fallback (priority 1) normal → "
                         "active_unacknowledged: fallback: measurements missing\\x1b[2J",  # nothing raw from outside
        "mode_changed": "apc serve csth: #7 t=1 s INFO mode auto → manual",
        "fallback_entered": "apc serve csth: #7 t=2 s ERROR mode → fallback: measurements missing or invalid for "
                            "3 scans; hold",
        "fdt_alarm": None, "op_applied": None}


@pytest.mark.parametrize("quiet", [False, True])
def test_the_service_prints_them_once_on_disk_unless_quiet(quiet: bool, tmp_path, free_port, capsys) -> None:
    cfg = ServiceConfig.builtin_csth().model_copy(update={
        "state_dir": tmp_path, "zenoh": ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"],
                                                      multicast_scouting=False)})
    daemon = Daemon(cfg, quiet=quiet)
    daemon._open()
    try:
        reply = json.loads(daemon._on_ops(b'{"op": "set_mode", "mode": "manual"}'))  # answered once on disk
    finally:
        daemon.close()
    assert reply["accepted"] and reply["durable"]
    out = capsys.readouterr().out.splitlines()
    mode_lines = [line for line in out if "mode auto → manual" in line]
    assert mode_lines == ([] if quiet else ["apc serve csth: #2 t=0 s INFO mode auto → manual"])
