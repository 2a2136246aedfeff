"""Reliability of the running service: what an accepted request and a kill -9 leave behind, and
what a measurement flood can and cannot push out of the inbox.

The kill tests run `apc serve` (and the CSTH emulator) as processes over Zenoh on loopback,
as the HIL tests do, and kill the service with SIGKILL at the worst moments: right after an
"accepted" reply, and in the middle of closed-loop control.
"""

from __future__ import annotations

import json
import signal
import time

import pytest
from test_service_hil import KEYS, Watcher, start_emulator, start_service, stop, zenoh_args

from apc_common.wire import Command, Measurement, decode, encode
from apc_common.zenoh_settings import ZenohSettings
from service.scan.intake import MeasurementInbox

GOOD = {"level": 12.0, "temperature": 11.0, "hot_water_flow": 7.0}  # hot_water_flow: measured


def test_a_junk_flood_never_evicts_the_valid_sample():
    """The inbox holds only admitted samples: 100,000 junk payloads (other plant, bad JSON,
    wrong schema, oversized) after one valid sample leave that sample in place and are counted."""
    inbox = MeasurementInbox("csth", maxlen=16)
    valid = encode(Measurement(plant_id="csth", seq=7, t_s=7.0, values=GOOD))
    inbox.push(valid)
    junk = [b'{"plant_id": "csth"', b'{"plant_id": "csth"}', valid.replace(b'"csth"', b'"other"'), b" " * 70_000]
    for i in range(100_000):
        inbox.push(junk[i % len(junk)])
    drained = inbox.drain()
    assert [m.seq for m in drained] == [7] and inbox.dropped == 0
    assert inbox.refused() == {"json": 25_000, "schema": 25_000, "not_this_plant": 25_000, "size": 25_000}


def test_oversized_and_malformed_requests_never_wait_for_the_scan_lock(tmp_path, free_port):
    """Refused while parsing, outside the lock: with the scan holding the lock (here: the test),
    a 9.5 MB request and a malformed one are still answered, and logged clipped."""
    import threading

    from service.config import ServiceConfig
    from service.runtime.eventlog import read_all
    from service.runtime.host import Daemon

    cfg = ServiceConfig.builtin_csth().model_copy(update={
        "state_dir": tmp_path,
        "zenoh": ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"], multicast_scouting=False),
    })
    daemon = Daemon(cfg, quiet=True)
    daemon._open()
    replies: list[dict] = []
    try:
        with daemon.lock:
            for payload in (b'{"op": "reset_compensation", "location": "' + b"x" * 9_500_000 + b'"}',
                            b'{"op": "set_ftcs", "enabled": "no"}'):
                answer = threading.Thread(target=lambda p=payload: replies.append(json.loads(daemon._on_ops(p))))
                answer.start()
                answer.join(timeout=10)
                assert not answer.is_alive(), "the request waited for the scan lock"
    finally:
        daemon.close()
    assert [r["accepted"] for r in replies] == [False, False] and all(r["durable"] for r in replies)
    logged = [e for e in read_all(tmp_path) if e["kind"] == "op_rejected"]
    assert len(logged) == 2 and all(len(json.dumps(e)) < 1000 for e in logged)


def test_the_status_is_served_off_the_scan_path(tmp_path, free_port):
    """Issue 25: a status query waited up to 1 s for the scan lock on one of Zenoh's callback threads. With
    the scan holding the lock the status is answered at once (no wait for the lock at all: a scan takes
    milliseconds, the wait was up to a second), and it shows a request accepted before."""
    import threading

    from service.config import ServiceConfig
    from service.runtime.host import Daemon

    cfg = ServiceConfig.builtin_csth().model_copy(update={
        "state_dir": tmp_path,
        "zenoh": ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"], multicast_scouting=False),
    })
    daemon = Daemon(cfg, quiet=True)
    daemon._open()
    try:
        assert json.loads(daemon._on_ops(b'{"op": "set_setpoint", "signal": "level", "value": 12.5}'))["accepted"]
        replies: list[dict] = []
        with daemon.lock:  # a scan in progress
            answer = threading.Thread(target=lambda: replies.append(json.loads(daemon._on_status(b""))))
            answer.start()
            answer.join(timeout=0.5 * daemon.LOCK_WAIT_S)
            assert not answer.is_alive(), "the status waited for the scan lock"
        assert replies[0]["setpoints"]["level"] == 12.5
    finally:
        daemon.close()


@pytest.mark.hil
def test_an_accepted_setpoint_survives_kill9_right_after_the_reply(free_port, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state = tmp_path / "state"
    watch = Watcher(ZenohSettings(connect=[endpoint], multicast_scouting=False))
    service = start_service(state, zenoh_args("listen", endpoint))
    try:
        for value in (12.5, 11.5, 12.25, 11.75, 12.1):
            watch.status(timeout=20)  # up (and restored after the first kill)
            reply = watch.op({"op": "set_setpoint", "signal": "level", "value": value})
            assert reply["accepted"] is True, reply
            service.send_signal(signal.SIGKILL)  # no grace: what the reply promised must be on disk
            service.wait(timeout=10)
            service = start_service(state, zenoh_args("listen", endpoint))
            status = watch.status(timeout=20)
            assert status["restored"] is True and status["setpoints"]["level"] == value, status
            assert reply["durable"] is True  # and the reply said so
    finally:
        stop(service)
        watch.close()


@pytest.mark.hil
def test_restart_after_kill9_resumes_from_the_last_command(free_port, tmp_path):
    """Bumpless restart: the restarted service's first command is one of the last two it
    published before the kill (the state goes out every scan; before, it could be 60 scans
    old: a 2.34 mA step on the steam valve against a normal p99 move of 0.46 mA)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state = tmp_path / "state"
    service = start_service(state, zenoh_args("listen", endpoint))
    time.sleep(1.5)
    watch = Watcher(ZenohSettings(connect=[endpoint], multicast_scouting=False))
    commands = watch.bus.subscribe(KEYS.cmd, maxlen=100_000)
    emulator = start_emulator("csth-steam-valve-bias-3ma.toml", zenoh_args("connect", endpoint))
    try:
        for kill_at in (200, 420):  # plant seconds: before and after the fault's accommodation
            watch.wait_plant_time(kill_at, 60)
            service.send_signal(signal.SIGKILL)
            service.wait(timeout=10)
            time.sleep(0.3)  # commands in flight have arrived
            before = [decode(Command, p).values for p in commands.drain()]
            assert len(before) >= 3
            service = start_service(state, zenoh_args("listen", endpoint))
            first = commands.get(timeout=30)
            assert first is not None, "no command after the restart"
            assert decode(Command, first).values in before[-2:], (decode(Command, first).values, before[-3:])
            commands.drain()
    finally:
        stop(emulator)
        stop(service)
        watch.close()
    restarts = [json.loads(line) for line in (state / "events.jsonl").read_text().splitlines()
                if '"restarted"' in line]
    assert len(restarts) == 2
