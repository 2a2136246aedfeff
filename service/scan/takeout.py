"""Variables the service takes out by itself, between an operator's set_cv / set_mv: a CV or MV whose
compensation would go beyond its bound (`[limits] auto_take_out`), an MV whose read-back departs from the
command (`[readback]`, service.scan.readings). (A CV without good readings is service.scan.health's.)"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from apc_common.errors import clip
from service.scan.events import ReadbackMismatch, VariableTakenOut

if TYPE_CHECKING:
    from service.scan.supervisor import Supervisor


class TakeOut:
    """The take-outs of one supervisor (its limits are theirs to change, in the scan)."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup

    def beyond_bound(self, ev: Any, t_s: float, scan: int) -> VariableTakenOut | None:
        """`[limits] auto_take_out`: a compensation beyond its bound on sensor:<cv> takes the CV out,
        on actuator:<mv> the MV (held at the command just published), from the next scan on."""
        sup = self.sup
        if not sup.config.limits.auto_take_out:
            return None
        loc = ev.location
        if loc.type == "sensor" and loc.signal in sup.outputs:
            changed = sup.limits.set_cv(sup.outputs.index(loc.signal), False, None)
        elif loc.type == "actuator" and loc.signal in sup.inputs:
            changed = sup.mv_service(sup.inputs.index(loc.signal), False)
        else:
            changed = False
        if not changed:  # not a CV or MV, or out already
            return None
        sup.push_limits()
        return VariableTakenOut(t_s=t_s, scan=scan, variable=loc.signal,
                                reason=clip(f"compensation_beyond_bound on {loc.key}: estimate {ev.estimate:.4g} "
                                            f"would take the compensation beyond its bound {ev.bound:.4g}"))

    def readback(self, applied: np.ndarray | None, t_s: float, scan: int) -> list[ReadbackMismatch]:
        """`[readback]`: in auto, the newest sample's read-backs against the command the plant was to apply
        (the last published); an MV beyond its tolerance for `mismatch_scans` scans goes out of service,
        held at that command."""
        sup = self.sup
        checked = applied is not None and sup.mode == "auto" and sup.has_command
        events = sup.readings.watch.observe(applied if checked else None, sup.last_command,
                                            sup.limits.mv_in_service, t_s, scan)
        for ev in events:
            sup.mv_service(sup.inputs.index(ev.variable), False)
        if events:
            sup.push_limits()
        return events
