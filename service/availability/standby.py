"""One controller's side of a hot-standby pair on the bus: roles, replication, takeover.

`Pair` is the `Pairing` (service.runtime.pairing) of a controller with `[redundancy] mode = "auto"`; the rules are
`service.availability.redundancy` (pure). Keys (docs/availability.md):

- the primary holds the liveliness token apc/<id>/primary/<instance>, answers apc/<id>/status and
  the ops keys, commands with its epoch, and after each write of its state or events publishes a
  `Replica` on apc/<id>/retained (from the writer thread: after the fsync, before an accepted
  request is answered; the request then also waits for the standby's acknowledgement on
  apc/<id>/standby/sync, at most `sync_wait_s`);
- the standby answers apc/<id>/standby/status (never ops), publishes nothing to the plant, keeps
  every admitted sample newer than the state it follows, restores each newer replica (the same
  pydantic models and fingerprint check as a restart, `Supervisor.restore_hot`), and mirrors the
  primary's events (from the replica and from apc/<id>/events) into its own log with their ids.

Takeover, in the standby's scan after the last other primary token went: a new epoch (seen + 1,
fsynced to `epoch.json` before the first command), the log's numbering moved past the primary's
last id, the primary's keys declared, and the core caught up on the samples since the state
(the supervisor steps once per sample) before the scan's command. From a replica received within
`hot_state_periods` and with every sample since it in hand, the mode in force continues: the
state is the primary's of a scan or two ago, so the command is what the primary would have sent;
from an older one, after lost samples, or with none, the takeover is a restart (auto resumes
through fallback).

A primary steps down at once (the next command is not sent) when it sees a newer epoch: another
instance's replica, a command on plant/<id>/cmd, or the plant's refusal on plant/<id>/stale.
A standby's own role events go to `STATE_DIR/role.jsonl`, not to the pair's numbered log.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from apc_common.bus import BusError
from apc_common.wire import Keys, Measurement
from service.availability.pair_link import PairLink
from service.availability.redundancy import (
    PLANT_GAP_MIN_S,
    PLANT_GAP_PERIODS,
    REJOIN_WAIT_S,
    RolePolicy,
    clock_offset,
    may_take_over,
    pair_digest,
    plant_in_view,
)
from service.config import ServiceConfig
from service.runtime.eventlog import EventLog
from service.runtime.pairing import Paired
from service.runtime.retain import RetainedStore
from service.runtime.statewriter import StateWriter
from service.scan.events import ClockSkew, RoleChanged, record
from service.scan.retained import Replica
from service.scan.supervisor import Supervisor

if TYPE_CHECKING:
    from apc_common.bus import Scope
    from service.availability.plant_watch import PlantWatch

# Samples a standby keeps beyond the state it follows (more: the state is old, the takeover a restart).
BUFFER_SAMPLES = 64


class DuplicateInstanceError(BusError):
    """Another live instance of the pair has this instance's name (`apc serve` exits 2)."""


class Host(Protocol):
    """What a `Pair` uses of the controller that holds it (`service.runtime.host.Controller`)."""

    config: ServiceConfig
    keys: Keys
    sup: Supervisor
    writer: StateWriter
    log: EventLog
    period_wall: float
    quiet: bool
    previous_scan_wall: float | None

    def declare_service_keys(self, scope: Scope) -> None: ...

    def _on_status(self, payload: bytes) -> bytes: ...

    def _report(self, ev: Any) -> None: ...


class Pair(PairLink):
    """The redundancy edge of one controller (see the module docstring): its `Pairing`
    (service.runtime.pairing) when `[redundancy] mode = "auto"`."""

    def __init__(self, ctl: Host, plant_watch: PlantWatch | None = None) -> None:
        """`plant_watch`: a fleet's one poller of its plants' counters (None: this pair polls its own)."""
        self.ctl = ctl
        self.plant_watch = plant_watch
        self.settings = ctl.config.redundancy
        self.epoch_store = RetainedStore(ctl.config.state_dir, "epoch.json")
        persisted = self.epoch_store.load() or {}
        epoch = int(persisted.get("epoch", 0))
        # The highest epoch seen anywhere (replicas, commands, the plant), persisted: a restart,
        # whichever instance comes back first, never takes an epoch the pair used.
        seen = max(epoch, int(persisted.get("seen", 0)))
        self.policy = RolePolicy(self.settings.instance, role="standby", epoch=epoch, seen=seen)
        self._persisted_seen = seen
        self.role_log = EventLog(ctl.config.state_dir, name="role")
        self.buffer: deque[Measurement] = deque(maxlen=BUFFER_SAMPLES)
        self._cond = threading.Condition()  # guards what Zenoh's callbacks set
        self._others: set[str] = set()  # other instances holding the primary token
        self._instances: set[str] = set()  # other live instances (their apc/<id>/instance/<name> tokens)
        # The primary's view of its standby: whether the last accepted request was acknowledged (None: no
        # request yet, or no standby).
        self.standby_in_sync: bool | None = None
        self._replica: Replica | None = None  # the newest replica with a state, not yet followed
        self._replica_wall = 0.0  # when the followed state arrived (time.time())
        self._followed_wall: float | None = None
        self._primary_last_id = 0  # the primary's last event id, as its replicas say
        # The standby's acknowledgement: the last event id of the newest replica it accepted, and
        # whether it follows the primary (False after a refused replica: no acknowledgement).
        self._synced_id = 0
        self._in_sync = False
        self.digest = pair_digest(ctl.config.model_dump(mode="json"))
        self._followed_epoch = 0  # the epoch of the primary whose replicas it follows
        self._step_down: str | None = None
        # Stepped down for a newer epoch: the last sign of that commander (the step-down, its command,
        # the plant applying its epoch at a later step), or None. No takeover while signs keep coming
        # (`redundancy.may_take_over`); none for `startup_wait_s` and no token: it re-takes.
        self._quiet_since: float | None = None
        self._plant_epoch_step: tuple[int, int] | None = None
        # The newest epoch's last command seen on plant/<id>/cmd: what a takeover that restored no
        # replica holds through fallback (the plant's inputs now), as a restart holds its retained one.
        self._plant_command: tuple[int, dict[str, float]] | None = None  # (newest epoch, its last step) at the plant
        # During attach: whether another live instance holds this instance's name (None: checked).
        self._name_taken: bool | None = False
        self._closed = threading.Event()
        self.replicas = 0
        self.retakes = 0  # takeovers after a step-down whose newer commander gave no sign of life
        self.replicas_refused = 0
        self.events_refused = 0  # records not mirrored: invalid, or an id the primary never announced
        self.twins_seen = 0  # replicas of another session with this instance's name
        self.clock_offset_s: float | None = None  # the plant's samples off this clock's window (a standby)
        self.takeovers = 0
        self.step_downs = 0
        self.last_refusal: str | None = None
        self._scope: Scope | None = None
        # The plant's samples, seen by this standby: since when they come without a gap, and the last one.
        self._samples_since: float | None = None
        self._last_sample_wall: float | None = None

    # -- start ------------------------------------------------------------------------------

    @property
    def epoch(self) -> int:
        return self.policy.epoch

    @property
    def instance(self) -> str:
        return self.policy.instance

    def attach(self, bus: Scope) -> None:
        """Subscribe, listen for a primary (`startup_wait_s`), then take the role the pair leaves. `bus`: the
        controller's scope (its own session, or its part of a fleet's)."""
        self.bus = bus
        self._zid = bus.zid  # before the callbacks that compare with it
        keys = self.ctl.keys
        self.replica_pub = bus.publisher(keys.retained)
        bus.on_payload(keys.retained, self._on_replica)
        bus.on_payload(keys.events, self._on_event)
        bus.on_payload(keys.cmd, self._on_command)
        bus.on_payload(keys.stale, self._on_stale)
        name_key = f"{keys.instance}/{self.policy.instance}"
        bus.on_liveliness(name_key, self._on_name_token)
        bus.on_liveliness(f"{keys.instance}/*", self._on_instance_token)
        bus.on_liveliness(f"{keys.primary}/*", self._on_primary_token)
        with self._cond:
            self._cond.wait_for(lambda: bool(self._others) or self._name_taken,
                                timeout=self.settings.startup_wait_s + self.settings.defer_start_s)
            other = sorted(self._others)
            taken, self._name_taken = self._name_taken, None
        if taken:
            raise DuplicateInstanceError(
                f"another instance named {self.policy.instance!r} is running for {self.ctl.config.plant_id} "
                f"({name_key} is alive): each instance of a pair needs its own [redundancy] instance / --instance "
                "(with the systemd drop-in: %H, so each host must have a unique host name)")
        bus.token(name_key)
        self._poll_plant()  # the plant's newest epoch counts in a takeover's `seen + 1`
        if self.plant_watch is not None:  # a fleet's: one query for all its plants
            self.plant_watch.add(self.ctl.keys, self.take_plant_counters)
        else:
            threading.Thread(target=self._watch_plant, name="apc-pair-plant", daemon=True).start()
        if other:
            self._enter_standby("single", f"primary {other[0]} is running")
        else:
            self._enter_primary("single", "no primary running", numbered=True)

    def close(self) -> None:
        self._closed.set()
        if self.plant_watch is not None:
            self.plant_watch.remove(self.ctl.keys)
        if self._scope is not None:
            self._scope.close()
        self.role_log.close()

    # -- the scan (under the controller's lock) ---------------------------------------------------

    def before_scan(self, samples: list[Measurement]) -> Paired | None:
        """The samples this scan's supervisor runs on, or None: a standby's scan (nothing sent)."""
        if self.policy.role == "primary":
            with self._cond:
                reason, self._step_down = self._step_down, None
            if reason is None:
                self._persist_seen()
                return Paired(samples)
            with self._cond:
                self._quiet_since = time.time()
            self._enter_standby("primary", reason)
        self.buffer.extend(samples)
        self._check_clock(samples)
        self._follow()
        self._persist_seen()
        now = time.time()
        self._watch_samples(bool(samples), now)
        with self._cond:
            waits = not (may_take_over(bool(self._others), self._quiet_since, now, self.settings.startup_wait_s)
                         and plant_in_view(self._samples_since, now, max(self.settings.startup_wait_s, REJOIN_WAIT_S)))
        fresh = [s for s in self.buffer if s.seq > self.ctl.sup.last_seq]
        if waits or not fresh:  # a primary commands, or there is no plant data to command from
            return None
        with self._cond:
            retaken, self._quiet_since = self._quiet_since is not None, None
        return self._take_over(fresh, retaken)

    def may_command(self) -> bool:
        """Whether the scan's command goes out: a primary with no newer epoch seen (it steps down
        at the next scan; a command computed meanwhile is not sent)."""
        with self._cond:
            return self.policy.role == "primary" and self._step_down is None

    def _follow(self) -> None:
        with self._cond:
            rep, self._replica = self._replica, None
            received = self._replica_wall
        if rep is None or rep.state is None:
            return
        try:
            self.ctl.sup.restore_hot(rep.state, f"replica from {rep.instance}")
        except ValueError as err:
            with self._cond:
                self.replicas_refused += 1
                self._in_sync = False
            self._refused(str(err))
            return
        self._followed_wall = received
        self.ctl.writer.submit(rep.state, [])  # a restarted standby resumes from the newest state
        last = self.ctl.sup.last_seq
        while self.buffer and self.buffer[0].seq <= last:
            self.buffer.popleft()

    def _watch_samples(self, sampled: bool, now: float) -> None:
        """Since when the plant's samples have come without a gap of PLANT_GAP_PERIODS, at least PLANT_GAP_MIN_S
        (`plant_in_view`)."""
        if not sampled:
            return
        gap_s = max(PLANT_GAP_PERIODS * self.ctl.period_wall, PLANT_GAP_MIN_S)
        if self._last_sample_wall is None:
            # In view since this instance began: its start already listened for a primary (`attach`), so a
            # primary killed soon after must not wait REJOIN_WAIT_S (its takeover would turn cold: fallback).
            self._samples_since = -math.inf
        elif now - self._last_sample_wall > gap_s:  # back from a split: listen before taking over
            self._samples_since = now
        self._last_sample_wall = now

    def _check_clock(self, samples: list[Measurement]) -> None:
        """While following: warn (once per episode, `clock_skew`) when the plant's samples fall outside
        the freshness window of this host's clock, before a takeover would refuse them."""
        ctl = self.ctl
        offset = clock_offset((s.wall_time for s in samples), time.time(), ctl.period_wall, ctl.age_allowance_s)
        if samples and (offset is None) != (self.clock_offset_s is None):
            if offset is not None:
                self.role_event(ClockSkew(t_s=ctl.sup.last_t_s, scan=ctl.sup.counters.scans,
                                          instance=self.policy.instance, offset_s=offset,
                                          allowance_s=ctl.age_allowance_s))
                print(f"apc serve: standby: the plant's samples are {offset:+.3f} s off this host's clock "
                      f"(allowed {ctl.age_allowance_s:g} s): a takeover would refuse them", file=sys.stderr, flush=True)
            self.clock_offset_s = offset

    def _persist_seen(self) -> None:
        """Persist the highest epoch seen when it grew (before this instance could take over with it)."""
        with self._cond:
            seen = self.policy.seen
        if seen > self._persisted_seen:
            self.epoch_store.save({"epoch": self.policy.epoch, "seen": seen}, durable=True)
            self._persisted_seen = seen

    def _take_over(self, fresh: list[Measurement], retaken: bool) -> Paired:
        ctl = self.ctl
        period = ctl.period_wall
        now = time.time()
        # Hot: a recent state, and every sample since it in hand (the first one follows it directly).
        hot = (self._followed_wall is not None and now - self._followed_wall <= self.settings.hot_state_periods * period
               and fresh[0].seq == ctl.sup.last_seq + 1)
        with self._cond:
            last_id = self._primary_last_id
        ctl.writer.mirror([], last_id)  # numbering continues after the primary's last event
        reason = (f"primary gone; hot state, {len(fresh)} samples caught up" if hot else
                  f"primary gone; cold state (a restart: through fallback), {len(fresh)} samples buffered")
        if retaken:  # a commander it stepped down for, then never saw: alarm-worthy (role_changed, WARN)
            self.retakes += 1
            reason = (f"re-taken: no sign of the commander of epoch {self.policy.seen} for "
                      f"{self.settings.startup_wait_s:g} s and no primary token; {reason}")
        self._enter_primary("standby", reason, numbered=True)
        if not hot:
            with self._cond:
                held = self._plant_command
            # Never followed a state (refused, or joined late): hold the plant's inputs, not the model's u0.
            plant = (np.array([held[1][n] for n in ctl.sup.inputs])
                     if held is not None and set(held[1]) == set(ctl.sup.inputs) else None)
            ctl.sup.take_over_cold(plant, f"a standby took over ({reason}): no command from a state this old")
        self.takeovers += 1
        # The samples since the state arrived after it: the window starts one period before it.
        ctl.previous_scan_wall = (self._followed_wall if hot else now) - period
        self.buffer.clear()
        # Hot: every buffered sample, the primary having answered all but the newest. Cold, a restart: the
        # newest only (stepping the supervisor through every buffered one would count as good scans and
        # leave fallback within this very scan).
        return Paired(fresh, len(fresh) - 1) if hot else Paired(fresh[-1:])

    # -- roles ---------------------------------------------------------------------------------

    def _enter_primary(self, previous: str, reason: str, numbered: bool) -> None:
        epoch = self.policy.become_primary()
        self.epoch_store.save({"epoch": epoch, "seen": epoch}, durable=True)
        self._persisted_seen = epoch  # before the first command of this epoch
        self._declare(primary=True)
        self._announce(RoleChanged(t_s=self.ctl.sup.last_t_s, scan=self.ctl.sup.counters.scans, previous=previous,
                                   role="primary", epoch=epoch, instance=self.policy.instance, reason=reason),
                       numbered)

    def _enter_standby(self, previous: str, reason: str) -> None:
        if previous == "primary":
            self.step_downs += 1
        self.policy.step_down()
        self._declare(primary=False)
        self._announce(RoleChanged(t_s=self.ctl.sup.last_t_s, scan=self.ctl.sup.counters.scans, previous=previous,
                                   role="standby", epoch=self.policy.epoch, instance=self.policy.instance,
                                   reason=reason), numbered=False)

    def _announce(self, ev: RoleChanged, numbered: bool) -> None:
        if numbered:
            self.ctl.writer.submit(None, [ev], durable=True)
        else:
            self.role_event(ev)
        if not self.ctl.quiet:
            print(f"apc serve: {self.ctl.config.plant_id} {ev.instance}: {ev.previous} -> {ev.role} "
                  f"(epoch {ev.epoch}): {ev.reason}", flush=True)

    def role_event(self, ev: Any) -> None:
        """An event of this instance while it is not the primary: its own log, not the pair's numbering."""
        self.role_log.append([record(ev)])

    @property
    def numbered(self) -> bool:
        """Whether this instance's events belong to the pair's numbered log (it is the primary)."""
        return self.policy.role == "primary"

    def _declare(self, primary: bool) -> None:
        """The keys of the role: the primary's token, status and ops; or the standby's status and sync."""
        if self._scope is not None:
            self._scope.close()
        scope = self._scope = self.bus.scope()
        keys = self.ctl.keys
        if primary:
            self.ctl.declare_service_keys(scope)
            scope.token(f"{keys.primary}/{self.policy.instance}")
        else:
            scope.queryable(keys.standby_status, self.ctl._on_status)
            scope.queryable(keys.standby_sync, self._on_sync)

    def status(self) -> dict[str, Any]:
        return self.policy.as_status() | {
            "takeovers": self.takeovers, "step_downs": self.step_downs, "replicas": self.replicas,
            "replicas_refused": self.replicas_refused, "buffered_samples": len(self.buffer), "retakes": self.retakes,
            "events_refused": self.events_refused, "standby_in_sync": self.standby_in_sync,
            "in_sync": self._in_sync, "last_refusal": self.last_refusal,
            "twins_seen": self.twins_seen, "clock_offset_s": self.clock_offset_s,
            # How old the state this standby follows is (None: it follows none): a site's drill waits for it.
            "replica_age_s": None if self._followed_wall is None or self.policy.role != "standby"
            else round(time.time() - self._followed_wall, 3),
            "seen_epoch": self.policy.seen}


__all__ = ["Host", "Pair"]
