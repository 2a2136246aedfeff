"""What one FDI scan returns (`FtcsStep`) and the window it watches (`Candidate`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from service.core.ftcs.signatures import StateCorrection


@dataclass(frozen=True)
class FtcsStep:
    """What one scan produced. fct_sum is None when no candidate is being watched; glr holds
    T of every enabled hypothesis on a confirmation scan."""

    events: list[Any]
    innovation: np.ndarray
    epsilon: float
    fdt_threshold: float
    fct_sum: float | None
    fct_threshold: float
    glr: dict[str, float] | None = None
    corrections: list[StateCorrection] = field(default_factory=list)


class Candidate(NamedTuple):
    """The window being watched: opened by the FDT alarm at `scan` (time `t_s`), or moved to a
    fault's onset found inside the window it opened."""

    scan: int
    t_s: float
