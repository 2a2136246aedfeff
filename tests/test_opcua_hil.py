"""Hardware-in-the-loop over OPC UA: emulator (OPC UA server) → bridge → Zenoh → service → Zenoh →
bridge → OPC UA, all separate processes on loopback, accelerated.

Bridge files are the shipped docker/opcua/bridge.toml with the test's endpoint and loopback Zenoh.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest

from apc_common import model as model_io
from apc_common.bus import Bus
from apc_common.wire import Command, Keys, Measurement, StaleCommand, decode, encode
from apc_common.zenoh_settings import ZenohSettings
from plant_emulator.scenario import load_scenario
from service.commands.simulate import make_setup, simulate
from service.config.paths import shipped_model_path
from service.edge.opcua.messages import BridgeKeys
from service.runtime.eventlog import read_all

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_BRIDGE = ROOT / "docker" / "opcua" / "bridge.toml"


def toml_dumps(data: dict[str, Any]) -> str:
    """The small TOML subset bridge files use (tables, arrays of tables, scalars, lists)."""
    def value(v: Any) -> str:
        return json.dumps(v) if not isinstance(v, bool) else str(v).lower()

    out: list[str] = []

    def table(prefix: str, d: dict[str, Any]) -> None:
        out.extend(f"{k} = {value(v)}" for k, v in d.items() if not isinstance(v, dict | list)
                   or (isinstance(v, list) and not (v and isinstance(v[0], dict))))
        for k, v in d.items():
            if isinstance(v, dict):
                out.append(f"[{prefix}{k}]")
                table(f"{prefix}{k}.", v)
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    out.append(f"[[{prefix}{k}]]")
                    table(f"{prefix}{k}.", item)

    table("", data)
    return "\n".join(out) + "\n"


def bridge_file(tmp: Path, endpoint: str, zenoh_port: int, time_scale: float, **changes: Any) -> Path:
    """The shipped bridge file with the test's endpoint, Zenoh on loopback (listening), no security
    unless `security` is given, fast reconnects; `changes` replace top-level keys."""
    data = tomllib.loads(SHIPPED_BRIDGE.read_text())
    data["opcua"]["endpoint"] = endpoint
    data["opcua"]["security"] = changes.pop("security", {"mode": "none"})
    data["opcua"]["reconnect"] = {"initial_s": 0.2, "max_s": 1.0}
    data["opcua"]["health_check_s"] = 0.5
    # Accelerated, the period is 25–40 ms: samples must not wait for a 20 ms publishing cycle.
    data["opcua"]["publishing_interval_ms"] = 2.0
    data["time_scale"] = time_scale
    data["zenoh"] = {"mode": "peer", "listen": [f"tcp/127.0.0.1:{zenoh_port}"], "multicast_scouting": False}
    data.update(changes)
    path = tmp / "bridge.toml"
    path.write_text(toml_dumps(data))
    return path


def start_emulator(scenario: Path, endpoint: str, scale: float, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "plant_emulator.process", "--scenario", str(scenario),
                             "--time-scale", str(scale), "--opcua", endpoint, "--quiet", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def start_bridge(config: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "service.cli", "bridge", "opcua", "--config", str(config),
                             "--quiet"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def start_service(state: Path, zenoh_port: int, scale: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--time-scale", str(scale),
                             "--state-dir", str(state), "--quiet", "--connect", f"tcp/127.0.0.1:{zenoh_port}",
                             "--no-multicast"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def stop(proc: subprocess.Popen, timeout: float = 20) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out


def wait_until(predicate, timeout: float, what: str, poll_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(poll_s)
    raise AssertionError(f"{what}: not within {timeout} s")


KEYS, BRIDGE_KEYS = Keys("csth"), BridgeKeys("csth")


def opcua_endpoint(port: int) -> str:
    return f"opc.tcp://127.0.0.1:{port}/apc/"


class Watcher:
    """The test's Zenoh session on the bridge's listen endpoint: samples, bridge events, queries."""

    def __init__(self, zenoh_port: int) -> None:
        self.bus = Bus(ZenohSettings(connect=[f"tcp/127.0.0.1:{zenoh_port}"], multicast_scouting=False))
        self.meas_inbox = self.bus.subscribe(KEYS.meas, maxlen=100_000)
        self.events_inbox = self.bus.subscribe(BRIDGE_KEYS.events, maxlen=10_000)
        self.samples: list[Measurement] = []
        self.events: list[dict] = []

    def pump(self) -> None:
        self.samples += [decode(Measurement, p) for p in self.meas_inbox.drain()]
        self.events += [json.loads(p) for p in self.events_inbox.drain()]

    def query(self, key: str, timeout: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = self.bus.query(key, timeout=1.0)
            if replies:
                return json.loads(replies[0])
            time.sleep(0.1)
        raise AssertionError(f"no reply on {key}")

    def plant_time(self) -> float:
        self.pump()
        return self.samples[-1].t_s if self.samples else -1.0

    def close(self) -> None:
        self.bus.close()


def test_refused_and_stale_writes_become_events_and_counts(tmp_path, free_port) -> None:
    """No service: the test commands the bridge itself. The steam valve is mapped with a scale that
    puts every write outside the emulator's 4–20 mA input range: refused (BadOutOfRange) → event."""
    opc, zport = free_port(), free_port()
    data = tomllib.loads(SHIPPED_BRIDGE.read_text())
    # Plain writes (no read-back, no rate limit: the scaling below would scale those too).
    inputs = [{k: v for k, v in m.items() if k not in ("readback", "rate_limit")} for m in data["inputs"]]
    inputs[1]["scale"] = 0.1  # raw = command / 0.1: 11 mA → 110 mA
    # ×5: a period of 200 ms, so that the test's own command is surely younger than one period.
    cfg = bridge_file(tmp_path, opcua_endpoint(opc), zport, 5.0, inputs=inputs)
    emulator = start_emulator(ROOT / "scenarios" / "csth-regulatory.toml", opcua_endpoint(opc), 5.0,
                              "--duration-s", "10000")
    bridge = start_bridge(cfg)
    watch = Watcher(zport)
    try:
        wait_until(lambda: watch.plant_time() >= 0 and len(watch.samples) >= 10, 30, "samples through the bridge")
        pub = watch.bus.publisher(KEYS.cmd)
        assert Bus.wait_for_subscriber(pub, timeout=10)
        latest = decode(Measurement, watch.meas_inbox.get(timeout=5))  # a sample that just arrived
        pub.put(encode(Command(plant_id="csth", seq=latest.seq, t_s=latest.t_s,
                               values={"level_setpoint": 12.5, "steam_valve": 11.0}, source="test")))
        wait_until(lambda: (watch.pump(), watch.events)[1] and any(e["kind"] == "write_refused"
                                                                   for e in watch.events), 10, "refusal event")
        refused = [e for e in watch.events if e["kind"] == "write_refused"]
        assert [(e["input"], e["value"], e["status"]) for e in refused] == [("steam_valve", 11.0, "BadOutOfRange")]
        # A command answering a sample superseded more than one period ago is not written at all.
        old = watch.samples[-5]  # superseded four periods ago
        pub.put(encode(Command(plant_id="csth", seq=old.seq, t_s=old.t_s, values={"level_setpoint": 13.0},
                               source="test")))
        wait_until(lambda: watch.query(BRIDGE_KEYS.status)["counts"].get("cmd_stale", 0) == 1, 10, "stale count")
        status = watch.query(BRIDGE_KEYS.status)
        # the valid part of the first command was acknowledged and read back equal (no mismatch event)
        assert status["counts"]["writes_acknowledged"] == 1
        assert not any(e["kind"] == "readback_mismatch" for e in watch.events)
        assert status["connected"] is True
        # A hot-standby pair (docs/availability.md): once epoch 2 was written, an epoch-1 command
        # (the old primary's) is never written, and the plant says so on plant/<id>/stale.
        stale = watch.bus.subscribe(KEYS.stale)
        for epoch in (2, 1):
            watch.meas_inbox.drain()
            latest = decode(Measurement, watch.meas_inbox.get(timeout=5))
            pub.put(encode(Command(plant_id="csth", seq=latest.seq, t_s=latest.t_s, values={"level_setpoint": 12.5},
                                   source="test", epoch=epoch)))
            time.sleep(0.1)
        wait_until(lambda: watch.query(BRIDGE_KEYS.status)["counts"].get("cmd_stale_epoch", 0) == 1, 10,
                   "stale epoch count")
        assert watch.query(BRIDGE_KEYS.status)["counts"]["writes_acknowledged"] == 2
        notice = decode(StaleCommand, stale.get(timeout=5))
        assert (notice.epoch, notice.newest_epoch) == (1, 2)
        # plant/<id>/status as the emulator answers it: what a pair's standby reads (docs/availability.md).
        plant = watch.query(KEYS.plant_status)
        assert (plant["plant_id"], plant["epoch"], plant["stale_commands"]) == ("csth", 2, 1)
        first, last = plant["steps_by_epoch"]["2"]
        assert 0 < first <= last and plant["applied_by_epoch"]["2"] == 1
        assert plant["steps_with_two_commanders"] == 0
    finally:
        bridge_rc, bridge_out = stop(bridge)
        _, emu_out = stop(emulator)
        watch.close()
    assert bridge_rc == 0, bridge_out
    # The emulator's own counts: the level setpoint write applied, the valve write refused.
    counts = re.search(r"writes applied=(\d+) refused=(\d+)", emu_out)
    assert counts is not None and int(counts[1]) >= 1 and int(counts[2]) >= 1, emu_out


# The demo's first fault (temperature sensor bias 0.4 mA at 400 s, isolated about 130 s later),
# then a temperature transmitter failure (Bad quality: sensor_dropout, 15 s from 560 s).
SHORT_SCENARIO = """
[plant]
kind = "csth"
seed = 7
duration_s = 640

[[faults]]
kind = "sensor_bias"
signal = "temperature"
at_s = 400
magnitude = 0.4

[[faults]]
kind = "sensor_dropout"
signal = "temperature"
at_s = 560
duration_s = 15
"""
DROPOUT = (560, 575)
CHAIN_SCALE = 25.0


def lockstep_isolations(scenario: Path, before_s: float) -> list[dict]:
    """The FTCS isolations of the scenario run in lock-step (the same core and plant seed, no bus)."""
    sc = load_scenario(scenario)
    events = simulate(make_setup(sc, model_io.load(shipped_model_path("csth"))), True, sc.plant.seed).events
    return [e for e in events if e["kind"] == "fault_isolated" and e["t_s"] < before_s]


def in_force(events: list[dict], location: str) -> float:
    return [e["cumulative"] for e in events if e["kind"] == "compensation_applied"
            and f"{e['location']['type']}:{e['location']['signal']}" == location][-1]


def check_isolations(log: list[dict], reference: list[dict], truth: dict[str, float]) -> None:
    """The same faults isolated, in the same order, with onsets within one FTCS window of the
    lock-step run's; the compensation within 15 % of the bias introduced (about two standard
    deviations of the GLR estimate over plant seeds, 7 %: test_service_hil) and of lock-step's."""
    ours = [e for e in log if e["kind"] == "fault_isolated"]

    def brief(events: list[dict]) -> list[tuple]:
        return [(e["location"]["signal"], e["occurred_s"], e["confirmed_s"], round(e["magnitude"], 3)) for e in events]

    why = f"over OPC UA {brief(ours)}, lock-step {brief(reference)}, " \
          f"fallbacks {[(e['kind'], e['t_s']) for e in log if 'fallback' in e['kind']]}"
    assert [e["location"] for e in ours] == [e["location"] for e in reference], why
    for e, ref in zip(ours, reference, strict=True):
        assert abs(e["occurred_s"] - ref["occurred_s"]) <= 100, why
    for location, bias in truth.items():
        assert abs(in_force(log, location) - bias) <= 0.15 * bias, (location, in_force(log, location), why)


def test_chain_over_opcua_isolation_bad_quality_and_server_restart(tmp_path, free_port) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT_SCENARIO)
    opc, zport = free_port(), free_port()
    endpoint = opcua_endpoint(opc)
    state = tmp_path / "state"
    bridge = start_bridge(bridge_file(tmp_path, endpoint, zport, CHAIN_SCALE))
    service = start_service(state, zport, CHAIN_SCALE)
    watch = Watcher(zport)
    emulator = start_emulator(scenario, endpoint, CHAIN_SCALE)
    try:
        wait_until(lambda: watch.plant_time() >= 610, 60, "plant time 610 s")
        before_restart = watch.query(KEYS.status)
        before_bridge = watch.query(BRIDGE_KEYS.status)
        emulator.send_signal(signal.SIGKILL)
        emulator.wait(10)
        wait_until(lambda: watch.query(KEYS.status)["mode"] == "fallback", 10, "fallback after the server died")
        wait_until(lambda: not watch.query(BRIDGE_KEYS.status)["connected"], 10, "bridge sees the server gone")
        emulator = start_emulator(scenario, endpoint, CHAIN_SCALE, "--duration-s", "300")
        wait_until(lambda: watch.query(BRIDGE_KEYS.status)["connected"], 30, "bridge reconnected")
        wait_until(lambda: watch.query(KEYS.status)["mode"] == "auto", 20, "service back in auto")
        after = watch.query(BRIDGE_KEYS.status)
    finally:
        results = {name: stop(p) for name, p in (("emulator", emulator), ("bridge", bridge), ("service", service))}
        watch.pump()
        watch.close()
    assert all(rc == 0 for rc, _ in results.values()), results
    log = read_all(state)
    first_run = [e for e in log if e["scan"] <= before_restart["scans"]]
    check_isolations(first_run, lockstep_isolations(scenario, DROPOUT[0]), {"sensor:temperature": 0.4})
    # Bad quality on the temperature during the dropout: those samples lack it. The temperature rides on its
    # prediction, is taken out of the controller after [bad_data] bad_scans_allowed (5) scans and is back
    # after good_scans (10) good ones; the level stays controlled and nothing falls back (only a critical
    # CV sheds the controller: docs/reliability.md).
    seen = [m for m in watch.samples if DROPOUT[0] - 40 <= m.t_s < 600]
    bad = sorted({round(m.t_s) for m in seen if "temperature" not in m.values})
    assert bad and bad[0] >= DROPOUT[0] and bad[-1] < DROPOUT[1], bad
    assert all("temperature" in m.values for m in seen if not DROPOUT[0] <= m.t_s < DROPOUT[1])
    dropout = [e for e in first_run if e["kind"] in ("variable_taken_out", "variable_restored")
               and DROPOUT[0] - 5 <= e["t_s"]]
    assert [(e["kind"], e["variable"]) for e in dropout] == [("variable_taken_out", "temperature"),
                                                             ("variable_restored", "temperature")], dropout
    assert dropout[0]["t_s"] < DROPOUT[0] + 10 and DROPOUT[1] <= dropout[1]["t_s"], dropout
    # A fallback there can only be the load's (scans without any sample on time, at ×25 on a busy machine),
    # never the transmitter's: no fallback reason names a signal.
    assert not [e for e in first_run if e["kind"] == "fallback_entered" and "temperature" in e["reason"]]
    # The server killed and restarted: fallback, then auto again; the bridge reported both and
    # wrote none of the commands computed from samples of the lost session.
    restart = [e["kind"] for e in log if e["scan"] > before_restart["scans"]]
    assert restart.index("fallback_entered") < restart.index("fallback_left"), restart
    kinds = [e["kind"] for e in watch.events]
    assert kinds.index("server_lost") < len(kinds) - 1 - kinds[::-1].index("server_connected"), kinds
    assert after["counts"].get("cmd_unknown_sample", 0) + after["counts"].get("cmd_stale", 0) > 0, after
    assert after["counts"]["writes_acknowledged"] > before_bridge["counts"]["writes_acknowledged"], after


def test_secured_endpoint_refuses_clients_without_the_right_certificate_or_password(tmp_path, free_port) -> None:
    """Basic256Sha256 only (Sign and SignAndEncrypt), trusted client certificates, user/password."""
    import asyncio

    from service.edge.opcua.bridge import Bridge
    from service.edge.opcua.certs import make_certificate

    server_cert = make_certificate(tmp_path / "server", "emulator", "urn:apc-ftcs:plant-emulator", server=True)
    trusted = make_certificate(tmp_path / "bridge", "bridge", "urn:apc-ftcs:opcua-bridge", server=False)
    (tmp_path / "trusted").mkdir()
    shutil.copy(trusted.certificate, tmp_path / "trusted")  # the server's trust list: certificates only
    rogue = make_certificate(tmp_path / "rogue", "rogue", "urn:apc-ftcs:opcua-bridge", server=False)
    users = tmp_path / "users.txt"
    users.write_text("apc-bridge:right-password\n")
    endpoint = opcua_endpoint(free_port())
    emulator = start_emulator(ROOT / "scenarios" / "csth-regulatory.toml", endpoint, 25.0, "--duration-s", "10000",
                              "--opcua-security", "sign", "--opcua-security", "sign_encrypt",
                              "--opcua-cert", str(server_cert.certificate), "--opcua-key", str(server_cert.private_key),
                              "--opcua-trust", str(tmp_path / "trusted"), "--opcua-users", str(users))

    def security(mode: str, cert=trusted, password: str = "right-password") -> dict:
        if mode == "none":
            return {"mode": "none", "user": "apc-bridge", "password": password}
        return {"mode": mode, "certificate": str(cert.certificate), "private_key": str(cert.private_key),
                "server_certificate": str(server_cert.certificate), "user": "apc-bridge", "password": password}

    async def attempt(sec: dict) -> str:
        """'ok' with the level read over the session, else the error's class name."""
        cfg_path = bridge_file(tmp_path, endpoint, free_port(), 25.0, security=sec)
        from service.edge.opcua.config import load_bridge_config

        client = await Bridge(load_bridge_config(cfg_path)).new_client()
        try:
            await client.connect()
        except Exception as err:
            return type(err).__name__
        try:
            level = await client.get_node("ns=2;s=csth.meas.level").read_value()
            return "ok" if 4 <= level <= 20 else f"level {level}"
        finally:
            await client.disconnect()

    async def attempts() -> dict[str, str]:
        deadline = time.monotonic() + 30
        while (first := await attempt(security("sign_encrypt"))) != "ok" and time.monotonic() < deadline:
            await asyncio.sleep(0.3)  # the emulator is starting
        return {"sign_encrypt": first, "sign": await attempt(security("sign")),
                "untrusted_certificate": await attempt(security("sign_encrypt", cert=rogue)),
                "wrong_password": await attempt(security("sign_encrypt", password="wrong")),
                "no_security": await attempt(security("none"))}

    try:
        results = asyncio.run(attempts())
    finally:
        _, emulator_out = stop(emulator)
    assert results["sign_encrypt"] == "ok" and results["sign"] == "ok", (results, emulator_out)
    assert results["untrusted_certificate"] in ("BadCertificateUntrusted", "BadSecurityChecksFailed"), results
    assert results["wrong_password"] in ("BadUserAccessDenied", "BadIdentityTokenRejected"), results
    assert results["no_security"] != "ok", results  # no endpoint without security is offered


@pytest.mark.slow
def test_demo_sequential_faults_over_opcua_isolate_as_in_lockstep(tmp_path, free_port) -> None:
    """The demo's scenario end to end through OPC UA (1500 s at ×25, about 70 s)."""
    scenario = ROOT / "scenarios" / "csth-sequential.toml"
    opc, zport = free_port(), free_port()
    endpoint = opcua_endpoint(opc)
    state = tmp_path / "state"
    bridge = start_bridge(bridge_file(tmp_path, endpoint, zport, 25.0))
    service = start_service(state, zport, 25.0)
    watch = Watcher(zport)
    emulator = start_emulator(scenario, endpoint, 25.0)
    try:
        wait_until(lambda: emulator.poll() is not None, 120, "the scenario's end")
        time.sleep(0.2)
    finally:
        results = {name: stop(p) for name, p in (("emulator", emulator), ("bridge", bridge), ("service", service))}
        watch.close()
    assert all(rc == 0 for rc, _ in results.values()), results
    check_isolations(read_all(state), lockstep_isolations(scenario, 1500),
                     {"sensor:temperature": 0.4, "actuator:steam_valve": 3.0})


def test_per_item_refusal_and_readback_mismatch_against_a_dcs_like_server(tmp_path, free_port) -> None:
    """The bridge in this process against an asyncua server that behaves like a DCS: it refuses a
    write to a read-only tag per item (BadUserAccessDenied) and clamps another tag silently, which
    only the read-back reveals. Source timestamps are wall time (time_origin_unix = 0)."""
    import asyncio
    from datetime import UTC, datetime

    from asyncua import Server, ua

    from service.edge.opcua.bridge import Bridge
    from service.edge.opcua.config import load_bridge_config

    endpoint = opcua_endpoint(free_port())
    zport = free_port()
    # This DCS has no read-back tags and no output block of its own: the inputs as plain writes.
    plain = [{k: v for k, v in m.items() if k not in ("readback", "rate_limit")}
             for m in tomllib.loads(SHIPPED_BRIDGE.read_text())["inputs"]]
    cfg = load_bridge_config(bridge_file(tmp_path, endpoint, zport, 20.0, inputs=plain))  # wall period 50 ms

    async def scenario() -> list[dict]:
        server = Server()
        await server.init()
        server.set_endpoint(endpoint)
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace("urn:apc-ftcs:plant-emulator")
        root = await server.nodes.objects.add_object(ua.NodeId("csth", idx), "csth")
        outs = [await root.add_variable(ua.NodeId(f"csth.meas.{n}", idx), n, 11.0)
                for n in ("level", "temperature", "hot_water_flow")]  # the shipped bridge file's outputs
        level_sp = await root.add_variable(ua.NodeId("csth.in.level_setpoint", idx), "level_setpoint", 12.0)
        await root.add_variable(ua.NodeId("csth.in.steam_valve", idx), "steam_valve", 11.0)  # read only
        await level_sp.set_writable()

        def clamp(node_data, attr, dv) -> None:  # a DCS output limit: accepted, clamped to 15
            clamped = ua.Variant(min(dv.Value.Value, 15.0), ua.VariantType.Double)
            node_data.attributes[attr].value = ua.DataValue(clamped)

        server.set_attribute_value_setter(level_sp.nodeid, clamp)
        stop = asyncio.Event()
        async with server:
            bridge = Bridge(cfg)
            task = asyncio.create_task(bridge.run(stop))
            await asyncio.sleep(0.5)  # the bridge listens on Zenoh: connect once it is up
            watch = Watcher(zport)
            pub = watch.bus.publisher(KEYS.cmd)
            try:
                for k in range(200):
                    stamp = datetime.now(UTC)
                    for node in outs:
                        await server.write_attribute_value(node.nodeid, ua.DataValue(
                            ua.Variant(11.0 + 0.01 * (k % 7), ua.VariantType.Double), SourceTimestamp=stamp))
                    await asyncio.sleep(0.05)
                    watch.pump()
                    if len(watch.samples) == 5:
                        s = watch.samples[-1]
                        assert abs(s.t_s - stamp.timestamp()) < 1.0  # t_s is the source timestamp
                        pub.put(encode(Command(plant_id="csth", seq=s.seq, t_s=s.t_s, source="test",
                                               values={"level_setpoint": 16.0, "steam_valve": 11.5})))
                    if sum(e["kind"] in ("write_refused", "readback_mismatch") for e in watch.events) >= 2:
                        break
                return watch.events
            finally:
                stop.set()
                await asyncio.wait_for(task, 10)
                watch.close()

    events = asyncio.run(scenario())
    got = {e["kind"]: e for e in events if e["kind"] in ("write_refused", "readback_mismatch")}
    assert got["write_refused"]["input"] == "steam_valve" and got["write_refused"]["status"] == "BadUserAccessDenied"
    assert got["readback_mismatch"]["input"] == "level_setpoint" and "15.0" in got["readback_mismatch"]["detail"]
