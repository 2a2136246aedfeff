"""What a controller in commissioning publishes instead of a command (`proposal`): the move it would make,
the read-backs it started from, where its plan ends (MVs) and what it then predicts (CVs), on
apc/<id>/proposed (apc_common.wire.Proposal). Pure: built from the core's last scan."""

from __future__ import annotations

import numpy as np

from apc_common.wire import Measurement, Proposal
from service.core.controller import ControlCore, ScanResult


def proposal(core: ControlCore, result: ScanResult, sample: Measurement, applied: np.ndarray | None,
             setpoints: np.ndarray) -> Proposal:
    """The proposal of the scan that computed `result` from `sample` (`applied`: its read-backs)."""
    model = core.model
    plan = core.mpc.plan
    # The plan is in true inputs (command + actuator compensation): its end as a command.
    end = result.u if plan is None else core.clip_command(plan[-1] - core.actuator_offset + model.u0)
    cvs = core.predicted_outputs()[-1]

    def named(names: tuple[str, ...], values: np.ndarray) -> dict[str, float]:
        return dict(zip(names, map(float, values), strict=True))

    return Proposal(plant_id=sample.plant_id, seq=sample.seq, t_s=sample.t_s,
                    values=named(model.input_names, result.u),
                    applied=None if applied is None else named(model.input_names, applied),
                    mv_targets=named(model.input_names, end), cv_targets=named(model.output_names, cvs),
                    setpoints=named(model.output_names, setpoints), source="apc")
