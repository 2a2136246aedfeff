"""The plant's epoch fence: a plant adapter applies a command only if its epoch is ≥ the newest it
applied, so two commanders of a hot-standby pair never both move the plant (docs/availability.md).
Every plant-side driver (the emulator, the OPC UA bridge: apc_common.gateway) keeps one."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any


def command_epoch(epoch: int | None) -> int:
    """A command's epoch as a plant compares it: a single service's (None) is 0."""
    return 0 if epoch is None else epoch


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
    # The longest run of plant steps in which no command was applied, since the first one (a takeover's
    # gap as the plant lives it, whatever the epochs say).
    silent_steps_max: int = 0
    _silent_run: int = 0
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
        if self._this_step:
            self._silent_run = 0
        elif self.applied_by_epoch:
            self._silent_run += 1
            self.silent_steps_max = max(self.silent_steps_max, self._silent_run)
        self.steps_with_two_epochs += len(set(in_force)) > 1
        self.handover_steps += len(self._this_step) > 1
        self.steps_with_two_commanders += self._two_commanders
        self._this_step, self._two_commanders = set(), False
        self.step += 1

    def as_dict(self) -> dict[str, Any]:
        return {"epoch": self.newest, "stale_commands": self.stale,
                "steps_with_two_epochs": self.steps_with_two_epochs, "handover_steps": self.handover_steps,
                "steps_with_two_commanders": self.steps_with_two_commanders,
                "silent_steps_max": self.silent_steps_max,
                "applied_by_epoch": {str(k): v for k, v in sorted(self.applied_by_epoch.items())},
                "steps_by_epoch": {str(k): v for k, v in sorted(self.steps_by_epoch.items())}}

