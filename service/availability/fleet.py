"""`apc serve`: one controller (service.commands.daemon), or a fleet of them in one process.

With several `--config` files, or a `--fleet` file, one process hosts one controller per
configuration: each with its own plant id (keys plant/<id>/..., apc/<id>/...), model, state
directory and event log, all on one Zenoh session and one scan scheduler
(service.runtime.scheduler) that spreads their scans over the period (controller i of N at
phase i·period/N) and watches each one. A controller that fails to start (a bad model, a bad
configuration), raises in every scan or stalls is reported and never stops or delays the others.

The process has keys of its own, under its fleet name: `apc-fleet/<name>/status` (every
controller's state and figures, the process's CPU and memory), `apc-fleet/<name>/ops`
(`{"op": "start" | "stop" | "reload", "controller": "<plant id>"}`: one controller, the others
untouched; reload re-reads its configuration and model and resumes from its retained state) and
the liveliness token `apc-fleet/<name>/alive`. The ops key is an engineer's (the secured router
lets only engineers query it), and every request on it, applied or refused, is an op_applied or
op_rejected record (role, requester, the controller's state before and after) in the process's
own log, STATE_DIR/fleet-<name>.jsonl, fsynced before the reply.

A fleet file (TOML):

    [fleet]
    name = "site-a"            # default "fleet"
    workers = 2                # scan worker threads (default 2)
    state_dir = "state"        # its request log (relative to this file; default: the state root, else "state")
    [zenoh]                    # the one session (default: the first controller's [zenoh])
    connect = ["tcp/10.0.0.1:7447"]
    mode = "client"
    [[controllers]]
    config = "csth-1.toml"     # a service configuration (relative to this file; default: built-in CSTH)
    plant_id = "csth-1"        # overrides the configuration's
    state_dir = "state/csth-1" # overrides it too (relative to this file)
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from apc_common.bus import Bus
from apc_common.errors import clip, describe
from apc_common.wire import FleetKeys, Name
from apc_common.zenoh_settings import ZenohSettings
from service.availability.plant_watch import PlantWatch
from service.availability.standby import Pair
from service.config import ConfigError, ServiceConfig
from service.runtime.eventlog import EventLog
from service.runtime.host import Controller, would_start
from service.runtime.scheduler import Scheduler
from service.scan import audit
from service.scan.events import OpApplied, OpRejected, record
from service.scan.requests import MAX_REQUEST_BYTES, Role

# How long stopping a controller waits for its scan in flight.
STOP_WAIT_S = 2.0
# Whose key apc-fleet/<name>/ops is: the secured router lets only engineers query it (docs/security.md).
OPS_ROLE: Role = "engineer"
# What a fleet request changes of a controller, as its audit record shows it.
AUDITED = ("state", "error", "starts")
# Members attached at once at the fleet's start (each a thread that may listen for its pair's other instance).
ATTACH_AT_ONCE = 64


class FleetSection(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: Name = "fleet"
    workers: int = Field(2, ge=1, le=64)
    state_dir: Path | None = None


class MemberEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")

    config: Path | None = None
    plant_id: Name | None = None
    state_dir: Path | None = None


class FleetFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    fleet: FleetSection = Field(default_factory=FleetSection)
    zenoh: ZenohSettings | None = None
    controllers: list[MemberEntry] = Field(min_length=1)


class FleetOp(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    op: Literal["start", "stop", "reload"]
    controller: Name


FLEET_OP = TypeAdapter(FleetOp)


@dataclass
class Member:
    """One hosted controller: how to (re)load its configuration, and what it is now."""

    name: str
    index: int
    load: Callable[[], ServiceConfig]
    controller: Controller | None = None
    state: Literal["running", "stopped", "failed", "stuck"] = "stopped"
    error: str | None = None
    phase_s: float = 0.0
    starts: int = 0


@dataclass
class FleetPlan:
    """The members and the process's settings, before anything starts."""

    name: str
    workers: int
    zenoh: ZenohSettings
    members: list[Member] = field(default_factory=list)
    state_dir: Path = Path("state")  # the process's request log: fleet-<name>.jsonl there

    def ops_log(self) -> EventLog:
        """The process's log of its own requests (opened, and its directory made, here)."""
        return EventLog(self.state_dir, name=f"fleet-{self.name}")


class Fleet:
    """The controllers of one process on one session and one scheduler."""

    def __init__(self, plan: FleetPlan, time_scale: float = 1.0, quiet: bool = False,
                 make_controller: Callable[[ServiceConfig, float, bool], Controller] | None = None) -> None:
        self.plan, self.time_scale, self.quiet = plan, time_scale, quiet
        self.make_controller = make_controller or self._controller
        self.plant_watch: PlantWatch | None = None  # the pairs' one poller of their plants (opened by `run`)
        self.keys = FleetKeys(plan.name)
        self.members = {m.name: m for m in plan.members}
        self.stop_event = threading.Event()
        self.max_scans: int | None = None
        self._ops_lock = threading.Lock()  # one start/stop/reload at a time, and one writer of the log
        self.log: EventLog | None = None  # opened by `run`
        self.started_at = time.monotonic()

    def run(self, max_scans: int | None = None) -> int:
        """Start every controller, run until a signal (or, with `max_scans`, until each has scanned
        that often); 0, or 2 when no controller could start."""
        self.max_scans = max_scans
        try:
            self.log = self.plan.ops_log()
        except OSError as err:
            print(f"apc serve: state_dir: cannot open the fleet's request log in {self.plan.state_dir}: {err}",
                  file=sys.stderr)
            return 2
        self.bus = Bus(self.plan.zenoh)
        shortest = min((m.load().period_s for m in self.members.values() if self._loads(m)), default=1.0)
        self.scheduler = Scheduler(self.plan.workers, replace_after_s=0.1 * shortest / self.time_scale)
        try:
            self.scope = self.bus.scope()
            self.plant_watch = PlantWatch(self.scope)
            self.plant_watch.start()
            self.scope.queryable(self.keys.status, lambda _payload: json.dumps(self.status()).encode())
            self.scope.queryable(self.keys.ops, self._on_ops, with_requester=True)
            self.scope.token(self.keys.alive)
            self._start_all()
            if not any(m.state == "running" for m in self.members.values()):
                print("apc serve: no controller could start", file=sys.stderr)
                return 2
            self.scheduler.run(self.stop_event, until_idle=max_scans is not None)
        finally:
            for member in self.members.values():
                self._stop(member)
            self.plant_watch.close()
            self.scope.close()
            self.bus.close()
            with self._ops_lock:  # a request still in flight is answered, not recorded (said on stderr)
                self.log.close()
                self.log = None
        return 0

    @staticmethod
    def _loads(member: Member) -> bool:
        try:
            member.load()
        except (ConfigError, ValueError):
            return False
        return True

    # -- one controller ----------------------------------------------------------------------------

    def _controller(self, cfg: ServiceConfig, time_scale: float, quiet: bool) -> Controller:
        """A member: a single controller, or with `[redundancy] mode = "auto"` one instance of its pair, whose
        plant the fleet's `PlantWatch` polls (docs/availability.md: a fleet primary for some controllers and
        standby for others)."""
        watch = self.plant_watch
        pairing = None if cfg.redundancy.mode != "auto" else (lambda ctl: Pair(ctl, watch))
        return Controller(cfg, time_scale, quiet, pairing=pairing)

    def _start_all(self) -> None:
        """Every member: built one after another (CPU bound), then attached ATTACH_AT_ONCE at a time (a pair's
        attach listens up to `startup_wait_s` for the other instance's token: 500 of them one after another
        would take 500 times as long)."""
        built = [(m, c) for m in self.members.values() if (c := self._build(m)) is not None]
        for i in range(0, len(built), ATTACH_AT_ONCE):
            threads = [threading.Thread(target=self._attach, args=pair, name=f"apc-attach-{pair[0].name}")
                       for pair in built[i:i + ATTACH_AT_ONCE]]
            for t in threads:
                t.start()
            for t in threads:
                t.join()

    def _start(self, member: Member) -> tuple[bool, str]:
        if member.state in ("running", "stuck"):
            return False, f"{member.name}: already {member.state}"
        controller = self._build(member)
        return (False, member.error or "") if controller is None else self._attach(member, controller)

    def _build(self, member: Member) -> Controller | None:
        """The member's controller, built from its configuration (None: it failed, said on stderr)."""
        try:
            cfg = member.load()
            if cfg.plant_id != member.name:
                raise ValueError(f"plant_id: the configuration now says {cfg.plant_id!r}; stop the fleet to rename")
            controller = self.make_controller(cfg, self.time_scale, self.quiet)
            controller.max_scans = self.max_scans
        except Exception as err:  # a bad model or configuration fails this controller, not the fleet
            self._failed(member, err)
            return None
        return controller

    def _attach(self, member: Member, controller: Controller) -> tuple[bool, str]:
        try:
            controller.attach(self.bus.scope())
        except Exception as err:  # another instance of this name, a session that refuses a key …
            self._failed(member, err)
            return False, member.error or ""
        member.phase_s = member.index * controller.period_wall / len(self.members)
        member.controller, member.state, member.error = controller, "running", None
        member.starts += 1
        self.scheduler.add(controller, member.phase_s)
        return True, f"{member.name} started"

    @staticmethod
    def _failed(member: Member, err: Exception) -> None:
        member.state, member.error = "failed", clip(f"{type(err).__name__}: {err}")
        print(f"apc serve: {member.name}: {member.error}", file=sys.stderr)

    def _stop(self, member: Member) -> tuple[bool, str]:
        controller = member.controller
        if controller is None:
            return False, f"{member.name}: not running ({member.state})"
        if member.name in self.scheduler.names() and not self.scheduler.remove(member.name, STOP_WAIT_S):
            # Its scan is stuck: the scheduler has dropped it; closing it would race the scan.
            member.state, member.error = "stuck", "stopped while its scan was stuck; restart the process"
            member.controller = None
            return False, f"{member.name}: {member.error}"
        controller.close()
        member.controller, member.state = None, "stopped"
        return True, f"{member.name} stopped"

    def _on_ops(self, payload: bytes, requester: str | None = None) -> bytes:
        """A request on the ops key, applied or refused, and its audit record in the log before the
        reply: the state of the controller it names before and after (refused: before only;
        refused unread: neither), at that controller's plant time and scan count (0 when none runs)."""
        who: dict[str, Any] = {"role": OPS_ROLE, "requester": requester, "before": None, "after": None}
        with self._ops_lock:
            parsed = self._parse(payload)
            if isinstance(parsed, str):
                accepted, reason, t_s, scan = False, parsed, 0.0, 0
            else:
                req, member = parsed
                view, running = self._view(member), member.controller
                accepted, reason = self._apply(req, member)
                who["before"], who["after"] = audit.changes(view, self._view(member)) if accepted else (view, None)
                clock = running or member.controller
                t_s, scan = (clock.sup.last_t_s, clock.sup.counters.scans) if clock is not None else (0.0, 0)
            ev = (OpApplied(t_s=t_s, scan=scan, request=req.model_dump(mode="json"), **who) if accepted
                  else OpRejected(t_s=t_s, scan=scan, reason=reason, request=payload[:200].decode(errors="replace"),
                                  **who))
            return _reply(accepted, reason, self._record(ev))

    def _parse(self, payload: bytes) -> tuple[FleetOp, Member] | str:
        """The request and the controller it names, or why it is refused."""
        if len(payload) > MAX_REQUEST_BYTES:
            return f"request too large: {len(payload)} bytes > {MAX_REQUEST_BYTES}"
        try:
            req = FLEET_OP.validate_json(payload)
        except ValidationError as err:
            return clip(f"malformed request: {describe(err)}")
        member = self.members.get(req.controller)
        if member is None:
            return f"controller: {req.controller!r} is not one of {sorted(self.members)}"
        return req, member

    def _apply(self, req: FleetOp, member: Member) -> tuple[bool, str]:
        if req.op == "start":
            return self._start(member)
        if req.op == "stop":
            return self._stop(member)
        try:  # reload: a configuration that does not load, or would not start, leaves the running controller alone
            would_start(member.load())  # the model, the first move, the retained state (read, not written)
        except (ConfigError, ValueError) as err:  # a ModelFileError is a ValueError
            return False, clip(f"reload: {err}")
        if member.controller is not None:
            stopped, reason = self._stop(member)
            if not stopped:
                return False, reason
        return self._start(member)

    @staticmethod
    def _view(member: Member) -> dict[str, Any]:
        """What a request may change of one controller, as status paths (service.scan.audit)."""
        return {f"controllers.{member.name}.{k}": getattr(member, k) for k in AUDITED}

    def _record(self, ev: OpApplied | OpRejected) -> bool:
        """Append and fsync one audit record; False (and said on stderr) when it is not on disk."""
        try:
            if self.log is None:
                raise OSError("the fleet's log is not open")
            self.log.append([record(ev)])
        except OSError as err:
            print(f"apc serve: fleet request log: {err}; not recorded: {json.dumps(record(ev))}", file=sys.stderr)
            return False
        return True

    # -- status --------------------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        controllers = {}
        for name, member in self.members.items():
            entry: dict[str, Any] = {"state": member.state, "error": member.error, "starts": member.starts,
                                     "phase_s": round(member.phase_s, 6)}
            c = member.controller
            if c is not None:
                stats = c.clock.stats
                role = c.pairing.status()
                entry |= {"role": role["role"], "epoch": role["epoch"], "replica_age_s": role.get("replica_age_s"),
                          "mode": c.sup.mode, "scans": stats.scans,
                          "overruns": stats.overruns,
                          "scan_errors": c.scan_errors, "late_samples": c.sup.counters.late_samples,
                          "avg_scan_ms": round(stats.sum_scan_ms / max(stats.scans, 1), 4),
                          "max_scan_ms": round(stats.max_scan_ms, 4)}
                with contextlib.suppress(KeyError):  # stopped meanwhile
                    entry |= self.scheduler.figures(name)
            controllers[name] = entry
        states = [m.state for m in self.members.values()]
        return {"name": self.plan.name, "controllers": controllers,
                **{s: states.count(s) for s in ("running", "stopped", "failed", "stuck")},
                "workers": self.plan.workers, "replaced_workers": self.scheduler.replaced_workers,
                "cpu_s": round(time.process_time(), 3), "rss_mb": round(rss_mb(), 2),
                "uptime_s": round(time.monotonic() - self.started_at, 3), "time_scale": self.time_scale}


def _reply(accepted: bool, reason: str, durable: bool) -> bytes:
    return json.dumps({"accepted": accepted, "reason": reason, "durable": durable}).encode()


def rss_mb() -> float:
    """This process's resident memory (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


# -- the plan from the command line -----------------------------------------------------------------


__all__ = ["Fleet", "FleetFile", "FleetPlan", "Member"]
