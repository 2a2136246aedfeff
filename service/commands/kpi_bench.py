"""`apc bench kpi`: what the KPIs and the model-quality watch cost a scan (service.scan.kpi), measured inside
the service's own scan in lock-step with the shipped CSTH and SCP plants, setpoints moved now and then
(so the watch has blocks to judge). Prints figures; asserts nothing.

Per scan: the time in `Performance.scan` (its row, and on the scans that end a bucket or a block, the
bucket's summary and snapshot, the block's signatures and tests), by kind of scan and amortised; the
whole scan with [kpi] on against off; one status (`status.kpi`, all four windows).
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np

from apc_common import model as model_io
from plant_emulator.scenario import ScenarioPlant, parse_scenario
from service.commands.simulate.loop import sample_message
from service.config import ServiceConfig
from service.config.paths import shipped_model_path
from service.core.mpc import MpcConfig
from service.scan.supervisor import Supervisor


def _config(kind: str, kpi: bool) -> ServiceConfig:
    base = ServiceConfig.builtin_csth() if kind == "csth" else ServiceConfig(
        plant_id="scp", model=shipped_model_path("scp"), period_s=240.0, controller=MpcConfig.scp(), ftcs=None)
    return base.model_copy(update={"kpi": base.kpi.model_copy(update={"enabled": kpi})})


def _timed(obj: Any, name: str, into: list[float]) -> None:
    """Wrap obj.name so each call's duration (s) is appended to `into`."""
    inner = getattr(obj, name)

    def call(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            into.append(time.perf_counter() - t0)

    setattr(obj, name, call)


def _run(kind: str, scans: int, kpi: bool) -> dict[str, Any]:
    cfg = _config(kind, kpi)
    model = model_io.load(cfg.model)
    sup = Supervisor(cfg, model)
    times: dict[str, Any] = {"scan": [], "kpi": []}
    _timed(sup.kpi, "scan", times["kpi"])
    sp = ScenarioPlant(parse_scenario({"plant": {"kind": kind, "seed": 1,
                                                 "duration_s": (scans + 2) * cfg.period_s}}))
    rng = np.random.default_rng(0)
    s = sp.sample()
    for k in range(scans):
        if k % 150 == 75:  # an operator's setpoint move
            i = int(rng.integers(model.r))
            value = float(model.y0[i] + rng.choice([-0.1, 0.1]) * (1 if kind == "scp" else 3))
            sup.handle_op(json.dumps({"op": "set_setpoint", "signal": model.output_names[i], "value": value}).encode())
        t0 = time.perf_counter()
        out = sup.scan([sample_message(cfg.plant_id, s)])
        times["scan"].append(time.perf_counter() - t0)
        s = sp.apply(np.array([out.command[n] for n in model.input_names]))
    t0 = time.perf_counter()
    sup.status()
    times["status"] = time.perf_counter() - t0
    if kpi:
        times["bucket_scans"] = sup.kpi.recorder.bucket_scans
        times["block_scans"] = sup.kpi.watch.block if sup.kpi.watch is not None else 0
    return times


def bench_kpi(kind: str, scans: int) -> dict[str, float | str | int]:
    """The figures of one plant. A busy machine stops a scan now and then for milliseconds; the medians of
    each kind of scan (one that only writes its row, one that ends a bucket, one that ends a block) are not
    moved by that, and their amortised sum is what the KPIs cost a scan on average."""
    on, off = _run(kind, scans, True), _run(kind, scans, False)
    kpi = np.array(on["kpi"]) * 1e6
    rows = np.arange(1, scans + 1)  # the row count after each scan
    bucket, block = on["bucket_scans"], on["block_scans"] or scans + 1
    ends_block = rows % block == 0
    ends_bucket = (rows % bucket == 0) & ~ends_block
    plain = ~ends_block & ~ends_bucket
    row_us = float(np.median(kpi[plain])) if plain.any() else float(np.median(kpi[ends_bucket]))
    bucket_us = float(np.median(kpi[ends_bucket])) if ends_bucket.any() else row_us
    block_us = float(np.median(kpi[ends_block])) if ends_block.any() else row_us
    amortised = row_us + (bucket_us - row_us) / bucket + (block_us - row_us) / block if plain.any() else \
        bucket_us + (block_us - bucket_us) / block
    scan_on, scan_off = (np.percentile(np.array(t["scan"][100:]) * 1e3, 50) for t in (on, off))
    return {"name": kind, "scans": scans, "bucket_scans": bucket, "block_scans": on["block_scans"],
            "row_us": round(row_us, 1), "bucket_end_us": round(bucket_us, 1), "block_end_us": round(block_us, 1),
            "amortised_us": round(amortised, 1), "mean_us": round(float(kpi.mean()), 1),
            "status_ms": round(on["status"] * 1e3, 2), "scan_p50_ms_on": round(float(scan_on), 4),
            "scan_p50_ms_off": round(float(scan_off), 4)}


def run_kpi_bench(scans: int | None, as_json: bool) -> int:
    rows = [bench_kpi("csth", scans or 3600), bench_kpi("scp", min(scans or 1500, 1500))]
    if as_json:
        print(json.dumps({"kpi": rows}))
        return 0
    print(f"{'plant':6} {'scans':>6} {'bucket/block':>12} {'row µs':>7} {'bucket end µs':>14} {'block end µs':>13} "
          f"{'amortised µs':>13} {'mean µs':>8} {'status ms':>10} {'scan p50 ms on/off':>19}")
    for r in rows:
        print(f"{r['name']:6} {r['scans']:>6} {r['bucket_scans']:>5}/{r['block_scans']:<6} {r['row_us']:>7} "
              f"{r['bucket_end_us']:>14} {r['block_end_us']:>13} {r['amortised_us']:>13} {r['mean_us']:>8} "
              f"{r['status_ms']:>10} {r['scan_p50_ms_on']:>9}/{r['scan_p50_ms_off']}")
    print("µs in the KPIs and the model-quality watch (service.scan.kpi) per scan: the median of a scan that only "
          "writes its row, of one that ends a bucket (summary, snapshot), of one that ends a block (the watch's "
          "tests); amortised = row + the ends' extra shared over their scans; mean: every scan's, a busy "
          "machine's stalls included. status: status.kpi (all windows). scan p50: the whole scan, [kpi] on/off")
    return 0
