"""The `apc` command: one entry point, a subcommand per job.

Each subcommand lives in its own module exposing `add_arguments(parser)` and
`run(args) -> int`; this file only wires them up.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name → (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("service.fleet", "run the control service: the 1 s MPC + FTCS scan loop over Zenoh (one "
              "controller, or a fleet in one process)"),
    "emulate": ("plant_emulator.process", "run a plant emulator (CSTH or Shell problem) over Zenoh"),
    "identify": ("service.identification.run", "identify an innovations-form model from plant data"),
    "excite": ("service.excite", "design an identification experiment for any plant, and run it (CSV)"),
    "simulate": ("service.simulate", "lock-step closed-loop simulation and Monte Carlo studies"),
    "reproduce": ("service.reproduce", "reproduce the paper's studies and write REPORT.md"),
    "demo": ("service.demo", "the demo: emulator + service over Zenoh, sequential CSTH faults"),
    "state": ("service.state_cli", "show or reset the service's retained state (apc state show|reset --state-dir DIR)"),
    "bench": ("service.bench", "benchmarks that print figures (apc bench core | fleet)"),
    "ctl": ("service.ctl", "the operators' and engineers' console of a running service: status, events, "
            "setpoints, modes, limits, CV/MV, alarms, FTCS (apc ctl ACTION --help)"),
    "bridge": ("service.opcua.cli", "gateway to a plant's OPC UA server (apc bridge opcua --config FILE)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="apc",
        description="Model predictive control with GLR fault tolerant control: service, plant emulator, tools.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args._run(args))


if __name__ == "__main__":
    sys.exit(main())
