"""The service configuration: a TOML file validated with pydantic; every error names its field.

`apc serve` without `--config` runs `ServiceConfig.builtin_csth()`: the CSTH with the
shipped model and the paper's tuning. A config file names what it controls: `plant_id`,
`model` (a path relative to the file, or `shipped:<name>` for a shipped model) and the
controller's input limits (`[controller] u_low`, `u_high`) are required, so a user's plant never
runs on the CSTH's defaults. `check_against_model` checks the file against its model (every
signal name and vector size, setpoints within limits and ranges, the sample time) and returns the
warnings; every error names the file, the section and the field. Environment variables override deployment
settings: APC_ZENOH_CONNECT / APC_ZENOH_LISTEN (comma-separated endpoints),
APC_ZENOH_MODE, APC_STATE_DIR; the shipped model is found through APC_MODELS_DIR
(`service.config.paths`). The [zenoh] and [rerun] tables are `apc_common.settings`; [limits] (run-time limits
and per-variable control) is `service.scan.limits`.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from apc_common.errors import describe
from apc_common.model import InnovationsModel
from apc_common.zenoh_settings import ZenohSettings, zenoh_from_environment
from service.config.paths import shipped_model_path
from service.config.sections import (
    AlarmsConfig,
    BadDataSection,
    EventLogSettings,
    FallbackPolicy,
    KpiSection,
    LimitsSection,
    ReadbackSection,
    RedundancySettings,
    RerunSettings,
)
from service.core.ftcs import FtcsConfig
from service.core.mpc import MpcConfig
from service.core.optimizer import OptimizerConfig


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the field."""


class FtcsSection(FtcsConfig):
    """FTCS parameters plus whether it starts switched on (operators can switch it at run time)."""

    active: bool = True
    settle_scans: int | None = Field(
        None, ge=0, description="after a start, a restart and every return to auto the FDI predictor only "
        "tracks the plant for this many scans (no detection), so its initial state settles without an "
        "alarm; None: one window (`window` scans)")

    @property
    def settling(self) -> int:
        """Scans of tracking only before detection starts."""
        return self.window if self.settle_scans is None else self.settle_scans


class ServiceConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    plant_id: str = Field("csth", pattern=r"^[A-Za-z0-9_.-]+$")
    namespace: str = ""
    model: Path = Field(default_factory=lambda: shipped_model_path("csth"))
    period_s: float = Field(1.0, gt=0)
    state_dir: Path = Path("state")
    controller: MpcConfig = Field(default_factory=MpcConfig.csth)
    ftcs: FtcsSection | None = Field(default_factory=lambda: FtcsSection(**FtcsConfig.csth().model_dump()))
    setpoints: dict[str, float] = Field(default_factory=dict, description="initial setpoints (default: y0)")
    measurement_ranges: dict[str, tuple[float, float]] = Field(
        default_factory=dict, description="transmitter range per measured output; outside it a sample is invalid"
    )
    max_sample_age_periods: float = Field(
        1.0, gt=0, description="a sample published since the previous scan is fresh; this many periods "
        "before it (or ahead of now: clock offset) still count; beyond, it is stale (or future)")
    max_seq_step: int = Field(
        2, ge=1, description="largest sequence-number step of a sample that continues the stream directly; "
        "a larger one (lost samples, a restarted plant) is taken once the next sample follows it")
    fallback: FallbackPolicy = Field(default_factory=FallbackPolicy)
    watchdog_periods: float = Field(3.0, gt=0, description="a scan stuck this long raises a watchdog event")
    retain_every_scans: int = Field(60, ge=1, description="estimator state is retained this often")
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    rerun: RerunSettings | None = None
    eventlog: EventLogSettings = Field(default_factory=EventLogSettings)
    alarms: AlarmsConfig = Field(default_factory=AlarmsConfig, description="alarm priorities, shelving, "
                                 "suppression (docs/alarms.md)")
    limits: LimitsSection = Field(default_factory=LimitsSection)
    redundancy: RedundancySettings = Field(default_factory=RedundancySettings)  # a hot-standby pair
    optimizer: OptimizerConfig | None = Field(None, description="the steady-state economic layer "
                                              "(docs/optimizer.md); absent: none, the MPC as before")
    kpi: KpiSection = Field(default_factory=KpiSection, description="performance KPIs and the model-quality "
                            "watch (docs/kpi.md)")
    bad_data: BadDataSection = Field(default_factory=BadDataSection, description="per CV and measured "
                                     "disturbance: a bad reading rides on the prediction, then is taken out")
    readback: ReadbackSection = Field(default_factory=ReadbackSection, description="MVs whose read-back "
                                      "departs from the command are taken out of service")
    start_mode: Literal["auto", "commissioning"] = Field(
        "auto", description="the mode of a start without retained state; commissioning: propose only, "
        "command nothing (a restart resumes the retained mode)")
    # Where the config came from, for error messages ("the built-in configuration" or the file).
    _source: str = PrivateAttr("the built-in configuration")

    @property
    def source(self) -> str:
        return self._source

    @model_validator(mode="after")
    def _check(self) -> ServiceConfig:
        for name, (lo, hi) in self.measurement_ranges.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"measurement_ranges.{name}: need finite low < high, got [{lo}, {hi}]")
        return self

    @classmethod
    def builtin_csth(cls) -> ServiceConfig:
        """The CSTH with the shipped model, the paper's CMPC tuning and FTCS settings."""
        return cls.model_validate(BUILTIN_CSTH)


# What the built-in configuration sets beyond the defaults (only this counts as "set", so a
# --zenoh-config file keeps its own mode and scouting).
# NAMUR NE 43: on a 4–20 mA loop a signal below 3.6 mA or above 21 mA is a failure signal
# (broken wire, short circuit, transmitter fault), never a measurement.
# No FTCS settling: the shipped model's operating point is the emulator's initial steady state,
# so there is nothing to settle, and the service stays scan for scan the lock-step simulator's run.
NAMUR_NE43_MA = (3.6, 21.0)
# The read-back watch: the emulator's output blocks apply each command within its step (a read-back is the
# command, or the one before when a command came late), so a read-back 0.05 mA off both for 5 scans in a
# row is an MV the plant no longer takes from the controller (the MPC's moves when it needs one are larger).
BUILTIN_CSTH: dict[str, Any] = {"measurement_ranges": {"level": NAMUR_NE43_MA, "temperature": NAMUR_NE43_MA,
                                                       "hot_water_flow": NAMUR_NE43_MA},
                                "ftcs": FtcsConfig.csth().model_dump() | {"settle_scans": 0},
                                "readback": {"tolerance": {"level_setpoint": 0.05, "steam_valve": 0.05}}}

# What a config file must say itself (section, field, why).
REQUIRED_IN_FILE: tuple[tuple[str | None, str, str], ...] = (
    (None, "plant_id", "the plant this service controls (keys plant/<id>/...)"),
    (None, "model", "the model file (a path relative to this file, or shipped:<name>)"),
    ("controller", "u_low", "the lowest command per input, in engineering units"),
    ("controller", "u_high", "the highest command per input, in engineering units"),
)
SHIPPED_PREFIX = "shipped:"


def load_config(path: Path | None, env: dict[str, str] | None = None) -> ServiceConfig:
    """Read and validate a TOML config (None → built-in CSTH); apply environment overrides."""
    env = os.environ if env is None else env
    if path is None:
        data = dict(BUILTIN_CSTH)
        base = Path.cwd()
    else:
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:  # a binary file: not UTF-8
            raise ConfigError(f"{path}: cannot read config: {err}") from None
        base = Path(path).resolve().parent
        unknown = unknown_keys(data)
        if unknown:
            raise ConfigError("; ".join(f"{field_path(path, section, name)}: {why}" for section, name, why in unknown))
        missing = [(section, name, why) for section, name, why in REQUIRED_IN_FILE
                   if name not in (data if section is None else data.get(section) or {})]
        if missing:
            raise ConfigError("; ".join(f"{field_path(path, section, name)}: required ({why})"
                                        for section, name, why in missing))
        if str(data["model"]).startswith(SHIPPED_PREFIX):
            data["model"] = str(shipped_model_path(str(data["model"])[len(SHIPPED_PREFIX):]))
    data["zenoh"] = zenoh_from_environment(data.get("zenoh") or {}, env)
    if "APC_STATE_DIR" in env:
        data["state_dir"] = env["APC_STATE_DIR"]
    try:
        cfg = ServiceConfig.model_validate(data)
    except ValidationError as err:
        where = f"{path}: " if path else ""
        raise ConfigError(f"{where}invalid config: {describe(err)}") from None
    # Relative model paths are relative to the config file.
    if path is not None and not cfg.model.is_absolute():
        cfg = cfg.model_copy(update={"model": base / cfg.model})
    if path is not None:
        cfg._source = str(path)
    return cfg


def _section_model(name: str) -> type[BaseModel] | None:
    """The model of a [section] of the config, or None: `name` is a plain field."""
    annotation = ServiceConfig.model_fields[name].annotation
    for t in (annotation, *get_args(annotation)):
        if isinstance(t, type) and issubclass(t, BaseModel):
            return t
    return None


def unknown_keys(data: dict[str, Any]) -> list[tuple[str | None, str, str]]:
    """(section, key, what is known) of each key of a config file that names no section or field: a
    misspelt section otherwise read as "Extra inputs are not permitted" (and its fields as missing)."""
    fields = ServiceConfig.model_fields
    sections = [n for n, f in fields.items() if _section_model(n) is not None or get_origin(f.annotation) is dict]
    out: list[tuple[str | None, str, str]] = []
    for key, value in data.items():
        if key not in fields:
            out.append((None, f"[{key}]" if isinstance(value, dict) else key,
                        f"not a section or field of the config (its sections: "
                        f"{', '.join(f'[{n}]' for n in sections)}; its fields: "
                        f"{', '.join(n for n in fields if n not in sections)})"))
            continue
        model = _section_model(key)
        if model is not None and isinstance(value, dict):
            own = list(model.model_fields)
            out += [(key, name, f"not a field of [{key}] (its fields: {', '.join(own)})")
                    for name in value if name not in own and model.model_config.get("extra") == "forbid"]
    return out


def field_path(source: str | Path, section: str | None, name: str) -> str:
    """How an error names a field: `FILE [section] name` (`FILE name` at the top level)."""
    return f"{source} [{section}] {name}" if section else f"{source} {name}"


def measurement_ranges(config: ServiceConfig, model: InnovationsModel) -> dict[str, tuple[float, float]]:
    """Each output's and measured disturbance's valid range: the configured one; else, for one in mA (a
    4–20 mA loop), the NAMUR NE 43 range (below 3.6 or above 21 mA is a failure signal: a broken wire, a
    short); else none."""
    names = model.output_names + model.disturbance_names
    units = (model.output_units or ("",) * model.r) + (model.disturbance_units or ("",) * model.nv)
    default = {n: NAMUR_NE43_MA if unit == "mA" else (-math.inf, math.inf)
               for n, unit in zip(names, units, strict=True)}
    return {n: config.measurement_ranges.get(n, default[n]) for n in names}


