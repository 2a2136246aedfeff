"""A DCS analog output block's rate limit, on the plant side of the wire contract.

A controller keeps its own rate limit (`du_max`) between the commands it sends, but the plant applies
whatever command it holds at its step: a command that reaches it after its step is overtaken by the
next, and the plant then moves by both at once. The output block between the controller and the valve
is where the rate limit is kept whatever arrives: it moves the applied value toward the requested one
by at most the block's own limit per plant step, and counts each step it had to limit. The emulator
(plant_emulator.scenario, at each plant step) and the OPC UA bridge (service.edge.opcua, at each write)
both apply it.
"""

from __future__ import annotations

import numpy as np


def rate_limited(requested: np.ndarray, applied: np.ndarray, limit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The value to apply this step: `requested` moved to within `limit` (per step; inf: none) of the
    value `applied` last step; and a mask of the entries that were limited."""
    step = np.clip(requested - applied, -limit, limit)
    out = applied + step
    return out, out != requested
