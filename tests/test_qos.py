"""The QoS of each key (apc_common.qos) and that the bus sends with it: what a subscriber behind a router
receives carries the table's priority and express flag, and a query's reply comes back at the query's
priority (the router forwards both as sent). The flood this is for: docs/reliability.md and
tests/test_reliability_campaign.py (through a router)."""

from __future__ import annotations

import threading

import pytest
import zenoh

from apc_common.bus import Bus
from apc_common.qos import CONTROL_LOOP, DIAGNOSTIC, INTERACTIVE, RECORD, qos_of
from apc_common.wire import FleetKeys, Keys
from apc_common.zenoh_settings import BATCH_BYTES, TCP_BUFFER_BYTES, ZenohSettings

pytestmark = pytest.mark.hil


@pytest.mark.parametrize("prefix", ["", "site/a"])
def test_each_key_has_its_qos(prefix: str) -> None:
    k, f = Keys("csth", prefix), FleetKeys("f1", prefix)
    expected = {k.meas: CONTROL_LOOP, k.cmd: CONTROL_LOOP, k.stale: CONTROL_LOOP, k.status: INTERACTIVE,
                k.ops: INTERACTIVE, k.ops_for("engineer"): INTERACTIVE, k.standby_status: INTERACTIVE,
                k.standby_sync: INTERACTIVE, k.plant_status: INTERACTIVE, f.status: INTERACTIVE, f.ops: INTERACTIVE,
                k.events: RECORD, k.retained: RECORD, k.truth: DIAGNOSTIC, k.apc_alive: None, f.alive: None}
    assert {key: qos_of(key) for key in expected} == expected
    assert qos_of("plant/csth/meas/extra") is None and qos_of("apc/csth") is None


def test_a_router_forwards_what_the_bus_sends_with_its_priority(free_port) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=[endpoint])
    keys = Keys("csth")
    with Bus(ZenohSettings(mode="router", listen=[endpoint], multicast_scouting=False)), \
            Bus(client) as sender, Bus(client) as service:
        raw = zenoh.open(client.to_config())
        try:
            got: dict[str, tuple] = {}
            arrived = threading.Event()

            def on_sample(sample: zenoh.Sample) -> None:
                got[str(sample.key_expr)] = (sample.priority, sample.express)
                if len(got) == 3:
                    arrived.set()

            subs = [raw.declare_subscriber(key, on_sample) for key in (keys.meas, keys.cmd, keys.truth)]
            pubs = [sender.publisher(key) for key in (keys.meas, keys.cmd, keys.truth)]
            assert all(Bus.wait_for_subscriber(p, 10.0) for p in pubs)
            for p in pubs:
                p.put(b"{}")
            assert arrived.wait(10.0)
            assert got == {keys.meas: (zenoh.Priority.REAL_TIME, True), keys.cmd: (zenoh.Priority.REAL_TIME, True),
                           keys.truth: (zenoh.Priority.DATA_LOW, False)}
            service.queryable(keys.status, lambda _p: b"{}")
            replies = []
            for _ in range(50):  # until the queryable is known at the router
                replies = list(raw.get(keys.status, timeout=1.0, priority=zenoh.Priority.INTERACTIVE_HIGH))
                if replies:
                    break
            assert replies and replies[0].ok.priority == zenoh.Priority.INTERACTIVE_HIGH  # the query's
            spy = _Spy(sender._session)
            sender._session = spy
            assert sender.query(keys.status, timeout=2.0) == [b"{}"]
            assert (spy.kw["priority"], spy.kw["express"]) == (zenoh.Priority.INTERACTIVE_HIGH, True)
            for s in subs:
                s.undeclare()
        finally:
            raw.close()


class _Spy:
    """A session whose `get` records its keyword arguments."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session, self.kw = session, {}

    def get(self, *args, **kw):
        self.kw = kw
        return self.session.get(*args, **kw)

    def __getattr__(self, name: str):
        return getattr(self.session, name)


def test_sessions_keep_small_buffers_and_batches_unless_their_file_says_otherwise(tmp_path) -> None:
    default = ZenohSettings().to_config()
    assert default.get_json("transport/link/tcp/so_rcvbuf") == str(TCP_BUFFER_BYTES)
    assert default.get_json("transport/link/tcp/so_sndbuf") == str(TCP_BUFFER_BYTES)
    assert default.get_json("transport/link/tx/batch_size") == str(BATCH_BYTES)
    own = tmp_path / "z.json5"
    own.write_text('{transport: {link: {tcp: {so_rcvbuf: 1048576}, tx: {batch_size: 16384}}}}')
    conf = ZenohSettings(config_file=own).to_config()
    assert conf.get_json("transport/link/tcp/so_rcvbuf") == "1048576"
    assert conf.get_json("transport/link/tx/batch_size") == "16384"
    assert conf.get_json("transport/link/tcp/so_sndbuf") == str(TCP_BUFFER_BYTES)
