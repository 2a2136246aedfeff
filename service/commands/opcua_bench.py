"""`apc bridge bench`: the latency the OPC UA bridge adds, each way, with N tags at 1 s.

On loopback, with the shipped bridge defaults (publishing interval 20 ms): an asyncua server in
this process (its own thread) stands for the DCS and writes N output tags each second, all
stamped with the wall time of the write; the bridge runs as its own process (`python -m
service.cli bridge opcua`); this process's Zenoh session receives the samples and answers each with
a command for N inputs.

- DCS value change → Zenoh sample: arrival of the sample here − the source timestamp it carries
  (stamped before the server writes its N tags; the time those writes take is printed too).
- Zenoh command → OPC UA write acknowledged: the server's handling of the command's last input
  write − the Zenoh put (the bridge then reads the values back; that is not counted).

Prints p50/p99/max; asserts nothing. Both ends share this process's clock.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from apc_common.bus import Bus
from apc_common.wire import Command, Keys, Measurement, decode, encode
from apc_common.zenoh_settings import ZenohSettings


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Dcs:
    """The stand-in DCS: an asyncua server on its own event loop thread."""

    def __init__(self, endpoint: str, tags: int) -> None:
        self.endpoint, self.tags = endpoint, tags
        self.write_times: list[float] = []  # server-side handling of every input write
        self.burst_ms: list[float] = []  # how long the stand-in DCS took to write its N outputs
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        from asyncua import Server, ua

        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace("urn:apc-ftcs:bench")
        obj = await server.nodes.objects.add_object(ua.NodeId("bench", idx), "bench")
        outs = [await obj.add_variable(ua.NodeId(f"bench.out.{i}", idx), f"out{i}", 10.0) for i in range(self.tags)]
        for i in range(self.tags):
            node = await obj.add_variable(ua.NodeId(f"bench.in.{i}", idx), f"in{i}", 10.0)
            await node.set_writable()

            def setter(node_data, attr, dv) -> None:
                node_data.attributes[attr].value = dv
                self.write_times.append(time.time())

            server.set_attribute_value_setter(node.nodeid, setter)
        async with server:
            self.ready.set()
            k = 0
            start = time.monotonic()
            while not self.stop.is_set():
                k += 1
                await asyncio.sleep(max(0.0, start + k - time.monotonic()))
                stamp = datetime.now(UTC)
                for i, node in enumerate(outs):
                    value = ua.Variant(10.0 + 0.001 * ((k + i) % 100), ua.VariantType.Double)
                    await server.write_attribute_value(node.nodeid, ua.DataValue(value, SourceTimestamp=stamp))
                self.burst_ms.append((datetime.now(UTC) - stamp).total_seconds() * 1e3)


def _bridge_file(folder: Path, endpoint: str, zenoh_port: int, tags: int) -> Path:
    lines = ['plant_id = "bench"', "period_s = 1.0", "[opcua]", f'endpoint = "{endpoint}"',
             "[zenoh]", 'mode = "peer"', f'listen = ["tcp/127.0.0.1:{zenoh_port}"]', "multicast_scouting = false"]
    for kind in ("out", "in"):
        table = "outputs" if kind == "out" else "inputs"
        for i in range(tags):
            lines += [f"[[{table}]]", f'name = "{kind}{i}"', f'node = "ns=2;s=bench.{kind}.{i}"']
    path = folder / "bridge.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _stats(ms: np.ndarray) -> dict[str, float]:
    if ms.size == 0:
        return {"n": 0}
    p50, p99 = np.percentile(ms, [50, 99])
    return {"n": int(ms.size), "p50_ms": round(float(p50), 2), "p99_ms": round(float(p99), 2),
            "max_ms": round(float(ms.max()), 2)}


def _latencies(up_ms: list[float], puts: list[float], writes: np.ndarray, tags: int,
               burst_ms: list[float]) -> dict[str, Any]:
    """Each way's latency: a sample's arrival after its DCS time stamp, a command's last write acknowledged
    after its put (each command's writes come between its put and the next: commands are a second apart)."""
    down_ms = []
    for k, t_put in enumerate(puts):
        t_next = puts[k + 1] if k + 1 < len(puts) else np.inf
        mine = writes[(writes >= t_put) & (writes < t_next)]
        if mine.size == tags:
            down_ms.append((mine.max() - t_put) * 1e3)
    warm = slice(2, None)  # the first samples include the bridge's and the session's start
    return {"dcs_to_zenoh": _stats(np.array(up_ms[warm])), "zenoh_to_dcs_write": _stats(np.array(down_ms[warm])),
            "dcs_own_writes": _stats(np.array(burst_ms[warm]))}


def run_bench(tags: int, samples: int, as_json: bool) -> int:
    endpoint, zport = f"opc.tcp://127.0.0.1:{_free_port()}/bench/", _free_port()
    dcs = Dcs(endpoint, tags)
    dcs.thread.start()
    dcs.ready.wait(30)
    keys = Keys("bench")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _bridge_file(Path(tmp), endpoint, zport, tags)
        bridge = subprocess.Popen([sys.executable, "-m", "service.cli", "bridge", "opcua", "--config", str(cfg),
                                   "--quiet"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            bus = Bus(ZenohSettings(connect=[f"tcp/127.0.0.1:{zport}"], multicast_scouting=False))
            inbox = bus.subscribe(keys.meas, maxlen=1000)
            cmd_pub = bus.publisher(keys.cmd)
            up_ms, puts = [], []
            deadline = time.monotonic() + samples + 60
            while len(up_ms) < samples and time.monotonic() < deadline:
                payload = inbox.get(timeout=1.0)
                if payload is None:
                    continue
                arrived = time.time()
                m = decode(Measurement, payload)
                if len(m.values) < tags:
                    continue  # a partial sample from the bridge's start
                up_ms.append((arrived - m.t_s) * 1e3)
                values = {f"in{i}": 10.0 + 0.001 * ((m.seq + i) % 100) for i in range(tags)}
                puts.append(time.time())
                cmd_pub.put(encode(Command(plant_id="bench", seq=m.seq, t_s=m.t_s, values=values, source="bench")))
            time.sleep(0.5)
            bus.close()
        finally:
            bridge.terminate()
            bridge.wait(10)
            dcs.stop.set()
    result = {"tags": tags, "samples": len(up_ms)} | _latencies(up_ms, puts, np.array(dcs.write_times), tags,
                                                             dcs.burst_ms)
    if as_json:
        print(json.dumps(result))
        return 0
    print(f"bridge latency, {tags} outputs and {tags} inputs at 1 s, {len(up_ms)} samples (loopback):")
    for name, label in (("dcs_to_zenoh", "DCS value change → Zenoh sample"),
                        ("zenoh_to_dcs_write", "Zenoh command → OPC UA write acknowledged"),
                        ("dcs_own_writes", "(of the first: the stand-in DCS's own writes)")):
        s = result[name]
        if s["n"]:
            print(f"  {label:44} p50 {s['p50_ms']:7.2f} ms  p99 {s['p99_ms']:7.2f} ms  max {s['max_ms']:7.2f} ms"
                  f"  (n={s['n']})")
        else:
            print(f"  {label:44} no measurement")
    return 0
