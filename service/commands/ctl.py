"""`apc ctl`: the operators' and engineers' console of a running service, over Zenoh.

  apc ctl status [--json]                          the status as a table (--json: the status JSON)
  apc ctl events [--follow | --for S] [--json]     events as the service publishes them
  apc ctl set-setpoint NAME VALUE                  set_setpoint
  apc ctl mode auto|manual|commissioning [--output NAME=VALUE]
                                                   set_mode (manual outputs per input; commissioning:
                                                   propose on apc/<id>/proposed, command nothing)
  apc ctl ftcs on|off                              set_ftcs (engineer)
  apc ctl reset-compensation LOCATION              reset_compensation (engineer), e.g. sensor:temperature
  apc ctl limits NAME --low X --high Y             set_limits of a controlled output or an input
  apc ctl cv NAME enable|disable                   set_cv
  apc ctl mv NAME in|out                           set_mv
  apc ctl optimizer [on|off] [--cost NAME=C] [--rank CV:SIDE=R]   set_optimizer (engineer)
  apc ctl alarms list | ack ID | shelve ID --for S --reason TEXT | unshelve ID
  apc ctl kpi [--window 1h|8h|24h|since_start]     the KPIs and the model-quality watch (docs/kpi.md)

Every subcommand takes --config (the service TOML: plant id, namespace, its [zenoh] endpoints),
--id, the Zenoh flags (--zenoh-config: the identity's profile, e.g. docker/zenoh/zenoh-engineer.json5),
--role (the key a request goes on: apc/<id>/ops/<role>; default operator), --timeout and --json.
The client builds the request; the service validates it and decides (a request the service does
not know is refused by it with a reason). Events: there is no query of past events; `events`
prints those published while it listens (the log itself is STATE_DIR/events.jsonl on the service).

Exit codes:
  0  applied (and on disk), or the status/events were shown
  1  rejected by the service (the reason is printed; nothing changed), or it lacks what was asked
  2  usage or configuration error (bad arguments, unreadable --config, the Zenoh session cannot open
     although something listens at its endpoints: credentials, TLS)
  3  no reply: a Zenoh router (or peer) was reached, but the service is not running there (its
     liveliness token apc/<id>/alive is not seen; events: the token is not seen before it listens)
  4  applied, but not durable: the service did not confirm the change on disk within 2 s, or (a
     hot-standby pair) the standby did not acknowledge it within sync_wait_s ("replicated": false:
     in force on the primary, lost if it dies before the standby catches up)
  5  no reply although the service is running: this identity may not send on that key (the
     router drops what its access control denies), or the service is not answering
  6  no Zenoh router or peer reachable: nothing answered at the endpoints given (--connect, the
     config's [zenoh], --zenoh-config), or without endpoints multicast scouting found none
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Protocol

from apc_common.argtypes import option_default, positive_float
from apc_common.bus import Bus, BusError, Inbox, Reach, add_zenoh_arguments, zenoh_settings_from_args
from apc_common.wire import Keys
from apc_common.zenoh_settings import ZenohSettings, zenoh_from_environment
from service.commands.ctl_absent import (  # noqa: F401 (the console's exit codes are ctl.EXIT_*)
    ALIVE_WAIT_S,
    EXIT_ABSENT,
    EXIT_APPLIED,
    EXIT_NO_ANSWER,
    EXIT_NO_ROUTER,
    EXIT_NOT_DURABLE,
    EXIT_REJECTED,
    EXIT_USAGE,
    no_reply,
    not_running,
    open_failed,
)
from service.commands.ctl_view import format_alarms, format_event, format_status, num, safe
from service.scan.requests import CONSOLE, REQUIRED_ROLE, ROLE_RANK, UsageError

# The built-in configuration's plant id (service.config.ServiceConfig; tests/test_console.py checks it).
BUILTIN_PLANT_ID = "csth"

EXIT_CODES_HELP = __doc__[__doc__.index("Exit codes:"):]


class Link(Protocol):
    """What the console needs of the bus (a `Bus`; tests give a fake)."""

    def query(self, key: str, payload: bytes = b"", timeout: float = 2.0, *, identify: bool = False) -> list[bytes]:
        ...

    def wait_for_token(self, key: str, timeout: float) -> bool:
        ...

    def on_payload(self, key: str, callback: Callable[[bytes], None]) -> None:
        ...

    def reach(self) -> Reach:
        ...


# -- arguments ------------------------------------------------------------------------------------

def _common(p: argparse.ArgumentParser, defaults: bool = True) -> None:
    """The options every action takes; `defaults` False: one not given sets nothing (an action's copy,
    so that the same option given before the action stands)."""

    p.add_argument("--config", type=Path, default=option_default(None, defaults),
                   help="the service's TOML config: plant id, namespace and its [zenoh] endpoints (default: the "
                        "built-in CSTH, plant id csth)")
    p.add_argument("--id", dest="plant_id", default=option_default(None, defaults),
                   help="plant id (overrides the config's)")
    p.add_argument("--role", choices=tuple(ROLE_RANK), default=option_default("operator", defaults),
                   help="send requests on this role's key apc/<id>/ops/<role> (default operator); the router "
                        "decides whether this identity may send there, the service what the role may do")
    p.add_argument("--timeout", type=positive_float, default=option_default(3.0, defaults),
                   help="seconds to wait for a reply (default 3)")
    p.add_argument("--json", action="store_true", default=option_default(False, defaults),
                   help="print the reply, the status or the events as JSON")
    add_zenoh_arguments(p, defaults)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # The common options go before the ACTION or after it: `apc ctl --id p1 status` as `apc ctl status
    # --id p1`. An action's own copies set only what they are given, so they override only that.
    _common(parser)
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    def action(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text, epilog=EXIT_CODES_HELP,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        _common(p, defaults=False)
        return p

    action("status", "the service's status: a table (--json: the status JSON)")
    p = action("events", "events as the service publishes them (no history: the log is on the service host)")
    p.add_argument("--follow", action="store_true", help="until Ctrl-C")
    p.add_argument("--for", dest="listen_s", type=positive_float, default=5.0,
                   help="without --follow: listen this many seconds (default 5)")
    for console in CONSOLE.values():  # one action per request kind (service.scan.requests.REQUESTS)
        console.arguments(action(console.action, console.help))
    from service.commands import kpi_view  # formatting only (it imports this module's helpers)

    kpi_view.add_arguments(action("kpi", "the KPIs of a rolling window and the model-quality watch (docs/kpi.md)"))


def request_of(args: argparse.Namespace) -> dict[str, Any] | None:
    """The request an action sends (the wire names of docs/messages.md), None for status and events
    and `alarms list`; raises UsageError for arguments that make no request."""
    console = CONSOLE.get(args.action)
    return None if console is None else console.build(args)


# -- talking to the service -----------------------------------------------------------------------

def client_zenoh_settings(service: ZenohSettings, args: argparse.Namespace) -> ZenohSettings:
    """The console's session: the endpoints of the service's [zenoh] table (where it connects, and
    where it listens, as places to connect to), never its identity (config file, user, password)
    or its listen endpoints; then the Zenoh flags (--zenoh-config: this identity's profile)."""
    wildcard = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}
    listened = []
    for endpoint in service.listen:
        proto, _, address = endpoint.partition("/")
        host, _, port = address.rpartition(":")
        listened.append(f"{proto}/{wildcard.get(host, host)}:{port}")
    given = service.model_dump(include={"multicast_scouting"}, exclude_unset=True)
    if service.connect or listened:
        given["connect"] = [*service.connect, *listened]
    settings = zenoh_settings_from_args(args, ZenohSettings(**given))
    if settings.connect and not args.mode and settings.config_file is None:
        # A console only asks: as a client it goes through the peer or router it connects to. As a peer it
        # reached the service only when gossip happened to link them (a peer does not route for peers): with
        # the emulator listening and the service connected to it, 7 of 8 status calls got no reply.
        settings = settings.model_copy(update={"mode": "client"})
    return settings


def _replies(payloads: Iterable[bytes]) -> list[dict[str, Any]]:
    out = []
    for payload in payloads:
        try:
            reply = json.loads(payload)
        except ValueError:
            continue
        if isinstance(reply, dict):
            out.append(reply)
    return out


def send(link: Link, keys: Keys, request: dict[str, Any], role: str, timeout: float, as_json: bool) -> int:
    """Send one request on `role`'s key and report the outcome (the exit code)."""
    key = keys.ops_for(role)
    needed = REQUIRED_ROLE.get(request["op"])
    if needed is not None and ROLE_RANK[needed] > ROLE_RANK[role]:
        print(f"apc ctl: note: {request['op']} needs the {needed} role (--role {needed}); sending on {key}, "
              "the service decides", file=sys.stderr)
    replies = _replies(link.query(key, json.dumps(request).encode(), timeout, identify=True))
    if not replies:
        return no_reply(link, keys, key, timeout)
    # Several services may answer one key (e.g. a standby): the request is applied if one applied it.
    applied = [r for r in replies if r.get("accepted") is True]
    if as_json:
        print(json.dumps(replies[0] if len(replies) == 1 else replies))
    if applied:
        on_disk = all(r.get("durable") is True for r in applied)
        replicated = all(r.get("replicated") is not False for r in applied)  # absent/None: no standby
        if not as_json:
            for r in applied:
                print(f"applied: {safe(r.get('reason', ''))}" + ("" if on_disk else
                      " (not confirmed on disk within 2 s: in force, but a crash now could lose it)")
                      + ("" if replicated else " (the standby did not acknowledge it: in force on the primary, "
                         "lost if the primary dies before the standby has it)"))
        return EXIT_APPLIED if on_disk and replicated else EXIT_NOT_DURABLE
    if not as_json:
        for r in replies:
            print(f"rejected: {safe(r.get('reason', ''))}", file=sys.stderr)
    return EXIT_REJECTED


def fetch_status(link: Link, keys: Keys, timeout: float) -> dict[str, Any] | int:
    """The status, or the exit code of no reply."""
    replies = _replies(link.query(keys.status, b"", timeout))
    return replies[0] if replies else no_reply(link, keys, keys.status, timeout)


# -- showing (service.commands.ctl_view formats) ---------------------------------------------------

def watch_events(link: Link, keys: Keys, follow: bool, listen_s: float, as_json: bool) -> int:
    """Print events as they arrive: until Ctrl-C with `follow`, else for `listen_s` seconds; exit 3
    at once when the service is not running."""
    inbox = Inbox(4096)
    link.on_payload(keys.events, inbox.push)
    if not link.wait_for_token(keys.apc_alive, ALIVE_WAIT_S):
        return not_running(link, keys, f"no liveliness token {keys.apc_alive} within {ALIVE_WAIT_S:g} s")
    end = time.monotonic() + listen_s
    while follow or time.monotonic() < end:
        show(inbox.get(0.2), as_json)
    for payload in inbox.drain():  # what arrived by the end
        show(payload, as_json)
    return EXIT_APPLIED


def show(payload: bytes | None, as_json: bool) -> None:
    """Print one published event record (nothing for a payload that is not JSON)."""
    if payload is None:
        return
    try:
        rec = json.loads(payload)
    except ValueError:
        return
    print(json.dumps(rec) if as_json else format_event(rec), flush=True)


def execute(args: argparse.Namespace, link: Link, keys: Keys) -> int:
    """Run an action on an open link (the exit code)."""
    request = request_of(args)
    if request is not None:
        return send(link, keys, request, args.role, args.timeout, args.json)
    if args.action == "events":
        return watch_events(link, keys, args.follow, args.listen_s, args.json)
    status = fetch_status(link, keys, args.timeout)
    if isinstance(status, int):
        return status
    if args.action == "kpi":
        from service.commands import kpi_view

        return kpi_view.show(status, args.window, args.json)
    if args.action == "alarms":  # list
        if "alarms" not in status:
            print("apc ctl: this service reports no alarms (its status has no `alarms` field)", file=sys.stderr)
            return EXIT_REJECTED
        print(json.dumps(status["alarms"]) if args.json else format_alarms(status["alarms"]))
        return EXIT_APPLIED
    # One of a hot-standby pair: the standby answers its own key; both instances are shown (role, epoch).
    standbys = []
    if status.get("redundancy", {}).get("role") in ("primary", "standby"):
        standbys = _replies(link.query(keys.standby_status, b"", min(args.timeout, 2.0)))
    if args.json:
        print(json.dumps(status | {"standby": standbys} if standbys else status))
    else:
        print(format_status(status))
        for sb in standbys:
            r = sb.get("redundancy", {})
            print(f"standby {num(r.get('instance'))}: {num(r.get('role'))} (epoch {num(r.get('epoch'))}), "
                  f"in sync {num(r.get('in_sync'))}, mode {num(sb.get('mode'))}"
                  + (f", refuses replicas: {safe(r['last_refusal'])}" if r.get("last_refusal") else ""))
    return EXIT_APPLIED


def service_keys_and_zenoh(args: argparse.Namespace) -> tuple[Keys, ZenohSettings]:
    """The service's keys and where its [zenoh] table says it is. Without --config: the built-in
    configuration's plant id and the environment's overrides, read without loading the configuration (a
    console call must not import the numeric core: it starts in a fraction of a second)."""
    if args.config is None:
        zenoh = ZenohSettings(**zenoh_from_environment({}, os.environ))
        return Keys(args.plant_id or BUILTIN_PLANT_ID), client_zenoh_settings(zenoh, args)
    from service.config import load_config  # the whole configuration: its schema needs the core's

    cfg = load_config(args.config)
    return Keys(args.plant_id or cfg.plant_id, cfg.namespace), client_zenoh_settings(cfg.zenoh, args)


def run(args: argparse.Namespace) -> int:
    try:
        request_of(args)  # usage errors before any session opens
        keys, settings = service_keys_and_zenoh(args)
    except (UsageError, ValueError) as err:  # a ConfigError is a ValueError
        print(f"apc ctl: {err}", file=sys.stderr)
        return EXIT_USAGE
    try:
        bus = Bus(settings)
    except BusError as err:
        return open_failed(settings, err)
    try:
        return execute(args, bus, keys)
    except KeyboardInterrupt:  # events --follow ends with Ctrl-C
        return EXIT_APPLIED
    finally:
        bus.close()
