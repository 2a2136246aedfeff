"""Can any noise split give the paper's SCP closed-loop input standard deviations? (issue 20)

SCP.md fixes two calibration figures of the unpublished Part I noise: the open-loop output stds
0.029, 0.042, 0.028 and the closed-loop input stds of CMPC on case 1, 0.0058, 0.026, 0.012. The
emulator meets the first by construction (docs/emulator.md); this study asks what the second
allows. In the linear regime (no constraint active) each input's closed-loop variance is a sum
over independent noise sources of (the source's variance) × (a sensitivity), and so is each
output's open-loop variance. The study measures those sensitivities, per unit variance, for
every source one could add to the plant:

- `v<i>`: white measurement noise on output i;
- `d1`, `d2`: the problem's unmeasured disturbances, first-order AR (Ornstein–Uhlenbeck) with
  time constant `--tau` (the emulator's are 40 min);
- `o<i>`: a first-order AR disturbance added to output i (time constant `--tau`);
- `w<j>`: a first-order AR load disturbance on input j (the plant receives u + w; time constant
  `--tau`).

Each source runs alone at std `--scale` (small, so that no rate or input limit is reached) in a
lock-step closed loop with the shipped CMPC (SCP.md's tuning, models/scp.json) on the SCP's FOPDT
matrix (plant_emulator/scp.py), `--seeds` seeds of `--samples` samples, through the
user-plant protocol (plant_emulator/user_plant.py); the open-loop output variance from the same
source with the inputs at 0. It prints the table and the largest var(u3)/var(u1) of any source:
the paper's figures need (0.012/0.0058)² = 4.3, so if every source's ratio is below 1, no
non-negative mix of them comes near, and the closed-loop input stds cannot be matched by a split
into independent sources of these kinds with this controller (noise correlated between outputs adds
cross terms this sum does not cover).

    PYTHONPATH=.:tests python tests/scp_noise_study.py [--tau 40] [--scale 0.01] [--seeds 3] [--samples 6000]
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

import numpy as np

from apc_common import model as model_io
from plant_emulator import scp
from plant_emulator.scenario import parse_scenario
from service.commands import simulate as sim
from service.core.ftcs import FtcsConfig
from service.core.mpc import MpcConfig

ROOT = Path(__file__).resolve().parent.parent
PAPER_INPUT_STD = np.array([0.0058, 0.026, 0.012])
SOURCES = ("v1", "v2", "v3", "d1", "d2", "o1", "o2", "o3", "w1", "w2", "w3")
# Set by main() before any plant is built (the user-plant protocol constructs plants from a seed only).
SETTINGS = {"tau": 40.0, "scale": 0.01, "open_loop": False}


class OneSource:
    """The SCP (case 1 gains, 4 min) driven by one noise source, named by the subclass's `source`."""

    source = ""
    input_names = scp.INPUT_NAMES
    output_names = scp.OUTPUT_NAMES
    sample_time_s = 240.0
    nominal_inputs = (0.0, 0.0, 0.0)

    def __init__(self, seed: int) -> None:
        t = self.sample_time_s / 60.0
        self._bank = scp.FopdtBank(scp.discretise_fopdt(scp.true_gain(1), scp.DEAD_TIME_MIN,
                                                        scp.TIME_CONSTANT_MIN, t))
        self._rng = np.random.default_rng(seed)
        self._phi = np.exp(-t / SETTINGS["tau"])
        kind, index = self.source[0], int(self.source[1]) - 1
        self._kind = kind
        self._gain = np.zeros({"v": 3, "d": 2, "o": 3, "w": 3}[kind])
        self._gain[index] = SETTINGS["scale"]
        self._ar = np.zeros_like(self._gain)

    def step(self, u: np.ndarray) -> np.ndarray:
        if SETTINGS["open_loop"]:
            u = np.zeros(3)
        w = self._ar if self._kind == "w" else np.zeros(3)
        d = self._ar if self._kind == "d" else np.zeros(2)
        self._bank.step(np.concatenate([u + w, d]))
        drive = np.sqrt(1 - self._phi**2) * self._gain
        self._ar = self._phi * self._ar + drive * self._rng.standard_normal(len(self._gain))
        y = self._bank.output()
        if self._kind == "v":
            y = y + self._gain * self._rng.standard_normal(3)
        if self._kind == "o":
            y = y + self._ar
        return y


for _name in SOURCES:
    globals()[_name.upper()] = type(_name.upper(), (OneSource,), {"source": _name})


def sensitivities(source: str, seeds: int, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop input variance and open-loop output variance per unit source variance."""
    model = model_io.load(ROOT / "models" / "scp.json")
    # The plant loader imports this module by name (a second instance when run as a script): the
    # settings go to the instance whose classes the loop builds.
    settings = importlib.import_module("scp_noise_study").SETTINGS
    settings.update(tau=SETTINGS["tau"], scale=SETTINGS["scale"])
    ref = f"scp_noise_study:{source.upper()}"
    u_var, y_var = [], []
    for seed in range(1, seeds + 1):
        scenario = parse_scenario({"plant": {"kind": "python", "class": ref, "seed": seed,
                                             "duration_s": 240.0 * samples}})
        for open_loop in (False, True):
            settings["open_loop"] = open_loop
            setup = sim.Setup(scenario, model, MpcConfig.scp(), FtcsConfig.scp(), seed)
            run = sim.simulate(setup, False, seed)
            (y_var if open_loop else u_var).append((run.y_true if open_loop else run.u)[200:].var(axis=0))
    settings["open_loop"] = False
    scale2 = SETTINGS["scale"] ** 2
    return np.mean(u_var, axis=0) / scale2, np.mean(y_var, axis=0) / scale2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tau", type=float, default=40.0, help="AR time constant of d, o and w sources (min)")
    ap.add_argument("--scale", type=float, default=0.01, help="each source's std (small: linear regime)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--samples", type=int, default=6000)
    args = ap.parse_args(argv)
    SETTINGS.update(tau=args.tau, scale=args.scale)
    print(f"SCP case 1, CMPC, τ = {args.tau:g} min, source std {args.scale:g}, {args.seeds} seeds × "
          f"{args.samples} samples; per unit source variance", flush=True)
    print("| source | var u1 | var u2 | var u3 | var(u3)/var(u1) | var(u2)/var(u1) | open-loop var y1, y2, y3 |")
    print("|---|---|---|---|---|---|---|")
    worst = 0.0
    for source in SOURCES:
        u, y = sensitivities(source, args.seeds, args.samples)
        # A source the controller does not act on (noise on y3, which CMPC only constrains) has no ratio.
        acts = u[0] > 1e-6
        worst = max(worst, u[2] / u[0]) if acts else worst
        ratios = f"{u[2] / u[0]:.3f} | {u[1] / u[0]:.2f}" if acts else "– | –"
        print(f"| {source} | {u[0]:.4f} | {u[1]:.4f} | {u[2]:.4f} | {ratios} | "
              + ", ".join(f"{v:.3f}" for v in y) + " |", flush=True)
    need = (PAPER_INPUT_STD[2] / PAPER_INPUT_STD[0]) ** 2
    print(f"\nlargest var(u3)/var(u1) of any source: {worst:.3f}; the paper's stds need {need:.2f} "
          f"(within 25 % each: at least {(0.75 * PAPER_INPUT_STD[2] / (1.25 * PAPER_INPUT_STD[0])) ** 2:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
