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

The daemon's side (Zenoh keys, scopes, the standby's scan) is `service.availability.standby`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import ValidationError

from apc_common.wire import MAX_EPOCH
from service.scan.events import parse_record
from service.scan.retained import Replica

Role = Literal["single", "primary", "standby"]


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
    record (`service.scan.events.parse_record`) with an integer id from 1 to `upto_id`, the last event id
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


# A standby's view of its plant is broken by a silence longer than this many periods (a split, its own
# host cut off): afterwards it listens for a primary before it may take over (`plant_in_view`) for
# REJOIN_WAIT_S: a Zenoh router retries a lost link every 4 s at most (connect/retry), and the other
# hosts' liveliness tokens come back with that link.
PLANT_GAP_PERIODS = 3.0
REJOIN_WAIT_S = 6.0
# ... and never a gap shorter than this (wall seconds): at a time scale (100 ms periods) a busy machine's late
# scan made 3 periods' gap, and a standby that saw the plant all along waited REJOIN_WAIT_S after a kill,
# long enough for its takeover to be a cold one (fallback). A split lasts the router's seconds.
PLANT_GAP_MIN_S = 1.0


def plant_in_view(samples_since: float | None, now: float, wait_s: float) -> bool:
    """Whether a standby has seen its plant's samples long enough to take over: for `wait_s` since they
    began to come without a gap (`samples_since`). A standby whose host comes back from a split sees the
    plant again before the other hosts' liveliness tokens (the routers reconnect after the plant's link):
    taking over at once would depose a live primary. So it listens first, as a starting instance does;
    a standby that saw the plant all along (a primary killed) takes over at once."""
    return samples_since is not None and now - samples_since >= wait_s
