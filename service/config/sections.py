"""The sections of the service configuration that the layers above the numeric core own: [fallback],
[eventlog], [limits], [alarms], [redundancy], [rerun]. Plain data: each policy (service.scan.limits,
service.scan.alarms, service.availability, service.edge.traces) imports its section from here, so the
configuration never imports a policy. The controller's and the FTCS's sections are the core's own
(service.core.mpc.MpcConfig, service.core.ftcs.FtcsConfig); [zenoh] is apc_common.zenoh_settings."""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class FallbackPolicy(BaseModel):
    """What to do when measurements are missing or invalid."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    after_scans: int = Field(3, ge=1, description="bad scans in a row before fallback")
    action: Literal["hold", "ramp"] = "hold"
    safe_outputs: dict[str, float] = Field(default_factory=dict, description="ramp targets per input")
    ramp_per_scan: float = Field(0.1, gt=0, description="largest change per scan while ramping")
    recover: Literal["auto", "operator"] = "auto"
    recover_after_scans: int = Field(5, ge=1, description="healthy scans in a row before auto returns")


class EventLogSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    max_bytes: int = Field(10_000_000, ge=1000)
    keep: int = Field(10, ge=1)



class VariableLimitsConfig(BaseModel):
    """`[limits.variables.<name>]`: bounds on what may be set at run time for one CV or MV."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    engineering_low: float | None = Field(None, description="lowest limit an engineer may set (default: the "
                                          "configured controller limit)")
    engineering_high: float | None = None
    operator_low: float | None = Field(None, description="lowest limit an operator may set (default: "
                                       "engineering_low)")
    operator_high: float | None = None
    ramp_per_scan: float | None = Field(None, gt=0, description="largest move of a limit in force per scan, "
                                        "in the variable's units (default: ramp_fraction_per_scan × span)")


class LimitsSection(BaseModel):
    """`[limits]`: run-time limits and per-variable control."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    variables: dict[str, VariableLimitsConfig] = Field(default_factory=dict)
    ramp_fraction_per_scan: float = Field(0.01, gt=0, le=1, description="default ramp per scan: this fraction "
                                          "of the variable's engineering span (0.01: a full-span change in 100 "
                                          "scans)")
    auto_take_out: bool = Field(False, description="a compensation beyond its bound on sensor:<cv> takes that "
                                "CV out of the controller, on actuator:<mv> that MV out of service")



class CvDataPolicy(BaseModel):
    """`[bad_data.cvs.<name>]`: one CV's handling of bad readings (unset fields: `[bad_data]`'s)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    critical: bool = Field(False, description="a bad reading of this CV makes the whole sample invalid (the "
                           "controller falls back after [fallback] after_scans such scans), as for every CV "
                           "before per-variable bad data")
    bad_scans_allowed: int | None = Field(None, ge=0)
    good_scans: int | None = Field(None, ge=1)


class BadDataSection(BaseModel):
    """`[bad_data]`: a reading that is missing, non-finite, outside its range or a NAMUR failure signal.
    A CV rides on its prediction for `bad_scans_allowed` scans, then is taken out of the controller
    (`variable_taken_out`, an alarm) until `good_scans` good readings in a row bring it back
    (`variable_restored`); a measured disturbance is held at its last good reading at once
    (`feedforward_held`, an alarm) until `good_scans` good ones (`feedforward_resumed`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    bad_scans_allowed: int = Field(5, ge=0, description="scans a CV without a good reading stays in the "
                                   "controller on its prediction")
    good_scans: int = Field(10, ge=1, description="good readings in a row before a CV or disturbance is back")
    cvs: dict[str, CvDataPolicy] = Field(default_factory=dict, description="per CV")

    def policy(self, name: str) -> tuple[bool, int, int]:
        """(critical, bad_scans_allowed, good_scans) of one CV."""
        cv = self.cvs.get(name, CvDataPolicy())
        allowed = self.bad_scans_allowed if cv.bad_scans_allowed is None else cv.bad_scans_allowed
        return cv.critical, allowed, self.good_scans if cv.good_scans is None else cv.good_scans


class ReadbackSection(BaseModel):
    """`[readback]`: an MV whose read-back (Measurement.inputs) departs from the command by more than its
    tolerance for `mismatch_scans` scans in a row in auto (the DCS took it back, or stopped applying it) is
    taken out of service, held, with an alarm (`readback_mismatch`). Only the MVs named are checked."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    tolerance: dict[str, Annotated[float, Field(gt=0)]] = Field(
        default_factory=dict, description="per MV, engineering units: above the plant's own rate limit per "
        "scan (its output block follows the command within a scan)")
    mismatch_scans: int = Field(5, ge=1, description="scans in a row beyond the tolerance")


AlarmPriority = Literal[1, 2, 3]


class AlarmsConfig(BaseModel):
    """The `[alarms]` section. Its sources are those of the alarm table (service.scan.alarms.SOURCES),
    which checks the names when the controller is built."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    priority: dict[str, AlarmPriority] = Field(
        default_factory=dict, description="priority per source (1 highest), over the source's default")
    max_shelve_s: float = Field(8 * 3600.0, gt=0, description="longest shelve an operator may ask for (a shift)")
    watchdog_return_scans: int = Field(3, ge=1, description="scans done without a stall before the watchdog "
                                       "alarm returns")
    scan_error_return_scans: int = Field(3, ge=1, description="scans done without an error before the scan "
                                         "error alarm returns")
    suppress_in_manual: list[str] | None = Field(
        None, description="sources not annunciated while the controller is in manual (default: each source's own)")


InstanceName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]


class RedundancySettings(BaseModel):
    """The [redundancy] table of the service configuration (`--redundancy auto` sets `mode`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["single", "auto"] = Field("single", description="single: no pair (as before); auto: one of "
                                            "a hot-standby pair, primary or standby as the other allows")
    instance: InstanceName = Field(default_factory=lambda: _host_name(),
                                   description="this instance's name (default: the host name); the two must differ")
    startup_wait_s: float = Field(2.0, gt=0, description="how long (wall-clock s) a starting instance listens "
                                  "for a primary before it takes the role itself")
    hot_state_periods: float = Field(10.0, gt=0, description="a takeover continues the mode in force (no "
                                     "fallback) only from a replica received within this many periods (and "
                                     "with every sample since it in hand)")
    sync_wait_s: float = Field(0.5, gt=0, description="how long an accepted operator request waits for the "
                               "standby's acknowledgement before it is answered")
    defer_start_s: float = Field(0.0, ge=0, description="at start, how much longer than startup_wait_s to listen "
                                 "for a primary: a site's host that the controller does not prefer defers to the one "
                                 "it does (docs/deploy.md, A site)")


def _host_name() -> str:
    name = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname())[:64]
    return name or "apc"



class RerunSettings(BaseModel):
    """The [rerun] table of the service configuration. Any combination of sinks may be on.
    With `file_max_bytes` the file is written as numbered parts `<stem>.<n>.rrd` next to `file`,
    a new part begun once the current one reaches that size, and only the newest `keep_files`
    parts kept; without it `file` itself is written."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    application_id: str = Field("apc", min_length=1)
    recording_id: str | None = None
    file: Path | None = None
    file_max_bytes: int | None = Field(None, gt=0)
    keep_files: int = Field(5, ge=1)
    # Scans per flush to the file: each flush writes one chunk per entity, so batching many
    # scans keeps the file small (about 30 kB per flush); it is also what a crash can lose.
    file_flush_scans: int = Field(30, ge=1)
    connect_grpc: str | None = None
    serve_web: bool = False
    web_port: int = Field(9090, ge=1, le=65535)
    grpc_port: int = Field(9876, ge=1, le=65535)
    # What the served gRPC server buffers for late viewers; the oldest data goes first.
    server_memory_limit: str = "512MiB"
    queue_max: int = Field(1000, ge=1)

    @model_validator(mode="after")
    def _check(self) -> RerunSettings:
        if self.file_max_bytes is not None and self.file is None:
            raise ValueError("file_max_bytes: set only together with file")
        if self.serve_web and self.web_port == self.grpc_port:
            raise ValueError("web_port: must differ from grpc_port")
        return self

    def with_file(self, file: Path) -> RerunSettings:
        """These settings with the file sink (also) writing `file`; the other sinks unchanged."""
        return RerunSettings.model_validate(self.model_dump(exclude_unset=True) | {"file": file})



class ModelQualitySection(BaseModel):
    """`[kpi.model_quality]`: the model-quality watch (service.scan.kpi.watch, docs/kpi.md)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    block_scans: int | None = Field(None, ge=10, description="samples per block: the tests run at each block's "
                                    "end (None: one settling time of the model, ln 0.05 / ln ρ(Φ) samples)")
    window_blocks: int = Field(32, ge=2, description="blocks the tests look back over")
    min_blocks: int = Field(4, ge=2, description="blocks with usable samples before the tests judge at all")
    settle_scans: int | None = Field(None, ge=0, description="samples left out after a fault, a compensation "
                                     "reset, a fallback, a guard trip or a gap in the data (None: 2 settling "
                                     "times)")
    tolerance: float = Field(0.15, gt=0, description="a hypothesis is degraded when its gain is off by more "
                             "than this fraction of the model's, with confidence `alpha`")
    alpha: float = Field(0.01, gt=0, lt=0.5, description="false-alarm probability of one evaluation over "
                         "every hypothesis (Bonferroni)")
    confirm: int = Field(2, ge=1, description="evaluations in a row that must agree before the alarm is "
                         "raised or returns")
    whiteness_lags: int = Field(20, ge=1, description="lags of the Ljung–Box and cross-correlation diagnostics")


class KpiSection(BaseModel):
    """`[kpi]`: the performance figures over rolling windows (service.scan.kpi, docs/kpi.md)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    bucket_s: float = Field(300.0, gt=0, le=3600.0, description="the windows move in steps of this many seconds (at "
                            "least one scan); a `kpi_snapshot` event summarises each step")
    snapshots: bool = Field(True, description="log a kpi_snapshot event per bucket (the shift report's data)")
    limit_on_fraction: float = Field(0.001, ge=0, description="at a limit: within this fraction of the "
                                     "variable's span of it (or beyond)")
    limit_off_fraction: float = Field(0.01, ge=0, description="and no longer once this fraction of the span "
                                      "inside it (hysteresis)")
    delays: dict[str, int] = Field(default_factory=dict, description="an output's delay in samples for its "
                                   "Harris index, over the one read from the model")
    model_quality: ModelQualitySection = Field(default_factory=ModelQualitySection)

    @model_validator(mode="after")
    def _check(self) -> KpiSection:
        if self.limit_off_fraction < self.limit_on_fraction:
            raise ValueError("limit_off_fraction: must be at least limit_on_fraction (hysteresis)")
        bad = [name for name, d in self.delays.items() if d < 1]
        if bad:
            raise ValueError(f"delays.{bad[0]}: a delay is at least 1 sample")
        return self
