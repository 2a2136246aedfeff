"""The divergence guard (service.core.divergence): its statistic against its χ² level by brute force, no trip
on the shipped scenarios, a trip that ends a closed loop made unstable by model error, the bumpless
switch to CMPC, and what the supervisor does when it holds."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from apc_common import model as model_io
from apc_common.wire import Measurement
from plant_emulator.scenario import ScenarioPlant, load_scenario
from service.commands.simulate import ClosedLoopRun, SimulationSettings, setup_from_settings, simulate
from service.config import ServiceConfig, load_config
from service.core.controller import ControlCore
from service.core.divergence import DivergenceGuard, EstimatorDiverged, GuardConfig, window_threshold
from service.core.estimator import Formulation
from service.core.model_error import delay_error, gain_error
from service.core.mpc import MpcConfig
from service.scan.events import EVENT, parse_record, record
from service.scan.supervisor import Supervisor
from service.scan.trace import scan_trace

SCENARIOS = sorted(Path(__file__).resolve().parents[1].glob("scenarios/*.toml"))
FORMULATIONS = tuple(Formulation)


def _random_covariance(rng: np.random.Generator, r: int) -> np.ndarray:
    a = rng.normal(size=(r, r))
    return a @ a.T + 0.5 * np.eye(r)


def _trips(guard: DivergenceGuard, e: np.ndarray) -> int:
    """Feed innovations (scans × r); each trip is counted and the guard restarted."""
    u = np.zeros(1)
    trips = 0
    for ek in e:
        if guard.update(ek, u) is not None:
            trips += 1
            guard.restart()
    return trips


def test_a_window_of_white_innovations_is_above_its_threshold_at_the_chi2_level():
    rng = np.random.default_rng(20)
    r, w, level, windows = 3, 20, 0.02, 5000
    ve = _random_covariance(rng, r)
    chol = np.linalg.cholesky(ve)
    guard = DivergenceGuard(GuardConfig(window_scans=w, consecutive_windows=1, level=level, margin=1.0), ve, 1)
    e = rng.standard_normal((windows * w, r)) @ chol.T
    rate = _trips(guard, e) / windows
    sd = math.sqrt(level * (1 - level) / windows)
    assert abs(rate - level) < 4 * sd, (rate, level)
    # The statistic is Σ eᵀ Ve⁻¹ e of the last window (an independent solve of the same window).
    watching = DivergenceGuard(GuardConfig(window_scans=w), ve, 1)
    assert _trips(watching, e[:w]) == 0
    assert watching.statistic == pytest.approx(float(np.einsum("ki,ki->", e[:w], np.linalg.solve(ve, e[:w].T).T)))
    # The same innovations 30 % larger than Ve says: the windows are above far more often (a wrong Ve shows).
    assert _trips(guard, 1.3 * e) / windows > level + 20 * sd


def test_consecutive_windows_trip_at_the_mean_time_of_a_run_of_k():
    """With p the chance of one window above, a run of 2 in a row takes (1 + p)/p² windows on average."""
    rng = np.random.default_rng(7)
    r, w, level = 2, 5, 0.2
    ve = _random_covariance(rng, r)
    chol = np.linalg.cholesky(ve)
    guard = DivergenceGuard(GuardConfig(window_scans=w, consecutive_windows=2, level=level, margin=1.0), ve, 1)
    waits, count = [], 0
    u = np.zeros(1)
    while len(waits) < 400:
        for ek in rng.standard_normal((w, r)) @ chol.T:
            trip = guard.update(ek, u)
        count += 1
        if trip is not None:
            assert trip.windows == 2 and trip.statistic > trip.threshold
            waits.append(count)
            count = 0
            guard.restart()
    expected = (1 + level) / level**2
    assert abs(np.mean(waits) - expected) < 4 * np.std(waits) / math.sqrt(len(waits)), (np.mean(waits), expected)


def test_a_non_finite_innovation_counts_above_and_the_healthy_command_is_the_last_good_window_s_mean():
    ve = np.eye(2)
    guard = DivergenceGuard(GuardConfig(window_scans=2, consecutive_windows=1), ve, 2)
    small = np.zeros(2)
    assert guard.update(small, np.array([1.0, 2.0])) is None
    assert guard.update(small, np.array([3.0, 4.0])) is None
    np.testing.assert_array_equal(guard.healthy_command, [2.0, 3.0])
    assert guard.update(np.array([np.nan, 0.0]), np.array([9.0, 9.0])) is None
    trip = guard.update(small, np.array([9.0, 9.0]))
    assert trip is not None and math.isinf(trip.statistic) and guard.tripped
    np.testing.assert_array_equal(guard.healthy_command, [2.0, 3.0])
    assert guard.update(small, small) is None  # tripped: no second trip until restarted


@pytest.mark.parametrize("bad", [{"window_scans": 1}, {"consecutive_windows": 0}, {"level": 0.0}, {"level": 0.5},
                                 {"margin": 0.5}, {"margin": math.inf}, {"window_scans": 2.5}, {"windows": 3}])
def test_the_config_rejects_bad_values(bad):
    with pytest.raises(ValidationError):
        GuardConfig(**bad)
    with pytest.raises(ValidationError, match="guard"):
        MpcConfig.csth(guard=bad)


def test_a_service_config_s_guard_table_is_checked_and_named(tmp_path):
    example = Path(__file__).resolve().parents[1] / "examples" / "csth-service.toml"
    path = tmp_path / "service.toml"
    path.write_text(example.read_text(encoding="utf-8") + "\n[controller.guard]\nwindow_scans = 1\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"controller\.guard\.window_scans"):
        load_config(path)
    path.write_text(example.read_text(encoding="utf-8") + "\n[controller.guard]\nmargin = 5.0\n", encoding="utf-8")
    assert load_config(path).controller.guard == GuardConfig(margin=5.0)


def test_the_threshold_is_the_margin_times_the_chi2_quantile():
    cfg = GuardConfig(window_scans=50, level=1e-6, margin=3.0)
    # Wilson–Hilferty: χ²(ν) quantile ≈ ν (1 − 2/(9ν) + z √(2/(9ν)))³, z the normal quantile (1e-6: 4.753).
    nu = 150
    approx = nu * (1 - 2 / (9 * nu) + 4.7534 * math.sqrt(2 / (9 * nu))) ** 3
    assert window_threshold(3, cfg) == pytest.approx(3.0 * approx, rel=2e-3)


def test_the_event_validates_through_the_union():
    ev = EstimatorDiverged(t_s=600.0, scan=150, formulation="ssmpc-b", statistic=2500.0, threshold=750.0, windows=3,
                           action="switch_to_cmpc")
    assert parse_record(record(ev) | {"id": 4}) == ev
    assert record(ev)["level"] == "ERROR"
    with pytest.raises(ValidationError):
        EVENT.validate_python(ev.model_dump() | {"action": "panic"})


# -- closed loop ---------------------------------------------------------------------------------


def _setup(scenario: Path, formulation: Formulation, model_error=None, guard: bool = True, on_trip: str = "hold"):
    s = setup_from_settings(SimulationSettings(scenario=scenario, controller=formulation))
    mpc = s.mpc.model_copy(update={"guard": s.mpc.guard.model_copy(update={"enabled": guard, "on_trip": on_trip})})
    return dataclasses.replace(s, model=s.model if model_error is None else model_error(s.model), mpc=mpc)


def _trip_events(run: ClosedLoopRun) -> list[dict]:
    return [e for e in run.events if e["kind"] == "estimator_diverged"]


@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda p: p.stem)
def test_no_shipped_scenario_trips_the_guard(scenario):
    """Every formulation; FTCS on with seed +1 (CMPC, SSMPC-B) and off with seed +2 (SSMPC-A, -C). The
    docs' figures (docs/mpc.md) are over four seeds, FTCS on and off."""
    for i, formulation in enumerate(FORMULATIONS):
        s = _setup(scenario, formulation)
        run = simulate(s, i % 2 == 0, s.base_seed + 1 + i % 2)
        assert _trip_events(run) == [] and run.formulation_final == formulation.value
        k, w = s.mpc.guard.consecutive_windows, s.mpc.guard.window_scans
        windows = run.guard_statistic[w - 1::w] / run.guard_threshold  # each completed window's energy
        in_a_row = max(windows[j:j + k].min() for j in range(len(windows) - k + 1))
        # It watched (a disturbance step or a fault may put one window above), and K in a row stayed well below.
        assert windows.max() > 0.02 and in_a_row < 0.5, (formulation, windows.max(), in_a_row)


def _last_third(run: ClosedLoopRun) -> np.ndarray:
    n = len(run.t_s)
    return (run.y_true - run.setpoint)[2 * n // 3:]


SENSOR_BIAS = next(p for p in SCENARIOS if p.stem == "scp-sensor1-bias")  # the nominal SCP plant, no steps


def test_a_loop_made_unstable_by_a_plant_gain_three_times_the_model_s_is_held_bounded():
    wrong = lambda model: gain_error(model, 3.0)  # noqa: E731
    nominal = _last_third(simulate(s := _setup(SENSOR_BIAS, Formulation.CMPC), False, s.base_seed)).std(axis=0)
    off = _last_third(simulate(_setup(SENSOR_BIAS, Formulation.CMPC, wrong, guard=False), False, s.base_seed))
    assert np.all(off.std(axis=0) > 30 * nominal), off.std(axis=0) / nominal  # a limit cycle, ±2 at the worst
    run = simulate(_setup(SENSOR_BIAS, Formulation.CMPC, wrong), False, s.base_seed)
    (trip,) = _trip_events(run)
    assert trip["action"] == "hold" and trip["formulation"] == "cmpc" and trip["scan"] <= 250
    assert trip["statistic"] > 10 * trip["threshold"]
    held = _last_third(run)
    assert np.all(held.std(axis=0) < 2 * nominal) and np.abs(held).max() < 0.3, (held.std(axis=0), nominal)
    # The walk to the held command keeps the rate limit (du_max 0.05) the MPC keeps.
    assert np.abs(np.diff(run.u, axis=0)).max() <= 0.05 + 1e-12


def test_an_ssmpc_b_loop_unstable_with_three_samples_of_delay_error_is_switched_to_cmpc():
    def wrong(model):
        for _ in range(3):
            model = delay_error(model, 1)
        return model

    s = _setup(SENSOR_BIAS, Formulation.SSMPC_B, wrong, guard=False)
    off = _last_third(simulate(s, False, s.base_seed)).std(axis=0)
    run = simulate(_setup(SENSOR_BIAS, Formulation.SSMPC_B, wrong, on_trip="switch_to_cmpc"), False, s.base_seed)
    first = _trip_events(run)[0]
    assert first["action"] == "switch_to_cmpc" and first["formulation"] == "ssmpc-b" and first["scan"] <= 200
    switched = _last_third(run).std(axis=0)
    assert np.all(switched < 0.5 * off), (switched, off)


def test_by_default_an_ssmpc_trip_holds_at_once():
    """The same unstable SSMPC-B loop with the default `on_trip = "hold"`: no switch (and no CMPC built
    to switch to), a hold of the last healthy window's mean command from the first trip on, and the loop
    ends bounded."""
    def wrong(model):
        for _ in range(3):
            model = delay_error(model, 1)
        return model

    s = _setup(SENSOR_BIAS, Formulation.SSMPC_B, wrong)
    assert s.mpc.guard.on_trip == GuardConfig().on_trip == "hold"
    assert not ControlCore(s.model, s.mpc, None).switch_to_cmpc()
    off = _last_third(simulate(_setup(SENSOR_BIAS, Formulation.SSMPC_B, wrong, guard=False), False,
                               s.base_seed)).std(axis=0)
    run = simulate(s, False, s.base_seed)
    (trip,) = _trip_events(run)
    assert (trip["action"], trip["formulation"]) == ("hold", "ssmpc-b") and run.formulation_final == "ssmpc-b"
    held = run.u[trip["scan"] + 1 + 20:]  # after the walk to the held command (at most du_max per scan)
    assert np.ptp(held, axis=0).max() < 1e-12  # held
    assert np.all(_last_third(run).std(axis=0) < 0.5 * off)


def test_the_switch_to_cmpc_is_bumpless():
    """CSTH (no rate limit), SSMPC-B, FTCS off, switched by hand at 700 s, after a 3 mA steam-valve bias
    at 350 s (the command 3 mA off u0): the first CMPC move is within the moves of the 100 scans before
    it. A CMPC core that had not tracked the plant (the same command before, its predictor from zero)
    moves far more: the test can fail."""
    scenario = next(p for p in SCENARIOS if p.stem == "csth-steam-valve-bias-3ma")
    s = _setup(scenario, Formulation.SSMPC_B, on_trip="switch_to_cmpc")
    core = ControlCore(s.model, s.mpc, None)
    plant = ScenarioPlant(load_scenario(scenario), seed=s.base_seed)
    names = s.model.output_names
    sample = plant.sample()
    u = [s.model.u0.copy()]
    for k in range(800):
        y = np.array([sample.measured[n] for n in names])
        if k == 700:
            assert core.switch_to_cmpc() and core.formulation is Formulation.CMPC
            fresh = ControlCore(s.model, s.mpc.model_copy(update={"formulation": Formulation.CMPC}), None)
            fresh.u_prev = core.u_prev.copy()
            untracked = fresh.scan(y, s.model.y0, sample.t_s).u
        res = core.scan(y, s.model.y0, sample.t_s)
        u.append(res.u)
        sample = plant.apply(u[-1])
    moves = np.abs(np.diff(np.array(u), axis=0))  # moves[k]: the move of scan k
    normal = moves[600:700].max(axis=0)
    assert np.all(moves[700] <= normal), (moves[700], normal)
    assert np.any(np.abs(untracked - u[700]) > 2 * normal), (np.abs(untracked - u[700]), normal)
    # The operator's trace carries the guard (its window energy against the threshold).
    trace = scan_trace(core, res, scan=800, t_s=sample.t_s, measured=y, truth=None, setpoint=s.model.y0,
                       command=res.u, mode="auto")
    assert trace.guard_threshold == core.guard.threshold > 0 and trace.guard_energy == core.guard.energy


# -- the supervisor --------------------------------------------------------------------------------


def test_the_supervisor_holds_in_manual_raises_the_alarm_and_an_operator_s_auto_re_arms():
    cfg = ServiceConfig.builtin_csth()
    guard = GuardConfig(window_scans=5, consecutive_windows=2, level=1e-3, margin=1.0)
    cfg = cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"guard": guard})})
    sup = Supervisor(cfg, model_io.load(cfg.model))
    assert sup.status()["guard"]["tripped"] is False and sup.status()["guard"]["formulation"] == "cmpc"
    events, commands = [], []
    for k in range(40):  # outputs jumping ±1.5 mA every scan: no predictor absorbs that
        jump = 1.5 * (-1) ** k
        out = sup.scan([Measurement(plant_id="csth", seq=k, t_s=float(k),
                                    values={"level": 12.0 + jump, "temperature": 11.0 - jump})])
        events += out.events
        commands.append(np.array(list(out.command.values())))
    kinds = [e.kind for e in events]
    assert "estimator_diverged" in kinds
    trip = next(e for e in events if e.kind == "estimator_diverged")
    assert trip.action == "hold" and trip.formulation == "cmpc" and trip.windows == 2
    assert kinds[kinds.index("estimator_diverged") + 1] == "mode_changed" and sup.mode == "manual"
    status = sup.status()
    assert status["guard"]["tripped"] and status["guard"]["holding"]
    alarm = next(a for a in status["alarms"] if a["alarm"] == "estimator_diverged")
    assert alarm["state"] == "active_unacknowledged" and alarm["priority"] == 1  # annunciated in manual
    held = sup.core.held_command
    np.testing.assert_allclose(list(status["manual_outputs"].values()), held)
    np.testing.assert_allclose(commands[-1], held)  # no rate limit on the CSTH: held within a scan
    assert np.all(held >= sup.core.u_low) and np.all(held <= sup.core.u_high)
    reply, op_events, _ = sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')
    assert reply["accepted"] and sup.mode == "auto"
    assert any(e.kind == "alarm_changed" and e.alarm == "estimator_diverged" for e in op_events)
    status = sup.status()
    assert not status["guard"]["tripped"] and not status["guard"]["holding"]
    alarm = next(a for a in status["alarms"] if a["alarm"] == "estimator_diverged")
    assert alarm["state"] == "returned_unacknowledged"


def _tight(du_max: float | None = None, formulation: Formulation = Formulation.CMPC,
           on_trip: str = "hold") -> ServiceConfig:
    """The built-in CSTH service with a guard that trips within a few windows of jumping outputs."""
    cfg = ServiceConfig.builtin_csth()
    guard = GuardConfig(window_scans=5, consecutive_windows=2, level=1e-3, margin=1.0, on_trip=on_trip)
    controller = cfg.controller.model_copy(update={"guard": guard, "formulation": formulation,
                                                   "du_max": None if du_max is None else [du_max, du_max]})
    return cfg.model_copy(update={"controller": controller})


def _sample(k: int, wild: bool, temperature_only: bool = False) -> Measurement:
    """Seq k: steady outputs, or outputs jumping ±1.5 mA every scan (no predictor absorbs that)."""
    jump = 1.5 * (-1) ** k if wild else 0.0
    level = 12.0 if temperature_only else 12.0 + jump
    return Measurement(plant_id="csth", seq=k, t_s=float(k), values={"level": level, "temperature": 11.0 - jump})


def _scan_until_trip(sup: Supervisor, start: int, scans: int) -> tuple[int | None, int]:
    """Wild scans from seq `start`; (the seq whose scan tripped or None, the next seq)."""
    for k in range(start, start + scans):
        if any(e.kind == "estimator_diverged" for e in sup.scan([_sample(k, True)]).events):
            return k, k + 1
    return None, start + scans


def test_the_guard_does_not_judge_an_operator_s_manual_outputs():
    """In manual the controller is not in control: wild outputs there trip nothing; back in auto the same
    outputs trip it (so the first part can fail)."""
    sup = Supervisor(cfg := _tight(), model_io.load(cfg.model))
    reply, _, _ = sup.handle_op(b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 11.5}}')
    assert reply["accepted"]
    tripped, k = _scan_until_trip(sup, 0, 60)
    assert tripped is None and sup.mode == "manual" and sup.status()["guard"]["windows_above"] == 0
    assert sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')[0]["accepted"]
    tripped, _ = _scan_until_trip(sup, k, 60)
    assert tripped is not None and sup.mode == "manual"


def test_the_hold_walks_at_the_rate_limit_through_silence_and_a_restart():
    """With du_max 0.05 the hold walks to the held command: never faster, also over scans without a
    sample and across a restart in the middle of the walk (the manual outputs follow the walk)."""
    cfg = _tight(du_max=0.05)
    model = model_io.load(cfg.model)
    sup = Supervisor(cfg, model)
    for k in range(30):  # steady, then the operator moves the valve far from where the hold will go
        sup.scan([_sample(k, False)])
    sup.handle_op(b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 14.0}}')
    commands = [sup.scan([_sample(k, False)]).command for k in range(30, 40)]
    sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')
    tripped, k = _scan_until_trip(sup, 40, 200)
    assert tripped is not None and sup.core.holding is not None
    target = sup.core.held_command
    commands += [sup.scan([_sample(j, False)]).command for j in range(k, k + 3)]  # walking
    commands += [sup.scan([]).command for _ in range(2)]  # no sample: the walk pauses, no jump
    restarted = Supervisor(cfg, model)
    restarted.restore(sup.retained_state())
    assert restarted.mode == "manual" and restarted.core.holding is None  # resumes where the walk had got
    commands += [restarted.scan([_sample(j, False)]).command for j in range(k + 3, k + 8)]
    u = np.array([[c["level_setpoint"], c["steam_valve"]] for c in commands])
    moves = np.abs(np.diff(u, axis=0))
    assert moves.max() <= 0.05 + 1e-9, moves.max()
    assert np.abs(u[-1] - target).max() > 0.1  # the walk had not reached the target: the test could jump


def test_a_restore_ends_a_hold_and_a_switch_of_the_guard_before():
    """A standby whose own guard tripped (held, or switched to CMPC) follows a primary in auto: after
    restore_hot it is the primary's controller in auto, its MPC computing, not a frozen command."""
    for formulation, on_trip in ((Formulation.CMPC, "hold"), (Formulation.SSMPC_B, "switch_to_cmpc")):
        cfg = _tight(formulation=formulation, on_trip=on_trip)
        model = model_io.load(cfg.model)
        primary, standby = Supervisor(cfg, model), Supervisor(cfg, model)
        tripped, k = _scan_until_trip(standby, 0, 200)
        assert tripped is not None and standby.core.trip is not None
        for j in range(k):
            primary.scan([_sample(j, False)])
        standby.restore_hot(primary.retained_state())
        status = standby.status()["guard"]
        assert standby.mode == "auto" and not status["tripped"] and not status["holding"]
        assert status["formulation"] == formulation.value
        out = standby.scan([_sample(k, False)])
        assert out.result.mpc is not None  # the MPC computed this command


def test_a_failed_transmitter_on_a_cv_taken_out_does_not_trip_the_guard():
    """An operator takes the temperature CV out (its transmitter failed: it reads noise): the guard leaves
    it out too. With the CV in, the same readings trip it (so the test can fail)."""
    for enabled, trips in ((False, False), (True, True)):
        sup = Supervisor(cfg := _tight(), model_io.load(cfg.model))
        if not enabled:
            reply, _, _ = sup.handle_op(b'{"op": "set_cv", "signal": "temperature", "enabled": false}')
            assert reply["accepted"], reply
        seen = [e.kind for k in range(120) for e in sup.scan([_sample(k, True, temperature_only=True)]).events]
        assert ("estimator_diverged" in seen) is trips, (enabled, seen.count("estimator_diverged"))
        assert sup.status()["guard"]["tripped"] is trips
    # Every CV out: nothing watched, an infinite threshold, which the status (JSON) shows as null.
    sup = Supervisor(cfg, model_io.load(cfg.model))
    sup.handle_op(b'{"op": "set_cv", "signal": "temperature", "enabled": false}')
    sup.handle_op(b'{"op": "set_cv", "signal": "level", "enabled": false}')
    sup.scan([_sample(120, True)])
    guard = sup.status()["guard"]
    assert guard["threshold"] is None and not guard["tripped"]
    json.dumps(sup.status(), allow_nan=False)
