"""`apc serve`: the control service. One controller (with `--redundancy auto`, one of a hot-standby
pair, docs/availability.md), or with several `--config` files or a `--fleet` file, a fleet of them in
one process (docs/fleet.md); `--check` builds everything, opens nothing and reports each problem
(exit 2 on any error)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from apc_common import model as model_io
from apc_common.argtypes import positive_float, positive_int
from apc_common.bus import add_zenoh_arguments, zenoh_settings_from_args
from apc_common.errors import describe
from apc_common.wire import FleetKeys, Keys
from apc_common.zenoh_settings import ZenohSettings
from service.availability.fleet import Fleet, FleetFile, FleetPlan, Member
from service.availability.site import site_plan
from service.availability.standby import Pair
from service.commands.check import check_service
from service.config import ConfigError, ServiceConfig, load_config
from service.config.sections import RedundancySettings, RerunSettings
from service.runtime.host import Daemon, serve_until_stopped


def add_controller_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, action=_ConfigFiles, help="service TOML config (default: built-in "
                        "CSTH with the shipped model); several: one controller each, in one process")
    parser.set_defaults(configs=[])
    parser.add_argument("--time-scale", type=positive_float, default=1.0,
                        help="run S times faster than real time (tests)")
    parser.add_argument("--state-dir", type=Path, help="retained state and event log directory "
                        "(also APC_STATE_DIR)")
    parser.add_argument("--id", dest="plant_id", help="plant id: keys plant/<id>/..., apc/<id>/...")
    add_zenoh_arguments(parser)
    parser.add_argument("--redundancy", choices=("single", "auto"), help="auto: one of a hot-standby pair for "
                        "the plant id (docs/availability.md; the config's [redundancy] table); default single")
    parser.add_argument("--instance", help="this instance's name in a pair (default: [redundancy] instance, the "
                        "host name)")
    parser.add_argument("--rrd", type=Path, help="also write the operator traces to this Rerun file")
    parser.add_argument("--max-scans", type=positive_int, help="stop after this many scans (tests, demos)")
    parser.add_argument("--quiet", action="store_true", help="nothing on the console: no line per isolation, mode "
                        "change and alarm while it runs, no summary line on exit")
    parser.add_argument("--check", action="store_true", help="build everything serve builds (model, controller "
                        "and its QP, FTCS, retained-state compatibility) without Zenoh; print the config, warnings "
                        "and what is in force (config or retained); exit 2 on any error")


class _ConfigFiles(argparse.Action):
    """`--config` may be given several times: `args.configs` lists them all, `args.config` is the first."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        namespace.configs = [*namespace.configs, values]
        if namespace.config is None:
            namespace.config = values


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    cfg = load_config(args.config)
    updates: dict[str, Any] = {}
    if args.state_dir is not None:
        updates["state_dir"] = args.state_dir
    if args.plant_id is not None:
        updates["plant_id"] = args.plant_id
    updates["zenoh"] = zenoh_settings_from_args(args, cfg.zenoh)
    if args.redundancy is not None or args.instance is not None:
        given = cfg.redundancy.model_dump(exclude_unset=True)
        given |= {k: v for k, v in (("mode", args.redundancy), ("instance", args.instance)) if v is not None}
        try:
            updates["redundancy"] = RedundancySettings.model_validate(given)
        except ValidationError as err:
            raise ConfigError(f"--redundancy/--instance: redundancy.{describe(err)}") from None
    if args.rrd is not None:
        updates["rerun"] = (cfg.rerun or RerunSettings()).with_file(args.rrd)  # "also": other sinks stay
    Keys(updates.get("plant_id", cfg.plant_id))  # raises ValueError naming plant_id if unusable
    return cfg.model_copy(update=updates)


def run_one(args: argparse.Namespace) -> int:
    """`apc serve` with one controller (alone, or one of a pair)."""
    try:
        cfg = config_from_args(args)
        if args.check:
            return check_service(cfg)  # the --check path: no Zenoh, no state written
        daemon = Daemon(cfg, args.time_scale, args.quiet, pairing=Pair if cfg.redundancy.mode == "auto" else None)
    except (ConfigError, model_io.ModelFileError, ValueError, OSError) as err:  # OSError: the state directory
        print(f"apc serve: {err}", file=sys.stderr)
        return 2

    return serve_until_stopped(daemon, args.max_scans)



# -- a fleet -------------------------------------------------------------------------------------

def _member_loader(path: Path | None, plant_id: str | None, state_dir: Path | None,
                   state_root: Path | None, redundancy: dict[str, str]) -> Callable[[], ServiceConfig]:
    def load() -> ServiceConfig:
        cfg = load_config(path)
        updates: dict[str, Any] = {}
        if redundancy:  # --redundancy auto / --instance: every member one of a pair (docs/fleet.md)
            given = cfg.redundancy.model_dump(exclude_unset=True) | redundancy
            try:
                updates["redundancy"] = RedundancySettings.model_validate(given)
            except ValidationError as err:
                raise ConfigError(f"--redundancy/--instance: redundancy.{describe(err)}") from None
        if plant_id is not None:
            updates["plant_id"] = plant_id
        name = plant_id or cfg.plant_id
        if state_dir is not None:
            updates["state_dir"] = state_dir
        elif state_root is not None:
            updates["state_dir"] = state_root / name
        return cfg.model_copy(update=updates)

    return load


def plan_from_args(args: argparse.Namespace, env: dict[str, str] | None = None) -> FleetPlan:
    """The fleet `--fleet FILE` or several `--config` describe; raises ConfigError naming the field."""
    env = os.environ if env is None else env
    if args.plant_id is not None or args.rrd is not None:
        raise ConfigError("--id and --rrd: one controller only (set plant_id and [rerun] in each configuration)")
    # A state root (flag, else environment) gives each controller its own directory under it.
    state_root = args.state_dir or (Path(env["APC_STATE_DIR"]) if "APC_STATE_DIR" in env else None)
    if args.fleet is not None:
        if args.configs:
            raise ConfigError("--fleet and --config: give one or the other")
        try:
            spec = FleetFile.model_validate(tomllib.loads(args.fleet.read_text()))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"{args.fleet}: cannot read fleet file: {err}") from None
        except ValidationError as err:
            raise ConfigError(f"{args.fleet}: invalid fleet file: {describe(err)}") from None
        base = args.fleet.resolve().parent
        entries = [(None if e.config is None else base / e.config, e.plant_id,
                    None if e.state_dir is None else base / e.state_dir) for e in spec.controllers]
        name, workers, zenoh = spec.fleet.name, spec.fleet.workers, spec.zenoh
        fleet_dir = None if spec.fleet.state_dir is None else base / spec.fleet.state_dir
    else:
        entries = [(path, None, None) for path in args.configs]
        name, workers, zenoh, fleet_dir = "fleet", 2, None, None
    if args.workers is not None:
        workers = args.workers
    if args.fleet_name is not None:
        name = args.fleet_name
    members = []
    redundancy = {k: v for k, v in (("mode", args.redundancy), ("instance", args.instance)) if v is not None}
    for i, (path, plant_id, state_dir) in enumerate(entries):
        load = _member_loader(path, plant_id, state_dir, state_root, redundancy)
        try:
            member_name = load().plant_id
        except ConfigError:  # reported as this controller's failure; the file names it meanwhile
            member_name = plant_id or (path.stem if path is not None else f"controller-{i}")
        members.append(Member(member_name, i, load))
    names = [m.name for m in members]
    if len(set(names)) != len(names):
        raise ConfigError(f"plant_id: each controller needs its own, got {names}")
    dirs = [str(Path(m.load().state_dir).resolve()) for m in members if Fleet._loads(m)]
    if len(set(dirs)) != len(dirs):
        raise ConfigError("state_dir: each controller needs its own (or give --state-dir ROOT)")
    first = next((m.load().zenoh for m in members if Fleet._loads(m)), ZenohSettings())
    FleetKeys(name)
    return FleetPlan(name, workers, zenoh_settings_from_args(args, zenoh or first), members,
                     fleet_dir or state_root or FleetPlan.state_dir)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_controller_arguments(parser)
    parser.add_argument("--fleet", type=Path, help="fleet TOML file: several controllers in this process")
    parser.add_argument("--workers", type=int, help="fleet: scan worker threads (default 2)")
    parser.add_argument("--fleet-name", help="fleet: the process's name, keys apc-fleet/<name>/... (default fleet)")
    parser.add_argument("--site", type=Path, help="site TOML file: this host's fleet of hot-standby pairs, primary "
                        "for the controllers it prefers and standby for the others' (docs/deploy.md, A site)")
    parser.add_argument("--host", help="site: the host this fleet runs on (one of the site file's [[hosts]])")


def run(args: argparse.Namespace) -> int:
    if args.fleet is None and args.site is None and len(args.configs) <= 1:
        return run_one(args)
    try:
        if args.site is not None:
            if args.host is None or args.fleet is not None or args.configs:
                raise ConfigError("--site: give --host NAME (the host this fleet runs on), and no --fleet or --config")
            plan = site_plan(args.site, args.host)
        else:
            plan = plan_from_args(args)
        if args.workers is not None and args.workers < 1:
            raise ConfigError("--workers: need at least 1")
        if args.check:
            return _check(plan)
    except (ConfigError, ValueError) as err:
        print(f"apc serve: {err}", file=sys.stderr)
        return 2
    return serve_until_stopped(Fleet(plan, args.time_scale, args.quiet), args.max_scans)


def _check(plan: FleetPlan) -> int:
    """`apc serve --check` for each controller (service.commands.check), after the process's own settings;
    2 if any controller fails."""
    print(json.dumps({"name": plan.name, "workers": plan.workers, "zenoh": plan.zenoh.effective(),
                      "controllers": [m.name for m in plan.members], "state_dir": str(plan.state_dir)}, indent=1))
    failed = False
    for m in plan.members:
        print(f"== controller {m.name}", flush=True)
        try:
            failed |= check_service(m.load()) != 0
        except (ConfigError, ValueError) as err:
            print(f"apc serve --check: {m.name}: {err}", file=sys.stderr)
            failed = True
    return 2 if failed else 0

