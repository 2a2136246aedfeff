"""The emulator as a separate process on loopback Zenoh: samples, commands, garbage, SIGTERM."""

from __future__ import annotations

import itertools
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from apc_common.bus import Bus, Inbox
from apc_common.wire import Command, Keys, Measurement, Truth, WireError, decode, encode

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]
TIME_SCALE = 4800.0  # SCP: T = 240 s → 20 samples per second


def wait_for(inbox: Inbox, model: type, predicate, timeout: float = 10.0):
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        payload = inbox.get(timeout=left)
        if payload is None:
            break
        msg = decode(model, payload)
        if predicate(msg):
            return msg
    raise AssertionError(f"no {model.__name__} matching the condition within {timeout} s")


@pytest.fixture
def emulator(free_port, zenoh_loopback):
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plant_emulator.process",
            "--scenario",
            str(ROOT / "scenarios" / "scp-case1.toml"),
            "--id",
            "scp-test",
            "--time-scale",
            str(TIME_SCALE),
            "--duration-s",
            str(240 * 100_000),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--no-multicast",
            "--quiet",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    bus = Bus(zenoh_loopback(connect=[port]))
    try:
        yield proc, bus
    finally:
        bus.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_emulator_publishes_applies_commands_survives_garbage_and_stops(emulator) -> None:
    proc, bus = emulator
    keys = Keys("scp-test")
    assert bus.wait_for_token(keys.plant_alive, timeout=20), (
        proc.stderr.read() if proc.poll() is not None else ""
    )
    meas, truth = bus.subscribe(keys.meas), bus.subscribe(keys.truth)

    # Samples arrive with advancing seq, roughly on schedule (generous bounds: 0.25× … 4×).
    first = wait_for(meas, Measurement, lambda m: True)
    t0 = time.monotonic()
    time.sleep(1.0)
    queued = [decode(Measurement, p) for p in meas.drain()]
    last = queued[-1]
    assert [m.seq for m in queued] == list(range(first.seq + 1, last.seq + 1))  # none lost, in order
    rate = (last.seq - first.seq) / (time.monotonic() - t0)
    nominal = TIME_SCALE / 240.0
    assert nominal / 4 < rate < nominal * 4, rate
    assert last.t_s == pytest.approx(last.seq * 240.0)
    assert set(last.values) == {"top_end_point", "side_end_point", "bottoms_reflux_temp", "intermediate_reflux_duty"}

    cmd_pub = bus.publisher(keys.cmd)
    assert Bus.wait_for_subscriber(cmd_pub, timeout=10)

    # Garbage of every kind, and a command for another plant: counted, ignored, not fatal.
    for payload in (
        b"not json",
        b'{"plant_id": "scp-test"}',
        b'{"plant_id":"scp-test","seq":1,"t_s":0,"values":{"top_draw":NaN},"source":"t"}',
    ):
        cmd_pub.put(payload)
    cmd_pub.put(encode(Command(plant_id="other", seq=0, t_s=0.0, values={"top_draw": 0.2}, source="t")))
    cmd_pub.put(encode(Command(plant_id="scp-test", seq=0, t_s=0.0, values={"no_such": 0.2}, source="t")))

    # A valid command shows in the truth's inputs; one beyond the ±0.5 range is clipped.
    cmd_pub.put(
        encode(
            Command(plant_id="scp-test", seq=last.seq, t_s=last.t_s, values={"top_draw": 0.3}, source="test")
        )
    )
    seen = wait_for(truth, Truth, lambda t: t.inputs["top_draw"] == 0.3)
    assert seen.inputs["side_draw"] == 0.0  # other inputs keep their (nominal) value
    cmd_pub.put(
        encode(
            Command(plant_id="scp-test", seq=seen.seq, t_s=seen.t_s, values={"side_draw": 0.9}, source="test")
        )
    )
    clipped = wait_for(truth, Truth, lambda t: t.inputs["side_draw"] == 0.5)
    assert clipped.inputs["top_draw"] == 0.3
    assert proc.poll() is None

    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    summary = out.strip().splitlines()[-1]
    assert "commands applied=2 clipped=1 rate_limited=0 rejected=4" in summary, summary
    assert "json=1" in summary and "non_finite=1" in summary and "schema=1" in summary
    assert "unknown_input=1" in summary and "other_plant=1" in summary


def test_commands_overtaken_at_the_plant_never_move_an_input_beyond_its_rate_limit(
        tmp_path: Path, free_port, zenoh_loopback) -> None:
    """Commands that jump by 40 rate limits, sent faster than the plant steps, so that several arrive in
    one step (a late command overtaken by the next): the input at the plant (the truth) moves by at most
    the scenario's rate limit per step, the limited steps are counted in plant/<id>/status, and each
    sample's read-back (`inputs`) is the value the plant applied over the step that ended at it."""
    import json

    scenario = tmp_path / "rate.toml"
    scenario.write_text('[plant]\nkind = "csth"\nduration_s = 100000\nnoise = "off"\n'
                        'rate_limits = { steam_valve = 0.05 }\n')
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "plant_emulator.process", "--scenario", str(scenario), "--id",
                             "rl", "--time-scale", "50", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast",
                             "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bus = Bus(zenoh_loopback(connect=[port]))
    keys = Keys("rl")
    try:
        assert bus.wait_for_token(keys.plant_alive, timeout=20)
        meas, truth = bus.subscribe(keys.meas, maxlen=4096), bus.subscribe(keys.truth, maxlen=4096)
        cmd_pub = bus.publisher(keys.cmd)
        assert Bus.wait_for_subscriber(cmd_pub, timeout=10)
        first = wait_for(meas, Measurement, lambda m: True)
        start = first.inputs["steam_valve"]
        for i in range(300):  # every 7 ms against a 20 ms plant step: 2–3 commands per step
            target = start + (2.0 if (i // 20) % 2 == 0 else -2.0)
            cmd_pub.put(encode(Command(plant_id="rl", seq=first.seq, t_s=first.t_s, values={"steam_valve": target},
                                       source="test")))
            time.sleep(0.007)
        time.sleep(0.2)
        truths = sorted((decode(Truth, p) for p in truth.drain()), key=lambda t: t.seq)
        samples = {m.seq: m for m in (decode(Measurement, p) for p in meas.drain())}
        status = json.loads(bus.query(keys.plant_status, timeout=5)[0])
    finally:
        bus.close()
        proc.kill()
        proc.wait(10)
    applied = [t.inputs["steam_valve"] for t in truths]
    steps = [abs(b - a) for a, b in itertools.pairwise(applied)]
    assert len(steps) > 50 and max(steps) <= 0.05 + 1e-9, max(steps)
    assert max(steps) > 0.049  # the commands did ask for more
    assert status["rate_limited"] > 50
    read_backs = [(samples[t.seq].inputs, t.inputs) for t in truths if t.seq in samples]
    assert len(read_backs) > 50 and all(back == true for back, true in read_backs)


def test_emulator_stops_at_duration_and_rejects_bad_scenario(tmp_path: Path, free_port) -> None:
    port = free_port()
    base = [
        sys.executable,
        "-m",
        "plant_emulator.process",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--no-multicast",
        "--quiet",
        "--time-scale",
        "24000",
    ]
    done = subprocess.run(
        [*base, "--scenario", str(ROOT / "scenarios" / "scp-case2.toml"), "--duration-s", str(240 * 20)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    last = done.stdout.strip().splitlines()[-1]
    assert last.startswith("samples=20 ")
    # The last line has the fields docs/emulator.md shows, in its order (issue 25: the doc lacked one).
    doc = (ROOT / "docs" / "emulator.md").read_text()
    shown = doc[doc.index("Last line on stdout:"):].split("`")[1]
    assert re.findall(r"(\w+)=", last) == [f for f in re.findall(r"(\w+)=", shown) if f != "reason"]
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nkind = 'scp'\nduration_s = 100\ncase = 9\n")
    failed = subprocess.run(
        [*base, "--scenario", str(bad)], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert failed.returncode == 2
    assert "plant.case" in failed.stderr


def test_inbox_drops_oldest_and_counts() -> None:
    inbox = Inbox(maxlen=2)
    for p in (b"a", b"b", b"c"):
        inbox.push(p)
    assert (inbox.received, inbox.dropped) == (3, 1)
    assert inbox.drain() == [b"b", b"c"]
    assert inbox.get(timeout=0.01) is None


def test_wire_reasons_and_key_expressions() -> None:
    ok = Command(plant_id="p1", seq=3, t_s=12.0, values={"u": 1}, source="mpc")
    assert decode(Command, encode(ok)) == ok
    cases = {
        b"\xff": "json",
        b'{"plant_id":"p1","seq":3,"t_s":1,"values":{"u":Infinity},"source":"m"}': "non_finite",
        b'{"plant_id":"p1","seq":-1,"t_s":1,"values":{},"source":"m"}': "schema",
        b'{"plant_id":"p1","seq":3,"t_s":1,"values":{"u":"1"},"source":"m"}': "schema",
        b" " * 70_000: "size",
    }
    for payload, reason in cases.items():
        with pytest.raises(WireError) as err:
            decode(Command, payload)
        assert err.value.reason == reason, payload[:40]
    keys = Keys("csth", prefix="/lab/")
    assert (keys.meas, keys.cmd, keys.plant_alive) == (
        "lab/plant/csth/meas",
        "lab/plant/csth/cmd",
        "lab/plant/csth/alive",
    )
    assert (Keys("x").events, Keys("x").apc_alive) == ("apc/x/events", "apc/x/alive")
    with pytest.raises(ValueError, match="plant_id"):
        Keys("a/b")


def test_bus_queryable_and_liveliness_on_loopback(free_port, zenoh_loopback) -> None:
    port = free_port()
    with Bus(zenoh_loopback(listen=port)) as server, Bus(zenoh_loopback(connect=[port])) as client:
        server.queryable("svc/echo", lambda p: b"echo:" + p)
        server.token("svc/alive")
        assert client.wait_for_token("svc/alive", timeout=10)
        assert client.query("svc/echo", b"hi", timeout=5) == [b"echo:hi"]
        assert not client.wait_for_token("svc/none", timeout=0.2)
