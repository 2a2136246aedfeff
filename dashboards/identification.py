"""The identification recording: an identified model's validation, for `apc identify --rrd`.

Per output the held-out data against the one-step, multi-step and simulated predictions
(timeline "sample"), the residual autocorrelation with its ±bound (timeline "lag"), the step
responses (timeline "step"), and the text summary.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Protocol

import numpy as np
import rerun as rr

from dashboards.style import PALETTE


class ValidationPlot(Protocol):
    """What the recording draws; `service.core.identification.validation.ValidationCurves` is one.
    Declared here, so that the identification code (whose `apc identify --rrd` calls this
    module) and the recording are tied one way only."""

    output_names: tuple[str, ...]
    input_names: tuple[str, ...]
    measured: np.ndarray  # (N, r)
    one_step: np.ndarray  # (N, r)
    multi_step: np.ndarray  # (N, r)
    multi_steps: int
    simulated: np.ndarray  # (N, r)
    autocorrelation: np.ndarray  # (lags + 1, r), lag 0 first
    bound: float
    step: np.ndarray  # (samples, r, m)


def write_identification_recording(path: str | Path, curves: ValidationPlot, summary_text: str,
                                   application_id: str = "apc-identify") -> Path:
    """Write `curves` and `summary_text` to the .rrd at `path`; returns the path."""
    path = Path(path)
    rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()))
    rec.save(path)

    def column(entity: str, timeline: str, values: np.ndarray) -> None:
        index = rr.TimeColumn(timeline, sequence=np.arange(len(values)))
        rec.send_columns(entity, indexes=[index], columns=rr.Scalars.columns(scalars=values))

    rec.log("summary", rr.TextDocument(summary_text), static=True)
    series = {"measured": curves.measured, "one_step": curves.one_step,
              f"{curves.multi_steps}_step": curves.multi_step, "simulated": curves.simulated}
    for i, name in enumerate(curves.output_names):
        y = rr.escape_entity_path_part(name)
        for (label, values), color in zip(series.items(), PALETTE, strict=False):
            rec.log(f"validation/{y}/{label}", rr.SeriesLines(colors=color, names=[f"{name} {label}"]), static=True)
            column(f"validation/{y}/{label}", "sample", values[:, i])
        n_lags = curves.autocorrelation.shape[0]
        column(f"residual_autocorrelation/{y}/value", "lag", curves.autocorrelation[:, i])
        column(f"residual_autocorrelation/{y}/upper_bound", "lag", np.full(n_lags, curves.bound))
        column(f"residual_autocorrelation/{y}/lower_bound", "lag", np.full(n_lags, -curves.bound))
        for j, u_name in enumerate(curves.input_names):
            column(f"step_response/{y}/{rr.escape_entity_path_part(u_name)}", "step", curves.step[:, i, j])
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
    return path
