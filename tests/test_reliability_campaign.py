"""The reliability campaign: `apc serve` with the CSTH emulator as processes over Zenoh, attacked.

Marked slow (not in `make test`). Parts: fuzzing of measurements and of operator requests, a
junk flood, random kill -9 of the service (some right after an event, some right after an
accepted request), and loss of the plant and of the router. Each part asserts the goals of
issue 13 and prints its figures as one `campaign:` JSON line; docs/reliability.md reports them.

Size: APC_CAMPAIGN_SIZE (default 1.0) scales the message counts, the flood's duration and the
number of kill cycles; at 1.0: 2,000 forged measurements, 2,000 requests, a 10 s flood and 20
kill cycles (the full campaign of the issue is about 5 ×).

    APC_CAMPAIGN_SIZE=1 python -m pytest -q -s -m slow tests/test_reliability_campaign.py
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_service_hil import KEYS, Watcher, start_emulator, start_service, stop, zenoh_args

from apc_common.bus import Bus
from apc_common.wire import Command, Measurement, decode
from apc_common.zenoh_settings import ZenohSettings
from service.runtime.eventlog import read_all

pytestmark = [pytest.mark.slow, pytest.mark.hil]

SIZE = float(os.environ.get("APC_CAMPAIGN_SIZE", "1.0"))
U_LOW, U_HIGH = 4.0, 20.0  # the CSTH's command limits (mA)
SCENARIO = "csth-temperature-bias.toml"


def report(part: str, **figures: object) -> None:
    print("campaign: " + json.dumps({"part": part, "size": SIZE, **figures}), flush=True)


def commands_ok(payloads: list[bytes]) -> tuple[int, list[dict[str, float]]]:
    """(number of bad commands: non-finite or outside [4, 20] mA, all commands decoded)."""
    cmds = [decode(Command, p).values for p in payloads]
    bad = sum(not all(math.isfinite(v) and U_LOW <= v <= U_HIGH for v in c.values()) for c in cmds)
    return bad, cmds


def p99_move(cmds: list[dict[str, float]], name: str = "steam_valve") -> float:
    return float(np.percentile(np.abs(np.diff([c[name] for c in cmds])), 99))


def events_of(state: Path, kind: str) -> list[dict]:
    return [e for e in read_all(state) if e["kind"] == kind]


class Loop:
    """Service + emulator peer to peer on loopback (or, `via_router`, both clients of a router at
    `endpoint`), and the test's own session."""

    def __init__(self, tmp_path: Path, endpoint: str, scenario: str = SCENARIO,
                 duration_s: float | None = None, scale: float = 25.0, via_router: bool = False) -> None:
        self.state, self.endpoint, self.scenario, self.scale = tmp_path / "state", endpoint, scenario, scale
        side = "client" if via_router else "listen"
        self.service = start_service(self.state, zenoh_args(side, endpoint), scale=scale)
        time.sleep(1.5)
        self.watch = Watcher(ZenohSettings(mode="client" if via_router else "peer", connect=[endpoint],
                                           multicast_scouting=False))
        self.cmds = self.watch.bus.subscribe(KEYS.cmd, maxlen=1_000_000)
        self.emulator = start_emulator(scenario, zenoh_args("client" if via_router else "connect", endpoint),
                                       duration_s, scale)

    def restart_service(self) -> None:
        self.service = start_service(self.state, zenoh_args("listen", self.endpoint), scale=self.scale)

    def close(self) -> None:
        stop(self.service)  # first: a plant that stops first is a plant loss (a fallback)
        stop(self.emulator)
        self.watch.close()


def forged_measurements(real: Measurement, rng: random.Random) -> bytes:
    """One adversarial measurement built from a real one."""
    d = json.loads(real.model_dump_json())
    kind = rng.randrange(14)
    if kind == 0:
        d["seq"] += rng.choice([10**9, 10**6, -1, 2, 3])
    elif kind == 1:
        d["t_s"] = rng.choice([1.7e308, 5e-324, 0.0, d["t_s"] + 1e6, d["t_s"] - 100])
    elif kind == 2:
        d["wall_time"] = d.get("wall_time", time.time()) + rng.choice([3600.0, -3600.0, 1e9])
    elif kind == 3:
        d["values"][rng.choice(list(d["values"]))] = rng.choice([0.0, 2.0, 22.0, 1e300, -5.0])
    elif kind == 4:
        d["values"].pop(rng.choice(list(d["values"])))
    elif kind == 5:
        d["plant_id"] = rng.choice(["other", "", "csth/../x", "c" * 65])
    elif kind == 6:
        d["values"]["level"] = rng.choice(["12", True, None, [12.0], {"v": 1}])
    elif kind == 7:
        d["seq"] = rng.choice(["5", 5.5, -3, True, 2**70])
    elif kind == 8:
        d["extra"] = "x" * rng.randrange(1, 1000)
    elif kind == 9:
        return json.dumps(d).encode().replace(b'"level": ', b'"level": NaN, "x": ')
    elif kind == 10:
        return rng.randbytes(rng.randrange(0, 300))
    elif kind == 11:
        return b"[" * 10_000
    elif kind == 12:
        return json.dumps(d).encode() + b" " * 70_000
    else:
        d["seq"] += 1  # a plausible forgery: in range, next seq (only authentication stops it)
    return json.dumps(d).encode()


def test_measurement_fuzzing(tmp_path, free_port):
    n = int(2000 * SIZE)
    loop = Loop(tmp_path, f"tcp/127.0.0.1:{free_port()}")
    rng = random.Random(13)
    try:
        loop.watch.wait_plant_time(60, 60)
        before = loop.watch.status()
        seq0 = loop.watch.truths[-1].seq
        sent = 0
        while sent < n:
            loop.watch.pump()  # (the watcher also sees its own forgeries: the truth says what is real)
            truth = loop.watch.truths[-1]
            real = Measurement(plant_id=truth.plant_id, seq=truth.seq, t_s=truth.t_s, wall_time=time.time(),
                               values={n: truth.outputs[n] for n in ("level", "temperature")})
            for _ in range(5):  # five forgeries per real sample, spread over the run
                loop.watch.meas_pub.put(forged_measurements(real, rng))
                sent += 1
            time.sleep(1.0 / 25)
        time.sleep(0.5)
        after = loop.watch.status()
        loop.watch.pump()
        published = loop.watch.truths[-1].seq - seq0
        alive = loop.service.poll() is None
    finally:
        loop.close()
    bad, cmds = commands_ok(loop.cmds.drain())
    fallbacks = len(events_of(loop.state, "fallback_entered"))
    scans = after["scans"] - before["scans"]
    late = after["late_samples"] - before["late_samples"]
    used = after["valid_samples"] - before["valid_samples"]
    report("meas-fuzz", forged=sent, scans=scans, scans_without_valid_sample=late, plant_samples=published,
           valid_samples_used=used, fallbacks=fallbacks, bad_commands=bad, commands=len(cmds),
           rejected=after["rejected"])
    assert alive and bad == 0 and fallbacks == 0
    assert published - 1 <= used <= published + 1  # every real sample taken, no forged one


def hostile_request(rng: random.Random) -> bytes:
    kind = rng.randrange(12)
    ops = [
        {"op": "set_setpoint", "signal": "level", "value": rng.choice([True, "11.5", "1e1", None, 1e308, -1])},
        {"op": "set_ftcs", "enabled": rng.choice(["no", 0, "off", 1, None])},
        {"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": rng.choice(["12", 99, -1, True])}},
        {"op": "set_mode", "mode": "manual", "outputs": {f"k{i}": 1.0 for i in range(rng.randrange(1, 3000))}},
        {"op": "set_setpoint", "signal": "s" * rng.randrange(65, 100_000), "value": 12.0},
        {"op": "reset_compensation", "location": "sensor:" + "x" * rng.randrange(1, 300)},
        {"op": rng.choice(["fly", "", None, 5]), "value": 1},
        {"op": "set_mode", "mode": rng.choice(["panic", "AUTO", 1])},
    ]
    if kind < len(ops):
        return json.dumps(ops[kind]).encode()
    if kind == 8:
        return rng.randbytes(rng.randrange(0, 500))
    if kind == 9:
        return b'{"op": "reset_compensation", "location": "' + b"x" * 9_500_000 + b'"}'
    if kind == 10:
        return b"[" * 50_000
    return json.dumps({"op": "set_setpoint", "signal": "temperature", "value": rng.uniform(-50, 50)}).encode()


def test_request_fuzzing(tmp_path, free_port):
    n = int(2000 * SIZE)
    loop = Loop(tmp_path, f"tcp/127.0.0.1:{free_port()}")
    rng = random.Random(14)
    accepted = 0
    try:
        loop.watch.wait_plant_time(30, 60)
        before = loop.watch.status()
        for _ in range(n):
            reply = loop.watch.op(hostile_request(rng))
            accepted += reply["accepted"]
            assert len(json.dumps(reply)) < 1000
        after = loop.watch.status()
        alive = loop.service.poll() is None
    finally:
        loop.close()
    bad, _ = commands_ok(loop.cmds.drain())
    log_bytes = sum(p.stat().st_size for p in loop.state.glob("events*.jsonl"))
    applied = events_of(loop.state, "op_applied")
    report("ops-fuzz", requests=n, accepted=accepted, overruns=after["overruns"] - before["overruns"],
           log_bytes=log_bytes, bad_commands=bad, mode=after["mode"], ftcs=after["ftcs"])
    assert alive and bad == 0 and after["mode"] == "auto" and after["ftcs"] is True
    assert len(applied) == accepted  # only in-range temperature setpoints can pass
    assert all(e["request"]["op"] == "set_setpoint" and e["request"]["signal"] == "temperature" for e in applied)
    assert log_bytes < 2000 * n  # nothing echoed unbounded


FLOOD = """
import sys, time, zenoh, json
conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [sys.argv[1]]},
                                           "scouting": {"multicast": {"enabled": False}}}))
s = zenoh.open(conf)
pub = s.declare_publisher(sys.argv[2])
start = time.monotonic()
end, rate = start + float(sys.argv[3]), float(sys.argv[4])
n = 0
junk = [b"x", b"{}", b'{"plant_id":"csth"}', b'{"plant_id":"other","seq":1,"t_s":1,"values":{}}']
while (now := time.monotonic()) < end:
    if rate and n > rate * (now - start):  # at `rate` messages/s; 0: as fast as it can
        time.sleep(0.0005)
        continue
    for j in junk:
        pub.put(j)
    n += len(junk)
print(n)
"""


@pytest.mark.parametrize("through", ["peers", "router"])
def test_junk_flood(tmp_path, free_port, through):
    """Peers: at time scale 10 (100 ms periods), as the issue's campaign: the flooder takes one of the
    two cores, and at ×25 the plant's own samples then often missed their scan (all were still
    used, caught up a scan later). Router (issue 25): the service and the emulator clients of a router at
    ×20, the flooder a peer of it; every sample, query and junk message shares the router's one link to
    the service. Before the QoS table, the cheap refusal and the small socket buffers the service fell
    back and answered 11 status queries in 10 s (the junk at 49 000 messages/s)."""
    duration = 10.0 * SIZE
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Bus(ZenohSettings(mode="router", listen=[endpoint], multicast_scouting=False)) \
        if through == "router" else None
    loop = Loop(tmp_path, endpoint, scale=20.0 if router else 10.0, via_router=router is not None)
    try:
        loop.watch.wait_plant_time(20, 60)
        before = loop.watch.status()
        loop.watch.pump()
        seq0 = loop.watch.truths[-1].seq
        rate = "49000" if router else "0"  # the rate through a router; as fast as it can peer to peer
        flood = subprocess.Popen([sys.executable, "-c", FLOOD, loop.endpoint, KEYS.meas, str(duration), rate],
                                 stdout=subprocess.PIPE, text=True)
        latencies = []
        while flood.poll() is None:
            t0 = time.monotonic()
            loop.watch.bus.query(KEYS.status, timeout=2.0)
            latencies.append(time.monotonic() - t0)
            time.sleep(0.05)
        flooded = int(flood.stdout.read().strip() or 0)
        after = loop.watch.status()
        loop.watch.pump()
        published = loop.watch.truths[-1].seq - seq0
    finally:
        loop.close()
        if router is not None:
            router.close()
    scans = after["scans"] - before["scans"]
    late = after["late_samples"] - before["late_samples"]
    fallbacks = len(events_of(loop.state, "fallback_entered"))
    lat_ms = np.array(latencies) * 1e3
    used = after["valid_samples"] - before["valid_samples"]
    report(f"flood through {through}", duration_s=duration, junk_messages=flooded, scans=scans,
           scans_without_valid_sample=late, plant_samples=published, valid_samples_used=used,
           fallbacks=fallbacks, status_p50_ms=round(float(np.median(lat_ms)), 1),
           status_p99_ms=round(float(np.percentile(lat_ms, 99)), 1), status_queries=len(lat_ms))
    # What the service guarantees whatever its CPU share: no sample evicted, none lost, no
    # fallback. How many scans saw their sample on time and how fast status answered depend on
    # the CPU the flood leaves (two cores, the flooder on one): figures, not assertions.
    assert fallbacks == 0 and used >= 0.95 * published


def test_random_kill9(tmp_path, free_port):
    cycles = max(2, int(20 * SIZE))
    loop = Loop(tmp_path, f"tcp/127.0.0.1:{free_port()}", "csth-sequential.toml", duration_s=100_000)
    rng = random.Random(15)
    bumps, moves, lost, setpoint = [], [], 0, None
    try:
        loop.watch.wait_plant_time(40, 60)
        for k in range(cycles):
            moment = ("after_request", "after_event", "random")[k % 3]
            if moment == "after_request":
                value = round(rng.uniform(11.0, 13.0), 3)
                reply = loop.watch.op({"op": "set_setpoint", "signal": "level", "value": value})
                if reply["accepted"]:
                    setpoint = value
            elif moment == "after_event":
                loop.watch.events.drain()
                deadline = time.monotonic() + 20
                while loop.watch.events.get(timeout=0.05) is None and time.monotonic() < deadline:
                    pass
            else:
                time.sleep(rng.uniform(0.0, 2.0))
            loop.service.send_signal(signal.SIGKILL)
            loop.service.wait(timeout=10)
            time.sleep(0.2)
            _, before = commands_ok(loop.cmds.drain())
            moves += list(np.abs(np.diff([c["steam_valve"] for c in before])))
            loop.restart_service()
            first = loop.cmds.get(timeout=30)
            assert first is not None
            assert len(before) >= 20, len(before)
            bumps.append(abs(decode(Command, first).values["steam_valve"] - before[-1]["steam_valve"]))
            status = loop.watch.status(timeout=20)
            if setpoint is not None and status["setpoints"]["level"] != setpoint:
                lost += 1
            deadline = time.monotonic() + 60
            while len(loop.cmds) < 30:  # 30 scans of the new service before the next kill
                assert time.monotonic() < deadline, "the restarted service stopped commanding"
                time.sleep(0.05)
    finally:
        loop.close()
    bad, _ = commands_ok(loop.cmds.drain())
    ids = [e["id"] for e in read_all(loop.state)]
    p99 = float(np.percentile(moves, 99))
    report("kill9", cycles=cycles, lost_accepted_requests=lost, duplicated_or_missing_ids=len(ids) - len(set(ids))
           + (ids != list(range(1, len(ids) + 1))), max_restart_bump_mA=round(max(bumps), 4),
           p99_move_mA=round(p99, 4), bad_commands=bad)
    assert lost == 0 and ids == list(range(1, len(ids) + 1)) and bad == 0
    assert max(bumps) <= p99


ROUTER = """
import sys, json, signal, zenoh
s = zenoh.open(zenoh.Config.from_json5(json.dumps({"mode": "router", "listen": {"endpoints": [sys.argv[1]]},
                                                   "scouting": {"multicast": {"enabled": False}}})))
print("up", flush=True)
signal.sigwait([signal.SIGTERM, signal.SIGINT])
"""


def test_plant_and_router_loss(tmp_path, free_port):
    router_ep = f"tcp/127.0.0.1:{free_port()}"

    def start_router() -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", ROUTER, router_ep], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "up"
        return proc

    router = start_router()
    state = tmp_path / "state"
    service = start_service(state, zenoh_args("client", router_ep))
    watch = Watcher(ZenohSettings(mode="client", connect=[router_ep], multicast_scouting=False))
    emulator = start_emulator(SCENARIO, zenoh_args("client", router_ep))
    figures: dict[str, object] = {}

    def wait_auto(what: str) -> None:
        deadline = time.monotonic() + 30
        while watch.status(timeout=20)["mode"] != "auto":
            assert time.monotonic() < deadline, f"no recovery after {what}"
            time.sleep(0.2)

    try:
        watch.wait_plant_time(60, 60)
        # Plant loss: fallback after 3 silent scans, the last command held; back once it returns.
        emulator.send_signal(signal.SIGKILL)
        emulator.wait(timeout=10)
        time.sleep(0.5)
        held = watch.status()["last_command"]
        time.sleep(0.5)
        later = watch.status()
        figures |= {"plant_loss_mode": later["mode"], "plant_loss_command_held": later["last_command"] == held}
        emulator = start_emulator(SCENARIO, zenoh_args("client", router_ep), duration_s=300)
        wait_auto("plant loss")
        # Router loss: every link gone for about 25 scans; the clients reconnect to the new router.
        router.send_signal(signal.SIGKILL)
        router.wait(timeout=10)
        time.sleep(1.0)
        router = start_router()
        wait_auto("router loss")
        figures["recovered"] = True
    finally:
        stop(service)  # first: a plant that stops first is a plant loss (a fallback)
        stop(emulator)
        watch.close()
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=10)
    entered = events_of(state, "fallback_entered")
    report("loss", fallbacks=len(entered), reasons=[e["reason"] for e in entered], **figures)
    assert figures["plant_loss_mode"] == "fallback" and figures["plant_loss_command_held"]
    assert len(entered) == 2 and all("for 3 scans" in e["reason"] for e in entered)


def test_retain_every_scan_cost(tmp_path):
    """What writing the retained state every scan costs (the writer thread does it, not the scan)."""
    from apc_common import model as model_io
    from service.config import ServiceConfig
    from service.runtime.retain import RetainedStore
    from service.scan.supervisor import Supervisor

    cfg = ServiceConfig.builtin_csth()
    sup = Supervisor(cfg, model_io.load(cfg.model))
    store = RetainedStore(tmp_path)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        state = sup.retained_state()
    build_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(n):
        store.save(state, durable=False)
    save_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(200):
        store.save(state, durable=True)
    fsync_us = (time.perf_counter() - t0) / 200 * 1e6
    report("retain-cost", build_state_us=round(build_us, 1), save_no_fsync_us=round(save_us, 1),
           save_fsync_us=round(fsync_us, 1), state_bytes=len(json.dumps(state)))
    assert build_us < 1000 and save_us < 5000

