"""The service configuration: a TOML file validated with pydantic; every error names its field.

`apc serve` without `--config` runs `ServiceConfig.builtin_csth()`: the CSTH with the
shipped model and the paper's tuning. Environment variables override deployment
settings: APC_ZENOH_CONNECT / APC_ZENOH_LISTEN (comma-separated endpoints),
APC_ZENOH_MODE, APC_STATE_DIR; the shipped model is found through APC_MODELS_DIR
(`service.paths`). The [zenoh] and [rerun] tables are `service.settings`.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from service.errors import describe
from service.ftcs import FtcsConfig
from service.mpc import MpcConfig
from service.paths import shipped_model_path
from service.settings import RerunSettings, ZenohSettings


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the field."""


class FtcsSection(FtcsConfig):
    """FTCS parameters plus whether it starts switched on (operators can switch it at run time)."""

    active: bool = True


class FallbackPolicy(BaseModel):
    """What to do when measurements are missing or invalid."""

    model_config = ConfigDict(extra="forbid")

    after_scans: int = Field(3, ge=1, description="bad scans in a row before fallback")
    action: Literal["hold", "ramp"] = "hold"
    safe_outputs: dict[str, float] = Field(default_factory=dict, description="ramp targets per input")
    ramp_per_scan: float = Field(0.1, gt=0, description="largest change per scan while ramping")
    recover: Literal["auto", "operator"] = "auto"
    recover_after_scans: int = Field(5, ge=1, description="healthy scans in a row before auto returns")


class EventLogSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    max_bytes: int = Field(10_000_000, ge=1000)
    keep: int = Field(10, ge=1)


class ServiceConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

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
NAMUR_NE43_MA = (3.6, 21.0)
BUILTIN_CSTH: dict[str, Any] = {"measurement_ranges": {"level": NAMUR_NE43_MA, "temperature": NAMUR_NE43_MA}}


def load_config(path: Path | None, env: dict[str, str] | None = None) -> ServiceConfig:
    """Read and validate a TOML config (None → built-in CSTH); apply environment overrides."""
    env = os.environ if env is None else env
    if path is None:
        data = dict(BUILTIN_CSTH)
        base = Path.cwd()
    else:
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"{path}: cannot read config: {err}") from None
        base = Path(path).resolve().parent
    zenoh = dict(data.get("zenoh") or {})
    if "APC_ZENOH_CONNECT" in env:
        zenoh["connect"] = [e for e in env["APC_ZENOH_CONNECT"].split(",") if e]
    if "APC_ZENOH_LISTEN" in env:
        zenoh["listen"] = [e for e in env["APC_ZENOH_LISTEN"].split(",") if e]
    if "APC_ZENOH_MODE" in env:
        zenoh["mode"] = env["APC_ZENOH_MODE"]
    data["zenoh"] = zenoh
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
    return cfg
