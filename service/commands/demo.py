"""`apc demo`: the product end to end — emulator and service as two processes over Zenoh on loopback.

Plays the CSTH sequential-fault scenario (temperature sensor bias 0.4 mA at 400 s, then
steam-valve bias 3 mA at 1000 s) accelerated, printing the plant time every tenth of the run beside
the service's line per isolation, mode change and alarm; stops the service once it has taken the
scenario's last sample, then the plant; writes `OUT/demo.rrd` (open it with `rerun OUT/demo.rrd`) and
`OUT/summary.json` (`{"events": [...], "truth": [...]}`), and prints what the FTCS found beside the
truth. `--realtime` runs at the real 1 s period with
a web viewer served by the service, until Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from plant_emulator.scenario import load_scenario
from service.commands.viewer import rerun_command
from service.config.paths import PROJECT_ROOT, SCENARIOS_DIR
from service.runtime.eventlog import read_all
from service.runtime.retain import RetainedStore

SCENARIO = SCENARIOS_DIR / "csth-sequential.toml"
APC = [sys.executable, "-m", "service.cli"]
OPERATOR_EVENTS = ("fault_isolated", "fault_unisolated", "compensation_applied", "fallback_entered", "fallback_left")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    parser.add_argument("--scenario", type=Path, default=SCENARIO, help="scenario file (default: CSTH sequential)")
    parser.add_argument("--time-scale", type=float, default=20.0, help="speed-up over real time (default 20)")
    parser.add_argument("--realtime", action="store_true", help="real 1 s period, live web viewer, until Ctrl-C")


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    scale = 1.0 if args.realtime else args.time_scale
    period = scenario.plant.build().spec.sample_time_s
    duration = scenario.plant.duration_s
    print(f"demo: {args.scenario.name}, {duration:.0f} s of plant time at ×{scale:g}", flush=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    service = subprocess.Popen(_serve_command(args, out, scale, endpoint), cwd=PROJECT_ROOT)
    time.sleep(2.0)  # let the service declare its subscribers first
    # The plant runs on past the scenario's end (its last state, faults and all) and the service is stopped
    # first, once it has taken the scenario's last sample: a plant that stops first is a plant loss for the
    # service (a fallback and its alarm, retained), which every demo used to end with.
    emulator = subprocess.Popen([*APC, "emulate", "--scenario", str(args.scenario), "--time-scale", str(scale),
                                 "--duration-s", str(duration + 100 * period), "--quiet", "--connect", endpoint,
                                 "--no-multicast"],
                                cwd=PROJECT_ROOT)
    if args.realtime:
        print("demo: web viewer on http://127.0.0.1:9090 — Ctrl-C to stop", flush=True)
    with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C (the processes get it too): stop and report
        _follow(out / "state", math.ceil(duration / period - 1e-9) * period - period, emulator)
    src = _stop(service)
    rc = _stop(emulator)
    if rc != 0 or src != 0:
        print(f"demo: emulator exit {rc}, service exit {src}", file=sys.stderr)
        return 1
    events = [e for e in read_all(out / "state") if e["kind"] in OPERATOR_EVENTS]
    truth = [f.model_dump(mode="json") for f in scenario.faults]
    (out / "summary.json").write_text(json.dumps({"events": events, "truth": truth}, indent=1))
    print_table(events, truth)
    print(f"demo: wrote {out / 'demo.rrd'} (open: {rerun_command()} {out / 'demo.rrd'}) and {out / 'summary.json'}")
    return 0


def _serve_command(args: argparse.Namespace, out: Path, scale: float, endpoint: str) -> list[str]:
    cmd = [*APC, "serve", "--time-scale", str(scale), "--state-dir", str(out / "state"), "--listen", endpoint,
           "--no-multicast"]
    if args.realtime:
        cfg = out / "service.toml"
        cfg.write_text(f'[rerun]\nserve_web = true\nfile = "{(out / "demo.rrd").resolve()}"\n')
        return [*cmd, "--config", str(cfg)]
    return [*cmd, "--rrd", str(out / "demo.rrd")]


def _follow(state: Path, last_sample_s: float, emulator: subprocess.Popen) -> None:
    """Until the service has taken the scenario's last sample (its retained plant time), printing the
    plant time every tenth of the run; or until the emulator stops by itself."""
    shown = 0
    while emulator.poll() is None:
        retained = RetainedStore.read(state / "retained.json")
        t_s = float((retained or {}).get("last_t_s") or 0.0)
        if t_s >= last_sample_s:
            print(f"demo: plant time {t_s:.0f} s, the scenario's last sample: stopping the service, then the plant",
                  flush=True)
            return
        while t_s >= (shown + 1) * last_sample_s / 10:
            shown += 1
            print(f"demo: plant time {t_s:.0f} of {last_sample_s:.0f} s ({10 * shown} %)", flush=True)
        time.sleep(0.2)


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    return proc.wait(timeout=30)


def print_table(events: list[dict[str, Any]], truth: list[dict[str, Any]]) -> None:
    isolated = [e for e in events if e["kind"] == "fault_isolated"]
    in_force = {}  # cumulative compensation per location after the last change (refinements included)
    for e in events:
        if e["kind"] == "compensation_applied":
            in_force[f"{e['location']['type']}:{e['location']['signal']}"] = e["cumulative"]
    head = f"{'fault (truth)':26} {'began':>6} | {'found at':24} {'began':>6} {'confirmed':>9} {'size':>7}"
    print(f"\n{head} {'in force':>8} {'truth':>6}")
    for f in truth:
        where = f"{f['kind'].replace('_bias', '')}:{f['signal']}"
        after = [e for e in isolated if e["confirmed_s"] >= f["at_s"]]
        hit = after[0] if after else None
        if hit is None:
            print(f"{where:26} {f['at_s']:>6.0f} | {'not isolated':24}")
            continue
        found = f"{hit['location']['type']}:{hit['location']['signal']}"
        print(f"{where:26} {f['at_s']:>6.0f} | {found:24} {hit['occurred_s']:>6.0f} {hit['confirmed_s']:>9.0f} "
              f"{hit['magnitude']:>7.3f} {in_force.get(found, 0.0):>8.3f} {f['magnitude']:>6.3f}")
    print(f"\nisolations in all: {len(isolated)}; other operator events: "
          f"{', '.join(sorted({e['kind'] for e in events if e['kind'] != 'fault_isolated'})) or 'none'}\n")
