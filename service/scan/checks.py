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
from service.scan.limits import check_limits


def _names(kind: str, names: tuple[str, ...] | list[str]) -> str:
    return f"{len(names)} {kind}{'s' if len(names) != 1 else ''} ({', '.join(names)})"


def check_against_model(cfg: ServiceConfig, model: InnovationsModel) -> list[str]:
    """Cross-field checks of a configuration against its model. Raises ConfigError listing every
    error (each naming file, section and field); returns the warnings (things that work but that
    an engineer should have decided on purpose)."""
    src = cfg.source
    outputs, inputs = list(model.output_names), list(model.input_names)
    errors: list[str] = []
    warnings: list[str] = []

    def err(section: str | None, name: str, text: str) -> None:
        errors.append(f"{field_path(src, section, name)}: {text}")

    def known(section: str | None, name: str, keys: Any, signals: list[str], kind: str) -> None:
        for key in keys:
            if key not in signals:
                err(section, f"{name}.{key}" if name else key,
                    f"{key!r} is not {'an' if kind[0] in 'aeiou' else 'a'} {kind} of the model "
                    f"({', '.join(signals)})")

    known("setpoints", "", cfg.setpoints, outputs, "output")
    known("measurement_ranges", "", cfg.measurement_ranges, outputs, "output")
    known("fallback", "safe_outputs", cfg.fallback.safe_outputs, inputs, "input")
    ctl = cfg.controller
    sized = {"output": (outputs, ("we", "setpoint_filter", "y_low", "y_high")),
             "input": (inputs, ("wu", "ws", "u_low", "u_high", "du_max"))}
    for kind, (signals, fields) in sized.items():
        for name in fields:
            v = getattr(ctl, name)
            if v is not None and len(v) != len(signals):
                err("controller", name, f"{len(v)} entr{'y' if len(v) == 1 else 'ies'}, the model has "
                    f"{_names(kind, signals)}")
    if cfg.ftcs is not None:
        signals = {"sensor": outputs, "actuator": inputs, "disturbance": outputs}
        for field, keys in (("enabled", cfg.ftcs.enabled or []), ("compensation_bounds", cfg.ftcs.compensation_bounds)):
            for key in keys:
                loc = parse_location(key)
                if loc.signal not in signals[loc.type]:
                    err("ftcs", field, f"{key!r}: {loc.signal!r} is not a{'n' if loc.type == 'actuator' else ''} "
                        f"{'input' if loc.type == 'actuator' else 'output'} of the model "
                        f"({', '.join(signals[loc.type])})")
    if not math.isclose(cfg.period_s, model.sample_time_s, rel_tol=1e-9):
        err(None, "period_s", f"{cfg.period_s} s, but the model {cfg.model} is sampled at {model.sample_time_s} s "
            "(the predictor steps once per scan; identify the model at the scan period)")
    if errors:
        raise ConfigError("\n".join(errors))
    for name, text in check_limits(cfg.limits, ctl, outputs, inputs):  # the sizes fit the model now
        err("limits", name, text)
    for name, text in check_alarms_config(cfg.alarms):
        err("alarms", name, text)

    def limit(values: list[float | None] | None, i: int, missing: float) -> float:
        return missing if values is None or values[i] is None else float(values[i])

    ranges = measurement_ranges(cfg, model)
    for i, name in enumerate(outputs):
        lo = max(limit(ctl.y_low, i, -math.inf), ranges[name][0])
        hi = min(limit(ctl.y_high, i, math.inf), ranges[name][1])
        if name in cfg.setpoints and not lo <= cfg.setpoints[name] <= hi:
            err("setpoints", name, f"{cfg.setpoints[name]} outside [{lo}, {hi}] (controller y_low/y_high "
                "and measurement_ranges)")
        if name not in cfg.setpoints and not lo <= model.y0[i] <= hi:
            err("setpoints", name, f"not set, and the default (the model's y0 {model.y0[i]:.6g}) is "
                f"outside [{lo}, {hi}]")
        if name not in cfg.measurement_ranges:
            applies = (f"none configured: the NAMUR NE 43 range {list(ranges[name])} mA applies"
                       if math.isfinite(ranges[name][0])
                       else "no range: a sample is not checked against a transmitter range")
            warnings.append(f"{field_path(src, 'measurement_ranges', name)}: {applies}")
    for i, name in enumerate(inputs):
        lo, hi = limit(ctl.u_low, i, -math.inf), limit(ctl.u_high, i, math.inf)
        if not lo <= model.u0[i] <= hi:
            err("controller", "u_low", f"the model's operating point {name} = {model.u0[i]:.6g} is outside "
                f"[{lo}, {hi}]")
        if name in cfg.fallback.safe_outputs and not lo <= cfg.fallback.safe_outputs[name] <= hi:
            err("fallback", f"safe_outputs.{name}", f"{cfg.fallback.safe_outputs[name]} outside [{lo}, {hi}]")
        if math.isinf(lo) or math.isinf(hi):
            warnings.append(f"{field_path(src, 'controller', 'u_low' if math.isinf(lo) else 'u_high')}: "
                            f"no limit for {name!r}")
        ramp, du_max = cfg.limits.variables.get(name, VariableLimitsConfig()).ramp_per_scan, limit(ctl.du_max, i,
                                                                                                    math.inf)
        if ramp is not None and ramp > du_max:  # the run time caps it (service.scan.limits): say so
            warnings.append(f"{field_path(src, 'limits', f'variables.{name}.ramp_per_scan')}: {ramp:g} is above "
                            f"[controller] du_max {du_max:g} of {name!r}: its limits ramp at {du_max:g} per scan")
    if errors:
        raise ConfigError("\n".join(errors))
    return warnings

