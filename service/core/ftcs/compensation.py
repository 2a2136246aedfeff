"""What the FDI holds in force: the cumulative sensor and actuator compensations, the disturbance
innovation offsets, and the standard error of the estimate behind each compensation (`Compensation`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from service.core.ftcs.intervals import Z_95
from service.core.ftcs.locations import FaultType, Location


class Compensation:
    """Per kind one vector: sensor (b̃y, subtracted from y), actuator (b̃u, added to u) and disturbance
    (the innovation offset the tests subtract), and the standard errors by location key."""

    def __init__(self, names: Mapping[FaultType, Sequence[str]]) -> None:
        self.names = names
        self.values: dict[str, np.ndarray] = {kind: np.zeros(len(names[kind])) for kind in names}
        self.standard_error: dict[str, float] = {}

    @property
    def sensor(self) -> np.ndarray:
        return self.values["sensor"]

    @property
    def actuator(self) -> np.ndarray:
        return self.values["actuator"]

    @property
    def offset(self) -> np.ndarray:
        return self.values["disturbance"]

    def store(self, loc: Location) -> tuple[np.ndarray, int]:
        """The vector of `loc`'s kind and its component; raises ValueError for a foreign location."""
        names = self.names[loc.type]
        if loc.signal not in names:
            raise ValueError(f"location: {loc.key!r} is not a location of this model")
        return self.values[loc.type], list(names).index(loc.signal)

    def keyed(self, kind: FaultType) -> dict[str, float]:
        return {f"{kind}:{s}": float(v) for s, v in zip(self.names[kind], self.values[kind], strict=True)}

    @property
    def in_force(self) -> dict[str, float]:
        """Cumulative sensor and actuator bias estimates by location key."""
        return self.keyed("sensor") | self.keyed("actuator")

    def interval_95(self) -> dict[str, list[float]]:
        """[low, high] of each compensation in force that was estimated: cumulative ± 1.96 standard errors."""
        comp = self.in_force
        return {key: [comp[key] - Z_95 * se, comp[key] + Z_95 * se] for key, se in self.standard_error.items()}
