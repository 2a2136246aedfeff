"""The plant factory: a plant kind and its options → the emulator, in one place.

Scenarios (`[plant]`, plant_emulator/scenario.py) and the identification experiments
(service/identification/run.py) build their plants here, so a kind and its options mean the
same plant everywhere.
"""

from __future__ import annotations

from plant_emulator.base import Plant
from plant_emulator.csth.config import CsthConfig
from plant_emulator.csth.plant import CsthPlant
from plant_emulator.scp import ScpConfig, ScpPlant

PLANT_KINDS = ("scp", "csth")
_OPTIONS_OF = {"scp": ("case", "sample_time_min"), "csth": ("preset", "operating_point")}


def build_plant(
    kind: str,
    seed: int = 0,
    *,
    noise: str = "generated",
    case: int | None = None,
    sample_time_min: float | None = None,
    preset: str | None = None,
    operating_point: str | None = None,
) -> Plant:
    """The emulator of `kind` whose noise and disturbances come from `seed`.

    Options left at None take the plant's default: scp case 1 at 4 min; csth the calibrated
    `seed` preset (`operating_point` is for the `published` one). Raises ValueError for an
    unknown kind or an option of the other kind, pydantic.ValidationError for a bad option value.
    """
    given = {"case": case, "sample_time_min": sample_time_min, "preset": preset,
             "operating_point": operating_point}
    if kind not in _OPTIONS_OF:
        raise ValueError(f"plant: unknown kind {kind!r} ({' or '.join(PLANT_KINDS)})")
    foreign = [k for k, v in given.items() if v is not None and k not in _OPTIONS_OF[kind]]
    if foreign:
        raise ValueError(f"plant: {', '.join(foreign)} not an option of the {kind} plant")
    options = {"noise": noise, **{k: given[k] for k in _OPTIONS_OF[kind] if given[k] is not None}}
    if kind == "scp":
        return ScpPlant(ScpConfig(**options), seed)
    return CsthPlant(CsthConfig(**options), seed)
