"""Fault locations: the three kinds of fault the FTCS knows and the `Location` that names one.

A location is a kind and a signal name, keyed "<kind>:<signal>" (e.g. "sensor:temperature",
"actuator:steam_valve", "disturbance:level"; a disturbance is named by the innovation channel,
i.e. the output, it shifts). Every dispatch on the kind is written out for each of the three;
an unknown kind is an error, never silently another kind's.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict

FaultType = Literal["sensor", "actuator", "disturbance"]
FAULT_TYPES: tuple[str, ...] = get_args(FaultType)


class Location(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    type: FaultType
    signal: str

    @property
    def key(self) -> str:
        return f"{self.type}:{self.signal}"


def parse_location(key: str) -> Location:
    """Location from "<kind>:<signal>"; raises ValueError for any other text."""
    kind, sep, name = key.partition(":")
    if not sep or kind not in FAULT_TYPES or not name:
        raise ValueError(f"{key!r} is not a location '<{'|'.join(FAULT_TYPES)}>:<signal name>'")
    return Location(type=kind, signal=name)  # type: ignore[arg-type]
