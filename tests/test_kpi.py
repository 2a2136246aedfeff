"""The KPIs of status.kpi (service.scan.kpi), each against an independent computation: the service factor,
interventions and fallbacks from the events, time at limits and utilisation from a per-scan loop of the
hysteresis rule, the innovations from a predictor replayed on the recorded data, the rolling windows from
the per-scan record, and the Harris index against the closed form of a first-order plant."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from kpi_helpers import csth_supervisor, run
from scipy.stats import chi2

from apc_common import model as model_io
from apc_common.model import InnovationsModel
from service.config import ServiceConfig, load_config
from service.config.paths import shipped_model_path
from service.config.sections import KpiSection
from service.core.estimator import Predictor
from service.core.monitoring.harris import minimum_variance, output_delays
from service.core.mpc import MpcConfig
from service.scan.kpi.recorder import Recorder
from service.scan.kpi.status import window_figures
from service.scan.supervisor import Supervisor

CSTH = {"kind": "csth", "seed": 3, "duration_s": 2000}
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def mode_seconds(events: list, scans: int, period: float = 1.0) -> dict[str, float]:
    """Seconds in each mode, from the mode events alone (the service starts in auto)."""
    mode, since, out = "auto", 0, {"auto": 0.0, "manual": 0.0, "fallback": 0.0}
    for k, ev in events:
        after = {"mode_changed": getattr(ev, "mode", None), "fallback_entered": "fallback",
                 "fallback_left": "auto"}.get(ev.kind)
        if after is not None and after != mode:
            out[mode] += (k - since) * period  # the scan of the event is the first in the new mode
            mode, since = after, k
    out[mode] += (scans - since) * period
    return out


@pytest.fixture(scope="module")
def csth_run():
    """900 scans of the built-in CSTH service: manual 100–250 (an operator), a setpoint and a limit, a
    silence that ends in fallback (600–607), an MV limit the command sits on."""
    sup = csth_supervisor(bucket_s=60.0)
    requests = {100: [{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 12.5}}],
                250: [{"op": "set_mode", "mode": "auto"}],
                300: [{"op": "set_setpoint", "signal": "temperature", "value": 11.4}],
                350: [{"op": "set_limits", "variable": "steam_valve", "low": 4.0, "high": 12.0}],
                700: [{"op": "set_setpoint", "signal": "level", "value": 12.3}]}
    trace = run(sup, CSTH, 900, requests, drop=range(600, 608))
    return sup, trace


def test_service_factor_interventions_and_fallbacks_from_the_events(csth_run) -> None:
    sup, trace = csth_run
    w = sup.status()["kpi"]["windows"]["since_start"]
    seconds = mode_seconds(trace.events, 900)
    assert seconds["manual"] == 150 and seconds["fallback"] > 0  # the scenario did what it says
    assert w["seconds"] == 900
    assert w["service_factor"] == pytest.approx(seconds["auto"] / 900, abs=1e-12)
    assert w["fallback_fraction"] == pytest.approx(seconds["fallback"] / 900, abs=1e-12)
    applied = [ev.request["op"] for _, ev in trace.events if ev.kind == "op_applied"]
    assert w["interventions"] == {"setpoint": applied.count("set_setpoint"), "limits": applied.count("set_limits"),
                                  "mode": applied.count("set_mode"), "cv_mv": 0}
    assert w["interventions_per_hour"] == pytest.approx(3600 * len(applied) / 900)
    assert w["fallbacks"] == sum(ev.kind == "fallback_entered" for _, ev in trace.events) == 1
    assert w["solver_fallbacks"] == sum(ev.kind == "solver_fallback" for _, ev in trace.events)
    # Under an hour of scans: every window is the whole run.
    for label in ("1h", "8h", "24h"):
        assert sup.status()["kpi"]["windows"][label] == w


def reference_flags(values: np.ndarray, low: np.ndarray, high: np.ndarray, on: float, off: float) -> tuple:
    """At low / at high per scan by the rule, one scan at a time (the reference for the vectorised one)."""
    n, v = values.shape
    at_low, at_high = np.zeros((n, v), bool), np.zeros((n, v), bool)
    lo_state, hi_state = np.zeros(v, bool), np.zeros(v, bool)
    for k in range(n):
        for j in range(v):
            lo, hi = low[k, j], high[k, j]
            span = hi - lo if math.isfinite(hi - lo) else max(abs(hi if math.isfinite(hi) else lo), 1.0)
            x = values[k, j]
            if math.isfinite(hi):
                hi_state[j] = x >= hi - on * span or (hi_state[j] and x >= hi - off * span)
            if math.isfinite(lo):
                lo_state[j] = x <= lo + on * span or (lo_state[j] and x <= lo + off * span)
        at_low[k], at_high[k] = lo_state, hi_state
    return at_low, at_high


def test_time_at_limits_and_utilisation_against_a_scan_by_scan_loop(csth_run) -> None:
    sup, trace = csth_run
    w = sup.status()["kpi"]["windows"]["since_start"]
    r = len(sup.outputs)
    last = None
    ys = []
    for y in trace.yc:  # a scan without a sample keeps the last compensated outputs
        last = y if y is not None else last
        ys.append(last)
    values = np.hstack([np.array(ys), np.array(trace.command)])
    on, off = sup.config.kpi.limit_on_fraction, sup.config.kpi.limit_off_fraction
    at_low, at_high = reference_flags(values, np.array(trace.low), np.array(trace.high), on, off)
    auto = np.array([m == "auto" for m in trace.mode])
    free = auto[:, None] & np.array(trace.mv_on) & ~at_low[:, r:] & ~at_high[:, r:]
    assert at_high[:, r + 1].sum() > 50  # the steam valve sat on its new high limit for a while
    for j, name in enumerate(sup.inputs):
        mv = w["mv"][name]
        assert mv["at_high"] == pytest.approx(at_high[:, r + j].mean()) and mv["at_low"] == pytest.approx(
            at_low[:, r + j].mean())
        assert mv["utilisation"] == pytest.approx(free[:, j].mean())
        assert mv["high_entries"] == int((at_high[1:, r + j] & ~at_high[:-1, r + j]).sum() + at_high[0, r + j])
    for i, name in enumerate(sup.outputs):
        assert w["cv"][name]["at_high"] == pytest.approx(at_high[:, i].mean())


def test_innovations_against_a_replayed_predictor() -> None:
    """FTCS off (no state corrections), so the watched predictor is replayed on what the scans recorded:
    the shipped CSTH model's measured disturbance (hot_water_flow) set from each scan's reading first."""
    cfg = ServiceConfig.builtin_csth()
    cfg = cfg.model_copy(update={"ftcs": cfg.ftcs.model_copy(update={"active": False})})
    sup = Supervisor(cfg, model_io.load(cfg.model))
    aug, _ = sup.core.watched()
    trace = run(sup, CSTH, 600, {200: [{"op": "set_setpoint", "signal": "temperature", "value": 11.3}]})
    model = sup.model
    p = Predictor(aug)
    es = []
    assert model.nv == 1  # the replay sets the disturbance, or this test would not see it
    for yc, ut, v in zip(trace.yc, trace.ut, trace.v, strict=True):
        p.set_measured(v - model.disturbance_point)
        e, z = p.innovate(yc - model.y0)
        es.append(e.copy())
        p.commit(z, ut - model.u0)
    e = np.array(es)
    w = sup.status()["kpi"]["windows"]["since_start"]
    weight = np.linalg.inv(aug.ve)
    energy = np.einsum("ki,ij,kj->", e, weight, e) / e.size
    for i, name in enumerate(sup.outputs):
        assert w["cv"][name]["innovation_std"] == pytest.approx(e[:, i].std(), rel=1e-9)
        assert w["cv"][name]["model_std"] == pytest.approx(math.sqrt(aug.ve[i, i]))
    assert w["innovation_energy"] == pytest.approx(energy, rel=1e-9)
    assert w["energy_threshold"] == pytest.approx(chi2.ppf(0.99, e.size) / e.size)


def test_rolling_windows_are_the_last_buckets() -> None:
    """The SCP at its 240 s period: one scan per bucket, so the 1 h window is the last 15 scans; manual
    for scans 20–29, then 40–44."""
    cfg = ServiceConfig(plant_id="scp", model=shipped_model_path("scp"), period_s=240.0, controller=MpcConfig.scp(),
                        ftcs=None, kpi=KpiSection(bucket_s=240.0))
    sup = Supervisor(cfg, model_io.load(cfg.model))
    manual = {"op": "set_mode", "mode": "manual"}
    auto = {"op": "set_mode", "mode": "auto"}
    trace = run(sup, {"kind": "scp", "seed": 1, "duration_s": 60 * 240}, 50, {20: [manual], 30: [auto], 40: [manual],
                                                                               45: [auto]})
    in_auto = np.array([m == "auto" for m in trace.mode])
    windows = sup.status()["kpi"]["windows"]
    assert windows["1h"]["seconds"] == 15 * 240
    assert windows["1h"]["service_factor"] == pytest.approx(in_auto[-15:].mean())
    assert windows["since_start"]["service_factor"] == pytest.approx(in_auto.mean())
    assert windows["8h"]["service_factor"] == pytest.approx(in_auto[-120:].mean())  # 50 scans: all of them
    assert windows["1h"]["interventions"]["mode"] == 2 and windows["since_start"]["interventions"]["mode"] == 4


def first_order(a: float = 0.8, b: float = 0.5, k: float = 0.6, ve: float = 0.04) -> InnovationsModel:
    return InnovationsModel.from_arrays([[a]], [[b]], [[1.0]], [[k]], [[ve]])


def harris_of(model: InnovationsModel, law: str, n: int = 40_000, seed: int = 1) -> float:
    """The Harris index the KPI pipeline (row → tally → figures) gives a first-order plant under `law`:
    'minimum variance' (u drives ŷ(k+1|k) to the setpoint 0) or 'open loop' (u = 0)."""
    a, b, k, ve = (float(x) for x in (model.phi[0, 0], model.gamma[0, 0], model.k[0, 0], model.ve[0, 0]))
    rng = np.random.default_rng(seed)
    rec = Recorder(1, 1, 1.0, 1000.0, 0, np.array([[1 / ve]]), 0.001, 0.01)
    row = rec.row
    x = 0.0
    for _ in range(n):
        e = rng.normal(scale=math.sqrt(ve))
        y = x + e
        u = -(a * x + k * e) / b if law == "minimum variance" else 0.0
        values = np.zeros(row.width)
        values[[row.index("period_s"), row.index("auto"), row.index("samples")]] = 1.0
        values[row["yc"]], values[row["u"]], values[row["ut"]], values[row["e"]] = y, u, u, e
        values[row["low"]], values[row["high"]] = -np.inf, np.inf
        values[row["cv_on"]] = values[row["mv_on"]] = 1.0
        rec.write(values)
        x = a * x + b * u + k * e  # the plant is the model: the predictor's x̂ is x
    sigma2 = minimum_variance(model, output_delays(model))
    fig = window_figures(rec.window(None), rec.tally, ("y",), ("u",), np.array([math.sqrt(ve)]), sigma2)
    return fig.cv["y"].harris


def test_the_harris_index_against_the_closed_form_of_a_first_order_plant() -> None:
    model = first_order()
    assert list(output_delays(model)) == [1]
    assert minimum_variance(model, np.array([1])) == pytest.approx([0.04])
    # Minimum-variance control leaves y(k+1) = e(k+1): η = 1 (4 standard errors of a variance from 40 000
    # samples: 4·√(2/40 000) = 0.028).
    assert harris_of(model, "minimum variance") == pytest.approx(1.0, abs=0.03)
    # Open loop: y = e + K e(k−1)/(1 − a q⁻¹), variance Ve (1 + K²/(1 − a²)).
    closed_form = 1.0 / (1.0 + 0.6**2 / (1.0 - 0.8**2))
    assert harris_of(model, "open loop") == pytest.approx(closed_form, rel=0.05)


def test_a_delay_of_two_samples_adds_the_next_noise_term() -> None:
    """An input delay state in front of the first-order plant: d = 2, σ²_mv = Ve (1 + (C K)²)."""
    phi = np.array([[0.8, 0.5], [0.0, 0.0]])
    model = InnovationsModel.from_arrays(phi, [[0.0], [1.0]], [[1.0, 0.0]], [[0.6], [0.0]], [[0.04]])
    assert list(output_delays(model)) == [2]
    assert minimum_variance(model, output_delays(model)) == pytest.approx([0.04 * (1 + 0.6**2)])


def test_overruns_and_the_objective(csth_run) -> None:
    sup, _ = csth_run
    perf = sup.kpi
    perf.note_overruns(5)  # the first reading is the baseline
    perf.note_overruns(8)
    assert sup.status()["kpi"]["windows"]["1h"]["overruns"] == 3
    assert perf.status()["objective"] is None  # no optimizer: left out
    kpi = perf.status({"objective_now": 12.5, "objective_at_target": 11.0})
    assert kpi["objective"] == {"now": 12.5, "at_target": 11.0, "gap": 1.5}


def test_the_objective_with_the_scp_optimizer_example() -> None:
    """examples/scp-optimizer.toml (cost 1 on the bottoms reflux duty u3): status.kpi's objective now is
    the cost times the u3 command in force when the last sample was taken (the one before the last scan's,
    from the trace), at target the cost times the u3 target the layer published."""
    cfg = load_config(EXAMPLES / "scp-optimizer.toml")
    sup = Supervisor(cfg, model_io.load(cfg.model))
    trace = run(sup, {"kind": "scp", "seed": 1, "duration_s": 60 * 240}, 40)
    status = sup.status()
    cost = cfg.optimizer.costs["bottoms_reflux_duty"]
    j = sup.inputs.index("bottoms_reflux_duty")
    objective = status["kpi"]["objective"]
    assert objective["now"] == pytest.approx(cost * trace.command[-2][j], rel=1e-12)
    assert objective["at_target"] == pytest.approx(cost * status["optimizer"]["targets"]["bottoms_reflux_duty"])
    assert objective["gap"] == pytest.approx(objective["now"] - objective["at_target"])
    assert trace.command[-2][j] != trace.command[-1][j]  # the two commands differ: the test tells them apart
