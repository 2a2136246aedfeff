"""`apc serve --check`: build everything `apc serve` builds, open nothing, report.

The model is loaded, the configuration checked against it (`config.check_against_model`), the
supervisor built (controller with its QP, FTCS with its signatures and bounds) and one scan solved
at the operating point, and the retained state in the state directory restored into it — but
no Zenoh session is opened, no directory created and nothing written. Prints the configuration
(JSON), then the warnings, then what is in force on start: the configuration's values or the
retained ones (on a restart retained setpoints, mode, manual outputs, FTCS switch and
compensation, limits, CVs and MVs out win over the file; docs/your-plant.md, "Config and retained state").

The same checks guard a start: every controller `apc serve` builds is built by `would_start`, and a
fleet's `reload` runs it before it stops the running controller (and again after: the stopped one
has retained its last state).
"""

from __future__ import annotations

import json
import sys
from typing import Any

from service.config import ConfigError, ServiceConfig
from service.runtime.host import would_start
from service.scan.limits import LimitBook
from service.scan.supervisor import Supervisor


def in_force(sup: Supervisor, cfg: ServiceConfig, retained: dict[str, Any] | None) -> list[str]:
    """Lines saying, per retained item, which value a start uses and where it comes from."""
    configured = {n: cfg.setpoints.get(n, float(y0)) for n, y0 in zip(sup.outputs, sup.model.y0, strict=True)}
    if retained is None:
        return [f"setpoints {configured} (config; none retained)",
                f"ftcs {'on' if sup.core.ftcs_enabled else 'off'} (config), mode auto after the first good samples"]
    status = sup.status()
    lines = []
    for name, value in status["setpoints"].items():
        lines.append(f"setpoint {name} = {value:.6g} (retained; the config says {configured[name]:.6g})"
                     if value != configured[name] else f"setpoint {name} = {value:.6g} (retained = config)")
    lines.append(f"ftcs {'on' if status['ftcs'] else 'off'} (retained)")
    lines.append(f"mode {status['mode']} (retained {retained.get('mode')!r}: auto resumes through fallback)")
    comp = {k: v for k, v in status["compensation"].items() if v}
    lines.append(f"compensation in force {comp} (retained)" if comp else "no compensation in force")
    out = [f"CV {n}" for n, on in status["cv_enabled"].items() if not on]
    out += [f"MV {n}" for n, on in status["mv_in_service"].items() if not on]
    lines.append(f"out of the controller: {', '.join(out)} (retained)" if out else
                 "every CV in the controller, every MV in service")
    configured_limits = LimitBook(cfg.limits, cfg.controller, sup.outputs, sup.inputs).status()
    for name, limits in status["limits"].items():
        if limits != configured_limits[name]:
            lines.append(f"limits {name} [{limits['low']:.6g}, {limits['high']:.6g}] ramping to "
                         f"[{limits['target_low']:.6g}, {limits['target_high']:.6g}] (retained)")
    return lines


def check_service(cfg: ServiceConfig) -> int:
    """Build and report; 0 when serve would start, 2 with the error on stderr otherwise."""
    try:
        model, sup, retained, path = would_start(cfg)
    except (ConfigError, ValueError) as err:
        print(f"apc serve --check: {err}", file=sys.stderr)
        return 2
    shown = json.loads(cfg.model_dump_json(exclude={"zenoh"})) | {"zenoh": cfg.zenoh.effective()}
    print(json.dumps(shown, indent=1))
    for warning in sup.config_warnings:
        print(f"warning: {warning}")
    print(f"retained state: {path} ({'compatible, restored' if retained is not None else 'none: a fresh start'})")
    for line in in_force(sup, cfg, retained):
        print(f"in force: {line}")
    print(f"model {cfg.model}: {model.r} outputs ({', '.join(model.output_names)}), {model.m} inputs "
          f"({', '.join(model.input_names)}), n = {model.n}, sampled at {model.sample_time_s} s; check OK")
    return 0
