"""FTCS parameters (`FtcsConfig`): window, significance levels, hypotheses, the rules beyond
METHOD.md §4 and the compensation bounds, with the paper's presets. Extra fields are rejected;
docs/ftcs.md explains each."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, field_validator

from service.core.ftcs.bounds import parse_bound
from service.core.ftcs.locations import parse_location


class FtcsConfig(BaseModel):
    """FDI parameters. `enabled`: hypotheses to test ("sensor:<name>", "actuator:<name>",
    "disturbance:<name>"); None means every sensor and actuator, plus every innovation
    channel when `disturbance_hypothesis` is on; a list that names no disturbance gets every
    innovation channel added when `disturbance_hypothesis` is on; [] means detection only."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    window: int = Field(100, ge=1, description="N: the FCT window is N+1 innovations")
    alpha_fdt: float = Field(0.2, gt=0, lt=1)
    alpha_fct: float = Field(0.01, gt=0, lt=1)
    alpha_isolation: float = Field(0.01, gt=0, lt=1, description="isolation significance of max T vs χ²(1)")
    disturbance_hypothesis: bool = False
    refine: bool = Field(True, description="after an isolation, keep refining its size: the ML estimate "
                         "over all innovations since the onset, applied after each further window until its "
                         "standard error is below refinement_precision of the estimate or the window since the "
                         "onset reaches refinement_max_windows (service/ftcs/refinement.py)")
    refinement_precision: float = Field(0.025, gt=0, lt=1, description="a refinement stops once the "
                                        "estimate's standard error is at most this fraction of |estimate|")
    refinement_max_windows: int = Field(10, ge=1, description="a refinement stops once the window since "
                                        "the fault's onset is this many windows N long")
    separation: bool = Field(True, description="also require the best hypothesis to beat the runner-up "
                             "by the isolation threshold (T₁ − T₂); off: the paper's argmax alone")
    confirmation: Literal["chi2", "chi2_or_glr"] = Field(
        "chi2_or_glr", description="chi2: the FCT as METHOD.md §4 states it (Σ ε over the window against "
        "δ); chi2_or_glr: also confirm when the largest GLR statistic over the window (its first "
        "innovation left out) exceeds χ²₁ at αFCT/H, H the number of hypotheses (Bonferroni), so the "
        "false-confirmation rate stays ≤ 2 αFCT while faults whose signature the predictor absorbs "
        "within the window are still found (docs/ftcs.md)")
    onset_confirmation: bool = Field(True, description="also confirm a window whose test fails when the GLR "
                                     "maximised over onsets inside it (and the hypotheses) exceeds χ²₁ at "
                                     "αFCT/(H·onsets) (Bonferroni): a fault that begins inside a false alarm's "
                                     "window is then watched from its onset instead of lost (docs/ftcs.md)")
    interval: Literal["model", "sandwich"] = Field(
        "sandwich", description="standard error of every estimate: model = 1/√C (the Cramér–Rao bound of the "
        "model's white innovations); sandwich = the larger of that and the variance the innovations' running "
        "autocovariances give (service/ftcs/intervals.py)")
    interval_memory_windows: int = Field(100, ge=1, description="the sandwich's autocovariances: plain average "
                                         "over this many windows, then forgetting with it")
    reclassify: bool = Field(True, description="with the disturbance hypothesis: at each refinement step of a "
                             "sensor compensation, withdraw it when the disturbance on the same channel explains "
                             "the innovations since the onset better by the isolation threshold, and make the "
                             "disturbance's offset instead (compensation_withdrawn, fault_isolated)")
    enabled: list[str] | None = None
    compensation_bounds: dict[str, StrictFloat] = Field(
        default_factory=dict, description="largest |cumulative compensation| per location, \"sensor:<output>\" "
        "or \"actuator:<input>\", in engineering units of the deviation; an isolation or refinement "
        "that would go beyond it is not compensated but raises compensation_beyond_bound; a location "
        "without one is unbounded (service/ftcs/bounds.py: default_compensation_bounds); numbers only, "
        "not true or \"4\"")

    @field_validator("enabled")
    @classmethod
    def _locations(cls, v: list[str] | None) -> list[str] | None:
        for loc in v or []:
            parse_location(loc)
        if v is not None and len(set(v)) != len(v):
            raise ValueError("locations must be unique")
        return v

    @field_validator("compensation_bounds")
    @classmethod
    def _bounds(cls, v: dict[str, float]) -> dict[str, float]:
        for key, bound in v.items():
            parse_bound(key, bound)
        return v

    @classmethod
    def csth(cls, **overrides: Any) -> FtcsConfig:
        """The paper's CSTH settings: N 100, αFDT 0.2, αFCT 0.01, the paper's hypotheses (the
        disturbance hypothesis removes the regulatory run's false alarms but classifies many
        steam-valve biases as disturbances: docs/ftcs.md, Limitations)."""
        return cls(**{"window": 100, "alpha_fdt": 0.2, "alpha_fct": 0.01, **overrides})

    @classmethod
    def scp(cls, **overrides: Any) -> FtcsConfig:
        """The paper's Shell control problem settings: N 50, αFDT 0.75, αFCT 0.01."""
        return cls(**{"window": 50, "alpha_fdt": 0.75, "alpha_fct": 0.01, **overrides})
