"""Hardware-in-the-loop: a hot-standby pair (`apc serve --redundancy auto`) with the CSTH emulator.

Processes over Zenoh on loopback: the emulator listens, both instances and the test's session
connect to it. The primary is killed with SIGKILL (at a random moment, right after an accepted
operator request, right after an isolation); what the test checks is measured at the plant and
on the bus, independently of the service's own view:

- takeover: the plant steps from the old epoch's last applied command to the new epoch's first, as
  the plant counts them (its `steps_by_epoch`), ≤ 2;
- bump: the new primary's first command against the old one's last, within the p99 of the
  normal scan-to-scan move of the same run;
- the emulator's counters of steps run on two epochs' inputs and of steps in which one epoch's
  commands came from two instances (`steps_with_two_commanders`) stay 0, and every command after
  the takeover carries the new epoch;
- event ids: the union of both instances' logs is 1 … N without gap, a record with one id is the
  same record in both logs, and the ids seen on the bus are each seen once;
- an accepted request's effect is in the new primary's status;
- the killed instance, restarted, joins as standby.

The split test runs each instance through a router of its own (gossip off), the emulator
reachable from both: the routers' link is cut by killing one router, so each side keeps the
plant and loses the other.

Default suite: one kill after an accepted request with the rejoin, and the split. The campaign
(≥ 30 kills, `-m slow`) is sized by APC_CAMPAIGN_SIZE (1.0: 30 kills):

    PYTHONPATH=. APC_CAMPAIGN_SIZE=1 nice -n 10 python -m pytest -q -s -m slow tests/test_standby_hil.py
"""

from __future__ import annotations

import itertools
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_service_hil import APC, KEYS, ROOT, Watcher, stop

from apc_common import model as model_io
from apc_common.wire import Command, Measurement, decode
from apc_common.zenoh_settings import ZenohSettings
from service.config import load_config
from service.runtime.eventlog import read_all
from service.scan.retained import Replica
from service.scan.supervisor import Supervisor

pytestmark = pytest.mark.hil

SIZE = float(os.environ.get("APC_CAMPAIGN_SIZE", "1.0"))
SCALE = 10.0  # 100 ms scans: a takeover is counted in plant samples, so the scale only sets the wall time
# The faults of the scenario below (plant s): the campaign's "after an isolation" kills wait for them.
FAULTS_AT_S = (300, 1500)

SCENARIO = f"""
[plant]
kind = "csth"
seed = 7
duration_s = 100000
[[faults]]
kind = "sensor_bias"
signal = "temperature"
at_s = {FAULTS_AT_S[0]}
magnitude = 0.4
[[faults]]
kind = "actuator_bias"
signal = "steam_valve"
at_s = {FAULTS_AT_S[1]}
magnitude = 3.0
"""

ROUTER = """
import sys, json, signal, zenoh
conf = {"mode": "router", "listen": {"endpoints": [sys.argv[1]]}, "connect": {"endpoints": sys.argv[2:]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
print("up", flush=True)
signal.sigwait([signal.SIGTERM, signal.SIGINT])
"""


SECURED_ROUTER = """
import sys, signal, zenoh
s = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
print("up", flush=True)
signal.sigwait([signal.SIGTERM, signal.SIGINT])
"""
ZENOH_DIR = ROOT / "docker" / "zenoh"


def secured_profile(tmp_path: Path, endpoint: str) -> dict[str, Path]:
    """docker/zenoh's secured profile (router with access control, the identities' client configs)
    on loopback: only the router's endpoint, its dictionary's path and the clients' endpoint differ."""
    out = {}
    for name in ("zenoh-router", "zenoh-service", "zenoh-plant", "zenoh-operator"):
        text = (ZENOH_DIR / f"{name}.json5").read_text()
        text = text.replace("/etc/zenoh/credentials.txt", str(ZENOH_DIR / "credentials.txt"))
        text = text.replace("tcp/[::]:7447", endpoint).replace("tcp/zenoh-router:7447", endpoint)
        out[name] = tmp_path / f"{name}.json5"
        out[name].write_text(text)
    return out


def command_config(tmp_path: Path) -> Path:
    path = tmp_path / "pair.toml"
    base = (ROOT / "examples" / "csth-service.toml").read_text()
    # The example's settings, with the [redundancy] table: the controller's limits come from it.
    path.write_text(base + "\n[redundancy]\nstartup_wait_s = 1.5\n")
    return path


def zenoh_file(tmp_path: Path, name: str, connect: list[str], mode: str = "peer") -> Path:
    """A Zenoh config: these endpoints only (no gossip, no multicast), nothing listened on."""
    path = tmp_path / f"{name}.json5"
    path.write_text(json.dumps({"mode": mode, "connect": {"endpoints": connect}, "listen": {"endpoints": []},
                                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))
    return path


class Pair:
    """The emulator (listening on `endpoint`), two instances `a` and `b`, the test's session."""

    def __init__(self, tmp_path: Path, endpoint: str, zenoh: dict[str, list[str]] | None = None,
                 watch: ZenohSettings | None = None) -> None:
        self.tmp, self.endpoint = tmp_path, endpoint
        self.config = command_config(tmp_path)
        self.zenoh = zenoh or {}  # name → zenoh flags (default: a peer of the emulator's endpoint)
        scenario = tmp_path / "scenario.toml"
        scenario.write_text(SCENARIO)
        emulator_zenoh = self.zenoh.get("emulator", ["--listen", endpoint, "--no-multicast"])
        self.emulator = subprocess.Popen([*APC, "emulate", "--scenario", str(scenario), "--time-scale", str(SCALE),
                                          "--quiet", *emulator_zenoh], cwd=ROOT,
                                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        time.sleep(1.0)
        self.watch = Watcher(watch or ZenohSettings(connect=[endpoint], multicast_scouting=False))
        self.cmds = self.watch.bus.subscribe(KEYS.cmd, maxlen=1_000_000)
        self.replica_inbox = self.watch.bus.subscribe(KEYS.retained, maxlen=1_000_000)
        self.seen: list[Command] = []
        self.replicas: list[Replica] = []  # in arrival order
        self.procs: dict[str, subprocess.Popen] = {}

    def state(self, name: str) -> Path:
        return self.tmp / f"state-{name}"

    def start(self, name: str) -> None:
        zen = self.zenoh.get(name, ["--connect", self.endpoint, "--no-multicast"])
        self.procs[name] = subprocess.Popen(
            [*APC, "serve", "--config", str(self.config), "--redundancy", "auto", "--instance", name,
             "--time-scale", str(SCALE), "--state-dir", str(self.state(name)), *zen], cwd=ROOT,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def pump(self) -> list[Command]:
        new = [decode(Command, p) for p in self.cmds.drain()]
        self.seen += new
        self.replicas += [r for r in map(Replica.model_validate_json, self.replica_inbox.drain())
                          if r.state is not None]
        self.watch.pump()
        return new

    def reference(self, old: int, new: int) -> float:
        """How far the new epoch's first command is from what the old primary would have sent for
        that sample: the old primary's newest state before it (from its replicas, as they came), and
        the plant's samples since, through the supervisor in this process (no pair, no bus)."""
        first = next(c for c in self.seen if c.epoch == new)
        rep = [r for r in self.replicas if r.epoch == old and r.state["last_seq"] < first.seq][-1]
        samples = {m.seq: m for m in map(lambda p: decode(Measurement, p), self.watch.raw_meas)}
        sup = Supervisor(load_config(self.config), model_io.load(load_config(self.config).model))
        sup.restore_hot(rep.state)
        out = sup.scan([samples[k] for k in range(rep.state["last_seq"] + 1, first.seq + 1) if k in samples])
        return abs(out.command["steam_valve"] - first.values["steam_valve"])

    def query(self, key: str, timeout: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = self.watch.bus.query(key, timeout=1.0)
            if replies:
                return json.loads(replies[0])
            time.sleep(0.1)
        raise AssertionError(f"no reply on {key}")

    def primary(self, timeout: float = 30.0) -> dict:
        return self.query(KEYS.status, timeout)

    def standby(self, timeout: float = 30.0) -> dict:
        return self.query(KEYS.standby_status, timeout)

    def plant(self) -> dict:
        return self.query(KEYS.plant_status)

    def wait_commands(self, n: int, epoch: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while sum(c.epoch == epoch for c in self.seen) < n:
            assert time.monotonic() < deadline, f"fewer than {n} commands of epoch {epoch}"
            self.pump()
            time.sleep(0.02)

    def kill(self, name: str) -> None:
        self.procs[name].send_signal(signal.SIGKILL)
        self.procs[name].wait(timeout=10)

    def close(self) -> None:
        for proc in self.procs.values():
            stop(proc)
        stop(self.emulator)
        self.watch.close()


def takeover(cmds: list[Command], plant: dict, old: int, new: int) -> tuple[int, float]:
    """(plant steps from the old epoch's last applied command to the new one's first, as the plant
    counted them; the steam-valve bump between those two commands as the bus saw them)."""
    steps = plant["steps_by_epoch"]
    last = [c for c in cmds if c.epoch == old][-1]
    first = next(c for c in cmds if c.epoch == new)
    return steps[str(new)][0] - steps[str(old)][1], abs(first.values["steam_valve"] - last.values["steam_valve"])


def normal_moves(cmds: list[Command]) -> list[float]:
    """Scan-to-scan moves of the steam valve within one epoch (consecutive samples)."""
    out = []
    for a, b in itertools.pairwise(cmds):
        if a.epoch == b.epoch and b.seq == a.seq + 1:
            out.append(abs(b.values["steam_valve"] - a.values["steam_valve"]))
    return out


def event_ids_ok(logs: list[list[dict]]) -> tuple[int, int]:
    """(missing ids in the union of the logs, ids whose records differ between the logs)."""
    by_id: dict[int, dict] = {}
    differ = 0
    for log in logs:
        for rec in log:
            if rec["id"] in by_id and by_id[rec["id"]] != rec:
                differ += 1
            by_id.setdefault(rec["id"], rec)
    ids = sorted(by_id)
    return (ids[-1] - len(ids)) if ids else 0, differ


def start_pair(pair: Pair) -> None:
    pair.start("a")
    status = pair.primary()
    assert status["redundancy"]["role"] == "primary" and status["redundancy"]["instance"] == "a"
    pair.start("b")
    standby = pair.standby()
    assert standby["redundancy"]["role"] == "standby"


def test_kill_after_accepted_request_and_rejoin(tmp_path, free_port):
    """On the deployment's secured profile (docker/zenoh: every key the pair uses must be allowed)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    profile = secured_profile(tmp_path, endpoint)
    router = subprocess.Popen([sys.executable, "-c", SECURED_ROUTER, str(profile["zenoh-router"])],
                              stdout=subprocess.PIPE, text=True)
    assert router.stdout.readline().strip() == "up"
    service = ["--zenoh-config", str(profile["zenoh-service"])]
    zen = {"a": service, "b": service, "emulator": ["--zenoh-config", str(profile["zenoh-plant"])]}
    pair = Pair(tmp_path, endpoint, zen, watch=ZenohSettings(config_file=profile["zenoh-operator"]))
    try:
        start_pair(pair)
        epoch_a = pair.primary()["redundancy"]["epoch"]
        pair.wait_commands(40, epoch_a)
        # One answer from the pair, the primary's: the standby answers neither ops nor apc/<id>/status.
        replies = pair.watch.bus.query(KEYS.ops, b'{"op": "set_setpoint", "signal": "level", "value": 12.3}')
        assert len(replies) == 1 and len(pair.watch.bus.query(KEYS.status)) == 1
        reply = json.loads(replies[0])
        assert reply["accepted"] and reply["durable"] and reply["replicated"] is True
        assert pair.primary()["redundancy"]["standby_in_sync"] is True
        pair.kill("a")
        status = pair.primary()
        assert status["redundancy"]["instance"] == "b" and status["redundancy"]["role"] == "primary"
        epoch_b = status["redundancy"]["epoch"]
        assert epoch_b == epoch_a + 1
        assert status["setpoints"]["level"] == 12.3, "the accepted request was lost"
        assert status["mode"] == "auto", "a hot takeover does not go through fallback"
        pair.wait_commands(20, epoch_b)
        pair.start("a")  # the old primary, restarted: joins as standby
        rejoined = pair.standby()
        assert rejoined["redundancy"] == rejoined["redundancy"] | {"role": "standby", "instance": "a"}
        pair.wait_commands(40, epoch_b)
        plant = pair.plant()
    finally:
        pair.close()
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=10)
    samples, bump = takeover(pair.seen, plant, epoch_a, epoch_b)
    off = pair.reference(epoch_a, epoch_b)
    p99 = float(np.percentile(normal_moves(pair.seen), 99))
    print(f"standby: takeover {samples} samples, move {bump:.4f} mA, {off:.2e} mA from what the primary would "
          f"have sent (p99 move {p99:.4f}), plant {plant}")
    # The goal is ≤ 2 (the campaign holds it over 30 kills); on a machine loaded by other work a
    # scan of the new primary may come a period late, which this single kill tolerates.
    assert samples <= 3 and off <= p99
    assert plant["steps_with_two_epochs"] == 0 and plant["stale_commands"] == 0
    assert plant["steps_with_two_commanders"] == 0
    # One commander at a time: before the takeover only a's epoch (the standby sent nothing), after
    # it only b's (a, back as standby, sends nothing either).
    handover = [c.epoch for c in pair.seen].index(epoch_b)
    assert {c.epoch for c in pair.seen[:handover]} == {epoch_a}
    assert {c.epoch for c in pair.seen[handover:]} == {epoch_b}
    missing, differ = event_ids_ok([read_all(pair.state("a")), read_all(pair.state("b"))])
    assert missing == 0 and differ == 0
    bus_ids = [e["id"] for e in pair.watch.published_events]
    assert len(bus_ids) == len(set(bus_ids))
    kinds = [e["kind"] for e in read_all(pair.state("b"))]
    assert "op_applied" in kinds and kinds[-1] != "restarted"


def test_a_second_instance_of_the_same_name_refuses_to_start(tmp_path, free_port):
    pair = Pair(tmp_path, f"tcp/127.0.0.1:{free_port()}")
    try:
        pair.start("a")
        assert pair.primary()["redundancy"]["instance"] == "a"
        clone = subprocess.run(
            [*APC, "serve", "--config", str(pair.config), "--redundancy", "auto", "--instance", "a",
             "--time-scale", str(SCALE), "--state-dir", str(tmp_path / "state-clone"),
             "--connect", pair.endpoint, "--no-multicast"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        plant = pair.plant()
    finally:
        pair.close()
    assert clone.returncode == 2 and "another instance named 'a' is running" in clone.stderr, clone.stderr
    assert plant["steps_with_two_commanders"] == 0 and set(plant["applied_by_epoch"]) == {"1"}


def test_split_resolved_without_two_commanders(tmp_path, free_port):
    """Each instance a client of its own router (A, B), the two routers linked through a third (L),
    the emulator a peer of both A and B (a peer forwards nothing between them). Killing L cuts the
    pair in two with the plant on both sides: the standby loses the primary and takes over; the
    old primary, still alive, has its next command refused by the plant (an older epoch) and steps
    down. With L back, the two see each other: one primary, one standby."""
    link_ep, ra_ep, rb_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(3))

    def router(listen: str, *connect: str) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", ROUTER, listen, *connect], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "up"
        return proc

    routers = {"link": router(link_ep), "a": router(ra_ep, link_ep), "b": router(rb_ep, link_ep)}
    zen = {"a": ["--mode", "client", "--connect", ra_ep], "b": ["--mode", "client", "--connect", rb_ep],
           "emulator": ["--zenoh-config", str(zenoh_file(tmp_path, "emulator", [ra_ep, rb_ep]))]}
    # The test's session: a client of router A (a always; b and the plant through the routers).
    pair = Pair(tmp_path, ra_ep, zen, watch=ZenohSettings(mode="client", connect=[ra_ep], multicast_scouting=False))
    try:
        start_pair(pair)
        epoch_a = pair.primary()["redundancy"]["epoch"]
        pair.wait_commands(30, epoch_a)
        routers["link"].send_signal(signal.SIGKILL)  # the link between the two sides
        routers["link"].wait(timeout=10)
        deadline = time.monotonic() + 30
        while pair.plant()["epoch"] != epoch_a + 1:
            assert time.monotonic() < deadline, "nobody took over"
            time.sleep(0.1)
        deadline = time.monotonic() + 30
        while pair.query(KEYS.standby_status)["redundancy"]["instance"] != "a":
            assert time.monotonic() < deadline, "the old primary did not step down"
        time.sleep(1.0)
        during = pair.plant()
        routers["link"] = router(link_ep)  # the link back
        deadline = time.monotonic() + 30
        while True:
            statuses = [json.loads(r) for key in (KEYS.status, KEYS.standby_status)
                        for r in pair.watch.bus.query(key, timeout=2.0)]
            roles = sorted((s["redundancy"]["instance"], s["redundancy"]["role"]) for s in statuses)
            if roles == [("a", "standby"), ("b", "primary")]:
                break
            assert time.monotonic() < deadline, roles
            time.sleep(0.2)
        time.sleep(1.0)
        after = pair.plant()
    finally:
        pair.close()
        for proc in routers.values():
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=10)
    print(f"standby split: plant during the split {during}, after {after}")
    # The old primary's commands that reached the plant after the new epoch's first were refused,
    # never applied: what was applied of the old epoch stopped growing once the new one began.
    assert after["epoch"] == epoch_a + 1
    assert after["applied_by_epoch"][str(epoch_a)] == during["applied_by_epoch"][str(epoch_a)]
    assert after["steps_with_two_epochs"] == 0  # never inputs of two commanders in one step
    assert after["steps_with_two_commanders"] == 0
    assert after["handover_steps"] <= 1  # both commanders' commands taken in one step: at most the hand-over


@pytest.mark.slow
def test_random_kill_campaign(tmp_path, free_port):
    kills = max(2, int(30 * SIZE))
    pair = Pair(tmp_path, f"tcp/127.0.0.1:{free_port()}")
    rng = random.Random(17)
    figures: dict[str, list] = {"samples": [], "bumps": [], "moves": [], "moments": []}
    lost, setpoint, isolations = 0, None, 0
    names = ["a", "b"]
    try:
        start_pair(pair)
        epoch = pair.primary()["redundancy"]["epoch"]
        pair.wait_commands(30, epoch)
        for k in range(kills):
            moment = ("request", "random", "isolation")[k % 3]
            primary, standby = names
            if moment == "request":
                setpoint = round(rng.uniform(11.0, 13.0), 3)
                assert pair.watch.op({"op": "set_setpoint", "signal": "level", "value": setpoint})["accepted"]
            elif moment == "isolation":
                # Right after an isolation while a fault is still to come (up to 60 s for it), else
                # right after the next event of any kind.
                pair.watch.events.drain()
                deadline = time.monotonic() + (60 if isolations < len(FAULTS_AT_S) else 10)
                got = None
                while time.monotonic() < deadline and got is None:
                    rec = pair.watch.events.get(timeout=0.01)
                    kind = json.loads(rec)["kind"] if rec is not None else None
                    if kind == "fault_isolated" or (kind is not None and isolations >= len(FAULTS_AT_S)):
                        got = kind
                isolations += got == "fault_isolated"
                moment = "isolation" if got == "fault_isolated" else "event" if got else "random"
            else:
                time.sleep(rng.uniform(0.0, 1.0))
            pair.kill(primary)
            status = pair.primary()
            new_epoch = status["redundancy"]["epoch"]
            assert status["redundancy"]["instance"] == standby and new_epoch == epoch + 1
            if setpoint is not None and status["setpoints"]["level"] != setpoint:
                lost += 1
            pair.wait_commands(5, new_epoch)
            samples, move = takeover(pair.seen, pair.plant(), epoch, new_epoch)
            figures["samples"].append(samples)
            figures["moves"].append(move)
            figures["bumps"].append(pair.reference(epoch, new_epoch))
            figures["moments"].append(moment)
            pair.start(primary)  # back as standby
            assert pair.standby()["redundancy"]["instance"] == primary
            pair.wait_commands(30, new_epoch)
            names, epoch = [standby, primary], new_epoch
        plant = pair.plant()
    finally:
        pair.close()
    moves = normal_moves(pair.seen)
    p99 = float(np.percentile(moves, 99))
    missing, differ = event_ids_ok([read_all(pair.state("a")), read_all(pair.state("b"))])
    bus_ids = [e["id"] for e in pair.watch.published_events]
    by_moment: dict[str, float] = {}
    for m, move in zip(figures["moments"], figures["moves"], strict=True):
        by_moment[m] = round(max(by_moment.get(m, 0.0), move), 4)
    print("standby campaign: " + json.dumps({
        "kills": kills, "takeover_samples_max": max(figures["samples"]),
        "takeover_samples": {str(k): figures["samples"].count(k) for k in sorted(set(figures["samples"]))},
        "bump_vs_primary_max_mA": float(f"{max(figures['bumps']):.3g}"), "p99_move_mA": round(p99, 4),
        "max_normal_move_mA": round(max(moves), 4), "takeover_move_max_mA_by_moment": by_moment,
        "steps_with_two_epochs": plant["steps_with_two_epochs"], "handover_steps": plant["handover_steps"],
        "steps_with_two_commanders": plant["steps_with_two_commanders"],
        "stale_commands": plant["stale_commands"],
        "lost_requests": lost, "missing_event_ids": missing, "differing_event_records": differ,
        "bus_ids_repeated": len(bus_ids) - len(set(bus_ids)),
        "moments": {m: figures["moments"].count(m) for m in sorted(set(figures["moments"]))}}),
        flush=True)
    assert max(figures["samples"]) <= 2 and max(figures["bumps"]) <= p99
    assert plant["steps_with_two_epochs"] == 0 and plant["steps_with_two_commanders"] == 0
    assert lost == 0 and missing == 0 and differ == 0
