"""Fault detection, isolation and accommodation (FTCS): GLR on the innovations of the model's
predictor (METHOD.md §4; docs/ftcs.md). Pure: no clock, no I/O; time stamps are passed in.

One module per concept:

- `locations`: the fault kinds and `Location` ("<kind>:<signal>");
- `signatures`: G and J of any predictor, and the state correction they imply;
- `hypotheses`: the enabled hypotheses, aligned to a fault's onset, and the window geometry;
- `config`: `FtcsConfig`, the parameters and presets;
- `bounds`: per-location compensation bounds and their defaults from the instrument;
- `events`: the typed events and their union (`EVENT_ADAPTER`);
- `intervals`: the 95 % intervals, with the sandwich from the innovations' running autocovariances;
- `compensation`: what is in force (compensations, innovation offsets, their standard errors);
- `step`, `retained`: what a scan returns; what survives a restart;
- `detector`: `FaultTolerance`, the scan-by-scan FDI.

The package re-exports the public names of the former single module `service/ftcs.py`, and the
bounds' (`default_compensation_bounds`, `CompensationBeyondBound`).
"""

from service.core.ftcs.bounds import (
    ACTUATOR_SPAN_FRACTION,
    SENSOR_RANGE_FRACTION,
    default_compensation_bounds,
)
from service.core.ftcs.config import FtcsConfig
from service.core.ftcs.detector import FaultTolerance, FtcsStep, RetainedState
from service.core.ftcs.events import (
    EVENT_ADAPTER,
    CompensationApplied,
    CompensationBeyondBound,
    CompensationReset,
    CompensationWithdrawn,
    FaultConfirmed,
    FaultIsolated,
    FaultUnisolated,
    FctRejected,
    FdtAlarm,
    FtcsEvent,
)
from service.core.ftcs.hypotheses import (
    LOOKBACK_WINDOWS,
    MIN_SIGNATURE_ENERGY,
    history_length,
    signature_horizon,
)
from service.core.ftcs.locations import FAULT_TYPES, FaultType, Location
from service.core.ftcs.signatures import StateCorrection, signatures, state_correction

__all__ = [
    "ACTUATOR_SPAN_FRACTION",
    "EVENT_ADAPTER",
    "FAULT_TYPES",
    "LOOKBACK_WINDOWS",
    "MIN_SIGNATURE_ENERGY",
    "SENSOR_RANGE_FRACTION",
    "CompensationApplied",
    "CompensationBeyondBound",
    "CompensationReset",
    "CompensationWithdrawn",
    "FaultConfirmed",
    "FaultIsolated",
    "FaultTolerance",
    "FaultType",
    "FaultUnisolated",
    "FctRejected",
    "FdtAlarm",
    "FtcsConfig",
    "FtcsEvent",
    "FtcsStep",
    "Location",
    "RetainedState",
    "StateCorrection",
    "default_compensation_bounds",
    "history_length",
    "signature_horizon",
    "signatures",
    "state_correction",
]
