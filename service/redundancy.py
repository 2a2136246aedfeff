"""The hot-standby pair's rules, without I/O: roles, epochs, the plant's fence, the replica message.

Two `apc serve` instances for one plant (docs/availability.md). The *primary* commands the plant
and publishes a `Replica` (its retained state, stream position, last event id, epoch) every
scan; the *standby* follows it and takes over when the primary's liveliness token goes.

Never two commanders: every command carries the commander's *epoch*. A takeover makes the new
primary's epoch the highest it has seen + 1 (persisted before its first command, so a restart
never reuses one); a plant adapter applies only commands of epoch ≥ the newest it applied
(`EpochFence`, None = a single service = 0) and reports a refused one. A primary that sees a
newer epoch (a command, a replica, the plant's refusal notice) steps down at once
(`RolePolicy.observe`); at equal epochs (two instances that started at the same moment) the
one with the larger instance name yields.

The daemon's side (Zenoh keys, scopes, the standby's scan) is `service.standby`.
"""

from __future__ import annotations

import hashlib
import json
import socket
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from service.events import parse_record
from service.wire import MAX_EPOCH, Epoch

Role = Literal["single", "primary", "standby"]
InstanceName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]


def command_epoch(epoch: int | None) -> int:
    """A command's epoch as a plant compares it: a single service's (None) is 0."""
    return 0 if epoch is None else epoch


class RedundancySettings(BaseModel):
    """The [redundancy] table of the service configuration (`--redundancy auto` sets `mode`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["single", "auto"] = Field("single", description="single: no pair (as before); auto: one of "
                                            "a hot-standby pair, primary or standby as the other allows")
    instance: InstanceName = Field(default_factory=lambda: _host_name(),
                                   description="this instance's name (default: the host name); the two must differ")
    startup_wait_s: float = Field(2.0, gt=0, description="how long (wall-clock s) a starting instance listens "
                                  "for a primary before it takes the role itself")
    hot_state_periods: float = Field(10.0, gt=0, description="a takeover continues the mode in force (no "
                                     "fallback) only from a replica received within this many periods (and "
                                     "with every sample since it in hand)")
    sync_wait_s: float = Field(0.5, gt=0, description="how long an accepted operator request waits for the "
                               "standby's acknowledgement before it is answered")


def _host_name() -> str:
    name = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname())[:64]
    return name or "apc"


class Replica(BaseModel):
    """What the primary publishes on apc/<id>/retained after each write of its state or events.

    `state` is the retained state (service.supervisor.RetainedSupervisor, checked with its
    fingerprint as a restart checks it) or None when only events were written; `events` are the
    records just logged (with their ids); `last_event_id` is the log's last id after them."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    format: Literal["apc-replica/1"] = "apc-replica/1"
    instance: InstanceName
    epoch: Epoch
    last_event_id: Epoch
    state: dict[str, Any] | None = None
    events: list[dict[str, Any]] = Field(default_factory=list)
    # What the pair must share beyond the state's fingerprint (`pair_digest`); None: refused.
    pair_digest: dict[str, str] | None = None
    # The sender's Zenoh session id: two instances of one name (which the instance token refuses at
    # start) still tell apart at run time.
    session: str | None = None

    @model_validator(mode="after")
    def _events_end_at_last_id(self) -> Replica:
        # The records just logged: consecutive ids ending at the log's last id (the primary's writer
        # appends them in one group), so `last_event_id` cannot run ahead of what the replica shows.
        ids = [rec.get("id") for rec in self.events]
        if ids and ids != list(range(self.last_event_id - len(ids) + 1, self.last_event_id + 1)):
            raise ValueError(f"events: ids {ids} are not the consecutive ids ending at last_event_id "
                             f"{self.last_event_id}")
        return self


@dataclass
class EpochFence:
    """A plant adapter's rule: apply a command only if its epoch is ≥ the newest applied.

    `admit` answers for one command and counts what it refused. `end_step(epochs)` closes a plant
    step with the epochs of the commands that set the inputs it runs on; `steps_with_two_epochs`
    counts the steps that ran on inputs of two commanders (one input still the old primary's
    while another is the new one's). Two commanders' commands taken in one step, the older
    replaced by the newer before the step, are counted apart (`handover_steps`): the plant ran on
    the newer only."""

    newest: int = 0
    stale: int = 0
    steps_with_two_epochs: int = 0
    handover_steps: int = 0
    steps_with_two_commanders: int = 0
    applied_by_epoch: dict[int, int] = field(default_factory=dict)
    # Per epoch: the plant steps of its first and last applied command (the takeover's figure).
    steps_by_epoch: dict[int, list[int]] = field(default_factory=dict)
    step: int = 0  # the plant step the commands taken now are applied at
    _owner: dict[int, str] = field(default_factory=dict)  # epoch → the instance first seen with it
    _this_step: set[int] = field(default_factory=set)
    _two_commanders: bool = False

    def admit(self, epoch: int | None, instance: str | None = None) -> bool:
        e = command_epoch(epoch)
        if e < self.newest:
            self.stale += 1
            return False
        self.newest = e
        self._this_step.add(e)
        self.applied_by_epoch[e] = self.applied_by_epoch.get(e, 0) + 1
        first_last = self.steps_by_epoch.setdefault(e, [self.step, self.step])
        first_last[1] = self.step
        if instance is not None and self._owner.setdefault(e, instance) != instance:
            self._two_commanders = True  # an epoch belongs to one instance: two of them command
        return True

    def end_step(self, in_force: Iterable[int]) -> None:
        self.steps_with_two_epochs += len(set(in_force)) > 1
        self.handover_steps += len(self._this_step) > 1
        self.steps_with_two_commanders += self._two_commanders
        self._this_step, self._two_commanders = set(), False
        self.step += 1

    def as_dict(self) -> dict[str, Any]:
        return {"epoch": self.newest, "stale_commands": self.stale,
                "steps_with_two_epochs": self.steps_with_two_epochs, "handover_steps": self.handover_steps,
                "steps_with_two_commanders": self.steps_with_two_commanders,
                "applied_by_epoch": {str(k): v for k, v in sorted(self.applied_by_epoch.items())},
                "steps_by_epoch": {str(k): v for k, v in sorted(self.steps_by_epoch.items())}}


@dataclass
class RolePolicy:
    """One instance's role and epoch. `epoch` is the epoch it commands with as primary (as standby:
    the one it last commanded with); `seen` the highest epoch it has seen anywhere (its own
    persisted one included), so that a takeover's `seen + 1` is new to the whole pair."""

    instance: str
    role: Role = "standby"
    epoch: int = 0
    seen: int = 0

    def see(self, epoch: int) -> None:
        self.seen = max(self.seen, epoch)

    def become_primary(self) -> int:
        """Take the primary role with a new epoch (persist it before the first command)."""
        if self.seen >= MAX_EPOCH:
            raise ValueError(f"epoch {self.seen} seen: no new epoch ≤ {MAX_EPOCH} is left (a forged command? "
                             "only the service identity may put plant/*/cmd)")
        self.epoch = self.seen + 1
        self.seen = self.epoch
        self.role = "primary"
        return self.epoch

    def observe(self, epoch: int, instance: str | None = None) -> bool:
        """Another commander's epoch (from a command, a replica or the plant's refusal; `instance`
        when known). Returns whether this primary must step down: the other is newer, or as new
        and of a smaller instance name (the tie of two simultaneous starts)."""
        self.see(epoch)
        if self.role != "primary" or instance == self.instance:
            return False
        if epoch > self.epoch:
            return True
        return epoch == self.epoch and instance is not None and instance < self.instance

    def step_down(self) -> None:
        self.role = "standby"

    def as_status(self) -> dict[str, Any]:
        return {"role": self.role, "epoch": self.epoch, "instance": self.instance}


# Configuration sections that are the instance's own, not the pair's: where it keeps its state, how it
# reaches the bus, its trace, its log's size, its name; and the model's path (its content is in the
# state's fingerprint).
PER_INSTANCE = frozenset({"state_dir", "zenoh", "rerun", "eventlog", "redundancy", "model"})


def pair_digest(config: dict[str, Any]) -> dict[str, str]:
    """Per section of the service configuration (`ServiceConfig.model_dump(mode="json")`), a digest:
    what the two instances must share for the standby's command to be the primary's — the controller
    tuning (weights, horizons, formulation), limits, setpoints, FTCS, fallback, alarms, period …
    — beyond the retained state's fingerprint (which leaves tuning out: a restart may change it)."""
    return {k: hashlib.sha256(json.dumps(v, sort_keys=True, default=str).encode()).hexdigest()[:16]
            for k, v in sorted(config.items()) if k not in PER_INSTANCE}


def replica_refusal(rep: Replica, digest: dict[str, str], fingerprint: dict[str, str]) -> str | None:
    """Why a standby must not follow (nor acknowledge) this replica, or None: its configuration
    sections or its state's fingerprint differ from this instance's."""
    if rep.pair_digest is None:
        return f"replica from {rep.instance} carries no pair digest"
    differ = sorted(k for k in digest.keys() | rep.pair_digest.keys() if digest.get(k) != rep.pair_digest.get(k))
    if differ:
        return (f"{rep.instance}'s configuration differs in {', '.join(differ)}: the pair must share it "
                "(docs/availability.md)")
    kept = rep.state.get("fingerprint") if rep.state is not None else None
    if isinstance(kept, dict) and kept != fingerprint:
        changed = sorted(k for k in fingerprint if kept.get(k) != fingerprint[k])
        return f"{rep.instance}'s state was written for another {', '.join(changed) or 'fingerprint'}"
    return None


def mirrorable(records: Iterable[Any], upto_id: int) -> tuple[list[dict[str, Any]], int]:
    """(the records a standby mirrors into its log, how many it refused): each must be a valid event
    record (`service.events.parse_record`) with an integer id from 1 to `upto_id`, the last event id
    the current primary's replicas announced. A record the primary never announced (a forged
    `{"id": 1000000000, ...}` on apc/<id>/events) would move the pair's numbering: refused."""
    accepted, refused = [], 0
    for rec in records:
        rid = rec.get("id") if isinstance(rec, dict) else None
        ok = type(rid) is int and 1 <= rid <= upto_id
        if ok:
            try:
                parse_record(rec)
            except ValidationError:
                ok = False
        if ok:
            accepted.append(rec)
        else:
            refused += 1
    return accepted, refused


def clock_offset(walls: Iterable[float | None], now: float, period_s: float, allowance_s: float) -> float | None:
    """The newest sample's `wall_time` minus `now` when it is outside the window a scan accepts
    (ahead by more than `allowance_s`, or older than a period plus it): the two clocks disagree
    and a takeover would refuse every sample as stale or future. None: in the window, or no time."""
    known = [w for w in walls if w is not None]
    if not known:
        return None
    offset = max(known) - now
    return offset if offset > allowance_s or offset < -(period_s + allowance_s) else None


def may_take_over(others_alive: bool, quiet_since: float | None, now: float, wait_s: float) -> bool:
    """Whether a standby takes the primary role: no other primary token alive, and, if it stepped
    down for a newer epoch, nothing of that commander (its command on plant/<id>/cmd, the plant's
    newest epoch applied at a later step) for `wait_s` since `quiet_since` (the last such sign, or
    the step-down). So a step-down never leaves the plant without a commander for good (a commander
    that died before this instance saw its token, a forged command): the instance re-takes with a
    new epoch. A live commander on the other side of a split is seen at the plant, not re-deposed."""
    if others_alive:
        return False
    return quiet_since is None or now - quiet_since >= wait_s
