"""The bridge file (`apc bridge opcua --config bridge.toml`): TOML validated with pydantic.

Every error names its field (`outputs[1].range: ...`). Relative file paths (certificates,
keys, the password file) are relative to the bridge file. docs/opcua.md is the reference.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, model_validator

from apc_common.errors import describe
from apc_common.zenoh_settings import ZenohSettings

SignalName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class BridgeConfigError(ValueError):
    """A bridge file that cannot be used; the message names the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class OutputMap(_Strict):
    """A measured output: engineering value = raw × scale + offset, valid only inside `range`."""

    name: SignalName
    node: str = Field(min_length=1, description="OPC UA node id, e.g. ns=2;s=csth.meas.level")
    scale: FiniteFloat = 1.0
    offset: FiniteFloat = 0.0
    range: tuple[FiniteFloat, FiniteFloat] | None = None
    uncertain: Literal["invalid", "valid"] = "invalid"

    @model_validator(mode="after")
    def _check(self) -> OutputMap:
        if self.scale == 0:
            raise ValueError("scale: must not be 0")
        if self.range is not None and not self.range[0] < self.range[1]:
            raise ValueError(f"range: need low < high, got {list(self.range)}")
        return self


class InputMap(_Strict):
    """A manipulated input: raw written = (command − offset) / scale; read back within tolerance."""

    name: SignalName
    node: str = Field(min_length=1)
    scale: FiniteFloat = 1.0
    offset: FiniteFloat = 0.0
    readback_tolerance: FiniteFloat = Field(1e-6, ge=0, description="|read back − written|, engineering units")
    readback: str | None = Field(None, min_length=1, description="node of the value the DCS output block "
                                 "applied (its read-back); sent in each sample's `inputs`")
    rate_limit: FiniteFloat | None = Field(None, gt=0, description="largest change per plant step, engineering "
                                           "units: a command asking for more is written moved by this much")

    @model_validator(mode="after")
    def _check(self) -> InputMap:
        if self.scale == 0:
            raise ValueError("scale: must not be 0")
        return self


class Security(_Strict):
    """Basic256Sha256 with Sign or SignAndEncrypt; certificates in DER or PEM."""

    mode: Literal["none", "sign", "sign_encrypt"] = "none"
    certificate: Path | None = None
    private_key: Path | None = None
    server_certificate: Path | None = None
    user: str | None = None
    password: SecretStr | None = None
    password_file: Path | None = None

    @model_validator(mode="after")
    def _check(self) -> Security:
        if self.mode != "none":
            for name in ("certificate", "private_key"):
                if getattr(self, name) is None:
                    raise ValueError(f"{name}: required with mode = {self.mode!r}")
        if self.password is not None and self.password_file is not None:
            raise ValueError("password: give password or password_file, not both")
        if (self.password is not None or self.password_file is not None) and self.user is None:
            raise ValueError("user: required with a password")
        return self

    def resolved_password(self) -> str | None:
        if self.password is not None:
            return self.password.get_secret_value()
        if self.password_file is not None:
            return self.password_file.read_text().strip()
        return None


class Reconnect(_Strict):
    """Back-off between connection attempts: initial_s, doubled after each failure, up to max_s."""

    initial_s: float = Field(0.5, gt=0)
    max_s: float = Field(10.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> Reconnect:
        if self.max_s < self.initial_s:
            raise ValueError("max_s: must be ≥ initial_s")
        return self


class OpcuaSettings(_Strict):
    endpoint: str = Field(pattern=r"^opc\.tcp://")
    security: Security = Field(default_factory=Security)
    application_uri: str = "urn:apc-ftcs:opcua-bridge"
    request_timeout_s: float = Field(2.0, gt=0)
    session_timeout_s: float = Field(30.0, gt=0)
    health_check_s: float = Field(1.0, gt=0, description="the server's state is read this often")
    publishing_interval_ms: float = Field(20.0, ge=0, description="subscription publishing interval")
    sampling_interval_ms: float = Field(0.0, ge=0, description="0: the server's fastest")
    reconnect: Reconnect = Field(default_factory=Reconnect)


class BridgeConfig(_Strict):
    plant_id: SignalName = "csth"
    namespace: str = ""
    period_s: float = Field(1.0, gt=0, description="the plant's sample period (plant time)")
    time_scale: float = Field(1.0, gt=0, description="plant time runs this much faster than wall time (tests)")
    time_origin_unix: FiniteFloat = Field(0.0, description="t_s = source timestamp (Unix s) − this")
    opcua: OpcuaSettings
    outputs: list[OutputMap] = Field(min_length=1)
    inputs: list[InputMap] = Field(default_factory=list)
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)

    @model_validator(mode="after")
    def _unique(self) -> BridgeConfig:
        for kind in ("outputs", "inputs"):
            names = [m.name for m in getattr(self, kind)]
            dup = sorted({n for n in names if names.count(n) > 1})
            if dup:
                raise ValueError(f"{kind}: duplicate names {dup}")
        return self

    @property
    def period_wall_s(self) -> float:
        return self.period_s / self.time_scale


def _resolve(path: Path | None, base: Path) -> Path | None:
    return None if path is None or path.is_absolute() else base / path


def parse_bridge_config(data: dict, base: Path = Path(".")) -> BridgeConfig:
    """Validate a bridge configuration (a TOML document's dict); relative paths against `base`."""
    try:
        cfg = BridgeConfig.model_validate(data)
    except ValidationError as err:
        raise BridgeConfigError(describe(err)) from None
    sec = cfg.opcua.security
    paths = {n: _resolve(getattr(sec, n), base) or getattr(sec, n)
             for n in ("certificate", "private_key", "server_certificate", "password_file")}
    opcua = cfg.opcua.model_copy(update={"security": sec.model_copy(update=paths)})
    return cfg.model_copy(update={"opcua": opcua})


def load_bridge_config(path: Path) -> BridgeConfig:
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:  # a binary file: not UTF-8
        raise BridgeConfigError(f"{path}: cannot read: {err}") from None
    try:
        return parse_bridge_config(data, Path(path).resolve().parent)
    except BridgeConfigError as err:
        raise BridgeConfigError(f"{path}: {err}") from None

