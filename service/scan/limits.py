"""Run-time limits and per-variable control: what each CV and MV may be set to, what is in force now,
which CVs are in the controller and which MVs are in service. Pure state, no I/O.

Each variable (a controlled output, CV, or a manipulated input, MV) has
- engineering bounds: the widest limits anyone may set (an engineer's requests are checked against
  them). Default: the configured controller limits (`[controller] y_low`/`y_high`, `u_low`/`u_high`);
  `[limits.variables.<name>] engineering_low`/`engineering_high` set them. A variable whose engineering
  bounds are not finite on both sides cannot have its limits set at run time. A CV that gets engineering
  bounds from `[limits]` gets soft-limit rows on both sides in the QP from the start (set up once), so a
  configuration without a `[limits]` section runs exactly the QP it ran before.
- operator bounds: what an operator may set (default: the engineering bounds), within them.
- a target (the last accepted `set_limits`) and the limits in force, which move toward the target by
  at most `ramp_per_scan` each scan (default: `ramp_fraction_per_scan` of the engineering span), so that
  a limit change never steps the command: an MV command outside a tightened limit is walked in by the
  ramp, and a CV's soft limit moves no faster than the ramp either. An MV's ramp is at most its rate
  limit (`[controller] du_max`), whatever is configured, so the command can always follow its limit.

An MV out of service is held at its value when it was taken out (its bounds in force are low = high =
that value); back in service its limits in force are widened to contain that value and ramp back to
the target, so it starts from where it was. A CV taken out has no weight in the cost and no limit
rows (the MPC relaxes them); back in, its limits in force are widened to contain its current value and
ramp back, so its soft limits do not kick.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from service.config.sections import LimitsSection, VariableLimitsConfig
from service.core.mpc import MpcConfig

Kind = Literal["cv", "mv"]


def _limit(values: list[float | None] | None, i: int, missing: float) -> float:
    return missing if values is None or values[i] is None else float(values[i])


class LimitBook:
    """The run-time limits of every variable (CVs first, then MVs, in the model's order)."""

    def __init__(self, section: LimitsSection, controller: MpcConfig, outputs: tuple[str, ...],
                 inputs: tuple[str, ...]) -> None:
        self.outputs, self.inputs = tuple(outputs), tuple(inputs)
        self.names = self.outputs + self.inputs
        r, m = len(outputs), len(inputs)
        configured = [(_limit(controller.y_low, i, -math.inf), _limit(controller.y_high, i, math.inf))
                      for i in range(r)]
        configured += [(_limit(controller.u_low, i, -math.inf), _limit(controller.u_high, i, math.inf))
                       for i in range(m)]
        n = r + m
        self.eng_low, self.eng_high = np.empty(n), np.empty(n)
        self.op_low, self.op_high, self.ramp = np.empty(n), np.empty(n), np.empty(n)
        for j, (name, (lo, hi)) in enumerate(zip(self.names, configured, strict=True)):
            v = section.variables.get(name, VariableLimitsConfig())
            self.eng_low[j] = lo if v.engineering_low is None else v.engineering_low
            self.eng_high[j] = hi if v.engineering_high is None else v.engineering_high
            self.op_low[j] = self.eng_low[j] if v.operator_low is None else v.operator_low
            self.op_high[j] = self.eng_high[j] if v.operator_high is None else v.operator_high
            span = self.eng_high[j] - self.eng_low[j]
            self.ramp[j] = v.ramp_per_scan if v.ramp_per_scan is not None else section.ramp_fraction_per_scan * span
        # An MV's limit may move no faster than its rate limit: a command at the old limit can then always
        # follow it within du_max, so the QP stays feasible and no move breaks du_max (move_box).
        du_max = np.array([_limit(controller.du_max, i, math.inf) for i in range(m)])
        self.ramp[r:] = np.minimum(self.ramp[r:], du_max)
        self.settable = np.isfinite(self.eng_low) & np.isfinite(self.eng_high)
        # In force at start: the configured limit; on a side with none, the engineering bound (settable only).
        low = np.array([lo for lo, _ in configured])
        high = np.array([hi for _, hi in configured])
        self.low = np.where(self.settable & ~np.isfinite(low), self.eng_low, low)
        self.high = np.where(self.settable & ~np.isfinite(high), self.eng_high, high)
        self.target_low, self.target_high = self.low.copy(), self.high.copy()
        self.cv_enabled = np.ones(r, dtype=bool)
        self.mv_in_service = np.ones(m, dtype=bool)
        self.mv_held = np.zeros(m)  # the value an MV out of service is held at

    @property
    def limitable_outputs(self) -> np.ndarray:
        """CVs whose limits may be set (the QP gives them rows on both sides)."""
        return self.settable[: len(self.outputs)].copy()

    def index(self, name: str) -> int:
        if name not in self.names:
            raise ValueError(f"variable: {name!r} is not a controlled output {list(self.outputs)} or a "
                             f"manipulated input {list(self.inputs)}")
        return self.names.index(name)

    def kind(self, j: int) -> Kind:
        return "cv" if j < len(self.outputs) else "mv"

    def check_request(self, name: str, low: float, high: float, role: str) -> int:
        """Raise ValueError naming the field if (low, high) may not be set for `name` by `role`; the index."""
        j = self.index(name)
        if not self.settable[j]:
            raise ValueError(f"variable: {name} has no engineering bounds on both sides (configure [controller] "
                             f"limits or [limits.variables.{name}] engineering_low/engineering_high)")
        if not low < high:
            raise ValueError(f"low: {low} must be below high {high}")
        b_low, b_high = self.role_bounds(j, role)
        if low < b_low:
            raise ValueError(f"low: {low} below the {role} bound {b_low:g} of {name}")
        if high > b_high:
            raise ValueError(f"high: {high} above the {role} bound {b_high:g} of {name}")
        return j

    def role_bounds(self, j: int, role: str) -> tuple[float, float]:
        """What `role` may set variable j's limits to, and its manual output (an MV) or setpoint (a CV) to:
        the engineering bounds for an engineer, the operator bounds otherwise."""
        if role == "engineer":
            return float(self.eng_low[j]), float(self.eng_high[j])
        return float(self.op_low[j]), float(self.op_high[j])

    def set_target(self, j: int, low: float, high: float) -> None:
        self.target_low[j], self.target_high[j] = low, high

    def step(self) -> bool:
        """One scan of ramping: each limit in force moves toward its target by at most its ramp.
        Returns whether anything moved."""
        s = self.settable
        moved = s & ((self.low != self.target_low) | (self.high != self.target_high))
        if not moved.any():
            return False
        r = self.ramp[s]
        for now, target in ((self.low, self.target_low), (self.high, self.target_high)):
            gap = target[s] - now[s]  # within one ramp the target itself (exactly), else one ramp toward it
            now[s] = np.where(np.abs(gap) <= r, target[s], now[s] + np.sign(gap) * r)
        return True

    def widen_to(self, j: int, value: float) -> None:
        """Limits in force widened to contain `value` (a variable back in: it starts where it is)."""
        if self.settable[j] and math.isfinite(value):
            self.low[j], self.high[j] = min(self.low[j], value), max(self.high[j], value)

    def set_cv(self, i: int, enabled: bool, value: float | None) -> bool:
        """CV i in (its limits in force widened to contain its current `value`, if known) or out.
        Returns whether it changed."""
        if enabled == self.cv_enabled[i]:
            return False
        if enabled and value is not None:
            self.widen_to(i, value)
        self.cv_enabled[i] = enabled
        return True

    def set_mv(self, i: int, in_service: bool, command: float) -> bool:
        """MV i out of service (held at `command`, its last) or back in (its limits in force widened to
        contain the held value, so it starts from there). Returns whether it changed."""
        if in_service == self.mv_in_service[i]:
            return False
        if in_service:
            self.widen_to(len(self.outputs) + i, float(self.mv_held[i]))
        else:
            self.mv_held[i] = command
        self.mv_in_service[i] = in_service
        return True

    def input_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The MVs' limits in force (whether or not in service)."""
        r = len(self.outputs)
        return self.low[r:].copy(), self.high[r:].copy()

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The MVs' bounds in force: the limits, or the held value (low = high) for an MV out of service."""
        low, high = self.input_limits()
        out = ~self.mv_in_service
        low[out] = high[out] = self.mv_held[out]
        return low, high

    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What the core is given (`ControlCore.set_limits`): the MVs' bounds in force (held ones low =
        high), then the CVs' limits in force."""
        return *self.input_bounds(), *self.output_limits()

    def output_limits(self) -> tuple[np.ndarray, np.ndarray]:
        r = len(self.outputs)
        return self.low[:r].copy(), self.high[:r].copy()

    # -- status and retained state -----------------------------------------------------------

    def status(self) -> dict[str, dict[str, float | None]]:
        """Per variable its limits in force and target; an MV's `held` too: out of service, the value the
        MPC holds it at (its bounds low = high = that), else null."""
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        r = len(self.outputs)
        out = {n: {"low": num(self.low[j]), "high": num(self.high[j]), "target_low": num(self.target_low[j]),
                   "target_high": num(self.target_high[j])} for j, n in enumerate(self.names)}
        for i, n in enumerate(self.names[r:]):
            out[n]["held"] = None if self.mv_in_service[i] else float(self.mv_held[i])
        return out

    def retained(self) -> dict[str, list[float]]:
        """[low, high, target_low, target_high] of each settable variable (the others never change)."""
        return {n: [float(self.low[j]), float(self.high[j]), float(self.target_low[j]), float(self.target_high[j])]
                for j, n in enumerate(self.names) if self.settable[j]}

    @staticmethod
    def check_retained(kept: dict[str, tuple[float, float, float, float]]) -> None:
        """Raises ValueError naming the field for limits no run time could have made (as `restore`)."""
        for name, (low, high, t_low, t_high) in kept.items():
            if low > high:
                raise ValueError(f"limits.{name}: in force low {low:g} above high {high:g}")
            if not t_low < t_high:
                raise ValueError(f"limits.{name}: target low {t_low:g} not below target high {t_high:g}")

    def restore(self, kept: dict[str, tuple[float, float, float, float]]) -> None:
        """Limits from retained state, clipped into today's engineering bounds (the configuration wins: they
        may have been narrowed since); variables no longer settable keep their configured limits. Raises
        ValueError naming the field, changing nothing, for limits no run time could have made: low above
        high in force, or a target without low < high (a damaged or edited file)."""
        self.check_retained(kept)
        for name, (low, high, t_low, t_high) in kept.items():
            if name not in self.names or not self.settable[j := self.names.index(name)]:
                continue
            lo, hi = self.eng_low[j], self.eng_high[j]
            t_low, t_high = min(max(t_low, lo), hi), min(max(t_high, lo), hi)
            if t_low < t_high:
                self.target_low[j], self.target_high[j] = t_low, t_high
                self.low[j], self.high[j] = min(max(low, lo), hi), min(max(high, lo), hi)


def check_limits(section: LimitsSection, controller: MpcConfig, outputs: list[str],
                 inputs: list[str]) -> list[tuple[str, str]]:
    """(field, error) of each `[limits]` setting that does not fit the model or its own bounds."""
    errors: list[tuple[str, str]] = []
    known = outputs + inputs
    for name in section.variables:
        if name not in known:
            errors.append((f"variables.{name}", f"{name!r} is not an output or input of the model "
                           f"({', '.join(known)})"))
    if errors:
        return errors
    book = LimitBook(section, controller, tuple(outputs), tuple(inputs))
    for j, name in enumerate(book.names):
        eng, op = (book.eng_low[j], book.eng_high[j]), (book.op_low[j], book.op_high[j])
        where = f"variables.{name}"
        if not eng[0] < eng[1]:
            errors.append((where, f"engineering bounds [{eng[0]:g}, {eng[1]:g}]: need low < high"))
        elif not (eng[0] <= op[0] < op[1] <= eng[1]):
            errors.append((where, f"operator bounds [{op[0]:g}, {op[1]:g}] must lie within the engineering "
                           f"bounds [{eng[0]:g}, {eng[1]:g}] with low < high"))
        elif not (eng[0] <= book.low[j] and book.high[j] <= eng[1]):
            errors.append((where, f"the configured limits [{book.low[j]:g}, {book.high[j]:g}] lie outside the "
                           f"engineering bounds [{eng[0]:g}, {eng[1]:g}]"))
        v = section.variables.get(name)
        if v is not None and v != VariableLimitsConfig() and not book.settable[j]:
            errors.append((where, "engineering bounds are not finite on both sides: its limits could not be set"))
    return errors

