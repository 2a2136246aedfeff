"""What one instance of a hot-standby pair hears and says on the bus (a mixin of `Pair`,
service.availability.standby): the liveliness of the other instances, the plant's newest epoch, the
primary's replicas and events, other commanders' commands and the plant's stale notices (Zenoh's
callbacks: quick, never blocking, under the pair's condition), and the replication a primary publishes
and its standby acknowledges."""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from apc_common.bus import BusError
from apc_common.wire import Command, StaleCommand, WireError, decode
from service.availability.redundancy import RolePolicy, mirrorable, replica_refusal
from service.scan.events import StandbyUnsynced
from service.scan.retained import Replica

if TYPE_CHECKING:
    from apc_common.bus import Scope

# A replica carries the retained state and the events just logged: a few kB; refused beyond this.
MAX_REPLICA_BYTES = 1 << 20


# How often (wall s) an instance asks the plant (plant/<id>/status) for its newest epoch applied.
PLANT_POLL_S = 0.5



class PairLink:
    """The bus side of a `Pair` (its state is set up by the Pair)."""

    policy: RolePolicy
    bus: Scope
    _cond: threading.Condition

    # -- Zenoh's callbacks (quick, never block) ------------------------------------------------

    def _on_primary_token(self, key: str, alive: bool) -> None:
        instance = key.rsplit("/", 1)[-1]
        if instance == self.policy.instance:
            return
        with self._cond:
            if alive:
                self._others.add(instance)
            else:
                self._others.discard(instance)
                self._quiet_since = None  # the primary this instance yielded to is gone: it may take over
            self._cond.notify_all()

    def _on_instance_token(self, key: str, alive: bool) -> None:
        instance = key.rsplit("/", 1)[-1]
        if instance == self.policy.instance:
            return
        with self._cond:
            (self._instances.add if alive else self._instances.discard)(instance)

    def _on_name_token(self, _key: str, alive: bool) -> None:
        with self._cond:
            if alive and self._name_taken is False:  # only while attach checks (its own token comes later)
                self._name_taken = True
                self._cond.notify_all()

    # -- the plant's view (a thread of its own: a query may wait) ----------------------------------

    def _poll_plant(self) -> None:
        """Ask the plant its counters (`take_plant_counters`)."""
        try:
            replies = self.bus.query(self.ctl.keys.plant_status, timeout=PLANT_POLL_S)
        except BusError:
            return
        if replies:
            self.take_plant_counters(replies[0])

    def take_plant_counters(self, payload: bytes) -> None:
        """The plant's answer on plant/<id>/status (its own poll, or a fleet's `PlantWatch`): its newest epoch
        applied and that epoch's last step. The epoch counts as seen, and a step that moved is a sign of a
        live commander (a deposed instance waits)."""
        try:
            counters = json.loads(payload)
            newest = int(counters["epoch"])
            last = int(counters.get("steps_by_epoch", {}).get(str(newest), [0, 0])[1])
        except (ValueError, KeyError, TypeError, IndexError, AttributeError):
            return  # a plant adapter without the queryable: the epochs of commands and notices still count
        with self._cond:
            self.policy.see(newest)
            moved = self._plant_epoch_step is not None and self._plant_epoch_step != (newest, last)
            self._plant_epoch_step = (newest, last)
            if moved and newest > self.policy.epoch and self._quiet_since is not None:
                self._quiet_since = time.time()

    def _watch_plant(self) -> None:
        while not self._closed.wait(PLANT_POLL_S):
            self._poll_plant()

    def _on_replica(self, payload: bytes) -> None:
        if len(payload) > MAX_REPLICA_BYTES:
            return
        try:
            rep = Replica.model_validate_json(payload)
        except ValidationError:
            with self._cond:
                self.replicas_refused += 1
            return
        if rep.instance == self.policy.instance:
            if rep.session is not None and rep.session != self._zid:
                self._twin(rep.session)
            return
        refusal = replica_refusal(rep, self.digest, self.ctl.sup.fingerprint)
        with self._cond:
            self._observe(rep.epoch, rep.instance, time.time())
            # A standby follows the newest primary: not one of an older epoch that has yet to step down.
            if self.policy.role != "standby" or rep.epoch < self._followed_epoch:
                return
            self._followed_epoch = rep.epoch
            self._primary_last_id = max(self._primary_last_id, rep.last_event_id)  # numbering, followed or not
            if refusal is None:
                self.replicas += 1
                if rep.state is not None:  # a state it can follow (an events-only replica proves nothing)
                    self._in_sync = True
                    self._replica, self._replica_wall = rep, time.time()
                if self._in_sync:
                    self._synced_id = max(self._synced_id, rep.last_event_id)
            else:
                self.replicas_refused += 1
                self._in_sync = False
            self._cond.notify_all()
        if refusal is not None:
            self._refused(refusal)
        self._mirror(rep.events)

    def _twin(self, session: str) -> None:
        """Another live instance of this name commands (its replica): an error. The one of the larger
        Zenoh id steps down and stays down while the twin's replicas keep coming."""
        with self._cond:
            if self._zid < session:
                return
            reason = (f"error: another instance named {self.policy.instance!r} (Zenoh id {session}) is primary; "
                      "each instance of a pair needs its own name (--instance; with systemd, a unique host name)")
            if self.policy.role == "primary" and self._step_down is None:
                self._step_down = reason
            elif self._quiet_since is not None:
                self._quiet_since = time.time()
            self.twins_seen += 1

    def _refused(self, reason: str) -> None:
        """A replica this standby cannot follow: no acknowledgement; said once per reason (stderr,
        `standby_unsynced` in its role log), and in its status (`last_refusal`)."""
        with self._cond:
            new, self.last_refusal = reason != self.last_refusal, reason
            last = self._primary_last_id
        if new:
            print(f"apc serve: standby: {reason}", file=sys.stderr, flush=True)
            self.role_event(StandbyUnsynced(t_s=self.ctl.sup.last_t_s, scan=self.ctl.sup.counters.scans,
                                            instance=self.policy.instance, last_event_id=last,
                                            reason=f"replica refused: {reason}"))

    def _on_event(self, payload: bytes) -> None:
        if self.policy.role != "standby":
            return
        try:
            rec = json.loads(payload)
        except ValueError:
            rec = None
        self._mirror([rec])

    def _mirror(self, records: list[Any]) -> None:
        """Mirror what `redundancy.mirrorable` admits; count the rest."""
        if not records:
            return
        with self._cond:
            upto = self._primary_last_id
        accepted, refused = mirrorable(records, upto)
        with self._cond:
            self.events_refused += refused
        if accepted:
            self.ctl.writer.mirror(accepted)

    def _on_command(self, payload: bytes) -> None:
        try:
            cmd = decode(Command, payload)
        except WireError:
            return
        if cmd.epoch is not None and cmd.instance != self.policy.instance:
            with self._cond:
                self._observe(cmd.epoch, cmd.instance, time.time())
                if self._plant_command is None or cmd.epoch >= self._plant_command[0]:
                    self._plant_command = (cmd.epoch, dict(cmd.values))

    def _on_stale(self, payload: bytes) -> None:
        try:
            notice = decode(StaleCommand, payload)
        except WireError:
            return
        with self._cond:
            self._observe(notice.newest_epoch, None, None)

    def _observe(self, epoch: int, instance: str | None, sign_of_life: float | None) -> None:
        """Another commander's epoch (under `_cond`): a primary steps down; a deposed standby notes
        `sign_of_life` (when it saw the commander act) if the epoch is newer than its own."""
        if self.policy.observe(epoch, instance) and self._step_down is None:
            unknown = "" if self._others else ("; no primary token of it is alive: a commander this instance "
                                               "does not know")
            self._step_down = (f"epoch {epoch}{f' of {instance}' if instance else ''} is newer than "
                               f"{self.policy.epoch} (or as new, of a smaller instance name){unknown}")
        elif sign_of_life is not None and self._quiet_since is not None and epoch > self.policy.epoch:
            self._quiet_since = max(self._quiet_since, sign_of_life)

    # -- replication ---------------------------------------------------------------------------

    def replicate(self, state: dict[str, Any] | None, records: list[dict[str, Any]]) -> None:
        """The writer's hook (its thread): a primary publishes what it just wrote."""
        if self.policy.role != "primary":
            return
        rep = Replica(instance=self.policy.instance, epoch=self.policy.epoch,
                      last_event_id=self.ctl.log.last_id, state=state, events=records, pair_digest=self.digest,
                      session=self._zid)
        self.replica_pub.put(rep.model_dump_json().encode())

    def after_accepted(self) -> dict[str, Any]:
        """An accepted request, on disk: `replicated` in the reply (`confirm`); a standby that did not
        acknowledge it is reported (`standby_unsynced`): the request is lost if this primary dies first."""
        replicated = self.confirm()
        if replicated is False:
            ctl = self.ctl
            ctl._report(StandbyUnsynced(
                t_s=ctl.sup.last_t_s, scan=ctl.sup.counters.scans, instance=self.policy.instance,
                last_event_id=ctl.log.last_id, reason="the standby did not acknowledge an accepted request "
                f"within {self.settings.sync_wait_s:g} s: lost if this primary dies before it has it"))
        return {"replicated": replicated}

    def confirm(self) -> bool | None:
        """An accepted request (its replica sent): whether the standby acknowledged it within
        `sync_wait_s` (False: a standby is present — its instance token is alive — but did not, or
        refuses the replicas), or None when there is no standby to wait for."""
        with self._cond:
            standby = bool(self._instances)
        if self.policy.role != "primary" or not standby:
            return None
        payload = json.dumps({"last_event_id": self.ctl.log.last_id}).encode()
        replies = self.bus.query(self.ctl.keys.standby_sync, payload, timeout=self.settings.sync_wait_s)
        ok = bool(replies) and all(json.loads(r).get("ok") is True for r in replies)
        self.standby_in_sync = ok
        return ok

    def _on_sync(self, payload: bytes) -> bytes:
        try:
            wanted = int(json.loads(payload)["last_event_id"])
        except (ValueError, KeyError, TypeError):
            return b'{"ok": false}'
        # Acknowledged only once a replica carrying that last event id was accepted (never while the
        # standby refuses the primary's replicas).
        with self._cond:
            ok = self._cond.wait_for(lambda: self._in_sync and self._synced_id >= wanted,
                                     timeout=self.settings.sync_wait_s)
            return json.dumps({"ok": ok, "last_event_id": self._synced_id, "refusal": self.last_refusal}).encode()

