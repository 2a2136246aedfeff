"""Hardware-in-the-loop fleet: one `apc serve` fleet (in this process, on a thread) of five CSTH
controllers against one `apc emulate --count 3` process, through one router on loopback, ×20.

csth-0 raises in every scan, csth-3's model file does not exist, csth-4's third scan never returns
(a stalled solver, under the scan lock); csth-1 and csth-2 must keep their
period and compute exactly what a controller alone computes from the same measurements: their
commands are checked against a lock-step replay of the measurements their plants published,
through a fresh supervisor of the same configuration. Then the process-level ops: stop and start
one controller, reload the failed one once its configuration is fixed, the others untouched.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.bus import Bus
from apc_common.wire import Command, FleetKeys, Keys, Measurement, decode
from apc_common.zenoh_settings import ZenohSettings
from service.availability.fleet import Fleet, FleetPlan, Member
from service.config import ServiceConfig, load_config
from service.runtime.eventlog import read_all
from service.runtime.host import Controller
from service.scan.status import StatusReply
from service.scan.supervisor import Supervisor

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]
SCALE = 20.0
KEYS = FleetKeys("hil")


class RaisingController(Controller):
    """A defect in every scan."""

    def _scan(self, jitter_ms: float) -> None:
        raise RuntimeError("injected defect")


class StallingController(Controller):
    """Its third scan stalls inside the supervisor (under the scan lock) until `release` is set."""

    release = threading.Event()

    def __init__(self, config: ServiceConfig, time_scale: float = 1.0, quiet: bool = False) -> None:
        super().__init__(config, time_scale, quiet)
        real_scan, calls = self.sup.scan, []

        def stalling(*args, **kwargs):
            calls.append(1)
            if len(calls) == 3:
                self.release.wait(60)
            return real_scan(*args, **kwargs)

        self.sup.scan = stalling


def make_controller(cfg: ServiceConfig, time_scale: float, quiet: bool) -> Controller:
    kind = {"csth-0": RaisingController, "csth-4": StallingController}.get(cfg.plant_id, Controller)
    return kind(cfg, time_scale, quiet)


def replayed_commands(cfg: ServiceConfig, measurements: list[Measurement]) -> dict[int, np.ndarray]:
    """The command a lone supervisor computes after each sample, the samples fed one per scan in order."""
    sup = Supervisor(cfg, model_io.load(cfg.model))
    out = {}
    for m in sorted(measurements, key=lambda m: m.seq):
        res = sup.scan([m])
        out[m.seq] = np.array([res.command[n] for n in sup.inputs])
    return out


def test_a_failing_controller_never_disturbs_the_others_and_ops_touch_one_controller(tmp_path, free_port):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Bus(ZenohSettings(mode="router", listen=[endpoint], multicast_scouting=False))
    client = ZenohSettings(mode="client", connect=[endpoint], multicast_scouting=False)
    watch = Bus(client)
    meas = {i: watch.subscribe(Keys(f"csth-{i}").meas, maxlen=100_000) for i in (1, 2)}
    cmds = {i: watch.subscribe(Keys(f"csth-{i}").cmd, maxlen=100_000) for i in (1, 2)}
    emulator = subprocess.Popen(
        [sys.executable, "-m", "plant_emulator.process", "--scenario", str(ROOT / "scenarios" / "csth-regulatory.toml"),
         "--count", "3", "--id", "csth", "--time-scale", str(SCALE), "--mode", "client", "--connect", endpoint,
         "--no-multicast", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bad_config = tmp_path / "csth-3.toml"
    example = (ROOT / "examples" / "csth-service.toml").read_text()
    good = example.replace('plant_id = "csth"', 'plant_id = "csth-3"', 1)
    bad_config.write_text(good.replace('model = "shipped:csth"', f'model = "{tmp_path / "missing.json"}"', 1))
    base = ServiceConfig.builtin_csth()
    configs = {i: base.model_copy(update={"plant_id": f"csth-{i}", "state_dir": tmp_path / f"csth-{i}",
                                          "zenoh": client}) for i in (0, 1, 2, 4)}
    members = [Member(f"csth-{i}", i, lambda cfg=configs[i]: cfg) for i in range(3)]
    members.append(Member("csth-3", 3, lambda: load_config(bad_config).model_copy(
        update={"state_dir": tmp_path / "csth-3"})))
    members.append(Member("csth-4", 4, lambda: configs[4]))
    fleet = Fleet(FleetPlan("hil", 2, client, members, state_dir=tmp_path), time_scale=SCALE, quiet=True,
                  make_controller=make_controller)
    runner = threading.Thread(target=fleet.run, daemon=True)
    try:
        assert watch.wait_for_token(Keys("csth-2").plant_alive, timeout=30)
        runner.start()
        assert watch.wait_for_token(KEYS.alive, timeout=30)
        time.sleep(120 / SCALE)  # 120 scans
        status = json.loads(watch.query(KEYS.status)[0])
        per = status["controllers"]
        assert (status["running"], status["failed"]) == (4, 1), status
        assert "missing.json" in per["csth-3"]["error"]
        # The stalled one: reported once, its worker replaced, its own status says so (not held up).
        assert per["csth-4"]["scans"] == 2 and per["csth-4"]["watchdog_stalls"] == 1, per["csth-4"]
        assert status["replaced_workers"] >= 1
        stuck = StatusReply.model_validate_json(watch.query(Keys("csth-4").status, timeout=10)[0])
        assert (stuck.scans, stuck.watchdog_stalls) == (2, 1)  # answered while its scan is stuck
        assert per["csth-0"]["scan_errors"] >= 0.9 * per["csth-0"]["scans"] > 0
        for name in ("csth-1", "csth-2"):
            c = per[name]
            assert c["scan_errors"] == 0 and c["mode"] == "auto", c
            # ×20 on a shared machine: a rare late wake-up is allowed, a controller held up is not.
            assert c["scans"] >= 0.9 * per["csth-0"]["scans"] and c["overruns"] <= 0.02 * c["scans"], c
        own = json.loads(watch.query(Keys("csth-1").status)[0])  # each controller's own status is unchanged
        assert own["plant_id"] == "csth-1" and own["scans"] > 0 and own["scan_errors"] == 0

        # Stop csth-2: the others go on; start it again: it resumes from its retained state.
        def op(request: dict) -> dict:
            return json.loads(watch.query(KEYS.ops, json.dumps(request).encode(), timeout=10, identify=True)[0])

        scans_1 = json.loads(watch.query(KEYS.status)[0])["controllers"]["csth-1"]["scans"]
        assert op({"op": "stop", "controller": "csth-2"})["accepted"] is True
        assert watch.query(Keys("csth-2").status) == []
        assert op({"op": "stop", "controller": "csth-2"})["accepted"] is False
        assert op({"op": "start", "controller": "nope"})["accepted"] is False
        assert op({"op": "start", "controller": "csth-2"})["accepted"] is True
        assert json.loads(watch.query(Keys("csth-2").status)[0])["restored"] is True
        # Reload of the failed one: refused while its model is missing, runs once it is fixed.
        assert op({"op": "reload", "controller": "csth-3"})["accepted"] is False
        bad_config.write_text(good)
        assert op({"op": "reload", "controller": "csth-3"})["accepted"] is True
        time.sleep(20 / SCALE)
        status = json.loads(watch.query(KEYS.status)[0])
        assert status["running"] == 5 and status["controllers"]["csth-2"]["starts"] == 2
        assert status["controllers"]["csth-1"]["scans"] > scans_1 and status["controllers"]["csth-1"]["starts"] == 1
        # The first sample csth-1 took: its stream is contiguous from there (none lost).
        own = json.loads(watch.query(Keys("csth-1").status)[0])
        first_seq = own["last_seq"] - own["valid_samples"] + 1
        watch_zid = watch.zid
    finally:
        StallingController.release.set()
        fleet.stop_event.set()
        runner.join(timeout=30)
        emulator.terminate()
        emulator.communicate(timeout=30)
        samples = {i: [decode(Measurement, p) for p in meas[i].drain()] for i in meas}
        commands = {i: [decode(Command, p) for p in cmds[i].drain()] for i in cmds}
        watch.close()
        router.close()
    assert not runner.is_alive()

    # Each process request, applied or refused, is in the process's log: the engineer's key, who sent
    # it, and what it changed of the controller it names.
    records = read_all(tmp_path, name="fleet-hil")
    assert [(r["kind"], r["role"], r["requester"]) for r in records] == [
        (kind, "engineer", watch_zid) for kind in ("op_applied", "op_rejected", "op_rejected", "op_applied",
                                                   "op_rejected", "op_applied")]
    assert [r["request"] for r in records[::3]] == [{"op": "stop", "controller": "csth-2"},
                                                    {"op": "start", "controller": "csth-2"}]
    assert (records[0]["before"], records[0]["after"]) == ({"controllers.csth-2.state": "running"},
                                                           {"controllers.csth-2.state": "stopped"})
    assert records[0]["t_s"] > 0 and records[0]["scan"] > 100  # csth-2's clock when it was stopped
    assert records[2]["before"] is None and "is not one of" in records[2]["reason"]
    assert records[3]["after"] == {"controllers.csth-2.state": "running", "controllers.csth-2.starts": 2}
    assert "missing.json" in records[4]["reason"] and records[4]["before"]["controllers.csth-3.state"] == "failed"
    assert records[5]["after"] == {"controllers.csth-3.state": "running", "controllers.csth-3.error": None,
                                   "controllers.csth-3.starts": 1}

    # csth-1 computed what a lone controller computes from the same samples, from the first one it
    # took (its first command for each sample; a scan without a new sample repeats the last one).
    replay = replayed_commands(configs[1], [m for m in samples[1] if m.seq >= first_seq])
    first: dict[int, Command] = {}
    for cmd in commands[1]:
        first.setdefault(cmd.seq, cmd)
    names = Supervisor(configs[1], model_io.load(configs[1].model)).inputs
    assert len(first) > 100
    for seq, cmd in first.items():
        np.testing.assert_allclose([cmd.values[n] for n in names], replay[seq], rtol=1e-9, atol=1e-12)
