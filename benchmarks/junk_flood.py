"""The junk flood of issue 25, measured: a router, the service and the CSTH emulator as processes on
loopback, and an unauthenticated peer flooding `plant/csth/meas` with small junk through the router.

    .venv/bin/python benchmarks/junk_flood.py [--rate 49000] [--seconds 10] [--time-scale 20] [--mode client]

The flooder publishes, in turn, `x`, `{}`, broken JSON and a sample of another plant id, at `--rate`
messages/s (0: as fast as it can), with Zenoh's default QoS, as anyone on the open profile could. Meanwhile
this script queries `apc/csth/status` every 50 ms from its own session through the router (its query and the
reply at default QoS too: what a script of an operator would do) and counts what the service did. It
prints one JSON line of figures: junk sent, status queries answered during the flood and their latency
(p50, p99, max), fallbacks, scans without a valid sample, the plant's samples published and taken, and
the junk the service counted refused. Needs two free cores to mean what it says; run it as it is, no
pytest (timing goals are not unit tests).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's code, not an installed one: copied into an older checkout, it
try:  # measures that one (before the link sizes existed, the router keeps Zenoh's defaults)
    from apc_common.zenoh_settings import BATCH_BYTES, TCP_BUFFER_BYTES
except ImportError:
    BATCH_BYTES = TCP_BUFFER_BYTES = 0
APC = [sys.executable, "-m", "service.cli"]
FLOODER = """
import json, sys, time, zenoh
endpoint, key, seconds, rate = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [endpoint]},
                                           "scouting": {"multicast": {"enabled": False}}}))
session = zenoh.open(conf)
pub = session.declare_publisher(key)
junk = [b"x", b"{}", b'{"plant_id": "csth", "seq": ', b'{"plant_id":"other","seq":1,"t_s":1,"values":{}}']
print("ready", flush=True)
sys.stdin.readline()  # go
start = time.monotonic()
end, n = start + seconds, 0
while (now := time.monotonic()) < end:
    if rate > 0 and n > rate * (now - start):
        time.sleep(0.0005)
        continue
    for j in junk:
        pub.put(j)
    n += len(junk)
print(n, flush=True)
session.close()
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(cmd: list[str], **kw: object) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=ROOT, text=True, **kw)  # type: ignore[call-overload]


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


def measure(args: argparse.Namespace, work: Path) -> dict[str, object]:
    from apc_common.bus import Bus
    from apc_common.wire import Keys, Truth, decode
    from apc_common.zenoh_settings import ZenohSettings
    from service.runtime.eventlog import read_all

    keys = Keys("csth")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router_conf = work / "router.json5"
    router = {"mode": "router", "listen": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
    if args.router_buffers and BATCH_BYTES:  # as docker/zenoh/zenoh-router.json5 (docs/reliability.md)
        router["transport"] = {"link": {"tcp": {"so_sndbuf": args.router_buffers, "so_rcvbuf": args.router_buffers},
                                        "tx": {"batch_size": args.router_batch or BATCH_BYTES}}}
    if args.router_downsample:  # the router's own defence per key: at most this rate of puts on any meas key
        router["downsampling"] = [{"id": "meas", "flows": ["egress"], "messages": ["put"],
                                   "rules": [{"key_expr": "plant/*/meas", "freq": args.router_downsample}]}]
    router_conf.write_text(json.dumps(router))
    procs = [start([sys.executable, str(ROOT / "docker" / "zenoh_router.py"), "--config", str(router_conf)],
                   stdout=subprocess.DEVNULL)]
    time.sleep(1.0)
    net = ["--mode", args.mode, "--connect", endpoint, "--no-multicast"]
    if args.zenoh_config:
        net += ["--zenoh-config", args.zenoh_config]
    scale = str(args.time_scale)
    procs.append(start([*APC, "serve", "--time-scale", scale, "--state-dir", str(work / "state"), "--quiet", *net]))
    procs.append(start([*APC, "emulate", "--scenario", str(ROOT / "scenarios" / "csth-sequential.toml"),
                        "--duration-s", "100000", "--time-scale", scale, "--quiet", *net],
                       stdout=subprocess.DEVNULL))
    bus = Bus(ZenohSettings(mode="client", connect=[endpoint], multicast_scouting=False))
    truths = bus.subscribe(keys.truth, maxlen=1_000_000)
    try:
        status = wait_status(bus, keys, 60.0)
        while status["plant_time_s"] < 20:  # the loop runs (and has settled a little)
            time.sleep(0.2)
            status = wait_status(bus, keys, 10.0)
        flooder = start([sys.executable, "-c", FLOODER, endpoint, keys.meas, str(args.seconds), str(args.rate)],
                        stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert flooder.stdout.readline().strip() == "ready"
        before = wait_status(bus, keys, 10.0)
        seq0 = [decode(Truth, p) for p in truths.drain()][-1].seq
        flooder.stdin.write("go\n")
        flooder.stdin.flush()
        latencies, answered, end = [], 0, time.monotonic() + args.seconds
        while time.monotonic() < end:
            t0 = time.monotonic()
            replies = bus.query(keys.status, timeout=2.0)
            latencies.append(time.monotonic() - t0)
            answered += bool(replies)
            time.sleep(0.05)
        sent = int(flooder.stdout.readline().strip() or 0)
        flooder.wait(timeout=20)
        time.sleep(2 * 1.0 / args.time_scale + 0.5)  # the last scans of the flood
        after = wait_status(bus, keys, 30.0)
        seq1 = [decode(Truth, p) for p in truths.drain()][-1].seq
    finally:
        bus.close()
        for proc in (procs[1], procs[2], procs[0]):  # the service first: a plant gone first is a fallback
            stop(proc)
    lat = np.array(latencies) * 1e3
    refused = {k: after["rejected"].get(k, 0) - before["rejected"].get(k, 0) for k in after["rejected"]}
    return {"mode": args.mode, "time_scale": args.time_scale, "seconds": args.seconds, "junk_sent": sent,
            "junk_rate_per_s": round(sent / args.seconds), "status_queries": len(lat), "status_answered": answered,
            "status_p50_ms": round(float(np.median(lat)), 1), "status_p99_ms": round(float(np.percentile(lat, 99)), 1),
            "status_max_ms": round(float(lat.max()), 1),
            "fallbacks": sum(e["kind"] == "fallback_entered" and before["scans"] < e["scan"] <= after["scans"]
                             for e in read_all(work / "state")),
            "scans": after["scans"] - before["scans"],
            "scans_without_valid_sample": after["late_samples"] - before["late_samples"],
            "plant_samples": seq1 - seq0, "samples_taken": after["valid_samples"] - before["valid_samples"],
            "junk_refused_by_service": sum(refused.values()), "refused": refused, "load_average": os.getloadavg()[0]}


def wait_status(bus: object, keys: object, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        replies = bus.query(keys.status, timeout=1.0)  # type: ignore[attr-defined]
        if replies:
            return json.loads(replies[0])
        time.sleep(0.1)
    raise SystemExit("no status reply")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=49_000, help="junk messages/s (0: as fast as it can)")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--time-scale", type=float, default=20.0)
    parser.add_argument("--mode", choices=("peer", "client"), default="client",
                        help="the service's and the emulator's Zenoh mode (the flooder is a peer)")
    parser.add_argument("--zenoh-config", help="a Zenoh config file for the service and the emulator")
    parser.add_argument("--router-buffers", type=int, default=TCP_BUFFER_BYTES,
                        help="the router's TCP socket buffers, bytes, with batches of BATCH_BYTES (0: Zenoh's and "
                             "the kernel's defaults, as zenohd's)")
    parser.add_argument("--router-batch", type=int, default=0, help="the router's batch size, bytes (0: BATCH_BYTES)")
    parser.add_argument("--router-downsample", type=float, default=0.0, metavar="HZ",
                        help="the router forwards at most HZ puts per second on plant/*/meas (0: no downsampling)")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="apc-flood-"))
    try:
        print(json.dumps(measure(args, work)), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
