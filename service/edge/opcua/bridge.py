"""`apc bridge opcua`: the gateway process between a plant's OPC UA server and the Zenoh bus.

Outputs: one subscription (data changes of every mapped output node) → `SampleAssembler` →
`Measurement` on `plant/<id>/meas`. Inputs: each `Command` on `plant/<id>/cmd` that the
`CommandGate` lets through is written in one Write request, then read back in one Read; a
refused write (a Bad status from the server), a failed one (no answer, lost session) and a
read-back that differs are published as `BridgeEvent`s on `bridge/<id>/events`.

The session is supervised: a lost connection (socket closed, the periodic server-state read
failing, a session timeout) closes it, and the bridge reconnects with exponential back-off.
A new session forgets every earlier sample, so no command computed before the loss is written.
Commands of a hot-standby pair carry an epoch: one older than the newest written is never written
(`apc_common.fence.EpochFence` in the gateway, the emulator's rule), counted as `cmd_stale_epoch` and reported
on `plant/<id>/stale`, so the old commander steps down. Like the emulator it answers
`plant/<id>/status` with the fence's counters (newest epoch, the published samples — the plant's
steps — on which each epoch's commands were written): a pair's standby reads there whether the
newest commander is alive (docs/availability.md).
The bridge holds `bridge/<id>/alive` while it runs and answers `bridge/<id>/status`.
SIGINT/SIGTERM stop it (exit 0); a bad bridge file or Zenoh setting exits 2.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import threading
import time
from collections import Counter
from datetime import datetime
from typing import Any

from asyncua import Client, ua
from asyncua.common.node import Node

from apc_common.bus import Bus
from apc_common.gateway import PlantGateway, SampleGate
from apc_common.wire import Command, Keys, StaleCommand, encode
from service.edge.opcua.config import BridgeConfig
from service.edge.opcua.mapping import READBACK, SampleAssembler, raw_writes
from service.edge.opcua.messages import BridgeEvent, BridgeKeys

SECURITY_POLICY = "Basic256Sha256"
MESSAGE_MODES = {"sign": ua.MessageSecurityMode.Sign, "sign_encrypt": ua.MessageSecurityMode.SignAndEncrypt}


def _unix(stamp: datetime | None) -> float | None:
    return None if stamp is None else stamp.timestamp()


class SessionLostError(Exception):
    """The OPC UA session ended (reported by asyncua's connection supervisor)."""


class Bridge:
    def __init__(self, config: BridgeConfig) -> None:
        self.config = config
        self.keys = Keys(config.plant_id, config.namespace)
        self.bridge_keys = BridgeKeys(config.plant_id, config.namespace)
        self.assembler = SampleAssembler(config)
        # The plant half of the contract (apc_common.gateway): the sample gate, the epoch fence, the inputs'
        # rate limits; its stale notices go out on plant/<id>/stale (`_open_bus`).
        self.gateway = PlantGateway(config.plant_id, [m.name for m in config.inputs],
                                    {m.name: m.rate_limit for m in config.inputs if m.rate_limit is not None},
                                    SampleGate(config.period_wall_s), on_stale=self._stale)
        self._written: dict[str, float] = {}  # each input's value last written and acknowledged
        self.counts: Counter[str] = Counter()
        self.connected = False
        self.last_error = ""
        self._input_nodes: dict[str, Node] = {}
        self._opened = False  # whether the current session attempt got as far as subscribing
        self._lock = threading.Lock()  # the counters are read by the status queryable's thread

    # -- Zenoh side ---------------------------------------------------------------------------

    def _open_bus(self) -> None:
        self.bus = Bus(self.config.zenoh)
        self.meas_pub = self.bus.publisher(self.keys.meas)
        self.events_pub = self.bus.publisher(self.bridge_keys.events)
        self.cmd_inbox = self.bus.subscribe(self.keys.cmd, maxlen=64)
        self.stale_pub = self.bus.publisher(self.keys.stale)
        self.bus.queryable(self.bridge_keys.status, lambda _p: json.dumps(self.status()).encode())
        self.bus.queryable(self.keys.plant_status, lambda _p: json.dumps(self.plant_status()).encode())
        self.bus.token(self.bridge_keys.alive)

    def status(self) -> dict[str, Any]:
        g = self.gateway.counters()
        refused = {f"cmd_{reason}": n for reason, n in g["rejected"].items()}
        refused |= {k: v for k, v in (("cmd_other_plant", g["other_plant"]), ("cmd_stale_epoch", g["stale_commands"]),
                                      ("cmd_rate_limited", g["rate_limited"])) if v}
        with self._lock:
            return {"connected": self.connected, "samples": self.assembler.seq, "counts": dict(self.counts) | refused,
                    "invalid": dict(self.assembler.invalid), "last_error": self.last_error,
                    "cmd_dropped": self.cmd_inbox.dropped}

    def plant_status(self) -> dict[str, Any]:
        """What `plant/<id>/status` answers: the gateway's counters, as the emulator's."""
        return self.gateway.counters()

    def _stale(self, notice: StaleCommand) -> None:
        self.stale_pub.put(encode(notice))

    def _count(self, what: str, n: int = 1) -> None:
        with self._lock:
            self.counts[what] += n

    def _event(self, kind: str, level: str, **fields: Any) -> None:
        ev = BridgeEvent(kind=kind, plant_id=self.config.plant_id, wall_time=time.time(), level=level, **fields)
        self.events_pub.put(encode(ev))
        self._count(f"event_{kind}")

    # -- OPC UA side --------------------------------------------------------------------------

    async def new_client(self) -> Client:
        """An asyncua client set up from the bridge file (security, identity, timeouts), not connected."""
        o = self.config.opcua
        client = Client(o.endpoint, timeout=o.request_timeout_s, watchdog_intervall=o.health_check_s)
        client.application_uri = o.application_uri
        client.name = client.description = "apc-ftcs OPC UA bridge"
        client.session_timeout = int(o.session_timeout_s * 1000)
        sec = o.security
        if sec.mode != "none":
            await client.set_security_string(
                ",".join(str(p) for p in (SECURITY_POLICY, "Sign" if sec.mode == "sign" else "SignAndEncrypt",
                                          sec.certificate, sec.private_key, *(
                                              [sec.server_certificate] if sec.server_certificate else [])))
            )
        if sec.user is not None:
            client.set_user(sec.user)
            password = sec.resolved_password()
            if password is not None:
                client.set_password(password)
        return client

    def _on_change(self, name: str, dv: ua.DataValue) -> None:
        code = dv.StatusCode.value if dv.StatusCode is not None else 0
        value = dv.Value.Value if dv.Value is not None else None
        msg = self.assembler.report(name, value, code, _unix(dv.SourceTimestamp), time.time())
        if msg is not None:
            self._publish(msg)

    def _publish(self, msg: Any) -> None:
        self.meas_pub.put(encode(msg))
        # A published sample closes a plant step on the inputs written so far.
        self.gateway.step_done(msg, self._written, time.time())
        self._count("samples_published")

    async def _session(self, stop: asyncio.Event, commands: asyncio.Queue[bytes]) -> None:
        """One server session, until it is lost (raises) or `stop` is set (returns)."""
        client = await self.new_client()
        lost: asyncio.Queue[Exception] = asyncio.Queue()

        async def on_lost(exc: Exception) -> None:
            lost.put_nowait(exc)

        client.connection_lost_callback = on_lost
        # The outputs, and the read-backs of the inputs that have one (reported with the outputs).
        watched = [(m.node, m.name) for m in self.config.outputs]
        watched += [(m.readback, READBACK + m.name) for m in self.config.inputs if m.readback is not None]
        nodes = [client.get_node(node) for node, _ in watched]
        names = {n.nodeid.to_string(): name for n, (_, name) in zip(nodes, watched, strict=True)}
        bridge = self

        class Handler:
            def datachange_notification(self, node: Node, _val: Any, data: Any) -> None:
                bridge._on_change(names[node.nodeid.to_string()], data.monitored_item.Value)

            def status_change_notification(self, status: ua.StatusChangeNotification) -> None:
                # The server ended the subscription (e.g. BadTimeout): as good as a lost session.
                if not status.Status.is_good():
                    lost.put_nowait(SessionLostError(f"subscription status {status.Status.name}"))

        o = self.config.opcua
        try:
            await client.connect()
            sub = await client.create_subscription(o.publishing_interval_ms, Handler())
            handles = await sub.subscribe_data_change(nodes, sampling_interval=o.sampling_interval_ms)
            bad = [node for (node, _), h in zip(watched, handles, strict=True) if isinstance(h, ua.StatusCode)]
            if bad:
                raise SessionLostError(f"cannot monitor {bad}")
            self._input_nodes = {m.name: client.get_node(m.node) for m in self.config.inputs}
            await self._read_inputs_in_force(client)
            self.gateway.new_session()
            self.assembler.reset()
            with self._lock:
                self.connected, self.last_error = True, ""
            self._opened = True
            self._event("server_connected", "INFO", detail=o.endpoint)
            await self._serve(client, stop, commands, lost)
        finally:
            with self._lock:
                self.connected = False
            self.gateway.new_session()
            self.assembler.reset()
            # When the server is gone already there is nothing to close politely.
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.disconnect(), timeout=self.config.opcua.request_timeout_s)

    async def _serve(self, client: Client, stop: asyncio.Event, commands: asyncio.Queue[bytes],
                     lost: asyncio.Queue[Exception]) -> None:
        """The open session: write each command as it arrives, send out a sample its silent outputs left
        incomplete once a period has passed; raises SessionLostError when the session ends."""
        tick = self.config.period_wall_s / 4
        while not stop.is_set():
            if not lost.empty():
                raise SessionLostError(repr(lost.get_nowait()))
            try:
                payload = await asyncio.wait_for(commands.get(), timeout=tick)
            except TimeoutError:
                payload = None
            if payload is not None:
                await self._command(client, payload)
            expired = self.assembler.expire(time.time())
            if expired is not None:
                self._publish(expired)

    async def _command(self, client: Client, payload: bytes) -> None:
        # Decoding, the sample gate (never written: computed from data too old), the epoch fence (an older
        # commander of a pair: never written) and the rate limits are the gateway's; it counts what it refused.
        cmd = self.gateway.admit(payload, time.time())
        if cmd is None:
            return
        writes, _ = raw_writes(cmd, self.config.inputs)
        written_values = {n: raw * m.scale + m.offset for n, (m, raw) in writes.items()}
        names = list(writes)
        try:
            results = await self._write(client, names, [raw for _, raw in writes.values()])
        except Exception as err:  # no answer: the session is failing; the supervisor will tell
            for n in names:
                self._event("write_failed", "ERROR", input=n, value=cmd.values[n], cmd_seq=cmd.seq,
                            detail=f"{type(err).__name__}: {err}")
            return
        written = []
        for n, res in zip(names, results, strict=True):
            if res.is_good():
                written.append(n)
            else:
                self._event("write_refused", "ERROR", input=n, value=cmd.values[n], cmd_seq=cmd.seq,
                            status=res.name, detail=res.doc or "")
        self._count("writes_acknowledged", len(written))  # node writes; commands_written counts commands
        self._count("commands_written", int(bool(written)))
        self.gateway.applied(written, cmd)
        self._written |= {n: written_values[n] for n in written}
        if written:
            await self._read_back(client, cmd, written, writes)

    async def _read_inputs_in_force(self, client: Client) -> None:
        """A new session: the inputs' values as the server holds them, the base of their rate limit until
        the first sample (a first write after a (re)connection is limited too)."""
        maps = [m for m in self.config.inputs if m.rate_limit is not None]
        if not maps:
            return
        dvs = await client.read_attributes([self._input_nodes[m.name] for m in maps])
        held = {}
        for m, dv in zip(maps, dvs, strict=True):
            raw = dv.Value.Value if dv.Value is not None else None
            if (dv.StatusCode is None or dv.StatusCode.is_good()) and isinstance(raw, int | float):
                held[m.name] = raw * m.scale + m.offset
        self._written = dict(held)
        self.gateway.hold(held)

    async def _write(self, client: Client, names: list[str], raws: list[float]) -> list[ua.StatusCode]:
        """One Write request for all inputs. Some servers refuse a whole request for one bad item
        (a service fault): then each input is written alone, so that only the refused ones fail."""
        def dv(raw: float) -> ua.DataValue:
            return ua.DataValue(ua.Variant(raw, ua.VariantType.Double))

        nodes = [self._input_nodes[n] for n in names]
        try:
            return await client.write_values(nodes, [dv(r) for r in raws], raise_on_partial_error=False)
        except ua.UaStatusCodeError as err:
            if len(nodes) == 1:
                return [ua.StatusCode(err.code)]
        results = []
        for node, raw in zip(nodes, raws, strict=True):
            try:
                results += await client.write_values([node], [dv(raw)], raise_on_partial_error=False)
            except ua.UaStatusCodeError as err:
                results.append(ua.StatusCode(err.code))
        return results

    async def _read_back(self, client: Client, cmd: Command, names: list[str],
                         writes: dict[str, tuple[Any, float]]) -> None:
        try:
            dvs = await client.read_attributes([self._input_nodes[n] for n in names])
        except Exception as err:
            for n in names:
                self._event("write_failed", "ERROR", input=n, value=cmd.values[n], cmd_seq=cmd.seq,
                            detail=f"read-back failed: {type(err).__name__}: {err}")
            return
        for n, dv in zip(names, dvs, strict=True):
            m, written = writes[n]
            raw = dv.Value.Value if dv.Value is not None else None
            good = dv.StatusCode is None or dv.StatusCode.is_good()
            back = raw * m.scale + m.offset if good and isinstance(raw, int | float) else None
            value = written * m.scale + m.offset  # what was written (a rate-limited command: not the command)
            if back is None or abs(back - value) > m.readback_tolerance:
                self._event("readback_mismatch", "WARNING", input=n, value=value, cmd_seq=cmd.seq,
                            status=None if dv.StatusCode is None else dv.StatusCode.name,
                            detail=f"read back {back!r}")

    # -- the process --------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> int:
        self._open_bus()
        loop = asyncio.get_running_loop()
        commands: asyncio.Queue[bytes] = asyncio.Queue(maxsize=64)

        def forward() -> None:  # Zenoh's inbox → the event loop, as soon as a command arrives
            while not stop.is_set():
                payload = self.cmd_inbox.get(timeout=0.1)
                if payload is not None:
                    loop.call_soon_threadsafe(_put_latest, commands, payload)

        forwarder = threading.Thread(target=forward, name="bridge-cmd", daemon=True)
        forwarder.start()
        delay = self.config.opcua.reconnect.initial_s
        try:
            while not stop.is_set():
                self._opened = False
                try:
                    await self._session(stop, commands)
                except Exception as err:
                    with self._lock:
                        self.last_error = f"{type(err).__name__}: {err}"
                    if self._opened:  # a session that worked: report it, back off from the beginning
                        self._event("server_lost", "ERROR", detail=self.last_error)
                        delay = self.config.opcua.reconnect.initial_s
                    self._count("sessions_lost" if self._opened else "connect_failures")
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stop.wait(), timeout=delay)
                    delay = min(2 * delay, self.config.opcua.reconnect.max_s)
        finally:
            stop.set()
            forwarder.join(timeout=2)
            self.bus.close()
        return 0


def _put_latest(queue: asyncio.Queue[bytes], payload: bytes) -> None:
    """Queue a command; when full the oldest goes (a newer command supersedes it anyway)."""
    if queue.full():
        queue.get_nowait()
    queue.put_nowait(payload)


def run_bridge(config: BridgeConfig, quiet: bool = False) -> int:
    # asyncua logs a traceback for every lost connection; the bridge reports those itself (events,
    # status, its exit summary), so only the library's critical messages are kept.
    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    bridge = Bridge(config)

    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if not quiet:
            print(f"bridging {config.opcua.endpoint} as {config.plant_id!r}: {len(config.outputs)} outputs, "
                  f"{len(config.inputs)} inputs", flush=True)
        return await bridge.run(stop)

    rc = asyncio.run(main())
    s = bridge.status()
    print("apc bridge: " + " ".join(f"{k}={v}" for k, v in sorted(s["counts"].items())) +
          f" invalid={s['invalid']}", flush=True)
    return rc
