"""Hardware-in-the-loop: the service and the emulator as separate processes over Zenoh on loopback.

Accelerated (×25). Checked against the emulator's ground truth and the scenario's faults:
isolation and size, the true temperature back at setpoint, restart after kill -9 with the
compensation back and the event log exactly once, operator requests, garbage on the
measurement topic, and fallback/recovery when the plant goes silent and comes back.

The size of an isolated bias is checked twice: against the lock-step simulator (the same core
and plant seed without bus or clock), and against the bias introduced, within 15 %: about two
standard deviations of the GLR estimate over plant seeds on the CSTH (7 %, `apc simulate
--trials 8`), so a single seed's estimate may be 10 % off and still right.

The distributed run equals the lock-step one only while the plant got every command in time.
On a loaded machine a late scan leaves the plant on the previous command for a period, and
from there the real-time trajectory is another realisation of the same experiment. So the
runs are compared sample by sample on the plant's noise-free outputs (the emulator's truth
against the simulator's): up to the first sample where they differ the lock-step numbers must
be met (1 %, and the same isolations); a figure taken after it is held to the spread of the
estimate instead (15 % of the bias, two standard deviations), and extra isolations are
allowed only after it.
"""

from __future__ import annotations

import functools
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.bus import Bus
from apc_common.wire import Keys, Measurement, Truth, decode
from apc_common.zenoh_settings import ZenohSettings
from plant_emulator.scenario import load_scenario
from service.commands.simulate import ClosedLoopRun, make_setup, simulate
from service.config.paths import shipped_model_path
from service.runtime.eventlog import read_all

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]
SCALE = 25.0
KEYS = Keys("csth")
APC = [sys.executable, "-m", "service.cli"]


def zenoh_args(mode: str, endpoint: str) -> list[str]:
    flag = "--connect" if mode == "client" or mode == "connect" else "--listen"
    mode_flag = ["--mode", "client"] if mode == "client" else []
    return [*mode_flag, flag, endpoint, "--no-multicast"]


def start_service(state: Path, zenoh: list[str], rrd: Path | None = None, scale: float = SCALE) -> subprocess.Popen:
    extra = ["--rrd", str(rrd)] if rrd else []
    return subprocess.Popen([*APC, "serve", "--time-scale", str(scale), "--state-dir", str(state), "--quiet",
                             *extra, *zenoh], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def start_emulator(scenario: str, zenoh: list[str], duration_s: float | None = None,
                   scale: float = SCALE) -> subprocess.Popen:
    extra = ["--duration-s", str(duration_s)] if duration_s else []
    return subprocess.Popen([*APC, "emulate", "--scenario", str(ROOT / "scenarios" / scenario), "--time-scale",
                             str(scale), "--quiet", *extra, *zenoh], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


class Watcher:
    """The test's own Zenoh session: truth, events and measurements as they arrive; queries."""

    def __init__(self, settings: ZenohSettings) -> None:
        self.bus = Bus(settings)
        self.truth = self.bus.subscribe(KEYS.truth, maxlen=100_000)
        self.events = self.bus.subscribe(KEYS.events, maxlen=100_000)
        self.meas = self.bus.subscribe(KEYS.meas, maxlen=100_000)
        self.meas_pub = self.bus.publisher(KEYS.meas)
        self.truths: list[Truth] = []
        self.published_events: list[dict] = []
        self.raw_meas: list[bytes] = []

    def pump(self) -> None:
        self.truths += [decode(Truth, p) for p in self.truth.drain()]
        self.published_events += [json.loads(p) for p in self.events.drain()]
        self.raw_meas += self.meas.drain()

    def status(self, timeout: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = self.bus.query(KEYS.status, timeout=1.0)
            if replies:
                return json.loads(replies[0])
            time.sleep(0.1)
        raise AssertionError("no status reply")

    def op(self, request: dict | bytes) -> dict:
        payload = request if isinstance(request, bytes) else json.dumps(request).encode()
        replies = self.bus.query(KEYS.ops, payload, timeout=2.0)
        assert replies, "no ops reply"
        return json.loads(replies[0])

    def wait_mode(self, mode: str, timeout: float) -> dict:
        """The first status in `mode`, polled (a process start takes longer on a busy machine)."""
        deadline = time.monotonic() + timeout
        status = self.status()
        while status["mode"] != mode and time.monotonic() < deadline:
            time.sleep(0.1)
            status = self.status()
        return status

    def wait_plant_time(self, t_s: float, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pump()
            if self.truths and self.truths[-1].t_s >= t_s:
                return
            time.sleep(0.05)
        raise AssertionError(f"plant time {t_s} not reached")

    def close(self) -> None:
        self.bus.close()


@functools.cache
def lockstep(scenario: str) -> ClosedLoopRun:
    """The scenario run in lock-step at its own seed (one run per scenario)."""
    sc = load_scenario(ROOT / "scenarios" / scenario)
    return simulate(make_setup(sc, model_io.load(shipped_model_path("csth"))), True, sc.plant.seed)


def lockstep_compensation(scenario: str, t_s: float) -> dict[str, float]:
    """The cumulative compensation after the scan at t_s when the scenario runs in lock-step."""
    return {f"{e['location']['type']}:{e['location']['signal']}": e["cumulative"]
            for e in lockstep(scenario).events if e["kind"] == "compensation_applied" and e["t_s"] <= t_s}


def divergence_s(scenario: str, truths: list[Truth]) -> float:
    """Plant time of the first sample whose noise-free outputs differ from the lock-step run's
    (inf: none did). Before it the plant got exactly the lock-step commands."""
    run = lockstep(scenario)
    names = model_io.load(shipped_model_path("csth")).output_names
    for t in truths:
        k = round((t.t_s - run.t_s[0]) / (run.t_s[1] - run.t_s[0]))
        if k >= len(run.t_s) or any(abs(t.outputs[n] - run.y_true[k, i]) > 1e-9 for i, n in enumerate(names)):
            return t.t_s
    return math.inf


def first_run(truths: list[Truth]) -> list[Truth]:
    """The truths up to the emulator's first restart (its plant time starts again from 0)."""
    end = next((i for i in range(1, len(truths)) if truths[i].t_s < truths[i - 1].t_s), len(truths))
    return truths[:end]


def check_bias(value: float, reference: float, introduced: float, same_run: bool) -> None:
    """Lock-step's figure within 1 % while the runs are the same one, else within the estimate's
    spread (15 %, see the module docstring); the bias introduced within 15 %."""
    assert abs(value - reference) <= (0.01 if same_run else 0.15) * introduced, (value, reference, same_run)
    assert abs(value - introduced) <= 0.15 * introduced, (value, introduced)


def check_isolations(scenario: str, logged: list[dict], diverged_s: float) -> None:
    """Before the runs part, the service isolates what lock-step does; after, more may come."""
    def where(events):
        return [(e["location"]["type"], e["location"]["signal"]) for e in events]

    print(f"{scenario}: distributed run = lock-step run up to plant time {diverged_s} s")
    expected = [e for e in isolations(list(lockstep(scenario).events)) if e["t_s"] < diverged_s]
    early = [e for e in logged if e["t_s"] < diverged_s]
    assert where(early) == where(expected), (early, expected, diverged_s)


def isolations(events: list[dict]) -> list[dict]:
    return [e for e in events if e["kind"] == "fault_isolated"]


def true_temperature(watch: Watcher, after_s: float) -> np.ndarray:
    return np.array([t.outputs["temperature"] for t in watch.truths if t.t_s >= after_s])


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    return proc.wait(timeout=20)


@pytest.fixture
def router(free_port):
    """A Python zenoh session in router mode stands in for zenohd."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(ZenohSettings(mode="router", listen=[endpoint], multicast_scouting=False))
    yield endpoint
    bus.close()


def test_sensor_bias_through_router_with_kill9_restart_ops_and_garbage(router, tmp_path):
    """Client mode through a router: temperature sensor bias 0.4 mA at 500 s."""
    state = tmp_path / "state"
    watch = Watcher(ZenohSettings(mode="client", connect=[router], multicast_scouting=False))
    service = start_service(state, zenoh_args("client", router))
    time.sleep(1.5)
    emulator = start_emulator("csth-temperature-bias.toml", zenoh_args("client", router))
    try:
        # Operator requests: a bad one is rejected with its reason and changes nothing; a good one applies.
        watch.wait_plant_time(50, 30)
        before = watch.status()
        assert before["mode"] == "auto" and before["ftcs"] is True
        reply = watch.op({"op": "set_setpoint", "signal": "temperature", "value": 99})
        assert reply["accepted"] is False and "outside" in reply["reason"]
        assert watch.op(b"{nonsense")["accepted"] is False
        reply = watch.op({"op": "set_limits", "variable": "steam_valve", "low": 3.0, "high": 19.0})
        assert reply["accepted"] is False and reply["reason"].startswith("low: 3.0 below the operator bound 4")
        assert before["limits"]["steam_valve"] == {"low": 4.0, "high": 20.0, "target_low": 4.0, "target_high": 20.0,
                                                   "held": None}  # in service: not held
        assert before["mv_in_service"] == {"level_setpoint": True, "steam_valve": True}
        assert before["cv_enabled"] == {"level": True, "temperature": True}
        assert watch.status()["setpoints"] == before["setpoints"]
        assert watch.status()["limits"] == before["limits"]
        reply = watch.op({"op": "set_setpoint", "signal": "level", "value": before["setpoints"]["level"]})
        assert reply["accepted"] is True

        # Garbage on the measurement topic: rejected and counted, the loop keeps its period.
        watch.pump()
        real = watch.raw_meas[-1]
        stale_copy = decode(Measurement, real)
        # (A NaN reading of a CV is no longer a refused sample: it is that CV's bad reading, docs/reliability.md.)
        for bad in (b"garbage", b'{"plant_id": "csth", "seq": ', b'{"plant_id": "csth", "seq": 1}', real,
                    stale_copy.model_copy(update={"seq": 1}).model_dump_json().encode()):
            watch.meas_pub.put(bad)
        time.sleep(0.5)
        status = watch.status()
        assert status["rejected"].get("not_this_plant", 0) >= 1  # no plant id: refused unparsed
        assert status["rejected"].get("json", 0) >= 1
        assert status["rejected"].get("schema", 0) >= 1
        assert status["rejected"].get("replayed", 0) + status["rejected"].get("out_of_order", 0) >= 2
        # At ×25 the period is 40 ms and two processes share two cores: a rare late wake-up is
        # allowed, a loop that falls behind is not.
        assert status["overruns"] <= 0.02 * status["scans"], status

        # Isolation at ~600 s and its refinement a window later (~701 s), then kill -9 of the service
        # (after the refinement, so that the compensation read here is the one it retained).
        watch.wait_plant_time(720, 60)
        status = watch.status()
        comp = status["compensation"]
        reference = lockstep_compensation("csth-temperature-bias.toml", status["plant_time_s"])
        watch.pump()
        same_run = divergence_s("csth-temperature-bias.toml", watch.truths) > status["plant_time_s"]
        check_bias(comp["sensor:temperature"], reference["sensor:temperature"], 0.4, same_run)
        service.send_signal(signal.SIGKILL)
        service.wait(timeout=10)
        service = start_service(state, zenoh_args("client", router))
        time.sleep(1.5)
        after = watch.status()
        assert after["restored"] is True
        assert after["compensation"] == comp  # the accommodated bias is not forgotten
        emulator.wait(timeout=60)
        time.sleep(0.5)
    finally:
        emulator_rc = stop(emulator)
        service_rc = stop(service)
        watch.pump()
        watch.close()
    assert emulator_rc == 0 and service_rc == 0

    log = read_all(state)
    ids = [e["id"] for e in log]
    assert ids == list(range(1, len(ids) + 1)), "event log ids must be contiguous, each event once"
    iso = isolations(log)
    check_isolations("csth-temperature-bias.toml", iso, divergence_s("csth-temperature-bias.toml", watch.truths))
    assert iso[0]["location"] == {"type": "sensor", "signal": "temperature"}
    assert 400 <= iso[0]["occurred_s"] <= 520
    # Everything the operators were sent is in the log, exactly once.
    logged = {e["id"]: e for e in log}
    for ev in watch.published_events:
        assert logged[ev["id"]] == ev
    assert len({e["id"] for e in watch.published_events}) == len(watch.published_events)
    # After accommodation the true temperature returns to its setpoint (without it: 0.4 mA below).
    setpoint = before["setpoints"]["temperature"]
    tail = true_temperature(watch, 800)
    assert tail.size > 100
    assert abs(tail.mean() - setpoint) < 0.12, (tail.mean(), setpoint)


def test_actuator_bias_peer_to_peer_then_plant_silence_and_recovery(free_port, tmp_path):
    """Peer to peer: steam-valve bias 3 mA at 350 s; then the emulator dies and comes back."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state = tmp_path / "state"
    rrd = tmp_path / "service.rrd"
    service = start_service(state, zenoh_args("listen", endpoint), rrd)
    time.sleep(1.5)
    watch = Watcher(ZenohSettings(connect=[endpoint], multicast_scouting=False))
    emulator = start_emulator("csth-steam-valve-bias-3ma.toml", zenoh_args("connect", endpoint))
    try:
        watch.wait_plant_time(900, 80)
        status = watch.status()
        reference = lockstep_compensation("csth-steam-valve-bias-3ma.toml", status["plant_time_s"])
        watch.pump()
        same_run = divergence_s("csth-steam-valve-bias-3ma.toml", watch.truths) > status["plant_time_s"]
        check_bias(status["compensation"]["actuator:steam_valve"], reference["actuator:steam_valve"], 3.0, same_run)
        setpoint = status["setpoints"]["temperature"]
        emulator.send_signal(signal.SIGKILL)
        emulator.wait(timeout=10)
        status = watch.wait_mode("fallback", 30)  # after fallback.after_scans = 3 silent scans
        assert status["mode"] == "fallback"
        time.sleep(10 / SCALE)
        later = watch.status()
        assert later["scans"] > status["scans"] and later["mode"] == "fallback"
        assert later["last_command"] == status["last_command"]  # hold policy: the last good command
        emulator = start_emulator("csth-steam-valve-bias-3ma.toml", zenoh_args("connect", endpoint), duration_s=300)
        status = watch.wait_mode("auto", 60)
        assert status["mode"] == "auto"  # recovered on its own after 5 healthy scans
        emulator.wait(timeout=60)
    finally:
        stop(emulator)
        stop(service)
        watch.pump()
        watch.close()
    log = read_all(state)
    kinds = [e["kind"] for e in log]
    assert "fallback_entered" in kinds and "fallback_left" in kinds
    fallback = next(e for e in log if e["kind"] == "fallback_entered")
    assert fallback["level"] == "ERROR"
    iso = isolations(log)
    assert iso and iso[0]["location"] == {"type": "actuator", "signal": "steam_valve"}
    # The emulator's first run: its truths, and what the service logged before the plant went silent.
    truths = first_run(watch.truths)
    diverged_s = divergence_s("csth-steam-valve-bias-3ma.toml", truths)
    check_isolations("csth-steam-valve-bias-3ma.toml", [e for e in iso if e["id"] < fallback["id"]], diverged_s)
    check_bias(iso[0]["magnitude"], lockstep_compensation("csth-steam-valve-bias-3ma.toml", iso[0]["t_s"])[
        "actuator:steam_valve"], 3.0, diverged_s > iso[0]["t_s"])
    # After accommodation: temperature back at setpoint.
    tail = np.array([t.outputs["temperature"] for t in truths if t.t_s >= 600])
    assert tail.size > 100 and abs(tail.mean() - setpoint) < 0.12, (tail.mean(), setpoint)

    # The operators' recording, read back: one value per scan that had a measurement, the
    # isolation in the event log at the scan where the service logged it.
    from test_traces import read_rrd

    temporal, _, _ = read_rrd(rrd)
    scans = [row[0] for row in temporal["/outputs/temperature/measured"]["Scalars:scalars"]]
    assert len(scans) == len(set(scans)) and len(scans) > 900
    for entity in ("/outputs/temperature/truth", "/inputs/steam_valve/command", "/fdi/fdt/stat",
                   "/health/scan_ms", "/fault/compensation/actuator/steam_valve"):
        assert temporal[entity], entity
    texts = {(row[0], row[2][0].split(":")[0]) for row in temporal["/events"]["TextLog:text"]}
    assert (iso[0]["scan"], "fault_isolated") in texts
