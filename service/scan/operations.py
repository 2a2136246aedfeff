"""What each operator request does: one method per request kind (`REQUESTS[op].handler` names it), and
the audited application of a parsed request (`apply`).

Every method takes (request, role, t_s, scan) and returns (what was done, events), or raises ValueError
naming the field, changing nothing. `apply` records the audit (service.scan.audit: the role, the
requester and the status entries the request changed) as op_applied or op_rejected.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from apc_common.errors import clip
from service.scan import audit
from service.scan.events import OpApplied, OpRejected
from service.scan.requests import (
    REQUESTS,
    ParsedOp,
    ResetCompensation,
    Role,
    SetCv,
    SetFtcs,
    SetLimits,
    SetMode,
    SetMv,
    SetOptimizer,
    SetSetpoint,
)
from service.scan.setpoints import SetpointChange

if TYPE_CHECKING:
    from service.scan.supervisor import Supervisor

Reply = tuple[dict[str, Any], list[Any], bool]



# How far ahead a setpoint change may be scheduled (plant seconds).
MAX_SCHEDULE_AHEAD_S = 30 * 86400.0

class Operations:
    """The operator requests of one supervisor (its state is theirs to change, between scans)."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup

    def apply(self, parsed: ParsedOp) -> Reply:
        """Apply a parsed request; (reply, events, retain). A rejected request changes nothing."""
        sup = self.sup
        t_s, scan = sup.last_t_s, sup.counters.scans
        req = parsed.request
        who = {"role": parsed.role, "requester": parsed.requester}
        if req is None:  # refused before it was read (the daemon holds no lock for it): no values to show
            return _rejected(parsed.error or "malformed request", parsed.echo, t_s, scan, who)
        before = audit.flatten(sup.status())
        try:
            reason, events = getattr(self, REQUESTS[req.op].handler)(req, parsed.role, t_s, scan)
        except ValueError as err:
            named = audit.named(before, req.model_dump(mode="json"))
            return _rejected(clip(str(err)), parsed.echo, t_s, scan, who | {"before": named})
        changed_from, changed_to = audit.changes(before, audit.flatten(sup.status()))
        events.insert(0, OpApplied(t_s=t_s, scan=scan, request=req.model_dump(mode="json"), **who,
                                   before=changed_from, after=changed_to))
        # The alarm book sees the applied request too (an operator's set_mode ends a fallback alarm).
        events += sup.alarms.update(events, sup.mode, t_s, scan)
        return {"accepted": True, "reason": reason}, events, True

    # -- one per request kind ----------------------------------------------------------------------

    def set_setpoint(self, req: SetSetpoint, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        sup = self.sup
        i = _index(req.signal, sup.outputs, "signal", "a controlled output")
        econ = sup.core.economics
        if econ is not None and econ.enabled and econ.zone_mask[i]:  # the layer ignores it: say so, change nothing
            raise ValueError(f"signal: {req.signal} is a zone CV of the steady-state layer ([optimizer] zone): it "
                             "has no setpoint while the layer runs; move its limits (apc ctl limits), or switch "
                             "the layer off first")
        # Within the measurement range, the limits it ramps to and what the role may set (its bounds).
        role_low, role_high = sup.limits.role_bounds(i, role)
        lo = max(sup.ranges[req.signal][0], sup.limits.target_low[i], role_low)
        hi = min(sup.ranges[req.signal][1], sup.limits.target_high[i], role_high)
        if not lo <= req.value <= hi:
            raise ValueError(f"value: {req.value} outside [{lo:g}, {hi:g}] for {req.signal} ({role})")
        if req.at_t_s is None and req.rate is None:
            sup.schedule.changes.pop(i, None)  # at once: a change under way is replaced
            sup.setpoints[i] = req.value
            return f"setpoint {req.signal} = {req.value}", []
        if req.at_t_s is not None and req.at_t_s < t_s:
            raise ValueError(f"at_t_s: {req.at_t_s} is before the plant time now ({t_s:g} s)")
        if req.at_t_s is not None and req.at_t_s > t_s + MAX_SCHEDULE_AHEAD_S:  # a typo, not a plan (1e300 was taken)
            raise ValueError(f"at_t_s: {req.at_t_s:g} is more than 30 days after the plant time now ({t_s:g} s)")
        start = t_s if req.at_t_s is None else req.at_t_s
        sup.schedule.changes[i] = SetpointChange(req.value, start, req.rate, float(sup.setpoints[i]))
        how = "in steps" if req.rate is None else f"at {req.rate:g}/s"
        return f"setpoint {req.signal} -> {req.value} from {start:g} s ({how})", []

    def set_mode(self, req: SetMode, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        sup = self.sup
        if req.mode == "manual":
            outputs = self._manual_outputs(req.outputs or {}, role)
        elif req.outputs:
            raise ValueError("outputs: only with mode 'manual'")
        previous = sup.mode
        # raises while the data are not healthy (auto), or without the plant's read-backs (commissioning)
        events = sup.modes.operator(req.mode, t_s, scan, readbacks=sup.last_readback is not None)
        if req.mode == "manual":
            sup.manual_outputs = outputs
        # An operator's mode ends the divergence guard's hold; auto also re-arms the guard.
        rearmed = req.mode == "auto" and sup.core.trip is not None
        if req.mode == "auto":
            sup.core.rearm_guard()
        else:
            sup.core.release_hold()
        if previous == req.mode:  # the mode does not change (in manual, new outputs: the audit shows them)
            return f"mode {req.mode} ({'divergence guard re-armed' if rearmed else 'already'})", []
        if req.mode == "auto":
            sup.core.start_settling()
        return f"mode {previous} -> {req.mode}", events

    def _manual_outputs(self, given: dict[str, float], role: Role) -> Any:
        sup = self.sup
        outputs = sup.last_command.copy()
        for name, value in given.items():
            i = _index(name, sup.inputs, "outputs", "a manipulated input")
            if not sup.limits.mv_in_service[i]:
                raise ValueError(f"outputs.{name}: out of service (held at {sup.last_command[i]:g}); "
                                 "put it in service first")
            # Within the limits in force and what the role may set (its bounds for this MV).
            role_low, role_high = sup.limits.role_bounds(len(sup.outputs) + i, role)
            lo, hi = max(sup.core.u_low[i], role_low), min(sup.core.u_high[i], role_high)
            if not lo <= value <= hi:
                raise ValueError(f"outputs.{name}: {value} outside [{lo:g}, {hi:g}] ({role})")
            outputs[i] = value
        return outputs

    def set_ftcs(self, req: SetFtcs, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        if self.sup.core.ftcs is None:
            raise ValueError("enabled: FTCS is not configured for this service")
        self.sup.core.set_ftcs(req.enabled)
        return f"ftcs {'on' if req.enabled else 'off'}", []

    def reset_compensation(self, req: ResetCompensation, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        events = [ev.model_copy(update={"scan": scan}) for ev in self.sup.core.reset_compensation(req.location, t_s)]
        return f"compensation {req.location} reset", events

    def set_limits(self, req: SetLimits, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        sup = self.sup
        j = sup.limits.check_request(req.variable, req.low, req.high, role)
        if sup.limits.kind(j) == "cv":
            sp = sup.setpoints[j]
            if not req.low <= sp <= req.high:
                raise ValueError(f"{'low' if sp < req.low else 'high'}: the setpoint of {req.variable} ({sp:g}) lies "
                                 f"outside [{req.low}, {req.high}]; move the setpoint first")
        sup.limits.set_target(j, req.low, req.high)
        return f"limits {req.variable} -> [{req.low}, {req.high}] (ramped)", []

    def set_cv(self, req: SetCv, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        sup = self.sup
        i = _index(req.signal, sup.outputs, "signal", "a controlled output")
        sup.limits.set_cv(i, req.enabled, None if sup.last_measured is None else float(sup.last_measured[i]))
        sup.push_limits()
        return f"cv {req.signal} {'enabled' if req.enabled else 'disabled'}", []

    def set_mv(self, req: SetMv, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        sup = self.sup
        i = _index(req.signal, sup.inputs, "signal", "a manipulated input")
        sup.mv_service(i, req.in_service)
        sup.push_limits()
        held = f"out of service at {sup.last_command[i]:g}"
        return f"mv {req.signal} {'in service' if req.in_service else held}", []

    def set_optimizer(self, req: SetOptimizer, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        sup = self.sup
        econ = sup.core.economics
        if econ is None:
            raise ValueError("op: this service has no [optimizer] section (docs/optimizer.md)")
        for name in req.costs or {}:
            _index(name, sup.outputs + sup.inputs, f"costs.{name}", "a controlled output or input")
        low, high = sup.limits.output_limits()
        for key in req.ranks or {}:
            name, _, kind = key.rpartition(":")
            i = _index(name, sup.outputs, f"ranks.{key}", "a controlled output")
            if kind == "setpoint" and name in econ.config.zone:
                raise ValueError(f"ranks.{key}: {name} is a zone CV (no setpoint)")
            if kind != "setpoint" and not np.isfinite((low if kind == "low" else high)[i]):
                raise ValueError(f"ranks.{key}: {name} has no {kind} limit")
        events = sup.core.set_optimizer(req.enabled, req.costs, req.ranks, t_s)
        said = [f"{'on' if req.enabled else 'off'}"] if req.enabled is not None else []
        said += [f"costs {req.costs}"] if req.costs else []
        said += [f"ranks {req.ranks}"] if req.ranks else []
        return "optimizer " + ", ".join(said), [ev.model_copy(update={"scan": scan}) for ev in events]

    def alarm(self, req: Any, role: Role, t_s: float, scan: int) -> tuple[str, list[Any]]:
        return self.sup.alarms.apply(req, t_s, scan)


def _index(name: str, names: tuple[str, ...], field: str, what: str) -> int:
    if name not in names:
        raise ValueError(f"{field}: {name!r} is not {what} {list(names)}")
    return names.index(name)


def _rejected(reason: str, echo: str, t_s: float, scan: int, audit_fields: dict[str, Any]) -> Reply:
    return {"accepted": False, "reason": reason}, [OpRejected(t_s=t_s, scan=scan, reason=reason, request=echo,
                                                              **audit_fields)], False
