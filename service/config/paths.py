"""Where the product finds its data files: the one place for the repository and models roots.

`PROJECT_ROOT` is the source tree this package sits in (scenarios, REPORT.md, reproduce
output). The models directory is `APC_MODELS_DIR` when set (an installed package, as in the
container image, has no models/ beside it) and `PROJECT_ROOT/models` otherwise; it is read when
asked for, so a process that sets the variable before it runs a command is honoured.
"""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]
SCENARIOS_DIR = PROJECT_ROOT / "scenarios"


def models_dir() -> Path:
    """APC_MODELS_DIR, or models/ in the source tree."""
    return Path(os.environ.get("APC_MODELS_DIR", PROJECT_ROOT / "models"))


def shipped_model_path(plant_kind: str) -> Path:
    """The shipped innovations model of a plant kind ("csth", "scp")."""
    return models_dir() / f"{plant_kind}.json"


# The paper's studies run the paper's setting, the CSTH's hot-water flow unmeasured (`apc simulate` without
# --config or --model, `apc reproduce`); the built-in service runs the shipped csth.json, which measures it.
PAPER_MODELS = {"csth": "csth-unmeasured"}


def paper_model_path(plant_kind: str) -> Path:
    """The model of a plant kind that the paper's studies use (the shipped one, or `PAPER_MODELS`')."""
    return models_dir() / f"{PAPER_MODELS.get(plant_kind, plant_kind)}.json"
