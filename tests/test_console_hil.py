"""HIL: each role through the secured router (docker/zenoh/, as tests/test_zenoh_security.py runs it)
to the real service (a `Daemon` with its Zenoh keys, no plant: requests need none), with `apc ctl`.

operator: set_setpoint accepted; set_ftcs on the operator key refused by the service (it needs the
engineer role); set_ftcs on the engineer key dropped by the router (no reply, the service is
running: exit 5, and the service never saw it). engineer: set_ftcs accepted. viewer: status
answered, no request goes through on any request key. The audit records in the service's event
log name the role and the requester.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_zenoh_security import ZENOH_DIR, router  # noqa: F401 - `router` is the shipped secured router fixture

from apc_common.bus import Bus
from apc_common.wire import Keys
from apc_common.zenoh_settings import ZenohSettings
from service import cli
from service.commands import ctl
from service.config import ServiceConfig
from service.runtime.eventlog import read_all
from service.runtime.host import Daemon

pytestmark = pytest.mark.hil

KEYS = Keys("csth")


@pytest.fixture
def service(router: str, tmp_path: Path) -> Iterator[Daemon]:  # noqa: F811
    """The service as the identity apc-service behind the router, its keys declared."""
    settings = ZenohSettings(config_file=ZENOH_DIR / "zenoh-service.json5", connect=[router])
    daemon = Daemon(ServiceConfig.builtin_csth().model_copy(update={"state_dir": tmp_path, "zenoh": settings}),
                    quiet=True)
    daemon._open()
    try:
        yield daemon
    finally:
        daemon.close()


def _ctl(router: str, identity: str, *argv: str) -> int:  # noqa: F811
    return cli.main(["ctl", *argv, "--zenoh-config", str(ZENOH_DIR / f"zenoh-{identity}.json5"),
                     "--connect", router, "--timeout", "1.5"])


def _status(router: str, identity: str, capsys: pytest.CaptureFixture[str]) -> dict:  # noqa: F811
    capsys.readouterr()
    assert _ctl(router, identity, "status", "--json") == ctl.EXIT_APPLIED
    return json.loads(capsys.readouterr().out)


def test_each_role_is_allowed_and_refused_where_it_must_be(
    router: str, service: Daemon, capsys: pytest.CaptureFixture[str],  # noqa: F811
) -> None:
    assert _status(router, "operator", capsys)["ftcs"] is True  # also: the service's queryables are in place

    # The operator: a setpoint on its key goes through, with its session id in the audit record.
    with Bus(ZenohSettings(config_file=ZENOH_DIR / "zenoh-operator.json5", connect=[router])) as operator:
        args = cli.build_parser("ctl").parse_args(["ctl", "set-setpoint", "level", "12.5"])
        assert ctl.execute(args, operator, KEYS) == ctl.EXIT_APPLIED
        operator_zid = operator.zid
    # set_ftcs on the operator key: the router passes it, the service refuses it (engineer only).
    assert _ctl(router, "operator", "ftcs", "off") == ctl.EXIT_REJECTED
    assert "needs the engineer role" in capsys.readouterr().err
    # On the engineer key the router drops it: no reply, while the service is seen running.
    assert _ctl(router, "operator", "ftcs", "off", "--role", "engineer") == ctl.EXIT_NO_ANSWER
    assert "may not send on apc/csth/ops/engineer" in capsys.readouterr().err
    assert _status(router, "operator", capsys)["ftcs"] is True

    # The engineer: set_ftcs on its key goes through.
    assert _ctl(router, "engineer", "ftcs", "off", "--role", "engineer") == ctl.EXIT_APPLIED
    status = _status(router, "viewer", capsys)  # the viewer reads the status
    assert status["ftcs"] is False and status["setpoints"]["level"] == 12.5

    # The viewer: no request key answers it, the legacy apc/<id>/ops neither.
    for role in ("operator", "engineer"):
        assert _ctl(router, "viewer", "set-setpoint", "level", "13", "--role", role) == ctl.EXIT_NO_ANSWER
    with Bus(ZenohSettings(config_file=ZENOH_DIR / "zenoh-viewer.json5", connect=[router])) as viewer:
        assert viewer.query(KEYS.ops, b'{"op": "set_mode", "mode": "manual"}', timeout=1.5) == []
    assert _status(router, "engineer", capsys)["setpoints"]["level"] == 12.5  # nothing the viewer sent arrived

    # What the service logged (on disk before each reply): only the requests the router let through,
    # each with its role and requester.
    ops = [e for e in read_all(service.config.state_dir) if e["kind"] in ("op_applied", "op_rejected")]
    assert [(e["kind"], e["role"]) for e in ops] == [
        ("op_applied", "operator"), ("op_rejected", "operator"), ("op_applied", "engineer")]
    assert ops[0]["requester"] == operator_zid
    assert (ops[0]["before"], ops[0]["after"]) == ({"setpoints.level": ops[0]["before"]["setpoints.level"]},
                                                   {"setpoints.level": 12.5})
    assert ops[1]["requester"] not in (None, operator_zid)  # another session: the next apc ctl call
    assert (ops[2]["before"], ops[2]["after"]) == ({"ftcs": True}, {"ftcs": False})
