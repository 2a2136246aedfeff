"""Why the model-quality watch uses instrumental variables (docs/kpi.md): on the CSTH that matches its model,
least squares of the closed loop's innovations on the pairs' signatures reads the steam valve's gains far
off, because the controller moves the valve against the disturbances; an open-loop experiment on the same
plant, and the instrumental-variable estimate in closed loop, read them right.

    PYTHONPATH=.:tests python tests/model_quality_confounding.py [--seeds 2]

Open loop: GBN ±1.5 mA on both inputs, switch time 150 s (the shipped model's identification recipe),
6000 s. Closed loop: the built-in CSTH service for 1 h at its operating point (no disturbance step), FTCS
on, with and without an operator's setpoint moves (tests/model_quality_study.py's program). The same
signatures, blocks and pooled fit as the watch; least squares is the fit with the signatures as their own
instruments.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from kpi_helpers import csth_supervisor, run
from model_quality_study import requests
from scipy.signal import lfilter

from plant_emulator.scenario import ScenarioPlant, parse_scenario
from service.config.sections import ModelQualitySection
from service.core.estimator import Predictor
from service.core.identification.excitation import gbn
from service.core.monitoring.mismatch import block_sums, family_signatures, pooled_fit


def fit(watch, e: np.ndarray, psi: np.ndarray, z: np.ndarray) -> tuple[float, float]:
    """The steam valve's gain error (its input family) and sd, pooled over blocks of the watch's length."""
    model = watch.model
    sig = family_signatures(psi, watch.pairs, model.r, model.m)["input"]
    ins = family_signatures(z, watch.pairs, model.r, model.m)["input"]
    b = watch.block
    sums = [block_sums(e[k:k + b], sig[k:k + b], ins[k:k + b], watch.weight) for k in range(0, len(e) - b + 1, b)]
    f = pooled_fit(sums)
    return float(f.delta[1]), float(f.sd[1])


def open_loop(seed: int) -> tuple[float, float]:
    sup = csth_supervisor()
    watch, model = sup.kpi.watch, sup.model
    aug, _ = sup.core.watched()
    n = 6000
    sp = ScenarioPlant(parse_scenario({"plant": {"kind": "csth", "seed": seed, "duration_s": n}}))
    u = model.u0 + 1.5 * gbn(n, model.m, 150, np.random.default_rng(seed + 50))
    p = Predictor(aug)
    es = []
    s = sp.sample()
    for k in range(n):
        e, z = p.innovate(np.array([s.measured[y] for y in model.output_names]) - model.y0)
        es.append(e.copy())
        p.commit(z, u[k] - model.u0)
        if k < n - 1:
            s = sp.apply(u[k])
    psi = watch.signatures(u - model.u0)
    return fit(watch, np.array(es)[300:], psi[300:], psi[300:])


def closed_loop(seed: int, moves: bool) -> tuple[tuple[float, float], tuple[float, float]]:
    """(least squares, instrumental variables) on 1 h of the service's own record."""
    sup = csth_supervisor(model_quality=ModelQualitySection(block_scans=3400))  # its ring holds the whole hour
    model = sup.model
    program = requests("csth", model, 3600, seed) if moves else {}
    run(sup, {"kind": "csth", "seed": seed, "duration_s": 3700}, 3600, program)
    watch, rec = sup.kpi.watch, sup.kpi.recorder
    rows, lay = rec.last(3600), rec.row
    u = rows[:, lay["ut"]] - rows[0, lay["ut"]]
    psi = watch.signatures(u)
    v = (rows[:, lay["sp"]] - rows[0, lay["sp"]]) @ watch.inverse_gain.T
    z = watch.signatures(lfilter([1.0 - watch.lag], [1.0, -watch.lag], v, axis=0))
    e = rows[:, lay["e"]]
    watch.block = 358  # the watch's default block for the fit
    keep = slice(watch.settle, None)
    return fit(watch, e[keep], psi[keep], psi[keep]), fit(watch, e[keep], psi[keep], z[keep])


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=2)
    a = p.parse_args()
    out = []
    for seed in range(1, a.seeds + 1):
        row = {"seed": seed, "open_loop_ls": open_loop(seed)}
        row["closed_ls_no_moves"], row["closed_iv_no_moves"] = closed_loop(seed, False)
        row["closed_ls_moves"], row["closed_iv_moves"] = closed_loop(seed, True)
        out.append(row)
        print(json.dumps({k: (v if k == "seed" else [round(v[0], 3), round(v[1], 3)]) for k, v in row.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
