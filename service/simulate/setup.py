"""What a simulation is asked for (`SimulationSettings`, the CLI's boundary) and what a trial
needs, resolved (`Setup`: scenario, model, the plant's paper tunings, base seed)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from plant_emulator.scenario import Scenario, load_scenario
from service import model as model_io
from service.estimator import Formulation
from service.ftcs import FtcsConfig
from service.model import InnovationsModel
from service.mpc import MpcConfig
from service.paths import shipped_model_path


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


@dataclass(frozen=True)
class Setup:
    """A scenario resolved against a model and tunings: everything a trial needs (picklable)."""

    scenario: Scenario
    model: InnovationsModel
    mpc: MpcConfig
    ftcs: FtcsConfig
    base_seed: int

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


def setup_from_settings(settings: SimulationSettings) -> Setup:
    scenario = load_scenario(settings.scenario)
    path = settings.model or shipped_model_path(scenario.plant.kind)
    model = model_io.load(path)
    return make_setup(scenario, model, settings.controller, settings.disturbance_hypothesis, settings.seed)
