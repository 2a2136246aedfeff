"""`apc identify`: experiment or data file → identified model file with provenance.

Progress goes to stderr; `--regenerate-shipped` remakes the shipped models from their recipes
(models/README.md says how each was made).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from apc_common import model as model_io
from apc_common.model import InnovationsModel, ModelFileError
from plant_emulator.plants import build_plant
from service.commands.experiment import run_experiment
from service.commands.viewer import rerun_command
from service.config.paths import models_dir
from service.core.identification import data as data_io
from service.core.identification import gobf, subspace
from service.core.identification.excitation import ExcitationSpec, design
from service.core.identification.validation import Validation, dc_gain, summary, validate, validation_curves
from service.core.identification.verdict import verdict


def _log(msg: str) -> None:
    print(f"identify: {msg}", file=sys.stderr, flush=True)


class MethodSpec(BaseModel):
    """Method settings. Poles: one list for every input (or one list per input); a complex
    pole stands for its conjugate pair."""

    model_config = ConfigDict(extra="forbid")

    method: str = Field("gobf", pattern=r"^(gobf|subspace)$")
    order: int | None = Field(None, ge=1, description="fixed model order (default: by AIC)")
    horizon: int = Field(20, ge=1, description="subspace past/future window, samples")
    poles: list[list[complex]] = Field(default_factory=lambda: [[0.9 + 0j, 0.95 + 0.05j]])
    noise_poles: list[complex] = Field(default_factory=lambda: [0.9 + 0j, 0.5 + 0j])
    refine_poles: bool = True
    validation_fraction: float = Field(0.3, ge=0.0, lt=0.9, description="held-out tail of the data")


def identify_dataset(data: data_io.Dataset, spec: MethodSpec, u0: np.ndarray | None = None,
                     provenance: dict[str, Any] | None = None,
                     disturbances: int = 0) -> tuple[InnovationsModel, list[Validation]]:
    """Estimate on the first part of `data`, validate on both parts, build the checked model.

    u0 defaults to the mean input; y0 = ȳ − G(1)(ū − u0), the steady output at u0 of the
    linear model. The last `disturbances` inputs of `data` are measured disturbances: identified as
    inputs (they are known like the commands), then the model's Γd, d0 (`split_disturbances`); the
    validation figures are those of the model with them as inputs. Raises DataError (data too short)
    or ModelFileError (unstable model).
    """
    if spec.validation_fraction:
        est_data, val_data = data.split(1.0 - spec.validation_fraction)
    else:
        est_data, val_data = data, None
    m, r = data.u.shape[1], data.y.shape[1]
    poles = spec.poles * m if len(spec.poles) == 1 else spec.poles
    if spec.method == "subspace":
        need = subspace.min_samples(spec.horizon, m, r)
        why = f"subspace with horizon {spec.horizon} ({m} inputs, {r} outputs)"
    else:
        if len(poles) != m:
            raise ValueError(f"poles: {len(spec.poles)} pole lists for {m} inputs (give 1 or {m})")
        need = gobf.min_samples(poles, spec.noise_poles, r)
        why = f"GOBF with {sum(len(p) for p in poles)} input poles and {len(spec.noise_poles)} noise poles"
    if spec.order is not None:
        need = max(need, 20 * spec.order * (2 * r + m))  # 20 samples per free parameter
        why += f" at order {spec.order}"
    data_io.check_length(est_data, need, why + " (estimation part)")
    ubar, ybar = est_data.u.mean(axis=0), est_data.y.mean(axis=0)
    ud, yd = est_data.u - ubar, est_data.y - ybar
    _log(f"estimating ({spec.method}) on {est_data.n_samples} samples")
    if spec.method == "subspace":
        est = subspace.identify(ud, yd, spec.horizon, spec.order)
    else:
        est = gobf.identify(ud, yd, poles, spec.noise_poles, spec.order, spec.refine_poles)
    u0 = ubar if u0 is None else np.asarray(u0, dtype=float)
    gain = est.c @ np.linalg.solve(np.eye(est.phi.shape[0]) - est.phi, est.gamma)
    y0 = ybar - gain @ (ubar - u0)
    prov = {**(provenance or {}), "identification": est.report,
            "settings": spec.model_dump(mode="json"), "data": data.source}
    try:
        model = InnovationsModel.from_arrays(
            est.phi, est.gamma, est.c, est.k, est.ve, sample_time_s=data.sample_time_s, u0=u0, y0=y0,
            input_names=list(data.input_names), output_names=list(data.output_names), provenance=prov,
        )
    except ModelFileError as err:
        raise ModelFileError(f"identified model refused, not written: {err}") from None
    _log(f"order {model.n}; validating")
    results = [validate(model, est_data)] + ([validate(model, val_data)] if val_data is not None else [])
    final = dict(model.provenance)
    final["validation"] = [v.as_dict() for v in results]
    final["dc_gain"] = dc_gain(model).tolist()
    return split_disturbances(dataclasses.replace(model, provenance=final), disturbances), results


def split_disturbances(model: InnovationsModel, disturbances: int) -> InnovationsModel:
    """The model of inputs [u; v] with its last `disturbances` inputs made measured disturbances (Γd, d0)."""
    if not disturbances:
        return model
    m = model.m - disturbances
    units = model.input_units
    return dataclasses.replace(
        model, gamma=model.gamma[:, :m], u0=model.u0[:m], input_names=model.input_names[:m],
        input_units=units[:m] if units else None, gamma_d=model.gamma[:, m:], d0=model.u0[m:],
        disturbance_names=model.input_names[m:], disturbance_units=units[m:] if units else None)


# ---------------------------------------------------------------------------------------------
# The shipped-model recipes
# ---------------------------------------------------------------------------------------------


class Recipe(BaseModel):
    model_config = ConfigDict(extra="forbid")

    plant: str
    plant_seed: int
    excitation: ExcitationSpec
    method: MethodSpec
    # Measured disturbances: plant measurements recorded as feedforward inputs, and what else moves the
    # plant's own disturbances during the test (an emulator lets a test move them; None: their own wander).
    disturbances: list[str] = Field(default_factory=list)
    disturbance_excitation: ExcitationSpec | None = None

    def dump(self) -> str:
        """The recipe as models/README.md shows it (a recipe without measured disturbances as before)."""
        return self.model_dump_json(exclude=None if self.disturbances else {"disturbances",
                                                                            "disturbance_excitation"})


SHIPPED: dict[str, Recipe] = {
    # CSTH: GBN on (level setpoint, steam valve) about the seed operating point. The slow hot-water
    # disturbance dominates the low frequencies where the DC gain is estimated, so the test puts
    # its power there: mean hold 150 s (beyond the ≈ 100 s settling time), ±1.5 mA on both inputs
    # (the plant is linear over it: step tests of 0.5 and 2 mA give the same gains), 20 000 s.
    # Shorter holds or a smaller level amplitude leave the small temperature/level-setpoint cross
    # gain several times too large (docs/identification.md).
    "csth": Recipe(
        plant="csth", plant_seed=11,
        excitation=ExcitationSpec(kind="gbn", samples=20000, amplitude=[1.5, 1.5], switch_time=150,
                                  warmup=200, seed=12),
        # CVA: it passes the residual–input tests here, the GOBF route (4 poles per input)
        # does not (docs/identification.md has both sets of figures). The hot-water flow meter is a
        # measured disturbance (feedforward); its setpoint gets GBN ±0.5 mA, mean hold 150 s, on top of
        # its own wander, so that the meter's gains are estimated over the size of the regulatory step
        # (docs/identification.md: ISE of level with the test's wander alone 0.51 × without, 0.48 × with it).
        method=MethodSpec(method="subspace", horizon=30), disturbances=["hot_water_flow"],
        disturbance_excitation=ExcitationSpec(kind="gbn", samples=20000, amplitude=[0.5], switch_time=150,
                                              seed=13),
    ),
    # The paper's setting: the hot-water flow unmeasured (the paper's studies, `apc simulate` without
    # --config and REPORT.md run it): the recipe that shipped as csth.json before feedforward.
    "csth-unmeasured": Recipe(
        plant="csth", plant_seed=11,
        excitation=ExcitationSpec(kind="gbn", samples=20000, amplitude=[1.5, 1.5], switch_time=150,
                                  warmup=200, seed=12),
        method=MethodSpec(method="subspace", horizon=30),
    ),
    # SCP at 4 min: mean hold 5 samples (20 min) against time constants of 19–60 min; poles
    # near 0 in the initial set give the basis room for the 14–28 min dead times.
    "scp": Recipe(
        plant="scp", plant_seed=21,
        excitation=ExcitationSpec(kind="gbn", samples=3000, amplitude=[0.1], switch_time=5, seed=22),
        method=MethodSpec(method="gobf", poles=[[0.0, 0.0, 0.3, 0.6 + 0.2j, 0.85]], noise_poles=[0.9, 0.3]),
    ),
    # SCP with the intermediate reflux duty d1 measured (the problem statement treats it so): the same test,
    # d1 recorded as a fourth input and moved by GBN ±0.1 (as the inputs) besides its own wander, d2 not. The
    # poles are not refined: refined over four inputs one went to −1 (no balanced truncation) after 29 min;
    # the inputs' are those the refinement gave scp.json, d1's from its time constants (25–45 min at 4 min).
    "scp-d1": Recipe(
        plant="scp", plant_seed=21,
        excitation=ExcitationSpec(kind="gbn", samples=3000, amplitude=[0.1], switch_time=5, seed=22),
        method=MethodSpec(method="gobf", refine_poles=False, noise_poles=[0.9, 0.3], poles=[
            [0.566657, 0.830319, 0.567163, 0.387102 + 0.619442j, 0.926978],
            [0.915097, 0.42105, 0.421052, 0.338355 + 0.545707j, 0.915518],
            [0.855692, 0.529911, 0.529905, 0.372816 + 0.590334j, 0.915153],
            [0.0, 0.0, 0.3, 0.6 + 0.2j, 0.88]]),
        disturbances=["intermediate_reflux_duty"],
        disturbance_excitation=ExcitationSpec(kind="gbn", samples=3000, amplitude=[0.1, 0.0], switch_time=5,
                                              seed=23),
    ),
}


def disturbance_design(spec: ExcitationSpec, disturbances: int) -> np.ndarray:
    """A recipe's moves of the plant's own disturbances (samples, disturbances): one amplitude per
    disturbance, in the plant's order; those after the amplitudes given are not moved. The CSTH recipe names
    the hot water alone, and the plant's cold-water temperature, a disturbance added after it, must stay
    unmoved (broadcast to both, it moved that ±0.5 °C too and the design's first column changed: the
    recipe no longer gave models/csth.json)."""
    moved = len(spec.amplitude)
    if moved > disturbances:
        raise ValueError(f"disturbance_excitation: {moved} amplitudes for {disturbances} disturbances")
    return np.hstack([design(spec, moved), np.zeros((spec.samples, disturbances - moved))])


def experiment(recipe: Recipe) -> data_io.Dataset:
    plant = build_plant(recipe.plant, recipe.plant_seed)
    exc = design(recipe.excitation, len(plant.spec.inputs))
    d_spec = recipe.disturbance_excitation
    d_exc = None if d_spec is None else disturbance_design(d_spec, len(plant.spec.disturbances))
    step = max(1, recipe.excitation.samples // 10)

    def progress(done: int, total: int) -> None:
        if done % step == 0 or done == total:
            _log(f"experiment {done}/{total} samples ({100 * done // total} %)")

    _log(f"{recipe.plant}: {recipe.excitation.kind} experiment, {recipe.excitation.samples} samples")
    return run_experiment(plant, exc, recipe.excitation.warmup, progress, recipe.disturbances, d_exc)


def identify_recipe(recipe: Recipe, data: data_io.Dataset | None = None) -> tuple[InnovationsModel, list[Validation]]:
    """Run the recipe's experiment (or use `data`, the same experiment already run) and identify."""
    data = experiment(recipe) if data is None else data
    spec = build_plant(recipe.plant, recipe.plant_seed).spec
    prov = {"tool": "apc identify", "plant": recipe.plant, "plant_seed": recipe.plant_seed,
            "experiment": recipe.excitation.model_dump()}
    if recipe.disturbance_excitation is not None:
        prov["disturbance_experiment"] = recipe.disturbance_excitation.model_dump()
    units = [s.unit for s in spec.inputs], [s.unit for s in spec.outputs]
    signal = {s.name: s for s in spec.outputs + spec.extras}
    nv = len(recipe.disturbances)
    # The disturbances' operating point: their mean over the test (they are not set, as the inputs are).
    v0 = data.u[:, data.u.shape[1] - nv:].mean(axis=0)
    model, results = identify_dataset(data, recipe.method, u0=np.concatenate([spec.nominal_inputs, v0]),
                                      provenance=prov, disturbances=nv)
    return dataclasses.replace(model, input_units=tuple(units[0]), output_units=tuple(units[1]),
                               disturbance_units=tuple(signal[n].unit for n in recipe.disturbances) or None), results


def regenerate_shipped(models_dir: Path) -> int:
    models_dir.mkdir(parents=True, exist_ok=True)
    readme = ["# Shipped models", "",
              "Produced by `apc identify --regenerate-shipped` (`make models`) from the fixed seeds below:",
              "the same systems on any machine (Markov parameters, DC gains and Ve agree to 1e-3 of their",
              "scale; the arrays differ by rounding across CPUs and BLAS kernels), bit for bit on one",
              "machine. Deviation variables about (u0, y0); see docs/identification.md.", ""]
    for name, recipe in SHIPPED.items():
        model, results = identify_recipe(recipe)
        path = models_dir / f"{name}.json"
        model_io.save(model, path)
        _log(f"wrote {path}")
        readme += [f"## {name}.json", "", "Recipe: `" + recipe.dump() + "`", "", "```",
                   summary(model, results), "```", ""]
    (models_dir / "README.md").write_text("\n".join(readme))
    return 0


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def _poles(text: str) -> list[list[complex]]:
    """"0.9,0.95+0.05j" (every input) or "0.9,0.8;0.7" (per input, ';' between inputs)."""
    return [[complex(p.replace(" ", "")) for p in part.split(",")] for part in text.split(";")]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_argument_group("data source (one of)")
    src.add_argument("--plant", choices=["csth", "scp"], help="run an excitation experiment on this emulator")
    src.add_argument("--data", type=Path, help="recorded CSV or NPZ file (columns: time and the signals)")
    src.add_argument("--inputs", help="input column names, comma separated (with --data)")
    src.add_argument("--outputs", help="output column names, comma separated (with --data)")
    src.add_argument("--disturbances", help="measured disturbances (feedforward), comma separated: columns of "
                     "--data, or measurements of --plant (e.g. hot_water_flow); the model gets Γd for them")
    src.add_argument("--regenerate-shipped", action="store_true",
                     help="regenerate models/csth.json, models/scp.json and models/README.md")
    exp = parser.add_argument_group("experiment (with --plant)")
    exp.add_argument("--excitation", choices=["gbn", "prbs"], default="gbn")
    exp.add_argument("--samples", type=int, default=3000)
    exp.add_argument("--amplitude", type=_floats, default=None, help="± amplitude per input, comma separated")
    exp.add_argument("--switch-time", type=int, default=10, help="samples (PRBS clock / GBN mean hold)")
    exp.add_argument("--warmup", type=int, default=0)
    exp.add_argument("--seed", type=int, default=0, help="excitation seed (GBN)")
    exp.add_argument("--plant-seed", type=int, default=0, help="seed of the plant's disturbances and noise")
    exp.add_argument("--save-data", type=Path, help="also write the experiment data (CSV or NPZ)")
    exp.add_argument("--disturbance-amplitude", type=_floats, default=None,
                     help="also move the emulator's own disturbances by GBN ± this (per disturbance in the "
                     "plant's order, comma separated, those after the values given not moved; the excitation's "
                     "switch time, its seed + 1), so that the measured disturbances vary more than they do alone")
    met = parser.add_argument_group("method")
    met.add_argument("--method", choices=["gobf", "subspace"], default="gobf")
    met.add_argument("--order", type=int, help="fix the model order (default: AIC)")
    met.add_argument("--horizon", type=int, default=20, help="subspace past/future window")
    met.add_argument("--poles", type=_poles,
                     help="GOBF initial poles, e.g. '0.9,0.95+0.05j' or per input ';'")
    met.add_argument("--noise-poles", type=lambda s: _poles(s)[0], help="GOBF noise-model poles")
    met.add_argument("--no-refine", action="store_true", help="keep the GOBF poles as given")
    met.add_argument("--validation-fraction", type=float, default=0.3)
    parser.add_argument("--out", type=Path, help="model file to write (JSON)")
    parser.add_argument("--rrd", type=Path, help="also write a Rerun recording of the validation: held-out "
                        "data against one-step, multi-step and simulated predictions, residual "
                        "autocorrelation with its bound, step responses")
    parser.add_argument("--models-dir", type=Path, default=models_dir())


def run(args: argparse.Namespace) -> int:
    try:
        if args.regenerate_shipped:
            return regenerate_shipped(args.models_dir)
        if (args.plant is None) == (args.data is None):
            raise ValueError("give exactly one of --plant, --data (or --regenerate-shipped)")
        if args.out is None:
            raise ValueError("--out: the model file to write is required")
        dvs = args.disturbances.split(",") if args.disturbances else []
        spec = MethodSpec(
            method=args.method, order=args.order, horizon=args.horizon, refine_poles=not args.no_refine,
            validation_fraction=args.validation_fraction,
            **({"poles": args.poles} if args.poles else {}),
            **({"noise_poles": args.noise_poles} if args.noise_poles else {}),
        )
        if args.plant:
            plant_spec = build_plant(args.plant, args.plant_seed).spec
            amp = args.amplitude or [0.05 * (s.high - s.low) for s in plant_spec.inputs]
            exc = ExcitationSpec(kind=args.excitation, samples=args.samples, amplitude=amp,
                                 switch_time=args.switch_time, warmup=args.warmup, seed=args.seed)
            d_exc = None if args.disturbance_amplitude is None else exc.model_copy(
                update={"kind": "gbn", "amplitude": args.disturbance_amplitude, "warmup": 0, "seed": args.seed + 1})
            recipe = Recipe(plant=args.plant, plant_seed=args.plant_seed, method=spec, excitation=exc,
                            disturbances=dvs, disturbance_excitation=d_exc)
            data = experiment(recipe)
            if args.save_data:
                data_io.save(data, args.save_data)
            model, results = identify_recipe(recipe, data)
        else:
            if not args.inputs or not args.outputs:
                raise ValueError("--data needs --inputs and --outputs (column names)")
            data = data_io.load(args.data, args.inputs.split(",") + dvs, args.outputs.split(","))
            model, results = identify_dataset(data, spec, provenance={"tool": "apc identify"},
                                              disturbances=len(dvs))
        model_io.save(model, args.out)
        print(summary(model, results))
        print(verdict(model, results).text())
        _log(f"wrote {args.out}")
        if args.rrd:
            from dashboards.identification import write_identification_recording  # Rerun, only when asked

            held_out = data.split(1.0 - spec.validation_fraction)[1] if spec.validation_fraction else data
            write_identification_recording(args.rrd, validation_curves(model.with_disturbances_as_inputs(), held_out),
                                           summary(model, results))
            _log(f"wrote {args.rrd} (open: {rerun_command()} {args.rrd})")
        return 0
    except (data_io.DataError, ModelFileError, ValueError, ValidationError) as err:
        print(f"apc identify: error: {err}", file=sys.stderr)
        return 2
