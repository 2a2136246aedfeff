"""HIL test of the secured Zenoh profile (docker/zenoh/): the shipped router config and client
configs, with only the router's listen endpoint and credentials path changed for loopback.

The router is a Python zenoh session in router mode (zenohd is not on PyPI); it enforces the
same usrpwd authentication and access control. Negative checks (something is *not*
delivered) use ordering, not sleeps: an allowed identity's message shows the subscription is in
place; the forbidden message follows, then a query round trip of the forger through the router
(so the router has handled it), then a second allowed message, which a forwarded forgery would
have preceded.

The TLS tests (the profile of docs/security.md "TLS") make a CA and certificates with the
openssl CLI, run routers listening on `tls/` (plain, mTLS, and the shipped secured router with
mTLS) and connect clients with and without trusted certificates and credentials.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from conftest import loopback_endpoint

from apc_common.bus import Bus, Inbox
from apc_common.wire import FleetKeys, Keys
from apc_common.zenoh_settings import ZenohSettings
from service.availability.fleet import Fleet, FleetPlan, Member
from service.config import ServiceConfig
from service.runtime.eventlog import read_all

pytestmark = pytest.mark.hil

ZENOH_DIR = Path(__file__).resolve().parents[1] / "docker" / "zenoh"
KEYS = Keys("csth")
WAIT_S = 5.0


@pytest.fixture
def router(free_port: Callable[[], int]) -> Iterator[str]:
    """The shipped secured router on a free loopback port; yields its endpoint."""
    endpoint = loopback_endpoint(free_port())
    conf = zenoh.Config.from_file(str(ZENOH_DIR / "zenoh-router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(ZENOH_DIR / "credentials.txt")))
    session = zenoh.open(conf)
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def connect(router: str) -> Iterator[Callable[[str], Bus]]:
    """connect("service" | "plant" | "operator"): a Bus with that shipped client config."""
    opened: list[Bus] = []

    def open_as(identity: str) -> Bus:
        bus = Bus(ZenohSettings(config_file=ZENOH_DIR / f"zenoh-{identity}.json5", connect=[router]))
        opened.append(bus)
        return bus

    yield open_as
    for bus in reversed(opened):
        bus.close()


def _config(endpoint: str, credentials: dict[str, str] | None, mode: str = "client") -> zenoh.Config:
    """A session config written here (not shipped): to try credentials other than the shipped ones."""
    conf: dict[str, object] = {
        "mode": mode,
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
    }
    if mode == "peer":
        conf["listen"] = {"endpoints": ["tcp/127.0.0.1:0"]}  # not zenoh's default of every interface
    if credentials is not None:
        conf["transport"] = {"auth": {"usrpwd": credentials}}
    return zenoh.Config.from_json5(json.dumps(conf))


def _password(user: str) -> str:
    lines = (ZENOH_DIR / "credentials.txt").read_text().splitlines()
    return dict(line.split(":", 1) for line in lines if line.strip())[user]


def _publish_when_matched(bus: Bus, key: str, payload: bytes) -> None:
    pub = bus.publisher(key)
    assert Bus.wait_for_subscriber(pub, WAIT_S), f"no subscriber matched {key}"
    pub.put(payload)


def _wait_answered(bus: Bus, key: str) -> None:
    """Wait until a query from `bus` on `key` is answered: the queryable is declared at the router."""
    deadline = time.monotonic() + WAIT_S
    while not bus.query(key, b"probe", timeout=1.0):
        assert time.monotonic() < deadline, f"no queryable answered {key}"
        time.sleep(0.02)


def _assert_not_delivered(
    inbox: Inbox, forge: Callable[[], object], barrier: Callable[[], object], sender: Bus, key: str
) -> None:
    """`forge()` sends a forbidden message on `key`: it must not reach `inbox`, while the allowed
    `sender`'s messages on `key` do. The first message from `sender` shows that the subscription
    is in place at the router; `barrier()` is a round trip of the forger through the router, after
    which a forwarded forgery would already be queued ahead of the sender's second message."""
    _publish_when_matched(sender, key, b"before")
    assert inbox.get(WAIT_S) == b"before"
    forge()
    barrier()
    _publish_when_matched(sender, key, b"after")
    assert inbox.get(WAIT_S) == b"after"


@pytest.mark.parametrize(
    "credentials",
    [None, {"user": "operator", "password": "wrong"}, {"user": "intruder", "password": "x"}],
    ids=["no-credentials", "wrong-password", "unknown-user"],
)
def test_client_without_valid_credentials_cannot_connect(router: str, credentials: dict | None) -> None:
    with pytest.raises(zenoh.ZError):
        zenoh.open(_config(router, credentials))


def test_client_with_shipped_credentials_connects(router: str) -> None:
    # The control for the test above: the same config with the dictionary's credentials opens.
    session = zenoh.open(_config(router, {"user": "operator", "password": _password("operator")}))
    try:
        assert len(list(session.info.routers_zid())) == 1
    finally:
        session.close()


def test_unauthenticated_peer_opens_but_exchanges_nothing(router: str, connect: Callable[[str], Bus]) -> None:
    # A peer's open() does not fail when its connect endpoint refuses it; it just has no router.
    plant, service = connect("plant"), connect("service")
    cmd_in = plant.subscribe(KEYS.cmd)
    peer = zenoh.open(_config(router, None, mode="peer"))
    try:
        assert list(peer.info.routers_zid()) == []
        # No barrier needed: the peer has no link to anyone.
        _assert_not_delivered(cmd_in, lambda: peer.put(KEYS.cmd, b"forged"), lambda: None, service, KEYS.cmd)
    finally:
        peer.close()


def test_operator_cannot_publish_commands_measurements_or_events(connect: Callable[[str], Bus]) -> None:
    service, plant, operator = connect("service"), connect("plant"), connect("operator")
    observer = connect("operator")  # a second operator session: its own publications are not local to it
    service.queryable(KEYS.ops, lambda payload: b"ok")
    _wait_answered(operator, KEYS.ops)
    cmd_in, meas_in = plant.subscribe(KEYS.cmd), service.subscribe(KEYS.meas)
    events_in = observer.subscribe(KEYS.events)

    def barrier() -> None:
        assert operator.query(KEYS.ops) == [b"ok"]

    allowed = ((cmd_in, service, KEYS.cmd), (meas_in, plant, KEYS.meas), (events_in, service, KEYS.events))
    for inbox, sender, key in allowed:
        _assert_not_delivered(inbox, lambda key=key: operator.publisher(key).put(b"forged"), barrier, sender, key)


def test_plant_cannot_publish_commands_and_service_cannot_publish_measurements(
    connect: Callable[[str], Bus],
) -> None:
    service, plant, operator = connect("service"), connect("plant"), connect("operator")
    rogue_plant = connect("plant")  # not `plant`: its own subscriber would get its put locally
    cmd_in, meas_in = plant.subscribe(KEYS.cmd), operator.subscribe(KEYS.meas)
    # The barriers are queries the router refuses: it still answers them (with no reply).
    _assert_not_delivered(
        cmd_in, lambda: rogue_plant.publisher(KEYS.cmd).put(b"forged"), lambda: rogue_plant.query(KEYS.status),
        service, KEYS.cmd,
    )
    _assert_not_delivered(
        meas_in, lambda: service.publisher(KEYS.meas).put(b"forged"), lambda: service.query(KEYS.status),
        plant, KEYS.meas,
    )


def test_service_and_plant_traffic_flows(connect: Callable[[str], Bus]) -> None:
    service, plant, operator = connect("service"), connect("plant"), connect("operator")
    cmd_in, meas_in = plant.subscribe(KEYS.cmd), service.subscribe(KEYS.meas)
    truth_in, events_in, cmd_seen_by_operator = (
        operator.subscribe(KEYS.truth),
        operator.subscribe(KEYS.events),
        operator.subscribe(KEYS.cmd),
    )
    _publish_when_matched(service, KEYS.cmd, b"cmd-1")
    _publish_when_matched(plant, KEYS.meas, b"meas-1")
    _publish_when_matched(plant, KEYS.truth, b"truth-1")
    _publish_when_matched(service, KEYS.events, b"event-1")
    assert cmd_in.get(WAIT_S) == b"cmd-1"
    assert meas_in.get(WAIT_S) == b"meas-1"
    assert truth_in.get(WAIT_S) == b"truth-1"
    assert events_in.get(WAIT_S) == b"event-1"
    assert cmd_seen_by_operator.get(WAIT_S) == b"cmd-1"


def test_only_operators_reach_the_ops_queryable(connect: Callable[[str], Bus]) -> None:
    service, plant, operator = connect("service"), connect("plant"), connect("operator")
    asked: list[bytes] = []

    def answer(payload: bytes) -> bytes:
        asked.append(payload)
        return b"reply:" + payload

    service.queryable(KEYS.ops, answer)
    service.queryable(KEYS.status, lambda payload: b"status")
    _wait_answered(operator, KEYS.ops)
    assert operator.query(KEYS.ops, b"from-operator") == [b"reply:from-operator"]
    assert operator.query(KEYS.status) == [b"status"]
    assert plant.query(KEYS.ops, b"from-plant") == []
    # The router dropped the plant's query itself: the service never saw it.
    assert b"from-operator" in asked and b"from-plant" not in asked


def test_only_engineers_reach_a_fleets_ops_and_each_request_is_in_its_log(
    connect: Callable[[str], Bus], tmp_path: Path,
) -> None:
    """Stopping, starting or reloading a controller of a fleet is an engineer's: the router drops an
    operator's (and a viewer's) request on apc-fleet/<name>/ops, the fleet's status stays theirs.
    Behind it the fleet's own handler (no controller running: the request is refused, and logged)."""
    service, engineer = connect("service"), connect("engineer")
    operator, viewer = connect("operator"), connect("viewer")
    keys = FleetKeys("site-a")
    plan = FleetPlan("site-a", 1, ZenohSettings(), [Member("csth-1", 0, ServiceConfig.builtin_csth)],
                     state_dir=tmp_path)
    host = Fleet(plan)
    host.log = plan.ops_log()
    service.queryable(keys.ops, host._on_ops, with_requester=True)
    service.queryable(keys.status, lambda payload: b"fleet status")
    stop = json.dumps({"op": "stop", "controller": "csth-1"}).encode()
    deadline = time.monotonic() + WAIT_S
    while not (replies := engineer.query(keys.ops, stop, timeout=1.0, identify=True)):
        assert time.monotonic() < deadline, "no reply to the engineer on the fleet's ops key"
    assert json.loads(replies[0]) == {"accepted": False, "reason": "csth-1: not running (stopped)", "durable": True}
    for person in (operator, viewer):
        assert person.query(keys.ops, stop, timeout=1.0, identify=True) == []
    assert operator.query(keys.status) == [b"fleet status"]  # the router has handled the operator's queries
    # Only what the router let through reached the fleet, each a record with the key's role and requester.
    records = read_all(tmp_path, name="fleet-site-a")
    assert [(r["kind"], r["role"], r["requester"]) for r in records] == [("op_rejected", "engineer", engineer.zid)]


def test_only_the_plant_can_announce_plant_liveliness(connect: Callable[[str], Bus]) -> None:
    service, plant, operator = connect("service"), connect("plant"), connect("operator")
    service.queryable(KEYS.ops, lambda payload: b"ok")
    _wait_answered(operator, KEYS.ops)
    operator.token(KEYS.plant_alive)
    assert operator.query(KEYS.ops) == [b"ok"]  # the router has handled the forged token
    assert not service.wait_for_token(KEYS.plant_alive, timeout=0.5)
    plant.token(KEYS.plant_alive)
    assert service.wait_for_token(KEYS.plant_alive, timeout=WAIT_S)
    service.token(KEYS.apc_alive)
    assert operator.wait_for_token(KEYS.apc_alive, timeout=WAIT_S)


# -- TLS (docs/security.md "TLS"): certificates made here with the openssl CLI ------------------

def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CA; a router and a client certificate it signed (SAN localhost, 127.0.0.1); and a client
    certificate from another CA."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed")
    d = tmp_path_factory.mktemp("pki")
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    for ca in ("ca", "rogue-ca"):
        _openssl("req", "-x509", *ec, "-keyout", str(d / f"{ca}-key.pem"), "-out", str(d / f"{ca}.pem"),
                 "-days", "2", "-subj", f"/CN=apc {ca}", "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    (d / "leaf.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                                "extendedKeyUsage=serverAuth,clientAuth\n")
    for leaf, ca in (("router", "ca"), ("client", "ca"), ("rogue", "rogue-ca")):
        _openssl("req", *ec, "-keyout", str(d / f"{leaf}-key.pem"), "-out", str(d / f"{leaf}.csr"),
                 "-subj", f"/CN={leaf}")
        _openssl("x509", "-req", "-in", str(d / f"{leaf}.csr"), "-CA", str(d / f"{ca}.pem"),
                 "-CAkey", str(d / f"{ca}-key.pem"), "-CAcreateserial", "-out", str(d / f"{leaf}-cert.pem"),
                 "-days", "2", "-extfile", str(d / "leaf.cnf"))
    return d


def _router_tls(pki: Path, mtls: bool) -> dict[str, object]:
    """The router's `transport.link.tls` section as docs/security.md shows it."""
    return {"listen_private_key": str(pki / "router-key.pem"), "listen_certificate": str(pki / "router-cert.pem"),
            "root_ca_certificate": str(pki / "ca.pem"), "enable_mtls": mtls}


def _client_tls(pki: Path, ca: str = "ca", cert: str | None = None) -> dict[str, object]:
    """A client's `transport.link.tls` section: trust `ca`; with `cert`, present it (mTLS)."""
    tls: dict[str, object] = {"root_ca_certificate": str(pki / f"{ca}.pem")}
    if cert is not None:
        tls |= {"enable_mtls": True, "connect_private_key": str(pki / f"{cert}-key.pem"),
                "connect_certificate": str(pki / f"{cert}-cert.pem")}
    return tls


def _plain_router(endpoint: str, tls: dict[str, object]) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "router", "listen": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}}})))


def _tls_client(endpoint: str, tls: dict[str, object]) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}}})))


def test_tls_client_must_trust_the_routers_certificate(pki: Path, free_port: Callable[[], int]) -> None:
    endpoint = f"tls/localhost:{free_port()}"
    router = _plain_router(endpoint, _router_tls(pki, mtls=False))
    try:
        with pytest.raises(zenoh.ZError):  # the router's certificate is not signed by the CA it trusts
            _tls_client(endpoint, _client_tls(pki, ca="rogue-ca"))
        with pytest.raises(zenoh.ZError):  # a plain TCP client cannot talk to a TLS endpoint
            zenoh.open(_config(endpoint.replace("tls/", "tcp/"), None))
        session = _tls_client(endpoint, _client_tls(pki))
        assert len(list(session.info.routers_zid())) == 1
        session.close()
    finally:
        router.close()


@pytest.mark.parametrize("cert", [None, "rogue"], ids=["no-certificate", "certificate-of-another-ca"])
def test_mtls_refuses_a_client_without_a_certificate_signed_by_its_ca(
    pki: Path, free_port: Callable[[], int], cert: str | None
) -> None:
    endpoint = f"tls/localhost:{free_port()}"
    router = _plain_router(endpoint, _router_tls(pki, mtls=True))
    try:
        with pytest.raises(zenoh.ZError):
            _tls_client(endpoint, _client_tls(pki, cert=cert))
        session = _tls_client(endpoint, _client_tls(pki, cert="client"))  # the control: signed by the CA
        assert len(list(session.info.routers_zid())) == 1
        session.close()
    finally:
        router.close()


@pytest.fixture
def tls_router(pki: Path, free_port: Callable[[], int]) -> Iterator[str]:
    """The shipped secured router (usrpwd + ACL) listening on TLS with mTLS; yields its endpoint."""
    endpoint = f"tls/localhost:{free_port()}"
    conf = zenoh.Config.from_file(str(ZENOH_DIR / "zenoh-router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(ZENOH_DIR / "credentials.txt")))
    conf.insert_json5("transport/link/tls", json.dumps(_router_tls(pki, mtls=True)))
    router = zenoh.open(conf)
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def tls_connect(tls_router: str, pki: Path, tmp_path: Path) -> Iterator[Callable[[str], Bus]]:
    """tls_connect(identity): a Bus with that identity's shipped client config over TLS, with the
    client certificate (mTLS), to the secured TLS router."""
    endpoint = tls_router
    opened: list[Bus] = []

    def open_as(identity: str) -> Bus:
        # The shipped client file plus the TLS section of docs/security.md, written out as a file.
        conf = zenoh.Config.from_file(str(ZENOH_DIR / f"zenoh-{identity}.json5"))
        conf.insert_json5("transport/link/tls", json.dumps(_client_tls(pki, cert="client")))
        path = tmp_path / f"zenoh-{identity}-tls.json5"
        path.write_text(str(conf))
        bus = Bus(ZenohSettings(config_file=path, connect=[endpoint]))
        opened.append(bus)
        return bus

    yield open_as
    for bus in reversed(opened):
        bus.close()


def test_usrpwd_and_acl_hold_over_mtls(tls_connect: Callable[[str], Bus], pki: Path) -> None:
    """The secured profile over TLS: the allowed flows pass, a forged command is not delivered,
    and a client with a valid certificate but no credentials is still refused."""
    service, plant, operator = tls_connect("service"), tls_connect("plant"), tls_connect("operator")
    service.queryable(KEYS.ops, lambda payload: b"ok")
    _wait_answered(operator, KEYS.ops)
    cmd_in, meas_in = plant.subscribe(KEYS.cmd), service.subscribe(KEYS.meas)
    _publish_when_matched(plant, KEYS.meas, b"meas-1")
    assert meas_in.get(WAIT_S) == b"meas-1"

    def barrier() -> None:
        assert operator.query(KEYS.ops) == [b"ok"]

    _assert_not_delivered(cmd_in, lambda: operator.publisher(KEYS.cmd).put(b"forged"), barrier, service, KEYS.cmd)


def test_a_valid_certificate_without_credentials_is_refused(tls_router: str, pki: Path) -> None:
    with pytest.raises(zenoh.ZError):
        _tls_client(tls_router, _client_tls(pki, cert="client"))
