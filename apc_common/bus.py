"""The Zenoh adapter: the only module (with the emulator process using it) that imports zenoh.

`Bus` wraps one session: publishers, subscribers that push raw payload bytes into a bounded
`Inbox` (drop-oldest, counted; Zenoh's callback thread never blocks), queryables, queries,
liveliness tokens and a liveliness wait for tests and start-up. Payloads are bytes; encoding
and validation belong to `apc_common.wire`. What is declared goes through a `Scope`: the `Bus`
is one, `Bus.scope()` gives others on the same session, each undeclared on its own.
"""

from __future__ import annotations

import argparse
import re
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import zenoh

from apc_common.argtypes import option_default
from apc_common.dropqueue import DropOldestQueue
from apc_common.qos import qos_of
from apc_common.zenoh_settings import ZenohSettings

# Re-exported for type hints elsewhere, so that no other module imports zenoh.
Publisher = zenoh.Publisher


def _plain(err: Exception) -> str:
    """Zenoh's error text without its Rust source locations (" at /root/.cargo/…rs:86.") and wrappers."""
    text = re.sub(r" at /\S+\.rs:\d+\.?", "", str(err))
    found = re.search(r'msg: "([^"]*)"', text)
    return found.group(1) if found else text


def _where(settings: ZenohSettings) -> str:
    """The endpoints a session was asked for, for an error that must say which."""
    parts = [f"mode {settings.mode}"] + [f"connect {e}" for e in settings.connect] + \
        [f"listen {e}" for e in settings.listen]
    return ", ".join(parts)


class BusError(RuntimeError):
    """The session could not be opened (bad configuration, endpoint in use, ...)."""


def add_zenoh_arguments(parser: argparse.ArgumentParser, defaults: bool = True) -> None:
    """The Zenoh flags every process of the product takes (`apc serve`, `apc emulate`). `defaults`
    False: a flag not given sets nothing (a subcommand's copy of flags its parent parser also takes)."""

    parser.add_argument("--zenoh-config", type=Path, default=option_default(None, defaults),
                        help="Zenoh JSON5 config file (its values, then the flags below)")
    parser.add_argument("--mode", choices=("peer", "client", "router"), default=option_default(None, defaults),
                        help="Zenoh mode")
    parser.add_argument("--connect", action="append", default=option_default([], defaults), metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=option_default([], defaults), metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--no-multicast", action="store_true", default=option_default(False, defaults),
                        help="disable Zenoh multicast scouting")


def zenoh_settings_from_args(args: argparse.Namespace, base: ZenohSettings | None = None) -> ZenohSettings:
    """`base` (fields it set explicitly) overridden by the flags that were given."""
    given: dict[str, Any] = base.model_dump(exclude_unset=True) if base is not None else {}
    if args.zenoh_config is not None:
        given["config_file"] = args.zenoh_config
    if args.mode:
        given["mode"] = args.mode
    if args.connect:
        given["connect"] = args.connect
    if args.listen:
        given["listen"] = args.listen
    if args.no_multicast:
        given["multicast_scouting"] = False
    return ZenohSettings(**given)


def _qos(key: str) -> dict[str, Any]:
    """The keyword arguments of `key`'s QoS (apc_common.qos) for a publisher or a query."""
    qos = qos_of(key)
    if qos is None:
        return {}
    return {"priority": getattr(zenoh.Priority, qos.priority.upper()),
            "congestion_control": getattr(zenoh.CongestionControl, qos.congestion_control.upper()),
            "express": qos.express}


class Reach(NamedTuple):
    """What a session reached: the Zenoh ids of the routers and peers it has a link to, and the
    endpoints it was given to connect to (none: multicast scouting only)."""

    linked: list[str]
    endpoints: list[str]


def connect_endpoints(settings: ZenohSettings) -> list[str]:
    """The endpoints a session of `settings` connects to (the file's, then the fields'); [] if its
    configuration does not load (the error is the session's to report)."""
    try:
        given = settings.effective()
    except (zenoh.ZError, OSError):
        return []
    connect = given["connect"]  # a list, or one list per mode
    return list(connect.get(given["mode"], []) if isinstance(connect, dict) else connect)


def listening(endpoint: str, timeout: float = 0.5) -> bool | None:
    """Whether anything accepts a TCP connection at a `tcp/` or `tls/` endpoint (`HOST:PORT`, `[V6]:PORT`,
    with or without `#…`/`?…` metadata); None for another protocol (it cannot tell)."""
    found = re.fullmatch(r"(?:tcp|tls)/\[?([^\]]*?)\]?:(\d+)(?:[#?].*)?", endpoint)
    if found is None:
        return None
    try:
        with socket.create_connection((found.group(1), int(found.group(2))), timeout=timeout):
            return True
    except OSError:
        return False


class Inbox(DropOldestQueue[bytes]):
    """Payloads received on a subscription: drop-oldest, counted (Zenoh's callback thread never blocks)."""


class Scope:
    """What was declared through it on one session; `close()` undeclares exactly that and leaves
    the session open (a fleet's controllers share one session, and one stops without the others)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._declared: list[Any] = []

    def __enter__(self) -> Scope:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _keep(self, entity: Any) -> Any:
        self._declared.append(entity)
        return entity

    def publisher(self, key: str) -> Publisher:
        """A publisher: `put(bytes)`; `matching_status.matching` tells whether anyone subscribes. Its QoS
        is the key's (apc_common.qos)."""
        return self._keep(self._session.declare_publisher(key, **_qos(key)))

    def subscribe(self, key: str, maxlen: int = 1024) -> Inbox:
        """Payloads published on `key` (may hold wildcards) from now on, into a bounded inbox."""
        inbox = Inbox(maxlen)
        self.on_payload(key, inbox.push)
        return inbox

    def on_payload(self, key: str, callback: Callable[[bytes], None]) -> None:
        """Call `callback(payload)` on Zenoh's callback thread for each publication on `key`
        (it must be quick and never block: admission checks, a drop-oldest push)."""
        self._keep(self._session.declare_subscriber(key, lambda s: callback(s.payload.to_bytes())))

    def queryable(self, key: str, handler: Callable[..., bytes], *, with_requester: bool = False) -> None:
        """Answer queries on `key` with handler(query payload) (empty bytes when the query has none).
        With `with_requester`: handler(payload, requester), the querier's Zenoh id as the query's
        source info states it (`query(..., identify=True)` sends it), or None when it states none.
        The router does not check it: it is what the querier says it is. A reply goes with its query's
        priority and express flag (Zenoh 1.10 ignores a replier's), so the querier's key QoS decides."""

        # A query on a wildcard (`plant/*/status`) is answered with this queryable's own key, so that
        # the querier can tell the replies apart (`query_keyed`); a wildcard queryable answers the query's.
        concrete = not any(c in key for c in "*$")

        def answer(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            reply_key = key if concrete else query.key_expr
            if with_requester:
                source = query.source_info
                requester = str(source.source_id.zid) if source is not None else None
                query.reply(reply_key, handler(payload, requester))
            else:
                query.reply(reply_key, handler(payload))

        self._keep(self._session.declare_queryable(key, answer))

    def query(self, key: str, payload: bytes = b"", timeout: float = 2.0, *, identify: bool = False) -> list[bytes]:
        """Payloads of the successful replies to a query on `key`; with `identify` the query states
        this session's id in its source info (what a queryable `with_requester` receives). The query goes
        with the key's QoS (apc_common.qos)."""
        source = zenoh.SourceInfo(self._session.id, 0) if identify else None
        replies = self._session.get(key, payload=payload, timeout=timeout, source_info=source, **_qos(key))
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    def query_keyed(self, key: str, payload: bytes = b"", timeout: float = 2.0) -> list[tuple[str, bytes]]:
        """(key, payload) of every successful reply to a query on `key` (a wildcard: one reply per
        queryable it reaches, none merged)."""
        replies = self._session.get(key, payload=payload, timeout=timeout,
                                    consolidation=zenoh.ConsolidationMode.NONE)
        return [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in replies if r.ok is not None]

    def scope(self) -> Scope:
        """A new scope of declarations on this scope's session, undeclared on its own (a pair's role
        keys inside a controller's scope, a controller's inside a fleet's session)."""
        return Scope(self._session)

    @property
    def zid(self) -> str:
        """This session's Zenoh id."""
        return str(self._session.zid())

    def token(self, key: str) -> None:
        """Declare a liveliness token on `key`, alive until `close()`."""
        self._keep(self._session.liveliness().declare_token(key))

    def on_liveliness(self, key: str, callback: Callable[[str, bool], None]) -> None:
        """Call `callback(key, alive)` on Zenoh's callback thread when a liveliness token matching
        `key` appears (True; those alive already are reported at once) or goes (False: undeclared,
        or its session lost: a killed process, a lost link)."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._keep(self._session.liveliness().declare_subscriber(key, on_sample, history=True))

    def close(self) -> None:
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()


class Bus(Scope):
    """One Zenoh session and what was declared on it; `close()` undeclares everything and closes it."""

    def __init__(self, settings: ZenohSettings) -> None:
        if settings.config_file is not None and not Path(settings.config_file).is_file():
            raise BusError(f"--zenoh-config / [zenoh] config_file: {settings.config_file}: no such file")
        try:
            session = zenoh.open(settings.to_config())
        except zenoh.ZError as err:
            raise BusError(f"cannot open the zenoh session ({_where(settings)}): {_plain(err)}") from None
        super().__init__(session)
        self.settings = settings

    def reach(self) -> Reach:
        """The routers and peers this session is linked to now, and the endpoints it was given."""
        info = self._session.info
        return Reach([str(z) for z in (*info.routers_zid(), *info.peers_zid())], connect_endpoints(self.settings))

    def __enter__(self) -> Bus:
        return self

    def wait_for_token(self, key: str, timeout: float) -> bool:
        """Whether a liveliness token matching `key` is (or becomes) alive within `timeout` s."""
        seen = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                seen.set()

        sub = self._session.liveliness().declare_subscriber(key, on_sample, history=True)
        try:
            return seen.wait(timeout)
        finally:
            sub.undeclare()

    @staticmethod
    def wait_for_subscriber(publisher: Publisher, timeout: float, poll_s: float = 0.01) -> bool:
        """Whether some subscriber matches `publisher` within `timeout` s."""
        deadline = time.monotonic() + timeout
        while not publisher.matching_status.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)
        return True

    def close(self) -> None:
        super().close()
        if not self._session.is_closed():
            self._session.close()
