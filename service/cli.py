"""The `apc` command: one entry point, a subcommand per job.

Each subcommand lives in its own module exposing `add_arguments(parser)` and `run(args) -> int`.
Only the module of the subcommand asked for is imported (a console call must not load the numeric
core, the viewer and the studies: `apc ctl status` starts in a fraction of a second), so `apc --help`
lists the subcommands from this table alone.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name → (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("service.commands.serve", "run the control service: the 1 s MPC + FTCS scan loop over Zenoh (one "
              "controller, or a fleet in one process)"),
    "emulate": ("plant_emulator.process", "run a plant emulator (CSTH or Shell problem) over Zenoh"),
    "identify": ("service.commands.identify", "identify an innovations-form model from plant data"),
    "excite": ("service.commands.excite", "design an identification experiment for any plant, and run it (CSV)"),
    "simulate": ("service.commands.simulate", "lock-step closed-loop simulation and Monte Carlo studies"),
    "reproduce": ("service.commands.reproduce", "reproduce the paper's studies and write REPORT.md"),
    "demo": ("service.commands.demo", "the demo: emulator + service over Zenoh, sequential CSTH faults"),
    "state": ("service.commands.state", "show or reset the service's retained state (apc state show|reset "
              "--state-dir DIR)"),
    "bench": ("service.commands.bench", "benchmarks that print figures (apc bench core | fleet | bridge | site | kpi)"),
    "ctl": ("service.commands.ctl", "the operators' and engineers' console of a running service: status, events, "
            "setpoints, modes, limits, CV/MV, alarms, FTCS (apc ctl ACTION --help)"),
    "bridge": ("service.commands.bridge", "gateway to a plant's OPC UA server (apc bridge opcua --config FILE)"),
    "report": ("service.commands.report", "a shift report with plots from a service's event log (apc report "
               "--state-dir DIR --out report.html)"),
}

DESCRIPTION = "Model predictive control with GLR fault tolerant control: service, plant emulator, tools."


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The `apc` parser; with `command`, that subcommand's arguments are added (its module imported),
    the others listed by name and help only."""
    parser = argparse.ArgumentParser(prog="apc", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        if name != command:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command if command in SUBCOMMANDS else None).parse_args(argv)
    try:
        return int(args._run(args))
    except BrokenPipeError:  # the reader went away (`apc ctl status | head -1`): nothing more to print
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        return 0


if __name__ == "__main__":
    sys.exit(main())
