"""`apc state show|reset --state-dir DIR`: look at, or set aside, the service's retained state.

`show` prints what a restart would resume from (plant id, the fingerprint it was written for,
mode, setpoints, manual outputs, last command, FTCS switch, compensation in force, the alarms not
normal or shelved), the event log files and their last event id, and (one of a hot-standby pair)
the epoch it last commanded with and the highest it has seen — after both of a pair died, the one
with the higher last event id was the last primary and restarts first (docs/availability.md);
`reset` renames `retained.json` to `retained.json.reset-<UTC time>` (kept for inspection; the
event log is untouched), so the next `apc serve` starts fresh from its config.
Stop the service first: a running service writes the file every scan.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from service.runtime.eventlog import read_all
from service.runtime.retain import RetainedStore, slot_path

STATE_FILE = "retained.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("show", "reset"), help="show: print the retained state; reset: set it "
                        "aside so the next start uses the config")
    parser.add_argument("--state-dir", type=Path, default=os.environ.get("APC_STATE_DIR", "state"),
                        help="the service's state directory (default: APC_STATE_DIR, else ./state)")
    parser.add_argument("--json", action="store_true", help="show: print the whole document as JSON")


def run(args: argparse.Namespace) -> int:
    path = Path(args.state_dir) / STATE_FILE
    try:
        state = RetainedStore.read(path)
    except ValueError as err:
        state = None
        if args.action == "show":
            print(f"apc state: {err}", file=sys.stderr)
            return 2
    if args.action == "reset":
        return _reset(path)
    if state is None:
        print(f"apc state: {path}: no retained state (a start uses the config)")
        return 0
    if args.json:
        print(json.dumps(state, indent=1, sort_keys=True))
        return 0
    ftcs = state.get("core", {}).get("ftcs", {})
    comp = {k: v for k, v in (ftcs.get("compensation") or {}).items() if v}
    print(f"{path}")
    for key in ("plant_id", "fingerprint", "mode", "setpoints", "manual_outputs", "last_command", "ftcs_enabled"):
        print(f"  {key}: {state.get(key)}")
    print(f"  compensation in force: {comp or 'none'}")
    alarms = [f"{a['alarm']} {a['state']}{' (shelved)' if a['shelved_until_s'] is not None else ''}"
              for a in (state.get("alarms") or {}).get("alarms", [])
              if a["state"] != "normal" or a["shelved_until_s"] is not None]
    print(f"  alarms not normal or shelved: {', '.join(alarms) or 'none'}")
    logs = sorted(p.name for p in Path(args.state_dir).glob("events*.jsonl*"))
    records = read_all(Path(args.state_dir))
    print(f"  event log: {', '.join(logs) or 'none'} (last event id {records[-1]['id'] if records else 0})")
    epoch_path = Path(args.state_dir) / "epoch.json"
    if epoch_path.exists():
        pair = RetainedStore.read(epoch_path) or {}
        seen = pair.get("seen", pair.get("epoch"))
        print(f"  pair: last commanded with epoch {pair.get('epoch')}, highest seen {seen}")
    return 0


def _reset(path: Path) -> int:
    """Set the retained document and its scan slot (service.runtime.retain: the newest scan's copy) aside."""
    present = [p for p in (path, slot_path(path)) if p.exists()]
    if not present:
        print(f"apc state: {path}: no retained state; nothing to reset")
        return 0
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for p in present:
        aside = p.with_name(f"{p.name}.reset-{stamp}")
        os.replace(p, aside)
        print(f"apc state: {p} moved to {aside}; the next start uses the config")
    return 0
