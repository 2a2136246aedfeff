"""The plant factory: a plant kind and its options → the emulator, in one place.

Scenarios (`[plant]`, plant_emulator/scenario.py) and the identification experiments
(service/identification/run.py) build their plants here, so a kind and its options mean the
same plant everywhere.
"""

from __future__ import annotations

from apc_common import model as model_io
from plant_emulator.base import Plant
from plant_emulator.csth.config import CsthConfig
from plant_emulator.csth.plant import CsthPlant
from plant_emulator.model_plant import ModelPlant
from plant_emulator.scp import ScpConfig, ScpPlant
from plant_emulator.user_plant import ClassPlant

# The shipped plants, and a user's: an innovations model file ("model") or a Python class ("python",
# plant_emulator/user_plant.py).
PLANT_KINDS = ("scp", "csth", "model", "python")
_OPTIONS_OF = {"scp": ("case", "sample_time_min"), "csth": ("preset", "operating_point"), "model": ("model",),
               "python": ("plant_class",)}


def build_plant(
    kind: str,
    seed: int = 0,
    *,
    noise: str = "generated",
    case: int | None = None,
    sample_time_min: float | None = None,
    preset: str | None = None,
    operating_point: str | None = None,
    model: str | None = None,
    plant_class: str | None = None,
) -> Plant:
    """The emulator of `kind` whose noise and disturbances come from `seed`.

    Options left at None take the plant's default: scp case 1 at 4 min; csth the calibrated
    `seed` preset (`operating_point` is for the `published` one). Raises ValueError for an
    unknown kind or an option of the other kind, pydantic.ValidationError for a bad option value.
    "model" needs `model` (a model file path), "python" needs `plant_class` ("module:Class" or
    "file.py:Class"); their errors are ValueErrors (ModelFileError, UserPlantError).
    """
    given = {"case": case, "sample_time_min": sample_time_min, "preset": preset,
             "operating_point": operating_point, "model": model, "plant_class": plant_class}
    if kind not in _OPTIONS_OF:
        raise ValueError(f"plant: unknown kind {kind!r} ({' or '.join(PLANT_KINDS)})")
    foreign = [k for k, v in given.items() if v is not None and k not in _OPTIONS_OF[kind]]
    if foreign:
        raise ValueError(f"plant: {', '.join(foreign)} not an option of the {kind} plant")
    if kind == "model":
        if model is None:
            raise ValueError("plant: kind 'model' needs model = \"<model file>\"")
        if noise == "replayed":
            raise ValueError("plant.noise: 'replayed' is only for csth plants")
        return ModelPlant(model_io.load(model), seed, noise == "generated", kind=f"model {model}")
    if kind == "python":
        if plant_class is None:
            raise ValueError("plant: kind 'python' needs class = \"module:Class\"")
        if noise != "generated":
            raise ValueError("plant.noise: a python plant makes its own noise (from its seed); leave noise out")
        return ClassPlant(plant_class, seed)
    options = {"noise": noise, **{k: given[k] for k in _OPTIONS_OF[kind] if given[k] is not None}}
    if kind == "scp":
        return ScpPlant(ScpConfig(**options), seed)
    return CsthPlant(CsthConfig(**options), seed)
