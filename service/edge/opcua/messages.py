"""The bridge's own messages and key expressions (beside the plant's, which are apc_common.wire's).

    bridge/<id>/events   BridgeEvent JSON: a write refused or failed, a read-back mismatch,
                         the server session lost or (re)opened
    bridge/<id>/status   queryable: the bridge's counters (JSON)
    bridge/<id>/alive    liveliness token while the bridge process runs
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict

from apc_common.wire import FiniteFloat, Name

EventKind = Literal["write_refused", "write_failed", "readback_mismatch", "server_connected", "server_lost"]


class BridgeEvent(BaseModel):
    """One thing an operator must know about the gateway. `status` is the OPC UA status name
    (e.g. BadOutOfRange) where the server gave one; `detail` says what happened in words."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: EventKind
    plant_id: Name
    wall_time: FiniteFloat
    level: Literal["INFO", "WARNING", "ERROR"]
    input: Name | None = None
    value: FiniteFloat | None = None
    cmd_seq: int | None = None
    status: str | None = None
    detail: str = ""


@dataclass(frozen=True)
class BridgeKeys:
    plant_id: str
    prefix: str = ""

    def _key(self, leaf: str) -> str:
        return "/".join(p for p in (self.prefix.strip("/"), "bridge", self.plant_id, leaf) if p)

    @property
    def events(self) -> str:
        return self._key("events")

    @property
    def status(self) -> str:
        return self._key("status")

    @property
    def alive(self) -> str:
        return self._key("alive")
