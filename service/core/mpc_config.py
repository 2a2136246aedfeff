"""The MPC's tuning and limits as an operator and an engineer set them (`MpcConfig`, absolute engineering
units, validated), and resolved against a model into deviation-variable arrays (`MpcProblem`); the paper's
CSTH and Shell-problem tunings. service.core.mpc builds the controller from an `MpcProblem`."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from apc_common.model import InnovationsModel
from service.core.divergence import GuardConfig
from service.core.estimator import DEFAULT_Q_DISTURBANCE, Formulation
from service.core.qp import QpProblem
from service.core.qpsolvers import QpSolverName

# Qβ (SSMPC-A, -B) / Qη (SSMPC-C) for the CSTH with the shipped model: the lowest mean J of the
# regulatory run over 20 seeds in a sweep of decades (REPORT.md, SSMPC tuning study). CMPC has none.
CSTH_Q_DISTURBANCE = {Formulation.CMPC: DEFAULT_Q_DISTURBANCE, Formulation.SSMPC_A: 1e-4,
                      Formulation.SSMPC_B: 1e-3, Formulation.SSMPC_C: 1e-6}


class MpcConfig(BaseModel):
    """Controller tuning and limits, in engineering units (absolute, not deviation).

    Vectors are per output (we, setpoint_filter, y_low, y_high) or per input (wu, ws,
    u_low, u_high, du_max); `None` in a limit vector means "no limit" for that signal.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    formulation: Formulation = Formulation.CMPC
    prediction_horizon: int = Field(150, ge=1, le=1000)
    control_horizon: int = Field(10, ge=1, le=200)
    we: list[float] = Field(description="output error weights (diagonal of WE)")
    wu: list[float] = Field(description="move weights (diagonal of WU)")
    ws: list[float] | None = Field(None, description="weights on u − us (diagonal of WS); None = 0")
    setpoint_filter: list[float] | None = Field(None, description="first-order filter α per output, 0 ≤ α < 1")
    q_disturbance: float = Field(DEFAULT_Q_DISTURBANCE, gt=0, description="Qβ or Qη (× I)")
    u_low: list[float | None] | None = None
    u_high: list[float | None] | None = None
    du_max: list[float | None] | None = Field(None, description="|Δu| ≤ du_max per scan")
    y_low: list[float | None] | None = None
    y_high: list[float | None] | None = None
    slack_linear: float = Field(1e3, gt=0, description="exact penalty on output-limit violation")
    slack_quadratic: float = Field(1e2, ge=0)
    solver: QpSolverName = Field("daqp", description="daqp: exact dense active-set (default); osqp: ADMM")
    max_iter: int = Field(4000, ge=1, description="iteration limit of the solver")
    eps: float = Field(1e-5, gt=0, description="OSQP absolute and relative tolerance (daqp: exact, unused)")
    guard: GuardConfig = Field(default_factory=GuardConfig,
                               description="the divergence guard (service.core.divergence)")

    @model_validator(mode="after")
    def _check(self) -> MpcConfig:
        if self.control_horizon > self.prediction_horizon:
            raise ValueError("control_horizon: must not exceed prediction_horizon")
        for name in ("we", "wu", "ws"):
            w = getattr(self, name)
            if w is not None and any(not math.isfinite(x) or x < 0 for x in w):
                raise ValueError(f"{name}: weights must be finite and ≥ 0")
        if self.setpoint_filter is not None and any(not 0 <= a < 1 for a in self.setpoint_filter):
            raise ValueError("setpoint_filter: each α must satisfy 0 ≤ α < 1")
        if self.du_max is not None and any(d is not None and d <= 0 for d in self.du_max):
            raise ValueError("du_max: rate limits must be positive")
        for lo_name, hi_name in (("u_low", "u_high"), ("y_low", "y_high")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if lo is not None and hi is not None and len(lo) == len(hi):
                for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
                    if a is not None and b is not None and a > b:
                        raise ValueError(f"{lo_name}[{i}]: {a} above {hi_name}[{i}] {b}")
        return self

    def check_sizes(self, m: int, r: int) -> None:
        """Raise ValueError naming the field whose length does not fit an m-input, r-output model."""
        for name, size in (("we", r), ("wu", m), ("ws", m), ("setpoint_filter", r), ("u_low", m),
                           ("u_high", m), ("du_max", m), ("y_low", r), ("y_high", r)):
            v = getattr(self, name)
            if v is not None and len(v) != size:
                raise ValueError(f"{name}: {len(v)} entries, the model has {size}")

    @classmethod
    def csth(cls, **overrides: object) -> MpcConfig:
        """The paper's CSTH tuning (p 150, q 10, WE diag(0.1, 1), WU diag(0.5, 0.6), WS 0).

        The paper ran it unconstrained; the input limits here are the transmitter
        range 4–20 mA, so that nothing outside the hardware range is ever commanded.
        Qβ / Qη per formulation (`CSTH_Q_DISTURBANCE`) rather than the paper's 1e-5 I for all:
        with our identified model the paper's value left SSMPC-B worse than CMPC on
        temperature in the regulatory run (REPORT.md, the SSMPC tuning study).
        """
        formulation = Formulation(overrides.get("formulation", Formulation.CMPC))
        base = dict(prediction_horizon=150, control_horizon=10, we=[0.1, 1.0], wu=[0.5, 0.6],
                    q_disturbance=CSTH_Q_DISTURBANCE[formulation], u_low=[4.0, 4.0], u_high=[20.0, 20.0])
        return cls(**(base | overrides))

    @classmethod
    def scp(cls, **overrides: object) -> MpcConfig:
        """The paper's Shell-problem tuning and limits (deviation variables, nominal 0)."""
        base = dict(prediction_horizon=40, control_horizon=10, we=[1.0, 1.0, 0.0], wu=[1.5, 0.15, 1.5],
                    u_low=[-0.5] * 3, u_high=[0.5] * 3, du_max=[0.05] * 3,
                    y_low=[-0.5, None, -0.5], y_high=[0.5, None, None])
        return cls(**(base | overrides))


def _vector(values: list[float | None] | None, size: int, missing: float, offset: np.ndarray) -> np.ndarray:
    """Limit vector in deviation variables; None entries become ±infinity."""
    if values is None:
        return np.full(size, missing)
    return np.array([missing if v is None else v for v in values], dtype=float) - offset


class MpcProblem(QpProblem):
    """A configuration resolved against a model: deviation-variable arrays."""

    @classmethod
    def from_config(cls, cfg: MpcConfig, model: InnovationsModel,
                    limitable: np.ndarray | None = None) -> MpcProblem:
        """`limitable`: the outputs whose limits may be set at run time (`QpProblem.limitable`)."""
        m, r = model.m, model.r
        cfg.check_sizes(m, r)
        zeros_m = np.zeros(m)
        return cls(
            p=cfg.prediction_horizon, q=cfg.control_horizon,
            we=np.asarray(cfg.we, float), wu=np.asarray(cfg.wu, float),
            ws=np.zeros(m) if cfg.ws is None else np.asarray(cfg.ws, float),
            alpha=np.zeros(r) if cfg.setpoint_filter is None else np.asarray(cfg.setpoint_filter, float),
            u_low=_vector(cfg.u_low, m, -np.inf, model.u0), u_high=_vector(cfg.u_high, m, np.inf, model.u0),
            du_max=_vector(cfg.du_max, m, np.inf, zeros_m),
            y_low=_vector(cfg.y_low, r, -np.inf, model.y0), y_high=_vector(cfg.y_high, r, np.inf, model.y0),
            slack_linear=cfg.slack_linear, slack_quadratic=cfg.slack_quadratic,
            solver=cfg.solver, max_iter=cfg.max_iter, eps=cfg.eps, limitable=limitable,
        )
