"""Measurement script for issue 28's commissioning figures, over Zenoh: the CSTH emulator and `apc serve` (the
built-in configuration with `start_mode = "commissioning"`) as separate processes on loopback, the switch to
auto by `apc ctl mode auto`; printed, nothing asserted. docs/mpc.md quotes its output.

    PYTHONPATH=. python tests/commissioning_study.py [--scans 300] [--auto-scans 300] [--time-scale 10]

The plant is the CSTH without faults (seed 7; the DCS keeps its outputs at the nominal inputs while the
service proposes). Counted at the emulator (its `plant/<id>/status`, `applied`, queried when the service has
published `--scans` proposals), on `plant/<id>/cmd` and on `apc/<id>/proposed`; then auto: the first command's
move from the read-back of the sample it answers, against the p99 of the moves |Δu| between the commands of
the auto scans after it.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from apc_common.bus import Bus
from apc_common.wire import Command, Keys, Measurement, Proposal, decode
from apc_common.zenoh_settings import ZenohSettings

ROOT = Path(__file__).resolve().parent.parent
INPUTS = ("level_setpoint", "steam_valve")


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _files(work: Path) -> tuple[Path, Path]:
    scenario = work / "plant.toml"
    scenario.write_text('[plant]\nkind = "csth"\nseed = 7\nduration_s = 100000\n')
    config = work / "service.toml"
    text = (ROOT / "examples" / "csth-service.toml").read_text()
    config.write_text(text.replace('period_s = 1.0\n', 'period_s = 1.0\nstart_mode = "commissioning"\n', 1))
    return scenario, config


def _decoded(inbox, model: type) -> list:
    return [decode(model, p) for p in inbox.drain()]


def measure(scans: int, auto_scans: int, scale: float) -> None:
    port, service_port = _port(), _port()
    net = ["--connect", f"tcp/127.0.0.1:{port}", "--no-multicast"]
    # The console connects to the service itself (a query is not routed through a third peer here).
    console = ["--connect", f"tcp/127.0.0.1:{service_port}", "--no-multicast"]
    with tempfile.TemporaryDirectory() as tmp:
        scenario, config = _files(Path(tmp))
        emu = subprocess.Popen([sys.executable, "-m", "plant_emulator.process", "--scenario", str(scenario),
                                "--id", "csth", "--time-scale", str(scale), "--listen", f"tcp/127.0.0.1:{port}",
                                "--no-multicast", "--quiet"], cwd=ROOT)
        bus = Bus(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
        keys = Keys("csth")
        proposed, cmd = bus.subscribe(keys.proposed, maxlen=100_000), bus.subscribe(keys.cmd, maxlen=100_000)
        meas = bus.subscribe(keys.meas, maxlen=100_000)
        serve = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--config", str(config),
                                  "--state-dir", f"{tmp}/state", "--time-scale", str(scale), *net, "--listen",
                                  f"tcp/127.0.0.1:{service_port}", "--quiet",
                                  "--max-scans", str(scans + auto_scans + 5)], cwd=ROOT)
        try:
            proposals, commands, samples = [], [], {}
            while len(proposals) < scans:
                time.sleep(0.05)
                proposals += _decoded(proposed, Proposal)
                commands += _decoded(cmd, Command)
            applied = json.loads(bus.query(keys.plant_status, timeout=5)[0])["applied"]
            samples.update({m.seq: m for m in _decoded(meas, Measurement)})
            ctl = subprocess.run([sys.executable, "-m", "service.cli", "ctl", "--config", str(config), *console,
                                  "--timeout", "20", "mode", "auto"], cwd=ROOT, capture_output=True, text=True)
            serve.wait(timeout=60 + 3 * auto_scans / scale)
            proposals += _decoded(proposed, Proposal)
            after = _decoded(cmd, Command)
            samples.update({m.seq: m for m in _decoded(meas, Measurement)})
        finally:
            bus.close()
            for proc in (serve, emu):
                if proc.poll() is None:
                    proc.terminate()
                    proc.wait(30)
    report(scans, proposals, commands, applied, ctl, after, samples)


def report(scans: int, proposals: list, commands: list, applied: int, ctl: subprocess.CompletedProcess,
           after: list, samples: dict) -> None:
    seqs = [p.seq for p in proposals]
    print(f"commissioning: {len(proposals)} proposals on apc/csth/proposed over seq {seqs[0]}–{seqs[-1]} "
          f"({len(set(seqs))} distinct seqs, {len(seqs) - len(set(seqs))} repeated, "
          f"{seqs[-1] - seqs[0] + 1 - len(set(seqs))} seqs without one); "
          f"{len(commands)} messages on plant/csth/cmd; the emulator's applied count {applied}")
    pm = np.array([[abs(p.values[n] - p.applied[n]) for n in INPUTS] for p in proposals[-100:] if p.applied])
    print(f"the last 100 proposals' moves from the read-backs: p50 "
          f"{dict(zip(INPUTS, np.percentile(pm, 50, axis=0).round(5).tolist(), strict=True))}, p99 "
          f"{dict(zip(INPUTS, np.percentile(pm, 99, axis=0).round(5).tolist(), strict=True))}")
    print(f"apc ctl mode auto: exit {ctl.returncode} {ctl.stdout.strip()} {ctl.stderr.strip()}")
    if len(after) < 3:
        print(f"auto: only {len(after)} commands")
        return
    u = np.array([[c.values[n] for n in INPUTS] for c in after])
    back = samples[after[0].seq].inputs
    first = np.abs(u[0] - np.array([back[n] for n in INPUTS]))
    moves = np.abs(np.diff(u, axis=0))
    p99 = np.percentile(moves, 99, axis=0)
    print(f"auto: {len(after)} commands from seq {after[0].seq}; first move from the read-backs "
          f"{dict(zip(INPUTS, first.round(5).tolist(), strict=True))}; p99 of |Δu| over the {len(moves)} moves "
          f"after it {dict(zip(INPUTS, p99.round(5).tolist(), strict=True))}; max "
          f"{dict(zip(INPUTS, moves.max(axis=0).round(5).tolist(), strict=True))}; "
          f"first ≤ p99: {bool(np.all(first <= p99))}")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scans", type=int, default=300)
    p.add_argument("--auto-scans", type=int, default=300)
    p.add_argument("--time-scale", type=float, default=10.0)
    args = p.parse_args(argv)
    measure(args.scans, args.auto_scans, args.time_scale)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
