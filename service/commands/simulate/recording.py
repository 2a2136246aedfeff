"""A lock-step run as a Rerun recording in the operator layout (`apc simulate --rrd`, the CSTH
runs of `apc reproduce`): the traces and event lines are built as the service builds them
(`service.scan.trace`), so the recording reads like the service's own."""

from __future__ import annotations

from pathlib import Path

from service.commands.simulate.loop import simulate
from service.commands.simulate.setup import Setup
from service.edge.traces import write_recording


def write_rrd(setup: Setup, ftcs_enabled: bool, seed: int, path: Path) -> Path:
    """Re-run one realisation and write it as a Rerun recording (operator layout)."""
    run = simulate(setup, ftcs_enabled, seed, record=True)
    return write_recording(path, run.traces, run.trace_events, setup.model.output_names, setup.model.input_names)
