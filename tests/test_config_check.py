"""A config names what it controls and is checked against its model; `apc serve --check` builds
everything `serve` builds; retained state carries a fingerprint; `apc state show|reset`; the
FTCS settles at start-up. The plant is a 2 × 2 the product does not ship (pumps in 0–10 V)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.model import InnovationsModel
from apc_common.wire import Measurement
from service.cli import main
from service.config import ConfigError, ServiceConfig, load_config
from service.scan.supervisor import Supervisor

MODEL_TEXT = """plant_id = "tanks"
model = "tanks.json"
{top}
[controller]
we = [1.0, 1.0]
wu = [0.5, 0.5]
u_low = {u_low}
u_high = [10.0, 10.0]
{controller}
[measurement_ranges]
level_a = [0.0, 10.0]
level_b = [0.0, 10.0]
{rest}
"""


def tanks_model(gain: float = 1.0) -> InnovationsModel:
    """Two first-order tanks, pump_a → level_a, pump_b → level_b, a small interaction."""
    phi = np.diag([0.9, 0.8])
    gamma = gain * np.array([[0.1, 0.02], [0.01, 0.2]])
    return InnovationsModel.from_arrays(phi, gamma, np.eye(2), np.diag([0.5, 0.5]), np.diag([1e-3, 1e-3]),
                                        sample_time_s=1.0, u0=[5.0, 5.0], y0=[5.0, 5.0],
                                        input_names=["pump_a", "pump_b"], output_names=["level_a", "level_b"])


def write(tmp_path: Path, top: str = "", controller: str = "", rest: str = "", u_low: str = "[0.0, 0.0]") -> Path:
    model_io.save(tanks_model(), tmp_path / "tanks.json")
    path = tmp_path / "service.toml"
    path.write_text(MODEL_TEXT.format(top=top, controller=controller, rest=rest, u_low=u_low))
    return path


def check(path: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str, str]:
    code = main(["serve", "--config", str(path), "--state-dir", str(path.parent / "state"), "--check", *extra])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("missing", ["plant_id", "model", "u_low", "u_high"])
def test_a_config_file_must_name_plant_model_and_input_limits(tmp_path, missing):
    path = write(tmp_path)
    text = "\n".join(line for line in path.read_text().splitlines() if not line.startswith(missing + " "))
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path, env={})
    section = "[controller] " if missing.startswith("u_") else ""
    assert f"{path} {section}{missing}: required" in str(err.value)


def test_an_unknown_section_or_field_lists_the_known_ones(tmp_path):
    """Issue 25: an unknown section read "Extra inputs are not permitted" (and a misspelt [controler]
    as u_low and u_high missing); now it names it and lists what the config has."""
    path = write(tmp_path, rest="[limts]\nauto_take_out = true\n")
    with pytest.raises(ConfigError) as err:
        load_config(path, env={})
    assert f"{path} [limts]: not a section or field of the config (its sections: [controller], [ftcs]" in str(err.value)
    assert "[limits]" in str(err.value) and "Extra inputs" not in str(err.value)
    path.write_text(path.read_text().replace("[controller]", "[controler]"))
    with pytest.raises(ConfigError) as err:
        load_config(path, env={})
    assert str(err.value).startswith(f"{path} [controler]: not a section") and "required" not in str(err.value)
    path = write(tmp_path, controller="horizon = 20")
    with pytest.raises(ConfigError) as err:
        load_config(path, env={})
    assert f"{path} [controller] horizon: not a field of [controller] (its fields: formulation, prediction_horizon" \
        in str(err.value)


MISTAKES = {  # what the user wrote → what the error must say (file, section, field)
    "u_low 1 entry": (dict(u_low="[0.0]"),
                      "[controller] u_low: 1 entry, the model has 2 inputs (pump_a, pump_b)"),
    "we 3 entries": (dict(controller="we = [1.0, 1.0, 1.0]"), None),
    "misspelled setpoint": (dict(rest="[setpoints]\nlevel_x = 4.0\n"),
                            "[setpoints] level_x: 'level_x' is not an output of the model (level_a, level_b)"),
    "misspelled range": (dict(rest="level_c = [0.0, 1.0]\n"),
                         "[measurement_ranges] level_c: 'level_c' is not an output of the model"),
    "bad ftcs location": (dict(rest="[ftcs]\nenabled = [\"actuator:pump_c\"]\n"),
                          "[ftcs] enabled: 'actuator:pump_c': 'pump_c' is not an input of the model"),
    "period": (dict(top="period_s = 2.0"), "period_s: 2.0 s, but the model"),
    "setpoint above y_high": (dict(controller="y_high = [6.0, 8.0]", rest="[setpoints]\nlevel_a = 7.0\n"),
                              "[setpoints] level_a: 7.0 outside [0.0, 6.0]"),
    "setpoint outside range": (dict(rest="[setpoints]\nlevel_b = 11.0\n"),
                               "[setpoints] level_b: 11.0 outside [0.0, 10.0]"),
    "safe output unknown": (dict(rest="[fallback]\nsafe_outputs = {pump_x = 1.0}\n"),
                            "[fallback] safe_outputs.pump_x"),
}


@pytest.mark.parametrize("case", sorted(MISTAKES))
def test_check_catches_every_mistake_serve_would_refuse_or_accept_silently(tmp_path, capsys, case):
    kwargs, expected = MISTAKES[case]
    if case == "we 3 entries":  # a second `we` would be a TOML error: replace the line
        path = write(tmp_path)
        path.write_text(path.read_text().replace("we = [1.0, 1.0]", "we = [1.0, 1.0, 1.0]"))
        expected = "[controller] we: 3 entries, the model has 2 outputs (level_a, level_b)"
    else:
        path = write(tmp_path, **kwargs)
    code, out, err = check(path, capsys)
    assert code == 2 and out == ""
    assert f"{path} {expected}" in err, err
    # serve refuses it the same way (the supervisor runs the same checks)
    with pytest.raises(ConfigError, match=r"model|entr|outside|period"):
        Supervisor(load_config(path, env={}), tanks_model())


def test_check_passes_a_good_config_and_prints_warnings_and_what_is_in_force(tmp_path, capsys):
    path = write(tmp_path)
    path.write_text(path.read_text().replace("level_b = [0.0, 10.0]\n", ""))
    code, out, err = check(path, capsys)
    assert code == 0, err
    assert f"warning: {path} [measurement_ranges] level_b: no range" in out
    assert "in force: setpoints {'level_a': 5.0, 'level_b': 5.0} (config; none retained)" in out
    assert not (tmp_path / "state").exists(), "--check must create nothing"


def test_serve_refuses_a_solver_with_no_first_move_as_check_does(tmp_path, capsys, free_port):
    """OSQP with CV limits falls back on every scan (docs/mpc.md): --check refuses it, and so does
    serve, before it writes anything. The same limits with the default solver (DAQP) pass."""
    limits = "y_low = [1.0, 1.0]\ny_high = [9.0, 9.0]"
    path = write(tmp_path, controller=f'solver = "osqp"\n{limits}')
    expected = f"{path} [controller]: the solver found no solution at the operating point (maximum iterations"
    code, out, err = check(path, capsys)
    assert code == 2 and out == "" and expected in err, err
    state = tmp_path / "state"
    # Were it not refused, one scan on loopback and it would stop (and the assertions below fail).
    assert main(["serve", "--config", str(path), "--state-dir", str(state), "--max-scans", "1", "--no-multicast",
                 "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 2
    assert expected in capsys.readouterr().err
    assert not state.exists(), "a refused start must write nothing"
    path.write_text(path.read_text().replace('solver = "osqp"\n', ""))
    assert check(path, capsys)[0] == 0


def retained_after_a_scan(path: Path, model: InnovationsModel, setpoint: float) -> dict:
    sup = Supervisor(load_config(path, env={}), model)
    sup.scan([Measurement(plant_id="tanks", seq=0, t_s=0.0, values={"level_a": 5.0, "level_b": 5.0})])
    sup.setpoints[0] = setpoint
    return sup.retained_state()


def test_retained_values_win_and_check_shows_it(tmp_path, capsys):
    path = write(tmp_path, rest="[setpoints]\nlevel_a = 4.0\n")
    (tmp_path / "state").mkdir()
    state = retained_after_a_scan(path, tanks_model(), 6.5)
    (tmp_path / "state" / "retained.json").write_text(json.dumps(state))
    code, out, err = check(path, capsys)
    assert code == 0, err
    assert "in force: setpoint level_a = 6.5 (retained; the config says 4)" in out
    assert "in force: setpoint level_b = 5 (retained = config)" in out


def test_state_of_another_model_names_the_file_and_the_fix(tmp_path, capsys):
    path = write(tmp_path)
    (tmp_path / "state").mkdir()
    state_file = tmp_path / "state" / "retained.json"
    state_file.write_text(json.dumps(retained_after_a_scan(path, tanks_model(gain=1.5), 5.0)))  # re-identified since
    code, _, err = check(path, capsys)
    assert code == 2
    assert f"{state_file}: written for another model" in err
    assert f"apc state reset --state-dir {tmp_path / 'state'}" in err
    # a changed plant_id is named as such
    state_file.write_text(json.dumps(retained_after_a_scan(path, tanks_model(), 5.0) | {"plant_id": "other"}))
    assert check(path, capsys)[0] == 2
    # apc state show prints it, apc state reset sets it aside; then the check passes
    assert main(["state", "show", "--state-dir", str(tmp_path / "state")]) == 0
    assert "plant_id: other" in capsys.readouterr().out
    assert main(["state", "reset", "--state-dir", str(tmp_path / "state")]) == 0
    assert not state_file.exists() and len(list((tmp_path / "state").glob("retained.json.reset-*"))) == 1
    capsys.readouterr()
    assert check(path, capsys)[0] == 0


def run_clean(settle: int, scans: int, seed: int = 3) -> list[str]:
    """A fault-free run of the tanks started away from the model's operating point (the plant is
    the model itself with its noise); the kinds of the events raised."""
    model = tanks_model()
    cfg = ServiceConfig.model_validate({
        "plant_id": "tanks", "model": "unused.json", "controller": {"we": [1, 1], "wu": [0.5, 0.5],
        "u_low": [0, 0], "u_high": [10, 10]}, "ftcs": {"settle_scans": settle}})
    sup = Supervisor(cfg, model)
    rng = np.random.default_rng(seed)
    x = np.array([3.0, -2.5])  # the plant is not where the predictor starts
    u = model.u0.copy()
    kinds = []
    for k in range(scans):
        e = rng.multivariate_normal(np.zeros(2), model.ve)
        y = model.c @ x + model.y0 + e
        values = dict(zip(model.output_names, y, strict=True))
        out = sup.scan([Measurement(plant_id="tanks", seq=k, t_s=float(k), values=values)])
        kinds += [ev.kind for ev in out.events]
        u = np.array([out.command[n] for n in model.input_names])
        x = model.phi @ x + model.gamma @ (u - model.u0) + model.k @ e
    assert sup.counters.solver_fallbacks == 0
    return kinds


def test_a_clean_start_raises_nothing_an_operator_must_read():
    operator_visible = {"fault_confirmed", "fault_unisolated", "fault_isolated", "compensation_applied",
                        "solver_fallback", "alarm_changed"}
    without = run_clean(settle=0, scans=400)
    assert operator_visible & set(without), "the start-up transient must alarm without settling (else no test)"
    assert not operator_visible & set(run_clean(settle=100, scans=400))


def test_every_return_to_auto_settles_the_ftcs_again():
    cfg = ServiceConfig.model_validate({
        "plant_id": "tanks", "model": "unused.json", "controller": {"we": [1, 1], "wu": [0.5, 0.5],
        "u_low": [0, 0], "u_high": [10, 10]}, "ftcs": {"window": 40}})
    sup = Supervisor(cfg, tanks_model())
    assert sup.core.settling == 40  # a start: one window by default
    y = {"level_a": 5.0, "level_b": 5.0}
    for k in range(45):
        sup.scan([Measurement(plant_id="tanks", seq=k, t_s=float(k), values=y)])
    assert sup.core.settling == 0
    sup.handle_op(b'{"op": "set_mode", "mode": "manual"}')
    sup.handle_op(b'{"op": "set_mode", "mode": "auto"}')
    assert sup.core.settling == 40
