"""`python -m plant_emulator.csth calibrate|bench`: the calibration figures of docs/csth-emulator.md, and the speed."""

from __future__ import annotations

import argparse
import time

import numpy as np

from plant_emulator.csth.calibration import calibration_figures, held_input_run
from plant_emulator.csth.config import SEED_CONSTANTS, CsthConfig
from plant_emulator.csth.equilibrium import equilibrium
from plant_emulator.csth.plant import CsthPlant
from plant_emulator.csth.tables import VOLUME_TO_CM


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m plant_emulator.csth", description="The CSTH emulator's calibration figures and speed."
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("calibrate", help="disturbance scale → level/temperature excursions; step checks")
    c.add_argument("--scales", type=float, nargs="*", default=[0.09, 0.15, 0.2, 0.25, 0.3])
    c.add_argument("--seeds", type=int, default=8)
    c.add_argument("--samples", type=int, default=2000)
    b = sub.add_parser("bench", help="CPU time per 1 s sample (step + measure), best of --repeats runs")
    b.add_argument("--samples", type=int, default=3000)
    b.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)

    if a.cmd == "bench":
        # CPU time, best of several runs: what the plant costs, not what other processes take.
        for cfg in (CsthConfig(), CsthConfig(preset="published", noise="generated")):
            best = float("inf")
            for _ in range(a.repeats):
                p = CsthPlant(cfg)
                u0, d0 = p.spec.nominal_inputs, np.zeros(1)
                t0 = time.process_time()
                for _ in range(a.samples):
                    p.step(u0, d0)
                    p.measure()
                best = min(best, (time.process_time() - t0) / a.samples)
            print(f"{cfg.preset:9s} substeps {cfg.substeps}: {best * 1e6:.1f} µs CPU per sample (step + measure)")
        return

    eq = equilibrium(SEED_CONSTANTS)
    print(f"seed equilibrium: steam {eq.steam_valve_ma:.3f} mA, T {eq.temperature_c:.3f} °C "
          f"({eq.temperature_ma:.3f} mA), level {VOLUME_TO_CM(eq.volume_m3):.2f} cm, "
          f"CW valve {eq.cw_valve_ma:.3f} mA, CW meter {eq.cw_setpoint_ma:.3f} mA, "
          f"HW valve {eq.hw_valve_ma:.3f} mA, throughput {eq.f_out_m3_s * 1e3:.4f} L/s")
    print(f"MPC inputs held, {a.seeds} seeds × {a.samples} s, means:")
    for s in a.scales:
        f = calibration_figures(s, range(a.seeds), a.samples)
        print(f"  scale {s:.3f}: max|Δlevel| {f['max_abs_level_cm']:.2f} cm "
              f"[{f['level_min_cm']:+.2f}, {f['level_max_cm']:+.2f}], "
              f"max|ΔT| {f['max_abs_temperature_c']:.2f} °C "
              f"[{f['temperature_min_c']:+.2f}, {f['temperature_max_c']:+.2f}], "
              f"std {f['level_std_cm']:.2f} cm / {f['temperature_std_c']:.2f} °C, "
              f"HW flow std {f['hw_flow_std_ma']:.3f} mA")
    for step in (SEED_CONSTANTS.regulatory_step_ma, 3.0):
        for noise in ("off", "generated"):
            r = held_input_run(CsthConfig(noise=noise, seed=1), 2500, step, 500)
            cw = r["cw_valve"][500:]
            print(f"  hot-water step {step:+.1f} mA at 500 (noise {noise}): CW valve command "
                  f"{cw[:, 0].min():.2f}–{cw[:, 0].max():.2f} mA, level max {r['level_cm'].max():+.2f} cm, "
                  f"final {r['level_cm'][-200:].mean():+.2f} cm, "
                  f"ΔT final {r['temperature_c'][-200:].mean():+.2f} °C")


if __name__ == "__main__":
    main()
