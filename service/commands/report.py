"""`apc report`: a shift report from a service's state directory, one HTML file with plots that opens
offline in a browser.

  apc report --state-dir DIR [--from T] [--to T] --out report.html [--title TEXT]

It reads the event log the service keeps (DIR/events.jsonl and its rotated parts, in record order) and
takes the records whose plant time lies in [from, to]: each CV against its setpoint and limits, each MV
against its limits (from the `kpi_snapshot` events, one per KPI bucket), the KPIs over time, the alarms,
the mode and the operator's actions as a timeline, the events (docs/kpi.md). T is plant time in seconds,
or with a unit (90m, 8h, 1d); a negative T counts back from the log's last record: `--from=-8h` (with the `=`, as
argparse needs for a value that starts with a minus) is the last shift. Default: the whole log.

Exit codes: 0 written; 2 usage error (no log in DIR, a bad time, an empty period, the output not writable).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

from service.commands.report_html import build

UNITS = {"": 1.0, "s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}


def plant_time(text: str) -> tuple[float, bool]:
    """(seconds, relative to the end) of a --from/--to value; raises ValueError."""
    match = re.fullmatch(r"\s*(-?)(\d+(?:\.\d+)?)\s*([smhd]?)\s*", text)
    if match is None:
        raise ValueError(f"{text!r}: a plant time in seconds, or with a unit (90m, 8h, 1d); negative: back from "
                         "the log's end")
    sign, number, unit = match.groups()
    return float(number) * UNITS[unit] * (-1.0 if sign else 1.0), bool(sign)


def log_files(state_dir: Path) -> list[Path]:
    """The event log's files, oldest first (events.N.jsonl, …, events.1.jsonl, events.jsonl)."""
    rotated = sorted(state_dir.glob("events.*.jsonl"), key=lambda p: -int(p.name.split(".")[1])
                     if p.name.split(".")[1].isdigit() else 0)
    current = state_dir / "events.jsonl"
    return [p for p in rotated if p.name.split(".")[1].isdigit()] + ([current] if current.exists() else [])


def read_records(state_dir: Path, unreadable: list[str] | None = None) -> list[dict[str, Any]]:
    """Every complete record of the log, in id order. A line that is no record is skipped; with `unreadable`,
    each such line but a file's torn last one (a kill mid-write) is appended to it, for the user to be told."""
    records = []
    for path in log_files(state_dir):
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
        for n, line in enumerate(lines):
            try:
                rec = json.loads(line)
            except ValueError:
                rec = None
            if isinstance(rec, dict) and isinstance(rec.get("kind"), str) and isinstance(rec.get("t_s"), int | float):
                records.append(rec)
            elif unreadable is not None and n < len(lines) - 1 and line.strip():
                unreadable.append(f"{path.name}:{n + 1}")
    return sorted(records, key=lambda r: r.get("id", 0))


def plant_of(state_dir: Path) -> str:
    """The plant id the state directory's retained state names, else the directory's name."""
    try:
        plant = json.loads((state_dir / "retained.json").read_text(encoding="utf-8")).get("plant_id")
    except (OSError, ValueError, AttributeError):
        plant = None
    return plant if isinstance(plant, str) else state_dir.resolve().name


def period(records: list[dict[str, Any]], start: str | None, end: str | None) -> tuple[float, float]:
    """[from, to] in plant time; raises ValueError."""
    last = max(r["t_s"] for r in records)
    first = min(r["t_s"] for r in records)

    def resolve(text: str | None, default: float) -> float:
        if text is None:
            return default
        t, relative = plant_time(text)
        return last + t if relative else t

    # Within the log: --from=-8h on a shorter log starts at its first record (a report of negative times is none).
    t0, t1 = max(resolve(start, first), first), min(resolve(end, last), last)
    if not t1 > t0:
        raise ValueError(f"--from {t0:.0f} s is not before --to {t1:.0f} s")
    return t0, t1


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--state-dir", type=Path, required=True, help="the service's state directory (its event log)")
    p.add_argument("--from", dest="start", help="plant time the report starts at (s, or 90m / 8h / 1d; negative: "
                   "back from the log's end, written --from=-8h; default: the log's first record)")
    p.add_argument("--to", dest="end", help="plant time it ends at (as --from; default: the log's last record)")
    p.add_argument("--out", type=Path, required=True, help="the HTML file to write")
    p.add_argument("--title", help="the report's title (default: 'Shift report: <plant> …')")


def run(args: argparse.Namespace) -> int:
    try:
        if not log_files(args.state_dir):
            raise ValueError(f"{args.state_dir}: no event log (events.jsonl) in this directory")
        unreadable: list[str] = []
        records = read_records(args.state_dir, unreadable)
        if unreadable:
            print(f"apc report: {len(unreadable)} lines of the event log are no record and are left out (first: "
                  f"{unreadable[0]})", file=sys.stderr)
        if not records:
            raise ValueError(f"{args.state_dir}/events.jsonl: no records")
        t0, t1 = period(records, args.start, args.end)
    except ValueError as err:
        print(f"apc report: {err}", file=sys.stderr)
        return 2
    chosen = [r for r in records if t0 <= r["t_s"] <= t1]
    if not chosen:
        print(f"apc report: no records between {t0:.0f} s and {t1:.0f} s", file=sys.stderr)
        return 2
    title = args.title or f"Shift report: {plant_of(args.state_dir)}, plant time {t0:.0f}–{t1:.0f} s"
    try:
        args.out.write_text(build(chosen, t0, t1, title), encoding="utf-8")
    except OSError as err:
        print(f"apc report: {args.out}: {err}", file=sys.stderr)
        return 2
    print(f"apc report: {args.out} ({len(chosen)} records, plant time {t0:.0f}–{t1:.0f} s)")
    return 0
