"""Whether a controller is on its own or one of a hot-standby pair, behind one interface.

A `Controller` (service.runtime.host) asks its pairing, each scan, which samples its supervisor runs
on (`before_scan`: None is a standby's scan, nothing sent) and whether the command may go out
(`may_command`), and stamps each command with `epoch` and `instance`. `Unpaired` is the null object
of a single controller: every sample, every command, epoch None (a plant reads 0), its events in
the numbered log. `service.availability.standby.Pair` is the other implementation."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

from apc_common.wire import Measurement

if TYPE_CHECKING:
    from apc_common.bus import Scope

Replicate = Callable[[dict[str, Any] | None, list[dict[str, Any]]], None]


class Paired(NamedTuple):
    """The samples a scan runs on, and how many of the first ones another commander already answered
    (a standby's takeover catches up on what its primary did: `Supervisor.scan(answered=…)`)."""

    samples: list[Measurement]
    answered: int = 0


class Pairing(Protocol):
    """A controller's standing toward the other instance of its pair (none: `Unpaired`)."""

    @property
    def epoch(self) -> int | None:
        """The epoch the commands carry (None: a single service)."""

    @property
    def instance(self) -> str | None:
        """The instance name the commands carry (None: a single service)."""

    @property
    def numbered(self) -> bool:
        """Whether this controller's events go to the numbered log (a standby keeps its own role log)."""

    replicate: Replicate | None  # the state writer's hook after each write (None: nothing to replicate)

    def attach(self, scope: Scope) -> None:
        """Declare the keys of the role on `scope` (the service keys are the host's `declare_service_keys`)."""

    def before_scan(self, samples: list[Measurement]) -> Paired | None:
        """What this scan runs on; None: a standby's scan (nothing computed, nothing sent)."""

    def may_command(self) -> bool: ...

    def after_accepted(self) -> dict[str, Any]:
        """Called once an accepted request is on disk: what the reply adds (a pair: `replicated`)."""

    def role_event(self, ev: Any) -> None:
        """An event of this instance while its events are not numbered."""

    def status(self) -> dict[str, Any]:
        """The status reply's `redundancy` entry."""

    def close(self) -> None: ...


class Host(Protocol):
    """What a pairing uses of its controller at attach: the status and ops keys."""

    def declare_service_keys(self, scope: Scope) -> None: ...


class Unpaired:
    """A single controller: the null object of `Pairing`."""

    epoch = None
    instance = None
    numbered = True
    replicate = None

    def __init__(self, host: Host, instance: str) -> None:
        self.host, self._instance_name = host, instance

    def attach(self, scope: Scope) -> None:
        self.host.declare_service_keys(scope)

    def before_scan(self, samples: list[Measurement]) -> Paired:
        return Paired(samples)

    def may_command(self) -> bool:
        return True

    def after_accepted(self) -> dict[str, Any]:
        return {}

    def role_event(self, ev: Any) -> None:
        raise AssertionError("a single controller's events are numbered")

    def status(self) -> dict[str, Any]:
        return {"role": "single", "epoch": 0, "instance": self._instance_name}

    def close(self) -> None:
        pass
