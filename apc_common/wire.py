"""Wire formats shared by the emulator and the service: message schemas, JSON codec, key expressions.

Messages are JSON objects validated by pydantic models (unknown fields rejected, numbers strict
and finite). `decode` turns any bad payload into a `WireError` whose `reason` is a short,
fixed string for counters. All key expressions used on the bus are built here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

# A payload larger than this is refused before parsing (a measurement is a few hundred bytes).
MAX_PAYLOAD_BYTES = 65536

FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]
Values = dict[Name, FiniteFloat]
Seq = Annotated[int, Field(strict=True, ge=0)]
# A hot-standby pair's epoch (service.availability.redundancy): bounded so that it stays exact in JSON (a double)
# and within OPC UA's int64, and a takeover's `seen + 1` cannot overflow. What keeps a forged huge
# epoch out is the router's ACL (only the service identity may put plant/*/cmd); this only keeps
# the arithmetic sound.
MAX_EPOCH = 2**53
Epoch = Annotated[int, Field(strict=True, ge=0, le=MAX_EPOCH)]
PlantTime = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    plant_id: Name
    seq: Seq
    t_s: PlantTime


class Measurement(_Message):
    """Measured values of sample `seq` at plant time `t_s` (a dropped-out sensor is absent).
    `wall_time` (Unix seconds at publication) lets a receiver check staleness. `inputs`, where the
    plant side sends them, are the read-backs of the manipulated inputs: the values its output blocks
    held over the plant step that ended at t_s (after their range clip and rate limit, before any
    actuator fault), so a controller steps its estimator and its rate limit from what was applied.
    `forecast`, optional: per measured disturbance, the values expected at the next samples (t_s + T,
    t_s + 2T, …); a controller holds a disturbance at its reading beyond (and without) them."""

    values: Values
    wall_time: FiniteFloat | None = None
    inputs: Values | None = None
    forecast: dict[Name, Annotated[list[FiniteFloat], Field(max_length=1000)]] | None = None


class Truth(_Message):
    """Ground truth of sample `seq`: noise- and fault-free outputs at t_s, and the true inputs and
    disturbances in force over the interval that ended at t_s."""

    outputs: Values
    inputs: Values
    disturbances: Values


class Command(_Message):
    """Input values from a controller `source`; `seq`/`t_s` are those of the sample it answers."""

    values: Values
    source: Name
    # The commander's epoch in a hot-standby pair (service.availability.redundancy); None: a single service,
    # which a plant adapter treats as epoch 0. A plant applies only epoch ≥ the newest it applied.
    epoch: Epoch | None = None
    # The sending instance of a pair (its [redundancy] instance); None: a single service. The plant
    # counts steps in which one epoch's commands came from two instances (two commanders).
    instance: Name | None = None


class Proposal(_Message):
    """What a controller in commissioning would command (apc/<id>/proposed, one per scan with a sample):
    nothing of it goes to the plant. `seq`/`t_s` are those of the sample it answers."""

    values: Values = Field(description="the proposed command per MV (within its limits)")
    applied: Values | None = Field(None, description="the plant's read-backs it started from")
    mv_targets: Values = Field(description="per MV: where the plan ends (held from the end of the control "
                               "horizon on)")
    cv_targets: Values = Field(description="per CV: the prediction at the end of the horizon under the plan")
    setpoints: Values = Field(description="per CV: the setpoint in force")
    source: Name


class StaleCommand(BaseModel):
    """What a plant adapter publishes when it refuses a command of an older epoch than the newest
    it applied (plant/<id>/stale): a commander that sees it with a newer epoch than its own steps down."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    plant_id: Name
    seq: Seq = Field(description="the refused command's seq")
    epoch: Epoch = Field(description="the refused command's epoch")
    newest_epoch: Epoch = Field(description="the newest epoch applied")


M = TypeVar("M", bound=BaseModel)


class WireError(ValueError):
    """A payload that could not be decoded; `reason` is one of REASONS."""

    REASONS = ("size", "json", "non_finite", "schema")

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def encode(msg: BaseModel) -> bytes:
    return msg.model_dump_json(exclude_none=True).encode()


def decode(model: type[M], payload: bytes | bytearray | memoryview) -> M:
    """Parse and validate a payload as `model`; raise WireError with a reason on any problem."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("size", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        return model.model_validate_json(bytes(payload))
    except ValidationError as err:
        errors = err.errors()
        types = {e["type"] for e in errors}
        first = errors[0]
        detail = f"{'.'.join(map(str, first['loc'])) or '<root>'}: {first['msg']}"
        if "json_invalid" in types or "json_type" in types:
            raise WireError("json", detail) from None
        if "finite_number" in types:
            raise WireError("non_finite", detail) from None
        raise WireError("schema", detail) from None


@dataclass(frozen=True)
class Keys:
    """Key expressions of one plant id, under an optional namespace prefix (default none)."""

    plant_id: str
    prefix: str = ""

    def __post_init__(self) -> None:
        if not self.plant_id or any(c in self.plant_id for c in "/*$?#@ "):
            raise ValueError(f"plant_id: {self.plant_id!r} must be non-empty without / * $ ? # @ or spaces")

    def _key(self, *parts: str) -> str:
        return "/".join(p for p in (self.prefix.strip("/"), *parts) if p)

    @property
    def meas(self) -> str:
        return self._key("plant", self.plant_id, "meas")

    @property
    def truth(self) -> str:
        return self._key("plant", self.plant_id, "truth")

    @property
    def cmd(self) -> str:
        return self._key("plant", self.plant_id, "cmd")

    @property
    def plant_alive(self) -> str:
        """The emulator's liveliness token."""
        return self._key("plant", self.plant_id, "alive")

    @property
    def events(self) -> str:
        return self._key("apc", self.plant_id, "events")

    @property
    def status(self) -> str:
        return self._key("apc", self.plant_id, "status")

    @property
    def ops(self) -> str:
        """The operator's request key (kept from before roles: `ops_for("operator")` is the same role)."""
        return self._key("apc", self.plant_id, "ops")

    def ops_for(self, role: str) -> str:
        """The request key of one role (service.scan.requests.Role): apc/<id>/ops/<role>."""
        return self._key("apc", self.plant_id, "ops", role)

    @property
    def proposed(self) -> str:
        """What the controller would command, while it is commissioning (`Proposal`, one per scan)."""
        return self._key("apc", self.plant_id, "proposed")

    @property
    def apc_alive(self) -> str:
        """The service's liveliness token."""
        return self._key("apc", self.plant_id, "alive")

    # -- a hot-standby pair (service.availability.redundancy, docs/availability.md) ----------------------------

    @property
    def primary(self) -> str:
        """The liveliness token of the pair's primary (the instance that commands)."""
        return self._key("apc", self.plant_id, "primary")

    @property
    def instance(self) -> str:
        """Each instance's liveliness token (apc/<id>/instance/<name>): two instances of one name are refused."""
        return self._key("apc", self.plant_id, "instance")

    @property
    def retained(self) -> str:
        """The primary's retained state, every scan (service.availability.redundancy.Replica)."""
        return self._key("apc", self.plant_id, "retained")

    @property
    def standby_status(self) -> str:
        """The standby's status (the primary answers `status`; a standby never answers ops)."""
        return self._key("apc", self.plant_id, "standby", "status")

    @property
    def standby_sync(self) -> str:
        """The standby's acknowledgement of a replica (an accepted request waits for it)."""
        return self._key("apc", self.plant_id, "standby", "sync")

    @property
    def stale(self) -> str:
        """The plant's notice of a refused command of an older epoch (StaleCommand)."""
        return self._key("plant", self.plant_id, "stale")

    @property
    def plant_status(self) -> str:
        """The emulator's counters (a queryable): commands applied, stale epochs refused."""
        return self._key("plant", self.plant_id, "status")


@dataclass(frozen=True)
class FleetKeys:
    """Key expressions of one `apc serve` process hosting a fleet of controllers (its name)."""

    name: str
    prefix: str = ""

    def __post_init__(self) -> None:
        Keys(self.name)  # the same rule as a plant id

    def _key(self, *parts: str) -> str:
        return "/".join(p for p in (self.prefix.strip("/"), "apc-fleet", self.name, *parts) if p)

    @property
    def status(self) -> str:
        return self._key("status")

    @property
    def ops(self) -> str:
        return self._key("ops")

    @property
    def alive(self) -> str:
        return self._key("alive")
