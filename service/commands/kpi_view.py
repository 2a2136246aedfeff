"""`apc ctl kpi [--window 1h|8h|24h|since_start] [--json]`: the KPIs of a running service, from its status
(`status.kpi`, docs/kpi.md). Formatting only: it reads the status JSON and loads no numerics (a console
call starts in a fraction of a second)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from service.commands.ctl import EXIT_APPLIED, EXIT_REJECTED
from service.commands.ctl_view import num, table

WINDOW_CHOICES = ("1h", "8h", "24h", "since_start")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--window", choices=WINDOW_CHOICES, default="1h", help="the rolling window (default 1h)")


def _pct(x: Any) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def format_kpi(kpi: dict[str, Any], window: str) -> str:
    """One window's figures, the model-quality watch and the objective, as an operator reads them."""
    w = kpi["windows"][window]
    ops = w["interventions"]
    lines = [f"window {window} ({num(w['seconds'])} s of scans)   service factor {_pct(w['service_factor'])}   "
             f"fallback {_pct(w['fallback_fraction'])}",
             f"interventions {num(w['interventions_per_hour'])} /h (" + ", ".join(f"{k} {v}" for k, v in ops.items())
             + f")   fallbacks {w['fallbacks']}   solver fallbacks {w['solver_fallbacks']}   overruns {w['overruns']}",
             f"innovation energy {num(w['innovation_energy'])} (χ² threshold {num(w['energy_threshold'])}, ratio "
             f"{num(w['energy_ratio'])})", ""]
    lines += table(["output (CV)", "at low", "at high", "entries", "innov std", "model std", "ratio", "Harris"],
                    [[n, _pct(c["at_low"]), _pct(c["at_high"]), f"{c['low_entries']}/{c['high_entries']}",
                      c["innovation_std"], c["model_std"], c["innovation_ratio"], c["harris"]]
                     for n, c in w["cv"].items()])
    lines += ["", *table(["input (MV)", "utilisation", "in service", "at low", "at high", "entries"],
                          [[n, _pct(v["utilisation"]), _pct(v["in_service"]), _pct(v["at_low"]), _pct(v["at_high"]),
                            f"{v['low_entries']}/{v['high_entries']}"] for n, v in w["mv"].items()])]
    mq = kpi.get("model_quality")
    if mq is not None:
        lines += ["", _model_quality_line(mq)]
        if mq["pairs"]:
            rows = [[f"{p['output']} <- {p['input']}", _pct(p["gain_error"]), _pct(p["sd"]),
                     "yes" if p["degraded"] else ""] for p in mq["pairs"]]
            rows += [[f"input {g['name']} (all its pairs)", _pct(g["gain_error"]), _pct(g["sd"]),
                      "yes" if g["degraded"] else ""] for g in mq["inputs"]]
            rows += [[f"output {g['name']} (all its pairs)", _pct(g["gain_error"]), _pct(g["sd"]),
                      "yes" if g["degraded"] else ""] for g in mq["outputs"]]
            lines += table(["gain error of", "estimate", "± sd", "degraded"], rows)
            white = mq["whiteness_p"].items()
            lines.append("whiteness (Ljung–Box p): " + ", ".join(f"{n} {num(p)}" for n, p in white))
    objective = kpi.get("objective")
    if objective is not None:
        lines += ["", f"objective: now {num(objective['now'])}, at target {num(objective['at_target'])} "
                      f"(gap {num(objective['gap'])})"]
    return "\n".join(lines)


def _model_quality_line(mq: dict[str, Any]) -> str:
    where = "" if mq["evaluated_scan"] is None else f", evaluated at scan {mq['evaluated_scan']}"
    named = f": re-identify {', '.join(mq['alarmed'])}" if mq["alarmed"] else ""
    # The rule, once the watch has its confidence (before: no z yet, the tolerance alone).
    rule = f"|gain error| > {_pct(mq['tolerance'])}" if mq["confidence_z"] is None else \
        f"|gain error| − {mq['confidence_z']:.2f} sd > {_pct(mq['tolerance'])}"
    return (f"model quality: {mq['state']}{named} ({mq['samples']} samples in {mq['blocks']} blocks of "
            f"{mq['block_scans']}, {mq['excluded']} left out{where}; degraded: {rule})")


def show(status: dict[str, Any], window: str, as_json: bool) -> int:
    """Print the KPIs of a status reply; exit 1 when the service reports none."""
    kpi = status.get("kpi")
    if not kpi:
        print("apc ctl: this service reports no KPIs (its status has no `kpi`: an older service, or "
              "[kpi] enabled = false)", file=sys.stderr)
        return EXIT_REJECTED
    if as_json:  # the window asked for as `figures`, with everything else the status has about the KPIs
        rest = {k: v for k, v in kpi.items() if k != "windows"}
        print(json.dumps({"window": window, "figures": kpi["windows"][window], **rest}))
    else:
        print(f"plant {num(status.get('plant_id'))}   mode {num(status.get('mode'))}\n" + format_kpi(kpi, window))
    return EXIT_APPLIED
