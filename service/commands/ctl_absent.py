"""Why `apc ctl` got no answer, said apart (docs/console.md, exit codes): no router or peer reachable at
the endpoints it was given (6), one reached but the service absent (3), the service present but silent on
that key (5), or a session that could not open for another reason (2: credentials, TLS, a bad file).

A wrong endpoint used to read "the service is not running" (3). Now the session's links tell: a peer
session opens whatever its endpoints, so with no router or peer linked nothing answered at them; a client
session does not open at all then, and a TCP connection to each endpoint tells "nothing listens there"
from "something listens but refused this session" (wrong credentials, which Zenoh reports the same way).
"""

from __future__ import annotations

import sys
from typing import Protocol

from apc_common.bus import BusError, Reach, connect_endpoints, listening
from apc_common.wire import Keys
from apc_common.zenoh_settings import ZenohSettings

EXIT_APPLIED, EXIT_REJECTED, EXIT_USAGE, EXIT_ABSENT, EXIT_NOT_DURABLE, EXIT_NO_ANSWER, EXIT_NO_ROUTER = range(7)

# How long to look for the service's liveliness token once a query got no reply.
ALIVE_WAIT_S = 1.0


class Watch(Protocol):
    """What this needs of the bus (a `Bus`; tests give a fake)."""

    def wait_for_token(self, key: str, timeout: float) -> bool: ...

    def reach(self) -> Reach: ...


def _at(endpoints: list[str]) -> str:
    return f"at {', '.join(endpoints)}" if endpoints else "by multicast scouting (no endpoint given)"


def _nothing_reached(reach: Reach) -> int:
    hint = ("is the router running, and are the host and port right? (--connect, the config's [zenoh], "
            "--zenoh-config)" if reach.endpoints else "give the router's endpoint: --connect tcp/HOST:7447")
    print(f"apc ctl: no Zenoh router or peer reachable {_at(reach.endpoints)}: nothing answered; {hint}",
          file=sys.stderr)
    return EXIT_NO_ROUTER


def no_reply(link: Watch, keys: Keys, key: str, timeout: float) -> int:
    """Say why a query on `key` got no reply: nothing reached, the service not running, or it is and this
    identity may not send there (or it does not answer)."""
    if link.wait_for_token(keys.apc_alive, ALIVE_WAIT_S):
        print(f"apc ctl: no reply on {key} within {timeout:g} s, although the service is running (its token "
              f"{keys.apc_alive} is seen): this identity may not send on {key} (the router drops what its "
              "access control denies; check --zenoh-config and --role), or the service is not answering",
              file=sys.stderr)
        return EXIT_NO_ANSWER
    return not_running(link, keys, f"no reply on {key} within {timeout:g} s")


def not_running(link: Watch, keys: Keys, what: str) -> int:
    """The service's token is not seen: nothing reached (6), or reached and the service absent (3)."""
    reach = link.reach()
    if not reach.linked:
        return _nothing_reached(reach)
    print(f"apc ctl: {what}: the Zenoh network was reached {_at(reach.endpoints)}, but the service is not "
          f"running there (no liveliness token {keys.apc_alive}): is `apc serve` running, for plant id "
          f"{keys.plant_id} (--id, --config)?", file=sys.stderr)
    return EXIT_ABSENT


def open_failed(settings: ZenohSettings, err: BusError) -> int:
    """A session that does not open: 6 when nothing listens at any of its endpoints (a client cannot run
    without its router), else 2 (wrong credentials, TLS, a bad configuration)."""
    endpoints = connect_endpoints(settings)
    probes = [listening(e) for e in endpoints]
    if endpoints and all(p is False for p in probes):
        return _nothing_reached(Reach([], endpoints))
    print(f"apc ctl: {err}", file=sys.stderr)
    return EXIT_USAGE
