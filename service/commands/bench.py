"""`apc bench core`: per-scan compute time of the core (estimator + MPC), and how exact its move is.
`apc bench fleet --controllers N`: N CSTH controllers in one process against N emulated plants
through one Zenoh router, at the real period (docs/fleet.md).

Two synthetic problem sizes: CSTH-like (2×2, n 10, p 150, q 10) and
SCP-like (3×3, n 12, p 40, q 10, output limits). The CSTH-like limits are tightened here
(inputs ±1, rates 0.15 per scan, y1 ≤ 0.4) so that, as in the SCP-like case, limits are active
in a good share of the scans. Each scan gets a new noisy measurement (model plus innovations
noise) and, every 100 scans, a new setpoint, so the QP's vectors change every scan and its
active set now and then.

Beside the product's solve, every scan's QP is solved again independently (DAQP cold, on the
unscaled problem) as the exact reference for `max_move_error` and `frac_within_1e-4`.
Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import time

import daqp
import numpy as np

from apc_common.model import InnovationsModel
from service.commands.fleet_bench import run_fleet_bench
from service.commands.site_bench import run_site_bench
from service.core.controller import ControlCore
from service.core.mpc import Mpc, MpcConfig, MpcStatus
from service.core.optimizer import OptimizerConfig
from service.core.qpsolvers import PRIMAL_TOL, SOLVERS
from service.core.synthetic import csth_like, scp_like


def _csth_bench() -> tuple[InnovationsModel, MpcConfig]:
    model, cfg = csth_like(0)
    return model, cfg.model_copy(update=dict(u_low=[-1.0, -1.0], u_high=[1.0, 1.0], du_max=[0.15, 0.15],
                                             y_high=[0.4, None]))


SIZES = {"csth": _csth_bench, "scp": lambda: scp_like(0)}
# The steady-state layer on each size (docs/optimizer.md): a cost on the last input, the last CV a zone CV (the
# CSTH-like's without limits: free); with the random setpoints the ranked path (a setpoint or limit given up)
# runs in a share of the scans too.
OPTIMIZERS = {"csth": OptimizerConfig(costs={"u2": 1.0}, zone=["y2"], deadband=0.01),
              "scp": OptimizerConfig(costs={"u3": 1.0}, zone=["y3"], deadband=0.01)}
SETPOINT_SPAN = {"csth": 0.3, "scp": 0.65}  # setpoints uniform in ±span: limits active about a third of scans


def exact_move(mpc: Mpc) -> tuple[np.ndarray, bool, float]:
    """The first move of the last solved QP, solved again by DAQP from scratch; whether a limit is active; and
    the seconds of that bare solve (`daqp.solve` on the QP as it stands: the yardstick of the core's scan)."""
    qp = mpc.last_qp()
    n = qp.h.shape[0]
    upper, lower = np.concatenate([qp.x_high, qp.a_high]), np.concatenate([qp.x_low, qp.a_low])
    t0 = time.perf_counter()
    x, _, flag, info = daqp.solve(qp.h, qp.f, qp.a, upper, lower, eps_prox=0.0, primal_tol=PRIMAL_TOL)
    bare_s = time.perf_counter() - t0
    if flag not in (1, 2):
        raise RuntimeError(f"the reference solve failed (DAQP exit flag {flag})")
    lam = np.asarray(info["lam"])
    active = bool(np.any(np.abs(lam[: mpc.q * mpc.m]) > 1e-9) or np.any(np.abs(lam[n:]) > 1e-9))
    return np.asarray(x)[: mpc.m], active, bare_s


def bench_optimizer(name: str, scans: int = 3000, seed: int = 0) -> dict[str, float]:
    """The steady-state layer's own time per scan (its step: the lexicographic solve, the deadband, the relaxation
    events) in the same closed loop as `bench_size`, with WS on every input; and how often it relaxed."""
    model, cfg = SIZES[name]()
    core = ControlCore(model, cfg.model_copy(update=dict(ws=[0.1] * model.m)), optimizer=OPTIMIZERS[name])
    rng = np.random.default_rng(seed)
    x, r = np.zeros(model.n), np.zeros(model.r)
    step_s, ranked = np.empty(scans), 0
    for k in range(scans):
        if k % 100 == 0:
            r = rng.uniform(-SETPOINT_SPAN[name], SETPOINT_SPAN[name], size=model.r)
        e = rng.normal(scale=0.05, size=model.r)
        res = core.scan(model.c @ x + e, r, float(k))
        step_s[k] = core.last_optimizer_s
        ranked += core.economics.last.qps > 1
        x = model.phi @ x + model.gamma @ res.u + model.k @ e
    p50, p99 = np.percentile(step_s[100:], [50, 99]) * 1e3
    return {"optimizer_p50_ms": round(float(p50), 4), "optimizer_p99_ms": round(float(p99), 4),
            "optimizer_ranked_fraction": round(ranked / scans, 3)}


def bench_size(name: str, scans: int = 3000, seed: int = 0, solver: str = "daqp") -> dict[str, float | str | int]:
    model, cfg = SIZES[name]()
    core = ControlCore(model, cfg.model_copy(update=dict(solver=solver)))
    rng = np.random.default_rng(seed)
    x = np.zeros(model.n)
    r = np.zeros(model.r)
    span = SETPOINT_SPAN[name]
    scan_s, solve_s, bare_s = np.empty(scans), np.empty(scans), np.empty(scans)
    errors, iterations = np.empty(scans), np.empty(scans, dtype=int)
    fallbacks = active = 0
    for k in range(scans):
        if k % 100 == 0:
            r = rng.uniform(-span, span, size=model.r)
        e = rng.normal(scale=0.05, size=model.r)
        y = model.c @ x + e
        u_prev = core.u_prev.copy()
        t0 = time.perf_counter()
        res = core.scan(y, r, float(k))
        scan_s[k] = time.perf_counter() - t0
        solve_s[k] = core.mpc.last_solve_s
        fallbacks += res.mpc.status is MpcStatus.FALLBACK
        iterations[k] = res.mpc.iterations
        u_exact, is_active, bare_s[k] = exact_move(core.mpc)
        lo, hi = core.mpc.move_box(u_prev)
        errors[k] = float(np.max(np.abs((res.u - model.u0) - np.clip(u_exact, lo, hi))))
        active += is_active
        x = model.phi @ x + model.gamma @ res.u + model.k @ e
    warm = slice(100, None)  # first scans include the cold start of the solver
    p50, p99 = np.percentile(scan_s[warm], [50, 99]) * 1e3
    solve_p50 = float(np.percentile(solve_s[warm], 50) * 1e3)
    bare_p50 = float(np.percentile(bare_s[warm], 50) * 1e3)
    return {"name": name, "solver": solver, "scans": scans, "scan_p50_ms": round(float(p50), 4),
            "scan_p99_ms": round(float(p99), 4), "solve_p50_ms": round(solve_p50, 4),
            "ratio": round(float(p50) / solve_p50, 3), "bare_daqp_p50_ms": round(bare_p50, 4),
            "scan_vs_bare_daqp": round(float(p50) / bare_p50, 3), "max_move_error": float(f"{errors.max():.3g}"),
            "frac_within_1e-4": round(float(np.mean(errors <= 1e-4)), 4), "fallbacks": int(fallbacks),
            "iterations_p99": int(np.percentile(iterations, 99)), "active_fraction": round(active / scans, 3),
            **bench_optimizer(name, scans, seed)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=["core", "fleet", "bridge", "site", "kpi"], help="what to benchmark: 'core' = "
                        "estimator + MPC scan; 'fleet' = N controllers against N plants through one router, in real "
                        "time; 'bridge' = the OPC UA gateway's added latency each way (= apc bridge bench; needs "
                        "[opcua]); 'site' = the site drill: hosts killed and the network split (docs/deploy.md); "
                        "'kpi' = the KPIs and the model-quality watch per scan (docs/kpi.md)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--scans", type=int, default=None, help="core: scans per size (default 3000; at least "
                        "2000); fleet: scans per controller (default 60)")
    parser.add_argument("--solver", choices=list(SOLVERS), default="daqp",
                        help="the QP solver to measure (default daqp, the product's default)")
    parser.add_argument("--controllers", type=int, default=10, help="fleet: controllers and plants (default 10)")
    parser.add_argument("--workers", type=int, default=2, help="fleet: the scheduler's scan workers (default 2)")
    parser.add_argument("--router-port", type=int, default=0, help="fleet: the loopback port of its router "
                        "(default: a free one)")
    parser.add_argument("--tags", type=int, default=100, help="bridge: outputs and inputs each (default 100)")
    parser.add_argument("--samples", type=int, default=60, help="bridge: 1 s samples to measure (default 60)")
    parser.add_argument("--hosts", type=int, default=2, help="site: hosts, each a router and a fleet (default 2)")
    parser.add_argument("--kills", type=int, default=5, help="site: kill -9 of a host's fleet and router (default 5)")
    parser.add_argument("--splits", type=int, default=3, help="site: network splits, healed (default 3; "
                        "network namespaces only)")
    parser.add_argument("--lease-s", type=float, default=None, help="site: the Zenoh link lease of every session "
                        "(what tells a lost link; Zenoh's default 10 s)")
    parser.add_argument("--loopback", action="store_true", help="site: all hosts on loopback (no splits) even "
                        "where network namespaces are allowed")


def run(args: argparse.Namespace) -> int:
    if args.what == "fleet":
        return run_fleet_bench(args)
    if args.what == "site":
        return run_site_bench(args)
    if args.what == "kpi":
        from service.commands.kpi_bench import run_kpi_bench

        return run_kpi_bench(args.scans, args.json)
    if args.what == "bridge":
        from service.commands.opcua_bench import run_bench  # the optional [opcua] extra, only here

        return run_bench(args.tags, args.samples, args.json)
    sizes = [bench_size(name, max(args.scans or 3000, 2000), solver=args.solver) for name in SIZES]
    if args.json:
        print(json.dumps({"sizes": sizes}))
        return 0
    print(f"{'size':6} {'solver':6} {'scans':>6} {'scan p50 ms':>12} {'scan p99 ms':>12} {'solve p50 ms':>13} "
          f"{'ratio':>6} {'daqp p50 ms':>12} {'vs daqp':>8} {'max |Δu|':>9} {'≤1e-4':>7} {'fallbacks':>9} "
          f"{'iter p99':>8} {'active':>7} {'opt p50 ms':>10} {'opt p99 ms':>10} {'ranked':>6}")
    for s in sizes:
        print(f"{s['name']:6} {s['solver']:6} {s['scans']:>6} {s['scan_p50_ms']:>12.4f} {s['scan_p99_ms']:>12.4f} "
              f"{s['solve_p50_ms']:>13.4f} {s['ratio']:>6.3f} {s['bare_daqp_p50_ms']:>12.4f} "
              f"{s['scan_vs_bare_daqp']:>8.3f} {s['max_move_error']:>9.2g} {s['frac_within_1e-4']:>7.4f} "
              f"{s['fallbacks']:>9} {s['iterations_p99']:>8} {s['active_fraction']:>7.3f} "
              f"{s['optimizer_p50_ms']:>10.4f} {s['optimizer_p99_ms']:>10.4f} {s['optimizer_ranked_fraction']:>6.3f}")
    print("ratio = scan p50 / the product's warm solve p50; vs daqp = scan p50 / a bare daqp.solve of the same QP "
          "(cold, from Python) timed in the same loop; max |Δu| and ≤1e-4 against that solve; active = share of "
          "scans with a limit active; opt = the steady-state layer's step in the same loop (ranked: share of scans "
          "that gave a constraint up)")
    return 0
