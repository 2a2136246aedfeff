"""What a simulation is asked for (`SimulationSettings`, the CLI's boundary) and what a trial
needs, resolved (`Setup`: scenario, model, tunings, base seed). The tunings are the shipped
plant's paper presets, or, with `config`, the service TOML's controller, FTCS, setpoints and
settling (the only way for a user's plant: `[plant] kind = "model"` or `"python"`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from apc_common import model as model_io
from apc_common.model import InnovationsModel
from plant_emulator.scenario import Scenario, ScenarioPlant, load_scenario
from service.config import FtcsSection, ServiceConfig, load_config
from service.config.paths import paper_model_path
from service.config.sections import LimitsSection
from service.core.estimator import Formulation
from service.core.ftcs import FtcsConfig
from service.core.mpc import MpcConfig
from service.scan.build import bounded_ftcs
from service.scan.checks import check_against_model


class SimulationSettings(BaseModel):
    """What `apc simulate` was asked for (the CLI's boundary)."""

    model_config = ConfigDict(extra="forbid")

    scenario: Path
    controller: Formulation = Formulation.CMPC
    ftcs: bool = True
    disturbance_hypothesis: bool = False
    model: Path | None = Field(None, description="innovations model file; None = the shipped model of the plant")
    trials: int = Field(1, ge=1)
    seed: int | None = Field(None, ge=0, description="plant seed of trial 0; None = the scenario's")
    workers: int = Field(2, ge=1)
    config: Path | None = Field(None, description="service TOML: its model, controller, FTCS and setpoints; "
                                "None = the shipped plant's paper tuning")


@dataclass(frozen=True)
class Setup:
    """A scenario resolved against a model and tunings: everything a trial needs (picklable)."""

    scenario: Scenario
    model: InnovationsModel
    mpc: MpcConfig
    ftcs: FtcsConfig
    base_seed: int
    setpoint: np.ndarray | None = None  # None: the model's y0
    settle_scans: int = 0  # FTCS tracking-only scans at the start (the service config's ftcs.settle_scans)
    limits: LimitsSection | None = None  # the service config's [limits]: the limits in force at its start
    service: ServiceConfig | None = None  # the service TOML it came from (None: the paper tuning)

    @property
    def window(self) -> int:
        return self.ftcs.window


def make_setup(
    scenario: Scenario, model: InnovationsModel, controller: Formulation = Formulation.CMPC,
    disturbance_hypothesis: bool = False, seed: int | None = None,
) -> Setup:
    """The plant's paper tuning (MpcConfig/FtcsConfig .csth() or .scp()) with `controller`'s formulation."""
    kind = scenario.plant.kind
    mpc = (MpcConfig.scp if kind == "scp" else MpcConfig.csth)(formulation=controller)
    ftcs = (FtcsConfig.scp if kind == "scp" else FtcsConfig.csth)(disturbance_hypothesis=disturbance_hypothesis)
    return Setup(scenario, model, mpc, ftcs, scenario.plant.seed if seed is None else seed)


def setup_from_config(scenario: Scenario, cfg: ServiceConfig, model: InnovationsModel,
                      disturbance_hypothesis: bool = False, seed: int | None = None) -> Setup:
    """The service's own controller and FTCS (`[controller]`, `[ftcs]`, `setpoints`) on the scenario's plant."""
    check_against_model(cfg, model)
    # The service's FTCS: its section with the default compensation bounds (service.scan.supervisor).
    ftcs = bounded_ftcs(cfg, model) if cfg.ftcs is not None else FtcsConfig()
    ftcs = ftcs.model_copy(update={"disturbance_hypothesis": ftcs.disturbance_hypothesis or disturbance_hypothesis})
    setpoint = np.array([cfg.setpoints.get(n, y0) for n, y0 in zip(model.output_names, model.y0, strict=True)])
    return Setup(scenario, model, cfg.controller, ftcs, scenario.plant.seed if seed is None else seed,
                 setpoint=setpoint, settle_scans=cfg.ftcs.settling if cfg.ftcs is not None else 0,
                 limits=cfg.limits, service=cfg)


def service_config(setup: Setup, ftcs_enabled: bool) -> ServiceConfig:
    """The service configuration a lock-step run scans with: the setup's service TOML (else the service's
    defaults around the paper tuning), with the setup's controller, FTCS (on or off), settling, setpoints
    and limits, sampled at the model's period."""
    base = setup.service or ServiceConfig(plant_id=setup.scenario.plant.kind)
    ftcs = FtcsSection.model_validate(setup.ftcs.model_dump() | {"active": ftcs_enabled,
                                                                 "settle_scans": setup.settle_scans})
    setpoints = {} if setup.setpoint is None else dict(zip(setup.model.output_names, map(float, setup.setpoint),
                                                            strict=True))
    return base.model_copy(update={"controller": setup.mpc, "ftcs": ftcs, "setpoints": setpoints,
                                   "period_s": setup.model.sample_time_s,
                                   "limits": setup.limits or LimitsSection()})


def model_path(settings: SimulationSettings, scenario: Scenario, cfg: ServiceConfig | None) -> Path:
    """--model, else the config's model, else the model of the scenario's plant the paper's studies use
    (service.config.paths.paper_model_path: the CSTH's hot-water flow unmeasured)."""
    if settings.model is not None:
        return settings.model
    if cfg is not None:
        return cfg.model
    if scenario.plant.kind not in ("csth", "scp"):
        raise ValueError(f"{settings.scenario}: a {scenario.plant.kind} plant has no shipped model or tuning: "
                         "give --config SERVICE.toml (its model, controller and FTCS)")
    return paper_model_path(scenario.plant.kind)


def setup_from_settings(settings: SimulationSettings) -> Setup:
    """Resolve the settings; raises ValueError (ScenarioError, ConfigError, ModelFileError) naming
    what does not fit, before any trial runs."""
    scenario = load_scenario(settings.scenario)
    cfg = load_config(settings.config) if settings.config is not None else None
    path = model_path(settings, scenario, cfg)
    model = model_io.load(path)
    check_fit(model, ScenarioPlant(scenario), path)
    if cfg is not None:
        if settings.controller is not Formulation.CMPC:
            cfg = cfg.model_copy(update={"controller": cfg.controller.model_copy(
                update={"formulation": settings.controller})})
        return setup_from_config(scenario, cfg.model_copy(update={"model": path}), model,
                                 settings.disturbance_hypothesis, settings.seed)
    return make_setup(scenario, model, settings.controller, settings.disturbance_hypothesis, settings.seed)


def check_fit(model: InnovationsModel, sp: ScenarioPlant, path: Path | str = "model") -> None:
    """The model's signals and sample time are the plant's; raises ValueError naming both."""
    spec = sp.spec
    if tuple(model.input_names) != spec.input_names:
        raise ValueError(f"{path}: model inputs {list(model.input_names)} are not the {spec.kind} plant's "
                         f"{list(spec.input_names)}")
    for what, names in (("outputs", model.output_names), ("measured disturbances", model.disturbance_names)):
        missing = [n for n in names if n not in spec.measurement_names]
        if missing:
            raise ValueError(f"{path}: model {what} {missing} are not measurements of the {spec.kind} plant "
                             f"({', '.join(spec.measurement_names)})")
    if not math.isclose(model.sample_time_s, spec.sample_time_s):
        raise ValueError(f"{path}: model sample time {model.sample_time_s} s, the {spec.kind} plant's "
                         f"{spec.sample_time_s} s")
