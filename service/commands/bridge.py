"""`apc bridge`: the OPC UA gateway and its tools.

    apc bridge opcua --config bridge.toml [--time-scale S] [zenoh flags] [--quiet]
    apc bridge certs --out DIR --name NAME --uri URN [--server] [--host H]...
    apc bridge bench [--tags 100] [--samples 60] [--json]

`opcua` runs the gateway (docs/opcua.md); `certs` writes a self-signed application certificate
(DER) and key (PEM); `bench` measures the latency the bridge adds, each way, on loopback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from apc_common.bus import BusError, add_zenoh_arguments, zenoh_settings_from_args
from service.edge.opcua.config import BridgeConfigError, load_bridge_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bridge_command", required=True, metavar="WHAT")
    gw = sub.add_parser("opcua", help="run the OPC UA ↔ Zenoh gateway")
    gw.add_argument("--config", type=Path, required=True, help="bridge TOML file (docs/opcua.md)")
    gw.add_argument("--time-scale", type=float, default=None, help="override the file's time_scale (tests)")
    add_zenoh_arguments(gw)
    gw.add_argument("--quiet", action="store_true", help="no start-up line (the exit summary remains)")
    certs = sub.add_parser("certs", help="write a self-signed OPC UA application certificate and key")
    certs.add_argument("--out", type=Path, required=True, help="folder for NAME-cert.der and NAME-key.pem")
    certs.add_argument("--name", required=True, help="common name and file stem")
    certs.add_argument("--uri", required=True, help="application URI (must match the application's)")
    certs.add_argument("--server", action="store_true", help="a server certificate (default: client)")
    certs.add_argument("--host", action="append", default=None, help="DNS name or IP in the certificate")
    bench = sub.add_parser("bench", help="latency the bridge adds, each way (prints figures)")
    bench.add_argument("--tags", type=int, default=100, help="outputs and inputs each (default 100)")
    bench.add_argument("--samples", type=int, default=60, help="1 s samples to measure (default 60)")
    bench.add_argument("--json", action="store_true", help="one JSON object instead of a table")


def run(args: argparse.Namespace) -> int:
    if args.bridge_command == "certs":
        from service.edge.opcua.certs import make_certificate

        hosts = tuple(args.host) if args.host else ("localhost", "127.0.0.1")
        paths = make_certificate(args.out, args.name, args.uri, server=args.server, hosts=hosts)
        print(f"wrote {paths.certificate} and {paths.private_key}")
        return 0
    if args.bridge_command == "bench":
        from service.commands.opcua_bench import run_bench

        return run_bench(args.tags, args.samples, args.json)
    try:
        cfg = load_bridge_config(args.config)
        updates: dict = {"zenoh": zenoh_settings_from_args(args, cfg.zenoh)}
        if args.time_scale is not None:
            if args.time_scale <= 0:
                raise BridgeConfigError("--time-scale: must be > 0")
            updates["time_scale"] = args.time_scale
        cfg = cfg.model_copy(update=updates)
    except BridgeConfigError as err:
        print(f"apc bridge: {err}", file=sys.stderr)
        return 2
    try:
        from service.edge.opcua.bridge import run_bridge
    except ImportError as err:  # the optional extra is missing
        print(f"apc bridge: {err}; install it with: pip install '.[opcua]'", file=sys.stderr)
        return 2

    try:
        return run_bridge(cfg, args.quiet)
    except BusError as err:
        print(f"apc bridge: {err}", file=sys.stderr)
        return 2
