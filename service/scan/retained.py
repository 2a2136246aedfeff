"""What a controller keeps across a restart and hands to its standby: the retained state's schema
(`RetainedSupervisor`), what it was computed for (`fingerprint`: a state of another model, plant,
estimator or FTCS is refused), and the pair's message that carries it (`Replica`)."""

from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from apc_common.errors import describe
from apc_common.model import InnovationsModel
from apc_common.wire import Epoch
from service.config import ServiceConfig
from service.config.sections import InstanceName
from service.scan.modes import Mode

if TYPE_CHECKING:
    from service.scan.supervisor import Supervisor

Finite = Annotated[float, Field(allow_inf_nan=False)]


class RetainedOptimizer(BaseModel):
    """The steady-state layer's run-time settings (service.core.optimizer.EconomicLayer.retained)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool
    costs: dict[str, Finite]
    ranks: dict[str, Annotated[int, Field(ge=1, le=99)]]


class RetainedSupervisor(BaseModel):
    """The supervisor's retained state (the core's own part is checked by the core)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    format: Literal["apc-retained/1"]
    plant_id: str
    mode: Mode
    setpoints: list[Annotated[float, Field(allow_inf_nan=False)]]
    manual_outputs: list[Annotated[float, Field(allow_inf_nan=False)]]
    last_command: list[Annotated[float, Field(allow_inf_nan=False)]]
    has_command: bool = False
    ftcs_enabled: bool | None = None
    fingerprint: dict[str, str] | None = None  # what the state was computed for (`fingerprint`); None: older file
    # Run-time limits ([low, high, target_low, target_high] per settable variable) and per-variable control;
    # None: an older file (the configured limits, every CV enabled, every MV in service).
    limits: dict[str, tuple[Finite, Finite, Finite, Finite]] | None = None
    cv_enabled: list[bool] | None = None
    mv_in_service: list[bool] | None = None
    core: dict[str, Any]
    alarms: dict[str, Any] | None = None  # the alarm book's (service/alarms.py); None: a file from before alarms
    # The steady-state layer's run-time settings (enabled, costs, ranks); None: none configured, or an older file.
    optimizer: RetainedOptimizer | None = None
    # The stream position the state was computed at (a standby catches up from it; a restart ignores it).
    last_seq: int | None = None
    last_t_s: Annotated[float, Field(allow_inf_nan=False)] | None = None
    # Scheduled or ramped setpoint changes under way: per CV [value, at_t_s, rate or None, from]; None: older.
    setpoint_changes: dict[str, tuple[Finite, Finite, Annotated[float, Field(gt=0)] | None, Finite]] | None = None


def _digest(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def fingerprint(config: ServiceConfig, model: InnovationsModel) -> dict[str, str]:
    """What retained state is valid for, part by part: the model (its arrays, operating point,
    signal names and sample time), the plant id, the controller's estimator (formulation: the
    augmented state) and the FTCS's detection settings (window, hypotheses, bounds). Tuning that
    the state does not depend on (weights, limits, horizons) is not in it."""
    # plain(): a model without measured disturbances has the fingerprint it had before they existed.
    m = {k: v for k, v in model.to_file().plain().items()
         if k not in ("provenance", "input_units", "output_units", "disturbance_units")}
    ftcs = None if config.ftcs is None else config.ftcs.model_dump(mode="json", exclude={"active", "settle_scans"})
    return {"model": _digest(m), "plant_id": config.plant_id,
            "controller": _digest({"formulation": str(config.controller.formulation),
                                   "q_disturbance": config.controller.q_disturbance}),
            "ftcs": _digest(ftcs)}



class Replica(BaseModel):
    """What the primary publishes on apc/<id>/retained after each write of its state or events.

    `state` is the retained state (service.scan.supervisor.RetainedSupervisor, checked with its
    fingerprint as a restart checks it) or None when only events were written; `events` are the
    records just logged (with their ids); `last_event_id` is the log's last id after them."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    format: Literal["apc-replica/1"] = "apc-replica/1"
    instance: InstanceName
    epoch: Epoch
    last_event_id: Epoch
    state: dict[str, Any] | None = None
    events: list[dict[str, Any]] = Field(default_factory=list)
    # What the pair must share beyond the state's fingerprint (`pair_digest`); None: refused.
    pair_digest: dict[str, str] | None = None
    # The sender's Zenoh session id: two instances of one name (which the instance token refuses at
    # start) still tell apart at run time.
    session: str | None = None

    @model_validator(mode="after")
    def _events_end_at_last_id(self) -> Replica:
        # The records just logged: consecutive ids ending at the log's last id (the primary's writer
        # appends them in one group), so `last_event_id` cannot run ahead of what the replica shows.
        ids = [rec.get("id") for rec in self.events]
        if ids and ids != list(range(self.last_event_id - len(ids) + 1, self.last_event_id + 1)):
            raise ValueError(f"events: ids {ids} are not the consecutive ids ending at last_event_id "
                             f"{self.last_event_id}")
        return self



def check_retained(state: dict[str, Any], sup: Supervisor, source: str, state_dir: str) -> RetainedSupervisor:
    """`state` validated against the supervisor it would be restored into: the schema, the plant id, the
    fingerprint (another model, plant, estimator or FTCS), the sizes, and every part (limits, alarms, core,
    FTCS) checked before any is restored. Raises ValueError naming `source` and the fix; changes nothing."""
    fix = (f"; `apc state show --state-dir {state_dir}` shows it, `apc state reset --state-dir {state_dir}` "
           "sets it aside so the service starts fresh")
    try:
        kept = RetainedSupervisor.model_validate(state)
    except ValidationError as err:
        raise ValueError(f"{source}: {describe(err)}{fix}") from None
    if kept.plant_id != sup.config.plant_id:
        raise ValueError(f"{source}: written for plant_id {kept.plant_id!r}, this service controls "
                         f"{sup.config.plant_id!r}{fix}")
    if kept.fingerprint is not None and kept.fingerprint != sup.fingerprint:
        changed = [k for k in sup.fingerprint if kept.fingerprint.get(k) != sup.fingerprint[k]]
        raise ValueError(f"{source}: written for another {', '.join(changed)} (fingerprint "
                         f"{kept.fingerprint} against {sup.fingerprint}){fix}")
    r, m = len(sup.outputs), len(sup.inputs)
    if (len(kept.setpoints), len(kept.manual_outputs), len(kept.last_command)) != (r, m, m):
        raise ValueError(f"{source}: setpoints/outputs do not fit the model{fix}")
    for name, flags, size in (("cv_enabled", kept.cv_enabled, r), ("mv_in_service", kept.mv_in_service, m)):
        if flags is not None and len(flags) != size:
            raise ValueError(f"{source}: {name}: {len(flags)} entries, the model has {size}{fix}")
    try:
        sup.limits.check_retained(kept.limits or {})
        if kept.alarms is not None:
            sup.alarms.check_retained(kept.alarms)
        sup.core.check_retained(kept.core)
    except (ValueError, KeyError) as err:
        raise ValueError(f"{source}: {err}{fix}") from None
    return kept


def retained_state(sup: Supervisor) -> dict[str, Any]:
    """What `sup` retains (written every scan, fsynced when it changed): `RetainedSupervisor`'s fields as a
    dict, built directly rather than validated on the way out (every scan of every controller of a fleet
    pays for it); a restore validates it. tests/test_supervisor.py checks it is what the model dumps."""
    return {
        "format": "apc-retained/1", "plant_id": sup.config.plant_id, "mode": sup.mode,
        "setpoints": sup.setpoints.tolist(), "manual_outputs": sup.manual_outputs.tolist(),
        "last_command": sup.last_command.tolist(), "has_command": sup.has_command,
        "ftcs_enabled": sup.core.ftcs_enabled, "fingerprint": dict(sup.fingerprint),
        "limits": sup.limits.retained(), "cv_enabled": sup.limits.cv_enabled.tolist(),
        "mv_in_service": sup.limits.mv_in_service.tolist(), "core": sup.core.retained_state(),
        "alarms": sup.alarms.retained_state(), "last_seq": sup.last_seq, "last_t_s": sup.last_t_s,
        "optimizer": None if sup.core.economics is None else sup.core.economics.retained(),
        "setpoint_changes": sup.schedule.retained() or None,
    }


def restore(sup: Supervisor, state: dict[str, Any], source: str, state_dir: str) -> RetainedSupervisor:
    """Restore after a restart. Raises ValueError, naming `source` (the file) and the fix, if the
    state does not fit this configuration (service.scan.retained.check_retained), changing nothing.
    Returns the state as validated; the controller resumes in manual or commissioning, or in fallback (no
    fresh data)."""
    kept = check_retained(state, sup, source, state_dir)
    sup.limits.restore(kept.limits or {})
    if kept.alarms is not None:
        sup.alarms.restore(kept.alarms, kept.mode if kept.mode in ("manual", "commissioning") else "fallback")
    sup.core.restore(kept.core)
    if kept.cv_enabled is not None:
        sup.limits.cv_enabled[:] = kept.cv_enabled
    if kept.mv_in_service is not None:
        sup.limits.mv_in_service[:] = kept.mv_in_service
    last = np.asarray(kept.last_command, dtype=float)
    sup.limits.mv_held[:] = last  # an MV out of service was held at its last command
    sup.push_limits()
    sup.setpoints = np.asarray(kept.setpoints, dtype=float)
    sup.schedule.restore(kept.setpoint_changes or {})
    sup.manual_outputs = sup.core.clip_command(np.asarray(kept.manual_outputs, dtype=float))
    sup.last_command = sup.core.clip_command(last)
    out = ~sup.limits.mv_in_service  # an MV out of service: its manual output is its held value
    sup.manual_outputs[out] = sup.last_command[out]
    sup.has_command = kept.has_command
    sup.core.set_ftcs(sup.core.ftcs_enabled if kept.ftcs_enabled is None else kept.ftcs_enabled)
    if kept.optimizer is not None and sup.core.economics is not None:
        sup.core.economics.restore(kept.optimizer.model_dump())
    sup.modes.restored(kept.mode)
    sup.core.start_settling()
    return kept
