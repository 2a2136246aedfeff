"""Does a configuration fit its model and the policies it configures? Every cross-field check the
schema alone cannot make (signal names and vector sizes against the model, setpoints within limits
and ranges, the sample time, the [limits] bounds); each error names the file, the section and the
field. The supervisor runs it when it is built, so `apc serve`, `--check` and `apc simulate --config`
refuse the same configurations."""

from __future__ import annotations

import math
from typing import Any

from apc_common.model import InnovationsModel
from service.config import ConfigError, ServiceConfig, field_path, measurement_ranges
from service.config.sections import VariableLimitsConfig
from service.core.ftcs.locations import parse_location
from service.scan.alarm_sources import check_alarms_config
from service.scan.limits import LimitBook, check_limits


def _names(kind: str, names: tuple[str, ...] | list[str]) -> str:
    return f"{len(names)} {kind}{'s' if len(names) != 1 else ''} ({', '.join(names)})"


def _limit(values: list[float | None] | None, i: int, missing: float) -> float:
    return missing if values is None or values[i] is None else float(values[i])


class Findings:
    """The errors (each naming file, section and field) and warnings of the checks."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.errors: list[str] = []
        self.warnings: list[str] = []

    def error(self, section: str | None, name: str, text: str) -> None:
        self.errors.append(f"{field_path(self.source, section, name)}: {text}")

    def warn(self, section: str | None, name: str, text: str) -> None:
        self.warnings.append(f"{field_path(self.source, section, name)}: {text}")

    def known(self, section: str | None, name: str, keys: Any, signals: list[str], kind: str) -> None:
        for key in keys:
            if key not in signals:
                self.error(section, f"{name}.{key}" if name else key,
                           f"{key!r} is not {'an' if kind[0] in 'aeiou' else 'a'} {kind} of the model "
                           f"({', '.join(signals)})")

    def raise_errors(self) -> None:
        if self.errors:
            raise ConfigError("\n".join(self.errors))


def _signals_and_sizes(cfg: ServiceConfig, model: InnovationsModel, f: Findings) -> None:
    """Every signal name the configuration uses is the model's, every vector has the model's size."""
    outputs, inputs = list(model.output_names), list(model.input_names)
    f.known("setpoints", "", cfg.setpoints, outputs, "output")
    f.known("measurement_ranges", "", cfg.measurement_ranges, outputs + list(model.disturbance_names), "output")
    f.known("fallback", "safe_outputs", cfg.fallback.safe_outputs, inputs, "input")
    sized = {"output": (outputs, ("we", "setpoint_filter", "y_low", "y_high")),
             "input": (inputs, ("wu", "ws", "u_low", "u_high", "du_max"))}
    for kind, (signals, fields) in sized.items():
        for name in fields:
            v = getattr(cfg.controller, name)
            if v is not None and len(v) != len(signals):
                f.error("controller", name, f"{len(v)} entr{'y' if len(v) == 1 else 'ies'}, the model has "
                        f"{_names(kind, signals)}")
    if cfg.ftcs is not None:
        signals = {"sensor": outputs, "actuator": inputs, "disturbance": outputs}
        for field, keys in (("enabled", cfg.ftcs.enabled or []), ("compensation_bounds", cfg.ftcs.compensation_bounds)):
            for key in keys:
                loc = parse_location(key)
                if loc.signal not in signals[loc.type]:
                    f.error("ftcs", field, f"{key!r}: {loc.signal!r} is not a{'n' if loc.type == 'actuator' else ''} "
                            f"{'input' if loc.type == 'actuator' else 'output'} of the model "
                            f"({', '.join(signals[loc.type])})")
    if not math.isclose(cfg.period_s, model.sample_time_s, rel_tol=1e-9):
        f.error(None, "period_s", f"{cfg.period_s} s, but the model {cfg.model} is sampled at {model.sample_time_s} "
                "s (the predictor steps once per scan; identify the model at the scan period)")


def _policies(cfg: ServiceConfig, model: InnovationsModel, f: Findings) -> None:
    """The sections a policy checks itself: [limits] against the controller, [alarms] against the table."""
    for name, text in check_limits(cfg.limits, cfg.controller, list(model.output_names), list(model.input_names)):
        f.error("limits", name, text)
    for name, text in check_alarms_config(cfg.alarms):
        f.error("alarms", name, text)


def _outputs(cfg: ServiceConfig, model: InnovationsModel, f: Findings) -> None:
    """Setpoints within the limits and ranges; a range for every output, or a warning."""
    ctl, ranges = cfg.controller, measurement_ranges(cfg, model)
    for i, name in enumerate(model.output_names):
        lo = max(_limit(ctl.y_low, i, -math.inf), ranges[name][0])
        hi = min(_limit(ctl.y_high, i, math.inf), ranges[name][1])
        if name in cfg.setpoints and not lo <= cfg.setpoints[name] <= hi:
            f.error("setpoints", name, f"{cfg.setpoints[name]} outside [{lo}, {hi}] (controller y_low/y_high "
                    "and measurement_ranges)")
        if name not in cfg.setpoints and not lo <= model.y0[i] <= hi:
            f.error("setpoints", name, f"not set, and the default (the model's y0 {model.y0[i]:.6g}) is "
                    f"outside [{lo}, {hi}]")
        if name not in cfg.measurement_ranges:
            f.warn("measurement_ranges", name, f"none configured: the NAMUR NE 43 range {list(ranges[name])} mA "
                   "applies" if math.isfinite(ranges[name][0])
                   else "no range: a sample is not checked against a transmitter range")


def _inputs(cfg: ServiceConfig, model: InnovationsModel, f: Findings) -> None:
    """The operating point and the safe outputs within the input limits; a limit on every input, and limit
    ramps no faster than the rate limit, or a warning."""
    ctl = cfg.controller
    for i, name in enumerate(model.input_names):
        lo, hi = _limit(ctl.u_low, i, -math.inf), _limit(ctl.u_high, i, math.inf)
        if not lo <= model.u0[i] <= hi:
            f.error("controller", "u_low", f"the model's operating point {name} = {model.u0[i]:.6g} is outside "
                    f"[{lo}, {hi}]")
        if name in cfg.fallback.safe_outputs and not lo <= cfg.fallback.safe_outputs[name] <= hi:
            f.error("fallback", f"safe_outputs.{name}", f"{cfg.fallback.safe_outputs[name]} outside [{lo}, {hi}]")
        if math.isinf(lo) or math.isinf(hi):
            f.warn("controller", "u_low" if math.isinf(lo) else "u_high", f"no limit for {name!r}")
        ramp = cfg.limits.variables.get(name, VariableLimitsConfig()).ramp_per_scan
        du_max = _limit(ctl.du_max, i, math.inf)
        if ramp is not None and ramp > du_max:  # the run time caps it (service.scan.limits): say so
            f.warn("limits", f"variables.{name}.ramp_per_scan", f"{ramp:g} is above [controller] du_max {du_max:g} "
                   f"of {name!r}: its limits ramp at {du_max:g} per scan")


def _optimizer(cfg: ServiceConfig, model: InnovationsModel, f: Findings) -> None:
    """[optimizer]: its names are the model's, each ranked limit exists, a zone CV has no setpoint rank, the
    resting values lie within the input limits, and the MPC can track MV targets (WS on every MV)."""
    opt = cfg.optimizer
    if opt is None:
        return
    outputs, inputs = list(model.output_names), list(model.input_names)
    f.known("optimizer", "costs", opt.costs, outputs + inputs, "output or input")
    f.known("optimizer", "resting", opt.resting, inputs, "input")
    f.known("optimizer", "concern", opt.concern, outputs, "output")
    f.known("optimizer", "zone", opt.zone, outputs, "output")
    book = LimitBook(cfg.limits, cfg.controller, tuple(outputs), tuple(inputs))
    r = len(outputs)
    for key in opt.ranks:
        name, _, kind = key.rpartition(":")
        if name not in outputs:
            f.error("optimizer", f'ranks."{key}"', f"{name!r} is not an output of the model ({', '.join(outputs)})")
        elif kind == "setpoint" and name in opt.zone:
            f.error("optimizer", f'ranks."{key}"', f"{name} is a zone CV (optimizer.zone): it has no setpoint")
        elif kind != "setpoint" and not math.isfinite((book.low if kind == "low" else book.high)[outputs.index(name)]):
            f.error("optimizer", f'ranks."{key}"', f"{name} has no {kind} limit ([controller] y_{kind}, or "
                    f"[limits.variables.{name}] engineering bounds)")
    for name, value in opt.resting.items():
        j = r + inputs.index(name) if name in inputs else None
        if j is not None and not book.low[j] <= value <= book.high[j]:
            f.error("optimizer", f"resting.{name}", f"{value} outside the input limits [{book.low[j]:g}, "
                    f"{book.high[j]:g}]")
    for name in opt.zone:
        if name in outputs and not (math.isfinite(book.low[outputs.index(name)])
                                    or math.isfinite(book.high[outputs.index(name)])):
            f.warn("optimizer", "zone", f"{name} has no limit: as a zone CV it is free, the economics alone place it")
    ws = cfg.controller.ws
    if ws is None or any(w <= 0 for w in ws):
        f.error("controller", "ws", "the MPC tracks the optimizer's MV targets through WS: give every input a weight "
                "> 0 (e.g. a tenth of wu; docs/optimizer.md)")



def _readings(cfg: ServiceConfig, model: InnovationsModel, f: Findings) -> None:
    """[bad_data] names CVs, [readback] MVs of the model."""
    f.known("bad_data", "cvs", cfg.bad_data.cvs, list(model.output_names), "output")
    f.known("readback", "tolerance", cfg.readback.tolerance, list(model.input_names), "input")



# The checks, in two stages: the names and sizes first (the value checks index by them).
STRUCTURE_CHECKS = (_signals_and_sizes, _readings)
VALUE_CHECKS = (_policies, _outputs, _inputs, _optimizer)


def check_against_model(cfg: ServiceConfig, model: InnovationsModel) -> list[str]:
    """Cross-field checks of a configuration against its model. Raises ConfigError listing every
    error (each naming file, section and field); returns the warnings (things that work but that
    an engineer should have decided on purpose)."""
    f = Findings(cfg.source)
    for checks in (STRUCTURE_CHECKS, VALUE_CHECKS):
        for check in checks:
            check(cfg, model, f)
        f.raise_errors()
    return f.warnings
