"""The scan, with modes, fallback and operator requests — everything but I/O and the clock.

One `scan()` reads top to bottom as: validate input → compensate → estimate →
optimise → guard the command → events and trace. The daemon feeds it the payloads
that arrived since the last scan and publishes what it returns; the tests drive it
directly. It owns the ControlCore, the mode machine, the setpoints and the
counters; it touches no socket, file or clock (times are passed in).

Modes: "auto" (MPC), "manual" (operator outputs; the estimator keeps tracking
the applied input so the return to auto is bumpless), "fallback" (measurements
missing or invalid for `fallback.after_scans` scans: hold the last command or ramp
to safe outputs; back to auto after `recover_after_scans` healthy scans, or when
an operator asks, as configured).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from service.config import ServiceConfig
from service.controller import ControlCore, ScanResult
from service.errors import describe
from service.model import InnovationsModel
from service.mpc import MpcStatus
from service.wire import Measurement, WireError, decode

Mode = Literal["auto", "manual", "fallback"]

# FTCS events that are diagnostics (traces and counters), not operator alarms.
_LEVELS = {"fdt_alarm": "DEBUG", "fct_rejected": "DEBUG", "fault_confirmed": "WARN", "fault_isolated": "WARN",
           "fault_unisolated": "WARN", "compensation_applied": "INFO", "compensation_reset": "INFO"}


def ftcs_event_level(kind: str) -> str:
    """The log level (INFO | WARN | ERROR | DEBUG) of an FTCS event of this kind."""
    return _LEVELS.get(kind, "INFO")


# -- operator requests -------------------------------------------------------------------------

class _Op(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SetSetpoint(_Op):
    op: Literal["set_setpoint"]
    signal: str
    value: float = Field(allow_inf_nan=False)


class SetMode(_Op):
    op: Literal["set_mode"]
    mode: Literal["auto", "manual"]
    outputs: dict[str, Annotated[float, Field(allow_inf_nan=False)]] | None = None


class SetFtcs(_Op):
    op: Literal["set_ftcs"]
    enabled: bool


class ResetCompensation(_Op):
    op: Literal["reset_compensation"]
    location: str


OpRequest = TypeAdapter(Annotated[SetSetpoint | SetMode | SetFtcs | ResetCompensation, Field(discriminator="op")])


@dataclass
class ScanOutcome:
    """What the daemon publishes after a scan."""

    command: dict[str, float] | None  # None: nothing safe to publish (never happens after the first good scan)
    events: list[dict[str, Any]]
    result: ScanResult | None  # the core's scan, None when it did not run (no valid sample)
    measurement: Measurement | None
    retain: bool  # retained state changed: write it


@dataclass
class Counters:
    scans: int = 0
    late_samples: int = 0
    rejected: Counter = field(default_factory=Counter)
    fdt_alarms: int = 0
    fct_rejections: int = 0
    solver_fallbacks: int = 0


class Supervisor:
    def __init__(self, config: ServiceConfig, model: InnovationsModel) -> None:
        self.config = config
        self.model = model
        ftcs_cfg = config.ftcs
        self.core = ControlCore(model, config.controller, ftcs_cfg, ftcs_enabled=bool(ftcs_cfg and ftcs_cfg.active))
        self.outputs, self.inputs = model.output_names, model.input_names
        unknown = set(config.setpoints) - set(self.outputs)
        if unknown:
            raise ValueError(f"setpoints: {sorted(unknown)} are not outputs of the model {list(self.outputs)}")
        self.setpoints = np.array([config.setpoints.get(n, y0) for n, y0 in zip(self.outputs, model.y0, strict=True)])
        self.mode: Mode = "auto"
        self.manual_outputs = self.core.clip_command(model.u0.copy())
        self.last_command = self.core.clip_command(model.u0.copy())
        self.has_command = False  # nothing published yet: a restart with no good sample publishes nothing
        self.counters = Counters()
        self.last_seq = -1
        self.last_t_s = 0.0
        self.bad_scans = 0
        self.good_scans = 0
        self.ranges = {n: config.measurement_ranges.get(n, (-math.inf, math.inf)) for n in self.outputs}
        self.y_limits = (self.core.problem.y_low + model.y0, self.core.problem.y_high + model.y0)

    # -- 1. validate input ------------------------------------------------------------------

    def _reject(self, reason: str) -> None:
        self.counters.rejected[reason] += 1

    def _validate(self, payload: bytes, now_wall: float, max_age_s: float) -> Measurement | None:
        try:
            msg = decode(Measurement, payload)
        except WireError as err:
            self._reject(err.reason)
            return None
        if msg.plant_id != self.config.plant_id:
            self._reject("plant_id")
            return None
        if msg.seq == self.last_seq:
            self._reject("replayed")
            return None
        if msg.seq < self.last_seq and self.bad_scans < self.config.fallback.after_scans:
            self._reject("out_of_order")
            return None
        # (An older sequence number after the plant was silent long enough for a fallback is a
        # restarted publisher: a new stream, accepted.)
        missing = [n for n in self.outputs if n not in msg.values]
        if missing:
            self._reject("missing_signal")
            return None
        for n in self.outputs:
            lo, hi = self.ranges[n]
            if not lo <= msg.values[n] <= hi:
                self._reject("out_of_range")
                return None
        if msg.wall_time is not None and now_wall - msg.wall_time > max_age_s:
            self._reject("stale")
            return None
        return msg

    def newest_valid(self, payloads: list[bytes], now_wall: float, max_age_s: float) -> Measurement | None:
        """The newest acceptable sample among those that arrived since the last scan."""
        best = None
        for payload in payloads:
            msg = self._validate(payload, now_wall, max_age_s)
            if msg is not None:
                best = msg
                self.last_seq = msg.seq
        return best

    # -- the scan -----------------------------------------------------------------------------

    def scan(self, payloads: list[bytes], now_wall: float, max_age_s: float) -> ScanOutcome:
        c = self.counters
        c.scans += 1
        scan_no = c.scans
        events: list[dict[str, Any]] = []
        retain = False
        msg = self.newest_valid(payloads, now_wall, max_age_s)
        t_s = msg.t_s if msg is not None else self.last_t_s
        if msg is None:
            c.late_samples += 1
            self.bad_scans += 1
            self.good_scans = 0
        else:
            self.last_t_s = msg.t_s
            self.bad_scans = 0
            self.good_scans += 1

        # Mode transitions driven by data health.
        fb = self.config.fallback
        if self.mode == "auto" and self.has_command and self.bad_scans >= fb.after_scans:
            events.append(self.event("fallback_entered", t_s, scan_no, "ERROR", reason="measurements missing or "
                                      f"invalid for {self.bad_scans} scans", action=fb.action))
            self.mode = "fallback"
            retain = True
        elif self.mode == "fallback" and fb.recover == "auto" and self.good_scans >= fb.recover_after_scans:
            events.append(self.event("fallback_left", t_s, scan_no, "INFO", healthy_scans=self.good_scans))
            self.mode = "auto"
            retain = True

        result = None
        if msg is not None and self.mode != "fallback":
            # 2–4. compensate → estimate → optimise (inside the core).
            y = np.array([msg.values[n] for n in self.outputs])
            manual = self.manual_outputs if self.mode == "manual" else None
            result = self.core.scan(y, self.setpoints, msg.t_s, manual)
            command = result.u
            if result.mpc is not None and result.mpc.status is MpcStatus.FALLBACK:
                c.solver_fallbacks += 1
                events.append(self.event("solver_fallback", t_s, scan_no, "WARN",
                                          solver_status=result.mpc.solver_status))
            for ev in result.events:
                d = ev.model_dump(mode="json")
                d["scan"] = scan_no  # the service's scan count (the FTCS counts its own updates)
                d["level"] = ftcs_event_level(d["kind"])
                c.fdt_alarms += d["kind"] == "fdt_alarm"
                c.fct_rejections += d["kind"] == "fct_rejected"
                retain |= d["kind"] in ("compensation_applied", "compensation_reset")
                events.append(d)
        elif self.has_command or msg is None:
            # No fresh data, or in fallback: never compute from stale data; hold or ramp.
            command = self._fallback_command() if self.mode == "fallback" else self.last_command.copy()
            self.core.hold(command)
        else:
            command = self.last_command.copy()

        # 5. guard: never publish NaN or a value outside the limits.
        if not np.all(np.isfinite(command)):
            events.append(self.event("command_rejected", t_s, scan_no, "ERROR", reason="non-finite command"))
            command = self.last_command.copy()
        command = self.core.clip_command(command)
        publish = self.has_command or msg is not None
        if publish:
            self.last_command = command
            self.has_command = True
        cmd = dict(zip(self.inputs, map(float, command), strict=True)) if publish else None
        return ScanOutcome(cmd, events, result, msg, retain)

    def _fallback_command(self) -> np.ndarray:
        fb = self.config.fallback
        if fb.action == "hold" or not fb.safe_outputs:
            return self.last_command.copy()
        target = np.array([fb.safe_outputs.get(n, u) for n, u in zip(self.inputs, self.last_command, strict=True)])
        step = np.clip(target - self.last_command, -fb.ramp_per_scan, fb.ramp_per_scan)
        return self.last_command + step

    @staticmethod
    def event(kind: str, t_s: float, scan: int, level: str, **fields: Any) -> dict[str, Any]:
        return {"kind": kind, "t_s": t_s, "scan": scan, "level": level,
                "operator_visible": level != "DEBUG", **fields}

    # -- operator requests ----------------------------------------------------------------------

    def handle_op(self, payload: bytes) -> tuple[dict[str, Any], list[dict[str, Any]], bool]:
        """Apply one request; returns (reply, events, retain). A rejected request changes nothing."""
        t_s, scan = self.last_t_s, self.counters.scans
        try:
            req = OpRequest.validate_json(payload)
        except ValidationError as err:
            return self._op_rejected(f"malformed request: {describe(err)}", payload, t_s, scan)
        try:
            reason, events = self._apply(req, t_s, scan)
        except ValueError as err:
            return self._op_rejected(str(err), payload, t_s, scan)
        events.insert(0, self.event("op_applied", t_s, scan, "INFO", request=req.model_dump(mode="json")))
        return {"accepted": True, "reason": reason}, events, True

    def _op_rejected(self, reason: str, payload: bytes, t_s: float, scan: int):
        text = payload[:500].decode(errors="replace")
        ev = self.event("op_rejected", t_s, scan, "WARN", reason=reason, request=text)
        return {"accepted": False, "reason": reason}, [ev], False

    def _apply(self, req: Any, t_s: float, scan: int) -> tuple[str, list[dict[str, Any]]]:
        if isinstance(req, SetSetpoint):
            if req.signal not in self.outputs:
                raise ValueError(f"signal: {req.signal!r} is not a controlled output {list(self.outputs)}")
            i = self.outputs.index(req.signal)
            lo = max(self.ranges[req.signal][0], self.y_limits[0][i])
            hi = min(self.ranges[req.signal][1], self.y_limits[1][i])
            if not lo <= req.value <= hi:
                raise ValueError(f"value: {req.value} outside [{lo}, {hi}] for {req.signal}")
            self.setpoints[i] = req.value
            return f"setpoint {req.signal} = {req.value}", []
        if isinstance(req, SetMode):
            if req.mode == "manual":
                outputs = self.last_command.copy()
                for name, value in (req.outputs or {}).items():
                    if name not in self.inputs:
                        raise ValueError(f"outputs: {name!r} is not a manipulated input {list(self.inputs)}")
                    i = self.inputs.index(name)
                    lo, hi = self.core.u_low[i], self.core.u_high[i]
                    if not lo <= value <= hi:
                        raise ValueError(f"outputs.{name}: {value} outside [{lo}, {hi}]")
                    outputs[i] = value
                self.manual_outputs = outputs
            elif req.outputs:
                raise ValueError("outputs: only with mode 'manual'")
            elif self.mode == "fallback" and self.bad_scans > 0:
                raise ValueError("mode: measurements are not healthy yet; staying in fallback")
            previous, self.mode = self.mode, req.mode
            return f"mode {previous} -> {req.mode}", [self.event("mode_changed", t_s, scan, "INFO",
                                                                  previous=previous, mode=req.mode)]
        if isinstance(req, SetFtcs):
            if self.core.ftcs is None:
                raise ValueError("enabled: FTCS is not configured for this service")
            self.core.set_ftcs(req.enabled)
            return f"ftcs {'on' if req.enabled else 'off'}", []
        events = [ev.model_dump(mode="json") | {"level": "INFO"} for ev in self.core.reset_compensation(req.location,
                                                                                                       t_s)]
        return f"compensation {req.location} reset", events

    # -- status and retained state -------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        c = self.counters
        comp = self.core.ftcs.compensation if self.core.ftcs is not None else {}
        return {
            "plant_id": self.config.plant_id, "mode": self.mode, "ftcs": self.core.ftcs_enabled,
            "setpoints": dict(zip(self.outputs, map(float, self.setpoints), strict=True)),
            "manual_outputs": dict(zip(self.inputs, map(float, self.manual_outputs), strict=True)),
            "last_command": dict(zip(self.inputs, map(float, self.last_command), strict=True)),
            "compensation": comp, "scans": c.scans, "late_samples": c.late_samples,
            "rejected": dict(c.rejected), "fdt_alarms": c.fdt_alarms, "fct_rejections": c.fct_rejections,
            "solver_fallbacks": c.solver_fallbacks, "last_seq": self.last_seq, "plant_time_s": self.last_t_s,
        }

    def retained_state(self) -> dict[str, Any]:
        return {
            "format": "apc-retained/1", "plant_id": self.config.plant_id, "mode": self.mode,
            "setpoints": self.setpoints.tolist(), "manual_outputs": self.manual_outputs.tolist(),
            "last_command": self.last_command.tolist(), "has_command": self.has_command,
            "ftcs_enabled": self.core.ftcs_enabled, "core": self.core.retained_state(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Restore after a restart. Raises ValueError if the state does not fit this configuration."""
        if state.get("format") != "apc-retained/1" or state.get("plant_id") != self.config.plant_id:
            raise ValueError("retained state: format or plant_id does not match this service")
        r, m = len(self.outputs), len(self.inputs)
        sp, mo, lc = (np.asarray(state[k], dtype=float) for k in ("setpoints", "manual_outputs", "last_command"))
        if sp.shape != (r,) or mo.shape != (m,) or lc.shape != (m,):
            raise ValueError("retained state: setpoints/outputs do not fit the model")
        self.core.restore(state["core"])
        self.setpoints, self.manual_outputs = sp, self.core.clip_command(mo)
        self.last_command = self.core.clip_command(lc)
        self.has_command = bool(state.get("has_command", False))
        self.core.set_ftcs(bool(state.get("ftcs_enabled", self.core.ftcs_enabled)))
        # A restarted service has no fresh data yet: auto resumes through the fallback path.
        self.mode = "manual" if state.get("mode") == "manual" else "fallback"
