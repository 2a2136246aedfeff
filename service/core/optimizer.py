"""The steady-state economic layer: each scan, targets (u_ss, y_ss) for every MV and CV, which the dynamic
MPC then tracks (its setpoint is y_ss, WS pulls its inputs to u_ss). Pure, no I/O; docs/optimizer.md.

From the model's steady-state gains G and the offset c the estimator's disturbance states carry (the same
offset-free prediction the MPC uses, on the compensated measurement), y = G u + c. The layer solves the
lexicographic problem of service.core.lexicographic: MV limits hard; CV limits and setpoints held in rank
order (1 = given up last; weighted L2 within a rank, by each CV's concern); then the economics: a linear
cost per MV and CV (per engineering unit at steady state; negative maximises), a quadratic pull of MVs to
their resting values, and a small pull toward the previous target. A deadband (a fraction of each MV's
span) keeps the MV targets where they are while the optimum moves less than that, so noise does not move
them; the CV targets are the optimum's.

Everything inside is in deviation variables and true inputs (command + actuator compensation, as the MPC
plans); what the status shows is absolute, and an MV target is a command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.core.lexicographic import KINDS, LexicographicSolver, RankedProblem, RankedSolution

# What a constraint without a rank in `ranks` gets: limits are given up after setpoints.
DEFAULT_RANKS = {"low": 1, "high": 1, "setpoint": 2}
# A relaxation that has been 0 this many scans in a row has ended (its event and its alarm's return): a
# conflict at the edge of feasibility comes and goes with the noise, and must not flood the log.
RELAXATION_RETURN_SCANS = 5
State = Literal["at_low", "at_high", "free", "relaxed", "at_setpoint", "held"]


# The largest |cost| per engineering unit: beyond it the economics drown the ranked relaxations' and the pulls'
# weights in the QP's objective (a cost of 1e308 overflowed, the layer's every solve failed and the MPC held
# its command each scan). service.scan.requests keeps the same bound for set_optimizer (tests/test_tables.py).
MAX_COST = 1e6
Cost = Annotated[float, Field(ge=-MAX_COST, le=MAX_COST)]


class OptimizerConfig(BaseModel):
    """`[optimizer]`: the steady-state economic layer (docs/optimizer.md). Names are the model's signal names;
    `service.scan.checks` checks them against the model and the controller."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    costs: dict[str, Cost] = Field(default_factory=dict, description="linear cost per MV or CV, per engineering "
                                   "unit at steady state (negative: maximise; |cost| ≤ 1e6)")
    resting: dict[str, float] = Field(default_factory=dict, description="resting value per MV (engineering units)")
    resting_weight: float = Field(1.0, ge=0, description="weight of ((u − resting) / span)² per MV with a resting "
                                  "value")
    previous_weight: float = Field(1e-3, gt=0, le=1e6, description="weight of ((u − previous target) / span)²: "
                                   "targets do not jump between equally good points, and the problem has one "
                                   "optimum")
    ranks: dict[str, int] = Field(default_factory=dict, description='"<cv>:low", "<cv>:high", "<cv>:setpoint" → '
                                  "rank, 1 = given up last (default: limits 1, setpoints 2)")
    zone: list[str] = Field(default_factory=list, description="CVs held within their limits only (no setpoint)")
    concern: dict[str, float] = Field(default_factory=dict, description="per CV: the relaxation that counts as one "
                                      "unit within its rank (engineering units; default 1)")
    deadband: float = Field(0.0, ge=0, lt=1, description="MV targets move only when the optimum moves more than "
                            "this fraction of an MV's span")

    @field_validator("ranks")
    @classmethod
    def _rank_keys(cls, ranks: dict[str, int]) -> dict[str, int]:
        for key, rank in ranks.items():
            name, _, kind = key.rpartition(":")
            if not name or kind not in KINDS:
                raise ValueError(f"{key!r}: a rank is for '<cv>:low', '<cv>:high' or '<cv>:setpoint'")
            if not 1 <= rank <= 99:
                raise ValueError(f"{key!r}: rank {rank} outside 1 … 99 (1 = given up last)")
        return ranks

    @field_validator("concern")
    @classmethod
    def _positive(cls, concern: dict[str, float]) -> dict[str, float]:
        for name, value in concern.items():
            if not value > 0:
                raise ValueError(f"{name!r}: concern must be positive, got {value}")
        return concern


class OptimizerStatus(BaseModel):
    """The layer in the service's status (`optimizer`; null: none configured). Values absolute, an MV target a
    command; the field names are relied on."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool
    costs: dict[str, float] = Field(description="the costs in force, per MV or CV")
    ranks: dict[str, int] = Field(description='the ranks in force, "<cv>:<low|high|setpoint>" → rank')
    now: dict[str, float] = Field(description="per MV and CV: the last command and the compensated measurement")
    targets: dict[str, float] = Field(description="per MV and CV: the steady-state target the MPC tracks")
    optimum: dict[str, float] = Field(description="per MV and CV: this scan's lexicographic optimum (the MV "
                                      "targets stay within the deadband of it)")
    state: dict[str, State] = Field(description="per MV and CV: at_low, at_high, free, relaxed, at_setpoint, held")
    relaxed: dict[str, float] = Field(description='"<cv>:<low|high|setpoint>" → how far it is given up')
    shadow_prices: dict[str, float] = Field(description='"<name>:<low|high|setpoint>" → objective gained per unit '
                                            "of relaxation (0: not binding)")
    objective_now: float | None = Field(description="Σ cost × value at the last command and compensated "
                                        "measurement")
    objective_at_target: float | None = Field(description="Σ cost × value at the targets")
    offset: dict[str, float] = Field(description="per CV: c in y = G u + c, the estimator's steady-state offset")
    deadband_held: bool = Field(description="the MV targets were kept (the optimum moved less than the deadband)")
    qps: int = Field(description="QPs the last solve took (1: every constraint held)")
    failures: int = Field(description="solves that failed (a defect; the targets were kept)")


class RelaxationStarted(BaseModel):
    """The steady-state layer gave up a ranked CV limit or setpoint (docs/optimizer.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    t_s: float = Field(description="plant time of the last valid sample when the event happened")
    scan: int = Field(description="the service's scan count")
    operator_visible: Literal[True] = True
    kind: Literal["relaxation_started"] = "relaxation_started"
    level: Literal["WARN"] = "WARN"
    constraint: str = Field(description='"<cv>:<low|high|setpoint>"')
    rank: int = Field(description="its rank (1 = given up last); the alarm's priority follows it")
    amount: float = Field(description="how far it is given up (engineering units)")


class RelaxationEnded(BaseModel):
    """A relaxation ended: the constraint is held again (or the layer or the CV was taken out)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    t_s: float = Field(description="plant time of the last valid sample when the event happened")
    scan: int = Field(description="the service's scan count")
    operator_visible: Literal[True] = True
    kind: Literal["relaxation_ended"] = "relaxation_ended"
    level: Literal["INFO"] = "INFO"
    constraint: str
    rank: int
    largest: float = Field(description="the largest relaxation while it lasted")


@dataclass
class _Relaxation:
    rank: int
    largest: float
    clear_scans: int = 0


def _span(low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """An MV's span for the pulls and the deadband: its limits' distance, 1 where a side has none."""
    span = high - low
    return np.where(np.isfinite(span) & (span > 0), span, 1.0)


class EconomicLayer:
    """Set up once from the configuration, the signal names, the steady-state gains G (r × m), the configured
    input limits (deviation; their span scales the pulls and the deadband) and the operating point."""

    def __init__(self, config: OptimizerConfig, outputs: tuple[str, ...], inputs: tuple[str, ...], g: np.ndarray,
                 u_low: np.ndarray, u_high: np.ndarray, u0: np.ndarray, y0: np.ndarray) -> None:
        self.config = config
        self.outputs, self.inputs = tuple(outputs), tuple(inputs)
        self.g, self.u0, self.y0 = g, u0, y0
        self.span = _span(u_low, u_high)
        rest = np.array([config.resting.get(n, math.nan) for n in inputs]) - u0
        self._rest = np.nan_to_num(rest)
        w_rest = np.where(np.isnan(rest), 0.0, config.resting_weight) / self.span**2
        self._w_rest, self._w_prev = w_rest, config.previous_weight / self.span**2
        self._two_w_prev = 2.0 * self._w_prev
        self._band, self._tol = config.deadband * self.span, 1e-9 * self.span
        self._solver = LexicographicSolver(g, np.diag(2.0 * (self._w_rest + self._w_prev)))
        self.zone_mask = np.array([n in config.zone for n in outputs])
        self._has_zone = bool(self.zone_mask.any())
        self._concern = np.array([config.concern.get(n, 1.0) for n in outputs])
        self.enabled = config.enabled
        self.set_costs(config.costs)
        self.set_ranks(config.ranks)
        self.published: np.ndarray | None = None  # the MV targets the MPC tracks (true inputs, deviation)
        self.last: RankedSolution | None = None
        self._last_problem: RankedProblem | None = None
        self._raw_now: tuple[np.ndarray, np.ndarray] | None = None  # last command, compensated outputs (deviation)
        self._bu = np.zeros(len(inputs))
        self.deadband_held = False
        self.failures = 0
        self._relaxations: dict[str, _Relaxation] = {}

    # -- run-time settings (checked by the caller: service.scan.operations) ---------------------------

    def set_costs(self, costs: dict[str, float]) -> None:
        """Costs by name (the others as they were; at start: 0)."""
        current = getattr(self, "costs", {})
        self.costs = {**current, **costs}
        self._c_u = np.array([self.costs.get(n, 0.0) for n in self.inputs])
        self._c_y = np.array([self.costs.get(n, 0.0) for n in self.outputs])
        self._linear_fixed = self._c_u + self.g.T @ self._c_y - 2.0 * self._w_rest * self._rest

    def set_ranks(self, ranks: dict[str, int]) -> None:
        """Ranks by "<cv>:<kind>" (the others as they were; at start: `DEFAULT_RANKS`)."""
        current = getattr(self, "ranks", {f"{n}:{k}": DEFAULT_RANKS[k] for n in self.outputs for k in KINDS})
        self.ranks = {**current, **ranks}
        self._ranks = np.array([[self.ranks[f"{n}:{k}"] for k in KINDS] for n in self.outputs], dtype=int)

    def retained(self) -> dict[str, Any]:
        """What a restart keeps: the run-time settings (an engineer's changes)."""
        return {"enabled": self.enabled, "costs": dict(self.costs), "ranks": dict(self.ranks)}

    def restore(self, kept: dict[str, Any]) -> None:
        """The run-time settings of `retained`; names this configuration does not have are left out (the
        configuration wins)."""
        names = set(self.inputs) | set(self.outputs)
        self.enabled = bool(kept.get("enabled", self.enabled))
        self.set_costs({n: float(c) for n, c in (kept.get("costs") or {}).items() if n in names})
        self.set_ranks({k: int(v) for k, v in (kept.get("ranks") or {}).items() if k in self.ranks})

    def reset(self) -> None:
        """Forget the previous target (a return to auto: the next target is the optimum itself)."""
        self.published = None

    # -- the scan ----------------------------------------------------------------------------------

    def step(self, offset: np.ndarray, u_low: np.ndarray, u_high: np.ndarray, y_low: np.ndarray,
             y_high: np.ndarray, setpoint: np.ndarray, cv_on: np.ndarray, bu: np.ndarray, u_now: np.ndarray,
             y_now: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """One scan (deviations, true inputs): the targets (u_ss, y_ss) the MPC tracks, or None when the solve
        failed and there is no earlier target. `offset` = c; `u_low`, `u_high` the inputs' bounds in force
        (low = high: held); the CV limits and setpoints in force, `cv_on` the CVs in the controller; `bu` the
        actuator compensation; `u_now`, `y_now` the last command and the compensated outputs."""
        self._bu, self._raw_now = bu, (u_now, y_now)
        previous = self.published if self.published is not None else u_now + bu
        if not cv_on.all():  # a CV out of the controller: none of its constraints
            off = ~cv_on
            y_low, y_high, setpoint = np.where(off, -np.inf, y_low), np.where(off, np.inf, y_high), \
                np.where(off, np.nan, setpoint)
        if self._has_zone:
            setpoint = np.where(self.zone_mask, np.nan, setpoint)
        p = RankedProblem(offset, u_low, u_high, y_low, y_high, setpoint, self._ranks, self._concern,
                          self._linear_fixed - self._two_w_prev * previous)
        sol = self._solver.solve(p)
        # A solve that says optimal with a non-finite target is a failure too: the MPC must never track it.
        if not sol.ok or not math.isfinite(sum(sol.u.tolist()) + sum(sol.y.tolist())):
            self.failures += 1
            return None if self.published is None else (self.published, self.last.y if self.last else offset)
        self.last, self._last_problem = sol, p
        pub = self.published
        # Held while the optimum moves less than the deadband and the held target stays within the MV limits.
        self.deadband_held = pub is not None and bool(
            ((np.abs(sol.u - pub) <= self._band) & (pub >= u_low - self._tol) & (pub <= u_high + self._tol)).all())
        if not self.deadband_held:
            self.published = sol.u.copy()
        return self.published, sol.y

    def relaxation_events(self, t_s: float, scan: int, end_all: bool = False) -> list[Any]:
        """The relaxations that started or ended with the last step (`end_all`: every one in force ends: the
        layer was switched off)."""
        # Nothing given up, before or now: the usual scan (one QP solved means every constraint held).
        if not self._relaxations and (self.last is None or self.last.qps == 1 or not self.last.relaxed.any()):
            return []
        events: list[Any] = []
        amounts = {} if end_all or self.last is None else {
            f"{self.outputs[i]}:{KINDS[k]}": float(self.last.relaxed[i, k])
            for i, k in zip(*np.nonzero(self.last.relaxed), strict=True)}
        for key, amount in amounts.items():
            rank = int(self._ranks[self.outputs.index(key.rpartition(":")[0]), KINDS.index(key.rpartition(":")[2])])
            r = self._relaxations.get(key)
            if r is None:
                self._relaxations[key] = _Relaxation(rank, amount)
                events.append(RelaxationStarted(t_s=t_s, scan=scan, constraint=key, rank=rank, amount=amount))
            else:
                r.largest, r.clear_scans = max(r.largest, amount), 0
        for key, r in list(self._relaxations.items()):
            if key in amounts:
                continue
            r.clear_scans += 1
            if end_all or r.clear_scans >= RELAXATION_RETURN_SCANS:
                del self._relaxations[key]
                events.append(RelaxationEnded(t_s=t_s, scan=scan, constraint=key, rank=r.rank, largest=r.largest))
        return events

    # -- what people see -----------------------------------------------------------------------------

    @property
    def _now(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last command and compensated outputs, absolute (made when asked: the scan only keeps them)."""
        return None if self._raw_now is None else (self._raw_now[0] + self.u0, self._raw_now[1] + self.y0)

    def targets(self) -> tuple[np.ndarray, np.ndarray, float | None] | None:
        """The targets of the last step (MV commands, CVs; absolute) and objective_now; None before the first.
        The arrays of `status` without building it (a simulation records them every scan)."""
        if self.last is None or self.published is None:
            return None
        return (self.published - self._bu + self.u0, self.last.y + self.y0,
                None if self._now is None else self._objective(*self._now))

    def _objective(self, u_cmd_abs: np.ndarray, y_abs: np.ndarray) -> float:
        return float(self._c_u @ u_cmd_abs + self._c_y @ y_abs)

    def status(self) -> dict[str, Any]:
        """`OptimizerStatus` of the last step."""
        sol, p = self.last, self._last_problem
        if sol is None or p is None or self.published is None:
            return OptimizerStatus(enabled=self.enabled, costs=self.costs, ranks=self.ranks, now={}, targets={},
                                   optimum={},
                                   state={}, relaxed={},
                                   shadow_prices={}, objective_now=None, objective_at_target=None, offset={},
                                   deadband_held=False, qps=0, failures=self.failures).model_dump()
        u_target = self.published - self._bu + self.u0
        y_target = sol.y + self.y0
        now = None if self._now is None else self._objective(*self._now)
        return OptimizerStatus(
            enabled=self.enabled, costs=self.costs, ranks=self.ranks, now={} if self._now is None else
            self._named(*self._now), targets=self._named(u_target, y_target),
            optimum=self._named(sol.u - self._bu + self.u0, y_target), state=self._states(sol, p),
            relaxed={f"{self.outputs[i]}:{KINDS[k]}": float(sol.relaxed[i, k])
                     for i, k in zip(*np.nonzero(sol.relaxed), strict=True)},
            shadow_prices=self._shadow_prices(sol, p), objective_now=now,
            objective_at_target=self._objective(u_target, y_target),
            offset=dict(zip(self.outputs, map(float, p.offset), strict=True)), deadband_held=self.deadband_held,
            qps=sol.qps, failures=self.failures).model_dump()

    def _named(self, u: np.ndarray, y: np.ndarray) -> dict[str, float]:
        return {**dict(zip(self.inputs, map(float, u), strict=True)), **dict(zip(self.outputs, map(float, y),
                                                                                  strict=True))}

    def _states(self, sol: RankedSolution, p: RankedProblem) -> dict[str, State]:
        def at(v: float, lo: float, hi: float) -> State | None:
            tol = 1e-7 * max(1.0, abs(v))
            return "at_low" if v <= lo + tol else "at_high" if v >= hi - tol else None

        states: dict[str, State] = {}
        for j, name in enumerate(self.inputs):
            held = p.u_low[j] >= p.u_high[j]
            states[name] = "held" if held else at(sol.u[j], p.u_low[j], p.u_high[j]) or "free"
        for i, name in enumerate(self.outputs):
            if sol.relaxed[i].any():
                states[name] = "relaxed"
            else:
                states[name] = at(sol.y[i], p.y_low[i], p.y_high[i]) or (
                    "free" if np.isnan(p.setpoint[i]) else "at_setpoint")
        return states

    def _shadow_prices(self, sol: RankedSolution, p: RankedProblem) -> dict[str, float]:
        """Objective gained per unit of relaxation of each constraint (the economic QP's multipliers; the one
        of a CV's row goes to the constraint whose bound binds)."""
        prices: dict[str, float] = {}
        for j, name in enumerate(self.inputs):
            lam = float(sol.bound_dual[j])
            for kind, bound, side in (("low", p.u_low[j], lam < 0), ("high", p.u_high[j], lam > 0)):
                if math.isfinite(bound):
                    prices[f"{name}:{kind}"] = abs(lam) if side else 0.0
        exists = p.exists()
        for i, name in enumerate(self.outputs):
            lam = float(sol.row_dual[i])
            binding = self._binding(sol, p, i, high=lam > 0)
            for k, kind in enumerate(KINDS):
                if exists[i, k]:
                    prices[f"{name}:{kind}"] = abs(lam) if lam != 0 and k == binding else 0.0
        return prices

    @staticmethod
    def _binding(sol: RankedSolution, p: RankedProblem, i: int, high: bool) -> int:
        """Which constraint of CV i binds on its upper (`high`) or lower side: a relaxed one, else its setpoint,
        else the limit."""
        relaxed = np.flatnonzero(sol.relaxed[i])
        if relaxed.size:
            return int(relaxed[0])
        return 2 if not np.isnan(p.setpoint[i]) else (1 if high else 0)
